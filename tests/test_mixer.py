"""ArduSub's vectored mixer with the per-thruster o|o| curve (companion/core/mixer.py), forward and inverse.

The oracle here is a line-by-line transcription of what ArduSub and its SITL do with RC channels (ArduPilot
libraries/AP_Motors/AP_Motors6DOF.cpp ``output_armed_stabilizing_vectored`` and ``calc_thrust_to_pwm``,
libraries/SITL/SIM_Submarine.cpp ``calculate_forces`` with its ``vectored_thrusters`` table), in float32
with the C++ truncation to int16: independent of the module, so a wrong factor, sign, coupling or
deadzone there shows.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR, load_vehicle, read_toml, resolve_vehicle
from companion.core.mixer import MixedThrustMap, Mixer, MixerError
from companion.core.schema import ConfigError
from companion.core.thrustmap import ThrustMap
from companion.core.vehicle import VehicleParams
from companion.link import thrust
from companion.link.output import ManualControlOutput, RcOverrideOutput
from tests.sitl_helpers import CapturedEndpoint

#: SIM_Submarine.cpp vectored_thrusters: motor, roll, pitch, yaw, throttle, forward, lateral
SIM_VECTORED = ((0, 0, 0, 1.0, 0, -1.0, 1.0), (1, 0, 0, -1.0, 0, -1.0, -1.0), (2, 0, 0, -1.0, 0, 1.0, 1.0),
                (3, 0, 0, 1.0, 0, 1.0, -1.0), (4, 1.0, 0, 0, -1.0, 0, 0), (5, -1.0, 0, 0, -1.0, 0, 0))
SIM_THRUST, SIM_RADIUS = 51.48, 0.25
COUPLING_DIRECTION = (-1, -1, 1, 1, 0, 0)
FV_CPLNG_K = 1.0


def ardusub_oracle(chans: list[int]) -> np.ndarray:
    """The body force (X, Y, Z down, N) ArduSub's SITL makes of RC channels 3-6 in MANUAL."""
    f32 = np.float32
    norm = [f32((chans[c - 1] - 1500) / 400.0) for c in (5, 6, 3, 4)]  # norm_input of forward, lateral, throttle, yaw
    fwd, lat, thr, yaw = (f32(max(-1.0, min(1.0, v))) for v in norm)
    limit = f32(max(0.0, 1.0 - FV_CPLNG_K * abs(thr)))
    force = np.zeros(4)
    for (_i, _roll, _pitch, yaw_f, thr_f, fwd_f, lat_f), cdir in zip(SIM_VECTORED, COUPLING_DIRECTION):
        rpy = f32(yaw * f32(yaw_f))
        fwd_lim = fwd
        if fwd != 0 and (fwd < 0) == (cdir < 0) and cdir != 0:
            fwd_lim = f32(max(-limit, min(limit, fwd)))
        linear = f32(thr * f32(thr_f) + fwd_lim * f32(fwd_f) + lat * f32(lat_f))
        out = f32(max(-1.0, min(1.0, rpy + linear)))
        pwm = max(1100, min(1900, int(f32(1500) + out * f32(400))))  # int16 conversion truncates
        o = (pwm - 1500) / 400.0 if 1000 < pwm < 2000 and (pwm < 1475 or pwm > 1525) else 0.0
        t = o * abs(o) * SIM_THRUST
        force += t * np.array([fwd_f, lat_f, -thr_f, yaw_f * SIM_RADIUS])  # linear = (fwd, lat, -throttle)
    return force


@pytest.fixture(scope="module")
def sub() -> VehicleParams:
    return load_vehicle(resolve_vehicle("ardusub-sitl"))


@pytest.fixture(scope="module")
def mixer(sub) -> Mixer:
    assert sub.mixer is not None
    return sub.mixer


def _n(draw_list) -> np.ndarray:
    return np.array(draw_list, dtype=float)


demands = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4).map(_n)
forces = st.lists(st.one_of(st.floats(-300.0, 300.0), st.sampled_from([math.nan, math.inf, -math.inf, 1e300, 0.0])),
                  min_size=4, max_size=4).map(_n)


def test_the_vehicle_files_mixer_is_the_sitls_and_the_others_keep_their_tables(sub, mixer):
    assert isinstance(sub.thrust_map, MixedThrustMap)
    assert mixer.thrust == SIM_THRUST and mixer.yaw_arm == SIM_RADIUS and mixer.deadzone == 25 / 400
    assert mixer.motors == tuple(row[0] for row in SIM_VECTORED)
    for name in ("paper", "bluerov2-heavy"):
        p = load_vehicle(resolve_vehicle(name))
        assert p.mixer is None and type(p.thrust_map) is ThrustMap
    # the fingerprint the shipped NN-1 records: the mixer does not change the body dynamics it learned
    meta = json.loads((CONFIG_DIR / "models" / "ardusub-sitl" / "nn1.json").read_text())["meta"]
    assert meta["vehicle"]["fingerprint"] == sub.fingerprint()


def test_a_motor_output_on_the_deadzones_edge_is_in_it_as_ardusubs_pwm_has_it(mixer):
    """Found by Hypothesis in CI: outputs of 28 - 84 + 31 = -25 us summed to -0.0625000000001 in binary,
    just outside the deadzone (0.2 N of thrust), where ArduSub's integer PWM has 1475 us: in it."""
    chans = thrust.to_rc_channels(np.array([-1.0, -0.2109375, 0.9296875, 0.078125]))
    sent = thrust.from_rc_channels(chans, np.zeros(4))
    assert mixer.outputs(sent)[0] * 400.0 == -25.0
    np.testing.assert_allclose(mixer.force(sent), ardusub_oracle(chans), atol=1e-9)


@settings(max_examples=300, deadline=None)
@given(demands)
def test_forward_is_ardusub_and_its_sitl(mixer, n):
    chans = thrust.to_rc_channels(n)
    sent = thrust.from_rc_channels(chans, np.zeros(4))  # the demand as 1 us of PWM carries it
    np.testing.assert_allclose(mixer.force(sent), ardusub_oracle(chans), atol=1e-3)


def test_pure_axes_follow_the_tables(sub, mixer):
    """One axis at a time the mixer is the vehicle file's per-axis table."""
    tables = ThrustMap(sub.thrust_map.full_scale, sub.thrust_map.tables)
    for axis in range(4):
        for v in sub.thrust_map.tables[axis][0]:  # at the table's points (it is straight between them)
            n = np.zeros(4)
            n[axis] = v
            assert mixer.force(n)[axis] == pytest.approx(tables.force(n)[axis], rel=1e-3, abs=1e-9)
            assert np.count_nonzero(np.abs(mixer.force(n)) > 1e-9) <= 1


def test_combined_commands_are_not_the_sum_of_the_axes(mixer):
    """The coupling the per-axis table missed: yaw demand 0.1 at surge 0.3 makes 8 |f| 12.87 y = 3.1 N m
    (alone it makes 0.51 N m), by ArduSub's own numbers."""
    n = np.array([0.3, 0.0, 0.0, 0.1])
    made = mixer.force(n)
    assert made[3] == pytest.approx(ardusub_oracle(thrust.to_rc_channels(n))[3], abs=1e-3)
    assert made[3] == pytest.approx(2 * 12.87 * ((0.4**2) - (0.2**2)), rel=1e-9)  # q(y+f) + q(y-f), o = +-y +-f
    assert mixer.force(np.array([0.0, 0.0, 0.0, 0.1]))[3] == pytest.approx(4 * 12.87 * 0.1**2)  # alone: 0.51 N m


@settings(max_examples=300, deadline=None)
@given(demands)
def test_round_trip_of_a_reachable_force(mixer, n):
    """For any force the thrusters make with none saturated (the coupling limit may act), the solve
    finds inputs that make it: exactly on the smooth curve it solves, within the deadzone's loss through
    the real one. (Every force within the vehicle's thrust limits is such a force.)"""
    for _ in range(5):  # scaled until no output saturates (the coupling limit shifts them as n shrinks)
        peak = float(np.max(np.abs(mixer._columns(n).sum(axis=1)))) / 0.98
        if peak <= 1.0:
            break
        n = n / peak
    assume(peak <= 1.0)
    tau = mixer._smooth(n)[0]
    got = mixer.demand(tau)
    assert np.all(np.abs(got) <= 1.0)
    smooth = mixer._smooth(got)[0]
    assert np.all(np.abs(smooth - tau) <= 1e-6 * mixer.full_scale), (tau, got, smooth)
    assert np.all(np.abs(mixer.force(got) - tau) <= mixer.deadzone_loss + 1e-6 * mixer.full_scale)


@settings(max_examples=300, deadline=None)
@given(forces, st.sampled_from([1.0, 0.5, 0.1]))
def test_bounded_finite_deterministic(mixer, tau, bound):
    got = mixer.demand(tau, bound)
    assert np.all(np.isfinite(got)) and np.all(np.abs(got) <= bound)
    again = Mixer(mixer.motors, mixer.factors, mixer.thrust, mixer.yaw_arm, mixer.deadzone).demand(tau, bound)
    assert np.array_equal(got, again)
    if not np.any(np.where(np.isfinite(tau), tau, 0.0)):
        assert np.all(got == 0.0)


def test_beyond_reach_is_the_nearest_reachable(mixer):
    """A force beyond reach: no input in the box (a grid of them) comes nearer, weighted by full scale."""
    grid = np.stack(np.meshgrid(*[np.linspace(-1, 1, 9)] * 4, indexing="ij"), axis=-1).reshape(-1, 4)
    made = np.array([mixer._smooth(n)[0] for n in grid])
    w = 1.0 / mixer.full_scale
    for tau in (np.array([400.0, 0, 0, 0]), np.array([150.0, 0, 0, 40.0]), np.array([0, -300.0, 120.0, 0]),
                np.array([200.0, 200.0, -200.0, 60.0])):
        got = mixer.demand(tau)
        cost = float(np.sum(((mixer._smooth(got)[0] - tau) * w) ** 2))
        best = float(np.min(np.sum(((made - tau) * w) ** 2, axis=1)))
        assert cost <= best + 1e-9, (tau, got, cost, best)
    assert np.array_equal(mixer.demand(np.array([1e6, 0, 0, 0])), [1.0, 0, 0, 0])


def test_coupling_limits_the_rear_thrusters(mixer):
    """Forward with much throttle: ArduSub limits the rear pair to 1 - K |throttle|; the solve knows."""
    n = np.array([0.6, 0.0, -0.7, 0.0])  # 0.7 up: the rear pair at most 0.3 forward
    np.testing.assert_allclose(mixer.force(n), ardusub_oracle(thrust.to_rc_channels(n)), atol=1e-3)
    tau = np.array([40.0, 0.0, -45.0, 0.0])
    got = mixer.demand(tau)
    np.testing.assert_allclose(mixer.force(got), tau, atol=1e-6 * 205.92)
    assert got[0] > math.sqrt(40.0 / 205.92) + 0.05  # more forward input than the uncoupled square root


@pytest.mark.parametrize("speed", [0.0, 0.3])
def test_rc_override_makes_the_force_through_ardusub(sub, speed):
    """The companion's RC override for forces within the limits, decoded by the oracle: within one step
    of every input and the deadzone's loss. The per-axis table (the previous encoder) misses by far more."""
    m = sub.thrust_map
    rng = np.random.default_rng(5)
    lim = sub.thrust_limit_array
    step = thrust.encoding_by_name("rc_override").step(m)
    worst_table = 0.0
    tables = ThrustMap(m.full_scale, m.tables)
    for tau in rng.uniform(-lim, lim, size=(200, 4)):
        tau[0] = tau[0] * (1 - speed) + speed * lim[0]  # with speed: mostly surging, as in a survey leg
        chans = thrust.to_rc_channels(thrust.normalise(tau, m))
        assert np.all(np.abs(ardusub_oracle(chans) - tau) <= step + m.mixer.deadzone_loss + 1e-6), tau
        worst_table = max(worst_table, float(np.max(np.abs(
            (ardusub_oracle(thrust.to_rc_channels(thrust.normalise(tau, tables))) - tau) / lim))))
    assert worst_table > 0.2  # 20 % of a limit off somewhere with the per-axis inverse


def test_the_outputs_send_the_mixers_inputs(sub):
    """RC override and MANUAL_CONTROL (ArduSub's joystick gain 0.5) carry the solved inputs; over
    MANUAL_CONTROL the solve stays within the gain, so what is out of reach there is the nearest."""
    m = sub.thrust_map
    tau = np.array([30.0, -5.0, 20.0, 3.0])
    rc = RcOverrideOutput(CapturedEndpoint(), (1, 1), m, dither=False)
    rc.send(tau)
    chans = [getattr(rc.ep.sent[-1], f"chan{i}_raw") for i in range(1, 19)]
    assert chans == thrust.to_rc_channels(m.mixer.demand(tau))
    mc = ManualControlOutput(CapturedEndpoint(), (1, 1), m, dither=False, gain=0.5)
    big = np.array([50.0, 8.0, 50.0, 4.5])  # beyond reach at half the inputs
    mc.send(big)
    msg = mc.ep.sent[-1]
    applied = thrust.from_manual_control_gained(msg.x, msg.y, msg.z, msg.r, 0.5)
    np.testing.assert_allclose(applied, m.mixer.demand(big, 0.5), atol=2e-3)
    assert np.all(np.abs(applied) <= 0.5 + 1e-9)


# ----- the vehicle file's [mixer] ---------------------------------------------------------------
def _with(data: dict, **mixer) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    out["mixer"] = {**out["mixer"], **mixer}
    return out


@pytest.fixture(scope="module")
def raw() -> dict:
    return read_toml(resolve_vehicle("ardusub-sitl"))


@pytest.mark.parametrize("change, key, words", [
    ({"colour": "red"}, "mixer.colour", "unknown key"),
    ({"frame": "vectored_6dof"}, "mixer.frame", "vectored"),
    ({"thrust": -1.0}, "mixer.thrust", "> 0"),
    ({"thrust": 5.0}, "mixer.thrust", "short of limits.thrust.x"),
    ({"deadzone": 0.9}, "mixer.deadzone", "<= 0.5"),
    ({"yaw_arm": "far"}, "mixer.yaw_arm", "expected a number"),
    ({"fv_coupling": -0.5}, "mixer.fv_coupling", ">= 0"),
])
def test_bad_mixer_sections_name_file_and_key(raw, change, key, words):
    with pytest.raises(ConfigError) as exc:
        VehicleParams.from_mapping(_with(raw, **change), "x.toml")
    assert str(exc.value).startswith(f"x.toml: {key}:") and words in str(exc.value), str(exc.value)


def test_a_mixer_needs_the_thrusters_factors(raw):
    data = {k: v for k, v in raw.items() if k != "thrusters"}
    with pytest.raises(ConfigError, match=r"x\.toml: mixer: needs the motors' factors"):
        VehicleParams.from_mapping(data, "x.toml")


def test_mixer_rejects_impossible_factors():
    with pytest.raises(MixerError, match="no motor drives axis n"):
        Mixer((0, 1), ((1.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)), 10.0, 0.2)
    with pytest.raises(MixerError, match="strictly increasing"):
        Mixer((1, 0), ((1.0, 1.0, 0.0, 1.0), (0.0, 0.0, 1.0, 0.0)), 10.0, 0.2)


def test_full_scale_is_the_force_of_a_pure_demand_for_any_factors():
    """Factors other than +-1 (a 45-degree frame's 0.7): full scale is what a pure demand +1 makes, and
    a reachable force still round-trips."""
    m = Mixer((0, 1, 2, 3), ((0.7, 0.7, 0.0, 1.0), (0.7, -0.7, 0.0, -1.0), (0.0, 0.0, 1.0, 0.0),
                             (0.0, 0.0, 1.0, 0.0)), 40.0, 0.2)
    np.testing.assert_allclose(m.full_scale, [m.force(np.eye(4)[i])[i] for i in range(4)], rtol=1e-12)
    tau = m.force(np.array([0.2, -0.1, 0.3, 0.05]))
    np.testing.assert_allclose(m.force(m.demand(tau)), tau, atol=1e-6 * float(np.max(m.full_scale)))
