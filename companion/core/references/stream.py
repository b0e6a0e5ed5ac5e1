"""Live setpoints: a reference from streamed position and velocity samples (GUIDED)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.references.base import body_reference, move_to_branch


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
