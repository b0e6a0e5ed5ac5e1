"""Beside an autopilot (issue 17), the pure parts: the supervisor's releases, the pilot's sticks,
ArduSub's rules as its parameters say them, and the profile a vehicle's heartbeat picks."""

from __future__ import annotations

import math

import pytest

from companion.app.handover import AutopilotRules, pilot_moved
from companion.app.profile import profile_for
from companion.app.supervisor import (
    AutopilotLeft,
    Disarmed,
    NoState,
    PilotInput,
    Release,
    Solved,
    StateBack,
    Supervisor,
)
from companion.link.mavlink import mav


def releases(actions):
    return [a for a in actions if isinstance(a, Release)]


@pytest.mark.parametrize("event", [NoState("no state for 1 s"), PilotInput("255/190", "x 600"),
                                   AutopilotLeft("ArduSub left MANUAL for ALT_HOLD"), Disarmed("itself")])
def test_beside_every_reason_to_stop_releases(event):
    beside = Supervisor(beside=True)
    got = releases(beside.step(event))
    assert len(got) == 1 and got[0].reason
    # where the companion is the autopilot, none of them releases (neutral thrust instead)
    assert releases(Supervisor().step(event)) == []


def test_beside_failsafe_is_said_even_when_idle_and_does_not_resume_flying():
    sup = Supervisor(beside=True)
    (rel,) = releases(sup.step(NoState("no state for 1 s")))
    assert rel.always
    back = sup.step(StateBack())
    assert sup.failsafe is None and any("engage" in getattr(a, "text", "") for a in back)


def test_beside_safe_mode_releases_once_and_engaging_again_starts_afresh():
    sup = Supervisor(beside=True)
    actions = []
    for _ in range(sup.safe_after):
        actions += sup.step(Solved(False, "daqp", ()))
    assert len(releases(actions)) == 1
    assert sup.safe_mode is None and sup.bad_ticks == 0


def test_beside_a_start_run_ends_when_the_autopilot_leaves():
    sup = Supervisor(beside=True, start_run=True)
    kinds = [type(a).__name__ for a in sup.step(AutopilotLeft("ArduSub left MANUAL"))]
    assert kinds == ["Release", "EndRun"]


def _manual(x=0, y=0, z=500, r=0):
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    return enc.manual_control_encode(1, x, y, z, r, 0)


def _rc(**ch):
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    chans = [65535] * 18
    for name, v in ch.items():
        chans[int(name[2:]) - 1] = v
    return enc.rc_channels_override_encode(1, 1, *chans)


def test_pilot_sticks():
    assert pilot_moved(_manual()) is None  # QGroundControl's neutral stream
    assert pilot_moved(_manual(x=90, z=580)) is None  # within the deadband
    assert pilot_moved(_manual(x=400)) == "x 400"
    assert pilot_moved(_manual(z=100)) == "z 100"
    assert pilot_moved(_rc(ch5=1500, ch3=1520)) is None
    assert pilot_moved(_rc(ch5=0, ch6=65535)) is None  # released / ignored channels are no input
    assert pilot_moved(_rc(ch4=1700)) == "ch4 1700"


def test_rules_from_parameters():
    r = AutopilotRules.from_params({"MAV_GCS_SYSID": 200.0, "JS_GAIN_DEFAULT": 0.5, "RC_OVERRIDE_TIME": 3.0,
                                    "FS_PILOT_INPUT": 2.0, "FS_PILOT_TIMEOUT": 3.0})
    assert r.thrust_sysid() == 200 and r.js_gain == 0.5
    assert r.refusal("rc_override", 0.5) is None
    assert "disarms after 3 s" in r.describe()
    old = AutopilotRules.from_params({"SYSID_MYGCS": 254.0})  # before ArduPilot 4.6
    assert old.thrust_sysid() == 254
    assert AutopilotRules.from_params({}).thrust_sysid() == 255  # not read: ArduSub's default
    assert AutopilotRules.from_params({"MAV_GCS_SYSID": math.nan}).gcs_sysid is None
    assert "RC_OVERRIDE_TIME is 0" in AutopilotRules(rc_override_time=0.0).refusal("rc_override", 0.5)
    assert "lapses" in AutopilotRules(rc_override_time=0.4).refusal("rc_override", 0.5)
    assert AutopilotRules(rc_override_time=-1.0).refusal("rc_override", 0.5) is None  # never times out
    assert "does not reach" in AutopilotRules().refusal("can_array", 0.5)


def test_profile_from_heartbeat():
    assert profile_for(mav.MAV_AUTOPILOT_ARDUPILOTMEGA) == "onboard"
    assert profile_for(mav.MAV_AUTOPILOT_INVALID) == "autopilot"


def test_beside_an_autopilot_a_broadcast_parameter_request_for_its_names_is_left_to_it():
    from companion.link.mavlink import Endpoint, Received
    from companion.link.params import ParamServer, ParamSpec, ParamTable

    ep = Endpoint(("127.0.0.1", 0), [], 1, 191, learn_peers=False)
    sent, said = [], []
    ep.send = lambda msg, to=None: sent.append(msg)
    server = ParamServer(ParamTable([ParamSpec("MIS_SPEED", 0.5, 0.05, 2.0, False, "speed")]), ep,
                         lambda text, sev: said.append(text))
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)

    def rx(msg):
        return Received(enc.decode(bytearray(msg.pack(enc))), ("127.0.0.1", 1), 0.0, b"")

    for ours in (True, False):
        server.broadcast_is_ours = ours
        sent.clear(), said.clear()
        server.handle(rx(enc.param_request_read_encode(1, 0, b"JS_GAIN_DEFAULT", -1)))
        server.handle(rx(enc.param_set_encode(1, 0, b"JS_GAIN_DEFAULT", 0.7, mav.MAV_PARAM_TYPE_REAL32)))
        assert bool(said) == ours  # the autopilot profile says "unknown parameter"; beside one, silence
        server.handle(rx(enc.param_request_read_encode(1, 0, b"MIS_SPEED", -1)))
        assert [m.get_type() for m in sent] == ["PARAM_VALUE"]  # ours is answered either way
    ep.close()
