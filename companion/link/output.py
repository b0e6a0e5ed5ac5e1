"""Output transports: how the tick's thrust reaches the vehicle. A registry, like the QP backends.

Each transport takes the force tau (4,) [N, N, N, N m], encodes it in its message (see
:mod:`companion.link.thrust`) and sends it; :meth:`Output.applied` says what the vehicle will apply
after the encoding's quantisation, so the logs show the thrust actually commanded.

:data:`TRANSPORT_TABLE` is the registry: each transport once, with its name, its fixed number (the
ground station's ``OUT_TRANSPORT``; never reused, so a saved value keeps its meaning), its encoding
(quantisation included) and its factory. To add one: write a class with ``send``, ``applied`` and
``close`` and an entry with the next free number (docs/transports.md); the parameter table, the
configuration's choices and :func:`make_output` read it from here.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from companion.link import thrust
from companion.link.mavlink import Endpoint


class Output(Protocol):
    name: str

    def send(self, tau: np.ndarray) -> None: ...

    def applied(self, tau: np.ndarray) -> np.ndarray: ...

    def release(self) -> None: ...

    def close(self) -> None: ...


#: How long the neutral override stands before the release: ArduSub must run its RC update on it
#: (measured against its SITL: a release 1 ms after the neutral left the last thrust latched) [s].
RELEASE_SETTLE_S = 0.1


def release_overrides(ep: Endpoint, target: tuple[int, int], settle_s: float = RELEASE_SETTLE_S) -> None:
    """Give the channels back: one RC_CHANNELS_OVERRIDE at neutral, then one with channels 1-8 at 0
    (MAVLink's "release this channel back to the RC radio", as ArduPilot's handler takes it; it also
    ends what MANUAL_CONTROL set, which ArduSub applies as overrides), channels 9-18 untouched.

    Why neutral first: on a vehicle without an RC receiver (a BlueROV2's pilot is MAVLink only)
    ArduPilot keeps a released channel's last value (RC_Channel::update has nothing else to read), so
    a bare release would leave the companion's last thrust applied until ArduSub's own failsafe. The
    neutral is sent once and stands ``settle_s`` (the caller's thread waits), never refreshed: the
    pilot's next input takes the channels."""
    neutral = thrust.to_rc_channels([0.0, 0.0, 0.0, 0.0])
    ep.send(ep.encoder.rc_channels_override_encode(target[0], target[1], *neutral))
    if settle_s > 0:
        time.sleep(settle_s)
    chans = [0] * 8 + [thrust.RC_IGNORE] * 10
    for _ in range(2):  # UDP: a lost release would leave the channels to RC_OVERRIDE_TIME
        ep.send(ep.encoder.rc_channels_override_encode(target[0], target[1], *chans))


class RcOverrideOutput:
    """RC_CHANNELS_OVERRIDE: ch5 forward, ch6 lateral, ch3 throttle (up), ch4 yaw; 1 us steps.

    ``dither``: error-feedback quantisation across the refreshes of a tick (see thrust.ErrorFeedback).
    """

    name = "rc_override"

    def __init__(self, ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, dither: bool = True) -> None:
        self.ep, self.target, self.full_scale = ep, target, thrust.scale_of(full_scale)
        self.dither = thrust.ErrorFeedback(np.full(4, float(thrust.PWM_SPAN))) if dither else None

    def send(self, tau: np.ndarray) -> None:
        n = thrust.normalise(tau, self.full_scale)
        chans = thrust.to_rc_channels(self.dither(n) if self.dither is not None else n)
        self.ep.send(self.ep.encoder.rc_channels_override_encode(self.target[0], self.target[1], *chans))

    def applied(self, tau: np.ndarray) -> np.ndarray:
        return thrust.round_trip(tau, self.name, self.full_scale)

    def release(self) -> None:
        release_overrides(self.ep, self.target)

    def close(self) -> None:
        pass


class ManualControlOutput:
    """MANUAL_CONTROL: x, y, r in +-1000, z in 0..1000 (500 neutral, up).

    ``gain``: ArduSub's joystick gain (JS_GAIN_DEFAULT; 1.0 when unknown), which it multiplies the
    fields by: the demand goes out divided by it, so that what ArduSub applies is the demand, up to
    the fraction ``reachable`` of full thrust (beyond it the fields saturate at +-1000); ``notice``
    says so once for whoever owns the output (None when everything is reachable).
    """

    name = "manual_control"

    def __init__(self, ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, dither: bool = True,
                 gain: float = 1.0) -> None:
        self.ep, self.target, self.full_scale = ep, target, thrust.scale_of(full_scale)
        self.set_gain(gain)
        steps = np.array([thrust.MANUAL_SPAN, thrust.MANUAL_SPAN, 500.0, thrust.MANUAL_SPAN])
        self.dither = thrust.ErrorFeedback(steps) if dither else None

    def set_gain(self, gain: float) -> str | None:
        """ArduSub's joystick gain, read after the output was made (beside ArduSub, at connection);
        returns the notice when full thrust is then out of reach (None otherwise)."""
        self.gain = thrust.joystick_gain(gain)
        self.reachable = thrust.manual_control_reach(self.gain)
        self.notice = None if self.reachable >= 1.0 else (
            f"MANUAL_CONTROL at joystick gain {self.gain:g}: {100 * self.reachable:.0f} % of full thrust reachable")
        return self.notice

    def _wire(self, tau: np.ndarray) -> np.ndarray:
        """The fields' demand (before ArduSub's gain) for the force ``tau``, saturated."""
        return np.clip(thrust.normalise(tau, self.full_scale, self.gain) / self.gain, -1.0, 1.0)

    def send(self, tau: np.ndarray) -> None:
        w = self._wire(tau)
        x, y, z, r = thrust.to_manual_control(self.dither(w) if self.dither is not None else w)
        self.ep.send(self.ep.encoder.manual_control_encode(self.target[0], x, y, z, r, 0))

    def applied(self, tau: np.ndarray) -> np.ndarray:
        """What ArduSub applies: the fields as sent, times its gain (saturated where out of reach)."""
        fields = thrust.to_manual_control(self._wire(tau))
        return thrust.denormalise(thrust.from_manual_control_gained(*fields, self.gain), self.full_scale)

    def release(self) -> None:
        release_overrides(self.ep, self.target)

    def close(self) -> None:
        pass


class CanCommandOutput:
    """DroneCAN actuator.ArrayCommand (forces, float16) or esc.RawCommand (int14)."""

    def __init__(self, settings, full_scale: np.ndarray) -> None:
        from companion.link.can import CanOutput

        self.name = f"can_{settings.kind}"
        self.full_scale = thrust.scale_of(full_scale)
        self.kind = settings.kind
        self.out = CanOutput(settings, full_scale)

    def send(self, tau: np.ndarray) -> None:
        self.out.send(tau)

    def applied(self, tau: np.ndarray) -> np.ndarray:
        return thrust.round_trip(tau, self.name, self.full_scale)

    def release(self) -> None:
        self.out.send(np.zeros(4))  # no pilot on the bus: neutral

    def close(self) -> None:
        self.out.close()


#: ``factory(ep, target, full_scale, can_settings, dither, gain=1.0) -> Output`` (``gain``: ArduSub's
#: joystick gain, for MANUAL_CONTROL).
OutputFactory = Callable[..., Output]


def _mavlink(cls) -> OutputFactory:
    def factory(ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, can_settings=None,
                dither: bool = True, gain: float = 1.0) -> Output:
        return cls(ep, target, full_scale, dither, gain) if cls is ManualControlOutput else \
            cls(ep, target, full_scale, dither)
    return factory


def _can(kind: str) -> OutputFactory:
    def factory(ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, can_settings=None,
                dither: bool = True, gain: float = 1.0) -> Output:
        from dataclasses import replace

        from companion.link.can import CanSettings

        return CanCommandOutput(replace(can_settings or CanSettings(), kind=kind), full_scale)
    return factory


@dataclass(frozen=True)
class Transport:
    """One output transport.

    Attributes:
        name: what it is asked for by (``[output] transport``, ``--transport``).
        number: its ``OUT_TRANSPORT`` value: fixed, never reused.
        description: what it sends, in a few words.
        encoding: the name of its thrust encoding (:data:`companion.link.thrust.ENCODING_TABLE`: how a
            force becomes wire values and what the vehicle makes of them).
        factory: builds the :class:`Output`.
    """

    name: str
    number: int
    description: str
    encoding: str
    factory: OutputFactory

    @property
    def codec(self) -> thrust.Encoding:
        return thrust.encoding_by_name(self.encoding)

    def quantisation(self, full_scale: np.ndarray) -> list[float]:
        """The force of one step of its encoding, per axis [N, N, N, N m]."""
        return self.codec.step(full_scale).tolist()

    def applied(self, tau: np.ndarray, full_scale: np.ndarray) -> np.ndarray:
        """The force the vehicle applies for ``tau`` sent this way (quantised, saturated)."""
        return thrust.round_trip(tau, self.encoding, full_scale)


#: Every transport, by number.
TRANSPORT_TABLE: tuple[Transport, ...] = (
    Transport("rc_override", 0, "RC_CHANNELS_OVERRIDE (ArduSub MANUAL mode)", "rc_override",
              _mavlink(RcOverrideOutput)),
    Transport("manual_control", 1, "MANUAL_CONTROL (ArduSub MANUAL mode)", "manual_control",
              _mavlink(ManualControlOutput)),
    Transport("can_array", 2, "DroneCAN uavcan.equipment.actuator.ArrayCommand, force per axis", "can_array",
              _can("array")),
    Transport("can_raw", 3, "DroneCAN uavcan.equipment.esc.RawCommand, normalised per axis", "can_raw",
              _can("raw")),
)
_BY_NAME = {t.name: t for t in TRANSPORT_TABLE}
_BY_NUMBER = {t.number: t for t in TRANSPORT_TABLE}
assert len(_BY_NUMBER) == len(TRANSPORT_TABLE), "a transport number is used twice"
#: name -> description, by number (the names are the configuration's choices).
OUTPUTS: dict[str, str] = {t.name: t.description for t in TRANSPORT_TABLE}


def transport(name: str) -> Transport:
    """The transport ``name``; an unknown name is an error that lists the known ones."""
    t = _BY_NAME.get(name)
    if t is None:
        raise ValueError(f"unknown output transport {name!r}; known: {', '.join(OUTPUTS)}")
    return t


def transport_by_number(n: float) -> Transport:
    """The transport numbered ``n`` (``OUT_TRANSPORT``); ValueError listing the numbers."""
    t = _BY_NUMBER.get(int(n)) if math.isfinite(n) and n == int(n) else None
    if t is None:
        raise ValueError(f"no output transport has number {n:g}; known: {numbered()}")
    return t


def numbered() -> str:
    """``"0 rc_override, 1 manual_control, ..."``."""
    return ", ".join(f"{t.number} {t.name}" for t in TRANSPORT_TABLE)


def make_output(name: str, ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, can_settings=None,
                dither: bool = True, gain: float = 1.0) -> Output:
    """The transport ``name``; an unknown name is an error that lists the known ones. ``gain``: ArduSub's
    joystick gain (JS_GAIN_DEFAULT) for MANUAL_CONTROL, 1.0 when unknown."""
    return transport(name).factory(ep, target, full_scale, can_settings, dither, gain=gain)
