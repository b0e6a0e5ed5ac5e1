"""What every reference shares: the :class:`Reference` protocol and the reference state's assembly.

A reference state is x_d = (x_d, y_d, z_d, psi_d, u_d, v_d, w_d, r_d): positions, the heading, the
body-frame velocities J_1(psi_d)^T p_d' and the yaw rate r_d = psi_d'.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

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


def world_velocity(x: np.ndarray) -> np.ndarray:
    """(x', y', z') of a state (8,): its body velocities rotated by its heading."""
    c, s = math.cos(float(x[3])), math.sin(float(x[3]))
    return np.array([c * x[4] - s * x[5], s * x[4] + c * x[5], x[6]])
