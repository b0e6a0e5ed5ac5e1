"""The supervisor as a table: events in, actions out, no sockets, no threads (issue 16)."""

from __future__ import annotations

import pytest

from companion.app.ground import MODE_NAMES
from companion.app.supervisor import (
    FALLBACK,
    IDLE,
    NEUTRAL,
    SOLVE,
    Count,
    Disarmed,
    EndRun,
    NoState,
    Restarted,
    ResumeNeutral,
    SetMode,
    Solved,
    StateBack,
    Supervisor,
    SwapBackend,
    Text,
)
from companion.protocol.enums import MavResult, Mode


def kinds(actions):
    return [type(a).__name__ for a in actions]


@pytest.mark.parametrize("events, expect, after", [
    # failsafe: entered once, cleared once, with a neutral resume
    ([NoState("no state for 1 s")], [["Count", "Text"]], dict(failsafe="no state for 1 s")),
    ([NoState("a"), NoState("b")], [["Count", "Text"], []], dict(failsafe="a")),
    ([NoState("a"), StateBack()], [["Count", "Text"], ["Text", "ResumeNeutral"]], dict(failsafe=None)),
    ([StateBack()], [[]], dict(failsafe=None)),
    # solver health: a swap at the 3rd bad tick (once), safe mode at the 6th, recovery on a good one
    ([Solved(False, "daqp", ("quadprog",))] * 2, [["Count"]] * 2, dict(bad_ticks=2, safe_mode=None)),
    ([Solved(False, "daqp", ("quadprog",))] * 3, [["Count"], ["Count"], ["Count", "SwapBackend", "Text"]],
     dict(backend_swapped=True)),
    ([Solved(False, "daqp", ())] * 3, [["Count"]] * 3, dict(backend_swapped=False)),  # nothing to swap to
    ([Solved(False, "quadprog", ("quadprog",))] * 3, [["Count"]] * 3, dict(backend_swapped=False)),
    ([Solved(False, "daqp", ("quadprog",))] * 6 + [Solved(True, "quadprog")],
     [["Count"], ["Count"], ["Count", "SwapBackend", "Text"], ["Count"], ["Count"],
      ["Count", "Count", "Text"], ["Text"]], dict(safe_mode=None, bad_ticks=0)),
    ([Solved(False, "daqp", ("quadprog",))] * 7, [["Count"], ["Count"], ["Count", "SwapBackend", "Text"],
                                                  ["Count"], ["Count"], ["Count", "Count", "Text"], ["Count"]],
     dict(safe_mode="6 ticks without a usable solve")),
    ([Solved(True, "daqp")], [[]], dict(bad_ticks=0)),
    # a run that is not --start does not end on a disarm or a restart
    ([Disarmed("the ground station")], [[]], dict(ended=None)),
    ([Restarted(50.0, 0.2)], [["Text", "SetMode"]], dict(ended=None)),
])
def test_the_table(events, expect, after):
    sup = Supervisor()
    got = [kinds(sup.step(e)) for e in events]
    assert got == expect
    for key, value in after.items():
        assert getattr(sup, key) == value, key


def test_the_actions_carry_what_the_loop_needs():
    sup = Supervisor()
    acts = sup.step(NoState("state not finite"))
    assert Count("failsafe_events") in acts
    assert any(isinstance(a, Text) and "failsafe: state not finite" in a.text for a in acts)
    assert ResumeNeutral() in sup.step(StateBack())
    for _ in range(2):
        sup.step(Solved(False, "daqp", ("daqp", "quadprog", "piqp")))
    acts = sup.step(Solved(False, "daqp", ("daqp", "quadprog", "piqp")))
    assert SwapBackend("quadprog") in acts  # the first alternative that is not the current one
    assert SetMode(Mode.MANUAL) in Supervisor().step(Restarted(50.0, 0.2))


def test_a_start_run_ends_once_with_its_reason():
    sup = Supervisor(start_run=True)
    acts = sup.step(Disarmed("the ground station"))
    assert acts == [EndRun("disarmed by the ground station: the mission cannot complete")]
    assert not any(isinstance(a, EndRun) for a in sup.step(Restarted(10.0, 0.1)))  # ended already: no second
    sup = Supervisor(start_run=True)
    acts = sup.step(Restarted(10.0, 0.1))
    assert isinstance(acts[-1], EndRun) and "restarted" in acts[-1].reason
    sup = Supervisor(start_run=True)
    assert "disarmed itself" in sup.step(Disarmed("itself"))[0].reason


@pytest.mark.parametrize("active, running, safe, ticks, plan", [
    (False, False, False, 0, IDLE),
    (False, True, True, 0, IDLE),
    (True, True, False, 0, FALLBACK),
    (True, True, True, 3, FALLBACK),
    (True, False, False, 7, SOLVE),
    (True, False, True, 7, NEUTRAL),
    (True, False, True, 10, SOLVE),  # every safe_retry-th tick a solve is tried
])
def test_what_a_tick_does(active, running, safe, ticks, plan):
    sup = Supervisor()
    if safe:
        for _ in range(sup.safe_after):
            sup.step(Solved(False, "daqp"))
        assert sup.safe_mode is not None
    assert sup.plan_tick(active, running, ticks) == plan


@pytest.mark.parametrize("mode, auto_why, result", [
    (Mode.AUTO, None, MavResult.ACCEPTED),
    (Mode.AUTO, "no mission: upload one", MavResult.DENIED),
    (Mode.GUIDED, "no mission", MavResult.ACCEPTED),  # only AUTO needs a mission
    (Mode.MANUAL, None, MavResult.ACCEPTED),
    (5, None, MavResult.FAILED),
    (0, None, MavResult.FAILED),
])
def test_mode_requests(mode, auto_why, result):
    got, why = Supervisor.mode_request(int(mode), MODE_NAMES, auto_why)
    assert got == result
    assert (why == "") == (result == MavResult.ACCEPTED)


def test_mission_start_needs_an_armed_vehicle_and_a_mission():
    assert Supervisor.mission_start(False)[0] == MavResult.DENIED
    assert Supervisor.mission_start(True, "no mission")[0] == MavResult.DENIED
    assert Supervisor.mission_start(True) == (MavResult.ACCEPTED, "")


def test_simulate_goes_through_the_same_supervisor(tmp_path, monkeypatch):
    """In-process, a backend that raises and then answers garbage: the shifted plan goes out, the
    backend is swapped, safe mode comes and goes, and the run still completes (issue 16: failsafes and
    fallbacks run in ``simulate`` too, not only in ``companion run``)."""
    import daqp
    import numpy as np
    import qpsolvers

    from companion.config import load_mission
    from companion.sim import simulate
    from tests.test_companion_sitl import mission_file

    fault = {"kind": None}
    ticks = {"n": 0}
    real_daqp, real_qpsolvers = daqp.solve, qpsolvers.solve_qp

    def faulty_daqp(H, f, *args, **kwargs):
        if fault["kind"] == "raise":
            raise RuntimeError("backend exploded")
        if fault["kind"] == "garbage":
            return np.full(len(f), 1e30), 0.0, 1, {}
        return real_daqp(H, f, *args, **kwargs)

    def faulty_qpsolvers(P, q, *args, **kwargs):
        if fault["kind"] in ("raise", "garbage"):
            return np.full(len(q), np.nan)
        return real_qpsolvers(P, q, *args, **kwargs)

    monkeypatch.setattr(daqp, "solve", faulty_daqp)
    monkeypatch.setattr(qpsolvers, "solve_qp", faulty_qpsolvers)

    def on_tick(out):
        ticks["n"] += 1
        k = ticks["n"]
        fault["kind"] = "raise" if 5 <= k < 7 else "garbage" if 12 <= k < 30 else None

    mission = load_mission(mission_file(tmp_path, hold=2.0, duration=40.0))
    summary, log = simulate("nn1", "nominal", mission, on_tick=on_tick)
    assert summary["completed"]
    events = summary["supervisor"]["events"]
    assert any("switched to" in t for t in events), events
    assert any(t.startswith("safe mode") for t in events) and any("solver recovered" in t for t in events)
    assert summary["supervisor"]["safe_mode_events"] == 1
    # and a good run says nothing: the same ticks as before
    clean, _ = simulate("nn1", "nominal", mission)
    assert "supervisor" not in clean


def _result(status="converged", iterations=2, qp_failures=0, tau=(1.0, 0.0, 0.0, 0.0), violation=0.0):
    import numpy as np

    from companion.core.nmpc import SolveResult

    return SolveResult(np.array(tau), np.zeros((10, 4)), np.zeros((11, 8)), iterations, status, violation, 0.0,
                       qp_failures)


def test_a_restoring_solve_is_a_failed_solve():
    """"restoring" (the SQP's plan still leaves the speed box) and statuses nmpc.py does not have are failed
    solves; the ones that stop at a feasible iterate are not (docs/mavlink.md's status codes)."""
    import math

    from companion.app.supervisor import solve_failure, solve_usable

    assert not solve_usable(_result("restoring", violation=0.3))
    assert solve_failure(_result("restoring", violation=0.3)) == "soft"
    assert solve_failure(_result("no such status")) == "hard"
    assert solve_failure(_result(qp_failures=2)) == "hard"  # every QP failed
    assert solve_failure(_result(tau=(math.nan, 0, 0, 0))) == "hard"
    for ok in ("converged", "trust_region", "max_iterations", "deadline"):
        assert solve_failure(_result(ok)) is None and solve_usable(_result(ok))
    assert solve_failure(None) is None and solve_failure(_result(iterations=0)) is None


def test_restoring_counts_and_brings_safe_mode_by_its_share_not_its_streak():
    soft = Solved(False, "daqp", ("quadprog",), soft=True)
    sup = Supervisor()
    # The worst healthy flight against the bundled SITL (NN-2, sway failed, a survey): 9 in a row, 16 in all.
    got = [kinds(sup.step(soft)) for _ in range(9)]
    assert got == [["Count"]] * 9 and sup.safe_mode is None and not sup.backend_swapped  # counted, no swap
    assert kinds(sup.step(Solved(True, "daqp"))) == [] and sup.safe_mode is None
    # Half of the last 40 failed (ArduSub driven at half thrust: 50-64 %): safe mode, once, then recovery.
    sup = Supervisor()
    acts = []
    for k in range(60):
        acts.append(sup.step(soft if k % 2 == 0 else Solved(True, "daqp")))
        if sup.safe_mode is not None:
            break
    assert sup.safe_mode == "20 of the last 39 solves failed" and k == 38
    assert Count("safe_mode_events") in acts[-1] and Count("solver_failures") in acts[-1]
    assert any(isinstance(a, Text) and a.text.startswith("safe mode: 20 of the last 39") for a in acts[-1])
    assert kinds(sup.step(soft)) == ["Count"]  # still in safe mode: said once
    assert kinds(sup.step(Solved(True, "daqp"))) == ["Text"] and sup.safe_mode is None and not sup.recent
    # hard failures keep their streak rules; soft ones in between neither add to nor break the streak
    sup = Supervisor()
    hard = Solved(False, "daqp", ("quadprog",))
    assert [kinds(sup.step(e)) for e in (hard, soft, hard, soft, hard)] == [
        ["Count"], ["Count"], ["Count"], ["Count"], ["Count", "SwapBackend", "Text"]]


def test_a_healthy_flight_with_restoring_solves_stays_out_of_safe_mode():
    """NN-2 with the sway thruster failed on a survey, in-process (the bundled SITL's plant): its solves
    that end "restoring" (9 in a row at worst, the plan 1 mm/s at most past the backed-off box) are
    counted as failed solves, and the flight goes on untouched (no swap, no safe mode)."""
    from companion.sim import simulate

    summary, log = simulate("nn2", "sway-fault", "survey-ew")
    assert summary["completed"]
    restoring = int(sum(1 for r in log.rows if r[-1] == "restoring"))
    assert restoring > 0
    assert summary["supervisor"] == {"events": [], "solver_failures": restoring}
