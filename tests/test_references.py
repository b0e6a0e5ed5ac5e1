import numpy as np
import pytest

from companion.config import load_mission, mission_from_mapping
from companion.core.expr import ExpressionError, compile_expr
from companion.core.references import SetpointReference, SetpointSpec, TrajectoryReference
from companion.core.schema import ConfigError


def test_phase1_reference_matches_the_paper():
    ref = TrajectoryReference(load_mission("paper").phases[0])
    t = np.array([0.0, 17.15, 50.0])
    s = ref.states(t, 0.0)
    x_d, y_d = 2 + 0.2 * t, 1 + 0.05 * t
    z_d = 22 - 20 * np.exp(-((x_d - 2) ** 2 + (y_d - 1) ** 2) / 25)
    assert np.allclose(s[:, :3], np.column_stack([x_d, y_d, z_d]))
    assert np.allclose(s[:, 3], np.arctan2(0.05, 0.2))  # tangent heading, not atan(y/x)
    speed = np.hypot(0.2, 0.05)
    assert np.allclose(s[:, 4], speed) and np.allclose(s[:, 5], 0.0, atol=1e-9)
    assert s[1, 6] == pytest.approx(0.068 * 17.15 * np.exp(-0.0017 * 17.15**2), rel=1e-3)


def test_orbit_heading_unwrapped_over_six_turns():
    ref = TrajectoryReference(load_mission("paper").phases[2])
    t = np.arange(0, 800, 1.0)
    s = ref.states(t, 0.0)
    assert np.all(np.abs(np.diff(s[:, 3])) < 0.2)
    turns = (s[-1, 3] - s[0, 3]) / (2 * np.pi)
    assert 6.0 < abs(turns) < 6.6  # 800 s at 0.05 rad/s
    assert np.allclose(s[:, 7], np.gradient(s[:, 3], t), atol=2e-3)  # r_d = d psi_d / dt


def test_reference_moved_to_plant_branch():
    ref = TrajectoryReference(load_mission("paper").phases[0])
    s = ref.states(np.array([1.0, 2.0]), 4 * np.pi + 0.2)
    assert np.allclose(s[:, 3], 4 * np.pi + np.arctan2(0.05, 0.2))


def test_virtual_reference_starts_at_vehicle_and_converges():
    spec = SetpointSpec("sp", (60.0, 10.0, 30.0), 0.8, 0.05, 0.1, 600.0)
    start = np.array([22.0, 6.0, 22.0])
    ref = SetpointReference(spec, start, 0.2)
    s0, s_end = ref.states(np.array([0.0, ref.arrival_s + 5]), 0.2)
    assert np.allclose(s0[:3], start) and np.allclose(s_end[:3], spec.target)
    speeds = np.linalg.norm(np.diff(ref.states(np.linspace(0, ref.arrival_s, 400), 0.2)[:, :3], axis=0), axis=1)
    assert speeds.max() / (ref.arrival_s / 399) <= 0.8 + 1e-6


def test_expressions_are_sandboxed():
    assert compile_expr("2 + 0.2*t")({"t": np.array(5.0)}) == pytest.approx(3.0)
    for bad in ("__import__('os')", "t.real", "open('x')", "lambda: 1"):
        with pytest.raises(ExpressionError):
            compile_expr(bad)


def test_bad_mission_is_clear_error():
    bad = {"name": "m", "phases": [{"name": "p", "kind": "trajectory", "duration_s": 10, "x": "t", "y": "q", "z": "0"}]}
    with pytest.raises(ConfigError, match=r"phases\[0\]\.y"):
        mission_from_mapping(bad, "m.toml")
    with pytest.raises(ConfigError, match="kind"):
        mission_from_mapping({"name": "m", "phases": [{"name": "p", "kind": "orbit"}]}, "m.toml")
