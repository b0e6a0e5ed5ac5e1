"""Which profile the companion runs in: beside an autopilot ("onboard") or as the vehicle's autopilot.

``profile = "auto"`` (config/companion.toml) is decided here, before the process is built, from the
vehicle's first HEARTBEAT: MAV_AUTOPILOT_ARDUPILOTMEGA is an autopilot (ArduSub), so the companion is
its onboard computer (the vehicle's system id, component 191, no ground-station link of its own);
anything else (the bundled SITL says MAV_AUTOPILOT_INVALID: it is a vehicle without an autopilot)
makes the companion the autopilot. docs/ardusub.md.

The probe sends our own heartbeat (MAV_TYPE_ONBOARD_CONTROLLER) while it waits, because a router
(mavlink-router, MAVProxy with ``--out udpin:``) forwards to a UDP client only after hearing from it,
and asks for the vehicle's with MAV_CMD_REQUEST_MESSAGE (ArduPilot and the SITL send it at once), so
start-up does not wait for the next 1 Hz heartbeat.
"""

from __future__ import annotations

import time
from dataclasses import replace

from companion.app.config import CompanionConfig
from companion.link.mavlink import Endpoint, command_long, mav


def profile_for(autopilot: int) -> str:
    """The profile for a vehicle whose heartbeat says ``autopilot`` (MAV_AUTOPILOT)."""
    return "onboard" if autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA else "autopilot"


def probe(cfg: CompanionConfig, timeout_s: float) -> int | None:
    """The MAV_AUTOPILOT of the vehicle's first heartbeat (from its system and component id at its
    address), or None when none came within ``timeout_s``. Binds ``cfg.bind`` for the time it waits."""
    ep = Endpoint(cfg.bind, [cfg.vehicle_address], cfg.vehicle_system_id, cfg.component_id, learn_peers=False)
    try:
        end = time.monotonic() + timeout_s
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:
                ep.send(ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                    0, 0, mav.MAV_STATE_BOOT))
                # and ask for its heartbeat now rather than wait up to a second for the next one
                ep.send(command_long(ep, (cfg.vehicle_system_id, cfg.vehicle_component_id),
                                     mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HEARTBEAT))
                next_hb = time.monotonic() + 0.5
            for rx in ep.poll(0.05):
                m = rx.msg
                if m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == (
                        cfg.vehicle_system_id, cfg.vehicle_component_id):
                    return int(m.autopilot)
        return None
    finally:
        ep.close()


def resolve(cfg: CompanionConfig, timeout_s: float, note=None) -> tuple[CompanionConfig, float]:
    """``cfg`` with ``profile`` decided ("auto" probed; the others as given), and how long the probe
    waited [s] (the run's own wait for the vehicle takes the rest of the timeout)."""
    if cfg.profile != "auto":
        return cfg, 0.0
    t0 = time.monotonic()
    autopilot = probe(cfg, timeout_s)
    waited = time.monotonic() - t0
    if autopilot is None:  # no vehicle: the run says so itself (--vehicle-timeout)
        return replace(cfg, profile="autopilot"), waited
    profile = profile_for(autopilot)
    if note is not None:
        note(f"profile {profile}: the vehicle's heartbeat says MAV_AUTOPILOT {autopilot}")
    return replace(cfg, profile=profile), waited
