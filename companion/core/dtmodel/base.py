"""The :class:`DTModel` protocol, the state and input sizes, the forms of a neural model file."""

from __future__ import annotations

from typing import Protocol

import numpy as np

NX, NU, NCHI, NNU = 8, 4, 5, 4


class DTModel(Protocol):
    """What the SQP needs of a discrete-time model."""

    T: float

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x(k+1) for x (..., 8), u (..., 4)."""

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (N+1, 8) from x0 under inputs U (N, 4)."""

    def linearize(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A (N, 8, 8), B (N, 8, 4), h (N, 8) of eq. (13) along states X (N, 8) and inputs U (N, 4)."""

    def step_and_input_jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x(k+1) (8,) and d x(k+1) / d u (8, 4) at one point (what the disturbance observer needs)."""


#: The forms of a neural model file (models_io): the paper's eq. (12), or the heading-invariant one.
FORMS = ("heading-invariant", "paper")
