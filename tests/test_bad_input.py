"""Bad input (docs/reliability.md, "Bad input"): Hypothesis-generated messages of every type the companion's
two links and the SITL handle, with extreme, NaN and infinite fields, sent over real loopback UDP to live
endpoints; a bounded flood of random bytes, truncated frames, unknown ids and oversized datagrams on each
port of a companion flying against the SITL; mission uploads and parameter sets that must be refused;
malformed and missing config and model files; and property tests over the command path. Each bad input
gets a clear error or the protocol's NACK; nothing stops a loop, kills a thread, or makes a non-finite or
out-of-limit thrust command.

Packets with extreme fields are built by :func:`companion.bench.bad_inputs.build_packet`: the payload
packed with the message class's own wire layout and framed with the dialect's ``MAVLink_message._pack``
and ``crc_extra`` (pymavlink's encoders would reject or normalise some values), so the receiving parser
decodes exactly the bits chosen.
"""

from __future__ import annotations

import math
import random
import re
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.app.config import GcsConfig
from companion.app.ground import MODE_GUIDED, SetpointError, decode_setpoint
from companion.bench import bad_inputs as B
from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.core.plan import MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED, MissionItem, Origin, PlanLimits, check_point
from companion.core.schema import ConfigError
from companion.link import thrust
from companion.link.mavlink import Endpoint, mav
from companion.link.missions import item_float_message, item_int_message
from companion.link.output import ManualControlOutput, RcOverrideOutput
from companion.models_io import ModelFileError
from companion.runtime import Companion, CompanionConfig
from companion.sim import load_dt_model
from companion.tuning import apply
from sitl.vehicle import DEFAULT_RATES
from tests.sitl_helpers import sitl_thread

PARAMS = load_vehicle()
LIM = PARAMS.thrust_limit_array
FS = PARAMS.full_scale_array
FUZZ = settings(max_examples=20, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
SITL_INTERVALS = {k: int(round(1e6 / hz)) if hz > 0 else 0 for k, hz in DEFAULT_RATES.items()}
FEW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----- strategies: every field of a message, from its wire type ---------------------------------------------
def field_strategy(name: str, ctype: str, length: int, hints: dict) -> st.SearchStrategy:
    """A field: a plausible value (``hints``), an extreme of its type (bounds; NaN, +-inf, +-1e38,
    subnormals for floats), or anything the type holds; random bytes for char arrays."""
    if ctype == "char":
        options = [st.binary(max_size=length)]
        if hints.get(name):
            options.append(st.sampled_from([bytes(h)[:length] for h in hints[name]]))
        return st.one_of(*options)
    if length:
        return st.lists(field_strategy(name, ctype, 0, hints), min_size=length, max_size=length)
    if ctype in ("float", "double"):
        extremes = B.FLOAT_EXTREMES if ctype == "float" else B.DOUBLE_EXTREMES
        options = [st.sampled_from(extremes), st.floats(width=32 if ctype == "float" else 64)]
        plausible = [float(v) for v in hints.get(name, [])]
    else:
        lo, hi = B.INT_BOUNDS[ctype]
        options = [st.sampled_from(sorted({lo, hi, 0, 1, hi - 1, lo + 1})), st.integers(lo, hi)]
        plausible = [max(lo, min(hi, int(v))) for v in hints.get(name, [])]
    if plausible:
        options.insert(0, st.sampled_from(plausible))
    return st.one_of(*options)


def fields(name: str, hints: dict) -> st.SearchStrategy:
    cls = B.message_class(name)
    return st.fixed_dictionaries({f: field_strategy(f, t, n, hints) for f, t, n in B.wire_fields(cls)})


def packets(name: str, hints: dict, sources) -> st.SearchStrategy:
    """1-3 packets of message ``name`` from one of ``sources`` (system, component)."""
    one = st.tuples(fields(name, hints), st.sampled_from(sources), st.integers(0, 255)).map(
        lambda a: B.build_packet(name, a[0], a[1], a[2]))
    return st.lists(one, min_size=1, max_size=3)


def test_built_packets_carry_the_extreme_values_through_the_real_parser():
    """How packets are made: pymavlink's own parser decodes the exact bits (NaN, inf, 1e38, type bounds,
    bytes that are not ASCII), which its encoder would not always let through."""
    pkt = B.build_packet("PARAM_SET", {"target_system": 255, "target_component": 0, "param_id": b"AB\xff\x00z",
                                       "param_value": math.nan, "param_type": 255})
    ep = Endpoint(system_id=200)
    m = ep._parser(("x", 1)).parse_buffer(pkt)[0]
    assert m.get_type() == "PARAM_SET" and math.isnan(m.param_value) and m.param_type == 255
    odo = B.build_packet("ODOMETRY", {"time_usec": 2**64 - 1, "x": math.inf, "q": [B.FLT_MAX, -1e38, 1e-45, -0.0],
                                      "quality": -128}, (1, 1))
    m = ep._parser(("x", 2)).parse_buffer(odo)[0]
    assert m.time_usec == 2**64 - 1 and m.x == math.inf and m.q[0] == np.float32(B.FLT_MAX) and m.quality == -128
    assert m.get_srcSystem() == 1 and m.get_srcComponent() == 1
    ep.close()


# ----- a companion without a vehicle: the ground-station link ----------------------------------------------
def quiet_companion(state_dir, source: str = "odometry", max_items: int = 500,
                    vehicle=("127.0.0.1", 9)) -> tuple[Companion, B.Watch]:
    """A companion (NN-1, no vehicle: commands to it time out at once) with its handlers watched.

    ``vehicle``: the vehicle's address (state is taken only from there)."""
    ctrl = load_controller("nn1")
    paper = load_mission("paper")
    ap = Autopilot(load_dt_model("nn1", PARAMS), PARAMS, ctrl.nmpc, paper, ctrl.observer_gain, ctrl.observer_bound)
    cfg = CompanionConfig(vehicle_address=vehicle, state_dir=str(state_dir), state_source=source,
                          command_retries=0, command_timeout_s=0.02, gcs=GcsConfig(peers=(), max_items=max_items))
    comp = Companion(cfg, ap, FS, missions={"paper": paper})
    comp.ready = True
    watch = B.Watch()
    comp._note = watch.note
    comp.link.on_message = watch.wrap("vehicle-link", comp.link.on_message)
    comp.gcs.on_message = watch.wrap("gcs-link", comp.gcs.on_message)
    comp.start()
    return comp, watch


def shut(comp: Companion) -> None:
    comp.stop()
    for th in comp._threads:
        th.join(timeout=2)
    comp.gcs.close()
    comp.ep.close()


@pytest.fixture(scope="module")
def gcs_comp():
    with tempfile.TemporaryDirectory() as tmp:
        comp, watch = quiet_companion(Path(tmp) / "state")
        probe = B.GcsProbe(comp.gcs.ep.address)
        yield comp, watch, probe
        probe.close()
        shut(comp)


def table_valid(comp: Companion) -> None:
    for name, spec in comp.table.specs.items():
        v = comp.table.values[name]
        assert math.isfinite(v) and spec.minimum <= v <= spec.maximum, (name, v)
    apply(comp.table.values, comp.tunables)  # the settings still build


_seq = iter(range(10**9))
SENT = {"gcs": 0}


def answered(comp, probe: B.GcsProbe) -> bool:
    """The GCS link has handled everything sent before: a probe command (its own id) is acknowledged."""
    cmd = 40000 + next(_seq) % 20000
    probe.send(probe.encoder.command_long_encode(comp.gcs.ep.system_id, comp.gcs.ep.component_id, cmd, 0,
                                                 0, 0, 0, 0, 0, 0, 0))
    return probe.wait("COMMAND_ACK", 3.0, lambda m: m.command == cmd) is not None


@pytest.mark.parametrize("name", B.GCS_TYPES)
@FUZZ
@given(data=st.data())
def test_fuzzed_ground_station_messages(gcs_comp, name, data):
    comp, watch, probe = gcs_comp
    hints = B.gcs_hints(comp)
    pkts = data.draw(packets(name, hints, [(255, 190), (255, 0), (255, 255), (7, 1)]))
    if name.startswith("SET_POSITION_TARGET"):
        comp.requested_mode = MODE_GUIDED  # setpoints are decoded only in GUIDED (no control loop runs here)
    probe.drain()
    for pkt in pkts:
        probe.ep.send_raw(pkt, [comp.gcs.ep.address])
    SENT["gcs"] += len(pkts)
    assert answered(comp, probe), "the GCS link stopped answering"
    assert watch.errors() == 0, watch.examples
    assert all(t.is_alive() for t in comp._threads)
    table_valid(comp)
    assert all(math.isfinite(v) for it in comp.gcs.missions.items for v in (it.x, it.y, it.z))


def test_after_the_fuzz_the_gcs_link_answers_and_its_heartbeat_goes_on(gcs_comp):
    comp, watch, _ = gcs_comp
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    assert B.answers(comp.gcs.ep.address, lambda e: e.param_request_read_encode(*target, b"NMPC_HORIZON", -1),
                     "PARAM_VALUE", lambda m: m.param_id == "NMPC_HORIZON")
    assert B.answers(comp.gcs.ep.address, lambda e: e.heartbeat_encode(6, 8, 0, 0, 4), "HEARTBEAT",
                     lambda m: m.type == mav.MAV_TYPE_SUBMARINE, timeout=2.5)
    stats = comp.gcs.ep.stats
    assert stats.rx_bad == 0  # every fuzzed packet was well framed: parsed, none counted bad
    assert stats.rx_messages >= SENT["gcs"] > 0 and comp.gcs.counters.rx >= SENT["gcs"]
    assert comp.gcs.counters.commands > 0 and comp.gcs.counters.ignored_sender > 0
    assert watch.errors() == 0 and not watch.thread_deaths


def test_commands_with_non_finite_parameters_are_denied(gcs_comp):
    comp, watch, probe = gcs_comp
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    for cmd, p in ((mav.MAV_CMD_DO_SET_MODE, [1, math.nan]), (mav.MAV_CMD_MISSION_START, [math.inf]),
                   (mav.MAV_CMD_DO_SET_MISSION_CURRENT, [math.nan]), (mav.MAV_CMD_REQUEST_MESSAGE, [-math.inf]),
                   (mav.MAV_CMD_COMPONENT_ARM_DISARM, [math.nan])):
        probe.drain()
        p = p + [0.0] * (7 - len(p))
        probe.send(probe.encoder.command_long_encode(*target, cmd, 0, *p))
        ack = probe.wait("COMMAND_ACK", 2.0, lambda m, c=cmd: m.command == c)
        assert ack is not None and ack.result == mav.MAV_RESULT_DENIED, (cmd, ack)
    assert watch.errors() == 0


@pytest.mark.parametrize("name", ["SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"])
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_a_setpoint_is_refused_or_inside_the_envelope_and_limits(name, data):
    hints = B.hints_for((1, 1))
    pkt = B.build_packet(name, data.draw(fields(name, hints)))
    msg = mav.MAVLink(None).decode(bytearray(pkt))
    limits = PlanLimits()
    origin = data.draw(st.sampled_from([None, Origin(43.09, 5.92, 0.0)]))
    position = data.draw(st.sampled_from([None, np.array([1.0, 2.0, 3.0])]))
    try:
        sp = decode_setpoint(msg, origin, position, limits, PARAMS.speed_limit_array, 0.0)
    except SetpointError:
        return
    assert np.all(np.isfinite(sp.p)) and check_point(tuple(sp.p), limits) is None
    if sp.v is not None:
        f = limits.speed_fraction
        assert np.all(np.isfinite(sp.v)) and math.hypot(sp.v[0], sp.v[1]) <= f * PARAMS.speed_limit_array[0] + 1e-9
    if sp.a is not None:
        assert np.all(np.isfinite(sp.a))  # kept for the stream's consistency check only, never flown


# ----- the vehicle link (both state sources) -----------------------------------------------------------------
@pytest.fixture(scope="module", params=["odometry", "local_position"])
def vehicle_comp(request):
    with tempfile.TemporaryDirectory() as tmp:
        sock = B.udp_socket()  # the "vehicle": the companion takes state only from its address
        comp, watch = quiet_companion(Path(tmp) / "state", source=request.param, vehicle=sock.getsockname())
        yield comp, watch, sock
        sock.close()
        shut(comp)


@pytest.mark.parametrize("name", B.VEHICLE_TYPES)
@FUZZ
@given(data=st.data())
def test_fuzzed_vehicle_messages(vehicle_comp, name, data):
    comp, watch, sock = vehicle_comp
    pkts = data.draw(packets(name, B.hints_for((255, 191)), [(1, 1), (1, 1), (1, 2), (255, 190)]))
    for pkt in pkts:
        sock.sendto(pkt, comp.ep.address)
    marker = 1_000_000 + next(_seq)  # a vehicle HEARTBEAT with this custom_mode, sent last
    sock.sendto(B.build_packet("HEARTBEAT", {"custom_mode": marker, "type": 12, "base_mode": 1}, (1, 1)),
                comp.ep.address)
    end = time.monotonic() + 3.0
    while comp.vehicle_mode != marker and time.monotonic() < end:
        time.sleep(0.002)
    assert comp.vehicle_mode == marker, "the vehicle link stopped reading"
    assert watch.errors() == 0, watch.examples
    assert all(t.is_alive() for t in comp._threads)
    for s in (comp.link._latest, comp.link._last_state):  # a sample the control loop may take is finite
        assert s is None or (np.all(np.isfinite(s.x)) and math.isfinite(s.t))
    assert comp.link.failed_reported <= {0, 1, 2, 3}
    o = comp.origin
    assert o is None or (abs(o.lat_deg) <= 90 and abs(o.lon_deg) <= 180 and math.isfinite(o.alt_m))


# ----- the SITL -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sitl():
    with sitl_thread("nominal") as v:
        watch = B.Watch()
        check = B.ThrustCheck(PARAMS, v.full_scale)
        real_take = v._take_demand

        def take(demand):
            check.demand(demand)
            return real_take(demand)

        v._take_demand = take
        v._handle = watch.wrap("sitl", v._handle)
        sock = B.udp_socket()
        yield v, watch, check, sock
        sock.close()


def sitl_answers(v, sock) -> bool:
    cmd = 40000 + next(_seq) % 20000  # not a command the SITL knows: COMMAND_ACK UNSUPPORTED with its id
    sock.sendto(B.build_packet("COMMAND_LONG", {"target_system": 1, "target_component": 1, "command": cmd},
                               (255, 190), next(_seq)), v.ep.address)
    from companion.link.mavlink import mav as _mav

    dec = _mav.MAVLink(None)
    dec.robust_parsing = True
    sock.settimeout(0.1)
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        for m in dec.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                return True
    return False


@pytest.mark.parametrize("name", B.SITL_TYPES)
@FUZZ
@given(data=st.data())
def test_fuzzed_sitl_messages(sitl, name, data):
    v, watch, check, sock = sitl
    pkts = data.draw(packets(name, B.sitl_hints(), [(255, 190), (254, 1), (42, 1), (1, 1)]))
    for pkt in pkts:
        sock.sendto(pkt, v.ep.address)
    assert sitl_answers(v, sock), "the SITL stopped answering"
    assert watch.errors() == 0, watch.examples
    assert not check.bad, check.bad[:3]
    assert np.all(np.isfinite(v.demand)) and np.all(np.abs(v.demand) <= 1.0)
    assert np.all(np.isfinite(v.plant.x))
    v.interval_us.update(SITL_INTERVALS)  # fuzzed 1 kHz streams would load the machine: back to the defaults


# ----- a companion flying against the SITL: flood, fuzz, liveness ---------------------------------------------
def test_flood_and_fuzz_while_flying(tmp_path):
    """A bounded flood (about 21 000 datagrams: random bytes, truncated frames, unknown ids with a good CRC,
    bad CRCs, oversized datagrams) on the three ports at once, then fuzzed messages of every type on each:
    the tick goes on, LinkStats.rx_bad counts the bad datagrams, nothing dies, every thrust command the SITL
    receives is finite and within the thrust limits, and both still answer."""
    rng = random.Random(5)
    with B.Watch() as watch, B.LiveRig(tmp_path, model="nn2", watch=watch) as rig:
        comp = rig.comp
        assert rig.wait_ticks(2), "the companion did not start flying"
        before = {p: (rig.stats(p).rx_bad, rig.stats(p).rx_packets) for p in rig.ports}
        t0 = comp.counters.ticks
        results = {}

        def run(port, address, seed):
            results[port] = B.flood(address, 7000, random.Random(seed), rig.stats(port), min_s=3.0)

        floods = [threading.Thread(target=run, args=(p, a, i)) for i, (p, a) in enumerate(rig.ports.items())]
        for th in floods:
            th.start()
        for th in floods:
            th.join()
        time.sleep(0.2)
        assert comp.counters.ticks - t0 >= 6, "the tick stalled under the flood"
        for port, counts in results.items():
            bad, pk = rig.stats(port).rx_bad - before[port][0], rig.stats(port).rx_packets - before[port][1]
            assert pk >= 7000  # nothing was dropped on the way: every datagram reached the parser
            assert bad >= counts["random_bytes"] // 2 + counts["bad_crc"] // 2, (port, bad, counts)
        sides = {
            "gcs": (B.GCS_TYPES, comp.gcs.ep.address, B.gcs_hints(comp), lambda: (255, 190)),
            "vehicle": (B.VEHICLE_TYPES, comp.ep.address, B.hints_for((255, 191)), lambda: (1, 1)),
            "sitl": (B.SITL_TYPES, rig.vehicle.ep.address, B.sitl_hints(), lambda: (255, 190)),
        }
        for types, address, hints, src in sides.values():
            B.fuzz(address, types, 10, rng, hints, src)
        time.sleep(0.5)
        alive = rig.alive()
        assert all(alive.values()), alive
        assert watch.errors() == 0 and not watch.thread_deaths, watch.examples
        assert rig.thrust.seen > 20 and not rig.thrust.bad, rig.thrust.bad[:3]
        assert comp.counters.ticks > t0


def test_bad_inputs_campaign_is_the_bad_inputs_part_of_bench_faults():
    from companion.bench import faults as bench_faults

    assert bench_faults.PARTS["bad_inputs"] is bench_faults.bad_inputs_part
    res = B.bad_inputs(quick=True, per_port=400, per_type=3, flood_s=1.0)
    assert {"tried", "crashes", "bad_commands", "by_kind"} <= set(res)
    assert res["crashes"] == 0 and res["bad_commands"] == 0, res
    assert res["tried"] == sum(v["tried"] for v in res["by_kind"].values()) > 3 * 400
    assert {"flood_gcs_link", "flood_vehicle_link", "flood_sitl", "fuzz_gcs_link", "fuzz_vehicle_link",
            "fuzz_sitl", "missions_params", "commands", "files"} <= set(res["by_kind"])
    # odd-but-finite command parameters while flying (ARM_DISARM 0.3, mode 3.5, PX4's mode encoding...):
    # each refused with its MAV_RESULT and the mode and armed state unchanged
    assert res["by_kind"]["commands"]["tried"] >= 40 and res["wrong_answers"] == 0, res["by_kind"]["commands"]
    assert res["ticked_through_flood"] and res["thrust_commands_checked"] > 0


# ----- mission uploads ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mission_comp():
    with tempfile.TemporaryDirectory() as tmp:
        comp, watch = quiet_companion(Path(tmp) / "state", max_items=20)
        comp.origin = Origin(43.09, 5.92, 0.0)
        probe = B.GcsProbe(comp.gcs.ep.address)
        yield comp, watch, probe
        probe.close()
        shut(comp)


def wp(seq, command=16, x=0.0, y=0.0, z=2.0, p1=0.0, p2=0.0, p3=0.0, frame=MAV_FRAME_LOCAL_NED):
    return MissionItem(seq, frame, command, int(seq == 0), 1, p1, p2, p3, 0.0, x, y, z)


GOOD = [wp(0), wp(1, x=3.0, z=2.0), wp(2, x=3.0, y=3.0, z=3.0, p1=1.0)]


def upload(comp, probe, items, count=None, order=None):
    """An upload of ``items`` (each one sent when asked, or the seqs of ``order`` in turn); its MISSION_ACK.
    Items that MISSION_ITEM_INT cannot carry (NaN, or beyond int32 once scaled) go as MISSION_ITEM."""
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)

    def fits(it):
        scale = 1e4 if it.frame == MAV_FRAME_LOCAL_NED else 1e7
        return all(math.isfinite(v) and abs(v * scale) < 2**31 for v in (it.x, it.y))

    make = item_int_message if all(fits(it) for it in items) else item_float_message
    probe.drain()
    probe.send(probe.encoder.mission_count_encode(*target, len(items) if count is None else count, 0))
    sends = list(order) if order is not None else None
    while True:
        m = probe.wait_any(("MISSION_REQUEST_INT", "MISSION_ACK"), 2.0)
        if m is None or m.get_type() == "MISSION_ACK":
            if m is not None and m.type == mav.MAV_MISSION_INVALID_SEQUENCE and sends:
                continue  # a gap: the expected item is asked again
            return m
        seq = sends.pop(0) if sends else m.seq
        probe.send(make(probe.ep, target, items[seq], 0))


def accepted(comp, probe, items=GOOD):
    ack = upload(comp, probe, items)
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED, ack
    return list(comp.gcs.missions.items)


nan, inf = math.nan, math.inf


@pytest.mark.parametrize("bad, result", [
    ([wp(0), wp(1, z=nan)], mav.MAV_MISSION_INVALID_PARAM7),
    ([wp(0), wp(1, x=inf)], mav.MAV_MISSION_INVALID_PARAM5_X),
    ([wp(0), wp(1, p1=inf)], mav.MAV_MISSION_INVALID_PARAM1),
    ([wp(0), wp(1, 178, p2=inf)], mav.MAV_MISSION_INVALID_PARAM2),
    ([wp(0), wp(1, 178, p1=3.0, p2=0.3)], mav.MAV_MISSION_INVALID_PARAM1),                        # descent speed
    ([wp(0), wp(1, z=1e6)], mav.MAV_MISSION_INVALID_PARAM7),
    ([wp(0), wp(1, x=1e6)], mav.MAV_MISSION_INVALID_PARAM5_X),
    ([wp(0), wp(1, x=1e9, y=5.92, frame=MAV_FRAME_GLOBAL)], mav.MAV_MISSION_INVALID_PARAM5_X),   # lat 1e9
    ([wp(0), wp(1, x=43.09, y=-1e9, frame=MAV_FRAME_GLOBAL)], mav.MAV_MISSION_INVALID_PARAM6_Y),
    ([wp(0), wp(1, command=21)], mav.MAV_MISSION_UNSUPPORTED),                                    # NAV_LAND
    ([wp(0), wp(1, command=65535)], mav.MAV_MISSION_UNSUPPORTED),
    ([wp(0), wp(1, frame=12)], mav.MAV_MISSION_UNSUPPORTED_FRAME),
    ([wp(0), wp(1, 18, x=2.0, p1=1e38, p3=3.0)], mav.MAV_MISSION_INVALID_PARAM1),                # 1e38 turns
    ([wp(0), wp(1, 18, x=2.0, p1=1.0, p3=nan)], mav.MAV_MISSION_INVALID_PARAM3),
    ([wp(0, x=nan), wp(1, x=3.0)], mav.MAV_MISSION_INVALID_PARAM5_X),                             # NaN home
])
def test_a_bad_mission_is_refused_with_its_code_and_the_old_one_kept(mission_comp, bad, result):
    comp, watch, probe = mission_comp
    old = accepted(comp, probe)
    ack = upload(comp, probe, bad)
    assert ack is not None and ack.type == result, (ack, result)
    assert comp.gcs.missions.items == old and comp.gcs.missions.upload is None
    assert any("refused" in t for t in probe.texts())
    assert watch.errors() == 0, watch.examples


def test_sequence_gaps_duplicates_count_zero_and_beyond_the_limit(mission_comp):
    comp, watch, probe = mission_comp
    old = accepted(comp, probe)
    # a gap: item 2 when 1 is asked -> INVALID_SEQUENCE, and item 1 asked again; the upload then completes
    ack = upload(comp, probe, GOOD, order=[0, 2, 1, 2])
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED
    assert comp.gcs.missions.counters.out_of_sequence >= 1
    assert any(m.get_type() == "MISSION_ACK" and m.type == mav.MAV_MISSION_INVALID_SEQUENCE for m in probe.seen)
    # duplicates: item 0 again when 1 is asked is ignored (the expected item asked again), nothing doubles
    ack = upload(comp, probe, GOOD, order=[0, 0, 0, 1, 2])
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED and comp.gcs.missions.items == old
    # beyond the limit: NO_SPACE before anything is allocated, the mission kept
    ack = upload(comp, probe, [], count=21)
    assert ack is not None and ack.type == mav.MAV_MISSION_NO_SPACE and comp.gcs.missions.upload is None
    ack = upload(comp, probe, [], count=65535)
    assert ack is not None and ack.type == mav.MAV_MISSION_NO_SPACE and comp.gcs.missions.items == old
    # count 0 clears
    ack = upload(comp, probe, [], count=0)
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED and comp.gcs.missions.items == []
    assert watch.errors() == 0


finite_or_not = st.one_of(st.sampled_from([nan, inf, -inf, 1e38, -1e38, 0.0, 1e6, -1.0]),
                          st.floats(-200, 200, width=32))
items_st = st.lists(st.tuples(st.sampled_from([16, 16, 18, 19, 178, 21, 0]), st.sampled_from([1, 1, 0, 3, 8]),
                              finite_or_not, finite_or_not, finite_or_not, finite_or_not, finite_or_not,
                              finite_or_not), min_size=1, max_size=5)


@FEW
@given(spec=items_st)
def test_any_upload_is_accepted_whole_or_refused_with_the_old_mission_kept(mission_comp, spec):
    comp, watch, probe = mission_comp
    items = [wp(0)] + [MissionItem(i + 1, frame, cmd, 0, 1, p1, p2, p3, 0.0,
                                   43.09 + x * 1e-5 if frame in (0, 3) else x,
                                   5.92 + y * 1e-5 if frame in (0, 3) else y, z)
                       for i, (cmd, frame, p1, p2, p3, x, y, z) in enumerate(spec)]
    old = list(comp.gcs.missions.items)
    ack = upload(comp, probe, items)
    assert ack is not None, "no MISSION_ACK"
    assert ack.type in B.MISSION_RESULTS
    if ack.type == mav.MAV_MISSION_ACCEPTED:
        assert [it.command for it in comp.gcs.missions.items] == [it.command for it in items]
    else:
        assert comp.gcs.missions.items == old
    assert watch.errors() == 0, watch.examples
    assert all(t.is_alive() for t in comp._threads)


# ----- parameters -------------------------------------------------------------------------------------------
def test_unknown_out_of_range_and_non_finite_parameters(mission_comp):
    comp, watch, probe = mission_comp
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    probe.drain()
    probe.send(probe.encoder.param_set_encode(*target, b"NO_SUCH_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32))
    assert probe.wait("PARAM_VALUE", 0.5) is None  # unknown: no PARAM_VALUE (the protocol) ...
    assert any("unknown parameter NO_SUCH_PARAM" in t for t in probe.texts())  # ... but a STATUSTEXT
    probe.send(probe.encoder.param_request_read_encode(*target, b"\xff\xfe", -1))
    probe.send(probe.encoder.param_request_read_encode(*target, b"", 32000))
    assert probe.wait("STATUSTEXT", 1.0, lambda m: "out of range" in m.text) is not None
    for pname, value in (("NMPC_HORIZON", 1e9), ("NMPC_HORIZON", nan), ("MIS_SPEED", inf),
                         ("MIS_SPEED", -inf), ("NMPC_QP", 1e38), ("FS_DEADLINE", 1e-45), ("OUT_TRANSPORT", -1.0)):
        before = comp.table[pname]
        probe.drain()
        probe.send(probe.encoder.param_set_encode(*target, pname.encode(), value, mav.MAV_PARAM_TYPE_REAL32))
        got = probe.wait("PARAM_VALUE", 1.5, lambda m, n=pname: m.param_id == n)
        assert got is not None and got.param_value == np.float32(before), (pname, value)  # refused: old value
        assert any("refused" in t for t in probe.texts())
    table_valid(comp)
    assert watch.errors() == 0


@FEW
@given(values=st.lists(st.floats(width=32) | st.sampled_from(B.FLOAT_EXTREMES), min_size=20, max_size=20))
def test_every_parameter_with_a_random_value_keeps_the_table_valid(mission_comp, values):
    comp, watch, _ = mission_comp
    for name, value in zip(comp.table.order, values):
        why = comp.table.set(name, value)
        assert why is None or name in why
        table_valid(comp)
    comp.ap.reconfigure(apply(comp.table.values, comp.tunables).nmpc)  # and the controller builds from it


# ----- config and model files -----------------------------------------------------------------------------
FILES = B.config_files()


@pytest.mark.parametrize("fname", list(FILES))
@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_mutated_config_and_model_files_are_clear_errors(fname, data):
    src, load = FILES[fname]
    tree = B.parse_file(src)
    kind = data.draw(st.sampled_from(B.MUTATIONS), label="kind")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"bad{src.suffix}"
        keys: tuple = ()
        if kind == "not_parsable":
            path.write_bytes(data.draw(st.sampled_from(B.NOT_PARSABLE) | st.binary(max_size=300), label="bytes"))
        elif kind != "missing":
            keys = data.draw(st.sampled_from(B.key_paths(tree)), label="key")
            value = data.draw(st.sampled_from(B.WRONG_TYPES + B.OUT_OF_RANGE), label="value")
            B.write_tree(B.mutate(tree, kind, keys, value), path, resign=data.draw(st.booleans(), label="resign"))
        try:
            load(path)
        except (ConfigError, ModelFileError) as exc:
            text = str(exc)
        except ValueError as exc:  # pragma: no cover - the assertion below says which
            raise AssertionError(f"a bare ValueError, not a ConfigError/ModelFileError: {exc!r}") from exc
        else:
            assert kind not in ("missing", "not_parsable"), "loaded a file that is not there or not parsable"
            return
        assert str(path) in text, text
        if kind in ("remove_key", "misspell_key", "wrong_type", "out_of_range") and src.suffix == ".toml":
            names = {str(k) for k in keys if isinstance(k, str)} | {B.misspelt(str(keys[-1]))}
            old = tree
            for k in keys:
                old = old[k]
            if isinstance(old, dict):  # a table replaced or removed: its keys are missing now
                names |= set(map(str, old))
            assert any(n in text for n in names), (keys, text)


def test_missing_and_unreadable_files(tmp_path):
    for src, load in FILES.values():
        with pytest.raises((ConfigError, ModelFileError), match="not found"):
            load(tmp_path / f"none{src.suffix}")
        with pytest.raises((ConfigError, ModelFileError), match=re.escape(str(tmp_path))):
            load(tmp_path)  # a directory


# ----- the command path -------------------------------------------------------------------------------------
any_float = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(B.DOUBLE_EXTREMES)
taus = st.lists(any_float, min_size=4, max_size=4).map(np.array)


class _Sink:
    """An endpoint's stand-in: the real encoder, the messages kept."""

    def __init__(self) -> None:
        self.encoder = mav.MAVLink(None, srcSystem=255, srcComponent=191)
        self.sent: list = []

    def send(self, msg, to=None) -> None:
        self.sent.append(msg)


@settings(max_examples=300, deadline=None)
@given(tau=taus, dither=st.booleans())
def test_any_tau_leaves_finite_in_range_and_within_the_limits(tau, dither):
    sent = []
    stub = SimpleNamespace(ap=SimpleNamespace(params=PARAMS), output=SimpleNamespace(send=sent.append))
    Companion._send(stub, tau)  # the companion's clipping
    safe = sent[0]
    assert np.all(np.isfinite(safe)) and np.all(np.abs(safe) <= LIM)
    sink = _Sink()
    rc, mc = RcOverrideOutput(sink, (1, 1), FS, dither), ManualControlOutput(sink, (1, 1), FS, dither)
    for _ in range(3):  # resends carry the error feedback's state
        rc.send(safe)
        mc.send(safe)
    for m in sink.sent:
        if m.get_type() == "RC_CHANNELS_OVERRIDE":
            chans = [getattr(m, f"chan{i}_raw") for i in range(1, 19)]
            assert all(thrust.PWM_MIN <= chans[c - 1] <= thrust.PWM_MAX for c in thrust.RC_CHANNELS)
            n = thrust.from_rc_channels(chans, np.zeros(4))
        else:
            assert all(abs(v) <= 1000 for v in (m.x, m.y, m.r)) and 0 <= m.z <= 1000
            n = thrust.from_manual_control(m.x, m.y, m.z, m.r)
        assert np.all(np.abs(thrust.denormalise(n, FS)) <= LIM + 1e-9)  # as the SITL decodes it
    raw = thrust.to_raw_command(thrust.normalise(safe, FS))
    assert all(-thrust.RAW_SPAN <= c <= thrust.RAW_SPAN for c in raw)
    for encoding in thrust.ENCODINGS[1:]:  # rc_override, manual_control, can_array, can_raw
        back = thrust.round_trip(safe, encoding, FS)
        assert np.all(np.isfinite(back)) and np.all(np.abs(back) <= LIM + 1e-9), encoding
    for encoding in thrust.ENCODINGS[1:]:  # also straight from the unclipped tau: the encoders saturate
        back = thrust.round_trip(tau, encoding, FS)
        assert np.all(np.isfinite(back)) and np.all(np.abs(back) <= FS + 1e-9), encoding


_AP = {}


def autopilot() -> Autopilot:
    if not _AP:
        ctrl = load_controller("nn1")
        _AP["ap"] = Autopilot(load_dt_model("nn1", PARAMS), PARAMS, ctrl.nmpc, load_mission("paper"),
                              ctrl.observer_gain, ctrl.observer_bound)
        _AP["t"] = 0.0
    return _AP["ap"]


state_box = st.tuples(
    st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    st.floats(-1e3, 1e3),  # any yaw, unwrapped
    st.tuples(*[st.floats(-3 * float(s), 3 * float(s)) for s in PARAMS.speed_limit_array]),
).map(lambda a: np.array([*a[0], a[1], *a[2]]))


@settings(max_examples=30, deadline=None)
@given(x=state_box, failed=st.sets(st.integers(0, 3), max_size=2), dt=st.floats(0.5, 50.0))
def test_autopilot_tick_gives_a_finite_command_within_the_limits(x, failed, dt):
    ap = autopilot()
    ap.set_failed_axes(failed)
    _AP["t"] += dt
    out = ap.tick(_AP["t"], x)
    assert np.all(np.isfinite(out.tau)) and np.all(np.abs(out.tau) <= LIM + 1e-9), out.tau
    for a in failed:
        assert out.tau[a] == 0.0


@settings(max_examples=20, deadline=None)
@given(x=state_box, i=st.integers(0, 7), bad=st.sampled_from([nan, inf, -inf]))
def test_autopilot_tick_refuses_a_non_finite_state_with_value_error(x, i, bad):
    x = x.copy()
    x[i] = bad
    with pytest.raises(ValueError):
        autopilot().tick(_AP.get("t", 0.0) + 1.0, x)


# ----- found by this campaign and fixed: each test failed before its fix ---------------------------------
def test_a_truncated_datagram_does_not_swallow_the_next(gcs_comp):
    comp, _, probe = gcs_comp
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    probe.ep.send_raw(B.build_packet("HEARTBEAT", {"type": 6}, (255, 190))[:5], [comp.gcs.ep.address])
    probe.drain()
    probe.send(probe.encoder.param_request_read_encode(*target, b"NMPC_HORIZON", -1))
    assert probe.wait("PARAM_VALUE", 1.0) is not None


def test_new_source_ports_do_not_evict_the_ground_station():
    with tempfile.TemporaryDirectory() as tmp:
        comp, _ = quiet_companion(Path(tmp) / "state")
        probe = B.GcsProbe(comp.gcs.ep.address)
        socks = [B.udp_socket() for _ in range(9)]
        try:
            time.sleep(0.2)
            for sock in socks:
                sock.sendto(B.frame(4242, b"\x01", 0, (42, 1)), comp.gcs.ep.address)
            time.sleep(0.2)
            probe.drain()
            assert probe.wait("HEARTBEAT", 2.5) is not None
        finally:
            for sock in socks:
                sock.close()
            probe.close()
            shut(comp)


def _one_forged_packet(tmp_path, pkt: bytes, clock_s: float = 0.0) -> tuple[int, int]:
    """Fly a hold (NN-2), send one ODOMETRY forged with the vehicle's ids; (mode, ticks in the 3 s after)."""
    with B.Watch() as watch:
        rig = B.LiveRig(tmp_path, model="nn2", watch=watch)
        rig.vehicle.t_us = int(clock_s * 1e6)
        with rig:
            assert rig.wait_ticks(3)
            time.sleep(max(0.0, 2.5 - rig.vehicle.t + clock_s))  # the vehicle's clock beyond 2 s
            t0 = rig.comp.counters.ticks
            sock = B.udp_socket()
            sock.sendto(pkt, rig.comp.ep.address)
            sock.close()
            time.sleep(3.0)
            return rig.comp.mode, rig.comp.counters.ticks - t0


def _odometry(t_us: int) -> bytes:
    return B.build_packet("ODOMETRY", {"time_usec": t_us, "frame_id": 1, "child_frame_id": 12,
                                       "q": [1.0, 0.0, 0.0, 0.0]}, (1, 1))


def test_one_forged_early_sample_does_not_stop_the_mission(tmp_path):
    mode, ticks = _one_forged_packet(tmp_path, _odometry(1000))
    assert mode == 3 and ticks >= 6


def test_one_forged_future_sample_does_not_latch_the_failsafe(tmp_path):
    mode, ticks = _one_forged_packet(tmp_path, _odometry(2**64 - 1), clock_s=40.0)
    assert mode == 3 and ticks >= 6
