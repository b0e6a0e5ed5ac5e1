"""The BlueROV2 Heavy as the worked example (issue 18, docs/own-vehicle.md): its NN-2 flies the ROV survey in
the SITL, disturbed (the §4.3.2 disturbance at half size), with RC override's quantisation, on a seed other
than the scenario's, with no tick over the velocity box and every phase within a few centimetres."""

from __future__ import annotations

import json

from companion.cli import main as cli_main
from companion.config import CONFIG_DIR


def test_the_heavy_flies_its_survey_disturbed_with_no_violation(capsys):
    argv = ["simulate", "--vehicle", "bluerov2-heavy", "--models-dir", str(CONFIG_DIR / "models" / "bluerov2-heavy"),
            "--model", "nn2", "--mission", "survey-rov",
            "--scenario", str(CONFIG_DIR / "scenarios" / "bluerov2-disturbed.toml"),
            "--seed", "23", "--encoding", "rc_override", "--json"]
    assert cli_main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["completed"]
    assert s["violations"]["velocity"] == 0 and s["violations"]["input"] == 0, s["violations"]
    assert s["vehicle"]["name"] == "bluerov2-heavy"
    worst = max(p["max_3d_err_m"] for p in s["phases"])
    assert worst < 0.05, [p["max_3d_err_m"] for p in s["phases"]]  # NN-1: 9 cm; this NN-2: 0.6-1.5 cm on seeds 3-42
