import numpy as np
import pytest

from companion.config import load_controller, load_mission
from companion.core.nmpc import NNSQP, NMPCSettings, condense
from companion.models_io import MODELS_DIR, load_model
from companion.sim import simulate
from companion.solvers import QPProblem, available_backends, controller_backends, solve
from tests.conftest import random_states


@pytest.fixture(scope="module")
def nn2():
    return load_model(MODELS_DIR / "nn2.json").model


def test_condensed_qp_matches_brute_force_linear_rollout(nn2, params):
    """The pure builder's sensitivity Gamma against a rollout of the linearised model (13)."""
    rng = np.random.default_rng(0)
    N = 6
    x0, _ = random_states(rng, 1, params)
    U = rng.uniform(-0.5, 0.5, (N, 4)) * params.thrust_limit_array
    X = nn2.rollout(x0[0], U)
    A, B, h = nn2.linearize(X[:-1], U)
    gamma = condense(A, B)
    dU = rng.normal(size=(N, 4))
    x = x0[0].copy()
    lin = []
    for i in range(N):
        x = A[i] @ x + B[i] @ (U[i] + dU[i]) + h[i]
        lin.append(x)
    assert np.allclose(np.array(lin).ravel(), X[1:].ravel() + gamma @ dU.ravel(), atol=1e-9)


@pytest.mark.parametrize("backend", available_backends())
def test_every_backend_solves_the_same_qp(backend):
    rng = np.random.default_rng(1)
    M = rng.normal(size=(8, 8))
    prob = QPProblem(P=M @ M.T + np.eye(8), q=rng.normal(size=8), G=rng.normal(size=(4, 8)), h=np.ones(4),
                     lb=-np.ones(8), ub=np.ones(8))
    ref = solve(prob, "quadprog" if "quadprog" in available_backends() else available_backends()[0]).x
    assert np.allclose(solve(prob, backend).x, ref, atol=1e-4)


def test_unknown_backend_lists_installed():
    with pytest.raises(ValueError, match="installed: "):
        NMPCSettings(qp_backend="nosuch")


def tick_setup(nn2, params, settings=None, N=10):
    settings = settings or load_controller("nn2").nmpc
    mpc = NNSQP(nn2, params, settings)
    x0 = np.array([0, 0, 5, 0.3, 0.2, 0.0, 0.0, 0.0])
    ref = np.tile(x0, (N, 1))
    ref[:, 0] = 0.2 * 0.25 * np.arange(1, N + 1) + 0.5
    ref[:, 4] = 0.2
    return mpc, x0, ref


def test_underactuated_switch_at_tick_boundary(nn2, params):
    mpc, x0, ref = tick_setup(nn2, params)
    ref[:, 1] = 0.5  # ask for a sideways move, which wants sway thrust
    full = mpc.solve(x0, ref, np.zeros(4))
    assert np.abs(full.plan[:, 1]).max() > 1.0
    mpc.set_failed_axes({1})
    assert mpc.failed_axes == frozenset()  # takes effect at the next tick only
    under = mpc.solve(x0, ref, np.zeros(4))
    assert mpc.failed_axes == {1} and np.all(under.plan[:, 1] == 0.0)
    mpc.set_failed_axes(set())
    back = mpc.solve(x0, ref, np.zeros(4))
    assert np.abs(back.plan[:, 1]).max() > 1.0


def test_feasibility_restoration_does_not_lock_up(nn2, params):
    """Start outside the velocity box: every plan is infeasible; the SQP must still reduce the excess."""
    mpc, x0, ref = tick_setup(nn2, params)
    x0 = x0.copy()
    x0[5] = 0.2  # sway far above 0.12
    first = mpc.solve(x0, ref, np.zeros(4))
    assert first.iterations >= 1
    zero_plan_excess = np.abs(nn2.rollout(x0, np.zeros((10, 4)))[1:, 5]).max() - mpc.v_max[1]
    assert first.violation < zero_plan_excess  # improved on the initial sequence
    assert first.tau[1] < -5.0  # pushes the sway speed down
    assert np.all(np.abs(first.tau) <= params.thrust_limit_array)


def test_inputs_within_tightened_box(nn2, params):
    mpc, x0, ref = tick_setup(nn2, params)
    ref[:, 2] = 30.0  # a far target saturates heave
    res = mpc.solve(x0, ref, np.array([5.0, 0, 0, 0]))
    assert np.all(np.abs(res.plan) <= mpc.tau_max + 1e-9)
    assert np.abs(res.plan[:, 2]).max() > 0.9 * mpc.tau_max[2]


def test_short_phase_tracked_and_constraints_held():
    summary, _ = simulate("nn2", "nominal", phases=1)
    assert summary["completed"]
    assert max(summary["phases"][0]["max_abs_err_m"]) < 0.025
    assert summary["violations"]["input"] == 0


def test_same_seed_same_trajectory():
    a, log_a = simulate("nn2", "disturbed", phases=1)
    b, log_b = simulate("nn2", "disturbed", phases=1)
    cols = ["x", "y", "z", "tau_x", "tau_y", "d_y"]
    for c in cols:
        assert np.array_equal(log_a.column(c), log_b.column(c))
    assert np.abs(log_a.column("d_y")).max() > 1.0  # the disturbance really acted


def test_mission_file_holds_the_papers_phases():
    m = load_mission("paper")
    assert [p.name for p in m.phases] == ["descent", "transit", "inspection"]
    assert m.phases[0].duration_s == 100 and m.phases[2].duration_s == 800
    assert m.phases[1].target == (60.0, 10.0, 30.0)


def test_restoration_brakes_even_when_tracking_wants_more_speed(nn2, params):
    """Over the sway limit with a reference that runs away sideways: the first QP of the tick restores
    (it minimises the excess alone), so the plan brakes instead of riding the limit."""
    mpc, x0, ref = tick_setup(nn2, params)
    x0 = x0.copy()
    x0[5] = 0.13
    ref = ref.copy()
    ref[:, 1] = x0[1] + 0.4 * 0.25 * np.arange(1, 11)  # 0.4 m/s to the right, beyond the limit
    res = mpc.solve(x0, ref, np.array([0.0, 10.0, 0.0, 0.0]))  # and a 10 N push the same way
    assert res.violation < 0.005  # (riding the limit left 0.027 m/s of excess here)
    assert res.predicted[1, 5] < x0[5] - 0.03
    assert res.tau[1] < 0.0  # sway thrust against the push


def test_underactuated_margin_applies_only_with_a_failed_thruster(nn2, params):
    settings = NMPCSettings(velocity_margin=(0.02, 0.04, 0.02, 0.02),
                            underactuated_velocity_margin=(0.02, 0.01, 0.02, 0.02))
    mpc, x0, ref = tick_setup(nn2, params, settings)
    mpc.solve(x0, ref, np.zeros(4))
    assert mpc.v_max[1] == pytest.approx(params.speed_limits[1] - 0.04)
    mpc.set_failed_axes({1})
    mpc.solve(x0, ref, np.zeros(4))
    assert mpc.v_max[1] == pytest.approx(params.speed_limits[1] - 0.01)
    mpc.set_failed_axes(set())
    mpc.solve(x0, ref, np.zeros(4))
    assert mpc.v_max[1] == pytest.approx(params.speed_limits[1] - 0.04)


SPARSE_BACKENDS = [b for b in ("osqp", "clarabel", "piqp", "proxqp", "highs") if b in available_backends()]


@pytest.mark.parametrize("backend", SPARSE_BACKENDS)
def test_sparse_formulation_gives_the_condensed_step(nn2, params, backend):
    """States as variables (banded) or eliminated (dense): the same QP, the same step dU."""
    from companion.core.nmpc import build_condensed_qp, build_sparse_qp, with_input_bounds
    from companion.solvers import scale_variables

    rng = np.random.default_rng(3)
    N, m = 8, 4
    x, tau = random_states(rng, N, params)
    A, B, _ = nn2.linearize(x, tau)
    err = rng.normal(scale=0.3, size=N * 8)
    q_flat = np.tile([1, 1, 1, 1, 0.1, 0.1, 0.1, 0.1], N)
    du_ref = rng.normal(scale=5, size=N * m)
    xv = rng.uniform(-0.05, 0.05, N * 4)
    allowed = np.tile(params.speed_limit_array - 0.02, N)
    vel_rows = (np.arange(N)[:, None] * 8 + np.arange(4, 8)[None, :]).ravel()
    scale = np.tile(params.thrust_limit_array, N)
    lb, ub = -0.3 * scale, 0.3 * scale
    dense = with_input_bounds(build_condensed_qp(condense(A, B), vel_rows, err, q_flat, 1e-3, du_ref, xv, allowed,
                                                 None, np.zeros(N * 4)), lb, ub)
    banded = with_input_bounds(build_sparse_qp(A, B, err, q_flat, 1e-3, du_ref, xv, allowed, None,
                                               np.zeros(N * 4)), lb, ub)
    ref = scale * solve(scale_variables(dense, scale), "daqp").x
    d = np.concatenate([scale, np.ones(N * 8)])
    got = (d * solve(scale_variables(banded, d), backend).x)[: N * m]
    assert np.max(np.abs(got - ref) / scale) < (1e-3 if backend == "osqp" else 1e-4)  # OSQP: first order


def test_sparse_formulation_tracks_like_condensed():
    mission = load_mission("paper")
    a, _ = simulate("nn2", "disturbed", mission, phases=1, max_time_s=60)
    b, _ = simulate("nn2", "disturbed", mission, phases=1, max_time_s=60, qp_backend="piqp",
                    controller={"formulation": "sparse"})
    assert b["violations"]["velocity"] == 0
    t_a, t_b = a["phases"][0], b["phases"][0]
    assert np.max(np.abs(np.array(t_a["max_abs_err_m"]) - t_b["max_abs_err_m"])) < 2e-3


def test_qp_answer_that_breaks_a_constraint_is_refused():
    from companion.solvers import QPError, constraint_excess

    prob = QPProblem(P=np.eye(2), q=np.array([-1.0, -1.0]), G=np.array([[1.0, 1.0]]), h=np.array([1.0]))
    assert constraint_excess(prob, np.array([0.5, 0.5])) == 0.0
    assert constraint_excess(prob, np.array([1.0, 1.0])) == pytest.approx(1.0)
    x = solve(prob, "daqp").x
    assert constraint_excess(prob, x) < 1e-9
    with pytest.raises(QPError):  # a trivially infeasible problem: no backend may hand back a point
        solve(QPProblem(P=np.eye(1), q=np.zeros(1), lb=np.array([1.0]), ub=np.array([0.0])), "quadprog")


@pytest.mark.parametrize("case", ["tracking", "restoring", "speed-limit"])
def test_sparse_and_condensed_ticks_agree(nn2, params, case, monkeypatch):
    """The banded QP (kept CSC, PIQP kept between QPs; or HPIPM by stage) and the condensed one (DAQP on
    kept arrays) are the same problem: the same plan, also where the velocity bounds and the trust
    region are active. HPIPM runs at tight tolerances here; its defaults are checked in test_hpipm."""
    from companion.solvers import hpipm

    monkeypatch.setattr(hpipm, "SETTINGS", dict(hpipm.SETTINGS, mode="balance", tol_stat=1e-10, tol_eq=1e-12,
                                                 tol_ineq=1e-12, tol_comp=1e-12))
    if "piqp" not in available_backends():
        pytest.skip("piqp not installed")
    settings = load_controller("nn2").nmpc
    x0 = np.array([0, 0, 5, 0.3, 0.2, 0.0, 0.0, 0.0])
    ref = np.tile(x0, (10, 1))
    ref[:, 0] = 0.2 * 0.25 * np.arange(1, 11) + 0.5
    d = np.zeros(4)
    if case == "restoring":
        x0[5] = 0.2
    if case == "speed-limit":  # a reference running sideways faster than the sway limit
        ref[:, 1] = 0.4 * 0.25 * np.arange(1, 11)
        d = np.array([0.0, 5.0, 0.0, 0.0])
    plans = []
    for formulation, backend in (("condensed", "daqp"), ("sparse", "piqp"), ("condensed", "quadprog"),
                                 ("sparse", "hpipm")):
        if backend not in controller_backends():
            continue
        from dataclasses import replace

        mpc = NNSQP(nn2, params, replace(settings, formulation=formulation, qp_backend=backend))
        # Warm-started ticks reuse the kept buffers and the kept PIQP solver; R changes between them.
        res = [mpc.solve(x0, ref, d, kind) for kind in ("trajectory", "setpoint", "trajectory", "trajectory")]
        plans.append(np.array([r.plan for r in res]))
        assert all(r.qp_failures == 0 for r in res)
        if case == "speed-limit":  # the velocity bounds are what holds the plan back
            assert np.abs(res[-1].predicted[1:, 5]).max() > mpc.v_max[1] - 1e-3
    for p in plans[1:]:
        assert np.max(np.abs(p - plans[0]) / params.thrust_limit_array) < 1e-4
