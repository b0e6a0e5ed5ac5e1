"""config/faults.toml: the thruster-fault detector's settings (companion/core/faults.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from companion.config import config_file, read_toml
from companion.core.escstate import EscSettings
from companion.core.faults import DITHER_SEQUENCES, DetectorSettings, ThrusterFaultDetector
from companion.core.schema import ConfigError, Section
from companion.core.vehicle import VehicleParams

#: ``[detector] mode``: FLT_DETECT's default (0 off, 1 on, 2 auto: on unless the vehicle sends ESC reports).
MODES = {"off": 0, "on": 1, "auto": 2}


def load_detector_settings(path: str | Path | None = None, model: str | None = None) -> tuple[int, DetectorSettings]:
    """(mode, settings) from ``[detector]`` with ``[models.MODEL]`` on top (mode: :data:`MODES`' number); a
    bad key or value is a ConfigError naming it."""
    mode, settings, _ = load_fault_settings(path, model)
    return mode, settings


def load_esc_settings(path: str | Path | None = None) -> EscSettings:
    """The ESC telemetry's thresholds (core/escstate.py) from ``[esc]`` (optional: the defaults); the
    whole file is checked, as :func:`load_detector_settings` checks it."""
    return load_fault_settings(path)[2]


def load_fault_settings(path: str | Path | None = None,
                        model: str | None = None) -> tuple[int, DetectorSettings, EscSettings]:
    """config/faults.toml whole: (FLT_DETECT's default, the detector's settings for ``model``, the ESC
    telemetry's thresholds); a bad or unknown key anywhere in it is a ConfigError naming file and key."""
    path = Path(path) if path is not None else config_file("faults.toml")
    root = Section(read_toml(path), str(path))
    esc = root.section("esc", optional=True)
    esc_fields = {f.name: esc.number(f.name, f.default, nonnegative=True) for f in dataclasses.fields(EscSettings)}
    esc.done()
    try:
        esc_settings = EscSettings(**esc_fields)
    except ValueError as exc:
        raise ConfigError(str(path), "esc", str(exc)) from None
    sec = root.section("detector")
    mode = MODES[sec.string("mode", "auto", choices=tuple(MODES))]
    fields = _fields(sec, {})
    sec.done()
    models = root.section("models", optional=True)
    for name in list(models._data):  # noqa: SLF001 - every model table is checked
        per = models.section(name)
        got = _fields(per, fields)
        per.done()
        if name == model:
            fields = got
    models.done()
    root.done()
    try:
        settings = DetectorSettings(**fields)
    except ValueError as exc:
        raise ConfigError(str(path), "detector", str(exc)) from None
    return mode, settings, esc_settings


def _fields(sec: Section, base: dict) -> dict:
    out = dict(base)
    for f in dataclasses.fields(DetectorSettings):
        default = base.get(f.name, f.default)
        if f.name == "min_samples":
            out[f.name] = sec.integer(f.name, default, minimum=4)
        elif f.name == "seed":
            out[f.name] = sec.integer(f.name, default, minimum=0)
        elif f.name == "dither":
            out[f.name] = tuple(sec.vector(f.name, 4, list(default), nonnegative=True))
        elif f.name == "dither_sequence":
            out[f.name] = sec.string(f.name, default, choices=DITHER_SEQUENCES)
        else:
            out[f.name] = sec.number(f.name, default, nonnegative=True)
    return out


def make_detector(settings: DetectorSettings | None, params: VehicleParams, bound, T: float,
                  model: str | None = None) -> ThrusterFaultDetector:
    """The detector for a vehicle, observer bound and controller step (settings None: the file's, with
    ``model``'s table)."""
    if settings is None:
        settings = load_detector_settings(model=model)[1]
    return ThrusterFaultDetector(settings, params.thrust_limit_array, np.asarray(bound, dtype=float), T)
