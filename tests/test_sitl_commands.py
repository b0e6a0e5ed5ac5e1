"""The SITL's arming and mode commands, as ArduSub takes them (issue 15; measured against ArduSub's own
SITL, V4.7.0-dev 90700977, with pymavlink):

- ARM_DISARM: param1 within float32 epsilon of 1 arms, within epsilon of 0 disarms (ArduPilot's
  is_equal / is_zero), anything else is MAV_RESULT_UNSUPPORTED and changes nothing; arming an armed
  vehicle or disarming a disarmed one is ACCEPTED without a STATUSTEXT. param2 (force) changes nothing
  in ArduSub's answers or in the SITL's.
- DO_SET_MODE / SET_MODE: without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, DENIED; a number ArduSub has no
  mode for, "No such mode N" (ArduSub: FAILED; the SITL: DENIED, as tests/test_sitl.py holds it);
  never taken as another mode.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.link.mavlink import mav
from tests.sitl_helpers import Client, sitl_thread

ARM = mav.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mav.MAV_CMD_DO_SET_MODE
BELOW_1 = float(np.nextafter(np.float32(1.0), np.float32(0.0)))  # 0.99999994: is_equal(.., 1) in ArduPilot
ABOVE_1 = float(np.nextafter(np.float32(1.0), np.float32(2.0)))  # 1.00000012: not
#: param1 values that neither arm nor disarm (ArduSub: UNSUPPORTED for each, armed and disarmed).
NEITHER = (0.3, 0.5, 0.999, 2.0, -1.0, ABOVE_1, 1.2e-7)


@pytest.fixture(scope="module")
def sitl():
    with sitl_thread(speedup=1.0) as v:
        c = Client(v.ep.address)
        try:
            assert c.wait("HEARTBEAT") is not None
            yield v, c
        finally:
            c.close()


def command_int(c: Client, command: int, *params: float):
    p = list(params) + [0.0] * (4 - len(params))
    c.send(c.ep.encoder.command_int_encode(1, 1, 0, command, 0, 0, *p[:4], 0, 0, 0.0))
    return c.wait("COMMAND_ACK", 3.0, lambda m: m.command == command)


def texts_after(c: Client, send, wait_s: float = 0.3) -> tuple[object, list[str]]:
    """What ``send()`` returned and the STATUSTEXTs that came with it."""
    c.inbox.clear()
    ack = send()
    c.wait("NO_SUCH_MESSAGE", wait_s)
    return ack, [m.text for m in c.inbox if m.get_type() == "STATUSTEXT"]


def set_armed(v, c: Client, armed: bool) -> None:
    assert c.command(ARM, 1.0 if armed else 0.0).result == mav.MAV_RESULT_ACCEPTED
    assert v.armed is armed


@pytest.mark.parametrize("armed", [False, True])
@pytest.mark.parametrize("as_int", [False, True])
def test_arm_disarm_takes_only_1_and_0(sitl, armed, as_int):
    v, c = sitl
    set_armed(v, c, armed)
    for value in NEITHER:
        ack = command_int(c, ARM, value) if as_int else c.command(ARM, value)
        assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED, value
        assert v.armed is armed, value
    set_armed(v, c, False)


def test_arm_disarm_with_ardupilots_float_tolerance(sitl):
    v, c = sitl
    set_armed(v, c, False)
    assert c.command(ARM, BELOW_1).result == mav.MAV_RESULT_ACCEPTED and v.armed  # ArduSub arms on it too
    assert c.command(ARM, ABOVE_1).result == mav.MAV_RESULT_UNSUPPORTED and v.armed
    for tiny in (1e-30, 1e-8, 1.1e-7, -0.0):  # is_zero: |param1| < FLT_EPSILON (ArduSub disarmed on each)
        assert c.command(ARM, tiny).result == mav.MAV_RESULT_ACCEPTED and not v.armed, tiny
        set_armed(v, c, True)
    set_armed(v, c, False)


def test_arming_again_is_accepted_without_a_word(sitl):
    v, c = sitl
    set_armed(v, c, False)
    ack, texts = texts_after(c, lambda: c.command(ARM, 0.0))
    assert ack.result == mav.MAV_RESULT_ACCEPTED and texts == []
    ack, texts = texts_after(c, lambda: c.command(ARM, 1.0))
    assert ack.result == mav.MAV_RESULT_ACCEPTED and texts == ["Arming motors"]
    ack, texts = texts_after(c, lambda: c.command(ARM, 1.0))
    assert ack.result == mav.MAV_RESULT_ACCEPTED and texts == [] and v.armed
    ack, texts = texts_after(c, lambda: c.command(ARM, 0.0))
    assert ack.result == mav.MAV_RESULT_ACCEPTED and texts == ["Disarming motors"] and not v.armed


def test_force_values_arm_and_disarm_as_plain_ones(sitl):
    v, c = sitl
    for force in (2989.0, 21196.0, 12345.0):  # ArduSub: ACCEPTED with each (no checks fail in the SITL)
        assert c.command(ARM, 1.0, force).result == mav.MAV_RESULT_ACCEPTED and v.armed
        assert c.command(ARM, 0.0, force).result == mav.MAV_RESULT_ACCEPTED and not v.armed
    assert c.command(ARM, 0.5, 21196.0).result == mav.MAV_RESULT_UNSUPPORTED and not v.armed


def test_odd_arm_value_while_flying_leaves_the_thrust_on(sitl):
    """The issue's case: ARM_DISARM 0.3 from the ground station mid-mission disarmed the vehicle."""
    v, c = sitl
    set_armed(v, c, True)
    n = np.array([0.5, 0.0, 0.0, 0.0])
    c.override(n)
    c.wait("NO_SUCH_MESSAGE", 0.2)
    assert np.allclose(v.demand, n, atol=0.01)
    assert c.command(ARM, 0.3).result == mav.MAV_RESULT_UNSUPPORTED
    assert v.armed and np.allclose(v._demand_now(), n, atol=0.01)
    set_armed(v, c, False)


@pytest.mark.parametrize("as_int", [False, True])
def test_set_mode_without_the_custom_flag_or_with_no_such_mode_is_refused(sitl, as_int):
    v, c = sitl
    send = (lambda *p: command_int(c, SET_MODE, *p)) if as_int else (lambda *p: c.command(SET_MODE, *p))
    assert send(1.0, 19.0).result == mav.MAV_RESULT_ACCEPTED and v.mode == 19
    # (ArduSub also takes base mode 128 with custom 0 / 1 as its safety switch; the SITL has none: DENIED.)
    for base, custom in ((0.0, 19.0), (0.0, 4.0), (0.9, 19.0)):
        ack, texts = texts_after(c, lambda b=base, m=custom: send(b, m))
        assert ack.result == mav.MAV_RESULT_DENIED and v.mode == 19 and texts == [], (base, custom)
    # 275: ArduSub truncates it to a byte, 19, and is in MANUAL; the SITL takes no number as another mode.
    for custom, said in ((77.0, 77), (5.0, 5), (18.999, 18), (275.0, 275), (-1.0, -1)):
        ack, texts = texts_after(c, lambda m=custom: send(1.0, m))
        assert ack.result == mav.MAV_RESULT_DENIED and v.mode == 19, custom
        assert texts == [f"No such mode {said}"], (custom, texts)
    # PX4's AUTO.MISSION (129, 4, 4) is ArduSub's GUIDED (ArduSub takes it so): not simulated here.
    ack = send(129.0, 4.0, 4.0)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED and v.mode == 19
    assert send(1.5, 19.5).result == mav.MAV_RESULT_ACCEPTED and v.mode == 19  # truncated, as ArduSub does


def test_set_mode_message_is_read_the_same_way(sitl):
    v, c = sitl
    for base, custom, result, text in ((0, 19, mav.MAV_RESULT_DENIED, []),
                                       (1, 77, mav.MAV_RESULT_DENIED, ["No such mode 77"]),
                                       (1, 19, mav.MAV_RESULT_ACCEPTED, [])):
        c.inbox.clear()
        c.send(c.ep.encoder.set_mode_encode(1, base, custom))
        ack = c.wait("COMMAND_ACK", 3.0, lambda m: m.command == mav.MAVLINK_MSG_ID_SET_MODE)
        c.wait("NO_SUCH_MESSAGE", 0.3)
        assert ack.result == result and v.mode == 19
        assert [m.text for m in c.inbox if m.get_type() == "STATUSTEXT"] == text
