"""The onboard profile (beside an autopilot) against the bundled SITL, in-process: fast, and run where
ArduSub's SITL is absent (tests/test_ardusub.py flies the same against the real ArduSub).

The SITL routes like ArduPilot (a ground station's messages reach the companion through it, and the
companion's reach the ground station), takes thrust from its MAV_GCS_SYSID and reads 0 in an override
as a release. It serves no mission, so AUTO flies a config mission (MIS_FILE)."""

from __future__ import annotations

import threading
import time

import numpy as np

from companion.app.config import GcsConfig
from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.link import mavlink
from companion.link.mavlink import mav
from companion.runtime import Companion, CompanionConfig
from companion.sim import load_dt_model
from tests.sitl_helpers import Client, sitl_thread

MANUAL, AUTO = 19, 3


def _companion(address, state_dir) -> Companion:
    params = load_vehicle()
    ctrl = load_controller("nn1")
    paper = load_mission("paper")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, paper, ctrl.observer_gain, ctrl.observer_bound)
    cfg = CompanionConfig(vehicle_address=address, profile="onboard", state_source="auto", state_dir=str(state_dir),
                          gcs=GcsConfig(peers=()))
    return Companion(cfg, ap, params.full_scale_array, missions={"paper": paper})


def _cmd(client: Client, component: int, command: int, *params: float):
    client.send(mavlink.command_long(client.ep, (1, component), command, *params))
    return client.wait("COMMAND_ACK", 6.0, lambda m: m.command == command and m.get_srcComponent() == component)


def test_onboard_profile_engages_and_releases(tmp_path):
    with sitl_thread(speedup=1.0, initial=np.r_[load_mission("paper").start_position, 0, 0, 0, 0, 0]) as v:
        comp = _companion(v.ep.address, tmp_path)
        sends, releases = [], []
        real_send, real_release = comp.output.send, comp.output.release
        comp.output.send = lambda tau: (sends.append(time.monotonic()), real_send(tau))
        comp.output.release = lambda: (releases.append(time.monotonic()), real_release())
        runner = threading.Thread(target=comp.run, kwargs=dict(start=False, max_wall_s=60.0), daemon=True)
        runner.start()
        gcs = Client(v.ep.address)
        try:
            hb = gcs.wait("HEARTBEAT", 10.0, lambda m: (m.get_srcSystem(), m.get_srcComponent()) == (1, 191))
            assert hb is not None and (hb.type, hb.autopilot) == (mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                                                  mav.MAV_AUTOPILOT_INVALID)
            assert comp.ep.system_id == 1 and comp.thrust_ep.system_id == 255  # the SITL's MAV_GCS_SYSID
            deadline = time.monotonic() + 10
            while not comp.ready and time.monotonic() < deadline:
                time.sleep(0.05)
            assert comp.ready
            assert _cmd(gcs, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            gcs.send(gcs.ep.encoder.param_set_encode(1, 191, b"MIS_FILE", 1.0, mav.MAV_PARAM_TYPE_INT32))
            assert gcs.wait("PARAM_VALUE", 3.0, lambda m: m.get_srcComponent() == 191) is not None
            ack = _cmd(gcs, 191, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, comp.events[-3:]
            deadline = time.monotonic() + 5
            while np.allclose(v._applied, 0) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not np.allclose(v._applied, 0), "no thrust reached the SITL"
            # The pilot's stick: released (the SITL then takes the pilot's MANUAL_CONTROL).
            t = time.monotonic()
            gcs.send(gcs.ep.encoder.manual_control_encode(1, 600, 0, 500, 0, 0))
            while comp.mode != MANUAL and time.monotonic() < t + 2:
                time.sleep(0.01)
            assert comp.mode == MANUAL

            def said(text: str) -> bool:
                end = time.monotonic() + 2.0
                while time.monotonic() < end:
                    if any(text in e["text"] for e in list(comp.events)):
                        return True
                    time.sleep(0.02)
                return False
            assert said("released control to the pilot: pilot input")
            assert releases and releases[0] - t < 0.5, releases  # released at once, not at the next tick
            # Engaged again, then the stop command (MANUAL to 191): released, and nothing sent after.
            time.sleep(1.2)  # the pilot's sticks let go
            ack = _cmd(gcs, 191, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, comp.events[-3:]
            while comp.mode != AUTO and time.monotonic() < t + 10:
                time.sleep(0.01)
            time.sleep(1.5)
            n_sent, n_rel = len(sends), len(releases)
            ack = _cmd(gcs, 191, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            time.sleep(2.5)
            assert comp.mode == MANUAL and len(releases) == n_rel + 1, (n_rel, releases)
            after = [s for s in sends[n_sent:] if s > releases[-1]]
            assert after == [], "thrust sent after the release"
            assert np.allclose(v.demand, 0.0)  # the SITL reads the release as neutral
        finally:
            comp.stop()
            runner.join(timeout=10)
            gcs.close()
