"""Beside an autopilot: when the pilot's sticks move, and what ArduSub's own rules let the companion do.

Pure: no sockets, no threads, no clock. The ground link asks :func:`pilot_moved` of every
MANUAL_CONTROL / RC_CHANNELS_OVERRIDE a ground station sends to the autopilot (seen on the router);
the process reads ArduSub's parameters once at connection into :class:`AutopilotRules`, which say with
which system id thrust must go out, how MANUAL_CONTROL is scaled, and what ArduSub does on its own
(docs/ardusub.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Sticks within this of neutral are not the pilot taking over: MANUAL_CONTROL's +-1000 (z: 500 +- it),
#: RC_CHANNELS_OVERRIDE's microseconds about 1500. QGroundControl streams neutral sticks while a
#: joystick is enabled; those never take control.
STICK_DEADBAND = 100
PWM_DEADBAND = 40
#: A ground station's MANUAL_CONTROL this many times within this window [s] is a joystick streaming
#: (QGroundControl sends its sticks continuously while one is enabled): ArduSub applies its neutral
#: sticks as overrides too, mixed with the companion's, so the companion does not fly beside it.
STREAM_COUNT = 3
STREAM_WINDOW_S = 1.0
STREAMING = "a joystick streams MANUAL_CONTROL, which ArduSub mixes with the companion's thrust"
#: ArduSub's custom mode in which RC overrides are thrust (MANUAL): the mode the companion flies in.
ARDUSUB_MANUAL = 19
ARDUSUB_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 7: "CIRCLE", 9: "SURFACE",
                 16: "POSHOLD", 19: "MANUAL", 20: "MOTOR_DETECT", 21: "SURFTRAK"}


def pilot_moved(msg) -> str | None:
    """What moved off neutral in a ground station's MANUAL_CONTROL or RC_CHANNELS_OVERRIDE, or None."""
    if msg.get_type() == "MANUAL_CONTROL":
        moved = [f"{name} {v}" for name, v, centre in (("x", msg.x, 0), ("y", msg.y, 0), ("z", msg.z, 500),
                                                         ("r", msg.r, 0))
                 if abs(int(v) - centre) > STICK_DEADBAND]
        return ", ".join(moved) or None
    chans = [msg.chan3_raw, msg.chan4_raw, msg.chan5_raw, msg.chan6_raw]
    moved = [f"ch{i + 3} {v}" for i, v in enumerate(chans) if v not in (0, 65535) and abs(int(v) - 1500) > PWM_DEADBAND]
    return ", ".join(moved) or None


def mode_name(mode: int | None) -> str:
    return "unknown" if mode is None else ARDUSUB_MODES.get(int(mode), f"mode {int(mode)}")


#: The parameters read at connection (newer ArduPilot names first).
RULE_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS", "JS_GAIN_DEFAULT", "RC_OVERRIDE_TIME", "FS_PILOT_INPUT",
               "FS_PILOT_TIMEOUT", "FRAME_CONFIG")


@dataclass(frozen=True)
class AutopilotRules:
    """What ArduSub's parameters say about the companion's thrust (None: the parameter was not read)."""

    gcs_sysid: int | None = None  # MAV_GCS_SYSID (SYSID_MYGCS before 4.6): the one id thrust is taken from
    js_gain: float | None = None  # JS_GAIN_DEFAULT: MANUAL_CONTROL is scaled by it
    rc_override_time: float | None = None  # RC_OVERRIDE_TIME [s]: 0 disables overrides, -1 never times out
    fs_pilot_input: int | None = None  # FS_PILOT_INPUT: 0 off, 1 warn, 2 disarm
    fs_pilot_timeout: float | None = None  # FS_PILOT_TIMEOUT [s]
    frame_config: int | None = None

    @classmethod
    def from_params(cls, values: dict[str, float]) -> AutopilotRules:
        def num(name: str) -> float | None:
            v = values.get(name)
            return float(v) if v is not None and math.isfinite(v) else None

        sysid = num("MAV_GCS_SYSID")
        if sysid is None:
            sysid = num("SYSID_MYGCS")
        def as_int(v: float | None) -> int | None:
            return None if v is None else int(round(v))

        return cls(gcs_sysid=as_int(sysid), js_gain=num("JS_GAIN_DEFAULT"), rc_override_time=num("RC_OVERRIDE_TIME"),
                   fs_pilot_input=as_int(num("FS_PILOT_INPUT")), fs_pilot_timeout=num("FS_PILOT_TIMEOUT"),
                   frame_config=as_int(num("FRAME_CONFIG")))

    def thrust_sysid(self) -> int:
        """The system id the companion's thrust goes out with (255, ArduSub's default, when not read)."""
        return self.gcs_sysid if self.gcs_sysid is not None and 1 <= self.gcs_sysid <= 255 else 255

    def refusal(self, transport: str, refresh_s: float) -> str | None:
        """Why ArduSub would not take the companion's thrust on ``transport``, or None."""
        if transport not in ("rc_override", "manual_control"):
            return f"transport {transport} does not reach an autopilot: use rc_override or manual_control"
        t = self.rc_override_time
        if t is not None and t == 0:
            return "ArduSub's RC_OVERRIDE_TIME is 0: it takes no overrides (set it to 1..3 s)"
        if t is not None and 0 < t <= refresh_s:
            return f"ArduSub's RC_OVERRIDE_TIME {t:g} s lapses before our refresh ({refresh_s:g} s)"
        if transport == "manual_control" and self.js_gain is not None and self.js_gain <= 0:
            return f"ArduSub's JS_GAIN_DEFAULT {self.js_gain:g}: MANUAL_CONTROL would move nothing"
        return None

    def describe(self) -> str:
        parts = [f"thrust as system {self.thrust_sysid()}" + ("" if self.gcs_sysid is not None else " (not read)")]
        if self.js_gain is not None:
            parts.append(f"JS_GAIN {self.js_gain:g}")
        if self.rc_override_time is not None:
            parts.append(f"RC_OVERRIDE_TIME {self.rc_override_time:g} s")
        if self.fs_pilot_input is not None:
            action = {0: "off", 1: "warns", 2: "disarms"}.get(self.fs_pilot_input, str(self.fs_pilot_input))
            parts.append(f"pilot-input failsafe {action}"
                         + (f" after {self.fs_pilot_timeout:g} s" if self.fs_pilot_timeout is not None else ""))
        return "ArduSub: " + ", ".join(parts)
