"""Output transports: how the tick's thrust reaches the vehicle. A registry, like the QP backends.

Each transport takes the force tau (4,) [N, N, N, N m], encodes it in its message (see
:mod:`companion.link.thrust`) and sends it; :meth:`Output.applied` says what the vehicle will apply
after the encoding's quantisation, so the logs show the thrust actually commanded.

To add one: write a class with ``send``, ``applied`` and ``close`` and register a factory in
:data:`OUTPUTS` (docs/transports.md).
"""

from __future__ import annotations

from collections.abc import Callable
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


OutputFactory = Callable[..., Output]
OUTPUTS: dict[str, str] = {
    "rc_override": "RC_CHANNELS_OVERRIDE (ArduSub MANUAL mode)",
    "manual_control": "MANUAL_CONTROL (ArduSub MANUAL mode)",
    "can_array": "DroneCAN uavcan.equipment.actuator.ArrayCommand, force per axis",
    "can_raw": "DroneCAN uavcan.equipment.esc.RawCommand, normalised per axis",
}


def make_output(name: str, ep: Endpoint, target: tuple[int, int], full_scale: np.ndarray, can_settings=None,
                dither: bool = True) -> Output:
    """The transport ``name``; an unknown name is an error that lists the known ones."""
    if name == "rc_override":
        return RcOverrideOutput(ep, target, full_scale, dither)
    if name == "manual_control":
        return ManualControlOutput(ep, target, full_scale, dither)
    if name in ("can_array", "can_raw"):
        from dataclasses import replace

        from companion.link.can import CanSettings

        settings = replace(can_settings or CanSettings(), kind=name[4:])
        return CanCommandOutput(settings, full_scale)
    raise ValueError(f"unknown output transport {name!r}; known: {', '.join(OUTPUTS)}")
