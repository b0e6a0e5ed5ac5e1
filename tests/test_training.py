"""Real (small) training with torch, and the data generator."""

import json

import numpy as np
import pytest

from companion.training.data import SamplingBox, generate

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def box(params):
    return SamplingBox.for_vehicle(params, (14.0, 14.0, 14.0, 2.2))


def test_box_covers_thrust_plus_disturbance(params, box):
    assert box.tau[1] == pytest.approx(1.1 * (params.thrust_limits[1] + 14.0))
    assert box.psi == pytest.approx(1.1 * np.pi)
    assert box.velocity[1] == pytest.approx(1.1 * 0.12)


def test_generation_reproducible_and_parallel_equals_serial(params, box):
    a = generate(params, box, 24, 0.25, seed=3, workers=1, chunk=5)
    b = generate(params, box, 24, 0.25, seed=3, workers=2, chunk=7)
    c = generate(params, box, 24, 0.25, seed=4, workers=1)
    assert np.array_equal(a.x, b.x) and np.allclose(a.x_next, b.x_next, rtol=0, atol=1e-14)
    assert not np.array_equal(a.x, c.x)
    assert np.all(np.abs(a.tau) <= np.asarray(box.tau)) and np.all(np.abs(a.x[:, 3]) <= box.psi)


def test_fit_learns_and_export_folds_scaling(params, box):
    from companion.training.train import TrainSettings, fit

    ds = generate(params, box, 400, 0.25, seed=5, workers=1)
    test = generate(params, box, 200, 0.25, seed=6, workers=1)
    scale = np.array([box.psi, *box.velocity, *box.tau])
    res = fit(ds.x, ds.tau, ds.x_next, 0.25, scale,
              TrainSettings(hidden=10, adam_steps=200, lm_iterations=40, seed=1))
    baseline = np.mean((ds.x_next - ds.x_next.mean(axis=0)) ** 2)  # predicting the mean
    held_out = np.mean((res.model.step(test.x, test.tau) - test.x_next) ** 2)
    assert res.train_mse < baseline / 100
    assert held_out < baseline / 50
    lm_losses = [loss for stage, _, loss in res.history if stage.startswith("lm")]
    assert lm_losses[-1] < lm_losses[0]  # Levenberg-Marquardt improved on Adam


def test_train_cli_writes_loadable_model(tmp_path, capsys):
    from companion.cli import main
    from companion.models_io import load_model

    rc = main(["train", "--model", "nn2", "--out", str(tmp_path), "--train-samples", "120",
               "--test-samples", "40", "--hidden", "6", "--adam-steps", "50", "--lm-iterations", "5",
               "--quiet", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    mf = load_model(tmp_path / "nn2.json")
    assert mf.model.hidden == 6 and mf.model.T == 0.25
    assert mf.meta["test_mse"] == pytest.approx(summary["test_mse"])
    assert set(mf.meta["versions"]) >= {"numpy", "scipy", "torch", "python"}
    assert (tmp_path / "nn2.test.npz").exists()


def test_train_unknown_model_is_clear_error(capsys):
    from companion.cli import main

    assert main(["train", "--model", "nn7", "--quiet"]) == 2
    assert "known: nn1" in capsys.readouterr().err
