"""The companion's ground-station link against pymavlink as the other side, on real loopback sockets:
the mission protocol (upload, download, clear, retries, refusals), the parameter protocol with
validation and persistence, commands and who may talk."""

from __future__ import annotations

import time

import numpy as np
import pytest

from companion.app.config import GcsConfig
from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.core.plan import MAV_FRAME_LOCAL_NED, MissionItem
from companion.link.gcs_client import GcsClient, GcsError
from companion.link.mavlink import Endpoint, mav
from companion.link.missions import item_int_message
from companion.runtime import Companion, CompanionConfig
from companion.sim import load_dt_model

WP, LOITER, SPEED = 16, 18, 178


def item(seq, command=WP, x=0.0, y=0.0, z=0.0, p1=0.0, p2=0.0, p3=0.0, p4=0.0, frame=MAV_FRAME_LOCAL_NED):
    return MissionItem(seq, frame, command, int(seq == 0), 1, p1, p2, p3, p4, x, y, z)


def mission_items():
    return [item(0), item(1, x=5.0, y=0.0, z=2.0), item(2, SPEED, p2=0.3), item(3, LOITER, x=10.0, y=5.0, z=3.0,
                                                                              p1=1.0, p3=3.0),
            item(4, x=15.0, y=0.0, z=2.0, p1=2.0)]


def make_companion(state_dir, max_items=500):
    params = load_vehicle()
    model = load_dt_model("nn1", params)
    ctrl = load_controller("nn1")
    paper = load_mission("paper")
    ap = Autopilot(model, params, ctrl.nmpc, paper, ctrl.observer_gain, ctrl.observer_bound)
    cfg = CompanionConfig(vehicle_address=("127.0.0.1", 9), state_dir=str(state_dir),
                          gcs=GcsConfig(peers=(), max_items=max_items))
    comp = Companion(cfg, ap, params.full_scale_array, missions={"paper": paper})
    comp.ready = True  # no vehicle here: the protocols alone (a client waits for a ready heartbeat)
    comp.start()
    return comp


def addr(comp) -> str:
    host, port = comp.gcs.ep.address
    return f"{host}:{port}"


def close(comp):
    comp.stop()
    for th in comp._threads:
        th.join(timeout=2)
    comp.gcs.close()
    comp.ep.close()


class Raw:
    """A bare pymavlink endpoint talking to the companion's GCS link (for the protocol's edge cases)."""

    def __init__(self, address, system_id=255, component_id=190):
        self.ep = Endpoint(peers=[address], system_id=system_id, component_id=component_id, learn_peers=False)
        self.enc = self.ep.encoder
        self.send(self.enc.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
        self.seen = []
        self.pending = []

    def send(self, msg):
        self.ep.send(msg)

    def wait(self, kind, timeout=3.0, pred=lambda m: True):
        """The next ``kind`` message satisfying ``pred`` (the ones after it in a batch are kept)."""
        end = time.monotonic() + timeout
        while True:
            while self.pending:
                m = self.pending.pop(0)
                self.seen.append(m)
                if m.get_type() == kind and pred(m):
                    return m
            if time.monotonic() >= end:
                return None
            self.pending.extend(rx.msg for rx in self.ep.poll(0.02))

    def texts(self):
        return [m.text for m in self.seen if m.get_type() == "STATUSTEXT"]

    def close(self):
        self.ep.close()


@pytest.fixture
def comp(tmp_path):
    c = make_companion(tmp_path / "state")
    yield c
    close(c)


def test_upload_download_clear_with_the_client(comp):
    items = mission_items()
    with GcsClient(listen=None, connect=addr(comp)) as gcs:
        assert gcs.connect(5.0) == (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
        gcs.upload(items)
        got = gcs.download()
        assert [(i.seq, i.command, i.frame) for i in got] == [(i.seq, i.command, i.frame) for i in items]
        for a, b in zip(got, items):
            assert a.x == pytest.approx(b.x, abs=1e-4) and a.y == pytest.approx(b.y, abs=1e-4)
            assert a.z == pytest.approx(b.z) and a.param1 == pytest.approx(b.param1)
        gcs.clear()
        assert gcs.download() == []
    assert comp.gcs.missions.counters.uploads_accepted == 2  # the upload, and the clear


def test_lost_item_is_requested_again(comp):
    raw = Raw(comp.gcs.ep.address)
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    items = mission_items()
    raw.send(raw.enc.mission_count_encode(*target, len(items), 0))
    first = raw.wait("MISSION_REQUEST_INT", pred=lambda m: m.seq == 0)
    assert first is not None
    t0 = time.monotonic()
    again = raw.wait("MISSION_REQUEST_INT", timeout=4.0, pred=lambda m: m.seq == 0)  # we "lost" item 0
    assert again is not None and time.monotonic() - t0 >= 1.0
    for it in items:
        if it.seq > 0:
            assert raw.wait("MISSION_REQUEST_INT", pred=lambda m, s=it.seq: m.seq == s) is not None
        raw.send(item_int_message(raw.ep, target, it, 0))
    ack = raw.wait("MISSION_ACK")
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED
    assert comp.gcs.missions.counters.items_re_requested >= 1
    assert len(comp.gcs.missions.items) == len(items)
    raw.close()


def test_out_of_order_item_is_refused_and_the_expected_one_requested(comp):
    raw = Raw(comp.gcs.ep.address)
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    items = mission_items()
    raw.send(raw.enc.mission_count_encode(*target, len(items), 0))
    assert raw.wait("MISSION_REQUEST_INT", pred=lambda m: m.seq == 0) is not None
    raw.send(item_int_message(raw.ep, target, items[2], 0))  # item 2 instead of 0
    ack = raw.wait("MISSION_ACK")
    assert ack is not None and ack.type == mav.MAV_MISSION_INVALID_SEQUENCE
    assert raw.wait("MISSION_REQUEST_INT", pred=lambda m: m.seq == 0) is not None
    raw.close()


@pytest.mark.parametrize("bad, result, words", [
    (item(1, command=21, x=1.0), mav.MAV_MISSION_UNSUPPORTED, "item 1"),           # NAV_LAND: not ours
    (item(1, x=1.0, z=float("nan")), None, "item 1"),                                 # NaN depth
    (item(1, x=1.0, p1=float("inf")), None, "item 1"),                                # infinite hold time
    (item(1, x=1.0, z=5000.0), None, "item 1"),                                       # beyond the depth range
    (item(1, x=1.0, frame=8), mav.MAV_MISSION_UNSUPPORTED_FRAME, "item 1"),          # MAV_FRAME_BODY_NED
    (item(1, LOITER, x=5.0, p1=1.0, p3=0.0), None, "item 1"),                         # radius 0
])
def test_an_item_it_cannot_fly_is_refused_with_a_reason_and_the_old_mission_kept(comp, bad, result, words):
    with GcsClient(listen=None, connect=addr(comp)) as gcs:
        gcs.connect(5.0)
        good = mission_items()
        gcs.upload(good)
        with pytest.raises(GcsError) as err:
            gcs.upload([item(0), bad, item(2, x=3.0, z=1.0)])
        assert "refused" in str(err.value)
        if result is not None:
            name = mav.enums["MAV_MISSION_RESULT"][result].name
            assert name in str(err.value)
        assert any(words in t and "refused" in t for t in gcs.texts)
        assert len(gcs.download()) == len(good)  # the mission in force is unchanged


def test_count_over_the_limit_is_refused_without_allocating(tmp_path):
    c = make_companion(tmp_path / "state", max_items=10)
    try:
        raw = Raw(c.gcs.ep.address)
        raw.send(raw.enc.mission_count_encode(c.gcs.ep.system_id, c.gcs.ep.component_id, 65535, 0))
        ack = raw.wait("MISSION_ACK")
        assert ack is not None and ack.type == mav.MAV_MISSION_NO_SPACE
        assert c.gcs.missions.upload is None
        assert raw.wait("MISSION_REQUEST_INT", timeout=0.5) is None
        raw.close()
    finally:
        close(c)


def test_mission_survives_a_restart(tmp_path):
    state = tmp_path / "state"
    c = make_companion(state)
    try:
        with GcsClient(listen=None, connect=addr(c)) as gcs:
            gcs.connect(5.0)
            gcs.upload(mission_items())
    finally:
        close(c)
    c2 = make_companion(state)
    try:
        assert [i.command for i in c2.gcs.missions.items] == [i.command for i in mission_items()]
    finally:
        close(c2)


def test_parameters_list_set_refuse_and_persist(tmp_path):
    state = tmp_path / "state"
    c = make_companion(state)
    try:
        raw = Raw(c.gcs.ep.address)
        target = (c.gcs.ep.system_id, c.gcs.ep.component_id)
        raw.send(raw.enc.param_request_list_encode(*target))
        names = set()
        end = time.monotonic() + 3
        while time.monotonic() < end and len(names) < len(c.table.order):
            m = raw.wait("PARAM_VALUE", timeout=0.5)
            if m is not None:
                names.add(m.param_id)
        assert names == set(c.table.order)
        raw.send(raw.enc.param_set_encode(*target, b"NMPC_HORIZON", 20.0, mav.MAV_PARAM_TYPE_INT32))
        v = raw.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NMPC_HORIZON")
        assert v is not None and v.param_value == 20.0
        raw.send(raw.enc.param_set_encode(*target, b"NMPC_HORIZON", 5000.0, mav.MAV_PARAM_TYPE_INT32))
        v = raw.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NMPC_HORIZON")
        assert v is not None and v.param_value == 20.0  # refused: the value in force answered back
        assert any("NMPC_HORIZON" in t and "outside" in t for t in raw.texts())  # and why
        raw.send(raw.enc.param_set_encode(*target, b"NMPC_TR_INIT", 9.0, mav.MAV_PARAM_TYPE_REAL32))
        v = raw.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NMPC_TR_INIT")
        assert v is not None and v.param_value == pytest.approx(c.table.specs["NMPC_TR_INIT"].default)
        raw.close()
    finally:
        close(c)
    c2 = make_companion(state)
    try:
        assert c2.table["NMPC_HORIZON"] == 20.0
        assert c2.ap.settings.horizon == 20  # in force after the restart
    finally:
        close(c2)


def test_commands_and_who_may_talk(comp):
    raw = Raw(comp.gcs.ep.address)
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0))  # AUTO
    ack = raw.wait("COMMAND_ACK", pred=lambda m: m.command == mav.MAV_CMD_DO_SET_MODE)
    assert ack is not None and ack.result == mav.MAV_RESULT_DENIED  # no mission yet
    raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_DO_SET_MODE, 0, 1, 16, 0, 0, 0, 0, 0))  # POSHOLD
    ack = raw.wait("COMMAND_ACK", pred=lambda m: m.command == mav.MAV_CMD_DO_SET_MODE)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    assert comp.requested_mode == 16  # entered by the control loop (none runs here, without a vehicle)
    hb = raw.wait("HEARTBEAT")
    assert hb is not None and hb.type == mav.MAV_TYPE_SUBMARINE and hb.custom_mode == comp.mode
    raw.send(raw.enc.command_long_encode(*target, 12345, 0, 0, 0, 0, 0, 0, 0, 0))
    ack = raw.wait("COMMAND_ACK", pred=lambda m: m.command == 12345)
    assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED
    stranger = Raw(comp.gcs.ep.address, system_id=42)
    before = comp.gcs.counters.ignored_sender
    stranger.send(stranger.enc.command_long_encode(*target, mav.MAV_CMD_DO_SET_MODE, 0, 1, 19, 0, 0, 0, 0, 0))
    stranger.send(stranger.enc.param_set_encode(*target, b"NMPC_HORIZON", 30.0, mav.MAV_PARAM_TYPE_INT32))
    assert stranger.wait("COMMAND_ACK", timeout=0.7) is None
    assert comp.gcs.counters.ignored_sender >= before + 2
    assert comp.requested_mode == 16 and comp.table["NMPC_HORIZON"] != 30.0
    raw.close()
    stranger.close()
    assert np.isfinite(comp.table["NMPC_Q_POS"])


def test_timesync_is_answered_as_the_autopilot(comp):
    """A ground station's TIMESYNC request gets our clock in tc1 and its ts1 back; an answer (tc1 != 0)
    and a stranger's request get nothing."""
    raw = Raw(comp.gcs.ep.address)
    raw.send(raw.enc.timesync_encode(0, 123_456_789))
    ans = raw.wait("TIMESYNC", pred=lambda m: m.ts1 == 123_456_789)
    assert ans is not None and ans.tc1 > 0
    raw.send(raw.enc.timesync_encode(5, 987_654_321))  # an answer, not a request
    assert raw.wait("TIMESYNC", timeout=0.5, pred=lambda m: m.ts1 == 987_654_321) is None
    stranger = Raw(comp.gcs.ep.address, system_id=42)
    stranger.send(stranger.enc.timesync_encode(0, 555))
    assert stranger.wait("TIMESYNC", timeout=0.5) is None
    assert comp.gcs.counters.timesync == 1
    raw.close()
    stranger.close()
