"""The companion's face to the ground station (MAVProxy, QGroundControl, scripts).

To the ground station the companion is the AUV's autopilot: one MAVLink system (by default the
vehicle's system id, component 1) that sends an autopilot HEARTBEAT (MAV_TYPE_SUBMARINE, ArduSub's
mode numbers, so MAVProxy's ``mode`` names work), answers the mission, parameter and command
protocols and takes live setpoints. The vehicle (ArduSub or the SITL) sits behind it on its own
link: its telemetry is relayed (re-sent from our identity, rate-limited per message type) except
what belongs to that link (its HEARTBEAT, COMMAND_ACK, PARAM_VALUE, mission messages). This is why
MAVProxy and QGroundControl work at their default settings: they lock onto the first autopilot
heartbeat and address mission, parameter and command traffic to it (see docs/mavlink.md).

Modes (ArduSub's numbers): MANUAL (19) idle, neutral thrust; AUTO (3) fly the mission; GUIDED (4)
follow SET_POSITION_TARGET_* setpoints (hold position until the first); POSHOLD (16) hold the
position where it was entered; SURFACE (9) rise to the minimum depth above the current position.

Threads: the reader (this module's :meth:`GroundLink.poll_once`, called from the companion's GCS
reader thread) answers protocol messages at once; commands that wait for the vehicle (arming) run in a
one-thread executor; anything that changes what the controller does is queued to the control loop
and applied at its next tick boundary.
"""

from __future__ import annotations

import concurrent.futures
import copy
import math
import time
from collections import defaultdict, deque
from dataclasses import astuple, dataclass
from typing import TYPE_CHECKING

import numpy as np

from companion.app import handover
from companion.app.config import GcsConfig
from companion.app.contract import (
    Arm,
    ChangeMode,
    GroundStationSeen,
    NewMission,
    PilotInput,
    Process,
    ResetMission,
    SendMissionCurrent,
    SetCurrent,
    StartMission,
    TakeSetpoint,
)
from companion.app.setpoints import (  # noqa: F401 - re-exported: the setpoint decoder's names
    ACC_IGNORE,
    FORCE_SET,
    LOCAL_OFFSET_NED,
    POS_IGNORE,
    VEL_IGNORE,
    YAW_IGNORE,
    YAW_RATE_IGNORE,
    Setpoint,
    SetpointError,
    decode_setpoint,
)
from companion.core.plan import (
    MAV_FRAME_LOCAL_NED,
)
from companion.link import commands, mavlink
from companion.link.mavlink import Address, Endpoint, Received, mav
from companion.link.missions import MissionServer
from companion.link.params import ParamServer

if TYPE_CHECKING:
    pass

MODE_AUTO, MODE_GUIDED, MODE_SURFACE, MODE_POSHOLD, MODE_MANUAL = 3, 4, 9, 16, 19
MODE_NAMES = {MODE_AUTO: "AUTO", MODE_GUIDED: "GUIDED", MODE_SURFACE: "SURFACE", MODE_POSHOLD: "POSHOLD",
              MODE_MANUAL: "MANUAL"}
FLYING_MODES = (MODE_AUTO, MODE_GUIDED, MODE_SURFACE, MODE_POSHOLD)

#: Vehicle messages not relayed: they belong to the vehicle link (or we answer them ourselves).
NOT_RELAYED = frozenset({"HEARTBEAT", "COMMAND_ACK", "COMMAND_LONG", "PARAM_VALUE", "MISSION_COUNT",
                         "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST", "MISSION_REQUEST_INT",
                         "MISSION_ACK", "MISSION_CURRENT", "MISSION_ITEM_REACHED", "TIMESYNC", "BAD_DATA"})


#: A sender not in allowed_system_ids is told so at most this often [s].
STRANGER_REPORT_S = 60.0
#: Refused (unsigned, badly signed, replayed) messages are reported at most this often [s].
REFUSAL_REPORT_S = 5.0
REFUSAL_WORDS = {"unsigned": "unsigned", "bad_signature": "badly signed", "replay": "replayed"}

#: What AUTOPILOT_VERSION declares. PARAM_ENCODE_C_CAST: integer parameters travel as their value cast
#: to float32 (ArduPilot's encoding, which MAVSDK, QGroundControl and MAVProxy decode for ArduPilot).
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)


@dataclass
class GroundCounters:
    rx: int = 0
    ignored_sender: int = 0
    commands: int = 0
    commands_refused: int = 0
    setpoints: int = 0
    setpoints_refused: int = 0
    relayed: int = 0
    unsigned_refused: int = 0  # signing on: no signature, and not on the read-only list
    bad_signature_refused: int = 0
    replay_refused: int = 0
    setup_signing_refused: int = 0
    key_changes: int = 0
    timesync: int = 0  # TIMESYNC requests answered
    ignored: int = 0  # messages whose handling raised (bad input): ignored, the reader goes on
    strangers_told: int = 0  # STATUSTEXTs to senders not in allowed_system_ids


class GroundLink:
    """The GCS endpoint of ``companion`` (which owns the controller state this reads and queues to)."""

    def __init__(self, comp: Process, cfg: GcsConfig, system_id: int, tlog=None, ep: Endpoint | None = None) -> None:
        self.comp = comp
        self.cfg = cfg
        #: Beside an autopilot (the onboard profile) the ground stations reach us through the vehicle's
        #: router: ``ep`` is the vehicle link's endpoint (our identity there: vehicle system id, 191),
        #: nothing is relayed, and only what is addressed to our component is ours.
        self.shared = ep is not None
        if ep is None:
            sysid = cfg.system_id if cfg.system_id is not None else system_id
            ep = Endpoint(cfg.bind, cfg.peers, sysid, cfg.component_id, learn_peers=True)
            allowed = frozenset(cfg.allowed_system_ids)
            ep.learn_filter = lambda m: m.get_srcSystem() in allowed  # strangers never become peers
            ep.tlog = tlog
        self.ep = ep
        self.counters = GroundCounters()
        self.params = ParamServer(comp.table, self.ep, comp.statustext)
        self.params.broadcast_is_ours = not self.shared
        self.missions = MissionServer(self.ep, comp.check_item, comp.check_mission,
                                      lambda items: comp.post(NewMission(tuple(items))),
                                      lambda seq: comp.post(SetCurrent(seq)).text or None, comp.statustext,
                                      max_items=cfg.max_items)
        self._relay_last: dict[tuple[str, int], float] = defaultdict(float)
        self._relay_period = 1.0 / cfg.relay_rate_hz if cfg.relay_rate_hz > 0 else math.inf
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="gcs-cmd")
        self._gcs_seen: dict[tuple[int, int], float] = {}
        self._strangers: dict[tuple[int, int], float] = {}  # sender -> when it was last told
        self._pending: set[tuple[int, int, int]] = set()  # (system, component, command) being answered
        self._pilot_times: dict[tuple[int, int], deque] = {}  # beside an autopilot: the sticks' arrivals
        self._pilot_posted = -math.inf
        self.pilot_last = -math.inf
        # (kind, system, component) -> {message id: count} since the last report
        self._refused: dict[tuple[str, int, int], dict[int, int]] = {}
        self._refused_reported = -math.inf
        if comp.signing_key is not None and not self.shared:  # shared: the vehicle link's signing
            self.ep.setup_signing(comp.signing_key, link_id=0, allow_unsigned=mavlink.GCS_UNSIGNED_OK.__contains__)
        if not self.shared:
            self.ep.on_refused = self._on_refused

    def close(self) -> None:
        self._worker.shutdown(wait=False, cancel_futures=True)
        if not self.shared:
            self.ep.close()

    # ----- outgoing ------------------------------------------------------------------------------
    def heartbeat(self) -> None:
        if self.shared:
            return  # beside an autopilot: our one heartbeat is the onboard computer's (runtime._heartbeat)
        st = self.comp.snapshot()
        mode = st.mode
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if st.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if mode in FLYING_MODES:
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode == MODE_AUTO:
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        if not st.ready:
            status = mav.MAV_STATE_BOOT  # no vehicle yet (or its streams not set up)
        elif st.failsafe is not None:
            status = mav.MAV_STATE_CRITICAL
        else:
            status = mav.MAV_STATE_ACTIVE if st.armed else mav.MAV_STATE_STANDBY
        self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      base, mode, status))

    def relay(self, rx: Received) -> None:
        """Re-send one of the vehicle's messages to the ground station (at most relay_rate_hz per type)."""
        msg = rx.msg
        kind = msg.get_type()
        if kind in NOT_RELAYED or not self.ep.peers or self.shared:
            return
        key = (kind, getattr(msg, "id", 0) if kind != "STATUSTEXT" else int(rx.rx_time * 1e6))
        if kind != "STATUSTEXT":
            if rx.rx_time - self._relay_last[key] < self._relay_period:
                return
            self._relay_last[key] = rx.rx_time
        try:
            self.ep.send(copy.copy(msg))  # re-packing rewrites the header: not the vehicle link's object
            self.counters.relayed += 1
        except Exception:  # noqa: BLE001 - a message we cannot re-pack is dropped, not fatal
            pass

    def statustext(self, text: str, severity: int, to: Address | None = None) -> None:
        """A STATUSTEXT (in chunks when long) to every ground station, or to ``to`` alone."""
        for msg in mavlink.statustext_chunks(self.ep, text, severity):
            self.ep.send(msg, to)

    def send(self, msg) -> None:
        self.ep.send(msg)

    def ours(self, msg) -> bool:
        """Whether a targeted message is for us: our system and component (or every component, where
        we are the autopilot; beside one, a broadcast command is the autopilot's to answer)."""
        if msg.target_system != self.ep.system_id and (self.shared or msg.target_system != 0):
            return False
        return msg.target_component == self.ep.component_id or (not self.shared and msg.target_component == 0)

    def service(self) -> None:
        """The timers of the protocols (mission upload timeouts, refusal reports): after each poll."""
        try:
            self.missions.service()
        except Exception as exc:  # noqa: BLE001
            self.comp.note(f"mission service: {exc!r}")
        if self._refused and time.monotonic() - self._refused_reported >= REFUSAL_REPORT_S:
            self._report_refusals()

    def autopilot_version(self, to: Address | None = None) -> None:
        self.ep.send(self.ep.encoder.autopilot_version_encode(
            CAPABILITIES, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0), to)

    # ----- incoming ------------------------------------------------------------------------------
    def poll_once(self, timeout: float) -> None:
        for rx in self.ep.poll(timeout):
            try:
                self.on_message(rx)
            except Exception as exc:  # noqa: BLE001 - bad input never stops the reader
                self.counters.ignored += 1
                self.comp.note(f"ignored {rx.msg.get_type()} from the ground station: {exc!r}")
        self.service()

    # ----- signing -------------------------------------------------------------------------------
    def _on_refused(self, ref: mavlink.Refusal) -> None:
        """A packet the link refused (called by the endpoint while polling): count it, report it."""
        c = self.counters
        if ref.kind == "unsigned":
            c.unsigned_refused += 1
        elif ref.kind == "bad_signature":
            c.bad_signature_refused += 1
        else:
            c.replay_refused += 1
        ids = self._refused.setdefault((ref.kind, ref.src_system, ref.src_component), {})
        ids[ref.msg_id] = ids.get(ref.msg_id, 0) + 1
        if time.monotonic() - self._refused_reported >= REFUSAL_REPORT_S:
            self._report_refusals()

    def _report_refusals(self) -> None:
        """One STATUSTEXT per (kind, sender) refused since the last report (three at most, then a total),
        naming the messages: ``refused 3 unsigned messages from 255/190 in the last 5 s: PARAM_SET``."""
        self._refused_reported = time.monotonic()
        pending = sorted(((key, sum(ids.values()), ids) for key, ids in self._refused.items()), key=lambda e: -e[1])
        self._refused.clear()
        window = f"{REFUSAL_REPORT_S:g}"
        for (kind, sysid, compid), n, ids in pending[:3]:
            names = ", ".join(_msg_name(i) for i in sorted(ids, key=lambda i: -ids[i])[:3])
            text = (f"refused {n} {REFUSAL_WORDS[kind]} message{'s' if n != 1 else ''} from {sysid}/{compid} "
                    f"in the last {window} s: {names}" + (", ..." if len(ids) > 3 else ""))
            self.comp.note(text)
            self.statustext(text, mav.MAV_SEVERITY_WARNING)
        if len(pending) > 3:
            rest = sum(n for _, n, _ in pending[3:])
            text = f"refused {rest} more messages from {len(pending) - 3} other senders in the last {window} s"
            self.comp.note(text)
            self.statustext(text, mav.MAV_SEVERITY_WARNING)

    def on_setup_signing(self, rx: Received) -> None:
        """SETUP_SIGNING (256): a key change, taken only signed with the current key. With no key
        configured it is refused: the network never sets our first key (nor turns signing off)."""
        msg = rx.msg
        comp = self.comp
        new = bytes(bytearray(msg.secret_key))
        why = None
        if not self.ep.signing:
            why = "no signing key configured here; set [signing] key_file"
        elif not msg.get_signed():
            why = "not signed with the current key"
        elif len(new) != 32 or not any(new):
            why = "signing cannot be turned off over MAVLink"
        if why is not None:
            self.counters.setup_signing_refused += 1
            comp.statustext_limited(f"SETUP_SIGNING refused: {why}", mav.MAV_SEVERITY_WARNING)
            return
        self.ep.setup_signing(new, link_id=0, allow_unsigned=mavlink.GCS_UNSIGNED_OK.__contains__,
                              initial_timestamp=int(msg.initial_timestamp))
        self.counters.key_changes += 1
        comp.statustext("signing key changed (kept in memory until restart)", mav.MAV_SEVERITY_NOTICE)

    def on_message(self, rx: Received) -> None:
        msg = rx.msg
        self.counters.rx += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.get_type()
        if src[0] not in self.cfg.allowed_system_ids:
            self.counters.ignored_sender += 1
            # Beside an autopilot the router carries everyone's traffic: a stranger is told only when it
            # addresses us.
            if not self.shared or (getattr(msg, "target_component", None) == self.ep.component_id
                                   and getattr(msg, "target_system", None) == self.ep.system_id):
                self._tell_stranger(src, rx)
            return
        if kind == "HEARTBEAT":
            if src not in self._gcs_seen:
                self._gcs_seen[src] = rx.rx_time
                self.comp.post(GroundStationSeen(src))
            self._gcs_seen[src] = rx.rx_time
            return
        if self.shared:
            if kind in ("MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE"):
                self.on_pilot(rx)
                return
            if kind in MissionServer.HANDLED:
                self.on_mission_shared(rx)
                return
            if kind in ("SET_MODE", "TIMESYNC"):
                return  # the autopilot's to answer (SET_MODE names no component)
        if self.params.handle(rx) or self.missions.handle(rx):
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self.ours(msg):
                self.on_command(rx)
        elif kind == "SET_MODE":
            if msg.target_system == self.ep.system_id:
                parsed = commands.check_mode(msg.base_mode, msg.custom_mode, 0, MODE_NAMES)
                if isinstance(parsed, commands.Refusal):
                    result, why = parsed.result, parsed.text
                else:
                    result, why = astuple(self.comp.post(ChangeMode(parsed.value)))
                if why:
                    self.comp.statustext_limited(why, mav.MAV_SEVERITY_WARNING)
                # answered as ArduPilot does: COMMAND_ACK with the message's id as the command
                self.ep.send(self.ep.encoder.command_ack_encode(mav.MAVLINK_MSG_ID_SET_MODE, result, 0, 0,
                                                                msg.get_srcSystem(), msg.get_srcComponent()),
                             rx.addr)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            if msg.target_system == self.ep.system_id and self.ours(msg):
                self.on_setpoint(rx)
        elif kind == "SETUP_SIGNING":
            if self.ours(msg):
                self.on_setup_signing(rx)
        elif kind == "FILE_TRANSFER_PROTOCOL":
            if msg.target_system == self.ep.system_id and self.ours(msg):
                self.ftp_nak(rx)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            # Answered as ArduPilot does (MAVROS and other ground software sync their clock to ours):
            # tc1 = our clock [ns], the vehicle's, on which our messages are stamped; ts1 echoed.
            self.counters.timesync += 1
            self.ep.send(self.ep.encoder.timesync_encode(self.comp.snapshot().vehicle_clock_ns, msg.ts1), rx.addr)

    def on_pilot(self, rx: Received) -> None:
        """A ground station's MANUAL_CONTROL or RC_CHANNELS_OVERRIDE to the autopilot, seen on the router
        (beside an autopilot): sticks off neutral are the pilot taking over (app/handover.py)."""
        msg = rx.msg
        target = msg.target if msg.get_type() == "MANUAL_CONTROL" else msg.target_system
        if target != self.ep.system_id or msg.get_srcComponent() == self.ep.component_id:
            return  # another vehicle's, or our own thrust (sent as the autopilot's GCS id, our component)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        now = rx.rx_time
        times = self._pilot_times.setdefault(src, deque(maxlen=handover.STREAM_COUNT))
        times.append(now)
        self.pilot_last = now
        moved = handover.pilot_moved(msg)
        if moved is None and len(times) == handover.STREAM_COUNT and now - times[0] <= handover.STREAM_WINDOW_S:
            moved = handover.STREAMING  # a joystick: ArduSub mixes its neutral sticks with our thrust
        if moved is not None and now - self._pilot_posted >= 0.2:
            self._pilot_posted = now
            self.comp.post(PilotInput(f"{src[0]}/{src[1]}", moved))

    def pilot_streaming(self) -> bool:
        """Whether a ground station's sticks (MANUAL_CONTROL) came within the last stream window."""
        return time.monotonic() - self.pilot_last <= handover.STREAM_WINDOW_S

    def on_mission_shared(self, rx: Received) -> None:
        """Beside an autopilot the mission is the autopilot's: the ground station uploads it there as
        always and the companion downloads it (app/requests.py); what it holds can be read back from
        component 191, and an upload addressed to it is refused, saying where missions go."""
        msg = rx.msg
        if getattr(msg, "target_system", None) != self.ep.system_id or \
                getattr(msg, "target_component", None) != self.ep.component_id:
            return
        kind = msg.get_type()
        if kind in ("MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_ITEM_INT", "MISSION_ITEM"):
            self.ep.send(self.ep.encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                            mav.MAV_MISSION_DENIED, getattr(msg, "mission_type", 0)),
                         rx.addr)
            self.comp.statustext_limited(f"missions go to the autopilot ({self.ep.system_id}/1): the companion "
                                         f"flies the autopilot's mission", mav.MAV_SEVERITY_WARNING)
            return
        self.missions.handle(rx)

    def _tell_stranger(self, src: tuple[int, int], rx: Received) -> None:
        """A sender not in allowed_system_ids is told why nothing it sends is answered: one STATUSTEXT
        to its address per STRANGER_REPORT_S (a vehicle component with our system id is not told)."""
        if src[0] == self.ep.system_id:
            return
        now = time.monotonic()
        if now - self._strangers.get(src, -math.inf) < STRANGER_REPORT_S:
            return
        self._strangers[src] = now
        self.counters.strangers_told += 1
        allowed = ", ".join(map(str, self.cfg.allowed_system_ids))
        text = (f"system {src[0]}/{src[1]} ignored: not an allowed ground station ({allowed}); "
                f"set [gcs] allowed_system_ids")
        self.comp.note(text)
        self.statustext(text, mav.MAV_SEVERITY_WARNING, rx.addr)

    def ftp_nak(self, rx: Received) -> None:
        """We serve no files: NAK any MAVLink FTP request at once, so that a ground station that tries
        FTP first for the parameters (MAVProxy does) falls back to the parameter protocol without waiting."""
        msg = rx.msg
        req = bytes(msg.payload)
        out = bytearray(251)
        seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
        out[0:2] = seq.to_bytes(2, "little")
        out[2] = req[2]  # session
        out[3] = 129  # NAK
        out[4] = 1  # one byte of data: the error
        out[5] = req[3]  # the request's opcode
        out[12] = 10 if req[3] == 4 else 7  # OpenFileRO: FileNotFound; anything else: UnknownCommand
        self.ep.send(self.ep.encoder.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                   list(out)), rx.addr)

    def _ack(self, rx: Received, result: int) -> None:
        msg = rx.msg
        if result != mav.MAV_RESULT_ACCEPTED and result != mav.MAV_RESULT_IN_PROGRESS:
            self.counters.commands_refused += 1
        self.ep.send(self.ep.encoder.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()), rx.addr)

    def on_command(self, rx: Received) -> None:
        """COMMAND_LONG / COMMAND_INT: each parameter read to its meaning (companion.link.commands)."""
        msg = rx.msg
        cmd = int(msg.command)
        self.counters.commands += 1
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        comp = self.comp
        parsed = commands.parse_command(cmd, p, MODE_NAMES)
        if isinstance(parsed, commands.Refusal):
            if parsed.text:
                comp.statustext_limited(parsed.text, mav.MAV_SEVERITY_WARNING)
            self._ack(rx, parsed.result)
            return
        if parsed.kind in ("arm", "disarm"):
            arm = parsed.kind == "arm"

            def run() -> None:
                try:
                    result = comp.post(Arm(arm, parsed.force)).result
                except Exception as exc:  # noqa: BLE001
                    comp.note(f"arming: {exc!r}")
                    result = mav.MAV_RESULT_FAILED
                self._ack(rx, result)
            self._worker.submit(run)
        elif parsed.kind in ("mode", "mission_start"):
            request = ChangeMode(parsed.value) if parsed.kind == "mode" else StartMission(parsed.value)

            def answer() -> None:
                try:
                    result, why = astuple(comp.post(request))
                except Exception as exc:  # noqa: BLE001 - answered, never lost in the worker
                    comp.note(f"{parsed.kind}: {exc!r}")
                    result, why = mav.MAV_RESULT_FAILED, ""
                if why:
                    comp.statustext(why, mav.MAV_SEVERITY_WARNING)
                self._ack(rx, result)
            if self.shared:  # beside an autopilot, engaging may fetch its mission: never on the reader
                key = (msg.get_srcSystem(), msg.get_srcComponent(), cmd)
                if key in self._pending:
                    return  # a ground station's resend while the first is being answered: one answer
                self._pending.add(key)

                def queued() -> None:
                    try:
                        answer()
                    finally:
                        self._pending.discard(key)
                self._worker.submit(queued)
            else:
                answer()
        elif parsed.kind == "set_current":
            seq = self.missions.current if parsed.value == -1 else parsed.value
            why = self.missions.set_current(seq)
            if why is None and parsed.reset:
                comp.post(ResetMission())
            if why:
                comp.statustext(f"set current refused: {why}", mav.MAV_SEVERITY_WARNING)
            self._ack(rx, mav.MAV_RESULT_ACCEPTED if why is None else mav.MAV_RESULT_DENIED)
        elif parsed.kind == "capabilities":
            self._ack(rx, mav.MAV_RESULT_ACCEPTED)
            self.autopilot_version(rx.addr)
        elif parsed.kind == "request_message":
            self._ack(rx, self.request_message(parsed.value, rx.addr))

    def request_message(self, msg_id: int, to: Address) -> int:
        comp = self.comp
        origin = comp.snapshot().origin
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.autopilot_version(to)
        elif msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self.heartbeat()
        elif msg_id == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
            comp.post(SendMissionCurrent())
        elif msg_id == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and origin is not None:
            o = origin
            self.ep.send(self.ep.encoder.gps_global_origin_encode(int(o.lat_deg * 1e7), int(o.lon_deg * 1e7),
                                                                  int(o.alt_m * 1e3)), to)
        elif msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION and origin is not None:
            # Home is the local frame's origin (where x, y, z = 0): what MAVSDK's telemetry.home() shows.
            o = origin
            self.ep.send(self.ep.encoder.home_position_encode(
                int(o.lat_deg * 1e7), int(o.lon_deg * 1e7), int(o.alt_m * 1e3), 0.0, 0.0, 0.0,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0), to)
        else:
            return mav.MAV_RESULT_DENIED
        return mav.MAV_RESULT_ACCEPTED

    def on_setpoint(self, rx: Received) -> None:
        comp = self.comp
        self.counters.setpoints += 1
        st = comp.snapshot()
        if st.requested_mode != MODE_GUIDED:  # the mode asked for: the loop enters it before it takes these
            self.counters.setpoints_refused += 1
            comp.statustext_limited("setpoint refused: not in GUIDED mode", mav.MAV_SEVERITY_WARNING)
            return
        try:
            sp = decode_setpoint(rx.msg, st.origin, st.position, st.limits, st.speed_limits, rx.rx_time)
        except SetpointError as exc:
            self.counters.setpoints_refused += 1
            comp.statustext_limited(f"setpoint refused: {exc}", mav.MAV_SEVERITY_WARNING)
            return
        comp.post(TakeSetpoint(sp))


def _msg_name(msg_id: int) -> str:
    cls = mav.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"#{msg_id}"


def position_target_message(ep: Endpoint, time_boot_ms: int, ref: np.ndarray):
    """POSITION_TARGET_LOCAL_NED echoing the reference now (position, NED velocity, yaw, yaw rate)."""
    x, y, z, psi, u, v, w, r = (float(a) for a in ref)
    c, s = math.cos(psi), math.sin(psi)
    mask = ACC_IGNORE
    return ep.encoder.position_target_local_ned_encode(time_boot_ms & 0xFFFFFFFF, MAV_FRAME_LOCAL_NED, mask,
                                                       x, y, z, c * u - s * v, s * u + c * v, w, 0.0, 0.0, 0.0,
                                                       psi, r)


def now_ms(t0: float) -> int:
    return int(1e3 * (time.monotonic() - t0)) & 0xFFFFFFFF
