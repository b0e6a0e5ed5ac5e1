"""Issue 20: where files are found and written (paths.py), the extras' errors, HPIPM's prototypes checked
against its headers and the fallback to PIQP when it is absent. The wheel itself: tests/test_wheel.py."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from companion import paths
from companion.config import CONFIG_DIR, load_mission, named_configs, resolve_named
from companion.core.schema import ConfigError
from companion.extras import MissingExtra, require
from companion.solvers import hpipm

ROOT = Path(__file__).resolve().parent.parent


# ----- user files over the shipped ones ---------------------------------------------------------
def test_a_config_dir_overrides_by_name_and_adds_its_own(tmp_path, monkeypatch):
    (tmp_path / "missions").mkdir()
    text = (CONFIG_DIR / "missions" / "smoke-line.toml").read_text()
    (tmp_path / "missions" / "paper.toml").write_text(text.replace('name = "smoke-line"', 'name = "mine"'))
    (tmp_path / "missions" / "extra.toml").write_text(text.replace('name = "smoke-line"', 'name = "extra"'))
    monkeypatch.setenv(paths.CONFIG_ENV, str(tmp_path))
    assert load_mission("paper").name == "mine"  # the user's file of that name
    assert load_mission("extra").name == "extra"
    assert load_mission("dive").name == "dive"  # what the user's folder lacks: the shipped one
    listed = named_configs("missions")
    assert listed["paper"] == tmp_path / "missions" / "paper.toml"
    assert listed["dive"] == CONFIG_DIR / "missions" / "dive.toml"
    with pytest.raises(ConfigError, match="extra"):  # an unknown name lists the user's too
        resolve_named("missions", "nope")
    monkeypatch.delenv(paths.CONFIG_ENV)
    assert load_mission("paper").name == "paper"


def test_storage_dirs_outside_a_checkout_go_under_xdg_state(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(paths, "IN_CHECKOUT", False)
    assert paths.storage_dir("state") == str(tmp_path / "xdg" / "auv-companion" / "state")
    assert paths.storage_dir("/var/lib/x") == "/var/lib/x"
    assert paths.storage_dir("") is None and paths.storage_dir(None) is None
    monkeypatch.setattr(paths, "IN_CHECKOUT", True)  # a checkout: relative to the working directory, as ever
    assert paths.storage_dir("state") == "state"


def test_outside_a_checkout_xdg_config_home_is_searched(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "IN_CHECKOUT", False)
    monkeypatch.delenv(paths.CONFIG_ENV, raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    assert paths.user_config_dirs() == (tmp_path / "auv-companion",)
    monkeypatch.setenv(paths.CONFIG_ENV, str(tmp_path / "given"))
    assert paths.user_config_dirs() == (tmp_path / "given", tmp_path / "auv-companion")


# ----- extras --------------------------------------------------------------------------------------
def test_an_absent_extra_is_named(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails as if not installed
    with pytest.raises(MissingExtra, match=r"the figures needs matplotlib.*auv-nmpc-companion\[plots\]"):
        require("matplotlib", "the figures")
    monkeypatch.setitem(sys.modules, "dronecan", None)
    with pytest.raises(MissingExtra, match=r"\[can\]"):
        require("dronecan", "thrust over CAN")


def test_the_command_line_says_which_extra_in_one_line(tmp_path, monkeypatch, capsys):
    from companion.cli import main

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    rc = main(["simulate", "--model", "nn1", "--max-time", "2", "--plots", str(tmp_path / "figs")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("error: the figures needs matplotlib") and "[plots]" in err[-1]
    assert not any("Traceback" in line for line in err)


# ----- HPIPM -------------------------------------------------------------------------------------
needs_hpipm = pytest.mark.skipif(not hpipm.available(), reason="no HPIPM library (the 'fast' extra)")


def _headers() -> Path:
    return Path(hpipm.info()["library"]).parent / "include"


@needs_hpipm
def test_hpipm_prototypes_are_checked_against_the_shipped_headers():
    assert "checked against" in hpipm.info()["prototypes"]
    protos = hpipm.header_prototypes(_headers())
    lib = hpipm.library()
    # what the headers say, read independently of the declarations: setters (int, double*, struct*)
    assert protos["d_ocp_qp_set_B"] == ("void", ("int", "pointer", "pointer"))
    assert protos["d_ocp_qp_dim_memsize"] == ("size", ("int",))
    assert [hpipm._ctypes_kind(t) for t in lib.d_ocp_qp_set_B.argtypes] == ["int", "pointer", "pointer"]


@needs_hpipm
def test_a_header_that_disagrees_refuses_the_library(tmp_path, monkeypatch):
    for h in _headers().glob("hpipm_*.h"):
        shutil.copy(h, tmp_path / h.name)
    qp_h = tmp_path / "hpipm_d_ocp_qp.h"
    text = qp_h.read_text()
    old = "void d_ocp_qp_set_B(int stage, double *mat, struct d_ocp_qp *qp);"
    assert old in text
    qp_h.write_text(text.replace(old, "void d_ocp_qp_set_B(int stage, int ld, double *mat, struct d_ocp_qp *qp);"))
    monkeypatch.setenv("COMPANION_HPIPM_INCLUDE", str(tmp_path))
    with pytest.raises(ValueError, match=r"d_ocp_qp_set_B\(int, int, pointer, pointer\)"):
        hpipm.check_prototypes(hpipm.library(), Path(hpipm.info()["library"]))
    elsewhere = tmp_path / "lib" / "libhpipm.so"  # no headers beside it: used, and said to be unchecked
    monkeypatch.delenv("COMPANION_HPIPM_INCLUDE")
    assert hpipm.check_prototypes(hpipm.library(), elsewhere).startswith("prototypes unchecked")


@needs_hpipm
def test_without_a_usable_hpipm_the_controller_falls_back_to_piqp(tmp_path):
    """In a process where every HPIPM candidate is refused (headers that disagree): a config naming hpipm
    on the sparse formulation gets PIQP and a note; on the condensed one it is still an error."""
    for h in _headers().glob("hpipm_*.h"):
        (tmp_path / h.name).write_text(h.read_text().replace("double *mat, struct d_ocp_qp *qp)",
                                                            "int *mat, int n, struct d_ocp_qp *qp)"))
    code = (
        "import json\n"
        "from companion.config import load_controller\nfrom companion.core.schema import ConfigError\n"
        "c = load_controller('nn1', overrides={'qp_backend': 'hpipm', 'formulation': 'sparse', 'horizon': 40})\n"
        "try:\n    load_controller('nn1', overrides={'qp_backend': 'hpipm', 'formulation': 'condensed'})\n"
        "    cond = 'accepted'\nexcept ConfigError as exc:\n    cond = str(exc)\n"
        "print(json.dumps([c.nmpc.qp_backend, c.nmpc.formulation, c.notes, cond]))\n")
    env = dict(os.environ, COMPANION_HPIPM_INCLUDE=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    backend, formulation, notes, cond = json.loads(out.stdout)
    assert (backend, formulation) == ("piqp", "sparse")
    assert len(notes) == 1 and "hpipm unavailable" in notes[0] and "headers" in notes[0]
    assert "nmpc.qp_backend" in cond and "hpipm" in cond


# ----- a model file of one's own ----------------------------------------------------------------------------
def test_a_model_file_alone_flies_with_the_default_settings(tmp_path, capsys):
    """--model FILE for a network that controller.toml has no table for: [nmpc]'s settings (N = 10) or the
    file's own under meta["controller"], instead of 'no controller settings for model'."""
    from companion.cli import main
    from companion.config import load_controller

    data = json.loads((CONFIG_DIR / "models" / "nn1.json").read_text())
    data["name"] = "my-auv"  # the checksum covers the weights, not the name
    mine = tmp_path / "my-auv.json"
    mine.write_text(json.dumps(data))
    rc = main(["simulate", "--model", str(mine), "--phases", "1", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["completed"] and summary["horizon"] == 10
    c = load_controller("my-auv", model_settings={"horizon": 12, "qp_backend": "piqp"})
    assert (c.nmpc.horizon, c.nmpc.qp_backend) == (12, "piqp") and "model file's on top" in c.notes[0]
    with pytest.raises(ConfigError, match="horizn"):  # the file's settings are checked like the table's
        load_controller("my-auv", model_settings={"horizn": 12})


# ----- the benches' own options -------------------------------------------------------------------
def test_each_bench_has_its_own_options(capsys):
    from companion.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["bench", "mpc", "--horizons", "10,40", "--backends", "daqp", "--repeat", "2"])
    assert (args.what, args.horizons, args.repeat) == ("mpc", "10,40", 2)
    assert parser.parse_args(["bench", "faults", "--model", "nn2", "--soak"]).soak
    for wrong in (["bench", "model", "--horizons", "10"], ["bench", "startup", "--soak"], ["bench", "suite"]):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(wrong)
        assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unrecognized arguments: --horizons 10" in err and "--campaign" in err


def test_bench_mpc_plans_as_many_runs_as_it_flies(monkeypatch, capsys):
    """The bar's total (planned_mpc_runs) is the number of flights bench mpc makes: each flight is
    recorded instead of flown (flying them is bench mpc's own business, and minutes long)."""
    from companion.bench import mpc as bench_mpc
    from companion.cli import main
    from companion.cli_bench import planned_mpc_runs

    flown = []

    def record(model, N, backend, mission, scenario, formulation, repeat):
        flown.append((model, N, backend, formulation))
        return {"model": model, "N": N, "backend": backend, "formulation": formulation,
                "tick_ms": {"median": 1.0 + N / 100, "p95": 2.0, "p99": 2.0, "max": 3.0}}

    monkeypatch.setattr(bench_mpc, "run_one", record)
    backends = ("daqp", "piqp", "quadprog")
    for horizons in ((10,), (10, 40, 160)):
        flown.clear()
        main(["bench", "mpc", "--models", "nn1,nn2", "--horizons", ",".join(map(str, horizons)),
              "--backends", ",".join(backends), "--peers", "", "--json", "--quiet"])
        capsys.readouterr()
        assert len(set(flown)) == len(flown) > 0
        assert planned_mpc_runs(("nn1", "nn2"), horizons, backends, ("condensed", "sparse"), ()) == len(flown)


# ----- a run started again from the same state dir ----------------------------------------------------------
def test_a_restart_says_which_saved_parameters_it_took_up(tmp_path, capsys):
    from companion.persist import atomic_write_json
    from tests.test_gcs import close, make_companion

    state = tmp_path / "state"
    c = make_companion(state)
    try:
        defaults = dict(c.table.values)
    finally:
        close(c)
    capsys.readouterr()
    atomic_write_json(state / "params.json", {**defaults, "NMPC_HORIZON": 20.0})  # as the first run left it
    c = make_companion(state)
    try:
        assert c.ap.settings.horizon == 20
    finally:
        close(c)
    said = [line for line in capsys.readouterr().err.splitlines() if "taken up from" in line]
    assert len(said) == 1 and "NMPC_HORIZON=20" in said[0] and "1 parameters differ" in said[0]
    assert str(state / "params.json") in said[0]


def test_a_config_dir_s_model_is_found_by_name(tmp_path, monkeypatch):
    from companion.models_io import MODELS_DIR, ModelFileError, resolve_model_path

    (tmp_path / "models").mkdir()
    shutil.copy(MODELS_DIR / "nn1.json", tmp_path / "models" / "mine.json")
    monkeypatch.setenv(paths.CONFIG_ENV, str(tmp_path))
    assert resolve_model_path("mine") == tmp_path / "models" / "mine.json"
    assert resolve_model_path("nn2") == MODELS_DIR / "nn2.json"  # the shipped ones still there
    with pytest.raises(ModelFileError, match="known: .*mine"):
        resolve_model_path("nope")


def test_python_dash_m_companion_is_the_command():
    """``python -m companion`` (a checkout without the entry point installed) runs the same CLI."""
    import subprocess
    import sys

    from companion import __version__

    r = subprocess.run([sys.executable, "-m", "companion", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"companion {__version__}"
