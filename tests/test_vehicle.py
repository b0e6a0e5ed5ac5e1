import re
import tomllib

import numpy as np
import pytest

from companion.config import CONFIG_DIR, load_vehicle
from companion.core.schema import ConfigError


def write_variant(tmp_path, edit):
    text = (CONFIG_DIR / "vehicles" / "paper.toml").read_text()
    path = tmp_path / "vehicle.toml"
    path.write_text(edit(text))
    return path


def test_table1_values(params):
    assert params.mass == (40.0, 51.0, 51.0, 15.0)
    assert params.linear_damping == (-70.0, -100.0, -100.0, -50.0)
    assert params.quadratic_damping == (-100.0, -200.0, -100.0, -100.0)
    assert (params.weight, params.buoyancy) == (343.5, 345.0)
    assert params.speed_limits == pytest.approx((1.0, 0.12, 0.75, np.pi / 4))
    assert params.thrust_limits == (200.0, 25.0, 180.0, 100.0)


def test_immutable(params):
    with pytest.raises(AttributeError):
        params.weight = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        params.mass_array[0] = 1.0


def test_missing_key_names_key_and_file(tmp_path):
    path = write_variant(tmp_path, lambda t: re.sub(r"^m_y = .*$", "", t, flags=re.M))
    with pytest.raises(ConfigError, match=r"vehicle\.toml: mass\.m_y: missing"):
        load_vehicle(path)


def test_misspelt_key(tmp_path):
    path = write_variant(tmp_path, lambda t: t.replace("x_uu =", "x_uuu ="))
    with pytest.raises(ConfigError) as exc:
        load_vehicle(path)
    assert "damping.quadratic" in str(exc.value) and str(path) in str(exc.value)


@pytest.mark.parametrize(
    "old,new,key",
    [
        ("m_x = 40.0", "m_x = -40.0", "mass.m_x"),
        ("v = 0.12", "v = 0.0", "limits.speed.v"),
        ("z = 180.0", "z = -1.0", "limits.thrust.z"),
        ("x_u = -70.0", "x_u = 70.0", "damping.linear.x_u"),
        ("weight = 343.5", 'weight = "heavy"', "restoring.weight"),
    ],
)
def test_nonphysical_values(tmp_path, old, new, key):
    path = write_variant(tmp_path, lambda t: t.replace(old, new))
    with pytest.raises(ConfigError, match=re.escape(key)):
        load_vehicle(path)


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mass\nm_x = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_vehicle(tmp_path / "nope.toml")


def test_config_file_parses_as_documented():
    data = tomllib.loads((CONFIG_DIR / "vehicles" / "paper.toml").read_text())
    assert set(data) == {"mass", "damping", "restoring", "limits", "command", "thrusters"}


def test_a_config_error_survives_pickling_as_itself():
    # A campaign's worker process raises it; the pool pickles it to the parent (the default reduction
    # called __init__ with the one formatted string, a TypeError that broke the pool).
    import pickle

    from companion.core.schema import ConfigError

    err = ConfigError("vehicles/x.toml", "mass.m_x", "must be > 0")
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is ConfigError
    assert (back.source, back.key, str(back)) == (err.source, err.key, str(err))
