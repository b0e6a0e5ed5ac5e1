"""The vehicle link against vehicles that are not the bundled SITL: one that refuses ODOMETRY (as ArduSub
does) or accepts it and never sends it, one that sends no state at all (never armed), the parameters
read from it by name (PARAM_REQUEST_READ, retried), and MANUAL_CONTROL through ArduSub's joystick gain;
against ArduSub's own SITL too where tests/ardusub_rig.py finds it."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from companion.app import vehicle as vehicle_link
from companion.app.config import GcsConfig, load_companion_config
from companion.app.vehicle import StateAssembler
from companion.link.mavlink import Endpoint, Received, mav
from companion.runtime import Companion, CompanionConfig
from tests.sitl_helpers import Client, sitl_thread

ACCEPTED, DENIED = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
ODOMETRY, ATTITUDE = mav.MAVLINK_MSG_ID_ODOMETRY, mav.MAVLINK_MSG_ID_ATTITUDE
LPN = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED


class FakeVehicle:
    """A MAVLink vehicle (1/1) on loopback, in a thread: heartbeats, the state streams it was asked for
    (at 8 Hz of its own clock, which runs at wall time), COMMAND_ACKs with ``results`` by message id
    for SET_MESSAGE_INTERVAL (ACCEPTED otherwise), and PARAM_VALUEs for ``params``.

    ``streams``: sent whether asked for or not (ArduSub's SRn_ defaults); ``never``: accepted but never
    sent; ``drop_reads``: how many PARAM_REQUEST_READs of a name go unanswered first (a lossy link)."""

    def __init__(self, results=None, streams=(), never=(), params=None, drop_reads=None) -> None:
        self.ep = Endpoint(system_id=1, component_id=1)
        self.results = dict(results or {})
        self.streaming = set(streams)
        self.never = set(never)
        self.params = dict(params or {})
        self.drop_reads = dict(drop_reads or {})
        self.reads: list[str] = []
        self.commands: list[tuple[int, tuple]] = []
        self.armed = False
        self.t_ms = 10_000
        self._stop = threading.Event()
        self._peer = None
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    @property
    def address(self):
        return self.ep.address

    def close(self) -> None:
        self._stop.set()
        self._th.join(timeout=5)
        self.ep.close()

    def _run(self) -> None:
        enc = self.ep.encoder
        next_state, next_hb = time.monotonic(), time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self._peer is not None and now >= next_hb:
                next_hb = now + 1.0
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.ep.send(enc.heartbeat_encode(12, 3, base, 19, 4), self._peer)
            if self._peer is not None and now >= next_state:
                next_state = now + 0.125
                self.t_ms += 125
                self._send_state()
            for rx in self.ep.poll(0.01):
                self._handle(rx)

    def _send_state(self) -> None:
        enc = self.ep.encoder
        if ATTITUDE in self.streaming:
            self.ep.send(enc.attitude_encode(self.t_ms, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0), self._peer)
        if LPN in self.streaming:
            self.ep.send(enc.local_position_ned_encode(self.t_ms, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0), self._peer)
        if ODOMETRY in self.streaming:
            q, nan21 = [1.0, 0.0, 0.0, 0.0], [float("nan")] * 21
            self.ep.send(enc.odometry_encode(self.t_ms * 1000, 1, 12, 1.0, 2.0, 3.0, q, 0, 0, 0, 0, 0, 0,
                                             nan21, nan21, 0, 0, 100), self._peer)

    def _handle(self, rx: Received) -> None:
        m, enc = rx.msg, self.ep.encoder
        self._peer = rx.addr
        kind = m.get_type()
        if kind == "COMMAND_LONG":
            self.commands.append((m.command, (m.param1, m.param2)))
            result = ACCEPTED
            if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self.results.get(int(m.param1), ACCEPTED)
                if result == ACCEPTED and int(m.param1) not in self.never:
                    self.streaming.add(int(m.param1))
            elif m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 == 1.0
            self.ep.send(enc.command_ack_encode(m.command, result), rx.addr)
        elif kind == "PARAM_REQUEST_READ":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.split("\x00")[0]
            self.reads.append(name)
            if self.drop_reads.get(name, 0) > 0:
                self.drop_reads[name] -= 1
                return
            if name in self.params:
                value, ptype = self.params[name]
                self.ep.send(enc.param_value_encode(name.encode(), value, ptype, len(self.params),
                                                   list(self.params).index(name)), rx.addr)

    def armed_commands(self) -> list:
        return [c for c in self.commands if c[0] == mav.MAV_CMD_COMPONENT_ARM_DISARM and c[1][0] == 1.0]


def _companion(vehicle, tmp_path=None, **cfg) -> Companion:
    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.sim import load_dt_model
    from tests.test_companion_sitl import mission_file

    params = load_vehicle()
    mission = load_mission(mission_file(tmp_path, hold=30.0)) if tmp_path is not None else load_mission("paper")
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, mission, ctrl.observer_gain,
                   ctrl.observer_bound)
    cfg.setdefault("gcs", GcsConfig(enabled=False))
    return Companion(CompanionConfig(vehicle_address=vehicle.address, command_timeout_s=0.3, command_retries=1,
                                     **cfg), ap, params.full_scale_array)


def _texts(comp) -> list[str]:
    return [e["text"] for e in comp.events]


# ----- A: the state source ---------------------------------------------------------------------------------
def _rx(msg) -> Received:
    extra = {"raw": b""} if "raw" in {f.name for f in dataclasses.fields(Received)} else {}
    return Received(msg=msg, addr=("127.0.0.1", 1), rx_time=time.monotonic(), **extra)


def _att(enc, t_ms):
    return _rx(enc.attitude_encode(t_ms, 0.0, 0.0, 0.5, 0.0, 0.0, 0.2))


def _lpn(enc, t_ms):
    return _rx(enc.local_position_ned_encode(t_ms, 1.0, 2.0, 3.0, 0.4, 0.0, 0.0))


def test_auto_watches_an_accepted_odometry_and_falls_back_on_vehicle_time():
    enc = mav.MAVLink(None, 1, 1)
    asm = StateAssembler("auto")
    assert asm.active == "odometry"
    for t in range(0, 5000, 125):  # LOCAL_POSITION_NED + ATTITUDE before ODOMETRY was asked for: no guard
        assert asm.take(_att(enc, t)) is None and asm.take(_lpn(enc, t)) is None
    asm.watch_odometry()
    t0 = 5000
    got = []
    for t in range(t0, t0 + 4000, 125):
        asm.take(_att(enc, t))
        s = asm.take(_lpn(enc, t))
        if s is not None:
            got.append(s)
    assert asm.active == "local_position" and asm.tripped and "ODOMETRY accepted" in asm.fallback_why
    first = got[0]
    assert abs(first.t - (t0 * 1e-3 + vehicle_link.ODOMETRY_GRACE_S)) < 1e-9  # the pair that trips it is a sample
    assert np.allclose(first.x[:4], [1.0, 2.0, 3.0, 0.5]) and abs(first.x[7] - 0.2) < 1e-6
    # ... but one that sends ODOMETRY within the grace stays on it, and explicit sources never switch
    for source in ("auto", "odometry"):
        asm = StateAssembler(source)
        asm.watch_odometry()
        q, nan21 = [1.0, 0.0, 0.0, 0.0], [float("nan")] * 21
        for t in range(0, 4000, 125):
            asm.take(_att(enc, t))
            asm.take(_lpn(enc, t))
            if t == 1000:
                assert asm.take(_rx(enc.odometry_encode(t * 1000, 1, 12, 0, 0, 0, q, 0, 0, 0, 0, 0, 0, nan21, nan21,
                                                        0, 0, 100))) is not None
        assert asm.active == "odometry"


def test_auto_is_the_default_and_the_cli_takes_it():
    from companion.cli import build_parser

    assert load_companion_config().state_source == "auto"
    assert CompanionConfig().state_source == "auto"
    args = build_parser().parse_args(["run", "--state-source", "auto"])
    assert args.state_source == "auto"


def test_auto_against_a_vehicle_that_denies_odometry_flies_on_local_position(tmp_path):
    """ArduSub: ODOMETRY DENIED, ATTITUDE + LOCAL_POSITION_NED accepted. The old default (odometry)
    sat in "no state" with no tick, and armed the vehicle all the same."""
    v = FakeVehicle(results={ODOMETRY: DENIED})
    comp = _companion(v, tmp_path)
    try:
        th = threading.Thread(target=lambda: comp.run(start=True, max_wall_s=4.0), daemon=True)
        th.start()
        th.join(timeout=30)
    finally:
        v.close()
    assert comp.counters.samples > 10 and comp.counters.ticks >= 2 and comp.counters.failsafe_events == 0
    assert comp.link.assembler.active == "local_position"
    assert comp.link.stream_answers["ODOMETRY"] == DENIED
    said = [t for t in _texts(comp) if t.startswith("state from")]
    assert said == ["state from LOCAL_POSITION_NED + ATTITUDE (ODOMETRY denied)"]  # once


def test_auto_falls_back_when_an_accepted_odometry_never_comes(tmp_path):
    v = FakeVehicle(streams=(ATTITUDE, LPN), never=(ODOMETRY,))
    comp = _companion(v, tmp_path)
    try:
        th = threading.Thread(target=lambda: comp.run(start=True, max_wall_s=5.0), daemon=True)
        th.start()
        th.join(timeout=30)
    finally:
        v.close()
    assert comp.link.stream_answers["ODOMETRY"] == ACCEPTED and comp.link.assembler.active == "local_position"
    assert comp.link.stream_answers.get("LOCAL_POSITION_NED") == ACCEPTED  # asked for at the state rate
    assert comp.counters.ticks >= 1 and v.armed_commands()
    assert [t for t in _texts(comp) if t.startswith("state from")] == [
        "state from ODOMETRY", f"state from LOCAL_POSITION_NED + ATTITUDE (ODOMETRY accepted, none in "
                               f"{vehicle_link.ODOMETRY_GRACE_S:g} s)"]


@pytest.mark.parametrize("source, denied, works", [("odometry", ODOMETRY, "local_position or auto"),
                                                    ("local_position", LPN, "odometry or auto")])
def test_an_explicit_source_refused_is_an_error_naming_the_one_that_works(source, denied, works):
    v = FakeVehicle(results={denied: DENIED})
    comp = _companion(v, state_source=source)
    comp.start()
    try:
        assert comp.wait_for_vehicle(5.0)
        comp.link.request_streams()
        time.sleep(0.5)
    finally:
        comp.stop()
        v.close()
    errors = [t for t in _texts(comp) if "by the vehicle: no state" in t]
    assert len(errors) == 1 and works in errors[0] and "denied" in errors[0], _texts(comp)
    assert comp.link.assembler.active == source and comp.counters.samples == 0  # no fallback


def test_the_bundled_sitl_accepts_every_state_stream_and_auto_takes_odometry():
    with sitl_thread("nominal") as sitl:
        c = Client(sitl.ep.address)
        try:
            for mid in (ODOMETRY, ATTITUDE, LPN):
                ack = c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 125_000)
                assert ack is not None and ack.result == ACCEPTED, mid
            ack = c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 125_000)
            assert ack is not None and ack.result == DENIED  # a message it has no stream for
        finally:
            c.close()
        comp = _companion(sitl.ep)
        comp.start()
        try:
            assert comp.wait_for_vehicle(5.0)
            comp.link.request_streams()
            assert comp.link.wait_for_state(5.0)
        finally:
            comp.stop()
        assert comp.link.assembler.active == "odometry" and comp.link.stream_answers["ODOMETRY"] == ACCEPTED
        assert [t for t in _texts(comp) if t.startswith("state from")] == ["state from ODOMETRY"]


# ----- B: never arm a vehicle there is no state from ---------------------------------------------------------
def test_start_refuses_to_arm_without_state(tmp_path):
    """ODOMETRY denied and LOCAL_POSITION_NED accepted but never sent (ArduSub before its EKF is up)."""
    v = FakeVehicle(results={ODOMETRY: DENIED}, streams=(ATTITUDE,), never=(LPN,))
    comp = _companion(v, tmp_path)
    try:
        t0 = time.monotonic()
        assert comp.run(start=True, max_wall_s=20.0) is False
        waited = time.monotonic() - t0
    finally:
        v.close()
    assert not v.armed_commands() and not v.armed  # the vehicle was never asked to arm
    why = "no state from the vehicle (ODOMETRY denied, LOCAL_POSITION_NED not received)"
    assert comp.exit_reason == f"not arming: {why}"
    assert [t for t in _texts(comp) if t.startswith("not arming")] == [f"not arming: {why}"]
    assert comp.counters.ticks == 0 and waited < 15.0


def test_a_ground_station_arm_without_state_is_denied(tmp_path):
    from tests.test_gcs import Raw

    v = FakeVehicle(results={ODOMETRY: DENIED, LPN: DENIED, ATTITUDE: DENIED})
    comp = _companion(v, tmp_path, gcs=GcsConfig(peers=()), state_dir=str(tmp_path / "state"))
    th = threading.Thread(target=lambda: comp.run(start=False, max_wall_s=15.0), daemon=True)
    th.start()
    raw = Raw(comp.gcs.ep.address)
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    try:
        end = time.monotonic() + 10
        while not comp.ready and time.monotonic() < end:
            time.sleep(0.05)
        assert comp.ready
        raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        ack = raw.wait("COMMAND_ACK", 10.0, lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)
        raw.wait("STATUSTEXT", 1.0, lambda m: False)  # what came with it
        texts = [t for t in raw.texts() if t.startswith("not arming")]  # its first chunk
    finally:
        comp.stop()
        th.join(timeout=10)
        raw.close()
        v.close()
    assert ack is not None and ack.result == DENIED
    assert len(texts) == 1 and texts[0].startswith("not arming: no state from the vehicle")
    assert [t for t in _texts(comp) if t.startswith("not arming")] == [
        "not arming: no state from the vehicle (ODOMETRY denied, ATTITUDE denied, LOCAL_POSITION_NED denied)"]
    assert not v.armed_commands()


# ----- E: the vehicle's parameters by name ---------------------------------------------------------------------
def test_read_params_by_name_retried_missing_ones_absent():
    i32, r32 = mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_REAL32
    v = FakeVehicle(params={"MAV_GCS_SYSID": (255.0, i32), "JS_GAIN_DEFAULT": (0.5, r32),
                            "FS_PILOT_INPUT": (2.0, i32), "RC_OVERRIDE_TIME": (3.0, r32)},
                    drop_reads={"JS_GAIN_DEFAULT": 1, "FS_PILOT_INPUT": 2})
    comp = _companion(v)
    comp.start()
    try:
        names = ["MAV_GCS_SYSID", "JS_GAIN_DEFAULT", "FS_PILOT_INPUT", "RC_OVERRIDE_TIME", "SYSID_MYGCS"]
        t0 = time.monotonic()
        got = comp.link.read_params(names, timeout_s=1.5)
        took = time.monotonic() - t0
    finally:
        comp.stop()
        v.close()
    # C-cast: an integer parameter's value is the value itself, as a float
    assert got == {"MAV_GCS_SYSID": 255.0, "JS_GAIN_DEFAULT": 0.5, "FS_PILOT_INPUT": 2.0, "RC_OVERRIDE_TIME": 3.0}
    assert v.reads.count("JS_GAIN_DEFAULT") == 2 and v.reads.count("FS_PILOT_INPUT") == 3
    assert v.reads.count("SYSID_MYGCS") == 3 and v.reads.count("MAV_GCS_SYSID") == 1  # answered: not asked again
    assert took < 2.5


def test_read_params_from_the_bundled_sitl():
    with sitl_thread("nominal") as sitl:
        comp = _companion(sitl.ep)
        comp.start()
        try:
            assert comp.wait_for_vehicle(5.0)
            got = comp.link.read_params(["MAV_GCS_SYSID", "RC_OVERRIDE_TIME", "NO_SUCH_PARAM"], timeout_s=1.0)
        finally:
            comp.stop()
    assert got == {"MAV_GCS_SYSID": 255.0, "RC_OVERRIDE_TIME": pytest.approx(3.0)}


# ----- D: MANUAL_CONTROL through ArduSub's joystick gain ----------------------------------------------------
def test_manual_control_output_divides_by_the_gain_and_reports_what_ardusub_applies():
    from companion.link import thrust
    from companion.link.output import ManualControlOutput, make_output

    FS = np.array([200.0, 25.0, 180.0, 100.0])

    peer = Endpoint(system_id=1, component_id=1)
    ep = Endpoint(peers=[peer.address], system_id=255, component_id=191, learn_peers=False)
    try:
        out = ManualControlOutput(ep, (1, 1), FS, dither=False, gain=0.5)
        assert out.reachable == 0.5 and "50 % of full thrust" in out.notice
        tau = np.array([0.3, -0.2, 0.1, 0.8]) * FS  # the yaw beyond the gain's reach
        out.send(tau)
        msg = None
        end = time.monotonic() + 2.0
        while msg is None and time.monotonic() < end:
            msg = next((rx.msg for rx in peer.poll(0.05) if rx.msg.get_type() == "MANUAL_CONTROL"), None)
        assert msg is not None and (msg.x, msg.y, msg.z, msg.r) == (600, -400, 400, 1000)
        # What ArduSub applies: the fields times 0.5, so the demand, and the yaw saturated at half
        assert np.allclose(out.applied(tau), np.array([0.3, -0.2, 0.1, 0.5]) * FS)
        # unknown gain: 1.0, as before
        plain = make_output("manual_control", ep, (1, 1), FS, dither=False)
        assert plain.reachable == 1.0 and plain.notice is None
        assert np.allclose(plain.applied(tau), thrust.round_trip(tau, "manual_control", FS))
        assert make_output("manual_control", ep, (1, 1), FS, gain=2.0).gain == 1.0  # ArduSub keeps it in [0.1, 1]
    finally:
        ep.close()
        peer.close()


# ----- against ArduSub's own SITL (tests/ardusub_rig.py; skipped where it is absent) ----------------------------
try:
    from tests.ardusub_rig import ardusub  # noqa: F401 - the module-scoped fixture (ArduSub behind a router)
except ImportError:  # the rig is not in this checkout
    @pytest.fixture(scope="module")
    def ardusub():
        pytest.skip("tests/ardusub_rig.py is not here")


def test_against_ardusub_state_params_and_the_joystick_gain(ardusub):
    """ArduSub denies ODOMETRY: auto takes LOCAL_POSITION_NED + ATTITUDE; its parameters are read by name;
    MANUAL_CONTROL sent through its joystick gain (JS_GAIN_DEFAULT 0.5) becomes the intended PWM on its
    channels (ch5 forward, ch6 lateral, ch3 throttle up, ch4 yaw), the yaw saturated at half."""
    from companion.link import thrust
    from companion.link.output import ManualControlOutput

    comp = _companion(type("V", (), {"address": ardusub.companion_address})())
    rc = []
    real = comp.link.on_message

    def on_message(rx):
        if rx.msg.get_type() == "RC_CHANNELS":
            rc.append((time.monotonic(), [getattr(rx.msg, f"chan{i}_raw") for i in range(1, 9)]))
        return real(rx)

    comp.link.on_message = on_message
    comp.start()
    try:
        assert comp.wait_for_vehicle(10.0)
        comp.link.request_streams()
        assert comp.link.wait_for_state(10.0) and comp.link.state_missing(2.0) is None
        got = comp.link.read_params(["JS_GAIN_DEFAULT", "RC_OVERRIDE_TIME", "FS_PILOT_INPUT", "FS_PILOT_TIMEOUT",
                                     "FRAME_CONFIG", "MAV_GCS_SYSID", "SYSID_MYGCS", "NO_SUCH_PARAM"], timeout_s=5.0)
        assert comp.link.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_RC_CHANNELS, 100_000) == ACCEPTED
        fs = comp.full_scale
        out = ManualControlOutput(comp.ep, (1, 1), fs, dither=False, gain=got["JS_GAIN_DEFAULT"])
        tau = np.array([0.3, -0.2, 0.1, 0.8]) * fs
        t0 = time.monotonic()
        while time.monotonic() < t0 + 2.0:
            out.send(tau)
            time.sleep(0.05)
    finally:
        comp.stop()
    assert comp.link.assembler.active == "local_position" and comp.link.stream_answers["ODOMETRY"] == DENIED
    assert [t for t in _texts(comp) if t.startswith("state from")] == [
        "state from LOCAL_POSITION_NED + ATTITUDE (ODOMETRY denied)"]
    assert got["JS_GAIN_DEFAULT"] == pytest.approx(0.5) and got["FS_PILOT_INPUT"] == 2.0
    assert got["RC_OVERRIDE_TIME"] == pytest.approx(3.0) and got["MAV_GCS_SYSID"] == 255.0
    assert "NO_SUCH_PARAM" not in got and "SYSID_MYGCS" not in got  # this firmware has MAV_GCS_SYSID
    chans = [c for t, c in rc if t > t0 + 0.5][-1]
    assert (chans[4], chans[5], chans[2], chans[3]) == (1620, 1420, 1460, 1700)  # 0.3, -0.2, 0.1, 0.5 (reach)
    applied = thrust.normalise(out.applied(tau), fs)
    assert np.allclose(applied, [0.3, -0.2, 0.1, 0.5])
