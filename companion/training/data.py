"""Training and held-out data for the neural DT models (paper §4.2).

Inputs are drawn uniformly from 1.1 * ([-pi, pi] x velocity box x input box), where the input box is the
thrust box widened by the disturbance bound, because the network is fed the combined input tau + d.
Targets come from the accurate integrator over one sampling period T. Generation runs over all
cores in worker processes, shows a progress bar and is reproducible from its seed.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from companion.core.dynamics import Dynamics
from companion.core.integrators import AccurateSettings, integrate_accurate
from companion.core.vehicle import VehicleParams


@dataclass(frozen=True)
class SamplingBox:
    """Half-widths of the uniform sampling box (already including the margin factor).

    Attributes:
        psi: yaw half-range [rad].
        velocity: (u, v, w, r) half-ranges [m/s, rad/s].
        tau: combined-input (tau + d) half-ranges [N, N m].
    """

    psi: float
    velocity: tuple[float, float, float, float]
    tau: tuple[float, float, float, float]

    @classmethod
    def for_vehicle(
        cls, params: VehicleParams, disturbance_bound: Sequence[float], margin: float = 1.1
    ) -> SamplingBox:
        vel = tuple(margin * v for v in params.speed_limits)
        tau = tuple(margin * (t + d) for t, d in zip(params.thrust_limits, disturbance_bound, strict=True))
        return cls(margin * np.pi, vel, tau)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, object]:
        return {"psi": self.psi, "velocity": list(self.velocity), "tau": list(self.tau)}

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` states (positions zero) and combined inputs, uniformly in the box."""
        x = np.zeros((n, 8))
        x[:, 3] = rng.uniform(-self.psi, self.psi, n)
        x[:, 4:8] = rng.uniform(-1.0, 1.0, (n, 4)) * np.asarray(self.velocity)
        tau = rng.uniform(-1.0, 1.0, (n, 4)) * np.asarray(self.tau)
        return x, tau


@dataclass
class Dataset:
    """Samples x(k), input tau + d and target x(k+1) over one period ``T`` [s]."""

    x: np.ndarray
    tau: np.ndarray
    x_next: np.ndarray
    T: float


def _worker(args: tuple[VehicleParams, np.ndarray, np.ndarray, float, AccurateSettings]) -> np.ndarray:
    params, x, tau, T, settings = args
    dyn = Dynamics(params)
    return np.array([integrate_accurate(dyn, xi, ti, T, settings) for xi, ti in zip(x, tau, strict=True)])


def generate(
    params: VehicleParams,
    box: SamplingBox,
    n: int,
    T: float,
    seed: int,
    settings: AccurateSettings = AccurateSettings(),  # noqa: B008 - frozen, immutable
    workers: int | None = None,
    progress: Callable[[int], None] | None = None,
    chunk: int = 100,
) -> Dataset:
    """Draw ``n`` samples with ``seed`` and integrate each over ``T`` [s] in parallel.

    The result depends only on the arguments (not on ``workers`` or ``chunk``). ``progress`` is
    called with the number of samples finished since its last call.
    """
    rng = np.random.default_rng(seed)
    x, tau = box.sample(n, rng)
    workers = workers or os.cpu_count() or 1
    jobs = [(params, x[i : i + chunk], tau[i : i + chunk], T, settings) for i in range(0, n, chunk)]
    out: list[np.ndarray] = []
    if workers == 1:
        for job in jobs:
            out.append(_worker(job))
            if progress:
                progress(len(job[1]))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for job, res in zip(jobs, pool.map(_worker, jobs), strict=True):
                out.append(res)
                if progress:
                    progress(len(job[1]))
    x_next = np.concatenate(out) if out else np.zeros((0, 8))
    return Dataset(x, tau, x_next, T)
