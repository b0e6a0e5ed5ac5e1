"""The NMPC a user would otherwise write: CasADi, multiple shooting, RK4 on the continuous model, IPOPT.

A benchmark peer only (``pip install casadi``, the ``bench`` extra); the companion never imports it.
Same cost (7), the same tightened input box (4a) and backed-off velocity box (4b), the same references,
feed-forward and disturbance estimate as the NN-sQP, but the *true* model of eq. (3) integrated by RK4
with ``substeps`` steps per T, and IPOPT warm-started from the previous solution, shifted.
"""

from __future__ import annotations

import time

import numpy as np

from companion.core.nmpc import NMPCSettings, SolveResult, Timings
from companion.core.vehicle import VehicleParams


class CasadiNMPC:
    def __init__(self, params: VehicleParams, settings: NMPCSettings, T: float, substeps: int = 4) -> None:
        import casadi as ca

        self.params, self.settings, self.T = params, settings, T
        N = settings.horizon
        self.N = N
        mx, my, mz, iz = params.mass
        lin, quad = params.linear_damping, params.quadratic_damping
        rest = params.weight - params.buoyancy

        x = ca.SX.sym("x", 8)
        tau = ca.SX.sym("tau", 4)
        psi, u, v, w, r = x[3], x[4], x[5], x[6], x[7]
        nu = [u, v, w, r]
        damp = [(lin[i] + quad[i] * ca.fabs(nu[i])) * nu[i] for i in range(4)]
        xdot = ca.vertcat(
            u * ca.cos(psi) - v * ca.sin(psi), u * ca.sin(psi) + v * ca.cos(psi), w, r,
            (damp[0] + my * v * r + tau[0]) / mx,
            (damp[1] - mx * u * r + tau[1]) / my,
            (damp[2] + rest + tau[2]) / mz,
            (damp[3] + (mx - my) * u * v + tau[3]) / iz,
        )
        f = ca.Function("f", [x, tau], [xdot])
        h = T / substeps
        xk = x
        for _ in range(substeps):
            k1 = f(xk, tau)
            k2 = f(xk + h / 2 * k1, tau)
            k3 = f(xk + h / 2 * k2, tau)
            k4 = f(xk + h * k3, tau)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        F = ca.Function("F", [x, tau], [xk])

        X = ca.SX.sym("X", 8, N + 1)
        U = ca.SX.sym("U", 4, N)
        x0 = ca.SX.sym("x0", 8)
        xref = ca.SX.sym("xref", 8, N)
        uref = ca.SX.sym("uref", 4, N)
        d = ca.SX.sym("d", 4)
        rw = ca.SX.sym("rw")
        Q = ca.diag(ca.DM(settings.q_diag))
        J = 0
        g = [X[:, 0] - x0]
        for k in range(N):
            e = X[:, k + 1] - xref[:, k]
            du = U[:, k] - uref[:, k]
            J += ca.mtimes([e.T, Q, e]) + rw * ca.dot(du, du)
            g.append(X[:, k + 1] - F(X[:, k], U[:, k] + d))
        self.solver = ca.nlpsol("nmpc", "ipopt", {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J,
                                                  "g": ca.vertcat(*g),
                                                  "p": ca.vertcat(x0, ca.vec(xref), ca.vec(uref), d, rw)},
                                {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
                                 "ipopt.warm_start_init_point": "yes", "ipopt.tol": 1e-8,
                                 "ipopt.acceptable_tol": 1e-6, "ipopt.max_iter": 200})
        tau_max = params.thrust_limit_array * (1.0 - settings.input_margin)
        v_max = params.speed_limit_array - np.asarray(settings.velocity_margin)
        nx = 8 * (N + 1)
        lbx, ubx = np.full(nx + 4 * N, -np.inf), np.full(nx + 4 * N, np.inf)
        for k in range(1, N + 1):
            lbx[8 * k + 4: 8 * k + 8], ubx[8 * k + 4: 8 * k + 8] = -v_max, v_max
        lbx[nx:], ubx[nx:] = -np.tile(tau_max, N), np.tile(tau_max, N)
        self.lbx, self.ubx = lbx, ubx
        self.ng = 8 * (N + 1)
        self._prev = None
        self.failed_axes = frozenset()

    def set_failed_axes(self, axes) -> None:
        if axes:
            raise NotImplementedError("the CasADi peer is fully actuated only")

    def reset(self) -> None:
        self._prev = None

    def solve(self, x0, x_ref, d_hat, kind="trajectory", u_ref=None, offset=None, deadline=None) -> SolveResult:
        N = self.N
        t0 = time.perf_counter()
        s = self.settings
        r = s.r_trajectory if kind == "trajectory" else s.r_setpoint
        u_ref = np.zeros((N, 4)) if u_ref is None else np.asarray(u_ref)
        p = np.concatenate([x0, x_ref.ravel(), u_ref.ravel(), d_hat, [r]])
        if self._prev is None:
            Xg = np.vstack([x0, x_ref]).ravel()
            Ug = np.clip(u_ref, self.lbx[8 * (N + 1):].reshape(N, 4), self.ubx[8 * (N + 1):].reshape(N, 4)).ravel()
            args = {"x0": np.concatenate([Xg, Ug])}
        else:
            sol = self._prev
            Xp = np.asarray(sol["x"]).ravel()[: 8 * (N + 1)].reshape(N + 1, 8)
            Up = np.asarray(sol["x"]).ravel()[8 * (N + 1):].reshape(N, 4)
            Xg = np.vstack([x0, Xp[2:], Xp[-1:]]).ravel()
            Ug = np.vstack([Up[1:], Up[-1:]]).ravel()
            args = {"x0": np.concatenate([Xg, Ug]), "lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
        sol = self.solver(p=p, lbx=self.lbx, ubx=self.ubx, lbg=np.zeros(self.ng), ubg=np.zeros(self.ng), **args)
        self._prev = sol
        z = np.asarray(sol["x"]).ravel()
        X = z[: 8 * (N + 1)].reshape(N + 1, 8)
        U = z[8 * (N + 1):].reshape(N, 4)
        stats = self.solver.stats()
        lim = self.params.thrust_limit_array
        tau = np.clip(np.nan_to_num(U[0]), -lim, lim)
        timings = Timings(qp_ms=1e3 * (time.perf_counter() - t0))
        return SolveResult(tau, U.copy(), X, int(stats.get("iter_count", 0)),
                           "converged" if stats.get("success") else str(stats.get("return_status")),
                           0.0, float(sol["f"]), 0, timings)
