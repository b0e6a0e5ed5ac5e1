"""RK4 on the continuous model (eq. 3): the baseline of Table 2."""

from __future__ import annotations

import numpy as np

from companion.core.dtmodel.base import NU, NX
from companion.core.dynamics import Dynamics
from companion.core.integrators import rk4_step, substeps


class RK4DTModel:
    """x(k+1) by RK4 on eq. (3) with ``n`` equal substeps over ``T`` (Table 2 baseline).

    Jacobians of the step are computed by the chain rule through the RK4 stages.
    """

    def __init__(self, dynamics: Dynamics, T: float, h: float) -> None:
        self.dynamics = dynamics
        self.T = float(T)
        self.n = substeps(T, h)
        self.h = self.T / self.n

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        for _ in range(self.n):
            x = rk4_step(self.dynamics, x, u, self.h)
        return x

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        X = np.empty((U.shape[0] + 1, NX))
        X[0] = x0
        for k in range(U.shape[0]):
            X[k + 1] = self.step(X[k], U[k])
        return X

    def _step_jac(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f, h = self.dynamics, self.h
        ax, bx = np.eye(NX), np.zeros((NX, NU))
        for _ in range(self.n):
            x1 = x
            k1 = f(x1, u)
            a1, b1 = f.jacobian(x1, u)
            x2 = x + 0.5 * h * k1
            k2 = f(x2, u)
            a2, b2 = f.jacobian(x2, u)
            d2x, d2u = a2 @ (np.eye(NX) + 0.5 * h * a1), a2 @ (0.5 * h * b1) + b2
            x3 = x + 0.5 * h * k2
            k3 = f(x3, u)
            a3, b3 = f.jacobian(x3, u)
            d3x, d3u = a3 @ (np.eye(NX) + 0.5 * h * d2x), a3 @ (0.5 * h * d2u) + b3
            x4 = x + h * k3
            k4 = f(x4, u)
            a4, b4 = f.jacobian(x4, u)
            d4x, d4u = a4 @ (np.eye(NX) + h * d3x), a4 @ (h * d3u) + b4
            sx = np.eye(NX) + (h / 6.0) * (a1 + 2 * d2x + 2 * d3x + d4x)
            su = (h / 6.0) * (b1 + 2 * d2u + 2 * d3u + d4u)
            x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            bx = sx @ bx + su
            ax = sx @ ax
        return x, ax, bx

    def step_and_input_jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        return self.step(x, u), self.linearize(x[None, :], u[None, :])[1][0]

    def linearize(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = X.shape[0]
        A, B, hv = np.empty((n, NX, NX)), np.empty((n, NX, NU)), np.empty((n, NX))
        for k in range(n):
            xn, A[k], B[k] = self._step_jac(X[k], U[k])
            hv[k] = xn - A[k] @ X[k] - B[k] @ U[k]
        return A, B, hv
