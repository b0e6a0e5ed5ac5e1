"""The SITL vehicle's own parameters (ArduSub's MAV_GCS_SYSID, RC_OVERRIDE_TIME; the SIM_* ones): their
table and what setting one does to the plant, the link and the clock."""

from __future__ import annotations

from companion.link.mavlink import mav
from companion.link.params import ParamSpec
from sitl.faults import KINDS, ThrusterFault
from sitl.vehicle.options import AXIS_NAMES, FAULT_CODES


class SimParameters:
    """The parameters of :class:`sitl.vehicle.SitlVehicle` (a mixin over its state: the link, the plant,
    the scenario, the clock)."""

    # ----- parameters ---------------------------------------------------------------------------
    def _param_specs(self) -> list[ParamSpec]:
        o = self.opt
        specs = [
            ParamSpec("SYSID_THISMAV", o.system_id, 1, 255, True, "this vehicle's system id (read only)",
                      on_set=self._readonly("SYSID_THISMAV")),
            ParamSpec("MAV_GCS_SYSID", o.gcs_sysid[0], 1, 255, True, "first ground-control system id"),
            ParamSpec("MAV_GCS_SYSID_HI", o.gcs_sysid[1], 1, 255, True, "last ground-control system id"),
            ParamSpec("RC_OVERRIDE_TIME", o.rc_override_time_s, 0.1, 120.0, False,
                      "override timeout [s]: an older demand falls back to neutral"),
            ParamSpec("SIM_SPEEDUP", o.speedup, 0.01, 1000.0, False, "real-time factor", on_set=self._set_speedup),
            ParamSpec("SIM_DIST_SCALE", self.scenario.disturbance_scale, 0.0, 10.0, False,
                      "disturbance scale (0 = off)", on_set=self._set_dist_scale),
            ParamSpec("SIM_LINK_OUT_S", 0.0, 0.0, 3600.0, False,
                      "link outage from now [s of vehicle time]: nothing in or out", on_set=self._set_outage),
            ParamSpec("SIM_LINK_LOSS", o.link_loss, 0.0, 1.0, False,
                      "fraction of datagrams dropped, each direction", on_set=self._link_setter("loss")),
            ParamSpec("SIM_LINK_DUP", o.link_dup, 0.0, 1.0, False,
                      "fraction of datagrams duplicated, each direction", on_set=self._link_setter("dup")),
            ParamSpec("SIM_LINK_REORD", o.link_reorder, 0.0, 1.0, False,
                      "fraction of outgoing datagrams held back and sent after the next one",
                      on_set=self._link_setter("reorder")),
            ParamSpec("SIM_LINK_LAT_MS", o.link_latency_ms, 0.0, 10_000.0, False,
                      "one-way latency, each direction [ms] (lockstep: on the vehicle's clock)",
                      on_set=lambda v: setattr(self.link, "latency_s", v * 1e-3)),
            ParamSpec("SIM_LINK_SEED", o.link_seed, 0, 16_777_215, True, "link faults' random seed",
                      on_set=lambda v: self.link.reseed(int(v))),
        ]
        for axis, name in enumerate(AXIS_NAMES):
            code = 0
            for f in self.scenario.faults:
                if f.axis == axis and f.start_s <= 0.0:
                    code = KINDS.index(f.kind) + 1
            specs.append(ParamSpec(f"SIM_THR_{name}_FAIL", code, 0, 3, True,
                                   f"{name} thruster fault from now: 0 none, 1 failed, 2 stuck, 3 weakened",
                                   on_set=lambda v, a=axis: self._set_fault(a, int(v), None)))
            specs.append(ParamSpec(f"SIM_THR_{name}_VAL", 0.0, -1e3, 1e3, False,
                                   f"{name} stuck thrust [N or N m] / weakening gain [0, 1]",
                                   on_set=lambda v, a=axis: self._set_fault(a, None, v)))
            specs.append(ParamSpec(f"SIM_THR_{name}_EFF", 1.0, 0.0, 1.0, False,
                                   f"{name} thruster efficiency from now: the share of its thrust it gives (0..1)",
                                   on_set=lambda v, a=axis: self._set_efficiency(a, v)))
        specs.append(ParamSpec("SIM_ESC_REPORT", int(o.esc_reports), 0, 2, True,
                               "ESC reports: 1 ESC_INFO / ESC_STATUS, 0 none (a stock vehicle), 2 ESC_TELEMETRY_*",
                               on_set=self._set_esc_report))
        return specs

    def _set_esc_report(self, value: float) -> None:
        self.opt.esc_reports = int(value)

    def _set_efficiency(self, axis: int, value: float) -> None:
        """A degraded thruster (a fouled propeller, a weak ESC): ``value`` of its thrust from now on."""
        t = self.t_us * 1e-6
        self.efficiency_faults[axis] = None if value >= 1.0 else ThrusterFault(axis, "weakened", t, float(value))
        self._install_faults()
        self.statustext(f"SIM: {AXIS_NAMES[axis]} thruster at {100 * value:.0f} % from t={t:.2f}s",
                        mav.MAV_SEVERITY_NOTICE)

    def _install_faults(self) -> None:
        """The plant's faults: the scenario's (where no parameter replaced them), the SIM_THR_*_FAIL ones,
        then the SIM_THR_*_EFF ones (a weakening composes with them)."""
        faults = [f for f in self.scenario.faults if f.axis not in self.param_faults]
        faults += [f for f in self.param_faults.values() if f is not None]
        faults += [f for f in self.efficiency_faults.values() if f is not None]
        self.plant.faults = tuple(faults)

    @staticmethod
    def _readonly(name: str):
        def refuse(_v: float) -> None:
            raise ValueError("read only")

        return refuse

    def _link_setter(self, name: str):
        return lambda v: setattr(self.link, name, float(v))

    def _set_outage(self, value: float) -> None:
        self._outage_from_now = value  # starts once the PARAM_VALUE that answers this set is out

    def _start_outage(self) -> None:
        if self._outage_from_now is not None:
            self.outage_until_us = self.t_us + int(self._outage_from_now * 1e6)
            self._outage_from_now = None

    def in_outage(self) -> bool:
        if self.t_us < self.outage_until_us:
            return True
        t = self.t_us * 1e-6
        return any(start <= t < start + dur for start, dur in self.opt.link_outages)

    def link_stats(self) -> dict[str, int]:
        """The link faults' counters (``sitl run``'s "stopped" line)."""
        return self.link.counters.as_dict()

    def _set_speedup(self, value: float) -> None:
        self._rebase = True
        self.opt.speedup = value

    def _set_dist_scale(self, value: float) -> None:
        d = self.plant.disturbance
        if hasattr(d, "scale"):
            d.scale = value
        elif value > 0:
            raise ValueError("this scenario has no disturbance to scale")

    def _set_fault(self, axis: int, code: int | None, value: float | None) -> None:
        name = AXIS_NAMES[axis]
        if code is None:
            code = int(self.params_table[f"SIM_THR_{name}_FAIL"])
        if value is None:
            value = self.params_table[f"SIM_THR_{name}_VAL"]
        kind = FAULT_CODES[code]
        if kind == "weakened" and not 0.0 <= value <= 1.0:
            raise ValueError(f"a weakening gain must be in [0, 1]; set SIM_THR_{name}_VAL first")
        t = self.t_us * 1e-6
        self.param_faults[axis] = None if kind is None else ThrusterFault(axis, kind, t, value)
        self._install_faults()
        self.statustext(f"SIM: {name} thruster {kind or 'restored'} at t={t:.2f}s", mav.MAV_SEVERITY_NOTICE)
