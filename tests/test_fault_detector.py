"""The thruster-fault detector (companion/core/faults.py): its fit on data it did not see, and in closed
loop with no ESC reports (a failed and a 50 % sway thruster, shortened missions; no alarm on the
disturbed mission), the pins, the fail-safe axes and the config file's errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.faults import (
    DEGRADED,
    FAILED,
    HEALTHY,
    PIN_AUTO,
    PIN_FAILED,
    PIN_HEALTHY,
    DetectorSettings,
    ThrusterFaultDetector,
)
from companion.core.schema import ConfigError

LIMIT = np.array([200.0, 25.0, 180.0, 100.0])
BOUND = np.array([40.0, 14.0, 51.5, 15.0])


def _feed(det: ThrusterFaultDetector, eta: np.ndarray, seconds: float, t0: float = 0.0, seed: int = 0,
          u_scale: float = 0.2, closed_loop: bool = False, dithered: bool = False):
    """Feed ``seconds`` of steps where the axes deliver ``eta`` of a wandering command, against a slow
    sinusoidal disturbance with held Gaussian noise (the §4.3.2 shape, other phases and seed).
    ``closed_loop``: the command also cancels last step's disturbance (as the controller's d_hat does).
    ``dithered``: the detector's dither is added to the command and told to it (as the autopilot does)."""
    rng = np.random.default_rng(seed)
    decisions = []
    T = det.T
    u_walk = np.zeros(4)
    d_prev = np.zeros(4)
    for k in range(int(round(seconds / T))):
        t = t0 + k * T
        d = 8.0 * np.sin(0.1 * t + np.array([0.4, 1.1, 2.0, 0.3])) * np.array([1, 1, 1, 0.25])
        d = d + 2.0 * rng.standard_normal(4) * np.array([1, 1, 1, 0.025])
        u_walk = 0.8 * u_walk + u_scale * LIMIT * 0.3 * rng.standard_normal(4)
        u = u_walk - (d_prev if closed_loop else 0.0)
        u = np.clip(u, -LIMIT, LIMIT)
        p = det.dither() if dithered else None
        if p is not None:
            u = u + p
        a = eta * u + d
        decisions += det.update(t, u, a, p)
        d_prev = d
    return decisions


def _detector(**kw) -> ThrusterFaultDetector:
    return ThrusterFaultDetector(DetectorSettings(**kw), LIMIT, BOUND, 1.0)


def test_healthy_axes_give_no_decision_under_a_strong_slow_disturbance():
    det = _detector()
    assert _feed(det, np.ones(4), 900.0, seed=3, closed_loop=True) == []
    assert det.state == [HEALTHY] * 4
    finite = [f.eta for f in det.fits if math.isfinite(f.eta)]
    assert finite and all(0.5 < e < 1.5 for e in finite)  # biased by the cancelled curvature, not alarmed


def test_a_failed_axis_is_found_within_the_short_window_and_confirmation():
    det = _detector()
    assert _feed(det, np.ones(4), 60.0, seed=5) == []
    eta = np.ones(4)
    eta[1] = 0.0
    # A failed axis's command runs away (the controller winds up against the missing thrust).
    decisions = _feed(det, eta, 60.0, t0=60.0, seed=6, u_scale=1.0)
    failed = [d for d in decisions if d.state == FAILED]
    assert [d.axis for d in failed] == [1]
    s = det.settings
    assert failed[0].t - 60.0 <= 2 * s.fail_window_s + s.confirm_s  # once the short window is mostly after it
    assert det.failed_axes == frozenset({1})
    assert det.state[0] == det.state[2] == det.state[3] == HEALTHY


def test_a_half_thruster_is_degraded_with_eta_within_0_1():
    det = _detector()
    eta = np.ones(4)
    eta[2] = 0.5
    decisions = _feed(det, eta, 120.0, seed=8)
    assert {d.axis for d in decisions} == {2}
    assert det.state[2] == DEGRADED
    assert abs(det.eta[2] - 0.5) <= 0.1
    assert abs(det.efficiency()[2] - det.eta[2]) < 1e-12 and det.efficiency()[[0, 1, 3]].tolist() == [1, 1, 1]


def test_recovery_after_the_axis_responds_again():
    det = _detector()
    eta = np.ones(4)
    eta[0] = 0.5
    _feed(det, eta, 80.0, seed=9)
    assert det.state[0] == DEGRADED
    back = _feed(det, np.ones(4), 80.0, t0=80.0, seed=10)
    assert [(d.axis, d.state) for d in back if d.state == HEALTHY] == [(0, HEALTHY)]


def test_an_axis_that_is_not_commanded_cannot_be_told():
    det = _detector()
    for k in range(40):  # a constant command on every axis: a thruster and a current look the same
        assert det.update(float(k), np.array([10.0, 5.0, -3.0, 1.0]), np.array([1.0, 0.0, 2.0, 0.0])) == []
    assert all(math.isnan(f.eta) for f in det.fits)
    assert det.state == [HEALTHY] * 4


def test_pins_override_the_detector():
    det = _detector()
    [d] = det.pin(1, PIN_FAILED, 5.0)
    assert (d.state, d.why, det.failed_axes) == (FAILED, "pinned", frozenset({1}))
    eta = np.ones(4)
    assert _feed(det, eta, 60.0, seed=11) == []  # the axis works, but the pin holds
    assert det.state[1] == FAILED
    det.pin(1, PIN_HEALTHY, 70.0)
    eta[1] = 0.0
    assert [d for d in _feed(det, eta, 60.0, t0=70.0, seed=12) if d.axis == 1] == []  # ignored
    assert det.pin(1, PIN_AUTO, 130.0) == []
    with pytest.raises(ValueError):
        det.pin(4, PIN_AUTO, 0.0)
    with pytest.raises(ValueError):
        det.pin(0, 3, 0.0)


def test_a_dither_is_the_instrument_where_the_command_follows_the_disturbance():
    """The command cancels the disturbance within the step (NN-2's case): least squares on it is biased,
    the fit on the known dither is not."""
    rng = np.random.default_rng(21)

    def fly(dither):
        det = ThrusterFaultDetector(DetectorSettings(dither=dither), LIMIT, BOUND, 0.25)
        for k in range(400):
            t = 0.25 * k
            d = 8.0 * np.sin(0.1 * t) + 2.0 * np.random.default_rng(int(t) + 99).standard_normal(4)  # held 1 s
            p = det.dither()
            u = np.clip(-d + 0.5 * rng.standard_normal(4) + p, -LIMIT, LIMIT)  # cancels d, knows it
            det.update(t, u, u + d, p)
        return det

    plain = fly((0.0, 0.0, 0.0, 0.0))
    dithered = fly((4.0, 3.0, 4.0, 1.0))
    assert any(f.eta < 0.7 for f in plain.fits if math.isfinite(f.eta))  # biased: a false alarm's stuff
    assert all(abs(f.eta - 1.0) < 0.2 for f in dithered.fits)
    assert dithered.state == [HEALTHY] * 4


def test_settings_and_the_config_file_are_checked(tmp_path):
    from companion.fault_config import load_detector_settings

    with pytest.raises(ValueError, match="eta_failed"):
        DetectorSettings(eta_failed=0.8, eta_degraded=0.75)
    with pytest.raises(ValueError, match="dither"):
        DetectorSettings(dither=(1.0, 2.0, -1.0, 0.0))
    mode, s = load_detector_settings()
    assert mode == 2 and s.eta_failed < s.eta_degraded < s.eta_recovered
    assert load_detector_settings(model="nn2")[1].dither[1] > 0.0
    bad = tmp_path / "faults.toml"
    bad.write_text("[detector]\nwindow_s = 20.0\nwindwo_s = 3\n")
    with pytest.raises(ConfigError, match="windwo_s"):
        load_detector_settings(bad)
    bad.write_text('[detector]\nmode = "sometimes"\n')
    with pytest.raises(ConfigError, match="detector.mode"):
        load_detector_settings(bad)
    bad.write_text("[detector]\neta_failed = 0.9\n")
    with pytest.raises(ConfigError, match="detector"):
        load_detector_settings(bad)
    bad.write_text("[detector]\n[models.nn2]\ndither = [1, 2]\n")
    with pytest.raises(ConfigError, match="models.nn2.dither"):
        load_detector_settings(bad)
    bad.write_text('[detector]\ndither_sequence = "square"\n')
    with pytest.raises(ConfigError, match="detector.dither_sequence"):
        load_detector_settings(bad)


def _reference_fit(rows: np.ndarray, s: DetectorSettings, limit: np.ndarray, iv: np.ndarray):
    """The fit as the module docstring states it, by projection rather than from sums: each column
    regressed on (1, t) per trend_s segment (np.linalg.lstsq), the residuals' inner products."""
    t, U, A, P = rows[:, 0], rows[:, 1:5], rows[:, 5:9], rows[:, 9:13]
    n = len(t)
    seg = np.floor((t - t[0]) / s.trend_s + 1e-9).astype(int)
    keep = np.isin(seg, [b for b in np.unique(seg) if np.sum(seg == b) >= 3])
    X = np.hstack([U, A, P])
    D = np.zeros_like(X)
    for b in np.unique(seg[keep]):
        m = seg == b
        basis = np.column_stack([np.ones(m.sum()), t[m] - t[m].mean()])
        coef = np.linalg.lstsq(basis, X[m], rcond=None)[0]
        D[m] = X[m] - basis @ coef
    D = D[keep]
    dof = keep.sum() - 2 * len(np.unique(seg[keep]))
    out = []
    for i in range(4):
        u, a = D[:, i], D[:, 4 + i]
        col = 8 + i if iv[i] else i
        z = D[:, col]
        zz = z @ z
        if zz <= 1e-9 * (X[keep, col] @ X[keep, col]):  # an instrument constant over the window: no spread
            zz = 0.0
        excitation = math.sqrt(zz / n) / limit[i]
        ok = (excitation >= s.min_excitation or (iv[i] and zz > 0)) and abs(z @ u) > 0.25 * zz
        if not ok:
            out.append((math.nan, math.nan, excitation))
            continue
        eta = (z @ a) / (z @ u)
        r = a - eta * u
        se = math.sqrt((r @ r) / max(dof - 1.0, 1.0) * zz) / abs(z @ u)
        out.append((eta, se, excitation))
    return out


@pytest.mark.parametrize("dither", [(0.0, 0.0, 0.0, 0.0), (4.0, 0.0, 4.0, 1.0)])
def test_the_fits_from_sums_equal_the_fit_by_projection(dither):
    """The detector's fits (long window, several segments, one dropped after a gap in the ticks; the
    short window; with and without a dither on some axes) equal the same regression done directly."""
    T = 2.5  # the long fit every tick, so that every tick's is compared
    s = DetectorSettings(window_s=60.0, fail_window_s=25.0, dither=dither, long_every_s=T)
    det = ThrusterFaultDetector(s, LIMIT, BOUND, T)
    rng = np.random.default_rng(77)
    rows, t, compared = [], 1000.0, 0
    iv = np.asarray(dither) > 0
    for k in range(200):
        t += T * (1.0 + 0.05 * rng.standard_normal()) + (15.0 if k == 90 else 0.0)  # jitter, a gap
        u = LIMIT * np.array([0.2, 0.2, 0.2, 0.0]) * rng.standard_normal(4) + np.array([150.0, 0.0, -20.0, 5.0])
        p = np.where(rng.random(4) < 0.5, -1.0, 1.0) * np.asarray(dither)
        u = np.clip(u + p, -LIMIT, LIMIT)  # yaw held: untestable without a dither
        a = np.array([1.0, 0.4, 0.7, 0.0]) * u + 5.0 * np.sin(0.05 * t) + rng.standard_normal(4)
        det.update(t, u, a, p)
        rows = (rows + [np.r_[t, u, a, p]])[-det.n_window:]
        if len(rows) < s.min_samples:
            continue
        W = np.array(rows)
        want_long = _reference_fit(W, s, LIMIT, iv)
        want_short = _reference_fit(W[-det.n_short:], s, LIMIT, iv)
        for i in range(4):
            got = (det.fits[i].eta, det.fits[i].se, det.fits[i].excitation)
            np.testing.assert_allclose(got, want_long[i], rtol=1e-7, atol=1e-6)  # excitation of a held axis: ~1e-9
            np.testing.assert_allclose(det.short_fits[i][:2], want_short[i][:2], rtol=1e-7, atol=1e-9)
        compared += 1
    assert compared > 150
    # Both branches were met: a finite eta near each axis's share, and an axis that cannot be told.
    assert abs(det.fits[0].eta - 1.0) < 0.2 and abs(det.fits[2].eta - 0.7) < 0.2
    assert math.isnan(det.fits[3].eta) != bool(iv[3])


def test_a_doublet_dither_gives_no_net_impulse_and_is_still_the_instrument():
    """The default dither is drawn in pairs (+p, -p): its running sum (the impulse the vehicle drifts on)
    stays within one amplitude, a per-tick sign walks away; the fit on it still reads a healthy 1."""
    amp = np.array([4.0, 3.0, 4.0, 1.0])
    doublet = ThrusterFaultDetector(DetectorSettings(dither=tuple(amp)), LIMIT, BOUND, 0.25)
    random = ThrusterFaultDetector(DetectorSettings(dither=tuple(amp), dither_sequence="random"), LIMIT, BOUND, 0.25)
    seq_d = np.array([doublet.dither() for _ in range(800)])
    seq_r = np.array([random.dither() for _ in range(800)])
    assert np.all(np.abs(seq_d) == amp) and np.all(np.abs(seq_r) == amp)
    assert np.abs(np.cumsum(seq_d, axis=0)).max(axis=0).tolist() == amp.tolist()
    assert np.all(np.abs(np.cumsum(seq_r, axis=0)).max(axis=0) > 5 * amp)
    assert np.all(seq_d[0::2] == -seq_d[1::2])
    assert 0.3 < np.mean(seq_d[2::2] == seq_d[0:-2:2]) < 0.7  # each pair's sign drawn afresh
    with pytest.raises(ValueError, match="dither_sequence"):
        DetectorSettings(dither_sequence="square")

    rng = np.random.default_rng(22)
    det = doublet
    for k in range(400):  # the command cancels the disturbance within the step (NN-2's case)
        t = 0.25 * k
        d = 8.0 * np.sin(0.1 * t) + 2.0 * np.random.default_rng(int(t) + 7).standard_normal(4)
        p = det.dither()
        u = np.clip(-d + 0.5 * rng.standard_normal(4) + p, -LIMIT, LIMIT)
        det.update(t, u, u + d, p)
    assert all(abs(f.eta - 1.0) < 0.2 for f in det.fits)
    assert det.state == [HEALTHY] * 4


@pytest.mark.parametrize("every", [0.5, 0.75])
@pytest.mark.parametrize("dither", [(0.0, 0.0, 0.0, 0.0), (2.0, 3.0, 2.0, 1.0)])
def test_fitting_every_few_ticks_decides_as_fitting_every_tick_within_one_fit(dither, every):
    """NN-2's step (0.25 s) with the fits every 0.5 s (the default) or 0.75 s (NN-2's, config/faults.toml)
    against every tick: the same decisions, each within the ticks between two fits (the confirmation spans
    confirm_s of fits, the last one's time counted), with and without a dither."""
    eta = np.ones(4)
    eta[1] = 0.0
    got = {}
    for rate in (0.0, every):
        det = ThrusterFaultDetector(DetectorSettings(dither=dither, fit_every_s=rate), LIMIT, BOUND, 0.25)
        assert det.fit_every == (1 if rate == 0.0 else round(every / 0.25))
        assert det.n_confirm * det.fit_every * det.T == pytest.approx(det.settings.confirm_s)
        on = any(dither)
        got[rate] = (_feed(det, np.ones(4), 60.0, seed=5, dithered=on)
                     + _feed(det, eta, 60.0, t0=60.0, seed=6, u_scale=1.0, dithered=on))
    every_tick, fewer = got[0.0], got[every]
    assert [d.axis for d in every_tick if d.state == FAILED] == [1]
    assert [(d.axis, d.state) for d in fewer] == [(d.axis, d.state) for d in every_tick]
    for a, b in zip(every_tick, fewer):
        assert abs(b.t - a.t) <= every - 0.25 + 1e-9, (a, b)


def _saturated(det: ThrusterFaultDetector, eta: float, t0: float, seconds: float, d: np.ndarray, seed: int):
    """``seconds`` of steps with sway's command held at its limit (the controller wound up against it) and
    sway delivering ``eta`` of it, the other axes wandering; ``d`` the disturbance on sway per step. With a
    dither (NN-2) the command sent is the limit plus the dither, clipped: off the limit every other tick."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(round(seconds / det.T))):
        t = t0 + k * det.T
        u = np.clip(0.3 * LIMIT * rng.standard_normal(4), -LIMIT, LIMIT)
        u[1] = -LIMIT[1]
        p = det.dither() if det._iv_any else np.zeros(4)  # noqa: SLF001
        sent = np.clip(u + p, -LIMIT, LIMIT)
        a = sent.copy()
        a[1] = eta * sent[1] + d[k]
        out += det.update(t, sent, a, sent - u)
    return out


@pytest.mark.parametrize("T, dither", [(1.0, (0.0,) * 4), (0.25, (2.0, 3.0, 2.0, 1.0))])
def test_a_failed_axis_whose_command_saturates_is_found_by_the_gap_test(T, dither):
    """No wiggle to fit (the short window reads nothing), but the step needs less than the command by more
    than any disturbance within the bound explains: failed within confirm_s of the failure (NN-1 as NN-2,
    whose dither takes the command off the limit every other tick)."""
    det = ThrusterFaultDetector(DetectorSettings(dither=dither), LIMIT, BOUND, T)
    assert _feed(det, np.ones(4), 60.0, seed=5) == []
    rng = np.random.default_rng(3)
    # Saturated and healthy first (nothing to decide), so that the short window sees no change to fit.
    n = int(round(20.0 / T))
    assert [x for x in _saturated(det, 1.0, 60.0, 20.0, rng.normal(0.0, 1.0, n), seed=4) if x.axis == 1] == []
    # Opposing the command (at -25 N), as in the flights where it saturated: eta <= (-10 + 14) / 25 = 0.16.
    d = 10.0 + rng.normal(0.0, 1.0, 3 * n)
    decisions = [x for x in _saturated(det, 0.0, 80.0, 60.0, d, seed=4) if x.axis == 1]
    if not any(dither):
        assert math.isnan(det.short_fits[1][0])  # the fit cannot tell: only the gap test could
    assert decisions and decisions[0].state == FAILED and decisions[0].why.startswith("saturated"), decisions
    s = det.settings
    assert decisions[0].t - 80.0 <= s.confirm_s + 1.0


@pytest.mark.parametrize("seed", range(5))
def test_a_half_thruster_whose_command_saturates_is_not_taken_for_failed(seed):
    """eta 0.5 with the worst disturbance within the bound, drawn anywhere in it: never failed."""
    det = _detector()
    assert _feed(det, np.ones(4), 60.0, seed=5) == []
    d = np.random.default_rng(seed).uniform(-BOUND[1], BOUND[1], 120)
    decisions = _saturated(det, 0.5, 60.0, 120.0, d, seed=seed)
    assert FAILED not in [x.state for x in decisions if x.axis == 1], decisions


def _nn2_detector(quick_window_s: float) -> ThrusterFaultDetector:
    """NN-2's step and its detector settings from config/faults.toml, the quick window as given."""
    from dataclasses import replace

    from companion.fault_config import load_detector_settings

    shipped = load_detector_settings(model="nn2")[1]
    return ThrusterFaultDetector(replace(shipped, quick_window_s=quick_window_s), LIMIT, BOUND, 0.25)


def _first_failure(quick_window_s: float, seed: int, eta_y: float, seconds: float = 30.0):
    det = _nn2_detector(quick_window_s)
    assert _feed(det, np.ones(4), 60.0, seed=5 + seed, dithered=True, closed_loop=True) == []
    eta = np.ones(4)
    eta[1] = eta_y
    return det, _feed(det, eta, seconds, t0=60.0, seed=6 + seed, u_scale=1.0, dithered=True, closed_loop=True)


def test_the_quick_window_finds_a_failure_sooner_and_never_later():
    """A failed sway thruster under NN-2's dither, six disturbances: with the 3 s window of differenced rows
    the failure is found no later than by the 8 s window alone, and sooner in some; only sway is failed."""
    sooner = 0
    for seed in range(6):
        times = []
        for q in (0.0, 3.0):
            det, decisions = _first_failure(q, seed, 0.0)
            failed = [d for d in decisions if d.state == FAILED]
            assert [d.axis for d in failed] == [1] and det.failed_axes == frozenset({1}), decisions
            times.append(failed[0].t)
        assert times[1] <= times[0], (seed, times)
        sooner += times[1] <= times[0] - 1.0
    assert sooner >= 2


@pytest.mark.parametrize("seed", range(4))
def test_the_quick_window_takes_a_half_thruster_for_degraded_not_failed(seed):
    det, decisions = _first_failure(3.0, seed, 0.5, seconds=90.0)
    states = [d.state for d in decisions if d.axis == 1]
    assert FAILED not in states and DEGRADED in states, decisions
    assert abs(det.eta[1] - 0.5) < 0.1


def test_the_quick_window_gives_no_decision_on_healthy_axes():
    det = _nn2_detector(3.0)
    assert det.n_quick > 0
    assert _feed(det, np.ones(4), 600.0, seed=3, closed_loop=True, dithered=True) == []


def test_a_window_of_a_few_rows_is_not_a_windows_evidence():
    """A healthy vehicle whose first seconds read weak on sway (seven rows: eta 0.30 +- 0.22 on the long
    window) is not decided on them: a degraded decision waits for window_s of rows (before, NN-2's
    settings took sway for degraded 1.75 s into this flight and for healthy again at 25.75 s)."""
    det = _nn2_detector(0.0)
    assert _feed(det, np.ones(4), 120.0, seed=8, dithered=True, closed_loop=True) == []
    assert det.state == [HEALTHY] * 4


def test_the_gap_test_takes_the_box_the_solver_keeps_for_the_dither():
    """With the dither's room kept (core/nmpc.py set_headroom) a wound-up command sits at limit - dither
    (sway: 22 of 25 N), under 90 % of the limit: the gap test counts it as saturated all the same."""
    det = _nn2_detector(0.0)
    assert _feed(det, np.ones(4), 60.0, seed=5, dithered=True) == []
    rng = np.random.default_rng(3)
    box = LIMIT - det.dither_amplitude
    for k in range(16):
        u = np.clip(0.3 * LIMIT * rng.standard_normal(4), -box, box)
        u[1] = -box[1]
        p = det.dither()
        a = u + p
        a[1] = 10.0  # nothing of the command, a disturbance opposing it
        det.update(60.0 + 0.25 * k, u + p, a, p)
    assert det._gap_run[1] >= 16  # noqa: SLF001 - every row passed the gap test


def test_the_quick_window_setting_is_checked(tmp_path):
    from companion.fault_config import load_detector_settings

    with pytest.raises(ValueError, match="quick_window_s"):
        DetectorSettings(quick_window_s=-1.0)
    with pytest.raises(ValueError, match="quick_window_s needs a dither"):
        DetectorSettings(quick_window_s=3.0)
    with pytest.raises(ValueError, match="shorter than fail_window_s"):
        DetectorSettings(quick_window_s=8.0, fail_window_s=8.0, dither=(2.0, 3.0, 2.0, 1.0))
    assert load_detector_settings(model="nn2")[1].quick_window_s > 0.0
    assert load_detector_settings(model="nn1")[1].quick_window_s == 0.0
    bad = tmp_path / "faults.toml"
    bad.write_text("[detector]\nquick_window_s = -3\n")
    with pytest.raises(ConfigError, match="detector"):
        load_detector_settings(bad)
    bad.write_text("[detector]\nquick_window_s = 3\n")  # NN-1 has no dither: nothing to fit it on
    with pytest.raises(ConfigError, match="needs a dither"):
        load_detector_settings(bad, model="nn1")


@pytest.mark.parametrize("long_every_s", [0.0, 6.0, 8.0])
def test_a_long_fit_of_a_few_rows_is_not_evidence_later(long_every_s):
    """A healthy NN-1 flight's first 30 s, recorded (tests/data: the disturbed paper mission, seed 8),
    whose first rows read sway as weak (the short window -0.27 +- 0.25 at 6 s). The long fit is made every
    long_every fits; made at 6 s on six rows, it stood for the window until the next, and with it every
    6 s that corroborated a failure at 10 s. Whatever its schedule: no decision."""
    import json
    from dataclasses import replace
    from pathlib import Path

    from companion.fault_config import load_detector_settings

    doc = json.loads((Path(__file__).parent / "data" / "detector-nn1-seed8-start.json").read_text())
    settings = replace(load_detector_settings(model="nn1")[1], long_every_s=long_every_s)
    det = ThrusterFaultDetector(settings, np.array(doc["limit"]), np.array(doc["bound"]), doc["T"])
    decisions = []
    for row in doc["rows"]:
        decisions += det.update(row[0], np.array(row[1:5]), np.array(row[5:9]))
    assert decisions == [], decisions
    assert det.short_fits[1][0] > 0.75  # the flight's sway reads healthy by then


def _nn1_detector(**kw) -> ThrusterFaultDetector:
    """NN-1's step (1 s) and its detector settings from config/faults.toml, with ``kw`` on top."""
    from dataclasses import replace

    from companion.fault_config import load_detector_settings

    return ThrusterFaultDetector(replace(load_detector_settings(model="nn1")[1], **kw), LIMIT, BOUND, 1.0)


def _wound_up(det: ThrusterFaultDetector, fail_at: float, seconds: float, d_y: float, seed: int):
    """A healthy wandering command on every axis, then from ``fail_at`` sway delivers nothing and its
    command winds up to -25 N over 5 s (the controller against the thrust it lost) and stays; the
    disturbance on sway ``d_y`` + 1 N noise throughout (continuous across the failure)."""
    rng = np.random.default_rng(seed)
    out, walk = [], np.zeros(4)
    for k in range(int(round(seconds / det.T))):
        t = k * det.T
        walk = 0.8 * walk + 0.06 * LIMIT * rng.standard_normal(4)
        u = np.clip(walk, -LIMIT, LIMIT)
        d = rng.normal(0.0, 1.0, 4)
        d[1] += d_y
        eta = np.ones(4)
        if t >= fail_at:
            u[1] = max(-LIMIT[1], -5.0 * (t - fail_at + 1.0))
            eta[1] = 0.0
        out += det.update(t, u, eta * u + d)
    return out


def test_the_change_test_finds_a_wound_up_failure_sooner_and_never_later():
    """Sway fails at 60 s and its command runs to the limit over 5 s (as in NN-1's flights) against a small
    disturbance (3 N, opposing the command), eight draws: once saturated the short window has no wiggle to
    fit, and the gap test cannot rule a healthy axis out (eta <= (-3 + 14) / 25 = 0.44, above 0.3); the
    rows before the failure pin the disturbance, so the change test finds it no later than the short
    window alone, and sooner by 2 s or more in most (by 27 s in one)."""
    sooner = 0
    for seed in range(8):
        times = []
        for window in (0.0, 20.0):
            det = _nn1_detector(change_window_s=window)
            decisions = _wound_up(det, 60.0, 120.0, 3.0, seed)
            assert {d.axis for d in decisions} == {1}, decisions
            if window:  # without the change test a degraded decision comes first in one (30 s to failed)
                assert decisions[0].state == FAILED, decisions
            times.append(next(d.t for d in decisions if d.state == FAILED) - 60.0)
        assert 0.0 < times[1] <= times[0], (seed, times)
        assert times[1] <= 6.0, (seed, times)
        sooner += times[1] <= times[0] - 2.0
    assert sooner >= 5


@pytest.mark.parametrize("seed", range(4))
def test_the_change_test_takes_a_healthy_command_at_its_limit_for_healthy(seed):
    """The same command run to the limit, the thruster healthy (the step needs all of it): no decision."""
    det = _nn1_detector(change_window_s=20.0)
    rng = np.random.default_rng(seed)
    walk, decisions = np.zeros(4), []
    for k in range(120):
        t = float(k)
        walk = 0.8 * walk + 0.06 * LIMIT * rng.standard_normal(4)
        u = np.clip(walk, -LIMIT, LIMIT)
        if t >= 60.0:
            u[1] = max(-LIMIT[1], -5.0 * (t - 59.0))
        d = rng.normal(0.0, 1.0, 4) + np.array([0.0, 3.0, 0.0, 0.0])
        decisions += det.update(t, u, u + d)
    assert decisions == []


def test_the_change_test_gives_no_decision_on_healthy_axes():
    det = _nn1_detector()
    assert det.n_change > 0  # config/faults.toml's NN-1 has it
    assert _feed(det, np.ones(4), 900.0, seed=3, closed_loop=True) == []
    assert _feed(det, np.ones(4), 900.0, t0=900.0, seed=4) == []


def test_the_change_test_is_made_on_healthy_axes_only():
    """A 50 % sway thruster reads below 0.75 on the short window both before its degraded decision (the
    change test is made: the axis is still healthy) and after it (not made: eta ~0.5 is 0.2 from the
    failed threshold, and over a flight's fits the lowest of the splits crossed it, seed 19's flight)."""
    det = _nn1_detector()
    assert _feed(det, np.ones(4), 60.0, seed=5) == []
    eta = np.ones(4)
    eta[1] = 0.5
    before = after = 0
    for k in range(240):
        state = det.state[1]
        _feed(det, eta, 1.0, t0=60.0 + k, seed=100 + k, u_scale=1.0)
        if det.short_fits[1][2] < 0.75:  # the short window's least squares reads it low
            made = not math.isnan(det.change_fits[1][0])
            before += made and state == HEALTHY
            after += made and state == DEGRADED
    assert DEGRADED in det.state or FAILED in det.state
    assert before > 0 and after == 0, (before, after)


def test_fitting_less_often_while_healthy_decides_as_fitting_every_tick_within_the_idle_ticks():
    """NN-1 fitting every third tick while every axis reads healthy (config/faults.toml) against every
    tick, on the flight of the change test's: under half the fits while healthy, and the same decisions
    on the failure, each at most two ticks later (the first fit in doubt comes at most two ticks late;
    from it on, every tick)."""
    got, fits = {}, {}
    for idle in (0.0, 3.0):
        det = _nn1_detector(idle_fit_every_s=idle)
        assert det.idle_every == (1 if idle == 0.0 else 3)
        made, seen = 0, det.short_fits
        update = det.update

        def counting(t, u, a, p=None, _update=update, _det=det):
            nonlocal made, seen
            out = _update(t, u, a, p)
            if _det.short_fits is not seen:  # a fit was made (short_fits is a new list at each)
                seen = _det.short_fits
                made += t < 60.0
            return out

        det.update = counting
        got[idle] = _wound_up(det, 60.0, 120.0, 3.0, seed=1)
        fits[idle] = made
    assert fits[3.0] < 0.5 * fits[0.0], fits
    every, idle = got[0.0], got[3.0]
    assert [(d.axis, d.state) for d in every][:1] == [(1, FAILED)], every
    assert [(d.axis, d.state) for d in idle] == [(d.axis, d.state) for d in every]
    for a, b in zip(every, idle):
        assert 0.0 <= b.t - a.t <= 2.0 + 1e-9, (a, b)


def test_the_change_and_idle_settings_are_checked(tmp_path):
    from companion.fault_config import load_detector_settings

    with pytest.raises(ValueError, match="change_window_s"):
        DetectorSettings(change_window_s=-1.0)
    with pytest.raises(ValueError, match="longer than fail_window_s"):
        DetectorSettings(change_window_s=8.0, fail_window_s=8.0)
    with pytest.raises(ValueError, match="at most window_s and trend_s"):
        DetectorSettings(change_window_s=30.0, window_s=60.0)
    with pytest.raises(ValueError, match="idle_fit_every_s must be 0 or at least fit_every_s"):
        DetectorSettings(idle_fit_every_s=0.25, fit_every_s=0.5)
    assert load_detector_settings(model="nn1")[1].change_window_s > 0.0
    assert load_detector_settings(model="nn2")[1].change_window_s == 0.0
    bad = tmp_path / "faults.toml"
    bad.write_text("[detector]\nchange_window_s = 30\n")  # longer than [detector]'s 20 s window
    with pytest.raises(ConfigError, match="at most window_s and trend_s"):
        load_detector_settings(bad)
    bad.write_text("[detector]\nidle_fit_every_s = -1\n")
    with pytest.raises(ConfigError, match="idle_fit_every_s"):
        load_detector_settings(bad)
