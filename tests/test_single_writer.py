"""One writer of controller state (issue 16): a ground station floods mode, parameter and mission requests
while ticks overrun their deadline; every tick sees the state it started with to its end (the old or
the new, never half), and the requests are applied by the control loop after it."""

from __future__ import annotations

import threading
import time

import numpy as np

from companion.app.config import GcsConfig
from companion.app.ground import MODE_GUIDED, MODE_POSHOLD
from companion.link.gcs_client import GcsClient
from companion.link.mavlink import mav
from companion.runtime import Companion, CompanionConfig
from tests.sitl_helpers import sitl_thread
from tests.test_gcs import Raw
from tests.test_reliability import _local_items
from tests.test_run_evidence import _autopilot


def _state(ap):
    """What a tick works on that a request could change: the mission flown, the settings, the runner."""
    return id(ap.runner), id(ap.runner.mission), ap.settings, id(ap.mpc)


def test_requests_during_an_overrunning_tick_wait_for_its_end(tmp_path):
    ap, params = _autopilot("nn1")  # T = 1 s, a deadline of 0.5 s
    torn: list[tuple] = []
    slow_ticks = []
    real_tick = ap.tick

    def slow_tick(t, x, budget_s=None):
        before = _state(ap)
        time.sleep(0.7)  # past the deadline: the loop falls back and goes on while this runs
        out = real_tick(t, x, budget_s)
        after = _state(ap)
        slow_ticks.append(t)
        if before != after:
            torn.append((t, before, after))
        return out

    with sitl_thread("nominal", speedup=1.0, initial=np.array([0, 0, 2.0, 0, 0, 0, 0, 0])) as v:
        comp = Companion(CompanionConfig(vehicle_address=v.ep.address, state_dir=str(tmp_path / "state"),
                                         gcs=GcsConfig(peers=())), ap, params.full_scale_array)
        th = threading.Thread(target=lambda: comp.run(start=False, max_wall_s=60), daemon=True)
        th.start()
        raw = Raw(comp.gcs.ep.address)
        target = (comp.gcs.ep.system_id, comp.gcs.ep.component_id)
        try:
            assert comp.wait_for_vehicle(10)
            host, port = comp.gcs.ep.address
            with GcsClient(listen=None, connect=f"{host}:{port}") as gcs:
                gcs.connect(10)
                gcs.upload(_local_items())
            raw.send(raw.enc.command_long_encode(*target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            assert raw.wait("COMMAND_ACK", 10.0, lambda m: m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)
            raw.send(raw.enc.set_mode_encode(target[0], 1, MODE_POSHOLD))
            end = time.monotonic() + 10
            while comp.mode != MODE_POSHOLD and time.monotonic() < end:
                time.sleep(0.05)
            ap.tick = slow_tick  # from now on every solve overruns
            modes_seen = set()
            end = time.monotonic() + 6.0
            k = 0
            while time.monotonic() < end:  # the flood: modes, parameters, AUTO with a mission
                mode = (MODE_GUIDED, MODE_POSHOLD, 3)[k % 3]
                raw.send(raw.enc.set_mode_encode(target[0], 1, mode))
                raw.send(raw.enc.param_set_encode(*target, b"NMPC_Q_POS", 1.0 + (k % 5),
                                                  mav.MAV_PARAM_TYPE_REAL32))
                raw.send(raw.enc.param_set_encode(*target, b"NMPC_HORIZON", 8.0 + (k % 3), mav.MAV_PARAM_TYPE_INT32))
                raw.ep.poll(0.0)
                modes_seen.add(comp.mode)
                k += 1
                time.sleep(0.03)
        finally:
            comp.stop()
            th.join(timeout=10)
            raw.close()
    assert len(slow_ticks) >= 3 and comp.counters.overruns >= 3, (slow_ticks, comp.counters)
    assert torn == [], torn  # no request landed inside a running tick
    assert len(modes_seen) >= 2  # and the requests were applied, between ticks
