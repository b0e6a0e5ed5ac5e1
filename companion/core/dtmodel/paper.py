"""The network of eq. (11)/(12) as the paper states it (form ``paper``), and its horizon rollouts."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.dtmodel.base import NCHI, NU, NX

_PI, _TWO_PI = math.pi, 2.0 * math.pi


@dataclass(frozen=True)
class NeuralDTModel:
    """Runtime (numpy) evaluation of the network of eq. (12) (form ``paper``).

    Attributes:
        T: sampling period [s].
        A_bar: linear part (8, 8), acting on the state.
        W_chi: hidden weights for chi = (psi, u, v, w, r), (eta, 5).
        W_u: hidden weights for the combined input, (eta, 4).
        b: hidden bias (eta,).
        W_o: output weights (8, eta).
        c: output bias (8,), beside eq. (11) (zero if unused).
    """

    T: float
    A_bar: np.ndarray
    W_chi: np.ndarray
    W_u: np.ndarray
    b: np.ndarray
    W_o: np.ndarray
    c: np.ndarray
    _W_in: np.ndarray = field(init=False, repr=False, compare=False)
    _W_x: np.ndarray = field(init=False, repr=False, compare=False)
    _M: np.ndarray = field(init=False, repr=False, compare=False)
    _K: np.ndarray = field(init=False, repr=False, compare=False)
    _K_u: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        eta = self.b.shape[0]
        shapes = {
            "A_bar": (self.A_bar, (NX, NX)),
            "W_chi": (self.W_chi, (eta, NCHI)),
            "W_u": (self.W_u, (eta, NU)),
            "W_o": (self.W_o, (NX, eta)),
            "c": (self.c, (NX,)),
        }
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
        for name in ("A_bar", "W_chi", "W_u", "b", "W_o", "c"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains non-finite values")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        # One matrix for the hidden layer acting on [chi, u]: a single matmul per evaluation.
        w_in = np.hstack([self.W_chi, self.W_u])
        # For the rollout: the hidden layer on the whole state (W_chi in the chi columns) and the
        # output layer on [x, tanh(z), 1] (A_bar, W_o and c side by side): two products per step.
        w_x = np.zeros((eta, NX))
        w_x[:, 3:8] = self.W_chi
        m = np.hstack([self.A_bar, self.W_o, self.c[:, None]])
        for name, arr in (("_W_in", w_in), ("_W_x", w_x), ("_M", m)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        k = self.jacobian_basis()
        k_u = np.ascontiguousarray(k.reshape(eta, NX, NX + NU)[:, :, NX:].reshape(eta, NX * NU))  # B only
        for name, arr in (("_K", k), ("_K_u", k_u)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    form = "paper"

    @property
    def hidden(self) -> int:
        return int(self.b.shape[0])

    def _pre(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """z = W_chi chi + W_u u + b with psi wrapped to [-pi, pi)."""
        inp = np.concatenate([x[..., 3:8], u], axis=-1)
        inp[..., 0] = (inp[..., 0] + np.pi) % (2.0 * np.pi) - np.pi
        return inp @ self._W_in.T + self.b

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        return x @ self.A_bar.T + np.tanh(self._pre(x, u)) @ self.W_o.T + self.c

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        X = np.empty((U.shape[0] + 1, NX))
        X[0] = x0
        a_t, w_o_t, w_chi_t, w_u_t = self.A_bar.T, self.W_o.T, self.W_chi.T, self.W_u.T
        # The input part of z for the whole horizon in one call; the recursion only adds chi.
        zu = U @ w_u_t + self.b
        two_pi = 2.0 * np.pi
        for k in range(U.shape[0]):
            chi = X[k, 3:8].copy()
            chi[0] = (chi[0] + np.pi) % two_pi - np.pi
            X[k + 1] = X[k] @ a_t + np.tanh(chi @ w_chi_t + zu[k]) @ w_o_t + self.c
        return X

    def rollout_workspace(self, horizon: int) -> NeuralRollout:
        """A reusable buffer for rollouts of ``horizon`` steps that keeps the hidden activations."""
        return NeuralRollout(self, horizon)

    def jacobian_basis(self, w_u: np.ndarray | None = None) -> np.ndarray:
        """K (eta, 8 (8 + k)) such that [A - A_bar, B] = (1 - phi^2) @ K, one row per step.

        The tanh layer's activations give the Jacobian with no further evaluation of the network:
        d x+ / d [x, u] = W_o diag(1 - phi^2) [W_x, W_u], linear in 1 - phi^2, so the whole horizon's
        Jacobians are one matrix product. ``w_u``: input columns to use instead of W_u (eta, k): a
        selection or scaling of the inputs.
        """
        w_u = self.W_u if w_u is None else w_u
        w = np.hstack([self._W_x, w_u])  # (eta, 8 + k)
        return np.ascontiguousarray((self.W_o.T[:, :, None] * w[:, None, :]).reshape(self.hidden, -1))

    def jacobians(self, phi: np.ndarray, basis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A (N, 8, 8) and B (N, 8, k) of eq. (13) from the activations phi = tanh(z) (N, eta).

        ``basis``: from :meth:`jacobian_basis` (default: all four inputs, unscaled).
        """
        K = self._K if basis is None else basis
        J = ((1.0 - phi * phi) @ K).reshape(phi.shape[0], NX, -1)
        return J[:, :, :NX] + self.A_bar, J[:, :, NX:]

    def step_and_input_jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x(k+1) and B = d x(k+1) / d u at one point (the observer needs only these)."""
        x = np.asarray(x, dtype=float)
        z = self._W_x @ x
        z += self.W_u @ np.asarray(u, dtype=float)
        z += self.b
        psi = float(x[3])
        if not -_PI <= psi < _PI:  # the network's psi input is wrapped, as in step()
            z += self.W_chi[:, 0] * (((psi + _PI) % _TWO_PI - _PI) - psi)
        phi = np.tanh(z)
        B = ((1.0 - phi * phi) @ self._K_u).reshape(NX, NU)
        return self.A_bar @ x + self.W_o @ phi + self.c, B

    def linearize(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        z = self._pre(X, U)
        phi = np.tanh(z)
        dphi = 1.0 - phi * phi  # (N, eta)
        wo_d = self.W_o[None, :, :] * dphi[:, None, :]  # W_o diag(phi'(z)), (N, 8, eta)
        B = wo_d @ self.W_u  # (N, 8, 4)
        A = np.broadcast_to(self.A_bar, (X.shape[0], NX, NX)).copy()
        A[:, :, 3:8] += wo_d @ self.W_chi
        # h = W_o phi(z) + c - (A - A_bar) x - B u   (eq. 13, with the output bias c)
        dA_x = np.einsum("nij,nj->ni", A[:, :, 3:8] - self.A_bar[:, 3:8], X[:, 3:8])
        h = phi @ self.W_o.T + self.c - dA_x - np.einsum("nij,nj->ni", B, U)
        return A, B, h


class NeuralRollout:
    """Rollouts of one horizon into one buffer, keeping the hidden layer's activations.

    The SQP's hot path: three numpy calls a step, written in place (no allocation per step). Row k of
    the buffer is [x(k), zu(k), tanh(z(k)), 1], so z(k) = [W_x I] [x(k); zu(k)] and x(k+1) =
    [A_bar 0 W_o c] row k. After :meth:`run`, :attr:`X` holds the states (N+1, 8) and :attr:`phi` the
    activations (N, eta) that :meth:`NeuralDTModel.jacobians` turns into the linearisation along the
    rollout. Both are views of the buffer, overwritten by the next run.
    """

    def __init__(self, model: NeuralDTModel, horizon: int) -> None:
        eta = model.hidden
        self.model = model
        self.horizon = horizon
        zu0, phi0 = NX, NX + eta  # column offsets of zu and phi in a row
        self._V = np.zeros((horizon + 1, NX + 2 * eta + 1))
        self._V[:, -1] = 1.0
        self.X = self._V[:, :NX]
        self.ZU = self._V[:horizon, zu0:phi0]
        self.phi = self._V[:horizon, phi0:phi0 + eta]
        self._w_z = np.ascontiguousarray(np.hstack([model._W_x, np.eye(eta)]))  # noqa: SLF001
        m = model._M  # noqa: SLF001 - [A_bar W_o c]
        self._w_out = np.ascontiguousarray(np.hstack([m[:, :NX], np.zeros((NX, eta)), m[:, NX:]]))
        self._xz = [self._V[k, :phi0] for k in range(horizon + 1)]
        self._x = [self._V[k, :NX] for k in range(horizon + 1)]
        self._h = [self._V[k, phi0:phi0 + eta] for k in range(horizon)]
        self._v = [self._V[k] for k in range(horizon)]
        self._w_psi = np.ascontiguousarray(model.W_chi[:, 0])

    def run(self, x0: np.ndarray, zu: np.ndarray) -> np.ndarray:
        """States from x0 (8,) given the input part of the hidden layer zu (N, eta): W_u u(k) + b.

        The network's psi input is wrapped to [-pi, pi) as in :meth:`NeuralDTModel.step`.
        """
        w_z, w_out, w_psi = self._w_z, self._w_out, self._w_psi
        xz, xs, hs, vs = self._xz, self._x, self._h, self._v
        dot, tanh = np.dot, np.tanh
        self.ZU[:] = zu
        xs[0][:] = x0
        for k in range(self.horizon):
            h = hs[k]
            dot(w_z, xz[k], out=h)
            psi = float(xs[k][3])
            if not -_PI <= psi < _PI:
                h += w_psi * (((psi + _PI) % _TWO_PI - _PI) - psi)
            tanh(h, out=h)
            dot(w_out, vs[k], out=xs[k + 1])
        return self.X
