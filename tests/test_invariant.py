"""The heading-invariant DT model: rotation applied analytically, exact Jacobians, no wrap anywhere."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import random_invariant_network, random_states


def _fd_jacobians(model, x, u, h=1e-6):
    A = np.empty((8, 8))
    B = np.empty((8, 4))
    for j in range(8):
        e = np.zeros(8)
        e[j] = h
        A[:, j] = (model.step(x + e, u) - model.step(x - e, u)) / (2 * h)
    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-3  # inputs are of order 100 N
        B[:, j] = (model.step(x, u + e) - model.step(x, u - e)) / 2e-3
    return A, B


def test_rotation_jacobian_against_finite_differences(params):
    rng = np.random.default_rng(3)
    net = random_invariant_network(rng)
    X, U = random_states(rng, 6, params)
    X[0, 3], X[1, 3], X[2, 3] = np.pi - 1e-3, -np.pi + 1e-3, 9.0  # near and past +-pi: nothing special
    A, B, h = net.linearize(X, U)
    for k in range(len(X)):
        A_fd, B_fd = _fd_jacobians(net, X[k], U[k])
        assert np.allclose(A[k], A_fd, atol=1e-7), k
        assert np.allclose(B[k], B_fd, atol=1e-9), k
        # The affine term of eq. (13): the linearisation is exact at its own point.
        assert np.allclose(A[k] @ X[k] + B[k] @ U[k] + h[k], net.step(X[k], U[k]), atol=1e-9)
        nxt, Bo = net.step_and_input_jacobian(X[k], U[k])
        assert np.allclose(nxt, net.step(X[k], U[k]), atol=1e-12) and np.allclose(Bo, B[k], atol=1e-12)


def test_the_step_is_heading_invariant(params):
    """Turning the start by any angle turns the horizontal increment with it; nothing else changes."""
    rng = np.random.default_rng(4)
    net = random_invariant_network(rng)
    X, U = random_states(rng, 5, params)
    for a in (0.3, np.pi, -np.pi, 2 * np.pi + 0.1, 40.0):
        Xa = X.copy()
        Xa[:, 3] += a
        d, da = net.step(X, U) - X, net.step(Xa, U) - Xa
        c, s = np.cos(a), np.sin(a)
        assert np.allclose(da[:, 0], c * d[:, 0] - s * d[:, 1], atol=1e-12)
        assert np.allclose(da[:, 1], s * d[:, 0] + c * d[:, 1], atol=1e-12)
        assert np.allclose(da[:, 2:], d[:, 2:], atol=1e-12)


def test_rollout_workspace_and_jacobians_from_the_kept_rollout(params):
    rng = np.random.default_rng(5)
    net = random_invariant_network(rng)
    X, U = random_states(rng, 9, params)
    ro = net.rollout_workspace(9)
    for start in (X[0], X[1]):
        start = start.copy()
        start[3] = np.pi - 0.01  # the horizon crosses +pi as it yaws
        start[7] = 0.5
        traj = ro.run(start, U @ net.W_u.T + net.b).copy()
        seq = [start]
        for k in range(9):
            seq.append(net.step(seq[-1], U[k]))
        assert np.allclose(traj, np.array(seq), atol=1e-10)
        assert np.allclose(net.rollout(start, U), traj, atol=1e-12)
        A, B, _ = net.linearize(traj[:-1], U)
        A2, B2 = net.jacobians(traj[:-1, 3], ro.g, ro.phi)
        assert np.allclose(A2, A, atol=1e-12) and np.allclose(B2, B, atol=1e-14)
    basis = net.jacobian_basis(net.W_u[:, [0, 2]] * 3.0)
    assert np.allclose(net.jacobians(traj[:-1, 3], ro.g, ro.phi, basis)[1], 3.0 * B[:, :, [0, 2]], atol=1e-13)


def test_bad_shapes_and_values_are_refused():
    from companion.core.dtmodel import InvariantNeuralDTModel

    net = random_invariant_network(np.random.default_rng(6))
    kw = {k: getattr(net, k) for k in InvariantNeuralDTModel.WEIGHTS}
    with pytest.raises(ValueError, match="A_nu"):
        InvariantNeuralDTModel(net.T, **{**kw, "A_nu": np.zeros((8, 5))})
    bad = net.W_o.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="W_o"):
        InvariantNeuralDTModel(net.T, **{**kw, "W_o": bad})
