"""ArduSub's vectored mixer and the per-thruster o|o| curve, forward and inverted together.

Where thrusters are shared by several axes (a vectored frame's four horizontal thrusters make surge,
sway and yaw), force is not a per-axis function of the demand: each thruster makes ``thrust * o|o|``
of its own output ``o``, and the outputs are sums of the axis demands. A per-axis table then fits pure
commands only (ArduSub's SITL: the yaw moment per unit of yaw demand grows with the surge demand).
:class:`Mixer` is the whole chain of one such vehicle, from the pilot inputs to the body force:

1. ArduSub's mixer for the vectored frame (ArduPilot ``libraries/AP_Motors/AP_Motors6DOF.cpp``,
   ``AP_Motors6DOF::output_armed_stabilizing_vectored``): per motor ``i``, with the pilot inputs
   forward ``n_x``, lateral ``n_y``, throttle ``t = -n_z`` (throttle is up, our z down) and yaw
   ``n_n``, each in [-1, 1]::

       o_i = clip(yaw_i n_n + forward_i f_i + lateral_i n_y + throttle_i t, -1, 1)

   with no scaling when outputs exceed 1 (each output is constrained on its own, unlike
   ``output_armed_stabilizing_vectored_6dof``, which divides by the largest). ``f_i`` is the forward
   input, except on the "rear" thrusters of the direction of travel (``forward_coupling_direction``
   ``{-1, -1, 1, 1}`` by motor number: motors 1, 2 when going back, 3, 4 when going forward), where it is limited to
   ``+-(1 - MOT_FV_CPLNG_K |t|)`` (the forward/vertical coupling; MOT_FV_CPLNG_K is 1 by default).
   Roll and pitch inputs are neutral (a 4-DOF vehicle in MANUAL).
2. The thrusters of ``libraries/SITL/SIM_Submarine.cpp`` (``Submarine::calculate_forces``): output
   ``o = (PWM - 1500) / 400``, nothing where ``1475 <= PWM <= 1525`` (the ESC deadzone, ``|o| <=
   deadzone``), else ``thrust * o|o|`` along the thruster's direction, which the SITL takes from the
   same factors as the mixer (``linear = (forward, lateral, -throttle)``, the yaw moment ``yaw *
   thrust * thruster_mount_radius``).

With the factors as a vehicle file's ``[thrusters]`` gives them, ``A_i = (forward_i, lateral_i, -throttle_i,
yaw_i)`` on (X, Y, Z down, N), the outputs are ``o = clip(A n)`` and ``force(n) = thrust * sum_i D_i g(o_i)``
with ``D_i = A_i * (1, 1, 1, yaw_arm)`` and ``g`` the curve with its deadzone.

The inverse, :meth:`Mixer.demand`, is a small bounded Levenberg-Marquardt solve of the four pilot inputs
for the force (X, Y, Z, N), each axis's residual weighted by its pure-axis full-scale force. It starts
from the pure-axis inverse (``sign(tau) sqrt(|tau| / full)``, exact where one axis is commanded) and
keeps every iterate in [-bound, bound] (projected steps; ``bound`` is 1, or ArduSub's joystick gain
where MANUAL_CONTROL is the transport); where that stalls (a saturated thruster has no gradient) it
solves again from the solution of the curve continued past full output, and keeps the better. At most
``MAX_ITERATIONS`` steps per pass, deterministic. It solves the smooth curve (no deadzone): a thruster
left inside its deadzone loses at most ``thrust * deadzone^2`` (0.20 N for ArduSub's SITL). Every force
that the thrusters make with none saturated (every force within the shipped thrust limits) is found to
1e-6 of full scale; one beyond reach gets the nearest reachable one in the weighted least-squares sense
(where several thrusters saturate together and the coupling limit acts, a local one: a few per cent of
full scale off, far outside any shipped limit); zero or non-finite input gives neutral, a force beyond
100 x full scale is taken at 100 x along its direction, and the result is never NaN.

Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.core.thrustmap import ThrustMap

#: The mixer frames :class:`Mixer` implements (ArduSub FRAME_CONFIG names).
FRAMES = ("vectored",)
#: LM iterations at most per solve, and the weighted squared residual at which it stops.
MAX_ITERATIONS = 40
TOLERANCE = 1e-18
#: Microseconds of PWM per unit of a motor's output (1500 +- 400 us: ArduSub's motors).
PWM_PER_UNIT = 400.0


class MixerError(ValueError):
    """A mixer description that cannot be; ``field`` names the offending key."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


#: ArduSub's ``forward_coupling_direction`` of the vectored frame, by motor number (0-based).
VECTORED_COUPLING = (-1.0, -1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Mixer:
    """ArduSub's vectored mixer followed by the per-thruster o|o| curve (see the module's notes).

    Attributes:
        motors: each motor's number, 0-based (ArduPilot's motor order: the ESC index of a vehicle file's
            ``[thrusters]``), strictly increasing.
        factors: per motor its factors on (X, Y, Z down, N): ArduSub's forward, lateral, -throttle and
            yaw factors (AP_Motors6DOF setup_motors), which the SITL also takes for the thruster's
            direction (``[thrusters]`` of the vehicle file).
        thrust: force of one thruster at output +-1 [N].
        yaw_arm: the thrusters' distance from the centre for the yaw moment [m].
        deadzone: the |output| at or below which a thruster makes nothing.
        fv_coupling: MOT_FV_CPLNG_K (the forward/vertical coupling of the vectored frame).
        frame: the mixer ("vectored": ``output_armed_stabilizing_vectored``).
    """

    motors: tuple[int, ...]
    factors: tuple[tuple[float, float, float, float], ...]
    thrust: float
    yaw_arm: float
    deadzone: float = 0.0
    fv_coupling: float = 1.0
    frame: str = "vectored"

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise MixerError("frame", f"unknown mixer frame {self.frame!r}; known: {', '.join(FRAMES)}")
        a = np.array(self.factors, dtype=float)
        if a.ndim != 2 or a.shape[1] != 4 or a.shape[0] == 0 or not np.all(np.isfinite(a)):
            raise MixerError("factors", f"expected one row of 4 finite factors per motor, got {self.factors!r}")
        if len(self.motors) != a.shape[0]:
            raise MixerError("motors", f"{len(self.motors)} motor numbers for {a.shape[0]} factor rows")
        if any(b <= m for m, b in zip(self.motors, self.motors[1:])) or min(self.motors) < 0:
            raise MixerError("motors", f"must be >= 0 and strictly increasing, got {self.motors!r}")
        for name, value, ok, what in (("thrust", self.thrust, self.thrust > 0, "> 0"),
                                      ("yaw_arm", self.yaw_arm, self.yaw_arm > 0, "> 0"),
                                      ("deadzone", self.deadzone, 0 <= self.deadzone < 1, "in [0, 1)"),
                                      ("fv_coupling", self.fv_coupling, self.fv_coupling >= 0, ">= 0")):
            if not (np.isfinite(value) and ok):
                raise MixerError(name, f"must be a finite number {what}, got {value!r}")
        # o = A @ n for n = (n_x, n_y, n_z down, n_n); the force of a unit output along D (X, Y, Z down, N).
        d = a * np.array([1.0, 1.0, 1.0, self.yaw_arm])
        o = np.clip(a, -1.0, 1.0)  # each motor's output for a pure demand +1 on each axis
        full = self.thrust * np.sum(d * o * np.abs(o), axis=0)
        for i, name in enumerate(("x", "y", "z", "n")):
            if full[i] <= 0:
                raise MixerError("factors", f"no motor drives axis {name} (every factor {i} is 0)")
        coupled = np.array([VECTORED_COUPLING[m] if m < len(VECTORED_COUPLING) else 0.0 for m in self.motors])
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_d", d)
        object.__setattr__(self, "_coupled", coupled)
        object.__setattr__(self, "_full", full)
        object.__setattr__(self, "_last", None)

    @property
    def count(self) -> int:
        """The number of motors."""
        return int(self._a.shape[0])  # type: ignore[attr-defined]

    @property
    def full_scale(self) -> np.ndarray:
        """The force of a pure demand +1 per axis (X, Y, Z, N), deadzone and coupling aside."""
        return self._full.copy()  # type: ignore[attr-defined]

    @property
    def slope(self) -> np.ndarray:
        """The most one axis's force changes per unit of every input at once (X, Y, Z, N): ``2 thrust
        sum_i |D_i| sum_k |A_ik|`` (the curve's slope at full output); one quantisation step of each
        input moves the force at most this over the steps."""
        a, d = self._a, self._d  # type: ignore[attr-defined]
        return 2.0 * self.thrust * (np.abs(d).T @ np.sum(np.abs(a), axis=1))

    @property
    def deadzone_loss(self) -> np.ndarray:
        """The most the deadzone takes from each axis's force against the smooth curve the inverse
        solves: every motor's ``thrust * deadzone^2`` along its direction (X, Y, Z, N)."""
        return self.thrust * self.deadzone**2 * np.sum(np.abs(self._d), axis=0)  # type: ignore[attr-defined]

    # ----- forward ------------------------------------------------------------------------------
    def outputs(self, n: np.ndarray) -> np.ndarray:
        """Pilot inputs (n_x, n_y, n_z down, n_n) -> each motor's output in [-1, 1] (ArduSub's mixer).
        ArduSub's inputs come in whole microseconds of PWM (RC channels; MANUAL_CONTROL is made into
        them), so its outputs are whole microseconds too, 1500 + 400 o as an integer; where the sum in
        binary lands a hair off one (28 - 84 + 31 = -25 us as -0.0625000000001, just outside the
        deadzone: 0.2 N where ArduSub has none) it is put on it."""
        n = np.asarray(n, dtype=float)
        n = np.clip(np.where(np.isfinite(n), n, 0.0), -1.0, 1.0)
        o = np.clip(self._columns(n) @ np.ones(4), -1.0, 1.0)
        us = PWM_PER_UNIT * o
        whole = np.round(us)
        return np.where(np.abs(us - whole) < 1e-9 * PWM_PER_UNIT, whole / PWM_PER_UNIT, o)

    def _columns(self, n: np.ndarray) -> np.ndarray:
        """(motors, 4): each motor's output split by axis, the forward input limited by the coupling."""
        a = self._a  # type: ignore[attr-defined]
        fwd = np.full(a.shape[0], n[0])
        if n[0] != 0.0:
            limit = max(0.0, 1.0 - self.fv_coupling * min(1.0, abs(n[2])))
            rear = (self._coupled != 0) & ((n[0] < 0) == (self._coupled < 0))  # type: ignore[attr-defined]
            fwd[rear] = np.clip(n[0], -limit, limit)
        cols = a * n
        cols[:, 0] = a[:, 0] * fwd
        return cols

    def thruster_forces(self, outputs: np.ndarray) -> np.ndarray:
        """Each motor's thrust [N] for its output: ``thrust * o|o|``, 0 inside the deadzone."""
        o = np.asarray(outputs, dtype=float)
        return np.where(np.abs(o) <= self.deadzone, 0.0, self.thrust * o * np.abs(o))

    def force(self, n: np.ndarray) -> np.ndarray:
        """Pilot inputs (4,) -> the body force (X, Y, Z down, N) that ArduSub's SITL makes of them."""
        return self.thruster_forces(self.outputs(n)) @ self._d  # type: ignore[attr-defined]

    # ----- inverse ------------------------------------------------------------------------------
    def _smooth(self, n: np.ndarray, clip: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The force without the deadzone and its Jacobian (4 x 4) at ``n``; ``clip=False``: with the
        curve continued past output 1 (a surrogate without the saturation's flat gradient)."""
        cols = self._columns(n)
        raw = cols @ np.ones(4)
        o = np.clip(raw, -1.0, 1.0) if clip else raw
        force = (self.thrust * o * np.abs(o)) @ self._d  # type: ignore[attr-defined]
        do_dn = self._a * (np.abs(raw) < 1.0)[:, None] if clip else self._a.copy()  # type: ignore[attr-defined]
        if n[0] != 0.0:  # a limited forward input does not follow n_x
            limited = cols[:, 0] != self._a[:, 0] * n[0]  # type: ignore[attr-defined]
            do_dn[limited, 0] = 0.0
        jac = self._d.T @ ((2.0 * self.thrust * np.abs(o))[:, None] * do_dn)  # type: ignore[attr-defined]
        return force, jac

    def demand(self, tau: np.ndarray, bound: float = 1.0) -> np.ndarray:
        """Force (X, Y, Z down, N) -> the pilot inputs in [-bound, bound] whose force is nearest it."""
        tau = np.asarray(tau, dtype=float)
        tau = np.where(np.isfinite(tau), tau, 0.0)
        bound = float(bound)
        if not (np.isfinite(bound) and 0.0 < bound <= 1.0):
            raise ValueError(f"bound must be in (0, 1], got {bound!r}")
        if not np.any(tau):
            return np.zeros(4)
        reach = float(np.max(np.abs(tau) / self._full))  # type: ignore[attr-defined]
        if reach > 100.0:  # far beyond reach (1e300): its direction, at 100 x full scale, keeps the sums finite
            tau = tau * (100.0 / reach)
        last = self._last  # type: ignore[attr-defined]
        if last is not None and last[1] == bound and np.array_equal(last[0], tau):
            return last[2].copy()  # the encoders resend one tick's force several times
        n = self._solve(tau, bound)
        object.__setattr__(self, "_last", (tau.copy(), bound, n.copy()))
        return n

    def _solve(self, tau: np.ndarray, bound: float) -> np.ndarray:
        """LM from the pure-axis inverse; where that stalls (a saturated motor has no gradient), LM again
        from the solution of the curve continued past full output, clipped: the better is kept."""
        full = self._full  # type: ignore[attr-defined]
        n0 = np.clip(np.sign(tau) * np.sqrt(np.abs(tau) / full), -bound, bound)
        n, cost = self._lm(n0, tau, bound, True)
        if cost > TOLERANCE:
            m, _ = self._lm(n0, tau, bound, False)
            m, c = self._lm(m, tau, bound, True)
            if c < cost:
                n, cost = m, c
        return n

    def _lm(self, n: np.ndarray, tau: np.ndarray, bound: float, clip: bool) -> tuple[np.ndarray, float]:
        """Levenberg-Marquardt in the box [-bound, bound] (projected steps), at most MAX_ITERATIONS."""
        w = 1.0 / self._full  # type: ignore[attr-defined]
        force, jac = self._smooth(n, clip)
        r = (force - tau) * w
        cost = float(r @ r)
        lam = 1e-3
        for _ in range(MAX_ITERATIONS):
            if cost <= TOLERANCE:
                break
            j = jac * w[:, None]
            jtj = j.T @ j
            g = j.T @ r
            step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj)) + 1e-9 * np.eye(4), -g)
            trial = np.clip(n + step, -bound, bound)
            f_t, jac_t = self._smooth(trial, clip)
            r_t = (f_t - tau) * w
            c_t = float(r_t @ r_t)
            if c_t < cost:
                moved = float(np.max(np.abs(trial - n)))
                n, jac, r, cost = trial, jac_t, r_t, c_t
                lam = max(lam / 3.0, 1e-9)
                if moved < 1e-12:
                    break
            else:
                lam *= 4.0
                if lam > 1e8:
                    break
        return n, cost


@dataclass(frozen=True)
class MixedThrustMap(ThrustMap):
    """A :class:`ThrustMap` whose force and inverse are a :class:`Mixer`'s (the axes together).

    The per-axis tables (or full scale) stay for what describes one axis at a time: the force of a pure
    demand (:attr:`forward`, :attr:`reverse`) and the steepest force per unit of demand (:attr:`slope`,
    one quantisation step); :meth:`force` and :meth:`demand` are the mixer's."""

    mixer: Mixer | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.mixer, Mixer):
            raise ValueError(f"mixer must be a Mixer, got {self.mixer!r}")
        object.__setattr__(self, "_linear", False)

    def force(self, n: np.ndarray) -> np.ndarray:
        return self.mixer.force(n)  # type: ignore[union-attr]

    def demand(self, tau: np.ndarray, bound: float = 1.0) -> np.ndarray:
        return self.mixer.demand(tau, bound)  # type: ignore[union-attr]

    @property
    def slope(self) -> np.ndarray:
        """The steepest force per unit of demand per axis: the tables' (their deadband's edge) or the
        mixer's, all inputs moving together, whichever is larger."""
        return np.maximum(super().slope, self.mixer.slope)  # type: ignore[union-attr]

    @property
    def forward(self) -> np.ndarray:
        return np.array([self.mixer.force(np.eye(4)[i])[i] for i in range(4)])  # type: ignore[union-attr]

    @property
    def reverse(self) -> np.ndarray:
        return np.array([-self.mixer.force(-np.eye(4)[i])[i] for i in range(4)])  # type: ignore[union-attr]
