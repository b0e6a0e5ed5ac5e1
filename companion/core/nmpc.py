"""The NN-sQP NMPC: Algorithm 2 of the paper (feasibility-perturbed SQP with a trust region).

Problem (8) with cost (7): sum over the horizon of ||x(k+i) - x_d(k+i)||_Q^2 (i = 1..N, the predicted
states) plus ||tau(k+i)||_R^2 (i = 0..N-1), subject to the DT model, the input box (4a) on tau alone
(tightened by a margin) and the velocity box (4b) on the predicted states (backed off by a margin so
the plant, not only the model, keeps it). The model is fed tau + d_hat, d_hat held over the horizon.

Each SQP iteration linearises the model along the current feasible sequence (eq. 13), condenses the
QP in the step dU = U - U_bar (14), adds the trust region |dU| <= delta * tau_max, solves, rolls the
nonlinear model out and accepts the step only if the rollout is feasible and lowers the cost
(growing delta), otherwise shrinks delta. When the current sequence is itself infeasible (a state
already outside the box, or a disturbance change), the velocity bounds of the QP are relaxed to the
current violation and any step that reduces the violation is accepted (feasibility restoration), so
the controller never locks up on a stale input.

The tick's hot path keeps what it can per horizon and set of thrusters (:class:`_Workspace`): two
rollout buffers that keep the network's activations, so each linearisation is one product on them
(:meth:`NeuralDTModel.jacobians`); the QP built directly in units of tau_max into kept arrays, DAQP
called on them, or (sparse) a CSC pattern built once and a PIQP solver kept between QPs, or (sparse,
``hpipm``) the stages handed to HPIPM's Riccati interior point. The pure builders below
(:func:`build_condensed_qp`, :func:`build_sparse_qp`) state the same QPs plainly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from companion.core.dtmodel import NX, DTModel, InvariantNeuralDTModel, NeuralDTModel
from companion.core.qp import FEASIBILITY_TOL, STRUCTURED, QPError, QPProblem, check_backend, scale_variables, solve
from companion.core.vehicle import VehicleParams

FEAS_TOL = 1e-9
_max = np.maximum.reduce
#: Regularisation of the restoration QP (its objective is the velocity excess in (m/s)^2).
RESTORE_REG = 1e-8
#: How the QP of each SQP iteration is posed: states eliminated (dense, N^2) or kept (banded, N).
FORMULATIONS = ("condensed", "sparse")


#: The longest input delay compensated [s]: beyond it a forward prediction through eq. (3) is a guess.
MAX_INPUT_DELAY_S = 2.0


@dataclass(frozen=True)
class NMPCSettings:
    """Controller configuration (see config/controller.toml).

    Attributes:
        horizon: N, steps of the model's T.
        q_diag: diagonal of Q over (x, y, z, psi, u, v, w, r).
        r_trajectory / r_setpoint: R = r * I in trajectory / set-point phases.
        eps: stop when max_j |dU_j| / tau_max_j <= eps.
        max_iterations: QP solves per tick at most.
        trust_init, trust_min, trust_max: trust-region half-width as a fraction of tau_max.
        trust_grow, trust_shrink: factors on success / rejection.
        input_margin: the input box is tau_max * (1 - input_margin).
        velocity_margin: back-off [m/s, m/s, m/s, rad/s] from the speed limits on the prediction.
        underactuated_velocity_margin: the back-off while a thruster is failed (None: the same). A
            large sway back-off keeps the plant inside (4b) when the sway thruster can counter a
            disturbance jump; without that thruster it cannot be enforced and only hampers tracking.
        qp_backend: qpsolvers backend name.
        formulation: ``condensed`` (dense QP in dU, for small N) or ``sparse`` (dU and dX, banded).
        input_delay_s: time from a state sample to its command acting on the vehicle [s] (state
            uplink + solve + command downlink); the tick plans from the state predicted that far ahead
            (companion/core/autopilot.py). 0: no compensation, the paper's controller.
    """

    horizon: int = 10
    q_diag: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 0.1)
    r_trajectory: float = 1e-5
    r_setpoint: float = 1e-3
    eps: float = 1e-3
    max_iterations: int = 10
    trust_init: float = 0.3
    trust_min: float = 1e-3
    trust_max: float = 2.0
    trust_grow: float = 2.0
    trust_shrink: float = 0.25
    input_margin: float = 0.02
    velocity_margin: tuple[float, float, float, float] = (0.02, 0.006, 0.02, 0.02)
    underactuated_velocity_margin: tuple[float, float, float, float] | None = None
    qp_backend: str = "daqp"
    formulation: str = "condensed"
    input_delay_s: float = 0.0

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if len(self.q_diag) != NX or min(self.q_diag) < 0:
            raise ValueError("q_diag must be 8 non-negative numbers")
        if self.r_trajectory <= 0 or self.r_setpoint <= 0:
            raise ValueError("R weights must be > 0")
        if not 0 < self.trust_min <= self.trust_init <= self.trust_max:
            raise ValueError("need 0 < trust_min <= trust_init <= trust_max")
        if not 0 <= self.input_margin < 1:
            raise ValueError("input_margin must be in [0, 1)")
        if not 0.0 <= self.input_delay_s <= MAX_INPUT_DELAY_S:  # False for NaN too
            raise ValueError(f"input_delay_s must be in [0, {MAX_INPUT_DELAY_S:g}] s, got {self.input_delay_s}")
        check_backend(self.qp_backend)
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {', '.join(FORMULATIONS)}, got {self.formulation!r}")
        if self.qp_backend in STRUCTURED and self.formulation != "sparse":
            raise ValueError(f"QP backend {self.qp_backend} solves the sparse formulation only (formulation = "
                             f"\"sparse\"), got {self.formulation!r}")


@dataclass
class Timings:
    linearize_ms: float = 0.0
    build_qp_ms: float = 0.0
    qp_ms: float = 0.0
    rollout_ms: float = 0.0


@dataclass
class SolveResult:
    """Outcome of one tick.

    Attributes:
        tau: the thrust to apply now (4,) [N, N, N, N m], within the limits.
        plan: the whole input sequence (N, 4) (tau only; d_hat excluded).
        predicted: the model's predicted states (N+1, 8) under the plan.
        iterations: QP solves.
        status: ``converged``, ``max_iterations``, ``trust_region``, ``deadline`` (stopped early, best
            feasible iterate) or ``restoring`` (still infeasible).
        violation: the plan's worst predicted excess over the backed-off velocity box.
        cost: cost (7) of the plan.
    """

    tau: np.ndarray
    plan: np.ndarray
    predicted: np.ndarray
    iterations: int
    status: str
    violation: float
    cost: float
    qp_failures: int = 0
    timings: Timings = field(default_factory=Timings)


class NNSQP:
    """Args:
    model: the DT model (neural or RK4) the prediction uses.
    params: the vehicle (limits).
    settings: controller settings.
    """

    def __init__(self, model: DTModel, params: VehicleParams, settings: NMPCSettings) -> None:
        self.model = model
        self.params = params
        self.settings = settings
        self._tau_limit = params.thrust_limit_array
        self.tau_max = self._tau_limit * (1.0 - settings.input_margin)
        self._v_max_full = params.speed_limit_array - np.asarray(settings.velocity_margin)
        under = settings.underactuated_velocity_margin
        self._v_max_under = self._v_max_full if under is None else params.speed_limit_array - np.asarray(under)
        if np.any(self._v_max_full <= 0) or np.any(self._v_max_under <= 0):
            raise ValueError("velocity_margin leaves no room under the speed limits")
        self.v_max = self._v_max_full
        self.q = np.asarray(settings.q_diag, dtype=float)
        self._failed: frozenset[int] = frozenset()
        self._pending_failed: frozenset[int] | None = None
        self._plan: np.ndarray | None = None  # full (N, 4) tau plan of the last tick
        self._workspaces: dict[tuple, _Workspace] = {}

    # ----- mode and warm start -------------------------------------------------------------
    @property
    def failed_axes(self) -> frozenset[int]:
        return self._failed

    def set_failed_axes(self, axes: set[int] | frozenset[int]) -> None:
        """Thrusters unavailable from the next tick on (1 = sway: the underactuated mode)."""
        axes = frozenset(int(a) for a in axes)
        if any(a not in range(4) for a in axes):
            raise ValueError(f"axes must be in 0..3, got {sorted(axes)}")
        self._pending_failed = axes

    def reset(self) -> None:
        """Forget the warm start (the next tick starts from a feasible initial sequence)."""
        self._plan = None

    def shifted_plan(self) -> np.ndarray | None:
        """Step (i) of Algorithm 2: the previous plan shifted by one, its last input repeated."""
        if self._plan is None:
            return None
        shifted = np.empty_like(self._plan)
        shifted[:-1] = self._plan[1:]
        shifted[-1] = self._plan[-1]
        return shifted

    # ----- the tick --------------------------------------------------------------------------
    def solve(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        d_hat: np.ndarray,
        kind: str = "trajectory",
        u_ref: np.ndarray | None = None,
        offset: np.ndarray | None = None,
        deadline: float | None = None,
    ) -> SolveResult:
        """One tick.

        Args:
            x0: measured state (8,).
            x_ref: reference states (N, 8) for x(k+1), ..., x(k+N).
            d_hat: disturbance estimate (4,), held over the horizon.
            kind: ``trajectory`` or ``setpoint`` (selects R).
            u_ref: desired thrust u_d (N, 4) of cost (7); zero when omitted.
            offset: estimated bias (3,) of the model's position increment per step [m]; positions
                do not feed back into the dynamics, so it shifts x(k+i) by i * offset.
            deadline: ``time.perf_counter()`` value by which to return; the SQP stops before an
                iteration that would not finish in time (judged by the slowest one so far) and returns
                its best feasible iterate (status ``deadline``). None: no deadline.
        """
        s = self.settings
        N = s.horizon
        if x_ref.shape != (N, NX):
            raise ValueError(f"x_ref must be ({N}, {NX}), got {x_ref.shape}")
        if self._pending_failed is not None:  # mode switches happen at a tick boundary
            self._failed, self._pending_failed = self._pending_failed, None
            self.v_max = self._v_max_under if self._failed else self._v_max_full
        ws = self._workspace()
        m, lim, scale, pred = ws.m, ws.lim, ws.scale, ws.pred
        r = s.r_trajectory if kind == "trajectory" else s.r_setpoint
        timings = Timings()
        d_hat = np.asarray(d_hat, dtype=float)
        pred.begin(d_hat)
        v_max, v_max_flat = self.v_max, ws.v_max_flat

        warm = self.shifted_plan()
        u_d = np.zeros((N, m)) if u_ref is None else _clip(np.asarray(u_ref)[:, ws.act], lim)
        # Step (i): the shifted previous plan, or (first tick) the feed-forward of the reference,
        # falling back to zero thrust if that is not feasible.
        U = _clip(warm[:, ws.act], lim) if warm is not None else u_d.copy()

        drift = None if offset is None else ws.steps * np.asarray(offset, dtype=float)[None, :]

        def rollout(slot: int, Ua: np.ndarray) -> np.ndarray:
            t0 = time.perf_counter()
            X = pred.rollout(slot, x0, Ua)
            if drift is not None:
                X[:, :3] += drift
            timings.rollout_ms += 1e3 * (time.perf_counter() - t0)
            return X

        def violation(X: np.ndarray) -> float:
            return max(float(_max(np.abs(X[1:, 4:8]) - v_max, axis=None)), 0.0)

        def cost(X: np.ndarray, Ua: np.ndarray) -> float:
            e = X[1:] - x_ref
            e *= e
            du = (Ua - u_d).ravel()
            return float(e.ravel() @ ws.q_flat) + r * float(du @ du)

        cur = 0  # the rollout slot holding X, the current sequence's prediction
        X = rollout(cur, U)
        viol, J = violation(X), cost(X, U)
        if warm is None and viol > FEAS_TOL:
            U0 = np.zeros((N, m))
            X0 = rollout(1, U0)
            viol0 = violation(X0)
            if viol0 < viol:
                cur, U, X, viol, J = 1, U0, X0, viol0, cost(X0, U0)
        delta = s.trust_init
        iterations, qp_failures = 0, 0
        status = "max_iterations"
        n_u = N * m

        slowest = 0.0  # the longest QP iteration so far [s]
        restore_tried = False
        out_of_time = False
        while iterations < s.max_iterations and not out_of_time:
            t0 = time.perf_counter()
            A, Bs = pred.linearize(cur, X, U)  # Bs: d x / d (dU / tau_max), the scaled input
            t1 = time.perf_counter()
            timings.linearize_ms += 1e3 * (t1 - t0)
            err = (X[1:] - x_ref).ravel()
            xv = X[1:, 4:8].ravel()
            axv = np.abs(xv)
            allowed = np.maximum(v_max_flat, axv)  # relaxed while restoring
            over = axv > v_max_flat + FEAS_TOL
            restore = bool(over.any()) and not restore_tried
            # Restoration step: the first QP of a tick whose plan leaves the box minimises the
            # linearised excess alone, so the vehicle brakes as hard as the trust region allows instead
            # of riding the limit. Later QPs track again within the excess left (an excess that cannot
            # be removed, a failed sway thruster against a sway disturbance, must not stop tracking).
            restore_tried |= restore
            gap = np.where(over, np.sign(xv) * v_max_flat - xv, 0.0) if restore else None
            u_s = U.ravel() / scale  # the current sequence in units of tau_max
            ws.qp.build(A, Bs, err, r, (U - u_d).ravel(), xv, allowed, over if restore else None, gap)
            timings.build_qp_ms += 1e3 * (time.perf_counter() - t1)

            accepted_any = False
            while iterations < s.max_iterations:
                t_it = time.perf_counter()
                if deadline is not None and iterations > 0 and t_it + slowest > deadline:
                    out_of_time = True
                    status = "deadline"
                    break
                iterations += 1
                # Input box intersected with the trust region, in units of tau_max.
                lb = np.maximum(-1.0 - u_s, -delta)
                ub = np.minimum(1.0 - u_s, delta)
                t2 = time.perf_counter()
                try:
                    y = ws.qp.solve(lb, ub)
                except QPError:
                    qp_failures += 1
                    y = None
                timings.qp_ms += 1e3 * (time.perf_counter() - t2)
                if y is None:
                    delta *= s.trust_shrink
                    if delta < s.trust_min:
                        break
                    continue
                step_norm = float(_max(np.abs(y))) if n_u else 0.0
                if step_norm <= s.eps:
                    if restore:
                        break  # nothing to restore by: track instead
                    status = "converged"
                    break
                U_c = U + (y * scale).reshape(N, m)
                np.minimum(np.maximum(U_c, -lim, out=U_c), lim, out=U_c)
                X_c = rollout(1 - cur, U_c)
                viol_c, J_c = violation(X_c), cost(X_c, U_c)
                slowest = max(slowest, time.perf_counter() - t_it)
                if viol <= FEAS_TOL:
                    ok = viol_c <= FEAS_TOL and J_c < J
                elif restore:  # feasibility restoration: any reduction of the excess
                    ok = viol_c < viol - FEAS_TOL
                else:  # infeasible plan: track, never letting the excess grow
                    ok = viol_c <= FEAS_TOL or (viol_c <= viol + FEAS_TOL and J_c < J)
                if ok:
                    cur, U, X, J, viol = 1 - cur, U_c, X_c, J_c, viol_c
                    delta = min(delta * s.trust_grow, s.trust_max)
                    accepted_any = True
                    break
                if restore:
                    break  # one restoration attempt per tick, then track
                delta *= s.trust_shrink
                if delta < s.trust_min:
                    break
            if out_of_time:
                break
            if restore and not accepted_any:
                continue
            if status == "converged" or not accepted_any:
                if not accepted_any and status != "converged":
                    status = "trust_region" if delta < s.trust_min or iterations < s.max_iterations else status
                break
        if viol > FEAS_TOL and status != "deadline":
            status = "restoring"
        plan = np.zeros((N, 4))
        plan[:, ws.act] = U
        self._plan = plan
        tau = _clip(plan[0], self._tau_limit)
        return SolveResult(tau, plan.copy(), X.copy(), iterations, status, viol, J, qp_failures, timings)

    def _workspace(self) -> _Workspace:
        """The constants and buffers of the current horizon and actuated axes (kept across ticks)."""
        act = tuple(j for j in range(4) if j not in self._failed)
        key = (act, self.v_max.tobytes())
        ws = self._workspaces.get(key)
        if ws is None:
            ws = _Workspace(self.model, self.settings, np.array(act, dtype=int), self.tau_max, self.v_max, self.q)
            self._workspaces[key] = ws
        return ws


def _clip(a: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """np.clip(a, -limit, limit) without np.clip's wrapper (a tenth of these ticks' cost is such calls)."""
    return np.minimum(np.maximum(a, -limit), limit)


class _NeuralPredictor:
    """Rollouts and Jacobians of a :class:`NeuralDTModel` on the actuated inputs, from kept buffers.

    Two rollout slots (the current sequence's and a candidate's); each keeps the hidden activations,
    from which the linearisation along it follows in one batched product (no second evaluation).
    """

    def __init__(self, model: NeuralDTModel, N: int, act: np.ndarray, lim: np.ndarray) -> None:
        self.model = model
        self.slots = (model.rollout_workspace(N), model.rollout_workspace(N))
        self._w_u_t = np.ascontiguousarray(model.W_u[:, act].T)  # (m, eta)
        # Inputs W_u[:, act] * tau_max: B comes out in units of the thrust limits.
        self._basis = model.jacobian_basis(model.W_u[:, act] * lim)
        self._zu0 = model.b

    def begin(self, d_hat: np.ndarray) -> None:
        """d_hat is held over the horizon: its part of the hidden layer is one vector per tick."""
        self._zu0 = self.model.W_u @ d_hat + self.model.b

    def rollout(self, slot: int, x0: np.ndarray, Ua: np.ndarray) -> np.ndarray:
        zu = Ua @ self._w_u_t
        zu += self._zu0
        return self.slots[slot].run(x0, zu)

    def linearize(self, slot: int, X: np.ndarray, Ua: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.model.jacobians(self.slots[slot].phi, self._basis)


class _InvariantPredictor(_NeuralPredictor):
    """The same for an :class:`InvariantNeuralDTModel`: its rollouts keep the headings and body-frame
    outputs as well, and the Jacobians rotate the network's (no wrap anywhere)."""

    def __init__(self, model: InvariantNeuralDTModel, N: int, act: np.ndarray, lim: np.ndarray) -> None:
        super().__init__(model, N, act, lim)  # type: ignore[arg-type]
        # One Jacobian buffer, rewritten by each linearisation (the QP copies what it keeps).
        self._out = model.jacobian_buffer(N, len(act))

    def linearize(self, slot: int, X: np.ndarray, Ua: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ro = self.slots[slot]
        return self.model.jacobians(ro.X[:-1, 3], ro.g, ro.phi, self._basis, self._out, ro.rot)


class _GenericPredictor:
    """The same for any :class:`DTModel` (the RK4 baseline): its own rollout and linearisation."""

    def __init__(self, model: DTModel, N: int, act: np.ndarray, lim: np.ndarray) -> None:
        self.model, self.act, self.lim = model, act, lim
        self._full = np.zeros((N, 4))
        self._d = np.zeros(4)

    def begin(self, d_hat: np.ndarray) -> None:
        self._d = d_hat

    def _inputs(self, Ua: np.ndarray) -> np.ndarray:
        self._full[:, self.act] = Ua
        return self._full + self._d

    def rollout(self, slot: int, x0: np.ndarray, Ua: np.ndarray) -> np.ndarray:
        return self.model.rollout(x0, self._inputs(Ua))

    def linearize(self, slot: int, X: np.ndarray, Ua: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A, B, _ = self.model.linearize(X[:-1], self._inputs(Ua))
        return A, B[:, :, self.act] * self.lim


class _Workspace:
    """What the SQP keeps for one horizon and set of actuated axes: constants and buffers."""

    def __init__(self, model: DTModel, settings: NMPCSettings, act: np.ndarray, tau_max: np.ndarray,
                 v_max: np.ndarray, q: np.ndarray) -> None:
        N = settings.horizon
        self.act = act
        self.m = len(act)
        self.lim = tau_max[act]
        self.scale = np.tile(self.lim, N)  # per-variable tau_max, also the input box
        self.v_max_flat = np.tile(v_max, N)
        self.q_flat = np.tile(q, N)
        self.steps = np.arange(N + 1, dtype=float)[:, None]
        predictor = (_InvariantPredictor if isinstance(model, InvariantNeuralDTModel) else
                     _NeuralPredictor if isinstance(model, NeuralDTModel) else _GenericPredictor)
        self.pred = predictor(model, N, act, self.lim)
        if settings.formulation == "condensed":
            qp = _CondensedQP
        else:
            qp = _HpipmQP if settings.qp_backend == "hpipm" else _SparseQP
        self.qp = qp(N, self.m, self.q_flat, self.scale, settings.qp_backend)


class _CondensedQP:
    """QP (14) in y = dU / tau_max with the states eliminated: a dense problem in N m variables.

    H = Gamma' Q Gamma + R, Gamma = d X(1..N) / d y (:func:`condense` in scaled units); the velocity rows
    of Gamma are the two-sided rows allowed - xv >= Gamma_v y >= -allowed - xv. DAQP is called on the
    kept arrays directly; other backends get a :class:`QPProblem`.
    """

    def __init__(self, N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, backend: str) -> None:
        n = N * m
        self.N, self.n, self.backend = N, n, backend
        self.q_flat, self.sqrt_q = q_flat, np.sqrt(q_flat)[:, None]
        self.scale, self.scale2 = scale, scale * scale
        self.gamma = np.zeros((N * NX, n))  # blocks above the diagonal stay zero
        self.Gv = np.empty((4 * N, n))
        self._vel = self.gamma.reshape(N, NX, n)[:, 4:8, :]
        self.bu = np.empty(n + 4 * N)  # DAQP: simple bounds on y first, then the velocity rows
        self.bl = np.empty(n + 4 * N)
        self.sense = np.zeros(n + 4 * N, dtype=np.intc)
        self.H = self.f = None

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None:
        n, gamma, Gv = self.n, self.gamma, self.Gv
        condense(A, Bs, out=gamma)
        Gv.reshape(self.N, 4, n)[:] = self._vel
        if restore_mask is not None:
            Vo = Gv[restore_mask]
            H = Vo.T @ Vo
            H.ravel()[:: n + 1] += RESTORE_REG * self.scale2
            f = -(Vo.T @ gap[restore_mask])
        else:
            Gq = gamma * self.sqrt_q
            H = Gq.T @ Gq
            H.ravel()[:: n + 1] += r * self.scale2
            f = gamma.T @ (self.q_flat * err)
            f += (r * self.scale) * du_ref
        self.H, self.f = H, f
        np.subtract(allowed, xv, out=self.bu[n:])
        np.subtract(-allowed, xv, out=self.bl[n:])

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem:
        n = self.n
        return QPProblem(P=self.H, q=self.f, G=self.Gv, h=self.bu[n:].copy(), lb=lb, ub=ub, hl=self.bl[n:].copy())

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """The step y within lb <= y <= ub; :class:`QPError` when the backend fails."""
        if self.backend != "daqp":
            return solve(self.problem(lb, ub), self.backend).x
        import daqp

        n, bu, bl = self.n, self.bu, self.bl
        bu[:n] = ub
        bl[:n] = lb
        try:
            x, _obj, exitflag, _info = daqp.solve(self.H, self.f, self.Gv, bu, bl, self.sense)
        except Exception as exc:  # noqa: BLE001
            raise QPError(f"raised {type(exc).__name__}: {exc}", self.problem(lb, ub), "daqp") from exc
        if exitflag <= 0:
            raise QPError("no solution (infeasible or not converged)", self.problem(lb, ub), "daqp")
        x = np.asarray(x, dtype=float)
        gx = self.Gv @ x
        excess = max(float(_max(lb - x)), float(_max(x - ub)), float(_max(gx - bu[n:])), float(_max(bl[n:] - gx)))
        if not excess <= FEASIBILITY_TOL:  # also NaN
            raise QPError(f"returned a point that violates the constraints by {excess:.2e}", self.problem(lb, ub),
                          "daqp")
        return x


class _SparseQP:
    """The same QP with the state steps kept, banded, in N (m + 8) variables ordered by stage:
    z = (y_0, dX(1), y_1, dX(2), ...).

    The equality rows dX(i+1) = A_i dX(i) + B_i y_i keep one CSC pattern for the horizon (built once);
    each linearisation writes only its values. PIQP keeps its solver between QPs (``update``: no new
    symbolic factorisation; :data:`PIQP_SETTINGS`). Other backends get a :class:`QPProblem`.
    """

    def __init__(self, N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, backend: str) -> None:
        from scipy import sparse

        w = m + NX  # variables per stage
        n_u, n_x, n = N * m, N * NX, N * w
        self.N, self.m, self.n_u, self.n_x, self.backend = N, m, n_u, n_x, backend
        self.q_flat, self.scale, self.scale2 = q_flat, scale, scale * scale
        stage = np.arange(N)[:, None] * w
        self.iy = (stage + np.arange(m)[None, :]).ravel()  # position of y_i[j] in z, in (i, j) order
        self.ix = (stage + m + np.arange(NX)[None, :]).ravel()  # of dX(i+1)[s], in (i, s) order
        self.vel = (stage + m + np.arange(4, 8)[None, :]).ravel()  # the velocities' positions
        # Equalities dX(i+1) - A_i dX(i) - B_i y_i = 0 (row block i): the CSC pattern once, with each
        # entry's source in [-B (N, 8, m) flattened, -A[1:] (N-1, 8, 8) flattened, ones].
        ib, rb, cb = np.meshgrid(np.arange(N), np.arange(NX), np.arange(m), indexing="ij")
        ia, ra, ca = np.meshgrid(np.arange(1, N), np.arange(NX), np.arange(NX), indexing="ij")
        rows = np.concatenate([(ib * NX + rb).ravel(), (ia * NX + ra).ravel(), np.arange(n_x)])
        cols = np.concatenate([ib * w + cb, (ia - 1) * w + m + ca, self.ix.reshape(N, NX)], axis=None)
        self.n_b, self.n_a = ib.size, ia.size
        label = sparse.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=(n_x, n))
        label.sort_indices()
        self._perm = label.data.astype(np.intp) - 1
        self._src = np.ones(rows.size)
        self.Aeq = sparse.csc_matrix((np.zeros(rows.size), label.indices.copy(), label.indptr.copy()), shape=(n_x, n))
        self.P = sparse.csc_matrix((np.ones(n), np.arange(n), np.arange(n + 1)), shape=(n, n))
        self.c = np.zeros(n)
        self.b = np.zeros(n_x)
        self.lb = np.full(n, -np.inf)
        self.ub = np.full(n, np.inf)
        self._h_sent = np.zeros(n)  # the Hessian diagonal PIQP has
        self._piqp = None
        self._changed = True

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None:
        n_b, n_a, iy, ix = self.n_b, self.n_a, self.iy, self.ix
        src = self._src
        np.negative(Bs.ravel(), out=src[:n_b])
        np.negative(A[1:].ravel(), out=src[n_b:n_b + n_a])
        self.Aeq.data[:] = src[self._perm]
        h, c = self.P.data, self.c
        if restore_mask is not None:
            h[iy] = RESTORE_REG * self.scale2
            h[ix] = RESTORE_REG
            h[self.vel[restore_mask]] = 1.0
            c[:] = 0.0
            c[self.vel[restore_mask]] = -gap[restore_mask]
        else:
            h[iy] = r * self.scale2
            h[ix] = self.q_flat
            c[iy] = (r * self.scale) * du_ref
            c[ix] = self.q_flat * err
        self.lb[self.vel] = -allowed - xv
        self.ub[self.vel] = allowed - xv
        self._changed = True

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem:
        lo, hi = self.lb.copy(), self.ub.copy()
        lo[self.iy], hi[self.iy] = lb, ub
        return QPProblem(P=self.P.copy(), q=self.c.copy(), A=self.Aeq.copy(), b=self.b, lb=lo, ub=hi)

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        if self.backend != "piqp" or not _piqp_kept():
            return solve(self.problem(lb, ub), self.backend).x[self.iy]
        import piqp

        self.lb[self.iy] = lb
        self.ub[self.iy] = ub
        try:
            if self._piqp is None:
                solver = piqp.SparseSolver()
                solver.settings.verbose = False
                for k, v in PIQP_SETTINGS.items():
                    setattr(solver.settings, k, v)
                solver.setup(self.P, self.c, self.Aeq, self.b, None, None, None, self.lb, self.ub)
                self._h_sent[:] = self.P.data
                self._piqp = solver
            elif self._changed:
                new_p = not np.array_equal(self.P.data, self._h_sent)  # only r or restoration changes it
                self._piqp.update(P=self.P if new_p else None, c=self.c, A=self.Aeq, x_l=self.lb, x_u=self.ub)
                if new_p:
                    self._h_sent[:] = self.P.data
            else:
                self._piqp.update(x_l=self.lb, x_u=self.ub)
            self._changed = False
            status = self._piqp.solve()
        except Exception as exc:  # noqa: BLE001
            self._piqp = None
            raise QPError(f"raised {type(exc).__name__}: {exc}", self.problem(lb, ub), "piqp") from exc
        if status != piqp.PIQP_SOLVED:
            raise QPError(f"no solution ({status})", self.problem(lb, ub), "piqp")
        x = np.asarray(self._piqp.result.x, dtype=float)
        excess = max(float(_max(self.lb - x)), float(_max(x - self.ub)), float(_max(np.abs(self.Aeq @ x))))
        if not excess <= FEASIBILITY_TOL:  # also NaN
            raise QPError(f"returned a point that violates the constraints by {excess:.2e}", self.problem(lb, ub),
                          "piqp")
        return x[self.iy]


class _HpipmQP:
    """The sparse QP handed to HPIPM by stage (companion.core.hpipm): a Riccati recursion per
    interior-point iteration, so the cost of a QP grows linearly in N.

    Stage i's input is y_i, its state dX(i) (none at i = 0); the Hessian is diagonal, the velocity bounds
    are bounds on dX. Only what changed is copied in: the dynamics and gradients per linearisation, the
    diagonals when r or the restoration step changes them, the bounds per QP.
    """

    def __init__(self, N: int, m: int, q_flat: np.ndarray, scale: np.ndarray, backend: str) -> None:
        from companion.core.hpipm import StageQP

        self.N, self.m, self.backend = N, m, backend
        self.q_flat, self.scale, self.scale2 = q_flat, scale, scale * scale
        self.h = StageQP(N, m, NX, np.arange(4, 8))
        self._hess_sent = None  # (Qd, Rd) HPIPM has
        self._args = None

    def build(self, A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap) -> None:
        h, N, m = self.h, self.N, self.m
        np.copyto(h.Bt, Bs.transpose(0, 2, 1))
        np.copyto(h.At[1:], A[1:].transpose(0, 2, 1))
        Qd, Rd = h.Qd, h.Rd
        if restore_mask is not None:
            Rd[:] = (RESTORE_REG * self.scale2).reshape(N, m)
            Qd[:] = RESTORE_REG
            qv = np.zeros(4 * N)
            Qd[:, 4:8] = np.where(restore_mask, 1.0, RESTORE_REG).reshape(N, 4)
            qv[restore_mask] = -gap[restore_mask]
            h.q[:] = 0.0
            h.q[:, 4:8] = qv.reshape(N, 4)
            h.r[:] = 0.0
        else:
            Rd[:] = (r * self.scale2).reshape(N, m)
            Qd[:] = self.q_flat.reshape(N, NX)
            np.multiply(self.q_flat, err, out=h.q.reshape(-1))
            np.multiply(r * self.scale, du_ref, out=h.r.reshape(-1))
        np.subtract(-allowed, xv, out=h.lbx.reshape(-1))
        np.subtract(allowed, xv, out=h.ubx.reshape(-1))
        sent = self._hess_sent
        new_h = sent is None or not (np.array_equal(sent[0], Qd) and np.array_equal(sent[1], Rd))
        h.load(hessian=new_h)
        if new_h:
            self._hess_sent = (Qd.copy(), Rd.copy())
        self._args = (A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap)

    def problem(self, lb: np.ndarray, ub: np.ndarray) -> QPProblem:
        """The QP HPIPM was given, as a plain sparse problem in (y, dX) (for errors and tests)."""
        return sparse_step_qp(*self._args, self.q_flat, self.scale, lb, ub)

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        h = self.h
        np.copyto(h.lbu.reshape(-1), lb)
        np.copyto(h.ubu.reshape(-1), ub)
        try:
            h.load_bounds()
            u, x = h.solve()
        except Exception as exc:  # noqa: BLE001
            raise QPError(f"raised {type(exc).__name__}: {exc}", self.problem(lb, ub), "hpipm") from exc
        if h.status != "success":
            raise QPError(f"no solution ({h.status} after {h.iterations} iterations)", self.problem(lb, ub), "hpipm")
        y = u.ravel().copy()
        xv_step = x[:, 4:8].ravel()
        excess = max(float(_max(lb - y)), float(_max(y - ub)), float(_max(h.lbx.ravel() - xv_step)),
                     float(_max(xv_step - h.ubx.ravel())))
        if not excess <= FEASIBILITY_TOL:  # also NaN
            raise QPError(f"returned a point that violates the constraints by {excess:.2e}", self.problem(lb, ub),
                          "hpipm")
        return y


#: PIQP's settings for the kept solver. Its Ruiz equilibration (10 passes per update, an eighth of a QP at
#: N = 160) is skipped: the variables are already in units of order one. Its multistage KKT backend
#: was tried and hit its iteration limit on 5 % of the N = 160 QPs (NN-1), where the default LDL' never did.
PIQP_SETTINGS: dict = {"preconditioner_iter": 0}


@lru_cache(maxsize=1)
def _piqp_kept() -> bool:
    """PIQP's solver object with update() and setup(..., h_l, h_u, x_l, x_u) (PIQP >= 0.6); imported on
    first use, not at start-up."""
    try:
        import piqp
    except ImportError:
        return False
    version = tuple(int(p) for p in piqp.__version__.split(".")[:2] if p.isdigit())
    return version >= (0, 6) and hasattr(piqp.SparseSolver, "update")



def build_condensed_qp(gamma, vel_rows, err, q_flat, r, du_ref, xv, allowed, restore_mask, gap) -> QPProblem:
    """The QP (14) in the step dU = U - U_bar, condensed: the states eliminated through Gamma.

    Args:
        gamma: d X(1..N) / d U (N*8, N*m), from :func:`condense`.
        vel_rows: the rows of gamma that are velocities.
        err: X(1..N) - X_ref flattened (N*8,); q_flat: the diagonal of Q over the horizon.
        r: the input weight; du_ref: U_bar - U_d flattened.
        xv, allowed: the predicted velocities and their (possibly relaxed) bounds, flattened.
        restore_mask: velocity entries to pull back to the box (restoration step) or None.
        gap: per velocity entry, the change that reaches the box.

    The input bounds (box and trust region) are added by :func:`with_input_bounds`.
    """
    n_u = gamma.shape[1]
    V = gamma[vel_rows]
    if restore_mask is not None:
        Vo = V[restore_mask]
        P = Vo.T @ Vo + RESTORE_REG * np.eye(n_u)
        q = -(Vo.T @ gap[restore_mask])
    else:
        P = gamma.T @ (q_flat[:, None] * gamma) + r * np.eye(n_u)
        q = gamma.T @ (q_flat * err) + r * du_ref
    return QPProblem(P=P, q=q, G=V, h=allowed - xv, hl=-allowed - xv)


def build_sparse_qp(A, B, err, q_flat, r, du_ref, xv, allowed, restore_mask, gap) -> QPProblem:
    """The same QP with the state steps dX(1..N) kept as variables: z = (dU, dX).

    dX(i+1) = A_i dX(i) + B_i dU(i) (dX(0) = 0) are equality rows, the velocity constraints become
    bounds on dX, and the Hessian is diagonal: the problem is banded and its size grows linearly in N,
    where the condensed one grows as N^2. Shapes: A (N, 8, 8), B (N, 8, m).
    """
    from scipy import sparse

    N, n, m = B.shape
    n_u, n_x = N * m, N * n
    # Equalities: dX_i - A_i dX_{i-1} - B_i dU_i = 0.
    ib, rb, cb = np.meshgrid(np.arange(N), np.arange(n), np.arange(m), indexing="ij")
    rows_b, cols_b, vals_b = (ib * n + rb).ravel(), (ib * m + cb).ravel(), -B.ravel()
    ia, ra, ca = np.meshgrid(np.arange(1, N), np.arange(n), np.arange(n), indexing="ij")
    rows_a, cols_a, vals_a = (ia * n + ra).ravel(), (n_u + (ia - 1) * n + ca).ravel(), -A[1:].ravel()
    eye = np.arange(n_x)
    Aeq = sparse.csc_matrix((np.concatenate([vals_b, vals_a, np.ones(n_x)]),
                             (np.concatenate([rows_b, rows_a, eye]), np.concatenate([cols_b, cols_a, n_u + eye]))),
                            shape=(n_x, n_u + n_x))
    vel = (np.arange(N)[:, None] * n + np.arange(4, 8)[None, :]).ravel()
    if restore_mask is not None:
        hx = np.full(n_x, RESTORE_REG)
        hx[vel[restore_mask]] = 1.0
        P = sparse.diags(np.concatenate([np.full(n_u, RESTORE_REG), hx])).tocsc()
        qx = np.zeros(n_x)
        qx[vel[restore_mask]] = -gap[restore_mask]
        q = np.concatenate([np.zeros(n_u), qx])
    else:
        P = sparse.diags(np.concatenate([np.full(n_u, r), q_flat])).tocsc()
        q = np.concatenate([r * du_ref, q_flat * err])
    lb, ub = np.full(n_u + n_x, -np.inf), np.full(n_u + n_x, np.inf)
    lb[n_u + vel], ub[n_u + vel] = -allowed - xv, allowed - xv
    return QPProblem(P=P, q=q, A=Aeq, b=np.zeros(n_x), lb=lb, ub=ub)


def sparse_step_qp(A, Bs, err, r, du_ref, xv, allowed, restore_mask, gap, q_flat, scale, lb, ub) -> QPProblem:
    """The sparse QP in the SQP's variables: y = dU / tau_max (``Bs`` = B tau_max) and dX, with
    lb <= y <= ub; :func:`build_sparse_qp` in physical units, scaled by :func:`scale_variables`."""
    m = Bs.shape[2]
    base = build_sparse_qp(A, Bs / scale[:m], err, q_flat, r, du_ref, xv, allowed, restore_mask, gap)
    d = np.concatenate([scale, np.ones(len(q_flat))])
    return scale_variables(with_input_bounds(base, lb * scale, ub * scale), d)


def with_input_bounds(base: QPProblem, lb_u: np.ndarray, ub_u: np.ndarray) -> QPProblem:
    """``base`` with the bounds on dU (the first variables) set; bounds on other variables kept."""
    if base.lb is None:
        return QPProblem(base.P, base.q, base.G, base.h, lb_u, ub_u, base.A, base.b, base.hl)
    k = len(lb_u)
    return QPProblem(base.P, base.q, base.G, base.h, np.concatenate([lb_u, base.lb[k:]]),
                     np.concatenate([ub_u, base.ub[k:]]), base.A, base.b, base.hl)


def condense(A: np.ndarray, B: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Sensitivity of the stacked states x(1..N) to the stacked inputs u(0..N-1) along eq. (13).

    Block (i, j) is A_i ... A_{j+1} B_j for j <= i, zero above the diagonal. Shapes: A (N, n, n),
    B (N, n, m) -> (N n, N m). ``out``: an array of that shape to write into (its blocks above the
    diagonal must be zero; they are not written).
    """
    N, n, m = B.shape
    gamma = np.zeros((N * n, N * m)) if out is None else out
    gamma[0:n, 0:m] = B[0]
    for i in range(1, N):
        rows = slice(i * n, (i + 1) * n)
        np.matmul(A[i], gamma[(i - 1) * n : i * n, : i * m], out=gamma[rows, : i * m])
        gamma[rows, i * m : (i + 1) * m] = B[i]
    return gamma
