"""The SITL vehicle's state streams as MAVLink messages: what each stream says, from the plant's state."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from companion.core.angles import wrap_pi
from companion.core.plan import Origin, ned_to_geodetic
from companion.core.vehicle import ThrusterTable
from companion.link import mavlink, thrust
from companion.link.mavlink import mav
from sitl.vehicle.options import ESC_RPM_FULL, ESC_TELEMETRY_STREAMS


def stream_message(name: str, enc, t_us: int, x: np.ndarray, origin: tuple[float, float, float],
                   applied: np.ndarray, full_scale: np.ndarray, failure_flags: Callable[[], list[int]],
                   esc_counter: int, motors: ThrusterTable | None = None) -> mavlink.Message | None:
    """The message of stream ``name`` at vehicle time ``t_us`` [us] for state ``x`` (8,); None for a name
    that is no stream (or an ESC_TELEMETRY group without motors). ``applied``: the thrust applied last;
    ``esc_counter``: ESC_INFO's counter (and ESC_TELEMETRY's count); ``motors``: the vehicle's motors
    (one per axis when None)."""
    t_ms = (t_us // 1000) & 0xFFFFFFFF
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
        msg = enc.odometry_encode(t_us, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD,
                                  float(x[0]), float(x[1]), float(x[2]), q, float(x[4]), float(x[5]), float(x[6]),
                                  0.0, 0.0, float(x[7]), nan21, nan21, 0, mav.MAV_ESTIMATOR_TYPE_MOCAP, 100)
    elif name == "GPS_GLOBAL_ORIGIN":
        lat, lon, alt = origin
        msg = enc.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)), t_us)
    elif name == "GLOBAL_POSITION_INT":
        lat, lon, alt = ned_to_geodetic(float(x[0]), float(x[1]), float(x[2]), Origin(*origin))
        c, s = math.cos(x[3]), math.sin(x[3])
        vn, ve = c * x[4] - s * x[5], s * x[4] + c * x[5]
        hdg = int(round(math.degrees(psi) * 100)) % 36000
        msg = enc.global_position_int_encode(t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                             int(round(alt * 1e3)), int(round(-x[2] * 1e3)),
                                             int(round(vn * 100)), int(round(ve * 100)), int(round(x[6] * 100)),
                                             hdg)
    elif name == "SYS_STATUS":
        sensors = mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        health = sensors if not any(failure_flags()) else mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
        health |= mav.MAV_SYS_STATUS_GEOFENCE  # no fence, so no breach (as ArduPilot reports it)
        msg = enc.sys_status_encode(sensors, sensors, health, 0, 16000, -1, -1, 0, 0, 0, 0, 0, 0)
    elif name == "SERVO_OUTPUT_RAW":
        n = thrust.normalise(applied, full_scale)
        pwm = [int(round(thrust.PWM_NEUTRAL + thrust.PWM_SPAN * v)) for v in n]
        msg = enc.servo_output_raw_encode(t_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)
    elif name == "ESC_INFO":
        flags = failure_flags()
        online = sum(1 << i for i in range(4) if flags[i] != mavlink.ESC_FAILURE_GENERIC)
        msg = mavlink.esc_info(t_us, flags, online, esc_counter)
    elif name in ESC_TELEMETRY_STREAMS:
        return esc_telemetry(enc, ESC_TELEMETRY_STREAMS.index(name), applied, full_scale, esc_counter,
                             motors if motors is not None else ThrusterTable.identity())
    elif name == "ESC_STATUS":
        n = thrust.normalise(applied, full_scale)
        msg = mavlink.esc_status(t_us, [int(3000 * v) for v in n])
    else:
        return None
    return msg


def motor_rpm(applied: np.ndarray, full_scale, motors: ThrusterTable) -> dict[int, int]:
    """ESC index -> rpm of each motor, signed by its output's direction (the SITL's rpm model,
    options.ESC_RPM_FULL): its output is the applied axis thrust over full scale through the motor's
    factors. The SITL's faults are per axis, so
    with one motor per axis a failed thruster reads 0 rpm; with a vectored table an axis fault shows in
    no motor's rpm."""
    n = thrust.normalise(applied, full_scale)
    out = motors.matrix @ np.asarray(n, dtype=float)
    return {e: int(math.copysign(round(ESC_RPM_FULL * math.sqrt(min(abs(float(o)), 1.0))), o))
            for e, o in zip(motors.esc, out, strict=True)}


def esc_telemetry(enc, group: int, applied: np.ndarray, full_scale, count: int,
                  motors: ThrusterTable) -> mavlink.Message | None:
    """ESC_TELEMETRY_<4 group + 1>_TO_<4 group + 4> as ArduPilot fills it: per ESC temperature [degC],
    voltage [cV], current [cA], total current [mAh], rpm (unsigned: no direction) and its packet count
    (wraps at 65535); the slot of an ESC the vehicle does not have is zeros. None where the group has no
    motor (ArduPilot sends only the groups with data)."""
    rpm = motor_rpm(applied, full_scale, motors)
    slots = range(4 * group, 4 * group + 4)
    if not any(e in rpm for e in slots):
        return None
    have = [e in rpm for e in slots]
    temperature = [25 if h else 0 for h in have]
    voltage = [1600 if h else 0 for h in have]  # 16 V
    current = [0] * 4
    rpms = [min(abs(rpm.get(e, 0)), 0xFFFF) for e in slots]
    counts = [(count & 0xFFFF) if h else 0 for h in have]
    encode = (enc.esc_telemetry_1_to_4_encode, enc.esc_telemetry_5_to_8_encode, enc.esc_telemetry_9_to_12_encode)
    return encode[group](temperature, voltage, current, current, rpms, counts)
