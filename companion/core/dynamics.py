"""Continuous-time 4-DOF AUV model x_dot = f(x, tau, d) of eq. (3).

The one implementation of the physics: the training-data generator, the RK4 baseline and the SITL
plant all call :func:`f`. State order (x, y, z, psi, u, v, w, r), NED with z down, velocities in the
body frame; the disturbance d enters exactly like the input tau, so callers pass ``tau + d``.
"""

from __future__ import annotations

import numpy as np

from companion.core.vehicle import VehicleParams


class Dynamics:
    """Vectorised right-hand side of eq. (3) for one vehicle.

    Args:
        params: the vehicle (Table 1).
    """

    def __init__(self, params: VehicleParams) -> None:
        self.params = params
        self._inv_mass = 1.0 / params.mass_array
        self._mx, self._my = params.mass[0], params.mass[1]
        self._lin = params.linear_damping_array
        self._quad = params.quadratic_damping_array
        # Restoring force on the heave axis (W - B) [N]; negative means net buoyancy (rises).
        self._restoring = np.array([0.0, 0.0, params.weight - params.buoyancy, 0.0])

    def __call__(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Evaluate f.

        Args:
            x: state(s), shape (..., 8).
            tau: combined input tau + d [N, N, N, N m], shape (..., 4).

        Returns:
            x_dot, shape (..., 8).
        """
        x = np.asarray(x, dtype=float)
        tau = np.asarray(tau, dtype=float)
        psi, u, v, w, r = x[..., 3], x[..., 4], x[..., 5], x[..., 6], x[..., 7]
        c, s = np.cos(psi), np.sin(psi)
        out = np.empty(np.broadcast_shapes(x.shape, tau.shape[:-1] + (8,)))
        # Kinematics, eq. (1).
        out[..., 0] = u * c - v * s
        out[..., 1] = u * s + v * c
        out[..., 2] = w
        out[..., 3] = r
        # Kinetics, eq. (2) solved for nu_dot: Coriolis (incl. added mass), damping D(nu) nu,
        # restoring (W - B on heave), combined input tau + d.
        nu = x[..., 4:8]
        rhs = (self._lin + self._quad * np.abs(nu)) * nu + self._restoring + tau
        rhs[..., 0] += self._my * v * r
        rhs[..., 1] -= self._mx * u * r
        rhs[..., 3] += (self._mx - self._my) * u * v
        out[..., 4:8] = rhs * self._inv_mass
        return out

    def inverse(self, x: np.ndarray, nu_dot: np.ndarray) -> np.ndarray:
        """The combined input tau + d that gives body acceleration ``nu_dot`` (..., 4) at ``x`` (..., 8).

        Eq. (2) solved for tau: the feed-forward u_d of the reference in cost (7).
        """
        x = np.asarray(x, dtype=float)
        u, v, r = x[..., 4], x[..., 5], x[..., 7]
        nu = x[..., 4:8]
        rest = (self._lin + self._quad * np.abs(nu)) * nu + self._restoring
        rest[..., 0] += self._my * v * r
        rest[..., 1] -= self._mx * u * r
        rest[..., 3] += (self._mx - self._my) * u * v
        return np.asarray(nu_dot) / self._inv_mass - rest

    def jacobian(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic (df/dx, df/dtau) at one point, shapes (8, 8) and (8, 4)."""
        _, _, _, psi, u, v, w, r = np.asarray(x, dtype=float)
        p = self.params
        c, s = np.cos(psi), np.sin(psi)
        mx, my, mz, iz = p.mass
        a = np.zeros((8, 8))
        a[0, 3], a[0, 4], a[0, 5] = -u * s - v * c, c, -s
        a[1, 3], a[1, 4], a[1, 5] = u * c - v * s, s, c
        a[2, 6] = 1.0
        a[3, 7] = 1.0
        dd = self._lin + 2.0 * self._quad * np.abs(np.array([u, v, w, r]))
        a[4, 4], a[4, 5], a[4, 7] = dd[0] / mx, my * r / mx, my * v / mx
        a[5, 4], a[5, 5], a[5, 7] = -mx * r / my, dd[1] / my, -mx * u / my
        a[6, 6] = dd[2] / mz
        a[7, 4], a[7, 5], a[7, 7] = (mx - my) * v / iz, (mx - my) * u / iz, dd[3] / iz
        b = np.zeros((8, 4))
        b[4:, :] = np.diag(self._inv_mass)
        return a, b
