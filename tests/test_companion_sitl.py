"""The companion and the SITL as two processes on real loopback sockets (and, for CAN, two threads on
python-can's virtual bus): the mission over UDP in lockstep, arming and modes, a sway-thruster failure
injected mid-mission, failsafe on a silenced link and recovery, clean shutdown."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.link.mavlink import mav
from companion.process import read_log, start_sitl, stop_process
from companion.sim import simulate
from tests.sitl_helpers import Client, run_companion, sitl_thread

SHORT = """
name = "short"
[start]
position = [2.0, 1.0, 2.0]
yaw = 0.0
hold_s = {hold}
[[phases]]
name = "descent"
kind = "trajectory"
duration_s = {duration}
x = "2 + 0.2*t"
y = "1 + 0.05*t"
z = "22 - 20*exp(-((x - 2)**2 + (y - 1)**2)/25)"
"""


def mission_file(tmp_path: Path, hold: float = 2.0, duration: float = 30.0) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT.format(hold=hold, duration=duration))
    return path


def companion_cmd(port: int, mission: Path, tmp_path: Path, *extra: str) -> list[str]:
    return [sys.executable, "-u", "-m", "companion.cli", "run", "--connect", f"127.0.0.1:{port}", "--model", "nn1",
            "--mission", str(mission), "--start", "--log", str(tmp_path / "ticks.csv"),
            "--summary", str(tmp_path / "summary.json"), "--quiet", "--state-dir", str(tmp_path / "state"), *extra]


def _fly_lockstep(tmp_path: Path, mission: Path, *extra: str, watch: bool = False):
    sitl, (_, port) = start_sitl(["--scenario", "disturbed", "--mission", str(mission), "--lockstep"])
    watcher = Client(("127.0.0.1", port)) if watch else None
    try:
        comp = subprocess.run(companion_cmd(port, mission, tmp_path, "--lockstep", *extra), capture_output=True,
                              text=True, timeout=120)
        assert comp.returncode == 0, comp.stderr[-2000:]
        if watcher is not None:
            # The vehicle was armed in MANUAL by the companion, and the companion announced itself.
            hb = watcher.wait("HEARTBEAT", 2.0, lambda m: m.get_srcComponent() == 191, past=True)
            assert hb is not None and hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER
            assert watcher.wait("STATUSTEXT", 1.0, lambda m: "Arming" in m.text, past=True) is not None
    finally:
        if watcher is not None:
            watcher.close()
        stop_process(sitl)
    out, _ = sitl.communicate(timeout=10)
    assert sitl.returncode == 0 and '"event": "stopped"' in out  # clean shutdown
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] and summary["counters"]["failsafe_events"] == 0
    log = read_log(tmp_path / "ticks.csv")
    return summary, np.column_stack([log.column(c) for c in ("x", "y", "z")])


def test_mission_over_udp_in_lockstep_matches_in_process(tmp_path):
    mission = mission_file(tmp_path)
    # Plain rounding of each command to 1 us of PWM, in-process and over UDP: the same run, up to the
    # float32 of the state fields on the wire.
    summary, udp_pos = _fly_lockstep(tmp_path, mission, "--no-dither", watch=True)
    ref, ref_log = simulate("nn1", "disturbed", str(mission), encoding="rc_override")
    pos = np.column_stack([ref_log.column(c) for c in ("x", "y", "z")])
    assert len(pos) == len(udp_pos)
    assert np.max(np.abs(pos - udp_pos)) < 1e-4
    for a, b in zip(ref["phases"], summary["phases"]):
        assert np.max(np.abs(np.array(a["max_abs_err_m"]) - b["max_abs_err_m"])) < 1e-4
    # With the default error-feedback quantisation, the UDP run tracks as the unquantised in-process one.
    summary, udp_pos = _fly_lockstep(tmp_path, mission)
    plain, plain_log = simulate("nn1", "disturbed", str(mission))
    pos = np.column_stack([plain_log.column(c) for c in ("x", "y", "z")])
    assert np.max(np.abs(pos - udp_pos)) < 2e-3
    for a, b in zip(plain["phases"], summary["phases"]):
        assert np.max(np.abs(np.array(a["max_abs_err_m"]) - b["max_abs_err_m"])) < 1e-3


def test_sway_failure_injected_mid_mission(tmp_path):
    mission = mission_file(tmp_path, duration=40.0)
    sitl, (_, port) = start_sitl(["--scenario", "disturbed", "--mission", str(mission), "--lockstep"])
    gcs = Client(("127.0.0.1", port))
    comp = subprocess.Popen(companion_cmd(port, mission, tmp_path, "--lockstep"), stderr=subprocess.PIPE, text=True)
    try:
        odo = gcs.wait("ODOMETRY", 60.0, lambda m: m.time_usec >= 10_000_000)
        assert odo is not None, "the mission did not get going"
        pv = gcs.param_set("SIM_THR_Y_FAIL", 1)
        assert pv is not None and pv.param_value == 1.0
        esc = gcs.wait("ESC_INFO", 10.0, lambda m: m.failure_flags[1] != 0, past=True)
        assert esc is not None
        note = gcs.wait("STATUSTEXT", 20.0, lambda m: "underactuated" in m.text, past=True)
        assert note is not None and note.get_srcComponent() == 191  # the companion said so
        _, err = comp.communicate(timeout=120)
        assert comp.returncode == 0, err[-2000:]
    finally:
        gcs.close()
        stop_process(comp)
        stop_process(sitl)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] and summary["counters"]["mode_switches"] == 1
    log = read_log(tmp_path / "ticks.csv")
    t, tau_y = log.column("t"), log.column("tau_y")
    assert np.all(tau_y[t > 14.0] == 0.0)  # underactuated: no sway command after the switch
    assert np.any(tau_y[t < 10.0] != 0.0)
    assert summary["phases"][0]["max_3d_err_m"] < 0.3


def test_failsafe_on_silenced_link_and_recovery(tmp_path):
    mission = mission_file(tmp_path, hold=3.0, duration=6.0)
    sitl, (_, port) = start_sitl(["--scenario", "nominal", "--mission", str(mission), "--speedup", "1"])
    gcs = Client(("127.0.0.1", port))
    comp = subprocess.Popen(companion_cmd(port, mission, tmp_path), stderr=subprocess.PIPE, text=True)
    try:
        hb = gcs.wait("HEARTBEAT", 20.0, lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None, "never armed"
        time.sleep(1.0)
        assert gcs.param_set("SIM_LINK_OUT_S", 2.5) is not None  # 2.5 s with nothing in or out
        _, err = comp.communicate(timeout=60)
        assert comp.returncode == 0, err[-2000:]
    finally:
        gcs.close()
        stop_process(comp)
        stop_process(sitl)
    summary = json.loads((tmp_path / "summary.json").read_text())
    events = summary["events"]
    assert any(e.startswith("failsafe: no state") for e in events), events
    assert any(e.startswith("failsafe cleared") for e in events), events
    assert summary["counters"]["failsafe_events"] == 1 and summary["completed"]
    assert "failsafe: no state" in err


def test_companion_stops_cleanly_and_disarms(tmp_path):
    mission = mission_file(tmp_path, hold=30.0)
    sitl, (_, port) = start_sitl(["--mission", str(mission), "--speedup", "1"])
    gcs = Client(("127.0.0.1", port))
    comp = subprocess.Popen(companion_cmd(port, mission, tmp_path), stderr=subprocess.PIPE, text=True)
    try:
        assert gcs.wait("HEARTBEAT", 20.0, lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED) is not None
        time.sleep(1.0)
        comp.send_signal(signal.SIGTERM)
        _, err = comp.communicate(timeout=15)
        assert "Traceback" not in err
        hb = gcs.wait("HEARTBEAT", 3.0, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None, "left armed"
        assert (tmp_path / "summary.json").exists() and (tmp_path / "ticks.csv").stat().st_size > 0
    finally:
        gcs.close()
        stop_process(comp)
        stop_process(sitl)


@pytest.mark.parametrize("transport", ["can_array", "can_raw"])
def test_can_end_to_end_on_the_virtual_bus(tmp_path, transport):
    """Thrust over DroneCAN: the SITL's plant takes it from the same python-can virtual bus."""
    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.link.can import CanInput, CanSettings
    from companion.runtime import Companion, CompanionConfig
    from companion.sim import load_dt_model

    params = load_vehicle()
    channel = f"auv-test-{transport}"
    can_in = CanInput(CanSettings("virtual", channel, node_id=10), params.full_scale_array)
    mission = load_mission(mission_file(tmp_path, duration=20.0))
    with sitl_thread("nominal", lockstep=True, initial=np.r_[mission.start_position, 0, 0, 0, 0, 0], can=can_in) as v:
        model = load_dt_model("nn1", params)
        ctrl = load_controller("nn1")
        ap = Autopilot(model, params, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
        cfg = CompanionConfig(vehicle_address=v.ep.address, transport=transport, lockstep=True,
                              can=CanSettings("virtual", channel, node_id=100))
        rows = []
        comp = Companion(cfg, ap, params.full_scale_array,
                         log=lambda s, o, tau, ms: rows.append((s.t, s.x, o.reference)))
        done = run_companion(comp, max_wall_s=120)
    assert done
    assert can_in.received >= comp.counters.ticks and can_in.rejected == 0
    assert v.commands == can_in.received  # every command came over CAN, none over MAVLink
    err = [np.abs(x[:3] - ref[:3]).max() for t, x, ref in rows if t > 12.0]
    assert max(err) < 0.06


def test_demo_merges_the_sitl_truth_and_writes_figures(tmp_path):
    from companion.bench.demo import run_demo

    mission = mission_file(tmp_path, duration=24.0)
    summary = run_demo("nn1", "disturbed", str(mission), out_dir=str(tmp_path / "demo"), quiet=True)
    assert summary["completed"] and summary["transport"] == "udp" and summary["wall_s"] > 0
    assert set(summary) >= {"phases", "violations", "tick_ms", "sqp_iterations", "qp_solver", "model", "scenario"}
    log = read_log(tmp_path / "demo" / "nn1-disturbed-udp.csv")
    _, ref_log = simulate("nn1", "disturbed", str(mission))
    # The disturbance the SITL applied over each tick, merged from its log, is the in-process one.
    for c in ("d_x", "d_y", "d_z", "d_n"):
        assert np.allclose(log.column(c), ref_log.column(c), atol=1e-6), c
    assert np.allclose(log.column("tau_x"), ref_log.column("tau_x"), atol=2.0)  # the thrust the plant got
    assert list((tmp_path / "demo").glob("fig2-*.png"))


@pytest.mark.parametrize("extra", [["--state-source", "local_position"], ["--transport", "manual_control"]])
def test_other_state_source_and_output(tmp_path, extra):
    """LOCAL_POSITION_NED + ATTITUDE in (what ArduSub streams), or MANUAL_CONTROL out."""
    mission = mission_file(tmp_path, duration=24.0)
    sitl, (_, port) = start_sitl(["--scenario", "disturbed", "--mission", str(mission), "--lockstep"])
    try:
        comp = subprocess.run(companion_cmd(port, mission, tmp_path, "--lockstep", *extra), capture_output=True,
                              text=True, timeout=120)
        assert comp.returncode == 0, comp.stderr[-2000:]
    finally:
        stop_process(sitl)
    summary = json.loads((tmp_path / "summary.json").read_text())
    encoding = "manual_control" if "manual_control" in extra else "rc_override"
    ref, _ = simulate("nn1", "disturbed", str(mission))
    assert summary["completed"] and summary["output"] == encoding
    for a, b in zip(ref["phases"], summary["phases"]):
        assert np.max(np.abs(np.array(a["max_abs_err_m"]) - b["max_abs_err_m"])) < 1e-3


def test_slow_solve_falls_back_on_time_and_heartbeat_goes_on(tmp_path):
    """A tick that overruns its deadline sends the shifted previous plan; the heartbeat never stops."""
    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.runtime import Companion, CompanionConfig
    from companion.sim import load_dt_model

    params = load_vehicle()
    mission = load_mission(mission_file(tmp_path, hold=2.0, duration=6.0))
    with sitl_thread("nominal", speedup=1.0, initial=np.r_[mission.start_position, 0, 0, 0, 0, 0]) as v:
        ctrl = load_controller("nn1")
        ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, mission, ctrl.observer_gain,
                       ctrl.observer_bound)
        real_tick, calls = ap.tick, []

        def slow_tick(t, x, budget_s=None):
            calls.append(t)
            if len(calls) == 4:
                time.sleep(2.5)  # a solve that takes 2.5 T
            return real_tick(t, x, budget_s)

        ap.tick = slow_tick
        sent = []
        comp = Companion(CompanionConfig(vehicle_address=v.ep.address), ap, params.full_scale_array)
        real_send = comp.output.send
        comp.output.send = lambda tau: (sent.append((time.monotonic(), np.array(tau))), real_send(tau))
        watcher = Client(v.ep.address)
        try:
            th = threading.Thread(target=lambda: comp.run(start=True, max_wall_s=30), daemon=True)
            th.start()
            hb = []
            end = time.monotonic() + 30
            while th.is_alive() and time.monotonic() < end:
                m = watcher.wait("HEARTBEAT", 0.5, lambda m: m.get_srcComponent() == 191)
                if m is not None:
                    hb.append(time.monotonic())
            th.join(timeout=5)
        finally:
            watcher.close()
    assert comp.completed and comp.counters.overruns >= 1 and comp.counters.fallbacks >= 2
    gaps = np.diff([s[0] for s in sent])
    assert gaps.max() < 1.0  # commands kept going out through the 2.5 s solve
    assert all(np.all(np.abs(tau) <= params.thrust_limit_array) for _, tau in sent)
    assert np.diff(hb).max() < 1.6  # and the heartbeat kept its 1 Hz


def test_bad_state_goes_neutral_and_recovers(tmp_path):
    """A vehicle that streams a NaN state, then a clock that runs backwards, then good state again."""
    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.link import thrust
    from companion.link.mavlink import Endpoint
    from companion.runtime import Companion, CompanionConfig
    from companion.sim import load_dt_model

    params = load_vehicle()
    mission = load_mission(mission_file(tmp_path, hold=30.0))
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
    vehicle = Endpoint(system_id=1, component_id=1)
    comp = Companion(CompanionConfig(vehicle_address=vehicle.address, state_timeout_s=5.0), ap,
                     params.full_scale_array)
    th = threading.Thread(target=lambda: comp.run(start=True, max_wall_s=20), daemon=True)
    th.start()
    enc = vehicle.encoder
    overrides, texts = [], []

    def serve(seconds: float, state=None, t_us=None) -> None:
        end = time.monotonic() + seconds
        next_send = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_send:  # 8 samples of 0.125 s per second of wall clock
                next_send = time.monotonic() + 0.125
                vehicle.send(enc.heartbeat_encode(12, 3, 1 | 128, 19, 4))
                if state is not None:
                    x, q = state, [1.0, 0.0, 0.0, 0.0]
                    vehicle.send(enc.odometry_encode(t_us[0], 1, 12, x[0], x[1], x[2], q, x[4], x[5], x[6], 0, 0,
                                                     x[7], [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100))
                    t_us[0] += 125_000
            for rx in vehicle.poll(0.02):
                m = rx.msg
                if m.get_type() == "COMMAND_LONG":
                    vehicle.send(enc.command_ack_encode(m.command, 0), rx.addr)
                elif m.get_type() == "RC_CHANNELS_OVERRIDE":
                    overrides.append([m.chan5_raw, m.chan6_raw, m.chan3_raw, m.chan4_raw])
                elif m.get_type() == "STATUSTEXT":
                    texts.append(m.text)

    try:
        clock = [0]
        good = np.r_[mission.start_position, 0.0, 0.0, 0.0, 0.0, 0.0]
        good[2] += 0.5  # below the hold point: the controller pushes up, away from neutral
        serve(2.0, good, clock)
        assert overrides and overrides[-1] != [1500, 1500, 1500, 1500]
        serve(0.5, np.full(8, np.nan), clock)
        assert any("failsafe: state not finite" in t for t in texts)
        assert overrides[-1] == [1500, 1500, 1500, 1500]  # neutral: the vehicle is buoyant and rises
        serve(1.0, good, clock)
        assert any("failsafe cleared" in t for t in texts)
        assert overrides[-1] != [1500, 1500, 1500, 1500]
        back = [clock[0] - 1_000_000]
        serve(0.5, good, back)
        assert any("ran backwards" in t for t in texts) and overrides[-1] == [1500, 1500, 1500, 1500]
        assert all(thrust.PWM_MIN <= v <= thrust.PWM_MAX for o in overrides for v in o)
    finally:
        comp.stop()
        th.join(timeout=10)
        vehicle.close()
    assert comp.counters.bad_states >= 1 and comp.counters.backwards >= 1


def test_no_vehicle_is_a_clear_failure(capsys):
    import socket as _socket

    from companion.config import load_controller, load_mission, load_vehicle
    from companion.core.autopilot import Autopilot
    from companion.runtime import Companion, CompanionConfig
    from companion.sim import load_dt_model

    s = _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))  # a port where nothing answers
    params = load_vehicle()
    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", params), params, ctrl.nmpc, load_mission("paper"), ctrl.observer_gain,
                   ctrl.observer_bound)
    comp = Companion(CompanionConfig(vehicle_address=s.getsockname()), ap, params.full_scale_array)
    try:
        assert comp.run(start=True, vehicle_timeout_s=0.5) is False
    finally:
        s.close()
    assert "no message from the vehicle" in capsys.readouterr().err
    assert comp.counters.ticks == 0


def test_tlog_records_both_directions_and_reads_back(tmp_path):
    """The .tlog holds what the companion sent and received; pymavlink's reader and mavlogdump take it."""
    mission = mission_file(tmp_path, hold=2.0, duration=22.0)
    tlog = tmp_path / "run.tlog"
    _fly_lockstep(tmp_path, mission, "--tlog", str(tlog))
    from pymavlink import mavutil  # the reader a user would use (tests only; the project uses its adapter)

    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    seen: dict[tuple[str, int], int] = {}
    names, texts = set(), []
    while (m := log.recv_match()) is not None:
        key = (m.get_type(), m.get_srcComponent())
        seen[key] = seen.get(key, 0) + 1
        if m.get_type() == "NAMED_VALUE_FLOAT":
            names.add(m.name)
        if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191:
            texts.append(m.text)
    assert seen[("ODOMETRY", 1)] > 150  # received from the vehicle (24 s at 8 Hz)
    assert seen[("RC_CHANNELS_OVERRIDE", 191)] > 150  # and what it sent
    assert seen[("HEARTBEAT", 191)] >= 1 and seen[("HEARTBEAT", 1)] >= 1  # sent and received
    assert {"err_3d", "solve_ms", "sqp_it"} <= names
    assert any("phase 1 descent started" in t for t in texts) and any("completed" in t for t in texts)
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "NAMED_VALUE_FLOAT",
                           str(tlog)], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0 and "err_3d" in dump.stdout
