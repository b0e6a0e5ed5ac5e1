"""The SITL vehicle's MAVLink face: an ArduSub-like submarine over MAVLink 2 / UDP.

What it does, as ArduSub does it (see docs/mavlink.md for the full mapping):

- HEARTBEAT at 1 Hz (wall clock) as MAV_TYPE_SUBMARINE / MAV_AUTOPILOT_ARDUPILOTMEGA with ArduSub's
  mode numbers; arming by MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arms, 0 disarms, anything else is
  UNSUPPORTED, as ArduSub answers it), modes by MAV_CMD_DO_SET_MODE or SET_MODE (custom modes only),
  each answered by COMMAND_ACK. Only MANUAL (19) is simulated: its thrust path is direct.
- State out on the vehicle's clock: ATTITUDE, LOCAL_POSITION_NED, ODOMETRY (BODY_FRD velocities),
  SYS_STATUS, SERVO_OUTPUT_RAW, ESC_INFO (failure flags) and ESC_STATUS, at the rates of
  MAV_CMD_SET_MESSAGE_INTERVAL; MAV_CMD_REQUEST_MESSAGE sends one at once.
- Thrust in: RC_CHANNELS_OVERRIDE and MANUAL_CONTROL (and DroneCAN commands when a CAN bus is
  given), taken only when armed, in MANUAL, addressed to this system and sent from a system id in
  [MAV_GCS_SYSID, MAV_GCS_SYSID_HI]; a demand not refreshed within RC_OVERRIDE_TIME falls back to
  neutral.
- The plant (accurate model, disturbance, faults) and run-time fault injection through SIM_*
  parameters over the parameter protocol.
- Routing: a message from one peer that is not addressed to this vehicle alone is forwarded to the
  other peers, as ArduPilot routes between its links, so a ground station sees the companion.

Clocks. Real time: the vehicle's clock follows the wall clock times SIM_SPEEDUP. Lockstep: after each
state sample (ODOMETRY, or LOCAL_POSITION_NED when ODOMETRY is off) the clock stops until one thrust
command arrives; that command is applied and the plant advances to the next state sample. So the
controller sees every sample, answers each with one command, and a run gives the same result every
time, as fast as the two processes go. A lost sample or command does not stall it: once the controller
has answered at all, a sample left unanswered for ``lockstep_wait_s`` of wall clock is passed with the
last demand (counted), as a real vehicle keeps its last override; while nobody has answered yet, the
sample is said again instead. During a link outage it runs in real time (nobody can answer).

Link faults (SIM_LINK_*; ``sitl/link_faults.py``, docs/reliability.md) apply to every datagram on the
UDP socket. In lockstep the latency is applied on the vehicle's clock: a demand takes effect two
one-way latencies after the sample it answers.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.core.angles import wrap_pi
from companion.core.plan import Origin, ned_to_geodetic
from companion.core.vehicle import VehicleParams
from companion.link import mavlink, thrust
from companion.link.mavlink import Address, Endpoint, Received, mav
from companion.link.params import ParamServer, ParamSpec, ParamTable
from sitl.faults import KINDS, ThrusterFault
from sitl.link_faults import FaultyEndpoint, LinkFaults
from sitl.plant import HULL_HEIGHT_M, Plant
from sitl.scenario import Scenario

#: ArduSub's flight modes (custom_mode numbers).
MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7, "SURFACE": 9,
         "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21}
MANUAL = MODES["MANUAL"]
SIMULATED_MODES = frozenset({MANUAL})
AXIS_NAMES = ("X", "Y", "Z", "N")
#: SIM_THR_<axis>_FAIL codes: 0 none, then the fault kinds.
FAULT_CODES = {0: None, 1: "failed", 2: "stuck", 3: "weakened"}

#: Default stream rates on the vehicle's clock [Hz] (0 = off), in the order they go out at one instant;
#: the state messages go last so a sample is complete when its ODOMETRY / LOCAL_POSITION_NED arrives.
DEFAULT_RATES = {
    "SYS_STATUS": 1.0,
    "ESC_INFO": 1.0,
    "ESC_STATUS": 0.0,
    "SERVO_OUTPUT_RAW": 4.0,
    "GPS_GLOBAL_ORIGIN": 0.2,
    "GLOBAL_POSITION_INT": 2.0,
    "ATTITUDE": 4.0,
    "LOCAL_POSITION_NED": 4.0,
    "ODOMETRY": 0.0,
}
MSG_IDS = {
    "SYS_STATUS": mav.MAVLINK_MSG_ID_SYS_STATUS,
    "ESC_INFO": 290,
    "ESC_STATUS": 291,
    "SERVO_OUTPUT_RAW": mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "GPS_GLOBAL_ORIGIN": mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "GLOBAL_POSITION_INT": mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ODOMETRY": mav.MAVLINK_MSG_ID_ODOMETRY,
}
IDS_TO_NAME = {v: k for k, v in MSG_IDS.items()}
LOCKSTEP_FRAME_S = 0.1  # advance per command in lockstep when no state stream is on
#: float32's epsilon: ArduPilot's is_equal / is_zero on a command's float parameters.
FLT_EPSILON = float(np.finfo(np.float32).eps)


@dataclass
class SitlOptions:
    """Attributes:
    bind: UDP address the vehicle listens on (peers are learned from what they send).
    out: addresses to send to from the start (a ground station listening, for example).
    system_id / component_id: the vehicle's MAVLink ids.
    lockstep: clock advanced by the controller's commands (see the module docstring).
    speedup: real-time factor (real-time clock only).
    initial: initial state (8,) or None (zero).
    log_path: CSV of every plant segment (truth: state, demand, thrust applied, disturbance).
    max_segment_s: longest plant step in real time [s] (a command waits at most this long).
    gcs_sysid: the first and last system id taken as ground control (MAV_GCS_SYSID[_HI]).
    rc_override_time_s: RC_OVERRIDE_TIME: a demand older than this falls back to neutral [s].
    origin: the local frame's geodetic origin (lat, lon [deg], alt AMSL [m]): GPS_GLOBAL_ORIGIN, and
        GLOBAL_POSITION_INT from the local position.
    signing_key: MAVLink 2 signing (32 bytes): everything sent is signed, and only the read-only
        messages (mavlink.VEHICLE_INBOUND_UNSIGNED_OK) are taken unsigned; None: no signing.
    link_loss / link_dup / link_reorder: fractions of datagrams dropped (each direction), duplicated
        (each direction), held back (out) from the start (SIM_LINK_LOSS, SIM_LINK_DUP, SIM_LINK_REORD).
    link_latency_ms: one-way latency, each direction [ms] (SIM_LINK_LAT_MS).
    link_seed: the faults' random seed (SIM_LINK_SEED).
    link_outages: scheduled outages, (start, duration) in seconds of vehicle time: nothing in or out.
    lockstep_wait_s: in lockstep, a sample left unanswered this long [s, wall] is passed with the last
        demand (once the controller has answered at all).
    hull_height: the plant's hull height [m] (z is the depth of its top; sitl/plant.py): its buoyancy,
        thrust and damping fall to 0 as it leaves the water over -hull_height < z < 0.
    """

    bind: Address = ("127.0.0.1", 14560)
    out: tuple[Address, ...] = ()
    system_id: int = 1
    component_id: int = 1
    lockstep: bool = False
    speedup: float = 1.0
    initial: np.ndarray | None = None
    log_path: Path | None = None
    max_segment_s: float = 0.05
    gcs_sysid: tuple[int, int] = (255, 255)
    rc_override_time_s: float = 3.0
    rates: dict[str, float] = field(default_factory=dict)
    origin: tuple[float, float, float] = (43.0900, 5.9200, 0.0)  # Toulon roadstead, sea level
    signing_key: bytes | None = field(default=None, repr=False)
    link_loss: float = 0.0
    link_dup: float = 0.0
    link_reorder: float = 0.0
    link_latency_ms: float = 0.0
    link_seed: int = 0
    link_outages: tuple[tuple[float, float], ...] = ()
    lockstep_wait_s: float = 0.5
    hull_height: float = HULL_HEIGHT_M


class SitlVehicle:
    """The simulated vehicle. :meth:`run` serves until :meth:`stop` (or ``until_s`` of vehicle time)."""

    def __init__(self, params: VehicleParams, scenario: Scenario, options: SitlOptions, can=None) -> None:
        self.params = params
        self.scenario = scenario
        self.opt = options
        self.full_scale = params.full_scale_array
        x0 = np.zeros(8) if options.initial is None else np.asarray(options.initial, dtype=float)
        # The hull may differ from the vehicle file (the scenario's [plant]); the thrusters do not.
        self.plant = Plant(scenario.plant.apply(params), scenario.make_disturbance(), scenario.faults, x0=x0,
                           hull_height=options.hull_height)
        self.outage_until_us = -1
        self._outage_from_now: float | None = None
        self.t_us = 0
        self.link = LinkFaults(options.link_loss, options.link_dup, options.link_reorder,
                               options.link_latency_ms * 1e-3, options.link_seed)
        self.link.wall_latency = not options.lockstep
        self.ep: Endpoint = FaultyEndpoint(options.bind, options.out, options.system_id, options.component_id,
                                           faults=self.link, blocked=self.in_outage)
        if options.signing_key is not None:  # as ArduPilot: commands, thrust and parameters signed
            self.ep.setup_signing(options.signing_key, allow_unsigned=mavlink.VEHICLE_INBOUND_UNSIGNED_OK.__contains__)
        self.can = can
        self.t_us = 0
        self.armed = False
        self.mode = MANUAL
        self.demand = np.zeros(4)  # normalised, as last commanded
        self.demand_t_us = -(10**12)
        self.commands = 0
        self._answered = True
        self._trigger_due = False
        self._stop = threading.Event()
        self._next_hb = 0.0
        self._esc_counter = 0
        self._last_flags: list[int] | None = None
        self.rx_ignored = 0
        self.first_command_wall: float | None = None
        self._trigger_wall = 0.0  # when the sample waiting for an answer went out (lockstep)
        self._demand_q: deque[tuple[int, np.ndarray]] = deque()  # (effective t_us, demand): lockstep latency
        self.param_faults: dict[int, ThrusterFault | None] = {}
        self._applied = np.zeros(4)
        rates = dict(DEFAULT_RATES)
        rates.update(options.rates)
        self.interval_us = {name: (int(round(1e6 / hz)) if hz > 0 else 0) for name, hz in rates.items()}
        self.next_us = {name: 0 for name in rates}
        self.params_table = ParamTable(self._param_specs())
        self.param_server = ParamServer(self.params_table, self.ep, self.statustext)
        self._log_fh = None
        self._log = None
        if options.log_path is not None:
            Path(options.log_path).parent.mkdir(parents=True, exist_ok=True)
            self._log_fh = open(options.log_path, "w", newline="")  # noqa: SIM115 - closed in close()
            self._log = csv.writer(self._log_fh)
            self._log.writerow(["t0", "t1", "x", "y", "z", "psi", "u", "v", "w", "r",
                                "n_x", "n_y", "n_z", "n_n", "tau_x", "tau_y", "tau_z", "tau_n",
                                "d_x", "d_y", "d_z", "d_n"])

    # ----- parameters ---------------------------------------------------------------------------
    def _param_specs(self) -> list[ParamSpec]:
        o = self.opt
        specs = [
            ParamSpec("SYSID_THISMAV", o.system_id, 1, 255, True, "this vehicle's system id (read only)",
                      on_set=self._readonly("SYSID_THISMAV")),
            ParamSpec("MAV_GCS_SYSID", o.gcs_sysid[0], 1, 255, True, "first ground-control system id"),
            ParamSpec("MAV_GCS_SYSID_HI", o.gcs_sysid[1], 1, 255, True, "last ground-control system id"),
            ParamSpec("RC_OVERRIDE_TIME", o.rc_override_time_s, 0.1, 120.0, False,
                      "override timeout [s]: an older demand falls back to neutral"),
            ParamSpec("SIM_SPEEDUP", o.speedup, 0.01, 1000.0, False, "real-time factor", on_set=self._set_speedup),
            ParamSpec("SIM_DIST_SCALE", self.scenario.disturbance_scale, 0.0, 10.0, False,
                      "disturbance scale (0 = off)", on_set=self._set_dist_scale),
            ParamSpec("SIM_LINK_OUT_S", 0.0, 0.0, 3600.0, False,
                      "link outage from now [s of vehicle time]: nothing in or out", on_set=self._set_outage),
            ParamSpec("SIM_LINK_LOSS", o.link_loss, 0.0, 1.0, False,
                      "fraction of datagrams dropped, each direction", on_set=self._link_setter("loss")),
            ParamSpec("SIM_LINK_DUP", o.link_dup, 0.0, 1.0, False,
                      "fraction of datagrams duplicated, each direction", on_set=self._link_setter("dup")),
            ParamSpec("SIM_LINK_REORD", o.link_reorder, 0.0, 1.0, False,
                      "fraction of outgoing datagrams held back and sent after the next one",
                      on_set=self._link_setter("reorder")),
            ParamSpec("SIM_LINK_LAT_MS", o.link_latency_ms, 0.0, 10_000.0, False,
                      "one-way latency, each direction [ms] (lockstep: on the vehicle's clock)",
                      on_set=lambda v: setattr(self.link, "latency_s", v * 1e-3)),
            ParamSpec("SIM_LINK_SEED", o.link_seed, 0, 16_777_215, True, "link faults' random seed",
                      on_set=lambda v: self.link.reseed(int(v))),
        ]
        for axis, name in enumerate(AXIS_NAMES):
            code = 0
            for f in self.scenario.faults:
                if f.axis == axis and f.start_s <= 0.0:
                    code = KINDS.index(f.kind) + 1
            specs.append(ParamSpec(f"SIM_THR_{name}_FAIL", code, 0, 3, True,
                                   f"{name} thruster fault from now: 0 none, 1 failed, 2 stuck, 3 weakened",
                                   on_set=lambda v, a=axis: self._set_fault(a, int(v), None)))
            specs.append(ParamSpec(f"SIM_THR_{name}_VAL", 0.0, -1e3, 1e3, False,
                                   f"{name} stuck thrust [N or N m] / weakening gain [0, 1]",
                                   on_set=lambda v, a=axis: self._set_fault(a, None, v)))
        return specs

    @staticmethod
    def _readonly(name: str):
        def refuse(_v: float) -> None:
            raise ValueError("read only")

        return refuse

    def _link_setter(self, name: str):
        return lambda v: setattr(self.link, name, float(v))

    def _set_outage(self, value: float) -> None:
        self._outage_from_now = value  # starts once the PARAM_VALUE that answers this set is out

    def _start_outage(self) -> None:
        if self._outage_from_now is not None:
            self.outage_until_us = self.t_us + int(self._outage_from_now * 1e6)
            self._outage_from_now = None

    def in_outage(self) -> bool:
        if self.t_us < self.outage_until_us:
            return True
        t = self.t_us * 1e-6
        return any(start <= t < start + dur for start, dur in self.opt.link_outages)

    def link_stats(self) -> dict[str, int]:
        """The link faults' counters (``sitl run``'s "stopped" line)."""
        return self.link.counters.as_dict()

    def _set_speedup(self, value: float) -> None:
        self._rebase = True
        self.opt.speedup = value

    def _set_dist_scale(self, value: float) -> None:
        d = self.plant.disturbance
        if hasattr(d, "scale"):
            d.scale = value
        elif value > 0:
            raise ValueError("this scenario has no disturbance to scale")

    def _set_fault(self, axis: int, code: int | None, value: float | None) -> None:
        name = AXIS_NAMES[axis]
        if code is None:
            code = int(self.params_table[f"SIM_THR_{name}_FAIL"])
        if value is None:
            value = self.params_table[f"SIM_THR_{name}_VAL"]
        kind = FAULT_CODES[code]
        if kind == "weakened" and not 0.0 <= value <= 1.0:
            raise ValueError(f"a weakening gain must be in [0, 1]; set SIM_THR_{name}_VAL first")
        t = self.t_us * 1e-6
        self.param_faults[axis] = None if kind is None else ThrusterFault(axis, kind, t, value)
        faults = [f for f in self.scenario.faults if f.axis not in self.param_faults]
        faults += [f for f in self.param_faults.values() if f is not None]
        self.plant.faults = tuple(faults)
        self.statustext(f"SIM: {name} thruster {kind or 'restored'} at t={t:.2f}s", mav.MAV_SEVERITY_NOTICE)

    # ----- helpers ------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.t_us * 1e-6

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self._send(mavlink.statustext(self.ep, text, severity))

    def _send(self, msg: mavlink.Message, to: Address | None = None) -> None:
        self.ep.send(msg, to)  # the endpoint drops it during an outage

    def stop(self) -> None:
        self._stop.set()

    def active_faults(self) -> dict[int, ThrusterFault]:
        out: dict[int, ThrusterFault] = {}
        for f in self.plant.faults:
            if f.active(self.t):
                out[f.axis] = f
        return out

    def failure_flags(self) -> list[int]:
        flags = [0, 0, 0, 0]
        for axis, f in self.active_faults().items():
            if f.kind == "failed":
                flags[axis] = mavlink.ESC_FAILURE_GENERIC
            elif f.kind == "stuck":
                flags[axis] = mavlink.ESC_FAILURE_MOTOR_STUCK
        return flags

    # ----- the plant -------------------------------------------------------------------------------
    def _demand_now(self) -> np.ndarray:
        timeout_us = int(self.params_table["RC_OVERRIDE_TIME"] * 1e6)
        if not self.armed or self.mode not in SIMULATED_MODES or self.t_us - self.demand_t_us > timeout_us:
            return np.zeros(4)
        return self.demand

    def _advance(self, dt_us: int) -> None:
        """Integrate ``dt_us``, switching to each queued (latency-delayed) demand at its time."""
        if dt_us <= 0:
            return
        end = self.t_us + dt_us
        while True:
            self._apply_queued()
            seg_end = end
            if self._demand_q and self._demand_q[0][0] < end:
                seg_end = self._demand_q[0][0]
            self._step(seg_end - self.t_us)
            if self.t_us >= end:
                break
        self._apply_queued()

    def _apply_queued(self) -> None:
        while self._demand_q and self._demand_q[0][0] <= self.t_us:
            t_us, self.demand = self._demand_q.popleft()
            self.demand_t_us = t_us

    def _step(self, dt_us: int) -> None:
        n = self._demand_now()
        tau = thrust.denormalise(n, self.full_scale)
        x_before = self.plant.x.copy()
        step = self.plant.step(tau, dt_us * 1e-6)
        t0 = self.t_us
        self.t_us += dt_us
        self.plant.t = self.t_us * 1e-6
        self._applied = step.tau_applied
        if self._log is not None:
            self._log.writerow([f"{t0 * 1e-6:.6f}", f"{self.t_us * 1e-6:.6f}"]
                               + [f"{v:.9g}" for v in (*x_before, *n, *step.tau_applied, *step.disturbance)])

    # ----- output streams ---------------------------------------------------------------------------
    def _next_due_us(self) -> int:
        due = [self.next_us[k] for k, iv in self.interval_us.items() if iv > 0]
        return min(due) if due else self.t_us + int(LOCKSTEP_FRAME_S * 1e6)

    def _trigger(self) -> str | None:
        if self.interval_us.get("ODOMETRY", 0) > 0:
            return "ODOMETRY"
        if self.interval_us.get("LOCAL_POSITION_NED", 0) > 0:
            return "LOCAL_POSITION_NED"
        return None

    def _emit_due(self) -> bool:
        """Send the streams due now; True when the lockstep trigger went out."""
        trig = self._trigger()
        sent_trigger = False
        for name, iv in self.interval_us.items():
            if iv <= 0 or self.next_us[name] > self.t_us:
                continue
            self._send_stream(name)
            # Next sample on the stream's grid (the clock may have jumped past several).
            self.next_us[name] = (self.t_us // iv + 1) * iv
            sent_trigger |= name == trig
        flags = self.failure_flags()
        if flags != self._last_flags:
            if self._last_flags is not None:
                self._send_stream("ESC_INFO")  # a change is reported at once
            self._last_flags = flags
        return sent_trigger

    def _send_stream(self, name: str) -> None:
        x = self.plant.x
        t_ms = (self.t_us // 1000) & 0xFFFFFFFF
        enc = self.ep.encoder
        psi = float(wrap_pi(x[3]))
        if name == "ATTITUDE":
            msg = enc.attitude_encode(t_ms, 0.0, 0.0, psi, 0.0, 0.0, float(x[7]))
        elif name == "LOCAL_POSITION_NED":
            c, s = math.cos(x[3]), math.sin(x[3])
            msg = enc.local_position_ned_encode(t_ms, float(x[0]), float(x[1]), float(x[2]),
                                                float(c * x[4] - s * x[5]), float(s * x[4] + c * x[5]), float(x[6]))
        elif name == "ODOMETRY":
            q = [math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)]
            nan21 = [math.nan] + [0.0] * 20
            msg = enc.odometry_encode(self.t_us, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD,
                                      float(x[0]), float(x[1]), float(x[2]), q, float(x[4]), float(x[5]), float(x[6]),
                                      0.0, 0.0, float(x[7]), nan21, nan21, 0, mav.MAV_ESTIMATOR_TYPE_MOCAP, 100)
        elif name == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = self.opt.origin
            msg = enc.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)),
                                               self.t_us)
        elif name == "GLOBAL_POSITION_INT":
            origin = Origin(*self.opt.origin)
            lat, lon, alt = ned_to_geodetic(float(x[0]), float(x[1]), float(x[2]), origin)
            c, s = math.cos(x[3]), math.sin(x[3])
            vn, ve = c * x[4] - s * x[5], s * x[4] + c * x[5]
            hdg = int(round(math.degrees(psi) * 100)) % 36000
            msg = enc.global_position_int_encode(t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                 int(round(alt * 1e3)), int(round(-x[2] * 1e3)),
                                                 int(round(vn * 100)), int(round(ve * 100)), int(round(x[6] * 100)),
                                                 hdg)
        elif name == "SYS_STATUS":
            sensors = mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            health = sensors if not any(self.failure_flags()) else mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
            health |= mav.MAV_SYS_STATUS_GEOFENCE  # no fence, so no breach (as ArduPilot reports it)
            msg = enc.sys_status_encode(sensors, sensors, health, 0, 16000, -1, -1, 0, 0, 0, 0, 0, 0)
        elif name == "SERVO_OUTPUT_RAW":
            n = thrust.normalise(self._applied, self.full_scale)
            pwm = [int(round(thrust.PWM_NEUTRAL + thrust.PWM_SPAN * v)) for v in n]
            msg = enc.servo_output_raw_encode(self.t_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)
        elif name == "ESC_INFO":
            flags = self.failure_flags()
            online = sum(1 << i for i in range(4) if flags[i] != mavlink.ESC_FAILURE_GENERIC)
            self._esc_counter += 1
            msg = mavlink.esc_info(self.t_us, flags, online, self._esc_counter)
        elif name == "ESC_STATUS":
            n = thrust.normalise(self._applied, self.full_scale)
            msg = mavlink.esc_status(self.t_us, [int(3000 * v) for v in n])
        else:
            return
        self._send(msg)

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now < self._next_hb:
            return
        self._next_hb = now + 1.0
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        state = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        self._send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      base, self.mode, state))

    # ----- input ------------------------------------------------------------------------------------
    def _service(self, timeout: float) -> None:
        """Handle what has arrived (waiting at most ``timeout`` [s] for it)."""
        can_wait = 0.0
        if self.can is not None:  # wait on the CAN bus instead, with the socket polled as well
            can_wait, timeout = min(timeout, 0.002), 0.0
        for rx in self.ep.poll(timeout):
            if self.in_outage():
                self.link.counters.outage_in += 1
                continue  # lost on the way in
            try:
                self._handle(rx)
            except Exception as exc:  # noqa: BLE001 - bad input never stops the vehicle
                self.rx_ignored += 1
                self.statustext(f"SITL: bad {rx.msg.get_type()}: {exc}"[:50], mav.MAV_SEVERITY_WARNING)
            self._start_outage()
        if self.can is not None:
            for demand, _node in self.can.poll(can_wait):
                if self.in_outage():
                    continue
                self._take_demand(demand)

    def _is_gcs(self, sysid: int) -> bool:
        return int(self.params_table["MAV_GCS_SYSID"]) <= sysid <= int(self.params_table["MAV_GCS_SYSID_HI"])

    def _take_demand(self, demand: np.ndarray) -> None:
        """A thrust command (any transport): applied when armed; in lockstep it also advances the clock."""
        self.commands += 1
        if self.first_command_wall is None:
            self.first_command_wall = time.time()
        self._answered = True
        if self.armed:
            base = self._demand_q[-1][1] if self._demand_q else self.demand
            new = np.clip(np.where(np.isfinite(demand), demand, base), -1.0, 1.0)
            # In lockstep the latency is on the vehicle's clock: the demand answers the sample sent at
            # t, which reached the controller one latency later; its answer takes one more.
            delay_us = int(round(2e6 * self.link.latency_s)) if self.opt.lockstep else 0
            if delay_us > 0:
                self._demand_q.append((self.t_us + delay_us, new))
            else:
                self._demand_q.clear()
                self.demand = new
                self.demand_t_us = self.t_us

    def _handle(self, rx: Received) -> None:
        msg = rx.msg
        kind = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.opt.system_id, self.opt.component_id):
            self.rx_ignored += 1  # our own identity from outside: a spoof or a loop; never acted on, never forwarded
            return
        target = getattr(msg, "target_system", None)
        if target is None:  # MANUAL_CONTROL names its field "target"
            target = getattr(msg, "target", 0) if kind == "MANUAL_CONTROL" else 0
        if target not in (0, self.opt.system_id):
            self._forward(rx)
            return
        if target == 0 and kind not in ("RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL"):
            self._forward(rx)
        if self.param_server.handle(rx):
            return
        if kind == "RC_CHANNELS_OVERRIDE":
            if target != self.opt.system_id or not self._is_gcs(msg.get_srcSystem()):
                self.rx_ignored += 1
                return
            chans = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
            self._take_demand(thrust.from_rc_channels(chans, self.demand))
        elif kind == "MANUAL_CONTROL":
            if target != self.opt.system_id or not self._is_gcs(msg.get_srcSystem()):
                self.rx_ignored += 1
                return
            self._take_demand(thrust.from_manual_control(msg.x, msg.y, msg.z, msg.r))
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(rx)
        elif kind == "SET_MODE":
            result = self._set_mode(int(msg.custom_mode), int(msg.base_mode))
            self._send(self.ep.encoder.command_ack_encode(mav.MAVLINK_MSG_ID_SET_MODE, result), rx.addr)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            # A request, answered as ArduPilot does: our clock [ns] in tc1, the request's ts1 echoed (the
            # sender's round trip, through the link's latency like any other reply).
            self._send(self.ep.encoder.timesync_encode(max(1, self.t_us * 1000), msg.ts1), rx.addr)

    def _forward(self, rx: Received) -> None:
        others = [a for a in self.ep.peers if a != rx.addr]
        if others:
            self.ep.send_raw(rx.raw, others)

    def _set_mode(self, custom_mode: int, base_mode: int) -> int:
        """DO_SET_MODE / SET_MODE, read as ArduSub reads them (GCS_Common.cpp _set_mode_common): only a
        custom mode (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in the base mode, else DENIED), and only one of
        ArduSub's (else "No such mode N"). ArduSub answers an unknown mode FAILED; this SITL has always
        answered DENIED and tests/test_sitl.py holds it to that. Never taken as another mode: ArduSub
        truncates the number to a byte (275 is MANUAL there), this SITL refuses it."""
        if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        if custom_mode not in MODES.values():
            self.statustext(f"No such mode {custom_mode}", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_DENIED
        if custom_mode not in SIMULATED_MODES:
            name = next(k for k, v in MODES.items() if v == custom_mode)
            self.statustext(f"SITL: mode {name} not simulated (MANUAL only)", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_UNSUPPORTED
        self.mode = custom_mode
        return mav.MAV_RESULT_ACCEPTED

    def reboot(self) -> None:
        """An autopilot reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN 1): the clock starts again at zero,
        disarmed, in MANUAL, with the default stream rates. The vehicle stays where it is."""
        rates = dict(DEFAULT_RATES)
        rates.update(self.opt.rates)
        self.t_us = 0
        self.armed = False
        self.mode = MANUAL
        self.demand = np.zeros(4)
        self._demand_q.clear()
        self.interval_us = {name: (int(round(1e6 / hz)) if hz > 0 else 0) for name, hz in rates.items()}
        self.next_us = {name: 0 for name in rates}
        self._rebase = True
        self.statustext("rebooted", mav.MAV_SEVERITY_CRITICAL)

    def _command(self, rx: Received) -> None:
        msg = rx.msg
        if msg.target_component not in (0, self.opt.component_id):
            return
        cmd = int(msg.command)
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        result = mav.MAV_RESULT_UNSUPPORTED
        if not all(math.isfinite(v) for v in p):
            result = mav.MAV_RESULT_DENIED
        elif cmd == mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and p[0] == 1.0:
            self.ep.send(self.ep.encoder.command_ack_encode(cmd, mav.MAV_RESULT_ACCEPTED), rx.addr)
            self.reboot()
            return
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            # As ArduSub (GCS_Common.cpp handle_command_component_arm_disarm): is_equal(param1, 1) arms,
            # is_zero(param1) disarms (float32 tolerance), anything else is UNSUPPORTED; arming or
            # disarming again is ACCEPTED without a word. param2 (2989 / 21196, force) changes nothing:
            # this SITL has no arming checks and disarms in any state, as ArduSub does.
            if abs(p[0] - 1.0) < FLT_EPSILON:
                if not self.armed:
                    self.statustext("Arming motors", mav.MAV_SEVERITY_INFO)
                self.armed = True
                result = mav.MAV_RESULT_ACCEPTED
            elif abs(p[0]) < FLT_EPSILON:
                if self.armed:
                    self.statustext("Disarming motors", mav.MAV_SEVERITY_INFO)
                self.armed = False
                self.demand = np.zeros(4)
                self._demand_q.clear()
                result = mav.MAV_RESULT_ACCEPTED
            else:
                result = mav.MAV_RESULT_UNSUPPORTED
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(int(p[1]), int(p[0]))
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = IDS_TO_NAME.get(int(p[0]))
            if name is None:
                result = mav.MAV_RESULT_DENIED
            else:
                iv = p[1]
                if iv < 0:
                    self.interval_us[name] = 0
                elif iv == 0:
                    hz = DEFAULT_RATES[name]
                    self.interval_us[name] = int(round(1e6 / hz)) if hz > 0 else 0
                else:
                    self.interval_us[name] = max(int(iv), 1000)  # at most 1 kHz
                if self.interval_us[name] > 0:
                    self._send_stream(name)  # the first sample at once
                    iv_us = self.interval_us[name]
                    self.next_us[name] = (self.t_us // iv_us + 1) * iv_us
                result = mav.MAV_RESULT_ACCEPTED
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            name = IDS_TO_NAME.get(int(p[0]))
            if name is not None:
                self._send_stream(name)
                result = mav.MAV_RESULT_ACCEPTED
            elif int(p[0]) == mav.MAVLINK_MSG_ID_HEARTBEAT:
                self._next_hb = 0.0
                self._heartbeat()
                result = mav.MAV_RESULT_ACCEPTED
            else:
                result = mav.MAV_RESULT_DENIED
        self._send(self.ep.encoder.command_ack_encode(cmd, result), rx.addr)

    # ----- the loop ----------------------------------------------------------------------------------
    def _await_answer(self) -> None:
        self._answered = False
        self._trigger_wall = time.monotonic()

    def _resend_trigger(self) -> None:
        """Lockstep, before any controller has answered: the waiting sample again (it may have been lost)."""
        name = self._trigger()
        if name is not None:
            self._send_stream(name)
        self.link.counters.lockstep_resends += 1
        self._trigger_wall = time.monotonic()

    def run(self, until_s: float | None = None) -> None:
        """Serve until :meth:`stop` or until the vehicle's clock reaches ``until_s``."""
        self._rebase = True
        self._emit_due()
        self._answered = not self.opt.lockstep
        self._trigger_wall = time.monotonic()
        wall0, t0_us = 0.0, 0
        try:
            while not self._stop.is_set():
                self._heartbeat()
                if until_s is not None and self.t >= until_s:
                    break
                if self.opt.lockstep and not self.in_outage():
                    self._rebase = True  # an outage runs in real time from where it starts
                    if not self._answered:
                        left = self.opt.lockstep_wait_s - (time.monotonic() - self._trigger_wall)
                        if left > 0:
                            self._service(min(0.2, left))
                            continue
                        if self.commands == 0 or not self.armed:  # nobody flying: say it again, keep the clock
                            self._resend_trigger()
                            continue
                        self.link.counters.lockstep_timeouts += 1  # on with the last demand
                    target_us = self._next_due_us()
                    self._answered = True
                    self._advance(target_us - self.t_us)
                    self._service(0.0)  # what came before this sample is no answer to it (a late one)
                    if self._emit_due() and not self.in_outage():
                        self._await_answer()
                    self._service(0.0)
                else:
                    if self._rebase:
                        wall0, t0_us, self._rebase = time.monotonic(), self.t_us, False
                    target_us = t0_us + int((time.monotonic() - wall0) * self.opt.speedup * 1e6)
                    seg_us = int(self.opt.max_segment_s * 1e6)
                    while self.t_us < target_us:
                        step_to = min(target_us, self._next_due_us(), self.t_us + seg_us)
                        self._advance(max(step_to - self.t_us, 1))
                        if self._emit_due() and self.opt.lockstep and not self.in_outage():
                            self._await_answer()  # the outage is over: lockstep again
                            break
                    wait_us = max(0, min(self._next_due_us(), self.t_us + seg_us) - self.t_us)
                    self._service(min(0.05, wait_us * 1e-6 / self.opt.speedup))
        finally:
            self.close()

    def close(self) -> None:
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
            self._log = None
        self.ep.close()
        if self.can is not None:
            self.can.close()
