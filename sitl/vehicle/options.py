"""The SITL vehicle's settings (:class:`SitlOptions`) and the numbers it answers with: ArduSub's modes,
the streams and their default rates."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.link.mavlink import Address, mav
from sitl.plant import HULL_HEIGHT_M

#: ArduSub's flight modes (custom_mode numbers).
MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7, "SURFACE": 9,
         "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21}
MANUAL = MODES["MANUAL"]
SIMULATED_MODES = frozenset({MANUAL})
AXIS_NAMES = ("X", "Y", "Z", "N")
#: The ESC streams SIM_ESC_REPORT 1 sends (and 0 and 2 withhold).
ESC_STREAMS = frozenset({"ESC_INFO", "ESC_STATUS"})
#: The ESC streams SIM_ESC_REPORT 2 sends instead, as ArduPilot does (ardupilotmega dialect): four ESCs
#: (motors by ESC index, the vehicle file's [thrusters]) per message.
ESC_TELEMETRY_STREAMS = ("ESC_TELEMETRY_1_TO_4", "ESC_TELEMETRY_5_TO_8", "ESC_TELEMETRY_9_TO_12")
#: SIM_ESC_REPORT's values: 0 nothing (a stock vehicle's PWM ESCs), 1 ESC_INFO / ESC_STATUS (the
#: bundled SITL's own), 2 ESC_TELEMETRY_* (ArduPilot's, with ESCs that have telemetry).
ESC_REPORT_NONE, ESC_REPORT_INFO, ESC_REPORT_TELEMETRY = 0, 1, 2
#: The SITL's rpm model for ESC_TELEMETRY: rpm = ESC_RPM_FULL * sqrt(|o|) for a motor's output o
#: (thrust grows with rpm squared; the output is the applied thrust over full scale, so a failed
#: thruster reads 0 rpm).
ESC_RPM_FULL = 3500.0
#: SIM_THR_<axis>_FAIL codes: 0 none, then the fault kinds.
FAULT_CODES = {0: None, 1: "failed", 2: "stuck", 3: "weakened"}

#: Default stream rates on the vehicle's clock [Hz] (0 = off), in the order they go out at one instant;
#: the state messages go last so a sample is complete when its ODOMETRY / LOCAL_POSITION_NED arrives.
DEFAULT_RATES = {
    "SYS_STATUS": 1.0,
    "ESC_INFO": 1.0,
    "ESC_STATUS": 0.0,
    "ESC_TELEMETRY_1_TO_4": 1.0,
    "ESC_TELEMETRY_5_TO_8": 1.0,
    "ESC_TELEMETRY_9_TO_12": 1.0,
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
    "ESC_TELEMETRY_1_TO_4": mav.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4,
    "ESC_TELEMETRY_5_TO_8": mav.MAVLINK_MSG_ID_ESC_TELEMETRY_5_TO_8,
    "ESC_TELEMETRY_9_TO_12": mav.MAVLINK_MSG_ID_ESC_TELEMETRY_9_TO_12,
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
    #: SIM_ESC_REPORT: 1 (or True) ESC_INFO / ESC_STATUS; 0 (False) withheld, as a stock vehicle's PWM ESCs
    #: report nothing (the companion then finds faults from the response, core/faults.py); 2
    #: ESC_TELEMETRY_* instead, as ArduPilot sends them (ESC_REPORT_*).
    esc_reports: int = ESC_REPORT_INFO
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
