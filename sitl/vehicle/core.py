"""The SITL vehicle (:class:`SitlVehicle`): its clock, the plant, the streams out, the thrust in, the loop.

The module docstring of :mod:`sitl.vehicle` says what it does, as ArduSub does it.
"""

from __future__ import annotations

import csv
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from companion.core.vehicle import VehicleParams
from companion.link import mavlink, thrust
from companion.link.mavlink import Address, Endpoint, Received, mav
from companion.link.params import ParamServer, ParamTable
from sitl.faults import ThrusterFault
from sitl.link_faults import FaultyEndpoint, LinkFaults
from sitl.plant import Plant
from sitl.scenario import Scenario
from sitl.vehicle.commands import Commands
from sitl.vehicle.options import (
    DEFAULT_RATES,
    ESC_REPORT_INFO,
    ESC_REPORT_TELEMETRY,
    ESC_STREAMS,
    ESC_TELEMETRY_STREAMS,
    LOCKSTEP_FRAME_S,
    MANUAL,
    SIMULATED_MODES,
    SitlOptions,
)
from sitl.vehicle.parameters import SimParameters
from sitl.vehicle.streams import motor_rpm, stream_message

#: The CAN bus's ESCs publish esc.Status every this long of the vehicle's clock [us] (5 Hz).
CAN_ESC_STATUS_US = 200_000


class SitlVehicle(SimParameters, Commands):
    """The simulated vehicle. :meth:`run` serves until :meth:`stop` (or ``until_s`` of vehicle time).

    About 25 methods here (36 with its mixins) in one class: it is one ArduSub, whose clock, arming, mode,
    demand and stream schedule every handler reads and writes, all on the one thread that runs it. Its
    parameters (parameters.py) and commands (commands.py) are mixins over that state; each stream's
    message (streams.py) is a pure function.
    """

    def __init__(self, params: VehicleParams, scenario: Scenario, options: SitlOptions, can=None) -> None:
        self.params = params
        self.scenario = scenario
        self.opt = options
        self.full_scale = params.thrust_map  # the command -> force map (a table or linear)
        x0 = np.zeros(8) if options.initial is None else np.asarray(options.initial, dtype=float)
        # The hull may differ from the vehicle file (the scenario's [plant]); the thrusters do not.
        self.plant = Plant(scenario.plant.apply(params), scenario.make_disturbance(), scenario.faults, x0=x0,
                           hull_height=options.hull_height)
        self.outage_until_us = -1
        self._outage_from_now: float | None = None
        self.t_us = 0
        self.link = LinkFaults(options.link_loss, options.link_dup, options.link_reorder,
                               options.link_latency_ms * 1e-3, options.link_seed)
        self.link.wall_latency = not options.lockstep
        self.ep: Endpoint = FaultyEndpoint(options.bind, options.out, options.system_id, options.component_id,
                                           faults=self.link, blocked=self.in_outage)
        if options.signing_key is not None:  # as ArduPilot: commands, thrust and parameters signed
            self.ep.setup_signing(options.signing_key, allow_unsigned=mavlink.VEHICLE_INBOUND_UNSIGNED_OK.__contains__)
        self.can = can
        self.t_us = 0
        self.armed = False
        self.mode = MANUAL
        self.demand = np.zeros(4)  # normalised, as last commanded
        self.demand_t_us = -(10**12)
        self.commands = 0
        self._answered = True
        self._trigger_due = False
        self._stop = threading.Event()
        self._next_hb = 0.0
        self._esc_counter = 0
        self._next_can_esc_us = 0
        self._esc_telemetry_count: dict[str, int] = {}  # ESC_TELEMETRY's count per message (SIM_ESC_REPORT 2)
        self._last_flags: list[int] | None = None
        self.rx_ignored = 0
        self.first_command_wall: float | None = None
        self._trigger_wall = 0.0  # when the sample waiting for an answer went out (lockstep)
        self._demand_q: deque[tuple[int, np.ndarray]] = deque()  # (effective t_us, demand): lockstep latency
        self.param_faults: dict[int, ThrusterFault | None] = {}
        self.efficiency_faults: dict[int, ThrusterFault | None] = {}  # SIM_THR_<axis>_EFF
        self._applied = np.zeros(4)
        rates = dict(DEFAULT_RATES)
        rates.update(options.rates)
        self.interval_us = {name: (int(round(1e6 / hz)) if hz > 0 else 0) for name, hz in rates.items()}
        self.next_us = {name: 0 for name in rates}
        self.params_table = ParamTable(self._param_specs())
        self.param_server = ParamServer(self.params_table, self.ep, self.statustext)
        self._log_fh = None
        self._log = None
        if options.log_path is not None:
            Path(options.log_path).parent.mkdir(parents=True, exist_ok=True)
            self._log_fh = open(options.log_path, "w", newline="")  # noqa: SIM115 - closed in close()
            self._log = csv.writer(self._log_fh)
            self._log.writerow(["t0", "t1", "x", "y", "z", "psi", "u", "v", "w", "r",
                                "n_x", "n_y", "n_z", "n_n", "tau_x", "tau_y", "tau_z", "tau_n",
                                "d_x", "d_y", "d_z", "d_n"])

    # ----- helpers ------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.t_us * 1e-6

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self._send(mavlink.statustext(self.ep, text, severity))

    def _send(self, msg: mavlink.Message, to: Address | None = None) -> None:
        self.ep.send(msg, to)  # the endpoint drops it during an outage

    def stop(self) -> None:
        self._stop.set()

    def active_faults(self) -> dict[int, ThrusterFault]:
        out: dict[int, ThrusterFault] = {}
        for f in self.plant.faults:
            if f.active(self.t):
                out[f.axis] = f
        return out

    def failure_flags(self) -> list[int]:
        flags = [0, 0, 0, 0]
        for axis, f in self.active_faults().items():
            if f.kind == "failed":
                flags[axis] = mavlink.ESC_FAILURE_GENERIC
            elif f.kind == "stuck":
                flags[axis] = mavlink.ESC_FAILURE_MOTOR_STUCK
        return flags

    # ----- the plant -------------------------------------------------------------------------------
    def _demand_now(self) -> np.ndarray:
        timeout_us = int(self.params_table["RC_OVERRIDE_TIME"] * 1e6)
        if not self.armed or self.mode not in SIMULATED_MODES or self.t_us - self.demand_t_us > timeout_us:
            return np.zeros(4)
        return self.demand

    def _advance(self, dt_us: int) -> None:
        """Integrate ``dt_us``, switching to each queued (latency-delayed) demand at its time."""
        if dt_us <= 0:
            return
        end = self.t_us + dt_us
        while True:
            self._apply_queued()
            seg_end = end
            if self._demand_q and self._demand_q[0][0] < end:
                seg_end = self._demand_q[0][0]
            self._step(seg_end - self.t_us)
            if self.t_us >= end:
                break
        self._apply_queued()

    def _apply_queued(self) -> None:
        while self._demand_q and self._demand_q[0][0] <= self.t_us:
            t_us, self.demand = self._demand_q.popleft()
            self.demand_t_us = t_us

    def _step(self, dt_us: int) -> None:
        n = self._demand_now()
        tau = thrust.denormalise(n, self.full_scale)
        x_before = self.plant.x.copy()
        step = self.plant.step(tau, dt_us * 1e-6)
        t0 = self.t_us
        self.t_us += dt_us
        self.plant.t = self.t_us * 1e-6
        self._applied = step.tau_applied
        if self._log is not None:
            self._log.writerow([f"{t0 * 1e-6:.6f}", f"{self.t_us * 1e-6:.6f}"]
                               + [f"{v:.9g}" for v in (*x_before, *n, *step.tau_applied, *step.disturbance)])

    # ----- output streams ---------------------------------------------------------------------------
    def _next_due_us(self) -> int:
        # ESC_TELEMETRY outside SIM_ESC_REPORT 2 sends nothing: its grid must not split the plant's steps
        # (a run asked for it, as the companion does, would integrate differently).
        quiet = ESC_TELEMETRY_STREAMS if int(self.opt.esc_reports) != ESC_REPORT_TELEMETRY else ()
        due = [self.next_us[k] for k, iv in self.interval_us.items() if iv > 0 and k not in quiet]
        return min(due) if due else self.t_us + int(LOCKSTEP_FRAME_S * 1e6)

    def _trigger(self) -> str | None:
        if self.interval_us.get("ODOMETRY", 0) > 0:
            return "ODOMETRY"
        if self.interval_us.get("LOCAL_POSITION_NED", 0) > 0:
            return "LOCAL_POSITION_NED"
        return None

    def _emit_due(self) -> bool:
        """Send the streams due now; True when the lockstep trigger went out."""
        trig = self._trigger()
        sent_trigger = False
        for name, iv in self.interval_us.items():
            if iv <= 0 or self.next_us[name] > self.t_us:
                continue
            self._send_stream(name)
            # Next sample on the stream's grid (the clock may have jumped past several).
            self.next_us[name] = (self.t_us // iv + 1) * iv
            sent_trigger |= name == trig
        if self.can is not None and self.t_us >= self._next_can_esc_us and hasattr(self.can, "publish_esc_status"):
            # The CAN bus's ESCs publish esc.Status each, as DroneCAN ESCs do (SIM_ESC_REPORT is MAVLink's).
            self._next_can_esc_us = (self.t_us // CAN_ESC_STATUS_US + 1) * CAN_ESC_STATUS_US
            self.can.publish_esc_status(motor_rpm(self._applied, self.full_scale, self.params.motor_table))
        flags = self.failure_flags()
        if flags != self._last_flags:
            if self._last_flags is not None:
                self._send_stream("ESC_INFO")  # a change is reported at once
            self._last_flags = flags
        return sent_trigger
    def _send_stream(self, name: str) -> None:
        mode = int(self.opt.esc_reports)
        if name in ESC_STREAMS and mode != ESC_REPORT_INFO:
            return  # SIM_ESC_REPORT 0: a stock vehicle's ESCs say nothing; 2: ESC_TELEMETRY instead
        if name in ESC_TELEMETRY_STREAMS and mode != ESC_REPORT_TELEMETRY:
            return
        counter = self._esc_counter
        if name == "ESC_INFO":
            self._esc_counter += 1
            counter = self._esc_counter
        elif name in ESC_TELEMETRY_STREAMS:
            self._esc_telemetry_count[name] = counter = self._esc_telemetry_count.get(name, 0) + 1
        msg = stream_message(name, self.ep.encoder, self.t_us, self.plant.x, self.opt.origin, self._applied,
                             self.full_scale, self.failure_flags, counter, self.params.motor_table)
        if msg is not None:
            self._send(msg)

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now < self._next_hb:
            return
        self._next_hb = now + 1.0
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        state = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        # MAV_AUTOPILOT_INVALID: a vehicle without an autopilot (the companion is its autopilot: its
        # "auto" profile, app/profile.py), though it takes ArduSub's mode numbers and commands.
        self._send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_INVALID,
                                                      base, self.mode, state))

    # ----- input ------------------------------------------------------------------------------------
    def _service(self, timeout: float) -> None:
        """Handle what has arrived (waiting at most ``timeout`` [s] for it)."""
        can_wait = 0.0
        if self.can is not None:  # wait on the CAN bus instead, with the socket polled as well
            can_wait, timeout = min(timeout, 0.002), 0.0
        for rx in self.ep.poll(timeout):
            if self.in_outage():
                self.link.counters.outage_in += 1
                continue  # lost on the way in
            try:
                self._handle(rx)
            except Exception as exc:  # noqa: BLE001 - bad input never stops the vehicle
                self.rx_ignored += 1
                self.statustext(f"SITL: bad {rx.msg.get_type()}: {exc}"[:50], mav.MAV_SEVERITY_WARNING)
            self._start_outage()
        if self.can is not None:
            for demand, _node in self.can.poll(can_wait):
                if self.in_outage():
                    continue
                self._take_demand(demand)

    def _is_gcs(self, sysid: int) -> bool:
        return int(self.params_table["MAV_GCS_SYSID"]) <= sysid <= int(self.params_table["MAV_GCS_SYSID_HI"])

    def _take_demand(self, demand: np.ndarray) -> None:
        """A thrust command (any transport): applied when armed; in lockstep it also advances the clock."""
        self.commands += 1
        if self.first_command_wall is None:
            self.first_command_wall = time.time()
        self._answered = True
        if self.armed:
            base = self._demand_q[-1][1] if self._demand_q else self.demand
            new = np.clip(np.where(np.isfinite(demand), demand, base), -1.0, 1.0)
            # In lockstep the latency is on the vehicle's clock: the demand answers the sample sent at
            # t, which reached the controller one latency later; its answer takes one more.
            delay_us = int(round(2e6 * self.link.latency_s)) if self.opt.lockstep else 0
            if delay_us > 0:
                self._demand_q.append((self.t_us + delay_us, new))
            else:
                self._demand_q.clear()
                self.demand = new
                self.demand_t_us = self.t_us

    def _handle(self, rx: Received) -> None:
        msg = rx.msg
        kind = msg.get_type()
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.opt.system_id, self.opt.component_id):
            self.rx_ignored += 1  # our own identity from outside: a spoof or a loop; never acted on, never forwarded
            return
        target = getattr(msg, "target_system", None)
        if target is None:  # MANUAL_CONTROL names its field "target"
            target = getattr(msg, "target", 0) if kind == "MANUAL_CONTROL" else 0
        if target not in (0, self.opt.system_id):
            self._forward(rx)
            return
        component = getattr(msg, "target_component", None)
        if target == self.opt.system_id and component not in (None, 0, self.opt.component_id):
            self._forward(rx)  # another component of this system (an onboard computer, 191): routed, not ours
            return
        encoding = thrust.BY_MESSAGE.get(kind)  # a thrust demand, in any encoding the registry knows
        if target == 0 and encoding is None:
            self._forward(rx)
        elif target == self.opt.system_id and component in (None, 0):
            self._forward(rx)  # to every component of this system, as ArduPilot routes it (and ours too)
        if self.param_server.handle(rx):
            return
        if encoding is not None:
            if target != self.opt.system_id or not self._is_gcs(msg.get_srcSystem()):
                self.rx_ignored += 1
                return
            self._take_demand(encoding.decode(msg, self.demand))
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(rx)
        elif kind == "SET_MODE":
            result = self._set_mode(int(msg.custom_mode), int(msg.base_mode))
            self._send(self.ep.encoder.command_ack_encode(mav.MAVLINK_MSG_ID_SET_MODE, result), rx.addr)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            # A request, answered as ArduPilot does: our clock [ns] in tc1, the request's ts1 echoed (the
            # sender's round trip, through the link's latency like any other reply).
            self._send(self.ep.encoder.timesync_encode(max(1, self.t_us * 1000), msg.ts1), rx.addr)

    def _forward(self, rx: Received) -> None:
        others = [a for a in self.ep.peers if a != rx.addr]
        if others:
            self.ep.send_raw(rx.raw, others)

    # ----- the loop ----------------------------------------------------------------------------------
    def _await_answer(self) -> None:
        self._answered = False
        self._trigger_wall = time.monotonic()

    def _resend_trigger(self) -> None:
        """Lockstep, before any controller has answered: the waiting sample again (it may have been lost)."""
        name = self._trigger()
        if name is not None:
            self._send_stream(name)
        self.link.counters.lockstep_resends += 1
        self._trigger_wall = time.monotonic()

    def run(self, until_s: float | None = None) -> None:
        """Serve until :meth:`stop` or until the vehicle's clock reaches ``until_s``."""
        self._rebase = True
        self._emit_due()
        self._answered = not self.opt.lockstep
        self._trigger_wall = time.monotonic()
        wall0, t0_us = 0.0, 0
        try:
            while not self._stop.is_set():
                self._heartbeat()
                if until_s is not None and self.t >= until_s:
                    break
                if self.opt.lockstep and not self.in_outage():
                    self._rebase = True  # an outage runs in real time from where it starts
                    if not self._answered:
                        left = self.opt.lockstep_wait_s - (time.monotonic() - self._trigger_wall)
                        if left > 0:
                            self._service(min(0.2, left))
                            continue
                        if self.commands == 0 or not self.armed:  # nobody flying: say it again, keep the clock
                            self._resend_trigger()
                            continue
                        self.link.counters.lockstep_timeouts += 1  # on with the last demand
                    target_us = self._next_due_us()
                    self._answered = True
                    self._advance(target_us - self.t_us)
                    self._service(0.0)  # what came before this sample is no answer to it (a late one)
                    if self._emit_due() and not self.in_outage():
                        self._await_answer()
                    self._service(0.0)
                else:
                    if self._rebase:
                        wall0, t0_us, self._rebase = time.monotonic(), self.t_us, False
                    target_us = t0_us + int((time.monotonic() - wall0) * self.opt.speedup * 1e6)
                    seg_us = int(self.opt.max_segment_s * 1e6)
                    while self.t_us < target_us:
                        step_to = min(target_us, self._next_due_us(), self.t_us + seg_us)
                        self._advance(max(step_to - self.t_us, 1))
                        if self._emit_due() and self.opt.lockstep and not self.in_outage():
                            self._await_answer()  # the outage is over: lockstep again
                            break
                    wait_us = max(0, min(self._next_due_us(), self.t_us + seg_us) - self.t_us)
                    self._service(min(0.05, wait_us * 1e-6 / self.opt.speedup))
        finally:
            self.close()

    def close(self) -> None:
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
            self._log = None
        self.ep.close()
        if self.can is not None:
            self.can.close()
