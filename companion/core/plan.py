"""MAVLink mission items -> a :class:`~companion.core.mission.Mission` the vehicle can fly.

The link layer decodes MISSION_ITEM_INT into :class:`MissionItem` and calls :func:`check_item` per item
(to answer MISSION_ACK with the right MAV_MISSION_RESULT) and :func:`compile_items` for the whole list.
No I/O and no pymavlink here: the MAVLink numbers come from :mod:`companion.protocol.enums`.

Conventions:

- **Home.** ArduPilot's convention: item 0 is home and is not flown. :func:`compile_items` flies items
  ``first`` .. n-1 (``first`` from MISSION_SET_CURRENT); a DO_CHANGE_SPEED before ``first`` still sets
  the speed. Items must be seq 0 .. n-1 in order (else MAV_MISSION_INVALID_SEQUENCE). Item 0 is not
  checked; it is used as the nominal start of the up-front feasibility check when it is a valid point.
- **Frames.** MAV_FRAME_LOCAL_NED: x, y, z = north, east, down [m]. MAV_FRAME_GLOBAL(_INT): lat, lon
  [deg], alt AMSL [m, up], z = -(alt - origin.alt). MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT): alt relative to
  the origin, z = -alt. Global frames need the vehicle's GPS_GLOBAL_ORIGIN (else MAV_MISSION_DENIED);
  flat earth about it with the WGS84 equatorial radius. Other frames: MAV_MISSION_UNSUPPORTED_FRAME.
- **Commands.** NAV_WAYPOINT (param1 hold [s] >= 0, param2 acceptance radius [m] >= 0, 0 = default;
  param3/4 ignored), NAV_LOITER_TURNS (param1 turns > 0, param3 radius [m], its sign the direction:
  positive clockwise seen from above, i.e. psi increasing; centre = the item's position), NAV_LOITER_TIME
  (hold param1 [s] at the point), DO_CHANGE_SPEED (param2 speed [m/s], -1 = no change, else in
  (0, speed_fraction * u_max]; -2 = back to the mission's default speed; NaN = no change; param1 speed
  type 0 or 1 (or NaN), climb/descent speeds refused). NaN where MAVLink says "unset/default" (a
  waypoint's yaw, param3/param4 of the DO item) is accepted and kept. Anything else:
  MAV_MISSION_UNSUPPORTED. NaN / inf in a used field:
  MAV_MISSION_INVALID_PARAMn (x, y, z: PARAM5_X, PARAM6_Y, PARAM7); a point outside the depth range:
  PARAM7, beyond ``max_range_m`` from the origin: PARAM5_X (an orbit reaching beyond it: PARAM3).
- **Phases.** A phase is a C1 path (:class:`~companion.core.references.PathSpec`) from where the vehicle
  is when it begins, through pass-through waypoints (hold 0) and loiter orbits, to a stop: a waypoint
  with a hold, a LOITER_TIME, or the last navigation item. It starts and ends at rest; each piece cruises
  at the speed in force for it (a DO_CHANGE_SPEED applies from the previous navigation item on). At the
  stop the phase holds the point (set-point kind) and completes ``hold`` seconds after the vehicle came
  within the acceptance radius; it fails when that did not happen ``timeout_s`` after the path ended.
- **Orbits.** |param3| radius for param1 turns about the item's position; the depth goes from the item's
  depth to the next navigation item's (constant for the last one), linear over the turns with short
  level blends at both ends. Entered and left along tangent lines (after the turns, the orbit goes on
  at the final depth to the point whose tangent leads to the next point).
- **Limits.** Speeds within ``speed_fraction`` of Table 1 (horizontal <= f u_max, vertical <= f w_max,
  yaw rate <= f r_max, and u r <= thrust_fraction tau_Y / m_x, the centripetal sway force), path
  acceleration ``accel``. :func:`compile_items` builds every phase from a nominal start (the previous
  stop; for the first phase item 0 when valid, else (0, 0, min_depth)) and refuses (MAV_MISSION_INVALID)
  a mission whose feed-forward thrust (inverse dynamics along the reference sampled every 0.25 s) exceeds
  ``thrust_fraction`` of a thrust limit on any axis, or whose curve leaves the depth range (PARAM7).
- **Items reached.** Each item 1..n-1 flown gets one "reached" event of the mission runner: a
  pass-through waypoint when the reference passes it, an orbit when its turns are done, a stop when it is
  done: the vehicle came within its acceptance radius and held there for its hold time (as ArduPilot
  sends MISSION_ITEM_REACHED), a DO_CHANGE_SPEED where it takes effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.core.dynamics import Dynamics
from companion.core.mission import Mission
from companion.core.references import PathElement, PathOrbit, PathPoint, PathReference, PathSpec
from companion.core.vehicle import VehicleParams
from companion.protocol.enums import GLOBAL_FRAMES, RELATIVE_ALT_FRAMES, MavCmd, MavFrame, MavMissionResult
from companion.protocol.geodesy import EARTH_RADIUS_M, Origin, geodetic_to_ned, ned_to_geodetic  # noqa: F401 (re-export)

# The MAVLink numbers (companion.protocol.enums), under the names this module has always exported.
MAV_FRAME_GLOBAL = MavFrame.GLOBAL
MAV_FRAME_LOCAL_NED = MavFrame.LOCAL_NED
MAV_FRAME_GLOBAL_RELATIVE_ALT = MavFrame.GLOBAL_RELATIVE_ALT
MAV_FRAME_GLOBAL_INT = MavFrame.GLOBAL_INT
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = MavFrame.GLOBAL_RELATIVE_ALT_INT
MAV_CMD_NAV_WAYPOINT = MavCmd.NAV_WAYPOINT
MAV_CMD_NAV_LOITER_TURNS = MavCmd.NAV_LOITER_TURNS
MAV_CMD_NAV_LOITER_TIME = MavCmd.NAV_LOITER_TIME
MAV_CMD_DO_CHANGE_SPEED = MavCmd.DO_CHANGE_SPEED
MAV_MISSION_ACCEPTED = MavMissionResult.ACCEPTED
MAV_MISSION_ERROR = MavMissionResult.ERROR
MAV_MISSION_UNSUPPORTED_FRAME = MavMissionResult.UNSUPPORTED_FRAME
MAV_MISSION_UNSUPPORTED = MavMissionResult.UNSUPPORTED
MAV_MISSION_NO_SPACE = MavMissionResult.NO_SPACE
MAV_MISSION_INVALID = MavMissionResult.INVALID
MAV_MISSION_INVALID_PARAM1 = MavMissionResult.INVALID_PARAM1
MAV_MISSION_INVALID_PARAM2 = MavMissionResult.INVALID_PARAM2
MAV_MISSION_INVALID_PARAM3 = MavMissionResult.INVALID_PARAM3
MAV_MISSION_INVALID_PARAM4 = MavMissionResult.INVALID_PARAM4
MAV_MISSION_INVALID_PARAM5_X = MavMissionResult.INVALID_PARAM5_X
MAV_MISSION_INVALID_PARAM6_Y = MavMissionResult.INVALID_PARAM6_Y
MAV_MISSION_INVALID_PARAM7 = MavMissionResult.INVALID_PARAM7
MAV_MISSION_INVALID_SEQUENCE = MavMissionResult.INVALID_SEQUENCE
MAV_MISSION_DENIED = MavMissionResult.DENIED

#: DO_CHANGE_SPEED param1 (SPEED_TYPE): airspeed (through the water) and ground speed set the cruise.
SPEED_TYPES_HORIZONTAL = (0.0, 1.0)
#: DO_CHANGE_SPEED param2: -1 no change, -2 back to the default (NaN, "unset", is no change too).
SPEED_NO_CHANGE = -1.0
SPEED_DEFAULT = -2.0
SPEED_UNCHANGED = (SPEED_NO_CHANGE, SPEED_DEFAULT)
NAV_COMMANDS = (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_TIME)
SUPPORTED_COMMANDS = (*NAV_COMMANDS, MAV_CMD_DO_CHANGE_SPEED)
RELATIVE_FRAMES = RELATIVE_ALT_FRAMES
SUPPORTED_FRAMES = (MAV_FRAME_LOCAL_NED, *GLOBAL_FRAMES, *RELATIVE_FRAMES)
#: The mission commands by name, as refusals name them (``item 3 (NAV_LOITER_TURNS): ...``).
COMMAND_NAMES = {command: command.name for command in SUPPORTED_COMMANDS}
RESULT_NAMES = {result: result.name for result in MavMissionResult}
#: The feed-forward check samples the reference this often [s].
CHECK_STEP_S = 0.25
#: The longest orbit one NAV_LOITER_TURNS may ask for [m] (10 h at 0.5 m/s); its reference is tabulated.
MAX_ORBIT_M = 20_000.0
_AXES = (("surge force", "N"), ("sway force", "N"), ("heave force", "N"), ("yaw moment", "N m"))


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT, decoded by the link layer (x, y in degrees for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float


@dataclass(frozen=True)
class PlanLimits:
    """What an uploaded mission may ask for, and how it is flown (from config)."""

    speed: float = 0.5            # default path speed [m/s] until a DO_CHANGE_SPEED
    accel: float = 0.05           # path acceleration/deceleration [m/s^2] (the paper's virtual reference)
    acceptance_m: float = 0.5     # default acceptance radius when a waypoint's param2 is 0 [m]
    min_depth_m: float = 0.0      # z (NED, down) must be within [min_depth_m, max_depth_m]
    max_depth_m: float = 100.0
    max_range_m: float = 5000.0   # horizontal distance from the origin beyond which an item is absurd
    speed_fraction: float = 0.8   # the reference's speeds stay within this fraction of Table 1's limits
    thrust_fraction: float = 0.8  # and its feed-forward thrust within this fraction of the thrust limits
    timeout_s: float = 600.0      # a phase fails this long after its reference has ended

    def __post_init__(self) -> None:
        for name in ("speed", "accel", "acceptance_m", "max_range_m", "timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and not math.isnan(value)):
                raise ValueError(f"plan limit {name} must be > 0, got {value!r}")
        for name in ("speed_fraction", "thrust_fraction"):
            value = getattr(self, name)
            if not 0 < value <= 1:
                raise ValueError(f"plan limit {name} must be in (0, 1], got {value!r}")
        if not (math.isfinite(self.min_depth_m) and math.isfinite(self.max_depth_m)
                and self.min_depth_m < self.max_depth_m):
            raise ValueError(f"plan limits need min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")


class PlanError(ValueError):
    """A mission item the vehicle will not fly: ``result`` is the MAV_MISSION_RESULT to answer.

    ``str()`` names the item, e.g. ``item 3 (NAV_LOITER_TURNS): radius 0``.
    """

    def __init__(self, seq: int, result: int, message: str, command: int | None = None) -> None:
        self.seq = seq
        self.result = result
        self.message = message
        self.command = command
        what = f" ({command_name(command)})" if command is not None else ""
        super().__init__(f"item {seq}{what}: {message}")

    def __reduce__(self):
        return (type(self), (self.seq, self.result, self.message, self.command))


def command_name(command: int) -> str:
    return COMMAND_NAMES.get(command, f"command {command}")


# ----- coordinates -------------------------------------------------------------------------------
def item_position(item: MissionItem, origin: Origin | None) -> tuple[float, float, float]:
    """The item's (x, y, z) NED [m]; raises :class:`PlanError` for an unusable frame."""
    if item.frame == MAV_FRAME_LOCAL_NED:
        return float(item.x), float(item.y), float(item.z)
    if item.frame not in SUPPORTED_FRAMES:
        raise PlanError(item.seq, MAV_MISSION_UNSUPPORTED_FRAME,
                        f"frame {item.frame} is not supported (LOCAL_NED, GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT))",
                        item.command)
    if origin is None:
        raise PlanError(item.seq, MAV_MISSION_DENIED, "no GPS_GLOBAL_ORIGIN from the vehicle", item.command)
    if item.frame in GLOBAL_FRAMES:
        return geodetic_to_ned(item.x, item.y, item.z, origin)
    n, e, _ = geodetic_to_ned(item.x, item.y, origin.alt_m, origin)
    return n, e, -float(item.z)


def _point_problem(p: Sequence[float], limits: PlanLimits) -> tuple[int, str] | None:
    codes = (MAV_MISSION_INVALID_PARAM5_X, MAV_MISSION_INVALID_PARAM6_Y, MAV_MISSION_INVALID_PARAM7)
    for value, code, axis in zip(p, codes, ("x", "y", "z")):
        if not math.isfinite(value):
            return code, f"{axis} is not finite ({value})"
    n, e, d = (float(v) for v in p)
    if d < limits.min_depth_m:
        return MAV_MISSION_INVALID_PARAM7, f"depth {d:.2f} m is above min_depth_m {limits.min_depth_m:g} m"
    if d > limits.max_depth_m:
        return MAV_MISSION_INVALID_PARAM7, f"depth {d:.2f} m is below max_depth_m {limits.max_depth_m:g} m"
    dist = math.hypot(n, e)
    if dist > limits.max_range_m:
        return (MAV_MISSION_INVALID_PARAM5_X,
                f"{dist:.0f} m from the origin, beyond max_range_m {limits.max_range_m:g} m")
    return None


def check_point(p: Sequence[float], limits: PlanLimits) -> str | None:
    """None if the NED point (n, e, d) is finite, within the depth range and ``max_range_m``; else why."""
    problem = _point_problem(p, limits)
    return None if problem is None else problem[1]


# ----- items -------------------------------------------------------------------------------------
def check_item(item: MissionItem, limits: PlanLimits, params: VehicleParams, origin: Origin | None) -> None:
    """Raise :class:`PlanError` (with the MAV_MISSION_RESULT) if the item cannot be flown."""
    seq, cmd = item.seq, item.command

    def fail(result: int, message: str):
        raise PlanError(seq, result, message, cmd)

    if cmd == MAV_CMD_DO_CHANGE_SPEED:
        kind = item.param1
        if not (math.isnan(kind) or kind in SPEED_TYPES_HORIZONTAL):
            fail(MAV_MISSION_INVALID_PARAM1, f"speed type {kind!r}: only 0 (airspeed: through water) or 1 "
                                             f"(ground speed); climb/descent speeds are not supported")
        speed = item.param2
        if speed in SPEED_UNCHANGED or math.isnan(speed):
            return
        if not math.isfinite(speed):
            fail(MAV_MISSION_INVALID_PARAM2, f"speed is not finite ({speed})")
        top = limits.speed_fraction * params.speed_limits[0]
        if not 0 < speed <= top:
            fail(MAV_MISSION_INVALID_PARAM2,
                 f"speed {speed:g} m/s outside (0, {top:g}] m/s ({limits.speed_fraction:g} of u_max)")
        return
    if cmd not in NAV_COMMANDS:
        names = ", ".join(COMMAND_NAMES[c] for c in SUPPORTED_COMMANDS)
        fail(MAV_MISSION_UNSUPPORTED, f"command {cmd} is not supported (supported: {names})")
    # Frame (and origin) before the values: a global frame without an origin is refused as such.
    if item.frame not in SUPPORTED_FRAMES:
        fail(MAV_MISSION_UNSUPPORTED_FRAME,
             f"frame {item.frame} is not supported (LOCAL_NED, GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT))")
    if item.frame != MAV_FRAME_LOCAL_NED and origin is None:
        fail(MAV_MISSION_DENIED, "no GPS_GLOBAL_ORIGIN from the vehicle")
    p1, p2, p3 = item.param1, item.param2, item.param3
    if cmd in (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TIME):
        if not math.isfinite(p1):
            fail(MAV_MISSION_INVALID_PARAM1, f"hold time is not finite ({p1})")
        if p1 < 0:
            fail(MAV_MISSION_INVALID_PARAM1, f"hold time {p1:g} s < 0")
    if cmd == MAV_CMD_NAV_WAYPOINT:
        if not math.isfinite(p2):
            fail(MAV_MISSION_INVALID_PARAM2, f"acceptance radius is not finite ({p2})")
        if p2 < 0:
            fail(MAV_MISSION_INVALID_PARAM2, f"acceptance radius {p2:g} m < 0")
    if cmd == MAV_CMD_NAV_LOITER_TURNS:
        if not math.isfinite(p1):
            fail(MAV_MISSION_INVALID_PARAM1, f"turns is not finite ({p1})")
        if p1 <= 0:
            fail(MAV_MISSION_INVALID_PARAM1, f"turns {p1:g} <= 0")
        if not math.isfinite(p3):
            fail(MAV_MISSION_INVALID_PARAM3, f"radius is not finite ({p3})")
        if p3 == 0:
            fail(MAV_MISSION_INVALID_PARAM3, "radius 0")
        length = 2.0 * math.pi * abs(p3) * p1
        if length > MAX_ORBIT_M:  # its reference would be built in memory: bound it
            fail(MAV_MISSION_INVALID_PARAM1, f"{p1:g} turns of {abs(p3):g} m: {length / 1e3:.0f} km of orbit, "
                                             f"more than {MAX_ORBIT_M / 1e3:g} km")
    codes = (MAV_MISSION_INVALID_PARAM5_X, MAV_MISSION_INVALID_PARAM6_Y, MAV_MISSION_INVALID_PARAM7)
    for value, code, axis in zip((item.x, item.y, item.z), codes, ("x", "y", "z")):
        if not math.isfinite(value):
            fail(code, f"{axis} is not finite ({value})")
    if item.frame != MAV_FRAME_LOCAL_NED:
        if abs(item.x) > 90:
            fail(MAV_MISSION_INVALID_PARAM5_X, f"latitude {item.x:g} deg outside [-90, 90]")
        if abs(item.y) > 180:
            fail(MAV_MISSION_INVALID_PARAM6_Y, f"longitude {item.y:g} deg outside [-180, 180]")
    p = item_position(item, origin)
    problem = _point_problem(p, limits)
    if problem is not None:
        fail(*problem)
    if cmd == MAV_CMD_NAV_LOITER_TURNS:
        reach = math.hypot(p[0], p[1]) + abs(p3)
        if reach > limits.max_range_m:
            fail(MAV_MISSION_INVALID_PARAM3,
                 f"the orbit (radius {abs(p3):g} m) reaches {reach:.0f} m from the origin, "
                 f"beyond max_range_m {limits.max_range_m:g} m")


def _new_speed(item: MissionItem, speed: float, limits: PlanLimits) -> float:
    """The cruise speed after a (checked) DO_CHANGE_SPEED: -1 or NaN unchanged, -2 the default."""
    v = item.param2
    if math.isnan(v) or v == SPEED_NO_CHANGE:
        return speed
    if v == SPEED_DEFAULT:
        return float(limits.speed)
    return float(v)


def _home_position(home: MissionItem, limits: PlanLimits, origin: Origin | None) -> tuple[float, float, float] | None:
    try:
        p = item_position(home, origin)
    except PlanError:
        return None
    return p if _point_problem(p, limits) is None else None


def compile_items(items: Sequence[MissionItem], params: VehicleParams, limits: PlanLimits,
                  origin: Origin | None, name: str = "uploaded", first: int = 1) -> Mission:
    """The mission of items ``first`` .. n-1 (item 0 is home): one path phase per stop.

    Raises :class:`PlanError` for the first item that cannot be flown, or for the item responsible when
    the reference from a nominal start would need more than ``thrust_fraction`` of a thrust limit.
    """
    items = list(items)
    if not items:
        raise PlanError(0, MAV_MISSION_INVALID, "the mission is empty (item 0 is home)")
    for i, item in enumerate(items):
        if item.seq != i:
            raise PlanError(item.seq, MAV_MISSION_INVALID_SEQUENCE, f"at position {i} of the list, expected seq {i}",
                            item.command)
    n = len(items)
    if n < 2:
        raise PlanError(0, MAV_MISSION_INVALID, "nothing to fly after home (item 0)")
    if not 1 <= first < n:
        raise PlanError(first, MAV_MISSION_INVALID_SEQUENCE, f"the first item to fly must be in 1..{n - 1}")
    for item in items[1:]:
        check_item(item, limits, params, origin)
    by_seq = {item.seq: item for item in items}
    speed = float(limits.speed)
    for item in items[1:first]:
        if item.command == MAV_CMD_DO_CHANGE_SPEED:
            speed = _new_speed(item, speed, limits)
    flown = items[first:]
    nav = [item for item in flown if item.command in NAV_COMMANDS]
    if not nav:
        raise PlanError(first, MAV_MISSION_INVALID, f"no navigation item from item {first} on")
    positions = {item.seq: item_position(item, origin) for item in nav}
    next_depth = {a.seq: positions[b.seq][2] for a, b in zip(nav[:-1], nav[1:])}

    # Group into phases: [elements (mutable), start items, tolerance, hold].
    phases: list[tuple[list[dict], list[int], float, float]] = []
    current: list[dict] = []
    pending: list[int] = []
    for item in flown:
        if item.command == MAV_CMD_DO_CHANGE_SPEED:
            speed = _new_speed(item, speed, limits)
            (current[-1]["also"] if current else pending).append(item.seq)
            continue
        pos = positions[item.seq]
        if item.command == MAV_CMD_NAV_LOITER_TURNS:
            current.append({"kind": "orbit", "seq": item.seq, "centre": pos, "radius": abs(item.param3),
                            "turns": float(item.param1), "direction": 1 if item.param3 > 0 else -1,
                            "z_end": next_depth.get(item.seq, pos[2]), "speed": speed, "also": []})
        else:
            current.append({"kind": "point", "seq": item.seq, "position": pos, "speed": speed, "also": []})
        last = item is nav[-1]
        hold = float(item.param1) if item.command in (MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TIME) else 0.0
        if last or hold > 0 or item.command == MAV_CMD_NAV_LOITER_TIME:
            radius = item.param2 if item.command == MAV_CMD_NAV_WAYPOINT and item.param2 > 0 else limits.acceptance_m
            phases.append((current, pending, float(radius), hold))
            current, pending = [], []
    if pending:  # speed changes after the last navigation item: reported with it
        phases[-1][0][-1]["also"].extend(pending)

    fraction = limits.speed_fraction
    u_max, _, w_max, r_max = params.speed_limits
    max_speed = (fraction * u_max, fraction * w_max, fraction * r_max)
    max_turn = 0.98 * limits.thrust_fraction * params.thrust_limits[1] / params.mass[0]
    specs: list[PathSpec] = []
    for elements, start_items, radius, hold in phases:
        frozen: list[PathElement] = []
        for el in elements:
            if el["kind"] == "orbit":
                frozen.append(PathOrbit(el["seq"], el["centre"], el["radius"], el["turns"], el["direction"],
                                        el["z_end"], el["speed"], tuple(el["also"])))
            else:
                frozen.append(PathPoint(el["seq"], el["position"], el["speed"], tuple(el["also"])))
        specs.append(PathSpec(f"to item {frozen[-1].seq}", tuple(frozen), limits.accel, max_speed, max_turn,
                              tolerance=radius, hold_s=hold, timeout_s=limits.timeout_s,
                              start_items=tuple(start_items)))

    # Nominal start: the last navigation item before ``first``, else home when valid, else the origin.
    before = [item for item in items[1:first] if item.command in NAV_COMMANDS]
    start = item_position(before[-1], origin) if before else _home_position(items[0], limits, origin)
    if start is None:
        start = (0.0, 0.0, limits.min_depth_m)
    dyn = Dynamics(params)
    position = np.asarray(start, dtype=float)
    for spec in specs:
        ref = PathReference(spec, position, 0.0)
        check_reference(ref, dyn, params, limits, by_seq)
        position = ref.end
    return Mission(name, tuple(specs), tuple(float(v) for v in start), 0.0, 0.0)  # type: ignore[arg-type]


def check_reference(ref: PathReference, dyn: Dynamics, params: VehicleParams, limits: PlanLimits,
                    by_seq: dict[int, MissionItem] | None = None) -> None:
    """Refuse a path whose feed-forward thrust exceeds ``thrust_fraction`` or whose curve leaves the depth range."""
    spec = ref.spec
    by_seq = by_seq or {}

    def refuse(seq: int, result: int, message: str):
        item = by_seq.get(seq)
        raise PlanError(seq, result, message, item.command if item is not None else None)

    # Depth along the curve (the start may be anywhere: only the curve after it is checked).
    nodes = ref.nodes
    z = nodes[:, 2]
    tol = 0.01
    bad = ((z < limits.min_depth_m - tol) | (z > limits.max_depth_m + tol)) & (
        np.linalg.norm(nodes - ref.start, axis=1) > tol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        seq = spec.elements[int(ref.node_elements[i])].seq
        refuse(seq, MAV_MISSION_INVALID_PARAM7,
               f"the path to it reaches depth {z[i]:.2f} m, outside [{limits.min_depth_m:g}, "
               f"{limits.max_depth_m:g}] m between the points")
    tau = np.arange(0.0, ref.duration_s + CHECK_STEP_S, CHECK_STEP_S)
    if len(tau) < 3:
        return
    states = ref.states(tau, 0.0)
    accel = np.gradient(states[:, 4:8], tau, axis=0)
    ratio = np.abs(dyn.inverse(states, accel)) / params.thrust_limit_array
    worst = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    if ratio[worst] > limits.thrust_fraction:
        i, axis = int(worst[0]), int(worst[1])
        seq = spec.elements[int(ref.element_at(tau[i])[0])].seq
        what, unit = _AXES[axis]
        value = ratio[worst] * params.thrust_limits[axis]
        refuse(seq, MAV_MISSION_INVALID,
               f"the reference needs a feed-forward {what} of {value:.1f} {unit} at t = {tau[i]:.1f} s of "
               f"'{spec.name}', more than {limits.thrust_fraction:g} of the {params.thrust_limits[axis]:g} {unit} "
               f"limit (lower the speed or widen the turn)")
