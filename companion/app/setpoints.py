"""GUIDED setpoints: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT decoded and checked against the
envelope (:func:`decode_setpoint`), never clamped: a setpoint that cannot be flown is refused with why."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.plan import (
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_LOCAL_NED,
    Origin,
    PlanLimits,
    check_point,
    geodetic_to_ned,
)

# POSITION_TARGET_TYPEMASK bits
POS_IGNORE = 0b111
VEL_IGNORE = 0b111 << 3
ACC_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11
LOCAL_OFFSET_NED = 7


@dataclass
class Setpoint:
    """A decoded SET_POSITION_TARGET_*: a position alone, or position + velocity (+ acceleration)."""

    p: np.ndarray
    v: np.ndarray | None
    a: np.ndarray | None
    rx_time: float


class SetpointError(ValueError):
    pass


def decode_setpoint(msg, origin: Origin | None, position: np.ndarray | None, limits: PlanLimits,
                    speed_limits: np.ndarray, rx_time: float) -> Setpoint:
    """Check and convert a SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT; SetpointError says why not."""
    mask = int(msg.type_mask)
    if mask & FORCE_SET:
        raise SetpointError("force setpoints are not supported")
    pos_bits, vel_bits, acc_bits = mask & POS_IGNORE, mask & VEL_IGNORE, mask & ACC_IGNORE
    if pos_bits == POS_IGNORE:
        raise SetpointError("velocity-only setpoints are not supported: send a position")
    if pos_bits or vel_bits not in (0, VEL_IGNORE) or acc_bits not in (0, ACC_IGNORE):
        raise SetpointError(f"type_mask {mask:#x}: x, y, z (and vx, vy, vz; afx, afy, afz) go together")
    if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
        frame = int(msg.coordinate_frame)
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        if frame == LOCAL_OFFSET_NED:
            if position is None:
                raise SetpointError("an offset setpoint needs the vehicle's position")
            p = p + position
        elif frame != MAV_FRAME_LOCAL_NED:
            raise SetpointError(f"frame {frame} not supported: LOCAL_NED (1) or LOCAL_OFFSET_NED (7)")
    else:
        frame = int(msg.coordinate_frame)
        if frame not in (MAV_FRAME_GLOBAL_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            raise SetpointError(f"frame {frame} not supported: GLOBAL_INT (5) or GLOBAL_RELATIVE_ALT_INT (6)")
        if origin is None:
            raise SetpointError("no GPS_GLOBAL_ORIGIN from the vehicle: send local setpoints")
        alt = float(msg.alt) + (0.0 if frame == MAV_FRAME_GLOBAL_INT else origin.alt_m)
        p = np.array(geodetic_to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt, origin), dtype=float)
    why = check_point(tuple(p), limits)
    if why is not None:
        raise SetpointError(f"outside the envelope: {why} (position {np.round(p, 2).tolist()})")
    v = a = None
    if vel_bits == 0:
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        f = limits.speed_fraction
        if not np.all(np.isfinite(v)):
            raise SetpointError("velocity not finite")
        if math.hypot(v[0], v[1]) > f * speed_limits[0] or abs(v[2]) > f * speed_limits[2]:
            raise SetpointError(f"velocity {np.round(v, 2).tolist()} beyond {f:g} of the speed limits "
                                f"(u {speed_limits[0]:g}, w {speed_limits[2]:g} m/s)")
    if acc_bits == 0 and v is not None:
        a = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        if not np.all(np.isfinite(a)):
            raise SetpointError("acceleration not finite")
    return Setpoint(p, v, a, rx_time)


