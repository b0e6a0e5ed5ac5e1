"""Reading configuration files (TOML) into the core's validated objects."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from companion.core.schema import ConfigError
from companion.core.vehicle import VehicleParams

#: The repository's config/ folder (also used when the package is installed in editable mode).
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a :class:`ConfigError` naming it."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "<file>", "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "<file>", f"not valid TOML: {exc}") from exc


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    """Load and validate ``vehicle.toml`` (default: ``config/vehicle.toml``)."""
    path = Path(path) if path is not None else CONFIG_DIR / "vehicle.toml"
    return VehicleParams.from_mapping(read_toml(path), source=str(path))
