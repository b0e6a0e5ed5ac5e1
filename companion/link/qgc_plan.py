"""QGroundControl's ``.plan`` files (JSON) as mission items, and mission items as a ``.plan``.

The layout is QGroundControl's own (src/MissionManager in mavlink/qgroundcontrol):

- **The file** (PlanMasterController.cc, JsonHelper.cc): ``{"fileType": "Plan", "version": 1,
  "groundStation": ..., "mission": {...}, "geoFence": {...}, "rallyPoints": {...}}``. QGC reads
  version 1 only.
- **The mission** (MissionController.cc, ``save`` / ``_loadJsonMissionFileV2``): ``"version": 2``,
  ``"plannedHomePosition": [lat, lon, alt]`` (exactly three values), ``"items": [...]``, and
  ``firmwareType``, ``vehicleType``, ``cruiseSpeed``, ``hoverSpeed``, ``globalPlanAltitudeMode``,
  which do not reach the vehicle. When QGC uploads to ArduPilot (APMFirmwarePlugin:
  ``sendHomePositionToVehicle`` is true) the planned home goes first, as item 0: NAV_WAYPOINT in
  MAV_FRAME_GLOBAL with params 1-4 zero (MissionSettingsItem.cc). It is item 0 here too. A mission
  whose ``items`` is empty is uploaded as no items at all (QGC's ``sendToVehicle`` does the same).
- **A simple item** (MissionItem.cc, ``save`` / ``load``): ``{"type": "SimpleItem", "command", "frame",
  "params": [p1..p7], "autoContinue": bool, "doJumpId"}``. ``params`` holds exactly 7 values, each a
  number or ``null``: QGC writes NaN as ``null`` (a waypoint's yaw, for one) and reads ``null`` back
  as NaN (``JsonHelper::possibleNaNJsonValue``). p5..p7 are x (lat), y (lon), z (alt). The older
  form with ``"coordinate": [lat, lon, alt]`` beside four params is read as QGC reads it.
  ``AltitudeMode``, ``Altitude`` and ``AMSLAltAboveTerrain`` are the editor's: ignored (what flies
  is ``frame`` and ``params``).
- **A complex item** (``"type": "ComplexItem"``): a survey (``complexItemType`` "survey", versions 4
  and 5) or a corridor scan ("CorridorScan", version 2) keeps the simple items QGC generated for it
  in ``TransectStyleComplexItem.Items`` (TransectStyleComplexItem.cc, ``_save``); they are spliced in,
  in order. A structure scan, the landing patterns and surveys of versions 2-3 keep no generated
  items (QGC rebuilds them from the polygon): they are refused, saying so.
- **DO_JUMP**: in the file its param1 is the target's ``doJumpId``; it becomes the target's sequence
  number, as MissionController's loader does.

Commands and frames are not judged here: the companion refuses what it cannot fly, with a
MISSION_ACK and a STATUSTEXT naming the item. What MISSION_ITEM_INT cannot carry is refused here,
naming the file and the JSON path: a NaN x or y (int32 fields), a value outside float32's range in
p1..p4 or z. A non-empty geofence or rally point list is refused too (the companion serves
neither, and a fence left behind without a word is worse than an error).

:func:`save_plan` writes what a download returns, with ``null`` for NaN, so that upload, download
and upload again give the same MISSION_ITEM_INT fields bit for bit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.plan import MissionItem
from companion.protocol.enums import LATLON_FRAMES, MavAutopilot, MavCmd, MavFrame, MavType

PLAN_FILE_TYPE = "Plan"
PLAN_VERSION = 1          # PlanMasterController::kPlanFileVersion
MISSION_VERSION = 2       # MissionController::_missionFileVersion
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: complexItemType -> the versions that carry their generated items (TransectStyleComplexItem.Items).
TRANSECT_STYLE = {"survey": (4, 5), "CorridorScan": (2,)}
NO_ITEMS = {
    "StructureScan": "a structure scan",
    "fwLandingPattern": "a fixed-wing landing pattern",
    "vtolLandingPattern": "a VTOL landing pattern",
}


class PlanFileError(ValueError):
    """A .plan file that cannot be read; the text names the file and the JSON path."""


def is_plan_text(text: str) -> bool:
    """True when ``text`` looks like JSON (a .plan) rather than a QGC WPL file."""
    return text.lstrip("\ufeff \t\r\n").startswith("{")


# ----- reading -----------------------------------------------------------------------------------------
def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return "an object"


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, path: str, message: str):
        raise PlanFileError(f"{self.source}: {path}: {message}" if path else f"{self.source}: {message}")

    def get(self, obj: dict, key: str, path: str, kind: str, required: bool = True):
        where = f"{path}.{key}" if path else key
        if key not in obj:
            if required:
                self.fail(path or "(top level)", f"missing key '{key}'")
            return None
        value = obj[key]
        ok = {"object": isinstance(value, dict), "array": isinstance(value, list),
              "string": isinstance(value, str), "bool": isinstance(value, bool),
              "number": isinstance(value, (int, float)) and not isinstance(value, bool)}[kind]
        if not ok:
            self.fail(where, f"must be {'an' if kind in ('object', 'array') else 'a'} {kind}, found {_kind(value)}")
        return value

    def integer(self, obj: dict, key: str, path: str, lo: int, hi: int, required: bool = True) -> int | None:
        value = self.get(obj, key, path, "number", required)
        if value is None:
            return None
        if not (math.isfinite(value) and float(value).is_integer() and lo <= value <= hi):
            self.fail(f"{path}.{key}", f"must be an integer in [{lo}, {hi}], found {value!r}")
        return int(value)

    def version(self, obj: dict, path: str, known: Sequence[int], what: str, required: bool = True) -> int | None:
        value = self.get(obj, "version", path, "number", required)
        if value is None:
            return None
        if value not in known:
            names = " and ".join(str(v) for v in known)
            self.fail(f"{path}.version" if path else "version",
                      f"{what} version {value!r} is not known (this reader knows version {names})")
        return int(value)

    def param(self, value: Any, path: str) -> float:
        if value is None:
            return math.nan
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(path, f"must be a number or null (null = NaN), found {_kind(value)}")
        return float(value)

    # ----- items -----
    def simple(self, obj: Any, path: str) -> tuple[dict, int | None]:
        """A SimpleItem as the MissionItem fields (no seq yet), and its doJumpId."""
        if not isinstance(obj, dict):
            self.fail(path, f"must be an object, found {_kind(obj)}")
        kind = self.get(obj, "type", path, "string")
        if kind != "SimpleItem":
            self.fail(f"{path}.type", f"must be \"SimpleItem\" here, found {kind!r}")
        command = self.integer(obj, "command", path, 0, 65535)
        frame = self.integer(obj, "frame", path, 0, 255)
        auto = self.get(obj, "autoContinue", path, "bool")
        jump_id = self.integer(obj, "doJumpId", path, -(2**31), 2**31 - 1, required=False)
        raw = self.get(obj, "params", path, "array")
        if "coordinate" in obj:  # QGC's V2 item: four params and a coordinate
            coord = self.get(obj, "coordinate", path, "array")
            if len(raw) != 4 or len(coord) != 3:
                self.fail(path, f"an item with 'coordinate' must have 4 params and a coordinate of 3 values, "
                                f"found {len(raw)} and {len(coord)}")
            values = [self.param(v, f"{path}.params[{i}]") for i, v in enumerate(raw)]
            values += [self.param(v, f"{path}.coordinate[{i}]") for i, v in enumerate(coord)]
        else:
            if len(raw) != 7:
                self.fail(f"{path}.params", f"must hold 7 values (null = NaN), found {len(raw)}")
            values = [self.param(v, f"{path}.params[{i}]") for i, v in enumerate(raw)]
        for i in (0, 1, 2, 3, 6):
            if not math.isnan(values[i]) and abs(values[i]) > FLOAT32_MAX:  # 1e39, or 1e400 (inf)
                self.fail(f"{path}.params[{i}]", f"{values[i]!r} is outside float32's range (MISSION_ITEM_INT "
                                                 f"carries p1-p4 and z as float32)")
        scale = 1.0 if frame == MavFrame.MISSION else (1e7 if frame in LATLON_FRAMES else 1e4)
        for i, axis in ((4, "x"), (5, "y")):
            if not math.isfinite(values[i]):
                self.fail(f"{path}.params[{i}]", f"{axis} is {'null (NaN)' if math.isnan(values[i]) else values[i]}: "
                                                 f"MISSION_ITEM_INT's {axis} is an int32 and cannot carry it")
            if abs(values[i] * scale) >= 2**31:
                self.fail(f"{path}.params[{i}]", f"{values[i]!r} does not fit MISSION_ITEM_INT's {axis} "
                                                 f"(an int32 of {axis} x {scale:g} in frame {frame})")
        fields = dict(frame=frame, command=command, autocontinue=int(auto), param1=values[0], param2=values[1],
                      param3=values[2], param4=values[3], x=values[4], y=values[5], z=values[6])
        return fields, jump_id

    def complex(self, obj: dict, path: str) -> list[dict]:
        ctype = self.get(obj, "complexItemType", path, "string")
        if ctype in NO_ITEMS:
            self.fail(path, f"{NO_ITEMS[ctype]} ({ctype}) keeps no generated mission items in the file (QGC "
                            f"rebuilds them from its shape), so it cannot be flattened here; replace it with "
                            f"simple items")
        if ctype not in TRANSECT_STYLE:
            self.fail(f"{path}.complexItemType", f"unsupported complex item {ctype!r} (supported: "
                                                 f"{', '.join(TRANSECT_STYLE)})")
        known = TRANSECT_STYLE[ctype]
        version = self.get(obj, "version", path, "number")
        if version not in known:
            older = " (that version keeps no generated items: open and save the plan in a current QGC)" \
                if version < min(known) else ""
            self.fail(f"{path}.version", f"{ctype} version {version!r} is not known (this reader knows version "
                                         f"{' and '.join(map(str, known))}){older}")
        inner_path = f"{path}.TransectStyleComplexItem"
        inner = self.get(obj, "TransectStyleComplexItem", path, "object")
        if "version" in inner:
            self.version(inner, inner_path, (0, 1, 2), "TransectStyleComplexItem")
        generated = self.get(inner, "Items", inner_path, "array")
        return [self.simple(it, f"{inner_path}.Items[{i}]")[0] for i, it in enumerate(generated)]

    def plan(self, doc: Any) -> list[MissionItem]:
        if not isinstance(doc, dict):
            self.fail("", f"the top level must be a JSON object, found {_kind(doc)}")
        ftype = self.get(doc, "fileType", "", "string")
        if ftype != PLAN_FILE_TYPE:
            self.fail("fileType", f"unsupported fileType {ftype!r} (a QGroundControl plan has \"Plan\")")
        self.version(doc, "", (PLAN_VERSION,), "Plan file")
        self.get(doc, "groundStation", "", "string", required=False)
        for key, lists in (("geoFence", ("polygons", "circles")), ("rallyPoints", ("points",))):
            section = self.get(doc, key, "", "object", required=False)
            for name in lists if section else ():
                entries = self.get(section, name, key, "array", required=False)
                if entries:
                    self.fail(f"{key}.{name}", f"{len(entries)} {name} here, but the companion serves no "
                                               f"{'geofence' if key == 'geoFence' else 'rally points'}; "
                                               f"remove them from the plan")
        mission = self.get(doc, "mission", "", "object")
        self.version(mission, "mission", (MISSION_VERSION,), "mission", required=False)
        for key in ("firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed", "globalPlanAltitudeMode"):
            self.get(mission, key, "mission", "number", required=False)
        home = self.get(mission, "plannedHomePosition", "mission", "array")
        if len(home) != 3:
            self.fail("mission.plannedHomePosition", f"must hold 3 values [lat, lon, alt], found {len(home)}")
        lat, lon, alt = (self.param(v, f"mission.plannedHomePosition[{i}]") for i, v in enumerate(home))
        entries = self.get(mission, "items", "mission", "array")
        if not entries:
            return []  # QGC sends no items at all for a plan of home alone
        flat: list[dict] = []
        jump_ids: dict[int, int] = {}
        for i, obj in enumerate(entries):
            path = f"mission.items[{i}]"
            if not isinstance(obj, dict):
                self.fail(path, f"must be an object, found {_kind(obj)}")
            kind = self.get(obj, "type", path, "string")
            if kind == "SimpleItem":
                fields, jump_id = self.simple(obj, path)
                flat.append(dict(fields, path=path))
                if jump_id is not None:
                    jump_ids.setdefault(jump_id, len(flat))  # the seq it will have (home is 0)
            elif kind == "ComplexItem":
                flat.extend(dict(f, path=path) for f in self.complex(obj, path))
            else:
                self.fail(f"{path}.type", f"unknown item type {kind!r} (\"SimpleItem\" or \"ComplexItem\")")
        items = [MissionItem(0, MavFrame.GLOBAL, MavCmd.NAV_WAYPOINT, 1, 1, 0.0, 0.0, 0.0, 0.0, lat, lon, alt)]
        for seq, fields in enumerate(flat, start=1):
            path = fields.pop("path")
            if fields["command"] == MavCmd.DO_JUMP:
                target = fields["param1"]
                if not (math.isfinite(target) and int(target) in jump_ids):
                    self.fail(f"{path}.params[0]", f"DO_JUMP to doJumpId {target!r}, which no item has")
                fields["param1"] = float(jump_ids[int(target)])
            items.append(MissionItem(seq, current=0, **fields))
        return items


def parse_plan(text: str, source: str = "<plan>") -> list[MissionItem]:
    """The mission items of a .plan's text (item 0 is the planned home); PlanFileError if malformed."""

    def no_constant(name: str):
        raise PlanFileError(f"{source}: {name} is not JSON (a .plan writes NaN as null)")

    try:
        doc = json.loads(text, parse_constant=no_constant)
    except json.JSONDecodeError as exc:
        raise PlanFileError(f"{source}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    return _Reader(source).plan(doc)


def load_plan(path: str | Path) -> list[MissionItem]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise PlanFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanFileError(f"{path}: cannot be read: {exc}") from None
    return parse_plan(text, str(path))


# ----- writing -----------------------------------------------------------------------------------------
def _f32(value: float, where: str) -> float | None:
    """A float32 field as the shortest decimal that gives back the same float32 (None for NaN)."""
    if math.isnan(value):
        return None
    if math.isinf(value):
        raise PlanFileError(f"{where} is {value}: JSON (a .plan) cannot hold it; save as .waypoints")
    return float(str(np.float32(value)))


def _fixed(value: float, frame: int, where: str) -> float:
    """x or y as the int32 on the wire gives it back: 7 decimals (1e7) in global frames, else 4."""
    if not math.isfinite(value):
        raise PlanFileError(f"{where} is {value}: a .plan cannot hold it; save as .waypoints")
    return round(value, 7 if frame in LATLON_FRAMES else 4) + 0.0


def plan_document(items: Sequence[MissionItem]) -> dict[str, Any]:
    """A .plan (as a dict) for ``items``, item 0 being home as QGC writes it (else PlanFileError)."""
    home = [0.0, 0.0, 0.0]
    entries = []
    if items:
        h = items[0]
        if (h.command, h.frame, h.param1, h.param2, h.param3, h.param4) != (MavCmd.NAV_WAYPOINT, MavFrame.GLOBAL,
                                                                           0, 0, 0, 0) or not h.autocontinue:
            raise PlanFileError(
                f"item 0 (home) is command {h.command} in frame {h.frame} with params {h.param1:g}, {h.param2:g}, "
                f"{h.param3:g}, {h.param4:g}: a .plan holds home as a NAV_WAYPOINT in frame GLOBAL (0) with "
                f"params 0 (plannedHomePosition); save as .waypoints")
        home = [_fixed(h.x, h.frame, "item 0 x"), _fixed(h.y, h.frame, "item 0 y"), _f32(h.z, "item 0 z")]
        if home[2] is None:
            raise PlanFileError("item 0 (home) has a NaN altitude: plannedHomePosition needs a number")
    for it in items[1:]:
        w = f"item {it.seq}"
        entries.append({
            "autoContinue": bool(it.autocontinue), "command": int(it.command), "doJumpId": int(it.seq),
            "frame": int(it.frame), "type": "SimpleItem",
            "params": [_f32(it.param1, f"{w} param1"), _f32(it.param2, f"{w} param2"), _f32(it.param3, f"{w} param3"),
                       _f32(it.param4, f"{w} param4"), _fixed(it.x, it.frame, f"{w} x"),
                       _fixed(it.y, it.frame, f"{w} y"), _f32(it.z, f"{w} z")],
        })
    return {
        "fileType": PLAN_FILE_TYPE,
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "firmwareType": MavAutopilot.ARDUPILOTMEGA,
            "items": entries,
            "plannedHomePosition": home,
            "vehicleType": MavType.SUBMARINE,
            "version": MISSION_VERSION,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": PLAN_VERSION,
    }


def dumps_plan(items: Sequence[MissionItem]) -> str:
    return json.dumps(plan_document(items), indent=4, sort_keys=True, allow_nan=False) + "\n"


def save_plan(items: Sequence[MissionItem], path: str | Path) -> None:
    text = dumps_plan(items)
    Path(path).write_text(text)
