"""The companion flying a survey with the ardusub-sitl profile, against ArduSub's own SITL and against ours
(a test helper, and the measurement behind docs/own-vehicle.md's "ArduSub's SITL vehicle" table).

Both flights are the same command, ``companion run --vehicle ardusub-sitl --models-dir
config/models/ardusub-sitl --controller config/controller-ardusub-sitl.toml --model nn1 --mission M
--start`` as a process:

- against ArduSub's SITL behind MAVProxy (:class:`tests.ardusub_rig.ArduSubRig`: ArduSub at speedup 1,
  the companion on router 1, in real time; RC override as ArduSub's MAV_GCS_SYSID, as at the default
  configuration);
- against ``sitl run --vehicle ardusub-sitl --lockstep --mission M`` with ``--lockstep`` on the companion
  (our SITL with that profile, whose decoder is the same mixer and thruster model); also with the loop's
  delay measured in the ArduSub flight (:func:`loop_delay_ms`) as ``--link-latency-ms`` (half of it each
  way: in lockstep a demand then acts that long after the sample it answers).

Each run's tlog is summarised by ``companion report --vehicle ardusub-sitl --mission M --json``; the
figures compared are per phase the max 3D error, the ticks over the velocity box (the report's
``violations.velocity``) and whether the mission completed.

Run it by hand (one ArduSub flight at a time: two cores)::

    nice -n 5 .venv/bin/python -m tests.ardusub_survey --out /tmp/survey [--mission survey-rov] [--phases N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
VEHICLE = "ardusub-sitl"
MODELS = REPO / "config" / "models" / "ardusub-sitl"
CONTROLLER = REPO / "config" / "controller-ardusub-sitl.toml"


def cut_mission(name: str, phases: int | None, out: Path) -> Path:
    """The mission ``name`` (config/missions) with only its first ``phases`` phases (all for None)."""
    src = REPO / "config" / "missions" / f"{name}.toml"
    if phases is None:
        return src
    data = tomllib.loads(src.read_text())
    data["phases"] = data["phases"][:phases]
    lines = [f"name = {json.dumps(data['name'] + f'-first-{phases}')}",
             f"description = {json.dumps(data.get('description', ''))}", "", "[start]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in data["start"].items()]
    for ph in data["phases"]:
        lines += ["", "[[phases]]"] + [f"{k} = {json.dumps(v)}" for k, v in ph.items()]
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}-first-{phases}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _companion(folder: Path, connect: str, mission: Path, *extra: str) -> list[str]:
    return [str(BIN / "companion"), "run", "--connect", connect, "--vehicle", VEHICLE, "--models-dir", str(MODELS),
            "--controller", str(CONTROLLER), "--model", "nn1", "--mission", str(mission), "--start", "--no-gcs",
            "--state-dir", str(folder / "state"), "--log-dir", "", "--tlog", str(folder / "companion.tlog"),
            "--summary", str(folder / "summary.json"), "--quiet", *extra]


def _wait(proc: subprocess.Popen, timeout: float) -> int:
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        return -1


def report(folder: Path, mission: Path) -> dict:
    """``companion report`` of the run in ``folder`` as a dict, with the figures compared."""
    out = subprocess.run([str(BIN / "companion"), "report", str(folder / "companion.tlog"), "--mission", str(mission),
                          "--vehicle", VEHICLE, "--out", str(folder / "report"), "--json"],
                         cwd=REPO, capture_output=True, text=True, timeout=300, check=True)
    s = json.loads(out.stdout)
    return {"max_3d_m": [p["max_3d_err_m"] for p in s["phases"]], "phase_names": [p["name"] for p in s["phases"]],
            "velocity_ticks": s["violations"]["velocity"],
            "max_velocity_excess": s["violations"]["max_velocity_excess"],
            "completed": s["completed"], "ticks": s["ticks"], "status_counts": s["status_counts"], "report": s}


def _timeline(tlog: Path) -> tuple[list[tuple[float, float, float]], list[tuple[float, list[int]]], float]:
    """A ``companion run`` tlog's state samples (wall time, vehicle time, vz) from LOCAL_POSITION_NED and
    the commands sent (wall time, RC channels 1-8) from RC_CHANNELS_OVERRIDE, and the clocks' offset:
    the smallest wall - time_boot_ms over the samples (the fastest delivery), so that a delivery's extra
    over that floor counts on the vehicle's clock and the floor itself (two localhost hops through
    MAVProxy) does not."""
    from companion.link.mavlink import read_tlog

    samples, sent = [], []
    for t, m in read_tlog(tlog):
        kind = m.get_type()
        if kind == "LOCAL_POSITION_NED":
            samples.append((t, m.time_boot_ms / 1e3, m.vz))
        elif kind == "RC_CHANNELS_OVERRIDE":
            sent.append((t, [getattr(m, f"chan{i}_raw") for i in range(1, 9)]))
    if not samples or not sent:
        raise ValueError(f"{tlog}: no LOCAL_POSITION_NED or no RC_CHANNELS_OVERRIDE to time")
    return samples, sent, min(w - v for w, v, _ in samples)


def loop_delay_ms(tlog: Path, T: float = 1.0) -> dict:
    """How long after a state sample the command answering it leaves the companion, on the vehicle's
    clock (:func:`_timeline`): per tick (the first LOCAL_POSITION_NED at or after each step ``T`` from
    the first one answered, as the companion's loop ticks; between ticks it resends the last command at
    each sample) answered within 50 ms by an RC_CHANNELS_OVERRIDE, (the command's wall time - the
    clocks' offset) - the sample's time_boot_ms. Returns the median, the 10th and 90th percentiles [ms]
    and the ticks counted."""
    import statistics

    samples, commands, offset = _timeline(tlog)
    sent = [t for t, _ in commands]
    delays, j, next_tick = [], 0, None
    for wall, vehicle_t, _ in samples:
        while j < len(sent) and sent[j] < wall:
            j += 1
        if not (j < len(sent) and sent[j] - wall < 0.05):
            continue
        if next_tick is None:
            next_tick = vehicle_t
        if vehicle_t >= next_tick - 1e-6:
            delays.append(1e3 * ((sent[j] - offset) - vehicle_t))
            next_tick += T * (math.floor((vehicle_t - next_tick) / T + 1e-6) + 1)
    if len(delays) < 10:
        raise ValueError(f"{tlog}: {len(delays)} answered samples, too few to time the loop")
    q = statistics.quantiles(delays, n=10)
    return {"median_ms": statistics.median(delays), "p10_ms": q[0], "p90_ms": q[-1], "ticks": len(delays)}


def thrust_lag_ms(tlog: Path, settle_s: float = 15.0) -> dict:
    """When the vehicle's heave answers a command, relative to the command leaving the companion (on the
    vehicle's clock, :func:`_timeline`), from a ``companion run`` tlog with RC override: the heave
    velocity at each LOCAL_POSITION_NED is predicted from the one before through the profile's heave
    dynamics (eq. (3): m_z, W - B, Z_w, Z_w|w|, the RC throttle through its command table), the throttle
    switching ``lag`` after each RC_CHANNELS_OVERRIDE left; the lag with the smallest rms error, on a
    5 ms grid from -50 to 150 ms, after the first ``settle_s`` of commands (the descent from the surface,
    where ArduSub's SITL takes the buoyancy away)."""
    import numpy as np

    from companion.config import load_vehicle, resolve_vehicle
    from companion.link import thrust

    v = load_vehicle(resolve_vehicle(VEHICLE))
    samples, commands, offset = _timeline(tlog)
    forces, n = [], np.zeros(4)
    for _, chans in commands:
        n = thrust.from_rc_channels(chans, n)
        forces.append(float(thrust.denormalise(n, v.thrust_map)[2]))
    tc = np.array([t for t, _ in commands]) - offset
    tv, w = np.array([s[1] for s in samples]), np.array([s[2] for s in samples])
    m_z, wb = v.mass_array[2], v.weight - v.buoyancy
    z_w, z_ww = v.linear_damping_array[2], v.quadratic_damping_array[2]
    pairs = [i for i in range(len(tv) - 1) if tc[0] + settle_s < tv[i] and tv[i + 1] < tc[-1]
             and tv[i + 1] - tv[i] < 0.2]
    curve = {}
    for lag_ms in range(-50, 151, 5):
        switch = tc + lag_ms / 1e3
        err = []
        for i in pairs:
            ww, t, h = w[i], tv[i], 0.0025
            while t < tv[i + 1] - 1e-9:
                k = int(np.searchsorted(switch, t, side="right")) - 1
                dt = min(h, tv[i + 1] - t)
                ww += dt * ((forces[k] if k >= 0 else 0.0) + wb + z_w * ww + z_ww * ww * abs(ww)) / m_z
                t += dt
            err.append(ww - w[i + 1])
        curve[lag_ms] = float(np.sqrt(np.mean(np.square(err))))
    best = min(curve, key=curve.get)
    return {"lag_ms": best, "rms_mm_s": 1e3 * curve[best], "rms_at_minus_20_plus_20_mm_s":
            [1e3 * curve.get(best - 20, math.nan), 1e3 * curve.get(best + 20, math.nan)], "intervals": len(pairs)}


def fly_ours(folder: Path, mission: Path, timeout: float = 600.0, delay_ms: float = 0.0) -> dict:
    """Our SITL with the ardusub-sitl profile, lockstep; ``delay_ms``: each command acts that long after
    the sample it answers (``sitl run --link-latency-ms`` half of it, each way)."""
    from tests.ardusub_rig import free_udp_ports

    folder.mkdir(parents=True, exist_ok=True)
    (port,) = free_udp_ports(1)
    sitl_err = open(folder / "sitl.err", "w")  # noqa: SIM115 - closed below
    sitl = subprocess.Popen([str(BIN / "sitl"), "run", "--vehicle", VEHICLE, "--lockstep", "--mission", str(mission),
                             "--port", str(port), "--link-latency-ms", str(delay_ms / 2.0)],
                            cwd=REPO, stdout=sitl_err, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        time.sleep(1.0)
        with open(folder / "companion.err", "w") as err:
            comp = subprocess.Popen(_companion(folder, f"127.0.0.1:{port}", mission, "--lockstep"), cwd=REPO,
                                    stdout=err, stderr=subprocess.STDOUT, start_new_session=True)
            rc = _wait(comp, timeout)
    finally:
        _wait(sitl, 0.001)  # it serves until stopped
        sitl_err.close()
    out = report(folder, mission)
    out["rc"] = rc
    return out


def fly_ardusub(folder: Path, mission: Path, timeout: float = 900.0) -> dict:
    """ArduSub's SITL behind MAVProxy, real time."""
    from tests.ardusub_rig import ArduSubRig

    folder.mkdir(parents=True, exist_ok=True)
    with ArduSubRig(workdir=folder / "ardusub") as rig:
        host, port = rig.companion_address
        with open(folder / "companion.err", "w") as err:
            comp = subprocess.Popen(_companion(folder, f"{host}:{port}", mission), cwd=REPO, stdout=err,
                                    stderr=subprocess.STDOUT, start_new_session=True)
            rc = _wait(comp, timeout)
        ready_s = rig.ready_s
    out = report(folder, mission)
    out["rc"], out["ardusub_ready_s"] = rc, ready_s
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.ardusub_survey", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--mission", default="survey-rov")
    p.add_argument("--phases", type=int, default=None, help="fly only the first N phases")
    p.add_argument("--only", choices=("ours", "ardusub"), default=None)
    args = p.parse_args(argv)
    mission = cut_mission(args.mission, args.phases, args.out)
    result = {}
    for name, fly in (("ardusub", fly_ardusub), ("ours", fly_ours)):
        if args.only in (None, name):
            t = time.monotonic()
            r = fly(args.out / name, mission)
            r["wall_s"] = time.monotonic() - t
            r.pop("report")
            result[name] = r
            print(name, json.dumps(r), flush=True)
    if "ardusub" in result:  # ours again, with the loop's delay measured in ArduSub's flight
        delay = result["ardusub"]["loop_delay"] = loop_delay_ms(args.out / "ardusub" / "companion.tlog")
        result["ardusub"]["thrust_lag"] = thrust_lag_ms(args.out / "ardusub" / "companion.tlog")
        r = fly_ours(args.out / "ours-delayed", mission, delay_ms=delay["median_ms"])
        r.pop("report")
        result["ours_delayed"] = r
        print("ours with the loop delay", json.dumps(delay), json.dumps(r), flush=True)
    (args.out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
