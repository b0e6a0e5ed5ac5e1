"""Bad input, tried live: what the companion and the SITL do with malformed, extreme and hostile traffic.

:func:`bad_inputs` flies the companion (NN-2, a hold) against an in-process SITL in real time and, while it
flies, sends on real loopback UDP:

- a **flood** on each port (the companion's vehicle and ground-station ports, the SITL's port): random
  bytes, valid packets cut at random points, packets with a good CRC and an unknown message id, packets
  with a bad CRC, and oversized datagrams;
- **fuzzed messages** of every type each side handles (:data:`GCS_TYPES`, :data:`VEHICLE_TYPES`,
  :data:`SITL_TYPES`), whose fields are drawn from the type's bounds, NaN, +-inf, +-1e38, subnormals,
  random bytes for char arrays and random target ids;
- **mission uploads** and **parameter sets** that must be refused (NaN or absurd coordinates,
  unsupported commands, sequence gaps, a count beyond the limit; unknown names, out-of-range and
  non-finite values);

and loads mutated copies of the config and model files. It counts what was tried (datagrams, messages,
uploads, files), the crashes (a thread that died, an exception that escaped a loop, a handler that raised
instead of answering (caught by the loop's safety net, but counted), a loader that raised anything but
ConfigError / ValueError or did not name the file, a side that stopped answering, a tick that stalled
under the flood) and the bad commands (a thrust command the SITL received that was not finite or, as a
force, beyond the thrust limits: the SITL's handlers are wrapped in-process to see them, and those from
the companion are also checked on the wire: PWM within 1100..1900 us, MANUAL_CONTROL within its ranges).
``wrong_answers``: refusals answered with the wrong code (or not at all).

How packets with extreme fields are built: pymavlink's encoders pack with ``struct`` and reject some
values at pack time, and its message objects normalise others, so :func:`build_packet` packs the
payload itself with the message class's own wire layout (``unpacker``: fields in wire order, arrays
flattened, char arrays as bytes) and frames it with ``MAVLink_message._pack`` and the class's
``crc_extra``: a MAVLink 2 packet with a valid CRC that carries exactly the field bits chosen. Every
value a field's wire type can hold can be sent this way (a float32 field carries NaN, inf, 1e38 and
subnormals; values beyond float32 cannot exist on the wire).
"""

from __future__ import annotations

import math
import random
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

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


# ----- the live run ---------------------------------------------------------------------------------------
HOLD_MISSION = """
name = "hold"
[start]
position = [0.0, 0.0, 2.0]
yaw = 0.0
hold_s = 3600.0
[[phases]]
name = "stay"
kind = "setpoint"
target = [0.0, 0.0, 2.0]
speed = 0.3
accel = 0.05
tolerance = 0.1
timeout_s = 600.0
"""


class Watch:
    """Counts what wrapped handlers raise (re-raised: the component's own safety net must still catch it),
    the threads that die (``threading.excepthook``) and the companion's notes."""

    def __init__(self) -> None:
        self.handler_errors: dict[str, int] = {}
        self.examples: list[str] = []
        self.thread_deaths: list[str] = []
        self.notes: list[str] = []
        self._hook = threading.excepthook
        self._lock = threading.Lock()

    def __enter__(self) -> Watch:
        def hook(args) -> None:
            with self._lock:
                self.thread_deaths.append(f"{args.thread.name if args.thread else '?'}: {args.exc_value!r}")
            self._hook(args)

        threading.excepthook = hook
        return self

    def __exit__(self, *exc) -> None:
        threading.excepthook = self._hook

    def error(self, key: str, text: str) -> None:
        with self._lock:
            self.handler_errors[key] = self.handler_errors.get(key, 0) + 1
            if len(self.examples) < 20:
                self.examples.append(f"{key}: {text}")

    def wrap(self, where: str, fn: Callable) -> Callable:
        def wrapped(rx, *args, **kwargs):
            try:
                return fn(rx, *args, **kwargs)
            except Exception as e:
                self.error(f"{where}:{rx.msg.get_type()}", repr(e))
                raise

        return wrapped

    def note(self, text: str) -> None:
        """The companion's ``_note``: what its loops caught ("ignored ...", "mission service: ...") is an error."""
        if text.startswith(("ignored ", "mission service:", "gcs heartbeat:")):
            self.error("note", text)
        with self._lock:
            if len(self.notes) < 500:
                self.notes.append(text)

    def errors(self, prefix: str = "") -> int:
        with self._lock:
            return sum(v for k, v in self.handler_errors.items() if k.startswith(prefix))


class ThrustCheck:
    """Checks every thrust command the SITL receives: those from the companion on the wire (PWM within
    1100..1900 us, MANUAL_CONTROL within its ranges), and every decoded demand of any sender (finite and,
    as a force, within the thrust limits)."""

    def __init__(self, params, full_scale: np.ndarray) -> None:
        self.lim = params.thrust_limit_array
        self.full_scale = np.asarray(full_scale, dtype=float)
        self.companion_addr: Any = None
        self.seen = 0  # thrust messages from the companion
        self.demands = 0
        self.bad: list[str] = []

    def message(self, rx) -> None:
        from companion.link import thrust

        msg = rx.msg
        kind = msg.get_type()
        if kind not in ("RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL") or rx.addr != self.companion_addr:
            return
        self.seen += 1
        if kind == "RC_CHANNELS_OVERRIDE":
            chans = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
            axis = [chans[c - 1] for c in thrust.RC_CHANNELS]
            if not all(thrust.PWM_MIN <= c <= thrust.PWM_MAX for c in axis):
                self.bad.append(f"RC_CHANNELS_OVERRIDE channels {axis}")
                return
            n = thrust.from_rc_channels(chans, np.zeros(4))
        else:
            if not (all(abs(v) <= thrust.MANUAL_SPAN for v in (msg.x, msg.y, msg.r)) and 0 <= msg.z <= 1000):
                self.bad.append(f"MANUAL_CONTROL {msg.x} {msg.y} {msg.z} {msg.r}")
                return
            n = thrust.from_manual_control(msg.x, msg.y, msg.z, msg.r)
        self._force(kind, n)

    def demand(self, n: np.ndarray) -> None:
        self.demands += 1
        n = np.asarray(n, dtype=float)
        n = np.where(np.isnan(n), 0.0, n)  # NaN: an axis not commanded (CAN), the previous demand stays
        self._force("demand", n)

    def _force(self, what: str, n: np.ndarray) -> None:
        force = n * self.full_scale
        if not np.all(np.isfinite(force)) or np.any(np.abs(force) > self.lim + 1e-9):
            self.bad.append(f"{what}: force {force.tolist()} beyond {self.lim.tolist()}")


class LiveRig:
    """The SITL (real time, in a thread) and the companion flying a hold against it (``run(start=True)``
    in a thread), with the handlers of both wrapped (:class:`Watch`, :class:`ThrustCheck`)."""

    def __init__(self, state_dir: str | Path, model: str = "nn1", watch: Watch | None = None) -> None:
        from companion.app.config import GcsConfig
        from companion.config import load_controller, load_mission, load_vehicle
        from companion.core.autopilot import Autopilot
        from companion.runtime import Companion, CompanionConfig
        from companion.sim import load_dt_model
        from sitl.scenario import load_scenario
        from sitl.vehicle import SitlOptions, SitlVehicle

        self.watch = watch or Watch()
        state = Path(state_dir)
        state.mkdir(parents=True, exist_ok=True)
        mpath = state / "hold.toml"
        mpath.write_text(HOLD_MISSION)
        mission = load_mission(mpath)
        self.params = params = load_vehicle()
        self.vehicle = SitlVehicle(params, load_scenario("nominal"),
                                   SitlOptions(bind=("127.0.0.1", 0),
                                               initial=np.r_[mission.start_position, 0, 0, 0, 0, 0]))
        ctrl = load_controller(model)
        ap = Autopilot(load_dt_model(model, params), params, ctrl.nmpc, mission, ctrl.observer_gain,
                       ctrl.observer_bound)
        cfg = CompanionConfig(vehicle_address=self.vehicle.ep.address, state_dir=str(state / "state"),
                              gcs=GcsConfig(peers=()), command_timeout_s=0.3)
        self.comp = comp = Companion(cfg, ap, params.full_scale_array)
        comp._note = self.watch.note
        self.thrust = ThrustCheck(params, params.full_scale_array)
        self.thrust.companion_addr = comp.ep.address
        v = self.vehicle
        real_handle, real_take, thrust_check = v._handle, v._take_demand, self.thrust

        def handle(rx):
            thrust_check.message(rx)
            return real_handle(rx)

        def take(demand):
            thrust_check.demand(demand)
            return real_take(demand)

        v._handle = self.watch.wrap("sitl", handle)
        v._take_demand = take
        comp.link.on_message = self.watch.wrap("vehicle-link", comp.link.on_message)
        comp.gcs.on_message = self.watch.wrap("gcs-link", comp.gcs.on_message)
        self.threads: dict[str, threading.Thread] = {}

    @property
    def ports(self) -> dict[str, Any]:
        return {"vehicle_link": self.comp.ep.address, "gcs_link": self.comp.gcs.ep.address,
                "sitl": self.vehicle.ep.address}

    def stats(self, port: str):
        return {"vehicle_link": self.comp.ep, "gcs_link": self.comp.gcs.ep, "sitl": self.vehicle.ep}[port].stats

    def __enter__(self) -> LiveRig:
        self.threads["sitl"] = threading.Thread(target=self.vehicle.run, name="sitl", daemon=True)
        self.threads["companion"] = threading.Thread(target=lambda: self.comp.run(start=True), name="companion",
                                                     daemon=True)
        for th in self.threads.values():
            th.start()
        return self

    def __exit__(self, *exc) -> None:
        self.comp.stop()
        self.threads["companion"].join(timeout=10)
        self.vehicle.stop()
        self.threads["sitl"].join(timeout=5)

    def wait_ticks(self, n: int, timeout_s: float = 30.0) -> bool:
        end = time.monotonic() + timeout_s
        target = self.comp.counters.ticks + n
        while time.monotonic() < end and self.threads["companion"].is_alive():
            if self.comp.counters.ticks >= target:
                return True
            time.sleep(0.02)
        return False

    def alive(self) -> dict[str, bool]:
        """Threads alive; the GCS link answers a PARAM_REQUEST_READ and its heartbeat goes on; the SITL answers."""
        comp = self.comp
        target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
        return {
            "companion_threads": all(t.is_alive() for t in comp._threads) and self.threads["companion"].is_alive(),
            "sitl_thread": self.threads["sitl"].is_alive(),
            "gcs_answers": answers(comp.gcs.ep.address, lambda e: e.param_request_read_encode(
                *target, b"NMPC_HORIZON", -1), "PARAM_VALUE", lambda m: m.param_id == "NMPC_HORIZON"),
            "gcs_heartbeat": answers(comp.gcs.ep.address, lambda e: e.heartbeat_encode(6, 8, 0, 0, 4), "HEARTBEAT",
                                     lambda m: m.type == mav.MAV_TYPE_SUBMARINE),
            "sitl_answers": answers(self.vehicle.ep.address, lambda e: e.param_request_read_encode(
                1, 1, b"SYSID_THISMAV", -1), "PARAM_VALUE"),
        }


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    s.bind(("127.0.0.1", 0))
    return s


def flood_packets() -> list[bytes]:
    """Valid packets the flood cuts, corrupts and stacks (none claims the vehicle's identity)."""
    valid = [build_packet("HEARTBEAT", {"type": 6, "mavlink_version": 3}, (255, 190), i) for i in range(3)]
    valid.append(build_packet("PARAM_REQUEST_READ", {"target_system": 1, "target_component": 1,
                                                     "param_id": b"NMPC_HORIZON", "param_index": -1}, (42, 1)))
    valid.append(build_packet("ODOMETRY", {"time_usec": 10**6, "frame_id": 1, "child_frame_id": 12,
                                           "q": [1.0, 0.0, 0.0, 0.0]}, (42, 1)))
    valid.append(build_packet("STATUSTEXT", {"severity": 6, "text": b"flood"}, (42, 1)))
    return valid


def flood(address, count: int, rng: random.Random, stats=None, oversized_every: int = 200,
          min_s: float = 0.0) -> dict[str, int]:
    """``count`` datagrams of the flood kinds in turn (one in ``oversized_every`` oversized) at ``address``
    from one socket, spread over ``min_s`` seconds at least. ``stats``: the receiver's LinkStats
    (in-process), to wait for it to catch up so that the kernel drops nothing (each datagram reaches the
    parser)."""
    valid = flood_packets()
    counts = dict.fromkeys(FLOOD_KINDS, 0)
    sock = udp_socket()
    base = stats.rx_packets if stats is not None else 0
    t0 = time.monotonic()
    try:
        for i in range(count):
            if min_s > 0 and i % 50 == 0:
                ahead = t0 + min_s * i / count - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
            kind = "oversized" if oversized_every and i % oversized_every == oversized_every - 1 \
                else FLOOD_KINDS[i % 4]
            counts[kind] += 1
            try:
                sock.sendto(flood_datagram(rng, kind, valid), address)
            except OSError:
                counts["send_errors"] = counts.get("send_errors", 0) + 1
            if stats is not None and i % 100 == 99:
                end = time.monotonic() + 2.0
                while stats.rx_packets - base < i - 200 and time.monotonic() < end:
                    time.sleep(0.001)
    finally:
        sock.close()
    return counts


def fuzz(address, types: Iterable[str], per_type: int, rng: random.Random, hints: dict,
         src: Callable[[], tuple[int, int]]) -> int:
    """``per_type`` fuzzed packets of each of ``types`` at ``address``; returns how many were sent."""
    sock = udp_socket()
    n = 0
    try:
        for name in types:
            for i in range(per_type):
                sock.sendto(random_message(rng, name, hints, src(), i), address)
                n += 1
                if n % 50 == 0:
                    time.sleep(0.005)
    finally:
        sock.close()
    return n


def answers(address, request: Callable, kind: str, pred=lambda m: True, timeout: float = 3.0) -> bool:
    """Whether ``address`` answers ``request(encoder)`` (from a fresh client, system 255) with ``kind``."""
    from companion.link.mavlink import Endpoint

    ep = Endpoint(peers=[tuple(address)], system_id=255, component_id=190, learn_peers=False)
    try:
        ep.send(ep.encoder.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
        end = time.monotonic() + timeout
        next_try = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_try:
                ep.send(request(ep.encoder))
                next_try = time.monotonic() + 0.5
            for rx in ep.poll(0.05):
                if rx.msg.get_type() == kind and pred(rx.msg):
                    return True
        return False
    finally:
        ep.close()


class GcsProbe:
    """A minimal ground-station client: an Endpoint and a wait."""

    def __init__(self, address) -> None:
        from companion.link.mavlink import Endpoint

        self.ep = Endpoint(peers=[tuple(address)], system_id=255, component_id=190, learn_peers=False)
        self.encoder = self.ep.encoder
        self.pending: list = []
        self.seen: list = []
        self.send(self.encoder.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))

    def send(self, msg) -> None:
        self.ep.send(msg)

    def drain(self) -> None:
        self.pending.clear()
        self.ep.poll(0.0)

    def wait(self, kind: str, timeout: float = 2.0, pred=lambda m: True, any_kind: bool = False):
        end = time.monotonic() + timeout
        while True:
            while self.pending:
                m = self.pending.pop(0)
                self.seen.append(m)
                if (any_kind or m.get_type() == kind) and pred(m):
                    return m
            if time.monotonic() >= end:
                return None
            self.pending.extend(rx.msg for rx in self.ep.poll(0.02))

    def wait_any(self, kinds: tuple[str, ...], timeout: float = 2.0):
        return self.wait("", timeout, lambda m: m.get_type() in kinds, any_kind=True)

    def texts(self) -> list[str]:
        return [m.text for m in self.seen if m.get_type() == "STATUSTEXT"]

    def close(self) -> None:
        self.ep.close()


def mission_param_cases(comp) -> dict[str, Callable[[GcsProbe], bool]]:
    """Bad uploads and parameter sets, each answered as the protocol says: name -> fn(probe) -> right answer."""
    from companion.core.plan import MAV_FRAME_GLOBAL_INT, MAV_FRAME_LOCAL_NED, MissionItem
    from companion.link.missions import item_int_message

    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)

    def item(seq, command=16, x=0.0, y=0.0, z=2.0, p1=0.0, p3=0.0, frame=MAV_FRAME_LOCAL_NED):
        return MissionItem(seq, frame, command, int(seq == 0), 1, p1, 0.0, p3, 0.0, x, y, z)

    def upload(items: list, expect: tuple[int, ...], count: int | None = None):
        def run(probe: GcsProbe) -> bool:
            before = list(comp.gcs.missions.items)
            probe.drain()
            probe.send(probe.encoder.mission_count_encode(*target, len(items) if count is None else count, 0))
            for it in items:
                if probe.wait("MISSION_REQUEST_INT", 2.0, lambda m, s=it.seq: m.seq == s) is None:
                    break
                probe.send(item_int_message(probe.ep, target, it, 0))
            ack = probe.wait("MISSION_ACK", 2.0)
            return ack is not None and ack.type in expect and comp.gcs.missions.items == before
        return run

    def param(name: bytes, value: float, known: bool):
        def run(probe: GcsProbe) -> bool:
            probe.drain()
            before = comp.table.values.get(name.decode())
            probe.send(probe.encoder.param_set_encode(*target, name, value, mav.MAV_PARAM_TYPE_REAL32))
            got = probe.wait("PARAM_VALUE", 1.5 if known else 0.5, lambda m: m.param_id == name.decode())
            if not known:
                return got is None
            return got is not None and got.param_value == np.float32(before)
        return run

    nan, inf = math.nan, math.inf
    return {
        "nan_depth": upload([item(0), item(1, z=nan)], (mav.MAV_MISSION_INVALID_PARAM7,)),
        "inf_hold": upload([item(0), item(1, p1=inf)], (mav.MAV_MISSION_INVALID_PARAM1,)),
        "lat_beyond_90": upload([item(0), item(1, x=214.0, frame=MAV_FRAME_GLOBAL_INT)],
                                (mav.MAV_MISSION_INVALID_PARAM5_X, mav.MAV_MISSION_DENIED)),
        "depth_1e6": upload([item(0), item(1, z=1e6)], (mav.MAV_MISSION_INVALID_PARAM7,)),
        "range_1e5": upload([item(0), item(1, x=1e5)], (mav.MAV_MISSION_INVALID_PARAM5_X,)),
        "turns_1e38": upload([item(0), item(1, 18, x=2.0, p1=1e38, p3=3.0)],
                             (mav.MAV_MISSION_ERROR, mav.MAV_MISSION_INVALID_PARAM1)),
        "unsupported_command": upload([item(0), item(1, command=21)], (mav.MAV_MISSION_UNSUPPORTED,)),
        "count_beyond_limit": upload([], (mav.MAV_MISSION_NO_SPACE,), count=65535),
        "param_unknown": param(b"NO_SUCH_PARAM", 1.0, False),
        "param_nan": param(b"NMPC_HORIZON", nan, True),
        "param_inf": param(b"MIS_SPEED", inf, True),
        "param_out_of_range": param(b"NMPC_HORIZON", 1e9, True),
    }


def command_cases(comp) -> dict[str, Callable[[GcsProbe], bool]]:
    """Odd-but-finite values for every command the GCS link takes, as COMMAND_LONG and COMMAND_INT, while
    the vehicle flies: each refused with its MAV_RESULT (companion.link.commands), mode and armed state
    unchanged. name -> fn(probe) -> right answer."""
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    denied, failed = (mav.MAV_RESULT_DENIED,), (mav.MAV_RESULT_FAILED,)

    def case(cmd: int, params: tuple[float, ...], expect: tuple[int, ...], as_int: bool):
        def run(probe: GcsProbe) -> bool:
            probe.drain()
            before = (comp.mode, comp.vehicle_armed)
            p = list(params) + [0.0] * (7 - len(params))
            if as_int:
                msg = probe.encoder.command_int_encode(*target, 0, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
            else:
                msg = probe.encoder.command_long_encode(*target, cmd, 0, *p)
            probe.send(msg)
            ack = probe.wait("COMMAND_ACK", 2.0, lambda m: m.command == cmd)
            time.sleep(0.05)
            return ack is not None and ack.result in expect and (comp.mode, comp.vehicle_armed) == before
        return run

    odd = {
        "arm_disarm_0.3": (mav.MAV_CMD_COMPONENT_ARM_DISARM, (0.3,), denied),
        "arm_disarm_0.9999": (mav.MAV_CMD_COMPONENT_ARM_DISARM, (0.9999,), denied),
        "arm_disarm_2": (mav.MAV_CMD_COMPONENT_ARM_DISARM, (2.0,), denied),
        "arm_disarm_-1": (mav.MAV_CMD_COMPONENT_ARM_DISARM, (-1.0,), denied),
        "arm_disarm_1e-30": (mav.MAV_CMD_COMPONENT_ARM_DISARM, (1e-30,), denied),
        "disarm_force_21195": (mav.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21195.0), denied),
        "mode_3.5": (mav.MAV_CMD_DO_SET_MODE, (1.0, 3.5), denied),
        "mode_-3": (mav.MAV_CMD_DO_SET_MODE, (1.0, -3.0), denied),
        "mode_1e9": (mav.MAV_CMD_DO_SET_MODE, (1.0, 1e9), failed),
        "mode_no_custom_flag": (mav.MAV_CMD_DO_SET_MODE, (0.0, 19.0), denied),
        "mode_px4_auto_mission": (mav.MAV_CMD_DO_SET_MODE, (129.0, 4.0, 4.0), denied),
        "mode_base_1.5": (mav.MAV_CMD_DO_SET_MODE, (1.5, 19.0), denied),
        "mission_start_2.5": (mav.MAV_CMD_MISSION_START, (2.5,), denied),
        "mission_start_-4": (mav.MAV_CMD_MISSION_START, (-4.0,), denied),
        "mission_start_last_7": (mav.MAV_CMD_MISSION_START, (1.0, 7.0), denied),
        "set_current_1.5": (mav.MAV_CMD_DO_SET_MISSION_CURRENT, (1.5,), denied),
        "set_current_-2": (mav.MAV_CMD_DO_SET_MISSION_CURRENT, (-2.0,), denied),
        "set_current_reset_0.5": (mav.MAV_CMD_DO_SET_MISSION_CURRENT, (1.0, 0.5), denied),
        "request_message_0.5": (mav.MAV_CMD_REQUEST_MESSAGE, (0.5,), denied),
        "request_message_-1": (mav.MAV_CMD_REQUEST_MESSAGE, (-1.0,), denied),
        "request_message_1e12": (mav.MAV_CMD_REQUEST_MESSAGE, (1e12,), denied),
        "capabilities_0.5": (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (0.5,), denied),
    }
    return {f"{name}_{'int' if as_int else 'long'}": case(cmd, params, expect, as_int)
            for name, (cmd, params, expect) in odd.items() for as_int in (False, True)}


def gcs_hints(comp) -> dict:
    return hints_for((comp.gcs.ep.system_id, comp.gcs.ep.component_id), GCS_COMMANDS, comp.table.order)


#: SITL parameters the fuzz may set (not SIM_LINK_* or SIM_SPEEDUP: an outage or a clock 1000x faster
#: is a fault injected on purpose, tried by the link-fault campaign, not bad input).
SITL_FUZZ_PARAMS = ("MAV_GCS_SYSID_HI", "RC_OVERRIDE_TIME", "SIM_DIST_SCALE", "SIM_THR_X_FAIL", "SIM_THR_Y_VAL")


def sitl_hints() -> dict:
    h = hints_for((1, 1), SITL_COMMANDS, SITL_FUZZ_PARAMS)
    h["param2"] = [0.0, -1.0, 1e6, 5e5]  # message intervals: off, default, 1 Hz, 2 Hz
    return h


def bad_inputs(quick: bool = True, seed: int = 1, per_port: int | None = None, per_type: int | None = None,
               flood_s: float | None = None) -> dict[str, Any]:
    """The live campaign (see the module doc): {tried, crashes, bad_commands, by_kind: {...}, ...}.

    ``quick``: 2000 datagrams per port over 3 s and 20 fuzzed messages per type (else 20000 over 10 s at
    least, and 150). The companion flies NN-2 (T = 0.25 s), so the flood spans a dozen ticks or more.
    """
    import tempfile

    rng = random.Random(seed)
    per_port = per_port or (2000 if quick else 20000)
    per_type = per_type or (20 if quick else 150)
    flood_s = flood_s or (3.0 if quick else 10.0)
    by_kind: dict[str, dict[str, Any]] = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, Watch() as watch, LiveRig(tmp, model="nn2", watch=watch) as rig:
        comp, vehicle = rig.comp, rig.vehicle
        started = rig.wait_ticks(2)
        ticks = {"start": comp.counters.ticks}
        # --- the flood, on the three ports at once (one socket each), while the companion flies ----------
        before = {p: (rig.stats(p).rx_bad, rig.stats(p).rx_packets) for p in rig.ports}
        err0 = watch.errors()
        results: dict[str, dict[str, int]] = {}

        def flood_port(port: str, address, r: random.Random) -> None:
            results[port] = flood(address, per_port, r, rig.stats(port), min_s=flood_s)

        floods = [threading.Thread(target=flood_port, args=(p, a, random.Random(rng.random())), daemon=True)
                  for p, a in rig.ports.items()]
        for th in floods:
            th.start()
        for th in floods:
            th.join()
        time.sleep(0.2)
        ticks["after_flood"] = comp.counters.ticks
        for port in rig.ports:
            stats = rig.stats(port)
            by_kind[f"flood_{port}"] = {"tried": per_port, "crashes": 0, **results.get(port, {}),
                                        "rx_packets": stats.rx_packets - before[port][1],
                                        "rx_bad": stats.rx_bad - before[port][0]}
        by_kind["flood_vehicle_link"]["crashes"] = watch.errors() - err0
        flood_ticked = ticks["after_flood"] - ticks["start"] >= 2
        # --- mission uploads and parameters that must be refused ---------------------------------------
        probe = GcsProbe(comp.gcs.ep.address)
        cases = mission_param_cases(comp)
        wrong = [name for name, case in cases.items() if not case(probe)]
        probe.close()
        by_kind["missions_params"] = {"tried": len(cases), "crashes": 0, "wrong_answers": wrong}
        # --- odd-but-finite command parameters, while flying: refused, nothing changed ---------------------
        probe = GcsProbe(comp.gcs.ep.address)
        cmd_cases = command_cases(comp)
        wrong_cmd = [name for name, case in cmd_cases.items() if not case(probe)]
        probe.close()
        by_kind["commands"] = {"tried": len(cmd_cases), "crashes": 0, "wrong_answers": wrong_cmd}
        wrong += wrong_cmd
        # --- fuzzed messages of every type each side handles --------------------------------------------
        sides = {
            "gcs_link": (GCS_TYPES, comp.gcs.ep.address, gcs_hints(comp), lambda: (255, rng.choice((190, 0, 255)))),
            "vehicle_link": (VEHICLE_TYPES, comp.ep.address, hints_for((255, 191)), lambda: (1, 1)),
            "sitl": (SITL_TYPES, vehicle.ep.address, sitl_hints(), lambda: (rng.choice((255, 254, 42)), 190)),
        }
        for side, (types, address, hints, src) in sides.items():
            err0 = watch.errors()
            n = fuzz(address, types, per_type, rng, hints, src)
            time.sleep(0.5)
            by_kind[f"fuzz_{side}"] = {"tried": n, "crashes": watch.errors() - err0}
        time.sleep(1.0)
        alive = rig.alive()
        ticks["end"] = comp.counters.ticks
    files = file_cases(quick)
    by_kind["files"] = files
    dead = [k for k, ok in alive.items() if not ok]
    crashes = (len(dead) + len(watch.thread_deaths) + sum(watch.handler_errors.values()) + files["crashes"]
               + (0 if started and flood_ticked else 1))
    return {
        "tried": sum(v["tried"] for v in by_kind.values()),
        "crashes": crashes,
        "bad_commands": len(rig.thrust.bad),
        "wrong_answers": len(wrong),
        "by_kind": by_kind,
        "thrust_commands_checked": rig.thrust.seen,
        "demands_checked": rig.thrust.demands,
        "ticks": ticks,
        "ticked_through_flood": bool(started and flood_ticked),
        "not_alive": dead,
        "thread_deaths": watch.thread_deaths,
        "handler_errors": dict(watch.handler_errors),
        "examples": watch.examples[:10],
        "bad_command_examples": rig.thrust.bad[:5],
        "quick": quick,
        "wall_s": round(time.monotonic() - t0, 1),
    }


# ----- config and model files -------------------------------------------------------------------------------
def config_files() -> dict[str, tuple[Path, Callable[[Path], Any]]]:
    """The files tried, each with its loader: name -> (the shipped file, load(path))."""
    from companion.config import CONFIG_DIR, load_controller, load_mission, load_vehicle
    from companion.models_io import load_model
    from companion.runtime import load_companion_config

    return {
        "vehicle.toml": (CONFIG_DIR / "vehicle.toml", load_vehicle),
        "controller.toml": (CONFIG_DIR / "controller.toml", lambda p: load_controller("nn1", p)),
        "companion.toml": (CONFIG_DIR / "companion.toml", load_companion_config),
        "mission.toml": (CONFIG_DIR / "missions" / "paper.toml", load_mission),
        "model.json": (CONFIG_DIR / "models" / "nn1.json", load_model),
    }


def parse_file(path: Path) -> Any:
    import json
    import tomllib

    text = path.read_text()
    return json.loads(text) if path.suffix == ".json" else tomllib.loads(text)


MUTATIONS = ("missing", "not_parsable", "remove_key", "misspell_key", "wrong_type", "out_of_range")
NOT_PARSABLE = (b"\xff\xfe\x00 binary", b"[[[[", b"a = = 1", b"{", b"", b"x" * 100, b"a = " + b"[" * 5000,
                b"[" * 5000, b'{"format": ', b"\x00\x00\x00")
WRONG_TYPES = ("text", [1, 2], True, {"a": 1}, -1, 1.5, [])
OUT_OF_RANGE = (-1e9, -1.0, 0.0, 1e300, math.nan, math.inf, -math.inf, 10**12, -(10**12), 10**400)


def key_paths(data: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a parsed TOML/JSON tree (tables, leaves, and the items of arrays of tables)."""
    out = []
    if isinstance(data, dict):
        for k, v in data.items():
            out.append(prefix + (k,))
            out += key_paths(v, prefix + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            if isinstance(v, (dict, list)):
                out += key_paths(v, prefix + (i,))
    return out


def misspelt(key: str) -> str:
    return key[1:] + key[0] if len(key) > 1 and key[1:] + key[0] != key else key + "_x"


def mutate(data: Any, kind: str, path: tuple, value: Any = None) -> Any:
    """A deep copy of ``data`` with ``path`` removed, misspelt, or set to ``value``."""
    import copy

    out = copy.deepcopy(data)
    parent = out
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    if kind == "remove_key":
        del parent[key]
    elif kind == "misspell_key":
        if isinstance(parent, dict):
            parent[misspelt(str(key))] = parent.pop(key)
    else:
        parent[key] = value
    return out


def write_tree(data: Any, path: Path, resign: bool = False) -> None:
    """Write ``data`` as JSON (``.json``; ``resign``: a model file's checksum recomputed, so the checks
    behind it run) or TOML."""
    import json

    if path.suffix == ".json":
        if resign and isinstance(data, dict) and isinstance(data.get("weights"), dict):
            from companion.models_io import WEIGHT_KEYS, _checksum

            if all(k in data["weights"] for k in WEIGHT_KEYS):
                try:
                    data = dict(data, sha256=_checksum(data["weights"]))
                except (TypeError, ValueError):
                    pass
        path.write_text(json.dumps(data, allow_nan=True))
    else:
        path.write_text(dump_toml(data))


def dump_toml(data: dict) -> str:
    """A small TOML writer for the trees above (tables, arrays of tables, scalars, inline values)."""
    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{key(k)} = {scalar(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    def key(k: Any) -> str:
        k = str(k)
        return k if k and all(c.isalnum() or c in "-_" for c in k) else scalar(k)

    def is_aot(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    lines: list[str] = []

    def table(d: dict, name: str) -> None:
        if name:
            lines.append(f"[{name}]")
        for k, v in d.items():
            if not isinstance(v, dict) and not is_aot(v):
                lines.append(f"{key(k)} = {scalar(v)}")
        for k, v in d.items():
            sub = f"{name}.{key(k)}" if name else key(k)
            if isinstance(v, dict):
                table(v, sub)
            elif is_aot(v):
                for item in v:
                    lines.append(f"[[{sub}]]")
                    lines.extend(f"{key(k2)} = {scalar(v2)}" for k2, v2 in item.items())

    table(data, "")
    return "\n".join(lines) + "\n"


def load_problem(load: Callable[[Path], Any], path: Path) -> str | None:
    """None when ``load(path)`` loads or raises a ValueError (ConfigError, ModelFileError) naming the file;
    else what went wrong."""
    try:
        load(path)
    except ValueError as exc:
        return None if str(path) in str(exc) else f"the error does not name the file: {exc}"
    except Exception as exc:  # noqa: BLE001 - that is what is looked for
        return f"{type(exc).__name__}: {exc}"
    return None


def file_cases(quick: bool, seed: int = 7) -> dict[str, Any]:
    """Mutated copies of each config and model file, loaded: {tried, crashes, by_file} (a crash: another
    exception than ConfigError / ValueError, or an error that does not name the file)."""
    import tempfile

    rng = random.Random(seed)
    per_file = 12 if quick else 60
    tried = crashes = 0
    by_file: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fname, (src, load) in config_files().items():
            data = parse_file(src)
            paths = key_paths(data)
            for i in range(per_file):
                path = Path(tmp) / f"{i}-{fname}"
                kind = MUTATIONS[i % len(MUTATIONS)]
                if kind == "not_parsable":
                    path.write_bytes(rng.choice(NOT_PARSABLE))
                elif kind != "missing":
                    value = rng.choice(WRONG_TYPES if kind == "wrong_type" else OUT_OF_RANGE)
                    write_tree(mutate(data, kind, rng.choice(paths), value), path, resign=rng.random() < 0.5)
                tried += 1
                problem = load_problem(load, path)
                if problem is not None:
                    crashes += 1
                    by_file[fname] = by_file.get(fname, 0) + 1
                    print(f"bad_inputs: {fname} ({kind}): {problem}", file=sys.stderr)
    return {"tried": tried, "crashes": crashes, "by_file": by_file}
