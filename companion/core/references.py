"""Reference trajectories of the mission phases (paper §2.2.2, §4.3).

A reference state is x_d = (x_d, y_d, z_d, psi_d, u_d, v_d, w_d, r_d): the heading follows the path
tangent, psi_d = atan2(y_d', x_d') unwrapped (the paper's atan(y_d / x_d) is a misprint for it), the
body-frame velocities are J_1(psi_d)^T p_d' and r_d = psi_d'.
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
    psi = np.unwrap(psi)
    shift = 2.0 * math.pi * np.round((psi_branch - psi[0]) / (2.0 * math.pi))
    return psi + shift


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
        x = np.broadcast_to(self._fx({"t": t}), t.shape)
        y = np.broadcast_to(self._fy({"t": t, "x": x}), t.shape)
        z = np.broadcast_to(self._fz({"t": t, "x": x, "y": y}), t.shape)
        return np.stack([x, y, z], axis=-1)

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
        tolerance: the phase completes when the vehicle is this close to the target [m].
        timeout_s: the phase fails after this long [s].
    """

    name: str
    target: tuple[float, float, float]
    speed: float
    accel: float
    tolerance: float
    timeout_s: float


class SetpointReference:
    """Virtual reference from the vehicle's position at phase start to the target.

    The reference point moves along the straight line with a trapezoidal speed profile (accel, cruise,
    decel), so that it starts where the vehicle is and converges to the target at a feasible speed;
    the heading points along the line (or holds the start heading for a purely vertical move).
    """

    def __init__(self, spec: SetpointSpec, start: np.ndarray, start_psi: float) -> None:
        self.spec = spec
        self.start = np.asarray(start, dtype=float)
        self.target = np.asarray(spec.target, dtype=float)
        delta = self.target - self.start
        self.length = float(np.linalg.norm(delta))
        self.direction = delta / self.length if self.length > 1e-9 else np.zeros(3)
        horizontal = math.hypot(delta[0], delta[1])
        self.heading = math.atan2(delta[1], delta[0]) if horizontal > 1e-3 else start_psi
        v, a, length = spec.speed, spec.accel, self.length
        # Trapezoid (or triangle when the distance is short).
        if v * v / a > length:
            v = math.sqrt(a * length)
        self._v = v
        self._t_acc = v / a if a > 0 else 0.0
        self._d_acc = 0.5 * a * self._t_acc**2
        self._t_cruise = (length - 2 * self._d_acc) / v if v > 0 else 0.0
        self.arrival_s = 2 * self._t_acc + self._t_cruise

    def _profile(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, v, ta, tc = self.spec.accel, self._v, self._t_acc, self._t_cruise
        t = np.clip(t, 0.0, self.arrival_s)
        s = np.where(
            t < ta,
            0.5 * a * t**2,
            np.where(t < ta + tc, self._d_acc + v * (t - ta), self.length - 0.5 * a * (self.arrival_s - t) ** 2),
        )
        ds = np.where(t < ta, a * t, np.where(t < ta + tc, v, a * (self.arrival_s - t)))
        return s, np.maximum(ds, 0.0)

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        s, ds = self._profile(tau)
        p = self.start + s[:, None] * self.direction
        dp = ds[:, None] * self.direction
        psi = move_to_branch(np.full(len(tau), self.heading), psi_branch)
        return body_reference(p, dp, psi, np.zeros(len(tau)))
