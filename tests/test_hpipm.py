"""HPIPM by stage (companion.solvers.hpipm) as the sparse formulation's QP backend."""

from dataclasses import replace

import numpy as np
import pytest

from companion.config import load_controller, load_mission
from companion.core.nmpc import NNSQP, NMPCSettings, _HpipmQP, sparse_step_qp
from companion.models_io import MODELS_DIR, load_model
from companion.sim import simulate
from companion.solvers import QPError, check_backend, controller_backends, hpipm, solve
from tests.conftest import random_states

pytestmark = pytest.mark.skipif(not hpipm.available(), reason="no libhpipm.so (the 'fast' extra: casadi)")


@pytest.fixture(scope="module")
def nn2():
    return load_model(MODELS_DIR / "nn2.json").model


def _objective(prob, z):
    return 0.5 * z @ (prob.P @ z) + prob.q @ z


def _stage_qp_case(nn2, params, rng, N=12, restore=False):
    m = 4
    x, tau = random_states(rng, N, params)
    A, B, _ = nn2.linearize(x, tau)
    scale = np.tile(params.thrust_limit_array, N)
    Bs = B * params.thrust_limit_array  # d x / d (dU / tau_max), as the SQP builds it
    err = rng.normal(scale=0.3, size=N * 8)
    q_flat = np.tile([1, 1, 1, 1, 0.1, 0.1, 0.1, 0.1], N)
    du_ref = rng.normal(scale=0.05, size=N * m)
    xv = rng.uniform(-0.08, 0.08, N * 4)
    allowed = np.maximum(np.tile(params.speed_limit_array - 0.02, N), np.abs(xv))
    mask = gap = None
    if restore:
        mask = rng.random(N * 4) < 0.2
        gap = np.where(mask, -0.3 * xv, 0.0)
    lb, ub = np.full(N * m, -0.3), np.full(N * m, 0.3)
    return (A, Bs, err, 1e-3, du_ref, xv, allowed, mask, gap), q_flat, scale, lb, ub


@pytest.mark.parametrize("restore", [False, True])
def test_stage_qp_solves_the_sparse_qp(nn2, params, restore):
    """The same QP as :func:`build_sparse_qp` handed to a general solver: the same optimum, within the
    bounds, the dynamics rows satisfied."""
    rng = np.random.default_rng(7)
    for _ in range(5):
        args, q_flat, scale, lb, ub = _stage_qp_case(nn2, params, rng, restore=restore)
        qp = _HpipmQP(12, 4, q_flat, scale, "hpipm")
        qp.build(*args)
        y = qp.solve(lb, ub)
        assert np.all(y >= lb - 1e-9) and np.all(y <= ub + 1e-9)
        A, Bs, err, r, du_ref, xv, allowed, mask, gap = args
        prob = sparse_step_qp(*args, q_flat, scale, lb, ub)
        assert qp.problem(lb, ub).q.tolist() == prob.q.tolist()
        ref = solve(prob, "clarabel").x
        # HPIPM's states along its inputs: the equality rows hold by construction of the recursion.
        X, x = np.zeros((12, 8)), np.zeros(8)
        for i in range(12):
            x = (A[i] @ x if i else 0.0) + Bs[i] @ y[i * 4:(i + 1) * 4]
            X[i] = x
        z = np.concatenate([y, X.ravel()])
        vel = X[:, 4:8].ravel()
        assert np.all(vel >= -allowed - xv - 1e-7) and np.all(vel <= allowed - xv + 1e-7)
        f, f_ref = _objective(prob, z), _objective(prob, ref)
        assert f <= f_ref + 1e-6 * (1 + abs(f_ref))
        if not restore:  # the restoration QP is nearly flat (regularised by 1e-8): only its value is unique
            assert np.max(np.abs(y - ref[: 12 * 4])) < 1e-3


def test_defaults_give_the_condensed_plan_within_the_sqp_tolerance(nn2, params):
    """At its default tolerances HPIPM's plan is the condensed one to well within the SQP's eps."""
    settings = load_controller("nn2").nmpc
    x0 = np.array([0, 0, 5, 0.3, 0.2, 0.0, 0.0, 0.0])
    ref = np.tile(x0, (10, 1))
    ref[:, 0] = 0.2 * 0.25 * np.arange(1, 11) + 0.5
    ref[:, 1] = 0.4 * 0.25 * np.arange(1, 11)  # faster sideways than the sway limit: bounds active
    d = np.array([0.0, 5.0, 0.0, 0.0])
    plans = []
    for formulation, backend in (("condensed", "daqp"), ("sparse", "hpipm")):
        mpc = NNSQP(nn2, params, replace(settings, formulation=formulation, qp_backend=backend))
        res = [mpc.solve(x0, ref, d, kind) for kind in ("trajectory", "setpoint", "trajectory")]
        assert all(r.qp_failures == 0 for r in res)
        plans.append(np.array([r.plan for r in res]))
    rel = np.abs(plans[1] - plans[0]) / params.thrust_limit_array
    # What is applied (each plan's first input) to well within eps; the rest of the plan within eps: near
    # the horizon's end the yaw input barely moves the cost, and the two solvers settle it differently.
    assert rel[:, 0].max() < 0.1 * settings.eps and rel.max() < settings.eps


def test_tracks_like_the_condensed_formulation():
    mission = load_mission("paper")
    a, _ = simulate("nn2", "disturbed", mission, phases=1, max_time_s=60)
    b, _ = simulate("nn2", "disturbed", mission, phases=1, max_time_s=60, qp_backend="hpipm",
                    controller={"formulation": "sparse"})
    assert b["violations"]["velocity"] == 0 and b["violations"]["input"] == 0
    assert np.max(np.abs(np.array(a["phases"][0]["max_abs_err_m"]) - b["phases"][0]["max_abs_err_m"])) < 2e-3


def test_backend_is_offered_for_the_sparse_formulation_only():
    assert "hpipm" in controller_backends()
    assert check_backend("hpipm") == "hpipm"
    NMPCSettings(qp_backend="hpipm", formulation="sparse")
    with pytest.raises(ValueError, match="sparse formulation only"):
        NMPCSettings(qp_backend="hpipm", formulation="condensed")


def test_a_missing_library_is_a_clear_error(monkeypatch, tmp_path):
    missing = tmp_path / "libhpipm.so"
    monkeypatch.setenv("COMPANION_HPIPM_LIB", str(missing))
    monkeypatch.setattr(hpipm, "_candidates", lambda: [missing])
    hpipm.library.cache_clear()
    try:
        assert not hpipm.available()
        with pytest.raises(hpipm.HPIPMUnavailable, match="libhpipm.so.*missing"):
            hpipm.StageQP(4, 4, 8, [4, 5, 6, 7])
    finally:
        monkeypatch.undo()
        hpipm.library.cache_clear()
    assert hpipm.available()


def test_bad_problems_are_qp_errors_not_crashes(nn2, params):
    rng = np.random.default_rng(11)
    args, q_flat, scale, lb, ub = _stage_qp_case(nn2, params, rng)
    qp = _HpipmQP(12, 4, q_flat, scale, "hpipm")
    A = args[0].copy()
    A[3, 2, 5] = np.nan
    qp.build(A, *args[1:])
    with pytest.raises(QPError, match="hpipm"):
        qp.solve(lb, ub)
    qp.build(*args)
    with pytest.raises(QPError):  # an empty box: no point may come back
        qp.solve(lb + 0.5, ub - 0.5)
    assert np.all(np.abs(qp.solve(lb, ub)) <= 0.3 + 1e-9)  # and the kept solver still works


def test_parameter_table_offers_it_and_refuses_it_condensed():
    from companion.core.plan import PlanLimits
    from companion.tuning import Tunables, make_table

    t = Tunables(nmpc=load_controller("nn2").nmpc, limits=PlanLimits(), state_timeout_s=1.0,
                 deadline_fraction=0.5, transport="rc_override", stream_stale_s=1.0, mission_file=0)
    table = make_table(t, 0.8, [])
    index = controller_backends().index("hpipm")
    assert f"{index} hpipm" in table.specs["NMPC_QP"].description
    assert table["NMPC_FORM"] == 0  # condensed
    refusal = table.set("NMPC_QP", float(index))
    assert refusal is not None and "sparse formulation only" in refusal
    assert table.set("NMPC_FORM", 1.0) is None
    assert table.set("NMPC_QP", float(index)) is None


def test_direct_memory_writes_match_the_per_stage_calls(nn2, params):
    """The numpy writes into HPIPM's memory (found once, checked against its getters) and the
    library's own per-stage setters and getters give the same QP and the same answer, bit for bit."""
    rng = np.random.default_rng(5)
    args, q_flat, scale, lb, ub = _stage_qp_case(nn2, params, rng)
    answers = []
    for direct in (True, False):
        qp = _HpipmQP(12, 4, q_flat, scale, "hpipm")
        if not direct:
            qp.h = hpipm.StageQP(12, 4, 8, np.arange(4, 8), direct=False)
        assert qp.h.direct is direct
        qp.build(*args)
        answers.append(qp.solve(lb, ub))
        answers.append(qp.solve(lb * 0.5, ub * 0.5))  # new bounds only
        qp.build(args[0], args[1], args[2], 1e-2, *args[4:])  # another R: the Hessian rewritten
        answers.append(qp.solve(lb, ub))
    for a, b in zip(answers[:3], answers[3:]):
        assert np.array_equal(a, b)


def test_a_failing_hpipm_is_swapped_for_a_sparse_solver(tmp_path, monkeypatch):
    """HPIPM raising in flight: the ticks fall back to the shifted plan and after SOLVER_SWAP_AFTER bad
    ticks the companion switches to PIQP (a sparse solver: the formulation stays); the mission completes."""
    from companion.config import load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.runtime import SOLVER_SWAP_AFTER
    from companion.sim import load_dt_model
    from tests.sitl_helpers import fly_lockstep
    from tests.test_companion_sitl import mission_file

    params = load_vehicle()
    mission = load_mission(mission_file(tmp_path, hold=2.0, duration=25.0))
    ctrl = load_controller("nn1")
    settings = replace(ctrl.nmpc, formulation="sparse", qp_backend="hpipm", horizon=20)
    ap = Autopilot(load_dt_model("nn1", params), params, settings, mission, ctrl.observer_gain, ctrl.observer_bound)
    broken = {"on": False}
    real_solve = hpipm.StageQP.solve

    def solve(self):
        if broken["on"]:
            raise RuntimeError("hpipm exploded")
        return real_solve(self)

    monkeypatch.setattr(hpipm.StageQP, "solve", solve)

    def before_tick(comp):
        broken["on"] = comp.counters.ticks >= 5  # from the 6th tick on, for as long as HPIPM is used

    comp, done, sent = fly_lockstep(ap, params, before_tick)
    texts = [e["text"] for e in comp.events]
    assert done, texts
    assert any("QP backend hpipm failing: switched to piqp" in t for t in texts), texts
    assert comp.ap.settings.qp_backend == "piqp" and comp.ap.settings.formulation == "sparse"
    assert SOLVER_SWAP_AFTER <= comp.counters.solver_failures < 2 * SOLVER_SWAP_AFTER
    lim = params.thrust_limit_array
    assert all(np.all(np.isfinite(t)) and np.all(np.abs(t) <= lim + 1e-9) for t in sent)
