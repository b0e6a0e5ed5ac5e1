"""Reference trajectories of the mission phases (paper §2.2.2, §4.3).

A reference state is x_d = (x_d, y_d, z_d, psi_d, u_d, v_d, w_d, r_d): the heading follows the path
tangent, psi_d = atan2(y_d', x_d') unwrapped (the paper's atan(y_d / x_d) is a misprint for it), the
body-frame velocities are J_1(psi_d)^T p_d' and r_d = psi_d'.

References: :class:`TrajectoryReference` (analytic expressions of time), :class:`SetpointReference`
(the virtual reference to a target), :class:`PathReference` (a C1 path through mission items with a
limited speed profile, built from the vehicle's position at phase begin) and :class:`TrajectoryStream`
(live position/velocity setpoints). Each has ``states(tau, psi_branch) -> (n, 8)``.

Modules: base (the protocol, the state's assembly), profiles (speed ramps, yaw trapezoids), trajectory,
setpoint (and the brake past the last phase), path_spec (points, orbits, PathSpec), path (PathReference),
stream (live setpoints). Every name is importable from here.
"""

from companion.core.references.base import (
    MIN_HEADING_SPEED,
    Reference,
    body_reference,
    move_to_branch,
    world_velocity,
)
from companion.core.references.path import ORBIT_BLEND_RAD, TABLE_STEP_M, YAW_WINDOW_M, PathReference
from companion.core.references.path_spec import PathElement, PathOrbit, PathPoint, PathSpec
from companion.core.references.profiles import SmoothProfile
from companion.core.references.setpoint import (
    BRAKE_ACCEL,
    SETPOINT_BLEND_S,
    SETPOINT_YAW_ACCEL,
    SETPOINT_YAW_RATE,
    TURN_FIRST_RAD,
    BrakeReference,
    SetpointReference,
    SetpointSpec,
)
from companion.core.references.stream import StreamSpec, TrajectoryStream
from companion.core.references.trajectory import TrajectoryReference, TrajectorySpec

__all__ = [
    "BRAKE_ACCEL", "MIN_HEADING_SPEED", "ORBIT_BLEND_RAD", "SETPOINT_BLEND_S", "SETPOINT_YAW_ACCEL",
    "SETPOINT_YAW_RATE", "TABLE_STEP_M", "TURN_FIRST_RAD", "YAW_WINDOW_M",
    "BrakeReference", "PathElement", "PathOrbit", "PathPoint", "PathReference", "PathSpec", "Reference",
    "SetpointReference", "SetpointSpec", "SmoothProfile", "StreamSpec", "TrajectoryReference",
    "TrajectorySpec", "TrajectoryStream", "body_reference", "move_to_branch", "world_velocity",
]
