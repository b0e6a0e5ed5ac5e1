"""Set-point phases (the virtual reference to a target) and the brake past the last phase's end."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.references.base import body_reference, move_to_branch
from companion.core.references.profiles import SmoothProfile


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
