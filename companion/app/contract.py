"""The contract between the ground link and the process it serves: requests the ground link posts
(:class:`ChangeMode`, :class:`Arm`, ...), the :class:`Reply` it gets, and the frozen :class:`Status`
it reads. The ground link knows the process only through :class:`Process`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from companion.app.supervisor import PilotInput  # noqa: F401 - a request that is the supervisor's event as it is
from companion.core.plan import MissionItem, Origin, PlanLimits

if TYPE_CHECKING:
    from companion.app.setpoints import Setpoint
    from companion.link.params import ParamTable


@dataclass(frozen=True)
class Status:
    """What the ground link reads of the process (:meth:`Process.snapshot`): a frozen copy."""

    mode: int  # the mode in force
    requested_mode: int  # the mode last asked for (the control loop enters it at its next turn)
    armed: bool
    ready: bool  # the vehicle found and its streams set up
    failsafe: str | None
    origin: Origin | None
    position: np.ndarray | None
    limits: PlanLimits
    speed_limits: np.ndarray
    vehicle_clock_ns: int


@dataclass(frozen=True)
class ChangeMode:
    mode: int


@dataclass(frozen=True)
class StartMission:
    first: int


@dataclass(frozen=True)
class SetCurrent:
    seq: int


@dataclass(frozen=True)
class ResetMission:
    """DO_SET_MISSION_CURRENT's reset: a completed mission is ready to fly again."""


@dataclass(frozen=True)
class Arm:
    """Arm (the vehicle to MANUAL, then armed) or disarm; waits for the vehicle's answer."""

    arm: bool
    force: bool = False


@dataclass(frozen=True)
class NewMission:
    """A whole mission was accepted: save it (raises if it cannot be), stop flying the old one."""

    items: tuple[MissionItem, ...]


@dataclass(frozen=True)
class TakeSetpoint:
    setpoint: Setpoint


@dataclass(frozen=True)
class GroundStationSeen:
    src: tuple[int, int]


@dataclass(frozen=True)
class SendMissionCurrent:
    pass



@dataclass(frozen=True)
class Reply:
    """The process's answer: a MAV_RESULT and, when refused, why."""

    result: int = 0
    text: str = ""


class Process(Protocol):
    """All the ground link knows of the process it serves (companion.runtime.Companion implements it).

    ``post`` takes a request from the ground link's threads and answers at once: it is checked
    against the process's state then and there, and what it changes is applied by the control loop
    at its next turn (the one writer of controller state). ``snapshot`` is a frozen status. The
    parameter table validates and stores on its own (companion/link/params.py)."""

    table: ParamTable
    signing_key: bytes | None

    def post(self, request) -> Reply: ...

    def snapshot(self) -> Status: ...

    def check_item(self, item: MissionItem) -> None: ...

    def check_mission(self, items: list[MissionItem]) -> None: ...

    def statustext(self, text: str, severity: int = ...) -> None: ...

    def statustext_limited(self, text: str, severity: int, period_s: float = ...) -> None: ...

    def note(self, text: str) -> None: ...


