"""Messages built and read for the rest of the project: ESC_INFO / ESC_STATUS, STATUSTEXT (chunked),
COMMAND_LONG, a PARAM_* id."""

from __future__ import annotations

import math

from companion.link import esc_messages_gen as _esc
from companion.link.mavlink.dialect import ESC_CONNECTION_TYPE_PPM, Message, mav
from companion.link.mavlink.endpoint import Endpoint


def esc_info(time_usec: int, failure_flags: list[int], online: int, counter: int = 0) -> Message:
    """ESC_INFO for four ESCs (index 0)."""
    return _esc.MAVLink_esc_info_message(0, time_usec, counter & 0xFFFF, 4, ESC_CONNECTION_TYPE_PPM,
                                         online & 0xFF, failure_flags, [0, 0, 0, 0], [32767] * 4)


def esc_status(time_usec: int, rpm: list[int]) -> Message:
    return _esc.MAVLink_esc_status_message(0, time_usec, rpm, [0.0] * 4, [0.0] * 4)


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
