"""One control tick, independent of any transport: mission phases, disturbance estimate, NN-sQP.

The companion process (over MAVLink or CAN) and the in-process simulation both drive this object:
``tick(t, x)`` with the vehicle's clock and state in, the thrust out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from companion.core.dtmodel import DTModel
from companion.core.dynamics import Dynamics
from companion.core.estimation import InputDisturbanceObserver
from companion.core.mission import Mission, MissionRunner, PhaseEvent
from companion.core.nmpc import NNSQP, NMPCSettings, SolveResult
from companion.core.vehicle import VehicleParams


@dataclass
class TickOutput:
    tau: np.ndarray
    reference: np.ndarray
    phase: int
    phase_name: str
    kind: str
    d_hat: np.ndarray
    solve_ms: float
    result: SolveResult | None
    events: list[PhaseEvent] = field(default_factory=list)
    finished: bool = False


class Autopilot:
    def __init__(
        self,
        model: DTModel,
        params: VehicleParams,
        settings: NMPCSettings,
        mission: Mission,
        observer_gain: float,
        observer_bound: tuple[float, ...],
        mpc=None,
    ) -> None:
        self.model = model
        self.params = params
        self.settings = settings
        # ``mpc``: any object with NNSQP's solve / set_failed_axes / reset / advance_plan (a benchmark peer).
        self.mpc = mpc if mpc is not None else NNSQP(model, params, settings)
        self.dynamics = Dynamics(params)
        self.observer = InputDisturbanceObserver(model, observer_gain, np.asarray(observer_bound))
        self.runner = MissionRunner(mission)
        self.failed_axes: set[int] = set()

    def set_failed_axes(self, axes: set[int]) -> None:
        self.failed_axes = set(axes)
        self.mpc.set_failed_axes(axes)

    def set_mission(self, mission: Mission) -> None:
        """Fly ``mission`` from the next tick (its clock starts then); the disturbance estimate stays."""
        self.runner = MissionRunner(mission)
        self.mpc.reset()

    def reconfigure(self, settings: NMPCSettings) -> None:
        """New controller settings (horizon, weights, backend...) from the next tick."""
        if settings == self.settings:
            return
        self.settings = settings
        self.mpc = NNSQP(self.model, self.params, settings)
        if self.failed_axes:
            self.mpc.set_failed_axes(self.failed_axes)

    def fallback(self, x: np.ndarray | None = None) -> np.ndarray:
        """The thrust of a tick that could not solve (in time): the previous plan, shifted by one.

        ``x``: the tick's state, when known and finite, so the observer's next prediction stays right.
        """
        tau = self.mpc.advance_plan()
        if x is not None and np.all(np.isfinite(x)):
            self.observer.applied(x, tau)
        else:
            self.observer.forget()
        return tau

    def resume(self) -> None:
        """After a gap in the ticks (failsafe, lost samples): no stale warm start or prediction."""
        self.mpc.reset()
        self.observer.forget()

    def tick(self, t: float, x: np.ndarray, budget_s: float | None = None) -> TickOutput:
        """Compute the thrust for the state ``x`` (8,) measured at vehicle time ``t`` [s].

        ``budget_s``: wall time the solve may take [s] (None: unbounded, as in lockstep).
        """
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(x)):
            raise ValueError("state is not finite")
        events: list[PhaseEvent] = []
        if self.runner.index < -1:
            events += self.runner.start(t, x)
        else:
            events += self.runner.update(t, x)
        runner = self.runner
        if runner.finished:
            self.observer.applied(x, np.zeros(4))
            return TickOutput(np.zeros(4), np.full(8, np.nan), runner.index, runner.spec.name, runner.kind,
                              self.observer.d_hat.copy(), 1e3 * (time.perf_counter() - t0), None, events, True)
        d_hat = self.observer.update(x)
        N, T = self.settings.horizon, self.model.T
        x_ref, accel, ref_now = runner.references(t, N, T, float(x[3]))
        # Feed-forward u_d: the thrust that makes the model follow the reference, less the disturbance.
        u_ref = self.dynamics.inverse(x_ref, accel) - d_hat
        deadline = None if budget_s is None else t0 + budget_s
        result = self.mpc.solve(x, x_ref, d_hat, runner.kind, u_ref, self.observer.offset, deadline)
        self.observer.applied(x, result.tau)
        return TickOutput(result.tau, ref_now, runner.index, runner.spec.name, runner.kind, d_hat,
                          1e3 * (time.perf_counter() - t0), result, events)
