"""MAVLink mission items -> path phases: geometry, limits, refusals, runner events, live streams."""

import math

import numpy as np
import pytest

from companion.core import plan
from companion.core.dynamics import Dynamics
from companion.core.mission import Mission, MissionRunner, phase_kind
from companion.core.plan import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_LOCAL_NED,
    MissionItem,
    Origin,
    PlanError,
    PlanLimits,
    check_item,
    check_point,
    compile_items,
    geodetic_to_ned,
    ned_to_geodetic,
)
from companion.core.references import (
    PathOrbit,
    PathPoint,
    PathReference,
    PathSpec,
    SetpointSpec,
    StreamSpec,
    TrajectoryStream,
)

WP, TURNS, TIME = MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_TIME
SPEED = MAV_CMD_DO_CHANGE_SPEED
LIMITS = PlanLimits()
DT = 0.01


def item(seq, command=WP, x=0.0, y=0.0, z=0.0, p1=0.0, p2=0.0, p3=0.0, p4=0.0, frame=MAV_FRAME_LOCAL_NED):
    return MissionItem(seq, frame, command, 0, 1, p1, p2, p3, p4, x, y, z)


def numbered(*specs):
    """Items from (command, kwargs) pairs, numbered from 0 (item 0 = home at the origin)."""
    return [item(0, WP, 0.0, 0.0, 0.0)] + [item(i + 1, cmd, **kw) for i, (cmd, kw) in enumerate(specs)]


# A survey: two pass-through waypoints, a speed change, a descending orbit, a stop with a hold, a waypoint,
# a loiter-time stop and a trailing (no-op) speed change.
MISSION = numbered(
    (WP, dict(x=10, y=0, z=2)),
    (WP, dict(x=10, y=10, z=4)),
    (SPEED, dict(p2=0.7)),
    (TURNS, dict(x=30, y=10, z=4, p1=2.5, p3=5.0)),
    (WP, dict(x=40, y=-10, z=10, p1=5.0)),
    (WP, dict(x=20, y=-20, z=5, p2=1.0)),
    (TIME, dict(x=0, y=0, z=1, p1=3.0)),
    (SPEED, dict(p2=-1)),
)


def pos(it):
    return np.array([it.x, it.y, it.z], dtype=float)


@pytest.fixture(scope="module")
def compiled(params):
    return compile_items(MISSION, params, LIMITS, None, name="survey")


@pytest.fixture(scope="module")
def flown(compiled):
    """Each phase's reference from the previous stop (as compile_items checks it), sampled every DT."""
    out = []
    start = np.asarray(compiled.start_position)
    for spec in compiled.phases:
        ref = PathReference(spec, start, 0.0)
        tau = np.arange(0.0, ref.duration_s + DT, DT)
        out.append((spec, ref, tau, ref.states(tau, 0.0)))
        start = ref.end
    return out


def world_velocity(S):
    c, s = np.cos(S[:, 3]), np.sin(S[:, 3])
    return np.column_stack([c * S[:, 4] - s * S[:, 5], s * S[:, 4] + c * S[:, 5], S[:, 6]])


# ----- compilation and geometry --------------------------------------------------------------------
def test_items_compile_into_phases_ending_at_stops(compiled):
    stops = [it for it in MISSION[1:] if it.command == TIME or (it.command == WP and it.param1 > 0)]
    assert [p.item for p in compiled.phases] == [it.seq for it in stops]
    assert all(phase_kind(p) == "trajectory" for p in compiled.phases)
    # Every item 1..n-1 belongs to exactly one phase, in order.
    assert [s for p in compiled.phases for s in p.items] == [it.seq for it in MISSION[1:]]
    assert compiled.phases[0].hold_s == MISSION[5].param1 and compiled.phases[1].hold_s == MISSION[7].param1
    assert compiled.phases[0].tolerance == LIMITS.acceptance_m  # param2 0: the default
    orbit = compiled.phases[0].elements[2]
    assert isinstance(orbit, PathOrbit) and orbit.seq == 4 and orbit.speed == MISSION[3].param2
    assert compiled.phases[0].elements[0].speed == LIMITS.speed
    assert compiled.start_position == (0.0, 0.0, 0.0)  # home is a valid point


def test_reference_starts_and_ends_at_rest_at_the_points(flown, compiled):
    start = np.asarray(compiled.start_position)
    for spec, _ref, _tau, S in flown:
        assert np.allclose(S[0, :3], start) and np.allclose(S[-1, :3], spec.elements[-1].position)
        assert np.allclose(S[[0, -1], 4:8], 0.0)
        start = S[-1, :3]


def test_reference_passes_through_each_pass_through_waypoint(flown):
    for spec, ref, _tau, S in flown:
        marks = dict((seq, t) for t, seq in ref.marks)
        for el in spec.elements[:-1]:
            if isinstance(el, PathPoint):
                p = np.asarray(el.position)
                assert np.linalg.norm(S[:, :3] - p, axis=1).min() < 0.01
                at = ref.states(np.array([marks[el.seq]]), 0.0)[0]
                assert np.linalg.norm(at[:3] - p) < 1e-6
                assert at[4] > 0.05  # passed, not stopped at


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_orbit_centre_radius_turns_direction_and_depth(params, sign):
    turns, radius = 2.5, 5.0
    items = numbered((WP, dict(x=10, y=0, z=2)), (TURNS, dict(x=30, y=10, z=4, p1=turns, p3=sign * radius)),
                     (WP, dict(x=40, y=-10, z=10)))
    mission = compile_items(items, params, LIMITS, None)
    spec = mission.phases[0]
    ref = PathReference(spec, np.asarray(mission.start_position), 0.0)
    seq, t0, t1 = ref.element_times[1]
    assert seq == 2
    tau = np.linspace(t0, t1, 20001)
    S = ref.states(tau, 0.0)
    centre = pos(items[2])
    dist = np.hypot(S[:, 0] - centre[0], S[:, 1] - centre[1])
    assert np.abs(dist - radius).max() < 0.01
    swept = np.unwrap(np.arctan2(S[:, 1] - centre[1], S[:, 0] - centre[0]))
    assert (swept[-1] - swept[0]) / (2 * np.pi) == pytest.approx(sign * turns, abs=1e-3)
    assert np.all(sign * np.diff(swept) > 0)  # positive radius: clockwise from above, psi increasing
    assert (S[-1, 3] - S[0, 3]) / (2 * np.pi) == pytest.approx(sign * turns, abs=1e-3)
    assert np.all(sign * S[:, 7] > 0)
    # Depth: the item's at entry, the next navigation item's after the turns, monotone in between.
    assert S[0, 2] == pytest.approx(items[2].z, abs=1e-6) and S[-1, 2] == pytest.approx(items[3].z, abs=1e-6)
    assert np.all(np.diff(S[:, 2]) >= -1e-9)
    # Entered along the circle's tangent: the heading at entry is the tangent direction of the orbit.
    phi = math.atan2(S[0, 1] - centre[1], S[0, 0] - centre[0])
    assert math.remainder(S[0, 3] - (phi + sign * np.pi / 2), 2 * np.pi) == pytest.approx(0.0, abs=1e-3)
    # Left tangentially toward the next point: the line from the exit point to it is tangent to the circle.
    _, t_end, _ = ref.element_times[2]
    after = ref.states(np.linspace(t1, t_end, 4001), 0.0)
    off = np.hypot(after[:, 0] - centre[0], after[:, 1] - centre[1])
    leave = int(np.flatnonzero(off > radius + 1e-6)[0])
    to_next = pos(items[3])[:2] - after[leave, :2]
    heading = np.array([np.cos(after[leave, 3]), np.sin(after[leave, 3])])
    assert to_next @ heading / np.linalg.norm(to_next) > 1 - 1e-4


def test_limits_sway_and_acceleration(flown, params):
    f = LIMITS.speed_fraction
    u_max, _, w_max, r_max = params.speed_limits
    for _spec, _ref, _tau, S in flown:
        assert np.abs(S[:, 5]).max() < 1e-12  # sway v_d = 0 by construction
        assert S[:, 4].min() >= 0 and S[:, 4].max() <= f * u_max + 1e-9
        assert np.abs(S[:, 6]).max() <= f * w_max + 1e-9
        assert np.abs(S[:, 7]).max() <= f * r_max + 1e-9
        speed = np.hypot(S[:, 4], S[:, 6])
        assert np.abs(np.diff(speed)).max() / DT <= LIMITS.accel * (1 + 1e-6)


def test_reference_is_c1(flown):
    for _spec, _ref, _tau, S in flown:
        vel = world_velocity(S)
        step = np.linalg.norm(np.diff(S[:, :3], axis=0), axis=1)
        top = np.maximum(np.linalg.norm(vel[1:], axis=1), np.linalg.norm(vel[:-1], axis=1))
        assert np.all(step <= top * DT * (1 + 1e-3) + 1e-9)
        # The velocity is the derivative of the position (trapezoid rule over a step) ...
        assert np.abs(np.diff(S[:, :3], axis=0) - 0.5 * (vel[1:] + vel[:-1]) * DT).max() < 1e-3 * DT
        # ... and it does not jump: a 0.1 rad kink at 0.5 m/s would be a 0.05 m/s jump.
        assert np.linalg.norm(np.diff(vel, axis=0), axis=1).max() < 0.5 * DT
        assert np.abs(np.diff(S[:, 3])).max() < 0.7853981633974483 * DT * 1.01  # heading continuous


def test_feed_forward_thrust_within_fraction(flown, params):
    dyn = Dynamics(params)
    for _spec, ref, _tau, _S in flown:
        tau = np.arange(0.0, ref.duration_s, plan.CHECK_STEP_S)
        S = ref.states(tau, 0.0)
        ff = dyn.inverse(S, np.gradient(S[:, 4:8], tau, axis=0))
        assert np.all(np.abs(ff) <= LIMITS.thrust_fraction * params.thrust_limit_array)


def _leg_speeds(items, params):
    mission = compile_items(items, params, LIMITS, None)
    ref = PathReference(mission.phases[0], np.asarray(mission.start_position), 0.0)
    tau = np.arange(0.0, ref.duration_s, 0.05)
    S = ref.states(tau, 0.0)
    speed, x = np.hypot(S[:, 4], S[:, 6]), S[:, 0]
    return speed[(x > 40) & (x < 55)], speed[(x > 70) & (x < 85)]


def test_change_speed_nan_keeps_and_minus_two_restores_the_speed(params):
    """MAVLink's "unchanged/default" values: NaN (as MAVSDK and QGroundControl leave unset fields) and -1
    keep the speed in force, -2 goes back to the mission's default; NaN in param1/3/4 is accepted."""
    slow = 0.3
    for unchanged in (math.nan, -1.0):
        items = numbered((WP, dict(x=30, y=0, z=2)), (SPEED, dict(p2=slow, p3=math.nan, p4=math.nan)),
                         (WP, dict(x=60, y=0, z=2)), (SPEED, dict(p1=math.nan, p2=unchanged)),
                         (WP, dict(x=90, y=0, z=2, p4=math.nan)))
        leg2, leg3 = _leg_speeds(items, params)
        assert np.allclose(leg2, slow, atol=1e-6) and np.allclose(leg3, slow, atol=1e-6)
    items = numbered((WP, dict(x=30, y=0, z=2)), (SPEED, dict(p2=slow)), (WP, dict(x=60, y=0, z=2)),
                     (SPEED, dict(p2=-2.0)), (WP, dict(x=90, y=0, z=2)))
    leg2, leg3 = _leg_speeds(items, params)
    assert np.allclose(leg2, slow, atol=1e-6) and np.allclose(leg3, LIMITS.speed, atol=1e-6)


def test_change_speed_sets_the_cruise_speed(params):
    slow = 0.3
    items = numbered((WP, dict(x=30, y=0, z=2)), (SPEED, dict(p2=slow)), (WP, dict(x=60, y=0, z=2)))
    mission = compile_items(items, params, LIMITS, None)
    ref = PathReference(mission.phases[0], np.asarray(mission.start_position), 0.0)
    (t_mark, seq), (t_speed, seq_speed) = ref.marks
    assert (seq, seq_speed) == (1, 2) and t_speed == t_mark  # the change takes effect at item 1
    tau = np.arange(0.0, ref.duration_s, 0.05)
    S = ref.states(tau, 0.0)
    speed = np.hypot(S[:, 4], S[:, 6])
    x = S[:, 0]
    leg1 = (x > 5) & (x < 20)
    leg2 = (x > 40) & (x < 55)
    assert np.allclose(speed[leg1], LIMITS.speed, atol=1e-6)
    assert np.allclose(speed[leg2], slow, atol=1e-6)
    # A speed change before ``first`` still applies.
    later = compile_items(items, params, LIMITS, None, first=3)
    assert later.phases[0].elements[0].speed == slow and later.phases[0].items == (3,)
    assert later.start_position == tuple(pos(items[1]))  # nominal start: the last point before ``first``


def test_dive_then_go_turns_on_the_spot_without_swinging(params):
    """A pure depth change followed by a horizontal leg: a corner (stop, turn, go), no swing backwards."""
    items = numbered((WP, dict(x=0, y=0, z=10)), (WP, dict(x=10, y=0, z=10)))
    mission = compile_items(items, params, LIMITS, None)
    start_psi = np.pi / 2
    ref = PathReference(mission.phases[0], np.zeros(3), start_psi)
    tau = np.arange(0.0, ref.duration_s + DT, DT)
    S = ref.states(tau, start_psi)
    assert np.abs(S[:, 1]).max() < 1e-9 and S[:, 0].min() > -1e-9
    diving = S[:, 2] < 10 - 1e-6
    assert np.allclose(S[diving, 3], start_psi)  # heading held while the tangent is vertical
    assert np.allclose(S[-1, 3], 0.0, atol=1e-9)  # then along the leg
    assert np.abs(S[:, 7]).max() <= LIMITS.speed_fraction * params.speed_limits[3] + 1e-9
    turning = np.abs(S[:, 7]) > 1e-6
    assert np.allclose(S[turning, 4:7], 0.0)  # the turn is on the spot


def random_items(rng, n):
    items = [item(0)]
    for k in range(1, n):
        cmd = rng.choice([WP, WP, WP, TURNS, TIME, SPEED])
        x, y, z = rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(0, 20)
        if cmd == TURNS:
            items.append(item(k, TURNS, x, y, z, p1=rng.uniform(0.2, 3), p3=rng.choice([-1, 1]) * rng.uniform(0.5, 8)))
        elif cmd == SPEED:
            items.append(item(k, SPEED, p2=rng.uniform(0.1, LIMITS.speed_fraction)))
        elif cmd == TIME:
            items.append(item(k, TIME, x, y, z, p1=rng.uniform(0, 5)))
        else:
            items.append(item(k, WP, x, y, z, p1=rng.choice([0.0, 0.0, 2.0])))
    return items


def test_random_missions_are_flyable_or_refused(params):
    """Reversals, orbits next to orbits, starts inside circles, steep helices: a C1 reference within the
    limits, or a PlanError; and the runner reaches every item once."""
    rng = np.random.default_rng(7)
    f = LIMITS.speed_fraction
    u_max, _, w_max, r_max = params.speed_limits
    flown_missions = 0
    for _ in range(25):
        items = random_items(rng, int(rng.integers(2, 8)))
        try:
            mission = compile_items(items, params, LIMITS, None)
        except PlanError as exc:
            assert exc.result == plan.MAV_MISSION_INVALID and "no navigation item" in exc.message
            continue
        flown_missions += 1
        start, psi0 = np.asarray(mission.start_position), rng.uniform(-np.pi, np.pi)
        for spec in mission.phases:
            ref = PathReference(spec, start, psi0)
            tau = np.arange(0.0, ref.duration_s + 0.04, 0.02)
            S = ref.states(tau, psi0)
            assert np.all(np.isfinite(S)) and np.abs(S[:, 5]).max() < 1e-12
            assert S[:, 4].max() <= f * u_max + 1e-9 and np.abs(S[:, 6]).max() <= f * w_max + 1e-9
            assert np.abs(S[:, 7]).max() <= f * r_max + 1e-9
            assert np.linalg.norm(np.diff(world_velocity(S), axis=0), axis=1).max() < 0.5 * 0.02
            assert np.allclose(S[-1, :3], spec.elements[-1].position if isinstance(spec.elements[-1], PathPoint)
                               else ref.end)
            start, psi0 = ref.end, S[-1, 3]
        x0 = np.zeros(8)
        x0[:3] = mission.start_position
        runner, events, _, _ = drive(mission, x0, T=1.0)
        assert runner.finished and not runner.failed
        assert [e.item for e in events if e.kind == "reached"] == [it.seq for it in items[1:]]
    assert flown_missions >= 20


# ----- refusals ----------------------------------------------------------------------------------
def refused(items, params, origin=None, limits=LIMITS):
    with pytest.raises(PlanError) as info:
        compile_items(items, params, limits, origin)
    return info.value


@pytest.mark.parametrize(
    ("bad", "result", "words"),
    [
        (item(2, 22, 5, 5, 2), plan.MAV_MISSION_UNSUPPORTED, ["not supported", "command 22"]),
        (item(2, WP, 5, 5, 2, frame=4), plan.MAV_MISSION_UNSUPPORTED_FRAME, ["frame 4"]),
        (item(2, WP, math.nan, 5, 2), plan.MAV_MISSION_INVALID_PARAM5_X, ["x", "nan"]),
        (item(2, WP, 5, math.inf, 2), plan.MAV_MISSION_INVALID_PARAM6_Y, ["y", "inf"]),
        (item(2, WP, 5, 5, math.nan), plan.MAV_MISSION_INVALID_PARAM7, ["z", "nan"]),
        (item(2, WP, 5, 5, 2, p1=math.nan), plan.MAV_MISSION_INVALID_PARAM1, ["hold", "nan"]),
        (item(2, WP, 5, 5, 2, p1=-1), plan.MAV_MISSION_INVALID_PARAM1, ["hold", "-1"]),
        (item(2, WP, 5, 5, 2, p2=-0.5), plan.MAV_MISSION_INVALID_PARAM2, ["acceptance", "-0.5"]),
        (item(2, WP, 5, 5, LIMITS.max_depth_m + 50), plan.MAV_MISSION_INVALID_PARAM7,
         [f"{LIMITS.max_depth_m + 50:.2f}", f"{LIMITS.max_depth_m:g}"]),
        (item(2, WP, 5, 5, LIMITS.min_depth_m - 3), plan.MAV_MISSION_INVALID_PARAM7,
         [f"{LIMITS.min_depth_m - 3:.2f}", "min_depth_m"]),
        (item(2, WP, LIMITS.max_range_m + 1000, 0, 2), plan.MAV_MISSION_INVALID_PARAM5_X,
         [f"{LIMITS.max_range_m + 1000:.0f}", f"{LIMITS.max_range_m:g}"]),
        (item(2, TURNS, 5, 5, 2, p1=2, p3=0), plan.MAV_MISSION_INVALID_PARAM3, ["radius 0"]),
        (item(2, TURNS, 5, 5, 2, p1=0, p3=3), plan.MAV_MISSION_INVALID_PARAM1, ["turns 0"]),
        (item(2, TURNS, 5, 5, 2, p1=-1, p3=3), plan.MAV_MISSION_INVALID_PARAM1, ["turns -1"]),
        (item(2, TURNS, 5, 5, 2, p1=1, p3=math.nan), plan.MAV_MISSION_INVALID_PARAM3, ["radius", "nan"]),
        (item(2, TURNS, LIMITS.max_range_m - 10, 0, 2, p1=1, p3=20), plan.MAV_MISSION_INVALID_PARAM3,
         ["orbit", f"{LIMITS.max_range_m:g}"]),
        (item(2, SPEED, p2=0.9), plan.MAV_MISSION_INVALID_PARAM2, ["0.9", "u_max"]),
        (item(2, SPEED, p2=0.0), plan.MAV_MISSION_INVALID_PARAM2, ["speed 0"]),
        (item(2, SPEED, p2=math.inf), plan.MAV_MISSION_INVALID_PARAM2, ["speed", "inf"]),
        (item(2, SPEED, p1=2.0, p2=0.3), plan.MAV_MISSION_INVALID_PARAM1, ["speed type", "climb"]),
        (item(2, WP, 47.0, 8.0, -3, frame=MAV_FRAME_GLOBAL_RELATIVE_ALT_INT), plan.MAV_MISSION_DENIED,
         ["GPS_GLOBAL_ORIGIN"]),
        (item(2, WP, 47.0, 8.0, 397, frame=MAV_FRAME_GLOBAL), plan.MAV_MISSION_DENIED, ["GPS_GLOBAL_ORIGIN"]),
    ],
)
def test_refusals_give_the_result_code_and_name_the_item(params, bad, result, words):
    items = [item(0), item(1, WP, 3, 0, 1), bad, item(3, WP, 6, 0, 1)]
    if bad.command == SPEED and bad.param2 == 0.9:
        assert bad.param2 > LIMITS.speed_fraction * params.speed_limits[0]  # the case is what it says
    err = refused(items, params)
    assert err.result == result and err.seq == 2
    name = plan.COMMAND_NAMES.get(bad.command, f"command {bad.command}")
    assert str(err).startswith(f"item 2 ({name}): ")
    for word in words:
        assert word.lower() in err.message.lower(), (word, err.message)
    with pytest.raises(PlanError) as again:  # check_item alone says the same
        check_item(bad, LIMITS, params, None)
    assert again.value.result == result


def test_sequence_and_empty_refusals(params):
    items = [item(0), item(1, WP, 3, 0, 1), item(3, WP, 6, 0, 1)]
    err = refused(items, params)
    assert err.result == plan.MAV_MISSION_INVALID_SEQUENCE and err.seq == 3
    assert refused([item(0)], params).result == plan.MAV_MISSION_INVALID
    assert refused([], params).result == plan.MAV_MISSION_INVALID
    assert refused([item(0), item(1, SPEED, p2=0.4)], params).result == plan.MAV_MISSION_INVALID
    with pytest.raises(PlanError) as info:
        compile_items([item(0), item(1, WP, 3, 0, 1)], params, LIMITS, None, first=2)
    assert info.value.result == plan.MAV_MISSION_INVALID_SEQUENCE


def test_feed_forward_check_refuses_the_item_that_needs_too_much_thrust(params):
    fast = 0.7
    limits = PlanLimits(thrust_fraction=0.3)
    dyn = Dynamics(params)
    # Cruising at ``fast`` needs the surge damping force; more than 30 % of the surge limit by the model.
    cruise = dyn.inverse(np.array([0, 0, 0, 0, fast, 0, 0, 0.0]), np.zeros(4))[0]
    assert cruise > limits.thrust_fraction * params.thrust_limits[0]
    items = numbered((WP, dict(x=5, y=0, z=1)), (SPEED, dict(p2=fast)), (WP, dict(x=40, y=0, z=1)))
    err = refused(items, params, limits=limits)
    assert err.result == plan.MAV_MISSION_INVALID and err.seq == 3 and "surge" in err.message
    assert compile_items(items, params, PlanLimits(), None)  # the default fraction allows it


def test_check_point():
    assert check_point((1.0, 2.0, 3.0), LIMITS) is None
    assert "not finite" in check_point((math.nan, 0.0, 1.0), LIMITS)
    assert "max_depth_m" in check_point((0.0, 0.0, LIMITS.max_depth_m + 1), LIMITS)
    assert "max_range_m" in check_point((LIMITS.max_range_m, 1.0, 1.0), LIMITS)


def test_plan_limits_are_validated():
    for bad in (dict(speed=0), dict(accel=-1), dict(speed_fraction=1.5), dict(min_depth_m=5, max_depth_m=1)):
        with pytest.raises(ValueError):
            PlanLimits(**bad)


# ----- frames --------------------------------------------------------------------------------------
def test_geodetic_round_trip_and_scale():
    origin = Origin(47.3, 8.5, 412.0)
    for n, e, d in [(0.0, 0.0, 0.0), (1234.5, -987.6, 42.0), (-4000.0, 3000.0, 0.5)]:
        lat, lon, alt = ned_to_geodetic(n, e, d, origin)
        assert np.allclose(geodetic_to_ned(lat, lon, alt, origin), (n, e, d), atol=1e-6)
    a = plan.EARTH_RADIUS_M
    north, east, down = geodetic_to_ned(origin.lat_deg + 1e-3, origin.lon_deg + 1e-3, origin.alt_m - 7.0, origin)
    assert north == pytest.approx(a * math.radians(1e-3))
    assert east == pytest.approx(a * math.radians(1e-3) * math.cos(math.radians(origin.lat_deg)))
    assert down == pytest.approx(7.0)
    # Across the antimeridian.
    near = Origin(0.0, 179.9999)
    assert geodetic_to_ned(0.0, -179.9999, 0.0, near)[1] == pytest.approx(a * math.radians(2e-4))


def test_global_frames_give_the_same_point(params):
    origin = Origin(47.3, 8.5, 412.0)
    n, e, depth = 30.0, -12.0, 6.0
    lat, lon, alt = ned_to_geodetic(n, e, depth, origin)
    frames = [
        (MAV_FRAME_LOCAL_NED, n, e, depth),
        (MAV_FRAME_GLOBAL, lat, lon, alt),
        (MAV_FRAME_GLOBAL_INT, lat, lon, alt),
        (MAV_FRAME_GLOBAL_RELATIVE_ALT, lat, lon, -depth),
        (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, lat, lon, -depth),
    ]
    ends = []
    for frame, x, y, z in frames:
        items = [item(0), item(1, WP, x, y, z, frame=frame)]
        mission = compile_items(items, params, LIMITS, origin)
        ends.append(mission.phases[0].elements[-1].position)
    assert np.allclose(ends, [(n, e, depth)] * len(ends), atol=1e-6)


# ----- the runner --------------------------------------------------------------------------------
def drive(mission, x0, T=0.25, t_max=5000.0, follow=True):
    """Run the mission with the reference's own state as the vehicle's (or a vehicle that stays put)."""
    runner = MissionRunner(mission)
    x = np.asarray(x0, dtype=float).copy()
    events = list(runner.start(0.0, x))
    currents = [runner.current_item]
    kinds = []
    t = 0.0
    while not runner.finished and t < t_max:
        t += T
        events += runner.update(t, x)
        currents.append(runner.current_item)
        kinds.append((runner.index, runner.kind))
        if follow and not runner.finished:
            x = runner.reference_now(t, float(x[3]))
    return runner, events, currents, kinds


def test_runner_reports_each_item_once_in_order(compiled):
    x0 = np.zeros(8)
    x0[:3] = compiled.start_position
    runner, events, currents, kinds = drive(compiled, x0)
    assert runner.finished and not runner.failed
    reached = [e.item for e in events if e.kind == "reached"]
    assert reached == [it.seq for it in MISSION[1:]]
    assert [e.kind for e in events if e.kind != "reached"] == ["started", "completed"] * len(compiled.phases)
    # current_item: the next item not reached, never going back; None at the end.
    seen = [c for c in currents if c is not None]
    assert seen == sorted(seen) and seen[0] == 1 and currents[-1] is None
    # A stop is reached when it is done (as ArduPilot sends MISSION_ITEM_REACHED): at the phase's
    # completion, its hold after the arrival (the first tick holding the end point: the vehicle here
    # follows the reference exactly).
    T = 0.25
    for index, spec in enumerate(compiled.phases):
        t_reached = next(e.t for e in events if e.kind == "reached" and e.item == spec.item)
        t_done = next(e.t for e in events if e.kind == "completed" and e.item == spec.item)
        assert t_reached == t_done
        t_arrive = T * (1 + next(k for k, (i, kind) in enumerate(kinds) if i == index and kind == "setpoint"))
        assert spec.hold_s <= t_done - t_arrive < spec.hold_s + T + 1e-9
    # Trajectory while the path moves, set-point while holding its end.
    assert {k for _, k in kinds} == {"trajectory", "setpoint"}
    for index in range(len(compiled.phases)):
        seq = [k for i, k in kinds if i == index]
        assert seq[0] == "trajectory" and seq[-1] == "setpoint" and seq == sorted(seq, reverse=True)


def test_runner_horizon_references_for_a_path(compiled):
    runner = MissionRunner(compiled)
    x = np.zeros(8)
    runner.start(0.0, x)
    runner.update(30.0, x)
    ref, accel, now = runner.references(30.0, 40, 0.25, 0.0)
    assert ref.shape == (40, 8) and accel.shape == (40, 4) and np.all(np.isfinite(ref)) and np.all(np.isfinite(accel))
    assert np.allclose(now, runner.reference.states(np.array([30.0]), 0.0)[0])


def test_first_item_and_runner_current(params):
    mission = compile_items(MISSION, params, LIMITS, None, first=4)
    x0 = np.zeros(8)
    x0[:3] = mission.start_position
    runner, events, currents, _ = drive(mission, x0)
    assert currents[0] == 4
    assert [e.item for e in events if e.kind == "reached"] == [it.seq for it in MISSION[4:]]


def test_stop_not_reached_fails_after_the_timeout(params):
    limits = PlanLimits(timeout_s=5.0)
    mission = compile_items(numbered((WP, dict(x=6, y=0, z=1))), params, limits, None)
    ref = PathReference(mission.phases[0], np.zeros(3), 0.0)
    runner, events, _, _ = drive(mission, np.zeros(8), follow=False)
    assert runner.failed and events[-1].kind == "failed" and events[-1].item == 1
    assert ref.duration_s + limits.timeout_s <= events[-1].t < ref.duration_s + limits.timeout_s + 0.25 + 1e-9
    assert "not reached" in events[-1].reason


def test_setpoint_hold(params):
    target = (1.0, 2.0, 3.0)
    x = np.zeros(8)
    x[:3] = target
    for hold in (0.0, 4.0):
        mission = Mission("m", (SetpointSpec("sp", target, 0.5, 0.05, 0.1, 600.0, hold_s=hold, items=(7,)),))
        runner, events, _, _ = drive(mission, x, follow=False)
        done = next(e for e in events if e.kind == "completed")
        reached = next(e for e in events if e.kind == "reached")
        # At the target from the first update (t = 0.25 s); reached when done, after the hold.
        assert reached.item == 7 and reached.t == done.t and done.t - 0.25 == pytest.approx(hold)
    forever = Mission("m", (SetpointSpec("sp", target, 0.5, 0.05, 0.1, math.inf, hold_s=math.inf),))
    runner, events, _, _ = drive(forever, np.zeros(8), t_max=50.0, follow=False)
    assert not runner.finished and not runner.failed


def test_path_spec_alone(params):
    """A hand-built PathSpec (the runtime's go-to): marks in order, then the stop."""
    spec = PathSpec("goto", (PathPoint(11, (5.0, 5.0, 2.0), 0.4, also=(12,)), PathPoint(13, (10.0, 0.0, 2.0), 0.4)),
                    0.05, (0.8, 0.6, 0.6))
    runner, events, _, _ = drive(Mission("m", (spec,)), np.zeros(8))
    assert [e.item for e in events if e.kind == "reached"] == [11, 12, 13]


# ----- live trajectory streams ---------------------------------------------------------------------
CUBIC = np.array([[1.0, -2.0, 3.0], [0.3, 0.2, -0.1], [0.05, -0.04, 0.02], [-0.01, 0.006, 0.003]])


def cubic(t):
    t = np.asarray(t, dtype=float)[:, None]
    p = CUBIC[0] + CUBIC[1] * t + CUBIC[2] * t**2 + CUBIC[3] * t**3
    v = CUBIC[1] + 2 * CUBIC[2] * t + 3 * CUBIC[3] * t**2
    a = 2 * CUBIC[2] + 6 * CUBIC[3] * t
    return p, v, a


def test_stream_interpolates_a_cubic_exactly_and_extrapolates():
    stream = TrajectoryStream()
    times = np.array([0.0, 0.5, 1.2, 2.0])
    P, V, A = cubic(times)
    for t, p, v, a in zip(times, P, V, A):
        assert stream.push(t, p, v, a)
    assert not stream.push(1.9, P[0], V[0]) and not stream.push(2.0, P[0], V[0])
    assert stream.last_t == times[-1]
    assert stream.accel_mismatch() < 1e-9
    tau = np.concatenate([times, np.linspace(0.0, 2.0, 57)])
    S = stream.states(np.sort(tau), 0.0)
    p, v, _ = cubic(np.sort(tau))
    assert np.allclose(S[:, :3], p, atol=1e-12)
    assert np.allclose(world_velocity(S), v, atol=1e-12)
    assert np.allclose(S[:, 3], np.arctan2(v[:, 1], v[:, 0]))  # heading along the horizontal velocity
    assert np.allclose(S[:, 5], 0.0, atol=1e-12)
    # After the last sample: constant velocity for extrapolate_s, then the last extrapolated point.
    ahead = np.array([0.5, 1.0, stream.extrapolate_s, stream.extrapolate_s + 3.0])
    E = stream.states(times[-1] + ahead, 0.0)
    e = np.minimum(ahead, stream.extrapolate_s)[:, None]
    assert np.allclose(E[:, :3], P[-1] + V[-1] * e)
    assert np.allclose(world_velocity(E[:2]), V[-1]) and np.allclose(E[-1, 4:], 0.0)


def test_stream_keeps_the_last_samples_holds_heading_and_checks_accelerations():
    stream = TrajectoryStream(max_samples=16)
    for k in range(40):
        stream.push(0.1 * k, (0.1 * k, 0.0, 1.0), (1.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    assert len(stream) == 16 and stream.last_t == pytest.approx(3.9)
    assert stream.accel_mismatch() == pytest.approx(0.5)  # a straight line at constant speed has a = 0
    slow = TrajectoryStream()
    slow.push(0.0, (0.0, 0.0, 1.0), (0.0, 0.3, 0.0))
    slow.push(1.0, (0.0, 0.3, 1.0), (0.0, 0.0, 0.2))  # stops moving sideways, sinks
    S = slow.states(np.array([0.0, 1.0, 1.5]), 0.0)
    assert np.allclose(S[:, 3], np.pi / 2)  # heading held from the last horizontal motion


def test_stream_phase_never_completes():
    stream = TrajectoryStream()
    mission = Mission("live", (StreamSpec("live", stream),))
    runner = MissionRunner(mission)
    x = np.array([1.0, 2.0, 3.0, 0.4, 0, 0, 0, 0])
    runner.start(0.0, x)
    assert np.allclose(runner.reference_now(0.5, 0.4)[:4], x[:4])  # before any sample: where the vehicle was
    stream.push(1.0, (1.0, 2.0, 3.0), (0.2, 0.0, 0.0))
    for t in np.arange(0.25, 100.0, 0.25):
        assert runner.update(t, x) == []
    assert not runner.finished and runner.kind == "trajectory"
    ref, _, _ = runner.references(2.0, 10, 0.25, 0.0)
    assert np.all(np.isfinite(ref))
