"""Packets with exactly the field bits chosen (:func:`build_packet`), random fields within each type's
bounds and beyond, and the flood's malformed datagrams."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Iterable
from typing import Any

from companion.link.mavlink import mav

# ----- the wire ----------------------------------------------------------------------------------------
INT_BOUNDS = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1),
}
FLT_MAX = 3.4028234663852886e38
#: float32 values that break naive code: NaN, infinities, the largest finite, 1e38, subnormals, -0.
FLOAT_EXTREMES = (math.nan, math.inf, -math.inf, 1e38, -1e38, FLT_MAX, -FLT_MAX, 1.401298464324817e-45,
                  -1.401298464324817e-45, 1e-40, 1.1754943508222875e-38, -0.0, 0.0, 1.0, -1.0, 1e9, -1e9)
DOUBLE_EXTREMES = FLOAT_EXTREMES + (1e308, -1e308, 1.7976931348623157e308, 5e-324)

#: What each side handles (the messages their handlers look at).
GCS_TYPES = ("HEARTBEAT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "MISSION_COUNT",
             "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST",
             "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_ACK", "COMMAND_LONG", "COMMAND_INT", "SET_MODE",
             "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "FILE_TRANSFER_PROTOCOL",
             "SETUP_SIGNING")
VEHICLE_TYPES = ("HEARTBEAT", "COMMAND_ACK", "ESC_INFO", "GPS_GLOBAL_ORIGIN", "STATUSTEXT", "ODOMETRY", "ATTITUDE",
                 "LOCAL_POSITION_NED")
SITL_TYPES = ("HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
              "PARAM_SET", "RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL", "STATUSTEXT")

#: The commands each side acts on (fuzzed commands are drawn from these half of the time).
GCS_COMMANDS = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_MISSION_START,
                mav.MAV_CMD_DO_SET_MISSION_CURRENT, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                mav.MAV_CMD_REQUEST_MESSAGE)
SITL_COMMANDS = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                 mav.MAV_CMD_REQUEST_MESSAGE)


#: Every MAV_MISSION_RESULT a mission upload may be answered with (companion/core/plan.py's codes, and
#: OPERATION_CANCELLED for an upload whose items never came).
MISSION_RESULTS = frozenset(range(0, 16))


def message_class(name: str) -> type:
    for cls in mav.mavlink_map.values():
        if cls.msgname == name:
            return cls
    raise KeyError(f"no MAVLink message {name!r} in the dialect")


def wire_fields(cls: type) -> list[tuple[str, str, int]]:
    """(name, C type, array length or 0) of each field, in wire order (the order of the payload)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes))  # fieldtypes follow fieldnames; array_lengths the wire
    return [(name, types[name], n) for name, n in zip(cls.ordered_fieldnames, cls.array_lengths)]


def _zero(ctype: str, length: int) -> Any:
    if ctype == "char":
        return b""
    base = 0.0 if ctype in ("float", "double") else 0
    return [base] * length if length else base


def payload(cls: type, values: dict[str, Any]) -> bytes:
    """The payload of ``cls`` with ``values`` (missing fields 0), packed with the class's wire layout."""
    flat: list[Any] = []
    for name, ctype, length in wire_fields(cls):
        v = values.get(name, _zero(ctype, length))
        if ctype == "char":
            flat.append(bytes(v))
        elif length:
            seq = list(v)[:length]
            flat.extend(seq + [_zero(ctype, 0)] * (length - len(seq)))
        else:
            flat.append(v)
    return cls.unpacker.pack(*flat)


def frame(msg_id: int, body: bytes, crc_extra: int, src: tuple[int, int] = (255, 190), seq: int = 0) -> bytes:
    """A MAVLink 2 packet around ``body`` (the dialect's framing, CRC with ``crc_extra``)."""
    enc = mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    enc.seq = seq & 0xFF
    shell = mav.MAVLink_message(msg_id, "FUZZ")
    return shell._pack(enc, crc_extra, body)


def build_packet(name: str, values: dict[str, Any], src: tuple[int, int] = (255, 190), seq: int = 0) -> bytes:
    """A valid-CRC MAVLink 2 packet of message ``name`` carrying exactly ``values`` (see the module doc)."""
    cls = message_class(name)
    return frame(cls.id, payload(cls, values), cls.crc_extra, src, seq)


# ----- random fields -------------------------------------------------------------------------------------
def hints_for(target: tuple[int, int], commands: Iterable[int] = (), param_names: Iterable[str] = ()) -> dict:
    """Plausible values per field name, so that fuzzed messages also reach past the first checks."""
    names = [n.encode("ascii") for n in param_names]
    return {
        "target_system": [0, target[0]], "target": [0, target[0]], "target_component": [0, target[1]],
        "command": list(commands), "param_id": names + [b"", b"\xff" * 16],
        "custom_mode": [3, 4, 9, 16, 19, 2**32 - 1], "base_mode": [1, 129, 0, 255],
        "type_mask": [0b110111111000 | 0, 0b110111000000, 0b110000000000, 0xFFFF, 1 << 9],
        "coordinate_frame": [1, 7, 5, 6, 0, 8], "frame": [0, 1, 3, 5, 6, 8, 12, 20],
        "frame_id": [1, 20, 0], "child_frame_id": [12, 8, 0], "mission_type": [0, 0, 0, 1, 255],
        "seq": [0, 1, 2, 3, 65535], "count": [0, 1, 2, 3, 501, 65535], "param_index": [-1, 0, 5, 19, 20, 32767],
        "index": [0, 1, 3, 4, 255], "param1": [0.0, 1.0, 19.0, 290.0, 331.0], "param2": [0.0, 1.0, 19.0, 1e6, -1.0],
        "chan3_raw": [1100, 1900, 0, 65535], "chan5_raw": [1100, 1900, 0, 65535], "z": [0.0, 2.0, 1e6, 500.0],
        "x": [0.0, 1.0, 1e9], "y": [0.0, 1.0, -3.0], "severity": [0, 7, 255],
        "lat_int": [430900000, 430900100, 900000001], "lon_int": [59200000, 59200100, -1800000001],
        "alt": [-2.0, 0.0, -1e6], "vx": [0.0, 0.1, 50.0], "vy": [0.0, -0.05], "vz": [0.0, 0.1, -0.5],
        "afx": [0.0, 1e38], "afy": [0.0], "afz": [0.0, -1e38],
    }


def random_value(rng: random.Random, name: str, ctype: str, length: int, hints: dict) -> Any:
    """A field value: a hint, an extreme of its type, or uniform random bits (a third of the time each)."""
    if ctype == "char":
        pick = rng.random()
        if pick < 0.4 and hints.get(name):
            return rng.choice(hints[name])[:length]
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, length)))
    if length:
        return [random_value(rng, name, ctype, 0, hints) for _ in range(length)]
    pick = rng.random()
    if pick < 0.33 and hints.get(name):
        v = rng.choice(hints[name])
        if ctype in ("float", "double"):
            return float(v)
        lo, hi = INT_BOUNDS[ctype]
        return max(lo, min(hi, int(v)))
    if ctype in ("float", "double"):
        if pick < 0.66:
            return rng.choice(DOUBLE_EXTREMES if ctype == "double" else FLOAT_EXTREMES)
        bits = rng.getrandbits(64 if ctype == "double" else 32)
        return struct.unpack("<d" if ctype == "double" else "<f",
                             bits.to_bytes(8 if ctype == "double" else 4, "little"))[0]
    lo, hi = INT_BOUNDS[ctype]
    if pick < 0.66:
        return rng.choice((lo, hi, 0, 1, hi - 1, lo + 1, -1 if lo < 0 else hi))
    return rng.randint(lo, hi)


def random_message(rng: random.Random, name: str, hints: dict, src: tuple[int, int], seq: int = 0) -> bytes:
    cls = message_class(name)
    values = {f: random_value(rng, f, t, n, hints) for f, t, n in wire_fields(cls)}
    return frame(cls.id, payload(cls, values), cls.crc_extra, src, seq)


# ----- the flood -----------------------------------------------------------------------------------------
FLOOD_KINDS = ("random_bytes", "truncated", "unknown_id", "bad_crc", "oversized")
_UNKNOWN_IDS = [i for i in (7, 13, 200, 4242, 60000, 99999, 2**24 - 1) if i not in mav.mavlink_map]


def flood_datagram(rng: random.Random, kind: str, valid: list[bytes]) -> bytes:
    """One datagram of the flood (``valid``: real packets to cut or corrupt)."""
    if kind == "random_bytes":
        data = bytearray(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
        if data and rng.random() < 0.5:
            data[0] = rng.choice((mav.PROTOCOL_MARKER_V2, mav.PROTOCOL_MARKER_V1))
        return bytes(data)
    if kind == "truncated":
        pkt = rng.choice(valid)
        return pkt[:rng.randint(1, len(pkt) - 1)]
    if kind == "unknown_id":
        body = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64)))
        return frame(rng.choice(_UNKNOWN_IDS), body, rng.getrandbits(8), (rng.randint(1, 255), rng.randint(0, 255)))
    if kind == "bad_crc":
        pkt = bytearray(rng.choice(valid))
        i = rng.randrange(1, len(pkt))
        pkt[i] ^= 1 << rng.randrange(8)
        return bytes(pkt)
    if kind == "oversized":  # a datagram longer than any MAVLink frame: random bytes, or packets back to back
        if rng.random() < 0.5:
            return rng.randbytes(rng.randint(300, 65507))
        out = bytearray()
        while len(out) < 8000:
            out += rng.choice(valid)
        return bytes(out)
    raise ValueError(f"unknown flood kind {kind!r}")
