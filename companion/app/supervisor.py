"""The supervisor: modes, failsafes, solver health and the deadline fallback as one state machine.

Pure: no sockets, no threads, no clock. Events go in (:meth:`Supervisor.step`), actions come out, and
the control loop carries the actions out (``companion run`` and the in-process ``simulate`` alike,
so failsafes and fallbacks run in both). Every decision the process makes about *whether* to fly is
here; *how* to fly is the autopilot's.

- **Failsafe** (:class:`NoState` / :class:`StateBack`): no usable state, whatever the reason, is
  neutral thrust (the vehicle is buoyant and rises) until a good sample comes back; the warm start
  and the observer's prediction are then dropped (:class:`ResumeNeutral`).
- **Solver health** (:class:`Solved`): after ``swap_after`` ticks in a row without a usable solve the
  QP backend is swapped once, to the first installed one the registry offers for the formulation;
  after ``safe_after`` the vehicle goes to safe mode (neutral), where a solve is tried every
  ``safe_retry`` ticks and the first good one ends it. A "restoring" solve (:func:`solve_failure`,
  soft: its QPs solved, the plan still leaves the speed box) is a failed solve too, counted, and it
  brings safe mode when at least ``soft_share`` of the last ``soft_window`` solves failed.
- **The tick** (:meth:`Supervisor.plan_tick`): idle (not armed, no plan), fallback (the last solve
  still running: the shifted previous plan goes out on time), neutral (safe mode between retries), or
  solve.
- **Modes** (:meth:`Supervisor.mode_request`): a mode the companion has, AUTO only with a mission to
  fly, MISSION_START only armed.
- **A run that cannot go on** (:class:`Disarmed`, :class:`Restarted` with ``start_run``): it ends, with
  its reason (:class:`EndRun`), so that ``companion run --start`` exits non-zero.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.protocol.enums import MavResult, MavSeverity, Mode

#: The modes in which thrust goes out (when armed, with a plan).
FLYING_MODES = frozenset({Mode.AUTO, Mode.GUIDED, Mode.SURFACE, Mode.POSHOLD})


# ----- events ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NoState:
    """No usable state: ``reason`` (stale, not finite, the clock backwards, a gap in lockstep)."""

    reason: str


@dataclass(frozen=True)
class StateBack:
    """A good sample, after whatever came before."""


@dataclass(frozen=True)
class Solved:
    """A tick's solve: ``usable`` (finite, not every QP failed, converged or stopped at a feasible
    iterate), or not (raised, overran, garbage, "restoring": :func:`solve_failure`).

    ``soft``: a failure whose QPs solved, the SQP's plan still outside the speed box ("restoring"):
    no backend would do better, so it counts towards safe mode by its share of the recent solves, not
    towards the swap. ``backend`` is the one in force; ``alternatives`` the installed ones the
    registry would swap to, in order (companion.solvers.registry.fallback_order; only read when
    ``usable`` is False)."""

    usable: bool
    backend: str = ""
    alternatives: tuple[str, ...] = ()
    soft: bool = False


@dataclass(frozen=True)
class Disarmed:
    """The vehicle is disarmed: ``by`` is "ground station" or "itself"."""

    by: str


@dataclass(frozen=True)
class Restarted:
    """The vehicle restarted (its clock back near zero, disarmed)."""

    last_t: float
    new_t: float


@dataclass(frozen=True)
class PilotInput:
    """Beside an autopilot: a ground station's sticks off neutral (``what``), seen on the router."""

    src: str
    what: str


@dataclass(frozen=True)
class AutopilotLeft:
    """Beside an autopilot: it no longer takes our thrust as meant (its mode changed; ``why``)."""

    why: str


@dataclass(frozen=True)
class Stopped:
    """Beside an autopilot: a ground station asked the companion to let go (MANUAL to its component)."""

    by: str


Event = NoState | StateBack | Solved | Disarmed | Restarted | PilotInput | AutopilotLeft | Stopped


# ----- actions --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Text:
    """A STATUSTEXT (and an event of the run)."""

    text: str
    severity: int


@dataclass(frozen=True)
class Count:
    """Add one to a counter of the run's summary."""

    name: str


@dataclass(frozen=True)
class ResumeNeutral:
    """Drop the warm start and the observer's prediction; nothing acted meanwhile."""


@dataclass(frozen=True)
class SwapBackend:
    backend: str


@dataclass(frozen=True)
class SetMode:
    mode: Mode


@dataclass(frozen=True)
class EndRun:
    """The run cannot go on (a ``--start`` mission that can no longer complete)."""

    reason: str


@dataclass(frozen=True)
class Release:
    """Beside an autopilot: give the sticks back (release the override channels, MANUAL, nothing sent
    until engaged again); ``reason`` is said when the companion was flying."""

    reason: str
    always: bool = False  # said even when the companion was not flying (its own failsafe)


Action = Text | Count | ResumeNeutral | SwapBackend | SetMode | EndRun | Release

#: SolveResult.status (companion/core/nmpc.py) of a plan that may be flown: converged, or stopped early at
#: a feasible iterate (docs/mavlink.md's status codes 0-2). "restoring" (the plan still leaves the speed
#: box) and any other status are failed solves.
FLYABLE_STATUSES = frozenset({"converged", "trust_region", "max_iterations", "deadline"})


def solve_failure(result) -> str | None:
    """Whether a tick's SolveResult is a failed solve: None when it is not (a result of None, a tick with
    nothing to solve, is not); "hard" when there is no plan to fly (the thrust not finite, every QP
    failed, a status nmpc.py does not have); "soft" when the QPs solved and the plan still leaves the
    speed box (status "restoring")."""
    if result is None:
        return None
    if not np.all(np.isfinite(result.tau)) or 0 < result.iterations <= result.qp_failures:
        return "hard"
    if result.status == "restoring":
        return "soft"
    return None if result.status in FLYABLE_STATUSES else "hard"


def solve_usable(result) -> bool:
    """Whether a tick's SolveResult can be flown (:func:`solve_failure` finds no failure)."""
    return solve_failure(result) is None


# What plan_tick decides.
IDLE, FALLBACK, NEUTRAL, SOLVE = "idle", "fallback", "neutral", "solve"


@dataclass
class Supervisor:
    """The state machine (see the module doc). Its attributes are its state; only :meth:`step`,
    :meth:`plan_tick` and :meth:`mode_request` change them. Not thread-safe: the control loop owns it."""

    swap_after: int = 3
    safe_after: int = 6
    safe_retry: int = 5
    start_run: bool = False  # ``companion run --start``: a mission that cannot complete ends the run
    #: Beside an autopilot (the onboard profile): the pilot's to take over, so every failsafe, safe
    #: mode, pilot input and change of the autopilot's mode or armed state releases (:class:`Release`)
    #: instead of holding neutral, and control comes back only when engaged again.
    beside: bool = False
    failsafe: str | None = None
    safe_mode: str | None = None
    bad_ticks: int = 0
    backend_swapped: bool = False
    ended: str | None = None
    #: Safe mode also when at least ``soft_share`` of the last ``soft_window`` solves failed, whatever the
    #: failure (a "restoring" one too). In the bundled SITL's runs a healthy NN-2 flight has up to 9 of
    #: 40 (docs/reliability.md, "Solver faults").
    soft_window: int = 40
    soft_share: float = 0.5
    recent: deque = field(default_factory=deque)  # True for each failed solve of the last soft_window

    def step(self, event: Event) -> list[Action]:
        """Take one event; the actions to carry out, in order."""
        if isinstance(event, NoState):
            if self.failsafe is not None:
                return []
            self.failsafe = event.reason
            if self.beside:
                return [Count("failsafe_events"), Release(f"failsafe: {event.reason}", always=True)]
            return [Count("failsafe_events"),
                    Text(f"failsafe: {event.reason}: neutral thrust", MavSeverity.CRITICAL)]
        if isinstance(event, StateBack):
            if self.failsafe is None:
                return []
            reason, self.failsafe = self.failsafe, None
            if self.beside:
                return [Text(f"failsafe cleared ({reason}): the pilot has control; engage to fly again",
                             MavSeverity.NOTICE), ResumeNeutral()]
            return [Text(f"failsafe cleared ({reason}): control resumed", MavSeverity.NOTICE), ResumeNeutral()]
        if isinstance(event, PilotInput):
            return [Release(f"pilot input from {event.src} ({event.what})")] if self.beside else []
        if isinstance(event, Stopped):
            return [Release(f"MANUAL asked by {event.by}")] if self.beside else []
        if isinstance(event, AutopilotLeft):
            return [Release(event.why)] + self._end(event.why) if self.beside else []
        if isinstance(event, Solved):
            return self._solved(event)
        if isinstance(event, Disarmed):
            why = "disarmed by the ground station" if event.by == "the ground station" else \
                f"the vehicle disarmed {event.by}"
            released: list[Action] = [Release(why)] if self.beside else []
            return released + self._end(f"disarmed by {event.by}: the mission cannot complete"
                             if event.by == "the ground station" else
                             f"the vehicle disarmed {event.by}: the mission cannot complete")
        if isinstance(event, Restarted):
            actions: list[Action] = [
                Text(f"vehicle restarted (clock {event.last_t:.1f} s -> {event.new_t:.1f} s): MANUAL; AUTO "
                     f"resumes the mission", MavSeverity.CRITICAL), SetMode(Mode.MANUAL)]
            return actions + self._end("the vehicle restarted (disarmed): the --start mission cannot resume")
        raise TypeError(f"not an event: {event!r}")

    def _end(self, reason: str) -> list[Action]:
        if not self.start_run or self.ended is not None:
            return []
        self.ended = reason
        return [EndRun(reason)]

    def _solved(self, ev: Solved) -> list[Action]:
        self.recent.append(not ev.usable)
        while len(self.recent) > self.soft_window:
            self.recent.popleft()
        if ev.usable:
            actions: list[Action] = []
            if self.safe_mode is not None:
                actions.append(Text(f"solver recovered ({ev.backend}): control resumed", MavSeverity.NOTICE))
                self.recent.clear()
            self.safe_mode = None
            self.bad_ticks = 0
            return actions
        actions = [Count("solver_failures")]
        failed = sum(self.recent)
        if ev.soft:  # restoring: its QPs solved; only the share of failed solves counts
            if failed < self.soft_share * self.soft_window or self.safe_mode is not None:
                return actions
            self.safe_mode = f"{failed} of the last {len(self.recent)} solves failed"
            return actions + self._safe_mode_actions()
        self.bad_ticks += 1
        if self.bad_ticks == self.swap_after and not self.backend_swapped:
            others = [b for b in ev.alternatives if b != ev.backend]
            if others:
                self.backend_swapped = True
                actions += [SwapBackend(others[0]),
                            Text(f"QP backend {ev.backend} failing: switched to {others[0]}", MavSeverity.ERROR)]
        if self.safe_mode is None and (self.bad_ticks >= self.safe_after or
                                       failed >= self.soft_share * self.soft_window):
            self.safe_mode = f"{self.bad_ticks} ticks without a usable solve" if self.bad_ticks >= self.safe_after \
                else f"{failed} of the last {len(self.recent)} solves failed"
            actions += self._safe_mode_actions()
        return actions

    def _safe_mode_actions(self) -> list[Action]:
        if self.beside:  # released: an event, not a state (engaging again starts afresh)
            actions: list[Action] = [Count("safe_mode_events"), Release(f"safe mode: {self.safe_mode}")]
            self.safe_mode, self.bad_ticks = None, 0
            self.recent.clear()
            return actions
        return [Count("safe_mode_events"), Text(f"safe mode: {self.safe_mode}: neutral thrust", MavSeverity.CRITICAL)]

    def plan_tick(self, active: bool, solve_running: bool, ticks: int) -> str:
        """What this tick does: IDLE, FALLBACK (the last solve still runs), NEUTRAL (safe mode, except
        every ``safe_retry``-th tick of the run's ``ticks``) or SOLVE."""
        if not active:
            return IDLE
        if solve_running:
            return FALLBACK
        if self.safe_mode is not None and ticks % self.safe_retry:
            return NEUTRAL
        return SOLVE

    @staticmethod
    def mode_request(mode: int, modes: dict[int, str], auto_why: str | None = None) -> tuple[int, str]:
        """A ground station's mode: (MAV_RESULT, why when refused). ``auto_why``: why AUTO has nothing
        to fly (None when it has)."""
        if mode not in modes:
            names = ", ".join(f"{n} {m}" for m, n in modes.items())
            return MavResult.FAILED, f"No such mode {mode}: {names}"
        if mode == Mode.AUTO and auto_why is not None:
            return MavResult.DENIED, f"AUTO refused: {auto_why}"
        return MavResult.ACCEPTED, ""

    @staticmethod
    def mission_start(armed: bool, why: str | None = None) -> tuple[int, str]:
        """MISSION_START: (MAV_RESULT, why when refused); ``why``: why the mission cannot be flown."""
        if not armed:
            return MavResult.DENIED, "MISSION_START refused: arm first"
        if why is not None:
            return MavResult.DENIED, f"MISSION_START refused: {why}"
        return MavResult.ACCEPTED, ""
