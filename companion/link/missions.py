"""The MAVLink mission protocol, server side (the vehicle's side), for mission_type 0 (missions).

Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0) -> MISSION_ITEM_INT(0) -> ... -> MISSION_ACK. Items are
requested in order, one at a time; an item that does not arrive within ``item_timeout_s`` is requested
again, ``retries`` times, then the upload is cancelled (MISSION_ACK OPERATION_CANCELLED). Each item
is checked as it arrives and the whole mission once complete (``check_item`` / ``check_mission``,
which raise :class:`~companion.core.plan.PlanError`); a refused item ends the upload with its
MAV_MISSION_RESULT and a STATUSTEXT naming the item and why, and the mission in force is kept: a
new mission replaces the old only when all of it is accepted. A count over ``max_items`` is refused
(NO_SPACE) before anything is allocated; a count of 0 clears the mission. An item with the wrong
sequence number is answered MISSION_ACK INVALID_SEQUENCE, as ArduPilot does, and the expected one is
requested again. A second ground station that starts an upload while one is running is DENIED.

Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT
(MISSION_REQUEST -> MISSION_ITEM, the deprecated float form), ended by the ground station's
MISSION_ACK. Also MISSION_CLEAR_ALL and MISSION_SET_CURRENT; MISSION_CURRENT and MISSION_ITEM_REACHED
are sent by :meth:`MissionServer.send_current` / :meth:`MissionServer.item_reached`.

Coordinates: MISSION_ITEM_INT carries lat/lon x 1e7 in global frames and metres x 1e4 in local ones
(the MAVLink specification). MAVProxy scales local-frame items by 1e7 too; use global frames with it.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from companion.core.plan import MissionItem, PlanError, command_name
from companion.link import mavlink
from companion.link.mavlink import Endpoint, Received, mav
from companion.protocol.enums import LATLON_FRAMES


def item_from_int(msg) -> MissionItem:
    """A MISSION_ITEM_INT's fields, x/y scaled to degrees (global frames) or metres (local frames)."""
    scale = 1e-7 if msg.frame in LATLON_FRAMES else 1e-4
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                       float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                       msg.x * scale, msg.y * scale, float(msg.z))


def _json_float(v: float):
    """A float for a JSON state file: itself when finite, else its float32 bits (NaN means
    "unchanged/default" in MAVLink and comes back bit for bit; JSON has no NaN)."""
    if math.isfinite(v):
        return v
    return {"f32": struct.pack(">f", v).hex()}


def _float_from_json(v) -> float:
    if isinstance(v, dict):
        bits = bytes.fromhex(str(v["f32"]))
        if len(bits) != 4:
            raise ValueError(f"f32 {v['f32']!r}: not 4 bytes")
        return struct.unpack(">f", bits)[0]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{v!r} is not a number")
    return float(v)


FLOAT_FIELDS = ("param1", "param2", "param3", "param4", "x", "y", "z")
INT_FIELDS = ("seq", "frame", "command", "current", "autocontinue")


def item_to_json(item: MissionItem) -> dict:
    """A mission item for the state file (NaN kept as its float32 bits)."""
    return {**{f: int(getattr(item, f)) for f in INT_FIELDS},
            **{f: _json_float(float(getattr(item, f))) for f in FLOAT_FIELDS}}


def item_from_json(d: dict) -> MissionItem:
    """The inverse of :func:`item_to_json`; ValueError/KeyError/TypeError for a malformed entry."""
    if not isinstance(d, dict):
        raise TypeError(f"{d!r} is not an object")
    unknown = set(d) - set(INT_FIELDS) - set(FLOAT_FIELDS)
    if unknown:
        raise ValueError(f"unknown keys {sorted(unknown)}")
    ints = {}
    for f in INT_FIELDS:
        v = d[f]
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{f} {v!r} is not an integer")
        ints[f] = v
    return MissionItem(**ints, **{f: _float_from_json(d[f]) for f in FLOAT_FIELDS})


def item_from_float(msg) -> MissionItem:
    """A (deprecated) MISSION_ITEM: x/y are already degrees or metres."""
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                       float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                       float(msg.x), float(msg.y), float(msg.z))


def _int32(value: float) -> int:
    return int(max(-(2**31), min(2**31 - 1, round(value))))


def item_int_message(ep: Endpoint, target: tuple[int, int], item: MissionItem, current: int):
    scale = 1e7 if item.frame in LATLON_FRAMES else 1e4
    return ep.encoder.mission_item_int_encode(
        target[0], target[1], item.seq, item.frame, item.command, current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, _int32(item.x * scale), _int32(item.y * scale),
        item.z, mav.MAV_MISSION_TYPE_MISSION)


def item_float_message(ep: Endpoint, target: tuple[int, int], item: MissionItem, current: int):
    return ep.encoder.mission_item_encode(
        target[0], target[1], item.seq, item.frame, item.command, current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, item.x, item.y, item.z, mav.MAV_MISSION_TYPE_MISSION)


def check_home(item: MissionItem) -> None:
    """Item 0 (home) is not flown, but it is stored and sent back: its x, y, z must be finite numbers
    (a MISSION_ITEM can carry NaN, which MISSION_ITEM_INT cannot send back)."""
    codes = (mav.MAV_MISSION_INVALID_PARAM5_X, mav.MAV_MISSION_INVALID_PARAM6_Y, mav.MAV_MISSION_INVALID_PARAM7)
    for value, code, axis in zip((item.x, item.y, item.z), codes, ("x", "y", "z")):
        if not math.isfinite(value):
            raise PlanError(item.seq, code, f"home {axis} is not finite ({value})", item.command)


#: The frames a home position comes in (QGroundControl and MAVProxy send item 0 in GLOBAL).
HOME_FRAMES = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT)


def home_warning(items: list[MissionItem]) -> str | None:
    """Why item 0 looks like a waypoint meant to be flown rather than home, or None.

    As in ArduPilot, item 0 is home and is never flown, whatever it holds. A client that does not know
    the convention (MAVSDK's Mission plugin sends its first waypoint as seq 0, in a relative frame)
    loses that waypoint; it is said, not silently dropped."""
    if len(items) < 2:
        return None
    home = items[0]
    if home.frame in HOME_FRAMES:
        return None
    return (f"item 0 ({command_name(home.command)}, frame {home.frame}) is home and is not flown, as in "
            f"ArduPilot: send home first")


def describe(item: MissionItem) -> str:
    return f"item {item.seq} ({command_name(item.command)})"


@dataclass
class Upload:
    peer: tuple[int, int]
    addr: mavlink.Address
    count: int
    items: list[MissionItem]
    deadline: float
    retries_left: int


@dataclass
class MissionCounters:
    uploads_accepted: int = 0
    home_not_global: int = 0  # accepted missions whose item 0 looked like a waypoint (said, not flown)
    uploads_refused: int = 0
    uploads_timed_out: int = 0
    items_re_requested: int = 0
    out_of_sequence: int = 0
    downloads: int = 0


class MissionServer:
    """Answers the mission protocol on ``ep`` (our system/component) for ground stations.

    About 23 methods in one class: one ``_on_<message>`` handler per MISSION_* message (dispatched by
    name from :meth:`handle`, most a few lines), all over one upload's state behind one lock.

    Args:
        check_item: raises PlanError if one item cannot be flown (called as it arrives).
        check_mission: raises PlanError if the whole list cannot (called before it is accepted).
        on_mission: called with the accepted list (also with [] on clear) - it must persist it.
        on_set_current: called with a seq; returns an error text or None.
        notify: STATUSTEXT sender (text, severity).
    """

    def __init__(self, ep: Endpoint, check_item: Callable[[MissionItem], None],
                 check_mission: Callable[[list[MissionItem]], None],
                 on_mission: Callable[[list[MissionItem]], None],
                 on_set_current: Callable[[int], str | None],
                 notify: Callable[[str, int], None], max_items: int = 500,
                 item_timeout_s: float = 1.5, retries: int = 5) -> None:
        self.ep = ep
        self.check_item = check_item
        self.check_mission = check_mission
        self.on_mission = on_mission
        self.on_set_current = on_set_current
        self.notify = notify
        self.max_items = max_items
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.items: list[MissionItem] = []
        self.current = 0
        self.upload: Upload | None = None
        self.counters = MissionCounters()
        self._lock = threading.Lock()

    # ----- helpers -----------------------------------------------------------------------------
    def _ack(self, rx: Received, result: int) -> None:
        msg = rx.msg
        self.ep.send(self.ep.encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                        getattr(msg, "mission_type", 0)), rx.addr)

    def _request(self, up: Upload, seq: int) -> None:
        self.ep.send(self.ep.encoder.mission_request_int_encode(up.peer[0], up.peer[1], seq,
                                                                mav.MAV_MISSION_TYPE_MISSION), up.addr)

    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, self.ep.system_id) and msg.target_component in (
            0, self.ep.component_id, mav.MAV_COMP_ID_ALL)

    def set_items(self, items: list[MissionItem], current: int = 0) -> None:
        """Load a stored mission (at start-up)."""
        with self._lock:
            self.items = list(items)
            self.current = current

    # ----- the protocol --------------------------------------------------------------------------
    HANDLED = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT",
               "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_ACK")

    def handle(self, rx: Received) -> bool:
        """Handle a MISSION_* message; True when it was one (addressed to us or not)."""
        msg = rx.msg
        kind = msg.get_type()
        if kind not in self.HANDLED:
            return False
        if not self._for_us(msg):
            return True
        with self._lock:
            if getattr(msg, "mission_type", 0) != mav.MAV_MISSION_TYPE_MISSION and kind != "MISSION_ACK":
                self._ack(rx, mav.MAV_MISSION_UNSUPPORTED)  # fences and rally points are not ours
                return True
            getattr(self, "_on_" + kind.lower())(rx)
        return True

    def _on_mission_count(self, rx: Received) -> None:
        msg = rx.msg
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.upload is not None and self.upload.peer != peer:
            self._ack(rx, mav.MAV_MISSION_DENIED)
            self.notify(f"mission upload from {peer[0]}/{peer[1]} refused: another upload is running",
                        mav.MAV_SEVERITY_WARNING)
            return
        count = int(msg.count)
        if count > self.max_items:
            self.upload = None
            self.counters.uploads_refused += 1
            self.notify(f"mission of {count} items refused: at most {self.max_items}", mav.MAV_SEVERITY_WARNING)
            self._ack(rx, mav.MAV_MISSION_NO_SPACE)
            return
        if count == 0:
            self.upload = None
            self._commit(rx, [])
            return
        self.upload = Upload(peer, rx.addr, count, [], time.monotonic() + self.item_timeout_s, self.retries)
        self._request(self.upload, 0)

    def _on_mission_item_int(self, rx: Received) -> None:
        self._on_item(rx, item_from_int)

    def _on_mission_item(self, rx: Received) -> None:
        self._on_item(rx, item_from_float)

    def _on_item(self, rx: Received, decode) -> None:
        msg = rx.msg
        up = self.upload
        if up is None or up.peer != (msg.get_srcSystem(), msg.get_srcComponent()):
            return  # not uploading (a late duplicate): nothing to answer
        expected = len(up.items)
        if msg.seq != expected:
            if msg.seq > expected:
                self.counters.out_of_sequence += 1
                self._ack(rx, mav.MAV_MISSION_INVALID_SEQUENCE)
            self._request(up, expected)
            up.deadline = time.monotonic() + self.item_timeout_s
            return
        item = decode(msg)
        try:
            if item.seq > 0:  # item 0 is home (ArduPilot): stored, not flown
                self.check_item(item)
            else:
                check_home(item)
        except PlanError as exc:
            self._refuse(rx, exc)
            return
        except Exception as exc:  # noqa: BLE001 - a check that fails on an absurd value is a refusal too
            self._refuse(rx, PlanError(item.seq, mav.MAV_MISSION_ERROR, f"cannot be checked: {exc}", item.command))
            return
        up.items.append(item)
        if len(up.items) < up.count:
            up.deadline = time.monotonic() + self.item_timeout_s
            up.retries_left = self.retries
            self._request(up, len(up.items))
            return
        items = up.items
        try:
            self.check_mission(items)
        except PlanError as exc:
            self._refuse(rx, exc)
            return
        except Exception as exc:  # noqa: BLE001 - e.g. LOITER_TURNS of 1e38 turns: numpy's size limit
            self._refuse(rx, PlanError(len(items) - 1, mav.MAV_MISSION_ERROR, f"cannot be planned: {exc}"))
            return
        self.upload = None
        self._commit(rx, items)

    def _refuse(self, rx: Received, exc: PlanError) -> None:
        self.upload = None
        self.counters.uploads_refused += 1
        self.notify(f"mission refused: {exc}", mav.MAV_SEVERITY_WARNING)  # the reason first, then the NACK
        self._ack(rx, exc.result)

    def _commit(self, rx: Received, items: list[MissionItem]) -> None:
        try:
            self.on_mission(items)
        except Exception as exc:  # noqa: BLE001 - e.g. it could not be saved: the old one stays
            self.counters.uploads_refused += 1
            self._ack(rx, mav.MAV_MISSION_ERROR)
            self.notify(f"mission not accepted: {exc}", mav.MAV_SEVERITY_ERROR)
            return
        self.items = list(items)
        self.current = 0
        self.counters.uploads_accepted += 1
        self._ack(rx, mav.MAV_MISSION_ACCEPTED)
        self.notify(f"mission of {max(0, len(items) - 1)} items accepted (item 0 is home)" if items
                    else "mission cleared", mav.MAV_SEVERITY_INFO)
        why = home_warning(items)
        if why is not None:
            self.counters.home_not_global += 1
            self.notify(why, mav.MAV_SEVERITY_WARNING)

    def _on_mission_request_list(self, rx: Received) -> None:
        msg = rx.msg
        self.counters.downloads += 1
        self.ep.send(self.ep.encoder.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                          len(self.items), mav.MAV_MISSION_TYPE_MISSION), rx.addr)

    def _send_item(self, rx: Received, as_int: bool) -> None:
        msg = rx.msg
        if not 0 <= msg.seq < len(self.items):
            self._ack(rx, mav.MAV_MISSION_INVALID_SEQUENCE)
            return
        item = self.items[msg.seq]
        make = item_int_message if as_int else item_float_message
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        self.ep.send(make(self.ep, target, item, int(msg.seq == self.current)), rx.addr)

    def _on_mission_request_int(self, rx: Received) -> None:
        self._send_item(rx, True)

    def _on_mission_request(self, rx: Received) -> None:
        self._send_item(rx, False)

    def _on_mission_clear_all(self, rx: Received) -> None:
        self.upload = None
        self._commit(rx, [])

    def _on_mission_set_current(self, rx: Received) -> None:
        seq = int(rx.msg.seq)
        why = self.set_current(seq)
        if why is not None:
            self.notify(f"MISSION_SET_CURRENT {seq} refused: {why}", mav.MAV_SEVERITY_WARNING)

    def set_current(self, seq: int) -> str | None:
        """Jump to item ``seq`` (also from MAV_CMD_DO_SET_MISSION_CURRENT); an error text or None."""
        if not 1 <= seq < len(self.items):
            return f"no item {seq} (mission has items 1..{len(self.items) - 1})"
        why = self.on_set_current(seq)
        if why is None:
            self.current = seq
            self.send_current()
        return why

    def _on_mission_ack(self, rx: Received) -> None:
        pass  # the end of a download (nothing is held open for it)

    # ----- driven from outside -----------------------------------------------------------------------
    def service(self, now: float | None = None) -> None:
        """Re-request an overdue item, or cancel the upload after the retries (call often)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            up = self.upload
            if up is None or now < up.deadline:
                return
            if up.retries_left <= 0:
                self.upload = None
                self.counters.uploads_timed_out += 1
                self.ep.send(self.ep.encoder.mission_ack_encode(up.peer[0], up.peer[1],
                                                                mav.MAV_MISSION_OPERATION_CANCELLED,
                                                                mav.MAV_MISSION_TYPE_MISSION), up.addr)
                self.notify(f"mission upload cancelled: item {len(up.items)} of {up.count} never came",
                            mav.MAV_SEVERITY_WARNING)
                return
            up.retries_left -= 1
            up.deadline = now + self.item_timeout_s
            self.counters.items_re_requested += 1
            self._request(up, len(up.items))

    def send_current(self, state: int | None = None, mission_mode: int = 0) -> None:
        """MISSION_CURRENT (seq, total, mission_state, mission_mode) to every ground station."""
        total = len(self.items) - 1 if self.items else 0
        if state is None:
            state = mav.MISSION_STATE_NO_MISSION if not self.items else mav.MISSION_STATE_NOT_STARTED
        self.ep.send(self.ep.encoder.mission_current_encode(self.current, max(0, total), state, mission_mode))

    def item_reached(self, seq: int) -> None:
        self.ep.send(self.ep.encoder.mission_item_reached_encode(seq))
