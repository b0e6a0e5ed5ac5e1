"""The MAVLink parameter protocol over a table of validated parameters.

PARAM_REQUEST_LIST streams every PARAM_VALUE (with ``param_index`` and ``param_count``);
PARAM_REQUEST_READ answers one, by name or by index; PARAM_SET validates the value and answers
PARAM_VALUE with the value now in force: the new one, or the unchanged one with a STATUSTEXT saying why
the set was refused. An unknown name gets no PARAM_VALUE (as the protocol specifies) but a STATUSTEXT.
Values travel as float32, as ArduPilot sends them: an INT32 parameter's value is C-cast (10 travels as
10.0f; AUTOPILOT_VERSION declares MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST). A value for an integer
parameter that is not integral is refused, not rounded (a bytewise-encoded 1 arrives as 1.4e-45).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from companion.link import mavlink
from companion.link.mavlink import Address, Endpoint, mav


@dataclass
class ParamSpec:
    """Attributes:
    name: up to 16 characters.
    default: initial value.
    minimum / maximum: the accepted range (inclusive).
    integer: an integer parameter (INT32 on the wire).
    description: one line, with units.
    on_set: called with the accepted value; may raise ValueError to refuse it.
    choices: for an integer parameter, the values allowed (others are refused).
    """

    name: str
    default: float
    minimum: float = -math.inf
    maximum: float = math.inf
    integer: bool = False
    description: str = ""
    on_set: Callable[[float], None] | None = None
    choices: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not 1 <= len(self.name) <= 16:
            raise ValueError(f"parameter name {self.name!r} must be 1..16 characters")


class ParamTable:
    def __init__(self, specs: list[ParamSpec]) -> None:
        self.specs = {s.name: s for s in specs}
        self.order = [s.name for s in specs]
        self.values = {s.name: float(s.default) for s in specs}
        self.refused = 0
        #: called with (name, value) after a value is accepted (to save it, to apply it later)
        self.on_change: Callable[[str, float], None] | None = None

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def set(self, name: str, value: float) -> str | None:
        """Set ``name``; returns None when accepted, else the reason it was refused."""
        spec = self.specs.get(name)
        if spec is None:
            return f"unknown parameter {name}"
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return f"{name}: value {value!r} is not a finite number"
        if spec.integer and value != math.floor(value):
            # A value that does not decode to an integer is refused, never rounded: a client that sent
            # the bits of an int32 (bytewise encoding) would otherwise have 1 taken as 1.4e-45 -> 0.
            return f"{name}={value:g} is not an integer (C-cast encoding)"
        if not spec.minimum <= value <= spec.maximum:
            return f"{name}={value:g} outside [{spec.minimum:g}, {spec.maximum:g}]"
        if spec.choices is not None and int(value) not in spec.choices:
            return f"{name}={value:g} not one of {', '.join(map(str, spec.choices))}"
        if spec.on_set is not None:
            try:
                spec.on_set(value)
            except ValueError as exc:
                return f"{name}: {exc}"
        self.values[name] = float(value)
        if self.on_change is not None:
            self.on_change(name, float(value))
        return None


class ParamServer:
    """Answers the parameter protocol for ``table`` on ``endpoint`` as ``(system, component)``."""

    def __init__(self, table: ParamTable, endpoint: Endpoint, notify: Callable[[str, int], None]) -> None:
        self.table = table
        self.ep = endpoint
        self.notify = notify  # STATUSTEXT sender (text, severity)
        #: False beside an autopilot: a request to every component is answered only where it is ours
        self.broadcast_is_ours = True

    def _value_msg(self, name: str) -> mavlink.Message:
        spec = self.table.specs[name]
        ptype = mav.MAV_PARAM_TYPE_INT32 if spec.integer else mav.MAV_PARAM_TYPE_REAL32
        return self.ep.encoder.param_value_encode(
            name.encode("ascii"), float(self.table.values[name]), ptype, len(self.table.order),
            self.table.order.index(name))

    def send_value(self, name: str, to: Address | None = None) -> None:
        self.ep.send(self._value_msg(name), to)

    def handle(self, rx: mavlink.Received) -> bool:
        """Handle a PARAM_* message addressed to us; returns True when it was one."""
        msg = rx.msg
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return False
        if msg.target_system not in (0, self.ep.system_id):
            return False
        if msg.target_component not in (0, self.ep.component_id, mav.MAV_COMP_ID_ALL):
            return False
        # Beside an autopilot, a request to every component is mostly for the autopilot's parameters:
        # what is not ours is left to it, silently (as ArduPilot ignores a name it does not have).
        mine_only = not self.broadcast_is_ours and msg.target_component != self.ep.component_id
        if mine_only and kind != "PARAM_REQUEST_LIST":
            name = mavlink.param_id(msg)
            index = getattr(msg, "param_index", -1)
            if not (name in self.table.specs or (kind == "PARAM_REQUEST_READ" and 0 <= index < len(self.table.order)
                                                 and not name)):
                return True
        if kind == "PARAM_REQUEST_LIST":
            for name in self.table.order:
                self.send_value(name, rx.addr)
        elif kind == "PARAM_REQUEST_READ":
            name = mavlink.param_id(msg)
            if msg.param_index >= 0:
                if msg.param_index < len(self.table.order):
                    self.send_value(self.table.order[msg.param_index], rx.addr)
                else:
                    self.notify(f"param index {msg.param_index} out of range", mav.MAV_SEVERITY_WARNING)
            elif name in self.table.specs:
                self.send_value(name, rx.addr)
            else:
                self.notify(f"unknown parameter {name}", mav.MAV_SEVERITY_WARNING)
        else:
            name = mavlink.param_id(msg)
            why = self.table.set(name, float(msg.param_value))
            if why is not None:
                self.table.refused += 1
                self.notify(f"PARAM_SET refused: {why}", mav.MAV_SEVERITY_WARNING)
            if name in self.table.specs:
                self.send_value(name)  # the value in force, to everyone (as ArduPilot does)
        return True
