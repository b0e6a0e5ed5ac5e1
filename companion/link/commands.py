"""The commands the ground-station link takes, each parameter read to its MAVLink meaning.

:func:`parse_command` turns a COMMAND_LONG / COMMAND_INT's number and seven parameters into a
:class:`Command` (what to do, with integral values where the meaning is integral), or a
:class:`Refusal` (the MAV_RESULT and a sentence for STATUSTEXT). It is pure: no sockets, no state.
The rules follow ArduPilot (GCS_Common.cpp), tightened where ArduPilot acts on a value outside
the command's meaning; docs/ground-station.md has the table.

- A value "outside its meaning" is DENIED (MAV_RESULT_DENIED: "supported but invalid parameters"):
  ARM_DISARM's param1 of 0.3 disarms nothing, a mode of 3.5 is no mode.
- NaN is accepted where MAVLink says "unchanged/default" (the reserved and optional parameters that
  clients such as MAVSDK fill with NaN) and refused where a value is needed.
- A mode the companion does not have is FAILED with "No such mode", as ArduSub answers it; a
  DO_SET_MODE / SET_MODE without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED is DENIED (ArduPilot maps only
  custom modes), and a custom sub-mode other than 0 (PX4's encoding: main mode, sub mode) is DENIED
  rather than read as an ArduSub mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.protocol.enums import MavCmd, MavModeFlag, MavResult

# The commands taken and the answers given (companion.protocol.enums), by the short names used here.
ARM_DISARM = MavCmd.COMPONENT_ARM_DISARM
DO_SET_MODE = MavCmd.DO_SET_MODE
MISSION_START = MavCmd.MISSION_START
DO_SET_MISSION_CURRENT = MavCmd.DO_SET_MISSION_CURRENT
REQUEST_MESSAGE = MavCmd.REQUEST_MESSAGE
REQUEST_AUTOPILOT_CAPABILITIES = MavCmd.REQUEST_AUTOPILOT_CAPABILITIES
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = (
    MavResult.ACCEPTED, MavResult.TEMPORARILY_REJECTED, MavResult.DENIED, MavResult.UNSUPPORTED, MavResult.FAILED)
CUSTOM_MODE_ENABLED = MavModeFlag.CUSTOM_MODE_ENABLED
#: ArduPilot's magic values in ARM_DISARM's param2 (arm without checks / disarm in flight).
FORCE_ARM = 2989
FORCE_DISARM = 21196

#: The commands as refusals name them: MAVLink's names, COMPONENT_ARM_DISARM as ARM_DISARM (as the texts always had it).
NAMES = {ARM_DISARM: "ARM_DISARM", **{cmd: cmd.name for cmd in (DO_SET_MODE, MISSION_START, DO_SET_MISSION_CURRENT,
                                                                 REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES)}}


@dataclass(frozen=True)
class Command:
    """A command whose parameters were read: ``kind`` and the values it carries."""

    kind: str  # "arm", "disarm", "mode", "mission_start", "set_current", "request_message", "capabilities"
    value: int = 0  # the mode, the first item, the item, the message id
    force: bool = False  # ARM_DISARM with ArduPilot's force value
    reset: bool = False  # DO_SET_MISSION_CURRENT's param2 = 1


@dataclass(frozen=True)
class Refusal:
    result: int
    text: str


def _integral(v: float) -> bool:
    return math.isfinite(v) and v == math.floor(v) and abs(v) < 2**31


def _unset(v: float) -> bool:
    return math.isnan(v) or v == 0


def command_name(cmd: int) -> str:
    return NAMES.get(cmd, str(cmd))


def check_mode(base_mode: float, custom_mode: float, sub_mode: float, modes: dict[int, str]) -> Command | Refusal:
    """A mode request (DO_SET_MODE's params 1-3, or SET_MODE's base_mode and custom_mode)."""
    if not _integral(base_mode) or not 0 <= base_mode <= 255:
        return Refusal(DENIED, f"mode refused: base mode {base_mode!r} is not a MAV_MODE_FLAG byte")
    if not int(base_mode) & CUSTOM_MODE_ENABLED:
        return Refusal(DENIED, f"mode refused: base mode {int(base_mode)} without CUSTOM_MODE_ENABLED; "
                               f"send ArduSub's custom mode")
    if not _integral(custom_mode) or custom_mode < 0:
        return Refusal(DENIED, f"mode refused: custom mode {custom_mode!r} is not a mode number")
    if not _unset(sub_mode):
        return Refusal(DENIED, f"mode refused: sub mode {sub_mode!r} (ArduSub has none; PX4's encoding?)")
    mode = int(custom_mode)
    if mode not in modes:
        names = ", ".join(f"{n} {m}" for m, n in modes.items())
        return Refusal(FAILED, f"No such mode {mode}: {names}")
    return Command("mode", mode)


def parse_command(cmd: int, p: tuple[float, ...] | list[float], modes: dict[int, str]) -> Command | Refusal:
    """Read ``cmd``'s parameters ``p`` (param1..param7; x/y of COMMAND_INT as floats)."""
    p = [float(v) for v in p] + [math.nan] * (7 - len(p))
    name = command_name(cmd)
    if cmd == ARM_DISARM:
        if p[0] == 1:
            if not (_unset(p[1]) or p[1] == FORCE_ARM):
                return Refusal(DENIED, f"{name} refused: param2 {p[1]!r} is neither 0 nor {FORCE_ARM} (force)")
            return Command("arm", force=p[1] == FORCE_ARM)
        if p[0] == 0:
            if not (_unset(p[1]) or p[1] == FORCE_DISARM):
                return Refusal(DENIED, f"{name} refused: param2 {p[1]!r} is neither 0 nor {FORCE_DISARM} (force)")
            return Command("disarm", force=p[1] == FORCE_DISARM)
        return Refusal(DENIED, f"{name} refused: param1 {p[0]!r}: 1 arms, 0 disarms")
    if cmd == DO_SET_MODE:
        return check_mode(p[0], p[1], p[2], modes)
    if cmd == MISSION_START:
        first = 0.0 if math.isnan(p[0]) else p[0]
        if not _integral(first) or first < 0:
            return Refusal(DENIED, f"{name} refused: first item {p[0]!r} is not an item number")
        if not _unset(p[1]):
            return Refusal(DENIED, f"{name} refused: last item {p[1]!r}: only the whole mission (0)")
        return Command("mission_start", max(1, int(first)))
    if cmd == DO_SET_MISSION_CURRENT:
        if not _integral(p[0]) or p[0] < -1:
            return Refusal(DENIED, f"{name} refused: item {p[0]!r} is not an item number")
        if not (_unset(p[1]) or p[1] == 1):
            return Refusal(DENIED, f"{name} refused: reset {p[1]!r}: 0 or 1")
        if p[0] == -1 and p[1] != 1:
            return Refusal(DENIED, f"{name} refused: item -1 (the current one) is only for a reset (param2 1)")
        return Command("set_current", int(p[0]), reset=p[1] == 1)
    if cmd == REQUEST_MESSAGE:
        if not _integral(p[0]) or not 0 <= p[0] < 2**24:
            return Refusal(DENIED, f"{name} refused: message id {p[0]!r}")
        return Command("request_message", int(p[0]))
    if cmd == REQUEST_AUTOPILOT_CAPABILITIES:
        if p[0] != 1:
            return Refusal(DENIED, f"{name} refused: param1 {p[0]!r} (1 requests the version)")
        return Command("capabilities")
    return Refusal(UNSUPPORTED, "")
