"""The vehicle file's ``[thrusters]`` table (issue 19, item 3): per motor by ESC index its factors on the
4-DOF axes. Optional (one motor per axis without it); left out of the vehicle fingerprint, so the shipped
models still load for their vehicles."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from companion.config import load_vehicle, resolve_vehicle
from companion.core.schema import ConfigError
from companion.core.vehicle import ThrusterTable
from companion.models_io import check_vehicle, load_model, resolve_model_path, vehicle_record

PAPER_TABLE = re.compile(r"^\[thrusters\].*\Z", re.S | re.M)


def _paper_without_table() -> str:
    text = resolve_vehicle(None).read_text()
    stripped = PAPER_TABLE.sub("", text)
    assert stripped != text and "[thrusters]" not in stripped
    return stripped


def _with_table(tmp_path, table: str):
    path = tmp_path / "vehicle.toml"
    path.write_text(_paper_without_table() + "\n[thrusters]\n" + table + "\n")
    return path


def test_absent_table_is_one_motor_per_axis(tmp_path):
    path = tmp_path / "old.toml"
    path.write_text(_paper_without_table())
    old = load_vehicle(path)
    assert old.thrusters is None
    assert old.motor_table == ThrusterTable.identity()
    np.testing.assert_array_equal(old.motor_table.matrix, np.eye(4))
    assert old.motor_table.esc == (0, 1, 2, 3)
    # the shipped paper file writes the same table out
    assert load_vehicle().motor_table == ThrusterTable.identity()


def test_vectored_frames_follow_ardupilot():
    heavy = load_vehicle(resolve_vehicle("bluerov2-heavy")).motor_table
    sitl = load_vehicle(resolve_vehicle("ardusub-sitl")).motor_table
    assert heavy.esc == tuple(range(8)) and sitl.esc == tuple(range(6))
    for table in (heavy, sitl):
        m = table.matrix
        # four horizontal thrusters share X, Y and N with factors +-1 and no heave; the rest heave only
        assert np.all(np.abs(m[:4, [0, 1, 3]]) == 1.0) and np.all(m[:4, 2] == 0.0)
        assert np.all(m[4:, 2] == 1.0) and np.all(m[4:, [0, 1, 3]] == 0.0)
        # a pure surge, sway or yaw demand nets on its own axis only (the columns are orthogonal)
        gram = m[:4].T @ m[:4]
        assert gram[0, 1] == gram[0, 3] == gram[1, 3] == 0.0
    np.testing.assert_array_equal(heavy.matrix[:6], sitl.matrix)  # the same first six motors


def test_table_is_left_out_of_the_fingerprint(tmp_path):
    paper = load_vehicle()
    bare = tmp_path / "bare.toml"
    bare.write_text(_paper_without_table())
    other = load_vehicle(_with_table(tmp_path, "0 = [1.0, 0.0, 0.0, 0.0]\n1 = [0.0, 1.0, 0.0, 0.5]\n"
                                               "5 = [0.0, 0.0, 1.0, 0.0]\n7 = [0.0, 0.0, 0.0, 1.0]"))
    assert other.motor_table.esc == (0, 1, 5, 7)
    assert load_vehicle(bare).fingerprint() == paper.fingerprint() == other.fingerprint()
    assert dataclasses.replace(paper, thrusters=None).fingerprint() == paper.fingerprint()
    # ... and so every shipped model still matches its vehicle, tables and all
    for vehicle, model in (("paper", "nn1"), ("bluerov2-heavy", "bluerov2-heavy/nn1"),
                           ("ardusub-sitl", "ardusub-sitl/nn1")):
        path = resolve_vehicle(vehicle)
        record = vehicle_record(load_vehicle(path), path)
        assert check_vehicle(load_model(resolve_model_path(model)), record) is None, vehicle


def test_keys_sort_by_esc_index(tmp_path):
    v = load_vehicle(_with_table(tmp_path, "3 = [0.0, 0.0, 0.0, 1.0]\n0 = [1.0, 0.0, 0.0, 0.0]\n"
                                           "2 = [0.0, 0.0, 1.0, 0.0]\n1 = [0.0, 1.0, 0.0, 0.0]"))
    assert v.motor_table == ThrusterTable.identity()
    assert not v.motor_table.matrix.flags.writeable


@pytest.mark.parametrize("table,key,message", [
    ("", "thrusters", "is empty"),
    ("a = [1.0, 0.0, 0.0, 0.0]", "thrusters.a", "not an ESC index"),
    ("01 = [1.0, 0.0, 0.0, 0.0]", "thrusters.01", "not an ESC index"),
    ("32 = [1.0, 0.0, 0.0, 0.0]", "thrusters.32", "not an ESC index"),
    ("0 = [1.0, 0.0, 0.0]", "thrusters.0", "list of 4 numbers"),
    ("0 = [1.0, 0.0, 0.0, true]", "thrusters.0", "element 3"),
    ("0 = [1.0, 0.0, 0.0, nan]", "thrusters.0", "element 3"),
    ("0 = 1.0", "thrusters.0", "list of 4 numbers"),
    ("0 = [1.0, 1.0, 1.0, 1.0]\n1 = [0.0, 0.0, 0.0, 0.0]", "thrusters.1", "moves none"),
    ("0 = [1.0, 1.0, 0.0, 1.0]\n1 = [1.0, -1.0, 0.0, 1.0]", "thrusters", "no motor drives axis z"),
])
def test_bad_tables_are_refused_naming_key_and_file(tmp_path, table, key, message):
    path = _with_table(tmp_path, table)
    with pytest.raises(ConfigError) as exc:
        load_vehicle(path)
    assert exc.value.key == key and message in exc.value.message and str(path) in str(exc.value)


def test_table_object_checks_itself():
    with pytest.raises(ValueError, match="strictly increasing"):
        ThrusterTable((1, 0), ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="2 ESC indices for 1"):
        ThrusterTable((0, 1), ((1.0, 0.0, 0.0, 0.0),))
