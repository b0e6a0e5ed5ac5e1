"""Integrators of eq. (3) with the input held constant over the step (zero-order hold).

* :func:`integrate_accurate`: scipy ``solve_ivp`` (RK45, the counterpart of MATLAB's ode45) at tight
  tolerances: the reference used for training targets and for checking everything else.
* :func:`integrate_rk4`: fixed-step classical RK4, vectorised over a batch: the SITL plant and the
  RK4 baseline DT model of Table 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from companion.core.dynamics import Dynamics


@dataclass(frozen=True)
class AccurateSettings:
    """Tolerances of the reference integrator (scipy's RK45)."""

    method: str = "RK45"
    rtol: float = 1e-10
    atol: float = 1e-12


def integrate_accurate(
    dyn: Dynamics, x0: np.ndarray, tau: np.ndarray, duration: float, settings: AccurateSettings = AccurateSettings()
) -> np.ndarray:
    """State after ``duration`` [s] from ``x0`` (8,) with combined input ``tau`` (4,) held."""
    tau = np.asarray(tau, dtype=float)
    sol = solve_ivp(
        lambda _t, x: dyn(x, tau),
        (0.0, float(duration)),
        np.asarray(x0, dtype=float),
        method=settings.method,
        rtol=settings.rtol,
        atol=settings.atol,
    )
    if not sol.success:
        raise RuntimeError(f"accurate integration failed: {sol.message}")
    return sol.y[:, -1]


def rk4_step(dyn: Dynamics, x: np.ndarray, tau: np.ndarray, h: float) -> np.ndarray:
    """One classical RK4 step of length ``h`` [s]; batched over leading axes."""
    k1 = dyn(x, tau)
    k2 = dyn(x + 0.5 * h * k1, tau)
    k3 = dyn(x + 0.5 * h * k2, tau)
    k4 = dyn(x + h * k3, tau)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def substeps(duration: float, h: float) -> int:
    """Number of equal RK4 substeps of at most ``h`` covering ``duration``."""
    if duration <= 0 or h <= 0:
        raise ValueError(f"duration and step must be > 0, got {duration}, {h}")
    return max(1, int(np.ceil(duration / h - 1e-9)))


def integrate_rk4(dyn: Dynamics, x0: np.ndarray, tau: np.ndarray, duration: float, h: float) -> np.ndarray:
    """State after ``duration`` [s] by equal RK4 substeps no longer than ``h`` [s]."""
    n = substeps(duration, h)
    step = duration / n
    x = np.asarray(x0, dtype=float)
    tau = np.asarray(tau, dtype=float)
    for _ in range(n):
        x = rk4_step(dyn, x, tau, step)
    return x
