"""Issue 18's ArduSub target: with the ardusub-sitl profile (its mixer and thruster model in the encoder),
the companion flies a survey against ArduSub's own SITL without leaving the velocity box, and tracks within
a few times of the same controller against our SITL running that profile (tests/ardusub_survey.py flies
both: the same `companion run` command as a process, ArduSub behind MAVProxy in real time, ours in
lockstep). Ours is flown twice: as it is (the command acts at the sample it answers) and with the loop's
delay measured in this run's ArduSub flight (its tlog: a state sample to the command leaving the
companion, 9.6-16.4 ms median over five flights; the heave answers the command when it leaves), since
the issue's 3x compares the controller against two simulations of the same vehicle and loop.

The survey is survey-rov's first two phases (a 20 m leg and a half turn: the turn is where the per-axis
encoder lost the vehicle), from ArduSub's start at the surface: about 3 min of wall, most of it ArduSub's
40 s start and the flight in real time. docs/own-vehicle.md has the whole survey's figures.
"""

from __future__ import annotations

import pytest

from tests import ardusub_rig
from tests.ardusub_survey import cut_mission, fly_ardusub, fly_ours, loop_delay_ms, thrust_lag_ms

#: The issue's target, against our SITL with ArduSub's loop delay: measured 1.8-2.1x (docs/own-vehicle.md).
RATIO_TARGET = 3.0
#: Against our SITL without the delay: measured 2.8-3.4x; the per-axis encoder this replaces was at 500x
#: (10.7 m against 2 cm).
RATIO_BOUND = 4.0


def test_survey_against_ardusub_within_a_few_times_of_our_sitl(tmp_path):
    why = ardusub_rig.missing_reason()
    if why is not None:
        pytest.skip(why)
    mission = cut_mission("survey-rov", 2, tmp_path)
    theirs = fly_ardusub(tmp_path / "ardusub", mission, timeout=240.0)
    assert theirs["completed"], theirs
    # no tick over the velocity box, the descent from the surface included
    assert theirs["velocity_ticks"] == 0, (theirs["velocity_ticks"], theirs["max_velocity_excess"])
    delay = loop_delay_ms(tmp_path / "ardusub" / "companion.tlog")
    assert 0.0 < delay["median_ms"] < 100.0 and delay["ticks"] >= 60, delay
    # The heave answers the command when it leaves the companion (0 and 5 ms on two flights,
    # docs/own-vehicle.md): what fly_ours models with the delay above. A lag of its own (a command
    # resent a sample late, a clock tie off) would show here, and make the delayed flight the wrong twin.
    lag = thrust_lag_ms(tmp_path / "ardusub" / "companion.tlog")
    assert -10.0 <= lag["lag_ms"] <= 25.0 and lag["intervals"] >= 100, lag
    assert lag["rms_mm_s"] < min(lag["rms_at_minus_20_plus_20_mm_s"]), lag
    ours = fly_ours(tmp_path / "ours", mission, timeout=120.0)
    delayed = fly_ours(tmp_path / "ours-delayed", mission, timeout=120.0, delay_ms=delay["median_ms"])
    for run in (ours, delayed):
        assert run["completed"] and run["velocity_ticks"] == 0, run
        assert run["phase_names"] == theirs["phase_names"] == ["leg 1", "turn 1"]
    worst_theirs = max(theirs["max_3d_m"])
    assert max(delayed["max_3d_m"]) > max(ours["max_3d_m"])  # the delay is felt (heave)
    assert worst_theirs <= RATIO_TARGET * max(delayed["max_3d_m"]), (theirs["max_3d_m"], delayed["max_3d_m"], delay)
    assert worst_theirs <= RATIO_BOUND * max(ours["max_3d_m"]), (theirs["max_3d_m"], ours["max_3d_m"])


def test_the_profiles_controller_file_is_controller_toml_but_nn1s_heave_margin():
    """config/controller-ardusub-sitl.toml (what both flights use) differs from controller.toml in
    NN-1's heave velocity margin only, and loads."""
    from companion.config import CONFIG_DIR, load_controller, load_vehicle, read_toml, resolve_vehicle

    base, profile = read_toml(CONFIG_DIR / "controller.toml"), read_toml(CONFIG_DIR / "controller-ardusub-sitl.toml")
    margin = profile["models"]["nn1"].pop("velocity_margin")
    expected = base["models"]["nn1"].pop("velocity_margin")
    assert profile == base
    assert margin[:2] + margin[3:] == expected[:2] + expected[3:] and margin[2] > expected[2]
    cfg = load_controller("nn1", CONFIG_DIR / "controller-ardusub-sitl.toml",
                          vehicle=load_vehicle(resolve_vehicle("ardusub-sitl")))
    assert tuple(cfg.nmpc.velocity_margin) == tuple(margin)
