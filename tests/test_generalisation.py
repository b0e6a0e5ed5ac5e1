"""The controller away from the paper's mission: every heading, vertical moves, phase joins, a plant
that is not the model, a failed sway thruster (issue: missions it was never tuned for)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.core.dynamics import Dynamics
from companion.core.integrators import integrate_accurate
from companion.core.mission import Mission, MissionRunner
from companion.core.references import SetpointSpec, TrajectorySpec
from companion.models_io import load_model, resolve_model_path
from companion.sim import simulate
from sitl.faults import ThrusterFault
from sitl.mismatch import PlantSpec

PARAMS = load_vehicle()


def _leg(heading: float, length_s: float = 80.0, speed: float = 0.4) -> Mission:
    """A straight leg at ``heading`` from a 10 s hold, its speed easing in from rest."""
    c, s = math.cos(heading), math.sin(heading)
    d = f"{speed}*(t - 5*(1 - exp(-t/5)))"
    spec = TrajectorySpec("leg", length_s, f"{c:.12f}*({d})", f"{s:.12f}*({d})", "5")
    return Mission(f"leg {heading:.2f}", (spec,), (0.0, 0.0, 5.0), heading, 10.0)


@pytest.mark.parametrize("model", ["nn1", "nn2"])
def test_a_leg_at_pi_is_tracked_like_the_same_leg_at_zero(model):
    """The prediction has no wrap: at psi = pi (a leg heading south) the SQP converges as at psi = 0.

    With the paper's form (psi a wrapped network input) most ticks of the pi leg end unconverged."""
    runs = {}
    for heading in (0.0, math.pi):
        s, _ = simulate(model, "nominal", _leg(heading))
        assert s["completed"]
        runs[heading] = s["phases"][0]
    north, south = runs[0.0], runs[math.pi]
    assert south["not_converged"] <= max(2, 0.05 * south["ticks"]), south
    assert south["sqp_iterations_median"] <= 3 and north["sqp_iterations_median"] <= 3
    assert south["max_3d_err_m"] < max(1.5 * north["max_3d_err_m"], 0.005), (north, south)


def test_a_rollout_across_pi_follows_the_accurate_integration():
    """NN-1 rolled out from just below pi with the vehicle turning: the heading passes pi (and the wrap
    of the paper's form) and the prediction stays with solve_ivp, as it does from psi = 0."""
    mf = load_model(resolve_model_path("nn1"))
    model, dyn = mf.model, Dynamics(PARAMS)
    U = np.tile([120.0, 0.0, 0.0, 30.0], (10, 1))  # surge and turn: r ~ 0.5 rad/s
    errs = {}
    for psi0 in (0.0, math.pi - 0.3):
        x0 = np.array([0.0, 0.0, 5.0, psi0, 0.6, 0.0, 0.0, 0.4])
        X = model.rollout(x0, U)
        truth = [x0]
        for u in U:
            truth.append(integrate_accurate(dyn, truth[-1], u, model.T))
        errs[psi0] = float(np.abs(X - np.array(truth)).max())
        assert X[-1, 3] > math.pi + 1.0 if psi0 > 1 else True  # it did cross the wrap
    assert errs[math.pi - 0.3] < 0.05 and errs[math.pi - 0.3] < 1.5 * errs[0.0] + 1e-3, errs
    # Continuous in the heading across pi: the paper's form, its psi input wrapped, jumps there by the
    # network's error (1.3 cm of NN-1's rollout, 0.5 mm of NN-2's), which its linearisation never sees.
    for name in ("nn1", "nn2"):
        net = load_model(resolve_model_path(name)).model
        below = np.array([0.0, 0.0, 5.0, math.pi - 1e-7, 0.6, 0.0, 0.0, 0.4])
        above = below.copy()
        above[3] = math.pi + 1e-7
        assert float(np.abs(net.rollout(below, U) - net.rollout(above, U)).max()) < 1e-5, name


def test_a_vertical_dive_keeps_its_heading():
    """A set-point straight down (1.8 mm or a few cm of horizontal offset): the heading is held, not
    turned toward the offset; the leg after it starts on heading."""
    dive = SetpointSpec("dive", (0.003, 0.002, 20.0), 0.4, 0.05, 0.1, 300.0)
    east = TrajectorySpec("east", 40.0, "0", "0.4*(t - 5*(1 - exp(-t/5)))", "20")
    mission = Mission("dive", (dive, east), (0.0, 0.0, 2.0), math.pi / 2, 10.0)
    s, log = simulate("nn1", "disturbed", mission)
    assert s["completed"]
    psi, phase = log.column("psi"), log.column("phase")
    assert float(np.abs(psi[phase == 0] - math.pi / 2).max()) < math.radians(5)
    assert s["phases"][1]["max_3d_err_whole_m"] < 0.15


def test_the_horizon_past_a_phase_end_follows_the_next_phase():
    leg1 = TrajectorySpec("one", 10.0, "0.3*t", "0", "5")
    # Past its end this expression turns back: the horizon must never see that.
    leg2 = TrajectorySpec("two", 20.0, "3", "0.3*t", "5")
    runner = MissionRunner(Mission("two legs", (leg1, leg2), (0.0, 0.0, 5.0), 0.0, 0.0))
    x = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    runner.start(0.0, x)
    ref, _, _ = runner.references(6.0, 10, 1.0, 0.0)  # t = 7 .. 16: four steps in leg 1, six in leg 2
    assert np.allclose(ref[:4, 0], 0.3 * np.arange(7, 11)) and np.allclose(ref[:4, 1], 0.0)
    assert np.allclose(ref[4:, 0], 3.0) and np.allclose(ref[4:, 1], 0.3 * np.arange(1, 7))
    assert np.allclose(ref[4:, 3], math.pi / 2)  # leg 2's heading, on the branch leg 1 ended on
    # The next phase's clock starts at the exact end (10.0), not at the tick that sees it (10.4).
    runner.update(10.4, x)
    assert runner.index == 1 and runner.phase_start == pytest.approx(10.0)
    # After the last phase: a smooth stop along its last velocity, not its expression past the end.
    tail, _, _ = runner.references(25.0, 20, 0.5, 0.0)
    speed = np.hypot(tail[:, 4], tail[:, 5])
    assert np.all(np.diff(tail[:, 1]) >= -1e-12) and speed[-1] < 1e-9 and speed[0] > 0.1
    assert np.all(np.diff(speed) <= 1e-12)


def test_a_setpoint_starts_as_the_vehicle_moves_and_turns_before_it_goes():
    from companion.core.references import SetpointReference

    spec = SetpointSpec("go", (30.0, 0.0, 5.0), 0.8, 0.05, 0.1, 600.0)
    moving = SetpointReference(spec, np.array([0.0, 0.0, 5.0]), 0.0, np.array([0.3, 0.05, 0.0]))
    s0 = moving.states(np.array([0.0, 1e-3]), 0.0)
    assert np.allclose(s0[0, 4:6], [0.3, 0.05], atol=1e-9)  # C1: the vehicle's velocity at the start
    assert np.allclose(moving.states(np.array([moving.arrival_s + 5]), 0.0)[0, :3], spec.target)
    behind = SetpointReference(spec, np.array([0.0, 0.0, 5.0]), math.pi, np.zeros(3))
    early = behind.states(np.linspace(0.0, behind.turn_s, 20), math.pi)
    assert np.allclose(early[:, :3], [0.0, 0.0, 5.0]) and behind.turn_s > 5.0  # turns on the spot first
    assert abs(early[-1, 3] - 2 * math.pi) < 1e-9 or abs(early[-1, 3]) < 1e-9
    assert np.abs(early[:, 7]).max() <= 0.3 + 1e-9


def test_a_heavier_plant_completes_the_paper_mission():
    """5 % more mass and weight (17 N of ballast missing): the heave estimate takes it up within its
    bound (15 % of the weight) and the transit reaches its 0.1 m tolerance."""
    s, _ = simulate("nn1", "disturbed", "paper", plant=PlantSpec(mass=(1.05,) * 4, weight=1.05))
    assert s["completed"], s["phases"]
    assert s["observer_at_bound"][2] == 0
    assert s["violations"]["input"] == 0 and s["violations"]["velocity"] == 0


def test_an_estimate_at_its_bound_is_reported():
    s, log = simulate("nn2", "nominal", "paper", phases=1, max_time_s=40.0, plant=PlantSpec(weight=1.3))
    assert s["observer_at_bound"][2] > 0  # 30 % heavier: beyond what the observer may take
    assert int(log.column("dhat_at_bound")[-1]) & 4


def test_the_underactuated_mode_turns_into_a_straight_leg():
    """Sway failed, the §4.3.2 disturbance pushing sideways, the vehicle starting 1.5 m off the leg:
    the guidance heads it back and crabs into the disturbance (NN-2's 2.5 s horizon cannot plan
    that turn by itself: 40 cm without the guidance)."""
    leg = TrajectorySpec("leg", 150.0, "0.3*t", "0", "5")
    mission = Mission("offset", (leg,), (0.0, 1.5, 5.0), 0.0, 0.0)
    s, log = simulate("nn2", "disturbed", mission, faults=(ThrusterFault(1, "failed"),))
    assert s["completed"]
    t, y = log.column("t"), log.column("y")
    assert abs(float(y[np.searchsorted(t, 30.0)])) < 0.1  # back on the leg within 30 s
    assert s["phases"][0]["max_3d_err_m"] < 0.15


def test_the_companion_says_once_when_an_estimate_sits_at_its_bound(tmp_path):
    """Over MAVLink against the lockstep SITL with a plant 30 % heavier than the model: one STATUSTEXT
    naming the axis, however long it stays there; the run's log column says it every tick."""
    from companion.config import load_controller
    from companion.core.autopilot import Autopilot
    from companion.sim import load_dt_model
    from tests.sitl_helpers import fly_lockstep

    scen = tmp_path / "heavy.toml"
    scen.write_text('name = "heavy"\n[disturbance]\nkind = "none"\n[plant]\nweight = 1.3\n')
    hold = Mission("hold", (SetpointSpec("stay", (0.0, 0.0, 5.0), 0.3, 0.05, 0.1, 40.0, hold_s=math.inf),),
                   (0.0, 0.0, 5.0), 0.0, 0.0)
    ctrl = load_controller("nn2")
    ap = Autopilot(load_dt_model("nn2", PARAMS), PARAMS, ctrl.nmpc, hold, ctrl.observer_gain, ctrl.observer_bound)
    bounds = []
    stop_after = 30.0

    def before(comp):
        if comp.ap.observer.at_bound:
            bounds.append(comp.ap.observer.at_bound)
        if bounds and len(bounds) > 20:
            comp.stop()

    comp, _, _ = fly_lockstep(ap, PARAMS, before_tick=before, scenario=str(scen), max_wall_s=stop_after)
    texts = [e["text"] for e in comp.events if "at its bound" in e["text"]]
    assert len(bounds) > 20 and all(b & 4 for b in bounds)
    assert len(texts) == 1 and "Z (51.5)" in texts[0], texts
