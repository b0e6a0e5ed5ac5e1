"""Campaigns: missions x models x scenarios x seeds x plants x faults x controller settings, run on Ray.

A campaign spec (``config/campaigns/*.toml``, docs/campaigns.md) names factors and their values; the
runs are their product (or a listed subset, or a seeded sample of it). Each run is one in-process
closed loop, :func:`companion.sim.simulate`, executed as a Ray task; each result is appended, as it
arrives, to a JSON-lines file and a CSV table keyed by a hash of the run's whole configuration, so an
interrupted campaign resumes where it stopped. ``companion campaign report DIR`` summarises them.

Modules (only ``runner`` imports Ray, and only when a campaign is run):

- :mod:`~companion.campaign.spec`: reading and validating a spec (its types are in
  :mod:`~companion.campaign.values`: factor values, a run with its key and the ``companion simulate``
  command that reproduces it; which combinations run is :mod:`~companion.campaign.selection`).
- :mod:`~companion.campaign.worker`: one run, on a worker (no Ray in it).
- :mod:`~companion.campaign.store`: the results folder (append with fsync, recovery after a kill).
- :mod:`~companion.campaign.runner`: the Ray session and the driver loop.
- :mod:`~companion.campaign.progress`: a progress bar on a terminal, plain lines otherwise.
- :mod:`~companion.campaign.report`: Markdown tables, box plots, the worst runs.
- :mod:`~companion.campaign.bench`: speed-up, overhead, memory and kill/resume measurements (JSON).
"""

from typing import Any

__all__ = ["CampaignError", "CampaignSpec", "Run", "load_spec"]


def __getattr__(name: str) -> Any:
    # Lazily: `companion --help` builds the campaign parser without importing the numeric core.
    if name in __all__:
        from companion.campaign import spec

        return getattr(spec, name)
    raise AttributeError(name)
