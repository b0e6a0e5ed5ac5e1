"""What survives a restart of the companion, in one object: the parameters, the uploaded mission and its
current item, and what was being flown (``state_dir``: params.json, mission.json, flight.json).

Every write is atomic (companion/persist.py: write, fsync, rename), so a reader or a restart after
SIGKILL sees the old file or the new one; a file that cannot be parsed is set aside as ``*.bad`` and
reported. With no ``state_dir`` nothing is saved and nothing is loaded. Any thread may call it; each
file is written whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.core.plan import MissionItem
from companion.link.missions import item_from_json, item_to_json
from companion.persist import atomic_write_json, load_json


@dataclass(frozen=True)
class Flight:
    """What was being flown when the state was saved (flight.json)."""

    mode: int
    flying: bool
    current: int
    mission_file: int


class StateStore:
    def __init__(self, state_dir: str | Path | None) -> None:
        self.dir = Path(state_dir) if state_dir else None

    def _path(self, name: str) -> Path | None:
        return self.dir / name if self.dir is not None else None

    # ----- parameters ----------------------------------------------------------------------------------
    def load_params(self) -> dict[str, Any]:
        """The saved parameter values (unchecked: the table validates each), or {}."""
        path = self._path("params.json")
        saved = load_json(path) if path is not None else None
        return saved if isinstance(saved, dict) else {}

    def save_params(self, values: dict[str, float]) -> None:
        path = self._path("params.json")
        if path is not None:
            atomic_write_json(path, dict(values))

    # ----- the mission ---------------------------------------------------------------------------------
    def load_mission(self) -> tuple[list[MissionItem], int] | None:
        """The saved mission and its current item, or None; ValueError when the file holds no mission."""
        path = self._path("mission.json")
        saved = load_json(path) if path is not None else None
        if not isinstance(saved, dict):
            return None
        try:
            items = [item_from_json(it) for it in saved["items"]]
            current = int(saved.get("current", 0))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"saved mission not loaded: {exc}") from None
        return items, current if 0 <= current < len(items) else 0

    def save_mission(self, items: list[MissionItem], current: int) -> None:
        """Raises OSError/ValueError when it cannot be saved (the upload is then refused)."""
        path = self._path("mission.json")
        if path is not None:
            atomic_write_json(path, {"items": [item_to_json(it) for it in items], "current": current})

    # ----- what was being flown ------------------------------------------------------------------------
    def save_flight(self, flight: Flight) -> None:
        path = self._path("flight.json")
        if path is not None:
            atomic_write_json(path, {"mode": int(flight.mode), "flying": bool(flight.flying),
                                     "current": int(flight.current), "mission_file": int(flight.mission_file)})

    def load_flight(self) -> Flight | None:
        """What was being flown, or None (nothing saved, or not flying)."""
        path = self._path("flight.json")
        saved = load_json(path) if path is not None else None
        if not isinstance(saved, dict) or not saved.get("flying"):
            return None
        current = saved.get("current", 0)
        mode = saved.get("mode")
        mission_file = saved.get("mission_file", 0)
        return Flight(mode if isinstance(mode, int) else -1, True, current if isinstance(current, int) else 0,
                      mission_file if isinstance(mission_file, int) else 0)
