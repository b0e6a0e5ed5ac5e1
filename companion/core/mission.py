"""A mission: an ordered list of phases, each a trajectory or a set-point with a virtual reference.

The runner is a small state machine driven by the control loop: :meth:`MissionRunner.update` checks
completion of the current phase at each tick and starts the next one (its clock starts then);
:meth:`MissionRunner.horizon` gives the reference over the MPC horizon.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.core.references import SetpointReference, SetpointSpec, TrajectoryReference, TrajectorySpec

PhaseSpec = TrajectorySpec | SetpointSpec
HOLD = -1


def phase_kind(spec: PhaseSpec) -> str:
    return "trajectory" if isinstance(spec, TrajectorySpec) else "setpoint"


@dataclass(frozen=True)
class Mission:
    name: str
    phases: tuple[PhaseSpec, ...]
    start_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw: float = 0.0
    #: Station-keeping at the start before the first phase [s], so that the disturbance estimate has
    #: converged when the mission's clock starts (the paper's vehicle is "initially at rest").
    hold_s: float = 0.0


@dataclass
class PhaseEvent:
    """A phase transition: ``kind`` is ``started``, ``completed`` or ``failed``."""

    kind: str
    index: int
    name: str
    t: float
    reason: str = ""


@dataclass
class MissionRunner:
    mission: Mission
    index: int = -2  # -2 not started, HOLD (-1) station-keeping before the first phase
    phase_start: float = 0.0
    reference: TrajectoryReference | SetpointReference | None = None
    finished: bool = False
    failed: bool = False
    events: list[PhaseEvent] = field(default_factory=list)

    @property
    def spec(self) -> PhaseSpec:
        if self.index == HOLD:
            return SetpointSpec("hold", tuple(self.mission.start_position), 1.0, 1.0, 1.0, self.mission.hold_s)
        return self.mission.phases[self.index]

    @property
    def kind(self) -> str:
        return "setpoint" if self.index == HOLD else phase_kind(self.spec)

    def start(self, t: float, x: np.ndarray) -> list[PhaseEvent]:
        if self.mission.hold_s > 0:
            self.index = HOLD
            self.phase_start = t
            hold = SetpointSpec("hold", tuple(self.mission.start_position), 1.0, 1.0, 1.0, self.mission.hold_s)
            self.reference = SetpointReference(hold, np.asarray(self.mission.start_position), self.mission.start_yaw)
            ev = PhaseEvent("started", HOLD, "hold", t)
            self.events.append(ev)
            return [ev]
        return self._begin(0, t, x)

    def _begin(self, index: int, t: float, x: np.ndarray) -> list[PhaseEvent]:
        self.index = index
        self.phase_start = t
        spec = self.spec
        if isinstance(spec, TrajectorySpec):
            self.reference = TrajectoryReference(spec)
        else:
            self.reference = SetpointReference(spec, x[:3], float(x[3]))
        ev = PhaseEvent("started", index, spec.name, t)
        self.events.append(ev)
        return [ev]

    def local_time(self, t: float) -> float:
        return t - self.phase_start

    def update(self, t: float, x: np.ndarray) -> list[PhaseEvent]:
        """Advance the phase machine at tick time ``t`` [s] with the measured state ``x``."""
        if self.finished or self.index < HOLD:
            return []
        if self.index == HOLD:
            if self.local_time(t) < self.mission.hold_s - 1e-9:
                return []
            ev = PhaseEvent("completed", HOLD, "hold", t)
            self.events.append(ev)
            return [ev, *self._begin(0, t, x)]
        spec, tau = self.spec, self.local_time(t)
        done, failed, reason = False, False, ""
        if isinstance(spec, TrajectorySpec):
            done = tau >= spec.duration_s - 1e-9
        else:
            dist = float(np.linalg.norm(np.asarray(x[:3]) - np.asarray(spec.target)))
            done = dist <= spec.tolerance
            if not done and tau >= spec.timeout_s:
                failed, reason = True, f"target not reached within {spec.timeout_s:g} s (distance {dist:.2f} m)"
        if failed:
            self.finished = self.failed = True
            ev = PhaseEvent("failed", self.index, spec.name, t, reason)
            self.events.append(ev)
            return [ev]
        if not done:
            return []
        events = [PhaseEvent("completed", self.index, spec.name, t)]
        self.events.append(events[0])
        if self.index + 1 < len(self.mission.phases):
            events += self._begin(self.index + 1, t, x)
        else:
            self.finished = True
        return events

    def horizon(self, t: float, N: int, T: float, psi_branch: float) -> np.ndarray:
        """Reference states (N, 8) at t + T, ..., t + N T (the current phase extended past its end)."""
        assert self.reference is not None
        tau = self.local_time(t) + T * np.arange(1, N + 1)
        return self.reference.states(tau, psi_branch)

    def references(self, t: float, N: int, T: float, psi_branch: float,
                   h: float = 1e-2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Everything a tick needs from the reference, from one evaluation of the phase's expressions.

        Returns the horizon states (N, 8) at t + T, ..., t + N T, their body-frame accelerations
        (N, 4) by central differences of step ``h``, and the reference now (8,). The times are
        evaluated in increasing order, so the heading is continuous from now along the horizon.
        """
        assert self.reference is not None
        now = self.local_time(t)
        tau = now + T * np.arange(1, N + 1)
        lo = np.maximum(tau - h, 0.0)
        pts = np.concatenate([[now], np.stack([lo, tau, tau + h], axis=1).ravel()])
        S = self.reference.states(pts, psi_branch)
        trip = S[1:].reshape(N, 3, 8)
        accel = (trip[:, 2, 4:8] - trip[:, 0, 4:8]) / (tau + h - lo)[:, None]
        return trip[:, 1].copy(), accel, S[0].copy()

    def horizon_accel(self, t: float, N: int, T: float, psi_branch: float, h: float = 1e-2) -> np.ndarray:
        """Body-frame reference accelerations (N, 4) at the horizon times (central differences)."""
        assert self.reference is not None
        tau = self.local_time(t) + T * np.arange(1, N + 1)
        ahead = self.reference.states(tau + h, psi_branch)[:, 4:8]
        behind = self.reference.states(np.maximum(tau - h, 0.0), psi_branch)[:, 4:8]
        return (ahead - behind) / (tau + h - np.maximum(tau - h, 0.0))[:, None]

    def reference_now(self, t: float, psi_branch: float) -> np.ndarray:
        assert self.reference is not None
        return self.reference.states(np.array([self.local_time(t)]), psi_branch)[0]
