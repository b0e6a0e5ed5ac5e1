"""companion.protocol: every MAVLink number it declares is pymavlink's (the package itself never imports it)."""

from __future__ import annotations

import enum
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega, common

from companion.link import esc_messages_gen
from companion.protocol import enums, geodesy
from companion.protocol.enums import MAVLINK_ENUMS, MavFrame, Mode, MsgId

CLASSES = [c for c in vars(enums).values()
           if isinstance(c, type) and issubclass(c, enum.Enum) and c.__module__ == enums.__name__]
MEMBERS = [(cls, name, member) for cls in CLASSES for name, member in cls.__members__.items()]  # aliases too


def test_every_enum_class_says_which_mavlink_enum_it_mirrors():
    missing = [cls.__name__ for cls in CLASSES if cls not in MAVLINK_ENUMS]
    assert not missing, f"add these to protocol.enums.MAVLINK_ENUMS so they are checked: {missing}"
    assert len(CLASSES) == len(MAVLINK_ENUMS)


@pytest.mark.parametrize(("cls", "member_name", "member"), MEMBERS, ids=[f"{c.__name__}.{n}" for c, n, _ in MEMBERS])
def test_member_is_the_dialects_value_of_the_same_name(cls, member_name, member):
    enum_name, prefix = MAVLINK_ENUMS[cls]
    name = prefix + member_name
    if cls is MsgId:  # ESC_INFO / ESC_STATUS: not in pymavlink's release, in the project's generated module
        dialects = (ardupilotmega, esc_messages_gen)
    else:
        dialects = (ardupilotmega, common)
    values = {d.__name__: getattr(d, name) for d in dialects if hasattr(d, name)}
    assert values, f"{cls.__name__}.{member_name}: no {name} in {[d.__name__ for d in dialects]}"
    assert set(values.values()) == {member.value}, f"{cls.__name__}.{member_name} = {member.value}, dialect: {values}"
    if enum_name:  # and the dialect's enum table names it so (the member belongs to that enum)
        entry = ardupilotmega.enums[enum_name].get(member.value)
        assert entry is not None and entry.name == name, f"{enum_name}[{member.value}] is {entry and entry.name}"


def test_members_are_plain_ints_where_it_matters():
    assert f"{Mode.MANUAL}" == "19" and str(MavFrame.GLOBAL_INT) == "5"  # texts and JSON see the number
    assert Mode(19) is Mode.MANUAL and Mode.MANUAL.name == "MANUAL"
    assert {19: "x"}[Mode.MANUAL] == "x"


def test_frame_groups():
    assert set(enums.LATLON_FRAMES) == set(enums.GLOBAL_FRAMES) | set(enums.RELATIVE_ALT_FRAMES)
    assert MavFrame.LOCAL_NED not in enums.LATLON_FRAMES and MavFrame.MISSION not in enums.LATLON_FRAMES


def test_plan_keeps_its_names_as_the_protocols():
    from companion.core import plan

    assert plan.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT is MavFrame.GLOBAL_RELATIVE_ALT_INT
    assert plan.MAV_MISSION_INVALID_PARAM7 is enums.MavMissionResult.INVALID_PARAM7
    assert plan.Origin is geodesy.Origin and plan.geodetic_to_ned is geodesy.geodetic_to_ned
    assert plan.COMMAND_NAMES == {16: "NAV_WAYPOINT", 18: "NAV_LOITER_TURNS", 19: "NAV_LOITER_TIME",
                                  178: "DO_CHANGE_SPEED"}


def test_geodesy_round_trip_across_the_antimeridian():
    origin = geodesy.Origin(-33.0, 179.9999, 5.0)
    lat, lon, alt = geodesy.ned_to_geodetic(10.0, 25.0, 3.0, origin)
    assert -180.0 <= lon < 180.0 and lon < 0  # wrapped
    n, e, d = geodesy.geodetic_to_ned(lat, lon, alt, origin)
    assert math.isclose(n, 10.0, abs_tol=1e-6) and math.isclose(e, 25.0, abs_tol=1e-6)
    assert math.isclose(d, 3.0, abs_tol=1e-9)
