"""What a path phase is made of: points, orbits and the :class:`PathSpec` through them (the plan's
output, :mod:`companion.core.plan`); its reference is :class:`companion.core.references.path.PathReference`."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PathPoint:
    """A point of a :class:`PathSpec`: passed through, or stopped at when it is the last element.

    Attributes:
        seq: the mission item it comes from.
        position: (x, y, z) NED [m].
        speed: the path speed in force on the way to it [m/s].
        also: non-navigation items (speed changes) after it, reported reached where they take effect.
    """

    seq: int
    position: tuple[float, float, float]
    speed: float
    also: tuple[int, ...] = ()


@dataclass(frozen=True)
class PathOrbit:
    """An orbit of a :class:`PathSpec` (MAV_CMD_NAV_LOITER_TURNS).

    Attributes:
        centre: (x, y, z) NED [m]; z is the depth where the orbit begins.
        radius: [m], > 0.
        turns: number of turns, > 0 (fractional allowed).
        direction: +1 clockwise seen from above (psi increasing, NED), -1 counter-clockwise.
        z_end: depth at the end of the turns [m]; the depth changes linearly over the turns, blended
            to level over the first and last ``ORBIT_BLEND_RAD`` so that entry and exit are C1.
        speed: the path speed in force on the way to it and around it [m/s].
    """

    seq: int
    centre: tuple[float, float, float]
    radius: float
    turns: float
    direction: int
    z_end: float
    speed: float
    also: tuple[int, ...] = ()


PathElement = PathPoint | PathOrbit


@dataclass(frozen=True)
class PathSpec:
    """A C1 path from the vehicle's position at phase begin through ``elements`` to a stop.

    The reference (:class:`PathReference`) starts and ends at rest. After it has ended the phase holds
    its end point ("setpoint" kind): the last element is reached when the vehicle is within
    ``tolerance`` of it, the phase completes ``hold_s`` later and fails when it is not reached
    ``timeout_s`` after the reference ended.

    Attributes:
        accel: path acceleration and deceleration [m/s^2].
        max_speed: (horizontal speed [m/s], |vertical speed| [m/s], |yaw rate| [rad/s]) of the reference.
        max_turn: bound on u_d r_d and on the normal acceleration v^2 k of the path [m/s^2] (the
            centripetal sway force m_x u r of the feed-forward; the same bound in the vertical plane).
        max_yaw_step: largest step of r_d where the curvature jumps (the joins are C1, not C2) [rad/s].
        yaw_accel: yaw acceleration of a turn on the spot at a corner [rad/s^2].
        start_items: non-navigation items reported reached when the phase starts.
    """

    name: str
    elements: tuple[PathElement, ...]
    accel: float
    max_speed: tuple[float, float, float]
    max_turn: float = math.inf
    max_yaw_step: float = 0.15
    yaw_accel: float = 0.2
    tolerance: float = 0.5
    hold_s: float = 0.0
    timeout_s: float = 600.0
    start_items: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.elements:
            raise ValueError(f"path {self.name!r}: no elements")
        if not (self.accel > 0 and all(v > 0 for v in self.max_speed) and self.max_turn > 0
                and self.max_yaw_step > 0 and self.yaw_accel > 0 and self.tolerance > 0):
            raise ValueError(f"path {self.name!r}: accel, speed limits and tolerance must be > 0")
        if not (self.hold_s >= 0 and self.timeout_s > 0):
            raise ValueError(f"path {self.name!r}: hold_s must be >= 0 and timeout_s > 0")

    @property
    def item(self) -> int:
        """The stop's mission item."""
        return self.elements[-1].seq

    @property
    def items(self) -> tuple[int, ...]:
        """Every mission item of the phase, in the order they are reached."""
        out = list(self.start_items)
        for el in self.elements:
            out += [el.seq, *el.also]
        return tuple(out)

    @property
    def final_items(self) -> tuple[int, ...]:
        """The items reported when the vehicle is within tolerance of the stop."""
        return (self.elements[-1].seq, *self.elements[-1].also)
