"""Thruster faults found in closed loop, in-process, with no ESC reports (companion.sim with
``fault_reports=False``, ``detector=True``): shortened paper missions on a seed the detector was not
tuned on (tuned on 7 and 11)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.core.faults import DEGRADED, FAILED, PIN_AUTO, PIN_FAILED, PIN_HEALTHY, ThrusterFaultDetector
from companion.core.nmpc import NNSQP
from companion.fault_config import load_detector_settings, make_detector
from companion.sim import load_dt_model, parse_fault, simulate

SEED = 23


def _autopilot(model_name: str, detector: bool = True):
    """The paper vehicle's autopilot for ``model_name`` on the paper mission, with the shipped detector
    attached; (autopilot, its detector or None, the mission's start state)."""
    params = load_vehicle()
    ctrl = load_controller(model_name)
    mission = load_mission("paper")
    model = load_dt_model(model_name, params)
    ap = Autopilot(model, params, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
    det = make_detector(None, params, ctrl.observer_bound, model.T, model_name) if detector else None
    if det is not None:
        ap.attach_detector(det)
    x = np.zeros(8)
    x[:3] = mission.start_position
    x[3] = mission.start_yaw
    return ap, det, x


def _decisions(summary, axis):
    return [d for d in summary["thruster_faults"]["decisions"] if d["axis"] == axis]


def test_a_failed_sway_thruster_is_found_and_the_underactuated_mode_flies_on(tmp_path):
    tlog = tmp_path / "run.tlog"
    s, log = simulate("nn1", "disturbed", "paper", phases=1, seed=SEED, faults=(parse_fault("Y:failed@40"),),
                      fault_reports=False, detector=True, tlog=tlog)
    failed = [d for d in _decisions(s, "Y") if d["state"] == FAILED]
    assert failed, s["thruster_faults"]
    assert 40.0 < failed[0]["t"] <= 40.0 + 15.0  # 5 s here (in the descent; Phase 3 at 300 s: 4-10 s)
    assert s["completed"]
    assert s["thruster_faults"]["state"]["Y"] == FAILED and s["thruster_faults"]["fail_safe"] is None
    assert [d for d in s["thruster_faults"]["decisions"] if d["axis"] != "Y"] == []
    from companion.link.mavlink import read_tlog

    texts = [m.text for _, m in read_tlog(tlog) if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("thruster Y: failed") for t in texts)


def test_a_half_sway_thruster_is_degraded_with_eta_within_0_1():
    s, _ = simulate("nn1", "disturbed", "paper", phases=2, seed=SEED, faults=(parse_fault("Y:weakened:0.5@10"),),
                    fault_reports=False, detector=True)
    ys = _decisions(s, "Y")
    assert ys and all(d["state"] == DEGRADED for d in ys), ys
    assert abs(s["thruster_faults"]["eta"][1] - 0.5) <= 0.1
    assert s["completed"]


@pytest.mark.parametrize("model, phases", [("nn1", 2), ("nn2", 1)])
def test_no_alarm_on_the_disturbed_mission(model, phases):
    s, _ = simulate(model, "disturbed", "paper", phases=phases, seed=SEED, fault_reports=False, detector=True)
    assert s["thruster_faults"]["decisions"] == []
    assert s["completed"]


def test_a_failed_heave_thruster_fails_safe():
    s, log = simulate("nn1", "disturbed", "paper", phases=1, seed=SEED, faults=(parse_fault("Z:failed@40"),),
                      fault_reports=False, detector=True)
    zs = [d for d in _decisions(s, "Z") if d["state"] == FAILED]
    assert zs and zs[0]["t"] > 40.0
    assert not s["completed"]
    assert "mission aborted" in s["thruster_faults"]["fail_safe"]
    assert log.column("t")[-1] < zs[0]["t"]  # no command after the decision but neutral (the run ends)


def test_the_dither_on_a_failed_axis_does_not_reach_the_observer():
    """NN-2 keeps dithering a failed sway thruster (so that a recovery shows); the thrust missing from
    that dither is not a disturbance: the observer's sway estimate moves tick to tick no more than in
    the same run without the detector (it moved twice as much when the observer was told the dither)."""
    def jitter(detector):
        s, log = simulate("nn2", "disturbed", "paper", phases=1, seed=SEED, faults=(parse_fault("Y:failed@40"),),
                          fault_reports=True, detector=detector)
        assert s["completed"]
        t, d = log.column("t"), log.column("dhat_y")
        return float(np.sqrt(np.mean(np.diff(d[t > 45.0]) ** 2)))

    plain, dithered = jitter(None), jitter(True)
    assert dithered < 1.2 * plain, (dithered, plain)


def test_a_command_at_its_limit_keeps_the_whole_dither():
    """NN-2's dither is the instrument of its failure test; a failure drives the command to its limit
    (the controller winds up against the thrust it lost), where a dither outside the box would be cut to
    one side (+3 / -0.5 N on sway). The solver keeps the dither's room: every command sent is within the
    limits and carries the whole dither, at the limit too."""
    ap, det, x = _autopilot("nn2")
    amp, lim = det.dither_amplitude, ap.params.thrust_limit_array
    assert amp[1] > 0.0
    x[1] += 6.0  # 6 m east of the mission's start: sway to its limit
    at_limit = 0
    for k in range(12):
        out = ap.tick(k * ap.model.T, x)
        sent, planned = out.tau, out.result.tau
        assert np.all(np.abs(sent) <= lim + 1e-9), (sent, lim)
        np.testing.assert_allclose(np.abs(sent - planned), amp, atol=1e-9)
        at_limit += abs(planned[1]) + amp[1] >= 0.97 * lim[1]
    assert at_limit >= 6  # the case this is about: the planned sway at the box's edge


def test_the_dither_room_is_checked_where_it_is_set():
    """A headroom outside [0, tau_max) is refused by the solver, and a dither that leaves no room in an
    axis's box is refused when the detector is attached (not at the first tick's solve)."""
    ap, _, _ = _autopilot("nn2", detector=False)
    params, settings = ap.params, ap.settings
    mpc = NNSQP(ap.model, params, settings)
    box = params.thrust_limit_array * (1.0 - settings.input_margin)
    for bad in ([-1.0, 0, 0, 0], [0, 0, 0, float("nan")], [0, box[1], 0, 0], [1.0, 2.0]):
        with pytest.raises(ValueError, match="headroom"):
            mpc.set_headroom(np.array(bad, dtype=float))
    mpc.set_headroom(np.array([0.0, box[1] - 1e-6, 0.0, 0.0]))
    wide = dataclasses.replace(load_detector_settings(model="nn2")[1], dither=(2.0, 3.0, 2.0, float(box[3])))
    det = ThrusterFaultDetector(wide, params.thrust_limit_array, ap.observer.bound, ap.model.T)
    with pytest.raises(ValueError, match="leaves no room"):
        ap.attach_detector(det)


def test_new_controller_settings_keep_the_faults_and_the_dither_room():
    """reconfigure (a parameter that changes the horizon, say) makes a new solver: it keeps a degraded
    axis's efficiency, the failed axes and the detector's dither room."""
    ap, det, x = _autopilot("nn2")
    ap.set_efficiency(np.array([1.0, 0.5, 1.0, 1.0]))
    ap.tick(0.0, x)
    before = ap.mpc.tau_max.copy()
    box = ap.params.thrust_limit_array * (1.0 - ap.settings.input_margin)
    np.testing.assert_allclose(before, (box - det.dither_amplitude) * [1.0, 0.5, 1.0, 1.0])
    ap.reconfigure(dataclasses.replace(ap.settings, horizon=ap.settings.horizon + 2))
    ap.tick(ap.model.T, x)
    np.testing.assert_allclose(ap.mpc.tau_max, before)


def test_a_thruster_pinned_healthy_overrides_the_esc_reports_too():
    """FLT_PIN_* 2 is the operator's word: an axis the ESC telemetry reports failed or weakened (a motor
    whose telemetry is wrong) is flown as healthy while pinned, and as reported again once unpinned;
    pinned failed, it is failed whatever the reports say."""
    ap, _, _ = _autopilot("nn1")
    ap.set_failed_axes({1})  # the ESCs: sway's motor stopped
    ap.set_efficiency(np.array([1.0, 1.0, 0.6, 1.0]))  # and heave's weak
    assert ap.failed_axes == {1} and ap.efficiency[2] == 0.6
    ap.pin_thruster(10.0, 1, PIN_HEALTHY)
    ap.pin_thruster(10.0, 2, PIN_HEALTHY)
    assert ap.failed_axes == set() and np.all(ap.efficiency == 1.0)
    ap.pin_thruster(20.0, 1, PIN_AUTO)
    ap.pin_thruster(20.0, 2, PIN_AUTO)
    assert ap.failed_axes == {1} and ap.efficiency[2] == 0.6
    ap.set_failed_axes(set())
    ap.pin_thruster(30.0, 1, PIN_FAILED)
    assert ap.failed_axes == {1}


def _sway_failure_at_40(model: str, settings) -> tuple[float, list]:
    """The first phase with the sway thruster failed at 40 s, no ESC reports, the detector on with
    ``settings``: the mission completed and sway's failure the first decision; (its seconds after the
    failure, all decisions)."""
    s, _ = simulate(model, "disturbed", "paper", phases=1, seed=SEED, faults=(parse_fault("Y:failed@40"),),
                    fault_reports=False, detector=settings)
    decisions = s["thruster_faults"]["decisions"]
    assert [(d["axis"], d["state"]) for d in decisions][:1] == [("Y", FAILED)], decisions
    assert s["completed"]
    return decisions[0]["t"] - 40.0, decisions


def test_the_quick_window_finds_nn2s_sway_failure_sooner_in_closed_loop(tmp_path):
    """NN-2's shipped detector (config/faults.toml: the 3 s window of differenced rows) against the same
    settings without it: a sway failure at 40 s is found within the 8 s window's length, and sooner
    than by that window alone; nothing else is decided."""
    shipped = load_detector_settings(model="nn2")[1]
    assert shipped.quick_window_s > 0.0
    found = {}
    for name, settings in (("shipped", True), ("without", dataclasses.replace(shipped, quick_window_s=0.0))):
        found[name], decisions = _sway_failure_at_40("nn2", settings)
        assert len(decisions) == 1, decisions
    assert found["shipped"] <= shipped.fail_window_s
    assert found["shipped"] <= found["without"] - 1.0, found


def test_the_change_test_finds_nn1s_sway_failure_sooner_in_closed_loop():
    """NN-1's shipped detector (config/faults.toml: the change test over 20 s, the fits every third tick
    while all reads healthy) against the same settings without the change test: a sway failure at 40 s
    (its command runs to the limit) is found sooner; nothing else is decided before it."""
    shipped = load_detector_settings(model="nn1")[1]
    assert shipped.change_window_s > 0.0
    found = {}
    for name, settings in (("shipped", True), ("without", dataclasses.replace(shipped, change_window_s=0.0))):
        found[name], _ = _sway_failure_at_40("nn1", settings)
    assert found["shipped"] <= found["without"] - 1.0, found
    assert found["shipped"] <= shipped.fail_window_s, found
