"""Thruster faults: an axis failed (no thrust), stuck (a constant thrust) or weakened (a gain < 1)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AXES = {"X": 0, "Y": 1, "Z": 2, "N": 3}
KINDS = ("failed", "stuck", "weakened")


@dataclass(frozen=True)
class ThrusterFault:
    """Attributes:
    axis: 0..3 (X surge, Y sway, Z heave, N yaw).
    kind: ``failed``, ``stuck`` or ``weakened``.
    start_s: from this time on [s].
    value: the stuck thrust [N or N m] or the weakening gain in [0, 1].
    """

    axis: int
    kind: str
    start_s: float = 0.0
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.axis not in range(4):
            raise ValueError(f"fault axis must be 0..3, got {self.axis}")
        if self.kind not in KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.kind == "weakened" and not 0.0 <= self.value <= 1.0:
            raise ValueError(f"weakening gain must be in [0, 1], got {self.value}")

    def active(self, t: float) -> bool:
        return t >= self.start_s


def apply_faults(tau: np.ndarray, faults: tuple[ThrusterFault, ...], t: float) -> np.ndarray:
    out = np.array(tau, dtype=float)
    for f in faults:
        if not f.active(t):
            continue
        if f.kind == "failed":
            out[f.axis] = 0.0
        elif f.kind == "stuck":
            out[f.axis] = f.value
        else:
            out[f.axis] *= f.value
    return out
