"""The vehicle link: ArduSub (or the SITL) on its own MAVLink endpoint.

It owns what comes from the vehicle and what the companion asks of it:

- **state assembly** (ODOMETRY, or LOCAL_POSITION_NED + ATTITUDE of the same time) into
  :class:`StateSample`, with the checks that keep a bad sample out (not finite, from the future, the
  clock running backwards) and the observed clock rate (a SITL may run faster than real time);
- **the vehicle's clock and restarts**, believed on evidence (:meth:`VehicleLink._watch_clock`);
- **the armed state**, believed from heartbeats when it persists, and on the ACK of our own commands;
- **commands with retries** (:meth:`VehicleLink.command`), the streams the controller needs, ESC
  failure flags, the local frame's geodetic origin, TIMESYNC answers.

Threads: :meth:`VehicleLink.reader` is the reader thread's body (the only caller of
:meth:`on_message`). The control loop calls :meth:`take` and :meth:`wait`; :meth:`command` may be
called from any thread but the reader's (it waits for the reader to see the ACK). The sample hand-off
and the ESC flags are under ``_lock``; the scalar attributes (``vehicle_armed``, ``origin``...) are
written by the reader alone (and by :meth:`set_armed` on an ACK) and read as they are.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from companion.core.plan import Origin
from companion.link import commands, mavlink
from companion.link.mavlink import Endpoint, Received, mav
from companion.link.timesync import RoundTrip

FAILURE_MASK = 0xFFFF  # any ESC failure flag takes the axis out
MANUAL_MODE = 19

#: A sample at most this much older than the newest is a duplicate or reordered one: dropped quietly [s].
LATE_SAMPLE_S = 0.5
#: A vehicle clock that jumps back by more than this, to near zero, is a vehicle that restarted [s].
RESTART_JUMP_S = 2.0
RESTART_NEAR_ZERO_S = 30.0
#: Timed messages in a row from the new base that confirm a restart (one odd message is not one).
RESTART_CONFIRM = 3
#: ... and whose clock spans at least this long [s] of its own time, with a disarmed heartbeat since.
RESTART_EVIDENCE_S = 1.0
#: ... the disarmed heartbeat may come this long [s] before the new clock's first message.
RESTART_HEARTBEAT_LEAD_S = 2.0
#: A change of the armed state in the vehicle's heartbeats is believed after this many in a row, over
#: at least this long [s] (its heartbeat is 1 Hz).
ARMED_PERSIST = 2
ARMED_PERSIST_S = 0.8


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


class Texts(Protocol):
    """Where the components' words go: STATUSTEXT to both links and the run's events, or stderr alone."""

    def statustext(self, text: str, severity: int = ...) -> None: ...

    def note(self, text: str) -> None: ...


class VehicleLink:
    """The vehicle side of the process (see the module doc for who calls what)."""

    def __init__(self, cfg, ep: Endpoint, counters, texts: Texts, T: float, stop: threading.Event,
                 relay: Callable[[Received], None] | None = None,
                 on_restart: Callable[[float, float], None] | None = None,
                 on_disarmed: Callable[[], None] | None = None, want_origin: bool = True) -> None:
        self.cfg = cfg
        self.ep = ep
        self.counters = counters
        self.texts = texts
        self.T = T
        self._stop = stop
        self.relay = relay
        self.on_restart = on_restart
        self.on_disarmed = on_disarmed
        self.want_origin = want_origin
        self.vehicle = (cfg.vehicle_system_id, cfg.vehicle_component_id)
        self.assembler = StateAssembler(cfg.state_source)
        self._lock = threading.Lock()
        self.new_state = threading.Event()
        self._latest: StateSample | None = None
        self._last_state: StateSample | None = None
        self._bad_pending: str | None = None
        self._last_sample_t = -math.inf
        self._rate = 1.0  # vehicle seconds per wall second (a SITL may run faster than real time)
        # TIMESYNC round trips to the vehicle (real time only: in lockstep wall time says nothing).
        self.round_trip = RoundTrip()
        self._acks: dict[int, int] = {}
        self._ack_cv = threading.Condition(self._lock)
        self.vehicle_heartbeat: float | None = None
        self.vehicle_seen: float | None = None
        self.vehicle_armed = False
        self._armed_seen = False
        self._armed_candidate: tuple[bool, float, int] | None = None  # (armed, first wall, heartbeats)
        self.vehicle_mode: int | None = None
        self.origin: Origin | None = None
        self._failed_reported: frozenset[int] = frozenset()
        self.clock_reset = threading.Event()
        self._vehicle_clock = -math.inf  # the latest time any of the vehicle's timed messages carried
        self._vehicle_clock_wall = 0.0
        self._restart_candidate: tuple[float, float, float, int] | None = None  # (first t, last t, wall, n)
        self._restart_wall0 = 0.0  # when the candidate began (wall)
        self._disarmed_heartbeat = -math.inf  # when the vehicle's last disarmed heartbeat arrived (wall)
        host, port = cfg.vehicle_address
        try:
            self._vehicle_addr = (socket.gethostbyname(host), port)
        except OSError:
            self._vehicle_addr = (host, port)

    # ----- the control loop's side ------------------------------------------------------------------
    def take(self) -> tuple[StateSample | None, str | None]:
        """The newest sample not taken yet (or None), and why samples were refused since (or None)."""
        with self._lock:
            self.new_state.clear()
            sample, self._latest = self._latest, None
            bad, self._bad_pending = self._bad_pending, None
        return sample, bad

    def wait(self, timeout: float) -> None:
        """Until a sample (or a refused one) arrives, or ``timeout``."""
        self.new_state.wait(timeout)

    @property
    def rate(self) -> float:
        """Vehicle seconds per wall second, as observed."""
        return self._rate

    @property
    def failed_reported(self) -> frozenset[int]:
        """The thrust axes the vehicle's ESC reports say have failed."""
        with self._lock:
            return self._failed_reported

    # ----- the reader thread ------------------------------------------------------------------------
    def reader(self) -> None:
        """The reader thread's body: every message from the vehicle, until ``stop`` is set."""
        while not self._stop.is_set():
            for rx in self.ep.poll(0.05):
                try:
                    self.on_message(rx)
                except Exception as exc:  # noqa: BLE001 - bad input never stops the reader
                    self.counters.ignored += 1
                    self.texts.note(f"ignored {rx.msg.get_type()}: {exc}")

    def on_message(self, rx: Received) -> None:
        msg = rx.msg
        kind = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle or rx.addr != self._vehicle_addr:
            self.counters.ignored += 1
            return  # state and status only from the vehicle, at its address (ground stations use the GCS link)
        self.vehicle_seen = rx.rx_time  # any message: no need to wait for the next 1 Hz heartbeat
        if kind != "STATUSTEXT":
            t_msg = self._vehicle_time(msg)
            if t_msg is not None:
                self._watch_clock(t_msg, rx.rx_time)
        if self.relay is not None:
            self.relay(rx)
        if kind == "HEARTBEAT":
            self.vehicle_heartbeat = rx.rx_time
            armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            if not armed:
                self._disarmed_heartbeat = rx.rx_time  # a restarted autopilot boots disarmed
            self._heartbeat_armed(armed, rx.rx_time)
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
        elif kind == "GPS_GLOBAL_ORIGIN":
            if mavlink.finite(msg.latitude, msg.longitude, msg.altitude) and abs(msg.latitude) <= 90e7 \
                    and abs(msg.longitude) <= 180e7:
                self.origin = Origin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "STATUSTEXT":
            pass
        elif kind == "TIMESYNC":
            self.round_trip.answer(int(msg.tc1), int(msg.ts1))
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
            prev = self._last_state
            if prev is not None and sample.t > prev.t + self._plausible_ahead_s(prev.t, prev.rx_time, sample.rx_time):
                self._flag_bad(f"state from the future (t = {sample.t:.3g} s, last {prev.t:.3f} s): ignored")
                return
            if sample.t <= self._last_sample_t:
                if sample.t < self._last_sample_t - LATE_SAMPLE_S:
                    self.counters.backwards += 1
                    self._flag_bad(f"vehicle clock ran backwards ({sample.t:.3f} s < {self._last_sample_t:.3f} s)")
                else:
                    self.counters.late_samples += 1  # a duplicate, or one the network reordered: dropped
                return
            with self._lock:
                prev = self._last_state
                if prev is not None and sample.rx_time > prev.rx_time + 1e-3 and sample.t - prev.t < 1.0:
                    rate = (sample.t - prev.t) / (sample.rx_time - prev.rx_time)
                    self._rate = 0.9 * self._rate + 0.1 * min(max(rate, 0.1), 1e3)
                self._last_sample_t = sample.t
                self._latest = sample
                self._last_state = sample
                self.counters.samples += 1
            self.new_state.set()

    def _heartbeat_armed(self, armed: bool, wall: float) -> None:
        """The armed state the vehicle's heartbeats report, believed when it persists: ARMED_PERSIST
        heartbeats in a row over ARMED_PERSIST_S agree, so a forged heartbeat between genuine ones flips
        nothing. The first heartbeat is believed at once; our own arm/disarm on the vehicle's ACK."""
        if not self._armed_seen:
            self._armed_seen = True
            self.vehicle_armed = armed
            return
        cand = self._armed_candidate
        if armed == self.vehicle_armed:
            self._armed_candidate = None
            return
        if cand is None or cand[0] != armed:
            self._armed_candidate = (armed, wall, 1)
            return
        cand = (armed, cand[1], cand[2] + 1)
        self._armed_candidate = cand
        if cand[2] >= ARMED_PERSIST and wall - cand[1] >= ARMED_PERSIST_S:
            self._armed_candidate = None
            self.vehicle_armed = armed
            if not armed:
                self.texts.statustext("the vehicle disarmed itself", mav.MAV_SEVERITY_WARNING)
                if self.on_disarmed is not None:
                    self.on_disarmed()

    def set_armed(self, armed: bool) -> None:
        """The armed state as the vehicle acknowledged it (ARM_DISARM ACCEPTED)."""
        self.vehicle_armed = armed
        self._armed_candidate = None

    def _plausible_ahead_s(self, last_t: float, last_wall: float, now_wall: float) -> float:
        """How far past ``last_t`` the vehicle's clock can be by now (a generous bound)."""
        return max(10.0, 10.0 * self.T) + 2.0 * max(1.0, self._rate) * max(0.0, now_wall - last_wall)

    def _watch_clock(self, t: float, wall: float) -> None:
        """Follow the vehicle's clock over every timed message, to tell a restart (the clock back near
        zero) from one odd message: a restart is confirmed by RESTART_CONFIRM messages in a row that
        go on from the new base. A time far ahead of any plausible clock is not adopted."""
        clock, clock_wall = self._vehicle_clock, self._vehicle_clock_wall
        if t < clock - RESTART_JUMP_S and t < RESTART_NEAR_ZERO_S:
            cand = self._restart_candidate
            if cand is None or t < cand[1] - 1e-6 or t > cand[1] + self._plausible_ahead_s(cand[1], cand[2], wall):
                self._restart_candidate = (t, t, wall, 1)
                self._restart_wall0 = wall
            else:
                self._restart_candidate = (cand[0], t, wall, cand[3] + 1)
            first, last, _, n = self._restart_candidate
            # Evidence, not three datagrams: the new clock goes on for RESTART_EVIDENCE_S of its own time,
            # no faster than twice the observed rate, with no message on the old clock in between (one
            # resets the candidate, below), and a disarmed heartbeat arrived since it began.
            span_ok = last - first >= RESTART_EVIDENCE_S and \
                wall - self._restart_wall0 >= (last - first) / (2.0 * max(1.0, self._rate))
            disarmed = self._disarmed_heartbeat >= self._restart_wall0 - RESTART_HEARTBEAT_LEAD_S
            if n >= RESTART_CONFIRM and span_ok and disarmed:
                self._restart_candidate = None
                self._vehicle_clock, self._vehicle_clock_wall = t, wall
                self._vehicle_restarted(t)
            return
        self._restart_candidate = None
        if clock == -math.inf or t <= clock + self._plausible_ahead_s(clock, clock_wall, wall):
            if t > clock:
                self._vehicle_clock, self._vehicle_clock_wall = t, wall
        else:
            self.counters.implausible_times += 1

    def vehicle_clock_ns(self) -> int:
        """The vehicle's clock now [ns] (> 0), as the ground station sees our time stamps: the last
        sample's time plus the wall time since, at the observed rate; the wall clock before any sample."""
        with self._lock:
            last = self._last_state
            rate = self._rate
        if last is None:
            return max(1, time.monotonic_ns())
        return max(1, int(1e9 * (last.t + rate * max(0.0, time.monotonic() - last.rx_time))))

    @staticmethod
    def _vehicle_time(msg) -> float | None:
        t_us = getattr(msg, "time_usec", None)
        if isinstance(t_us, int) and t_us > 0:
            return t_us * 1e-6
        t_ms = getattr(msg, "time_boot_ms", None)
        if isinstance(t_ms, int) and t_ms > 0:
            return t_ms * 1e-3
        return None

    def _vehicle_restarted(self, t_new: float) -> None:
        """The vehicle's clock went back to near zero: it restarted (a SITL restart, an autopilot reboot).

        The sample state starts again, the vehicle is taken as disarmed, its streams are set up again
        (it has only its defaults), and ``on_restart(last t, new t)`` tells the process."""
        self.counters.vehicle_restarts += 1
        with self._lock:
            last = self._last_sample_t
            self._last_sample_t = -math.inf
            self._last_state = None
            self._latest = None
        self.vehicle_armed = False
        self.clock_reset.set()
        if self.on_restart is not None:
            self.on_restart(last, t_new)
        threading.Thread(target=self.request_streams, name="restreams", daemon=True).start()

    def _flag_bad(self, why: str) -> None:
        with self._lock:
            self.counters.bad_states += 1
            self._bad_pending = why
        self.new_state.set()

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
                self.texts.note(f"SET_MESSAGE_INTERVAL {name}: {'no answer' if res is None else f'result {res}'}")
        if self.want_origin:  # the local frame's geodetic origin, for global mission items
            self.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, retries=1)

    def arm_and_manual(self, force: bool = False) -> bool:
        res = self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL_MODE)
        if res != mav.MAV_RESULT_ACCEPTED:
            self.texts.statustext(f"set MANUAL mode failed ({res})", mav.MAV_SEVERITY_ERROR)
            return False
        res = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, commands.FORCE_ARM if force else 0)
        if res != mav.MAV_RESULT_ACCEPTED:
            self.texts.statustext(f"arming failed ({res})", mav.MAV_SEVERITY_ERROR)
            return False
        self.set_armed(True)
        return True

    def position(self) -> np.ndarray | None:
        s = self._last_state
        return None if s is None else s.x[:3].copy()
