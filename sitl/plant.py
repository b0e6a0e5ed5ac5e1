"""The SITL plant: the accurate model of eq. (3) with the scenario's disturbance and thruster faults.

The boundary is two plain things, as in ArduPilot's SITL: the thrust demand in, the state out.
The plant integrates with fixed-step RK4 (default h = 1/64 s, within 1e-5 of solve_ivp over a 1 s
step; see tests), holding the demand over each call and the disturbance over each substep. 1/64 s
divides every control period and state interval used here exactly (1 s, 0.25 s, 0.125 s), so the
in-process simulation and the SITL integrate on the same grid and give the same plant trajectory.

The surface. Eq. (3) has no surface: a positively buoyant vehicle left alone rises through z = 0 and
on into the air. The plant (only the plant: the controller's model and the networks keep eq. (3))
takes z as the depth of the hull's top and the hull as a horizontal cylinder of diameter
``hull_height`` (default :data:`HULL_HEIGHT_M`). Its submerged fraction s is 1 for z >= 0 and falls
smoothly (C1) to 0 at z = -hull_height; the water's forces act on the submerged part: buoyancy is
s B, and the damping, the thrust and the disturbance are scaled by s, while the weight W stays whole.
So the restoring force W - s B changes sign at the surface: an unpowered vehicle with B > W floats
at s = W / B (3.8 mm of the hull out of the water for Table 1's vehicle and 0.2 m), and no thrust
lifts it clear (thrust needs water; full heave thrust up holds it at s = 0.65, z = -0.076 m). The
masses (added mass included) stay those of the submerged hull. For z >= 0 at every RK4 stage the
plant computes eq. (3) exactly as before, bit for bit, so every run that stays submerged is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.dynamics import Dynamics
from companion.core.integrators import rk4_step, substeps
from companion.core.vehicle import VehicleParams
from sitl.disturbance import Disturbance
from sitl.faults import ThrusterFault, apply_faults

#: The hull's height [m]: the diameter of a horizontal cylinder displacing Table 1's B = 345 N of sea
#: water (0.034 m^3: 1.09 m long at 0.2 m), a 35 kg torpedo-shaped vehicle (m_y = m_z: axisymmetric)
#: such as a REMUS 100 (0.19 m, 37 kg). z is the depth of its top: z >= 0 is fully submerged.
HULL_HEIGHT_M = 0.2


def submerged_fraction(z: np.ndarray | float, hull_height: float = HULL_HEIGHT_M) -> np.ndarray:
    """The fraction of the hull's volume below the surface, at depth ``z`` of its top [m] (z down).

    The hull is a horizontal cylinder of diameter ``hull_height``: the fraction is the area of the
    circular segment below the waterline over the circle's: exactly 1 for z >= 0, exactly 0 for
    z <= -hull_height, continuous with its derivative in between (the waterline's chord is 0 at both).
    """
    z = np.asarray(z, dtype=float)
    zeta = np.clip((z + hull_height) / hull_height, 0.0, 1.0)  # submerged height / hull height
    theta = 2.0 * np.arccos(1.0 - 2.0 * zeta)  # the segment's angle
    s = np.clip((theta - np.sin(theta)) / (2.0 * np.pi), 0.0, 1.0)
    return np.where(z >= 0.0, 1.0, np.where(zeta <= 0.0, 0.0, s))


def _fraction(z: float, hull_height: float) -> float:
    """:func:`submerged_fraction` of one depth."""
    if z >= 0.0:
        return 1.0
    zeta = (z + hull_height) / hull_height
    if zeta <= 0.0:
        return 0.0
    theta = 2.0 * math.acos(1.0 - 2.0 * zeta)
    return min(1.0, max(0.0, (theta - math.sin(theta)) / (2.0 * math.pi)))


class SurfaceDynamics:
    """Eq. (3) with the surface (see the module docstring): ``f(x, tau + d)`` like :class:`Dynamics`.

    Where the hull is under water (z >= 0) it is :class:`Dynamics` itself, bit for bit. Above, the
    water's share of eq. (2)'s right-hand side, s (D(nu) nu + tau + d) + W - s B, is handed to eq. (3)
    as the input that gives it: s (tau + d) + (s - 1) D(nu) nu + (1 - s) B on heave.
    """

    def __init__(self, params: VehicleParams, hull_height: float = HULL_HEIGHT_M) -> None:
        if not (isinstance(hull_height, (int, float)) and np.isfinite(hull_height) and hull_height > 0):
            raise ValueError(f"hull_height must be a positive number of metres, got {hull_height!r}")
        self.params = params
        self.hull_height = float(hull_height)
        self.dynamics = Dynamics(params)
        self._lin = params.linear_damping_array
        self._quad = params.quadratic_damping_array
        self._buoyancy = np.array([0.0, 0.0, params.buoyancy, 0.0])

    def __call__(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:  # the plant's own case: one state, its fraction by math (numpy costs 40 % more here)
            z = float(x[2])
            if not z < 0.0:  # submerged (and a NaN state: eq. (3) as before)
                return self.dynamics(x, tau)
            s = _fraction(z, self.hull_height)
        else:
            if not np.any(x[..., 2] < 0.0):
                return self.dynamics(x, tau)
            s = submerged_fraction(x[..., 2], self.hull_height)[..., None]
        nu = x[..., 4:8]
        damping = (self._lin + self._quad * np.abs(nu)) * nu
        tau_water = s * np.asarray(tau, dtype=float) + (s - 1.0) * damping + (1.0 - s) * self._buoyancy
        return self.dynamics(x, tau_water)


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
    #: The hull's height [m] (z is the depth of its top; module docstring): the surface zone is
    #: -hull_height < z < 0.
    hull_height: float = HULL_HEIGHT_M

    def __post_init__(self) -> None:
        self.dynamics = SurfaceDynamics(self.params, self.hull_height)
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
