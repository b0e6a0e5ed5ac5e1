"""ESC telemetry -> per-motor health -> per-axis eta (companion/core/escstate.py; issue 19, item 3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import load_vehicle, resolve_vehicle
from companion.core.escstate import FAILED, HEALTHY, NOT_TURNING, STOPPED, TURNING, EscSettings, EscState, eta_of
from companion.core.vehicle import ThrusterTable

RATE_S = 0.2  # reports at 5 Hz
TICK_S = 0.25


def _fly(state: EscState, t0: float, t1: float, demand, rpm_of, count0: int = 0) -> list:
    """Commands every tick and reports every RATE_S over [t0, t1); ``rpm_of(t, esc, output)``."""
    out = []
    n = 0
    t = t0
    matrix = state.table.matrix
    next_report = t0
    while t < t1 - 1e-9:
        state.command(t, demand)
        while next_report <= t + 1e-9:
            outputs = matrix @ np.asarray(demand, dtype=float)
            for esc, o in zip(state.table.esc, outputs, strict=True):
                state.report(next_report, esc, rpm_of(next_report, esc, o), count0 + n)
            n += 1
            next_report += RATE_S
        out += state.update(t)
        t += TICK_S / 5
    return out


def _rpm(o: float) -> float:
    return 3500.0 * abs(o) ** 0.5


def test_identity_motor_that_stops_turning_fails_its_axis_and_recovers():
    s = EscState(ThrusterTable.identity())
    demand = [0.3, 0.4, -0.2, 0.15]
    assert _fly(s, 0.0, 5.0, demand, lambda t, e, o: _rpm(o)) == []
    assert s.reporting and s.failed_axes() == frozenset() and np.all(s.eta() == 1.0)
    # sway's motor (ESC 1) stops at t = 5
    decs = _fly(s, 5.0, 8.0, demand, lambda t, e, o: 0.0 if e == 1 else _rpm(o), count0=100)
    assert [(d.esc, d.state, d.why) for d in decs] == [(1, FAILED, NOT_TURNING)]
    cfg = s.settings
    assert 5.0 + cfg.confirm_s <= decs[0].t <= 5.0 + cfg.confirm_s + 2 * RATE_S + 1e-9
    assert s.failed_axes() == frozenset({1}) and decs[0].eta == (1.0, 0.0, 1.0, 1.0)
    assert decs[0].text == "ESC 1 failed (not turning): Y failed" and len(decs[0].text) <= 50
    # it turns again
    decs = _fly(s, 8.0, 9.0, demand, lambda t, e, o: _rpm(o), count0=200)
    assert [(d.esc, d.state, d.why) for d in decs] == [(1, HEALTHY, TURNING)]
    assert s.failed_axes() == frozenset() and [d.esc for d in s.decisions] == [1, 1]


def test_a_still_motor_without_a_command_is_not_failed():
    # inside the deadband (|o| <= command_min) a healthy thruster does not turn
    s = EscState(ThrusterTable.identity())
    small = [0.05, 0.0, 0.08, -0.09]
    assert _fly(s, 0.0, 10.0, small, lambda t, e, o: 0.0) == []
    assert s.failed_axes() == frozenset()


def test_a_command_step_gets_its_spin_up_time():
    # the report before the motor spun up reads 0: no decision while it spins up within spinup_s
    s = EscState(ThrusterTable.identity())
    _fly(s, 0.0, 2.0, [0.0] * 4, lambda t, e, o: 0.0)
    decs = _fly(s, 2.0, 6.0, [0.0, 0.5, 0.0, 0.0], lambda t, e, o: _rpm(o) if t >= 2.25 else 0.0, count0=50)
    assert decs == [] and s.failed_axes() == frozenset()


def test_reports_that_stop_while_others_go_on_fail_the_motor():
    s = EscState(ThrusterTable.identity())
    demand = [0.3, 0.3, 0.3, 0.3]
    _fly(s, 0.0, 3.0, demand, lambda t, e, o: _rpm(o))
    # ESC 2 repeats its last data (count and rpm frozen), as ArduPilot does with a silent ESC
    frozen = {}

    def rpm_of(t, e, o):
        return frozen.setdefault("v", _rpm(o)) if e == 2 else _rpm(o) + (t % 1.0)

    counts = iter(range(1000, 100000))
    decs = []
    t = 3.0
    while t < 9.0:
        s.command(t, demand)
        for esc in range(4):
            s.report(t, esc, rpm_of(t, esc, 0.3), 999 if esc == 2 else next(counts))
        decs += s.update(t)
        t += RATE_S
    assert [(d.esc, d.state, d.why) for d in decs] == [(2, FAILED, STOPPED)]
    assert 3.0 + s.settings.stale_s - RATE_S <= decs[0].t <= 3.0 + s.settings.stale_s + RATE_S
    assert s.failed_axes() == frozenset({2})


def test_all_reports_stopping_is_not_a_motor_fault():
    s = EscState(ThrusterTable.identity())
    _fly(s, 0.0, 3.0, [0.3] * 4, lambda t, e, o: _rpm(o))
    assert s.update(20.0) == [] and s.failed_axes() == frozenset()


def test_zero_filled_slots_are_no_telemetry():
    # ArduPilot fills the slots of ESCs without telemetry with zeros (rpm 0, count 0)
    s = EscState(ThrusterTable.identity())
    for k in range(40):
        t = k * RATE_S
        s.command(t, [0.5] * 4)
        for esc in range(4):
            s.report(t, esc, _rpm(0.5) + k if esc < 2 else 0.0, k if esc < 2 else 0)
        assert s.update(t) == []
    assert s.seen and not s.reporting and s.failed_axes() == frozenset()


def test_vectored_frame_keeps_three_quarters_of_its_horizontal_axes():
    table = load_vehicle(resolve_vehicle("bluerov2-heavy")).motor_table
    s = EscState(table)
    demand = [-0.4, 0.2, 0.3, 0.1]  # motor 0 (ESC 0) gets 0.4 + 0.2 + 0.1
    _fly(s, 0.0, 3.0, demand, lambda t, e, o: _rpm(o))
    assert s.reporting
    decs = _fly(s, 3.0, 6.0, demand, lambda t, e, o: 0.0 if e == 0 else _rpm(o), count0=100)
    assert [(d.esc, d.state) for d in decs] == [(0, FAILED)]
    np.testing.assert_allclose(s.eta(), [0.75, 0.75, 1.0, 0.75])
    assert s.failed_axes() == frozenset()
    assert decs[0].text == "ESC 0 failed (not turning): X 0.75 Y 0.75 N 0.75"


def test_unknown_esc_index_is_counted_not_used():
    s = EscState(ThrusterTable.identity())
    s.report(0.0, 7, 0.0, 1)
    assert s.unknown_reports == 1 and not s.seen


def test_counts_absent_each_report_is_fresh():
    # DroneCAN esc.Status has no packet count: a message comes only while the ESC talks, so a steady rpm
    # is no silence; the one ESC that stops sending is
    s = EscState(ThrusterTable.identity())
    s.report(0.0, 0, 1000.0)
    assert s.seen and not s.reporting
    decs = []
    for k in range(1, 50):
        t = k * RATE_S
        s.command(t, [0.5] * 4)
        for esc in range(4):
            if esc != 3 or t < 2.0:
                s.report(t, esc, 1000.0)
        decs += s.update(t)
    assert [(d.esc, d.why) for d in decs] == [(3, STOPPED)]
    assert 2.0 + s.settings.stale_s - RATE_S <= decs[0].t <= 2.0 + s.settings.stale_s + RATE_S


@pytest.mark.parametrize("field,value", [("rpm_min", -1.0), ("command_min", 0.0), ("command_min", 1.5),
                                          ("stale_s", 0.0), ("confirm_s", float("nan"))])
def test_settings_refuse_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        EscSettings(**{field: value})


# ----- eta's properties ------------------------------------------------------------------------------
factor = st.sampled_from([-1.0, -0.5, 0.0, 0.5, 1.0])


@st.composite
def tables(draw):
    n = draw(st.integers(1, 8))
    rows = draw(st.lists(st.tuples(factor, factor, factor, factor).filter(any), min_size=n, max_size=n))
    m = np.abs(np.array(rows))
    healthy = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    return m, healthy


@given(tables(), st.integers(0, 7))
@settings(max_examples=300, deadline=None)
def test_eta_is_a_share_and_falls_with_each_failure(case, k):
    m, healthy = case
    eta = eta_of(m, healthy)
    assert np.all((eta >= 0.0) & (eta <= 1.0))
    assert np.all(eta_of(m, np.ones(len(m), dtype=bool)) == 1.0)
    # an axis is 0 exactly when every motor that drives it has failed, 1 when none has
    drives = m > 0
    for j in range(4):
        if drives[:, j].any():
            assert (eta[j] == 0.0) == (not healthy[drives[:, j]].any())
            assert (eta[j] == 1.0) == bool(healthy[drives[:, j]].all())
    # one more failure never raises any axis's eta
    worse = healthy.copy()
    worse[k % len(m)] = False
    assert np.all(eta_of(m, worse) <= eta + 1e-12)


def test_the_thresholds_are_config_faults_toml_esc(tmp_path):
    """[esc] in config/faults.toml sets the thresholds (a slower ESC, a motor that idles higher); the
    shipped file loads, a bad or unknown key is an error naming it, and the threshold is the one used."""
    from companion.core.schema import ConfigError
    from companion.fault_config import load_esc_settings, load_fault_settings

    shipped = load_esc_settings()
    assert shipped == load_fault_settings(model="nn2")[2]
    f = tmp_path / "faults.toml"
    f.write_text("[detector]\n[esc]\nrpm_min = 1500\nconfirm_s = 1.0\n")
    mine = load_esc_settings(f)
    assert (mine.rpm_min, mine.confirm_s, mine.stale_s) == (1500.0, 1.0, EscSettings().stale_s)
    for text, key in (("rpm_mn = 3", "esc.rpm_mn"), ("stale_s = -1", "esc.stale_s"), ("command_min = 2", "esc"),
                      ('spinup_s = "fast"', "esc.spinup_s")):
        f.write_text(f"[detector]\n[esc]\n{text}\n")
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_esc_settings(f)
    # A motor turning at 1000 rpm where it should make 2000: healthy by the default 100 rpm, failed by 1500.
    demand = [0.0, 0.4, 0.0, 0.0]
    for settings_, failed in ((EscSettings(), False), (mine, True)):
        s = EscState(ThrusterTable.identity(), settings_)
        decs = _fly(s, 0.0, 4.0, demand, lambda t, e, o: 1000.0 if e == 1 else _rpm(o))
        assert (s.failed_axes() == frozenset({1})) is failed, decs
