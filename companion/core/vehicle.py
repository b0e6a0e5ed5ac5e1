"""Vehicle parameters of the 4-DOF AUV (Table 1 of Gautam 2024), one immutable validated object."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core.schema import Section

#: State order of eq. (3): NED position, yaw, body-frame surge/sway/heave speeds and yaw rate.
STATE_NAMES = ("x", "y", "z", "psi", "u", "v", "w", "r")
#: Generalised-force order of tau and d: surge, sway, heave force [N], yaw moment [N m].
INPUT_NAMES = ("X", "Y", "Z", "N")
NX = 8
NU = 4


@dataclass(frozen=True)
class VehicleParams:
    """Mass, damping, restoring and limit parameters of eq. (2)-(4), SI units.

    Attributes:
        mass: (m_X, m_Y, m_Z, I_Z) in [kg, kg, kg, kg m^2], added mass included.
        linear_damping: (X_u, Y_v, Z_w, N_r), each <= 0.
        quadratic_damping: (X_u|u|, Y_v|v|, Z_w|w|, N_r|r|), each <= 0.
        weight: W in [N].
        buoyancy: B in [N].
        speed_limits: (u_max, v_max, w_max, r_max) of (4b) in [m/s, m/s, m/s, rad/s].
        thrust_limits: (tau_X, tau_Y, tau_Z, tau_N) maxima of (4a) in [N, N, N, N m].
        full_scale: the generalised force of a full-scale normalised demand (+-1: PWM 1100/1900 µs,
            MANUAL_CONTROL +-1000) per axis, [N, N, N, N m]; ``None`` means the thrust limits.
    """

    mass: tuple[float, float, float, float]
    linear_damping: tuple[float, float, float, float]
    quadratic_damping: tuple[float, float, float, float]
    weight: float
    buoyancy: float
    speed_limits: tuple[float, float, float, float]
    thrust_limits: tuple[float, float, float, float]
    full_scale: tuple[float, float, float, float] | None = None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<vehicle>") -> VehicleParams:
        """Validate a parsed ``vehicle.toml``; errors name the key and ``source``."""
        root = Section(data, source)
        mass = root.section("mass")
        masses = tuple(mass.number(k, positive=True) for k in ("m_x", "m_y", "m_z", "i_z"))
        mass.done()
        damping = root.section("damping")
        lin = damping.section("linear")
        linear = tuple(lin.number(k, nonpositive=True) for k in ("x_u", "y_v", "z_w", "n_r"))
        lin.done()
        quad = damping.section("quadratic")
        quadratic = tuple(quad.number(k, nonpositive=True) for k in ("x_uu", "y_vv", "z_ww", "n_rr"))
        quad.done()
        damping.done()
        restoring = root.section("restoring")
        weight = restoring.number("weight", positive=True)
        buoyancy = restoring.number("buoyancy", positive=True)
        restoring.done()
        limits = root.section("limits")
        speed = limits.section("speed")
        speeds = tuple(speed.number(k, positive=True) for k in ("u", "v", "w", "r"))
        speed.done()
        thrust = limits.section("thrust")
        thrusts = tuple(thrust.number(k, positive=True) for k in ("x", "y", "z", "n"))
        thrust.done()
        limits.done()
        full_scale = None
        if root.has("command"):
            command = root.section("command")
            full_scale = tuple(command.vector("full_scale", 4, positive=True))
            command.done()
        root.done()
        return cls(masses, linear, quadratic, weight, buoyancy, speeds, thrusts, full_scale)  # type: ignore[arg-type]

    # Arrays used by the dynamics (fresh read-only copies keep the object immutable).
    @property
    def mass_array(self) -> np.ndarray:
        return _ro(self.mass)

    @property
    def linear_damping_array(self) -> np.ndarray:
        return _ro(self.linear_damping)

    @property
    def quadratic_damping_array(self) -> np.ndarray:
        return _ro(self.quadratic_damping)

    @property
    def speed_limit_array(self) -> np.ndarray:
        return _ro(self.speed_limits)

    @property
    def thrust_limit_array(self) -> np.ndarray:
        return _ro(self.thrust_limits)

    @property
    def full_scale_array(self) -> np.ndarray:
        return _ro(self.full_scale if self.full_scale is not None else self.thrust_limits)


def _ro(values: tuple[float, ...]) -> np.ndarray:
    arr = np.array(values, dtype=float)
    arr.setflags(write=False)
    return arr
