"""The one package that wraps pymavlink: MAVLink 2 framing (ardupilotmega dialect) over UDP sockets.

Nothing else in the project imports pymavlink's dialect (and within this package only
:mod:`~companion.link.mavlink.dialect` does). It uses the dialect module directly (not ``mavutil``,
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

Modules: dialect (pymavlink's dialect, ESC messages registered, encoder / pack, addresses), endpoint
(Endpoint, Received, LinkStats, the verifying parser), signing (keys, timestamps, what may come
unsigned, Refusal), tlog (TlogWriter, read_tlog), messages (ESC_INFO / ESC_STATUS, STATUSTEXT,
COMMAND_LONG, param_id). Every name is importable from here.
"""

from companion.link.mavlink.dialect import (
    ESC_CONNECTION_TYPE_PPM,
    ESC_FAILURE_GENERIC,
    ESC_FAILURE_INCONSISTENT_CMD,
    ESC_FAILURE_MOTOR_STUCK,
    MAX_DATAGRAM,
    Address,
    MAVError,
    Message,
    encoder,
    mav,
    pack,
    parse_address,
)
from companion.link.mavlink.endpoint import Alias, Endpoint, LinkStats, Received
from companion.link.mavlink.messages import (
    command_long,
    esc_info,
    esc_status,
    finite,
    param_id,
    statustext,
    statustext_chunks,
)
from companion.link.mavlink.signing import (
    GCS_UNSIGNED_OK,
    MSG_SETUP_SIGNING,
    SIGNING_EPOCH,
    VEHICLE_INBOUND_UNSIGNED_OK,
    VEHICLE_UNSIGNED_OK,
    Refusal,
    SigningError,
    key_from_env,
    key_from_passphrase,
    load_signing_key,
    resolve_signing_key,
    signing_timestamp,
)
from companion.link.mavlink.tlog import TlogWriter, read_tlog

__all__ = [
    "ESC_CONNECTION_TYPE_PPM", "ESC_FAILURE_GENERIC", "ESC_FAILURE_INCONSISTENT_CMD", "ESC_FAILURE_MOTOR_STUCK",
    "GCS_UNSIGNED_OK", "MAX_DATAGRAM", "MSG_SETUP_SIGNING", "SIGNING_EPOCH", "VEHICLE_INBOUND_UNSIGNED_OK",
    "VEHICLE_UNSIGNED_OK", "Address", "Alias", "Endpoint", "LinkStats", "MAVError", "Message", "Received", "Refusal",
    "SigningError", "TlogWriter", "command_long", "encoder", "esc_info", "esc_status", "finite",
    "key_from_env", "key_from_passphrase", "load_signing_key", "mav", "pack", "param_id", "parse_address",
    "read_tlog", "resolve_signing_key", "signing_timestamp", "statustext", "statustext_chunks",
]
