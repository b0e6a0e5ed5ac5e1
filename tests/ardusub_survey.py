"""The companion flying a survey with the ardusub-sitl profile, against ArduSub's own SITL and against ours
(a test helper, and the measurement behind docs/own-vehicle.md's "ArduSub's SITL vehicle" table).

Both flights are the same command, ``companion run --vehicle ardusub-sitl --models-dir
config/models/ardusub-sitl --controller config/controller-ardusub-sitl.toml --model nn1 --mission M
--start`` as a process:

- against ArduSub's SITL behind MAVProxy (:class:`tests.ardusub_rig.ArduSubRig`: ArduSub at speedup 1,
  the companion on router 1, in real time; RC override as ArduSub's MAV_GCS_SYSID, as at the default
  configuration);
- against ``sitl run --vehicle ardusub-sitl --lockstep --mission M`` with ``--lockstep`` on the companion
  (our SITL with that profile, whose decoder is the same mixer and thruster model).

Each run's tlog is summarised by ``companion report --vehicle ardusub-sitl --mission M --json``; the
figures compared are per phase the max 3D error, the ticks over the velocity box (the report's
``violations.velocity``) and whether the mission completed.

Run it by hand (one ArduSub flight at a time: two cores)::

    nice -n 5 .venv/bin/python -m tests.ardusub_survey --out /tmp/survey [--mission survey-rov] [--phases N]
"""

from __future__ import annotations

import argparse
import json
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


def fly_ours(folder: Path, mission: Path, timeout: float = 600.0) -> dict:
    """Our SITL with the ardusub-sitl profile, lockstep."""
    from tests.ardusub_rig import free_udp_ports

    folder.mkdir(parents=True, exist_ok=True)
    (port,) = free_udp_ports(1)
    sitl_err = open(folder / "sitl.err", "w")  # noqa: SIM115 - closed below
    sitl = subprocess.Popen([str(BIN / "sitl"), "run", "--vehicle", VEHICLE, "--lockstep", "--mission", str(mission),
                             "--port", str(port)], cwd=REPO, stdout=sitl_err, stderr=subprocess.STDOUT,
                            start_new_session=True)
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
    for name, fly in (("ours", fly_ours), ("ardusub", fly_ardusub)):
        if args.only in (None, name):
            t = time.monotonic()
            r = fly(args.out / name, mission)
            r["wall_s"] = time.monotonic() - t
            r.pop("report")
            result[name] = r
            print(name, json.dumps(r), flush=True)
    (args.out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
