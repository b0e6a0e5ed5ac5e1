"""pymavlink's ardupilotmega dialect with ESC_INFO (290) and ESC_STATUS (291) registered beside it: the one
module of the project that imports pymavlink's dialect; the rest reach it as ``companion.link.mavlink.mav``."""

from __future__ import annotations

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


def reset_parser(parser) -> None:
    """Drop a parser's partial frame (each UDP datagram holds whole MAVLink frames)."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mav.HEADER_LEN_V1 + 2


def encoder(system_id: int = 1, component_id: int = 1) -> mav.MAVLink:
    """A MAVLink 2 encoder (no file): ``encoder(...).<message>_encode(...)`` builds messages,
    :func:`pack` frames them with this encoder's identity and sequence."""
    return mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)


def pack(enc: mav.MAVLink, msg: Message) -> bytes:
    """The packet of ``msg`` from ``enc`` (advances its sequence number); not thread-safe."""
    buf = msg.pack(enc)
    enc.seq = (enc.seq + 1) % 256
    return buf
