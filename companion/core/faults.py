"""Thruster faults found from the vehicle's response (no ESC telemetry needed).

The disturbance observer (core/estimation.py) inverts each step through the model: ``a(k)``, the
total input (thrust + disturbance) that explains the step from x(k-1) to x(k), beside ``u(k)``, the
thrust that was commanded over it. A thruster that delivers the share eta of its command gives

    a(k) = eta u(k) + c(t_k),

with c the disturbance (a current, the §4.3.2 time-varying one, a model error). The detector fits,
per thrust axis, over a sliding window of ``window_s`` seconds,

    a(k) = eta u(k) + c0 + c1 (t_k - t_mid)          (ordinary least squares, 3 unknowns)

so the slowly varying part of the disturbance (a constant and a trend over the window: the §4.3.2
sinusoids of period 63 s bend by under 1 N over 20 s) goes into c0, c1 and only the part of the
command that does not follow a straight line in time tells eta. That part is the controller's
feedback on the disturbance's noise and the reference's own changes. The §4.3.2 disturbance does not
follow the command: in closed loop the command follows it (it cancels d_hat), but it reacts one step
late, so over the window the command's wiggle is not the disturbance's and the fit stays at eta ~ 1
(measured 1.0 to 1.2 on the disturbed paper mission, docs/controller.md). A plant 10 % off the
model looks like eta 0.9 to 1.1: inside the healthy band.

Each fit gives eta and its standard error s (from the fit's residual). Decisions per axis, each
only after it has held for ``confirm_s`` (a tick boundary, then the autopilot acts):

- failed: eta + z s < ``eta_failed`` (the underactuated mode for sway; for the others the report and
  what the caller chooses, see docs/controller.md);
- degraded (eta): eta + z s < ``eta_degraded`` and eta > ``eta_failed``: the model's input is
  rescaled (u = eta tau) with eta from the long fit;
- recovered: eta - z s > ``eta_recovered`` (hysteresis: above the degraded threshold).

A failed thruster is also found while its command sits at the limit (a saturated command has no
wiggle to fit; the controller winds up against the thrust it no longer has): the gap test. With the
disturbance within the observer's bound (the largest the design expects), a = eta u + d gives
eta <= (a sgn(u) + bound) / |u|; the axis is failed when that is under ``eta_failed`` for
``confirm_s`` with |u| at 90 % of its limit or more. A half thruster cannot pass it (its a sgn(u) is
about |u| / 2 less a disturbance within the bound).

Where the long window has already found a fault on the axis (degraded, or its fit below
``eta_degraded`` with confidence), the short window's failure test is taken at ``z_corroborated``
standard errors, and a degraded axis can be found failed on the long window once the samples since
its decision fill the short one; an axis is not decided degraded while the short window reads it
lower than the long one with confidence (a failure's first seconds read as a blend on the long
window).

With a dither, where the short window reads an axis below ``eta_degraded``, the failure test is also
taken on the last ``quick_window_s`` (0: not) on the rows' differences: the dither alternates from tick
to tick while the disturbance and the model's error change slower, so differencing keeps the
instrument and drops most of the residual; a failure's first seconds fill that window while the short
one still blends them with the healthy seconds before (NN-2: found after 3.5-4.25 s instead of 7.25-9.5).

Where the short window reads a healthy axis below ``eta_degraded`` (or cannot read it, its command at
the limit), the change test (``change_window_s``, 0: not) fits the last ``change_window_s`` as
a = eta_pre u_pre + eta_post u_post + c0 + c1 t, the command split at each of the short window's rows
(u_pre the command before the split and 0 after, u_post the rest): the disturbance is one line through
both, so the rows before the split pin it and those after tell eta_post even from a command held at
its limit, where the short window has no wiggle to fit and the gap test's bound is loose. The split
whose eta_post + z_failed se reads lowest is the test's (NN-1: sway failures found after 4-10 s
instead of 8-13 s). It needs the command after the split to move apart from what the line and the
command before explain; a constant command in a still sea tells nothing.

The short fit is made every ``fit_every_s``, or every ``idle_fit_every_s`` while every axis reads
healthy on every window (no short fit below ``eta_degraded``, no vote, no row at the limit): the first
fit in doubt takes it back to ``fit_every_s``, which decisions are counted in.

A decision waits for as many rows as its window holds (at the start, or after a gap in the ticks, a
window of a few rows is not its length's evidence); the long fit, made every ``long_every_s``, is
evidence for as many rows as it was made on.

Where the axis's command does not vary enough (its detrended spread under ``min_excitation`` of the
thrust limit) the fit cannot tell a thruster from a current: the axis is ``untestable`` and no
decision is taken on it (the caller reports that; a failed axis the controller no longer commands
stays failed until a parameter or the ESC reports say otherwise).

No I/O: the caller feeds ``update`` once per tick and turns the returned :class:`FaultDecision` s into
its STATUSTEXTs and log lines. The state is this object's fields; the same inputs give the same
decisions.
"""

from __future__ import annotations

import bisect
import math
import operator
from dataclasses import dataclass

import numpy as np

AXIS_NAMES = ("X", "Y", "Z", "N")
HEALTHY, DEGRADED, FAILED = "healthy", "degraded", "failed"
_NPROD = 3 + 12 * 4  # a row's products: 1, t, t^2, then per axis (u, a, p, tu, ta, tp, uu, aa, ua, pp, pu, pa)
_ZERO4 = [0.0, 0.0, 0.0, 0.0]
_NO_QUICK = ((math.nan, math.nan),) * 4  # no quick fit on any axis (shared, never written)
_TIME = operator.itemgetter(0)  # a row's time


def _products(t: float, u, a, p) -> list[float]:
    """The row's products that the fits' running sums add up (_NPROD of them); written out (a loop over
    the axes cost a third more, the update runs every tick)."""
    u0, u1, u2, u3 = u
    a0, a1, a2, a3 = a
    p0, p1, p2, p3 = p
    return [1.0, t, t * t,
            u0, a0, p0, t * u0, t * a0, t * p0, u0 * u0, a0 * a0, u0 * a0, p0 * p0, p0 * u0, p0 * a0,
            u1, a1, p1, t * u1, t * a1, t * p1, u1 * u1, a1 * a1, u1 * a1, p1 * p1, p1 * u1, p1 * a1,
            u2, a2, p2, t * u2, t * a2, t * p2, u2 * u2, a2 * a2, u2 * a2, p2 * p2, p2 * u2, p2 * a2,
            u3, a3, p3, t * u3, t * a3, t * p3, u3 * u3, a3 * a3, u3 * a3, p3 * p3, p3 * u3, p3 * a3]

#: The long window's fit is made at least this often [s] (its decisions are confirmed over seconds anyway);
#: by default every window_s / 15 (the window moves by a fifteenth of itself between fits), at most this.
LONG_EVERY_S = 2.0
#: The window's times are taken from t0; once its oldest row is this far from t0 [s], t0 moves to it and
#: the running sums are made afresh (their t^2 terms, and their rounding, grow with t - t0).
REBASE_S = 120.0
#: The change test's fewest rows after its split (one row's eta is its noise over the command).
CHANGE_MIN_ROWS = 2
#: Pins (a parameter): follow the detector, hold the axis failed, or ignore the detector (healthy).
PIN_AUTO, PIN_FAILED, PIN_HEALTHY = 0, 1, 2
#: The dither's sequences (DetectorSettings.dither_sequence).
DITHER_SEQUENCES = ("doublet", "random")


@dataclass(frozen=True)
class DetectorSettings:
    """Attributes (config/faults.toml, docs/controller.md):
    window_s: the regression window [s].
    trend_s: the slow disturbance is taken out as a line in time over each segment this long [s].
    eta_failed: below it (with confidence) the axis is failed.
    eta_degraded: below it (with confidence) the axis is degraded and rescaled.
    eta_recovered: above it (with confidence) a degraded or failed axis is healthy again.
    z: the confidence multiple of the fit's standard error.
    z_failed: the same for the failure test (on the short window; eta_failed is far from a healthy 1).
    z_corroborated: the failure test's multiple where the long window has found a fault on the axis.
    confirm_s: a decision holds this long before it is taken [s].
    min_excitation: the command's detrended spread needed to test an axis, a share of its limit.
    min_samples: the fewest samples in a window to fit.
    fail_window_s: the shorter window of the failure test [s].
    long_every_s: the long window's fit is made this often [s]; 0: window_s / 15, at least LONG_EVERY_S.
    fit_every_s: the short window's fit (and the decisions) this often [s]; at least every tick.
    """

    window_s: float = 20.0
    trend_s: float = 20.0
    eta_failed: float = 0.3
    eta_degraded: float = 0.75
    eta_recovered: float = 0.88
    z: float = 2.0
    z_failed: float = 2.0
    z_corroborated: float = 1.0
    confirm_s: float = 3.0
    min_excitation: float = 0.04
    min_samples: int = 6
    fail_window_s: float = 8.0
    long_every_s: float = 0.0
    fit_every_s: float = 0.5
    #: The short fit's rate while every axis reads healthy on every window [s] (0: fit_every_s): the
    #: first fit that reads an axis below eta_degraded (or anything else in doubt) takes it back to
    #: fit_every_s, which the decisions are counted in.
    idle_fit_every_s: float = 0.0
    #: A third, shortest window for the failure test [s] (0: none): fitted where the short window reads
    #: the axis below eta_degraded; with a dither, a failure's first seconds fill it while the short
    #: window still blends them with the healthy seconds before.
    quick_window_s: float = 0.0
    #: The change test's window [s] (0: none): where the short window reads an axis below eta_degraded,
    #: a = eta_pre u + eta_post u' + c0 + c1 t over this window, the command split at each of the last
    #: fail_window_s's rows (before, after), the disturbance one line through both: the rows before the
    #: split pin the disturbance, so the rows after tell eta_post even from a saturated command.
    change_window_s: float = 0.0
    #: A known pseudo-random +-dither added to each axis's command [N, N, N, N m] (0: none). With it the
    #: fit is an instrumental-variable one on the dither (module docstring); without, ordinary least squares.
    dither: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    #: "doublet": a fresh sign every other tick, the tick after it its negative (+p, -p: no net impulse
    #: over the pair, so the vehicle drifts far less on it; the fit sees each tick alike); "random": a
    #: fresh sign every tick.
    dither_sequence: str = "doublet"
    seed: int = 1

    def __post_init__(self) -> None:
        if not (0.0 < self.eta_failed < self.eta_degraded < self.eta_recovered <= 1.0):
            raise ValueError("thresholds must satisfy 0 < eta_failed < eta_degraded < eta_recovered <= 1, got "
                             f"{self.eta_failed}, {self.eta_degraded}, {self.eta_recovered}")
        for name in ("window_s", "trend_s", "fail_window_s", "z", "z_failed", "z_corroborated", "min_excitation"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.fit_every_s) and self.fit_every_s >= 0.0):
            raise ValueError(f"fit_every_s must be >= 0 (0: every tick), got {self.fit_every_s!r}")
        if not (math.isfinite(self.idle_fit_every_s) and self.idle_fit_every_s >= 0.0):
            raise ValueError(f"idle_fit_every_s must be >= 0 (0: fit_every_s), got {self.idle_fit_every_s!r}")
        if not (math.isfinite(self.quick_window_s) and self.quick_window_s >= 0.0):
            raise ValueError(f"quick_window_s must be >= 0 (0: none), got {self.quick_window_s!r}")
        if not (math.isfinite(self.long_every_s) and self.long_every_s >= 0.0):
            raise ValueError(f"long_every_s must be >= 0 (0: window_s / 15), got {self.long_every_s!r}")
        if not (math.isfinite(self.confirm_s) and self.confirm_s >= 0.0):
            raise ValueError(f"confirm_s must be >= 0, got {self.confirm_s!r}")
        if len(self.dither) != 4 or not all(math.isfinite(v) and v >= 0.0 for v in self.dither):
            raise ValueError(f"dither must be 4 numbers >= 0, got {self.dither!r}")
        if self.min_samples < 4:
            raise ValueError(f"min_samples must be >= 4, got {self.min_samples}")
        if self.dither_sequence not in DITHER_SEQUENCES:
            raise ValueError(f"dither_sequence must be one of {', '.join(DITHER_SEQUENCES)}, got "
                             f"{self.dither_sequence!r}")
        if not (math.isfinite(self.change_window_s) and self.change_window_s >= 0.0):
            raise ValueError(f"change_window_s must be >= 0 (0: none), got {self.change_window_s!r}")
        if self.quick_window_s > 0.0 and not self.quick_window_s < self.fail_window_s:
            raise ValueError(f"quick_window_s must be shorter than fail_window_s ({self.fail_window_s:g} s), got "
                             f"{self.quick_window_s!r}")
        if self.change_window_s > 0.0 and not (self.fail_window_s < self.change_window_s
                                               <= min(self.window_s, self.trend_s)):
            raise ValueError(f"change_window_s must be longer than fail_window_s ({self.fail_window_s:g} s: the rows "
                             f"before its splits) and at most window_s and trend_s ({self.window_s:g}, "
                             f"{self.trend_s:g} s: one line in time through it), got {self.change_window_s!r}")
        if 0.0 < self.idle_fit_every_s < self.fit_every_s:
            raise ValueError(f"idle_fit_every_s must be 0 or at least fit_every_s ({self.fit_every_s:g} s), got "
                             f"{self.idle_fit_every_s!r}")
        if self.quick_window_s > 0.0 and not any(v > 0.0 for v in self.dither):
            raise ValueError("quick_window_s needs a dither (its fit is on the dither), got dither "
                             f"{list(self.dither)!r}")


@dataclass(frozen=True)
class FaultDecision:
    """One decision on one axis at vehicle time ``t``: ``state`` (healthy / degraded / failed /
    untestable / testable), ``eta`` the share it delivers (NaN where not known), ``why``."""

    t: float
    axis: int
    state: str
    eta: float
    why: str
    #: The disturbance on the axis under this decision [N or N m]: the mean over the short window of
    #: what the steps needed beyond the thrust the axis now delivers (a - eta u); NaN where not known.
    #: The observer's estimate had taken in the missing thrust as a disturbance: the caller resets it.
    disturbance: float = math.nan

    @property
    def text(self) -> str:
        """The STATUSTEXT (at most 50 characters)."""
        name = AXIS_NAMES[self.axis]
        if self.state == DEGRADED:
            return f"thruster {name}: degraded, eta {self.eta:.2f}"[:50]
        if self.state == FAILED:
            return f"thruster {name}: failed ({self.why})"[:50]
        if self.state == HEALTHY:
            return f"thruster {name}: healthy ({self.why})"[:50]
        return f"thruster {name}: {self.state} ({self.why})"[:50]


@dataclass
class AxisFit:
    """The latest fit on one axis (NaN where it could not be made)."""

    eta: float = math.nan
    se: float = math.nan
    excitation: float = 0.0


class ThrusterFaultDetector:
    """Args:
    settings: thresholds and windows.
    limit: the thrust limits (4,) [N, N, N, N m].
    bound: the observer's bound (4,): the gap test's threshold.
    T: the controller's step [s].
    """

    def __init__(self, settings: DetectorSettings, limit: np.ndarray, bound: np.ndarray, T: float) -> None:
        self.settings = settings
        self.limit = np.asarray(limit, dtype=float)
        self.bound = np.asarray(bound, dtype=float)
        self.T = float(T)
        self.n_window = max(settings.min_samples, int(round(settings.window_s / self.T)))
        # The fits are made every fit_every ticks (the rows are taken every tick); decisions are
        # counted in fits.
        self.fit_every = max(1, int(round(settings.fit_every_s / self.T)))
        self.n_confirm = max(1, int(math.ceil(settings.confirm_s / (self.T * self.fit_every) - 1e-9)))
        # While every axis reads healthy, every idle_every ticks (a multiple of fit_every).
        self.idle_every = self.fit_every * max(1, int(round(settings.idle_fit_every_s / (self.T * self.fit_every))))
        self._idle = False
        self._last_fit_tick = 0
        # The window: rows (t - t0, u[4], a[4], p[4]) in a list at most twice its length (shifted down
        # once full, t0 moved to its first kept row's time then); a fit's sums are the inner products of
        # the columns (1, t, u, a, p) that it needs (see _gram), kept as running sums: _P[i] is the sum
        # over rows 0 .. i-1 of the row's products (_products). The products and the fits are in plain
        # floats (a few dozen multiplications a tick, where numpy's per-call cost on 14 x 14 arrays was
        # most of the tick's); the sums are one contiguous array (boxed floats scattered over memory
        # missed the cache after each solve).
        self._rows: list[tuple[float, ...]] = []
        self._P = np.zeros((2 * self.n_window + 1, _NPROD))
        self._t0 = 0.0
        self._end = 0
        self._n = 0
        self._tick = 0
        self._fits = 0
        long_s = settings.long_every_s or max(LONG_EVERY_S, settings.window_s / 15.0)
        self.long_every = max(1, int(round(long_s / (self.T * self.fit_every))))  # in fits
        self._long: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._long_n = 0  # the rows the long fit was made on
        self.dither_amplitude = np.asarray(settings.dither, dtype=float)
        self._iv = self.dither_amplitude > 0.0
        self._rng = np.random.default_rng(settings.seed)
        self._dither_now = np.zeros(4)
        self._dither_ticks = 0  # dithers drawn so far (a doublet's second tick is the odd one)
        self.state = [HEALTHY] * 4
        self.eta = np.ones(4)  # the share each axis is taken to deliver (1 healthy, 0 failed)
        self.testable = [True] * 4
        self.pins = [PIN_AUTO] * 4
        self.fits = [AxisFit() for _ in range(4)]
        self.n_short = max(settings.min_samples, int(round(settings.fail_window_s / self.T)))
        self.short_fits = [(math.nan,) * 4] * 4
        self.n_quick = (max(settings.min_samples, int(round(settings.quick_window_s / self.T)))
                        if settings.quick_window_s > 0.0 else 0)
        self.quick_fits = _NO_QUICK
        self.n_change = (max(settings.min_samples, int(round(settings.change_window_s / self.T)))
                         if settings.change_window_s > 0.0 else 0)
        self.change_fits = _NO_QUICK
        self._untestable_run = [0] * 4
        self._gap_run = [0] * 4  # consecutive rows that pass the gap test (a saturated command, below)
        # (saturated from, bound): 90 % of the box the solver has, which keeps room for the dither
        # (core/nmpc.py set_headroom): a wound-up command sits at limit - dither, not at the limit.
        self._gap_consts = list(zip((0.9 * (self.limit - self.dither_amplitude)).tolist(), self.bound.tolist()))
        self._decided_at = [-math.inf] * 4  # the time of each axis's last decision
        self._eta_acc = [[0.0, 0] for _ in range(4)]  # (sum, count) of a degraded axis's fits
        self._lapse = [0] * 4
        self.n_lapse = max(1, self.n_confirm // 4)
        self._votes = [("", 0)] * 4  # (candidate state, consecutive ticks)
        self.decisions: list[FaultDecision] = []  # every decision so far (the run summary's)
        # The short window's raw sums and length at the last fit (kept over a forget): the disturbance
        # under a decision is their mean (_decide).
        self._recent: tuple[list[float], int] | None = None
        self._signs: list[np.ndarray] = []  # a batch of the dither's next values (see dither)
        self._iv_any = bool(self._iv.any())
        self._iv_list = self._iv.tolist()
        self._axis_consts = list(zip(self.limit.tolist(), self._iv.tolist()))  # (limit, dithered) per axis

    @property
    def dithered(self) -> bool:
        """Whether any axis is dithered (the caller adds :meth:`dither` to its command and keeps room for it)."""
        return self._iv_any

    # ----- pins ------------------------------------------------------------------------------
    def pin(self, axis: int, mode: int, t: float) -> list[FaultDecision]:
        """A parameter pins ``axis``: PIN_AUTO (the detector decides), PIN_FAILED (confirmed failed) or
        PIN_HEALTHY (ignore the detector). Returns the decision it makes now (if the state changes)."""
        if axis not in range(4) or mode not in (PIN_AUTO, PIN_FAILED, PIN_HEALTHY):
            raise ValueError(f"pin: axis 0..3 and mode 0, 1 or 2, got {axis}, {mode}")
        self.pins[axis] = mode
        self._votes[axis] = ("", 0)
        if mode == PIN_FAILED:
            return self._decide(t, axis, FAILED, 0.0, "pinned")
        if mode == PIN_HEALTHY:
            return self._decide(t, axis, HEALTHY, 1.0, "pinned")
        return []

    def reported(self, t: float, failed: frozenset[int] | set[int]) -> list[FaultDecision]:
        """ESC telemetry says these axes have failed (and the others have not): it overrides the fits
        on unpinned axes, as the vehicle's own report."""
        out: list[FaultDecision] = []
        for axis in range(4):
            if self.pins[axis] != PIN_AUTO:
                continue
            if axis in failed and self.state[axis] != FAILED:
                out += self._decide(t, axis, FAILED, 0.0, "ESC report")
            elif axis not in failed and self.state[axis] == FAILED and self._esc_failed(axis):
                out += self._decide(t, axis, HEALTHY, 1.0, "ESC report")
        self._esc = frozenset(failed)
        return out

    _esc: frozenset[int] = frozenset()

    def _esc_failed(self, axis: int) -> bool:
        return axis in self._esc

    def forget(self) -> None:
        """After a gap in the ticks: the window starts again (the states are kept)."""
        self._end = self._n = 0
        del self._rows[:]
        self._gap_run = [0] * 4
        self._long = None
        self._votes = [("", 0)] * 4
        self._idle = False

    # ----- the tick ----------------------------------------------------------------------------
    def dither(self) -> np.ndarray:
        """The dither to add to this tick's command (4,) [N, N, N, N m]: +-amplitude, a fresh sign per
        axis from the seeded generator every tick ("random") or every other tick with its negative on
        the tick after ("doublet"); it is remembered for the next :meth:`update`."""
        if not self._iv_any:
            return self._dither_now
        second = self.settings.dither_sequence == "doublet" and self._dither_ticks % 2 == 1
        self._dither_ticks += 1
        if second:
            self._dither_now = -self._dither_now
        else:
            if not self._signs:  # the generator's doubles in order, as rng.random(4) draws them, 64 ticks at a time
                self._signs = list(self.dither_amplitude * np.where(self._rng.random((64, 4)) < 0.5, -1.0, 1.0))[::-1]
            self._dither_now = self._signs.pop()
        return self._dither_now

    def update(self, t: float, u: np.ndarray | None, a: np.ndarray | None,
               p: np.ndarray | None = None) -> list[FaultDecision]:
        """One step: ``u`` the thrust commanded over it (4,), ``a`` the total input that explains it
        (the observer's ``step_io``), ``p`` the dither that was in ``u`` (None: zero); ``u`` None after a
        gap (nothing to fit). Returns the decisions taken."""
        if u is None or a is None:
            return []
        uu, aa = u.tolist(), a.tolist()
        pp = _ZERO4 if p is None else p.tolist()
        if not all(map(math.isfinite, uu + aa)):  # the row is not taken
            return []
        rows, P = self._rows, self._P
        if self._end == 2 * self.n_window:  # full: the oldest rows go (the sums are differences: they stay)
            drop = self._end - (self.n_window - 1)
            del rows[:drop]
            P[:self._end - drop + 1] = P[drop:self._end + 1]
            self._end -= drop
            if rows[0][0] > REBASE_S:  # t0 moved to the first row's time, the sums made afresh: their
                shift = rows[0][0]     # t^2 terms grow with t - t0, and their rounding with them
                rows[:] = [(r[0] - shift, *r[1:]) for r in rows]
                self._t0 += shift
                P[0] = 0.0
                for i, r in enumerate(rows):
                    np.add(P[i], _products(r[0], r[1:5], r[5:9], r[9:13]), out=P[i + 1])
        end = self._end
        if end == 0:  # a window begins: its times from its first row, its sums from zero
            self._t0 = t
            P[0] = 0.0
        tr = t - self._t0
        rows.append((tr, *uu, *aa, *pp))
        np.add(P[end], _products(tr, uu, aa, pp), out=P[end + 1])
        self._end = end = end + 1
        self._n = n = min(self._n + 1, self.n_window)
        st = self.settings
        gap_run = self._gap_run
        e_failed = st.eta_failed
        for i, ui, ai, pi, (sat, bnd) in zip(range(4), uu, aa, pp, self._gap_consts):
            # Saturated: the command without the dither (which takes it off the limit every other tick); eta
            # at most (a sgn(u) + bound) / |u| whatever the disturbance within its bound: below eta_failed.
            gap_run[i] = gap_run[i] + 1 if abs(ui - pi) >= sat and (ai * ui + bnd * abs(ui)) < e_failed * ui * ui else 0
        if n < st.min_samples:
            return []
        iv = self._iv_any
        # The short fit (a failure) and the decisions every fit_every ticks; the long fit (degraded,
        # recovered: decisions that are not urgent) every long_every of those.
        self._tick += 1
        if (self._tick % (self.idle_every if self._idle else self.fit_every) and self._long is not None
                and not (self._idle and any(gap_run))):  # (a row at the limit is never idle)
            return []  # no fit this tick
        # _fits counts fit_every's slots (an idle fit stands for those since the last fit).
        prev = self._fits
        self._fits += max(1, (self._tick - self._last_fit_tick) // self.fit_every)
        self._last_fit_tick = self._tick
        if self._long is None or self._fits // self.long_every > prev // self.long_every:
            G, dof, _ = self._gram(end - n, end)
            self._long = self._solve(G, n, dof, iv)
            self._long_n = n
            for fit, e, se, x in zip(self.fits, *self._long):
                fit.eta, fit.se, fit.excitation = e, se, x
        k = min(self.n_short, n)
        G, dof, H = self._gram(end - k, end)
        self._recent = (H, k)
        short_fit = self._solve(G, k, dof, iv)
        # With a dither, least squares on the command as well: biased on a healthy axis (the command
        # follows the disturbance), but sharp when a failed axis's command runs away.
        short_ls = short_fit
        suspicious = st.eta_degraded - 0.25
        if iv and any(d and e < suspicious for (_, d), e in zip(self._axis_consts, short_fit[0])):
            short_ls = self._solve(G, k, dof, False)  # only where the dither fit is suspicious
        self.short_fits = list(zip(short_fit[0], short_fit[1], short_ls[0], short_ls[1]))
        quick = self.quick_fits = _NO_QUICK
        kq = min(self.n_quick, n)
        if iv and kq and kq < k:
            suspect = [i for i, ((_, d), e) in enumerate(zip(self._axis_consts, short_fit[0]))
                       if d and e < st.eta_degraded]
            if suspect:
                quick = self.quick_fits = self._quick(suspect, kq)
        change = self.change_fits = _NO_QUICK
        if self.n_change and n >= self.n_change:
            # On a healthy axis (a degraded one is 0.2 from the failed threshold, not 0.7: over a flight's
            # fits the lowest of the splits would cross it; its failure is the short window's, at
            # z_corroborated) where the short window reads it low, or cannot read it at a saturated command.
            last = rows[-1]
            suspect = [i for i, e, (sat, _), state in zip(range(4), short_ls[0], self._gap_consts, self.state)
                       if state == HEALTHY
                       and (e < st.eta_degraded or (e != e and abs(last[1 + i] - last[9 + i]) >= sat))]
            if suspect:
                change = self.change_fits = self._change(suspect, self.n_change, k)
        out: list[FaultDecision] = []
        zf, z, e_degraded = st.z_failed, st.z, st.eta_degraded
        idle = self.idle_every > self.fit_every
        for axis, (es, ss, el, sl), (eq, sq), (ec, sc), fit in zip(range(4), self.short_fits, quick, change,
                                                                     self.fits):
            if self.pins[axis] != PIN_AUTO:
                continue
            fe = fit.eta
            # The common case, as _axis takes it: a healthy, testable axis whose fits all say so (no
            # failure on the short window, neither failed nor degraded on the long one: NaN compares
            # false) and at least one of them finite. Anything else goes through _axis.
            if (self.state[axis] == HEALTHY and self.testable[axis] and not es + zf * ss < e_failed
                    and not el + z * sl < e_failed and not eq + zf * sq < e_failed and not ec + zf * sc < e_failed
                    and not fe + z * fit.se < e_degraded and (fe == fe or es == es)
                    and not self._gap_run[axis]):
                self._untestable_run[axis] = 0
                self._lapse[axis] += 1
                if self._lapse[axis] > self.n_lapse:
                    self._votes[axis] = ("", 0)
                # Idle: not even in doubt (no short fit below eta_degraded, no vote pending).
                idle = idle and not (es < e_degraded or el < e_degraded or ec == ec or self._votes[axis][1])
                continue
            if self.state[axis] == HEALTHY and fe != fe and es != es and not self._gap_run[axis]:
                # Nothing to fit on a healthy axis (its command too still to tell): as _axis takes it.
                self._untestable_run[axis] += 1
                self._votes[axis] = ("", 0)
                continue
            idle = False
            out += self._axis(t, axis)
        self._idle = idle
        return out

    def _gram(self, lo: int, hi: int):
        """The detrended inner products of the rows lo .. hi-1 per axis, their degrees of freedom, and
        the rows' raw sums (_products' layout): a = eta u + c0_b + c1_b (t - t_b) over these samples, one
        line in time per segment b of ``trend_s`` (the slow disturbance), eta shared.

        From sums: per segment, the detrended inner product of two columns x, y of (u, a, p) is the Schur
        complement of the segment's Gram matrix of (1, t, x, y) in its (1, t) block,
        Sxy - [Sx, Stx] B^-1 [Sy, Sty]' with B = [[n, St], [St, Stt]], pooled over the segments; a
        segment's sums are the difference of two running sums. Returns G, per axis (suu, saa, sua, spp,
        spu, spa, the raw sums of u^2 and of p^2)."""
        P, rows = self._P, self._rows
        trend = self.settings.trend_s
        if rows[hi - 1][0] - rows[lo][0] < trend - 1e-9:  # one segment (the short window's case)
            segments = ((lo, hi),)
            dof = hi - lo - 2.0
        else:
            # Segments: a row's is int(rel / trend_s + 1e-9), nondecreasing in time, so each one's first row
            # is found by bisection; one too short to take a line out of (under 3 rows) is left out.
            inv_trend = 1.0 / trend
            t_first = rows[lo][0]

            def segment(i: int) -> int:
                return int((rows[i][0] - t_first) * inv_trend + 1e-9)

            seg, begin = [], lo
            while begin < hi:
                # The next segment's first row: bisected on the rows' times (a C-level key), then put
                # right by the exact rule where the threshold's rounding sits on a row.
                nxt_seg = segment(begin) + 1
                nxt = bisect.bisect_left(rows, t_first + (nxt_seg - 1e-9) * trend, begin + 1, hi, key=_TIME)
                while nxt < hi and segment(nxt) < nxt_seg:
                    nxt += 1
                while nxt - 1 > begin and segment(nxt - 1) >= nxt_seg:
                    nxt -= 1
                if nxt - begin >= 3:
                    seg.append((begin, nxt))
                begin = nxt
            segments = tuple(seg)
            dof = float(sum(e - b for b, e in segments)) - 2.0 * len(segments)
        if len(segments) == 1 and segments[0] == (lo, hi):  # the whole window one segment: directly
            H = (P[hi] - P[lo]).tolist()
            c, st, stt = H[0], H[1], H[2]
            var = stt - st * st / c
            if var > 1e-12:
                b00, b01, b11 = stt / (c * var), -st / (c * var), 1.0 / var
            else:
                b00, b01, b11 = 1.0 / c, 0.0, 0.0
            G = []
            for i, dithered in zip(range(3, 51, 12), self._iv_list):
                (su, sa, sp, stu, sta, stp, suu, saa, sua, spp, spu, spa) = H[i:i + 12]
                wu0, wu1 = b00 * su + b01 * stu, b01 * su + b11 * stu  # B^-1 [Su, Stu]'
                wa0, wa1 = b00 * sa + b01 * sta, b01 * sa + b11 * sta
                if dithered:
                    wp0, wp1 = b00 * sp + b01 * stp, b01 * sp + b11 * stp
                    G.append((suu - (su * wu0 + stu * wu1), saa - (sa * wa0 + sta * wa1), sua - (su * wa0 + stu * wa1),
                              spp - (sp * wp0 + stp * wp1), spu - (sp * wu0 + stp * wu1), spa - (sp * wa0 + stp * wa1),
                              suu, spp))
                else:  # the dither's products: zeros, never used
                    G.append((suu - (su * wu0 + stu * wu1), saa - (sa * wa0 + sta * wa1), sua - (su * wa0 + stu * wa1),
                              0.0, 0.0, 0.0, suu, 0.0))
            return G, dof, H
        G = [[0.0] * 8 for _ in range(4)]
        H_all = (P[hi] - P[lo]).tolist()
        for b, e in segments:
            H = (P[e] - P[b]).tolist()
            c, st, stt = H[0], H[1], H[2]
            var = stt - st * st / c  # the sum of (t - mean)^2 in the segment
            if var > 1e-12:
                b00, b01, b11 = stt / (c * var), -st / (c * var), 1.0 / var
            else:  # t does not vary: only the mean is taken out
                b00, b01, b11 = 1.0 / c, 0.0, 0.0
            for i, g, dithered in zip(range(3, 51, 12), G, self._iv_list):
                (su, sa, sp, stu, sta, stp, suu, saa, sua, spp, spu, spa) = H[i:i + 12]
                wu0, wu1 = b00 * su + b01 * stu, b01 * su + b11 * stu  # B^-1 [Su, Stu]'
                wa0, wa1 = b00 * sa + b01 * sta, b01 * sa + b11 * sta
                g[0] += suu - (su * wu0 + stu * wu1)
                g[1] += saa - (sa * wa0 + sta * wa1)
                g[2] += sua - (su * wa0 + stu * wa1)
                g[6] += suu
                if dithered:  # the dither's products (no dither: zeros, never used)
                    wp0, wp1 = b00 * sp + b01 * stp, b01 * sp + b11 * stp
                    g[3] += spp - (sp * wp0 + stp * wp1)
                    g[4] += spu - (sp * wu0 + stp * wu1)
                    g[5] += spa - (sp * wa0 + stp * wa1)
                    g[7] += spp
        return G, dof, H_all

    def _quick(self, axes: list[int], k: int) -> list[tuple[float, float]]:
        """The quick window's fit on ``axes`` over the last ``k`` rows: the instrumental-variable fit of
        a on u with the dither as instrument, on the rows' differences (consecutive rows, their mean taken
        out): the dither alternates tick to tick while the disturbance and the model's error mostly
        change slower, so differencing keeps the instrument and drops most of what would otherwise be
        residual. (eta, se) per axis, NaN where not fitted."""
        rows = self._rows[-k:]
        max_dt = 1.5 * self.T
        out = [(math.nan, math.nan)] * 4
        for i in axes:
            du, da, dp = [], [], []
            for r0, r1 in zip(rows, rows[1:]):
                if r1[0] - r0[0] <= max_dt:  # not across a gap
                    du.append(r1[1 + i] - r0[1 + i])
                    da.append(r1[5 + i] - r0[5 + i])
                    dp.append(r1[9 + i] - r0[9 + i])
            m = len(dp)
            if m < self.settings.min_samples:
                continue
            mu, ma, mp = sum(du) / m, sum(da) / m, sum(dp) / m
            du = [v - mu for v in du]
            da = [v - ma for v in da]
            dp = [v - mp for v in dp]
            szz = sum(v * v for v in dp)
            szu = sum(x * y for x, y in zip(dp, du))
            if szz <= 0.0 or abs(szu) <= 0.25 * szz:  # no instrument, or it does not move the command
                continue
            e = sum(x * y for x, y in zip(dp, da)) / szu
            s2 = sum((y - e * x) ** 2 for x, y in zip(du, da)) / (m - 2)
            out[i] = (e, math.sqrt(s2 * szz) / abs(szu))
        return out

    def _change(self, axes: list[int], m: int, k_max: int) -> list[tuple[float, float]]:
        """The change test on ``axes`` over the last ``m`` rows: per split (the last k rows after it,
        CHANGE_MIN_ROWS <= k <= k_max), least squares of a on (u before, u after, 1, t); the split whose
        eta after reads lowest (eta + z_failed se). (eta, se) per axis, NaN where not fitted.

        From the running sums: with the line (1, t) over the whole window taken out (B^-1, as in
        _gram), the detrended products of u before, u after and a are each split's few differences of
        sums; eta before and after are then a 2 x 2 solve."""
        end = self._end
        lo = end - m
        rows = self._rows
        if rows[-1][0] - rows[lo][0] > 1.5 * self.T * (m - 1):  # a gap in the ticks
            return _NO_QUICK
        st = self.settings
        k_lo, k_hi = CHANGE_MIN_ROWS, min(k_max, m - 4)
        if k_hi < k_lo:
            return _NO_QUICK
        P = self._P
        W = (P[end] - P[lo]).tolist()
        c, s_t, s_tt = W[0], W[1], W[2]
        var = s_tt - s_t * s_t / c
        if var <= 1e-12:
            return _NO_QUICK
        b00, b01, b11 = s_tt / (c * var), -s_t / (c * var), 1.0 / var
        Pl = P[lo].tolist()
        splits = [(k, P[end - k].tolist()) for k in range(k_lo, k_hi + 1)]
        zf, min_x = st.z_failed, st.min_excitation
        dof = m - 4.0
        out = [(math.nan, math.nan)] * 4
        for i in axes:
            o = 3 + 12 * i
            su, sa, stu, sta, suu, saa, sua = W[o], W[o + 1], W[o + 3], W[o + 4], W[o + 6], W[o + 7], W[o + 8]
            wa0, wa1 = b00 * sa + b01 * sta, b01 * sa + b11 * sta  # B^-1 [Sa, Sta]'
            daa = saa - (sa * wa0 + sta * wa1)
            need = (min_x * self.limit[i]) ** 2
            best = (math.inf, math.nan, math.nan)
            for k, S in splits:
                # Before the split: rows lo .. end-k-1 (S - Pl); after: the rest (W - before).
                pu, ptu, puu, pua = S[o] - Pl[o], S[o + 3] - Pl[o + 3], S[o + 6] - Pl[o + 6], S[o + 8] - Pl[o + 8]
                qu, qtu, quu, qua = su - pu, stu - ptu, suu - puu, sua - pua
                wp0, wp1 = b00 * pu + b01 * ptu, b01 * pu + b11 * ptu
                wq0, wq1 = b00 * qu + b01 * qtu, b01 * qu + b11 * qtu
                d11 = puu - (pu * wp0 + ptu * wp1)
                d22 = quu - (qu * wq0 + qtu * wq1)
                d12 = -(pu * wq0 + ptu * wq1)  # u before and u after share no row
                d1a = pua - (pu * wa0 + ptu * wa1)
                d2a = qua - (qu * wa0 + qtu * wa1)
                det = d11 * d22 - d12 * d12
                # The command after the split must move apart from what the other columns explain (det /
                # d11: the part of it that is not the command before or a line in time), or eta after is
                # not told from the disturbance (a constant command in a still sea).
                if d11 <= 0.0 or det <= need * k * d11:
                    continue
                e1 = (d22 * d1a - d12 * d2a) / det
                e2 = (d11 * d2a - d12 * d1a) / det
                s2 = max(daa - e1 * d1a - e2 * d2a, 0.0) / dof
                se = math.sqrt(s2 * d11 / det)
                v = e2 + zf * se
                if v < best[0]:
                    best = (v, e2, se)
            if best[0] < math.inf:
                out[i] = (best[1], best[2])
        return out

    def _solve(self, G: list[list[float]], n: int, dof: float, iv: bool):
        """(eta, se, excitation), each a list of 4 floats, from the detrended products ``G`` (see _gram);
        ``iv``: the dither is the instrument on the axes that have one, else the command itself (least
        squares)."""
        div = max(dof - 1.0, 1.0)
        min_exc = self.settings.min_excitation
        etas, ses, excs = [math.nan] * 4, [math.nan] * 4, [0.0] * 4
        for i, (lim, dithered) in enumerate(self._axis_consts):
            suu, saa, sua, spp, spu, spa, raw_uu, raw_pp = G[i]
            use_p = iv and dithered
            if use_p:
                szz, szu, sza, raw = spp, spu, spa, raw_pp
            else:
                szz = szu = suu
                sza, raw = sua, raw_uu
            # An instrument constant over the window (a dither of one sign throughout): no spread, not the
            # rounding left of the sums it cancels out of.
            if szz <= 1e-9 * raw:
                szz = 0.0
            x = excs[i] = math.sqrt(max(szz, 0.0) / n) / lim
            ok = x >= min_exc or (use_p and szz > 0.0)
            if ok and abs(szu) > 0.25 * szz:  # the instrument moves the command
                e = etas[i] = sza / szu
                s2 = max(saa - 2.0 * e * sua + e * e * suu, 0.0) / div
                ses[i] = math.sqrt(s2 * szz) / abs(szu)
        return etas, ses, excs

    def _axis(self, t: float, axis: int) -> list[FaultDecision]:
        s = self.settings
        fit = self.fits[axis]
        if self.pins[axis] != PIN_AUTO:
            return []
        out: list[FaultDecision] = []
        eta_s, se_s, eta_ls, se_ls = self.short_fits[axis]
        gap = self._gap_run[axis] >= self.fit_every  # every row since the last fit passed the gap test
        ok = math.isfinite(fit.eta) or math.isfinite(eta_s) or gap
        # Testable or not: said once it has held for confirm_s, and only about an axis not healthy.
        run = self._untestable_run[axis] = 0 if ok else self._untestable_run[axis] + 1
        if self.testable[axis] and run >= self.n_confirm and self.state[axis] != HEALTHY:
            self.testable[axis] = False
            out.append(self._record(FaultDecision(t, axis, "untestable", math.nan, "not commanded")))
        elif not self.testable[axis] and ok:
            self.testable[axis] = True
            out.append(self._record(FaultDecision(t, axis, "testable", fit.eta, "commanded again")))
        if not ok:
            self._votes[axis] = ("", 0)
            return out
        want, eta, why = "", math.nan, (math.nan, math.nan)  # why: the fit's (eta, se), written at a decision
        # A fit judges only what came after the axis's last decision, and only as much as the window
        # holds (at the start, or after a gap, a window of a few rows is not window_s of evidence).
        since = min(t - self._decided_at[axis], self._n * self.T + 1e-9)
        failed_iv = math.isfinite(eta_s) and eta_s + s.z_failed * se_s < s.eta_failed
        # Least squares alone convicts only beside a dither fit that is at least not healthy-looking.
        failed_ls = (math.isfinite(eta_ls) and eta_ls + s.z * se_ls < s.eta_failed
                     and (not self._iv[axis] or (math.isfinite(eta_s) and eta_s < s.eta_degraded - 0.25)))
        # Where the long window has already found a fault (the axis degraded, or its fit below the degraded
        # threshold with confidence), the short window need only say failed at z_corroborated: just after a
        # failure the long window, mostly from before it, reads a blend (NN-1: eta 0.4-0.55 7-19 s after).
        # The long fit as evidence: only as much as the rows it was made on (it is made every long_every
        # fits: at the start, one of a few rows stood for the window until the next).
        since_long = min(since, self._long_n * self.T + 1e-9)
        faulty = self.state[axis] == DEGRADED or (since_long >= s.fail_window_s and math.isfinite(fit.eta)
                                                  and fit.eta + s.z * fit.se < s.eta_degraded)
        failed_iv = failed_iv or (faulty and math.isfinite(eta_s) and eta_s + s.z_corroborated * se_s < s.eta_failed)
        eta_q, se_q = self.quick_fits[axis]
        failed_q = math.isfinite(eta_q) and eta_q + s.z_failed * se_q < s.eta_failed and since >= s.quick_window_s
        eta_c, se_c = self.change_fits[axis]
        failed_c = (math.isfinite(eta_c) and eta_c + s.z_failed * se_c < s.eta_failed
                    and since >= self.n_change * self.T - 1e-9)
        if (failed_iv or failed_ls) and since >= s.fail_window_s:  # the short window: a failure
            e, se = (eta_s, se_s) if failed_iv else (eta_ls, se_ls)
            want, eta, why = FAILED, 0.0, (e, se)
        elif failed_q:  # the quick window: a failure's first seconds
            want, eta, why = FAILED, 0.0, (eta_q, se_q)
        elif failed_c:  # the change test: the disturbance from before the split
            want, eta, why = FAILED, 0.0, f"change, eta {eta_c:.2f}+-{se_c:.2f}"
        elif gap and since >= s.fail_window_s and self.state[axis] != FAILED:
            # The gap test (a saturated command has no wiggle to fit): with the disturbance within the
            # observer's bound (the largest the design expects), eta is at most (a sgn(u) + bound) / |u|.
            r = self._rows[-1]
            e_max = (r[5 + axis] * math.copysign(1.0, r[1 + axis]) + self.bound[axis]) / abs(r[1 + axis])
            want, eta, why = FAILED, 0.0, f"saturated, eta<={e_max:.2f}"
        elif math.isfinite(fit.eta) and (since_long >= s.window_s or faulty and since_long >= s.fail_window_s):
            hi, lo = fit.eta + s.z * fit.se, fit.eta - s.z * fit.se
            # A degraded axis may be found failed on the long window once the samples since its decision
            # fill the short one (the share of the command sent is the same quantity before and after).
            if hi < s.eta_failed:
                want, eta = FAILED, 0.0
            elif since < s.window_s:
                pass
            elif hi < s.eta_degraded and fit.eta > s.eta_failed:
                # Not while the short window reads the axis lower than the long one with confidence: the
                # fault is still growing (a failure's first seconds read as a blend on the long window).
                if not (math.isfinite(eta_s) and eta_s + s.z * se_s < fit.eta):
                    want, eta = DEGRADED, min(max(fit.eta, s.eta_failed), s.eta_degraded)
            elif lo > s.eta_recovered:
                want, eta = HEALTHY, 1.0
            why = (fit.eta, fit.se)
        if not want or (want == self.state[axis] and want != DEGRADED):
            # A candidate survives a tick or two without support (a fit that bounces), not more.
            self._lapse[axis] += 1
            if self._lapse[axis] > self.n_lapse:
                self._votes[axis] = ("", 0)
            return out
        if want == DEGRADED and self.state[axis] == DEGRADED:
            # Already degraded: eta is the mean of the fits since the decision (each alone is +-0.1);
            # a move of it by more than 0.05 is a decision.
            acc = self._eta_acc[axis]
            acc[0] += eta
            acc[1] += 1
            mean = acc[0] / acc[1]
            if abs(mean - self.eta[axis]) > 0.05:
                out += self._decide(t, axis, DEGRADED, mean, f"mean of {acc[1]} fits", keep=True)
            return out
        cand, count = self._votes[axis]
        count = count + 1 if cand == want else 1
        self._votes[axis] = (want, count)
        self._lapse[axis] = 0
        if count >= self.n_confirm:
            self._votes[axis] = ("", 0)
            out += self._decide(t, axis, want, eta, why if isinstance(why, str) else f"eta {why[0]:.2f}+-{why[1]:.2f}")
        return out

    def _decide(self, t: float, axis: int, state: str, eta: float, why: str,
                keep: bool = False) -> list[FaultDecision]:
        if state == self.state[axis] and (state != DEGRADED or eta == self.eta[axis]):
            return []
        self.state[axis] = state
        self.eta[axis] = eta
        self._idle = False
        if not keep:  # a new state: later fits judge only what comes after it
            self._decided_at[axis] = t
            self._eta_acc[axis] = [eta, 1] if state == DEGRADED else [0.0, 0]
        c = math.nan
        if self._recent is not None and state in (FAILED, DEGRADED):
            H, k = self._recent
            c = (H[4 + 12 * axis] - eta * H[3 + 12 * axis]) / k  # the mean of a - eta u over the short window
        return [self._record(FaultDecision(t, axis, state, eta, why, c))]

    def _record(self, d: FaultDecision) -> FaultDecision:
        self.decisions.append(d)
        return d

    @property
    def failed_axes(self) -> frozenset[int]:
        return frozenset(i for i in range(4) if self.state[i] == FAILED)

    def efficiency(self) -> np.ndarray:
        """The share each axis delivers for the model's rescaling: eta on degraded axes, 1 elsewhere
        (a failed axis is taken out of the model instead)."""
        return np.array([self.eta[i] if self.state[i] == DEGRADED else 1.0 for i in range(4)])
