"""The MAVLink numbers the companion uses (common.xml, ardupilotmega.xml), each declared once.

Each class mirrors one MAVLink enum and holds the members the project uses, named as in the XML
without the enum's prefix: ``MavFrame.LOCAL_NED`` is ``MAV_FRAME_LOCAL_NED``, ``Mode.MANUAL`` is
ArduSub's ``SUB_MODE_MANUAL``. :data:`MAVLINK_ENUMS` says which enum each class mirrors, and
tests/test_protocol.py checks every member against pymavlink's dialect (this module does not import
it). Being ``IntEnum`` / ``IntFlag``, members are plain ints on the wire, in JSON and in f-strings
(``f"{Mode.MANUAL}"`` is ``19``; ``Mode.MANUAL.name`` is ``MANUAL``). Each is ``@unique``: a mistyped
number that repeats another is an error at import, not a silent alias.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag, unique


@unique
class Mode(IntEnum):
    """ArduSub's flight modes (SUB_MODE, HEARTBEAT's ``custom_mode``) that the companion has."""

    AUTO = 3       # fly the mission
    GUIDED = 4     # follow the ground station's setpoints
    SURFACE = 9    # rise to the surface
    POSHOLD = 16   # hold the position
    MANUAL = 19    # idle, neutral thrust; the mode the companion puts the vehicle in to fly it


@unique
class MavModeFlag(IntFlag):
    """MAV_MODE_FLAG: HEARTBEAT's ``base_mode`` bits (and DO_SET_MODE's param1)."""

    CUSTOM_MODE_ENABLED = 1
    SAFETY_ARMED = 128


@unique
class MavType(IntEnum):
    """MAV_TYPE (HEARTBEAT's ``type``)."""

    SUBMARINE = 12


@unique
class MavAutopilot(IntEnum):
    """MAV_AUTOPILOT (HEARTBEAT's ``autopilot``)."""

    ARDUPILOTMEGA = 3


@unique
class MavFrame(IntEnum):
    """MAV_FRAME: mission items' and setpoints' coordinate frames."""

    GLOBAL = 0                   # lat, lon [deg], alt AMSL [m]
    LOCAL_NED = 1                # north, east, down [m] from the origin
    MISSION = 2                  # not a coordinate frame: the item's params are not positions
    GLOBAL_RELATIVE_ALT = 3      # lat, lon [deg], alt above the origin [m]
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6
    LOCAL_OFFSET_NED = 7         # north, east, down [m] from the vehicle


@unique
class MavCmd(IntEnum):
    """MAV_CMD: mission items and commands (COMMAND_LONG / COMMAND_INT)."""

    NAV_WAYPOINT = 16
    NAV_LOITER_TURNS = 18
    NAV_LOITER_TIME = 19
    DO_SET_MODE = 176
    DO_JUMP = 177
    DO_CHANGE_SPEED = 178
    DO_SET_MISSION_CURRENT = 224
    PREFLIGHT_REBOOT_SHUTDOWN = 246
    MISSION_START = 300
    COMPONENT_ARM_DISARM = 400
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520


@unique
class MavResult(IntEnum):
    """MAV_RESULT: COMMAND_ACK's ``result``."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2          # supported, but invalid parameters
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


@unique
class MavMissionResult(IntEnum):
    """MAV_MISSION_RESULT: MISSION_ACK's ``type``."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


@unique
class MissionState(IntEnum):
    """MISSION_STATE: MISSION_CURRENT's ``mission_state``."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


@unique
class PositionTargetTypemask(IntFlag):
    """POSITION_TARGET_TYPEMASK: which fields of a SET_POSITION_TARGET_* to ignore."""

    X_IGNORE = 1
    Y_IGNORE = 2
    Z_IGNORE = 4
    VX_IGNORE = 8
    VY_IGNORE = 16
    VZ_IGNORE = 32
    AX_IGNORE = 64
    AY_IGNORE = 128
    AZ_IGNORE = 256
    FORCE_SET = 512
    YAW_IGNORE = 1024
    YAW_RATE_IGNORE = 2048


@unique
class MavSeverity(IntEnum):
    """MAV_SEVERITY: STATUSTEXT's ``severity``."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@unique
class MsgId(IntEnum):
    """Message ids the project names by number: ESC_INFO and ESC_STATUS, which the PyPI release of
    pymavlink leaves out (companion/link/esc_messages_gen.py, generated from esc_messages.xml)."""

    ESC_INFO = 290
    ESC_STATUS = 291


#: The MAVLink enum each class mirrors: (the enum's name in the XML, its members' prefix).
MAVLINK_ENUMS: dict[type[IntEnum] | type[IntFlag], tuple[str, str]] = {
    Mode: ("SUB_MODE", "SUB_MODE_"),
    MavModeFlag: ("MAV_MODE_FLAG", "MAV_MODE_FLAG_"),
    MavType: ("MAV_TYPE", "MAV_TYPE_"),
    MavAutopilot: ("MAV_AUTOPILOT", "MAV_AUTOPILOT_"),
    MavFrame: ("MAV_FRAME", "MAV_FRAME_"),
    MavCmd: ("MAV_CMD", "MAV_CMD_"),
    MavResult: ("MAV_RESULT", "MAV_RESULT_"),
    MavMissionResult: ("MAV_MISSION_RESULT", "MAV_MISSION_"),
    MissionState: ("MISSION_STATE", "MISSION_STATE_"),
    PositionTargetTypemask: ("POSITION_TARGET_TYPEMASK", "POSITION_TARGET_TYPEMASK_"),
    MavSeverity: ("MAV_SEVERITY", "MAV_SEVERITY_"),
    MsgId: ("", "MAVLINK_MSG_ID_"),  # message ids: no enum, one constant per message
}

#: Frames whose x, y are latitude and longitude [deg], with the altitude AMSL.
GLOBAL_FRAMES = (MavFrame.GLOBAL, MavFrame.GLOBAL_INT)
#: Frames whose x, y are latitude and longitude [deg], with the altitude above the origin.
RELATIVE_ALT_FRAMES = (MavFrame.GLOBAL_RELATIVE_ALT, MavFrame.GLOBAL_RELATIVE_ALT_INT)
#: Every frame whose x, y are latitude and longitude (MISSION_ITEM_INT scales them by 1e7, not 1e4).
LATLON_FRAMES = GLOBAL_FRAMES + RELATIVE_ALT_FRAMES
