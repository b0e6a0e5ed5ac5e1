"""A vehicle is a file you pass (issue 18, part 1): --vehicle / --controller / --models-dir reach what they
configure, model files carry their vehicle's fingerprint and a model for another vehicle is refused,
`companion train --out` reproduces its model file, `companion run --connect` and the old --vehicle HOST:PORT."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_vehicle, resolve_vehicle
from companion.models_io import ModelMismatchError, check_vehicle, load_model, resolve_model_path, vehicle_record
from companion.training.stamp import stamp

X_LIMIT = 20.0  # N: below the ~32 N of drag the smoke line needs at 0.32 m/s, so the limit binds


def _vehicle(tmp_path: Path, name: str = "weak-surge", x_limit: float = X_LIMIT) -> Path:
    """The paper's vehicle with a surge thrust limit (and full scale) of ``x_limit``."""
    text = resolve_vehicle(None).read_text()
    text = text.replace("x = 200.0              # N, surge", f"x = {x_limit}              # N, surge")
    text = text.replace("full_scale = [200.0, 25.0, 180.0, 100.0]", f"full_scale = [{x_limit}, 25.0, 180.0, 100.0]")
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    assert load_vehicle(path).thrust_limits[0] == x_limit and load_vehicle(path).full_scale[0] == x_limit
    return path


def _models_for(tmp_path: Path, vehicle: Path, names=("nn1",)) -> Path:
    """A model folder whose files say they were trained for ``vehicle`` (copies of the shipped weights)."""
    folder = tmp_path / "models"
    folder.mkdir()
    for name in names:
        (folder / f"{name}.json").write_bytes(resolve_model_path(name).read_bytes())
        stamp(folder / f"{name}.json", vehicle, force=True)
    return folder


def _companion(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


# ----- the fingerprint ---------------------------------------------------------------------------
def test_fingerprint_follows_every_parameter_and_not_the_file_name(tmp_path):
    paper = load_vehicle()
    same = tmp_path / "renamed.toml"
    same.write_text(resolve_vehicle(None).read_text() + "\n# a comment changes nothing\n")
    assert load_vehicle(same).fingerprint() == paper.fingerprint()
    import dataclasses

    for field in dataclasses.fields(paper):
        value = getattr(paper, field.name)
        if value is None or not field.metadata.get("fingerprint", True):
            continue  # thrusters: left out on purpose (tests/test_vehicle_thrusters.py)
        changed = (value * 1.001 if isinstance(value, float)
                   else tuple(v * 1.001 if i == len(value) - 1 else v for i, v in enumerate(value)))
        assert dataclasses.replace(paper, **{field.name: changed}).fingerprint() != paper.fingerprint(), field.name


def test_shipped_models_record_the_paper_vehicle():
    paper = vehicle_record(load_vehicle(), resolve_vehicle(None))
    for name in ("nn1", "nn2", "nn1-large", "nn2-large", "nn1-paper", "nn2-paper"):
        mf = load_model(resolve_model_path(name))
        assert mf.meta["vehicle"]["fingerprint"] == paper["fingerprint"], name
        assert mf.meta["vehicle"]["name"] == "paper"
        assert check_vehicle(mf, paper) is None


def test_vehicle_names_resolve_like_missions(tmp_path):
    assert resolve_vehicle("paper") == resolve_vehicle(None)
    from companion.core.schema import ConfigError

    with pytest.raises(ConfigError, match="no vehicle named 'no-such-auv'.*paper"):
        resolve_vehicle("no-such-auv")
    path = _vehicle(tmp_path)
    assert resolve_vehicle(str(path)) == path


# ----- simulate flies the vehicle it is given -----------------------------------------------------
def test_simulate_flies_with_the_vehicle_files_limits(tmp_path):
    from companion.sim import simulate

    weak = _vehicle(tmp_path)
    kw = dict(mission="smoke-line", phases=1, max_time_s=40.0)
    paper_summary, paper_log = simulate("rk4-T1-h0.25", "nominal", **kw)
    summary, log = simulate("rk4-T1-h0.25", "nominal", vehicle=weak, **kw)
    assert summary["vehicle"]["fingerprint"] == load_vehicle(weak).fingerprint() != paper_summary["vehicle"][
        "fingerprint"]
    assert summary["vehicle"]["name"] == "weak-surge"
    tau_paper, tau = np.abs(paper_log.column("tau_x")), np.abs(log.column("tau_x"))
    assert tau_paper.max() > 1.5 * X_LIMIT  # the paper's vehicle needs more than the weak one has
    assert tau.max() <= X_LIMIT * (1 + 1e-6)  # the controller's input limit is the vehicle file's
    assert tau.max() >= 0.9 * X_LIMIT  # ... and it is what binds
    # the observer's bound is the controller's share of this vehicle's thrust limit
    assert summary["observer_bound"][0] == pytest.approx(paper_summary["observer_bound"][0] * X_LIMIT / 200.0)
    assert summary["observer_bound"][1:] == paper_summary["observer_bound"][1:]


def test_simulate_reads_the_controller_file_it_is_given(tmp_path):
    from companion.config import CONFIG_DIR
    from companion.sim import simulate

    ctrl = tmp_path / "controller.toml"
    text = (CONFIG_DIR / "controller.toml").read_text()
    assert "horizon = " in text
    import re

    ctrl.write_text(re.sub(r"(?m)^horizon = \d+", "horizon = 7", text))
    summary, _ = simulate("nn1", "nominal", "smoke-line", phases=1, max_time_s=10.0, controller_file=ctrl)
    assert summary["horizon"] == 7 and summary["controller_file"] == str(ctrl)


# ----- a model for another vehicle ----------------------------------------------------------------
def test_a_model_for_another_vehicle_is_refused_naming_both(tmp_path):
    from companion.sim import simulate

    weak = _vehicle(tmp_path)
    paper_fp, weak_fp = load_vehicle().fingerprint(), load_vehicle(weak).fingerprint()
    kw = dict(mission="smoke-line", phases=1, max_time_s=10.0)
    with pytest.raises(ModelMismatchError) as err:
        simulate("nn1", "nominal", vehicle=weak, **kw)
    text = str(err.value)
    assert "model nn1 was trained for vehicle paper" in text and "the vehicle is weak-surge" in text
    assert paper_fp[:12] in text and weak_fp[:12] in text
    summary, _ = simulate("nn1", "nominal", vehicle=weak, allow_model_mismatch=True, **kw)
    assert summary["allow_model_mismatch"] is True
    assert any("allowed by --allow-model-mismatch" in n for n in summary["model_notes"])
    # the plant may differ from the model: that is what [plant] and --plant are for
    from sitl.mismatch import PlantSpec

    summary, _ = simulate("nn1", "nominal", plant=PlantSpec.parse(["vehicle=" + str(weak), "mass=1.05"]), **kw)
    assert "model_notes" not in summary
    # and from the command line: status 2, both fingerprints in the one-line error
    res = _companion("simulate", "--model", "nn1", "--mission", "smoke-line", "--phases", "1", "--max-time", "10",
                     "--vehicle", str(weak), "--json")
    assert res.returncode == 2 and paper_fp[:12] in res.stderr and weak_fp[:12] in res.stderr, res.stderr


def test_a_model_without_fingerprint_loads_with_a_warning(tmp_path, capsys):
    from companion.sim import simulate

    data = json.loads(resolve_model_path("nn1").read_text())
    del data["meta"]["vehicle"]
    old = tmp_path / "old-nn1.json"
    old.write_text(json.dumps(data))
    summary, _ = simulate(str(old), "nominal", "smoke-line", phases=1, max_time_s=10.0)
    (note,) = summary["model_notes"]
    assert "records no vehicle fingerprint" in note
    assert capsys.readouterr().err.count("records no vehicle fingerprint") == 1


def test_campaign_spec_checks_models_against_its_vehicle(tmp_path):
    from companion.campaign.spec import load_spec
    from companion.core.schema import ConfigError

    weak = _vehicle(tmp_path)
    spec = tmp_path / "c.toml"
    spec.write_text(f'name = "c"\nvehicle = "{weak.name}"\n[run]\nmax_wall_s = 60.0\nphases = 1\n'
                    '[factors]\nmissions = ["smoke-line"]\nmodels = ["nn1"]\nscenarios = ["nominal"]\n')
    with pytest.raises(ConfigError, match="trained for vehicle paper .* the vehicle is weak-surge"):
        load_spec(spec)
    folder = _models_for(tmp_path, weak)
    (run,) = load_spec(spec, models_dir=folder).runs
    assert run.project.vehicle.sha256 == __import__("hashlib").sha256(weak.read_bytes()).hexdigest()
    assert "--vehicle" in run.command_args() and str(folder / "nn1.json") in run.command()
    # the worker flies the bytes it is sent, with the spec's vehicle
    from companion.campaign.worker import execute_run

    sent = {run.project.vehicle.sha256: weak.read_bytes()}
    res = execute_run(run, (folder / "nn1.json").read_bytes(), sent)
    assert res["status"] == "ok", res["error"]
    assert res["summary"]["vehicle"]["fingerprint"] == load_vehicle(weak).fingerprint()
    from companion.config import load_controller

    paper_bound = load_controller("nn1").observer_bound[0]
    assert res["summary"]["observer_bound"][0] == pytest.approx(paper_bound * X_LIMIT / 200.0)


# ----- companion run / demo with a vehicle file and a model folder --------------------------------
def test_run_takes_vehicle_and_models_dir_and_connect(tmp_path):
    import socket

    weak = _vehicle(tmp_path)
    folder = _models_for(tmp_path, weak)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:  # a port nobody answers on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    summary = tmp_path / "s.json"
    res = _companion("run", "--connect", f"127.0.0.1:{port}", "--vehicle", str(weak), "--models-dir", str(folder),
                     "--vehicle-timeout", "0.3", "--no-gcs", "--quiet", "--state-dir", str(tmp_path / "st"),
                     "--summary", str(summary), timeout=120)
    assert res.returncode == 1 and "use --connect" not in res.stderr, res.stderr
    s = json.loads(summary.read_text())
    assert s["vehicle"]["fingerprint"] == load_vehicle(weak).fingerprint()
    assert s["models_dir"] == str(folder) and "model_notes" not in s
    # companion.toml may name the vehicle file ([vehicle] file, relative to it); --vehicle would win
    from companion.config import config_file

    cfg = tmp_path / "companion.toml"
    text = config_file("companion.toml").read_text()
    cfg.write_text(text.replace("[vehicle]\n", '[vehicle]\nfile = "weak-surge.toml"\n', 1))
    res = _companion("run", "--config", str(cfg), "--connect", f"127.0.0.1:{port}", "--models-dir", str(folder),
                     "--vehicle-timeout", "0.3", "--no-gcs", "--quiet", "--state-dir", str(tmp_path / "st1"),
                     "--summary", str(summary), timeout=120)
    assert res.returncode == 1, res.stderr
    assert json.loads(summary.read_text())["vehicle"]["fingerprint"] == load_vehicle(weak).fingerprint()
    # the old form: --vehicle HOST:PORT is still the address, with a note
    res = _companion("run", "--vehicle", f"127.0.0.1:{port}", "--vehicle-timeout", "0.3", "--no-gcs", "--quiet",
                     "--state-dir", str(tmp_path / "st2"), "--summary", str(summary), timeout=120)
    assert res.returncode == 1
    assert f"use --connect 127.0.0.1:{port}" in res.stderr
    assert json.loads(summary.read_text())["vehicle"]["name"] == "paper"
    # and the shipped model for the weak vehicle is refused before anything starts
    res = _companion("run", "--connect", f"127.0.0.1:{port}", "--vehicle", str(weak), "--vehicle-timeout", "0.3",
                     "--no-gcs", "--quiet", "--state-dir", str(tmp_path / "st3"), timeout=120)
    assert res.returncode == 2 and "trained for vehicle paper" in res.stderr


def test_demo_flies_the_vehicle_file_in_the_companion_and_the_sitl(tmp_path):
    weak = _vehicle(tmp_path)
    folder = _models_for(tmp_path, weak)
    res = _companion("demo", "--mission", "smoke-line", "--scenario", "nominal", "--vehicle", str(weak),
                     "--models-dir", str(folder), "--out", str(tmp_path / "demo"), "--json", timeout=400)
    assert res.stdout, res.stderr[-2000:]
    s = json.loads(res.stdout)
    assert s["vehicle"]["fingerprint"] == load_vehicle(weak).fingerprint() and s["models_dir"] == str(folder)
    import csv

    (log,) = [p for p in (tmp_path / "demo").glob("*-udp.csv")]
    with log.open() as fh:
        applied = [abs(float(r["tau_x"])) for r in csv.DictReader(fh) if r["tau_x"] not in ("", "nan")]
    # The SITL decodes the commands with this vehicle's full scale: with the paper's (200 N) the same
    # commands would apply up to 10x the force.
    assert max(applied) <= X_LIMIT * 1.02
    assert max(applied) >= 0.9 * X_LIMIT


# ----- companion train --------------------------------------------------------------------------
TINY = """
[data]
disturbance_bound = [40.0, 14.0, 52.0, 15.0]
margin = 1.1
integrator = "RK45"
rtol = 1e-6
atol = 1e-8

[models.nn1]
T = 1.0
hidden = 6
train_samples = 150
test_samples = 30
data_seed = 3
init_seed = 1
adam_steps = 40
lm_iterations = 15
restarts = 1

[models.nn2]
T = 0.25
hidden = 5
train_samples = 120
test_samples = 30
data_seed = 4
init_seed = 2
adam_steps = 30
lm_iterations = 10
restarts = 1
"""


def test_train_writes_where_told_records_its_settings_and_reproduces(tmp_path):
    from companion.training.pipeline import train

    cfg = tmp_path / "training.toml"
    cfg.write_text(TINY)
    weak = _vehicle(tmp_path)
    args = ["train", "--vehicle", str(weak), "--config", str(cfg), "--threads", "1", "--quiet", "--json"]
    first = _companion(*args, "--model", "nn1,nn2", "--out", str(tmp_path / "a"))  # two processes at once
    assert first.returncode == 0, first.stderr[-2000:]
    again = _companion(*args, "--model", "nn1", "--out", str(tmp_path / "b"))  # the same command, for nn1 alone
    assert again.returncode == 0, again.stderr[-2000:]
    a, b = load_model(tmp_path / "a" / "nn1.json"), json.loads((tmp_path / "b" / "nn1.json").read_text())
    # The same weights: bit for bit when run alone here, but not promised (docs/models.md): once, in the
    # whole suite on a fresh clone, the checksums differed. So to 1e-6 of the largest weight.
    wa, wb = json.loads((tmp_path / "a" / "nn1.json").read_text())["weights"], b["weights"]
    assert set(wa) == set(wb)
    largest = max(float(np.max(np.abs(np.asarray(wa[k])))) for k in wa)
    for k in wa:
        assert np.max(np.abs(np.asarray(wa[k]) - np.asarray(wb[k]))) <= 1e-6 * largest, k
    assert a.meta["test_mse"] == pytest.approx(b["meta"]["test_mse"], rel=1e-6)
    assert (tmp_path / "a" / "nn2.json").exists() and (tmp_path / "a" / "nn2.test.npz").exists()
    meta = a.meta
    assert meta["vehicle"]["fingerprint"] == load_vehicle(weak).fingerprint()
    assert meta["vehicle"]["name"] == "weak-surge"
    assert meta["training"]["config_sha256"] == __import__("hashlib").sha256(cfg.read_bytes()).hexdigest()
    assert meta["training"]["model_table"]["hidden"] == 6 and meta["training"]["torch_threads"] == 1
    assert meta["training"]["mkl_cbwr"] == "AUTO"
    assert meta["training"]["command"].startswith("companion train --vehicle")
    assert meta["optimiser"]["time_limit_s"] is None and meta["optimiser"]["stopped_by"] == "iterations"
    assert meta["samples"] == {"train": 150, "test": 30} and meta["seeds"]["init"] == 1
    assert meta["ranges"]["tau"][0] == pytest.approx(1.1 * (X_LIMIT + 40.0))  # sampled over this vehicle's box
    assert {"torch", "numpy", "scipy"} <= set(meta["versions"])
    # an existing output is refused before anything is trained
    refused = _companion(*args, "--model", "nn2,nn1", "--out", str(tmp_path / "b"))
    assert refused.returncode == 2 and "nn1.json exist" in refused.stderr and "--force" in refused.stderr
    assert json.loads((tmp_path / "b" / "nn1.json").read_text()) == b and not (tmp_path / "b" / "nn2.json").exists()
    from companion.training.pipeline import OutputExistsError

    with pytest.raises(OutputExistsError):
        train("nn1", cfg, weak, tmp_path / "b", quiet=True, threads=1)
    # the trained model flies its vehicle with no note
    from companion.sim import simulate

    summary, _ = simulate(str(tmp_path / "a" / "nn1.json"), "nominal", "smoke-line", phases=1, max_time_s=5.0,
                          vehicle=weak)
    assert "model_notes" not in summary
