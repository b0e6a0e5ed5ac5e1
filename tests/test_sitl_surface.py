"""The SITL plant at the surface (issue 15, item 10): the hull cannot leave the water.

Eq. (3) has no surface: unpowered, Table 1's vehicle (B > W) rose through z = 0 and on into the air
(z = -3.04 m in a real run), and full heave thrust lifted it as high as asked. The plant (sitl/plant.py)
takes z as the depth of the hull's top and lets buoyancy, thrust and damping fall with the submerged
fraction of a horizontal cylinder of diameter ``hull_height``; submerged (z >= 0) it is eq. (3), bit
for bit. The behaviour tests below use only the plant's old interface, so they run (and fail) on the
plant from before the surface.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from companion.config import load_vehicle
from companion.core.dynamics import Dynamics
from companion.core.integrators import rk4_step, substeps
from sitl.faults import ThrusterFault, apply_faults
from sitl.plant import Plant
from sitl.scenario import load_scenario

PARAMS = load_vehicle()
HULL = 0.2  # sitl.plant.HULL_HEIGHT_M (checked in test_hull_height_is_an_option)
DT = 1.0 / 64.0  # the plant's own step: every state it passes through is looked at
UP = -PARAMS.thrust_limits[2]  # full heave thrust, upward (z is down)


def cylinder_fraction(zeta: float) -> float:
    """Submerged volume fraction of a horizontal cylinder whose submerged height is ``zeta`` diameters."""
    theta = 2.0 * math.acos(1.0 - 2.0 * zeta)
    return (theta - math.sin(theta)) / (2.0 * math.pi)


def draught_depth(force_ratio: float) -> float:
    """The depth z of the hull's top where the submerged fraction is ``force_ratio`` (in (0, 1))."""
    zeta = brentq(lambda q: cylinder_fraction(q) - force_ratio, 1e-9, 1.0 - 1e-12, xtol=1e-15)
    return (zeta - 1.0) * HULL


def fly(plant: Plant, tau, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """z and w after every plant step (1/64 s) over ``seconds`` with ``tau`` held."""
    n = int(round(seconds / DT))
    z, w = np.empty(n), np.empty(n)
    tau = np.asarray(tau, dtype=float)
    for i in range(n):
        plant.step(tau, DT)
        z[i], w[i] = plant.x[2], plant.x[6]
    return z, w


def at_depth(z: float) -> np.ndarray:
    return np.array([0.0, 0.0, z, 0.0, 0.0, 0.0, 0.0, 0.0])


def test_unpowered_buoyant_vehicle_floats_at_the_surface():
    assert PARAMS.buoyancy > PARAMS.weight  # Table 1: 1.5 N of net buoyancy
    plant = Plant(PARAMS, x0=at_depth(2.0))
    z, w = fly(plant, np.zeros(4), 480.0)  # 8 minutes: it reaches the surface after about 136 s
    assert z.min() >= -HULL / 2, f"rose to z = {z.min():.3f} m: the hull's top above half its height"
    surfaced = int(np.argmax(z < 0.0))
    assert 0 < surfaced * DT < 200.0  # it does rise, at its terminal speed of about 1.5 cm/s
    # It floats where the submerged fraction gives back the weight: s = W / B, 3.8 mm of hull out.
    z_float = draught_depth(PARAMS.weight / PARAMS.buoyancy)
    assert -0.005 < z_float < -0.003
    assert z[-1] == pytest.approx(z_float, abs=1e-6)
    assert abs(w[-1]) < 1e-6
    # Settled: the last 4 minutes stay within 0.1 mm of the float (no bobbing, no drift).
    assert np.max(np.abs(z[-int(240 / DT):] - z_float)) < 1e-4


def test_full_heave_thrust_cannot_lift_the_hull_out_of_the_water():
    plant = Plant(PARAMS, x0=at_depth(2.0))
    tau = np.array([0.0, 0.0, UP, 0.0])
    z, w = fly(plant, tau, 120.0)
    # It breaches at about 0.96 m/s and overshoots, but the keel never leaves the water.
    assert z.min() > -HULL, f"z = {z.min():.3f} m: the whole hull out of the water"
    # Thrust needs water: it holds where s (B + T) = W, with about a third of the hull out.
    z_hold = draught_depth(PARAMS.weight / (PARAMS.buoyancy + PARAMS.thrust_limits[2]))
    assert z[-1] == pytest.approx(z_hold, abs=1e-6) and abs(w[-1]) < 1e-6
    # Held there (a controller asking for z = -1 m gets no higher), then let go: back to floating.
    z2, _ = fly(plant, np.zeros(4), 120.0)
    assert z2.min() > -HULL and z2[-1] == pytest.approx(draught_depth(PARAMS.weight / PARAMS.buoyancy), abs=1e-5)


def test_thrust_from_a_floating_start_cannot_fly_it():
    """Started at the surface (the paper's mission starts at z = 0), pushed up at every level."""
    for frac in (0.25, 0.5, 1.0):
        plant = Plant(PARAMS, x0=at_depth(0.0))
        z, _ = fly(plant, np.array([0.0, 0.0, frac * UP, 0.0]), 60.0)
        assert z.min() > -HULL, (frac, z.min())
        assert z[-1] == pytest.approx(draught_depth(PARAMS.weight / (PARAMS.buoyancy + frac * -UP)), abs=1e-6)


def test_the_disturbance_cannot_lift_it_out_either():
    """The paper's disturbance (a water force, scaled with the hull in the water like the thrust)."""
    plant = Plant(PARAMS, load_scenario("disturbed").make_disturbance(), x0=at_depth(0.5))
    z, _ = fly(plant, np.zeros(4), 300.0)
    assert z.min() > -HULL


# ----- submerged: eq. (3) exactly as before ------------------------------------------------------------
def old_plant(params, disturbance, faults, x0, tau_seq, duration):
    """The plant before the surface (sitl/plant.py at cf0be8f), step for step: the reference."""
    dyn = Dynamics(params)
    lim = params.thrust_limit_array
    x, t = np.asarray(x0, dtype=float).copy(), 0.0
    out = []
    for tau in tau_seq:
        demand = np.clip(np.nan_to_num(np.asarray(tau, dtype=float)), -lim, lim)
        n = substeps(duration, 1.0 / 64.0)
        h = duration / n
        for i in range(n):
            ti = t + i * h
            x = rk4_step(dyn, x, apply_faults(demand, faults, ti) + disturbance(ti), h)
        t = t + duration
        out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("buoyancy", ["neutral", "negative", "positive"])
@pytest.mark.parametrize("scenario", ["nominal", "disturbed"])
def test_submerged_trajectories_are_bit_identical_to_eq3(buoyancy, scenario):
    params = {"neutral": dataclasses.replace(PARAMS, buoyancy=PARAMS.weight),
              "negative": dataclasses.replace(PARAMS, buoyancy=0.95 * PARAMS.weight),
              "positive": PARAMS}[buoyancy]
    rng = np.random.default_rng(15)
    lim = params.thrust_limit_array
    tau_seq = rng.uniform(-0.6, 0.6, size=(300, 4)) * lim
    tau_seq[:, 2] = np.abs(tau_seq[:, 2])  # heave down or nothing: the run stays well under water
    x0 = np.array([1.0, -2.0, 3.0, 0.4, 0.2, 0.0, 0.1, 0.0])
    faults = (ThrusterFault(1, "failed", 100.0),)
    scen = load_scenario(scenario)
    new = Plant(params, scen.make_disturbance(), faults, x0=x0)
    got = np.array([(new.step(tau, 0.25), new.x.copy())[1] for tau in tau_seq])
    want = old_plant(params, scen.make_disturbance(), faults, x0, tau_seq, 0.25)
    assert got[:, 2].min() > 1.0  # the comparison is at depth
    assert np.array_equal(got, want)  # bit for bit, not approximately


def test_rk4_stage_at_depth_is_eq3_bit_for_bit():
    """The plant's right-hand side is eq. (3)'s own for any state with z >= 0 (z = 0 included)."""
    plant = Plant(PARAMS)
    dyn = Dynamics(PARAMS)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(500, 8))
    x[:, 2] = np.abs(x[:, 2]) * rng.integers(0, 2, size=500)  # half exactly at z = 0
    tau = rng.normal(size=(500, 4)) * 100.0
    for xi, ti in zip(x, tau, strict=True):
        assert np.array_equal(plant.dynamics(xi, ti), dyn(xi, ti))


def test_hull_height_is_an_option():
    from sitl.plant import HULL_HEIGHT_M, submerged_fraction
    from sitl.vehicle import SitlOptions

    assert HULL_HEIGHT_M == HULL == Plant(PARAMS).hull_height == SitlOptions().hull_height
    assert submerged_fraction(0.0) == 1.0 and submerged_fraction(-HULL) == 0.0
    assert submerged_fraction(-HULL / 2) == pytest.approx(0.5, abs=1e-15)
    z = np.linspace(-0.3, 0.1, 4001)
    s = submerged_fraction(z)
    assert np.all(np.diff(s) >= 0) and s.min() == 0.0 and s.max() == 1.0
    assert np.max(np.abs(np.diff(s))) < 4 / math.pi * 1e-4 / HULL * 1.01  # no jump: |ds/dz| <= 4/(pi h)
    # A taller hull floats lower in proportion, and is thrust no higher than its own zone.
    tall = Plant(PARAMS, x0=at_depth(0.0), hull_height=0.5)
    z_tall, _ = fly(tall, np.array([0.0, 0.0, UP, 0.0]), 30.0)
    assert -0.5 < z_tall.min() and z_tall[-1] == pytest.approx(
        draught_depth(PARAMS.weight / (PARAMS.buoyancy + PARAMS.thrust_limits[2])) * 0.5 / HULL, abs=1e-6)
    with pytest.raises(ValueError, match="hull_height"):
        Plant(PARAMS, hull_height=0.0)


def test_sitl_run_takes_the_hull_height():
    from sitl.cli import build_parser

    args = build_parser().parse_args(["run", "--hull-height", "0.3"])
    assert args.hull_height == 0.3
    assert build_parser().parse_args(["run"]).hull_height == HULL


def test_sitl_vehicle_floats_over_mavlink():
    """The SITL's vehicle has the same plant: unpowered from 0.1 m, it reports z just under 0 once settled.

    (Speedup 20: the plant runs at about 90x real time on one core, and a real-time SITL that cannot keep
    up never leaves its catch-up loop, not even to stop.)"""
    from companion.link.mavlink import mav
    from tests.sitl_helpers import Client, sitl_thread

    with sitl_thread(speedup=20.0, initial=at_depth(0.1)) as v:
        c = Client(v.ep.address)
        try:
            c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 250_000)
            zs = []
            while v.t < 40.0:
                m = c.wait("LOCAL_POSITION_NED", 2.0)
                assert m is not None
                zs.append(m.z)
        finally:
            c.close()
    assert min(zs) > -HULL
    assert zs[-1] == pytest.approx(draught_depth(PARAMS.weight / PARAMS.buoyancy), abs=1e-3)
