"""`companion identify` (issue 18, target 1): a vehicle up to +-30 % off the paper's, drawn by a seed,
flies config/missions/identify.toml in the SITL; identify recovers its parameters from the logged flight
(within 5 %, sway's quadratic damping within 10 %: the controller keeps |v| <= 0.08 m/s), and with its
masses known, the command scale within 3 %. A log that does not excite a parameter is refused by name."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from companion.bench.identified import fly_identification
from companion.cli import main as cli_main
from companion.config import load_vehicle
from companion.core.vehicle import VehicleParams
from companion.ident.estimate import Flight, identify, start_values
from companion.ident.logs import read_flight
from companion.ident.synthetic import draw_vehicle
from companion.sim import SimLog, simulate, write_log
from sitl.faults import ThrusterFault
from sitl.mismatch import PlantSpec

SEED = 18  # the number: drawn once, not tuned
TOL = 0.05
#: Sway is the axis the excitation reaches least (|v| <= 0.08 m/s under the controller's box).
TOL_WEAK = {"y_vv": 0.10}
MASS = ("m_x", "m_y", "m_z", "i_z")
LIN = ("x_u", "y_v", "z_w", "n_r")
QUAD = ("x_uu", "y_vv", "z_ww", "n_rr")


def params_of(path: Path) -> dict[str, float]:
    v = VehicleParams.from_mapping(tomllib.loads(path.read_text()), str(path))
    out = dict(zip(MASS, v.mass, strict=True))
    out.update(zip(LIN, v.linear_damping, strict=True))
    out.update(zip(QUAD, v.quadratic_damping, strict=True))
    out["w_minus_b"] = v.weight - v.buoyancy
    out["full_scale"] = v.full_scale_array.tolist()
    return out


def rel(a: float, b: float) -> float:
    return abs(a / b - 1.0)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """The excitation mission flown in-process (NN-1, no disturbance) by the drawn vehicle: its tlog and CSV."""
    d = tmp_path_factory.mktemp("ident")
    truth = draw_vehicle(SEED, d / "plant.toml")
    summary, log = simulate("nn1", "nominal", "identify", plant=PlantSpec(vehicle=str(d / "plant.toml")),
                            tlog=d / "flight.tlog")
    # The first two phases (surge steps) and the hold before them, as a CSV (simulate --log's columns).
    write_log(d / "surge-only.csv", SimLog([row for row in log.rows if row[1] <= 1]))
    return d, truth, summary


def test_identify_recovers_a_vehicle_30_percent_off(flight, capsys):
    d, truth, summary = flight
    assert summary["completed"]
    out = d / "identified.toml"
    assert cli_main(["identify", str(d / "flight.tlog"), "--out", str(out)]) == 0
    got = params_of(out)
    errors = {k: rel(got[k], truth[k]) for k in (*MASS, *LIN, *QUAD, "w_minus_b")}
    print(json.dumps({"seed": SEED, "relative_error": errors}))
    for key, err in errors.items():
        assert err <= TOL_WEAK.get(key, TOL), (key, got[key], truth[key])
    # Not identified: limits and thrusters are START's (the paper's).
    paper = load_vehicle()
    v = VehicleParams.from_mapping(tomllib.loads(out.read_text()), str(out))
    assert v.speed_limits == paper.speed_limits and v.thrust_limits == paper.thrust_limits
    assert np.allclose(v.full_scale_array, paper.full_scale_array)
    header = out.read_text().split("\n\n", 1)[0]
    assert "flight.tlog" in header and "m_x = " in header and "95 %" in header


def test_command_scale_from_known_masses(tmp_path, capsys):
    """The thrusters make k x the commanded force (weakened, drawn in [0.7, 1]); with the masses known,
    identify finds k (written as the vehicle's full scale) within 3 % and the damping within 5 %."""
    k = np.random.default_rng(SEED + 1).uniform(0.7, 1.0, 4)
    truth = draw_vehicle(SEED + 1, tmp_path / "plant.toml")
    faults = tuple(ThrusterFault(i, "weakened", 0.0, float(k[i])) for i in range(4))
    simulate("nn1", "nominal", "identify", plant=PlantSpec(vehicle=str(tmp_path / "plant.toml")), faults=faults,
             tlog=tmp_path / "flight.tlog")
    known = ",".join(f"{m}={truth[m]!r}" for m in MASS)
    out = tmp_path / "identified.toml"
    capsys.readouterr()
    assert cli_main(["identify", str(tmp_path / "flight.tlog"), "--out", str(out), "--known", known, "--json"]) == 0
    anchored = json.loads(capsys.readouterr().out)
    assert anchored["anchors"] == {"x": "mass", "y": "mass", "z": "mass", "n": "mass"}
    got = params_of(out)
    paper = load_vehicle().full_scale_array
    scale = np.array(got["full_scale"]) / paper
    print(json.dumps({"k_true": k.tolist(), "k_identified": scale.tolist()}))
    assert np.all(np.abs(scale / k - 1.0) <= 0.03), (scale, k)
    for key in (*LIN, *QUAD, "w_minus_b"):
        assert rel(got[key], truth[key]) <= TOL_WEAK.get(key, TOL), (key, got[key], truth[key])
    # Anchored on START's command scale instead, the same log gives a force-scaled vehicle (m/k, but not
    # exactly: the Coriolis terms couple axes of different k), which predicts the flight worse.
    scaled = identify([read_flight(tmp_path / "flight.tlog")], start_values(load_vehicle()))
    print(json.dumps({"residual_share_known_masses": anchored["residual_share"],
                      "residual_share_start_scale": scaled.residual_share,
                      "m_over_k": [truth[m] / k[i] for i, m in enumerate(MASS)],
                      "m_start_scale": [scaled.value(m) for m in MASS]}))
    assert max(rel(scaled.value(m), truth[m]) for m in MASS) > 0.05
    assert max(scaled.residual_share) > 10 * max(anchored["residual_share"])


def test_unexcited_axes_are_refused_by_name(flight, capsys):
    """simulate's CSV (tau: the force applied) of a surge-only flight (the mission's first two phases):
    surge identified, the axes it does not move refused by name, and no file written."""
    d, truth, _ = flight
    out = d / "surge.toml"
    assert cli_main(["identify", str(d / "surge-only.csv"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert not out.exists()
    for name in ("m_y", "y_v", "y_vv", "m_z", "z_w", "z_ww", "i_z", "n_r", "n_rr"):
        assert f"{name} refused: not excited" in err
    assert "m_x refused" not in err and "x_uu refused" not in err
    # With --fallback-start the file is written: surge identified, the rest START's, said in the header.
    assert cli_main(["identify", str(d / "surge-only.csv"), "--out", str(out), "--fallback-start"]) == 0
    got, paper = params_of(out), load_vehicle()
    for key in ("m_x", "x_u", "x_uu"):
        assert rel(got[key], truth[key]) <= TOL, key
    assert got["y_vv"] == paper.quadratic_damping[1]
    assert "y_vv" in out.read_text().split("\n\n", 1)[0] and "START's value kept" in out.read_text()


def test_noisy_velocities_are_refused_or_within_tolerance(flight):
    """With 2 mm/s of velocity noise (a DVL's), each parameter is either accepted and within 5 %,
    or refused: an interval never hides a wrong value."""
    d, truth, _ = flight
    f = read_flight(d / "flight.tlog")
    for sd in (0.002,):
        rng = np.random.default_rng(SEED)
        noisy = Flight(f.t, f.nu + rng.normal(0.0, sd, f.nu.shape), f.tau, "noisy")
        res = identify([noisy], start_values(load_vehicle()))
        for name, e in res.estimates.items():
            if e.fixed or e.refused:
                continue
            assert rel(e.value, truth[name]) <= TOL, (sd, name, e.value, truth[name], e.half_width)


def test_logs_lacking_what_is_needed_are_refused(tmp_path, capsys):
    bad = tmp_path / "state-only.csv"
    bad.write_text("t,x,y,z,psi,u,v,w,r\n" + "\n".join(f"{i},0,0,0,0,0,0,0,0" for i in range(10)) + "\n")
    assert cli_main(["identify", str(bad), "--out", str(tmp_path / "v.toml")]) == 2
    err = capsys.readouterr().err
    assert "tau_x" in err and "tau_n" in err and str(bad) in err
    assert cli_main(["identify", str(tmp_path / "none.tlog"), "--out", str(tmp_path / "v.toml")]) == 2
    assert "no such log" in capsys.readouterr().err
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert cli_main(["identify", str(empty), "--out", str(tmp_path / "v.toml")]) == 2
    assert "nmpc_tick" in capsys.readouterr().err
    assert cli_main(["identify", str(bad), "--out", str(tmp_path / "v.toml"), "--known", "m_q=3"]) == 2
    assert "m_q" in capsys.readouterr().err
    assert not (tmp_path / "v.toml").exists()


def test_command_scale_over_udp_against_the_sitl(tmp_path, capsys):
    """Over MAVLink/UDP in lockstep (the companion and the SITL on loopback sockets): the SITL's vehicle
    file is a drawn vehicle whose thrusters make k x the controller's full scale (k in [0.75, 1.25] per
    axis); the companion flies it with the paper's model and full scale (RC override, 1 us steps) and records
    a tlog; identify,
    anchored on the known masses, finds k within 3 % and the damping within 5 %."""
    k = np.random.default_rng(SEED + 2).uniform(0.75, 1.25, 4)
    truth = draw_vehicle(SEED + 2, tmp_path / "plant.toml", scale=k)
    paper = load_vehicle()
    # Without dither (run --no-dither, as docs/own-vehicle.md says to fly it): the logged command is the one
    # applied. With it the yaw scale comes out 3.0 % off, inside its +-3.4 % interval.
    assert fly_identification(tmp_path / "plant.toml", tmp_path / "flight.tlog", max_wall_s=240)
    known = ",".join(f"{m}={truth[m]!r}" for m in MASS)
    out = tmp_path / "identified.toml"
    assert cli_main(["identify", str(tmp_path / "flight.tlog"), "--out", str(out), "--known", known]) == 0
    got = params_of(out)
    scale = np.array(got["full_scale"]) / paper.full_scale_array
    print(json.dumps({"udp_k_true": k.tolist(), "udp_k_identified": scale.tolist(),
                      "udp_relative_error": {key: rel(got[key], truth[key]) for key in (*LIN, *QUAD, "w_minus_b")}}))
    assert np.all(np.abs(scale / k - 1.0) <= 0.03), (scale, k)
    for key in (*LIN, *QUAD, "w_minus_b"):
        assert rel(got[key], truth[key]) <= TOL_WEAK.get(key, TOL), (key, got[key], truth[key])


def test_a_flight_in_a_disturbance_is_refused(tmp_path, capsys):
    """Flown in the paper's time-varying disturbance (section 4.3.2), which the log does not record, the
    fit is wrong by up to 3x with narrow intervals; the one-step residual (24-80 % of the velocity change)
    gives it away and identify refuses every axis instead of writing a wrong vehicle."""
    draw_vehicle(SEED, tmp_path / "plant.toml")
    simulate("nn1", "disturbed", "identify", plant=PlantSpec(vehicle=str(tmp_path / "plant.toml")),
             tlog=tmp_path / "flight.tlog")
    out = tmp_path / "identified.toml"
    assert cli_main(["identify", str(tmp_path / "flight.tlog"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert not out.exists()
    for name in (*MASS, *LIN, *QUAD, "w_minus_b"):
        assert f"{name} refused" in err, name
    assert "does not explain the surge motion" in err
