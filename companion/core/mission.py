"""A mission: an ordered list of phases, each a trajectory or a set-point with a virtual reference.

The runner is a small state machine driven by the control loop: :meth:`MissionRunner.update` checks
completion of the current phase at each tick and starts the next one (its clock starts then);
:meth:`MissionRunner.horizon` gives the reference over the MPC horizon.

Phases: :class:`TrajectorySpec` (analytic, completes at its duration), :class:`SetpointSpec` (virtual
reference to a target; completes ``hold_s`` after reaching it), :class:`PathSpec` (a path through
mission items, built at phase begin; "setpoint" kind once its reference has ended, completes ``hold_s``
after the vehicle is within tolerance of the end) and :class:`StreamSpec` (live setpoints, never
completes). Phases built from MAVLink mission items (companion.core.plan) report the items they reach
as "reached" events; :attr:`MissionRunner.current_item` is the next item not yet reached.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.core.references import (
    BrakeReference,
    PathReference,
    PathSpec,
    Reference,
    SetpointReference,
    SetpointSpec,
    StreamSpec,
    TrajectoryReference,
    TrajectorySpec,
    TrajectoryStream,
    world_velocity,
)

PhaseSpec = TrajectorySpec | SetpointSpec | PathSpec | StreamSpec
HOLD = -1


def phase_kind(spec: PhaseSpec) -> str:
    """The phase's NMPC formulation while it moves (a path's stop hold is "setpoint": MissionRunner.kind)."""
    return "setpoint" if isinstance(spec, SetpointSpec) else "trajectory"


def phase_items(spec: PhaseSpec) -> tuple[int, ...]:
    """The mission items a phase reports reached, in order."""
    if isinstance(spec, PathSpec):
        return spec.items
    if isinstance(spec, SetpointSpec):
        return spec.items
    return ()


def _phase_item(spec: PhaseSpec) -> int | None:
    if isinstance(spec, PathSpec):
        return spec.item
    if isinstance(spec, SetpointSpec) and spec.items:
        return spec.items[0]
    return None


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
    """A phase transition: ``kind`` is ``started``, ``completed``, ``failed`` or ``reached``.

    ``item``: the mission item: for ``reached`` the item reached (once per item; ``reason`` names it),
    for the others the phase's stop item (None for phases not built from mission items).
    """

    kind: str
    index: int
    name: str
    t: float
    reason: str = ""
    item: int | None = None


@dataclass
class MissionRunner:
    mission: Mission
    index: int = -2  # -2 not started, HOLD (-1) station-keeping before the first phase
    phase_start: float = 0.0
    reference: TrajectoryReference | SetpointReference | PathReference | TrajectoryStream | None = None
    finished: bool = False
    failed: bool = False
    events: list[PhaseEvent] = field(default_factory=list)
    # Per phase: when its target / stop was first reached (vehicle time), the next path mark, whether a
    # path's reference has ended. Per mission: the items reached.
    _reached_at: float | None = field(default=None, init=False, repr=False)
    _next_mark: int = field(default=0, init=False, repr=False)
    _path_ended: bool = field(default=False, init=False, repr=False)
    _reached: set[int] = field(default_factory=set, init=False, repr=False)
    _items: tuple[int, ...] | None = field(default=None, init=False, repr=False)
    # What follows the current phase on the horizon's timeline (built once per phase; see references()).
    _ahead: list[tuple[float, Reference]] | None = field(default=None, init=False, repr=False)
    _begins: np.ndarray = field(default_factory=lambda: np.zeros(1), init=False, repr=False)

    @property
    def items(self) -> tuple[int, ...]:
        """Every mission item of the mission's phases, in order."""
        if self._items is None:
            self._items = tuple(seq for spec in self.mission.phases for seq in phase_items(spec))
        return self._items

    @property
    def current_item(self) -> int | None:
        """The next mission item not yet reached (MISSION_CURRENT); None when none is left or none exists."""
        for seq in self.items:
            if seq not in self._reached:
                return seq
        return None

    @property
    def spec(self) -> PhaseSpec:
        if self.index == HOLD:
            return SetpointSpec("hold", tuple(self.mission.start_position), 1.0, 1.0, 1.0, self.mission.hold_s)
        return self.mission.phases[self.index]

    @property
    def kind(self) -> str:
        if self.index == HOLD or (isinstance(self.spec, PathSpec) and self._path_ended):
            return "setpoint"
        return phase_kind(self.spec)

    def start(self, t: float, x: np.ndarray) -> list[PhaseEvent]:
        if self.mission.hold_s > 0:
            self.index = HOLD
            self.phase_start = t
            hold = SetpointSpec("hold", tuple(self.mission.start_position), 1.0, 1.0, 1.0, self.mission.hold_s)
            self.reference = SetpointReference(hold, np.asarray(self.mission.start_position), self.mission.start_yaw)
            self._ahead = None
            ev = PhaseEvent("started", HOLD, "hold", t)
            self.events.append(ev)
            return [ev]
        return self._begin(0, t, x)

    def _begin(self, index: int, t: float, x: np.ndarray, clock: float | None = None) -> list[PhaseEvent]:
        """Phase ``index`` begins at tick ``t`` from state ``x``; its clock from ``clock`` (default t)."""
        self.index = index
        self.phase_start = t if clock is None else min(float(clock), t)
        self._reached_at = None
        self._next_mark = 0
        self._path_ended = False
        self._ahead = None
        spec = self.spec
        if isinstance(spec, StreamSpec):
            spec.stream.seed(x[:3], float(x[3]))
            self.reference = spec.stream
        else:
            self.reference = _reference(spec, np.asarray(x, dtype=float))
        ev = PhaseEvent("started", index, spec.name, t, item=_phase_item(spec))
        self.events.append(ev)
        return [ev, *self._marks(self.local_time(t), t)]

    def _reach(self, seqs, t: float) -> list[PhaseEvent]:
        out = []
        for seq in seqs:
            if seq in self._reached:
                continue
            self._reached.add(seq)
            out.append(PhaseEvent("reached", self.index, self.spec.name, t, f"item {seq}", item=seq))
        self.events.extend(out)
        return out

    def _arrive(self, dist: float, tolerance: float, hold_s: float, items, t: float) -> tuple[bool, list[PhaseEvent]]:
        """Within ``tolerance`` for the first time, the hold begins; done ``hold_s`` after that, and only
        then are the items reached (ArduPilot's MISSION_ITEM_REACHED: the item is done, its hold too)."""
        if self._reached_at is None and dist <= tolerance:
            self._reached_at = t
        done = self._reached_at is not None and t - self._reached_at >= hold_s - 1e-9
        return done, (self._reach(items, t) if done else [])

    def _marks(self, tau: float, t: float) -> list[PhaseEvent]:
        """"reached" events of a path's items whose marks the reference has passed by phase time tau."""
        ref = self.reference
        if not isinstance(ref, PathReference):
            return []
        due = []
        while self._next_mark < len(ref.marks) and ref.marks[self._next_mark][0] <= tau + 1e-9:
            due.append(ref.marks[self._next_mark][1])
            self._next_mark += 1
        return self._reach(due, t)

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
            # A phase that ends at a fixed time hands over at that time, not at the tick that sees it:
            # the next phase's clock runs from there, as the horizon's timeline expected.
            return [ev, *self._begin(0, t, x, clock=self.phase_start + self.mission.hold_s)]
        spec, tau = self.spec, self.local_time(t)
        done, failed, reason = False, False, ""
        events: list[PhaseEvent] = []
        if isinstance(spec, TrajectorySpec):
            done = tau >= spec.duration_s - 1e-9
        elif isinstance(spec, PathSpec):
            ref = self.reference
            assert isinstance(ref, PathReference)
            events += self._marks(tau, t)
            if tau >= ref.duration_s - 1e-9:
                self._path_ended = True
                dist = float(np.linalg.norm(np.asarray(x[:3]) - ref.end))
                done, arrived = self._arrive(dist, spec.tolerance, spec.hold_s, spec.final_items, t)
                events += arrived
                if self._reached_at is None and tau >= ref.duration_s + spec.timeout_s:
                    failed = True
                    reason = (f"end of the path not reached {spec.timeout_s:g} s after its reference ended "
                              f"(distance {dist:.2f} m)")
        elif isinstance(spec, SetpointSpec):
            dist = float(np.linalg.norm(np.asarray(x[:3]) - np.asarray(spec.target)))
            done, arrived = self._arrive(dist, spec.tolerance, spec.hold_s, spec.items, t)
            events += arrived
            if self._reached_at is None and tau >= spec.timeout_s:
                failed, reason = True, f"target not reached within {spec.timeout_s:g} s (distance {dist:.2f} m)"
        if failed:
            self.finished = self.failed = True
            ev = PhaseEvent("failed", self.index, spec.name, t, reason, item=_phase_item(spec))
            self.events.append(ev)
            return [*events, ev]
        if not done:
            return events
        ev = PhaseEvent("completed", self.index, spec.name, t, item=_phase_item(spec))
        self.events.append(ev)
        events.append(ev)
        if self.index + 1 < len(self.mission.phases):
            end = self._fixed_end(self.index)
            events += self._begin(self.index + 1, t, x, clock=None if end is None else self.phase_start + end)
        else:
            self.finished = True
        return events

    # ----- the references as one timeline ------------------------------------------------------------
    def _fixed_end(self, index: int) -> float | None:
        """Phase-local time at which phase ``index`` (HOLD: the start hold) ends, when that is fixed by
        time alone (a trajectory's duration, the start hold); None when it ends on the vehicle's state."""
        if index == HOLD:
            return self.mission.hold_s
        spec = self.mission.phases[index]
        return spec.duration_s if isinstance(spec, TrajectorySpec) else None

    def _timeline(self) -> list[tuple[float, Reference]]:
        """What the horizon follows from the current phase's start: (begin, reference) segments in the
        current phase's local time, the current phase first.

        A phase whose end is fixed in time is followed by the next phase as it will begin there (built
        from the reference's end state, as :meth:`_begin` will build it from the vehicle's), and so on
        while ends are fixed; after the last phase, its end state brought to rest. A phase that ends on the
        vehicle's state (a set-point, a path's stop, a stream) holds its own end until it does. No phase
        is ever evaluated past its end.
        """
        if self._ahead is None:
            assert self.reference is not None
            segs: list[tuple[float, Reference]] = [(0.0, self.reference)]
            index, begin, ref = self.index, 0.0, self.reference
            for _ in range(8):  # phases shorter than a horizon chain; 8 covers any sensible mission
                end = self._fixed_end(index)
                if end is None:
                    break
                state = ref.states(np.array([end]), 0.0)[0]
                begin += end
                index += 1
                if index >= len(self.mission.phases):
                    segs.append((begin, BrakeReference(state[:3], world_velocity(state), float(state[3]))))
                    break
                ref = _reference(self.mission.phases[index], state)
                segs.append((begin, ref))
            self._ahead = segs
            self._begins = np.array([b for b, _ in segs])
        return self._ahead

    def _states(self, tau: np.ndarray, psi_branch: float, group: np.ndarray | None = None) -> np.ndarray:
        """Reference states at current-phase local times ``tau`` along the timeline. ``group``: per point,
        the time that picks its segment (default the point itself), so a difference stencil stays in one."""
        segs = self._timeline()
        key = tau if group is None else group
        if len(segs) == 1 or float(key.max()) < segs[1][0]:  # all within the current phase (most ticks)
            return segs[0][1].states(tau, psi_branch)
        which = np.searchsorted(self._begins, key, side="right") - 1
        which = np.maximum(which, 0)
        out = np.empty((len(tau), 8))
        branch = psi_branch
        for j in range(int(which.max()) + 1):
            begin, ref = segs[j]
            if j > 0:  # the heading continues from where the segment before ended
                prev_begin, prev = segs[j - 1]
                branch = float(prev.states(np.array([begin - prev_begin]), branch)[0, 3])
            sel = which == j
            if sel.any():
                out[sel] = ref.states(np.maximum(tau[sel] - begin, 0.0), branch)
        return out

    def horizon(self, t: float, N: int, T: float, psi_branch: float) -> np.ndarray:
        """Reference states (N, 8) at t + T, ..., t + N T along the timeline (:meth:`_timeline`)."""
        assert self.reference is not None
        tau = self.local_time(t) + T * np.arange(1, N + 1)
        return self._states(tau, psi_branch)

    def references(self, t: float, N: int, T: float, psi_branch: float,
                   h: float = 1e-2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Everything a tick needs from the reference, from one evaluation of the timeline.

        Returns the horizon states (N, 8) at t + T, ..., t + N T, their body-frame accelerations
        (N, 4) by central differences of step ``h`` (taken within the segment of each step, one-sided
        at its start), and the reference now (8,). The times are evaluated in increasing order, so the
        heading is continuous from now along the horizon.
        """
        assert self.reference is not None
        now = self.local_time(t)
        tau = now + T * np.arange(1, N + 1)
        segs = self._timeline()
        if len(segs) == 1 or float(tau[-1]) < segs[1][0]:
            lo = np.maximum(tau - h, 0.0)
        else:  # not across a join: from the segment's own begin
            begins = self._begins
            lo = np.maximum(tau - h, begins[np.maximum(np.searchsorted(begins, tau, side="right") - 1, 0)])
        pts = np.empty(1 + 3 * N)  # now, then (tau - h, tau, tau + h) per step
        pts[0] = now
        pts[1::3] = lo
        pts[2::3] = tau
        pts[3::3] = tau + h
        group = np.empty_like(pts)
        group[0] = now
        group[1::3] = group[2::3] = group[3::3] = tau
        S = self._states(pts, psi_branch, group)
        trip = S[1:].reshape(N, 3, 8)
        accel = (trip[:, 2, 4:8] - trip[:, 0, 4:8]) / (tau + h - lo)[:, None]
        return trip[:, 1].copy(), accel, S[0].copy()

    def horizon_accel(self, t: float, N: int, T: float, psi_branch: float, h: float = 1e-2) -> np.ndarray:
        """Body-frame reference accelerations (N, 4) at the horizon times (central differences)."""
        return self.references(t, N, T, psi_branch, h)[1]

    def reference_now(self, t: float, psi_branch: float) -> np.ndarray:
        assert self.reference is not None
        return self._states(np.array([self.local_time(t)]), psi_branch)[0]


def _reference(spec: PhaseSpec, state: np.ndarray) -> Reference:
    """Phase ``spec``'s reference as it begins from ``state`` (8,): the vehicle's when the phase begins,
    the previous phase's end on the horizon's timeline. A live stream's is unknown ahead: come to rest."""
    if isinstance(spec, TrajectorySpec):
        return TrajectoryReference(spec)
    if isinstance(spec, PathSpec):
        return PathReference(spec, state[:3], float(state[3]))
    if isinstance(spec, StreamSpec):
        return BrakeReference(state[:3], world_velocity(state), float(state[3]))
    return SetpointReference(spec, state[:3], float(state[3]), world_velocity(state))
