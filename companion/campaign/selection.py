"""Which combinations of a spec's factor values are run: ``[select]`` include / exclude entries and
the random sample."""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

from companion.campaign.values import FACTOR_NAMES, MAX_PRODUCT, PlantValue
from companion.core.schema import ConfigError, Section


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


def selected(sel: Section, values: dict[str, tuple[Any, ...]]) -> tuple[list[tuple[int, ...]], int]:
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


def sample_settings(sel: Section) -> tuple[int, int] | None:
    """(N, seed) of ``sample = N`` / ``seed = S``; None without a sample."""
    if not sel.has("sample"):
        if sel.has("seed"):
            raise sel.error("seed", "the seed of a sample: give sample = N with it")
        return None
    return sel.integer("sample", minimum=1), sel.integer("seed", 0, minimum=0)
