"""Reference trajectories of the mission phases (paper §2.2.2, §4.3).

A reference state is x_d = (x_d, y_d, z_d, psi_d, u_d, v_d, w_d, r_d): the heading follows the path
tangent, psi_d = atan2(y_d', x_d') unwrapped (the paper's atan(y_d / x_d) is a misprint for it), the
body-frame velocities are J_1(psi_d)^T p_d' and r_d = psi_d'.

References: :class:`TrajectoryReference` (analytic expressions of time), :class:`SetpointReference`
(the virtual reference to a target), :class:`PathReference` (a C1 path through mission items with a
limited speed profile, built from the vehicle's position at phase begin) and :class:`TrajectoryStream`
(live position/velocity setpoints). Each has ``states(tau, psi_branch) -> (n, 8)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from companion.core.expr import compile_expr

#: Below this horizontal speed [m/s] the tangent heading is undefined and the previous one is held.
MIN_HEADING_SPEED = 1e-4


class Reference(Protocol):
    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        """Reference states (n, 8) at phase-local times ``tau`` (n,), yaw near ``psi_branch``."""


def body_reference(p: np.ndarray, dp: np.ndarray, psi: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Stack positions, heading, body-frame velocities J1(psi)^T dp and yaw rate into (n, 8)."""
    c, s = np.cos(psi), np.sin(psi)
    out = np.empty((len(psi), 8))
    out[:, 0:3] = p
    out[:, 3] = psi
    out[:, 4] = c * dp[:, 0] + s * dp[:, 1]
    out[:, 5] = -s * dp[:, 0] + c * dp[:, 1]
    out[:, 6] = dp[:, 2]
    out[:, 7] = r
    return out


def move_to_branch(psi: np.ndarray, psi_branch: float) -> np.ndarray:
    """Unwrap a heading sequence and shift it by whole turns so its first value is nearest ``psi_branch``."""
    psi = np.asarray(psi, dtype=float)
    # np.unwrap changes nothing where no step exceeds pi (the usual case along a horizon): skip its
    # dozen array operations then. NaN fails the test and takes np.unwrap, as before.
    if psi.size > 1 and not float(np.abs(psi[1:] - psi[:-1]).max()) < math.pi:
        psi = np.unwrap(psi)
    # Python's round() is np.round's half-to-even on a float: the same whole number of turns.
    shift = 2.0 * math.pi * round((psi_branch - float(psi[0])) / (2.0 * math.pi))
    return psi + shift


def _full(a, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` as an array of ``shape`` (an expression that is a constant gives a number)."""
    if isinstance(a, np.ndarray) and a.shape == shape:
        return a
    return np.broadcast_to(a, shape)


@dataclass(frozen=True)
class TrajectorySpec:
    """Analytic p_d(t) of phase-local time t [s]; ``y`` may use ``x`` and ``z`` may use ``x``, ``y``."""

    name: str
    duration_s: float
    x: str
    y: str
    z: str


class TrajectoryReference:
    """Reference of an analytic trajectory phase, with derivatives by a 5-point stencil."""

    H = 1e-3  # stencil step [s]

    def __init__(self, spec: TrajectorySpec) -> None:
        self.spec = spec
        self._fx = compile_expr(spec.x, ("t",))
        self._fy = compile_expr(spec.y, ("t", "x"))
        self._fz = compile_expr(spec.z, ("t", "x", "y"))

    def positions(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.empty(t.shape + (3,))
        x = _full(self._fx({"t": t}), t.shape)
        y = _full(self._fy({"t": t, "x": x}), t.shape)
        out[..., 0] = x
        out[..., 1] = y
        out[..., 2] = self._fz({"t": t, "x": x, "y": y})  # a constant broadcasts
        return out

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """p, p' and p'' at times t, each (n, 3)."""
        t = np.asarray(t, dtype=float)
        h = self.H
        offsets = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) * h
        pts = self.positions(t[:, None] + offsets[None, :])  # (n, 5, 3)
        p = pts[:, 2]
        dp = (pts[:, 0] - 8 * pts[:, 1] + 8 * pts[:, 3] - pts[:, 4]) / (12 * h)
        ddp = (-pts[:, 0] + 16 * pts[:, 1] - 30 * pts[:, 2] + 16 * pts[:, 3] - pts[:, 4]) / (12 * h * h)
        return p, dp, ddp

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        p, dp, ddp = self.derivatives(np.atleast_1d(tau))
        speed2 = dp[:, 0] ** 2 + dp[:, 1] ** 2
        raw = np.arctan2(dp[:, 1], dp[:, 0])
        # Hold the last defined heading where the path is (momentarily) vertical.
        undefined = speed2 < MIN_HEADING_SPEED**2
        if undefined.any():
            fallback = psi_branch
            for i in range(len(raw)):
                if undefined[i]:
                    raw[i] = fallback
                fallback = raw[i]
        psi = move_to_branch(raw, psi_branch)
        r = np.where(undefined, 0.0, (dp[:, 0] * ddp[:, 1] - dp[:, 1] * ddp[:, 0]) / np.maximum(speed2, 1e-12))
        return body_reference(p, dp, psi, r)


@dataclass(frozen=True)
class SetpointSpec:
    """A target point reached through a virtual reference (paper §4.3, Phase 2).

    Attributes:
        target: (x, y, z) in NED [m].
        speed: cruise speed of the virtual reference [m/s].
        accel: its acceleration and deceleration [m/s^2].
        tolerance: the vehicle has reached the target when it is this close to it [m].
        timeout_s: the phase fails when the target is not reached this long after the phase began [s]
            (``math.inf``: never).
        hold_s: the phase completes this long after the target was first reached [s]; 0 completes on
            reaching it (the paper's Phase 2), ``math.inf`` never completes (position hold).
        items: mission items reported reached when the target is first reached.
    """

    name: str
    target: tuple[float, float, float]
    speed: float
    accel: float
    tolerance: float
    timeout_s: float
    hold_s: float = 0.0
    items: tuple[int, ...] = ()
    #: The heading to hold on the way [rad]; None: along the line, or (a move within ``tolerance``
    #: horizontally, a vertical dive) the heading at the phase's start.
    yaw: float | None = None


#: A set-point's heading turns to the line's at this yaw rate [rad/s] and acceleration [rad/s^2] ...
SETPOINT_YAW_RATE = 0.3
SETPOINT_YAW_ACCEL = 0.1
#: ... and, when it turns by more than this [rad], on the spot before the reference moves.
TURN_FIRST_RAD = 0.35
#: The part of the start velocity that is not along a set-point's line is blended out over this [s].
SETPOINT_BLEND_S = 10.0
#: Deceleration of the reference past the last phase's end [m/s^2]: the mission ends there, and the
#: horizon sees the vehicle come to rest smoothly instead of a step to zero velocity.
BRAKE_ACCEL = 0.1


def world_velocity(x: np.ndarray) -> np.ndarray:
    """(x', y', z') of a state (8,): its body velocities rotated by its heading."""
    c, s = math.cos(float(x[3])), math.sin(float(x[3]))
    return np.array([c * x[4] - s * x[5], s * x[4] + c * x[5], x[6]])


class BrakeReference:
    """From a state, straight on along its velocity, slowing to rest (a :class:`SmoothProfile` ramp of
    peak deceleration ``accel``), heading held: what follows the last phase on the horizon's timeline."""

    def __init__(self, position: np.ndarray, velocity: np.ndarray, psi: float, accel: float = BRAKE_ACCEL) -> None:
        self.position = np.asarray(position, dtype=float).copy()
        v = np.asarray(velocity, dtype=float)
        speed = float(np.linalg.norm(v))
        self.direction = v / speed if speed > 1e-9 else np.zeros(3)
        self.psi = float(psi)
        # The length a ramp from speed to rest takes at this deceleration: no cruise, straight down.
        stop = 0.5 * speed * speed * math.pi / (2.0 * accel)
        self._profile = SmoothProfile(stop, speed, 0.0, accel) if speed > 1e-9 else None

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        n = len(tau)
        psi = np.full(n, move_to_branch(np.array([self.psi]), psi_branch)[0])
        if self._profile is None:
            return body_reference(np.broadcast_to(self.position, (n, 3)), np.zeros((n, 3)), psi, np.zeros(n))
        s, ds = self._profile(tau)
        return body_reference(self.position + s[:, None] * self.direction, ds[:, None] * self.direction, psi,
                              np.zeros(n))


class SmoothProfile:
    """Travel of ``length`` from speed ``v0`` to rest: ramp to ``v`` (or down to it), cruise, ramp to 0.

    Each ramp is a half cosine in speed, so the acceleration is continuous (zero at each end of a ramp)
    and peaks at ``accel``: a reference that starts and stops as a vehicle can, with no acceleration
    step at a phase's join. A start too fast to stop within ``length`` ramps down at once, harder.
    ``s(t)``, ``ds(t)`` for t in [0, duration]; held at (length, 0) after it.
    """

    def __init__(self, length: float, v0: float, v: float, accel: float) -> None:
        self.length = max(float(length), 0.0)
        v0 = max(float(v0), 0.0)
        q = math.pi / (2.0 * accel)  # a ramp between speeds va, vb takes q |vb - va| at peak accel

        def dist(va: float, vb: float) -> float:
            return 0.5 * (va + vb) * q * abs(vb - va)

        if self.length <= 1e-12:
            ramps = [] if v0 == 0.0 else [(v0, 0.0, q * v0)]
        elif dist(v0, 0.0) >= self.length:  # too fast: straight down to rest within the length
            ramps = [(v0, 0.0, 2.0 * self.length / v0)]
        else:
            vp = v
            if dist(v0, vp) + dist(vp, 0.0) > self.length:  # no room to reach v (> v0 here): a lower peak
                vp = math.sqrt((self.length / q + v0 * v0) / 2.0)
            t1, t3 = q * abs(vp - v0), q * vp
            cruise = max(self.length - dist(v0, vp) - dist(vp, 0.0), 0.0) / vp if vp > 0 else 0.0
            ramps = [(v0, vp, t1), (vp, vp, cruise), (vp, 0.0, t3)]
        # (start time, start distance, va, vb, duration) per piece, as arrays for a vectorised look-up.
        pieces = []
        t = d = 0.0
        for va, vb, dur in ramps:
            if dur <= 0.0:
                continue
            pieces.append((t, d, va, vb, dur))
            t += dur
            d += 0.5 * (va + vb) * dur
        self.duration = t
        self._n = len(pieces)
        if pieces:
            self._t0, self._d0, self._va, self._vb, self._dur = (np.array(c) for c in zip(*pieces))
            self._dv = self._vb - self._va

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        if self._n == 0:
            return np.zeros(t.shape), np.zeros(t.shape)
        k = np.searchsorted(self._t0, t, side="right") - 1
        np.clip(k, 0, self._n - 1, out=k)
        dur = self._dur[k]
        x = np.minimum(np.maximum((t - self._t0[k]) / dur, 0.0), 1.0)
        va, dv = self._va[k], self._dv[k]
        px = math.pi * x
        s = self._d0[k] + dur * (va * x + 0.5 * dv * (x - np.sin(px) / math.pi))
        ds = va + 0.5 * dv * (1.0 - np.cos(px))
        return s, ds


class SetpointReference:
    """Virtual reference from the vehicle's position at phase start to the target.

    The reference point moves along the straight line with a smooth trapezoidal speed profile
    (:class:`SmoothProfile`: ramp, cruise, ramp, the acceleration continuous), so that it starts where
    the vehicle is and converges to the target at a feasible speed. A phase joined from a moving one
    starts as the vehicle moves: at its speed along the line, the rest of its velocity blended out over
    SETPOINT_BLEND_S (C2 at the join). The heading turns from the vehicle's to the line's (or the phase's
    ``yaw``) with the same kind of profile, on the spot first when the turn exceeds TURN_FIRST_RAD; a
    move whose horizontal part is within the phase's tolerance (a vertical dive) keeps the heading at
    the phase's start instead of turning to a direction a few millimetres of offset would give.
    """

    def __init__(self, spec: SetpointSpec, start: np.ndarray, start_psi: float,
                 start_velocity: np.ndarray | None = None) -> None:
        self.spec = spec
        self.start = np.asarray(start, dtype=float)
        self.target = np.asarray(spec.target, dtype=float)
        delta = self.target - self.start
        self.length = float(np.linalg.norm(delta))
        self.direction = delta / self.length if self.length > 1e-9 else np.zeros(3)
        horizontal = math.hypot(delta[0], delta[1])
        if spec.yaw is not None:
            self.heading = float(spec.yaw)
        elif horizontal > spec.tolerance:
            self.heading = math.atan2(delta[1], delta[0])
        else:
            self.heading = float(start_psi)
        # The heading: from the start's (on its branch) by the shorter way round.
        self._psi0 = float(start_psi)
        turn = (self.heading - self._psi0 + math.pi) % (2 * math.pi) - math.pi
        self._turn_sign = 1.0 if turn >= 0 else -1.0
        self._yaw = SmoothProfile(abs(turn), 0.0, SETPOINT_YAW_RATE, SETPOINT_YAW_ACCEL)
        self.turn_s = self._yaw.duration
        turn_first = abs(turn) > TURN_FIRST_RAD
        self._wait = self.turn_s if turn_first else 0.0
        sv = None if start_velocity is None else np.asarray(start_velocity, dtype=float)
        if sv is not None and not np.all(np.isfinite(sv)):
            sv = None
        v0 = 0.0
        if sv is not None and self.length > 1e-9 and not turn_first:
            v0 = max(0.0, float(sv @ self.direction))
        self._v_perp = np.zeros(3) if sv is None else sv - v0 * self.direction
        self._move = SmoothProfile(self.length, v0, spec.speed, spec.accel)
        self.arrival_s = self._wait + self._move.duration
        self._t_blend = min(SETPOINT_BLEND_S, max(self.arrival_s, 1.0)) if np.any(self._v_perp) else 0.0

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        s, ds = self._move(tau - self._wait)
        if self._wait > 0.0:
            ds = np.where(tau < self._wait, 0.0, ds)
        p = self.start + s[:, None] * self.direction
        dp = ds[:, None] * self.direction
        if self._t_blend > 0.0:
            # e(t) = v_perp t (1 - (t/tb)^2)^2: e(0) = 0, e'(0) = v_perp, e''(0) = 0; e = e' = 0 from tb on.
            tb = self._t_blend
            t = np.minimum(np.maximum(tau, 0.0), tb)
            u = t / tb
            w = 1.0 - u * u
            p = p + (t * w * w)[:, None] * self._v_perp
            dp = dp + (w * w - 4.0 * u * u * w)[:, None] * self._v_perp
        theta, dtheta = self._yaw(tau)
        psi = move_to_branch(self._psi0 + self._turn_sign * theta, psi_branch)
        return body_reference(p, dp, psi, self._turn_sign * dtheta)


# ----- paths through mission items ---------------------------------------------------------------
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


#: Depth changes of an orbit are blended over this much of the orbit at each end [rad].
ORBIT_BLEND_RAD = 0.5
#: Largest node spacing of a path's table [m] (finer where the heading turns: <= 0.01 rad per node).
TABLE_STEP_M = 0.05
#: The change of curvature that limits the speed (yaw acceleration) is taken over this arc length [m].
YAW_WINDOW_M = 0.5
_EPS = 1e-6  # [m]: shorter chords are treated as zero


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.zeros_like(v)


def _hermite(a, b, ma, mb, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite positions and d/du at u (n,) between a and b with end derivatives ma, mb."""
    u = u[:, None]
    u2, u3 = u * u, u * u * u
    p = (2 * u3 - 3 * u2 + 1) * a + (u3 - 2 * u2 + u) * ma + (3 * u2 - 2 * u3) * b + (u3 - u2) * mb
    d = (6 * u2 - 6 * u) * a + (3 * u2 - 4 * u + 1) * ma + (6 * u - 6 * u2) * b + (3 * u2 - 2 * u) * mb
    return p, d


def _node_tangent(a: np.ndarray, p: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Catmull-Rom-like tangent at a pass-through point p between a and b (chord-length, |t| <= 1).

    The horizontal part is dropped next to a vertical leg and the vertical part where the depth does not
    change monotonically through p (and limited to 3x the chords' slopes), so that the curve neither
    swings sideways into a dive nor overshoots in depth; a zero tangent makes p a corner (stop, turn).
    """
    c0, c1 = p - a, b - p
    l0, l1 = float(np.linalg.norm(c0)), float(np.linalg.norm(c1))
    if l0 < _EPS and l1 < _EPS:
        return np.zeros(3)
    if l0 < _EPS:
        return c1 / l1
    if l1 < _EPS:
        return c0 / l0
    t = (b - a) / (l0 + l1)
    if math.hypot(c0[0], c0[1]) <= 1e-3 * l0 or math.hypot(c1[0], c1[1]) <= 1e-3 * l1:
        t[:2] = 0.0
    z0, z1 = c0[2], c1[2]
    if z0 * z1 <= 0 or abs(z0) <= 1e-3 * l0 or abs(z1) <= 1e-3 * l1:
        t[2] = 0.0
    else:
        t[2] = math.copysign(min(abs(t[2]), 3 * abs(z0) / l0, 3 * abs(z1) / l1), t[2])
    return t if float(np.linalg.norm(t)) > 1e-9 else np.zeros(3)


def _circle_point(o: PathOrbit, phi: float, z: float) -> np.ndarray:
    return np.array([o.centre[0] + o.radius * math.cos(phi), o.centre[1] + o.radius * math.sin(phi), z])


def _circle_tangent(o: PathOrbit, phi: float) -> np.ndarray:
    return np.array([-o.direction * math.sin(phi), o.direction * math.cos(phi), 0.0])


def _tangent_angle(o: PathOrbit, q: np.ndarray, entering: bool) -> float | None:
    """Angle of the point of the circle whose tangent line (in the orbit's direction) passes through q.

    Entering: the line from q arrives there; leaving: the line leaves from there toward q. None when q
    is inside the circle.
    """
    dx, dy = q[0] - o.centre[0], q[1] - o.centre[1]
    dist = math.hypot(dx, dy)
    if dist <= o.radius * (1 + 1e-9):
        return None
    theta, beta = math.atan2(dy, dx), math.acos(o.radius / dist)
    for phi in (theta + beta, theta - beta):
        chord = _circle_point(o, phi, 0.0)[:2] - q[:2]
        along = float(chord @ _circle_tangent(o, phi)[:2])
        if (along > 0) == entering:
            return phi
    return theta + beta  # unreachable: one of the two tangent points always fits


class PathReference:
    """The reference of a :class:`PathSpec`, built at phase begin from the vehicle's position and heading.

    Geometry: cubic Hermite segments between the points (tangents from :func:`_node_tangent`, scaled to
    the chord), orbits entered and left along their tangent lines; sampled into a table over arc length
    s (nodes <= TABLE_STEP_M apart, finer where the heading turns), interpolated with Hermite cubics in s.
    Heading: the horizontal tangent direction, held where it vanishes (at the start: the vehicle's
    heading); at a corner (zero tangent) the reference stops and turns on the spot. Speed: a
    forward-backward pass on v(s)^2 under the path speed of each piece, the horizontal, vertical and yaw
    rate limits, ``max_turn`` and ``max_yaw_step``, with ``accel``; constant acceleration between nodes.
    Evaluation is a table look-up (vectorised).

    Attributes:
        duration_s: time of the reference from start to rest at the end [s].
        end: the end point (3,).
        marks: ((t, seq), ...) when the reference reaches each item before the stop, in order.
        element_times: ((seq, t_begin, t_end), ...) per element: for an orbit the entry and the end of
            its turns, for a point the time it is passed (twice).
    """

    def __init__(self, spec: PathSpec, start: np.ndarray, start_psi: float) -> None:
        self.spec = spec
        self.start = np.asarray(start, dtype=float).copy()
        self._build(float(start_psi))

    # -- geometry ----------------------------------------------------------------------------------
    def _anchors(self) -> tuple[list[np.ndarray], list[np.ndarray], list[float], list[float]]:
        """Entry and exit points of each element, and each orbit's entry / exit angle."""
        els = self.spec.elements
        m = len(els)

        def rough(k: int) -> np.ndarray:
            el = els[k]
            return np.asarray(el.position if isinstance(el, PathPoint) else el.centre, dtype=float)

        entry: list[np.ndarray] = [rough(k) for k in range(m)]
        exit_: list[np.ndarray] = [rough(k) for k in range(m)]
        phi_in = [0.0] * m
        phi_out = [0.0] * m
        orbits = [k for k in range(m) if isinstance(els[k], PathOrbit)]
        for _ in range(4 if orbits else 1):
            for k in orbits:
                o = els[k]
                assert isinstance(o, PathOrbit)
                prev = self.start if k == 0 else exit_[k - 1]
                phi = _tangent_angle(o, prev, entering=True)
                if phi is None:  # coming from inside the circle: a quarter turn ahead of it
                    dx, dy = prev[0] - o.centre[0], prev[1] - o.centre[1]
                    base = math.atan2(dy, dx) if math.hypot(dx, dy) > _EPS else 0.0
                    phi = base + o.direction * math.pi / 2
                phi_in[k] = phi
                entry[k] = _circle_point(o, phi, o.centre[2])
                end = phi + o.direction * 2 * math.pi * o.turns
                phi_out[k] = end
                if k + 1 < m:
                    nxt = entry[k + 1]
                    out = _tangent_angle(o, nxt, entering=False)
                    if out is None:
                        dx, dy = nxt[0] - o.centre[0], nxt[1] - o.centre[1]
                        out = math.atan2(dy, dx) - o.direction * math.pi / 2 if math.hypot(dx, dy) > _EPS else end
                    extra = (o.direction * (out - end)) % (2 * math.pi)
                    if extra > 2 * math.pi - 1e-6:
                        extra = 0.0
                    phi_out[k] = end + o.direction * extra
                exit_[k] = _circle_point(o, phi_out[k], o.z_end)
        return entry, exit_, phi_in, phi_out

    def _build(self, start_psi: float) -> None:
        spec = self.spec
        els = spec.elements
        m = len(els)
        entry, exit_, phi_in, phi_out = self._anchors()
        # Tangent at each element's entry and exit.
        t_in: list[np.ndarray] = []
        t_out: list[np.ndarray] = []
        for k, el in enumerate(els):
            prev = self.start if k == 0 else exit_[k - 1]
            if isinstance(el, PathOrbit):
                t_in.append(_circle_tangent(el, phi_in[k]))
                t_out.append(_circle_tangent(el, phi_out[k]))
            elif k + 1 < m:
                t = _node_tangent(prev, entry[k], entry[k + 1])
                t_in.append(t)
                t_out.append(t)
            else:
                t = _unit(entry[k] - prev)
                t_in.append(t)
                t_out.append(t)
        t_start = _unit(entry[0] - self.start)
        if not t_start.any():
            t_start = t_in[0]
        # Rough length for the table resolution.
        est = float(np.linalg.norm(entry[0] - self.start))
        for k, el in enumerate(els):
            if isinstance(el, PathOrbit):
                est += el.radius * 2 * math.pi * (el.turns + 1) + abs(el.z_end - el.centre[2])
            if k + 1 < m:
                est += float(np.linalg.norm(entry[k + 1] - exit_[k]))
        ds = max(TABLE_STEP_M, est / 200_000)
        # Segments: (positions (n, 3), unit tangents (n, 3), piece = the element whose speed applies).
        segs: list[tuple[np.ndarray, np.ndarray, int]] = []
        mark_seg: list[int] = []  # per element: it is reached where segment mark_seg[k] begins
        begin_seg: list[int] = []  # per orbit: its turns begin where segment begin_seg[k] begins

        def hermite(a, b, ta, tb, piece):
            length = float(np.linalg.norm(b - a))
            if length < _EPS:
                return
            ma, mb = length * ta, length * tb
            pc, dc = _hermite(a, b, ma, mb, np.linspace(0.0, 1.0, 65))
            arc = float(np.linalg.norm(np.diff(pc, axis=0), axis=1).sum())
            hd = np.arctan2(dc[:, 1], dc[:, 0])
            turn = float(np.abs(np.diff(np.unwrap(hd))).sum())
            n = max(5, math.ceil(arc / ds) + 1, math.ceil(turn / 0.01) + 1)
            u = np.linspace(0.0, 1.0, n)
            p, d = _hermite(a, b, ma, mb, u)
            # Where a tangent is zero (a corner) the direction is the limit from inside the segment.
            small = np.linalg.norm(d, axis=1) < 1e-9 * length
            if small.any():
                d[small] = _hermite(a, b, ma, mb, np.clip(u[small], 1e-6, 1 - 1e-6))[1]
            p[0], p[-1] = a, b
            segs.append((p, _unit_rows(d), piece))

        def orbit(o: PathOrbit, phi0: float, lam_total: float, z0: float, z1: float, blend: bool, piece: int):
            if lam_total <= 1e-12:
                return
            n = max(5, math.ceil(lam_total * max(o.radius, 1.0) / ds) + 1, math.ceil(lam_total / 0.01) + 1)
            lam = np.linspace(0.0, lam_total, n)
            phi = phi0 + o.direction * lam
            z, dz = _blended_depth(lam, lam_total, z0, z1, blend)
            p = np.column_stack([o.centre[0] + o.radius * np.cos(phi), o.centre[1] + o.radius * np.sin(phi), z])
            d = np.column_stack([-o.direction * o.radius * np.sin(phi), o.direction * o.radius * np.cos(phi), dz])
            segs.append((p, _unit_rows(d), piece))

        prev_pt, prev_t = self.start, t_start
        for k, el in enumerate(els):
            begin_seg.append(len(segs))
            hermite(prev_pt, entry[k], prev_t, t_in[k], k)
            if isinstance(el, PathOrbit):
                begin_seg[-1] = len(segs)
                lam = 2 * math.pi * el.turns
                orbit(el, phi_in[k], lam, el.centre[2], el.z_end, True, k)
                mark_seg.append(len(segs))
                if k + 1 < m:
                    extra = el.direction * (phi_out[k] - phi_in[k]) - lam
                    orbit(el, phi_in[k] + el.direction * lam, extra, el.z_end, el.z_end, False, k + 1)
            else:
                mark_seg.append(len(segs))
            prev_pt, prev_t = exit_[k], t_out[k]
        self._table(segs, mark_seg, begin_seg, start_psi)

    def _table(self, segs, mark_seg, begin_seg, start_psi: float) -> None:
        spec = self.spec
        els = spec.elements
        if segs:
            p = np.concatenate([s[0] for s in segs])
            tan = np.concatenate([s[1] for s in segs])
            piece = np.concatenate([np.full(len(s[0]), s[2]) for s in segs])
            seg_end = np.cumsum([len(s[0]) for s in segs]) - 1  # node index of each segment's end
        else:
            p, tan, piece = self.start[None, :].copy(), np.zeros((1, 3)), np.zeros(1, dtype=int)
            seg_end = np.zeros(0, dtype=int)
        # Heading: the horizontal tangent direction, held where it vanishes.
        horiz = np.hypot(tan[:, 0], tan[:, 1])
        raw = np.arctan2(tan[:, 1], tan[:, 0])
        defined = horiz > 1e-6
        idx = np.maximum.accumulate(np.where(defined, np.arange(len(raw)), -1))
        raw = np.where(idx >= 0, raw[np.maximum(idx, 0)], start_psi)
        psi = np.unwrap(np.concatenate([[start_psi], raw]))[1:]
        # Merge duplicate nodes at smooth joins; keep corners (direction or heading changes) as zero-length
        # intervals: the reference stops there and turns on the spot.
        n = len(p)
        keep = np.ones(n, dtype=bool)
        stop = np.zeros(n, dtype=bool)
        if n > 1:
            same_place = np.linalg.norm(np.diff(p, axis=0), axis=1) < 1e-9
            same_dir = (np.einsum("ij,ij->i", tan[1:], tan[:-1]) > 1 - 1e-9) & (np.abs(np.diff(psi)) < 1e-6)
            dup = same_place & same_dir
            keep[1:] = ~dup
            corner = same_place & ~same_dir
            stop[1:] |= corner
            stop[:-1] |= corner
        # The piece at a merged join is the later one but its speed cap is the lower of the two.
        speeds = np.array([el.speed for el in els])
        cap_piece = speeds[piece]
        for i in np.flatnonzero(~keep):
            cap_piece[i - 1] = min(cap_piece[i - 1], cap_piece[i])
        new_index = np.cumsum(keep) - 1
        p, tan, psi, piece, cap_piece, stop = (a[keep] for a in (p, tan, psi, piece, cap_piece, stop))
        stop[0] = stop[-1] = True
        dsn = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(dsn)])
        K = len(s)
        dpsi = np.diff(psi)
        motion = dsn > 0
        kappa = np.where(motion, dpsi / np.where(motion, dsn, 1.0), 0.0)
        # Speed caps at the nodes.
        hmax, vmax, rmax = spec.max_speed
        th = np.hypot(tan[:, 0], tan[:, 1])
        tz = np.abs(tan[:, 2])
        k_abs = np.zeros(K)
        jump = np.zeros(K)
        if K > 1:
            k_abs[:-1] = np.abs(kappa)
            k_abs[1:] = np.maximum(k_abs[1:], np.abs(kappa))
            both = np.zeros(K, dtype=bool)
            both[1:-1] = motion[:-1] & motion[1:]
            jump[1:-1] = np.where(both[1:-1], np.abs(np.diff(kappa)), 0.0)
        # Curvature in 3D (the turn of the tangent per metre): the normal acceleration v^2 k3 <= max_turn,
        # in the vertical plane as well as the horizontal one.
        k3 = np.zeros(K)
        if K > 1:
            bend = np.where(motion, np.linalg.norm(np.diff(tan, axis=0), axis=1) / np.where(motion, dsn, 1.0), 0.0)
            k3[:-1] = bend
            k3[1:] = np.maximum(k3[1:], bend)
        # Yaw acceleration r' = a kappa + v^2 kappa': kappa' over a window (a second difference of the
        # heading turned while moving), and the path acceleration lowered where kappa is large.
        alpha = spec.yaw_accel
        turned = np.concatenate([[0.0], np.cumsum(np.where(motion, dpsi, 0.0))])
        w = YAW_WINDOW_M
        dkappa = np.abs(np.interp(s + w, s, turned) - 2 * turned + np.interp(s - w, s, turned)) / w**2
        with np.errstate(divide="ignore"):
            cap = np.minimum.reduce([
                cap_piece,
                hmax / th,
                vmax / tz,
                rmax / k_abs,
                np.sqrt(spec.max_turn / (th * k_abs)),
                np.sqrt(spec.max_turn / k3),
                spec.max_yaw_step / jump,
                np.sqrt(alpha / dkappa),
            ]) * (1 - 1e-6)
            accel = np.minimum(spec.accel, alpha / np.abs(kappa)) if K > 1 else np.zeros(0)
        cap = np.maximum(cap, 1e-4)
        cap[stop] = 0.0
        c = cap**2
        # Forward-backward pass: v_k^2 <= v_j^2 + 2 int_j^k a ds for j < k (and backwards), in closed form.
        reach = np.concatenate([[0.0], np.cumsum(2 * accel * dsn)])
        fwd = reach + np.minimum.accumulate(c - reach)
        rev = reach[-1] - reach
        bwd = rev + np.minimum.accumulate((c - rev)[::-1])[::-1]
        v = np.sqrt(np.maximum(np.minimum(fwd, bwd), 0.0))
        # Time table: constant acceleration on motion intervals, yaw trapezoids on the spot.
        self._rot_rate = rmax
        dt = np.empty(K - 1)
        acc = np.zeros(K - 1)
        if K > 1:
            vs = v[:-1] + v[1:]
            dt[motion] = 2 * dsn[motion] / np.maximum(vs[motion], 1e-12)
            acc[motion] = (v[1:][motion] ** 2 - v[:-1][motion] ** 2) / (2 * dsn[motion])
            dt[~motion] = _turn_time(np.abs(dpsi[~motion]), rmax, spec.yaw_accel)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        self._s, self._p, self._tan, self._psi, self._piece = s, p, tan, psi, piece
        self._v, self._t, self._ds, self._acc, self._dpsi = v, t, dsn, acc, dpsi
        self._motion = motion
        self._any_turn = bool((~motion).any())
        self._kappa = kappa
        # Hermite cubics in s per interval, as polynomial coefficients of x = (s - s_k) / ds_k.
        if K > 1:
            p0, p1 = p[:-1], p[1:]
            m0, m1 = tan[:-1] * dsn[:, None], tan[1:] * dsn[:, None]
            coef = np.empty((K - 1, 4, 3))
            coef[:, 0], coef[:, 1] = p0, m0
            coef[:, 2] = 3 * (p1 - p0) - 2 * m0 - m1
            coef[:, 3] = 2 * (p0 - p1) + m0 + m1
            self._coef = coef
        self.duration_s = float(t[-1])
        self.length_m = float(s[-1])
        self.end = p[-1].copy()

        def node_time(seg_index: int) -> float:
            if seg_index == 0 or len(seg_end) == 0:
                return 0.0
            return float(t[new_index[seg_end[seg_index - 1]]])

        marks = [(0.0, seq) for seq in spec.start_items]
        times = []
        for k, el in enumerate(els):
            t_mark = node_time(mark_seg[k])
            t_begin = node_time(begin_seg[k]) if isinstance(el, PathOrbit) else t_mark
            times.append((el.seq, t_begin, t_mark))
            if k + 1 < len(els):
                marks += [(t_mark, seq) for seq in (el.seq, *el.also)]
        self.marks = tuple(marks)
        self.element_times = tuple(times)

    # -- evaluation --------------------------------------------------------------------------------
    @property
    def nodes(self) -> np.ndarray:
        """The table's points along the path (K, 3) (a copy)."""
        return self._p.copy()

    @property
    def node_elements(self) -> np.ndarray:
        """Index of the element each node's piece of path leads to (K,)."""
        return self._piece.copy()

    def element_at(self, tau: np.ndarray) -> np.ndarray:
        """Index of the element the reference is heading for (or flying) at times ``tau``."""
        tq = np.clip(np.atleast_1d(np.asarray(tau, dtype=float)), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self._t, tq, side="right") - 1, 0, len(self._t) - 1)
        k1 = np.minimum(k + 1, len(self._t) - 1)
        return self._piece[k1]

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        K = len(self._t)
        if K == 1:
            n = len(tau)
            psi = move_to_branch(np.full(n, self._psi[0]), psi_branch)
            return body_reference(np.tile(self._p[0], (n, 1)), np.zeros((n, 3)), psi, np.zeros(n))
        tq = np.clip(tau, 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self._t, tq, side="right") - 1, 0, K - 2)
        dt = tq - self._t[k]
        motion = self._motion[k]
        v0, acc = self._v[k], self._acc[k]
        vel = np.maximum(v0 + acc * dt, 0.0)  # 0 on turns on the spot (v0 = acc = 0 there)
        ds = self._ds[k]
        x = np.minimum((v0 * dt + 0.5 * acc * dt * dt) / np.where(motion, ds, 1.0), 1.0)[:, None]
        c = self._coef[k]
        p = ((c[:, 3] * x + c[:, 2]) * x + c[:, 1]) * x + c[:, 0]
        d = (3 * c[:, 3] * x + 2 * c[:, 2]) * x + c[:, 1]
        norm = np.sqrt(np.einsum("ij,ij->i", d, d))
        d = np.where((norm > 1e-12)[:, None], d / np.maximum(norm, 1e-300)[:, None], self._tan[k])
        psi = self._psi[k] + x[:, 0] * self._dpsi[k]
        r = vel * self._kappa[k]
        if self._any_turn and not motion.all():
            # Turns on the spot: yaw trapezoids.
            turn = ~motion
            dpsi = self._dpsi[k[turn]]
            theta, omega = _turn_profile(np.abs(dpsi), dt[turn], self._rot_rate, self.spec.yaw_accel)
            psi[turn] = self._psi[k[turn]] + np.sign(dpsi) * theta
            r[turn] = np.sign(dpsi) * omega
        h = np.hypot(d[:, 0], d[:, 1])
        dp = np.empty((len(tau), 3))
        dp[:, 0] = vel * h * np.cos(psi)
        dp[:, 1] = vel * h * np.sin(psi)
        dp[:, 2] = vel * d[:, 2]
        psi = move_to_branch(psi, psi_branch)
        return body_reference(p, dp, psi, r)


def _unit_rows(d: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.where(n > 1e-12, d / np.where(n > 1e-12, n, 1.0), 0.0)


def _blended_depth(lam: np.ndarray, total: float, z0: float, z1: float, blend: bool):
    """Depth and d depth / d angle over an orbit: linear, blended to level at both ends."""
    if not blend or z1 == z0:
        return np.full(len(lam), float(z0)), np.zeros(len(lam))
    b = min(ORBIT_BLEND_RAD, total / 4)
    rate = (z1 - z0) / (total - b)
    first = lam < b
    last = lam > total - b
    tail = (total - b) - (total - lam) ** 2 / (2 * b)
    integral = np.where(first, lam**2 / (2 * b), np.where(last, tail, lam - b / 2))
    ramp = np.where(first, lam / b, np.where(last, (total - lam) / b, 1.0))
    z = z0 + rate * integral
    z[-1] = z1
    return z, rate * ramp


def _turn_time(angle: np.ndarray, rate: float, accel: float) -> np.ndarray:
    """Duration of a yaw trapezoid over ``angle`` [rad] with rate and acceleration limits."""
    peak = np.minimum(rate, np.sqrt(angle * accel))
    return np.where(peak > 0, angle / np.where(peak > 0, peak, 1.0) + peak / accel, 0.0)


def _turn_profile(angle: np.ndarray, t: np.ndarray, rate: float, accel: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle turned and yaw rate at time t into a yaw trapezoid over ``angle``."""
    peak = np.minimum(rate, np.sqrt(angle * accel))
    total = _turn_time(angle, rate, accel)
    ta = peak / accel
    t = np.clip(t, 0.0, total)
    theta = np.where(t < ta, 0.5 * accel * t**2,
                     np.where(t > total - ta, angle - 0.5 * accel * (total - t) ** 2, peak * (t - 0.5 * ta)))
    omega = np.where(t < ta, accel * t, np.where(t > total - ta, accel * (total - t), peak))
    return np.where(angle > 0, theta, 0.0), np.where(angle > 0, omega, 0.0)


# ----- live setpoints ----------------------------------------------------------------------------
class TrajectoryStream:
    """A reference from live position + velocity (+ acceleration) setpoints (SET_POSITION_TARGET_*).

    ``push(t, p, v, a)`` with phase-local times t [s], increasing; ``states`` interpolates with cubic
    Hermite polynomials between the samples around tau (positions and velocities; accelerations are
    kept for :meth:`accel_mismatch` only), extrapolates at constant velocity after the last sample for
    up to ``extrapolate_s`` and then holds that point. Heading: the horizontal velocity's direction,
    held below ``min_heading_speed``. Keeps the last ``max_samples`` samples. A push replaces the
    sample arrays in one assignment, so a reader on another thread sees either the old or the new set.
    """

    def __init__(self, extrapolate_s: float = 2.0, max_samples: int = 16, min_heading_speed: float = 0.05) -> None:
        if not (extrapolate_s >= 0 and max_samples >= 2 and min_heading_speed > 0):
            raise ValueError("extrapolate_s >= 0, max_samples >= 2 and min_heading_speed > 0 required")
        self.extrapolate_s = float(extrapolate_s)
        self.max_samples = int(max_samples)
        self.min_heading_speed = float(min_heading_speed)
        # (t (k,), p (k, 3), v (k, 3), a (k, 3) NaN where not given, held heading (k,) NaN where none yet)
        self._data: tuple[np.ndarray, ...] | None = None
        self._seed: tuple[np.ndarray, float] | None = None

    def seed(self, position, psi: float) -> None:
        """Where to hold before the first sample (the runner passes the vehicle's state at phase begin)."""
        self._seed = (np.asarray(position, dtype=float).copy(), float(psi))

    @property
    def last_t(self) -> float | None:
        return None if self._data is None else float(self._data[0][-1])

    def __len__(self) -> int:
        return 0 if self._data is None else len(self._data[0])

    def push(self, t: float, p, v, a=None) -> bool:
        """Add a sample; False (and ignored) when t is not after the last sample's time."""
        t = float(t)
        p = np.asarray(p, dtype=float).reshape(3)
        v = np.asarray(v, dtype=float).reshape(3)
        acc = np.full(3, np.nan) if a is None else np.asarray(a, dtype=float).reshape(3)
        if not (math.isfinite(t) and np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            raise ValueError("trajectory sample must be finite")
        data = self._data
        if data is not None and t <= data[0][-1]:
            return False
        speed = math.hypot(v[0], v[1])
        if speed >= self.min_heading_speed:
            held = math.atan2(v[1], v[0])
        elif data is not None:
            held = float(data[4][-1])
        else:
            held = self._seed[1] if self._seed is not None else math.nan
        if data is None:
            new = (np.array([t]), p[None], v[None], acc[None], np.array([held]))
        else:
            keep = self.max_samples - 1
            new = tuple(np.concatenate([old[-keep:], val[None] if np.ndim(val) else np.array([val])])
                        for old, val in zip(data, (t, p, v, acc, held)))
        self._data = new
        return True

    def accel_mismatch(self) -> float | None:
        """Largest |a - a_interp| [m/s^2] at the samples pushed with an acceleration (None: none).

        a_interp is the second derivative of the interpolating cubic arriving at the sample: a stream
        whose accelerations disagree with its positions and velocities is not a consistent trajectory.
        """
        data = self._data
        if data is None or len(data[0]) < 2:
            return None
        t, p, v, a = data[0], data[1], data[2], data[3]
        h = np.diff(t)[:, None]
        # Second derivative of the Hermite cubic of [t_i, t_i+1] at its end.
        end = (6 * p[:-1] - 6 * p[1:]) / h**2 + (2 * v[:-1] + 4 * v[1:]) / h
        given = np.all(np.isfinite(a[1:]), axis=1)
        if not given.any():
            return None
        return float(np.linalg.norm(a[1:][given] - end[given], axis=1).max())

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        n = len(tau)
        data = self._data
        if data is None:
            if self._seed is None:
                raise RuntimeError("trajectory stream has no samples yet")
            pos, psi0 = self._seed
            psi = move_to_branch(np.full(n, psi0), psi_branch)
            return body_reference(np.tile(pos, (n, 1)), np.zeros((n, 3)), psi, np.zeros(n))
        t, P, V, _, held = data
        k = len(t)
        p = np.empty((n, 3))
        dp = np.empty((n, 3))
        ddp = np.zeros((n, 3))
        head_v = np.empty((n, 3))  # velocity whose direction gives the heading
        hold = np.empty(n)
        before = tau < t[0]
        after = tau >= t[-1]
        inside = ~(before | after)
        if inside.any():
            i = np.clip(np.searchsorted(t, tau[inside], side="right") - 1, 0, k - 2)
            h = (t[i + 1] - t[i])[:, None]
            x = ((tau[inside] - t[i]) / h[:, 0])[:, None]
            p0, p1, m0, m1 = P[i], P[i + 1], V[i] * h, V[i + 1] * h
            x2, x3 = x * x, x * x * x
            p[inside] = (2 * x3 - 3 * x2 + 1) * p0 + (x3 - 2 * x2 + x) * m0 + (3 * x2 - 2 * x3) * p1 + (x3 - x2) * m1
            dp[inside] = ((6 * x2 - 6 * x) * p0 + (3 * x2 - 4 * x + 1) * m0 + (6 * x - 6 * x2) * p1
                          + (3 * x2 - 2 * x) * m1) / h
            ddp[inside] = ((12 * x - 6) * p0 + (6 * x - 4) * m0 + (6 - 12 * x) * p1 + (6 * x - 2) * m1) / h**2
            head_v[inside] = dp[inside]
            hold[inside] = held[i]
        if after.any():
            e = np.minimum(tau[after] - t[-1], self.extrapolate_s)[:, None]
            p[after] = P[-1] + V[-1] * e
            moving = (tau[after] - t[-1] < self.extrapolate_s)[:, None]
            dp[after] = np.where(moving, V[-1], 0.0)
            head_v[after] = V[-1]
            hold[after] = held[-1]
        if before.any():
            p[before] = P[0]
            dp[before] = 0.0
            head_v[before] = V[0]
            hold[before] = held[0]
        speed2 = head_v[:, 0] ** 2 + head_v[:, 1] ** 2
        fast = speed2 >= self.min_heading_speed**2
        hold = np.where(np.isnan(hold), psi_branch, hold)
        psi = np.where(fast, np.arctan2(head_v[:, 1], head_v[:, 0]), hold)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.where(fast, (dp[:, 0] * ddp[:, 1] - dp[:, 1] * ddp[:, 0]) / np.where(fast, speed2, 1.0), 0.0)
        psi = move_to_branch(psi, psi_branch)
        return body_reference(p, dp, psi, r)


@dataclass(frozen=True, eq=False)
class StreamSpec:
    """A phase that follows a :class:`TrajectoryStream` ("trajectory" kind); it never completes."""

    name: str
    stream: TrajectoryStream
