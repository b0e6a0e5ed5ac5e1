"""ESC telemetry as a source of thruster faults (issue 19, item 3): the SITL's SIM_ESC_REPORT 2 sends
ESC_TELEMETRY_1_TO_4 as ArduPilot does, its CAN plant publishes esc.Status, and the companion process
finds a failed sway thruster from the rpm over real loopback UDP (lockstep) and switches to the
underactuated mode; over CAN the same reports reach core/escstate.py."""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.link import thrust
from companion.link.mavlink import mav
from companion.process import read_log, start_sitl, stop_process
from sitl.vehicle.options import ESC_RPM_FULL
from tests.sitl_helpers import Client, run_companion, sitl_thread
from tests.test_companion_sitl import companion_cmd, mission_file


def test_sitl_sends_esc_telemetry_instead_of_esc_info():
    with sitl_thread(speedup=1.0, esc_reports=2) as v:
        c = Client(v.ep.address)
        try:
            c.wait("HEARTBEAT")
            assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            ack = c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4, 2e5)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            demand = np.array([0.5, -0.3, 0.2, 0.0])
            c.override(demand)
            first = c.wait("ESC_TELEMETRY_1_TO_4", 3.0, lambda m: m.rpm[0] > 0)
            assert first is not None
            time.sleep(0.6)
            c.override(demand)
            later = c.wait("ESC_TELEMETRY_1_TO_4", 3.0)
            assert later is not None
            # rpm from each thruster's output (ESC_RPM_FULL sqrt|o|, unsigned as the field is), count rising
            n = thrust.normalise(thrust.denormalise(demand, v.full_scale), v.full_scale)
            want = [round(ESC_RPM_FULL * math.sqrt(abs(o))) for o in n]
            assert list(later.rpm) == pytest.approx(want, abs=2)
            assert all(b > a for a, b in zip(first.count, later.count, strict=True))
            assert list(later.voltage) == [1600] * 4
            # a failed sway thruster reads 0 rpm; no ESC_INFO at all in this mode
            c.inbox.clear()
            assert c.param_set("SIM_THR_Y_FAIL", 1).param_value == 1.0
            c.override(demand)
            failed = c.wait("ESC_TELEMETRY_1_TO_4", 3.0, lambda m: m.rpm[1] == 0)
            assert failed is not None and failed.rpm[0] == pytest.approx(want[0], abs=2)
            c.wait("HEARTBEAT", 1.5)
            assert [m for m in c.inbox if m.get_type() in ("ESC_INFO", "ESC_STATUS")] == []
            # SIM_ESC_REPORT 1: ESC_INFO again, ESC_TELEMETRY no more
            assert c.param_set("SIM_ESC_REPORT", 1).param_value == 1.0
            assert c.param_set("SIM_ESC_REPORT", 3).param_value == 1.0  # out of range: refused
            assert c.wait("ESC_INFO", 3.0) is not None
            c.inbox.clear()
            c.wait("HEARTBEAT", 1.5)
            assert [m for m in c.inbox if m.get_type() == "ESC_TELEMETRY_1_TO_4"] == []
        finally:
            c.close()


def _fly_a_sway_failure_with_esc_telemetry(tmp_path, *extra: str):
    """The companion against `sitl run --esc-telemetry` in lockstep, the sway thruster failed at t >= 8 s
    by SIM_THR_Y_FAIL; (the failure's time, the run's summary)."""
    mission = mission_file(tmp_path, duration=40.0)
    sitl, (_, port) = start_sitl(["--scenario", "disturbed", "--mission", str(mission), "--lockstep",
                                  "--esc-telemetry"])
    gcs = Client(("127.0.0.1", port))
    comp = subprocess.Popen(companion_cmd(port, mission, tmp_path, "--lockstep", *extra), stderr=subprocess.PIPE,
                            text=True)
    try:
        odo = gcs.wait("ODOMETRY", 60.0, lambda m: m.time_usec >= 8_000_000)
        assert odo is not None, "the mission did not get going"
        assert gcs.param_set("SIM_THR_Y_FAIL", 1).param_value == 1.0
        sim = gcs.wait("STATUSTEXT", 10.0, lambda m: m.text.startswith("SIM: Y thruster failed"), past=True)
        assert sim is not None
        t_fail = float(sim.text.split("t=")[1].rstrip("s"))
        note = gcs.wait("STATUSTEXT", 60.0, lambda m: m.text.startswith("ESC 1 failed"), past=True)
        assert note is not None and note.get_srcComponent() == 191
        _, err = comp.communicate(timeout=180)
        assert comp.returncode == 0, err[-2000:]
        assert gcs.wait("ESC_TELEMETRY_1_TO_4", 0.1, past=True) is not None
        assert [m for m in gcs.inbox if m.get_type() == "ESC_INFO"] == []
    finally:
        gcs.close()
        stop_process(comp)
        stop_process(sitl)
    return t_fail, json.loads((tmp_path / "summary.json").read_text())


def test_a_failed_sway_thruster_is_found_from_esc_telemetry(tmp_path):
    """The sway thruster fails at t >= 8 s; the rpm says so within about 2 s, the underactuated mode takes
    over, the mission completes."""
    t_fail, summary = _fly_a_sway_failure_with_esc_telemetry(tmp_path)
    assert summary["completed"], summary.get("exit_reason")
    esc = summary["esc_telemetry"]
    [dec] = esc["decisions"]
    assert (dec["esc"], dec["state"], dec["why"]) == (1, "failed", "not turning")
    assert dec["eta"] == [1.0, 0.0, 1.0, 1.0] and esc["reporting"]
    delay = dec["t"] - t_fail
    print(f"ESC telemetry: sway failure at t={t_fail:.2f} s found at t={dec['t']:.2f} s ({delay:.2f} s)")
    assert 0.0 < delay <= 2.0
    assert "thrusters failed: Y: underactuated NMPC" in summary["events"]
    assert dec["text"] in summary["events"]
    # telemetry decided: the response detector stayed off (FLT_DETECT 2, auto) and decided nothing
    assert "thruster_faults" not in summary
    log = read_log(tmp_path / "ticks.csv")
    t, tau_y = log.column("t"), log.column("tau_y")
    assert np.all(tau_y[t > dec["t"] + 1.0] == 0.0)  # underactuated from the decision on
    assert np.any(np.abs(tau_y[(t > 2.0) & (t < t_fail)]) > 0.0)


def test_esc_status_over_can_reaches_the_escstate():
    """The SITL's CAN plant publishes esc.Status per thruster; the companion's CAN output hears it and
    hands it to the ESC telemetry (python-can's virtual bus, one process)."""
    pytest.importorskip("dronecan")
    pytest.importorskip("can")
    from companion.core.escstate import EscState
    from companion.core.vehicle import ThrusterTable
    from companion.link.can import CanInput, CanOutput, CanSettings

    channel = f"esc-{time.monotonic_ns()}"
    params = load_vehicle()
    plant = CanInput(CanSettings("virtual", channel, node_id=10, kind="raw"), params.thrust_map)
    out = CanOutput(CanSettings("virtual", channel, node_id=100, kind="raw"), params.thrust_map)
    state = EscState(ThrusterTable.identity())
    got: list[tuple[int, float]] = []
    clock = [0.0]

    def on_status(esc: int, rpm: float) -> None:
        got.append((esc, rpm))
        state.report(clock[0], esc, rpm)

    out.on_esc_status = on_status
    try:
        demand = np.array([0.4, 0.5, 0.0, -0.3])
        decisions = []
        for k in range(40):
            clock[0] = 0.2 * k
            state.command(clock[0], demand)
            out.send(thrust.denormalise(demand, params.thrust_map))  # the companion's command (and its spin)
            assert len(plant.poll(0.05)) >= 1  # the plant hears the command
            rpm = {e: int(round(3000 * o)) for e, o in enumerate(demand)}
            if clock[0] >= 4.0:
                rpm[1] = 0  # the sway thruster stops
            plant.publish_esc_status(rpm)
            deadline = time.monotonic() + 1.0
            while len(got) < 4 * (k + 1) and time.monotonic() < deadline:
                out.node.spin(0.01)
            decisions += state.update(clock[0])
        assert len(got) == 4 * 40 and plant.esc_status_sent == 4 * 40
        assert got[:4] == [(0, 1200.0), (1, 1500.0), (2, 0.0), (3, -900.0)]
        assert [(d.esc, d.state) for d in decisions] == [(1, "failed")]
        assert 4.0 + state.settings.confirm_s <= decisions[0].t <= 4.0 + state.settings.confirm_s + 0.4
        assert state.failed_axes() == frozenset({1}) and state.reporting
    finally:
        out.close()
        plant.close()


def test_companion_over_can_finds_a_failed_sway_thruster_from_esc_status(tmp_path):
    """End to end on the virtual bus (two threads): thrust out as esc.RawCommand, the SITL's CAN plant
    publishes esc.Status per thruster (its MAVLink ESC reports off), the sway thruster fails at t = 8 s
    in the paper's disturbance (without one the sway thruster idles under 10 %: nothing to tell);
    the companion's CAN output hears it, core/escstate decides, the underactuated mode takes over."""
    pytest.importorskip("dronecan")
    from companion.config import load_controller, load_mission
    from companion.core.autopilot import Autopilot
    from companion.link.can import CanInput, CanSettings
    from companion.runtime import Companion, CompanionConfig
    from companion.sim import load_dt_model

    params = load_vehicle()
    scenario = tmp_path / "sway-at-8.toml"
    scenario.write_text('name = "sway-at-8"\n[disturbance]\nkind = "paper"\nseed = 7\n'
                        '[[faults]]\naxis = "Y"\nkind = "failed"\nstart_s = 8.0\n')
    channel = f"esc-e2e-{time.monotonic_ns()}"
    can_in = CanInput(CanSettings("virtual", channel, node_id=10, kind="raw"), params.thrust_map)
    mission = load_mission(mission_file(tmp_path, duration=24.0))
    with sitl_thread(str(scenario), lockstep=True, initial=np.r_[mission.start_position, 0, 0, 0, 0, 0],
                     can=can_in, esc_reports=0) as v:
        model = load_dt_model("nn1", params)
        ctrl = load_controller("nn1")
        ap = Autopilot(model, params, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
        cfg = CompanionConfig(vehicle_address=v.ep.address, transport="can_raw", lockstep=True,
                              can=CanSettings("virtual", channel, node_id=100, kind="raw"))
        comp = Companion(cfg, ap, params.thrust_map)
        done = run_companion(comp, max_wall_s=120)
    assert done
    assert comp.output.out.esc_status_received > 0 and not comp.link.esc_reporting  # no ESC_INFO came
    [dec] = comp.esc.decisions
    assert (dec.esc, dec.state) == (1, "failed") and 8.0 < dec.t <= 10.0
    assert ap.failed_axes == {1}
    assert any(e["text"] == "thrusters failed: Y: underactuated NMPC" for e in comp.events)


def test_sitl_can_plant_publishes_esc_status_per_thruster():
    """The SITL with a CAN bus publishes esc.Status (5 Hz of its clock) from its thrusters' outputs."""
    pytest.importorskip("dronecan")
    from companion.link.can import CanInput, CanOutput, CanSettings

    channel = f"sitl-esc-{time.monotonic_ns()}"
    params = load_vehicle()
    plant_bus = CanInput(CanSettings("virtual", channel, node_id=10, kind="raw"), params.thrust_map)
    listener = CanOutput(CanSettings("virtual", channel, node_id=100, kind="raw"), params.thrust_map)
    got: list[tuple[int, float]] = []
    lock = threading.Lock()
    listener.on_esc_status = lambda e, r: (lock.acquire(), got.append((e, r)), lock.release())
    try:
        with sitl_thread(speedup=1.0, can=plant_bus) as v:
            c = Client(v.ep.address)
            try:
                c.wait("HEARTBEAT")
                assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
                end = time.monotonic() + 2.0
                while time.monotonic() < end:
                    listener.send(thrust.denormalise(np.array([0.0, 0.64, 0.0, 0.0]), params.thrust_map))
                    listener.node.spin(0.05)
                with lock:
                    seen = list(got)
            finally:
                c.close()
    finally:
        listener.close()
    assert {e for e, _ in seen} == {0, 1, 2, 3}
    sway = [r for e, r in seen if e == 1]
    assert sway[-1] == pytest.approx(ESC_RPM_FULL * math.sqrt(0.64), abs=2)
    assert all(r == 0 for e, r in seen[-4:] if e != 1)
    # about 5 per second of the vehicle's clock (speedup 1), each ESC its own message
    assert 4 * 5 <= len(seen) <= 4 * 20


def test_ardusub_sitl_and_esc_telemetry(tmp_path):
    """ArduSub's own SITL with SIM_ESC_TELEM 1, read by the companion's vehicle link as the companion asks
    (ESC_TELEMETRY_1_TO_4 and 5_TO_8 for ardusub-sitl.toml's six motors), armed in MANUAL and driven for
    6 s. Measured (ArduSub V4.7.0-dev, --model vectored): 1_TO_4 ACCEPTED, 5_TO_8 DENIED, and no
    ESC_TELEMETRY at all (its Submarine model sets no motor rpm for AP_ESC_Telem_SITL to report;
    docs/controller.md). Should it ever send them, every motor must read healthy (no false report)."""
    from companion.app.config import CompanionConfig, GcsConfig
    from companion.app.vehicle import VehicleLink
    from companion.config import resolve_vehicle
    from companion.core.escstate import EscState
    from companion.runtime import Counters
    from tests.ardusub_rig import ArduSubRig, require_ardusub

    require_ardusub()
    table = load_vehicle(resolve_vehicle("ardusub-sitl")).motor_table
    notes: list[str] = []

    class Texts:
        def statustext(self, text: str, severity: int = 0) -> None:
            notes.append(text)

        def note(self, text: str) -> None:
            notes.append(text)

    with ArduSubRig(workdir=tmp_path / "ardusub", extra_params={"SIM_ESC_TELEM": 1}) as rig:
        stop = threading.Event()
        ep = rig.companion_endpoint()
        cfg = CompanionConfig(vehicle_address=rig.companion_address, gcs=GcsConfig(enabled=False))
        link = VehicleLink(cfg, ep, Counters(), Texts(), 0.25, stop, want_origin=False)
        link.esc_indices = table.esc
        reader = threading.Thread(target=link.reader, daemon=True)
        reader.start()
        gcs = rig.gcs_connection()
        try:
            ep.send(ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
            assert link.wait_for_vehicle(10.0)
            link.request_streams()
            answers = dict(link.stream_answers)
            assert answers["ESC_TELEMETRY_1_TO_4"] == mav.MAV_RESULT_ACCEPTED
            assert answers["ESC_TELEMETRY_5_TO_8"] == mav.MAV_RESULT_DENIED  # DENIED is no error
            assert answers["ESC_INFO"] == mav.MAV_RESULT_DENIED
            assert "ESC_TELEMETRY_9_TO_12" not in answers  # no motor there: not asked
            assert link.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 19) == \
                mav.MAV_RESULT_ACCEPTED
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            end = time.monotonic() + 6.0
            while time.monotonic() < end:
                gcs.mav.manual_control_send(1, 600, 300, 500, 200, 0)  # surge, sway, heave neutral, yaw
                time.sleep(0.05)
            assert link.vehicle_armed or link.heartbeat_says_armed, "ArduSub did not arm"
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
            reports = link.take_esc_reports()
        finally:
            stop.set()
            reader.join(timeout=2.0)
            gcs.close()
            ep.close()
    state = EscState(table)
    for t, esc, rpm, count in reports:
        state.report(t, esc, rpm, count)
    assert state.update(max((r[0] for r in reports), default=0.0)) == [] and state.decisions == []
    print(f"ArduSub with SIM_ESC_TELEM 1: {len(reports)} ESC telemetry reports in 6 s armed")
    if reports:  # it sends them now: every motor has telemetry and none is reported failed
        assert state.reporting and state.failed_axes() == frozenset()
    else:
        assert not state.seen


def test_a_partly_lost_axis_is_told_to_the_autopilot_as_its_efficiency():
    """The companion's per-tick step (Companion._esc_decide) on the BlueROV2 Heavy's eight motors: ESC 0
    stops turning, so surge, sway and yaw keep 0.75 of their allocation: set_efficiency, one STATUSTEXT
    and a log line; nothing is failed (the autopilot's failed axes come from eta 0 only)."""
    from types import SimpleNamespace

    from companion.config import resolve_vehicle
    from companion.core.escstate import EscState
    from companion.runtime import Companion

    table = load_vehicle(resolve_vehicle("bluerov2-heavy")).motor_table
    told, texts, notes, changes = [], [], [], []
    queue: list = []
    stub = SimpleNamespace(
        esc=EscState(table), _esc_eta=np.ones(4),
        link=SimpleNamespace(take_esc_reports=lambda: [queue.pop(0) for _ in range(len(queue))]),
        ap=SimpleNamespace(set_efficiency=lambda eta: told.append(np.array(eta))),
        statustext=lambda text, severity: texts.append((text, severity)), _note=notes.append)
    demand = np.array([-0.4, 0.2, 0.3, 0.1])  # ESC 0's output 0.7
    outputs = table.matrix @ demand
    for k in range(30):
        t = 0.2 * k
        stub.esc.command(t, demand)
        queue.extend((t, e, 0.0 if (e == 0 and t >= 3.0) else 3000.0 * abs(o) + k, k)
                     for e, o in zip(table.esc, outputs, strict=True))
        changes.append(Companion._esc_decide(stub, t))
    assert sum(changes) == 1 and len(told) == 1  # told once, when it changed
    np.testing.assert_allclose(told[0], [0.75, 0.75, 1.0, 0.75])
    assert texts == [("ESC 0 failed (not turning): X 0.75 Y 0.75 N 0.75", mav.MAV_SEVERITY_WARNING)]
    assert len(notes) == 1 and "ESC 0 failed (not turning) at t=" in notes[0]
    assert stub.esc.failed_axes() == frozenset()


def test_companion_run_takes_the_esc_thresholds_from_the_config_dir(tmp_path):
    """`companion run --config-dir DIR` with a faults.toml whose [esc] confirm_s is 3 s (shipped 0.5 s):
    the same failure is decided after those 3 s of a still motor, not within 2 s."""
    from companion.config import CONFIG_DIR

    shipped = (CONFIG_DIR / "faults.toml").read_text()
    line = next(ln for ln in shipped.splitlines() if ln.startswith("confirm_s = 0.5"))  # the [esc] one
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "faults.toml").write_text(shipped.replace(line, "confirm_s = 3.0"))
    t_fail, summary = _fly_a_sway_failure_with_esc_telemetry(tmp_path, "--config-dir", str(conf))
    assert summary["completed"], summary.get("exit_reason")
    [dec] = summary["esc_telemetry"]["decisions"]
    assert (dec["esc"], dec["state"]) == (1, "failed")
    assert 3.0 < dec["t"] - t_fail <= 5.0, (t_fail, dec)
