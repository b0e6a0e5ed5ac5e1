"""The heading-invariant network (form ``heading-invariant``, the default), and its horizon rollouts."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.dtmodel.base import NNU, NU, NX


@dataclass(frozen=True)
class InvariantNeuralDTModel:
    """The heading-invariant network (form ``heading-invariant``).

    g = A_nu nu + W_o tanh(W_nu nu + W_u u + b) + c, with nu = (u, v, w, r) and g = (dx_b, dy_b, dz, dpsi,
    u+, v+, w+, r+): the position increment over T in the body frame of x(k) (dx_b, dy_b horizontal;
    dz down), the heading increment and the next velocities. Then

        x(k+1) = (x + cos(psi) dx_b - sin(psi) dy_b,  y + sin(psi) dx_b + cos(psi) dy_b,  z + dz,
                  psi + dpsi,  u+, v+, w+, r+).

    Exact for eq. (3): the horizontal increment is the integral of R(psi(t)) (u, v), and psi(t) = psi(k)
    + (a function of nu and u), so it is R(psi(k)) times a function of nu and u alone.

    Attributes:
        T: sampling period [s].
        A_nu: linear part (8, 4) on nu (the structure the network's residual is taken from).
        W_nu: hidden weights on nu (eta, 4). W_u: on the combined input (eta, 4). b: bias (eta,).
        W_o: output weights (8, eta). c: output bias (8,).
    """

    T: float
    A_nu: np.ndarray
    W_nu: np.ndarray
    W_u: np.ndarray
    b: np.ndarray
    W_o: np.ndarray
    c: np.ndarray
    _W_in: np.ndarray = field(init=False, repr=False, compare=False)
    _K_u: np.ndarray = field(init=False, repr=False, compare=False)

    form = "heading-invariant"
    WEIGHTS = ("A_nu", "W_nu", "W_u", "b", "W_o", "c")

    def __post_init__(self) -> None:
        eta = np.shape(self.b)[0]
        shapes = {"A_nu": (NX, NNU), "W_nu": (eta, NNU), "W_u": (eta, NU), "W_o": (NX, eta), "c": (NX,)}
        for name in self.WEIGHTS:
            arr = np.ascontiguousarray(getattr(self, name), dtype=float)
            if name in shapes and arr.shape != shapes[name]:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shapes[name]}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains non-finite values")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        w_in = np.hstack([self.W_nu, self.W_u])
        w_in.setflags(write=False)
        object.__setattr__(self, "_W_in", w_in)
        k_u = np.ascontiguousarray((self.W_o.T[:, :, None] * self.W_u[:, None, :]).reshape(eta, NX * NU))
        k_u.setflags(write=False)
        object.__setattr__(self, "_K_u", k_u)

    @property
    def hidden(self) -> int:
        return int(self.b.shape[0])

    def body(self, nu: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(g (..., 8), tanh activations (..., eta)) for body velocities nu (..., 4) and inputs u (..., 4)."""
        phi = np.tanh(np.concatenate([nu, u], axis=-1) @ self._W_in.T + self.b)
        return nu @ self.A_nu.T + phi @ self.W_o.T + self.c, phi

    @staticmethod
    def _compose(x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """x(k+1) from x(k) (..., 8) and the body-frame outputs g (..., 8)."""
        c, s = np.cos(x[..., 3]), np.sin(x[..., 3])
        out = np.empty(np.broadcast_shapes(x.shape, g.shape))
        out[..., 0] = x[..., 0] + c * g[..., 0] - s * g[..., 1]
        out[..., 1] = x[..., 1] + s * g[..., 0] + c * g[..., 1]
        out[..., 2] = x[..., 2] + g[..., 2]
        out[..., 3] = x[..., 3] + g[..., 3]
        out[..., 4:8] = g[..., 4:8]
        return out

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        g, _ = self.body(x[..., 4:8], np.asarray(u, dtype=float))
        return self._compose(x, g)

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        ws = InvariantRollout(self, U.shape[0])
        return ws.run(np.asarray(x0, dtype=float), U @ self.W_u.T + self.b).copy()

    def rollout_workspace(self, horizon: int) -> InvariantRollout:
        """A reusable buffer for rollouts of ``horizon`` steps that keeps what the Jacobians need."""
        return InvariantRollout(self, horizon)

    def jacobian_basis(self, w_u: np.ndarray | None = None) -> np.ndarray:
        """K (eta, 8 (4 + k)) such that d g / d [nu, u] = A_nu-part + (1 - phi^2) @ K, one row per step.

        ``w_u``: input columns to use instead of W_u (eta, k): a selection or scaling of the inputs.
        """
        w_u = self.W_u if w_u is None else w_u
        w = np.hstack([self.W_nu, w_u])  # (eta, 4 + k)
        return np.ascontiguousarray((self.W_o.T[:, :, None] * w[:, None, :]).reshape(self.hidden, -1))

    def jacobians(self, psi: np.ndarray, g: np.ndarray, phi: np.ndarray, basis: np.ndarray | None = None,
                  out: np.ndarray | None = None, rot: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A (N, 8, 8) and B (N, 8, k) of eq. (13) along a rollout: headings psi (N,) of x(k), body
        outputs g (N, >= 2) and activations phi (N, eta) of each step. ``basis``: :meth:`jacobian_basis`.
        ``out``: a buffer (N, 8, 8 + k) from :meth:`jacobian_buffer` to write into (A and B are views
        of it); ``rot``: exp(i psi), when the rollout has it (:class:`InvariantRollout`).

        d x+ / d psi = dR/dpsi g_p (the rotation's exact derivative); d x+ / d nu and d x+ / du are the
        network's Jacobian with the horizontal rows rotated by R(psi).
        """
        K = self.jacobian_basis() if basis is None else basis
        n, k = phi.shape[0], K.shape[1] // NX - NNU
        AB = self.jacobian_buffer(n, k) if out is None else out
        J = ((1.0 - phi * phi) @ K)
        J += self._structure(k)  # A_nu in the velocity columns, flattened like K's rows
        J = J.reshape(n, NX, -1)
        rot = np.exp(1j * np.asarray(psi)) if rot is None else rot
        h = J[:, 1, :] * 1j  # rows x, y as x + i y, rotated by R(psi)
        h += J[:, 0, :]
        h *= rot[:, None]
        AB[:, 0, 4:] = h.real
        AB[:, 1, 4:] = h.imag
        AB[:, 2:8, 4:] = J[:, 2:8, :]
        dp = rot * (g[:, 0] + 1j * g[:, 1])  # R(psi) g_p; dR/dpsi g_p = i R(psi) g_p
        AB[:, 0, 3] = -dp.imag
        AB[:, 1, 3] = dp.real
        return AB[:, :, :NX], AB[:, :, NX:]

    def _structure(self, k: int) -> np.ndarray:
        """A_nu padded with k zero input columns and flattened: what the Jacobian adds to the network's."""
        cache = self.__dict__.setdefault("_structure_cache", {})
        if k not in cache:
            a = np.zeros((NX, NNU + k))
            a[:, :NNU] = self.A_nu
            cache[k] = a.ravel()
        return cache[k]

    @staticmethod
    def jacobian_buffer(n: int, k: int = NU) -> np.ndarray:
        """[A | B] (n, 8, 8 + k) for :meth:`jacobians` of ``n`` steps and ``k`` inputs, its constants set."""
        AB = np.zeros((n, NX, NX + k))
        AB[:, 0, 0] = AB[:, 1, 1] = AB[:, 2, 2] = AB[:, 3, 3] = 1.0
        return AB

    def step_and_input_jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x(k+1) and B = d x(k+1) / d u at one point (the observer needs only these)."""
        x = np.asarray(x, dtype=float)
        nu = x[4:8]
        z = self.W_nu @ nu
        z += self.W_u @ np.asarray(u, dtype=float)
        z += self.b
        phi = np.tanh(z)
        nxt = self.W_o @ phi
        nxt += self.c
        nxt += self.A_nu @ nu  # g: (dx_b, dy_b, dz, dpsi, u+, v+, w+, r+)
        B = ((1.0 - phi * phi) @ self._K_u).reshape(NX, NU)
        c, s = math.cos(x[3]), math.sin(x[3])
        rot = np.array([[c, -s], [s, c]])
        B[0:2] = rot @ B[0:2]
        nxt[0:2] = rot @ nxt[0:2]
        nxt[0:4] += x[0:4]
        return nxt, B

    def linearize(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        g, phi = self.body(X[:, 4:8], U)
        A, B = self.jacobians(X[:, 3], g, phi)
        h = self._compose(X, g) - np.einsum("nij,nj->ni", A, X) - np.einsum("nij,nj->ni", B, U)
        return A, B, h


class InvariantRollout:
    """Rollouts of one horizon of an :class:`InvariantNeuralDTModel` into one buffer.

    Only the velocities recur through the network, so the loop is three numpy calls a step on rows
    [x(k), zu(k), tanh(z(k)), 1] (written in place, the state's first 8 columns); the body-frame
    increments, headings and positions follow for the whole horizon at once (a product, a cumulative
    sum, one rotation as complex numbers). After :meth:`run`: :attr:`X` the states (N+1, 8), :attr:`g`
    the body outputs (N, 4: dx_b, dy_b, dz, dpsi), :attr:`rot` exp(i psi(k)) of each step and
    :attr:`phi` the activations (N, eta): what :meth:`InvariantNeuralDTModel.jacobians` needs. Views,
    overwritten by the next run.
    """

    def __init__(self, model: InvariantNeuralDTModel, horizon: int) -> None:
        eta = model.hidden
        self.model = model
        self.horizon = horizon
        zu0, phi0 = NX, NX + eta
        self._V = np.zeros((horizon + 1, NX + 2 * eta + 1))
        self._V[:, -1] = 1.0
        self.X = self._V[:, :NX]
        self.ZU = self._V[:horizon, zu0:phi0]
        self.phi = self._V[:horizon, phi0:phi0 + eta]
        self.g = np.zeros((horizon, 4))  # (dx_b, dy_b, dz, dpsi) of each step; the velocities are in X
        self._gc = self.g.view(np.complex128)[:, 0]  # dx_b + i dy_b
        self.rot = np.zeros(horizon, dtype=np.complex128)
        self._xc = self._V[:, 0:2].view(np.complex128)[:, 0]  # x + i y of each state
        w_x = np.zeros((eta, NX))
        w_x[:, 4:8] = model.W_nu
        self._w_z = np.ascontiguousarray(np.hstack([w_x, np.eye(eta)]))
        out = np.hstack([np.zeros((NX, 4)), model.A_nu, np.zeros((NX, eta)), model.W_o, model.c[:, None]])
        self._w_vel = np.ascontiguousarray(out[4:8])
        self._w_rest_t = np.ascontiguousarray(out[0:4].T)
        self._zn = [self._V[k, :phi0] for k in range(horizon + 1)]
        self._nu = [self._V[k, 4:NX] for k in range(horizon + 1)]
        self._h = [self._V[k, phi0:phi0 + eta] for k in range(horizon)]
        self._v = [self._V[k] for k in range(horizon)]
        self._cum = np.zeros(horizon, dtype=np.complex128)

    def run(self, x0: np.ndarray, zu: np.ndarray) -> np.ndarray:
        """States from x0 (8,) given the input part of the hidden layer zu (N, eta): W_u u(k) + b."""
        w_z, w_vel = self._w_z, self._w_vel
        zn, nus, hs, vs = self._zn, self._nu, self._h, self._v
        dot, tanh = np.dot, np.tanh
        N = self.horizon
        V, X = self._V, self.X
        self.ZU[:] = zu
        X[0] = x0
        for k in range(N):
            h = hs[k]
            dot(w_z, zn[k], out=h)
            tanh(h, out=h)
            dot(w_vel, vs[k], out=nus[k + 1])
        g, rot, cum = self.g, self.rot, self._cum
        np.dot(V[:N], self._w_rest_t, out=g)  # (dx_b, dy_b, dz, dpsi) per step
        acc = np.add.accumulate  # np.cumsum without its Python wrapper (a tenth of this rollout's time)
        acc(g[:, 2:4], axis=0, out=X[1:, 2:4])  # depth and heading
        X[1:, 2:4] += x0[2:4]
        # The horizontal increments rotated by each step's heading, as complex numbers, then summed.
        np.exp(1j * X[:N, 3], out=rot)
        np.multiply(rot, self._gc, out=cum)
        acc(cum, out=cum)
        np.add(cum, complex(x0[0], x0[1]), out=self._xc[1:])
        return X
