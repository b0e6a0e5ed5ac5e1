"""The SITL plant: the accurate model of eq. (3) with the scenario's disturbance and thruster faults.

The boundary is two plain things, as in ArduPilot's SITL: the thrust demand in, the state out.
The plant integrates with fixed-step RK4 (default h = 1/64 s, within 1e-5 of solve_ivp over a 1 s
step; see tests), holding the demand over each call and the disturbance over each substep. 1/64 s
divides every control period and state interval used here exactly (1 s, 0.25 s, 0.125 s), so the
in-process simulation and the SITL integrate on the same grid and give the same plant trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.core.dynamics import Dynamics
from companion.core.integrators import rk4_step, substeps
from companion.core.vehicle import VehicleParams
from sitl.disturbance import Disturbance
from sitl.faults import ThrusterFault, apply_faults


@dataclass
class PlantStep:
    """What one step did: the thrust the thrusters produced and the mean disturbance applied."""

    tau_applied: np.ndarray
    disturbance: np.ndarray


@dataclass
class Plant:
    params: VehicleParams
    disturbance: Disturbance = field(default_factory=Disturbance)
    faults: tuple[ThrusterFault, ...] = ()
    h: float = 1.0 / 64.0
    x0: np.ndarray = field(default_factory=lambda: np.zeros(8))

    def __post_init__(self) -> None:
        self.dynamics = Dynamics(self.params)
        self.reset()

    def reset(self, x0: np.ndarray | None = None) -> np.ndarray:
        if x0 is not None:
            self.x0 = np.asarray(x0, dtype=float).copy()
        self.x = self.x0.copy()
        self.t = 0.0
        return self.x.copy()

    def step(self, tau: np.ndarray, duration: float) -> PlantStep:
        """Advance ``duration`` [s] with thrust demand ``tau`` held (saturated to the thruster limits)."""
        lim = self.params.thrust_limit_array
        demand = np.clip(np.nan_to_num(np.asarray(tau, dtype=float)), -lim, lim)
        n = substeps(duration, self.h)
        h = duration / n
        d_sum = np.zeros(4)
        t0 = self.t
        tau_now = apply_faults(demand, self.faults, t0)
        for i in range(n):
            t = t0 + i * h  # from the step's start, so the clock does not drift over long runs
            d = self.disturbance(t)
            tau_now = apply_faults(demand, self.faults, t)
            self.x = rk4_step(self.dynamics, self.x, tau_now + d, h)
            d_sum += d
        self.t = t0 + duration
        return PlantStep(tau_now, d_sum / n)
