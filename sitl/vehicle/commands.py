"""The SITL vehicle's commands, answered as ArduSub answers them: arming, modes, message intervals and
requests, reboot."""

from __future__ import annotations

import math

import numpy as np

from companion.link.mavlink import Received, mav
from sitl.vehicle.options import DEFAULT_RATES, FLT_EPSILON, IDS_TO_NAME, MANUAL, MODES, SIMULATED_MODES


class Commands:
    """COMMAND_LONG / COMMAND_INT and SET_MODE of :class:`sitl.vehicle.SitlVehicle` (a mixin over its state:
    arming, mode, demand, the stream schedule)."""

    def _set_mode(self, custom_mode: int, base_mode: int) -> int:
        """DO_SET_MODE / SET_MODE, read as ArduSub reads them (GCS_Common.cpp _set_mode_common): only a
        custom mode (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in the base mode, else DENIED), and only one of
        ArduSub's (else "No such mode N"). ArduSub answers an unknown mode FAILED; this SITL has always
        answered DENIED and tests/test_sitl.py holds it to that. Never taken as another mode: ArduSub
        truncates the number to a byte (275 is MANUAL there), this SITL refuses it."""
        if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        if custom_mode not in MODES.values():
            self.statustext(f"No such mode {custom_mode}", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_DENIED
        if custom_mode not in SIMULATED_MODES:
            name = next(k for k, v in MODES.items() if v == custom_mode)
            self.statustext(f"SITL: mode {name} not simulated (MANUAL only)", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_UNSUPPORTED
        self.mode = custom_mode
        return mav.MAV_RESULT_ACCEPTED

    def reboot(self) -> None:
        """An autopilot reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN 1): the clock starts again at zero,
        disarmed, in MANUAL, with the default stream rates. The vehicle stays where it is."""
        rates = dict(DEFAULT_RATES)
        rates.update(self.opt.rates)
        self.t_us = 0
        self.armed = False
        self.mode = MANUAL
        self.demand = np.zeros(4)
        self._demand_q.clear()
        self.interval_us = {name: (int(round(1e6 / hz)) if hz > 0 else 0) for name, hz in rates.items()}
        self.next_us = {name: 0 for name in rates}
        self._rebase = True
        self.statustext("rebooted", mav.MAV_SEVERITY_CRITICAL)

    def _command(self, rx: Received) -> None:
        msg = rx.msg
        if msg.target_component not in (0, self.opt.component_id):
            return
        cmd = int(msg.command)
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        result = mav.MAV_RESULT_UNSUPPORTED
        if not all(math.isfinite(v) for v in p):
            result = mav.MAV_RESULT_DENIED
        elif cmd == mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and p[0] == 1.0:
            self.ep.send(self.ep.encoder.command_ack_encode(cmd, mav.MAV_RESULT_ACCEPTED), rx.addr)
            self.reboot()
            return
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            # As ArduSub (GCS_Common.cpp handle_command_component_arm_disarm): is_equal(param1, 1) arms,
            # is_zero(param1) disarms (float32 tolerance), anything else is UNSUPPORTED; arming or
            # disarming again is ACCEPTED without a word. param2 (2989 / 21196, force) changes nothing:
            # this SITL has no arming checks and disarms in any state, as ArduSub does.
            if abs(p[0] - 1.0) < FLT_EPSILON:
                if not self.armed:
                    self.statustext("Arming motors", mav.MAV_SEVERITY_INFO)
                self.armed = True
                result = mav.MAV_RESULT_ACCEPTED
            elif abs(p[0]) < FLT_EPSILON:
                if self.armed:
                    self.statustext("Disarming motors", mav.MAV_SEVERITY_INFO)
                self.armed = False
                self.demand = np.zeros(4)
                self._demand_q.clear()
                result = mav.MAV_RESULT_ACCEPTED
            else:
                result = mav.MAV_RESULT_UNSUPPORTED
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(int(p[1]), int(p[0]))
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = IDS_TO_NAME.get(int(p[0]))
            if name is None:
                result = mav.MAV_RESULT_DENIED
            else:
                iv = p[1]
                if iv < 0:
                    self.interval_us[name] = 0
                elif iv == 0:
                    hz = DEFAULT_RATES[name]
                    self.interval_us[name] = int(round(1e6 / hz)) if hz > 0 else 0
                else:
                    self.interval_us[name] = max(int(iv), 1000)  # at most 1 kHz
                if self.interval_us[name] > 0:
                    self._send_stream(name)  # the first sample at once
                    iv_us = self.interval_us[name]
                    self.next_us[name] = (self.t_us // iv_us + 1) * iv_us
                result = mav.MAV_RESULT_ACCEPTED
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            name = IDS_TO_NAME.get(int(p[0]))
            if name is not None:
                self._send_stream(name)
                result = mav.MAV_RESULT_ACCEPTED
            elif int(p[0]) == mav.MAVLINK_MSG_ID_HEARTBEAT:
                self._next_hb = 0.0
                self._heartbeat()
                result = mav.MAV_RESULT_ACCEPTED
            else:
                result = mav.MAV_RESULT_DENIED
        self._send(self.ep.encoder.command_ack_encode(cmd, result), rx.addr)
