import numpy as np
import pytest

from companion.core.dtmodel import RK4DTModel
from companion.core.integrators import integrate_accurate
from tests.conftest import random_network, random_states


def fd_jacobians(model, x, u, eps=1e-6):
    a = np.column_stack([(model.step(x + eps * e, u) - model.step(x - eps * e, u)) / (2 * eps) for e in np.eye(8)])
    b = np.column_stack([(model.step(x, u + eps * e) - model.step(x, u - eps * e)) / (2 * eps) for e in np.eye(4)])
    return a, b


@pytest.fixture(params=["random-net", "rk4"])
def model(request, dyn):
    if request.param == "random-net":
        return random_network(np.random.default_rng(5))
    return RK4DTModel(dyn, 0.25, 0.25)


def test_jacobians_against_finite_differences(model, params):
    rng = np.random.default_rng(7)
    X, U = random_states(rng, 6, params)
    A, B, h = model.linearize(X, U)
    for k in range(len(X)):
        fa, fb = fd_jacobians(model, X[k], U[k])
        assert np.allclose(A[k], fa, atol=1e-6, rtol=1e-5)
        assert np.allclose(B[k], fb, atol=1e-8, rtol=1e-5)
        # eq. (13) reproduces the nonlinear step at the linearisation point
        assert np.allclose(A[k] @ X[k] + B[k] @ U[k] + h[k], model.step(X[k], U[k]), atol=1e-10)


def test_linearisation_is_first_order(model, params):
    rng = np.random.default_rng(8)
    X, U = random_states(rng, 1, params)
    A, B, h = model.linearize(X, U)
    dx = rng.normal(size=8) * 1e-3
    du = rng.normal(size=4) * 1e-2
    lin = A[0] @ (X[0] + dx) + B[0] @ (U[0] + du) + h[0]
    exact = model.step(X[0] + dx, U[0] + du)
    assert np.abs(lin - exact).max() < 1e-4


def test_rollout_matches_repeated_steps(model, params):
    rng = np.random.default_rng(9)
    X, U = random_states(rng, 10, params)
    traj = model.rollout(X[0], U)
    x = X[0]
    for k in range(10):
        x = model.step(x, U[k])
        assert np.allclose(traj[k + 1], x)


def test_batched_step_equals_single(model, params):
    rng = np.random.default_rng(10)
    X, U = random_states(rng, 5, params)
    batch = model.step(X, U)
    for k in range(5):
        assert np.allclose(batch[k], model.step(X[k], U[k]))


def test_network_psi_input_is_wrapped():
    net = random_network(np.random.default_rng(11))
    x = np.array([1.0, 2.0, 3.0, 0.3, 0.2, 0.01, 0.1, 0.2])
    u = np.array([10.0, 1.0, 5.0, 2.0])
    shifted = x.copy()
    shifted[3] += 6 * np.pi
    a, b = net.step(x, u), net.step(shifted, u)
    assert np.allclose(a[[0, 1, 2, 4, 5, 6, 7]], b[[0, 1, 2, 4, 5, 6, 7]])
    assert np.isclose(b[3] - a[3], 6 * np.pi)  # yaw stays on the caller's branch


def test_rk4_h1_unstable_where_yaw_damping_is_steep(dyn):
    """RK4 at h = 1 s blows up at high yaw rate: d r_dot / d r ~ -15 /s is beyond its stability bound."""
    x = np.array([0, 0, 0, 0, 0, 0, 0, 0.8])
    bad = RK4DTModel(dyn, 1.0, 1.0).step(x, np.zeros(4))
    ref = integrate_accurate(dyn, x, np.zeros(4), 1.0)
    assert abs(bad[7] - ref[7]) > 1.0


def test_step_and_input_jacobian_agree_with_step_and_linearize(params):
    from tests.conftest import random_network, random_states

    rng = np.random.default_rng(11)
    net = random_network(rng)
    x, tau = random_states(rng, 5, params)
    for xi, ui in zip(x, tau):
        nxt, B = net.step_and_input_jacobian(xi, ui)
        assert np.allclose(nxt, net.step(xi, ui), atol=1e-12)
        assert np.allclose(B, net.linearize(xi[None], ui[None])[1][0], atol=1e-12)


def test_rk4_step_and_input_jacobian_agree_with_step_and_linearize(dyn, params):
    from tests.conftest import random_states

    rng = np.random.default_rng(12)
    model = RK4DTModel(dyn, 1.0, 0.25)
    x, tau = random_states(rng, 3, params)
    for xi, ui in zip(x, tau):
        nxt, B = model.step_and_input_jacobian(xi, ui)
        assert np.allclose(nxt, model.step(xi, ui), atol=1e-12)
        assert np.allclose(B, model.linearize(xi[None], ui[None])[1][0], atol=1e-12)


def test_rollout_workspace_and_jacobians_from_activations(params):
    """The SQP's rollout (kept buffer, activations kept) and the Jacobians from the activations equal
    rollout() and linearize(), also across psi wraps."""
    rng = np.random.default_rng(12)
    net = random_network(rng)
    X, U = random_states(rng, 9, params)
    x0 = X[0].copy()
    x0[3] = 7.5  # beyond pi: the network input is wrapped
    x0[7] = 0.5
    ro = net.rollout_workspace(9)
    for start in (x0, X[1]):
        traj = ro.run(start, U @ net.W_u.T + net.b)
        assert np.allclose(traj, net.rollout(start, U), atol=1e-12)
        A, B, _ = net.linearize(traj[:-1], U)
        A2, B2 = net.jacobians(ro.phi)
        assert np.allclose(A2, A, atol=1e-12) and np.allclose(B2, B, atol=1e-14)
    basis = net.jacobian_basis(net.W_u[:, [0, 2]] * 3.0)  # a subset of inputs, scaled
    assert np.allclose(net.jacobians(ro.phi, basis)[1], 3.0 * B[:, :, [0, 2]], atol=1e-14)


def test_observer_recovers_an_input_disturbance_and_survives_a_singular_model(params):
    from companion.core.estimation import InputDisturbanceObserver

    rng = np.random.default_rng(13)
    net = random_network(rng)
    d = np.array([2.0, -1.0, 0.5, 0.2])
    obs = InputDisturbanceObserver(net, 1.0, np.full(4, 50.0), offset_bound=1.0)
    x = np.array([0.0, 0.0, 1.0, 0.2, 0.1, 0.0, 0.05, 0.0])
    for _ in range(30):
        tau = rng.uniform(-5, 5, 4)
        obs.applied(x, tau)
        x = net.step(x, tau + d)
        obs.update(x)
    assert np.allclose(obs.d_hat, d, atol=1e-6)
    from companion.core.dtmodel import NeuralDTModel

    flat = NeuralDTModel(net.T, net.A_bar, net.W_chi, np.zeros_like(net.W_u), net.b, net.W_o, net.c)  # B = 0
    obs = InputDisturbanceObserver(flat, 0.5, np.full(4, 50.0))
    obs.applied(x, np.zeros(4))
    assert np.all(np.isfinite(obs.update(x + 0.01)))
