"""Angle helpers."""

from __future__ import annotations

import numpy as np


def wrap_pi(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def unwrap_near(angle: np.ndarray | float, reference: float) -> np.ndarray | float:
    """Move ``angle`` by whole turns to the branch nearest ``reference``."""
    return reference + wrap_pi(np.asarray(angle) - reference)
