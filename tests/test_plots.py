"""The run figures (companion/plots.py): written into the folder asked for whatever the run's names are."""

from __future__ import annotations

import pytest

from companion.config import load_vehicle
from companion.sim import simulate


def test_a_scenario_given_as_a_file_path_names_figures_in_the_folder(tmp_path):
    """`companion demo --scenario config/scenarios/bluerov2-disturbed.toml --out DIR` failed at its end:
    the figures' names carried the scenario's folders ("No such file or directory")."""
    pytest.importorskip("matplotlib")
    from companion.plots import plot_run

    summary, log = simulate("nn1", "nominal", "paper", phases=1)
    summary = dict(summary, scenario="config/scenarios/bluerov2-disturbed.toml")
    files = plot_run(log, summary, load_vehicle(), tmp_path / "figs")
    assert files and all(f.parent == tmp_path / "figs" and f.is_file() for f in files)
    assert all("/" not in f.name and "bluerov2-disturbed" in f.name for f in files)
    files = plot_run(log, summary, load_vehicle(), tmp_path / "figs", tag="nn2-config/scenarios/x.toml-udp")
    assert all(f.parent == tmp_path / "figs" and f.is_file() for f in files)
