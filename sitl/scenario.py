"""Scenario files (config/scenarios/*.toml): the disturbance and the thruster faults of a run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from companion.config import read_toml, resolve_named
from companion.core.schema import Section
from sitl.disturbance import Disturbance, PaperDisturbance
from sitl.faults import AXES, KINDS, ThrusterFault
from sitl.mismatch import PlantSpec, resolve_vehicle_path


@dataclass(frozen=True)
class Scenario:
    name: str
    disturbance_kind: str
    seed: int
    noise_hold_s: float
    disturbance_scale: float
    faults: tuple[ThrusterFault, ...]
    #: The plant's vehicle relative to the model's (``[plant]``; default: the model's vehicle).
    plant: PlantSpec = PlantSpec()

    def make_disturbance(self) -> Disturbance:
        """A fresh disturbance (own generator, same seed: the same d(t) every time)."""
        if self.disturbance_kind == "none":
            return Disturbance()
        return PaperDisturbance(seed=self.seed, noise_hold_s=self.noise_hold_s, scale=self.disturbance_scale)


def load_scenario(name_or_path: str | Path) -> Scenario:
    path = resolve_named("scenarios", name_or_path)
    root = Section(read_toml(path), str(path))
    name = root.string("name")
    root.string("description", "")
    dist = root.section("disturbance")
    kind = dist.string("kind", choices=("none", "paper"))
    seed = dist.integer("seed", 0, minimum=0)
    hold = dist.number("noise_hold_s", 1.0, positive=True)
    scale = dist.number("scale", 1.0, nonnegative=True)
    dist.done()
    faults = []
    raw = root.raw("faults", [])
    if not isinstance(raw, list):
        raise root.error("faults", "expected [[faults]] tables")
    for i, item in enumerate(raw):
        f = Section(item, str(path), f"faults[{i}]")
        axis = f.string("axis", choices=tuple(AXES))
        fkind = f.string("kind", choices=KINDS)
        faults.append(ThrusterFault(AXES[axis], fkind, f.number("start_s", 0.0, nonnegative=True),
                                    f.number("value", 0.0)))
        f.done()
    plant = PlantSpec()
    if root.has("plant"):
        plant = resolve_vehicle_path(PlantSpec.from_mapping(root.raw("plant"), str(path)), path)
    root.done()
    return Scenario(name, kind, seed, hold, scale, tuple(faults), plant)
