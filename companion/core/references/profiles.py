"""Speed and yaw profiles the references move along: the half-cosine ramps of :class:`SmoothProfile`
and the yaw trapezoids of a turn on the spot."""

from __future__ import annotations

import math

import numpy as np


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


def turn_time(angle: np.ndarray, rate: float, accel: float) -> np.ndarray:
    """Duration of a yaw trapezoid over ``angle`` [rad] with rate and acceleration limits."""
    peak = np.minimum(rate, np.sqrt(angle * accel))
    return np.where(peak > 0, angle / np.where(peak > 0, peak, 1.0) + peak / accel, 0.0)


def turn_profile(angle: np.ndarray, t: np.ndarray, rate: float, accel: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle turned and yaw rate at time t into a yaw trapezoid over ``angle``."""
    peak = np.minimum(rate, np.sqrt(angle * accel))
    total = turn_time(angle, rate, accel)
    ta = peak / accel
    t = np.clip(t, 0.0, total)
    theta = np.where(t < ta, 0.5 * accel * t**2,
                     np.where(t > total - ta, angle - 0.5 * accel * (total - t) ** 2, peak * (t - 0.5 * ta)))
    omega = np.where(t < ta, accel * t, np.where(t > total - ta, accel * (total - t), peak))
    return np.where(angle > 0, theta, 0.0), np.where(angle > 0, omega, 0.0)
