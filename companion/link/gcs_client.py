"""A scriptable ground station (``companion gcs ...``): the client side of the mission protocol.

It listens where a ground station listens (``udpin``, 127.0.0.1:14550 by default, which the companion
sends to) or talks to a given address (``udpout``), waits for the companion's autopilot heartbeat and
then uploads, downloads, clears or starts a mission, with the protocol's timeouts and retries.
Mission files are QGC WPL 110 (read with pymavlink's ``mavwp``) or QGroundControl's ``.plan`` JSON
(:mod:`companion.link.qgc_plan`): :func:`load_mission_file` tells them apart by content (a first line
``QGC WPL 110``, or a JSON object), :func:`save_mission_file` by suffix (``.plan`` or not).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from companion.core.plan import MissionItem
from companion.link.mavlink import VEHICLE_UNSIGNED_OK, Endpoint, mav, parse_address
from companion.link.missions import item_from_float, item_from_int, item_int_message


def mission_result_name(code: int) -> str:
    try:
        return mav.enums["MAV_MISSION_RESULT"][code].name
    except (KeyError, AttributeError):
        return str(code)


def mav_result_name(code: int) -> str:
    try:
        return mav.enums["MAV_RESULT"][code].name
    except (KeyError, AttributeError):
        return str(code)


class GcsError(RuntimeError):
    pass


def load_wpl(path: str | Path) -> list[MissionItem]:
    """A QGC WPL 110 file as mission items (clear errors for a missing or malformed file)."""
    from pymavlink import mavwp

    path = Path(path)
    if not path.exists():
        raise GcsError(f"{path}: no such file")
    loader = mavwp.MAVWPLoader()
    try:
        loader.load(str(path))
    except Exception as exc:  # noqa: BLE001 - mavwp raises bare Exceptions on bad lines
        raise GcsError(f"{path}: not a QGC WPL 110 file: {exc}") from None
    return [item_from_float(loader.wp(i)) for i in range(loader.count())]


def load_mission_file(path: str | Path) -> list[MissionItem]:
    """A QGC WPL 110 file or a QGroundControl .plan, told apart by content, not by suffix."""
    from companion.link.qgc_plan import PlanFileError, is_plan_text, parse_plan

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise GcsError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GcsError(f"{path}: cannot be read: {exc}") from None
    first = text.lstrip().split("\n", 1)[0].strip()
    if first.startswith("QGC WPL"):
        return load_wpl(path)
    if is_plan_text(text):
        try:
            return parse_plan(text, str(path))
        except PlanFileError as exc:
            raise GcsError(str(exc)) from None
    raise GcsError(f"{path}: neither a QGC WPL 110 file (first line 'QGC WPL 110') nor a QGroundControl "
                   f".plan (JSON); the first line is {first[:40]!r}")


def save_mission_file(items: list[MissionItem], path: str | Path) -> None:
    """A .plan when the suffix is .plan (NaN as null), else QGC WPL 110."""
    if Path(path).suffix.lower() == ".plan":
        from companion.link.qgc_plan import PlanFileError, save_plan

        try:
            save_plan(items, path)
        except PlanFileError as exc:
            raise GcsError(f"{path}: {exc}") from None
    else:
        save_wpl(items, path)


def save_wpl(items: list[MissionItem], path: str | Path) -> None:
    lines = ["QGC WPL 110"]
    for it in items:
        lines.append("\t".join(str(v) for v in (
            it.seq, int(it.seq == 0), it.frame, it.command, f"{it.param1:.8g}", f"{it.param2:.8g}",
            f"{it.param3:.8g}", f"{it.param4:.8g}", f"{it.x:.10f}", f"{it.y:.10f}", f"{it.z:.6f}",
            it.autocontinue)))
    Path(path).write_text("\n".join(lines) + "\n")


class GcsClient:
    """Args:
    listen: ``HOST:PORT`` to bind and wait for the companion there (udpin), or
    connect: ``HOST:PORT`` of the companion's ground-station link (udpout).
    signing_key: sign what we send (MAVLink 2) and take only signed answers.
    """

    def __init__(self, listen: str | None = "127.0.0.1:14550", connect: str | None = None,
                 system_id: int = 255, component_id: int = 190, timeout_s: float = 1.5, retries: int = 5,
                 log: Callable[[str], None] | None = None, signing_key: bytes | None = None) -> None:
        if connect:
            self.ep = Endpoint(("127.0.0.1", 0) if parse_address(connect)[0].startswith("127.") else ("0.0.0.0", 0),
                               [parse_address(connect)], system_id, component_id)
        else:
            self.ep = Endpoint(parse_address(listen or "127.0.0.1:14550"), [], system_id, component_id)
        if signing_key is not None:
            self.ep.setup_signing(signing_key, allow_unsigned=VEHICLE_UNSIGNED_OK.__contains__)
        self.timeout_s = timeout_s
        self.retries = retries
        self.target: tuple[int, int] | None = None
        self.log = log or (lambda text: None)
        self.texts: list[str] = []
        self._chunks: dict[int, list[str]] = {}

    def close(self) -> None:
        self.ep.close()

    def __enter__(self) -> GcsClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _heartbeat(self) -> None:
        self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                      mav.MAV_STATE_ACTIVE))

    def _recv(self, until: float):
        while time.monotonic() < until:
            for rx in self.ep.poll(min(0.05, max(0.0, until - time.monotonic()))):
                msg = rx.msg
                if msg.get_type() == "STATUSTEXT":
                    text = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
                    text = text.rstrip("\x00")
                    ident = getattr(msg, "id", 0)
                    if ident:  # a chunk of a longer text: put it back together
                        self._chunks.setdefault(ident, []).append(text)
                        if len(text) == 50:
                            yield msg
                            continue
                        text = "".join(self._chunks.pop(ident))
                    self.texts.append(text)
                    self.log(f"companion: {text}")
                yield msg

    def connect(self, timeout_s: float = 10.0) -> tuple[int, int]:
        """Wait for an autopilot heartbeat (the companion's); returns its (system, component)."""
        end = time.monotonic() + timeout_s
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:
                self._heartbeat()
                next_hb = time.monotonic() + 1.0
            for msg in self._recv(min(end, time.monotonic() + 0.2)):
                if msg.get_type() == "HEARTBEAT" and msg.autopilot != mav.MAV_AUTOPILOT_INVALID \
                        and msg.type != mav.MAV_TYPE_GCS and msg.system_status not in (
                            mav.MAV_STATE_UNINIT, mav.MAV_STATE_BOOT):  # booting: no vehicle yet
                    self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                    return self.target
        raise GcsError(f"no autopilot heartbeat within {timeout_s:g} s (is the companion running and sending "
                       f"to this address?)")

    def _wait(self, pred, timeout_s: float):
        for msg in self._recv(time.monotonic() + timeout_s):
            if pred(msg):
                return msg
        return None

    # ----- missions --------------------------------------------------------------------------------------
    def upload(self, items: list[MissionItem]) -> None:
        """Upload ``items`` (item 0 is home); raises GcsError with the MAV_MISSION_RESULT if refused."""
        assert self.target is not None, "connect() first"
        sysid, compid = self.target
        count_msg = self.ep.encoder.mission_count_encode(sysid, compid, len(items), mav.MAV_MISSION_TYPE_MISSION)
        self.ep.send(count_msg)
        tries = 0
        sent = set()
        texts_before = len(self.texts)
        while True:
            msg = self._wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")
                             and m.target_system == self.ep.system_id, self.timeout_s)
            if msg is None:
                tries += 1
                if tries > self.retries:
                    raise GcsError("upload: no answer from the companion")
                if not sent:
                    self.ep.send(count_msg)
                continue
            tries = 0
            if msg.get_type() == "MISSION_ACK":
                if msg.type != mav.MAV_MISSION_ACCEPTED:
                    if len(self.texts) == texts_before:  # the reason can follow the NACK (a failed save)
                        self._wait(lambda m: m.get_type() == "STATUSTEXT" and len(self.texts) > texts_before, 0.5)
                    why = self.texts[-1] if len(self.texts) > texts_before else ""
                    raise GcsError(f"upload refused: {mission_result_name(msg.type)} {why}".strip())
                self.log(f"uploaded {len(items)} items")
                return
            if not 0 <= msg.seq < len(items):
                raise GcsError(f"companion asked for item {msg.seq} of {len(items)}")
            sent.add(msg.seq)
            self.ep.send(item_int_message(self.ep, self.target, items[msg.seq], int(msg.seq == 0)))

    def download(self) -> list[MissionItem]:
        assert self.target is not None, "connect() first"
        sysid, compid = self.target
        for _ in range(self.retries + 1):
            self.ep.send(self.ep.encoder.mission_request_list_encode(sysid, compid, mav.MAV_MISSION_TYPE_MISSION))
            msg = self._wait(lambda m: m.get_type() == "MISSION_COUNT", self.timeout_s)
            if msg is not None:
                break
        else:
            raise GcsError("download: no MISSION_COUNT")
        items: list[MissionItem] = []
        while len(items) < msg.count:
            seq = len(items)
            for _ in range(self.retries + 1):
                self.ep.send(self.ep.encoder.mission_request_int_encode(sysid, compid, seq,
                                                                        mav.MAV_MISSION_TYPE_MISSION))
                got = self._wait(lambda m, s=seq: m.get_type() == "MISSION_ITEM_INT" and m.seq == s, self.timeout_s)
                if got is not None:
                    items.append(item_from_int(got))
                    break
            else:
                raise GcsError(f"download: item {seq} never came")
        self.ep.send(self.ep.encoder.mission_ack_encode(sysid, compid, mav.MAV_MISSION_ACCEPTED,
                                                        mav.MAV_MISSION_TYPE_MISSION))
        return items

    def clear(self) -> None:
        assert self.target is not None, "connect() first"
        for _ in range(self.retries + 1):
            self.ep.send(self.ep.encoder.mission_clear_all_encode(*self.target, mav.MAV_MISSION_TYPE_MISSION))
            ack = self._wait(lambda m: m.get_type() == "MISSION_ACK", self.timeout_s)
            if ack is not None:
                if ack.type != mav.MAV_MISSION_ACCEPTED:
                    raise GcsError(f"clear refused: {mission_result_name(ack.type)}")
                return
        raise GcsError("clear: no answer")

    # ----- commands --------------------------------------------------------------------------------------
    def command(self, command: int, *params: float, timeout_s: float = 15.0) -> int:
        """COMMAND_LONG to the companion; the MAV_RESULT (resent until an ACK, up to ``timeout_s``)."""
        assert self.target is not None, "connect() first"
        p = list(params) + [0.0] * (7 - len(params))
        end = time.monotonic() + timeout_s
        attempt = 0
        while time.monotonic() < end:
            self.ep.send(self.ep.encoder.command_long_encode(*self.target, command, attempt, *p[:7]))
            attempt += 1
            ack = self._wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command
                             and m.result != mav.MAV_RESULT_IN_PROGRESS, max(self.timeout_s, 6.0))
            if ack is not None:
                return int(ack.result)
        raise GcsError(f"command {command}: no COMMAND_ACK within {timeout_s:g} s")

    def start(self, first: int = 1) -> None:
        """Arm (the companion arms the vehicle) and MISSION_START from item ``first``."""
        res = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if res != mav.MAV_RESULT_ACCEPTED:
            raise GcsError(f"arming refused: {mav_result_name(res)}")
        res = self.command(mav.MAV_CMD_MISSION_START, first, 0)
        if res != mav.MAV_RESULT_ACCEPTED:
            why = self.texts[-1] if self.texts else ""
            raise GcsError(f"MISSION_START refused: {mav_result_name(res)} {why}".strip())

    def follow(self, timeout_s: float, on_reached: Callable[[int], None] | None = None) -> bool:
        """Watch MISSION_ITEM_REACHED until MISSION_CURRENT says complete; True if it completed."""
        end = time.monotonic() + timeout_s
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:
                self._heartbeat()
                next_hb = time.monotonic() + 1.0
            for msg in self._recv(min(end, time.monotonic() + 0.5)):
                kind = msg.get_type()
                if kind == "MISSION_ITEM_REACHED":
                    self.log(f"reached item {msg.seq}")
                    if on_reached is not None:
                        on_reached(int(msg.seq))
                elif kind == "MISSION_CURRENT" and msg.mission_state == mav.MISSION_STATE_COMPLETE:
                    return True
        return False
