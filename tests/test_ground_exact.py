"""Issue 15: the ground-station link takes every message as ArduPilot takes it.

Commands read to their meaning (ARM_DISARM 1 / 0 exactly, modes only as ArduSub's custom modes), an
ArduPilot identity (MAVSDK derives its mode encoding, C-cast parameters and item-0-is-home from it),
parameters never coerced, NaN mission items kept bit for bit, a stranger told why it is ignored. Pure
rules as a table; the rest on real loopback sockets against the companion's GCS link.
"""

from __future__ import annotations

import math
import struct

import pytest

from companion.app.ground import MODE_NAMES
from companion.core.plan import MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_FRAME_LOCAL_NED, MissionItem, Origin
from companion.link import commands as C
from companion.link.mavlink import mav
from companion.link.missions import item_from_json, item_int_message, item_to_json
from companion.link.params import ParamSpec, ParamTable
from tests.test_gcs import Raw, close, make_companion

NAN = math.nan


@pytest.mark.parametrize("cmd, params, expect", [
    # ARM_DISARM: 1 arms, 0 disarms (21196 / 2989 force), anything else DENIED
    (C.ARM_DISARM, [1, 0], C.Command("arm")),
    (C.ARM_DISARM, [1, NAN], C.Command("arm")),
    (C.ARM_DISARM, [1, 2989], C.Command("arm", force=True)),
    (C.ARM_DISARM, [0, 0], C.Command("disarm")),
    (C.ARM_DISARM, [0, 21196], C.Command("disarm", force=True)),
    (C.ARM_DISARM, [0.3, 0], C.DENIED),
    (C.ARM_DISARM, [0.9999, 0], C.DENIED),
    (C.ARM_DISARM, [2, 0], C.DENIED),
    (C.ARM_DISARM, [-1, 0], C.DENIED),
    (C.ARM_DISARM, [NAN, 0], C.DENIED),
    (C.ARM_DISARM, [0, 21195], C.DENIED),
    (C.ARM_DISARM, [1, 21196], C.DENIED),  # the disarm force value does not force an arming
    # DO_SET_MODE: custom modes only, ArduSub's numbers
    (C.DO_SET_MODE, [1, 3], C.Command("mode", 3)),
    (C.DO_SET_MODE, [1 | 128, 19, NAN], C.Command("mode", 19)),  # other base bits are ignored, as ArduPilot
    (C.DO_SET_MODE, [0, 3], C.DENIED),  # no CUSTOM_MODE_ENABLED
    (C.DO_SET_MODE, [129, 4, 4], C.DENIED),  # PX4's AUTO.MISSION (main 4, sub 4): not GUIDED
    (C.DO_SET_MODE, [1, 3.5], C.DENIED),
    (C.DO_SET_MODE, [1, NAN], C.DENIED),
    (C.DO_SET_MODE, [1.5, 3], C.DENIED),
    (C.DO_SET_MODE, [1, 5], C.FAILED),  # a mode ArduSub's numbering does not give the companion
    (C.DO_SET_MODE, [1, 0], C.FAILED),
    # MISSION_START: first item (0 or NaN: the first after home), last item only "all"
    (C.MISSION_START, [0, 0], C.Command("mission_start", 1)),
    (C.MISSION_START, [NAN, NAN], C.Command("mission_start", 1)),
    (C.MISSION_START, [3, 0], C.Command("mission_start", 3)),
    (C.MISSION_START, [2.5, 0], C.DENIED),
    (C.MISSION_START, [-1, 0], C.DENIED),
    (C.MISSION_START, [1, 4], C.DENIED),
    # DO_SET_MISSION_CURRENT
    (C.DO_SET_MISSION_CURRENT, [2, 0], C.Command("set_current", 2)),
    (C.DO_SET_MISSION_CURRENT, [2, 1], C.Command("set_current", 2, reset=True)),
    (C.DO_SET_MISSION_CURRENT, [-1, 1], C.Command("set_current", -1, reset=True)),
    (C.DO_SET_MISSION_CURRENT, [-1, 0], C.DENIED),
    (C.DO_SET_MISSION_CURRENT, [1.5, 0], C.DENIED),
    (C.DO_SET_MISSION_CURRENT, [1, 0.5], C.DENIED),
    (C.DO_SET_MISSION_CURRENT, [NAN, 0], C.DENIED),
    # REQUEST_MESSAGE / REQUEST_AUTOPILOT_CAPABILITIES
    (C.REQUEST_MESSAGE, [148], C.Command("request_message", 148)),
    (C.REQUEST_MESSAGE, [148.5], C.DENIED),
    (C.REQUEST_MESSAGE, [-1], C.DENIED),
    (C.REQUEST_AUTOPILOT_CAPABILITIES, [1], C.Command("capabilities")),
    (C.REQUEST_AUTOPILOT_CAPABILITIES, [0.5], C.DENIED),
    (11, [1, 2], C.UNSUPPORTED),
])
def test_each_command_read_to_its_meaning(cmd, params, expect):
    got = C.parse_command(cmd, params, MODE_NAMES)
    if isinstance(expect, C.Command):
        assert got == expect
    else:
        assert isinstance(got, C.Refusal) and got.result == expect
        assert got.text or expect == C.UNSUPPORTED  # every refusal of a known command says why


def test_nan_mission_items_survive_the_state_file_bit_for_bit():
    quiet_payload = struct.unpack("<f", bytes.fromhex("0100c07f"))[0]
    it = MissionItem(3, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0.0, 0.0, NAN, quiet_payload,
                     43.09, 5.92, -3.0)
    back = item_from_json(item_to_json(it))
    for f in ("param1", "param2", "param3", "param4", "x", "y", "z"):
        assert struct.pack("<f", getattr(back, f)) == struct.pack("<f", getattr(it, f)), f
    with pytest.raises(ValueError):
        item_from_json({**item_to_json(it), "extra": 1})
    with pytest.raises(ValueError):
        item_from_json({**item_to_json(it), "param4": {"f32": "7fc0"}})


def test_an_integer_parameter_refuses_a_value_that_is_not_integral():
    table = ParamTable([ParamSpec("NMPC_FORM", 0, 0, 1, integer=True)])
    assert "not an integer" in table.set("NMPC_FORM", 1.401298464324817e-45)  # a bytewise-encoded 1
    assert table["NMPC_FORM"] == 0
    assert "not an integer" in table.set("NMPC_FORM", 0.6)
    assert table.set("NMPC_FORM", 1.0) is None and table["NMPC_FORM"] == 1


@pytest.fixture
def comp(tmp_path):
    c = make_companion(tmp_path / "state")
    yield c
    close(c)


def _told(raw, words, timeout=3.0):
    """Whether STATUSTEXT (chunks joined) containing ``words`` arrives within ``timeout``."""
    raw.wait("STATUSTEXT", timeout, pred=lambda m: False)  # collect for the whole time
    return words in "".join(raw.texts())


def _ack(raw, command, timeout=3.0):
    ack = raw.wait("COMMAND_ACK", timeout, pred=lambda m: m.command == command)
    assert ack is not None, f"no COMMAND_ACK for {command}"
    return ack.result


def test_identity_is_an_ardupilot_sub_with_c_cast_parameters(comp):
    raw = Raw(comp.gcs.ep.address)
    try:
        hb = raw.wait("HEARTBEAT", 3.0, pred=lambda m: m.get_srcComponent() == 1)
        assert hb is not None
        assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.custom_mode == 19 and hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
        raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                             mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        version = raw.wait("AUTOPILOT_VERSION")
        assert version is not None and version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        # An INT32 parameter's value is C-cast: 10 travels as 10.0, typed INT32.
        raw.send(raw.enc.param_request_read_encode(*target, b"NMPC_HORIZON", -1))
        pv = raw.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NMPC_HORIZON")
        assert pv.param_type == mav.MAV_PARAM_TYPE_INT32 and pv.param_value == comp.table["NMPC_HORIZON"]
        # The bits of int32 1 (a bytewise client) are refused with the old value echoed, not taken as 0.
        before = comp.table["NMPC_FORM"]
        bits_of_one = struct.unpack("<f", struct.pack("<i", 1))[0]
        raw.send(raw.enc.param_set_encode(*target, b"NMPC_FORM", bits_of_one, mav.MAV_PARAM_TYPE_INT32))
        pv = raw.wait("PARAM_VALUE", pred=lambda m: m.param_id == "NMPC_FORM")
        assert pv.param_value == before and comp.table["NMPC_FORM"] == before
        assert _told(raw, "not an integer", 1.0)
    finally:
        raw.close()


def test_modes_only_as_ardusub_custom_modes(comp):
    raw = Raw(comp.gcs.ep.address)
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    try:
        # MAVSDK's PX4 encoding of AUTO.MISSION (base 129, main 4, sub 4): refused, still MANUAL.
        raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_DO_SET_MODE, 0, 129, 4, 4, 0, 0, 0, 0))
        assert _ack(raw, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_DENIED
        raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0))
        assert _ack(raw, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_FAILED
        assert _told(raw, "No such mode 5", 1.0)
        # SET_MODE without the custom flag: refused as DO_SET_MODE would be.
        raw.send(raw.enc.set_mode_encode(target[0], 0, 16))
        assert _ack(raw, mav.MAVLINK_MSG_ID_SET_MODE) == mav.MAV_RESULT_DENIED
        assert comp.requested_mode == 19  # (no vehicle here: the loop that enters a mode does not run)
        raw.send(raw.enc.set_mode_encode(target[0], 1, 16))
        assert _ack(raw, mav.MAVLINK_MSG_ID_SET_MODE) == mav.MAV_RESULT_ACCEPTED
        assert comp.requested_mode == 16
        # ARM_DISARM 0.3 is no disarm (nor an arm): DENIED, and the vehicle link sees nothing.
        raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.3, 0, 0, 0, 0, 0, 0))
        assert _ack(raw, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_DENIED
        assert _told(raw, "1 arms, 0 disarms", 1.0)
    finally:
        raw.close()


def test_a_stranger_is_told_once_and_counted(comp):
    stranger = Raw(comp.gcs.ep.address, system_id=200, component_id=190)
    try:
        for _ in range(5):
            stranger.send(stranger.enc.param_request_list_encode(comp.gcs.ep.system_id, 1))
        assert _told(stranger, "system 200/190 ignored", 1.5)
        text = "".join(stranger.texts())
        assert "allowed_system_ids" in text and "255" in text
        assert not [m for m in stranger.seen if m.get_type() == "PARAM_VALUE"]  # nothing else is answered
        for _ in range(5):
            stranger.send(stranger.enc.param_request_list_encode(comp.gcs.ep.system_id, 1))
        assert stranger.wait("STATUSTEXT", 0.5, pred=lambda m: "200/190" in m.text) is None  # once a minute
        assert comp.gcs.counters.strangers_told == 1 and comp.gcs.counters.ignored_sender >= 5
    finally:
        stranger.close()
    mavsdk_default = Raw(comp.gcs.ep.address, system_id=245, component_id=190)  # allowed by default
    try:
        mavsdk_default.send(mavsdk_default.enc.param_request_read_encode(comp.gcs.ep.system_id, 1,
                                                                         b"NMPC_HORIZON", -1))
        assert mavsdk_default.wait("PARAM_VALUE", 3.0) is not None
    finally:
        mavsdk_default.close()


def test_nan_mission_upload_is_accepted_saved_and_downloaded_bit_for_bit(tmp_path):
    """QGroundControl's NaN yaw in every waypoint, NaN in DO_CHANGE_SPEED's unused fields: accepted,
    saved, and after a restart downloaded back with the same float32 bits."""
    state = tmp_path / "state"
    comp = make_companion(state)
    comp.origin = Origin(43.09, 5.92, 0.0)
    items = [MissionItem(0, 0, 16, 1, 1, 0, 0, 0, NAN, 43.09, 5.92, 0.0),
             MissionItem(1, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0, 0, 0, NAN, 43.09005, 5.92, -2.0),
             MissionItem(2, 2, 178, 0, 1, 1, 0.3, NAN, NAN, 0, 0, NAN),
             MissionItem(3, MAV_FRAME_LOCAL_NED, 16, 0, 1, 2, 0, 0, NAN, 10.0, 5.0, 3.0)]
    raw = Raw(comp.gcs.ep.address)
    target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
    try:
        raw.send(raw.enc.mission_count_encode(*target, len(items), 0))
        for it in items:
            assert raw.wait("MISSION_REQUEST_INT", pred=lambda m, s=it.seq: m.seq == s) is not None
            raw.send(item_int_message(raw.ep, target, it, it.current))
        ack = raw.wait("MISSION_ACK")
        assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED, raw.texts()
    finally:
        raw.close()
    close(comp)
    comp = make_companion(state)  # a restart: the mission comes from the state file
    raw = Raw(comp.gcs.ep.address)
    try:
        raw.send(raw.enc.mission_request_list_encode(*target, 0))
        count = raw.wait("MISSION_COUNT")
        assert count is not None and count.count == len(items)
        for it in items:
            raw.send(raw.enc.mission_request_int_encode(*target, it.seq, 0))
            got = raw.wait("MISSION_ITEM_INT", pred=lambda m, s=it.seq: m.seq == s)
            sent = item_int_message(raw.ep, target, it, 0)
            for f in ("param1", "param2", "param3", "param4", "z"):
                assert struct.pack("<f", getattr(got, f)) == struct.pack("<f", getattr(sent, f)), (it.seq, f)
            assert (got.x, got.y, got.command, got.frame) == (sent.x, sent.y, sent.command, sent.frame)
    finally:
        raw.close()
        close(comp)
