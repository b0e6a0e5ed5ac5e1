"""Thrust encodings: conventions, round trips within one quantisation step, no out-of-range output."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.link import thrust

FS = np.array([200.0, 25.0, 180.0, 100.0])
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
demands = st.lists(any_float, min_size=4, max_size=4)


def test_ardusub_channel_conventions():
    # Forward, right, heave *down* and clockwise yaw at half scale.
    ch = thrust.to_rc_channels(np.array([0.5, 0.5, 0.5, 0.5]))
    assert ch[4] == 1700 and ch[5] == 1700  # ch5 forward, ch6 lateral
    assert ch[2] == 1300  # ch3 throttle is up: a downward force is below neutral
    assert ch[3] == 1700  # ch4 yaw
    assert ch[0] == ch[1] == 1500 and ch[6] == thrust.RC_IGNORE
    x, y, z, r = thrust.to_manual_control(np.array([1.0, -1.0, 1.0, 0.0]))
    assert (x, y, z, r) == (1000, -1000, 0, 0)  # z in 0..1000, 500 neutral, up


@given(demands)
def test_every_encoding_stays_in_range(values):
    n = thrust.normalise(np.array(values), FS)
    assert np.all(np.abs(n) <= 1.0) and np.all(np.isfinite(n))
    ch = thrust.to_rc_channels(np.array(values))
    assert all(thrust.PWM_MIN <= ch[c - 1] <= thrust.PWM_MAX for c in thrust.RC_CHANNELS)
    x, y, z, r = thrust.to_manual_control(np.array(values))
    assert all(-1000 <= v <= 1000 for v in (x, y, r)) and 0 <= z <= 1000
    raw = thrust.to_raw_command(np.array(values))
    assert all(-8191 <= v <= 8191 for v in raw)


@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4))
def test_round_trips_within_one_step(values):
    n = np.array(values)
    back = thrust.from_rc_channels(thrust.to_rc_channels(n), np.zeros(4))
    assert np.max(np.abs(back - n)) <= 0.5 / thrust.PWM_SPAN + 1e-12
    back = thrust.from_manual_control(*thrust.to_manual_control(n))
    assert np.max(np.abs(back - n)) <= 0.5 / 500 + 1e-12  # z has 500 steps per side
    back = thrust.from_raw_command(thrust.to_raw_command(n))
    assert np.max(np.abs(back - n)) <= 0.5 / thrust.RAW_SPAN + 1e-12


def test_ignore_and_release_fields():
    prev = np.array([0.3, -0.2, 0.1, 0.4])
    chans = [thrust.RC_IGNORE] * 18
    assert np.array_equal(thrust.from_rc_channels(chans, prev), prev)
    chans[4] = thrust.RC_RELEASE
    out = thrust.from_rc_channels(chans, prev)
    assert out[0] == 0.0 and np.array_equal(out[1:], prev[1:])


def test_force_mapping_uses_full_scale():
    tau = np.array([100.0, -12.5, 90.0, 50.0])
    assert np.allclose(thrust.denormalise(thrust.normalise(tau, FS), FS), tau)
    assert np.allclose(thrust.normalise(tau * 10, FS), np.sign(tau))  # saturates
    q = thrust.quantisation(FS)
    assert np.allclose(q["rc_override"], FS / 400)


@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4), st.integers(2, 16))
def test_error_feedback_mean_is_within_a_fraction_of_a_step(values, k):
    n = np.array(values)
    q = thrust.ErrorFeedback(np.full(4, 400.0))
    sent = np.array([q(n) for _ in range(k)])
    assert np.all(np.abs(sent) <= 1.0)
    assert np.all(np.abs(np.round(sent * 400) - sent * 400) < 1e-9)  # every value is a whole step
    assert np.max(np.abs(sent.mean(axis=0) - n)) <= 1.0 / (400 * k) + 1e-12


gains = st.floats(0.1, 1.0)  # ArduSub keeps its joystick gain in [0.1, 1]


@given(demands, gains)
def test_manual_control_through_the_joystick_gain(values, gain):
    """ArduSub multiplies MANUAL_CONTROL by its joystick gain: sent as demand / gain, the fields never go
    past +-1000, what ArduSub applies is never more than was intended (up to half a step of the fields),
    is what was intended where the gain reaches it, and the gain's own fraction of full thrust beyond."""
    n = np.clip(np.where(np.isfinite(values), values, 0.0), -1.0, 1.0)
    x, y, z, r = thrust.to_manual_control_gained(np.array(values), gain)
    assert all(-1000 <= v <= 1000 for v in (x, y, r)) and 0 <= z <= 1000
    applied = thrust.from_manual_control_gained(x, y, z, r, gain)
    half_step = 0.5 * gain / np.array([1000.0, 1000.0, 500.0, 1000.0]) + 1e-12
    assert np.all(np.abs(applied) <= np.abs(n) + half_step)
    reach = thrust.manual_control_reach(gain)
    inside = np.abs(n) <= reach
    assert np.all(np.abs(applied - n)[inside] <= half_step[inside])
    assert np.allclose(applied[~inside], np.sign(n[~inside]) * reach)
