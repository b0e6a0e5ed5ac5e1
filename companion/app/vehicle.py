"""The vehicle link: ArduSub (or the SITL) on its own MAVLink endpoint.

It owns what comes from the vehicle and what the companion asks of it:

- **state assembly** (ODOMETRY, or LOCAL_POSITION_NED + ATTITUDE of the same time) into
  :class:`StateSample`, with the checks that keep a bad sample out (not finite, from the future, the
  clock running backwards) and the observed clock rate (a SITL may run faster than real time);
- **the vehicle's clock and restarts**, believed on evidence (:meth:`VehicleLink._watch_clock`);
- **the armed state**, believed from heartbeats when it persists, and on the ACK of our own commands;
- **commands with retries** (:meth:`VehicleLink.command`), the streams the controller needs (with
  ``state_source = "auto"``: ODOMETRY, else LOCAL_POSITION_NED + ATTITUDE), ESC failure flags, the
  local frame's geodetic origin, TIMESYNC answers, the vehicle's parameters by name
  (:meth:`VehicleLink.read_params`), and why there is no state (:meth:`VehicleLink.state_missing`:
  nothing is armed without it).

Threads: :meth:`VehicleLink.reader` is the reader thread's body (the only caller of
:meth:`on_message`). The control loop calls :meth:`take` and :meth:`wait`; :meth:`command` may be
called from any thread but the reader's (it waits for the reader to see the ACK), and so may
:meth:`read_params` (the PARAM_VALUEs). The sample hand-off, the ESC flags and the parameters read
are under ``_lock``; the scalar attributes (``vehicle_armed``, ``origin``...) are written by the
reader alone (and by :meth:`set_armed` on an ACK) and read as they are.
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
#: The messages state comes in (StateAssembler).
STATE_MESSAGES = ("ODOMETRY", "ATTITUDE", "LOCAL_POSITION_NED")
#: state_source "auto": an accepted ODOMETRY that has not come while LOCAL_POSITION_NED + ATTITUDE
#: came over this long of the vehicle's time is not coming (the state is taken from those) [s].
ODOMETRY_GRACE_S = 2.0
#: read_params: PARAM_REQUEST_READ sent this many times at most for a name not answered.
PARAM_ATTEMPTS = 3
#: Arming waits this long [s, wall clock] after the streams are first asked for, for the first sample.
FIRST_STATE_WAIT_S = 5.0


@dataclass
class StateSample:
    t: float  # vehicle time [s]
    x: np.ndarray  # (8,)
    rx_time: float  # when it arrived (time.monotonic) [s]


class StateAssembler:
    """ODOMETRY -> a sample; or LOCAL_POSITION_NED + ATTITUDE of the same time_boot_ms -> a sample.

    ``source`` is the configured one: "odometry", "local_position" or "auto" (ODOMETRY when the vehicle
    streams it, else LOCAL_POSITION_NED + ATTITUDE). ``active`` is the one in use: in auto it starts as
    "odometry" and :meth:`use_local_position` switches it, on a refused ODOMETRY or, through
    :meth:`watch_odometry`, on one accepted and never sent. The reader thread calls :meth:`take`;
    the thread that requests the streams calls the other two."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.active = "local_position" if source == "local_position" else "odometry"
        self._att: tuple[int, float, float] | None = None  # (time_boot_ms, yaw, yawspeed)
        self.seen: set[str] = set()  # which of STATE_MESSAGES have arrived
        self.fallback_why: str | None = None  # why auto left ODOMETRY (None: it did not)
        # Watching for an accepted ODOMETRY that never comes (auto): [vehicle time of the first
        # LOCAL_POSITION_NED + ATTITUDE pair since watch_odometry, or None]; None when not watching.
        self._watch: list[float | None] | None = None
        self.tripped = False  # take() fell back (the caller asks for the streams, and clears it)

    def watch_odometry(self) -> None:
        """ODOMETRY was accepted (auto): fall back when LOCAL_POSITION_NED + ATTITUDE come over
        ODOMETRY_GRACE_S of the vehicle's time and ODOMETRY does not."""
        if self.source == "auto" and self.active == "odometry" and "ODOMETRY" not in self.seen:
            self._watch = [None]

    def use_local_position(self, why: str) -> None:
        self._watch = None
        self.fallback_why = why
        self.active = "local_position"

    def take(self, rx: Received) -> StateSample | None:
        msg = rx.msg
        kind = msg.get_type()
        if kind in STATE_MESSAGES:
            self.seen.add(kind)
        if self.active == "odometry":
            if kind != "ODOMETRY":
                watch = self._watch
                if watch is None or not self._pair(msg, kind):
                    return None
                t = msg.time_boot_ms * 1e-3
                if watch[0] is None or t < watch[0]:
                    watch[0] = t
                if t - watch[0] < ODOMETRY_GRACE_S:
                    return None
                self.use_local_position(f"ODOMETRY accepted, none in {ODOMETRY_GRACE_S:g} s")
                self.tripped = True
                return self._local_position(rx)
            self._watch = None
            if msg.child_frame_id != mav.MAV_FRAME_BODY_FRD or msg.frame_id not in (
                    mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
                raise ValueError(f"ODOMETRY frames {msg.frame_id}/{msg.child_frame_id}: need LOCAL_NED/BODY_FRD")
            qw, qx, qy, qz = msg.q
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            x = np.array([msg.x, msg.y, msg.z, yaw, msg.vx, msg.vy, msg.vz, msg.yawspeed], dtype=float)
            return StateSample(msg.time_usec * 1e-6, x, rx.rx_time)
        return self._local_position(rx) if self._pair(msg, kind) else None

    def _pair(self, msg, kind: str) -> bool:
        """ATTITUDE is kept; True for a LOCAL_POSITION_NED of the kept attitude's time."""
        if kind == "ATTITUDE":
            self._att = (int(msg.time_boot_ms), float(msg.yaw), float(msg.yawspeed))
            return False
        return kind == "LOCAL_POSITION_NED" and self._att is not None and self._att[0] == msg.time_boot_ms

    def _local_position(self, rx: Received) -> StateSample:
        msg = rx.msg
        _, yaw, r = self._att
        c, s = math.cos(yaw), math.sin(yaw)
        u, v = c * msg.vx + s * msg.vy, -s * msg.vx + c * msg.vy
        x = np.array([msg.x, msg.y, msg.z, yaw, u, v, msg.vz, r], dtype=float)
        return StateSample(msg.time_boot_ms * 1e-3, x, rx.rx_time)


#: The streams the companion asks for, by name.
STREAM_IDS = {"ODOMETRY": mav.MAVLINK_MSG_ID_ODOMETRY, "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
              "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "ESC_INFO": 290,
              "ESC_TELEMETRY_1_TO_4": mav.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4,
              "ESC_TELEMETRY_5_TO_8": mav.MAVLINK_MSG_ID_ESC_TELEMETRY_5_TO_8,
              "ESC_TELEMETRY_9_TO_12": mav.MAVLINK_MSG_ID_ESC_TELEMETRY_9_TO_12}
#: ArduPilot's ESC telemetry, four ESCs per message: name -> the first ESC index it carries.
ESC_TELEMETRY = {"ESC_TELEMETRY_1_TO_4": 0, "ESC_TELEMETRY_5_TO_8": 4, "ESC_TELEMETRY_9_TO_12": 8}
#: The rate ESC telemetry is asked for [Hz] (core/escstate.py decides within about 0.5 s of reports).
ESC_TELEMETRY_HZ = 5.0
_RESULTS = {None: "no answer", mav.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
            mav.MAV_RESULT_DENIED: "denied", mav.MAV_RESULT_UNSUPPORTED: "unsupported",
            mav.MAV_RESULT_FAILED: "failed", mav.MAV_RESULT_ACCEPTED: "accepted"}


def result_text(res: int | None) -> str:
    """A COMMAND_ACK's result in words ("denied"; None: "no answer")."""
    return _RESULTS.get(res, f"result {res}")


class Texts(Protocol):
    """Where the components' words go: STATUSTEXT to both links and the run's events, or stderr alone."""

    def statustext(self, text: str, severity: int = ...) -> None: ...

    def note(self, text: str) -> None: ...


class VehicleLink:
    """The vehicle side of the process (see the module doc for who calls what)."""

    def __init__(self, cfg, ep: Endpoint, counters, texts: Texts, T: float, stop: threading.Event,
                 relay: Callable[[Received], None] | None = None,
                 on_restart: Callable[[float, float], None] | None = None,
                 on_disarmed: Callable[[], None] | None = None, want_origin: bool = True,
                 others: Callable[[Received], None] | None = None,
                 observer: Callable[[Received], None] | None = None,
                 after_poll: Callable[[], None] | None = None) -> None:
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
        #: Beside an autopilot (one link to the router): what is not the vehicle's goes to ``others``
        #: (the ground link), every message of the vehicle's also to ``observer`` (app/beside.py), and
        #: ``after_poll`` runs after each poll (the ground link's timers).
        self.others = others
        self.observer = observer
        self.after_poll = after_poll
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
        self._params: dict[str, tuple[float, int]] = {}  # name -> (value, arrival number): read_params
        self._params_wanted: set[str] = set()  # the names read_params asked for (PARAM_VALUEs kept)
        self._params_n = 0
        self._param_cv = threading.Condition(self._lock)
        self.stream_answers: dict[str, int | None] = {}  # SET_MESSAGE_INTERVAL's answer per stream
        self._source_said: str | None = None
        self._last_bad: str | None = None
        self._streams_at: float | None = None  # when the streams were first asked for (monotonic)
        self.vehicle_heartbeat: float | None = None
        self.vehicle_seen: float | None = None
        self.vehicle_armed = False
        self.heartbeat_says_armed = False
        self._armed_seen = False
        self._armed_candidate: tuple[bool, float, int] | None = None  # (armed, first wall, heartbeats)
        self.vehicle_mode: int | None = None
        self.origin: Origin | None = None
        self._failed_reported: frozenset[int] = frozenset()
        #: Whether the vehicle has sent an ESC report (ESC_INFO) since start: FLT_DETECT 2 (auto) runs the
        #: fault detector only where it has not (a stock vehicle's ESCs say nothing).
        self.esc_reporting = False
        #: ESC telemetry (ESC_TELEMETRY_*; DroneCAN esc.Status through :meth:`esc_report`): (vehicle time,
        #: ESC index, rpm, count or None) since the control loop last took them (core/escstate.py).
        self._esc_reports: list[tuple[float, int, float, int | None]] = []
        #: The ESC indices the vehicle's motors have (its [thrusters] table): which ESC_TELEMETRY groups
        #: are asked for.
        self.esc_indices: tuple[int, ...] = (0, 1, 2, 3)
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

    def take_esc_reports(self) -> list[tuple[float, int, float, int | None]]:
        """The ESC telemetry reports since the last call: (vehicle time, ESC index, rpm, count or None)."""
        with self._lock:
            out, self._esc_reports = self._esc_reports, []
        return out

    def esc_report(self, esc: int, rpm: float, count: int | None = None) -> None:
        """One ESC's telemetry from another transport (DroneCAN esc.Status), stamped with the vehicle's
        clock as it is now."""
        with self._lock:
            self._esc_reports.append((self._esc_time(), int(esc), float(rpm), count))

    def _esc_time(self) -> float:
        """The vehicle's time now, for telemetry that carries none: its newest timed message's."""
        t = self._vehicle_clock
        return t if math.isfinite(t) else 0.0

    def vehicle_time_now(self) -> float:
        """The vehicle's clock as its newest timed message set it [s] (0 before any)."""
        return self._esc_time()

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
            if self.after_poll is not None:
                try:
                    self.after_poll()
                except Exception as exc:  # noqa: BLE001
                    self.texts.note(f"after poll: {exc!r}")

    def on_message(self, rx: Received) -> None:
        msg = rx.msg
        kind = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle or rx.addr != self._vehicle_addr:
            if self.others is not None and rx.addr == self._vehicle_addr:
                self.others(rx)  # beside an autopilot: a ground station (or another component) on the router
                return
            self.counters.ignored += 1
            return  # state and status only from the vehicle, at its address (ground stations use the GCS link)
        self.vehicle_seen = rx.rx_time  # any message: no need to wait for the next 1 Hz heartbeat
        if self.observer is not None:
            self.observer(rx)
        if kind != "STATUSTEXT":
            t_msg = self._vehicle_time(msg)
            if t_msg is not None:
                self._watch_clock(t_msg, rx.rx_time)
        if self.relay is not None:
            self.relay(rx)
        if kind == "HEARTBEAT":
            self.vehicle_heartbeat = rx.rx_time
            armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            self.heartbeat_says_armed = armed  # the last heartbeat, before it is believed (below)
            if not armed:
                self._disarmed_heartbeat = rx.rx_time  # a restarted autopilot boots disarmed
            self._heartbeat_armed(armed, rx.rx_time)
            self.vehicle_mode = int(msg.custom_mode)
        elif kind == "COMMAND_ACK":
            if msg.target_system not in (0, self.ep.system_id) or msg.target_component not in (0, self.ep.component_id):
                return  # beside an autopilot: its answer to a ground station, routed to us too
            with self._ack_cv:
                self._acks[int(msg.command)] = int(msg.result)
                self._ack_cv.notify_all()
        elif kind == "ESC_INFO":
            self.esc_reporting = True
            count = min(int(msg.count), 4)
            failed = frozenset(i - msg.index for i in range(msg.index, msg.index + count)
                               if 0 <= i - msg.index < 4 and msg.failure_flags[i - msg.index] & FAILURE_MASK)
            with self._lock:
                self._failed_reported = failed
        elif kind in ESC_TELEMETRY:
            first = ESC_TELEMETRY[kind]
            t = self._esc_time()
            with self._lock:
                self._esc_reports.extend((t, first + i, float(msg.rpm[i]), int(msg.count[i])) for i in range(4))
        elif kind == "GPS_GLOBAL_ORIGIN":
            if mavlink.finite(msg.latitude, msg.longitude, msg.altitude) and abs(msg.latitude) <= 90e7 \
                    and abs(msg.longitude) <= 180e7:
                self.origin = Origin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "STATUSTEXT":
            pass
        elif kind == "TIMESYNC":
            self.round_trip.answer(int(msg.tc1), int(msg.ts1))
        elif kind == "PARAM_VALUE":
            name = mavlink.param_id(msg)
            with self._param_cv:
                if name in self._params_wanted:
                    # As ArduPilot sends them (PARAM_ENCODE_C_CAST): an integer's value cast to float.
                    self._params_n += 1
                    self._params[name] = (float(msg.param_value), self._params_n)
                    self._param_cv.notify_all()
        else:
            try:
                sample = self.assembler.take(rx)
            except ValueError as exc:
                self._flag_bad(str(exc))
                return
            if self.assembler.tripped:  # auto: an accepted ODOMETRY that does not come
                self.assembler.tripped = False
                threading.Thread(target=self._request_local_position, name="restreams", daemon=True).start()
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
            self._last_bad = why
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
        """The state's streams at state_rate_hz, ESC_INFO at 1 Hz, ESC_TELEMETRY_* at ESC_TELEMETRY_HZ, the
        local frame's origin once.

        The state: ODOMETRY, or LOCAL_POSITION_NED + ATTITUDE (``state_source``). In auto, ODOMETRY is
        asked for first and anything but ACCEPTED (or, watched by the assembler, an accepted one that
        never comes) falls back to the other two. An explicit source the vehicle refuses is an error
        that names the source that would work; the source in use is said once."""
        asm = self.assembler
        if self._streams_at is None:
            self._streams_at = time.monotonic()
        if asm.active == "odometry":
            res = self._set_interval("ODOMETRY", 1e6 / self.cfg.state_rate_hz)
            if res == mav.MAV_RESULT_ACCEPTED:
                asm.watch_odometry()
                self._say_source()
            elif asm.source == "auto":
                asm.use_local_position(f"ODOMETRY {result_text(res)}")
            else:
                self.texts.statustext(f"ODOMETRY {result_text(res)} by the vehicle: no state; "
                                      f"state_source local_position or auto would work", mav.MAV_SEVERITY_ERROR)
        if asm.active == "local_position":
            self._request_local_position()
        self._set_interval("ESC_INFO", 1e6)
        # ArduPilot's ESC telemetry (ArduSub sends none of ESC_INFO): the groups that hold our motors. A
        # vehicle without ESC telemetry answers DENIED (or sends nothing): the detector decides then.
        for name, first in ESC_TELEMETRY.items():
            if any(first <= e < first + 4 for e in self.esc_indices):
                self._set_interval(name, 1e6 / ESC_TELEMETRY_HZ)
        if self.want_origin:  # the local frame's geodetic origin, for global mission items
            self.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, retries=1)

    def _request_local_position(self) -> None:
        """ATTITUDE + LOCAL_POSITION_NED at state_rate_hz (not the reader's thread: it waits for ACKs)."""
        refused = []
        for name in ("ATTITUDE", "LOCAL_POSITION_NED"):
            res = self._set_interval(name, 1e6 / self.cfg.state_rate_hz)
            if res != mav.MAV_RESULT_ACCEPTED:
                refused.append(f"{name} {result_text(res)}")
        if not refused:
            self._say_source()
        elif self.assembler.source == "local_position":
            self.texts.statustext(f"{', '.join(refused)} by the vehicle: no state; state_source odometry or "
                                  f"auto would work", mav.MAV_SEVERITY_ERROR)
        else:
            why = self.assembler.fallback_why
            self.texts.statustext(f"no state: {why + ', ' if why else ''}{', '.join(refused)}",
                                  mav.MAV_SEVERITY_ERROR)

    def _set_interval(self, name: str, interval_us: float) -> int | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ``name``; its answer (recorded in ``stream_answers``)."""
        res = self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, STREAM_IDS[name], interval_us)
        self.stream_answers[name] = res
        if res != mav.MAV_RESULT_ACCEPTED:
            self.texts.note(f"SET_MESSAGE_INTERVAL {name}: {'no answer' if res is None else f'result {res}'}")
        return res

    def _say_source(self) -> None:
        """The state source in use, once (and again when it changes)."""
        asm = self.assembler
        said = "ODOMETRY" if asm.active == "odometry" else "LOCAL_POSITION_NED + ATTITUDE"
        if asm.fallback_why is not None and asm.active == "local_position":
            said += f" ({asm.fallback_why})"
        if said != self._source_said:
            self._source_said = said
            self.texts.statustext(f"state from {said}", mav.MAV_SEVERITY_INFO)

    def state_missing(self, max_age_s: float) -> str | None:
        """Why the companion has no state from the vehicle (no valid sample in the last ``max_age_s``
        of wall clock), e.g. "no state from the vehicle (ODOMETRY denied, LOCAL_POSITION_NED not
        received)"; None when it has."""
        with self._lock:
            last, bad = self._last_state, self._last_bad
        if last is not None:
            age = time.monotonic() - last.rx_time
            return None if age <= max_age_s else f"no state from the vehicle for {age:.1f} s"
        seen, answers = set(self.assembler.seen), dict(self.stream_answers)  # copies: other threads add to them
        why = [f"{name} {result_text(res)}" if res != mav.MAV_RESULT_ACCEPTED else f"{name} not received"
               for name, res in answers.items()
               if name in STATE_MESSAGES and (res != mav.MAV_RESULT_ACCEPTED or name not in seen)]
        if not answers:
            why.append("streams not requested yet")
        elif bad is not None:
            why.append(bad)
        elif not why:
            why.append("no valid sample")
        return f"no state from the vehicle ({', '.join(why)})"

    def first_state_wait_left(self) -> float:
        """What is left of FIRST_STATE_WAIT_S since the streams were first asked for (all of it before)."""
        t = self._streams_at
        return FIRST_STATE_WAIT_S if t is None else max(0.0, t + FIRST_STATE_WAIT_S - time.monotonic())

    def wait_for_state(self, timeout_s: float) -> bool:
        """Until a valid sample has arrived (True), or ``timeout_s`` [s, wall clock] (False)."""
        end = time.monotonic() + timeout_s
        while not self._stop.is_set():
            with self._lock:
                if self._last_state is not None:
                    return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)
        return False

    def read_params(self, names, timeout_s: float = 3.0) -> dict[str, float]:
        """The vehicle's parameters ``names`` by PARAM_REQUEST_READ, each sent up to PARAM_ATTEMPTS
        times within ``timeout_s`` [s] until answered; a name not answered is absent from the result.
        Values as ArduPilot sends them (PARAM_ENCODE_C_CAST: an integer parameter's value as a float).
        Not from the reader's thread (it waits for the reader to see the PARAM_VALUEs)."""
        names = list(dict.fromkeys(str(n) for n in names))
        with self._param_cv:
            self._params_wanted.update(names)
            since = self._params_n  # answers from now on

        def answered() -> dict[str, float]:  # under _param_cv
            got = {n: self._params.get(n) for n in names}
            return {n: g[0] for n, g in got.items() if g is not None and g[1] > since}

        end = time.monotonic() + timeout_s
        for attempt in range(PARAM_ATTEMPTS):
            with self._param_cv:
                missing = [n for n in names if n not in answered()]
            if not missing or self._stop.is_set():
                break
            for n in missing:
                self.ep.send(self.ep.encoder.param_request_read_encode(
                    self.vehicle[0], self.vehicle[1], n.encode("ascii"), -1))
            until = time.monotonic() + max(0.0, end - time.monotonic()) / (PARAM_ATTEMPTS - attempt)
            with self._param_cv:
                while not self._stop.is_set() and not set(missing) <= set(answered()):
                    left = until - time.monotonic()
                    if left <= 0:
                        break
                    self._param_cv.wait(left)
        with self._param_cv:
            return answered()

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
