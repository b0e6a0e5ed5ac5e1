"""``companion bench mpc``: the controller's speed in a real closed loop, per model, horizon and QP backend.

Each run flies the paper's Phase 1 (descent), Phase 2 (transit) and the first ``phase3_s`` seconds of
Phase 3 (inspection orbit) in-process against the SITL plant with the disturbance of §4.3.2, and reports
the tick time (median, p95, p99, max), its split (linearise, QP build, QP solve, rollout), the SQP
iterations and the tracking errors (Phase 1, and Phase 3 after 20 s), as ``companion simulate`` measures
them. Times are wall clock on this machine: read them beside each other, not as absolutes.
"""

from __future__ import annotations

import platform
import time
from dataclasses import replace
from typing import Any

import numpy as np

from companion.config import load_mission
from companion.core.mission import Mission
from companion.core.qp import available_backends
from companion.sim import simulate

HORIZONS = (10, 20, 40, 80, 160)


def bench_mission(phase3_s: float) -> Mission:
    mis = load_mission("paper")
    phases = list(mis.phases)
    phases[2] = replace(phases[2], duration_s=min(phases[2].duration_s, phase3_s))
    return Mission(f"paper-bench-{phase3_s:g}", tuple(phases), mis.start_position, mis.start_yaw, mis.hold_s)


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"median": 0.0, "p95": 0.0, "p99": 0.0, "max": 0.0}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def run_one(model: str, horizon: int, backend: str, mission: Mission, scenario: str = "disturbed") -> dict[str, Any]:
    split = {"linearize_ms": [], "build_qp_ms": [], "qp_ms": [], "rollout_ms": []}

    def on_tick(out) -> None:
        if out.result is not None:
            for k in split:
                split[k].append(getattr(out.result.timings, k))

    wall0 = time.perf_counter()
    summary, _ = simulate(model, scenario, mission, horizon=horizon, qp_backend=backend, on_tick=on_tick)
    phases = summary["phases"]
    return {
        "model": model,
        "N": horizon,
        "backend": backend,
        "formulation": "condensed",
        "completed": summary["completed"],
        "ticks": len(split["qp_ms"]),
        "tick_ms": summary["tick_ms"],
        **{k: float(np.median(v)) if v else 0.0 for k, v in split.items()},
        "sqp_iterations": summary["sqp_iterations"],
        "max_abs_err_m": {"phase1": phases[0]["max_abs_err_m"],
                          "phase3": phases[2]["max_abs_err_m"] if len(phases) > 2 else None},
        "violations": summary["violations"],
        "wall_s": time.perf_counter() - wall0,
    }


def run(models=("nn1", "nn2"), horizons=HORIZONS, backends=None, phase3_s: float = 120.0,
        scenario: str = "disturbed", progress=None) -> dict[str, Any]:
    backends = tuple(backends or available_backends())
    mission = bench_mission(phase3_s)
    runs = []
    for model in models:
        for N in horizons:
            for backend in backends:
                if progress:
                    progress(f"{model} N={N} {backend}")
                runs.append(run_one(model, N, backend, mission, scenario))
    best: dict[str, Any] = {}
    for r in runs:
        key = f"{r['model']}/N{r['N']}"
        if key not in best or r["tick_ms"]["median"] < best[key]["tick_ms"]["median"]:
            best[key] = r
    return {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "scenario": scenario,
        "mission": {"phases": ["descent", "transit", f"inspection (first {phase3_s:g} s)"]},
        "runs": runs,
        "fastest": {k: {"backend": v["backend"], "tick_ms_median": v["tick_ms"]["median"]} for k, v in best.items()},
    }


def format_table(res: dict[str, Any]) -> str:
    lines = [f"{'model':<6}{'N':>5} {'backend':<10}{'median':>8}{'p95':>8}{'p99':>8}{'max':>8} {'lin':>6}{'build':>6}"
             f"{'qp':>6}{'roll':>6} {'it':>3} {'P1 max|e| cm':>16} {'P3 max|e| cm':>16}"]
    for r in res["runs"]:
        t = r["tick_ms"]
        e1 = "/".join(f"{100 * e:.1f}" for e in r["max_abs_err_m"]["phase1"])
        p3 = r["max_abs_err_m"]["phase3"]
        e3 = "/".join(f"{100 * e:.1f}" for e in p3) if p3 and p3[0] is not None else "-"
        lines.append(f"{r['model']:<6}{r['N']:>5} {r['backend']:<10}{t['median']:8.2f}{t['p95']:8.2f}{t['p99']:8.2f}"
                     f"{t['max']:8.2f} {r['linearize_ms']:6.2f}{r['build_qp_ms']:6.2f}{r['qp_ms']:6.2f}"
                     f"{r['rollout_ms']:6.2f} {r['sqp_iterations']['median']:3.0f} {e1:>16} {e3:>16}")
    return "\n".join(lines)
