import json

import numpy as np
import pytest

from companion.models_io import ModelFileError, load_model, resolve_model_path, save_model
from tests.conftest import random_network


@pytest.fixture
def saved(tmp_path):
    net = random_network(np.random.default_rng(1))
    path = tmp_path / "m.json"
    save_model(path, net, "test", {"test_mse": 1e-6})
    return net, path


def test_round_trip(saved):
    net, path = saved
    mf = load_model(path)
    assert mf.name == "test" and mf.meta["test_mse"] == 1e-6
    x, u = np.ones(8) * 0.1, np.ones(4)
    assert np.array_equal(mf.model.step(x, u), net.step(x, u))


def edit(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda d: d["weights"]["b"].__setitem__(0, 0.123), "checksum"),
        (lambda d: d.__setitem__("version", 99), "incompatible"),
        (lambda d: d.__setitem__("format", "something-else"), "not a model file"),
        (lambda d: d.pop("T"), "missing field 'T'"),
        (lambda d: d.__setitem__("T", -1), "T must be"),
        (lambda d: d.__setitem__("hidden", 3), "neurons"),
    ],
)
def test_corrupt_or_incompatible(saved, mutate, message):
    _, path = saved
    edit(path, mutate)
    with pytest.raises(ModelFileError, match=message):
        load_model(path)


def test_wrong_shape_detected_even_with_valid_checksum(saved):
    from companion.models_io import _checksum

    _, path = saved

    def break_shape(d):
        d["weights"]["W_u"] = d["weights"]["W_u"][:-1]
        d["sha256"] = _checksum(d["weights"])

    edit(path, break_shape)
    with pytest.raises(ModelFileError, match="shape"):
        load_model(path)


def test_truncated_file(saved):
    _, path = saved
    path.write_text(path.read_text()[:100])
    with pytest.raises(ModelFileError, match="JSON"):
        load_model(path)


def test_unknown_name_lists_known():
    with pytest.raises(ModelFileError, match="known: .*nn1"):
        resolve_model_path("nn9")
