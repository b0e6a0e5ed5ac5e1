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
(:meth:`NeuralDTModel.jacobians`); the QP built directly in units of tau_max into kept arrays, with the
step QP chosen by the formulation and what the backend takes (companion/core/step_qp.py: DAQP on the
kept arrays, or (sparse) a CSC pattern built once and a PIQP solver kept between QPs, or the stages
handed to HPIPM's Riccati interior point; backends from companion.solvers.registry). The pure builders
there (:func:`build_condensed_qp`, :func:`build_sparse_qp`) state the same QPs plainly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from companion.core.dtmodel import NX, DTModel, InvariantNeuralDTModel, NeuralDTModel
from companion.core.step_qp import (  # noqa: F401 - the builders and step QPs, re-exported as they were
    RESTORE_REG,
    CondensedStepQP,
    SparseStepQP,
    StageStepQP,
    build_condensed_qp,
    build_sparse_qp,
    condense,
    sparse_step_qp,
    step_qp,
    with_input_bounds,
)
from companion.core.vehicle import VehicleParams
from companion.solvers import QPError, registry

FEAS_TOL = 1e-9
_max = np.maximum.reduce
#: How the QP of each SQP iteration is posed: states eliminated (dense, N^2) or kept (banded, N).
FORMULATIONS = registry.FORMULATIONS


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
        qp_backend: QP backend name (companion.solvers.registry: an installed one that solves the
            formulation).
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
        # An uninstalled backend, or one that does not solve the formulation: a ValueError saying so.
        registry.check_formulation(self.qp_backend, self.formulation)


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
        self._tau_max_base = self.tau_max  # the box before the headroom and the efficiency
        self._tau_max_full = self.tau_max  # less the headroom (set_headroom)
        self._limit_full = self._tau_limit
        self._eta = np.ones(4)
        self._pending_efficiency: np.ndarray | None = None
        self._pending_headroom: np.ndarray | None = None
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

    def set_efficiency(self, eta: np.ndarray) -> None:
        """Each axis delivers the share ``eta`` (4,) of its command from the next tick on (a degraded
        thruster, core/faults.py): the plan is in the thrust that acts, u = eta tau, inside the box
        eta tau_max, and the caller sends u / eta. All ones: the healthy vehicle."""
        eta = np.asarray(eta, dtype=float)
        if eta.shape != (4,) or not np.all((eta > 0.0) & (eta <= 1.0)):
            raise ValueError(f"efficiency must be 4 values in (0, 1], got {eta.tolist()}")
        self._pending_efficiency = eta.copy()

    def set_headroom(self, headroom: np.ndarray) -> None:
        """Keep ``headroom`` (4,) [N, N, N, N m] of each axis's box free, from the next tick on, for what the
        caller adds to the command after the solve (the fault detector's dither, core/faults.py: whole
        only where the command leaves room for it): the box is (tau_max - headroom) * eta. Zeros: none."""
        h = np.asarray(headroom, dtype=float)
        if h.shape != (4,) or not np.all(np.isfinite(h) & (h >= 0.0) & (h < self._tau_max_base)):
            raise ValueError(f"headroom must be 4 values in [0, tau_max), tau_max {self._tau_max_base.tolist()}, "
                             f"got {h.tolist()}")
        self._pending_headroom = h.copy()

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
        if self._pending_efficiency is not None or self._pending_headroom is not None:
            if self._pending_efficiency is not None:
                self._eta, self._pending_efficiency = self._pending_efficiency, None
            if self._pending_headroom is not None:
                self._tau_max_full = self._tau_max_base - self._pending_headroom
                self._pending_headroom = None
            eta = self._eta
            self.tau_max, self._tau_limit = self._tau_max_full * eta, self._limit_full * eta
            if self._plan is not None:
                self._plan = _clip(self._plan, self.tau_max)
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
        key = (act, self.v_max.tobytes(), self.tau_max.tobytes())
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
        self.qp = step_qp(N, self.m, self.q_flat, self.scale, settings.formulation, settings.qp_backend)


#: The step QPs' old names (companion/core/step_qp.py).
_CondensedQP, _SparseQP, _HpipmQP = CondensedStepQP, SparseStepQP, StageStepQP
