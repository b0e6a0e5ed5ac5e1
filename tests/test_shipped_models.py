"""The trained NN-1 / NN-2 shipped in config/models: loadable, accurate on their held-out sets."""

import numpy as np
import pytest

from companion.core.integrators import integrate_accurate
from companion.models_io import MODELS_DIR, load_model
from companion.training.pipeline import load_dataset

SHIPPED = [("nn1", 1.0, 48), ("nn2", 0.25, 40), ("nn1-paper", 1.0, 48), ("nn2-paper", 0.25, 40)] + [
    (n, T, h) for n, T, h in (("nn1-large", 1.0, 96), ("nn2-large", 0.25, 80)) if (MODELS_DIR / f"{n}.json").exists()
]


@pytest.mark.parametrize("name,T,hidden", SHIPPED)
def test_shipped_model_matches_its_record(name, T, hidden):
    mf = load_model(MODELS_DIR / f"{name}.json")
    assert mf.model.T == T and mf.model.hidden == hidden
    ds = load_dataset(MODELS_DIR / f"{name}.test.npz")
    per = np.mean((mf.model.step(ds.x, ds.tau) - ds.x_next) ** 2, axis=0)
    assert per.mean() == pytest.approx(mf.meta["test_mse"], rel=1e-9)
    # Far better than the RK4 baseline of Table 2 (MSE 0.036) and than predicting "no change"; the
    # heading-invariant form, which does not learn the rotation, better than the paper's form.
    assert per.mean() < (1e-4 if mf.model.form == "paper" else 2e-5)


@pytest.mark.parametrize("name,T,hidden", SHIPPED)
def test_held_out_set_is_accurate_targets(dyn, name, T, hidden):
    ds = load_dataset(MODELS_DIR / f"{name}.test.npz")
    for k in range(3):
        assert np.allclose(integrate_accurate(dyn, ds.x[k], ds.tau[k], T), ds.x_next[k], atol=1e-9)


@pytest.mark.parametrize("name,T,hidden", SHIPPED)
def test_rollout_across_pi_stays_continuous(dyn, name, T, hidden):
    """A steady turn through +-pi several times: psi never jumps and the path follows the plant."""
    model = load_model(MODELS_DIR / f"{name}.json").model
    steps = int(round(40.0 / T))
    U = np.tile([80.0, 0.0, 0.0, 30.0], (steps, 1))
    x0 = np.array([0, 0, 5, 2.8, 0.3, 0, 0, 0.3])
    X = model.rollout(x0, U)
    assert np.all(np.abs(np.diff(X[:, 3])) < 1.0)  # no 2 pi jumps
    assert X[-1, 3] - X[0, 3] > 2 * np.pi  # it really crossed +-pi more than once
    x = x0.copy()
    for k in range(min(steps, int(8 / T))):
        x = integrate_accurate(dyn, x, U[k], T)
        assert np.abs(X[k + 1, :3] - x[:3]).max() < 0.05 * (k + 1) ** 0.5 + 0.05
