"""Per-motor health from ESC telemetry, and what it leaves of each thrust axis (no I/O).

The source is whatever the vehicle's ESCs report: ArduPilot's ESC_TELEMETRY_1_TO_4 / 5_TO_8 / 9_TO_12
(rpm and a packet count per ESC) or DroneCAN's ``uavcan.equipment.esc.Status`` (rpm per ``esc_index``).
The caller feeds it, on the vehicle's clock:

- :meth:`EscState.report`: one motor's rpm (and count, where the message has one) at time t;
- :meth:`EscState.command`: the normalised axis demand (4,) the companion sent at time t, which the
  vehicle file's ``[thrusters]`` table (:class:`~companion.core.vehicle.ThrusterTable`) turns into each
  motor's commanded output ``o = factors @ demand``;
- :meth:`EscState.update`: the decisions since the last call.

A motor is **failed** when

- *it does not turn*: reports of ``|rpm| < rpm_min`` for ``confirm_s`` (the first and the last of them
  at least that far apart), each taken while its commanded output had been above ``command_min`` of
  full scale for ``spinup_s`` (time to spin up; a healthy thruster inside its deadband does not
  turn, so ``command_min`` sits above ArduSub's 25 us = 1/16); or
- *its reports stop*: no fresh report for ``stale_s`` while another motor's come on (a fresh report
  is one whose count or rpm changed: ArduPilot repeats an ESC's last data in its slot, and fills the
  slots of ESCs without telemetry with zeros; a message without a count, DroneCAN's, is fresh).

It is **healthy** again when a fresh report says it turns (``|rpm| >= rpm_min``). A motor that has
never sent a fresh report has no telemetry: it is neither failed nor counted as reporting
(:attr:`EscState.reporting` is true only when every motor of the table has telemetry).

Per axis, ``eta = sum(|factor|, healthy motors) / sum(|factor|, all motors)``: the share of the axis's
allocation still there. One motor per axis (the paper's vehicle) gives 1 or 0; a vectored frame that
loses one of four horizontal thrusters keeps 0.75 of surge, sway and yaw. ``eta == 0`` is a failed axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.vehicle import ThrusterTable

HEALTHY, FAILED = "healthy", "failed"
AXIS_NAMES = ("X", "Y", "Z", "N")
NOT_TURNING, STOPPED, TURNING = "not turning", "reports stopped", "turning"


@dataclass(frozen=True)
class EscSettings:
    """Attributes:
    rpm_min: below this |rpm| a motor does not turn [rpm].
    command_min: a motor's commanded output above this share of full scale should make it turn.
    spinup_s: how long the command must have been above ``command_min`` before a report counts [s].
    confirm_s: how long a motor must read still while commanded before it is failed [s].
    stale_s: a motor without a fresh report this long while others' come on is failed [s].
    """

    rpm_min: float = 100.0
    command_min: float = 0.1
    spinup_s: float = 0.3
    confirm_s: float = 0.5
    stale_s: float = 3.0

    def __post_init__(self) -> None:
        for name in ("rpm_min", "command_min", "spinup_s", "confirm_s", "stale_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not 0 < self.command_min <= 1:
            raise ValueError(f"command_min must be in (0, 1], got {self.command_min!r}")
        if self.stale_s <= 0:
            raise ValueError(f"stale_s must be > 0, got {self.stale_s!r}")


@dataclass(frozen=True)
class EscDecision:
    """A motor's state changed at vehicle time ``t``; ``eta`` is every axis's share after it."""

    t: float
    esc: int
    state: str
    why: str
    eta: tuple[float, float, float, float]

    @property
    def text(self) -> str:
        """The STATUSTEXT (at most 50 characters): the motor, why, and the axes it leaves short."""
        short = [(AXIS_NAMES[i], e) for i, e in enumerate(self.eta) if e < 1.0]
        failed = "".join(a for a, e in short if e == 0.0)
        part = [f"{a} {e:.2f}" for a, e in short if e > 0.0]
        axes = " ".join(([f"{failed} failed"] if failed else []) + part) or "all axes whole"
        return f"ESC {self.esc} {self.state} ({self.why}): {axes}"[:50]


class _Motor:
    __slots__ = ("esc", "state", "rpm", "count", "last_fresh", "has_telemetry", "still_since", "cmd_on_since",
                 "reports")

    def __init__(self, esc: int) -> None:
        self.esc = esc
        self.state = HEALTHY
        self.rpm: float | None = None
        self.count: int | None = None
        self.last_fresh = -math.inf
        self.has_telemetry = False
        self.still_since: float | None = None  # first of the still-while-commanded reports in a row
        self.cmd_on_since: float | None = None  # since when its command has been above command_min
        self.reports = 0


class EscState:
    """The motors of ``table`` and their health from ESC telemetry (see the module doc)."""

    def __init__(self, table: ThrusterTable, settings: EscSettings | None = None) -> None:
        self.table = table
        self.settings = settings if settings is not None else EscSettings()
        self._matrix = table.matrix
        self._abs = np.abs(self._matrix)
        self._total = self._abs.sum(axis=0)  # > 0 on every axis (the table's check)
        self._motors = [_Motor(e) for e in table.esc]
        self._by_esc = {e: i for i, e in enumerate(table.esc)}
        #: Every decision so far (the run summary's).
        self.decisions: list[EscDecision] = []
        #: Reports for an ESC index the table does not have (ignored).
        self.unknown_reports = 0
        self._pending: list[EscDecision] = []

    # ----- inputs -------------------------------------------------------------------------------
    def report(self, t: float, esc: int, rpm: float, count: int | None = None) -> None:
        """ESC ``esc`` reported ``rpm`` (and its packet ``count``, where the message has one) at ``t``."""
        i = self._by_esc.get(int(esc))
        if i is None:
            self.unknown_reports += 1
            return
        if not math.isfinite(rpm):
            return
        m = self._motors[i]
        s = self.settings
        if count is None:
            fresh = True  # a message without a count (DroneCAN esc.Status) comes only while the ESC talks
        else:
            fresh = m.rpm is not None and (rpm != m.rpm or count != m.count)
        m.rpm, m.count = float(rpm), count
        m.reports += 1
        if fresh:
            m.last_fresh = t
            m.has_telemetry = True
        turning = abs(rpm) >= s.rpm_min
        if turning:
            m.still_since = None
            if m.state == FAILED and fresh:
                self._set(t, i, HEALTHY, TURNING)
            return
        commanded = m.cmd_on_since is not None and t - m.cmd_on_since >= s.spinup_s
        if not commanded or not m.has_telemetry:
            m.still_since = None
            return
        if m.still_since is None:
            m.still_since = t
        if m.state == HEALTHY and t - m.still_since >= s.confirm_s:
            self._set(t, i, FAILED, NOT_TURNING)

    def command(self, t: float, demand: np.ndarray) -> None:
        """The normalised axis demand (4,) sent at ``t`` (zeros when nothing is flown)."""
        out = self._matrix @ np.asarray(demand, dtype=float)
        lim = self.settings.command_min
        for m, o in zip(self._motors, out.tolist(), strict=True):
            if abs(o) > lim:
                if m.cmd_on_since is None:
                    m.cmd_on_since = t
            else:
                m.cmd_on_since = None
                m.still_since = None

    def update(self, t: float) -> list[EscDecision]:
        """The decisions since the last call, with the staleness test at ``t``."""
        s = self.settings
        live = [m for m in self._motors if m.has_telemetry and t - m.last_fresh < s.stale_s]
        for i, m in enumerate(self._motors):
            if m.state == HEALTHY and m.has_telemetry and t - m.last_fresh >= s.stale_s \
                    and any(o is not m for o in live):
                self._set(t, i, FAILED, STOPPED)
        out, self._pending = self._pending, []
        return out

    # ----- what it says ---------------------------------------------------------------------------
    @property
    def seen(self) -> bool:
        """Any telemetry at all (a fresh report from any motor)."""
        return any(m.has_telemetry for m in self._motors)

    @property
    def reporting(self) -> bool:
        """Every motor of the table has telemetry: it decides every axis."""
        return all(m.has_telemetry for m in self._motors)

    def healthy(self) -> np.ndarray:
        """(n_motors,) bool: each motor's state, in the table's order."""
        return np.array([m.state == HEALTHY for m in self._motors])

    def eta(self) -> np.ndarray:
        """(4,) each axis's share of its allocation still there, in [0, 1]."""
        return eta_of(self._abs, self.healthy(), self._total)

    def failed_axes(self) -> frozenset[int]:
        return frozenset(int(a) for a in np.flatnonzero(self.eta() == 0.0))

    def motor_states(self) -> dict[int, str]:
        """ESC index -> healthy / failed (the run summary's)."""
        return {m.esc: m.state for m in self._motors}

    def _set(self, t: float, i: int, state: str, why: str) -> None:
        m = self._motors[i]
        m.state = state
        m.still_since = None
        dec = EscDecision(float(t), m.esc, state, why, tuple(float(v) for v in self.eta()))  # type: ignore[arg-type]
        self.decisions.append(dec)
        self._pending.append(dec)


def eta_of(abs_factors: np.ndarray, healthy: np.ndarray, total: np.ndarray | None = None) -> np.ndarray:
    """Per axis sum(|factor|, healthy motors) / sum(|factor|, all motors): ``abs_factors`` (n, 4) >= 0,
    ``healthy`` (n,) bool. An axis no motor drives has eta 1 (nothing to lose)."""
    total = abs_factors.sum(axis=0) if total is None else total
    kept = abs_factors[np.asarray(healthy, dtype=bool)].sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        eta = np.where(total > 0, kept / np.where(total > 0, total, 1.0), 1.0)
    return np.clip(eta, 0.0, 1.0)


def summary(state: EscState) -> dict:
    """The run summary's ``esc_telemetry``: each decision and where every motor and axis ended."""
    return {
        "decisions": [{"t": d.t, "esc": d.esc, "state": d.state, "why": d.why,
                       "eta": [round(e, 6) for e in d.eta], "text": d.text} for d in state.decisions],
        "motors": {str(k): v for k, v in state.motor_states().items()},
        "eta": [round(float(e), 6) for e in state.eta()],
        "reporting": state.reporting,
        "unknown_reports": state.unknown_reports,
    }
