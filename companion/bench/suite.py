"""``companion bench suite DIR``: the generalisation targets, read off a campaign's results.

The campaign (config/campaigns/robustness.toml) flies the paper mission beside the suite of missions
nobody tuned for; this checks each run against the paper mission's figures of the same model,
scenario and seed on the model's own vehicle (the figures "as trained"):

- every run completes, with no input violation and the plant within 1 % of the speed box;
- every phase: ticks not converged <= 5 %, SQP iterations median <= 3; on the survey legs heading
  about 180 deg the tick median within 1.2x of the legs heading about 0 deg of the same run (fully
  actuated runs: with the sway thruster failing at 300 s the legs differ by that);
- fully actuated: every trajectory phase within 1.5x of the paper's inspection figure, every set-point
  phase within 1.5x of its transit figure (plants that are not the model included, against the figures
  as trained);
- sway thruster failed: every trajectory phase within 2x of the paper's sway-fault inspection figure
  (of the same seed; calm runs with the fault against the median over the seeds).

Each figure is a phase's max 3D error after its first 20 s (``max_3d_err_m``); the whole-phase figure
(``max_3d_err_whole_m``) is reported beside it.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

MODEL_PLANT = "scenario"  # the campaign's label of the plant as the scenario has it (the model's vehicle)
NOT_CONVERGED_SHARE = 0.05
SQP_MEDIAN = 3.0
TICK_RATIO = 1.2
ACTUATED_FACTOR = 1.5
SWAY_FACTOR = 2.0


def _sway_failed(f: dict[str, Any]) -> bool:
    return f.get("scenario") == "sway-fault" or "Y:failed" in str(f.get("faults"))


def _legs(summary: dict[str, Any], mission: str) -> tuple[list[dict], list[dict]]:
    """(legs heading about 0 deg, legs heading about 180 deg) of a north-south survey."""
    if mission != "survey-ns":
        return [], []
    legs = [p for p in summary["phases"] if p["name"].startswith("leg ")]
    north = [p for p in legs if int(p["name"].split()[1]) % 2 == 1]
    south = [p for p in legs if int(p["name"].split()[1]) % 2 == 0]
    return north, south


def _median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def analyse(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The targets over the rows of a campaign (``companion.campaign.store.read_rows``)."""
    ok = [r for r in rows if r.get("status") == "ok" and r.get("summary")]
    failed = [r for r in rows if r not in ok]
    # The paper mission's figures as trained, by (model, scenario, seed, sway failed).
    ref: dict[tuple, dict[str, float]] = {}
    for r in ok:
        f = r["factors"]
        if f["mission"] == "paper" and f.get("plant") == MODEL_PLANT and f.get("controller", "default") == "default" \
                and (f.get("faults") in ("none", None) or f.get("scenario") == "sway-fault"):
            phases = {p["name"]: p["max_3d_err_m"] for p in r["summary"]["phases"]}
            ref[(f["model"], f["scenario"], f.get("seed"))] = phases
    misses: list[dict[str, Any]] = []
    groups: dict[tuple, dict[str, Any]] = defaultdict(lambda: {"runs": 0, "completed": 0, "worst_trajectory": None,
                                                              "worst_setpoint": None, "worst_whole": 0.0,
                                                              "not_converged_share": 0.0, "sqp_median": 0.0})
    tick_ratios: list[float] = []

    def miss(r, what, value, limit):
        misses.append({"run": r["index"], "factors": r["factors"], "what": what, "value": value, "limit": limit,
                       "command": r.get("command")})

    for r in ok:
        f, s = r["factors"], r["summary"]
        sway = _sway_failed(f)
        scen = f["scenario"] if not sway else "sway-fault"
        g = groups[(f["mission"], f["model"], "sway failed" if sway else f["scenario"], f.get("plant"))]
        g["runs"] += 1
        g["completed"] += bool(s["completed"])
        if not s["completed"]:
            miss(r, "mission not completed", False, True)
        v = s["violations"]
        if v["input"] > 0:
            miss(r, "input violations (ticks)", v["input"], 0)
        if v["velocity"] > 0:
            miss(r, "velocity box exceeded by > 1 % (ticks)", v["velocity"], 0)
        paper = ref.get((f["model"], scen, f.get("seed") if scen != "nominal" else None))
        if paper is None and sway:  # calm with the sway fault: the sway-fault runs' figures, their median
            others = [v for (m, sc, _), v in ref.items() if m == f["model"] and sc == "sway-fault"]
            if others:
                paper = {k: _median([o[k] for o in others if o.get(k) is not None]) for k in others[0]}
        for p in s["phases"]:
            share = p["not_converged"] / max(p["ticks"], 1)
            g["not_converged_share"] = max(g["not_converged_share"], share)
            g["sqp_median"] = max(g["sqp_median"], p["sqp_iterations_median"])
            g["worst_whole"] = max(g["worst_whole"], p["max_3d_err_whole_m"])
            if share > NOT_CONVERGED_SHARE and p["ticks"] >= 20:
                miss(r, f"phase {p['name']}: share of ticks not converged", share, NOT_CONVERGED_SHARE)
            if p["sqp_iterations_median"] > SQP_MEDIAN:
                miss(r, f"phase {p['name']}: SQP iterations median", p["sqp_iterations_median"], SQP_MEDIAN)
            e = p["max_3d_err_m"]
            if e is None or paper is None or f["mission"] == "paper":  # the paper's own are the references
                continue
            kind = "trajectory" if p["kind"] == "trajectory" else "setpoint"
            base = paper.get("inspection") if kind == "trajectory" else paper.get("transit")
            if base is None:
                continue
            factor = SWAY_FACTOR if sway else ACTUATED_FACTOR
            ratio = e / base
            key = "worst_trajectory" if kind == "trajectory" else "worst_setpoint"
            g[key] = ratio if g[key] is None else max(g[key], ratio)
            if (kind == "trajectory" or not sway) and ratio > factor:
                miss(r, f"phase {p['name']} ({kind}): max 3D error / the paper's "
                        f"{'inspection' if kind == 'trajectory' else 'transit'}", ratio, factor)
        north, south = _legs(s, f["mission"])
        if north and south and not sway:  # the heading's cost; with a fault at 300 s the legs differ by it
            ratio = _median([p["tick_ms_median"] for p in south]) / _median([p["tick_ms_median"] for p in north])
            tick_ratios.append(ratio)
            if ratio > TICK_RATIO:
                miss(r, "tick median on the legs heading 180 deg / heading 0 deg", ratio, TICK_RATIO)
    table = []
    for (mission, model, scen, plant), g in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        table.append({"mission": mission, "model": model, "scenario": scen, "plant": plant, **g})
    return {
        "runs": len(rows), "ran": len(ok), "failed": len(failed),
        "references": {f"{k[0]}/{k[1]}/{k[2]}": v for k, v in sorted(ref.items(), key=lambda kv: str(kv[0]))},
        "tick_ratio_south_over_north": {"median": _median(tick_ratios), "max": max(tick_ratios)} if tick_ratios
        else None,
        "groups": table,
        "misses": misses,
    }


def run(out: str | Path) -> dict[str, Any]:
    from companion.campaign.store import read_rows

    rows = list(read_rows(out))
    if not rows:
        raise ValueError(f"{out}: no campaign rows (runs.jsonl) there")
    return analyse(rows)


def format_table(res: dict[str, Any]) -> str:
    """Markdown: one line per mission x model x scenario x plant, then the misses."""
    def cm(v):
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"

    lines = [f"{res['ran']} runs ran of {res['runs']} ({res['failed']} failed or timed out)", "",
             "| mission | model | scenario | plant | runs | completed | worst trajectory / ref | "
             "worst set-point / ref | worst whole-phase [cm] | not converged (max share) | SQP median (max) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for g in res["groups"]:
        plant = "as trained" if g["plant"] == MODEL_PLANT else g["plant"]
        lines.append(f"| {g['mission']} | {g['model']} | {g['scenario']} | {plant} | {g['runs']} | {g['completed']} | "
                     f"{cm(g['worst_trajectory'])} | {cm(g['worst_setpoint'])} | {100 * g['worst_whole']:.1f} | "
                     f"{100 * g['not_converged_share']:.1f} % | {g['sqp_median']:.0f} |")
    tr = res.get("tick_ratio_south_over_north")
    if tr:
        lines += ["", f"Tick median on the survey legs heading 180 deg over those heading 0 deg (same run): "
                      f"median {tr['median']:.2f}, max {tr['max']:.2f}."]
    lines += ["", f"Targets missed: {len(res['misses'])}"]
    for m in res["misses"][:40]:
        val = m["value"] if isinstance(m["value"], bool) else f"{m['value']:.3g}"
        lines.append(f"- run {m['run']} ({', '.join(f'{k}={v}' for k, v in m['factors'].items() if v is not None)}): "
                     f"{m['what']} = {val} (target {m['limit']}); `{m['command']}`")
    return "\n".join(lines)
