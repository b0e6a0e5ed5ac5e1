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

MAVLink 2 signing (:meth:`Endpoint.setup_signing`): the one encoder signs everything sent, and every
per-peer parser verifies what arrives with pymavlink's rules, sharing one replay state (the last
timestamp of each (link, system, component) stream), so a packet replayed from another address is
still old. Refusals are counted on :class:`LinkStats` and reported to :attr:`Endpoint.on_refused`.
Keys: :func:`load_signing_key` (a 32-byte file, permissions checked), :func:`key_from_passphrase`
(MAVProxy's ``signing setup`` derivation). See docs/reliability.md, "Signing".
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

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


def _reset_parser(parser) -> None:
    """Drop a parser's partial frame (each UDP datagram holds whole MAVLink frames)."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mav.HEADER_LEN_V1 + 2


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
    rx_signed: int = 0  # accepted with a good signature (signing on)
    rx_unsigned_refused: int = 0  # no signature (or MAVLink 1), not on the allowed-unsigned list
    rx_bad_signature: int = 0  # a signature that is not ours (wrong key, altered packet)
    rx_replay: int = 0  # a good signature with an old timestamp (replayed, or a clock a minute behind)


# ----- MAVLink 2 signing ------------------------------------------------------------------------------
SIGNING_EPOCH = 1420070400  # 2015-01-01 00:00:00 UTC: signing timestamps count 10 µs from here
MSG_SETUP_SIGNING = mav.MAVLINK_MSG_ID_SETUP_SIGNING

#: What a ground station may send unsigned to a signing companion: only traffic that reads (the
#: heartbeat, the parameter list and reads, a mission download) and what a radio modem injects. MAVLink
#: FTP is here only because our FTP server serves nothing (it NAKs every request); docs/reliability.md.
GCS_UNSIGNED_OK = frozenset({
    mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, mav.MAVLINK_MSG_ID_MISSION_REQUEST,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST_INT, mav.MAVLINK_MSG_ID_MISSION_ACK,
    mav.MAVLINK_MSG_ID_RADIO_STATUS, mav.MAVLINK_MSG_ID_RADIO, mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
})
#: What a signing SITL vehicle takes unsigned: the read-only list (its FTP is not served at all).
VEHICLE_INBOUND_UNSIGNED_OK = GCS_UNSIGNED_OK - {mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL}
#: What the companion takes unsigned from a signing vehicle: only what a radio modem injects (a signing
#: vehicle signs all it sends; an unsigned state message is a forgery or a misconfigured vehicle).
VEHICLE_UNSIGNED_OK = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS, mav.MAVLINK_MSG_ID_RADIO})


class SigningError(ValueError):
    """A signing key that cannot be used (missing, unsafe permissions, wrong size, bad passphrase)."""


def signing_timestamp(now: float | None = None) -> int:
    """Now as a MAVLink signing timestamp (10 µs units since 2015-01-01, as MAVProxy computes it)."""
    t = time.time() if now is None else now
    return int((max(t, SIGNING_EPOCH) - SIGNING_EPOCH) * 1e5)


def _check_key(key: bytes, where: str) -> bytes:
    if len(key) != 32:
        raise SigningError(f"{where}: a signing key is 32 bytes, got {len(key)}")
    if not any(key):
        raise SigningError(f"{where}: an all-zero key means 'signing off' in MAVLink; use a random key")
    return bytes(key)


def load_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte key in ``path``: exactly 32 raw bytes, or 64 hex digits (surrounding whitespace
    ignored). The file must be private to its owner (no group/other permission bits): SigningError
    says ``chmod 600`` otherwise, and for a missing, empty or malformed file."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise SigningError(f"signing key file {p}: no such file") from None
    except OSError as exc:
        raise SigningError(f"signing key file {p}: {exc.strerror}") from None
    if not p.is_file():
        raise SigningError(f"signing key file {p}: not a regular file")
    mode = st.st_mode & 0o777
    if mode & 0o077:
        raise SigningError(f"signing key file {p} is accessible by group or others (mode {mode:04o}): "
                           f"run `chmod 600 {p}`")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningError(f"signing key file {p}: {exc.strerror}") from None
    if len(data) == 32:
        return _check_key(data, f"signing key file {p}")
    text = data.strip()
    if len(text) == 64:
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = None
        if key is not None:
            return _check_key(key, f"signing key file {p}")
    raise SigningError(f"signing key file {p}: expected exactly 32 raw bytes or 64 hex digits, got "
                       f"{len(data)} bytes")


def key_from_passphrase(text: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` / ``signing key PASSPHRASE`` derive: SHA-256 of
    the ASCII passphrase (MAVProxy encodes it as ASCII, so other characters are refused here too)."""
    if not text:
        raise SigningError("empty signing passphrase")
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError:
        raise SigningError("a signing passphrase must be ASCII (MAVProxy derives keys from ASCII)") from None
    return hashlib.sha256(raw).digest()


def key_from_env(name: str, environ: dict[str, str] | None = None) -> bytes:
    """:func:`key_from_passphrase` of the environment variable ``name`` (SigningError if unset)."""
    env = os.environ if environ is None else environ
    value = env.get(name)
    if value is None:
        raise SigningError(f"environment variable {name} (the signing passphrase) is not set")
    return key_from_passphrase(value)


def resolve_signing_key(key_file: str | None, passphrase_env: str | None,
                        environ: dict[str, str] | None = None) -> bytes | None:
    """The key of ``key_file`` or of the passphrase in ``$passphrase_env``; None when both are unset."""
    if key_file and passphrase_env:
        raise SigningError("give a signing key file or a passphrase variable, not both")
    if key_file:
        return load_signing_key(key_file)
    if passphrase_env:
        return key_from_env(passphrase_env, environ)
    return None


@dataclass(frozen=True)
class Refusal:
    """A packet refused by signing: ``kind`` is 'unsigned', 'bad_signature' or 'replay'."""

    kind: str
    msg_id: int
    src_system: int
    src_component: int
    addr: Address


class _Parser(mav.MAVLink):
    """pymavlink's parser, with the signature checked before the timestamp and each refusal classified.

    pymavlink's ``check_signature`` records a stream's timestamp before it compares the signature, so
    one forged packet with a far-future timestamp would make every genuine packet of that stream look
    old; here the HMAC is compared first and pymavlink's timestamp rules (strictly newer than the
    stream's last; a new stream at most one minute behind our clock) run only for a good signature.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.refusals: list[tuple[str, int, int, int]] = []  # (kind, msg id, system, component)
        self._sig_fail: str | None = None

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        key = self.signing.secret_key
        assert key is not None
        digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self._sig_fail = "bad_signature"
            return False
        if not super().check_signature(msgbuf, srcSystem, srcComponent):
            self._sig_fail = "replay"
            return False
        return True

    def decode(self, msgbuf: bytearray) -> Message:
        self._sig_fail = None
        try:
            return super().decode(msgbuf)
        except mav.MAVError as exc:
            if self.signing.secret_key is not None and exc.message == "Invalid signature":
                if msgbuf[0] == mav.PROTOCOL_MARKER_V2:
                    msg_id = msgbuf[7] | (msgbuf[8] << 8) | (msgbuf[9] << 16)
                    src = (msgbuf[5], msgbuf[6])
                else:
                    msg_id, src = msgbuf[5], (msgbuf[3], msgbuf[4])
                self.refusals.append((self._sig_fail or "unsigned", msg_id, src[0], src[1]))
            raise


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
        #: learn a sender as a peer only when one of its messages passes this (None: any valid one)
        self.learn_filter: Callable[[Message], bool] | None = None
        self.max_peers = max_peers
        self.system_id = system_id
        self.component_id = component_id
        self.encoder = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parsers: dict[Address, mav.MAVLink] = {}
        self._send_lock = threading.Lock()
        self.stats = LinkStats()
        self.closed = False
        self.tlog: TlogWriter | None = None  # set to record both directions
        self.signing_key: bytes | None = None  # see setup_signing
        self._rx_signing: mav.MAVLinkSigning | None = None  # shared by every peer's parser
        #: Called (from the polling thread) with each :class:`Refusal` when signing is on.
        self.on_refused: Callable[[Refusal], None] | None = None

    # ----- signing --------------------------------------------------------------------------------
    def setup_signing(self, key: bytes, link_id: int = 0, allow_unsigned: Callable[[int], bool] | None = None,
                      initial_timestamp: int | None = None) -> None:
        """Sign everything sent with ``key`` and verify everything received (MAVLink 2 signing).

        ``allow_unsigned(msg_id)``: whether a message without a good signature may still be taken
        (None: none may). Timestamps start at the wall clock; outgoing ones never fall behind it, and
        incoming ones follow pymavlink's replay rules with one state for all peers. Calling it again
        changes the key (a key change: streams seen under the old key start afresh);
        ``initial_timestamp`` (SETUP_SIGNING's) is a floor for our timestamps.
        """
        key = _check_key(bytes(key), "setup_signing")
        if not 0 <= link_id <= 255:
            raise ValueError(f"bad signing link id {link_id}")
        allow = allow_unsigned or (lambda _msg_id: False)
        rx = mav.MAVLinkSigning()
        rx.secret_key = key
        rx.link_id = link_id
        rx.sign_outgoing = False
        rx.allow_unsigned_callback = lambda _mav, msg_id: bool(allow(msg_id))
        rx.timestamp = signing_timestamp()
        if self._rx_signing is not None:
            rx.timestamp = max(rx.timestamp, self._rx_signing.timestamp)
        if initial_timestamp is not None:
            rx.timestamp = max(rx.timestamp, min(int(initial_timestamp), 2**48 - 1))
        with self._send_lock:
            sig = self.encoder.signing
            sig.secret_key = key
            sig.link_id = link_id
            sig.sign_outgoing = True
            sig.timestamp = max(sig.timestamp, rx.timestamp)
            self.signing_key = key
            self._rx_signing = rx
            for parser in list(self._parsers.values()):
                parser.signing = rx

    @property
    def signing(self) -> bool:
        return self.signing_key is not None

    # ----- sending --------------------------------------------------------------------------------
    @property
    def peers(self) -> list[Address]:
        return self.fixed_peers + [a for a in self.learned if a not in self.fixed_peers]

    def pack(self, msg: Message) -> bytes:
        with self._send_lock:
            if self._rx_signing is not None:  # never behind the clock, nor behind what we have accepted
                sig = self.encoder.signing
                sig.timestamp = max(sig.timestamp, signing_timestamp(), self._rx_signing.timestamp)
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
            p = _Parser(None, srcSystem=self.system_id, srcComponent=self.component_id)
            p.robust_parsing = True
            if self._rx_signing is not None:
                p.signing = self._rx_signing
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
                parser.refusals.clear()
                _reset_parser(parser)
                continue
            if parser.buf_len() > 0:  # a frame cut short: UDP never continues it in the next datagram
                self.stats.rx_bad += 1
                _reset_parser(parser)
            if parser.refusals:
                self._refused(parser, addr)
            valid = False
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    if getattr(m, "reason", "") != "Invalid signature":  # those are counted as refusals
                        self.stats.rx_bad += 1
                    continue
                valid = True
                self.stats.rx_messages += 1
                if m.get_signed():
                    self.stats.rx_signed += 1
                raw = bytes(m.get_msgbuf())
                if self.tlog is not None:
                    self.tlog.write(raw)
                out.append(Received(m, addr, now, raw))
            if valid and self.learn_peers and addr not in self.fixed_peers and (
                    self.learn_filter is None or any(self.learn_filter(m) for m in msgs)):
                if addr in self.learned:
                    del self.learned[addr]  # refreshed: the least recently heard peer goes first
                elif len(self.learned) >= self.max_peers:
                    self.learned.pop(next(iter(self.learned)))
                self.learned[addr] = now
        return out

    def _refused(self, parser: _Parser, addr: Address) -> None:
        stats = self.stats
        for kind, msg_id, sysid, compid in parser.refusals:
            if kind == "unsigned":
                stats.rx_unsigned_refused += 1
            elif kind == "bad_signature":
                stats.rx_bad_signature += 1
            else:
                stats.rx_replay += 1
            if self.on_refused is not None:
                try:
                    self.on_refused(Refusal(kind, msg_id, sysid, compid, addr))
                except Exception:  # noqa: BLE001 - a reporting failure never stops the reader
                    pass
        parser.refusals.clear()

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


def finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def statustext(ep: Endpoint | mav.MAVLink, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> Message:
    """One STATUSTEXT (the first 50 characters), from an endpoint (its ``encoder``) or an :func:`encoder`
    itself; :func:`statustext_chunks` for longer texts."""
    enc = getattr(ep, "encoder", ep)
    return enc.statustext_encode(severity, text[:50].encode("ascii", "replace"))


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
