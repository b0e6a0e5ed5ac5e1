"""Shared fixtures and problem factories."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.core.dtmodel import NeuralDTModel
from companion.core.dynamics import Dynamics


@pytest.fixture(scope="session")
def params():
    return load_vehicle()


@pytest.fixture(scope="session")
def dyn(params):
    return Dynamics(params)


def random_states(rng: np.random.Generator, n: int, params) -> tuple[np.ndarray, np.ndarray]:
    """States and inputs inside the operating box (positions arbitrary)."""
    x = np.empty((n, 8))
    x[:, :3] = rng.uniform(-50, 50, (n, 3))
    x[:, 3] = rng.uniform(-np.pi, np.pi, n)
    x[:, 4:] = rng.uniform(-1, 1, (n, 4)) * params.speed_limit_array
    tau = rng.uniform(-1, 1, (n, 4)) * params.thrust_limit_array
    return x, tau


def random_network(rng: np.random.Generator, eta: int = 12, T: float = 0.5) -> NeuralDTModel:
    return NeuralDTModel(
        T=T,
        A_bar=np.diag([1.0, 1, 1, 1, 0, 0, 0, 0]),
        W_chi=rng.normal(size=(eta, 5)),
        W_u=rng.normal(size=(eta, 4)) / 100.0,
        b=rng.normal(size=eta),
        W_o=rng.normal(size=(8, eta)) / 5.0,
        c=rng.normal(size=8) / 10.0,
    )


def random_invariant_network(rng: np.random.Generator, eta: int = 12, T: float = 0.5):
    from companion.core.dtmodel import InvariantNeuralDTModel

    a_nu = np.zeros((8, 4))
    a_nu[0:3, 0:3] = T * np.eye(3)
    a_nu[3, 3] = T
    a_nu[4:8, :] = 0.8 * np.eye(4)
    return InvariantNeuralDTModel(
        T=T,
        A_nu=a_nu,
        W_nu=rng.normal(size=(eta, 4)),
        W_u=rng.normal(size=(eta, 4)) / 100.0,
        b=rng.normal(size=eta),
        W_o=rng.normal(size=(8, eta)) / 5.0,
        c=rng.normal(size=8) / 10.0,
    )
