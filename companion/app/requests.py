"""The ground station's requests, and how the control loop applies them (a part of the Companion).

A request (a mode, a mission start, a new mission, a setpoint, an arming) arrives on the ground link's
threads through :meth:`Requests.post`. It is checked there against the state as it is (the supervisor's
rules for modes; the plan's for missions) and answered at once; what it changes is queued
(:meth:`Requests._queue`) and applied by the control loop at its next tick boundary
(:meth:`Requests._apply_requests`): the mode in force, what the autopilot flies, the mission's current
item, the parameters. So the control loop is the one writer of controller state, and a tick sees the
state before a request or after it, never half (tests/test_single_writer.py). What the ground threads
write is only ``requested_mode`` and the queues.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.app.config import CompanionConfig, GcsConfig, load_companion_config  # noqa: F401
from companion.app.contract import (
    Arm,
    ChangeMode,
    GroundStationSeen,
    NewMission,
    PilotInput,
    Reply,
    ResetMission,
    SendMissionCurrent,
    SetCurrent,
    StartMission,
    Status,
    TakeSetpoint,
)
from companion.app.ground import (
    MODE_AUTO,
    MODE_GUIDED,
    MODE_MANUAL,
    MODE_NAMES,
    MODE_POSHOLD,
    MODE_SURFACE,
)
from companion.app.supervisor import (
    Disarmed,
    Stopped,
    Supervisor,
)
from companion.app.vehicle import StateSample
from companion.core.mission import Mission
from companion.core.plan import MissionItem, PlanError, check_item, compile_items
from companion.core.references import SetpointSpec, StreamSpec, TrajectoryStream
from companion.link import commands
from companion.link.mavlink import mav
from companion.link.output import make_output
from companion.link.telemetry import phase_event_text
from companion.tuning import apply


class Requests:
    """The request side of :class:`companion.runtime.Companion` (a mixin: the state is the Companion's,
    documented there); ``post``/``snapshot`` are the ground link's contract (app/contract.Process)."""

    def snapshot(self) -> Status:
        """A frozen status for the ground link's threads."""
        return Status(mode=self.mode, requested_mode=self.requested_mode, armed=self.vehicle_armed,
                      ready=self.ready, failsafe=self.failsafe, origin=self.origin, position=self.position(),
                      limits=self.tunables.limits, speed_limits=self.ap.params.speed_limit_array.copy(),
                      vehicle_clock_ns=self.vehicle_clock_ns())

    def post(self, request) -> Reply:
        """A ground station's request (its threads): checked now, applied by the control loop."""
        if isinstance(request, ChangeMode):
            return Reply(*self.request_mode(request.mode))
        if isinstance(request, StartMission):
            return Reply(*self.request_mission_start(request.first))
        if isinstance(request, SetCurrent):
            why = self.request_set_current(request.seq)
            return Reply(mav.MAV_RESULT_DENIED if why else mav.MAV_RESULT_ACCEPTED, why or "")
        if isinstance(request, ResetMission):
            self.reset_mission_state()
            return Reply()
        if isinstance(request, Arm):
            return Reply(self.gcs_arm(request.arm, request.force))
        if isinstance(request, NewMission):
            self.store_mission(list(request.items))
            return Reply()
        if isinstance(request, TakeSetpoint):
            self._setpoints.append(request.setpoint)
            return Reply()
        if isinstance(request, GroundStationSeen):
            self.on_new_ground_station(request.src)
            return Reply()
        if isinstance(request, SendMissionCurrent):
            self.send_mission_current()
            return Reply()
        if isinstance(request, PilotInput):
            self._post(request)  # the supervisor's event (contract.PilotInput is supervisor.PilotInput)
            return Reply()
        raise TypeError(f"not a request: {request!r}")

    def _queue(self, fn) -> None:
        self._requests.append(fn)

    def _hold(self, name: str, target) -> Mission:
        lim = self.tunables.limits
        spec = SetpointSpec(name, tuple(float(v) for v in target), lim.speed, lim.accel, lim.acceptance_m,
                            math.inf, hold_s=math.inf)
        return Mission(name, (spec,))

    def _auto_mission(self, first: int) -> tuple[Mission | None, str, int]:
        """The mission AUTO flies (MIS_FILE), from item ``first``; or None and why not; and the offset
        of its items (a config mission resumed at a phase counts its phases from there). Reads only:
        the parameters as the ground station set them last (a MIS_SPEED or MIS_FILE set just before
        AUTO counts, though the loop takes them up only at its next tick)."""
        asked = self._tunables_asked()
        choice = asked.mission_file
        if choice > 0:
            names = list(self.config_missions)
            if choice > len(names):
                return None, f"MIS_FILE {choice}: no such mission", 0
            mission = self.config_missions[names[choice - 1]]
            if not 1 <= first <= len(mission.phases):
                return None, f"{mission.name} has phases 1..{len(mission.phases)}, not {first}", 0
            if first > 1:  # resume at a phase: no station-keeping first
                mission = replace(mission, phases=mission.phases[first - 1:], hold_s=0.0)
            return mission, "", first - 1
        items = self.gcs.missions.items if self.gcs is not None else []
        if len(items) < 2:
            return None, "no mission: upload one (or set MIS_FILE to a config mission)", 0
        try:
            return compile_items(items, self.ap.params, asked.limits, self.origin, first=first), "", 0
        except PlanError as exc:
            return None, f"mission cannot be flown: {exc}", 0

    def _tunables_asked(self):
        """The settings with the parameter table's values (what the ground station set last; the loop
        applies them at its next tick), or those in force when the table's set is inconsistent."""
        try:
            return apply(self.table.values, self.tunables)
        except ValueError:
            return self.tunables

    def _engage_refusal(self, mode: int) -> str | None:
        """Beside an autopilot: why a flying mode may not be entered now (ArduSub armed in MANUAL, its
        rules letting our thrust through); the autopilot's mission fetched again for AUTO if it changed.
        Called from the ground link's command worker, never its reader (the download waits for it)."""
        beside = self.beside
        if beside is None or mode == MODE_MANUAL:
            return None
        why = beside.engage_refusal()
        # ArduSub sends no mission id (MISSION_CURRENT's is 0): the mission is read again at each engage
        if why is None and mode == MODE_AUTO and self._tunables_asked().mission_file == 0:
            fetch_why = beside.fetch_mission()
            if fetch_why is not None:
                why = f"the autopilot's mission could not be read: {fetch_why}"
        return why

    def request_mode(self, mode: int) -> tuple[int, str]:
        """A ground station's mode (its thread): checked by the supervisor's rules, applied by the loop."""
        if mode in MODE_NAMES:
            why = self._engage_refusal(mode)
            if why is not None:
                return mav.MAV_RESULT_DENIED, f"{MODE_NAMES[mode]} refused: {why}"
        mission, auto_why, offset = None, None, 0
        if mode == MODE_AUTO:
            first = self.gcs.missions.current if self.gcs is not None and self.gcs.missions.current >= 1 else 1
            mission, why, offset = self._auto_mission(first)
            auto_why = why if mission is None else None
        result, why = Supervisor.mode_request(mode, MODE_NAMES, auto_why)
        if result == mav.MAV_RESULT_ACCEPTED:
            if self.beside is not None and mode == MODE_MANUAL:
                self._post(Stopped("the ground station"))  # released on the loop's next turn, not its next tick
            self._set_mode(mode, mission, offset)
        return result, why

    def _set_mode(self, mode: int, mission: Mission | None, offset: int = 0, current: int | None = None) -> None:
        """Ask for ``mode`` (any thread): the control loop enters it at its next turn (the one writer of
        ``mode`` and of what the autopilot flies); ``requested_mode`` is what was asked last."""
        self.requested_mode = mode
        self._queue(lambda sample: self._enter_mode(mode, mission, sample, offset, current))
        self.statustext(f"mode {MODE_NAMES[mode]}", mav.MAV_SEVERITY_INFO)

    def request_mission_start(self, first: int) -> tuple[int, str]:
        why = self._engage_refusal(MODE_AUTO)
        if why is not None:
            return mav.MAV_RESULT_DENIED, f"MISSION_START refused: {why}"
        mission, why, offset = self._auto_mission(first)
        result, text = Supervisor.mission_start(self.vehicle_armed, why if mission is None else None)
        if result == mav.MAV_RESULT_ACCEPTED:
            self._set_mode(MODE_AUTO, mission, offset, current=first)
        return result, text

    def request_set_current(self, seq: int) -> str | None:
        if self.mode == MODE_AUTO and self._flying_items:
            mission, why, offset = self._auto_mission(seq)
            if mission is None:
                return why
            self._queue(lambda sample: self._enter_mode(MODE_AUTO, mission, sample, offset))
        if self.gcs is not None:
            self._save_mission(self.gcs.missions.items, seq)
        return None

    def gcs_arm(self, arm: bool, force: bool = False) -> int:
        """ARM_DISARM from the ground station (param1 exactly 1 or 0, read by companion.link.commands);
        ``force`` passes ArduPilot's force value on to the vehicle."""
        if arm:
            if self.vehicle_seen is None:
                return mav.MAV_RESULT_TEMPORARILY_REJECTED
            why = self.arm_refusal()
            if why is not None:  # never arm a vehicle we have no state from (force or not)
                self.statustext_limited(f"not arming: {why}", mav.MAV_SEVERITY_ERROR)
                return mav.MAV_RESULT_DENIED
            ok = self.link.arm_and_manual(force=force)
            if ok:
                self._we_armed = True
                self._queue(lambda sample: self.ap.resume(neutral=True))  # disarmed: nothing acted
            return mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_FAILED
        res = self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, commands.FORCE_DISARM if force else 0)
        if res == mav.MAV_RESULT_ACCEPTED:
            self.link.set_armed(False)
            self._post(Disarmed("the ground station"))
            self._queue(self._disarmed_plan)
            self._save_flight(flying=False)  # disarmed by the operator: nothing to resume after a restart
        return mav.MAV_RESULT_FAILED if res is None else res

    def arm_refusal(self) -> str | None:
        """Why the vehicle must not be armed now: no valid state from it within state_timeout_s (in
        lockstep at least 10 s, as the control loop's failsafe reads it); None when it may be. Within
        FIRST_STATE_WAIT_S of the streams' request it waits for the first sample (not the reader's
        thread, nor the control loop's once it flies: the start and the ground link's command worker)."""
        timeout = self.tunables.state_timeout_s
        max_age = max(10.0, timeout) if self.cfg.lockstep else timeout
        if self.link.state_missing(max_age) is not None:
            self.link.wait_for_state(self.link.first_state_wait_left())
        return self.link.state_missing(max_age)

    def _disarmed_plan(self, sample: StateSample) -> None:
        """Disarmed by the operator (applied by the loop): in MANUAL there is no plan left to fly."""
        self._has_plan = self._has_plan and self.mode != MODE_MANUAL

    def reset_mission_state(self) -> None:
        """DO_SET_MISSION_CURRENT with reset: a completed mission is ready to fly again."""
        if self.mission_state == mav.MISSION_STATE_COMPLETE:
            self.mission_state = mav.MISSION_STATE_NOT_STARTED
        self.send_mission_current()

    def check_item(self, item: MissionItem) -> None:
        check_item(item, self._tunables_asked().limits, self.ap.params, self.origin)

    def check_mission(self, items: list[MissionItem]) -> None:
        compile_items(items, self.ap.params, self._tunables_asked().limits, self.origin)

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
            uploaded = "the autopilot's" if self.beside is not None else "uploaded"
            self.statustext(f"MIS_FILE: 0 {uploaded}, {listing}", mav.MAV_SEVERITY_INFO)

    def send_mission_current(self) -> None:
        if self.gcs is None or self.gcs.shared:
            return  # beside an autopilot MISSION_CURRENT is the autopilot's; ours is said in STATUSTEXT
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

    def _apply_requests(self, sample: StateSample) -> None:
        if self._params_dirty:
            self._params_dirty = False
            new = apply(self.table.values, self.tunables)
            if new.nmpc != self.tunables.nmpc:
                self.ap.reconfigure(new.nmpc)
                self._note(f"controller settings changed at t={sample.t:.2f} s")
            if new.transport != self.tunables.transport:
                try:
                    out = make_output(new.transport, self.thrust_ep, self.vehicle, self.full_scale, self.cfg.can,
                                      self.cfg.dither)
                    if self.beside is not None:
                        self.beside.adapt(out)  # ArduSub's joystick gain for MANUAL_CONTROL
                except Exception as exc:  # noqa: BLE001 - e.g. no CAN interface: keep the old output
                    self.statustext(f"OUT_TRANSPORT {new.transport} failed: {exc}"[:50], mav.MAV_SEVERITY_ERROR)
                    new = replace(new, transport=self.tunables.transport)
                else:
                    self.output.close()
                    self.output = out
                    self._hook_esc_telemetry()
                    self.statustext(f"thrust output now {new.transport}", mav.MAV_SEVERITY_NOTICE)
            if new.thruster_pins != self.tunables.thruster_pins and self.ap.detector is not None:
                for axis, (old, pin) in enumerate(zip(self.tunables.thruster_pins, new.thruster_pins, strict=True)):
                    if pin != old:
                        for dec in self.ap.pin_thruster(sample.t, axis, pin):
                            self.statustext(dec.text, mav.MAV_SEVERITY_WARNING)
            self.tunables = new
        while self._requests:
            self._requests.popleft()(sample)
        if self.mode == MODE_GUIDED:
            self._guided(sample)

    def _enter_mode(self, mode: int, mission: Mission | None, sample: StateSample, offset: int = 0,
                    current: int | None = None) -> None:
        """Enter ``mode`` (the control loop, at a tick boundary): the mode in force, what the autopilot
        flies, the mission's current item, together. ``sample`` may be None for MANUAL."""
        x = sample.x if sample is not None else None
        self.mode = mode
        self._item_offset = offset
        if current is not None and self.gcs is not None:
            self.gcs.missions.current = current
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

    def _report_events(self, out) -> None:
        """A tick's phase events to the ground station: STATUSTEXT, MISSION_ITEM_REACHED, then
        MISSION_CURRENT. The new current item is saved before any of them goes out: what the ground
        station has been told reached is on disk should the process die right after."""
        gcs = self.gcs
        moved = False
        if gcs is not None and self.mode == MODE_AUTO:
            item = self.ap.runner.current_item if self._flying_items else \
                self.ap.runner.index + 1 + self._item_offset
            if item is not None and item != gcs.missions.current and item >= 0:
                gcs.missions.current = item
                if self._flying_items:
                    self._save_mission(gcs.missions.items, item)
                self._save_flight()
                moved = True
        for ev in out.events:
            if ev.kind == "reached":
                if ev.item is not None and self._flying_items and gcs is not None:
                    if not gcs.shared:  # beside an autopilot MISSION_ITEM_REACHED is the autopilot's
                        gcs.missions.item_reached(ev.item)
                    self.statustext(f"reached item {ev.item} at t={ev.t:.1f}s", mav.MAV_SEVERITY_INFO)
                continue
            if not self._in_mission:
                continue  # our own holds (POSHOLD, GUIDED, after a mission) have no phases to report
            self.statustext(*phase_event_text(ev.index, ev.name, ev.kind, ev.t, ev.reason))
            if ev.kind == "completed" and ev.index >= 0 and not self._flying_items and gcs is not None \
                    and not gcs.shared and self.mode == MODE_AUTO:
                gcs.missions.item_reached(ev.index + 1 + self._item_offset)  # config mission: phases = items
        if moved:
            self.send_mission_current()

