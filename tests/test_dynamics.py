import numpy as np

from companion.core.integrators import AccurateSettings, integrate_accurate, integrate_rk4
from tests.conftest import random_states


def test_at_rest_only_buoyancy(dyn, params):
    xd = dyn(np.zeros(8), np.zeros(4))
    expected_w_dot = (params.weight - params.buoyancy) / params.mass[2]
    assert np.allclose(xd[[0, 1, 2, 3, 4, 5, 7]], 0.0)
    assert np.isclose(xd[6], expected_w_dot) and xd[6] < 0  # positively buoyant: rises (z down)


def test_kinematics_rotate_body_velocity(dyn):
    x = np.array([0, 0, 0, np.pi / 2, 1.0, 0.0, 0.0, 0.0])
    xd = dyn(x, np.zeros(4))
    assert np.allclose(xd[:2], [0.0, 1.0])  # heading east, surging -> moving +y


def test_batched_equals_single(dyn, params):
    rng = np.random.default_rng(3)
    x, tau = random_states(rng, 16, params)
    batch = dyn(x, tau)
    for i in range(16):
        assert np.allclose(batch[i], dyn(x[i], tau[i]))


def test_jacobian_against_finite_differences(dyn, params):
    rng = np.random.default_rng(0)
    x, tau = random_states(rng, 20, params)
    eps = 1e-6
    for xi, ti in zip(x, tau):
        a, b = dyn.jacobian(xi, ti)
        fd_a = np.column_stack([(dyn(xi + eps * e, ti) - dyn(xi - eps * e, ti)) / (2 * eps) for e in np.eye(8)])
        fd_b = np.column_stack([(dyn(xi, ti + eps * e) - dyn(xi, ti - eps * e)) / (2 * eps) for e in np.eye(4)])
        assert np.allclose(a, fd_a, atol=1e-6)
        assert np.allclose(b, fd_b, atol=1e-8)


def test_fixed_step_rk4_matches_accurate(dyn, params):
    """The SITL's fixed-step integrator (h = 1/64 s) against solve_ivp over 1 s steps."""
    rng = np.random.default_rng(1)
    x, tau = random_states(rng, 25, params)
    worst = 0.0
    for xi, ti in zip(x, tau):
        ref = integrate_accurate(dyn, xi, ti, 1.0, AccurateSettings())
        worst = max(worst, np.abs(integrate_rk4(dyn, xi, ti, 1.0, 1.0 / 64.0) - ref).max())
    assert worst < 1e-5, worst  # measured: 3.0e-6 (the |u|u terms are not smooth at 0)


def test_accurate_converged(dyn, params):
    rng = np.random.default_rng(2)
    x, tau = random_states(rng, 5, params)
    for xi, ti in zip(x, tau):
        a = integrate_accurate(dyn, xi, ti, 1.0, AccurateSettings("RK45", 1e-10, 1e-12))
        b = integrate_accurate(dyn, xi, ti, 1.0, AccurateSettings("DOP853", 1e-13, 1e-14))
        assert np.abs(a - b).max() < 1e-8
