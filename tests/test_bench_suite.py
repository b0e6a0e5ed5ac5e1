"""`companion bench suite`: the generalisation targets read off campaign rows (synthetic rows here)."""

from companion.bench.suite import analyse, format_table


def _phase(name, kind, err, tick=1.0, nc=0, ticks=100, it=2.0):
    return {"name": name, "kind": kind, "max_3d_err_m": err, "max_3d_err_whole_m": 2 * err, "ticks": ticks,
            "not_converged": nc, "sqp_iterations_median": it, "tick_ms_median": tick}


def _row(index, mission, phases, scenario="disturbed", seed=7, plant="scenario", faults="none", completed=True,
         velocity=0):
    return {"index": index, "status": "ok", "command": f"companion simulate ... {index}",
            "factors": {"mission": mission, "model": "nn1", "scenario": scenario, "seed": seed, "plant": plant,
                        "faults": faults, "controller": "default"},
            "summary": {"completed": completed, "phases": phases,
                        "violations": {"input": 0, "velocity": velocity, "max_velocity_excess": 0.0}}}


def test_each_target_is_checked_against_the_papers_figures_as_trained():
    paper = [_phase("descent", "trajectory", 0.05), _phase("transit", "setpoint", 0.10),
             _phase("inspection", "trajectory", 0.05)]
    sway = [_phase("descent", "trajectory", 0.2), _phase("transit", "setpoint", 0.3),
            _phase("inspection", "trajectory", 0.1)]
    rows = [
        _row(0, "paper", paper),
        _row(1, "paper", sway, scenario="sway-fault"),
        _row(2, "helix", [_phase("helix", "trajectory", 0.07)]),  # 1.4x: within 1.5x
        _row(3, "dive", [_phase("dive", "setpoint", 0.16), _phase("east", "trajectory", 0.08)],
             plant="damping=0.9"),  # set-point 1.6x, trajectory 1.6x: two misses
        _row(4, "helix", [_phase("helix", "trajectory", 0.19)], scenario="sway-fault"),  # 1.9x of 0.1: within 2x
        _row(5, "survey-ns", [_phase("leg 1", "trajectory", 0.01, tick=1.0), _phase("leg 2", "trajectory", 0.01,
                                                                                     tick=1.3, nc=9)]),
        _row(6, "helix", [_phase("helix", "trajectory", 0.01)], completed=False, velocity=2),
    ]
    res = analyse(rows)
    what = sorted((m["run"], m["what"].split(":")[0]) for m in res["misses"])
    assert what == [(3, "phase dive (setpoint)"), (3, "phase east (trajectory)"), (5, "phase leg 2"),
                    (5, "tick median on the legs heading 180 deg / heading 0 deg"),
                    (6, "mission not completed"), (6, "velocity box exceeded by > 1 % (ticks)")]
    assert res["tick_ratio_south_over_north"]["max"] == 1.3
    helix = [g for g in res["groups"] if g["mission"] == "helix" and g["scenario"] == "disturbed"][0]
    assert abs(helix["worst_trajectory"] - 1.4) < 1e-9
    assert "| helix | nn1 | sway failed | as trained | 1 | 1 | 1.90 |" in format_table(res)
