"""One control tick, independent of any transport: mission phases, disturbance estimate, NN-sQP.

The companion process (over MAVLink or CAN) and the in-process simulation both drive this object:
``tick(t, x)`` with the vehicle's clock and state in, the thrust out.

Delay compensation (``NMPCSettings.input_delay_s`` = d > 0): a command computed from the sample taken
at t acts on the vehicle only from t + d (state uplink, solve, command downlink). The tick then plans
from where the vehicle will be at t + d: the measured state is carried forward through eq. (3) (RK4)
under the commands already sent that act in [t, t + d) (each from its own tick time + d, with the
disturbance estimate added), and the horizon's references are taken at t + d + j T. The observer stays
on the measured states, with the time-weighted mean of the commands that acted over each step as its
input: fed the predicted states, it would estimate a bias that its own d_hat put there (it drifted to
8 N in a nominal set-point phase). d = 0 is the paper's controller, bit for bit.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.core.dtmodel import DTModel
from companion.core.dynamics import Dynamics
from companion.core.estimation import InputDisturbanceObserver
from companion.core.faults import AXIS_NAMES, PIN_AUTO, PIN_HEALTHY, FaultDecision, ThrusterFaultDetector
from companion.core.guidance import underactuated_headings
from companion.core.integrators import rk4_step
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
    #: The state the tick planned from: the measured one, or with a delay the prediction at t + d.
    planned_from: np.ndarray | None = None
    #: Axes whose disturbance estimate sits at the observer's bound (bit 1 << axis; 0: none).
    at_bound: int = 0
    #: The thruster-fault detector's decisions taken at this tick (core/faults.py).
    faults: list[FaultDecision] = field(default_factory=list)


#: The sway axis: without its thruster the references take the guidance's headings (core/guidance.py).
SWAY = 1
#: RK4 substep of the forward prediction through the delay [s] (eq. (3) is slow: 4 steps for 0.4 s).
DELAY_STEP_S = 0.1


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
        # ``mpc``: any object with NNSQP's solve / set_failed_axes / reset (a benchmark peer).
        self.mpc = mpc if mpc is not None else NNSQP(model, params, settings)
        self.dynamics = Dynamics(params)
        self.observer = InputDisturbanceObserver(model, observer_gain, np.asarray(observer_bound))
        self.runner = MissionRunner(mission)
        self._eta_sent = np.ones(4)  # the efficiency under which the last command went out
        self._dither_sent = np.zeros(4)  # the detector's dither in the last command
        self._dither_untold = np.zeros(4)  # the part of it on failed axes, not told to the observer
        self._headroom = np.zeros(4)  # the box kept free for the dither (NNSQP.set_headroom), as last set
        self.failed_axes: set[int] = set()
        self._told: set[int] = set()  # failed axes the vehicle reported (ESC) or the caller set
        self._told_eta = np.ones(4)  # degraded axes' shares, as reported
        #: The thruster-fault detector (core/faults.py); None: faults only as the vehicle reports them.
        self.detector: ThrusterFaultDetector | None = None
        #: Whether the detector runs (fits, decides, dithers) this tick: the caller's switch (FLT_DETECT).
        self.detecting = True
        #: FLT_DETECT's default for the companion process (0 off, 1 on, 2 auto; config/faults.toml).
        self.detector_mode = 2
        #: The share of its command each axis delivers, as the model is told (u = eta tau).
        self.efficiency = np.ones(4)
        #: Why the mission was given up for a fault the controller cannot fly with (None: it was not).
        self.fail_safe: str | None = None
        # Commands sent, as (vehicle time of the tick, tau): those still acting within the delay.
        self._sent: deque[tuple[float, np.ndarray]] = deque(maxlen=64)

    def set_failed_axes(self, axes: set[int]) -> None:
        """The thrusters the vehicle reports failed (ESC telemetry), from the next tick's solve."""
        self._told = set(axes)
        self._apply_faults()

    def set_efficiency(self, eta: np.ndarray) -> None:
        """The share of its command each axis delivers as the vehicle reports it (4,) in (0, 1] (ESC
        telemetry, or a run told the fault): it overrides the detector's estimate, from the next solve."""
        eta = np.asarray(eta, dtype=float)
        if eta.shape != (4,) or not np.all((eta > 0.0) & (eta <= 1.0)):
            raise ValueError(f"efficiency must be 4 values in (0, 1], got {eta.tolist()}")
        self._told_eta = eta.copy()
        self._apply_faults()

    def attach_detector(self, detector: ThrusterFaultDetector) -> None:
        """Find faults from the response too (core/faults.py), once per tick."""
        box = self.params.thrust_limit_array * (1.0 - self.settings.input_margin)
        if detector.dithered and np.any(detector.dither_amplitude >= box):
            raise ValueError(f"the fault detector's dither {detector.dither_amplitude.tolist()} leaves no room in the "
                             f"thrust box {box.tolist()} (config/faults.toml dither: below each axis's limit)")
        self.detector = detector

    def _apply_faults(self) -> None:
        found = self.detector.failed_axes if self.detector is not None else frozenset()
        # An axis pinned healthy (FLT_PIN_* 2) is the operator's word over the detector's and over the
        # ESC reports' (a motor whose telemetry is wrong); pinned failed, the detector holds it failed.
        pins = self.detector.pins if self.detector is not None else [PIN_AUTO] * 4
        overridden = np.array([p == PIN_HEALTHY for p in pins])
        failed = {a for a in self._told if not overridden[a]} | set(found)
        if failed != self.failed_axes:
            self.failed_axes = failed
            self.mpc.set_failed_axes(failed)
        eta = self.detector.efficiency() if self.detector is not None else np.ones(4)
        eta = np.where((self._told_eta < 1.0) & ~overridden, self._told_eta, eta)
        eta[sorted(failed)] = 1.0
        if not np.array_equal(eta, self.efficiency):
            self.efficiency = eta
            if hasattr(self.mpc, "set_efficiency"):
                self.mpc.set_efficiency(eta)
        if failed - {SWAY}:  # no guidance flies without surge, heave or yaw: neutral, until cleared
            if self.fail_safe is None:
                names = "".join(AXIS_NAMES[a] for a in sorted(failed - {SWAY}))
                self.fail_safe = f"thruster {names} failed: mission aborted, neutral thrust"
        else:
            self.fail_safe = None

    def _keep_headroom(self) -> None:
        """While the detector dithers, the solver's box leaves room for the whole dither: a command at its
        limit would clip it to one side (+3 / -0.5 N on sway), and the failure it is there to find is what
        drives the command to the limit (the controller winds up against the thrust it lost)."""
        want = self._headroom
        if self.detector is not None and self.detecting and self.detector.dithered:
            want = self.detector.dither_amplitude
        elif self._headroom.any():
            want = np.zeros(4)
        if want is not self._headroom and hasattr(self.mpc, "set_headroom"):
            self.mpc.set_headroom(want)
            self._headroom = want

    def _detect(self, t: float) -> list[FaultDecision]:
        """The detector's step on what the observer just measured (the command over the step was
        sent as u / eta: the detector fits the share of the command itself)."""
        if self.detector is None or not self.detecting:
            return []
        io = self.observer.step_io
        if io is None:
            return self.detector.update(t, None, None)
        u_eff, a = io
        decisions = self.detector.update(t, u_eff / self._eta_sent + self._dither_untold, a, self._dither_sent)
        if decisions:
            obs = self.observer
            for dec in decisions:  # the observer took the missing thrust for a disturbance: re-based
                if math.isfinite(dec.disturbance):
                    b = obs.bound[dec.axis]
                    obs.d_hat[dec.axis] = min(max(dec.disturbance, -b), b)
            self._apply_faults()
        return decisions

    def pin_thruster(self, t: float, axis: int, mode: int) -> list[FaultDecision]:
        """A parameter pins a thruster's state (core/faults.PIN_*): applied from the next solve."""
        if self.detector is None:
            raise ValueError("no fault detector attached")
        decisions = self.detector.pin(axis, mode, t)
        self._apply_faults()
        return decisions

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
        if (self.efficiency < 1.0).any():
            self.mpc.set_efficiency(self.efficiency)
        self._headroom = np.zeros(4)  # the new solver's: set again at the next tick

    def sent(self, t: float, x: np.ndarray | None, tau: np.ndarray) -> None:
        """``tau`` went out in answer to the sample (``t``, ``x``) without a tick's solve (a fallback).

        Keeps the observer's prediction and the delay's command history right; ``x`` None or not finite:
        the observer forgets its prediction instead.
        """
        tau = np.asarray(tau, dtype=float) * self.efficiency  # the thrust that acts (u = eta tau)
        self._eta_sent = self.efficiency
        self._dither_sent = np.zeros(4)
        self._dither_untold = np.zeros(4)
        self._record(t, tau)
        if x is not None and np.all(np.isfinite(x)):
            self.observer.applied(x, tau if self.delay <= 0.0 else self._mean_acting(t, t + self.model.T))
        else:
            self.observer.forget()

    def resume(self, neutral: bool = False) -> None:
        """After a gap in the ticks (failsafe, lost samples): no stale warm start or prediction.

        ``neutral``: zero thrust was sent meanwhile (a failsafe, an idle spell, a vehicle restart), so
        that is what acts within the next tick's delay. Otherwise the commands sent still act.
        """
        self.mpc.reset()
        self.observer.forget()
        if neutral:
            self._sent.clear()
            self._sent.append((-math.inf, np.zeros(4)))

    def record_command(self, t: float, tau: np.ndarray) -> None:
        """``tau`` was sent at vehicle time ``t`` instead of a tick's result (neutral in safe mode, say):
        it is what acts from t + d. The observer is not told (see :meth:`sent` for that)."""
        self._record(t, np.asarray(tau, dtype=float))

    def replace_command(self, t: float, tau: np.ndarray) -> None:
        """What went out in answer to the sample at ``t`` was ``tau``, not the tick's own result (the tick
        overran and a fallback went out): the delay's history is corrected. Nothing is recorded when
        the history no longer holds ``t`` (superseded)."""
        for i, (ts, _) in enumerate(self._sent):
            if ts == t:
                self._sent[i] = (ts, np.array(tau, dtype=float))
                return

    @property
    def delay(self) -> float:
        return self.settings.input_delay_s

    def _record(self, t: float, tau: np.ndarray) -> None:
        self._sent.append((float(t), np.array(tau, dtype=float)))
        while len(self._sent) > 1 and self._sent[1][0] + self.delay <= t:  # superseded before t
            self._sent.popleft()

    def _acting(self, t0: float, t1: float) -> list[tuple[float, np.ndarray]]:
        """The commands acting on the vehicle in [t0, t1): (duration, tau) in order.

        The command sent at tick time t_j acts from t_j + d until the next one does; before the first
        one recorded (or the neutral of :meth:`resume`), zero thrust.
        """
        d = self.delay
        starts: list[tuple[float, np.ndarray]] = [(t0, np.zeros(4))]
        for t_j, tau_j in self._sent:
            begin = t_j + d
            if begin <= t0 + 1e-9:
                starts[0] = (t0, tau_j)
            elif begin < t1 - 1e-9:
                starts.append((begin, tau_j))
        ends = [b for b, _ in starts[1:]] + [t1]
        return [(e - b, tau) for (b, tau), e in zip(starts, ends) if e - b > 1e-9]

    def _mean_acting(self, t0: float, t1: float) -> np.ndarray:
        """The time-weighted mean of the commands acting in [t0, t1): the observer's input over a step.

        With no delay, the command just sent. With one, the step holds the previous command for d and
        this one for T - d; the model takes one input per step, so it gets their mean (exact for the
        part of the response that is linear in the input over a step).
        """
        parts = self._acting(t0, t1)
        return sum(span * tau for span, tau in parts) / max(t1 - t0, 1e-12)

    def ahead(self, t: float, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(t + d, the state predicted there) from the sample (``t``, ``x``); (t, x) when d = 0.

        Eq. (3) by RK4 under the commands acting in [t, t + d), each with the disturbance estimate
        added (failed thrusters give nothing).
        """
        d = self.delay
        x = np.asarray(x, dtype=float)
        if d <= 0.0:
            return t, x
        failed = sorted(self.failed_axes)
        y = x.copy()
        for span, tau_j in self._acting(t, t + d):
            u = tau_j + self.observer.d_hat
            u[failed] = 0.0
            n = max(1, int(np.ceil(span / DELAY_STEP_S - 1e-9)))
            for _ in range(n):
                y = rk4_step(self.dynamics, y, u, span / n)
        return t + d, y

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
        if self.fail_safe is not None and not runner.finished:
            runner.finished = runner.failed = True
            events.append(PhaseEvent("failed", runner.index, runner.spec.name, t, self.fail_safe))
        if runner.finished:
            self.sent(t, x, np.zeros(4))
            return TickOutput(np.zeros(4), np.full(8, np.nan), runner.index, runner.spec.name, runner.kind,
                              self.observer.d_hat.copy(), 1e3 * (time.perf_counter() - t0), None, events, True)
        # The observer works on what was measured; the plan starts where this tick's command starts to
        # act: at t + d, from the state predicted there (the same as measured when d = 0).
        d_hat = self.observer.update(x)
        faults = self._detect(t)
        if faults:
            d_hat = self.observer.d_hat.copy()
        if self.fail_safe is not None:  # a fault the controller cannot fly with, found just now
            runner.finished = runner.failed = True
            events.append(PhaseEvent("failed", runner.index, runner.spec.name, t, self.fail_safe))
            self.sent(t, x, np.zeros(4))
            return TickOutput(np.zeros(4), np.full(8, np.nan), runner.index, runner.spec.name, runner.kind,
                              d_hat, 1e3 * (time.perf_counter() - t0), None, events, True, faults=faults)
        t_plan, x_plan = self.ahead(t, x)
        if not np.all(np.isfinite(x_plan)):
            raise ValueError("the state predicted through the input delay is not finite")
        N, T = self.settings.horizon, self.model.T
        x_ref, accel, ref_now = runner.references(t_plan, N, T, float(x_plan[3]))
        if not (np.isfinite(x_ref).all() and np.isfinite(accel).all()):
            raise ValueError(f"phase {runner.spec.name!r}: its reference is not finite ahead of t = {t:g} s "
                             "(an expression out of its domain, e.g. sqrt of a negative number?)")
        # Feed-forward u_d: the thrust that makes the model follow the reference, less the disturbance.
        u_ref = self.dynamics.inverse(x_ref, accel) - d_hat
        if SWAY in self.failed_axes:  # no sway force: head where the force is needed (core/guidance.py)
            x_ref = underactuated_headings(x_ref, u_ref, ref_now, x_plan[:3], T)
            u_ref = self.dynamics.inverse(x_ref, accel) - d_hat
        if t_plan != t:
            ref_now = runner.reference_now(t, float(x[3]))  # what the measured state is compared with
        deadline = None if budget_s is None else t0 + budget_s
        self._keep_headroom()
        result = self.mpc.solve(x_plan, x_ref, d_hat, runner.kind, u_ref, self.observer.offset, deadline)
        self._record(t, result.tau)
        self.observer.applied(x, result.tau if self.delay <= 0.0 else self._mean_acting(t, t + T))
        # The plan is in the thrust that acts (u = eta tau): a degraded axis is commanded u / eta.
        self._eta_sent = self.efficiency
        tau = result.tau if not (self.efficiency < 1.0).any() else result.tau / self.efficiency
        if self.detector is not None and self.detecting and self.detector.dithered:
            # The detector's dither (core/faults.py), inside the thrust limits; the observer and the
            # delay's history are told what went out.
            lim = self.params.thrust_limit_array
            p = self.detector.dither()
            sent = np.minimum(np.maximum(tau + p, -lim), lim)
            self._dither_sent = sent - tau
            tau = sent
            # A failed axis delivers nothing: its dither (kept, so that a recovery shows) is not told to
            # the observer, which would take the thrust missing from it for a disturbance on that axis
            # and feed the noise to the plan; the detector is given it in the command instead.
            failed = np.zeros(4, dtype=bool)
            failed[sorted(self.failed_axes)] = True
            self._dither_untold = np.where(failed, self._dither_sent, 0.0)
            acting = (tau - self._dither_untold) * self.efficiency
            self._sent[-1] = (self._sent[-1][0], acting)
            self.observer.applied(x, acting if self.delay <= 0.0 else self._mean_acting(t, t + T))
        return TickOutput(tau, ref_now, runner.index, runner.spec.name, runner.kind, d_hat,
                          1e3 * (time.perf_counter() - t0), result, events, planned_from=x_plan,
                          at_bound=self.observer.at_bound, faults=faults)
