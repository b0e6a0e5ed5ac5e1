"""Vehicle parameters of the 4-DOF AUV (Table 1 of Gautam 2024), one immutable validated object."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from companion.core.mixer import MixedThrustMap, Mixer, MixerError
from companion.core.schema import ConfigError, Section
from companion.core.thrustmap import AxisTable, TableError, ThrustMap, check_table

#: State order of eq. (3): NED position, yaw, body-frame surge/sway/heave speeds and yaw rate.
STATE_NAMES = ("x", "y", "z", "psi", "u", "v", "w", "r")
#: Generalised-force order of tau and d: surge, sway, heave force [N], yaw moment [N m].
INPUT_NAMES = ("X", "Y", "Z", "N")
NX = 8
NU = 4
#: The most ESCs a ``[thrusters]`` table may name (ESC indices 0..31; ArduPilot's ESC telemetry has 32 slots).
MAX_MOTORS = 32


@dataclass(frozen=True)
class ThrusterTable:
    """The vehicle's motors and what each does on the 4-DOF axes (``[thrusters]`` of a vehicle file).

    Attributes:
        esc: each motor's ESC index, 0-based, in ArduPilot's motor order (motor 1 = ESC 0 = SERVO1
            with the default servo functions): the index its ESC telemetry (ESC_TELEMETRY_*,
            DroneCAN esc.Status ``esc_index``) carries. Strictly increasing.
        factors: per motor its factors on (X, Y, Z, N): how much of a unit axis demand that motor is
            given (ArduPilot's forward, lateral, -throttle and yaw factors). Z is NED (down positive),
            so a vertical thruster that pushes the vehicle down on a forward output has z = +1 (where
            ArduPilot's throttle factor, up positive, is -1).
    """

    esc: tuple[int, ...]
    factors: tuple[tuple[float, float, float, float], ...]

    def __post_init__(self) -> None:
        if len(self.esc) != len(self.factors) or not self.esc:
            raise ValueError(f"{len(self.esc)} ESC indices for {len(self.factors)} factor rows")
        if any(b <= a for a, b in zip(self.esc, self.esc[1:], strict=False)) or self.esc[0] < 0:
            raise ValueError(f"ESC indices must be >= 0 and strictly increasing, got {self.esc}")

    @classmethod
    def identity(cls) -> ThrusterTable:
        """One motor per axis, ESC i driving axis i (X, Y, Z, N): the paper's vehicle, and the table of
        a vehicle file without ``[thrusters]``."""
        return cls((0, 1, 2, 3), tuple(tuple(1.0 if j == i else 0.0 for j in range(NU))  # type: ignore[misc]
                                        for i in range(NU)))

    @property
    def n_motors(self) -> int:
        return len(self.esc)

    @property
    def matrix(self) -> np.ndarray:
        """(n_motors, 4) factors, read-only: a motor's output share is ``matrix @ axis_demand``."""
        arr = np.array(self.factors, dtype=float).reshape(len(self.esc), NU)
        arr.setflags(write=False)
        return arr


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
        thrust_table: per axis (X, Y, Z, N) its command -> force table ``(demands, forces)`` or None
            (linear by ``full_scale``); ``None`` for all axes linear. See :mod:`companion.core.thrustmap`.
        thrusters: the motors and their axis factors (``[thrusters]``), ``None`` for one motor per axis
            (:meth:`ThrusterTable.identity`); :attr:`motor_table` gives the table either way. Not part of
            :meth:`fingerprint` (see there).
    """

    mass: tuple[float, float, float, float]
    linear_damping: tuple[float, float, float, float]
    quadratic_damping: tuple[float, float, float, float]
    weight: float
    buoyancy: float
    speed_limits: tuple[float, float, float, float]
    thrust_limits: tuple[float, float, float, float]
    full_scale: tuple[float, float, float, float] | None = None
    thrust_table: tuple[AxisTable | None, AxisTable | None, AxisTable | None, AxisTable | None] | None = None
    # Left out of the fingerprint: the table says which motor makes which axis's force (for the ESC
    # telemetry's fault decisions and a mixer), not what force a command makes; the dynamics a model
    # learns are those of the axis forces (thrust_table / full_scale), the same with or without it. With
    # it in, the shipped bluerov2-heavy and ardusub-sitl models (config/models/*/nn1.json, whose
    # meta.vehicle fingerprints are checked on loading) would no longer load for their own vehicles.
    thrusters: ThrusterTable | None = field(default=None, metadata={"fingerprint": False})
    # Left out of the fingerprint for the same reason: the mixer says how the pilot inputs become the
    # axis forces (the encoders' inverse, the SITL's decoder), not how the body moves under them.
    mixer: Mixer | None = field(default=None, metadata={"fingerprint": False})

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
        table = None
        if root.has("command"):
            command = root.section("command")
            if command.has("full_scale") or not command.has("table"):
                full_scale = tuple(command.vector("full_scale", 4, positive=True))
            if command.has("table"):
                table = _tables(command.section("table"), thrusts)
            command.done()
        thrusters = _thrusters(root.section("thrusters")) if root.has("thrusters") else None
        mixer = None
        if root.has("mixer"):
            if thrusters is None:
                raise root.error("mixer", "needs the motors' factors: add a [thrusters] table "
                                          "(per ESC index its factors on x, y, z, n)")
            mixer = _mixer(root.section("mixer"), thrusters, thrusts)
        root.done()
        return cls(masses, linear, quadratic, weight, buoyancy, speeds, thrusts, full_scale,  # type: ignore[arg-type]
                   table, thrusters, mixer)

    def fingerprint(self) -> str:
        """sha256 (hex) over every field of this object, canonically: what a model trained on this vehicle
        records and is checked against when loaded. A field added to the class is included by itself; a
        field at its default value is left out, so an optional field added later does not change the
        fingerprint of a vehicle that does not use it. Fields marked ``fingerprint: False`` in their
        metadata (``thrusters``) are left out too."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.metadata.get("fingerprint", True)
                and (f.default is dataclasses.MISSING or getattr(self, f.name) != f.default)}
        canonical = json.dumps(_plain(data), sort_keys=True, separators=(",", ":"), default=_canonical)
        return hashlib.sha256(canonical.encode()).hexdigest()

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
        """The force of demand +1 per axis (a table's forward force where the axis has one)."""
        fs = np.array(self.full_scale if self.full_scale is not None else self.thrust_limits, dtype=float)
        for i, t in enumerate(self.thrust_table or ()):
            if t is not None:
                fs[i] = t[1][-1]
        fs.setflags(write=False)
        return fs

    @property
    def motor_table(self) -> ThrusterTable:
        """The motors and their axis factors: ``[thrusters]``, or one motor per axis without it."""
        return self.thrusters if self.thrusters is not None else ThrusterTable.identity()

    @cached_property
    def thrust_map(self) -> ThrustMap:
        """The command <-> force map of every axis (what the encoders and the SITL's decoder use)."""
        fs = tuple(float(v) for v in self.full_scale_array)
        if self.mixer is not None:
            return MixedThrustMap(fs, self.thrust_table or (None,) * 4, self.mixer)  # type: ignore[arg-type]
        return ThrustMap(fs, self.thrust_table or (None,) * 4)  # type: ignore[arg-type]


#: Axis keys of ``[command.table.<axis>]``, in the order X, Y, Z, N.
TABLE_AXES = ("x", "y", "z", "n")


def _tables(section: Section, limits: tuple[float, ...]) -> tuple[AxisTable | None, ...]:
    """``[command.table]``: per axis ``demand = [...]``, ``force = [...]`` (axes left out stay linear).

    A table must reach the axis's thrust limit both ways, or the controller would plan forces that the
    thrusters cannot make."""
    out: list[AxisTable | None] = []
    for axis, limit in zip(TABLE_AXES, limits, strict=True):
        if not section.has(axis):
            section.raw(axis, None)
            out.append(None)
            continue
        sub = section.section(axis)
        demand, force = sub.raw("demand"), sub.raw("force")
        for name, value in (("demand", demand), ("force", force)):
            if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int | float)
                                                 for v in value):
                raise sub.error(name, f"expected a list of numbers, got {value!r}")
        try:
            table = check_table(demand, force)
        except TableError as exc:
            raise sub.error(exc.field, str(exc)) from None
        if table[1][-1] < limit or -table[1][0] < limit:
            raise sub.error("force", f"reaches {table[1][-1]:g} forward and {-table[1][0]:g} reverse, "
                                     f"short of limits.thrust.{axis} = {limit:g}")
        sub.done()
        out.append(table)
    section.done()
    return tuple(out)


_ESC_KEY = re.compile(r"(0|[1-9][0-9]?)")


def _thrusters(section: Section) -> ThrusterTable:
    """``[thrusters]``: per motor ``<ESC index> = [x, y, z, n]`` (its factors on the four axes).

    Each motor must move at least one axis, and each axis must have at least one motor: an axis that no
    motor drives could never be reported failed or degraded, and its thrust limit would be a fiction."""
    keys = section.keys()
    if not keys:
        raise ConfigError(section.source, section.prefix, "is empty: give one `<ESC index> = [x, y, z, n]` "
                                                          "per motor, or leave the table out (one motor per axis)")
    rows: list[tuple[int, tuple[float, ...]]] = []
    for key in keys:
        if not _ESC_KEY.fullmatch(key) or int(key) >= MAX_MOTORS:
            raise section.error(key, f"not an ESC index: the keys of [thrusters] are ESC indices 0..{MAX_MOTORS - 1} "
                                     "(0-based, ArduPilot's motor order), e.g. `0 = [1.0, 0.0, 0.0, 0.0]`")
        factors = section.vector(key, NU)
        if not any(factors):
            raise section.error(key, "moves none of x, y, z, n (all factors 0): leave the motor out")
        rows.append((int(key), factors))
    section.done()
    rows.sort()
    matrix = np.array([f for _, f in rows])
    for j, axis in enumerate(TABLE_AXES):
        if not np.any(matrix[:, j]):
            raise ConfigError(section.source, section.prefix, f"no motor drives axis {axis} (every factor {j} is 0)")
    return ThrusterTable(tuple(i for i, _ in rows), tuple(f for _, f in rows))  # type: ignore[arg-type]


def _mixer(section: Section, thrusters: ThrusterTable, limits: tuple[float, ...]) -> Mixer:
    """``[mixer]``: ArduSub's mixer and the per-thruster o|o| curve over the ``[thrusters]`` factors
    (:mod:`companion.core.mixer`). It must reach every axis's thrust limit with a pure demand."""
    frame = section.string("frame", choices=("vectored",))
    thrust = section.number("thrust", positive=True)
    yaw_arm = section.number("yaw_arm", positive=True)
    deadzone = section.number("deadzone", 0.0, nonnegative=True, maximum=0.5)
    fv_coupling = section.number("fv_coupling", 1.0, nonnegative=True)
    try:
        mixer = Mixer(thrusters.esc, thrusters.factors, thrust, yaw_arm, deadzone, fv_coupling, frame)
    except MixerError as exc:
        raise section.error(exc.field, str(exc)) from None
    full = mixer.full_scale
    for axis, limit, reach in zip(TABLE_AXES, limits, full, strict=True):
        if reach < limit:
            raise section.error("thrust", f"a pure {axis} demand reaches {reach:g}, short of "
                                          f"limits.thrust.{axis} = {limit:g}")
    section.done()
    return mixer


def _plain(value: Any) -> Any:
    """Dataclasses (nested ones too) as dicts, tuples as lists: what json writes."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _canonical(value: Any) -> Any:
    """JSON for what ``dataclasses.asdict`` leaves as is (numpy arrays and scalars, objects with fields)."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if hasattr(value, "__dict__"):
        return vars(value)
    raise TypeError(f"cannot fingerprint a {type(value).__name__}")


def _ro(values: tuple[float, ...]) -> np.ndarray:
    arr = np.array(values, dtype=float)
    arr.setflags(write=False)
    return arr
