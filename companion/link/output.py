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

    def close(self) -> None: ...


class RcOverrideOutput:
    """RC_CHANNELS_OVERRIDE: ch5 forward, ch6 lateral, ch3 throttle (up), ch4 yaw; 1 us steps.

    ``dither``: error-feedback quantisation across the refreshes of a tick (see thrust.ErrorFeedback).
    """

    name = "rc_override"

    def __init__(self, ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, dither: bool = True) -> None:
        self.ep, self.target, self.full_scale = ep, target, np.asarray(full_scale, dtype=float)
        self.dither = thrust.ErrorFeedback(np.full(4, float(thrust.PWM_SPAN))) if dither else None

    def send(self, tau: np.ndarray) -> None:
        n = thrust.normalise(tau, self.full_scale)
        chans = thrust.to_rc_channels(self.dither(n) if self.dither is not None else n)
        self.ep.send(self.ep.encoder.rc_channels_override_encode(self.target[0], self.target[1], *chans))

    def applied(self, tau: np.ndarray) -> np.ndarray:
        return thrust.round_trip(tau, self.name, self.full_scale)

    def close(self) -> None:
        pass


class ManualControlOutput:
    """MANUAL_CONTROL: x, y, r in +-1000, z in 0..1000 (500 neutral, up)."""

    name = "manual_control"

    def __init__(self, ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, dither: bool = True) -> None:
        self.ep, self.target, self.full_scale = ep, target, np.asarray(full_scale, dtype=float)
        steps = np.array([thrust.MANUAL_SPAN, thrust.MANUAL_SPAN, 500.0, thrust.MANUAL_SPAN])
        self.dither = thrust.ErrorFeedback(steps) if dither else None

    def send(self, tau: np.ndarray) -> None:
        n = thrust.normalise(tau, self.full_scale)
        x, y, z, r = thrust.to_manual_control(self.dither(n) if self.dither is not None else n)
        self.ep.send(self.ep.encoder.manual_control_encode(self.target[0], x, y, z, r, 0))

    def applied(self, tau: np.ndarray) -> np.ndarray:
        return thrust.round_trip(tau, self.name, self.full_scale)

    def close(self) -> None:
        pass


class CanCommandOutput:
    """DroneCAN actuator.ArrayCommand (forces, float16) or esc.RawCommand (int14)."""

    def __init__(self, settings, full_scale: np.ndarray) -> None:
        from companion.link.can import CanOutput

        self.name = f"can_{settings.kind}"
        self.full_scale = np.asarray(full_scale, dtype=float)
        self.kind = settings.kind
        self.out = CanOutput(settings, full_scale)

    def send(self, tau: np.ndarray) -> None:
        self.out.send(tau)

    def applied(self, tau: np.ndarray) -> np.ndarray:
        return thrust.round_trip(tau, self.name, self.full_scale)

    def close(self) -> None:
        self.out.close()


#: ``factory(ep, target, full_scale, can_settings, dither) -> Output``.
OutputFactory = Callable[..., Output]


def _mavlink(cls) -> OutputFactory:
    def factory(ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, can_settings=None,
                dither: bool = True) -> Output:
        return cls(ep, target, full_scale, dither)
    return factory


def _can(kind: str) -> OutputFactory:
    def factory(ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, can_settings=None,
                dither: bool = True) -> Output:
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
                dither: bool = True) -> Output:
    """The transport ``name``; an unknown name is an error that lists the known ones."""
    return transport(name).factory(ep, target, full_scale, can_settings, dither)
