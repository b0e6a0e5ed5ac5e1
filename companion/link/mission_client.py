"""The MAVLink mission protocol, client side: download an autopilot component's mission (mission_type 0).

The companion reads the mission a user uploaded to the autopilot (ArduSub is 1/1) from a ground
station, and downloads it again when it changes. :class:`MissionDownload` is pure of threads and
sockets: it is fed what was received (:meth:`~MissionDownload.on_message`, a
:class:`~companion.link.mavlink.Received`), told the time (:meth:`~MissionDownload.service`), and
sends through a link with ``.encoder`` (a MAVLink encoder for ``*_encode``) and ``.send(msg, to=None)``
(the project's :class:`~companion.link.mavlink.Endpoint`).

The exchange, as ArduPilot serves it::

    us -> MISSION_REQUEST_LIST(mission_type 0)         autopilot -> MISSION_COUNT(count)
    us -> MISSION_REQUEST_INT(seq), seq = 0 .. count-1  autopilot -> MISSION_ITEM_INT(seq)
    us -> MISSION_ACK(ACCEPTED)

- Item 0 is home in ArduPilot (sent back as the vehicle's home, whatever was uploaded there); the
  mission proper is ``items[1:]`` (:attr:`MissionDownload.mission_items`). A count of 0 or 1 both mean
  "no mission items" (0 ends the download at once, with an ACK; 1 still fetches home).
- A request unanswered for ``timeout_s`` (1.5 s) is sent again, ``retries`` times (5), each answer
  that makes progress restoring them; then the download fails with a reason (and an
  OPERATION_CANCELLED ack to the autopilot).
- Only messages from the autopilot component (``target``) addressed to us (our system id, our
  component id or 0) and of mission_type 0 are taken; the rest are ignored (on a routed network
  every component sees the answers meant for the others).
- Items must come in order: an earlier one (a late duplicate of a re-request) is ignored, a later one
  is refused and the expected one requested again (counted against the retries). A second
  MISSION_COUNT with another count (the mission changed under us) restarts at item 0.
- A MISSION_ACK with an error addressed to us (ArduPilot answers DENIED while an upload is running)
  fails the download with the result's name.
- Only MISSION_ITEM_INT is taken (what MISSION_REQUEST_INT asks for); the float MISSION_ITEM of old
  stacks is ignored.

Changes: MISSION_CURRENT (streamed about 1 Hz) carries ``mission_id``, an opaque id of the mission on
the vehicle that changes with every upload (0 where unsupported), and MISSION_COUNT / MISSION_ACK an
``opaque_id`` (the same id, on download and after an upload). Both are MAVLink 2 extension fields
that the pymavlink release the project uses (2.4.50) does not define, so it drops them while
decoding; :func:`mission_id_of` and :func:`opaque_id_of` read them from the raw frame when the
message has no such attribute. ArduSub 4.7.0-dev (the SITL in ../shared/ardusub) sends neither:
its MISSION_CURRENT payload is 5 bytes (seq, total, mission_state; mission_id 0) and its
MISSION_COUNT's opaque_id is 0, before and after uploads. :class:`MissionWatch` therefore also
watches ``total`` (the item count, home excluded), and a same-length change needs another
download to be seen.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from companion.core.plan import MissionItem
from companion.link.mavlink import Message, Received, mav
from companion.link.missions import item_from_int

MISSION_TYPE = mav.MAV_MISSION_TYPE_MISSION
TIMEOUT_S = 1.5
RETRIES = 5


class Link(Protocol):
    """What a download sends through (an :class:`~companion.link.mavlink.Endpoint` is one)."""

    encoder: object

    def send(self, msg: Message, to=None) -> None: ...


# ----- extension fields pymavlink may not know -----------------------------------------------------
def _payload(msg: Message) -> bytes:
    """The payload of ``msg``'s frame as received, zero-filled (MAVLink 2 trims trailing zeros)."""
    try:
        buf = bytes(msg.get_msgbuf())
    except Exception:  # noqa: BLE001 - a message built here and never packed has no frame
        return b""
    if len(buf) < 3:
        return b""
    if buf[0] == mav.PROTOCOL_MARKER_V2:
        start = 10
    elif buf[0] == mav.PROTOCOL_MARKER_V1:
        start = 6
    else:
        return b""
    return buf[start:start + buf[1]]


def _extension_u32(msg: Message, name: str, offset: int) -> int:
    """The uint32 field ``name`` of ``msg``: the attribute when the dialect has it, else from the raw
    payload at ``offset`` (0 when the frame does not reach it: absent, i.e. unsupported)."""
    value = getattr(msg, name, None)
    if value is not None:
        return int(value)
    payload = _payload(msg)
    if len(payload) <= offset:
        return 0
    return struct.unpack_from("<I", payload.ljust(offset + 4, b"\0"), offset)[0]


# MISSION_CURRENT: seq u16, then extensions total u16, mission_state u8, mission_mode u8, mission_id u32,
# fence_id u32, rally_points_id u32 (extensions keep their declared order).
_MISSION_CURRENT_ID = 6
# MISSION_COUNT: count u16, target_system u8, target_component u8, then mission_type u8, opaque_id u32.
# MISSION_ACK: target_system u8, target_component u8, type u8, then mission_type u8, opaque_id u32.
_OPAQUE_ID = {"MISSION_COUNT": 5, "MISSION_ACK": 4}


def mission_id_of(msg: Message) -> int:
    """MISSION_CURRENT's ``mission_id``: changes when the vehicle's mission changes (0: unsupported)."""
    if msg.get_type() != "MISSION_CURRENT":
        raise ValueError(f"mission_id_of takes a MISSION_CURRENT, not {msg.get_type()}")
    return _extension_u32(msg, "mission_id", _MISSION_CURRENT_ID)


def opaque_id_of(msg: Message) -> int:
    """MISSION_COUNT's / MISSION_ACK's ``opaque_id`` (the plan's id; 0: unsupported or an upload's)."""
    kind = msg.get_type()
    if kind not in _OPAQUE_ID:
        raise ValueError(f"opaque_id_of takes a MISSION_COUNT or MISSION_ACK, not {kind}")
    return _extension_u32(msg, "opaque_id", _OPAQUE_ID[kind])


@dataclass
class MissionWatch:
    """Whether the autopilot's mission changed, from its MISSION_CURRENT: :meth:`update` is True on a change.

    The key is (``mission_id``, ``total``). Where the autopilot sends mission ids, every upload
    changes it. Where it sends 0 (this ArduSub: ArduPilot fills only seq, total, mission_state and
    mission_mode), only a change of the item count (``total``, home excluded) shows: an upload of as
    many items as before is invisible here, so download again now and then (or when told) and
    compare. The first MISSION_CURRENT counts as a change (nothing downloaded yet)."""

    source: tuple[int, int] = (1, 1)
    key: tuple[int, int] | None = None
    ids_supported: bool = False  # a non-zero mission_id has been seen

    def update(self, msg: Message) -> bool:
        if msg.get_type() != "MISSION_CURRENT" or (msg.get_srcSystem(), msg.get_srcComponent()) != self.source:
            return False
        mission_id = mission_id_of(msg)
        self.ids_supported = self.ids_supported or mission_id != 0
        key = (mission_id, int(getattr(msg, "total", 0)))
        changed = key != self.key
        self.key = key
        return changed


def _result_name(code: int) -> str:
    try:
        return mav.enums["MAV_MISSION_RESULT"][code].name
    except (KeyError, AttributeError):
        return str(code)


# ----- the download ---------------------------------------------------------------------------------
@dataclass
class DownloadStats:
    requests_sent: int = 0     # MISSION_REQUEST_LIST and MISSION_REQUEST_INT, first sends and resends
    resends: int = 0           # of those, after a timeout or an out-of-order item
    ignored: int = 0           # mission messages not from the target, not for us, or of another type
    out_of_order: int = 0      # items with a later seq than the one requested


@dataclass
class MissionDownload:
    """Download the mission of ``target`` (system, component) through ``link``.

    :meth:`start` sends the request; feed every received message to :meth:`on_message` and call
    :meth:`service` often (it resends). It ends in :attr:`state` ``"done"`` (:attr:`items`, with
    home first) or ``"failed"`` (:attr:`reason`); ``on_finished(self)`` is called once then.
    ``to``: the address to send to (None: every peer of the link).
    """

    link: Link
    target: tuple[int, int] = (1, 1)
    timeout_s: float = TIMEOUT_S
    retries: int = RETRIES
    to: tuple[str, int] | None = None
    on_finished: Callable[[MissionDownload], None] | None = None

    state: str = "idle"                      # idle, count, items, done, failed
    count: int | None = None                 # from MISSION_COUNT (home included)
    items: list[MissionItem] = field(default_factory=list)
    reason: str | None = None                # why it failed
    opaque_id: int = 0                       # MISSION_COUNT's plan id (0: not sent)
    stats: DownloadStats = field(default_factory=DownloadStats)
    deadline: float = 0.0
    retries_left: int = 0

    def __post_init__(self) -> None:
        if self.timeout_s <= 0 or self.retries < 0:
            raise ValueError(f"bad timeout {self.timeout_s} / retries {self.retries}")
        enc = self.link.encoder
        self.own = (int(enc.srcSystem), int(enc.srcComponent))

    # ----- what it has -------------------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed")

    @property
    def done(self) -> bool:
        return self.state == "done"

    @property
    def failed(self) -> bool:
        return self.state == "failed"

    @property
    def home(self) -> MissionItem | None:
        """Item 0 (ArduPilot: home), or None for an empty download."""
        return self.items[0] if self.done and self.items else None

    @property
    def mission_items(self) -> list[MissionItem]:
        """The items after home (empty for a count of 0 or 1)."""
        return list(self.items[1:]) if self.done else []

    # ----- sending -----------------------------------------------------------------------------------
    def _send(self, msg: Message) -> None:
        self.link.send(msg, self.to)

    def _request(self, now: float, resend: bool = False) -> None:
        enc = self.link.encoder
        if self.state == "count":
            msg = enc.mission_request_list_encode(self.target[0], self.target[1], MISSION_TYPE)
        else:
            msg = enc.mission_request_int_encode(self.target[0], self.target[1], len(self.items), MISSION_TYPE)
        self.stats.requests_sent += 1
        self.stats.resends += int(resend)
        self.deadline = now + self.timeout_s
        self._send(msg)

    def _ack(self, result: int) -> None:
        self._send(self.link.encoder.mission_ack_encode(self.target[0], self.target[1], result, MISSION_TYPE))

    def _finish(self, state: str, reason: str | None = None) -> None:
        self.state = state
        self.reason = reason
        if self.on_finished is not None:
            self.on_finished(self)

    def _fail(self, reason: str, cancel: bool = True) -> None:
        if cancel:
            self._ack(mav.MAV_MISSION_OPERATION_CANCELLED)
        self._finish("failed", reason)

    # ----- driven from outside -----------------------------------------------------------------------
    def start(self, now: float) -> None:
        """Send MISSION_REQUEST_LIST (again from the beginning if it had started or finished)."""
        self.state = "count"
        self.count = None
        self.items = []
        self.reason = None
        self.opaque_id = 0
        self.retries_left = self.retries
        self._request(now)

    def service(self, now: float) -> None:
        """Resend an overdue request, or fail once the retries are spent."""
        if self.state not in ("count", "items") or now < self.deadline:
            return
        if self.retries_left <= 0:
            tries = self.retries + 1
            if self.state == "count":
                why = (f"no MISSION_COUNT from {self.target[0]}/{self.target[1]} after {tries} "
                       f"MISSION_REQUEST_LIST, {self.timeout_s:g} s apart")
            else:
                why = (f"item {len(self.items)} of {self.count} never came from {self.target[0]}/{self.target[1]} "
                       f"after {tries} MISSION_REQUEST_INT, {self.timeout_s:g} s apart")
            self._fail(why)
            return
        self.retries_left -= 1
        self._request(now, resend=True)

    MESSAGES = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK")

    def _for_us(self, msg: Message) -> bool:
        return ((msg.get_srcSystem(), msg.get_srcComponent()) == self.target
                and msg.target_system == self.own[0]
                and msg.target_component in (self.own[1], mav.MAV_COMP_ID_ALL)
                and getattr(msg, "mission_type", MISSION_TYPE) == MISSION_TYPE)

    def on_message(self, rx: Received) -> bool:
        """Take a received message; True when it was part of this download (and used)."""
        msg = rx.msg
        kind = msg.get_type()
        if kind not in self.MESSAGES or self.state not in ("count", "items"):
            return False
        if not self._for_us(msg):
            self.stats.ignored += 1
            return False
        now = rx.rx_time
        if kind == "MISSION_COUNT":
            return self._on_count(msg, now)
        if kind == "MISSION_ITEM_INT":
            return self._on_item(msg, now)
        return self._on_ack(msg)

    def _on_count(self, msg: Message, now: float) -> bool:
        count = int(msg.count)
        if self.state == "items" and count == self.count:
            return False  # the answer to a resent MISSION_REQUEST_LIST: we are already past it
        self.count = count
        self.opaque_id = opaque_id_of(msg)
        self.items = []
        self.retries_left = self.retries
        if count == 0:
            self._ack(mav.MAV_MISSION_ACCEPTED)
            self._finish("done")
            return True
        self.state = "items"
        self._request(now)
        return True

    def _on_item(self, msg: Message, now: float) -> bool:
        if self.state != "items":
            return False
        expected = len(self.items)
        seq = int(msg.seq)
        if seq < expected:
            return False  # a late duplicate (its re-request crossed the answer)
        if seq > expected or seq >= (self.count or 0):
            self.stats.out_of_order += 1
            if self.retries_left <= 0:
                self._fail(f"item {seq} came when item {expected} of {self.count} was asked for, "
                           f"{self.retries + 1} times")
                return True
            self.retries_left -= 1
            self._request(now, resend=True)
            return True
        self.items.append(item_from_int(msg))
        self.retries_left = self.retries
        assert self.count is not None
        if len(self.items) < self.count:
            self._request(now)
            return True
        self._ack(mav.MAV_MISSION_ACCEPTED)
        self._finish("done")
        return True

    def _on_ack(self, msg: Message) -> bool:
        if int(msg.type) == mav.MAV_MISSION_ACCEPTED:
            return False
        self._fail(f"{self.target[0]}/{self.target[1]} answered MISSION_ACK {_result_name(int(msg.type))} "
                   f"while {'counting' if self.state == 'count' else f'at item {len(self.items)}'}", cancel=False)
        return True
