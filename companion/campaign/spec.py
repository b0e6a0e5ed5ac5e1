"""Campaign specs (``config/campaigns/*.toml``): the factors, their values, which of their combinations
are run, and each run's limits. Everything is checked here, on the driver, before anything is run.

    name = "smoke"                      # the results go to runs/campaigns/<name> by default
    description = "..."

    [run]
    max_wall_s = 120.0                  # required: wall-time limit of one run [s]
    max_time_s = 3000.0                 # mission-time limit (simulate --max-time) [s]
    phases = 2                          # fly only the first K phases (simulate --phases)

    [factors]                           # missions, models and scenarios are required
    missions = ["paper", "smoke-line"]  # names (config/missions/NAME.toml) or files (relative to this spec)
    models = ["nn1", "nn2"]             # names (config/models/NAME.json), model files, or rk4-T<step>-h<substep>
    scenarios = ["nominal", "disturbed"]
    seeds = [7, 11]                     # the disturbance's seed; or { first = 0, count = 50 }
    plants = [{}, { damping = 0.9 }, { mass = 1.05, weight = 1.05 }, { vehicle = "other-vehicle.toml" }]
    faults = ["none", "Y:failed@300", ["Y:failed@300", "X:weakened:0.5@100"]]
    controller = [{}, { horizon = 20 }] # any [nmpc] key of config/controller.toml

    [select]                            # optional
    include = [{ model = "nn1" }]       # keep only combinations matching one of these
    exclude = [{ scenario = "sway-fault", faults = "Y:failed@300" }]
    sample = 24                         # then N of them at random,
    seed = 0                            # drawn with this seed

A plant ``{}`` is the scenario's own plant (its ``[plant]`` table, or the model's vehicle); any other
table replaces it, as ``simulate --plant`` does. A seed only matters where the scenario has a
disturbance: for the others the seeds collapse into one run. Every error names the spec file and key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import random
import re
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.config import CONFIG_DIR, load_controller, mission_from_mapping, read_toml, resolve_named
from companion.core.mission import Mission
from companion.core.schema import ConfigError, Section
from sitl.faults import ThrusterFault
from sitl.mismatch import KEYS as PLANT_KEYS
from sitl.mismatch import PlantSpec
from sitl.scenario import Scenario, load_scenario

#: The key's format: bump it when what goes into a key changes (old results are then run again).
KEY_VERSION = 1
#: Factors in the order of the product (and of the report), with the name of their [factors] key.
FACTORS = (("mission", "missions"), ("model", "models"), ("scenario", "scenarios"), ("seed", "seeds"),
           ("plant", "plants"), ("faults", "faults"), ("controller", "controller"))
FACTOR_NAMES = tuple(name for name, _ in FACTORS)
#: A product larger than this is refused (use [select] include or a smaller spec).
MAX_PRODUCT = 200_000
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class CampaignError(ValueError):
    """A campaign cannot be run as asked (its results folder, Ray, a cluster); the message says why."""


# ----- values of the factors ----------------------------------------------------------------------
@dataclass(frozen=True)
class FileRef:
    """A file a run reads: its path on the driver and the SHA-256 of its bytes (part of the run's key)."""

    path: str
    sha256: str

    @classmethod
    def of(cls, path: str | Path) -> FileRef:
        p = Path(path).resolve()
        return cls(str(p), hashlib.sha256(p.read_bytes()).hexdigest())

    def read(self) -> bytes:
        """The bytes, checked against the checksum taken when the spec was read."""
        data = Path(self.path).read_bytes()
        if hashlib.sha256(data).hexdigest() != self.sha256:
            raise CampaignError(f"{self.path} changed while the campaign was being prepared; run it again")
        return data


def display_path(path: str | Path) -> str:
    """A path as a command line run from here names it: relative when under the current folder."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


@dataclass(frozen=True)
class MissionValue:
    text: str          # as written in the spec
    arg: str           # simulate --mission
    file: FileRef
    mission: Mission


@dataclass(frozen=True)
class ModelValue:
    text: str
    arg: str           # simulate --model
    file: FileRef | None  # None: an RK4 model (built from vehicle.toml, no file)

    @property
    def stem(self) -> str:
        """The name controller.toml's [models.NAME] table is looked up by (as simulate does)."""
        return Path(self.arg).stem


@dataclass(frozen=True)
class ScenarioValue:
    text: str
    arg: str           # simulate --scenario
    file: FileRef
    scenario: Scenario
    vehicle: FileRef | None  # the scenario's [plant] vehicle file, if it names one


@dataclass(frozen=True)
class PlantValue:
    """``items``: the ``--plant KEY=VALUE`` arguments (empty: the scenario's plant)."""

    items: tuple[str, ...] = ()
    spec: PlantSpec | None = None
    vehicle: FileRef | None = None
    vehicle_text: str | None = None  # the vehicle file as the spec wrote it (part of the key)

    @property
    def label(self) -> str:
        return " ".join(self.items) if self.items else "scenario"


@dataclass(frozen=True)
class FaultsValue:
    texts: tuple[str, ...] = ()
    faults: tuple[ThrusterFault, ...] = ()

    @property
    def label(self) -> str:
        return ", ".join(self.texts) if self.texts else "none"


@dataclass(frozen=True)
class ControllerValue:
    """``overrides_json``: the [nmpc] overrides as canonical JSON (hashable; ``overrides`` is the dict)."""

    overrides_json: str = "{}"
    label_text: str = "default"

    @property
    def overrides(self) -> dict[str, Any]:
        return json.loads(self.overrides_json)

    @property
    def label(self) -> str:
        return self.label_text

    def set_args(self) -> list[str]:
        return [f"{k}={toml_value(v)}" for k, v in self.overrides.items()]


def toml_value(value: Any) -> str:
    """A value as TOML text that ``companion.config.parse_overrides`` reads back exactly."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                          ("inf" if value > 0 else "-inf"))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as a TOML value")


@dataclass(frozen=True)
class RunSettings:
    max_wall_s: float
    max_time_s: float = 3000.0
    phases: int | None = None


@dataclass(frozen=True)
class ProjectFiles:
    """The configuration every run reads from the project's config/ (its checksums are in every key)."""

    vehicle: FileRef
    controller: FileRef

    @classmethod
    def current(cls) -> ProjectFiles:
        return cls(FileRef.of(CONFIG_DIR / "vehicle.toml"), FileRef.of(CONFIG_DIR / "controller.toml"))


# ----- a run --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    """One closed-loop run of the campaign: what is sent to a worker (plain, picklable data)."""

    index: int
    mission: MissionValue
    model: ModelValue
    scenario: ScenarioValue
    seed: int | None
    plant: PlantValue
    faults: FaultsValue
    controller: ControllerValue
    settings: RunSettings
    project: ProjectFiles
    key: str = ""

    def factors(self) -> dict[str, Any]:
        """The run's value of each factor, as the results and the report label them."""
        return {"mission": self.mission.arg, "model": self.model.arg, "scenario": self.scenario.arg,
                "seed": self.seed, "plant": self.plant.label, "faults": self.faults.label,
                "controller": self.controller.label}

    def config(self) -> dict[str, Any]:
        """Everything the run's result depends on (file contents as checksums): the key is its hash."""
        s = self.settings
        return {
            "key_version": KEY_VERSION,
            "mission": {"spec": self.mission.text, "sha256": self.mission.file.sha256},
            "model": {"spec": self.model.text, "sha256": self.model.file.sha256 if self.model.file else None},
            "scenario": {"spec": self.scenario.text, "sha256": self.scenario.file.sha256,
                         "vehicle_sha256": self.scenario.vehicle.sha256 if self.scenario.vehicle else None},
            "seed": self.seed,
            "plant": None if self.plant.spec is None else {
                **self.plant.spec.as_dict(),
                "vehicle": self.plant.vehicle_text,
                "vehicle_sha256": self.plant.vehicle.sha256 if self.plant.vehicle else None},
            "faults": [[f.axis, f.kind, f.start_s, f.value] for f in self.faults.faults],
            "controller": self.controller.overrides,
            "max_time_s": s.max_time_s,
            "phases": s.phases,
            "project": {"vehicle.toml": self.project.vehicle.sha256,
                        "controller.toml": self.project.controller.sha256},
        }

    def compute_key(self) -> str:
        text = json.dumps(self.config(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def command_args(self) -> list[str]:
        """``companion simulate ...`` that flies exactly this run and prints its figures (JSON)."""
        args = ["companion", "simulate", "--model", self.model.arg, "--scenario", self.scenario.arg,
                "--mission", self.mission.arg]
        if self.seed is not None:
            args += ["--seed", str(self.seed)]
        for item in self.plant.items:
            args += ["--plant", item]
        for text in self.faults.texts:
            args += ["--fault", text]
        for item in self.controller.set_args():
            args += ["--set", item]
        args += ["--max-time", repr(self.settings.max_time_s)]
        if self.settings.phases is not None:
            args += ["--phases", str(self.settings.phases)]
        return args + ["--json"]

    def command(self) -> str:
        return shlex.join(self.command_args())


# ----- the spec -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class CampaignSpec:
    path: str
    sha256: str
    name: str
    description: str
    settings: RunSettings
    values: dict[str, tuple[Any, ...]]  # factor name -> its values (MissionValue, ..., int | None, ...)
    runs: tuple[Run, ...]
    product_size: int
    collapsed: int  # combinations that were the same run as another (seeds of a scenario without disturbance)

    def phase_names(self) -> list[str]:
        """Every phase name flown by some run, in mission order (the results table's columns)."""
        names: list[str] = []
        for mv in self.values["mission"]:
            phases = mv.mission.phases[: self.settings.phases] if self.settings.phases else mv.mission.phases
            for p in phases:
                if p.name not in names:
                    names.append(p.name)
        return names


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and check a campaign spec; every error is a :class:`ConfigError` naming the file and key."""
    path = Path(path)
    source = str(path)
    data = read_toml(path)
    root = Section(data, source)
    name = root.string("name")
    if not _NAME.match(name):
        raise root.error("name", f"must be letters, digits, '.', '_' or '-' (it names a folder), got {name!r}")
    description = root.string("description", "")
    settings = _settings(root.section("run"))
    fac = root.section("factors")
    project = ProjectFiles.current()
    values: dict[str, tuple[Any, ...]] = {}
    values["mission"] = _listed(fac, "missions", lambda t, k: _mission(t, path, fac, k))
    values["model"] = _listed(fac, "models", lambda t, k: _model(t, path, fac, k))
    values["scenario"] = _listed(fac, "scenarios", lambda t, k: _scenario(t, path, fac, k))
    values["seed"] = _seeds(fac)
    values["plant"] = _listed(fac, "plants", lambda t, k: _plant(t, path, fac, k), default=[{}])
    values["faults"] = _listed(fac, "faults", lambda t, k: _faults(t, fac, k), default=["none"])
    values["controller"] = _listed(fac, "controller", lambda t, k: _controller(t, values["model"], fac, k),
                                   default=[{}])
    fac.done()
    for name_, key in FACTORS:
        _no_duplicates(fac, key, values[name_])
    if settings.phases is not None:
        for mv in values["mission"]:
            if settings.phases > len(mv.mission.phases):
                raise root.section("run").error(
                    "phases", f"{settings.phases} is more than mission {mv.text!r}'s {len(mv.mission.phases)} phases")
    sel = root.section("select", optional=True)
    combos, product_size = _select(sel, values)
    sample = _sample_settings(sel)
    sel.done()
    root.done()
    runs: list[Run] = []
    seen: set[str] = set()
    collapsed = 0
    for combo in combos:
        chosen = {n: values[n][i] for n, i in zip(FACTOR_NAMES, combo)}
        scen: ScenarioValue = chosen["scenario"]
        if scen.scenario.disturbance_kind == "none":
            chosen["seed"] = None  # no disturbance: the seed changes nothing
        run = Run(index=0, settings=settings, project=project, **chosen)
        key = run.compute_key()
        if key in seen:
            collapsed += 1
            continue
        seen.add(key)
        runs.append(dataclasses.replace(run, key=key))
    if sample is not None:
        n, seed = sample
        if n > len(runs):
            raise sel.error("sample", f"{n} is more than the {len(runs)} runs there are to draw from")
        runs = [runs[i] for i in sorted(random.Random(seed).sample(range(len(runs)), n))]
    runs = [dataclasses.replace(r, index=i) for i, r in enumerate(runs)]
    if not runs:
        raise ConfigError(source, "select", "no run is left after include / exclude")
    return CampaignSpec(str(path), hashlib.sha256(path.read_bytes()).hexdigest(), name, description, settings,
                        values, tuple(runs), product_size, collapsed)


def _settings(sec: Section) -> RunSettings:
    max_wall = sec.number("max_wall_s", positive=True)
    max_time = sec.number("max_time_s", 3000.0, positive=True)
    phases = sec.integer("phases", None, minimum=1) if sec.has("phases") else None
    sec.done()
    return RunSettings(max_wall, max_time, phases)


def _listed(sec: Section, key: str, parse, default: list[Any] | None = None) -> tuple[Any, ...]:
    raw = sec.raw(key, default) if default is not None else sec.raw(key)
    if not isinstance(raw, list) or not raw:
        raise sec.error(key, f"expected a list of at least one value, got {raw!r}")
    return tuple(parse(item, f"{key}[{i}]") for i, item in enumerate(raw))


def _identity(factor: str, value: Any) -> Any:
    """What makes two values of a factor the same (duplicates are refused)."""
    if factor in ("mission", "model", "scenario"):
        return value.arg
    if factor == "plant":
        return value.items
    if factor == "faults":
        return value.texts
    if factor == "controller":
        return value.overrides_json
    return value


def _no_duplicates(sec: Section, key: str, values: tuple[Any, ...]) -> None:
    factor = next(n for n, k in FACTORS if k == key)
    seen: dict[Any, int] = {}
    for i, v in enumerate(values):
        ident = _identity(factor, v)
        if ident in seen:
            raise sec.error(f"{key}[{i}]", f"the same value as {key}[{seen[ident]}]")
        seen[ident] = i


def _spec_relative(text: str, spec_path: Path) -> Path:
    """A file named in the spec: relative to the spec's folder, else to the current folder."""
    p = Path(text).expanduser()
    if p.is_absolute():
        return p
    beside = spec_path.parent / p
    return beside if beside.exists() or not p.exists() else p


def _looks_like_file(text: str, suffix: str) -> bool:
    return text.endswith(suffix) or "/" in text or os.sep in text


def _named_file(text: str, spec_path: Path, folder: str) -> tuple[Path, str]:
    """(the file, the argument simulate is given) of a name in config/FOLDER or a file beside the spec."""
    if _looks_like_file(text, ".toml"):
        file = _spec_relative(text, spec_path)
        if not file.is_file():
            raise ConfigError(str(file), "<file>", "file not found")
        return file, display_path(file)
    return resolve_named(folder, text), text


def _mission(text: Any, spec_path: Path, sec: Section, key: str) -> MissionValue:
    if not isinstance(text, str) or not text:
        raise sec.error(key, f"expected a mission name or file, got {text!r}")
    try:
        file, arg = _named_file(text, spec_path, "missions")
        mission = mission_from_mapping(read_toml(file), str(file))
    except ConfigError as exc:
        raise sec.error(key, str(exc)) from None
    return MissionValue(text, arg, FileRef.of(file), mission)


def _scenario(text: Any, spec_path: Path, sec: Section, key: str) -> ScenarioValue:
    if not isinstance(text, str) or not text:
        raise sec.error(key, f"expected a scenario name or file, got {text!r}")
    try:
        file, arg = _named_file(text, spec_path, "scenarios")
        # Read by the name simulate is given, so a [plant] vehicle resolves as it does there.
        scenario = load_scenario(arg)
        vehicle = None
        if scenario.plant.vehicle is not None:
            from companion.config import load_vehicle

            load_vehicle(scenario.plant.vehicle)
            vehicle = FileRef.of(scenario.plant.vehicle)
    except (ConfigError, ValueError) as exc:
        raise sec.error(key, str(exc)) from None
    return ScenarioValue(text, arg, FileRef.of(file), scenario, vehicle)


def _model(text: Any, spec_path: Path, sec: Section, key: str) -> ModelValue:
    from companion.models_io import ModelFileError, load_model, resolve_model_path

    if not isinstance(text, str) or not text:
        raise sec.error(key, f"expected a model name or file, got {text!r}")
    if text.startswith("rk4") and not _looks_like_file(text, ".json"):
        from companion.config import load_vehicle
        from companion.sim import load_dt_model

        try:
            load_dt_model(text, load_vehicle())
        except ValueError as exc:
            raise sec.error(key, str(exc)) from None
        return ModelValue(text, text, None)
    try:
        if _looks_like_file(text, ".json"):
            file = _spec_relative(text, spec_path)
            arg = display_path(file)
        else:
            file, arg = resolve_model_path(text), text
        load_model(file)  # format, shapes and the weights' checksum
    except ModelFileError as exc:
        raise sec.error(key, str(exc)) from None
    return ModelValue(text, arg, FileRef.of(file))


def _seeds(sec: Section) -> tuple[int | None, ...]:
    if not sec.has("seeds"):
        sec.raw("seeds", None)
        return (None,)
    raw = sec.raw("seeds")
    if isinstance(raw, dict):
        rng = Section(raw, sec.source, "factors.seeds")
        first = rng.integer("first", 0, minimum=0)
        count = rng.integer("count", minimum=1, maximum=MAX_PRODUCT)
        rng.done()
        if first + count > 2**63:
            raise sec.error("seeds", "seeds must be < 2**63")
        return tuple(range(first, first + count))
    if not isinstance(raw, list) or not raw:
        raise sec.error("seeds", f"expected a list of integers or {{ first = ..., count = ... }}, got {raw!r}")
    out = []
    for i, v in enumerate(raw):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**63:
            raise sec.error(f"seeds[{i}]", f"expected an integer >= 0, got {v!r}")
        out.append(v)
    return tuple(out)


def _number_text(v: Any) -> str:
    return repr(float(v))


def _plant(raw: Any, spec_path: Path, sec: Section, key: str) -> PlantValue:
    if not isinstance(raw, dict):
        raise sec.error(key, f"expected a table such as {{ damping = 0.9 }} ({{}}: the scenario's plant), got {raw!r}")
    if not raw:
        return PlantValue()
    prefix = f"factors.{key}"
    spec = PlantSpec.from_mapping(raw, sec.source, prefix)
    items, vehicle, vehicle_text = [], None, None
    for name in PLANT_KEYS:
        if name not in raw:
            continue
        value = raw[name]
        if name == "vehicle":
            file = _spec_relative(value, spec_path)
            try:
                from companion.config import load_vehicle

                load_vehicle(file)
            except ConfigError as exc:
                raise ConfigError(sec.source, f"{prefix}.vehicle", str(exc)) from None
            vehicle, vehicle_text = FileRef.of(file), value
            spec = dataclasses.replace(spec, vehicle=vehicle.path)
            items.append(f"vehicle={display_path(file)}")
        elif isinstance(value, list):
            items.append(f"{name}={','.join(_number_text(v) for v in value)}")
        else:
            items.append(f"{name}={_number_text(value)}")
    return PlantValue(tuple(items), spec, vehicle, vehicle_text)


def _faults(raw: Any, sec: Section, key: str) -> FaultsValue:
    from companion.sim import parse_fault

    texts = [raw] if isinstance(raw, str) else raw
    if not isinstance(texts, list) or any(not isinstance(t, str) for t in texts):
        raise sec.error(key, f"expected a fault text (\"Y:failed@300\", \"none\") or a list of them, got {raw!r}")
    if texts in (["none"], []):
        return FaultsValue()
    faults = []
    for i, text in enumerate(texts):
        try:
            faults.append(parse_fault(text))
        except ValueError as exc:
            raise sec.error(key if isinstance(raw, str) else f"{key}[{i}]", str(exc)) from None
    return FaultsValue(tuple(texts), tuple(faults))


#: load_controller's own parameters: never [nmpc] keys.
_RESERVED = ("model", "path", "vehicle")


def _controller_table(model: ModelValue) -> str:
    """The controller.toml table a model flies with, as simulate picks it."""
    try:
        from companion.sim import controller_key
    except ImportError:  # a simulate that looks tables up by the file's stem alone
        return model.stem
    return controller_key(model.file.path if model.file is not None else model.arg)


def _controller(raw: Any, models: tuple[ModelValue, ...], sec: Section, key: str) -> ControllerValue:
    if not isinstance(raw, dict):
        raise sec.error(key, f"expected a table of [nmpc] keys such as {{ horizon = 20 }} ({{}}: the defaults), "
                             f"got {raw!r}")
    for name in raw:
        if name in _RESERVED:
            raise sec.error(f"{key}.{name}", "unknown [nmpc] key")
    for mv in models:  # every key and value, against every model's table, as simulate would check them
        try:
            load_controller(_controller_table(mv), **raw)
        except ConfigError as exc:
            raise sec.error(key, str(exc)) from None
    if not raw:
        return ControllerValue()
    value = ControllerValue(json.dumps(raw, sort_keys=True), "")
    return dataclasses.replace(value, label_text=" ".join(value.set_args()))


# ----- which combinations ---------------------------------------------------------------------------
def _matcher(factor: str, values: tuple[Any, ...], raw: Any, sec: Section, key: str) -> int:
    """The index of the factor's value that an include / exclude entry names."""
    for i, v in enumerate(values):
        if factor in ("mission", "model", "scenario"):
            if raw in (v.text, v.arg):
                return i
        elif factor == "seed":
            if raw == v and not isinstance(raw, bool):
                return i
        elif factor == "plant":
            if raw == v.label or (isinstance(raw, dict) and _canonical(raw) == _canonical(_plant_raw(v))):
                return i
        elif factor == "faults":
            texts = tuple([raw] if isinstance(raw, str) else raw) if isinstance(raw, (str, list)) else None
            if raw == v.label or texts == v.texts or (texts == ("none",) and not v.texts):
                return i
        elif factor == "controller":
            if raw == v.label or (isinstance(raw, dict) and _canonical(raw) == _canonical(v.overrides)):
                return i
    shown = [("-" if v is None else v) if factor == "seed" else getattr(v, "text", None) or v.label for v in values]
    raise sec.error(key, f"{raw!r} is not one of the campaign's {factor} values: {', '.join(map(str, shown))}")


def _canonical(raw: Any) -> str:
    """JSON with sorted keys and integers as floats (``mass = 1`` is ``mass = 1.0``)."""
    def norm(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: norm(x) for k, x in v.items()}
        if isinstance(v, list):
            return [norm(x) for x in v]
        return float(v) if isinstance(v, int) and not isinstance(v, bool) else v

    return json.dumps(norm(raw), sort_keys=True)


def _plant_raw(v: PlantValue) -> dict[str, Any]:
    """The plant table back from its ``--plant`` items (for matching an include entry's table)."""
    out: dict[str, Any] = {}
    for item in v.items:
        k, _, text = item.partition("=")
        if k == "vehicle":
            out[k] = v.vehicle_text
        else:
            nums = [float(t) for t in text.split(",")]
            out[k] = nums if len(nums) > 1 else nums[0]
    return out


def _entries(sel: Section, name: str, values: dict[str, tuple[Any, ...]]) -> list[dict[int, int]]:
    raw = sel.raw(name, [])
    if not isinstance(raw, list):
        raise sel.error(name, f"expected a list of tables such as {{ model = \"nn1\" }}, got {raw!r}")
    out = []
    for j, entry in enumerate(raw):
        es = Section(entry, sel.source, f"select.{name}[{j}]")
        if isinstance(entry, dict) and not entry:
            raise es.error("<table>", "an empty entry matches every run; name at least one factor")
        pos: dict[int, int] = {}
        for fi, factor in enumerate(FACTOR_NAMES):
            if es.has(factor):
                pos[fi] = _matcher(factor, values[factor], es.raw(factor), es, factor)
        es.done()
        out.append(pos)
    return out


def _select(sel: Section, values: dict[str, tuple[Any, ...]]) -> tuple[list[tuple[int, ...]], int]:
    sizes = [len(values[n]) for n in FACTOR_NAMES]
    product_size = math.prod(sizes)
    include = _entries(sel, "include", values)
    exclude = _entries(sel, "exclude", values)
    if product_size > MAX_PRODUCT:
        raise ConfigError(sel.source, "factors", f"{product_size} combinations: more than {MAX_PRODUCT}; "
                                                 "split the campaign or use fewer values")

    def matches(combo: tuple[int, ...], entry: dict[int, int]) -> bool:
        return all(combo[fi] == vi for fi, vi in entry.items())

    combos = [c for c in itertools.product(*(range(s) for s in sizes))
              if (not include or any(matches(c, e) for e in include)) and not any(matches(c, e) for e in exclude)]
    return combos, product_size


def _sample_settings(sel: Section) -> tuple[int, int] | None:
    """(N, seed) of ``sample = N`` / ``seed = S``; None without a sample."""
    if not sel.has("sample"):
        if sel.has("seed"):
            raise sel.error("seed", "the seed of a sample: give sample = N with it")
        return None
    return sel.integer("sample", minimum=1), sel.integer("seed", 0, minimum=0)
