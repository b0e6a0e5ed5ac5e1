"""The control loop (a part of the Companion): samples in, one command out per sample, a tick of the NMPC
every T of the vehicle's clock, the supervisor's decisions carried out (app/supervisor.py).

In real time the solve runs in the ``nmpc`` worker with a deadline; an overrunning solve keeps running
on the autopilot while the loop sends the shifted previous plan, applies no request until it ends
(one writer), and then corrects the delay's history and reports the late tick's phase events
(:meth:`ControlLoop._collect_late`). In lockstep every sample is answered with exactly one command.
"""

from __future__ import annotations

import concurrent.futures
import math
import time
from dataclasses import replace

import numpy as np

from companion.app.config import CompanionConfig, GcsConfig, load_companion_config  # noqa: F401
from companion.app.ground import (
    FLYING_MODES,
    MODE_AUTO,
    MODE_MANUAL,
)
from companion.app.handover import ARDUSUB_MANUAL, mode_name
from companion.app.supervisor import (
    FALLBACK,
    IDLE,
    NEUTRAL,
    AutopilotLeft,
    Count,
    EndRun,
    NoState,
    Release,
    ResumeNeutral,
    SetMode,
    Solved,
    StateBack,
    SwapBackend,
    Text,
    solve_failure,
)
from companion.app.vehicle import StateSample
from companion.link.mavlink import mav
from companion.solvers.registry import fallback_order


class ControlLoop:
    """The loop side of :class:`companion.runtime.Companion` (a mixin: the state is the Companion's)."""

    def run(self, start: bool = True, vehicle_timeout_s: float = 10.0, max_wall_s: float | None = None,
            waited_s: float = 0.0) -> bool:
        """Connect and fly; returns whether the mission completed.

        ``start``: arm, set MANUAL on the vehicle and fly the autopilot's mission now, ending when it
        ends (``companion run --start``). Otherwise wait in MANUAL for the ground station.
        ``waited_s``: how long the vehicle was already waited for (the profile's probe), said with
        ``vehicle_timeout_s`` when none came.
        """
        self.start()
        try:
            if not self.wait_for_vehicle(vehicle_timeout_s):
                host, port = self.cfg.vehicle_address
                self.exit_reason = (f"no message from the vehicle at {host}:{port} within "
                                    f"{vehicle_timeout_s + waited_s:g} s "
                                    f"(is it running? is --vehicle right?)")
                self._note(self.exit_reason)
                return False
            self.link.request_streams()
            if self.beside is not None:
                self.beside.connect()  # ArduSub's rules, the id our thrust goes out with, its mission
            self.ready = True
            if not start:
                self._resume()
            if start:
                why = self.arm_refusal()  # (it waits for the first sample: the streams were just asked for)
                if why is not None:
                    self.exit_reason = f"not arming: {why}"
                    self.statustext(self.exit_reason, mav.MAV_SEVERITY_CRITICAL)
                    return False
                why = self.beside.thrust_refusal() if self.beside is not None else None
                if why is not None:
                    self.exit_reason = why
                    return False
                if not self.link.arm_and_manual():
                    self.exit_reason = "the vehicle did not arm (or take MANUAL)"
                    return False
                self._we_armed = True
                self.exit_on_complete = True
                self.supervisor.start_run = True
                self.mode = self.requested_mode = MODE_AUTO  # before the loop: no other writer yet
                self._has_plan = True
                self._in_mission = True
                self.mission_state = mav.MISSION_STATE_ACTIVE
                self.statustext(f"mission {self.ap.runner.mission.name} started", mav.MAV_SEVERITY_NOTICE)
            self._fly(max_wall_s)
        finally:
            self._shutdown()
        return self.completed

    def _active(self) -> bool:
        return self.vehicle_armed and self.mode in FLYING_MODES and self._has_plan

    def _fly(self, max_wall_s: float | None) -> None:
        T = self.T
        wall_end = None if max_wall_s is None else time.monotonic() + max_wall_s
        t_start: float | None = None
        next_tick = 0.0
        last_tick_t: float | None = None
        command = np.zeros(4)
        last_good = time.monotonic()
        last_sent = 0.0
        failed_now: frozenset[int] = frozenset()
        was_active = False
        idle_pace: tuple[float, float] | None = None  # (vehicle t, wall) when idling began (lockstep)
        prev_sample_t: float | None = None
        while not self._stop.is_set():
            if wall_end is not None and time.monotonic() > wall_end:
                self._note("wall-clock limit reached")
                break
            self._drain_events()
            if self.beside is not None and self.mode in FLYING_MODES and self.link.vehicle_mode is not None \
                    and self.link.vehicle_mode != ARDUSUB_MANUAL:
                self._do(self.supervisor.step(AutopilotLeft(
                    f"ArduSub left MANUAL for {mode_name(self.link.vehicle_mode)}")))
            if self.exit_reason is not None:  # a --start mission that can no longer complete
                self.statustext(f"ending: {self.exit_reason}", mav.MAV_SEVERITY_CRITICAL)
                break
            # In lockstep the vehicle's clock waits for us, so a slow machine is not a dead link.
            timeout = self.tunables.state_timeout_s
            stale_s = timeout if not self.cfg.lockstep else max(10.0, timeout)
            self.link.wait(min(0.1, self.cfg.refresh_s))
            now = time.monotonic()
            sample, bad = self.link.take()
            if sample is None:
                if bad is None and self.failsafe is None and now - last_good > stale_s:
                    bad = f"no state for {stale_s:g} s"
                if bad is not None:
                    self._do(self.supervisor.step(NoState(bad)))
                if self.failsafe is not None:
                    command = np.zeros(4)
                    if bad is not None or now - last_sent >= self.cfg.refresh_s:
                        self._idle()  # a bad sample is answered too (lockstep waits for it)
                        last_sent = now
                elif not self.cfg.lockstep and now - last_sent >= self.cfg.refresh_s:
                    if self.onboard and not self._active():
                        self._release()
                    else:
                        self._send(command)  # keep the override alive between samples
                    last_sent = now
                continue
            last_good = now
            if self.cfg.lockstep and self.failsafe is None and prev_sample_t is not None \
                    and sample.t - prev_sample_t > self.tunables.state_timeout_s:
                # In lockstep the wall clock says nothing; a gap on the vehicle's clock is the outage.
                self._do(self.supervisor.step(NoState(f"no state for {sample.t - prev_sample_t:.1f} s of "
                                                      f"vehicle time")))
            prev_sample_t = sample.t
            if self.link.clock_reset.is_set():  # the vehicle restarted: its clock starts again
                self.link.clock_reset.clear()
                t_start = last_tick_t = None
                self._pending = None
                self.ap.resume(neutral=True)
            self._do(self.supervisor.step(StateBack()))
            if t_start is None:
                t_start, next_tick = sample.t, sample.t
            if sample.t >= next_tick - 1e-6:
                solve_running = self._pending is not None and not self._pending.done()
                if not solve_running:
                    # One writer: the requests change what the autopilot flies, so never while an
                    # overrunning solve is still inside ap.tick (they wait for its end).
                    self._apply_requests(sample)
                active = self._active()
                plan = self.supervisor.plan_tick(active, solve_running, self.counters.ticks)
                if plan == IDLE:
                    if was_active:
                        self.ap.resume(neutral=True)
                    was_active = False
                    command = np.zeros(4)
                    if self.cfg.lockstep:  # idle time runs at real time, not as fast as we can answer
                        if idle_pace is None:
                            idle_pace = (sample.t, now)
                        ahead = (sample.t - idle_pace[0]) - (now - idle_pace[1])
                        if ahead > 0:
                            self._stop.wait(min(ahead, 1.0))
                    last_tick_t = sample.t
                    next_tick = t_start + (math.floor((sample.t - t_start) / T + 1e-6) + 1) * T
                    self._idle()
                    self._esc_command(np.zeros(4))
                    last_sent = time.monotonic()
                    continue
                idle_pace = None
                if not was_active:
                    self.ap.resume(neutral=True)
                    was_active = True
                # ESC telemetry (ESC_TELEMETRY_*, esc.Status; core/escstate.py): partly lost axes told now,
                # failed ones (eta 0) with ESC_INFO's below.
                if self._pending is None:
                    self._esc_decide(sample.t)
                mode = self.tunables.fault_detect  # FLT_DETECT: 2 auto, on unless the vehicle reports its ESCs
                esc_decides = self.link.esc_reporting or self.esc.reporting  # ESC_INFO, or every motor's rpm
                self.ap.detecting = mode == 1 or (mode == 2 and not esc_decides)
                reported = self.link.failed_reported | self.esc.failed_axes()
                if reported != failed_now and self._pending is None:
                    self.ap.set_failed_axes(set(reported))
                    failed_now = reported
                    self.counters.mode_switches += 1
                    names = ", ".join("XYZN"[a] for a in sorted(reported)) or "none"
                    mode = "underactuated NMPC" if reported else "fully actuated NMPC"
                    self.statustext(f"thrusters failed: {names}: {mode}", mav.MAV_SEVERITY_WARNING)
                if plan == FALLBACK:
                    command = self._fallback()  # the last solve is still running
                    self.counters.overruns += 1
                    self._solver_health(False)
                elif plan == NEUTRAL:
                    self.counters.ticks += 1
                    command = np.zeros(4)  # safe mode: neutral; a solve is tried every few ticks
                    self.ap.record_command(sample.t, command)
                else:
                    if self._pending is not None:  # it finished late: its prediction is stale
                        self._collect_late()
                    elif last_tick_t is not None and sample.t - last_tick_t > 1.5 * T:
                        self.ap.resume()  # samples were lost: no stale prediction
                    command, out = self._tick(sample)
                    if self.safe_mode is not None:
                        command = np.zeros(4)
                        self.ap.record_command(sample.t, command)
                    if out is not None and out.finished:
                        self._report_tick()  # its events first, then the end of the mission
                        self.completed = not self.ap.runner.failed
                        if self.exit_on_complete:
                            self.finished = True
                            self._send(np.zeros(4))
                            break
                        self._mission_done(sample, out)
                        command = np.zeros(4)
                last_tick_t = sample.t
                next_tick = t_start + (math.floor((sample.t - t_start) / T + 1e-6) + 1) * T
            else:
                self.counters.refreshes += 1
            if self.onboard and not self._active():
                self._release()  # yielded since the tick (the pilot, ArduSub's mode): nothing more
                self._esc_command(np.zeros(4))
            else:
                self._send(command)
                self._esc_command(command)  # what the motors were told, for the ESC telemetry's test
            last_sent = time.monotonic()
            self._report_tick(last_sent)

    def _telemetry(self, sample: StateSample, out, solve_ms: float) -> None:
        """Every tick: the thruster-fault decisions and the phase events, then the figures (app/telemetry.py)."""
        for dec in getattr(out, "faults", ()):
            self.statustext(dec.text, mav.MAV_SEVERITY_WARNING)
            self._note(f"{dec.text} at t={dec.t:.2f} s")
        self.telemetry.observer_bound(out.at_bound, self.ap.observer.bound)
        self._report_events(out)
        item = self.gcs.missions.current if self.gcs is not None and self.mode == MODE_AUTO else -1
        phase = out.phase if self._in_mission else -1  # -1: not in a mission phase (a hold)
        self.telemetry.tick(sample, out, self.mode, phase, item, self.output.applied(out.tau), solve_ms)

    def _solver_health(self, ok: bool, soft: bool = False) -> None:
        """A tick's solve, usable or not, to the supervisor (backend swap, safe mode, recovery); ``soft``:
        a failed solve whose QPs solved ("restoring", app/supervisor.solve_failure)."""
        s = self.ap.settings
        alternatives = () if ok else tuple(fallback_order(s.formulation, s.qp_backend))  # not every tick
        self._do(self.supervisor.step(Solved(ok, s.qp_backend, alternatives, soft=soft)))

    def _do(self, actions) -> None:
        """Carry out the supervisor's actions (the control loop's thread)."""
        for act in actions:
            if isinstance(act, Text):
                self.statustext(act.text, int(act.severity))
            elif isinstance(act, Count):
                setattr(self.counters, act.name, getattr(self.counters, act.name) + 1)
            elif isinstance(act, ResumeNeutral):
                self.ap.resume(neutral=True)
            elif isinstance(act, SwapBackend):  # a request: never while a solve still runs (one writer)
                self._queue(lambda _s, b=act.backend: self.ap.reconfigure(replace(self.ap.settings, qp_backend=b)))
            elif isinstance(act, SetMode):
                if self.mode != act.mode:
                    self._set_mode(int(act.mode), None)
            elif isinstance(act, EndRun):
                self.exit_reason = act.reason
            elif isinstance(act, Release):
                self._yield(act.reason, act.always)

    def _yield(self, reason: str, always: bool = False) -> None:
        """Beside an autopilot: give the sticks back now (the loop's thread, the one writer of the mode):
        the override channels released, MANUAL, and a STATUSTEXT when the companion was flying."""
        flying = self.mode in FLYING_MODES and self._has_plan
        self._release()
        if self.mode != MODE_MANUAL or self.requested_mode != MODE_MANUAL:
            self.requested_mode = MODE_MANUAL
            self._enter_mode(MODE_MANUAL, None, None)
        if flying:
            self.statustext(f"released control to the pilot: {reason}", mav.MAV_SEVERITY_WARNING)
        elif always:
            self.statustext(f"{reason}: the pilot has control", mav.MAV_SEVERITY_CRITICAL)

    def _post(self, event) -> None:
        """An event for the supervisor from another thread: taken by the control loop's next turn."""
        self._events.append(event)

    def _drain_events(self) -> None:
        while self._events:
            self._do(self.supervisor.step(self._events.popleft()))

    @property
    def failsafe(self) -> str | None:
        return self.supervisor.failsafe

    @property
    def safe_mode(self) -> str | None:
        return self.supervisor.safe_mode

    def _fallback(self) -> np.ndarray:
        """The shifted previous plan: its next input at each tick without a fresh solve."""
        self.counters.fallbacks += 1
        self._plan_age += 1
        if self._last_plan is None:
            return np.zeros(4)
        lim = self.ap.params.thrust_limit_array
        return np.clip(self._last_plan[min(self._plan_age, len(self._last_plan) - 1)], -lim, lim)

    def _collect_late(self) -> None:
        """The overrunning solve has ended (the loop, before the next tick): its command was never sent,
        so the delay's history gets what was (the fallback) and the warm start and the observer's
        prediction are dropped; its phase events (an item reached, a phase done) did happen, and are
        reported."""
        fut, self._pending = self._pending, None
        t, tau = self._pending_sent
        self.ap.replace_command(t, tau)
        self.ap.resume()
        try:
            out = fut.result(timeout=0)
        except Exception:  # noqa: BLE001 - it failed late: nothing to report (counted when it overran)
            return
        self._report_events(out)

    def _tick(self, sample: StateSample):
        """One NMPC tick; returns (command, TickOutput or None when it fell back)."""
        self.counters.ticks += 1
        try:
            if self.cfg.lockstep:
                out = self.ap.tick(sample.t, sample.x)
            else:
                # The budget is in wall time: a SITL running faster than real time shortens it.
                budget = self.tunables.deadline_fraction * self.T / max(1.0, self.link.rate)
                left = max(0.0, budget - (time.monotonic() - sample.rx_time))
                fut = self._worker.submit(self.ap.tick, sample.t, sample.x, 0.8 * left)
                try:
                    out = fut.result(timeout=left)
                except concurrent.futures.TimeoutError:
                    self.counters.overruns += 1
                    self._pending = fut
                    self._solver_health(False)
                    tau = self._fallback()
                    self._pending_sent = (sample.t, tau)  # what went out instead of its result
                    return tau, None
        except Exception as exc:  # noqa: BLE001 - a failed solve falls back, never stops the loop
            tau = self._fallback()
            self.ap.sent(sample.t, sample.x, tau)
            self._note(f"tick at t={sample.t:.2f} s failed: {exc!r}; shifted previous plan")
            self._solver_health(False)
            return tau, None
        res = out.result
        if res is not None:
            failure = solve_failure(res)
            self._solver_health(failure is None, soft=failure == "soft")
            if self.safe_mode is not None:
                return np.zeros(4), out  # still failing: neutral
            self._last_plan, self._plan_age = res.plan, 0
        self._to_report = (sample, out)  # after the command has gone out (_report_tick)
        return out.tau, out

    def _report_tick(self, sent_at: float | None = None) -> None:
        """The tick's telemetry, log record and progress: after its command went out (at ``sent_at``), so
        that they do not delay it. Its solve_ms is the sample-to-command time, what the vehicle sees."""
        if self._to_report is None:
            return
        (sample, out), self._to_report = self._to_report, None
        solve_ms = 1e3 * ((time.monotonic() if sent_at is None else sent_at) - sample.rx_time)
        self._telemetry(sample, out, solve_ms)
        if self.log is not None and not out.finished:
            self.log(sample, out, self.output.applied(out.tau), solve_ms)
        if self.progress is not None and self.counters.ticks % max(1, int(50 / self.T)) == 0:
            self.progress(sample.t, out.phase_name)

    def _shutdown(self) -> None:
        """However the run ends: neutral (beside an autopilot: the sticks released), and the vehicle
        disarmed if the companion armed it (where it is the autopilot: also at the end of a mission or
        on a stop)."""
        try:
            self._idle()
            ours = self._we_armed or (not self.onboard and (self.finished or self._stop.is_set()))
            if self.vehicle_seen is not None and ours:
                res = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, retries=2)
                self._note("disarmed the vehicle" if res == mav.MAV_RESULT_ACCEPTED else
                           f"disarming at the end: {'no answer' if res is None else f'result {res}'}")
        finally:
            self._stop.set()
            for th in self._threads:
                th.join(timeout=2.0)
            self._worker.shutdown(wait=False, cancel_futures=True)
            self.output.close()
            self.ep.close()
            if self.gcs is not None:
                self.gcs.close()
            if self.tlog is not None:
                self.tlog.close()
