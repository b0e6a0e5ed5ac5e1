"""The one module that wraps pymavlink: MAVLink 2 framing (ardupilotmega dialect) over UDP sockets.

Nothing else in the project imports pymavlink. It uses the dialect module directly (not ``mavutil``,
whose process-wide dialect and environment globals it thereby avoids) and adds ESC_INFO (290) and
ESC_STATUS (291), which the PyPI release of pymavlink leaves out as work-in-progress (generated from
``esc_messages.xml`` by ``make dialect``).

An :class:`Endpoint` is one UDP socket with a set of peers. Like ``udpin``, it learns a peer from the
first valid MAVLink packet that peer sends and answers all known peers; like ``udpout``, it can be
given fixed peers to talk to first. Each peer has its own parser, so frames from two peers never mix.
Sending is thread-safe (one encoder, one sequence counter, behind a lock); receiving is done by one
thread at a time through :meth:`Endpoint.poll`, which never blocks longer than its timeout.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.link import esc_messages_gen as _esc

# Register the two ESC messages beside the dialect's own (ids that the dialect does not define).
mav.mavlink_map.setdefault(_esc.MAVLINK_MSG_ID_ESC_INFO, _esc.MAVLink_esc_info_message)
mav.mavlink_map.setdefault(_esc.MAVLINK_MSG_ID_ESC_STATUS, _esc.MAVLink_esc_status_message)

#: Message classes and constants for the rest of the project (``mavlink.mav.MAV_TYPE_SUBMARINE``...).
MAVError = mav.MAVError
Message = mav.MAVLink_message
ESC_FAILURE_GENERIC = _esc.ESC_FAILURE_GENERIC
ESC_FAILURE_MOTOR_STUCK = _esc.ESC_FAILURE_MOTOR_STUCK
ESC_FAILURE_INCONSISTENT_CMD = _esc.ESC_FAILURE_INCONSISTENT_CMD
ESC_CONNECTION_TYPE_PPM = _esc.ESC_CONNECTION_TYPE_PPM
MAX_DATAGRAM = 65535

Address = tuple[str, int]


def esc_info(time_usec: int, failure_flags: list[int], online: int, counter: int = 0) -> Message:
    """ESC_INFO for four ESCs (index 0)."""
    return _esc.MAVLink_esc_info_message(0, time_usec, counter & 0xFFFF, 4, ESC_CONNECTION_TYPE_PPM,
                                         online & 0xFF, failure_flags, [0, 0, 0, 0], [32767] * 4)


def esc_status(time_usec: int, rpm: list[int]) -> Message:
    return _esc.MAVLink_esc_status_message(0, time_usec, rpm, [0.0] * 4, [0.0] * 4)


def parse_address(text: str, default_host: str = "127.0.0.1") -> Address:
    """``host:port`` or ``port`` -> (host, port), with a clear error."""
    host, _, port = str(text).rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"bad address {text!r}: expected HOST:PORT") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"bad port in {text!r}")
    return (host or default_host, p)


class TlogWriter:
    """A MAVLink telemetry log (.tlog): each packet preceded by its 8-byte big-endian time in µs since
    the epoch, as MAVProxy writes it, so pymavlink's ``mavlogdump.py`` and MAVExplorer read it.
    Both directions go in; writes are serialised, and the file is flushed every second."""

    def __init__(self, path) -> None:
        import struct
        from pathlib import Path

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self._pack = struct.Struct(">Q").pack
        self._last_flush = time.monotonic()
        self.packets = 0

    def write(self, buf: bytes, time_s: float | None = None) -> None:
        """Append one packet, stamped now (or at ``time_s``, seconds since the epoch)."""
        with self._lock:
            if self._fh is None:
                return
            stamp = time.time() if time_s is None else time_s
            self._fh.write(self._pack(max(0, int(stamp * 1e6))) + bytes(buf))
            self.packets += 1
            now = time.monotonic()
            if now - self._last_flush > 1.0:
                self._fh.flush()
                self._last_flush = now

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None


def encoder(system_id: int = 1, component_id: int = 1) -> mav.MAVLink:
    """A MAVLink 2 encoder (no file): ``encoder(...).<message>_encode(...)`` builds messages,
    :func:`pack` frames them with this encoder's identity and sequence."""
    return mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)


def pack(enc: mav.MAVLink, msg: Message) -> bytes:
    """The packet of ``msg`` from ``enc`` (advances its sequence number); not thread-safe."""
    buf = msg.pack(enc)
    enc.seq = (enc.seq + 1) % 256
    return buf


def read_tlog(path) -> Iterator[tuple[float, Message]]:
    """The messages of a .tlog (:class:`TlogWriter`'s framing): ``(timestamp [s since the epoch], message)``.

    Each record is an 8-byte big-endian µs time and one MAVLink 1 or 2 packet, decoded by the dialect
    (CRC checked). A truncated tail ends the log; bad bytes (a corrupt record, or a file that is not
    all tlog) are skipped by moving on one byte at a time until a record decodes again. Messages the
    dialect does not know are passed over. Raises FileNotFoundError for a missing file.
    """
    import struct
    from pathlib import Path

    data = Path(path).read_bytes()
    dec = mav.MAVLink(None)
    unpack_time = struct.Struct(">Q").unpack_from
    n, i, synced = len(data), 0, True
    while i + 8 < n:
        j = i + 8
        magic = data[j]
        if magic == mav.PROTOCOL_MARKER_V2 and j + 3 <= n:
            size = 12 + data[j + 1] + (mav.MAVLINK_SIGNATURE_BLOCK_LEN if data[j + 2] & mav.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == mav.PROTOCOL_MARKER_V1 and j + 2 <= n:
            size = 8 + data[j + 1]
        else:
            i, synced = i + 1, False
            continue
        if j + size > n:
            if synced:
                break  # a truncated last record
            i += 1
            continue
        try:
            msg = dec.decode(bytearray(data[j:j + size]))
        except Exception:  # noqa: BLE001 - pymavlink raises MAVError, struct.error and others on bad bytes
            i, synced = i + 1, False
            continue
        if msg.get_type().startswith("UNKNOWN"):
            if synced:
                i = j + size
            else:
                i += 1
            continue
        synced = True
        i = j + size
        yield unpack_time(data, j - 8)[0] * 1e-6, msg


@dataclass
class Received:
    """A parsed message, who sent it and when it arrived (monotonic wall clock [s])."""

    msg: Message
    addr: Address
    rx_time: float
    raw: bytes


@dataclass
class LinkStats:
    rx_packets: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    tx_messages: int = 0
    tx_errors: int = 0


class Endpoint:
    """A MAVLink 2 UDP endpoint.

    Args:
        bind: local address; port 0 picks a free one (see :attr:`address`).
        peers: addresses to send to from the start (``udpout`` style).
        system_id / component_id: this endpoint's MAVLink identity.
        learn_peers: add any address that sends a valid packet (``udpin`` style).
        max_peers: learned peers kept at most (the oldest is dropped).
    """

    def __init__(
        self,
        bind: Address = ("127.0.0.1", 0),
        peers: Iterable[Address] = (),
        system_id: int = 1,
        component_id: int = 1,
        learn_peers: bool = True,
        max_peers: int = 8,
    ) -> None:
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"bad MAVLink id {system_id}/{component_id}")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.address: Address = self.sock.getsockname()
        self.fixed_peers: list[Address] = [tuple(p) for p in peers]  # type: ignore[misc]
        self.learned: dict[Address, float] = {}
        self.learn_peers = learn_peers
        self.max_peers = max_peers
        self.system_id = system_id
        self.component_id = component_id
        self.encoder = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parsers: dict[Address, mav.MAVLink] = {}
        self._send_lock = threading.Lock()
        self.stats = LinkStats()
        self.closed = False
        self.tlog: TlogWriter | None = None  # set to record both directions

    # ----- sending --------------------------------------------------------------------------------
    @property
    def peers(self) -> list[Address]:
        return self.fixed_peers + [a for a in self.learned if a not in self.fixed_peers]

    def pack(self, msg: Message) -> bytes:
        with self._send_lock:
            buf = msg.pack(self.encoder)
            self.encoder.seq = (self.encoder.seq + 1) % 256
            return buf

    def send(self, msg: Message, to: Address | None = None) -> None:
        """Encode once, send to ``to`` or to every peer. Socket errors are counted, never raised."""
        buf = self.pack(msg)
        self.send_raw(buf, [to] if to is not None else self.peers)
        self.stats.tx_messages += 1

    def send_raw(self, buf: bytes, targets: Iterable[Address]) -> None:
        if self.tlog is not None:
            self.tlog.write(buf)
        for addr in targets:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self.stats.tx_errors += 1

    # ----- receiving ------------------------------------------------------------------------------
    def _parser(self, addr: Address) -> mav.MAVLink:
        p = self._parsers.get(addr)
        if p is None:
            p = mav.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
            p.robust_parsing = True
            if len(self._parsers) > 4 * self.max_peers:
                self._parsers.clear()
            self._parsers[addr] = p
        return p

    def poll(self, timeout: float = 0.0) -> list[Received]:
        """Everything that has arrived, waiting at most ``timeout`` [s] for the first datagram."""
        out: list[Received] = []
        if self.closed:
            return out
        if timeout > 0:
            try:
                ready, _, _ = select.select([self.sock], [], [], timeout)
            except (OSError, ValueError):
                return out
            if not ready:
                return out
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            now = time.monotonic()
            self.stats.rx_packets += 1
            parser = self._parser(addr)
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises MAVError and others on malformed input
                self.stats.rx_bad += 1
                continue
            valid = False
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.stats.rx_bad += 1
                    continue
                valid = True
                self.stats.rx_messages += 1
                raw = bytes(m.get_msgbuf())
                if self.tlog is not None:
                    self.tlog.write(raw)
                out.append(Received(m, addr, now, raw))
            if valid and self.learn_peers and addr not in self.fixed_peers:
                if addr not in self.learned and len(self.learned) >= self.max_peers:
                    self.learned.pop(next(iter(self.learned)))
                self.learned[addr] = now
        return out

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


def finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def statustext(ep: Endpoint, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> Message:
    """One STATUSTEXT (the first 50 characters); :func:`statustext_chunks` for longer texts."""
    return ep.encoder.statustext_encode(severity, text[:50].encode("ascii", "replace"))


_chunk_ids = iter(range(1, 1 << 62))


def statustext_chunks(ep: Endpoint, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> list[Message]:
    """A text of any length as MAVLink 2 STATUSTEXT chunks (``id``, ``chunk_seq``), which MAVProxy and
    QGroundControl put back together; a text of up to 50 characters is one plain STATUSTEXT."""
    raw = text.encode("ascii", "replace")[:50 * 20]
    if len(raw) <= 50:
        return [ep.encoder.statustext_encode(severity, raw)]
    ident = next(_chunk_ids) % 65535 + 1
    parts = [raw[i:i + 50] for i in range(0, len(raw), 50)]
    if len(parts[-1]) == 50:
        parts.append(b"")  # a full last chunk: an empty one ends the text
    return [ep.encoder.statustext_encode(severity, part, ident, seq) for seq, part in enumerate(parts)]


def command_long(ep: Endpoint, target: tuple[int, int], command: int, *params: float) -> Message:
    p = list(params) + [0.0] * (7 - len(params))
    return ep.encoder.command_long_encode(target[0], target[1], command, 0, *p[:7])


def param_id(msg: Message) -> str:
    """A PARAM_* message's id as text (pymavlink gives str or bytes, NUL padded)."""
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return pid.split("\x00", 1)[0]
