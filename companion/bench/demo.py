"""``companion demo``: the SITL and the companion as two processes over UDP, flying a mission."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

from companion.process import merge_truth, python_module, read_log, start_sitl, stop_process
from companion.runlog import summarize


def run_demo(model: str = "nn1", scenario: str = "disturbed", mission: str = "paper", out_dir: str = "runs/demo",
             transport: str = "rc_override", plots: bool = True, quiet: bool = False,
             timeout_s: float = 7200.0, speedup: float | None = None, vehicle: str | Path | None = None,
             controller_file: str | Path | None = None, models_dir: str | Path | None = None,
             allow_model_mismatch: bool = False) -> dict[str, Any]:
    """SITL and companion as two processes over UDP; returns the ``simulate`` summary.

    ``vehicle`` (file or name), ``controller_file``, ``models_dir``, ``allow_model_mismatch``: the
    companion's, as for ``companion run``; the SITL flies the same vehicle file (its plant, unless the
    scenario's [plant] makes another).

    In lockstep by default; with ``speedup`` the SITL runs on the wall clock times ``speedup`` and the
    companion ticks with its deadline, as on a vehicle.
    """
    from companion.config import load_mission
    from companion.vehicle_setup import load_setup
    from sitl.scenario import load_scenario

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # Names and files alike (a scenario or model given as a file path: its stem, not its folders).
    tag = f"{Path(model).stem}-{Path(scenario).stem}-udp" + ("" if speedup is None else f"-x{speedup:g}")
    clock = ["--lockstep"] if speedup is None else ["--speedup", str(speedup)]
    sitl_log, comp_log, comp_summary = out / f"{tag}-sitl.csv", out / f"{tag}.csv", out / f"{tag}-companion.json"
    scen = load_scenario(scenario)
    setup = load_setup(vehicle, controller_file, models_dir, allow_model_mismatch)
    params = setup.params
    mis = load_mission(mission)
    T = setup.load_model(model, note=lambda text: None)[0].T  # refused here, before anything starts; the
    # companion says the note itself
    files = ["--vehicle", str(setup.vehicle_path)]
    if setup.controller_path is not None:
        files += ["--controller", str(setup.controller_path)]
    if setup.models_dir is not None:
        files += ["--models-dir", str(setup.models_dir)]
    if allow_model_mismatch:
        files.append("--allow-model-mismatch")
    wall0 = time.monotonic()
    sitl = comp = None
    try:
        sitl, (host, port) = start_sitl(["--scenario", scenario, "--mission", mission, *clock,
                                         "--log", str(sitl_log), "--vehicle", str(setup.vehicle_path)])
        cmd = python_module() + ["companion.cli", "run", "--connect", f"{host}:{port}", *files, "--model", model,
                           "--mission", mission, "--start", "--transport", transport,
                           "--log", str(comp_log), "--summary", str(comp_summary),
                           "--tlog", str(out / f"{tag}.tlog"), "--state-dir", str(out / "state")]
        if speedup is None:
            cmd.append("--lockstep")
        if quiet:
            cmd.append("--quiet")
        comp = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=None, start_new_session=True)
        comp.wait(timeout=timeout_s)
    finally:
        stop_process(comp)
        stop_process(sitl)
    wall = time.monotonic() - wall0
    if not comp_summary.exists():
        raise RuntimeError(f"the companion wrote no summary (exit {comp.returncode if comp else None})")
    csum = json.loads(comp_summary.read_text())
    log = merge_truth(read_log(comp_log), sitl_log, T)
    summary = summarize(log, mis, params, model, scen.name, csum["completed"], csum["qp_solver"], T)
    summary.update(horizon=csum.get("horizon"), transport="udp", output=transport, lockstep=speedup is None,
                   speedup=speedup, wall_s=wall,
                   realtime_factor=summary["sim_time_s"] / wall if wall > 0 else None,
                   counters=csum.get("counters"), events=csum.get("events"),
                   **{k: csum[k] for k in ("vehicle", "controller_file", "models_dir", "model_notes",
                                           "allow_model_mismatch") if k in csum})
    if plots:
        from companion.plots import plot_run
        from companion.runlog import write_log

        write_log(comp_log, log)  # with the truth merged in
        plot_run(log, summary, params, out, tag=tag)
    return summary
