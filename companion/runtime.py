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
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.app.beside import Beside
from companion.app.config import CompanionConfig, GcsConfig, load_companion_config  # noqa: F401
from companion.app.ground import (
    FLYING_MODES,
    MODE_AUTO,
    MODE_MANUAL,
    MODE_POSHOLD,
    GroundLink,
)
from companion.app.loop import ControlLoop
from companion.app.persistence import Flight, StateStore
from companion.app.requests import Requests
from companion.app.supervisor import (
    Disarmed,
    Restarted,
    Supervisor,
)
from companion.app.telemetry import Telemetry
from companion.app.vehicle import VehicleLink
from companion.core.autopilot import Autopilot
from companion.core.escstate import EscSettings, EscState
from companion.core.mission import Mission
from companion.core.plan import MissionItem, Origin, PlanLimits
from companion.core.schema import ConfigError
from companion.link import mavlink, thrust
from companion.link.mavlink import Endpoint, mav
from companion.link.output import Output, make_output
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

#: Consecutive ticks without a usable solve before the QP backend is swapped, then before safe mode.
SOLVER_SWAP_AFTER = 3
SOLVER_SAFE_AFTER = 6
#: In safe mode, a solve is tried again every this many ticks (a success ends it).
SAFE_RETRY_TICKS = 5


class Companion(Requests, ControlLoop):
    """The process: the composition root that owns the components and the state they share.

    Why one class with two mixins: the control loop (app/loop.py) and the request side
    (app/requests.py) work on one set of controller state (the mode in force, what the autopilot
    flies, the mission's progress), and the rule that makes that safe is *who writes*, not where the
    code lives: the control loop's thread is the one writer of that state (requests are queued and
    applied at its tick boundaries; the ground threads write only ``requested_mode`` and the queues).
    The components with a life of their own are separate objects with contracts: the vehicle link
    (app/vehicle.py), the ground link (app/ground.py, which sees only app/contract.Process), the
    supervisor (app/supervisor.py, pure), persistence (app/persistence.py), telemetry
    (app/telemetry.py).

    Threads: ``mavlink-reader`` (the vehicle link's reader), ``heartbeat`` (1 Hz to both links),
    ``gcs-reader`` (the ground link), ``gcs-cmd`` (the ground link's one-thread pool for commands that
    wait for the vehicle: arming), ``nmpc`` (the solve, with a deadline), ``restreams`` (after a
    vehicle restart) and the caller's, which runs the control loop.

    Args:
        cfg: companion settings.
        autopilot: the transport-independent controller (its mission is the one ``--start`` flies).
        full_scale: the vehicle's command map (``VehicleParams.thrust_map``: its thrust table or linear)
            or its full-scale force per axis (the vehicle file's [command]).
        log: called with each tick's record (dict), or None.
        progress: called with (t, phase name) now and then, or None.
        tlog_path: record both links, both directions, to this .tlog.
        missions: the config's missions by name (selectable for AUTO with MIS_FILE).
        mission_file: the MIS_FILE default (0: the uploaded mission).
        esc_settings: the ESC telemetry's thresholds (config/faults.toml ``[esc]``; None: the defaults).
    """

    def __init__(self, cfg: CompanionConfig, autopilot: Autopilot, full_scale: np.ndarray,
                 log=None, progress=None, tlog_path=None, missions: dict[str, Mission] | None = None,
                 mission_file: int = 0, esc_settings: EscSettings | None = None) -> None:
        self.cfg = cfg
        self.ap = autopilot
        self.T = autopilot.model.T
        per_tick = self.T * cfg.state_rate_hz
        if abs(per_tick - round(per_tick)) > 1e-9 or round(per_tick) < 1:
            raise ConfigError("companion.toml", "mavlink.state_rate_hz",
                              f"T = {self.T} s must be a whole number of samples at {cfg.state_rate_hz} Hz")
        self.tlog = mavlink.TlogWriter(tlog_path) if tlog_path is not None else None
        if cfg.profile not in ("onboard", "autopilot"):
            raise ConfigError("companion.toml", "mavlink.profile",
                              f"{cfg.profile!r}: the process runs as onboard or autopilot "
                              f"(companion.app.profile.resolve decides auto)")
        #: Beside an autopilot (docs/ardusub.md): one link to the router, as the vehicle's system id and
        #: our component; thrust goes out as the autopilot's GCS id (read at connection).
        self.onboard = cfg.profile == "onboard"
        ident = (cfg.vehicle_system_id if self.onboard else cfg.system_id, cfg.component_id)
        self.ep = Endpoint(cfg.bind, [cfg.vehicle_address], *ident, learn_peers=False)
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
        self.thrust_ep = self.ep.alias(255, cfg.component_id) if self.onboard else self.ep
        self.output: Output = make_output(cfg.transport, self.thrust_ep, self.vehicle, full_scale, cfg.can, cfg.dither)
        self._released = True  # beside an autopilot: the override channels are the pilot's (nothing sent)
        self._we_armed = False  # the companion armed the vehicle (it disarms it when the run ends)
        self.counters = Counters()
        self.log = log
        self.progress = progress
        self.events: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self.gcs: GroundLink | None = None
        self.beside: Beside | None = None
        self.link = VehicleLink(cfg, self.ep, self.counters, self, self.T, self._stop,
                                relay=None if self.onboard else
                                (lambda rx: self.gcs.relay(rx) if self.gcs is not None else None),
                                on_restart=self._vehicle_restarted, on_disarmed=self._vehicle_disarmed,
                                want_origin=cfg.gcs.enabled,
                                others=(lambda rx: self.gcs.on_message(rx) if self.gcs is not None else None)
                                if self.onboard else None,
                                observer=(lambda rx: self.beside.on_vehicle_message(rx) if self.beside else None)
                                if self.onboard else None,
                                after_poll=(lambda: self.gcs.service() if self.gcs is not None else None)
                                if self.onboard else None)
        #: The motors' health from ESC telemetry (core/escstate.py): ESC_TELEMETRY_* on the vehicle link,
        #: esc.Status on a CAN output; the control loop feeds it and acts on its decisions.
        self.esc = EscState(autopilot.params.motor_table, esc_settings)
        self.link.esc_indices = self.esc.table.esc
        self._esc_eta = np.ones(4)  # the efficiency the telemetry last told the autopilot
        self._hook_esc_telemetry()
        self.exit_reason: str | None = None  # why a --start run ended without completing
        self._threads: list[threading.Thread] = []
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="nmpc")
        self.completed = False
        self.finished = False
        self.exit_on_complete = False
        self._pending: concurrent.futures.Future | None = None  # an overrunning solve, still running
        self._pending_sent: tuple[float, np.ndarray] = (0.0, np.zeros(4))  # (its sample's t, what was sent)
        self._to_report = None  # (sample, TickOutput) of the tick whose telemetry goes out after its command
        self._last_plan: np.ndarray | None = None
        self._plan_age = 0
        self.supervisor = Supervisor(SOLVER_SWAP_AFTER, SOLVER_SAFE_AFTER, SAFE_RETRY_TICKS, beside=self.onboard)
        self._events: deque = deque()  # for the supervisor, posted by other threads (see _post)
        self.ready = False  # the vehicle found and its streams requested
        # ----- what the ground station controls ---------------------------------------------------
        self.mode = MODE_MANUAL  # the mode in force: written by the control loop alone (_enter_mode)
        self.requested_mode = MODE_MANUAL  # the mode last asked for (any thread; the loop enters it)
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
            transport=cfg.transport, stream_stale_s=cfg.stream_stale_s, mission_file=mission_file,
            fault_detect=autopilot.detector_mode)
        speed_max = 0.8 * float(autopilot.params.speed_limit_array[0])
        self.store = StateStore(cfg.state_dir)
        self.table = make_table(self.tunables, speed_max, list(self.config_missions))
        self._params_dirty = False
        self._load_params()
        self.table.on_change = self._param_changed
        self.gcs = (GroundLink(self, cfg.gcs, cfg.vehicle_system_id, self.tlog, ep=self.ep if self.onboard else None)
                    if cfg.gcs.enabled else None)
        if self.onboard:
            self.beside = Beside(self, self.link, self.thrust_ep, self.vehicle)
        self.telemetry = Telemetry(self.ep, self.gcs, self.tlog, self.link.round_trip, self, self.T)
        self._load_mission()

    # ----- what the ground link sees (app/ground.Process) ----------------------------------------------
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
        """The link saw the vehicle restart (the reader's thread): told to the supervisor, whose
        actions (MANUAL; the end of a --start run) the control loop carries out."""
        self._post(Restarted(last, t_new))

    def _vehicle_disarmed(self) -> None:
        """The vehicle's heartbeats say it disarmed itself (an ArduSub failsafe, a pilot)."""
        if self.beside is not None:
            said = self.beside.last_texts(time.monotonic() - 8.0)
            if said:  # why, in ArduSub's words ("Lost manual control", "Disarming motors")
                self.statustext(("ArduSub said: " + "; ".join(said))[:150], mav.MAV_SEVERITY_WARNING)
        self._post(Disarmed("itself"))

    # ----- persistence (app/persistence.py) -------------------------------------------------------------
    def _load_params(self) -> None:
        before = dict(self.table.values)
        for name, value in self.store.load_params().items():
            why = self.table.set(str(name), value) if isinstance(value, (int, float)) else f"{name}: not a number"
            if why is not None:
                self._note(f"saved parameter not applied: {why}")
        changed = [f"{k}={v:g}" for k, v in self.table.values.items() if before.get(k) != v]
        if changed:  # a run started again from the same state dir inherits them: say so, once
            self._note(f"{len(changed)} parameters differ from the files, taken up from "
                       f"{self.store.dir / 'params.json'} (another --state-dir starts from the files): "
                       f"{', '.join(changed)}")
        self.tunables = apply(self.table.values, self.tunables)
        self.ap.reconfigure(self.tunables.nmpc)

    def _param_changed(self, name: str, value: float) -> None:
        self._params_dirty = True
        self.store.save_params(self.table.values)

    def _load_mission(self) -> None:
        if self.gcs is None:
            return
        try:
            saved = self.store.load_mission()
        except ValueError as exc:
            self._note(str(exc))
            return
        if saved is not None:
            items, current = saved
            self.gcs.missions.set_items(items, current)
            self._note(f"loaded the saved mission: {max(0, len(items) - 1)} items, current {current}")

    def _save_mission(self, items: list[MissionItem], current: int) -> None:
        self.store.save_mission(items, current)

    def _save_flight(self, flying: bool | None = None) -> None:
        """What we were doing (mode, whether flying, the item in progress), for a restart to resume."""
        if self.exit_on_complete:
            return
        current = self.gcs.missions.current if self.gcs is not None else 0
        if flying is None:
            flying = self.mode in FLYING_MODES and self._has_plan and self.mission_state != mav.MISSION_STATE_COMPLETE
        try:
            self.store.save_flight(Flight(self.mode, bool(flying), current, self.tunables.mission_file))
        except (OSError, ValueError) as exc:
            self._note(f"could not save the flight state: {exc}")

    def _resume(self) -> None:
        """After a restart: pick up a mission that was being flown (the vehicle still armed)."""
        saved = self.store.load_flight()
        if saved is None:
            return
        current = saved.current
        end = time.monotonic() + 3.0
        while self.vehicle_heartbeat is None and time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.05)  # the vehicle's armed state comes with its heartbeat
        if saved.mode != MODE_AUTO:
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
        mission, why, offset = self._auto_mission(max(1, current))
        if mission is None:
            self.statustext(f"restarted: cannot resume the mission: {why}", mav.MAV_SEVERITY_ERROR)
            return
        self._set_mode(MODE_AUTO, mission, offset)
        self.statustext(f"restarted: mission resumed at item {max(1, current)}", mav.MAV_SEVERITY_WARNING)

    # ----- threads ---------------------------------------------------------------------------------
    def start(self) -> None:
        targets = [(self.link.reader, "mavlink-reader"), (self._heartbeat, "heartbeat")]
        if self.gcs is not None and not self.gcs.shared:
            targets.append((self._gcs_reader, "gcs-reader"))
        for target, name in targets:
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def stop(self) -> None:
        self._stop.set()

    def _heartbeat(self) -> None:
        while not self._stop.is_set():
            if self.onboard:  # our one heartbeat on the router: the onboard computer's, with our mode in it
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                status = mav.MAV_STATE_BOOT if not self.ready else (
                    mav.MAV_STATE_CRITICAL if self.failsafe is not None else
                    mav.MAV_STATE_ACTIVE if self.mode in FLYING_MODES and self._has_plan else mav.MAV_STATE_STANDBY)
                hb = self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                      base, self.mode, status)
            else:
                hb = self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mav.MAV_STATE_ACTIVE)
            self.ep.send(hb)
            if not self.cfg.lockstep:
                try:
                    self.ep.send(self.ep.encoder.timesync_encode(0, self.round_trip.request()))
                    self.telemetry.delay_hint(self.ap.settings.input_delay_s)
                except Exception as exc:  # noqa: BLE001 - the heartbeat never stops
                    self._note(f"timesync: {exc!r}")
            if self.gcs is not None and not self.gcs.shared:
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
        if self.gcs is not None and not self.gcs.shared:
            self.gcs.statustext(text, severity)

    def statustext_limited(self, text: str, severity: int, period_s: float = 2.0) -> None:
        """A STATUSTEXT at most every ``period_s`` for the same text (a refused stream would flood)."""
        now = time.monotonic()
        if now - self._limited.get(text, -math.inf) >= period_s:
            self._limited[text] = now
            self.statustext(text, severity)

    def _esc_command(self, tau: np.ndarray) -> None:
        """What the motors were just told (the normalised axis demand), for the ESC telemetry's test (the
        control loop's, after each command it sends; clipped as :meth:`_send` clips it)."""
        lim = self.ap.params.thrust_limit_array
        safe = np.clip(np.where(np.isfinite(tau), tau, 0.0), -lim, lim)
        self.esc.command(self.link.vehicle_time_now(), thrust.normalise(safe, thrust.scale_of(self.full_scale)))

    def _esc_decide(self, t: float) -> bool:
        """The ESC telemetry since the last tick into core/escstate.py, its decisions said (STATUSTEXT,
        log line, the run's events); True when the autopilot's faults changed (set_efficiency)."""
        for t_r, esc, rpm, count in self.link.take_esc_reports():
            self.esc.report(t_r, esc, rpm, count)
        for dec in self.esc.update(t):
            self.statustext(dec.text, mav.MAV_SEVERITY_WARNING)
            self._note(f"ESC telemetry: ESC {dec.esc} {dec.state} ({dec.why}) at t={dec.t:.2f} s, "
                       f"axis eta {', '.join(f'{e:.2f}' for e in dec.eta)}")
        # A partly lost axis: the model is told the share left (u = eta tau); a failed one (eta 0) goes
        # the failed-axis way (the loop's set_failed_axes), so it is told 1 here.
        eta = self.esc.eta()
        told = np.where(eta > 0.0, eta, 1.0)
        if np.array_equal(told, self._esc_eta):
            return False
        self._esc_eta = told
        self.ap.set_efficiency(told)
        return True

    def _hook_esc_telemetry(self) -> None:
        """A CAN output's esc.Status (its node hears the vehicle's ESCs) into the ESC telemetry."""
        can_out = getattr(self.output, "out", None)
        if can_out is not None and hasattr(can_out, "on_esc_status"):
            can_out.on_esc_status = self.link.esc_report

    def _send(self, tau: np.ndarray) -> None:
        lim = self.ap.params.thrust_limit_array
        safe = np.clip(np.where(np.isfinite(tau), tau, 0.0), -lim, lim)  # never an out-of-limit command
        self._released = False
        self.output.send(safe)

    def _idle(self) -> None:
        """Nothing to fly: neutral thrust where the companion is the autopilot; beside one, the sticks
        are the pilot's (the override channels released once, then nothing sent)."""
        if self.onboard:
            self._release()
        else:
            self._send(np.zeros(4))

    def _release(self) -> None:
        if not self._released:
            self._released = True
            self.output.release()  # neutral, then the channels released (output.release_overrides)
