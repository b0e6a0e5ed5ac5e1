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


def test_forms_round_trip_and_old_files_load_as_the_papers(tmp_path):
    from companion.core.dtmodel import InvariantNeuralDTModel, NeuralDTModel
    from companion.models_io import VERSION
    from tests.conftest import random_invariant_network

    inv = random_invariant_network(np.random.default_rng(2))
    path = tmp_path / "inv.json"
    save_model(path, inv, "inv", {})
    data = json.loads(path.read_text())
    assert data["form"] == "heading-invariant" and data["version"] == VERSION and "A_nu" in data["weights"]
    mf = load_model(path)
    assert isinstance(mf.model, InvariantNeuralDTModel)
    x, u = np.full(8, 0.1), np.ones(4)
    assert np.array_equal(mf.model.step(x, u), inv.step(x, u))
    assert (path.stat().st_mode & 0o777) & 0o044  # readable by others, as any file the user writes
    # A version 1 file (no form) is the paper's form.
    old = tmp_path / "old.json"
    save_model(old, random_network(np.random.default_rng(3)), "old", {})
    edit(old, lambda d: (d.__setitem__("version", 1), d.pop("form")))
    assert isinstance(load_model(old).model, NeuralDTModel)
    shipped = load_model(resolve_model_path("nn1-paper"))  # as shipped before the form existed
    assert shipped.model.form == "paper" and json.loads(shipped.path.read_text())["version"] == 1


@pytest.mark.parametrize("mutate,message", [
    (lambda d: d.__setitem__("form", "cubic"), "unknown model form 'cubic'"),
    (lambda d: d.pop("form"), "unknown model form None"),
    (lambda d: d.__setitem__("form", "paper"), "the weights of a paper model must hold"),
    (lambda d: (d.__setitem__("version", 1)), "a version 1 model file is of the paper's form"),
])
def test_a_form_that_does_not_match_is_refused_by_name(tmp_path, mutate, message):
    from tests.conftest import random_invariant_network

    path = tmp_path / "inv.json"
    save_model(path, random_invariant_network(np.random.default_rng(4)), "inv", {})
    edit(path, mutate)
    with pytest.raises(ModelFileError, match=message.replace("(", r"\(")) as info:
        load_model(path)
    assert str(path) in str(info.value)
