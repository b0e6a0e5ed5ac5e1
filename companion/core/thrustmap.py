"""The command <-> force map of each axis: linear by a full-scale force, or a table of the thrusters' data.

A normalised axis demand ``n`` in [-1, 1] (PWM 1100..1900 us, MANUAL_CONTROL +-1000, esc.RawCommand
+-8191: see :mod:`companion.link.thrust`) makes the generalised force ``force(n)`` [N, N, N, N m]. Without
a table the map is linear, ``n * full_scale``. With one (``[command.table.<axis>]`` of a vehicle file) it
is the piecewise-linear curve through the table's points: a deadband is a run of points at force 0, an
asymmetry is a reverse force at -1 unlike the forward one at +1, a saturation is a run at the same force.

The encoders need the inverse, :meth:`ThrustMap.demand` (force -> demand). It is

- monotone (non-decreasing in the force),
- exact outside the deadband: ``force(demand(f)) == f`` for every force the axis can make (to rounding),
  choosing the demand nearest neutral where the curve is flat (a saturation),
- bounded: never beyond full scale (|n| <= 1); a force beyond reach gets the least demand that makes
  the most the axis can make that way (full scale, unless the table saturates before it),
- neutral (0) for a zero or non-finite force.

Pure numpy, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: A per-axis table: (demands, forces), the demands strictly increasing from -1 to +1.
AxisTable = tuple[tuple[float, ...], tuple[float, ...]]


class TableError(ValueError):
    """A table that cannot be a thrust curve; ``field`` is ``"demand"`` or ``"force"``."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def check_table(demand: Sequence[float], force: Sequence[float]) -> AxisTable:
    """Validate one axis's table; returns it as tuples of floats. Raises :class:`TableError`.

    The demands must be finite, strictly increasing, start at -1 and end at +1; the forces finite,
    as many, non-decreasing, zero at demand 0 (neutral is no force), negative at -1 and positive at +1.
    """
    try:
        d = np.array([float(v) for v in demand])
    except (TypeError, ValueError):
        raise TableError("demand", f"expected a list of numbers, got {demand!r}") from None
    try:
        f = np.array([float(v) for v in force])
    except (TypeError, ValueError):
        raise TableError("force", f"expected a list of numbers, got {force!r}") from None
    if d.size < 2:
        raise TableError("demand", f"needs at least 2 points (-1 and 1), got {d.size}")
    if f.size != d.size:
        raise TableError("force", f"has {f.size} points but demand has {d.size}")
    if not np.all(np.isfinite(d)):
        raise TableError("demand", f"element {int(np.argmin(np.isfinite(d)))} is not finite")
    if not np.all(np.isfinite(f)):
        raise TableError("force", f"element {int(np.argmin(np.isfinite(f)))} is not finite")
    if d[0] != -1.0 or d[-1] != 1.0:
        raise TableError("demand", f"must run from -1 to 1 (full scale), got {d[0]:g} .. {d[-1]:g}")
    step = np.diff(d)
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0)) + 1
        raise TableError("demand", f"must be strictly increasing (sorted, no repeats): element {i} is "
                                   f"{d[i]:g} after {d[i - 1]:g}")
    df = np.diff(f)
    if np.any(df < 0):
        i = int(np.argmax(df < 0)) + 1
        raise TableError("force", f"must be non-decreasing in the demand (monotone): element {i} is "
                                  f"{f[i]:g} after {f[i - 1]:g}")
    f0 = float(np.interp(0.0, d, f))
    if abs(f0) > 1e-12 * max(1.0, float(np.max(np.abs(f)))):
        raise TableError("force", f"must be 0 at demand 0 (neutral), got {f0:g}")
    if not (f[0] < 0.0 < f[-1]):
        raise TableError("force", f"must be < 0 at demand -1 and > 0 at demand 1, got {f[0]:g} and {f[-1]:g}")
    return tuple(float(v) for v in d), tuple(float(v) for v in f)


class _Curve:
    """One axis's table, with both branches prepared for the inverse."""

    __slots__ = ("d", "f", "pos_n", "pos_f", "neg_n", "neg_f", "slope_max")

    def __init__(self, table: AxisTable) -> None:
        d, f = np.array(table[0]), np.array(table[1])
        self.d, self.f = d, f
        # Each branch from neutral outwards, in |n| and |f|: (0, 0) first, then the points beyond 0.
        self.pos_n = np.concatenate(([0.0], d[d > 0]))
        self.pos_f = np.concatenate(([0.0], f[d > 0]))
        self.neg_n = np.concatenate(([0.0], -d[d < 0][::-1]))
        self.neg_f = np.concatenate(([0.0], -f[d < 0][::-1]))
        self.slope_max = float(np.max(np.diff(f) / np.diff(d)))

    def force(self, n: float) -> float:
        return float(np.interp(n, self.d, self.f))

    def demand(self, tau: float) -> float:
        if tau > 0.0:
            return _branch(self.pos_n, self.pos_f, tau)
        if tau < 0.0:
            return -_branch(self.neg_n, self.neg_f, -tau)
        return 0.0


def _branch(n: np.ndarray, f: np.ndarray, tau: float) -> float:
    """The least demand of the branch (n, f), both from 0 and non-decreasing, that makes ``tau`` > 0."""
    tau = min(tau, float(f[-1]))
    i = int(np.searchsorted(f, tau, side="left"))  # f[i-1] < tau <= f[i]; i >= 1 as f[0] = 0 < tau
    lo_n, lo_f, hi_n, hi_f = n[i - 1], f[i - 1], n[i], f[i]
    if tau >= hi_f:  # the point itself (full scale exactly where the force saturates)
        return float(hi_n)
    return float(min(hi_n, lo_n + (tau - lo_f) * (hi_n - lo_n) / (hi_f - lo_f)))


@dataclass(frozen=True)
class ThrustMap:
    """The command <-> force map of the four axes (X, Y, Z, N).

    Attributes:
        full_scale: force of a full-scale demand per axis [N, N, N, N m], for the axes without a table.
        tables: per axis, its table (:data:`AxisTable`) or None (linear by ``full_scale``).
    """

    full_scale: tuple[float, float, float, float]
    tables: tuple[AxisTable | None, AxisTable | None, AxisTable | None, AxisTable | None] = (None,) * 4

    def __post_init__(self) -> None:
        fs = np.array(self.full_scale, dtype=float)
        if fs.shape != (4,) or not np.all(np.isfinite(fs)) or np.any(fs <= 0):
            raise ValueError(f"full_scale must be 4 finite numbers > 0, got {self.full_scale!r}")
        if len(self.tables) != 4:
            raise ValueError(f"tables must have 4 entries (None for linear), got {len(self.tables)}")
        for t in self.tables:
            if t is not None:
                check_table(*t)
        object.__setattr__(self, "_fs", fs)
        object.__setattr__(self, "_curves", tuple(None if t is None else _Curve(t) for t in self.tables))
        object.__setattr__(self, "_linear", all(t is None for t in self.tables))

    @classmethod
    def linear(cls, full_scale: Sequence[float]) -> ThrustMap:
        return cls(tuple(float(v) for v in full_scale))  # type: ignore[arg-type]

    @property
    def is_linear(self) -> bool:
        return self._linear  # type: ignore[attr-defined]

    def force(self, n: np.ndarray) -> np.ndarray:
        """Demand (4,) -> force (4,); the demand saturated at +-1, non-finite entries neutral."""
        n = np.asarray(n, dtype=float)
        n = np.clip(np.where(np.isfinite(n), n, 0.0), -1.0, 1.0)
        out = n * self._fs  # type: ignore[attr-defined]
        if not self._linear:  # type: ignore[attr-defined]
            for i, c in enumerate(self._curves):  # type: ignore[attr-defined]
                if c is not None:
                    out[i] = c.force(float(n[i]))
        return out

    def demand(self, tau: np.ndarray, bound: float = 1.0) -> np.ndarray:
        """Force (4,) -> the demand (4,) in [-1, 1] that makes it (the inverse; see the module's notes).

        ``bound`` (in (0, 1]): the largest demand that may be given (ArduSub's joystick gain over
        MANUAL_CONTROL); each axis is its own here, so that is the inverse clipped to +-bound."""
        tau = np.asarray(tau, dtype=float)
        tau = np.where(np.isfinite(tau), tau, 0.0)
        out = np.clip(tau / self._fs, -1.0, 1.0)  # type: ignore[attr-defined]
        if not self._linear:  # type: ignore[attr-defined]
            for i, c in enumerate(self._curves):  # type: ignore[attr-defined]
                if c is not None:
                    out[i] = c.demand(float(tau[i]))
        return out if bound >= 1.0 else np.clip(out, -bound, bound)

    @property
    def forward(self) -> np.ndarray:
        """The force of demand +1 per axis (the most the axis makes that way)."""
        return self.force(np.ones(4))

    @property
    def reverse(self) -> np.ndarray:
        """The magnitude of the force of demand -1 per axis."""
        return -self.force(-np.ones(4))

    @property
    def slope(self) -> np.ndarray:
        """The steepest force per unit of demand per axis (one quantisation step is at most this / steps)."""
        return np.array([self._fs[i] if c is None else c.slope_max  # type: ignore[attr-defined]
                         for i, c in enumerate(self._curves)])  # type: ignore[attr-defined]
