"""The companion process: the NMPC in the loop with a vehicle over MAVLink (thrust out by MAVLink or CAN).

Threads, so that nothing waits on anything it should not:

- the **reader** polls the UDP socket and keeps the latest state sample, the vehicle's heartbeat,
  its ESC failure flags and the COMMAND_ACKs (it never runs the controller);
- the **heartbeat** thread sends HEARTBEAT at 1 Hz whatever the controller is doing;
- the **control** loop (the caller's thread) answers each new state sample: at a tick of the model's T
  (on the vehicle's clock) it runs the NMPC, between ticks it resends the tick's command, so the
  vehicle's override timeout never lapses. In real time the solve runs in a worker and has a deadline;
  if it overruns, the shifted previous plan goes out on time instead.

Lockstep: the companion answers every state sample with exactly one command and sends nothing else
that moves the clock, so a lockstep SITL advances one sample per answer (docs/mavlink.md).

Failsafe: no fresh state within ``state_timeout_s`` (wall clock), a state that is not finite, or a
clock that runs backwards: neutral thrust (the vehicle is buoyant and rises) and a STATUSTEXT;
recovery when good state returns (the warm start and the observer's prediction are dropped).
"""

from __future__ import annotations

import concurrent.futures
import math
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import CONFIG_DIR, read_toml
from companion.core.autopilot import Autopilot
from companion.core.schema import ConfigError, Section
from companion.link import mavlink
from companion.link.can import CanSettings
from companion.link.mavlink import Address, Endpoint, Received, mav, parse_address
from companion.link.output import OUTPUTS, Output, make_output

MANUAL_MODE = 19
FAILURE_MASK = 0xFFFF  # any ESC failure flag takes the axis out


@dataclass(frozen=True)
class CompanionConfig:
    """``config/companion.toml`` (see there for each key)."""

    vehicle_address: Address = ("127.0.0.1", 14560)
    vehicle_system_id: int = 1
    vehicle_component_id: int = 1
    bind: Address = ("127.0.0.1", 0)
    system_id: int = 255
    component_id: int = 191
    state_source: str = "odometry"
    state_rate_hz: float = 8.0
    command_retries: int = 5
    command_timeout_s: float = 1.0
    transport: str = "rc_override"
    refresh_s: float = 0.5
    dither: bool = True
    can: CanSettings = field(default_factory=CanSettings)
    state_timeout_s: float = 1.0
    deadline_fraction: float = 0.5
    lockstep: bool = False


def load_companion_config(path: str | Path | None = None, **overrides: Any) -> CompanionConfig:
    path = Path(path) if path is not None else CONFIG_DIR / "companion.toml"
    root = Section(read_toml(path), str(path))
    src = str(path)

    def address(sec: Section, key: str) -> Address:
        text = sec.string(key)
        try:
            return parse_address(text)
        except ValueError as exc:
            raise sec.error(key, str(exc)) from None

    veh = root.section("vehicle")
    v_addr = address(veh, "address")
    v_sys = veh.integer("system_id", minimum=1, maximum=255)
    v_comp = veh.integer("component_id", minimum=0, maximum=255)
    veh.done()
    ml = root.section("mavlink")
    bind = address(ml, "bind")
    sysid = ml.integer("system_id", minimum=1, maximum=255)
    compid = ml.integer("component_id", minimum=1, maximum=255)
    source = ml.string("state_source", choices=("odometry", "local_position"))
    rate = ml.number("state_rate_hz", positive=True, maximum=100.0)
    retries = ml.integer("command_retries", minimum=0, maximum=50)
    cmd_timeout = ml.number("command_timeout_s", positive=True)
    ml.done()
    out = root.section("output")
    transport = out.string("transport", choices=tuple(OUTPUTS))
    refresh = out.number("refresh_s", positive=True, maximum=2.5)
    dither = out.boolean("dither")
    out.done()
    cs = root.section("can")
    try:
        can = CanSettings(cs.string("interface"), cs.string("channel"), cs.integer("bitrate", minimum=10_000),
                          cs.integer("node_id", minimum=1, maximum=127))
    except ValueError as exc:
        raise ConfigError(src, "can", str(exc)) from None
    cs.done()
    fs = root.section("failsafe")
    timeout = fs.number("state_timeout_s", positive=True)
    frac = fs.number("deadline_fraction", positive=True, maximum=1.0)
    fs.done()
    root.done()
    cfg = CompanionConfig(v_addr, v_sys, v_comp, bind, sysid, compid, source, rate, retries, cmd_timeout,
                          transport, refresh, dither, can, timeout, frac)
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


@dataclass
class StateSample:
    t: float  # vehicle time [s]
    x: np.ndarray  # (8,)
    rx_time: float  # when it arrived (time.monotonic) [s]


class StateAssembler:
    """ODOMETRY -> a sample; or LOCAL_POSITION_NED + ATTITUDE of the same time_boot_ms -> a sample."""

    def __init__(self, source: str) -> None:
        self.source = source
        self._att: tuple[int, float, float] | None = None  # (time_boot_ms, yaw, yawspeed)

    def take(self, rx: Received) -> StateSample | None:
        msg = rx.msg
        kind = msg.get_type()
        if self.source == "odometry":
            if kind != "ODOMETRY":
                return None
            if msg.child_frame_id != mav.MAV_FRAME_BODY_FRD or msg.frame_id not in (
                    mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
                raise ValueError(f"ODOMETRY frames {msg.frame_id}/{msg.child_frame_id}: need LOCAL_NED/BODY_FRD")
            qw, qx, qy, qz = msg.q
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            x = np.array([msg.x, msg.y, msg.z, yaw, msg.vx, msg.vy, msg.vz, msg.yawspeed], dtype=float)
            return StateSample(msg.time_usec * 1e-6, x, rx.rx_time)
        if kind == "ATTITUDE":
            self._att = (int(msg.time_boot_ms), float(msg.yaw), float(msg.yawspeed))
            return None
        if kind != "LOCAL_POSITION_NED" or self._att is None or self._att[0] != msg.time_boot_ms:
            return None
        _, yaw, r = self._att
        c, s = math.cos(yaw), math.sin(yaw)
        u, v = c * msg.vx + s * msg.vy, -s * msg.vx + c * msg.vy
        x = np.array([msg.x, msg.y, msg.z, yaw, u, v, msg.vz, r], dtype=float)
        return StateSample(msg.time_boot_ms * 1e-3, x, rx.rx_time)


@dataclass
class Counters:
    samples: int = 0
    bad_states: int = 0
    backwards: int = 0
    ticks: int = 0
    refreshes: int = 0
    fallbacks: int = 0
    overruns: int = 0
    failsafe_events: int = 0
    mode_switches: int = 0
    ignored: int = 0


class Companion:
    """The process's core: owns the endpoint, the threads, the autopilot and the output.

    Args:
        cfg: companion settings.
        autopilot: the transport-independent controller (mission loaded).
        full_scale: the vehicle's full-scale force per axis (config/vehicle.toml [command]).
        log: called with each tick's record (dict), or None.
        progress: called with (t, phase name) now and then, or None.
    """

    def __init__(self, cfg: CompanionConfig, autopilot: Autopilot, full_scale: np.ndarray,
                 log=None, progress=None, tlog_path=None) -> None:
        self.cfg = cfg
        self.ap = autopilot
        self.T = autopilot.model.T
        per_tick = self.T * cfg.state_rate_hz
        if abs(per_tick - round(per_tick)) > 1e-9 or round(per_tick) < 1:
            raise ConfigError("companion.toml", "mavlink.state_rate_hz",
                              f"T = {self.T} s must be a whole number of samples at {cfg.state_rate_hz} Hz")
        self.ep = Endpoint(cfg.bind, [cfg.vehicle_address], cfg.system_id, cfg.component_id, learn_peers=False)
        if tlog_path is not None:
            self.ep.tlog = mavlink.TlogWriter(tlog_path)
        self._t0 = time.monotonic()
        self.vehicle = (cfg.vehicle_system_id, cfg.vehicle_component_id)
        self.output: Output = make_output(cfg.transport, self.ep, self.vehicle, full_scale, cfg.can, cfg.dither)
        self.assembler = StateAssembler(cfg.state_source)
        self.counters = Counters()
        self.log = log
        self.progress = progress
        self.events: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._new_state = threading.Event()
        self._latest: StateSample | None = None
        self._bad_pending: str | None = None
        self._last_sample_t = -math.inf
        self._acks: dict[int, int] = {}
        self._ack_cv = threading.Condition(self._lock)
        self.vehicle_heartbeat: float | None = None
        self.vehicle_seen: float | None = None
        self.vehicle_armed = False
        self.vehicle_mode: int | None = None
        self._failed_reported: frozenset[int] = frozenset()
        self._threads: list[threading.Thread] = []
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="nmpc")
        self.completed = False
        self.finished = False
        self._pending: concurrent.futures.Future | None = None
        self._last_plan: np.ndarray | None = None
        self._plan_age = 0

    # ----- threads ---------------------------------------------------------------------------------
    def start(self) -> None:
        for target, name in ((self._reader, "mavlink-reader"), (self._heartbeat, "heartbeat")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def stop(self) -> None:
        self._stop.set()

    def _heartbeat(self) -> None:
        while not self._stop.is_set():
            self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                          0, 0, mav.MAV_STATE_ACTIVE))
            self._stop.wait(1.0)

    def _reader(self) -> None:
        while not self._stop.is_set():
            for rx in self.ep.poll(0.05):
                try:
                    self._on_message(rx)
                except Exception as exc:  # noqa: BLE001 - bad input never stops the reader
                    self.counters.ignored += 1
                    self._note(f"ignored {rx.msg.get_type()}: {exc}")

    def _on_message(self, rx: Received) -> None:
        msg = rx.msg
        kind = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle:
            return  # state and status only from the vehicle (other traffic: the ground-station issue)
        self.vehicle_seen = rx.rx_time  # any message: no need to wait for the next 1 Hz heartbeat
        if kind == "HEARTBEAT":
            self.vehicle_heartbeat = rx.rx_time
            self.vehicle_armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            self.vehicle_mode = int(msg.custom_mode)
        elif kind == "COMMAND_ACK":
            with self._ack_cv:
                self._acks[int(msg.command)] = int(msg.result)
                self._ack_cv.notify_all()
        elif kind == "ESC_INFO":
            count = min(int(msg.count), 4)
            failed = frozenset(i - msg.index for i in range(msg.index, msg.index + count)
                               if 0 <= i - msg.index < 4 and msg.failure_flags[i - msg.index] & FAILURE_MASK)
            with self._lock:
                self._failed_reported = failed
        elif kind == "STATUSTEXT":
            pass
        else:
            try:
                sample = self.assembler.take(rx)
            except ValueError as exc:
                self._flag_bad(str(exc))
                return
            if sample is None:
                return
            if not np.all(np.isfinite(sample.x)) or not math.isfinite(sample.t):
                self._flag_bad("state not finite")
                return
            if sample.t <= self._last_sample_t:
                if sample.t < self._last_sample_t:
                    self.counters.backwards += 1
                    self._flag_bad(f"vehicle clock ran backwards ({sample.t:.3f} s < {self._last_sample_t:.3f} s)")
                return  # a repeat of the same sample: already answered
            self._last_sample_t = sample.t
            with self._lock:
                self._latest = sample
                self.counters.samples += 1
            self._new_state.set()

    def _flag_bad(self, why: str) -> None:
        with self._lock:
            self.counters.bad_states += 1
            self._bad_pending = why
        self._new_state.set()

    # ----- helpers -----------------------------------------------------------------------------------
    def _note(self, text: str) -> None:
        print(f"companion: {text}", file=sys.stderr, flush=True)

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self.events.append({"text": text, "severity": severity})
        self._note(text)
        self.ep.send(mavlink.statustext(self.ep, text, severity))

    def command(self, command: int, *params: float, retries: int | None = None) -> int | None:
        """COMMAND_LONG to the vehicle with retries; the MAV_RESULT, or None on no answer."""
        for attempt in range((self.cfg.command_retries if retries is None else retries) + 1):
            with self._ack_cv:
                self._acks.pop(command, None)
            msg = mavlink.command_long(self.ep, self.vehicle, command, *params)
            msg.confirmation = attempt
            self.ep.send(msg)
            deadline = time.monotonic() + self.cfg.command_timeout_s
            with self._ack_cv:
                while command not in self._acks and not self._stop.is_set():
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._ack_cv.wait(left)
                if command in self._acks:
                    return self._acks[command]
        return None

    def wait_for_vehicle(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not self._stop.is_set():
            if self.vehicle_seen is not None:
                return True
            time.sleep(0.005)
        return False

    def request_streams(self) -> None:
        interval_us = 1e6 / self.cfg.state_rate_hz
        names = ["ODOMETRY"] if self.cfg.state_source == "odometry" else ["ATTITUDE", "LOCAL_POSITION_NED"]
        ids = {"ODOMETRY": mav.MAVLINK_MSG_ID_ODOMETRY, "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
               "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED}
        for name in names + ["ESC_INFO"]:
            iv = interval_us if name != "ESC_INFO" else 1e6
            res = self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, ids.get(name, 290), iv)
            if res != mav.MAV_RESULT_ACCEPTED:
                self._note(f"SET_MESSAGE_INTERVAL {name}: {'no answer' if res is None else f'result {res}'}")

    def arm_and_manual(self) -> bool:
        res = self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL_MODE)
        if res != mav.MAV_RESULT_ACCEPTED:
            self.statustext(f"set MANUAL mode failed ({res})", mav.MAV_SEVERITY_ERROR)
            return False
        res = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if res != mav.MAV_RESULT_ACCEPTED:
            self.statustext(f"arming failed ({res})", mav.MAV_SEVERITY_ERROR)
            return False
        return True

    def _send(self, tau: np.ndarray) -> None:
        lim = self.ap.params.thrust_limit_array
        safe = np.clip(np.where(np.isfinite(tau), tau, 0.0), -lim, lim)  # never an out-of-limit command
        self.output.send(safe)

    # ----- the control loop ------------------------------------------------------------------------------
    def run(self, start: bool = True, vehicle_timeout_s: float = 10.0, max_wall_s: float | None = None) -> bool:
        """Connect, start the mission (arm, MANUAL) and fly it; returns whether it completed."""
        self.start()
        try:
            if not self.wait_for_vehicle(vehicle_timeout_s):
                host, port = self.cfg.vehicle_address
                self._note(f"no message from the vehicle at {host}:{port} within {vehicle_timeout_s:g} s "
                           f"(is it running? is --vehicle right?)")
                return False
            self.request_streams()
            if not start:
                self._stop.wait(max_wall_s) if max_wall_s else self._stop.wait()
                return False
            if not self.arm_and_manual():
                return False
            self.statustext(f"mission {self.ap.runner.mission.name} started", mav.MAV_SEVERITY_NOTICE)
            self._fly(max_wall_s)
        finally:
            self._shutdown()
        return self.completed

    def _fly(self, max_wall_s: float | None) -> None:
        T = self.T
        wall_end = None if max_wall_s is None else time.monotonic() + max_wall_s
        # In lockstep the vehicle's clock waits for us, so a slow machine is not a dead link.
        stale_s = self.cfg.state_timeout_s if not self.cfg.lockstep else max(10.0, self.cfg.state_timeout_s)
        t_start: float | None = None
        next_tick = 0.0
        last_tick_t: float | None = None
        command = np.zeros(4)
        failsafe: str | None = None
        last_good = time.monotonic()
        last_sent = 0.0
        failed_now: frozenset[int] = frozenset()
        while not self._stop.is_set():
            if wall_end is not None and time.monotonic() > wall_end:
                self._note("wall-clock limit reached")
                break
            self._new_state.wait(min(0.1, self.cfg.refresh_s))
            now = time.monotonic()
            with self._lock:
                self._new_state.clear()
                sample, self._latest = self._latest, None
                bad, self._bad_pending = self._bad_pending, None
            if sample is None:
                if bad is None and failsafe is None and now - last_good > stale_s:
                    bad = f"no state for {stale_s:g} s"
                if bad is not None and failsafe is None:
                    failsafe = bad
                    self.counters.failsafe_events += 1
                    self.statustext(f"failsafe: {bad}: neutral thrust", mav.MAV_SEVERITY_CRITICAL)
                if failsafe is not None:
                    command = np.zeros(4)
                    if bad is not None or now - last_sent >= self.cfg.refresh_s:
                        self._send(command)  # a bad sample is answered too (lockstep waits for it)
                        last_sent = now
                elif not self.cfg.lockstep and now - last_sent >= self.cfg.refresh_s:
                    self._send(command)  # keep the override alive between samples
                    last_sent = now
                continue
            last_good = now
            if failsafe is not None:
                self.statustext(f"failsafe cleared ({failsafe}): control resumed", mav.MAV_SEVERITY_NOTICE)
                failsafe = None
                self.ap.resume()
            if t_start is None:
                t_start, next_tick = sample.t, sample.t
            if sample.t >= next_tick - 1e-6:
                with self._lock:
                    reported = self._failed_reported
                if reported != failed_now and self._pending is None:
                    self.ap.set_failed_axes(set(reported))
                    failed_now = reported
                    self.counters.mode_switches += 1
                    names = ", ".join("XYZN"[a] for a in sorted(reported)) or "none"
                    mode = "underactuated NMPC" if reported else "fully actuated NMPC"
                    self.statustext(f"thrusters failed: {names}: {mode}", mav.MAV_SEVERITY_WARNING)
                if self._pending is not None and not self._pending.done():
                    command = self._fallback()  # the last solve is still running
                    self.counters.overruns += 1
                else:
                    if self._pending is not None:  # it finished late: its prediction is stale
                        self._pending = None
                        self.ap.resume()
                    elif last_tick_t is not None and sample.t - last_tick_t > 1.5 * T:
                        self.ap.resume()  # samples were lost: no stale prediction
                    command, out = self._tick(sample)
                    if out is not None and out.finished:
                        self.completed = not self.ap.runner.failed
                        self.finished = True
                        self._send(np.zeros(4))
                        break
                last_tick_t = sample.t
                next_tick = t_start + (math.floor((sample.t - t_start) / T + 1e-6) + 1) * T
            else:
                self.counters.refreshes += 1
            self._send(command)
            last_sent = time.monotonic()

    def _telemetry(self, sample: StateSample, out) -> None:
        """STATUSTEXT on phase changes; NAMED_VALUE_FLOAT err_3d [m], solve_ms, sqp_it every tick."""
        for ev in out.events:
            label = "hold" if ev.index < 0 else f"phase {ev.index + 1} {ev.name}"
            text = f"{label} {ev.kind} at t={ev.t:.1f}s" + (f": {ev.reason}" if ev.reason else "")
            self.statustext(text, mav.MAV_SEVERITY_WARNING if ev.kind == "failed" else mav.MAV_SEVERITY_INFO)
        t_ms = int(1e3 * (time.monotonic() - self._t0)) & 0xFFFFFFFF
        err = float(np.linalg.norm(sample.x[:3] - out.reference[:3]))
        values = {b"solve_ms": 1e3 * (time.monotonic() - sample.rx_time),
                  b"sqp_it": float(out.result.iterations if out.result is not None else 0)}
        if np.isfinite(err):
            values[b"err_3d"] = err
        for name, value in values.items():
            self.ep.send(self.ep.encoder.named_value_float_encode(t_ms, name, float(value)))

    def _fallback(self) -> np.ndarray:
        """The shifted previous plan: its next input at each tick without a fresh solve."""
        self.counters.fallbacks += 1
        self._plan_age += 1
        if self._last_plan is None:
            return np.zeros(4)
        lim = self.ap.params.thrust_limit_array
        return np.clip(self._last_plan[min(self._plan_age, len(self._last_plan) - 1)], -lim, lim)

    def _tick(self, sample: StateSample):
        """One NMPC tick; returns (command, TickOutput or None when it fell back)."""
        self.counters.ticks += 1
        try:
            if self.cfg.lockstep:
                out = self.ap.tick(sample.t, sample.x)
            else:
                left = max(0.0, self.cfg.deadline_fraction * self.T - (time.monotonic() - sample.rx_time))
                fut = self._worker.submit(self.ap.tick, sample.t, sample.x, 0.8 * left)
                try:
                    out = fut.result(timeout=left)
                except concurrent.futures.TimeoutError:
                    self.counters.overruns += 1
                    self._pending = fut
                    return self._fallback(), None
        except Exception as exc:  # noqa: BLE001 - a failed solve falls back, never stops the loop
            tau = self._fallback()
            self.ap.observer.applied(sample.x, tau)
            self._note(f"tick at t={sample.t:.2f} s failed: {exc!r}; shifted previous plan")
            return tau, None
        if out.result is not None:
            self._last_plan, self._plan_age = out.result.plan, 0
        self._telemetry(sample, out)
        if self.log is not None and not out.finished:
            self.log(sample, out, self.output.applied(out.tau), 1e3 * (time.monotonic() - sample.rx_time))
        if self.progress is not None and self.counters.ticks % max(1, int(50 / self.T)) == 0:
            self.progress(sample.t, out.phase_name)
        return out.tau, out

    def _shutdown(self) -> None:
        try:
            self._send(np.zeros(4))
            if self.vehicle_seen is not None and (self.finished or self._stop.is_set()):
                self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, retries=1)
        finally:
            self._stop.set()
            for th in self._threads:
                th.join(timeout=2.0)
            self._worker.shutdown(wait=False, cancel_futures=True)
            self.output.close()
            self.ep.close()
            if self.ep.tlog is not None:
                self.ep.tlog.close()
