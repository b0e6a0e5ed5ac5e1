"""Faults inside and around the companion: a QP backend that raises or answers garbage, a vehicle that
restarts (its clock resets), and the companion itself killed with SIGKILL mid-mission and restarted."""

from __future__ import annotations

import threading
import time

import numpy as np

from companion.app.config import GcsConfig
from companion.config import CONFIG_DIR, load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.link.gcs_client import GcsClient
from companion.link.mavlink import mav
from companion.runtime import SOLVER_SAFE_AFTER, Companion, CompanionConfig
from companion.sim import load_dt_model
from tests.sitl_helpers import fly_lockstep, sitl_thread
from tests.test_companion_sitl import mission_file

WAYPOINTS = CONFIG_DIR / "missions" / "harbour.waypoints"


def test_qp_backend_that_raises_or_answers_garbage(tmp_path, monkeypatch):
    """Raising and garbage answers are caught; the tick sends the shifted plan; repeated failure swaps the
    backend, then goes to safe mode (neutral) with a STATUSTEXT; a good answer ends it."""
    params = load_vehicle()
    mission = load_mission(mission_file(tmp_path, hold=2.0, duration=40.0))
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
    fault = {"kind": None}
    import daqp
    import qpsolvers

    real_daqp, real_qpsolvers = daqp.solve, qpsolvers.solve_qp

    def faulty_daqp(H, f, *args, **kwargs):  # the backends themselves, wherever they are called from
        if fault["kind"] == "raise":
            raise RuntimeError("backend exploded")
        if fault["kind"] == "garbage":
            return np.full(len(f), 1e30), 0.0, 1, {}  # "solved", wildly outside the bounds
        return real_daqp(H, f, *args, **kwargs)

    def faulty_qpsolvers(P, q, *args, **kwargs):
        if fault["kind"] == "raise":
            raise RuntimeError("backend exploded")
        if fault["kind"] == "garbage":
            return np.full(len(q), np.nan)
        return real_qpsolvers(P, q, *args, **kwargs)

    monkeypatch.setattr(daqp, "solve", faulty_daqp)
    monkeypatch.setattr(qpsolvers, "solve_qp", faulty_qpsolvers)

    def before_tick(comp):
        k = comp.counters.ticks
        fault["kind"] = "raise" if 5 <= k < 7 else "garbage" if 12 <= k < 12 + 3 * SOLVER_SAFE_AFTER else None

    comp, done, sent = fly_lockstep(ap, params, before_tick)
    texts = [e["text"] for e in comp.events]
    assert done, texts  # the mission still completes
    assert any("switched to" in t for t in texts)
    assert any(t.startswith("safe mode") for t in texts) and any("solver recovered" in t for t in texts)
    assert comp.counters.safe_mode_events == 1 and comp.counters.solver_failures >= SOLVER_SAFE_AFTER
    lim = params.thrust_limit_array
    assert all(np.all(np.isfinite(t)) and np.all(np.abs(t) <= lim + 1e-9) for t in sent)


def test_vehicle_restart_is_detected_and_handled(tmp_path):
    """The vehicle's clock goes back to zero: the companion says so, goes idle (MANUAL), sets the streams
    up again and keeps the mission: re-armed in AUTO, it flies on."""
    params = load_vehicle()
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, load_mission("paper"), ctrl.observer_gain,
                   ctrl.observer_bound)
    with sitl_thread("nominal", speedup=4.0) as v:
        comp = Companion(CompanionConfig(vehicle_address=v.ep.address, state_dir=str(tmp_path / "state"),
                                         gcs=GcsConfig(peers=())), ap, params.full_scale_array)
        th = threading.Thread(target=lambda: comp.run(start=False, max_wall_s=60), daemon=True)
        th.start()
        try:
            host, port = comp.gcs.ep.address
            with GcsClient(listen=None, connect=f"{host}:{port}") as gcs:
                gcs.connect(10)
                gcs.upload(_local_items())
                gcs.start()
                end = time.monotonic() + 20
                while comp.counters.ticks < 5 and time.monotonic() < end:
                    time.sleep(0.05)
                assert comp.mode == 3 and comp.vehicle_armed
                # reboot the vehicle: a fresh clock, disarmed, default streams (no ODOMETRY)
                from tests.sitl_helpers import Client

                operator = Client(v.ep.address)
                ack = operator.command(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
                operator.close()
                assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
                end = time.monotonic() + 10
                while comp.counters.vehicle_restarts == 0 and time.monotonic() < end:
                    time.sleep(0.05)
                assert comp.counters.vehicle_restarts == 1
                time.sleep(1.0)
                assert comp.mode == 19  # idle
                assert any("vehicle restarted" in e["text"] for e in comp.events)
                assert v.interval_us.get("ODOMETRY", 0) > 0  # streams set up again
                ticks = comp.counters.ticks
                assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 3) == mav.MAV_RESULT_ACCEPTED
                assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
                end = time.monotonic() + 10
                while comp.counters.ticks < ticks + 5 and time.monotonic() < end:
                    time.sleep(0.05)
                assert comp.counters.ticks >= ticks + 5  # flying again, on the new clock
        finally:
            comp.stop()
            th.join(timeout=10)


def _local_items():
    from companion.core.plan import MAV_FRAME_LOCAL_NED, MissionItem

    def item(seq, command=16, x=0.0, y=0.0, z=0.0, p1=0.0):
        return MissionItem(seq, MAV_FRAME_LOCAL_NED, command, int(seq == 0), 1, p1, 0, 0, 0, x, y, z)

    return [item(0), item(1, x=6.0, z=2.0), item(2, x=6.0, y=6.0, z=2.0), item(3, x=0.0, y=6.0, z=3.0)]


def test_sigkill_mid_mission_and_restart_resumes_with_no_item_lost():
    """SIGKILL the companion just after item 3; restarted with the same state dir it resumes the mission at
    the item in progress (the vehicle is still armed), and every item is reached (bench/restart.py)."""
    from companion.bench.restart import restart_check

    res = restart_check(kill_after=3)
    assert "error" not in res, res
    saved = res["saved_at_kill"]
    assert saved["flying"] and saved["current"] == 4  # what was on disk when it died
    assert res["resumed"] and res["resumed_at_item"] == 4 and res["completed"]
    assert res["items_lost"] == 0 and sorted(set(res["reached"])) == [1, 2, 3, 4, 5]


def test_state_only_from_the_vehicle(tmp_path):
    """ODOMETRY and HEARTBEAT from another system on the vehicle link are ignored and counted."""
    from companion.link.mavlink import Endpoint

    params = load_vehicle()
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, load_mission("paper"), ctrl.observer_gain,
                   ctrl.observer_bound)
    comp = Companion(CompanionConfig(vehicle_address=("127.0.0.1", 9), gcs=GcsConfig(enabled=False)), ap,
                     params.full_scale_array)
    comp.start()
    stranger = Endpoint(peers=[comp.ep.address], system_id=7, component_id=1, learn_peers=False)
    try:
        enc = stranger.encoder
        for k in range(20):
            stranger.send(enc.heartbeat_encode(12, 3, 128, 19, 4))  # "armed", from system 7
            stranger.send(enc.odometry_encode(k * 125_000, 1, 12, 1.0, 2.0, 3.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                              [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100))
        end = time.monotonic() + 3
        while comp.counters.ignored < 40 and time.monotonic() < end:
            time.sleep(0.05)
        assert comp.counters.ignored >= 40
        assert comp.counters.samples == 0 and comp.vehicle_seen is None and not comp.vehicle_armed
    finally:
        comp.stop()
        for th in comp._threads:
            th.join(timeout=2)
        comp.ep.close()
        stranger.close()
