"""Thrust tables (companion/core/thrustmap.py): the inverse map's properties, every encoder and the SITL's
decoder through a vehicle's table, ArduSub's joystick gain composed with it, bad tables refused by key."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR, load_vehicle, read_toml
from companion.core.mixer import MixedThrustMap
from companion.core.schema import ConfigError
from companion.core.thrustmap import TableError, ThrustMap, check_table
from companion.core.vehicle import VehicleParams
from companion.link import thrust
from companion.link.output import ManualControlOutput, RcOverrideOutput, transport
from tests.sitl_helpers import CapturedEndpoint

TABLE_VEHICLES = ("bluerov2-heavy", "ardusub-sitl")


def vehicle(name: str):
    return load_vehicle(CONFIG_DIR / "vehicles" / f"{name}.toml")


@st.composite
def tables(draw):
    """A valid axis table: demands -1..1 with a deadband [-a, b] at force 0, forces monotone, possibly
    flat (saturation) and asymmetric."""
    a = draw(st.floats(0.0, 0.3))
    b = draw(st.floats(0.0, 0.3))
    inner_neg = sorted(set(draw(st.lists(st.floats(-0.99, -0.31), max_size=5))))
    inner_pos = sorted(set(draw(st.lists(st.floats(0.31, 0.99), max_size=5))))
    demand = [-1.0, *inner_neg] + ([-a] if a > 0 else []) + ([0.0] if a == 0 or b == 0 else []) \
        + ([b] if b > 0 else []) + [*inner_pos, 1.0]
    demand = sorted(set(demand))
    steps_pos = draw(st.lists(st.floats(0.0, 50.0), min_size=len(inner_pos) + 1, max_size=len(inner_pos) + 1))
    steps_neg = draw(st.lists(st.floats(0.0, 50.0), min_size=len(inner_neg) + 1, max_size=len(inner_neg) + 1))
    steps_pos[-1] += 1.0  # the ends are off zero
    steps_neg[0] += 1.0
    force = []
    for d in demand:
        if d < -a or (a == 0 and d < 0):
            force.append(None)
        elif d <= b:
            force.append(0.0)
        else:
            force.append(None)
    neg = [i for i, d in enumerate(demand) if force[i] is None and d < 0]
    pos = [i for i, d in enumerate(demand) if force[i] is None and d > 0]
    acc = 0.0
    for i, s in zip(pos, steps_pos, strict=False):
        acc += s
        force[i] = acc
    acc = 0.0
    for i, s in zip(reversed(neg), reversed(steps_neg), strict=False):
        acc -= s
        force[i] = acc
    return tuple(demand), tuple(float(f) for f in force)


def _map(table) -> ThrustMap:
    return ThrustMap((1.0, 1.0, 1.0, 1.0), (table, None, None, None))


@settings(max_examples=200, deadline=None)
@given(tables(), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))
def test_inverse_is_monotone_bounded_and_exact_outside_the_deadband(table, f1, f2):
    m = _map(table)
    lo, hi = sorted((f1, f2))
    n_lo = m.demand(np.array([lo, 0, 0, 0]))[0]
    n_hi = m.demand(np.array([hi, 0, 0, 0]))[0]
    assert -1.0 <= n_lo <= n_hi <= 1.0  # monotone, never past full scale
    fwd, rev = m.forward[0], m.reverse[0]
    for f, n in ((lo, n_lo), (hi, n_hi)):
        made = m.force(np.array([n, 0, 0, 0]))[0]
        if -rev <= f <= fwd:  # within reach: the force is the one asked for
            assert made == pytest.approx(f, abs=1e-9 * max(1.0, abs(f)))
        else:  # beyond: full scale that way
            assert n == (1.0 if f > 0 else -1.0) and made == (fwd if f > 0 else -rev)


@given(tables())
def test_neutral_for_zero_and_non_finite(table):
    m = _map(table)
    assert np.all(m.demand(np.array([0.0, math.nan, math.inf, -math.inf])) == 0.0)
    assert np.all(m.force(np.array([math.nan, 0.0, 0.0, 0.0])) == 0.0)


def test_no_table_is_the_linear_map_of_full_scale():
    p = load_vehicle()  # the paper's (no table)
    assert p.thrust_table is None and p.thrust_map.is_linear
    tau = np.array([50.0, -30.0, 179.0, 1e9])
    assert np.array_equal(thrust.normalise(tau, p.thrust_map), thrust.normalise(tau, p.full_scale_array))
    for enc in thrust.ENCODING_TABLE:
        linear = thrust.round_trip(tau, enc, p.full_scale_array)
        assert np.array_equal(thrust.round_trip(tau, enc, p.thrust_map), linear)


@pytest.mark.parametrize("name", TABLE_VEHICLES)
def test_shipped_tables_reach_the_limits_and_every_encoding_makes_the_force(name):
    p = vehicle(name)
    m = p.thrust_map
    assert not m.is_linear and np.all(m.forward >= p.thrust_limit_array) and np.all(m.reverse >= p.thrust_limit_array)
    rng = np.random.default_rng(3)
    lim = p.thrust_limit_array
    # a mixer (ardusub-sitl's): the thrusters it leaves inside their deadzone lose at most this
    loss = m.mixer.deadzone_loss if isinstance(m, MixedThrustMap) else 0.0
    for tau in rng.uniform(-lim, lim, size=(200, 4)):
        for enc in thrust.ENCODING_TABLE:
            back = thrust.round_trip(tau, enc, m)
            # within one quantisation step of the steepest segment (the deadband's edge may be steeper)
            assert np.all(np.abs(back - tau) <= thrust.encoding_by_name(enc).step(m) + loss + 1e-9), (enc, tau, back)
    # an encoder that took the map as linear (by the same full scale) would make another force
    tau = 0.3 * lim
    made = m.force(thrust.normalise(tau, p.full_scale_array))
    tables = ThrustMap(m.full_scale, m.tables)  # one step of the curves (a mixer's step is all inputs at once)
    assert np.all(np.abs(made - tau) > 2 * thrust.encoding_by_name("rc_override").step(tables))


@pytest.mark.parametrize("name", TABLE_VEHICLES)
@pytest.mark.parametrize("gain", [1.0, 0.5])
def test_what_the_sitl_decodes_is_the_force_the_companion_meant(name, gain):
    """RC_CHANNELS_OVERRIDE and MANUAL_CONTROL (at ArduSub's joystick gain), as sent, decoded by the
    SITL's registry and its thrust map: the force the output says is applied, within a step of tau."""
    p = vehicle(name)
    m = p.thrust_map
    lim = p.thrust_limit_array
    rng = np.random.default_rng(11)
    for cls in (RcOverrideOutput, ManualControlOutput):
        ep = CapturedEndpoint()
        out = cls(ep, (1, 1), m, dither=False) if cls is RcOverrideOutput else cls(ep, (1, 1), m, False, gain)
        for tau in rng.uniform(-lim, lim, size=(40, 4)):
            out.send(tau)
            msg = ep.sent[-1]
            n = thrust.BY_MESSAGE[msg.get_type()].decode(msg, np.zeros(4))
            if cls is ManualControlOutput:
                n = gain * n  # ArduSub's scaling of MANUAL_CONTROL
            applied = thrust.denormalise(n, m)
            assert np.allclose(applied, out.applied(tau), atol=1e-9)
            want = tau
            step = transport(out.name).codec.step(m) * (gain if cls is ManualControlOutput else 1.0)
            if cls is ManualControlOutput and gain < 1:
                # beyond the gain's reach of demand the force saturates at the table's force there
                want = np.clip(tau, m.force(np.full(4, -gain)), m.force(np.full(4, gain)))
            assert np.all(np.abs(applied - want) <= step + 1e-9), (cls.__name__, tau, applied)


def test_the_sitl_applies_the_tables_force():
    from sitl.scenario import load_scenario
    from sitl.vehicle import SitlOptions, SitlVehicle
    from sitl.vehicle.options import MANUAL

    p = vehicle("bluerov2-heavy")
    v = SitlVehicle(p, load_scenario("nominal"), SitlOptions(bind=("127.0.0.1", 0)))
    try:
        v.armed, v.mode = True, MANUAL
        tau = np.array([40.0, -20.0, -90.0, 5.0])  # heave up: the thrusters' reverse
        v.demand, v.demand_t_us = thrust.normalise(tau, p.thrust_map), v.t_us
        v._step(10_000)
        assert np.allclose(v._applied, tau, atol=1e-9)
        assert not np.allclose(thrust.denormalise(v.demand, p.full_scale_array), tau, atol=1.0)  # not linear
    finally:
        v.close()


def _with_table(tmp_path, table_text: str) -> VehicleParams:
    paper = CONFIG_DIR / "vehicles" / "paper.toml"
    base = (paper if paper.exists() else CONFIG_DIR / "vehicle.toml").read_text()
    base = base[: base.index("[command]")]
    path = tmp_path / "v.toml"
    path.write_text(base + table_text)
    return VehicleParams.from_mapping(read_toml(path), source=str(path))


@pytest.mark.parametrize("text,key,why", [
    ("demand = [-1, 0.5, 0, 1]\nforce = [-300, 10, 0, 300]", "command.table.x.demand", "strictly increasing"),
    ("demand = [-1, 0, 0.5, 1]\nforce = [-300, 0, 301, 300]", "command.table.x.force", "non-decreasing"),
    ("demand = [-1, 0, 1]\nforce = [-300, 0, nan]", "command.table.x.force", "not finite"),
    ("demand = [-1, 0, inf]\nforce = [-300, 0, 300]", "command.table.x.demand", "not finite"),
    ("demand = [-0.9, 0, 1]\nforce = [-300, 0, 300]", "command.table.x.demand", "from -1 to 1"),
    ("demand = [-1, 0, 1]\nforce = [-300, 5, 300]", "command.table.x.force", "0 at demand 0"),
    ("demand = [-1, 0, 1]\nforce = [-300, 0]", "command.table.x.force", "2 points"),
    ("demand = [-1, 0, 1]\nforce = [-150, 0, 300]", "command.table.x.force", "short of limits.thrust.x"),
    ("demand = [-1, true, 1]\nforce = [-300, 0, 300]", "command.table.x.demand", "list of numbers"),
    ("demand = [-1, 0, 1]\nforce = [-300, 0, 300]\nslope = 2", "command.table.x.slope", "unknown key"),
])
def test_bad_tables_are_config_errors_naming_the_key(tmp_path, text, key, why):
    with pytest.raises(ConfigError, match=why) as err:
        _with_table(tmp_path, f"[command.table.x]\n{text}\n")
    assert err.value.key == key


def test_a_table_is_part_of_the_vehicle_and_hashable(tmp_path):
    p = _with_table(tmp_path, "[command]\nfull_scale = [200.0, 25.0, 180.0, 100.0]\n"
                              "[command.table.z]\ndemand = [-1, -0.1, 0.1, 1]\nforce = [-190, 0, 0, 250]\n")
    assert p.thrust_table[2] == ((-1.0, -0.1, 0.1, 1.0), (-190.0, 0.0, 0.0, 250.0))
    assert p.thrust_table[0] is None and hash(p) != hash(load_vehicle())
    assert p.full_scale_array.tolist() == [200.0, 25.0, 250.0, 100.0]
    assert p.thrust_map.demand(np.array([0.0, 0.0, 125.0, 0.0]))[2] == pytest.approx(0.1 + 0.9 * 0.5)


def test_check_table_names_the_field():
    with pytest.raises(TableError) as err:
        check_table([-1, 1], [0.0, 1.0])
    assert err.value.field == "force"
