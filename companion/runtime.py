"""The companion process: the NMPC in the loop with a vehicle over MAVLink (thrust out by MAVLink or CAN).

Threads, so that nothing waits on anything it should not:

- the **reader** polls the UDP socket and keeps the latest state sample, the vehicle's heartbeat,
  its ESC failure flags and the COMMAND_ACKs (it never runs the controller);
- the **heartbeat** thread sends HEARTBEAT at 1 Hz whatever the controller is doing;
- the **control** loop (the caller's thread) answers each new state sample: at a tick of the model's T
  (on the vehicle's clock) it runs the NMPC, between ticks it resends the tick's command, so the
  vehicle's override timeout never lapses. In real time the solve runs in a worker and has a deadline;
  if it overruns, the shifted previous plan goes out on time instead.

Lockstep: the companion answers every state sample with exactly one command and sends nothing else
that moves the clock, so a lockstep SITL advances one sample per answer (docs/mavlink.md).

Failsafe: no fresh state within ``state_timeout_s`` (wall clock), a state that is not finite, or a
clock that runs backwards: neutral thrust (the vehicle is buoyant and rises) and a STATUSTEXT;
recovery when good state returns (the warm start and the observer's prediction are dropped).
"""

from __future__ import annotations

import concurrent.futures
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.app.config import CompanionConfig, GcsConfig, load_companion_config  # noqa: F401
from companion.app.ground import (
    FLYING_MODES,
    MODE_AUTO,
    MODE_GUIDED,
    MODE_MANUAL,
    MODE_NAMES,
    MODE_POSHOLD,
    MODE_SURFACE,
    GroundLink,
    position_target_message,
)
from companion.app.vehicle import StateSample, VehicleLink
from companion.core.autopilot import Autopilot
from companion.core.mission import Mission
from companion.core.plan import MissionItem, Origin, PlanError, PlanLimits, check_item, compile_items
from companion.core.qp import available_backends
from companion.core.references import SetpointSpec, StreamSpec, TrajectoryStream
from companion.core.schema import ConfigError
from companion.link import commands, mavlink
from companion.link.mavlink import Endpoint, mav
from companion.link.missions import item_from_json, item_to_json
from companion.link.output import Output, make_output
from companion.link.telemetry import phase_event_text, tick_record
from companion.persist import atomic_write_json, load_json
from companion.tuning import Tunables, apply, make_table

MANUAL_MODE = 19


@dataclass
class Counters:
    samples: int = 0
    bad_states: int = 0
    backwards: int = 0
    ticks: int = 0
    refreshes: int = 0
    fallbacks: int = 0
    overruns: int = 0
    failsafe_events: int = 0
    mode_switches: int = 0
    ignored: int = 0
    vehicle_restarts: int = 0
    late_samples: int = 0
    implausible_times: int = 0
    solver_failures: int = 0
    safe_mode_events: int = 0

#: The input-delay hint (measured round trip + solve against NMPC_DELAY) at most this often [s].
DELAY_HINT_PERIOD_S = 60.0
#: Consecutive ticks without a usable solve before the QP backend is swapped, then before safe mode.
SOLVER_SWAP_AFTER = 3
SOLVER_SAFE_AFTER = 6
#: In safe mode, a solve is tried again every this many ticks (a success ends it).
SAFE_RETRY_TICKS = 5


class Companion:
    """The process's core: owns the endpoints, the threads, the autopilot and the output.

    Args:
        cfg: companion settings.
        autopilot: the transport-independent controller (its mission is the one ``--start`` flies).
        full_scale: the vehicle's full-scale force per axis (config/vehicle.toml [command]).
        log: called with each tick's record (dict), or None.
        progress: called with (t, phase name) now and then, or None.
        tlog_path: record both links, both directions, to this .tlog.
        missions: the config's missions by name (selectable for AUTO with MIS_FILE).
        mission_file: the MIS_FILE default (0: the uploaded mission).
    """

    def __init__(self, cfg: CompanionConfig, autopilot: Autopilot, full_scale: np.ndarray,
                 log=None, progress=None, tlog_path=None, missions: dict[str, Mission] | None = None,
                 mission_file: int = 0) -> None:
        self.cfg = cfg
        self.ap = autopilot
        self.T = autopilot.model.T
        per_tick = self.T * cfg.state_rate_hz
        if abs(per_tick - round(per_tick)) > 1e-9 or round(per_tick) < 1:
            raise ConfigError("companion.toml", "mavlink.state_rate_hz",
                              f"T = {self.T} s must be a whole number of samples at {cfg.state_rate_hz} Hz")
        self.tlog = mavlink.TlogWriter(tlog_path) if tlog_path is not None else None
        self.ep = Endpoint(cfg.bind, [cfg.vehicle_address], cfg.system_id, cfg.component_id, learn_peers=False)
        self.ep.tlog = self.tlog
        # MAVLink 2 signing (docs/reliability.md): the GCS link when a key is configured, the vehicle
        # link too with sign_vehicle_link. The key stays in memory, never in the state dir.
        self.signing_key = mavlink.resolve_signing_key(cfg.signing_key_file, cfg.signing_passphrase_env)
        if self.signing_key is not None and cfg.sign_vehicle_link:
            self.ep.setup_signing(self.signing_key, link_id=1,
                                  allow_unsigned=mavlink.VEHICLE_UNSIGNED_OK.__contains__)
        self._t0 = time.monotonic()
        self.vehicle = (cfg.vehicle_system_id, cfg.vehicle_component_id)
        self.full_scale = full_scale
        self.output: Output = make_output(cfg.transport, self.ep, self.vehicle, full_scale, cfg.can, cfg.dither)
        self.counters = Counters()
        self.log = log
        self.progress = progress
        self.events: list[dict[str, Any]] = []
        self._bound_told = 0  # axes whose disturbance estimate at its bound was announced (bits)
        self._stop = threading.Event()
        self.link = VehicleLink(cfg, self.ep, self.counters, self, self.T, self._stop,
                                relay=lambda rx: self.gcs.relay(rx) if self.gcs is not None else None,
                                on_restart=self._vehicle_restarted, on_disarmed=self._vehicle_disarmed,
                                want_origin=cfg.gcs.enabled)
        self._solve_s = 0.0  # a running mean of the solve time, for the input-delay hint
        self._delay_hint_at = -math.inf
        self.exit_reason: str | None = None  # why a --start run ended without completing
        self._threads: list[threading.Thread] = []
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="nmpc")
        self.completed = False
        self.finished = False
        self.exit_on_complete = False
        self._pending: concurrent.futures.Future | None = None
        self._last_plan: np.ndarray | None = None
        self._plan_age = 0
        self.failsafe: str | None = None
        self.ready = False  # the vehicle found and its streams requested
        self._bad_ticks = 0  # consecutive ticks without a usable solve
        self.safe_mode: str | None = None
        self._backend_swapped = False
        # ----- what the ground station controls ---------------------------------------------------
        self.mode = MODE_MANUAL
        self._has_plan = False  # the autopilot has a mission or hold to fly in the current mode
        self._flying_items = False  # AUTO on the uploaded mission (its items are reported)
        self._in_mission = False  # a mission is being flown (not one of our own holds)
        self.mission_state = 0
        self._requests: deque = deque()  # run by the control loop at its next tick boundary
        self._setpoints: deque = deque()
        self._stream = None  # the active TrajectoryStream in GUIDED, with its phase start
        self._stream_t0 = 0.0
        self._stream_last_t = -math.inf
        self._stream_last_wall = -math.inf
        self._limited: dict[str, float] = {}
        self._item_offset = 0  # a config mission resumed at a phase: its phases count from there
        self.config_missions = dict(sorted((missions or {}).items()))
        self.tunables = Tunables(
            nmpc=autopilot.settings,
            limits=PlanLimits(speed=cfg.mission_speed, accel=cfg.mission_accel, acceptance_m=cfg.acceptance_m,
                              min_depth_m=cfg.min_depth_m, max_depth_m=cfg.max_depth_m,
                              max_range_m=cfg.max_range_m),
            state_timeout_s=cfg.state_timeout_s, deadline_fraction=cfg.deadline_fraction,
            transport=cfg.transport, stream_stale_s=cfg.stream_stale_s, mission_file=mission_file)
        speed_max = 0.8 * float(autopilot.params.speed_limit_array[0])
        self.table = make_table(self.tunables, speed_max, list(self.config_missions))
        self._params_dirty = False
        self._load_params()
        self.table.on_change = self._param_changed
        self.gcs: GroundLink | None = GroundLink(self, cfg.gcs, self.tlog) if cfg.gcs.enabled else None
        self._load_mission()

    # ----- the vehicle, as its link sees it (app/vehicle.py) -------------------------------------------
    @property
    def vehicle_armed(self) -> bool:
        return self.link.vehicle_armed

    @property
    def vehicle_seen(self) -> float | None:
        return self.link.vehicle_seen

    @property
    def vehicle_heartbeat(self) -> float | None:
        return self.link.vehicle_heartbeat

    @property
    def vehicle_mode(self) -> int | None:
        return self.link.vehicle_mode

    @property
    def origin(self) -> Origin | None:
        return self.link.origin

    @origin.setter
    def origin(self, value: Origin | None) -> None:
        self.link.origin = value

    @property
    def round_trip(self):
        return self.link.round_trip

    def position(self) -> np.ndarray | None:
        return self.link.position()

    def vehicle_clock_ns(self) -> int:
        return self.link.vehicle_clock_ns()

    def wait_for_vehicle(self, timeout_s: float) -> bool:
        return self.link.wait_for_vehicle(timeout_s)

    def command(self, command: int, *params: float, retries: int | None = None) -> int | None:
        return self.link.command(command, *params, retries=retries)

    def _vehicle_restarted(self, last: float, t_new: float) -> None:
        """The link saw the vehicle restart (its clock back near zero, disarmed): the controller goes
        idle (MANUAL) and the mission keeps its progress (AUTO, once re-armed, resumes it)."""
        self.statustext(f"vehicle restarted (clock {last:.1f} s -> {t_new:.1f} s): MANUAL; AUTO resumes "
                        f"the mission", mav.MAV_SEVERITY_CRITICAL)
        if self.mode != MODE_MANUAL:
            self._set_mode(MODE_MANUAL, None)
        if self.exit_on_complete and not self.finished:
            self.exit_reason = "the vehicle restarted (disarmed): the --start mission cannot resume"

    def _vehicle_disarmed(self) -> None:
        """The vehicle's heartbeats say it disarmed itself (an ArduSub failsafe, a pilot)."""
        if self.exit_on_complete and not self.finished:
            self.exit_reason = "the vehicle disarmed itself: the mission cannot complete"

    # ----- persistence ---------------------------------------------------------------------------------
    def _state_path(self, name: str) -> Path | None:
        return Path(self.cfg.state_dir) / name if self.cfg.state_dir else None

    def _load_params(self) -> None:
        path = self._state_path("params.json")
        saved = load_json(path) if path is not None else None
        if not isinstance(saved, dict):
            return
        for name, value in saved.items():
            why = self.table.set(str(name), value) if isinstance(value, (int, float)) else f"{name}: not a number"
            if why is not None:
                self._note(f"saved parameter not applied: {why}")
        self.tunables = apply(self.table.values, self.tunables)
        self.ap.reconfigure(self.tunables.nmpc)

    def _param_changed(self, name: str, value: float) -> None:
        self._params_dirty = True
        path = self._state_path("params.json")
        if path is not None:
            atomic_write_json(path, dict(self.table.values))

    def _load_mission(self) -> None:
        path = self._state_path("mission.json")
        saved = load_json(path) if path is not None else None
        if self.gcs is None or not isinstance(saved, dict):
            return
        try:
            items = [item_from_json(it) for it in saved["items"]]
            current = int(saved.get("current", 0))
        except (KeyError, TypeError, ValueError) as exc:
            self._note(f"saved mission not loaded: {exc}")
            return
        self.gcs.missions.set_items(items, current if 0 <= current < len(items) else 0)
        self._note(f"loaded the saved mission: {max(0, len(items) - 1)} items, current {current}")

    def _save_mission(self, items: list[MissionItem], current: int) -> None:
        path = self._state_path("mission.json")
        if path is not None:
            atomic_write_json(path, {"items": [item_to_json(it) for it in items], "current": current})

    def _save_flight(self) -> None:
        """What we were doing (mode, whether flying, the item in progress), for a restart to resume."""
        path = self._state_path("flight.json")
        if path is None or self.exit_on_complete:
            return
        current = self.gcs.missions.current if self.gcs is not None else 0
        flying = self.mode in FLYING_MODES and self._has_plan and self.mission_state != mav.MISSION_STATE_COMPLETE
        try:
            atomic_write_json(path, {"mode": self.mode, "flying": bool(flying), "current": current,
                                     "mission_file": self.tunables.mission_file})
        except (OSError, ValueError) as exc:
            self._note(f"could not save the flight state: {exc}")

    def _resume(self) -> None:
        """After a restart: pick up a mission that was being flown (the vehicle still armed)."""
        path = self._state_path("flight.json")
        saved = load_json(path) if path is not None else None
        if not isinstance(saved, dict) or not saved.get("flying"):
            return
        current = int(saved.get("current", 0)) if isinstance(saved.get("current"), int) else 0
        end = time.monotonic() + 3.0
        while self.vehicle_heartbeat is None and time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.05)  # the vehicle's armed state comes with its heartbeat
        if saved.get("mode") != MODE_AUTO:
            if self.vehicle_armed:
                self._set_mode(MODE_POSHOLD, None)
                self.statustext("restarted while flying: holding position", mav.MAV_SEVERITY_WARNING)
            return
        if self.gcs is not None and current >= 1:
            self.gcs.missions.current = current
        if not self.vehicle_armed:
            self.statustext(f"restarted: mission was at item {current}; arm and AUTO resume it",
                            mav.MAV_SEVERITY_WARNING)
            return
        mission, why = self._auto_mission(max(1, current))
        if mission is None:
            self.statustext(f"restarted: cannot resume the mission: {why}", mav.MAV_SEVERITY_ERROR)
            return
        self._set_mode(MODE_AUTO, mission)
        self.statustext(f"restarted: mission resumed at item {max(1, current)}", mav.MAV_SEVERITY_WARNING)

    # ----- threads ---------------------------------------------------------------------------------
    def start(self) -> None:
        targets = [(self.link.reader, "mavlink-reader"), (self._heartbeat, "heartbeat")]
        if self.gcs is not None:
            targets.append((self._gcs_reader, "gcs-reader"))
        for target, name in targets:
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def stop(self) -> None:
        self._stop.set()

    def _heartbeat(self) -> None:
        while not self._stop.is_set():
            self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                          0, 0, mav.MAV_STATE_ACTIVE))
            if not self.cfg.lockstep:
                try:
                    self.ep.send(self.ep.encoder.timesync_encode(0, self.round_trip.request()))
                    self._delay_hint()
                except Exception as exc:  # noqa: BLE001 - the heartbeat never stops
                    self._note(f"timesync: {exc!r}")
            if self.gcs is not None:
                try:
                    self.gcs.heartbeat()
                    self.send_mission_current()
                except Exception as exc:  # noqa: BLE001 - the heartbeat never stops
                    self._note(f"gcs heartbeat: {exc!r}")
            self._stop.wait(1.0)

    def _gcs_reader(self) -> None:
        assert self.gcs is not None
        while not self._stop.is_set():
            self.gcs.poll_once(0.05)

    # ----- helpers -----------------------------------------------------------------------------------
    def note(self, text: str) -> None:
        self._note(text)

    def _note(self, text: str) -> None:
        print(f"companion: {text}", file=sys.stderr, flush=True)

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self.events.append({"text": text, "severity": severity})
        self._note(text)
        for msg in mavlink.statustext_chunks(self.ep, text, severity):
            self.ep.send(msg)
        if self.gcs is not None:
            self.gcs.statustext(text, severity)

    def statustext_limited(self, text: str, severity: int, period_s: float = 2.0) -> None:
        """A STATUSTEXT at most every ``period_s`` for the same text (a refused stream would flood)."""
        now = time.monotonic()
        if now - self._limited.get(text, -math.inf) >= period_s:
            self._limited[text] = now
            self.statustext(text, severity)

    def _send(self, tau: np.ndarray) -> None:
        lim = self.ap.params.thrust_limit_array
        safe = np.clip(np.where(np.isfinite(tau), tau, 0.0), -lim, lim)  # never an out-of-limit command
        self.output.send(safe)

    # ----- the ground station's requests (called from the GCS threads) ------------------------------------
    def _queue(self, fn) -> None:
        self._requests.append(fn)

    def _hold(self, name: str, target) -> Mission:
        lim = self.tunables.limits
        spec = SetpointSpec(name, tuple(float(v) for v in target), lim.speed, lim.accel, lim.acceptance_m,
                            math.inf, hold_s=math.inf)
        return Mission(name, (spec,))

    def _auto_mission(self, first: int) -> tuple[Mission | None, str]:
        """The mission AUTO flies (MIS_FILE), from item ``first``; or None and why not."""
        choice = self.tunables.mission_file
        self._item_offset = 0
        if choice > 0:
            names = list(self.config_missions)
            if choice > len(names):
                return None, f"MIS_FILE {choice}: no such mission"
            mission = self.config_missions[names[choice - 1]]
            if not 1 <= first <= len(mission.phases):
                return None, f"{mission.name} has phases 1..{len(mission.phases)}, not {first}"
            self._item_offset = first - 1
            if first > 1:  # resume at a phase: no station-keeping first
                mission = replace(mission, phases=mission.phases[first - 1:], hold_s=0.0)
            return mission, ""
        items = self.gcs.missions.items if self.gcs is not None else []
        if len(items) < 2:
            return None, "no mission: upload one (or set MIS_FILE to a config mission)"
        try:
            return compile_items(items, self.ap.params, self.tunables.limits, self.origin, first=first), ""
        except PlanError as exc:
            return None, f"mission cannot be flown: {exc}"

    def request_mode(self, mode: int) -> tuple[int, str]:
        if mode not in MODE_NAMES:
            names = ", ".join(f"{n} {m}" for m, n in MODE_NAMES.items())
            return mav.MAV_RESULT_FAILED, f"No such mode {mode}: {names}"
        mission = None
        if mode == MODE_AUTO:
            first = self.gcs.missions.current if self.gcs is not None and self.gcs.missions.current >= 1 else 1
            mission, why = self._auto_mission(first)
            if mission is None:
                return mav.MAV_RESULT_DENIED, f"AUTO refused: {why}"
        self._set_mode(mode, mission)
        return mav.MAV_RESULT_ACCEPTED, ""

    def _set_mode(self, mode: int, mission: Mission | None) -> None:
        self.mode = mode
        self._queue(lambda sample: self._enter_mode(mode, mission, sample))
        self.statustext(f"mode {MODE_NAMES[mode]}", mav.MAV_SEVERITY_INFO)

    def request_mission_start(self, first: int) -> tuple[int, str]:
        if not self.vehicle_armed:
            return mav.MAV_RESULT_DENIED, "MISSION_START refused: arm first"
        mission, why = self._auto_mission(first)
        if mission is None:
            return mav.MAV_RESULT_DENIED, f"MISSION_START refused: {why}"
        if self.gcs is not None:
            self.gcs.missions.current = first
        self._set_mode(MODE_AUTO, mission)
        return mav.MAV_RESULT_ACCEPTED, ""

    def request_set_current(self, seq: int) -> str | None:
        if self.mode == MODE_AUTO and self._flying_items:
            mission, why = self._auto_mission(seq)
            if mission is None:
                return why
            self._queue(lambda sample: self._enter_mode(MODE_AUTO, mission, sample))
        if self.gcs is not None:
            self._save_mission(self.gcs.missions.items, seq)
        return None

    def gcs_arm(self, arm: bool, force: bool = False) -> int:
        """ARM_DISARM from the ground station (param1 exactly 1 or 0, read by companion.link.commands);
        ``force`` passes ArduPilot's force value on to the vehicle."""
        if arm:
            if self.vehicle_seen is None:
                return mav.MAV_RESULT_TEMPORARILY_REJECTED
            ok = self.link.arm_and_manual(force=force)
            if ok:
                self._queue(lambda sample: self.ap.resume(neutral=True))  # disarmed: nothing acted
            return mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_FAILED
        res = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, commands.FORCE_DISARM if force else 0)
        if res == mav.MAV_RESULT_ACCEPTED:
            self.link.set_armed(False)
            if self.exit_on_complete and not self.finished:
                self.exit_reason = "disarmed by the ground station: the mission cannot complete"
            self._has_plan = self._has_plan and self.mode != MODE_MANUAL
            path = self._state_path("flight.json")
            if path is not None:  # disarmed by the operator: nothing to resume after a restart
                atomic_write_json(path, {"mode": self.mode, "flying": False,
                                         "current": self.gcs.missions.current if self.gcs else 0,
                                         "mission_file": self.tunables.mission_file})
        return mav.MAV_RESULT_FAILED if res is None else res

    def reset_mission_state(self) -> None:
        """DO_SET_MISSION_CURRENT with reset: a completed mission is ready to fly again."""
        if self.mission_state == mav.MISSION_STATE_COMPLETE:
            self.mission_state = mav.MISSION_STATE_NOT_STARTED
        self.send_mission_current()

    def check_item(self, item: MissionItem) -> None:
        check_item(item, self.tunables.limits, self.ap.params, self.origin)

    def check_mission(self, items: list[MissionItem]) -> None:
        compile_items(items, self.ap.params, self.tunables.limits, self.origin)

    def store_mission(self, items: list[MissionItem]) -> None:
        """A new mission was accepted: save it first (raises if it cannot be saved), then stop the old one."""
        self._save_mission(items, 0)
        if self.mode == MODE_AUTO and self._flying_items:
            self._set_mode(MODE_POSHOLD, None)
            self.statustext("new mission: holding position; AUTO starts it", mav.MAV_SEVERITY_NOTICE)

    def on_new_ground_station(self, src: tuple[int, int]) -> None:
        names = list(self.config_missions)
        if names:
            listing = ", ".join(f"{i + 1} {n}" for i, n in enumerate(names))
            self.statustext(f"MIS_FILE: 0 uploaded, {listing}"[:50], mav.MAV_SEVERITY_INFO)

    def queue_setpoint(self, sp) -> None:
        self._setpoints.append(sp)

    def send_mission_current(self) -> None:
        if self.gcs is None:
            return
        ms = self.gcs.missions
        auto = self.mode == MODE_AUTO
        if self.tunables.mission_file == 0 and not ms.items:
            state = mav.MISSION_STATE_NO_MISSION
        else:
            state = self.mission_state or mav.MISSION_STATE_NOT_STARTED
            if state == mav.MISSION_STATE_ACTIVE and not auto:
                state = mav.MISSION_STATE_PAUSED  # started, then left AUTO: AUTO goes on from the current item
        # mission_mode: 1 in mission mode (AUTO), 2 suspended (another mode)
        ms.send_current(state, 1 if auto else 2)

    # ----- applied by the control loop at a tick boundary -----------------------------------------------
    def _apply_requests(self, sample: StateSample) -> None:
        if self._params_dirty:
            self._params_dirty = False
            new = apply(self.table.values, self.tunables)
            if new.nmpc != self.tunables.nmpc:
                self.ap.reconfigure(new.nmpc)
                self._note(f"controller settings changed at t={sample.t:.2f} s")
            if new.transport != self.tunables.transport:
                try:
                    out = make_output(new.transport, self.ep, self.vehicle, self.full_scale, self.cfg.can,
                                      self.cfg.dither)
                except Exception as exc:  # noqa: BLE001 - e.g. no CAN interface: keep the old output
                    self.statustext(f"OUT_TRANSPORT {new.transport} failed: {exc}"[:50], mav.MAV_SEVERITY_ERROR)
                    new = replace(new, transport=self.tunables.transport)
                else:
                    self.output.close()
                    self.output = out
                    self.statustext(f"thrust output now {new.transport}", mav.MAV_SEVERITY_NOTICE)
            self.tunables = new
        while self._requests:
            self._requests.popleft()(sample)
        if self.mode == MODE_GUIDED:
            self._guided(sample)

    def _enter_mode(self, mode: int, mission: Mission | None, sample: StateSample) -> None:
        x = sample.x
        self._stream = None
        self._flying_items = False
        self._in_mission = False
        if mode == MODE_MANUAL:
            self._has_plan = False
            self._save_flight()
            return
        if mode == MODE_AUTO and mission is not None:
            self.ap.set_mission(mission)
            self._flying_items = self.tunables.mission_file == 0
            self._in_mission = True
            self.mission_state = mav.MISSION_STATE_ACTIVE
            self.statustext(f"mission {mission.name} started", mav.MAV_SEVERITY_NOTICE)
        elif mode == MODE_SURFACE:
            self.ap.set_mission(self._hold("surface", (x[0], x[1], self.tunables.limits.min_depth_m)))
        else:
            self.ap.set_mission(self._hold("poshold" if mode == MODE_POSHOLD else "guided", x[:3]))
        self._has_plan = True
        self._save_flight()
        self.send_mission_current()

    def _guided(self, sample: StateSample) -> None:
        """Take the queued setpoints (GUIDED): a position, or a position+velocity stream."""
        now_v = sample.t
        while self._setpoints:
            sp = self._setpoints.popleft()
            t_sp = sample.t - max(0.0, sample.rx_time - sp.rx_time) * self.link.rate  # on the vehicle clock
            if sp.v is None:
                self._stream = None
                self.ap.set_mission(self._hold("guided", sp.p))
                self._has_plan = True
                continue
            if self._stream is None:
                self._stream = TrajectoryStream()
                self._stream_t0 = now_v
                self.ap.set_mission(Mission("guided-stream", (StreamSpec("stream", self._stream),)))
                self._has_plan = True
                self.statustext("GUIDED: tracking the setpoint stream", mav.MAV_SEVERITY_INFO)
            if self._stream.push(t_sp - self._stream_t0, sp.p, sp.v, sp.a):
                self._stream_last_t = t_sp
                self._stream_last_wall = sp.rx_time
        # Stale on the stream's own clock (when its setpoints arrive), not the vehicle's: a SITL in
        # lockstep runs many times faster than a ground station streaming in real time.
        if self._stream is not None and sample.rx_time - self._stream_last_wall > self.tunables.stream_stale_s:
            last = self._stream.states(np.array([self._stream_last_t - self._stream_t0]), float(sample.x[3]))[0]
            self._stream = None
            self.ap.set_mission(self._hold("guided", last[:3]))
            self.statustext("setpoint stream stale: holding the last point", mav.MAV_SEVERITY_WARNING)

    def _mission_done(self, sample: StateSample, out) -> None:
        failed = self.ap.runner.failed
        self.mission_state = mav.MISSION_STATE_COMPLETE
        self._flying_items = False
        self._in_mission = False
        if self.gcs is not None:  # AUTO again flies it from the start
            self.gcs.missions.current = 0
            self._save_mission(self.gcs.missions.items, 0)
        self.statustext("mission failed: holding position" if failed else "mission complete: holding position",
                        mav.MAV_SEVERITY_WARNING if failed else mav.MAV_SEVERITY_NOTICE)
        self.ap.set_mission(self._hold("hold", sample.x[:3]))
        self._save_flight()
        self.send_mission_current()

    # ----- the control loop ------------------------------------------------------------------------------
    def run(self, start: bool = True, vehicle_timeout_s: float = 10.0, max_wall_s: float | None = None) -> bool:
        """Connect and fly; returns whether the mission completed.

        ``start``: arm, set MANUAL on the vehicle and fly the autopilot's mission now, ending when it
        ends (``companion run --start``). Otherwise wait in MANUAL for the ground station.
        """
        self.start()
        try:
            if not self.wait_for_vehicle(vehicle_timeout_s):
                host, port = self.cfg.vehicle_address
                self.exit_reason = (f"no message from the vehicle at {host}:{port} within {vehicle_timeout_s:g} s "
                                    f"(is it running? is --vehicle right?)")
                self._note(self.exit_reason)
                return False
            self.link.request_streams()
            self.ready = True
            if not start:
                self._resume()
            if start:
                if not self.link.arm_and_manual():
                    self.exit_reason = "the vehicle did not arm (or take MANUAL)"
                    return False
                self.exit_on_complete = True
                self.mode = MODE_AUTO
                self._has_plan = True
                self._in_mission = True
                self.mission_state = mav.MISSION_STATE_ACTIVE
                self.statustext(f"mission {self.ap.runner.mission.name} started", mav.MAV_SEVERITY_NOTICE)
            self._fly(max_wall_s)
        finally:
            self._shutdown()
        return self.completed

    def _active(self) -> bool:
        return self.vehicle_armed and self.mode in FLYING_MODES and self._has_plan

    def _fly(self, max_wall_s: float | None) -> None:
        T = self.T
        wall_end = None if max_wall_s is None else time.monotonic() + max_wall_s
        t_start: float | None = None
        next_tick = 0.0
        last_tick_t: float | None = None
        command = np.zeros(4)
        last_good = time.monotonic()
        last_sent = 0.0
        failed_now: frozenset[int] = frozenset()
        was_active = False
        idle_pace: tuple[float, float] | None = None  # (vehicle t, wall) when idling began (lockstep)
        prev_sample_t: float | None = None
        while not self._stop.is_set():
            if wall_end is not None and time.monotonic() > wall_end:
                self._note("wall-clock limit reached")
                break
            if self.exit_reason is not None:  # a --start mission that can no longer complete
                self.statustext(f"ending: {self.exit_reason}", mav.MAV_SEVERITY_CRITICAL)
                break
            # In lockstep the vehicle's clock waits for us, so a slow machine is not a dead link.
            timeout = self.tunables.state_timeout_s
            stale_s = timeout if not self.cfg.lockstep else max(10.0, timeout)
            self.link.wait(min(0.1, self.cfg.refresh_s))
            now = time.monotonic()
            sample, bad = self.link.take()
            if sample is None:
                if bad is None and self.failsafe is None and now - last_good > stale_s:
                    bad = f"no state for {stale_s:g} s"
                if bad is not None and self.failsafe is None:
                    self.failsafe = bad
                    self.counters.failsafe_events += 1
                    self.statustext(f"failsafe: {bad}: neutral thrust", mav.MAV_SEVERITY_CRITICAL)
                if self.failsafe is not None:
                    command = np.zeros(4)
                    if bad is not None or now - last_sent >= self.cfg.refresh_s:
                        self._send(command)  # a bad sample is answered too (lockstep waits for it)
                        last_sent = now
                elif not self.cfg.lockstep and now - last_sent >= self.cfg.refresh_s:
                    self._send(command)  # keep the override alive between samples
                    last_sent = now
                continue
            last_good = now
            if self.cfg.lockstep and self.failsafe is None and prev_sample_t is not None \
                    and sample.t - prev_sample_t > self.tunables.state_timeout_s:
                # In lockstep the wall clock says nothing; a gap on the vehicle's clock is the outage.
                self.failsafe = f"no state for {sample.t - prev_sample_t:.1f} s of vehicle time"
                self.counters.failsafe_events += 1
                self.statustext(f"failsafe: {self.failsafe}", mav.MAV_SEVERITY_CRITICAL)
            prev_sample_t = sample.t
            if self.link.clock_reset.is_set():  # the vehicle restarted: its clock starts again
                self.link.clock_reset.clear()
                t_start = last_tick_t = None
                self._pending = None
                self.ap.resume(neutral=True)
            if self.failsafe is not None:
                self.statustext(f"failsafe cleared ({self.failsafe}): control resumed", mav.MAV_SEVERITY_NOTICE)
                self.failsafe = None
                self.ap.resume(neutral=True)
            if t_start is None:
                t_start, next_tick = sample.t, sample.t
            if sample.t >= next_tick - 1e-6:
                self._apply_requests(sample)
                active = self._active()
                if not active:
                    if was_active:
                        self.ap.resume(neutral=True)
                    was_active = False
                    command = np.zeros(4)
                    if self.cfg.lockstep:  # idle time runs at real time, not as fast as we can answer
                        if idle_pace is None:
                            idle_pace = (sample.t, now)
                        ahead = (sample.t - idle_pace[0]) - (now - idle_pace[1])
                        if ahead > 0:
                            self._stop.wait(min(ahead, 1.0))
                    last_tick_t = sample.t
                    next_tick = t_start + (math.floor((sample.t - t_start) / T + 1e-6) + 1) * T
                    self._send(command)
                    last_sent = time.monotonic()
                    continue
                idle_pace = None
                if not was_active:
                    self.ap.resume(neutral=True)
                    was_active = True
                reported = self.link.failed_reported
                if reported != failed_now and self._pending is None:
                    self.ap.set_failed_axes(set(reported))
                    failed_now = reported
                    self.counters.mode_switches += 1
                    names = ", ".join("XYZN"[a] for a in sorted(reported)) or "none"
                    mode = "underactuated NMPC" if reported else "fully actuated NMPC"
                    self.statustext(f"thrusters failed: {names}: {mode}", mav.MAV_SEVERITY_WARNING)
                if self._pending is not None and not self._pending.done():
                    command = self._fallback()  # the last solve is still running
                    self.counters.overruns += 1
                    self._solver_health(False)
                elif self.safe_mode is not None and self.counters.ticks % SAFE_RETRY_TICKS:
                    self.counters.ticks += 1
                    command = np.zeros(4)  # safe mode: neutral; a solve is tried every few ticks
                    self.ap.record_command(sample.t, command)
                else:
                    if self._pending is not None:  # it finished late: its prediction is stale
                        self._pending = None
                        self.ap.resume()
                    elif last_tick_t is not None and sample.t - last_tick_t > 1.5 * T:
                        self.ap.resume()  # samples were lost: no stale prediction
                    command, out = self._tick(sample)
                    if self.safe_mode is not None:
                        command = np.zeros(4)
                        self.ap.record_command(sample.t, command)
                    if out is not None and out.finished:
                        self.completed = not self.ap.runner.failed
                        if self.exit_on_complete:
                            self.finished = True
                            self._send(np.zeros(4))
                            break
                        self._mission_done(sample, out)
                        command = np.zeros(4)
                last_tick_t = sample.t
                next_tick = t_start + (math.floor((sample.t - t_start) / T + 1e-6) + 1) * T
            else:
                self.counters.refreshes += 1
            self._send(command)
            last_sent = time.monotonic()

    def _telemetry(self, sample: StateSample, out) -> None:
        """STATUSTEXT on phase changes, MISSION_ITEM_REACHED, NAMED_VALUE_FLOAT err_3d [m], solve_ms,
        sqp_it, POSITION_TARGET_LOCAL_NED and the tick record, every tick."""
        gcs = self.gcs
        new_bound = out.at_bound & ~self._bound_told
        if new_bound:  # once per axis and run; the ticks at the bound are counted in the summary
            self._bound_told |= new_bound
            axes = [name for i, name in enumerate("XYZN") if new_bound & (1 << i)]
            bound = self.ap.observer.bound
            self.statustext("disturbance estimate at its bound on " + ", ".join(
                f"{a} ({bound['XYZN'.index(a)]:.1f})" for a in axes) + ": trim/ballast or [observer] bounds",
                mav.MAV_SEVERITY_WARNING)
        for ev in out.events:
            if ev.kind == "reached":
                if ev.item is not None and self._flying_items and gcs is not None:
                    gcs.missions.item_reached(ev.item)
                    self.statustext(f"reached item {ev.item} at t={ev.t:.1f}s", mav.MAV_SEVERITY_INFO)
                continue
            if not self._in_mission:
                continue  # our own holds (POSHOLD, GUIDED, after a mission) have no phases to report
            self.statustext(*phase_event_text(ev.index, ev.name, ev.kind, ev.t, ev.reason))
            if ev.kind == "completed" and ev.index >= 0 and not self._flying_items and gcs is not None \
                    and self.mode == MODE_AUTO:
                gcs.missions.item_reached(ev.index + 1 + self._item_offset)  # config mission: phases = items
        if gcs is not None and self.mode == MODE_AUTO:
            item = self.ap.runner.current_item if self._flying_items else \
                self.ap.runner.index + 1 + self._item_offset
            if item is not None and item != gcs.missions.current and item >= 0:
                gcs.missions.current = item
                if self._flying_items:
                    self._save_mission(gcs.missions.items, item)
                self._save_flight()
                self.send_mission_current()
        # On the vehicle's clock: to the ground station we and the relayed telemetry are one system.
        t_ms = int(1e3 * sample.t) & 0xFFFFFFFF
        err = float(np.linalg.norm(sample.x[:3] - out.reference[:3]))
        solve_ms = 1e3 * (time.monotonic() - sample.rx_time)
        self._solve_s += 0.1 * (1e-3 * solve_ms - self._solve_s)
        values = {b"solve_ms": solve_ms,
                  b"sqp_it": float(out.result.iterations if out.result is not None else 0)}
        rtt = self.round_trip.median_s
        if rtt is not None:
            values[b"link_rtt"] = rtt
        if np.isfinite(err):
            values[b"err_3d"] = err
        for name, value in values.items():
            msg = self.ep.encoder.named_value_float_encode(t_ms, name, float(value))
            self.ep.send(msg)
            if gcs is not None:
                gcs.send(msg)
        if gcs is not None and np.all(np.isfinite(out.reference)):
            gcs.send(position_target_message(gcs.ep, t_ms, out.reference))
        item = gcs.missions.current if gcs is not None and self.mode == MODE_AUTO else -1
        res = out.result
        phase = out.phase if self._in_mission else -1  # -1: not in a mission phase (a hold)
        record = tick_record(gcs.ep if gcs is not None else self.ep, sample.t, phase, item, self.mode,
                             sample.x, out.reference, self.output.applied(out.tau), out.d_hat, solve_ms,
                             res.iterations if res is not None else 0, res.status if res is not None else "none",
                             out.kind)
        if gcs is not None:
            gcs.send(record)
        elif self.tlog is not None:
            self.tlog.write(self.ep.pack(record))  # no ground station: the record still goes in the log

    def _delay_hint(self) -> None:
        """Say so (once a minute) when the measured delay and NMPC_DELAY disagree by much.

        A command acts about one round trip plus the solve after its sample was taken
        (companion/link/timesync.py); a gap of more than 0.1 T (at least 50 ms) is worth a word.
        """
        rtt = self.round_trip.median_s
        if rtt is None or self.round_trip.count < 5:
            return
        measured = rtt + self._solve_s
        configured = self.ap.settings.input_delay_s
        now = time.monotonic()
        if abs(measured - configured) > max(0.05, 0.1 * self.T) and now >= self._delay_hint_at:
            self._delay_hint_at = now + DELAY_HINT_PERIOD_S  # the figures change: limited by time, not text
            self.statustext(f"link: round trip {rtt:.2f} s + solve {1e3 * self._solve_s:.0f} ms; "
                            f"NMPC_DELAY {configured:.2f} s, {measured:.2f} would match", mav.MAV_SEVERITY_NOTICE)

    def _solver_health(self, ok: bool) -> None:
        """Count ticks without a usable solve: swap the QP backend after a few, then go to safe mode
        (neutral thrust, the vehicle is buoyant); a good solve ends it."""
        if ok:
            if self._bad_ticks or self.safe_mode is not None:
                if self.safe_mode is not None:
                    self.statustext(f"solver recovered ({self.ap.settings.qp_backend}): control resumed",
                                    mav.MAV_SEVERITY_NOTICE)
                self.safe_mode = None
                self._bad_ticks = 0
            return
        self._bad_ticks += 1
        self.counters.solver_failures += 1
        if self._bad_ticks == SOLVER_SWAP_AFTER and not self._backend_swapped:
            current = self.ap.settings.qp_backend
            # The formulation stays: a sparse QP goes to a sparse solver (a dense one on the banded QP
            # of a long horizon would be the slowest choice), a condensed one to the dense solvers first.
            order = (("piqp", "clarabel", "osqp") if self.ap.settings.formulation == "sparse"
                     else ("daqp", "quadprog", "proxqp", "piqp", "clarabel"))
            installed = available_backends()
            others = [b for b in order if b != current and b in installed]
            if others:
                self._backend_swapped = True
                self.ap.reconfigure(replace(self.ap.settings, qp_backend=others[0]))
                self.statustext(f"QP backend {current} failing: switched to {others[0]}", mav.MAV_SEVERITY_ERROR)
        if self._bad_ticks >= SOLVER_SAFE_AFTER and self.safe_mode is None:
            self.safe_mode = f"{self._bad_ticks} ticks without a usable solve"
            self.counters.safe_mode_events += 1
            self.statustext(f"safe mode: {self.safe_mode}: neutral thrust", mav.MAV_SEVERITY_CRITICAL)

    def _fallback(self) -> np.ndarray:
        """The shifted previous plan: its next input at each tick without a fresh solve."""
        self.counters.fallbacks += 1
        self._plan_age += 1
        if self._last_plan is None:
            return np.zeros(4)
        lim = self.ap.params.thrust_limit_array
        return np.clip(self._last_plan[min(self._plan_age, len(self._last_plan) - 1)], -lim, lim)

    def _tick(self, sample: StateSample):
        """One NMPC tick; returns (command, TickOutput or None when it fell back)."""
        self.counters.ticks += 1
        try:
            if self.cfg.lockstep:
                out = self.ap.tick(sample.t, sample.x)
            else:
                # The budget is in wall time: a SITL running faster than real time shortens it.
                budget = self.tunables.deadline_fraction * self.T / max(1.0, self.link.rate)
                left = max(0.0, budget - (time.monotonic() - sample.rx_time))
                fut = self._worker.submit(self.ap.tick, sample.t, sample.x, 0.8 * left)
                try:
                    out = fut.result(timeout=left)
                except concurrent.futures.TimeoutError:
                    self.counters.overruns += 1
                    self._pending = fut
                    self._solver_health(False)
                    return self._fallback(), None
        except Exception as exc:  # noqa: BLE001 - a failed solve falls back, never stops the loop
            tau = self._fallback()
            self.ap.sent(sample.t, sample.x, tau)
            self._note(f"tick at t={sample.t:.2f} s failed: {exc!r}; shifted previous plan")
            self._solver_health(False)
            return tau, None
        res = out.result
        if res is not None:
            usable = res.iterations == 0 or res.qp_failures < res.iterations and np.all(np.isfinite(res.tau))
            self._solver_health(bool(usable))
            if self.safe_mode is not None:
                return np.zeros(4), out  # still failing: neutral
            self._last_plan, self._plan_age = res.plan, 0
        self._telemetry(sample, out)
        if self.log is not None and not out.finished:
            self.log(sample, out, self.output.applied(out.tau), 1e3 * (time.monotonic() - sample.rx_time))
        if self.progress is not None and self.counters.ticks % max(1, int(50 / self.T)) == 0:
            self.progress(sample.t, out.phase_name)
        return out.tau, out

    def _shutdown(self) -> None:
        try:
            self._send(np.zeros(4))
            if self.vehicle_seen is not None and (self.finished or self._stop.is_set()):
                self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, retries=1)
        finally:
            self._stop.set()
            for th in self._threads:
                th.join(timeout=2.0)
            self._worker.shutdown(wait=False, cancel_futures=True)
            self.output.close()
            self.ep.close()
            if self.gcs is not None:
                self.gcs.close()
            if self.tlog is not None:
                self.tlog.close()
