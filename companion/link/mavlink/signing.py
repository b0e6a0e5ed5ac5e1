"""MAVLink 2 signing: the keys (file, passphrase, environment), timestamps, what may come unsigned, and
:class:`Refusal`. The endpoint's verifying parser is in :mod:`companion.link.mavlink.endpoint`."""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

from companion.link.mavlink.dialect import Address, mav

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


def check_key(key: bytes, where: str) -> bytes:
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
        return check_key(data, f"signing key file {p}")
    text = data.strip()
    if len(text) == 64:
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = None
        if key is not None:
            return check_key(key, f"signing key file {p}")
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
