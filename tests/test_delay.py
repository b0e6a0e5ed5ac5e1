"""Input-delay compensation (NMPCSettings.input_delay_s, NMPC_DELAY): the tick plans from the state
predicted at t + d, where its command starts to act."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.bench.mpc import bench_mission
from companion.config import ConfigError, load_controller, load_vehicle
from companion.core.autopilot import Autopilot
from companion.core.nmpc import NMPCSettings
from companion.sim import load_dt_model, simulate
from sitl.plant import Plant
from sitl.scenario import load_scenario

PARAMS = load_vehicle()


def _errors(summary) -> dict[str, float]:
    return {p["name"]: p["max_3d_err_m"] for p in summary["phases"]}


def test_prediction_through_the_delay_is_where_the_plant_is():
    """Flown against a plant whose commands act d late, each tick's starting state is the plant's state
    at t + d, far closer than the measured one (which is d old by the time the command acts)."""
    d = 0.4
    model = load_dt_model("nn1", PARAMS)
    ctrl = load_controller("nn1", input_delay_s=d)
    mission = bench_mission(20.0, 30.0)
    x0 = np.r_[mission.start_position, mission.start_yaw, 0, 0, 0, 0]
    plant = Plant(PARAMS, load_scenario("nominal").make_disturbance(), (), x0=x0)
    ap = Autopilot(model, PARAMS, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
    acting = np.zeros(4)
    predicted, stale = [], []
    for k in range(80):
        x = plant.x.copy()
        out = ap.tick(k * model.T, x)
        if out.finished:
            break
        plant.step(acting, d)  # the previous command until this one lands
        truth = plant.x.copy()
        plant.step(out.tau, model.T - d)
        acting = out.tau
        if k >= 5:  # once there is a command history and a disturbance estimate
            predicted.append(np.linalg.norm(out.planned_from[:3] - truth[:3]))
            stale.append(np.linalg.norm(x[:3] - truth[:3]))
    assert len(predicted) > 50
    # What is left is the disturbance estimate's error (it also holds the network's model error), worst
    # where the descent starts and the thrust jumps.
    assert np.median(predicted) < 0.005 and max(predicted) < 0.03, (np.median(predicted), max(predicted))
    assert max(predicted) < 0.1 * max(stale), (max(predicted), max(stale))


@pytest.mark.parametrize("model", ["nn1", "nn2"])
def test_compensation_recovers_tracking_under_a_delay(model):
    """With 0.4 s from sample to actuation (200 ms each way), compensating it wins back more than half
    of what the delay cost the trajectory phases, with no limit violated. (Not all: the disturbance's
    noise within the delay cannot be predicted.)"""
    mission = bench_mission(30.0, None)
    base, _ = simulate(model, "disturbed", mission)
    late, _ = simulate(model, "disturbed", mission, actuation_delay_s=0.4)
    comp, _ = simulate(model, "disturbed", mission, actuation_delay_s=0.4, controller={"input_delay_s": 0.4})
    assert comp["completed"]
    b, u, c = _errors(base), _errors(late), _errors(comp)
    for phase in ("descent", "inspection"):
        assert c[phase] - b[phase] < 0.5 * (u[phase] - b[phase]), (phase, b[phase], u[phase], c[phase])
    assert c["transit"] < 1.25 * max(u["transit"], b["transit"])  # the set-point phase is no worse
    assert comp["violations"]["input"] == 0 and comp["violations"]["velocity"] == 0


def test_no_delay_is_the_paper_controller():
    """input_delay_s = 0 is the paper's tick, bit for bit: observer on x, references at t, solve from x,
    observer told tau; rebuilt here from the core's parts and flown beside the Autopilot."""
    from companion.core.estimation import InputDisturbanceObserver
    from companion.core.mission import MissionRunner
    from companion.core.nmpc import NNSQP

    model = load_dt_model("nn2", PARAMS)
    ctrl = load_controller("nn2", input_delay_s=0.0)
    mission = bench_mission(20.0, 30.0)
    x0 = np.r_[mission.start_position, mission.start_yaw, 0, 0, 0, 0]
    plants = [Plant(PARAMS, load_scenario("disturbed").make_disturbance(), (), x0=x0) for _ in range(2)]
    ap = Autopilot(model, PARAMS, ctrl.nmpc, mission, ctrl.observer_gain, ctrl.observer_bound)
    obs = InputDisturbanceObserver(model, ctrl.observer_gain, np.asarray(ctrl.observer_bound))
    mpc, runner = NNSQP(model, PARAMS, ctrl.nmpc), MissionRunner(mission)
    N, T = ctrl.nmpc.horizon, model.T
    for k in range(120):  # the hold and well into the descent
        t = k * T
        out = ap.tick(t, plants[0].x.copy())
        x = plants[1].x.copy()
        runner.start(t, x) if k == 0 else runner.update(t, x)
        d_hat = obs.update(x)
        x_ref, accel, _ = runner.references(t, N, T, float(x[3]))
        res = mpc.solve(x, x_ref, d_hat, runner.kind, ap.dynamics.inverse(x_ref, accel) - d_hat, obs.offset, None)
        obs.applied(x, res.tau)
        assert np.array_equal(out.tau, res.tau) and np.array_equal(out.planned_from, x), k
        for plant, tau in zip(plants, (out.tau, res.tau)):
            plant.step(tau, T)
    assert runner.index == 0  # the comparison reached Phase 1


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf, 2.5])
def test_bad_delays_are_refused(bad):
    with pytest.raises(ValueError, match="input_delay_s"):
        NMPCSettings(input_delay_s=bad)
    with pytest.raises(ConfigError):
        load_controller("nn1", input_delay_s=bad)


def test_simulated_actuation_delay_is_checked():
    with pytest.raises(ValueError, match="actuation_delay_s"):
        simulate("nn1", "nominal", bench_mission(20.0, 10.0), actuation_delay_s=-1.0)


def test_the_delay_is_a_parameter():
    """NMPC_DELAY is in the table, refused out of range, and in force after apply()."""
    from companion.core.plan import PlanLimits
    from companion.tuning import Tunables, apply, make_table

    ctrl = load_controller("nn1")
    t = Tunables(ctrl.nmpc, PlanLimits(), 1.0, 0.5, "rc_override", 1.0, 0)
    table = make_table(t, 1.0, ["paper"])
    assert table.values["NMPC_DELAY"] == 0.0
    assert "outside" in table.set("NMPC_DELAY", 5.0)
    assert "not a finite number" in table.set("NMPC_DELAY", math.nan)
    assert table.values["NMPC_DELAY"] == 0.0  # refused: unchanged
    assert table.set("NMPC_DELAY", 0.4) is None
    assert apply(table.values, t).nmpc.input_delay_s == pytest.approx(0.4)


def test_compensation_over_udp_with_link_latency():
    """End to end: the companion against the lockstep SITL with 200 ms of latency each way, with and
    without NMPC_DELAY = 0.4 s (the round trip), and with no latency. Compensated, the descent gets back
    most of what the latency cost (the disturbance's noise within the delay is beyond any prediction)."""
    from companion.config import load_mission
    from tests.sitl_helpers import fly_lockstep

    model = load_dt_model("nn1", PARAMS)
    ctrl = load_controller("nn1")
    paper = load_mission("paper")
    descent = replace(paper, phases=paper.phases[:1])
    worst = {}
    for latency_ms, delay in ((0.0, 0.0), (200.0, 0.0), (200.0, 0.4)):
        ap = Autopilot(model, PARAMS, replace(ctrl.nmpc, input_delay_s=delay), descent, ctrl.observer_gain,
                       ctrl.observer_bound)
        ticks: list = []
        comp, done, sent = fly_lockstep(ap, PARAMS, ticks=ticks, link_latency_ms=latency_ms, scenario="disturbed")
        assert done
        errs = [np.linalg.norm(x[:3] - ref[:3]) for t, _, x, ref in ticks if t > 20.0]
        assert len(errs) > 50
        worst[(latency_ms, delay)] = max(errs)
    base, late, compensated = worst[(0.0, 0.0)], worst[(200.0, 0.0)], worst[(200.0, 0.4)]
    assert late > 1.5 * base, worst  # the latency costs much ...
    assert compensated - base < 0.5 * (late - base), worst  # ... and compensation gets most of it back


def test_what_acts_within_the_delay_follows_what_was_sent():
    """ahead() integrates the commands actually sent: a recorded one from its time + d, neutral after
    a failsafe or idle spell (resume(neutral=True)), and the last commands after lost samples (resume())."""
    from companion.config import load_mission
    from companion.core.integrators import integrate_rk4

    d = 0.4
    ctrl = load_controller("nn1", input_delay_s=d)
    ap = Autopilot(load_dt_model("nn1", PARAMS), PARAMS, ctrl.nmpc, load_mission("paper"), ctrl.observer_gain,
                   ctrl.observer_bound)
    x = np.r_[0.0, 0.0, 5.0, 0.3, 0.2, 0.0, 0.0, 0.0]
    push, pull = np.array([40.0, 0.0, 5.0, 0.0]), np.array([-20.0, 0.0, 0.0, 0.0])
    dyn = ap.dynamics

    def expect(parts):  # [(duration, tau)] from x
        y = x
        for span, tau in parts:
            y = integrate_rk4(dyn, y, tau, span, 0.1)
        return y

    ap.record_command(10.0, push)
    ap.record_command(10.2, pull)  # acts from 10.6: after the window below starts at 10.5
    t_plan, y = ap.ahead(10.5, x)
    assert t_plan == pytest.approx(10.9)
    np.testing.assert_allclose(y, expect([(0.1, push), (0.3, pull)]), atol=1e-9)
    ap.resume()  # lost samples: what was sent still acts
    np.testing.assert_allclose(ap.ahead(10.5, x)[1], y, atol=1e-12)
    ap.resume(neutral=True)  # a failsafe sent neutral meanwhile
    np.testing.assert_allclose(ap.ahead(10.5, x)[1], expect([(0.4, np.zeros(4))]), atol=1e-9)
    ap.set_failed_axes({0})
    ap.record_command(20.0, push)
    np.testing.assert_allclose(ap.ahead(20.4, x)[1], expect([(0.4, push * [0, 1, 1, 1])]), atol=1e-9)
