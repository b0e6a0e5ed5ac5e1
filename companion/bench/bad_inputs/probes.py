"""What is sent at the rig: the flood and the fuzz on a port, and the ground-station probe with the
mission uploads, parameter sets and commands that must be refused."""

from __future__ import annotations

import math
import random
import socket
import time
from collections.abc import Callable, Iterable

import numpy as np

from companion.bench.bad_inputs.wire import (
    FLOOD_KINDS,
    GCS_COMMANDS,
    SITL_COMMANDS,
    build_packet,
    flood_datagram,
    hints_for,
    random_message,
)
from companion.link.mavlink import mav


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
