"""GUIDED mode over the ground-station link, against the SITL in real time: a position setpoint is
reached through a virtual reference, a position+velocity stream is tracked and held when it goes
stale, setpoints outside the envelope or outside GUIDED are refused with a STATUSTEXT, and the
vehicle's telemetry reaches the ground station through the companion."""

from __future__ import annotations

import threading
import time

import numpy as np

from companion.app.config import GcsConfig
from companion.app.ground import ACC_IGNORE, MODE_GUIDED, VEL_IGNORE, YAW_IGNORE, YAW_RATE_IGNORE
from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.link.mavlink import mav
from companion.runtime import Companion, CompanionConfig
from companion.sim import load_dt_model
from tests.sitl_helpers import sitl_thread
from tests.test_gcs import Raw

POS_ONLY = VEL_IGNORE | ACC_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE
POS_VEL = ACC_IGNORE | YAW_IGNORE | YAW_RATE_IGNORE


def test_guided_setpoints_stream_stale_and_refusals(tmp_path):
    params = load_vehicle()
    with sitl_thread("nominal", speedup=1.0, initial=np.array([0, 0, 2.0, 0, 0, 0, 0, 0])) as v:
        ctrl = load_controller("nn2")
        ap = Autopilot(load_dt_model("nn2", params), params, ctrl.nmpc, load_mission("paper"), ctrl.observer_gain,
                       ctrl.observer_bound)
        cfg = CompanionConfig(vehicle_address=v.ep.address, state_dir=str(tmp_path / "state"),
                              gcs=GcsConfig(peers=()))
        comp = Companion(cfg, ap, params.full_scale_array)
        th = threading.Thread(target=lambda: comp.run(start=False, max_wall_s=60), daemon=True)
        th.start()
        raw = Raw(comp.gcs.ep.address)
        target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
        enc = raw.enc

        def setpoint(p, vel=None, frame=mav.MAV_FRAME_LOCAL_NED):
            mask = POS_ONLY if vel is None else POS_VEL
            vel = (0.0, 0.0, 0.0) if vel is None else vel
            raw.send(enc.set_position_target_local_ned_encode(0, *target, frame, mask, *p, *vel, 0, 0, 0, 0, 0))

        def echo(timeout=2.0):
            """The next echo from now on (older ones dropped)."""
            raw.pending.clear()
            raw.ep.poll(0.0)
            return raw.wait("POSITION_TARGET_LOCAL_NED", timeout)

        try:
            assert comp.wait_for_vehicle(10)
            # the vehicle's own telemetry arrives through the companion, from our identity
            att = raw.wait("ATTITUDE", 5.0)
            gpi = raw.wait("GLOBAL_POSITION_INT", 5.0)
            assert att is not None and gpi is not None and att.get_srcSystem() == target[0]
            assert abs(gpi.relative_alt / 1e3 + 2.0) < 0.2  # 2 m deep
            setpoint((1.0, 0.0, 2.0))
            assert raw.wait("STATUSTEXT", 2.0, lambda m: "not in GUIDED" in m.text) is not None
            raw.send(enc.param_set_encode(*target, b"MIS_ACCEL", 0.5, mav.MAV_PARAM_TYPE_REAL32))
            assert raw.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "MIS_ACCEL") is not None
            raw.send(enc.command_long_encode(*target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            ack = raw.wait("COMMAND_ACK", 10.0, lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            raw.send(enc.set_mode_encode(target[0], mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_GUIDED))
            assert raw.wait("HEARTBEAT", 3.0, lambda m: m.custom_mode == MODE_GUIDED and
                            m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED) is not None
            setpoint((0.0, 0.0, 500.0))  # beyond the depth range
            assert raw.wait("STATUSTEXT", 2.0, lambda m: "refused" in m.text and "envelope" in m.text) is not None
            setpoint((1.0, 0.5, 2.5))  # position alone: a set-point with a virtual reference
            end = time.monotonic() + 20
            while time.monotonic() < end:
                pos = comp.position()
                if pos is not None and np.linalg.norm(pos - [1.0, 0.5, 2.5]) < 0.1:
                    break
                time.sleep(0.1)
            else:
                raise AssertionError(f"setpoint not reached: {comp.position()}")
            end = time.monotonic() + 3.0  # the reference arrives as the vehicle does (it may lead it a little)
            while (m := echo()) is not None and time.monotonic() < end and abs(m.x - 1.0) >= 0.05:
                pass
            assert m is not None and abs(m.x - 1.0) < 0.05 and abs(m.z - 2.5) < 0.05
            # a stream: position + velocity at 10 Hz along +x at 0.2 m/s
            p0, vel = np.array([1.0, 0.5, 2.5]), np.array([0.2, 0.0, 0.0])
            t0 = time.monotonic()
            while time.monotonic() - t0 < 4.0:
                t = time.monotonic() - t0
                last = p0 + vel * t
                setpoint(tuple(last), tuple(vel))
                time.sleep(0.1)
            m = echo()
            assert m is not None and m.x > 1.5 and abs(m.vx - 0.2) < 0.05, (m.x, m.vx)
            pos = comp.position()
            assert pos[0] > 1.4, pos  # the vehicle follows
            # the stream stops: stale after setpoint_stale_s, said, and the last point is held
            assert raw.wait("STATUSTEXT", 4.0, lambda m: "stale" in m.text) is not None
            time.sleep(5.0)
            m = echo()
            assert m is not None and abs(m.x - last[0]) < 0.05 and abs(m.vx) < 0.02, (m.x, last, m.vx)
            assert np.linalg.norm(comp.position() - last) < 0.3
            assert comp.gcs.counters.setpoints_refused >= 2
        finally:
            comp.stop()
            th.join(timeout=10)
            raw.close()
