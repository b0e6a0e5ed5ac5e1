"""The SITL's MAVLink face on real loopback sockets: heartbeat, arming and modes, streams, thrust in,
override expiry, parameters and fault injection, lockstep."""

from __future__ import annotations

import time

import numpy as np
import pytest

from companion.link import mavlink
from companion.link.mavlink import mav
from tests.sitl_helpers import Client, sitl_thread


def test_heartbeat_arming_and_modes():
    with sitl_thread(speedup=1.0) as v:
        c = Client(v.ep.address)
        try:
            hb = c.wait("HEARTBEAT")
            # a vehicle without an autopilot (the companion's "auto" profile makes itself the autopilot)
            assert hb.type == mav.MAV_TYPE_SUBMARINE and hb.autopilot == mav.MAV_AUTOPILOT_INVALID
            assert hb.custom_mode == 19 and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            ack = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == mav.MAV_RESULT_ACCEPTED and v.armed
            c.send(c.ep.encoder.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0))
            hb = c.wait("HEARTBEAT", pred=lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            assert hb is not None
            ack = c.command(mav.MAV_CMD_DO_SET_MODE, 1, 2)  # ALT_HOLD is not simulated
            assert ack.result == mav.MAV_RESULT_UNSUPPORTED and v.mode == 19
            ack = c.command(mav.MAV_CMD_DO_SET_MODE, 1, 77)
            assert ack.result == mav.MAV_RESULT_DENIED
            c.send(c.ep.encoder.set_mode_encode(1, 1, 19))
            ack = c.wait("COMMAND_ACK", pred=lambda m: m.command == mav.MAVLINK_MSG_ID_SET_MODE)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            ack = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            assert ack.result == mav.MAV_RESULT_ACCEPTED and not v.armed
            assert c.command(31999).result == mav.MAV_RESULT_UNSUPPORTED
        finally:
            c.close()


def test_message_interval_and_state_fields():
    with sitl_thread(speedup=4.0, initial=np.array([1.0, 2.0, 3.0, 0.5, 0, 0, 0, 0])) as v:
        c = Client(v.ep.address)
        try:
            ack = c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, 50_000)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            first = c.wait("ODOMETRY")
            assert c.wait("ODOMETRY", 3.0, lambda m: m.time_usec >= first.time_usec + 5 * 50_000) is not None
            times = sorted({m.time_usec for m in c.inbox
                            if m.get_type() == "ODOMETRY" and m.time_usec >= first.time_usec})
            assert set(np.diff(times)) == {50_000}  # on the vehicle's clock, at the interval asked
            assert (first.frame_id, first.child_frame_id) == (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD)
            assert first.x == pytest.approx(1.0) and first.z == pytest.approx(3.0, abs=1e-3)
            yaw = 2 * np.arctan2(first.q[3], first.q[0])
            assert yaw == pytest.approx(0.5, abs=1e-6)
            att = c.wait("ATTITUDE")
            assert att.yaw == pytest.approx(0.5, abs=1e-6)
            ack = c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, -1)
            assert ack.result == mav.MAV_RESULT_ACCEPTED and v.interval_us["ODOMETRY"] == 0
            assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1000).result == mav.MAV_RESULT_DENIED
        finally:
            c.close()


def test_override_needs_arming_gcs_id_and_expires():
    with sitl_thread(speedup=10.0) as v:
        c = Client(v.ep.address)
        intruder = Client(v.ep.address, system_id=42)
        try:
            c.wait("HEARTBEAT")
            c.override(np.array([0.5, 0, 0, 0]))
            time.sleep(0.1)
            assert v.commands == 1 and np.all(v.demand == 0)  # disarmed: not taken
            assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            intruder.override(np.array([0.9, 0, 0, 0]))
            time.sleep(0.1)
            assert v.rx_ignored >= 1 and np.all(v.demand == 0)  # not a ground-control system id
            c.override(np.array([0.5, 0, 0, 0]))
            out = c.wait("SERVO_OUTPUT_RAW", pred=lambda m: m.servo1_raw == 1700)
            assert out is not None
            t_cmd = v.demand_t_us * 1e-6  # when the vehicle took it (reading v.t here lags under load)
            # No refresh: after RC_OVERRIDE_TIME (3 s of vehicle time) the demand lapses to neutral.
            out = c.wait("SERVO_OUTPUT_RAW", timeout=3.0, pred=lambda m: m.servo1_raw == 1500)
            assert out is not None
            lapse = out.time_usec * 1e-6 - t_cmd
            assert 2.9 <= lapse <= 3.6
        finally:
            c.close(), intruder.close()


def test_fault_injection_by_parameter_is_reported_by_esc_info():
    with sitl_thread(speedup=4.0) as v:
        c = Client(v.ep.address)
        try:
            c.wait("HEARTBEAT")
            c.send(c.ep.encoder.param_request_list_encode(1, 1))
            last = c.wait("PARAM_VALUE", 3.0, lambda m: m.param_index == m.param_count - 1)
            assert last is not None
            names = {mavlink.param_id(m) for m in c.inbox if m.get_type() == "PARAM_VALUE"}
            assert len(names) == last.param_count
            assert {"SIM_SPEEDUP", "MAV_GCS_SYSID", "RC_OVERRIDE_TIME", "SIM_THR_Y_FAIL"} <= names
            pv = c.param_set("SIM_THR_Y_FAIL", 1)
            assert pv.param_value == 1.0
            esc = c.wait("ESC_INFO", pred=lambda m: m.failure_flags[1] != 0)
            assert esc.failure_flags == [0, mavlink.ESC_FAILURE_GENERIC, 0, 0] and esc.info == 0b1101
            assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            c.override(np.array([0.0, 1.0, 0.0, 0.0]))
            time.sleep(0.5)
            assert v._applied[1] == 0.0  # noqa: SLF001 - the failed thruster gives nothing
            pv = c.param_set("SIM_THR_Y_FAIL", 9)  # out of range: refused, value unchanged
            assert pv.param_value == 1.0
            assert c.wait("STATUSTEXT", pred=lambda m: "refused" in m.text, past=True) is not None
            assert c.param_set("SIM_THR_Y_FAIL", 0).param_value == 0.0
            assert c.wait("ESC_INFO", pred=lambda m: m.failure_flags[1] == 0) is not None
        finally:
            c.close()


def test_lockstep_advances_only_on_commands_and_is_deterministic():
    def run_once():
        with sitl_thread(scenario="disturbed", lockstep=True) as v:
            c = Client(v.ep.address)
            try:
                c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, 125_000)
                c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                time.sleep(0.3)
                assert v.t == 0.0  # no command yet: the clock stands still
                xs = []
                for k in range(24):
                    c.override(np.array([0.3, 0.2, 0.1, 0.05 * (k % 3)]))
                    m = c.wait("ODOMETRY", pred=lambda m, k=k: m.time_usec == (k + 1) * 125_000)
                    assert m is not None
                    xs.append((m.x, m.y, m.z, m.vx, m.vy))
                assert v.t == pytest.approx(3.0)
                return np.array(xs)
            finally:
                c.close()

    a, b = run_once(), run_once()
    assert np.array_equal(a, b)
    assert a[-1, 0] > 0.1  # it moved
