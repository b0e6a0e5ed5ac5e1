"""Networks trained on an identified vehicle against networks trained on its true parameters (issue 18).

    nice -n 5 python -m companion.bench.identified --out runs/identified

The steps, each skipped where its output is already in ``--out`` (so an interrupted run goes on):

1. ``true.toml``: a vehicle drawn +-30 % around the paper's (``companion.ident.synthetic``, ``--seed``).
2. ``identify.tlog``: the excitation mission (config/missions/identify.toml) flown against the SITL running
   ``true.toml`` over MAVLink/UDP in lockstep, by the paper's NN-1 without dither, as docs/own-vehicle.md
   says to fly it (the companion knows nothing of the drawn vehicle).
3. ``identified.toml``: ``companion identify identify.tlog --vehicle paper`` (START the paper's: its command
   scale is the anchor, which the drawn vehicle shares).
4. ``models-true/``, ``models-identified/``: ``companion train --model nn1,nn2`` for each (the config's
   counts; about 18 min of wall each on this 2-core machine).
5. The paper mission, disturbed, flown in-process against the true vehicle (``--plant vehicle=true.toml``)
   by each network with its own vehicle file as the controller's.

Prints JSON: the identification's relative errors, per model the per-phase max and RMS 3D error [cm] of
both, their ratios (identified / true), violations and completion. The target: within 1.3x.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

MODELS = ("nn1", "nn2")


def fly_identification(vehicle: Path, tlog: Path, max_wall_s: float = 600.0) -> bool:
    """Fly config/missions/identify.toml against the SITL running ``vehicle`` (a vehicle file), over UDP on
    loopback in lockstep, with the paper's NN-1 and full scale and without dither (``run --no-dither``: the
    logged command is the one applied); the companion's tlog goes to ``tlog``. True if the mission completed
    within ``max_wall_s``."""
    import threading

    import numpy as np

    from companion.app.config import GcsConfig
    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.runlog import load_dt_model
    from companion.runtime import Companion, CompanionConfig
    from sitl.scenario import load_scenario
    from sitl.vehicle import SitlOptions, SitlVehicle

    plant, paper = load_vehicle(str(vehicle)), load_vehicle()
    mission = load_mission("identify")
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", paper), paper, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
    start = np.r_[mission.start_position, mission.start_yaw, 0.0, 0.0, 0.0, 0.0]
    sitl = SitlVehicle(plant, load_scenario("nominal"), SitlOptions(bind=("127.0.0.1", 0), lockstep=True,
                                                                    initial=start))
    th = threading.Thread(target=sitl.run, daemon=True)
    th.start()
    try:
        comp = Companion(CompanionConfig(vehicle_address=sitl.ep.address, lockstep=True, dither=False,
                                         gcs=GcsConfig(enabled=False)), ap, paper.full_scale_array, tlog_path=tlog)
        return bool(comp.run(start=True, max_wall_s=max_wall_s))
    finally:
        sitl.stop()
        th.join(timeout=5)


def _identify_flight(vehicle: Path, tlog: Path) -> None:
    part = tlog.with_suffix(".part")  # the tlog only once the flight is whole (a rerun flies it again)
    if not fly_identification(vehicle, part, max_wall_s=1800):
        raise SystemExit("the identification flight did not complete")
    part.replace(tlog)


def _companion(*args: str) -> str:
    r = subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"companion {' '.join(args)}: exit {r.returncode}\n{r.stderr[-2000:]}")
    return r.stdout


def _flight(vehicle: Path, models: Path, model: str, plant: Path, seed: int | None) -> dict[str, Any]:
    args = ["simulate", "--vehicle", str(vehicle), "--models-dir", str(models), "--model", model,
            "--scenario", "disturbed", "--mission", "paper", "--plant", f"vehicle={plant}", "--json"]
    if seed is not None:
        args += ["--seed", str(seed)]
    s = json.loads(_companion(*args))
    return {"completed": s["completed"], "violations": s["violations"],
            "max_3d_cm": [round(100 * p["max_3d_err_m"], 3) for p in s["phases"]],
            "rms_3d_cm": [round(100 * sum(e * e for e in p["rms_err_m"]) ** 0.5, 3) for p in s["phases"]]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.bench.identified", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/identified"))
    p.add_argument("--seed", type=int, default=18, help="the drawn vehicle's seed (default 18: the issue's)")
    p.add_argument("--disturbance-seed", type=int, default=None,
                   help="the flights' disturbance seed (default the scenario's)")
    p.add_argument("--models", default=",".join(MODELS))
    args = p.parse_args(argv)
    import tomllib

    from companion.core.vehicle import VehicleParams
    from companion.ident.estimate import LINEAR_KEYS, MASS_KEYS, QUADRATIC_KEYS
    from companion.ident.synthetic import draw_vehicle

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    true, ident, tlog = out / "true.toml", out / "identified.toml", out / "identify.tlog"
    truth = draw_vehicle(args.seed, true)  # cheap and deterministic: always (re)written
    steps: dict[str, float] = {}
    t0 = time.monotonic()
    if not tlog.exists():
        print("flying the identification mission over UDP ...", file=sys.stderr, flush=True)
        _identify_flight(true, tlog)
    steps["identify_flight_s"] = round(time.monotonic() - t0, 1)
    if not ident.exists():
        _companion("identify", str(tlog), "--out", str(ident), "--vehicle", "paper")
    v = VehicleParams.from_mapping(tomllib.loads(ident.read_text()), str(ident))
    got = dict(zip(MASS_KEYS, v.mass, strict=True))
    got.update(zip(LINEAR_KEYS, v.linear_damping, strict=True))
    got.update(zip(QUADRATIC_KEYS, v.quadratic_damping, strict=True))
    got["w_minus_b"] = v.weight - v.buoyancy
    models = tuple(m for m in args.models.split(",") if m)
    for kind, veh in (("true", true), ("identified", ident)):
        folder = out / f"models-{kind}"
        if not all((folder / f"{m}.json").exists() for m in models):
            print(f"training {','.join(models)} for the {kind} vehicle ...", file=sys.stderr, flush=True)
            t1 = time.monotonic()
            _companion("train", "--vehicle", str(veh), "--model", ",".join(models), "--out", str(folder),
                       "--force", "--quiet")
            steps[f"train_{kind}_s"] = round(time.monotonic() - t1, 1)
    result: dict[str, Any] = {
        "seed": args.seed,
        "identification_relative_error": {k: abs(got[k] / truth[k] - 1.0) for k in got},
        "steps": steps,
    }
    for m in models:
        print(f"flying {m} ...", file=sys.stderr, flush=True)
        runs = {kind: _flight(veh, out / f"models-{kind}", m, true, args.disturbance_seed)
                for kind, veh in (("true", true), ("identified", ident))}
        a, b = runs["identified"], runs["true"]
        result[m] = {**runs,
                     "ratio_max_3d": [round(x / y, 3) for x, y in zip(a["max_3d_cm"], b["max_3d_cm"], strict=True)],
                     "ratio_rms_3d": [round(x / y, 3) for x, y in zip(a["rms_3d_cm"], b["rms_3d_cm"], strict=True)]}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
