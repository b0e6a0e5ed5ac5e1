"""Disturbances d(t) acting like the input (paper §4.3.2)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class Disturbance:
    """d(t) [N, N, N, N m]; subclasses own their random generator (seeded at construction)."""

    def __call__(self, t: float) -> np.ndarray:
        return np.zeros(4)


@dataclass
class PaperDisturbance(Disturbance):
    """d = [8 sin(0.1t) + 2v1, 8 cos(0.1t - 0.3) + 2v2, 8 cos(0.1t + 0.8) + 2v3, 2 sin(0.1t + 0.5) + 0.05v4].

    v_i are zero-mean unit-variance Gaussian, drawn from ``seed`` and held for ``noise_hold_s`` [s]
    (white noise resampled at every integration step would average out). The value at time t depends
    only on (seed, t), whatever the order of queries.
    """

    seed: int = 0
    noise_hold_s: float = 1.0
    amplitude: tuple[float, float, float, float] = (8.0, 8.0, 8.0, 2.0)
    noise: tuple[float, float, float, float] = (2.0, 2.0, 2.0, 0.05)
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.noise_hold_s <= 0:
            raise ValueError("noise_hold_s must be > 0")
        self._rng = np.random.default_rng(self.seed)
        self._table = np.zeros((0, 4))

    def _noise(self, k: int) -> np.ndarray:
        if k >= len(self._table):
            more = max(k + 1 - len(self._table), 1024)
            self._table = np.vstack([self._table, self._rng.standard_normal((more, 4))])
        return self._table[k]

    def __call__(self, t: float) -> np.ndarray:
        a, s = self.amplitude, self.noise
        v = self._noise(max(0, int(math.floor(t / self.noise_hold_s))))
        w = 0.1 * t
        return self.scale * np.array(
            [
                a[0] * math.sin(w) + s[0] * v[0],
                a[1] * math.cos(w - 0.3) + s[1] * v[1],
                a[2] * math.cos(w + 0.8) + s[2] * v[2],
                a[3] * math.sin(w + 0.5) + s[3] * v[3],
            ]
        )
