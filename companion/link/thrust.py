"""Thrust demand encodings: generalised force <-> the normalised axis demands vehicles take.

Pure functions, no I/O, shared by the companion (encoding) and the SITL (decoding). A normalised demand
n in [-1, 1] makes the force of the vehicle's command map: linear, ``n * full_scale`` (a vehicle file's
``[command] full_scale``, by default Table 1's limits), or its thrust table (``[command.table.<axis>]``:
deadband, asymmetry, saturation; :class:`companion.core.thrustmap.ThrustMap`). Wherever a function takes
``full_scale`` it takes either: an array (linear) or a ThrustMap (``VehicleParams.thrust_map``), whose
inverse turns a force into its demand before any encoding. Signs follow ArduSub: x forward, y right,
r clockwise seen from above (psi grows), and throttle / z *up*, so a heave force positive down is a
throttle below neutral.

- RC_CHANNELS_OVERRIDE: ch5 forward, ch6 lateral, ch3 throttle, ch4 yaw; ``1500 + 400 n`` us, rounded to
  1 us (ch3: ``1500 - 400 n``). One microsecond is 1/400 of full scale.
- MANUAL_CONTROL: x, y, r = ``1000 n``; z = ``500 - 500 n`` in 0..1000 (ArduSub's reading of z).
  ArduSub scales it by its joystick gain g (JS_GAIN_DEFAULT, 0.5 by default) before the mixer, so the
  demand n goes out as ``n / g`` (:func:`to_manual_control_gained`), saturating at +-1000: only the
  fraction g of full thrust is reachable that way (:func:`manual_control_reach`).
- DroneCAN esc.RawCommand: ``8191 n`` as int14 per axis (actuator order X, Y, Z, N).
- DroneCAN actuator.ArrayCommand: the force itself (command_type 2, N / N m) as float16.

Every encoder maps a non-finite demand to neutral and saturates at full scale, so no input can make
an out-of-range command.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.core.thrustmap import ThrustMap

PWM_NEUTRAL = 1500
PWM_SPAN = 400
PWM_MIN, PWM_MAX = 1100, 1900
#: RC channel (1-based) of each axis X, Y, Z, N and its sign (throttle is up).
RC_CHANNELS = (5, 6, 3, 4)
RC_SIGNS = (1.0, 1.0, -1.0, 1.0)
MANUAL_SPAN = 1000
RAW_SPAN = 8191
RC_IGNORE = 65535  # UINT16_MAX: leave this channel as it is
RC_RELEASE = 0  # hand the channel back (neutral here)


#: What the encoders take as ``full_scale``: the linear map's force per axis, or a vehicle's ThrustMap.
Scale = np.ndarray | ThrustMap


def scale_of(full_scale) -> Scale:
    """``full_scale`` as the encoders keep it: a ThrustMap as it is, anything else as a float array."""
    return full_scale if isinstance(full_scale, ThrustMap) else np.asarray(full_scale, dtype=float)


def normalise(tau: np.ndarray, full_scale: Scale, bound: float = 1.0) -> np.ndarray:
    """Force [N, N, N, N m] -> demand in [-bound, bound] (``bound`` 1, or ArduSub's joystick gain where
    MANUAL_CONTROL carries it); non-finite entries become 0 (neutral). With a ThrustMap: its inverse (the
    demand whose force is ``tau``, the nearest reachable where beyond reach); with a mixer
    (:class:`companion.core.mixer.MixedThrustMap`) the four axes are solved together."""
    if isinstance(full_scale, ThrustMap):
        return full_scale.demand(tau, bound)
    tau = np.asarray(tau, dtype=float)
    n = np.where(np.isfinite(tau), tau, 0.0) / np.asarray(full_scale, dtype=float)
    return np.clip(n, -bound, bound)


def denormalise(n: np.ndarray, full_scale: Scale) -> np.ndarray:
    """Demand -> the force it makes (saturated at +-1, non-finite entries neutral)."""
    if isinstance(full_scale, ThrustMap):
        return full_scale.force(n)
    n = np.asarray(n, dtype=float)
    return np.clip(np.where(np.isfinite(n), n, 0.0), -1.0, 1.0) * np.asarray(full_scale, dtype=float)


# ----- RC_CHANNELS_OVERRIDE --------------------------------------------------------------------
def to_rc_channels(n: np.ndarray) -> list[int]:
    """Demand (4,) -> the 18 channel fields of RC_CHANNELS_OVERRIDE (unused ones: ignore)."""
    chans = [RC_IGNORE] * 18
    for axis, (ch, sign) in enumerate(zip(RC_CHANNELS, RC_SIGNS)):
        value = float(n[axis]) if np.isfinite(n[axis]) else 0.0
        pwm = int(round(PWM_NEUTRAL + sign * PWM_SPAN * max(-1.0, min(1.0, value))))
        chans[ch - 1] = max(PWM_MIN, min(PWM_MAX, pwm))
    chans[0] = chans[1] = PWM_NEUTRAL  # pitch, roll: neutral (a 4-DOF vehicle)
    return chans


def from_rc_channels(chans: list[int], previous: np.ndarray) -> np.ndarray:
    """Channel fields -> demand; ``65535`` keeps the previous value, ``0`` releases to neutral."""
    out = np.array(previous, dtype=float)
    for axis, (ch, sign) in enumerate(zip(RC_CHANNELS, RC_SIGNS)):
        if ch - 1 >= len(chans):
            continue
        pwm = chans[ch - 1]
        if pwm == RC_IGNORE:
            continue
        if pwm == RC_RELEASE:
            out[axis] = 0.0
            continue
        pwm = max(PWM_MIN, min(PWM_MAX, int(pwm)))
        out[axis] = sign * (pwm - PWM_NEUTRAL) / PWM_SPAN
    return out


# ----- MANUAL_CONTROL ---------------------------------------------------------------------------
def to_manual_control(n: np.ndarray) -> tuple[int, int, int, int]:
    """Demand -> (x, y, z, r) of MANUAL_CONTROL."""
    v = [float(a) if np.isfinite(a) else 0.0 for a in n]
    v = [max(-1.0, min(1.0, a)) for a in v]
    return (int(round(MANUAL_SPAN * v[0])), int(round(MANUAL_SPAN * v[1])),
            int(round(500 - 500 * v[2])), int(round(MANUAL_SPAN * v[3])))


def from_manual_control(x: int, y: int, z: int, r: int) -> np.ndarray:
    return np.clip(np.array([x / MANUAL_SPAN, y / MANUAL_SPAN, (500 - z) / 500.0, r / MANUAL_SPAN]), -1.0, 1.0)


#: ArduSub keeps its joystick gain in [0.1, 1] (ArduSub/joystick.cpp, init_joystick).
JS_GAIN_MIN, JS_GAIN_MAX = 0.1, 1.0


def joystick_gain(gain: float) -> float:
    """The gain ArduSub applies to MANUAL_CONTROL for a JS_GAIN_DEFAULT of ``gain`` (kept in [0.1, 1]);
    ValueError for one that is not a finite number above 0."""
    g = float(gain)
    if not (np.isfinite(g) and g > 0.0):
        raise ValueError(f"joystick gain must be a finite number > 0, got {gain!r}")
    return min(max(g, JS_GAIN_MIN), JS_GAIN_MAX)


def to_manual_control_gained(n: np.ndarray, gain: float) -> tuple[int, int, int, int]:
    """Demand -> the MANUAL_CONTROL that ArduSub, scaling it by its joystick ``gain``, applies as that
    demand: ``n / gain``, saturated at +-1000 (z at 0 / 1000) where the gain cannot reach it."""
    v = np.where(np.isfinite(n), np.asarray(n, dtype=float), 0.0)
    return to_manual_control(np.clip(np.clip(v, -1.0, 1.0) / joystick_gain(gain), -1.0, 1.0))


def from_manual_control_gained(x: int, y: int, z: int, r: int, gain: float) -> np.ndarray:
    """The demand ArduSub applies for a MANUAL_CONTROL: the fields' demand scaled by its joystick ``gain``."""
    return joystick_gain(gain) * from_manual_control(x, y, z, r)


def manual_control_reach(gain: float) -> float:
    """The fraction of full thrust MANUAL_CONTROL reaches at ArduSub's joystick ``gain``."""
    return joystick_gain(gain)


# ----- DroneCAN -----------------------------------------------------------------------------------
def to_raw_command(n: np.ndarray) -> list[int]:
    return [int(round(RAW_SPAN * (max(-1.0, min(1.0, float(a))) if np.isfinite(a) else 0.0))) for a in n]


def from_raw_command(cmd: list[int]) -> np.ndarray:
    out = np.zeros(4)
    for i, c in enumerate(cmd[:4]):
        out[i] = max(-1.0, min(1.0, c / RAW_SPAN))
    return out


@dataclass(frozen=True)
class Encoding:
    """One thrust encoding: what carries it and what the vehicle makes of a demand sent with it.

    Attributes:
        name: the encoding's (and its output transport's) name.
        carrier: the MAVLink message or DroneCAN type that carries it.
        steps: quantisation steps per unit of normalised demand (one step is ``full_scale / steps``).
        back: ``back(n, full_scale)``: the force the vehicle applies for the normalised demand n
            (quantised, saturated).
        decode: ``decode(msg, previous)``: the normalised demand in a received message (MAVLink ones:
            the attributes pymavlink gives it), or None where it is not a MAVLink message.
    """

    name: str
    carrier: str
    steps: float
    back: Callable[[np.ndarray, np.ndarray], np.ndarray]
    decode: Callable[[object, np.ndarray], np.ndarray] | None = None

    def step(self, full_scale: Scale) -> np.ndarray:
        """The force of one step, per axis [N, N, N, N m] (with a thrust table: its steepest segment's)."""
        if isinstance(full_scale, ThrustMap):
            return full_scale.slope / self.steps
        return np.asarray(full_scale, dtype=float) / self.steps


def _rc_decode(msg, previous: np.ndarray) -> np.ndarray:
    return from_rc_channels([getattr(msg, f"chan{i}_raw") for i in range(1, 19)], previous)


#: Every encoding, in the order of the output transports' numbers.
ENCODING_TABLE: dict[str, Encoding] = {e.name: e for e in (
    Encoding("rc_override", "RC_CHANNELS_OVERRIDE", PWM_SPAN,
             lambda n, fs: denormalise(from_rc_channels(to_rc_channels(n), np.zeros(4)), fs), _rc_decode),
    Encoding("manual_control", "MANUAL_CONTROL", MANUAL_SPAN,
             lambda n, fs: denormalise(from_manual_control(*to_manual_control(n)), fs),
             lambda msg, previous: from_manual_control(msg.x, msg.y, msg.z, msg.r)),
    # float16: 11 significant bits, worst case at full scale
    Encoding("can_array", "uavcan.equipment.actuator.ArrayCommand", 2.0**11,
             lambda n, fs: denormalise(n, fs).astype(np.float16).astype(float)),
    Encoding("can_raw", "uavcan.equipment.esc.RawCommand", RAW_SPAN,
             lambda n, fs: denormalise(from_raw_command(to_raw_command(n)), fs)),
)}
#: MAVLink message type -> its encoding (what the SITL decodes).
BY_MESSAGE: dict[str, Encoding] = {e.carrier: e for e in ENCODING_TABLE.values() if e.decode is not None}
ENCODINGS = ("none", *ENCODING_TABLE)


def encoding_by_name(name: str) -> Encoding:
    """The encoding ``name``; ValueError listing the known ones."""
    enc = ENCODING_TABLE.get(name)
    if enc is None:
        raise ValueError(f"unknown encoding {name!r}; known: {', '.join(ENCODINGS)}")
    return enc


def quantisation(full_scale: Scale) -> dict[str, list[float]]:
    """The force of one step of each encoding, per axis [N, N, N, N m]."""
    return {name: enc.step(full_scale).tolist() for name, enc in ENCODING_TABLE.items()}


def round_trip(tau: np.ndarray, encoding: str, full_scale: Scale) -> np.ndarray:
    """The force the vehicle applies for ``tau`` sent with ``encoding`` (quantised, saturated)."""
    if encoding == "none":
        return np.asarray(tau, dtype=float)
    fs = scale_of(full_scale)
    return encoding_by_name(encoding).back(normalise(tau, fs), fs)


class ErrorFeedback:
    """Error-feedback (sigma-delta) quantisation of a demand that is resent several times per tick.

    Each call rounds the demand plus the rounding error carried from the previous call, so the mean of
    the quantised demands over K refreshes is within 1/K of a step of the demand: with 8 samples per
    NN-1 tick, 1 us of PWM (0.5 N of surge) becomes 0.06 N on average over the tick.

    Args:
        steps: quantisation steps per unit of normalised demand, per axis (400 for PWM).
    """

    def __init__(self, steps: np.ndarray) -> None:
        self.steps = np.asarray(steps, dtype=float)
        self.error = np.zeros_like(self.steps)

    def __call__(self, n: np.ndarray) -> np.ndarray:
        n = np.clip(np.where(np.isfinite(n), n, 0.0), -1.0, 1.0)
        v = n * self.steps + self.error
        q = np.clip(np.round(v), -self.steps, self.steps)
        self.error = np.clip(v - q, -1.0, 1.0)
        return q / self.steps

    def reset(self) -> None:
        self.error[:] = 0.0
