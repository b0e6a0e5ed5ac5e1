"""The thruster-fault detector's targets (issue 19, docs/controller.md "Thruster faults from the response").

    nice -n 5 .venv/bin/python -m companion.bench.detector --seeds 10 --workers 2 --out runs/detector

Every run is ``companion simulate`` of a mission in-process with no ESC reports (``fault_reports=False``)
and the detector on; beside each fault run, the same run with the controller told the fault at its time
(``fault_reports=True``, no detector), for the ratios. Parts:

- ``sway_failed``: the paper mission, disturbed, the sway thruster failed at 300 s, per model and seed:
  the detection time after the failure, completed, Phase 3's RMS 3D error [m] and its ratio to the told run.
- ``sway_half``: the same with the sway thruster at 50 % from 300 s: the detector's eta at the end and
  over Phase 3 after its first decision, and the tracking ratio to the run told eta = 0.5.
- ``false_alarms``: the paper mission nominal and disturbed per seed, the unseen missions (disturbed,
  seed 7) and plants off the model (damping 0.9 / 1.1, 5 % heavier): any decision is a false alarm.
- ``other_axes``: surge, heave and yaw failed at 300 s: detected when, and what the controller did.

Each finished run is a line of ``runs.jsonl`` in ``--out``; run again with the same ``--out`` to finish
an interrupted set (done runs are skipped). The JSON on stdout is the summary of all of them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

SEEDS = (7, 11, 23, 42, 99, 3, 5, 13, 17, 31)
MODELS = ("nn1", "nn2")
MISSIONS = ("survey-ns", "survey-ew", "survey-ne", "survey-nw", "dive", "helix", "tight-turns", "reverse-transit")
PLANTS = ({"damping": 0.9}, {"damping": 1.1}, {"mass": 1.05, "weight": 1.05})
FAIL_AT_S = 300.0
#: detect: no ESC reports, the detector on; told: the fault reported at its time, no detector (the
#: controller as before); told+detector: reported, and the detector (with its dither) on as well.
VARIANTS = ("detect", "told", "told+detector")


def plan(seeds: tuple[int, ...], models: tuple[str, ...]) -> list[dict[str, Any]]:
    """The runs, each a dict of :func:`one`'s arguments with a unique ``key``."""
    runs: list[dict[str, Any]] = []

    def add(part: str, model: str, scenario: str, mission: str = "paper", seed: int = 7, fault: str | None = None,
            told: str = "detect", plant: dict | None = None) -> None:
        key = f"{part}/{model}/{scenario}/{mission}/{seed}/{fault}/{told}/{plant}"
        runs.append(dict(key=key, part=part, model=model, scenario=scenario, mission=mission, seed=seed,
                         fault=fault, told=told, plant=plant))

    for model in models:
        for seed in seeds:
            for told in VARIANTS:
                add("sway_failed", model, "disturbed", seed=seed, fault=f"Y:failed@{FAIL_AT_S:g}", told=told)
                add("sway_half", model, "disturbed", seed=seed, fault=f"Y:weakened:0.5@{FAIL_AT_S:g}", told=told)
            add("false_alarms", model, "disturbed", seed=seed)
        add("false_alarms", model, "nominal")
        for mission in MISSIONS:
            add("false_alarms", model, "disturbed", mission=mission)
        for plant in PLANTS:
            add("false_alarms", model, "disturbed", plant=plant)
        for axis in "XZN":
            add("other_axes", model, "disturbed", fault=f"{axis}:failed@{FAIL_AT_S:g}")
    first = ("sway_failed", "sway_half", "other_axes", "false_alarms")
    return sorted(runs, key=lambda r: (first.index(r["part"]), r["mission"] != "paper"))


def one(run: dict[str, Any]) -> dict[str, Any]:
    """Fly one run; the row of ``runs.jsonl``."""
    import time

    from companion.sim import parse_fault, simulate
    from sitl.mismatch import PlantSpec

    kw: dict[str, Any] = {}
    if run["fault"]:
        kw["faults"] = (parse_fault(run["fault"]),)
    if run["plant"]:
        kw["plant"] = PlantSpec(**{k: (v,) * 4 if k in ("mass", "damping") else v for k, v in run["plant"].items()})
    t0 = time.perf_counter()
    try:
        s, log = simulate(run["model"], run["scenario"], run["mission"], seed=run["seed"],
                          fault_reports=run["told"] != "detect", detector=run["told"] != "told" or None,
                          max_wall_s=1800.0, **kw)
    except Exception as exc:  # noqa: BLE001 - one run's error is its row, the others go on
        return dict(run, error=repr(exc), completed=False, wall_s=round(time.perf_counter() - t0, 1),
                    p3_rms_3d_m=None, p3_max_3d_m=None)
    phases = s["phases"]
    last = phases[-1] if phases else {}
    rms = last.get("rms_err_m")
    row = dict(run, completed=s["completed"], wall_s=round(time.perf_counter() - t0, 1),
               p3_rms_3d_m=None if not rms else math.sqrt(sum(v * v for v in rms)),
               p3_max_3d_m=last.get("max_3d_err_m"), tick_ms_median=s["tick_ms"]["median"])
    faults = s.get("thruster_faults")
    if faults is not None:
        row["decisions"] = faults["decisions"]
        row["fail_safe"] = faults["fail_safe"]
        row["eta_end"] = faults["eta"]
    return row


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The targets from the rows (one per run)."""
    by = {r["key"]: r for r in rows}

    def told_of(r: dict[str, Any], variant: str = "told") -> dict[str, Any] | None:
        return by.get(r["key"].replace("/detect/", f"/{variant}/"))

    def ratio(r: dict[str, Any], t: dict[str, Any] | None) -> float | None:
        if t is None or not r["p3_rms_3d_m"] or not t["p3_rms_3d_m"]:
            return None
        return round(r["p3_rms_3d_m"] / t["p3_rms_3d_m"], 3)

    out: dict[str, Any] = {}
    fail = []
    for r in rows:
        if r["part"] != "sway_failed" or r["told"] != "detect":
            continue
        first = next((d for d in r.get("decisions", []) if d["axis"] == "Y" and d["state"] == "failed"), None)
        t, td = told_of(r), told_of(r, "told+detector")
        fail.append(dict(model=r["model"], seed=r["seed"], completed=r["completed"],
                         detected_after_s=None if first is None else round(first["t"] - FAIL_AT_S, 2),
                         p3_rms_3d_m=r["p3_rms_3d_m"], told_p3_rms_3d_m=t and t["p3_rms_3d_m"],
                         ratio_to_told=ratio(r, t), ratio_to_told_with_detector=ratio(r, td)))
    out["sway_failed"] = fail
    half = []
    for r in rows:
        if r["part"] != "sway_half" or r["told"] != "detect":
            continue
        ys = [d for d in r.get("decisions", []) if d["axis"] == "Y"]
        etas = [d["eta"] for d in ys if d["state"] == "degraded"]
        t, td = told_of(r), told_of(r, "told+detector")
        half.append(dict(model=r["model"], seed=r["seed"], completed=r["completed"],
                         first_after_s=None if not ys else round(ys[0]["t"] - FAIL_AT_S, 2),
                         states=sorted({d["state"] for d in ys}), eta_decided=etas, eta_end=r.get("eta_end"),
                         p3_rms_3d_m=r["p3_rms_3d_m"], told_p3_rms_3d_m=t and t["p3_rms_3d_m"],
                         ratio_to_told=ratio(r, t), ratio_to_told_with_detector=ratio(r, td)))
    out["sway_half"] = half
    fa = [r for r in rows if r["part"] == "false_alarms"]
    out["false_alarms"] = dict(runs=len(fa), with_decisions=sum(1 for r in fa if r.get("decisions")),
                               not_completed=sum(1 for r in fa if not r["completed"]),
                               alarms=[dict(key=r["key"], decisions=r["decisions"]) for r in fa if r.get("decisions")])
    out["errors"] = [dict(key=r["key"], error=r["error"]) for r in rows if r.get("error")]
    out["other_axes"] = [dict(model=r["model"], fault=r["fault"], completed=r["completed"],
                              decisions=r.get("decisions"), fail_safe=r.get("fail_safe"))
                         for r in rows if r["part"] == "other_axes"]
    return out


def cost(models: tuple[str, ...] = MODELS, repeat: int = 3, phases: int = 1) -> dict[str, Any]:
    """The detector's cost per tick: the paper mission's first ``phases`` (disturbed, no fault) flown
    with and without it, alternating, ``repeat`` times each. Two measures, in ms:

    - wall: the median of each flight's median tick (the autopilot's whole tick: the detector's
      update is inside it), and the detector's own update (its median and minimum over the ticks that
      fitted);
    - CPU (``time.thread_time``, which a busy machine's other processes do not inflate): the
      autopilot's tick and the detector's work (its update and its dither) summed over each flight and
      divided by its ticks, so that every tick counts, the ones with the long fit or the window's
      shift included; the share is the detector's against the tick's without it (the median flight)."""
    import statistics
    import time

    from companion.core import autopilot as core_autopilot
    from companion.core import faults as core_faults
    from companion.sim import simulate

    out: dict[str, Any] = {}
    for model in models:
        with_d, without, upd = [], [], []
        cpu_tick = {False: [], True: []}
        cpu_det: list[float] = []
        orig = core_faults.ThrusterFaultDetector.update
        orig_dither = core_faults.ThrusterFaultDetector.dither
        orig_tick = core_autopilot.Autopilot.tick
        acc = {"tick": 0.0, "ticks": 0, "det": 0.0}

        def timed(self, *a, _orig=orig, _upd=upd, acc=acc, **k):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            r = _orig(self, *a, **k)
            t1 = time.perf_counter()
            acc["det"] += time.thread_time() - c0
            if a[1] is not None and self._n >= self.settings.min_samples:  # a tick that fitted
                _upd.append(1e3 * (t1 - t0))
            return r

        def timed_dither(self, *a, _orig=orig_dither, acc=acc, **k):
            c0 = time.thread_time()
            r = _orig(self, *a, **k)
            acc["det"] += time.thread_time() - c0
            return r

        def timed_tick(self, *a, _orig=orig_tick, acc=acc, **k):
            c0 = time.thread_time()
            r = _orig(self, *a, **k)
            acc["tick"] += time.thread_time() - c0
            acc["ticks"] += 1
            return r

        for _ in range(repeat):
            for det in (False, True):
                acc.update(tick=0.0, ticks=0, det=0.0)
                core_faults.ThrusterFaultDetector.update = timed if det else orig
                core_faults.ThrusterFaultDetector.dither = timed_dither if det else orig_dither
                core_autopilot.Autopilot.tick = timed_tick
                try:
                    s, _ = simulate(model, "disturbed", "paper", phases=phases, fault_reports=False,
                                    detector=det or None)
                finally:
                    core_faults.ThrusterFaultDetector.update = orig
                    core_faults.ThrusterFaultDetector.dither = orig_dither
                    core_autopilot.Autopilot.tick = orig_tick
                (with_d if det else without).append(s["tick_ms"]["median"])
                n = max(acc["ticks"], 1)
                cpu_tick[det].append(1e3 * acc["tick"] / n)
                if det:
                    cpu_det.append(1e3 * acc["det"] / n)
        a, b = statistics.median(with_d), statistics.median(without)
        tick_cpu = statistics.median(cpu_tick[False])
        out[model] = dict(tick_ms_with=round(a, 3), tick_ms_without=round(b, 3),
                          detector_update_ms=round(statistics.median(upd), 4),
                          update_share_of_tick=round(statistics.median(upd) / b, 4),
                          # At best (the machine's load inflates the medians): the fastest update against
                          # the fastest flight's median tick without the detector.
                          detector_update_ms_min=round(min(upd), 4),
                          update_share_of_tick_min=round(min(upd) / min(without), 4),
                          cpu_tick_ms_per_tick_without=round(tick_cpu, 4),
                          cpu_tick_ms_per_tick_with=round(statistics.median(cpu_tick[True]), 4),
                          cpu_detector_ms_per_tick=round(statistics.median(cpu_det), 4),
                          cpu_share_of_tick=round(statistics.median(cpu_det) / tick_cpu, 4),
                          flights=repeat, tick_ms_with_all=with_d, tick_ms_without_all=without,
                          cpu_detector_ms_per_tick_all=[round(x, 4) for x in cpu_det])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m companion.bench.detector", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10, help="how many of the ten seeds (default all)")
    p.add_argument("--models", default="nn1,nn2")
    p.add_argument("--parts", default="sway_failed,sway_half,false_alarms,other_axes")
    p.add_argument("--keys", default="", help="only the runs whose key contains one of these (comma-separated)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("runs/detector"))
    p.add_argument("--cost", action="store_true", help="only the detector's cost per tick (JSON), then exit")
    p.add_argument("--repeat", type=int, default=3,
                   help="--cost: flights with and without the detector, each (default 3; the CPU share moves by "
                        "about 0.5 %% between sets of 3 on a busy machine)")
    args = p.parse_args(argv)
    if args.cost:
        if args.repeat < 1:
            p.error("--repeat must be >= 1")
        print(json.dumps(cost(tuple(args.models.split(",")), repeat=args.repeat), indent=1))
        return 0
    if not 1 <= args.seeds <= len(SEEDS):
        p.error(f"--seeds must be in 1..{len(SEEDS)}")
    parts = set(args.parts.split(","))
    runs = [r for r in plan(SEEDS[:args.seeds], tuple(args.models.split(","))) if r["part"] in parts]
    if args.keys:
        runs = [r for r in runs if any(k in r["key"] for k in args.keys.split(","))]
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "runs.jsonl"
    rows = [json.loads(line) for line in store.read_text().splitlines() if line.strip()] if store.exists() else []
    done = {r["key"] for r in rows}
    todo = [r for r in runs if r["key"] not in done]
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool, store.open("a") as fh:
        futures = [pool.submit(one, r) for r in todo]  # in plan order: the targets' runs first
        for i, fut in enumerate(as_completed(futures), 1):
            row = fut.result()
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            rows.append(row)
            print(f"[{i}/{len(todo)}] {row['key']} {row['wall_s']} s", file=sys.stderr)
    keys = {r["key"] for r in runs}
    print(json.dumps(summarize([r for r in rows if r["key"] in keys]), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
