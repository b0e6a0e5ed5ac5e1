"""Analytic trajectory phases: p_d(t) from expressions of time, the heading along the tangent."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.core.expr import compile_expr
from companion.core.references.base import MIN_HEADING_SPEED, body_reference, move_to_branch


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
