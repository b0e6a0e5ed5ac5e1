"""``companion run`` (the process on the vehicle) and ``companion demo`` (SITL + companion over UDP).

The demo starts the SITL and the companion as two separate processes on loopback, in lockstep, runs
the mission, merges the companion's tick log with the SITL's truth (the disturbance it applied) and
summarises it exactly as ``companion simulate`` does. It stops what it started, also on Ctrl-C.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.mission import Mission, phase_kind
from companion.runlog import LOG_COLUMNS, PhaseTable, SimLog, summarize


# ----- companion run ------------------------------------------------------------------------------
def run_companion(
    model: str = "nn1",
    mission: str | None = None,
    config: str | None = None,
    vehicle: str | None = None,
    transport: str | None = None,
    lockstep: bool = False,
    start: bool = True,
    log_path: str | None = None,
    summary_path: str | None = None,
    can_interface: str | None = None,
    can_channel: str | None = None,
    state_source: str | None = None,
    profile: str | None = None,
    max_wall_s: float | None = None,
    quiet: bool = False,
    dither: bool | None = None,
    tlog_path: str | None = None,
    gcs: list[str] | None = None,
    gcs_bind: str | None = None,
    state_dir: str | None = None,
    log_dir: str | None = None,
    no_gcs: bool = False,
    signing_key: str | None = None,
    signing_passphrase_env: str | None = None,
    sign_vehicle_link: bool | None = None,
    input_delay_s: float | None = None,
    vehicle_timeout_s: float = 10.0,
    connect: str | None = None,
    controller_file: str | None = None,
    models_dir: str | None = None,
    allow_model_mismatch: bool = False,
) -> dict[str, Any]:
    """Fly ``mission`` with ``model`` against the vehicle; returns the run's summary.

    ``vehicle``: the vehicle file (or a name in config/vehicles/; default companion.toml's [vehicle] file,
    else the paper's AUV); ``connect``: the vehicle's MAVLink address HOST:PORT (default companion.toml's).
    A ``vehicle`` that is a HOST:PORT and no file is taken as ``connect``, with a note on stderr.
    ``controller_file``, ``models_dir``, ``allow_model_mismatch``: as for ``companion simulate``.

    ``start``: fly ``mission`` (default paper) now and end with it. Otherwise wait for the ground
    station; ``mission`` is then the MIS_FILE default for AUTO.
    """
    from dataclasses import replace

    from companion.config import load_mission, named_configs
    from companion.core.autopilot import Autopilot
    from companion.link.mavlink import mav, parse_address
    from companion.runlog import observer_bound
    from companion.runtime import Companion, load_companion_config
    from companion.vehicle_setup import load_setup, split_vehicle_option, vehicle_file_of

    vehicle, connect = split_vehicle_option(vehicle, connect)
    setup = load_setup(vehicle if vehicle is not None else vehicle_file_of(config), controller_file, models_dir,
                       allow_model_mismatch)
    params = setup.params
    dt_model, model_file = setup.load_model(model)
    ctrl = setup.controller(model, model_file, input_delay_s=input_delay_s)
    missions = {name: load_mission(p) for name, p in named_configs("missions").items()}
    chosen = mission if mission is not None else ("paper" if start else None)
    mis = load_mission(chosen) if chosen is not None else next(iter(missions.values()))
    if chosen is not None and Path(chosen).stem not in missions:
        missions[Path(chosen).stem] = mis
    mission_file = (sorted(missions).index(Path(chosen).stem) + 1) if chosen is not None and not start else 0
    cfg = load_companion_config(config, transport=transport, lockstep=lockstep or None,
                                vehicle_address=parse_address(connect) if connect else None,
                                state_source=state_source, profile=profile, dither=dither, state_dir=state_dir,
                                log_dir=log_dir,
                                sign_vehicle_link=sign_vehicle_link)
    if signing_key or signing_passphrase_env:  # the command line's key replaces the config's
        cfg = replace(cfg, signing_key_file=signing_key or None, signing_passphrase_env=signing_passphrase_env or None)
    if gcs is not None or gcs_bind is not None or no_gcs:
        g = cfg.gcs
        g = replace(g, enabled=g.enabled and not no_gcs,
                    peers=tuple(parse_address(a) for a in gcs) if gcs is not None else g.peers,
                    bind=parse_address(gcs_bind) if gcs_bind is not None else g.bind)
        cfg = replace(cfg, gcs=g)
    if tlog_path is None and cfg.log_dir:
        tlog_path = str(Path(cfg.log_dir) / time.strftime("companion-%Y%m%d-%H%M%S.tlog"))
    if can_interface or can_channel:
        cfg = replace(cfg, can=replace(cfg.can, interface=can_interface or cfg.can.interface,
                                       channel=can_channel or cfg.can.channel))
    bound, capped = observer_bound(ctrl.observer_bound, model_file)
    ap = Autopilot(dt_model, params, ctrl.nmpc, mis, ctrl.observer_gain, bound)
    from companion.fault_config import load_fault_settings, make_detector
    from companion.runlog import controller_key

    key = controller_key(model, model_file)
    detect_mode, detect_settings, esc_settings = load_fault_settings(model=key)
    ap.attach_detector(make_detector(detect_settings, params, bound, dt_model.T, key))
    ap.detector_mode = detect_mode  # FLT_DETECT's default
    rows = CompactLog()
    writer = _LogWriter(log_path) if log_path else None
    flown = FlownPhases()

    def log(sample, out, tau_applied, solve_ms) -> None:
        res = out.result
        phase = flown.index(ap.runner.mission, out.phase, out.phase_name)
        row = [sample.t, phase, *sample.x, *tau_applied, *([float("nan")] * 4), *out.reference[:4], *out.d_hat,
               out.at_bound, solve_ms, res.iterations if res else 0, res.status if res else "none"]
        rows.append(row)
        if writer is not None:
            writer.write(row)

    def progress(t: float, phase: str) -> None:
        if not quiet:
            print(f"companion: t = {t:7.1f} s  {phase}", file=sys.stderr, flush=True)

    from companion.app.profile import resolve

    def say(text: str) -> None:
        print(f"companion: {text}", file=sys.stderr, flush=True)

    cfg, probed_s = resolve(cfg, vehicle_timeout_s, note=None if quiet else say)  # profile "auto": from the heartbeat
    comp = Companion(cfg, ap, params.thrust_map, log=log, progress=progress, tlog_path=tlog_path,
                     missions=missions, mission_file=mission_file, esc_settings=esc_settings)
    for text in ctrl.notes:  # what the controller's file asked for and could not have (hpipm absent)
        comp.statustext(text, mav.MAV_SEVERITY_WARNING)
    if not quiet:
        if comp.gcs is not None and comp.gcs.shared:
            print(f"companion: beside the autopilot: ground stations reach us as {comp.ep.system_id}/"
                  f"{comp.ep.component_id} through the vehicle's router", file=sys.stderr, flush=True)
        elif comp.gcs is not None:
            host, port = comp.gcs.ep.address
            peers = ", ".join(f"{h}:{p}" for h, p in comp.cfg.gcs.peers) or "none"
            print(f"companion: ground station link on {host}:{port} (sending to {peers})", file=sys.stderr,
                  flush=True)
        if tlog_path:
            print(f"companion: telemetry log {tlog_path}", file=sys.stderr, flush=True)

    def on_signal(signum, _frame) -> None:
        comp.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)} \
        if threading.current_thread() is threading.main_thread() else {}
    wall0 = time.monotonic()
    try:
        remaining = max(0.05, vehicle_timeout_s - probed_s)  # --vehicle-timeout covers the probe too
        completed = comp.run(start=start, max_wall_s=max_wall_s, vehicle_timeout_s=remaining,
                             waited_s=max(0.0, vehicle_timeout_s - remaining))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if writer is not None:
            writer.close()
    # The phases of the missions flown (uploaded by the ground station, a hold...), not the MIS_FILE default's.
    summary = summarize(rows, flown.table(mis), params, model, "vehicle", completed, ctrl.nmpc.qp_backend,
                        dt_model.T)
    summary.update(
        horizon=ctrl.nmpc.horizon,
        transport="udp",
        output=cfg.transport,
        lockstep=cfg.lockstep,
        wall_s=time.monotonic() - wall0,
        counters=vars(comp.counters),
        link={"rx_messages": comp.ep.stats.rx_messages, "rx_bad": comp.ep.stats.rx_bad,
              "tx_messages": comp.ep.stats.tx_messages, "round_trip_s": comp.round_trip.summary()},
        events=[e["text"] for e in comp.events],
        exit_reason=comp.exit_reason,
        tlog=tlog_path,
        gcs=vars(comp.gcs.counters) if comp.gcs is not None else None,
        torch_imported="torch" in sys.modules,
        observer_bound=[round(float(b), 6) for b in bound],
        **setup.summary(),
        **({"observer_bound_capped_by_model": capped} if capped else {}),
        max_rss_mb=_max_rss_mb(),
    )
    if ap.detector.decisions:  # the thruster-fault detector's decisions (FLT_DETECT, docs/controller.md)
        from companion.sim import fault_summary

        summary["thruster_faults"] = fault_summary(ap)
    if comp.esc.seen or comp.esc.decisions:  # ESC telemetry's decisions (core/escstate.py, docs/controller.md)
        from companion.core.escstate import summary as esc_summary

        summary["esc_telemetry"] = esc_summary(comp.esc)
    if summary_path:
        Path(summary_path).parent.mkdir(parents=True, exist_ok=True)
        Path(summary_path).write_text(json.dumps(summary, indent=1))
    return summary


class FlownPhases:
    """The phases of every mission a run flew, numbered in the order first flown, for its summary.

    The log's phase column is the index into this table (a mission's phase k -> its offset + k), so a run
    that flew a mission uploaded by the ground station, then a hold, is summarized by their phases; phase
    numbers below 0 (before the first phase) stay as they are. Each mission is known by identity: the
    autopilot builds a new Mission for each upload or mode change.
    """

    def __init__(self) -> None:
        self._offsets: dict[int, int] = {}
        self._missions: list[Mission] = []  # kept so that an id is never reused within the run
        self._names: list[str] = []
        self._kinds: list[str] = []

    def index(self, mission: Mission, phase: int, name: str) -> int:
        """The table's index of ``mission``'s phase ``phase`` (named ``name``, as the tick reported it)."""
        if phase < 0:
            return phase
        if not (phase < len(mission.phases) and mission.phases[phase].name == name):
            # the tick was of the mission before (replaced between the tick and its record)
            for m in reversed(self._missions):
                if phase < len(m.phases) and m.phases[phase].name == name:
                    mission = m
                    break
        offset = self._offsets.get(id(mission))
        if offset is None:
            offset = self._offsets[id(mission)] = len(self._names)
            self._missions.append(mission)
            self._names.extend(spec.name for spec in mission.phases)
            self._kinds.extend(phase_kind(spec) for spec in mission.phases)
        return offset + phase

    def table(self, default: Mission) -> PhaseTable | Mission:
        """The flown phases; ``default`` (the mission configured) when none was flown."""
        if not self._missions:
            return default
        if len(self._missions) > 1:  # several missions: their phases by mission and name
            names = []
            for m in self._missions:
                names.extend(f"{m.name}/{spec.name}" for spec in m.phases)
        else:
            names = list(self._names)
        return PhaseTable(tuple(names), tuple(self._kinds), self._missions[0].hold_s)


class CompactLog(SimLog):
    """The run's tick rows for its summary, kept as float64 blocks: about 250 bytes a tick instead of
    about 1.1 kB as Python lists, so a companion that runs for days does not grow by hundreds of MB."""

    BLOCK = 4096

    def __init__(self) -> None:
        self._n_num = len(LOG_COLUMNS) - 1  # every column but the last (the solve status, a string)
        self._blocks: list[np.ndarray] = []
        self._cur = np.empty((self.BLOCK, self._n_num))
        self._k = 0
        self._status: list[str] = []

    def append(self, row: list[Any]) -> None:
        self._cur[self._k] = row[: self._n_num]
        self._status.append(sys.intern(str(row[-1])))
        self._k += 1
        if self._k == self.BLOCK:
            self._blocks.append(self._cur)
            self._cur = np.empty((self.BLOCK, self._n_num))
            self._k = 0

    def _array(self) -> np.ndarray:
        return np.concatenate(self._blocks + [self._cur[: self._k]]) if self._blocks else self._cur[: self._k]

    def __len__(self) -> int:
        return len(self._status)

    @property
    def rows(self) -> list[list[Any]]:  # type: ignore[override]
        return [[*r.tolist(), st] for r, st in zip(self._array(), self._status)]

    def statuses(self) -> list[str]:
        return list(self._status)

    def column(self, name: str) -> np.ndarray:
        i = LOG_COLUMNS.index(name)
        if i == self._n_num:
            raise ValueError("the status column is text")
        return self._array()[:, i].copy()


def _max_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


class _LogWriter:
    """The tick log, written as it goes (flushed every 20 rows), so a killed run keeps its data."""

    def __init__(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.fh = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self.w = csv.writer(self.fh)
        self.w.writerow(LOG_COLUMNS)
        self.n = 0

    def write(self, row: list[Any]) -> None:
        self.w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])
        self.n += 1
        if self.n % 20 == 0:
            self.fh.flush()

    def close(self) -> None:
        self.fh.close()


def read_log(path: str | Path) -> SimLog:
    """A CSV written by ``--log`` back into a :class:`SimLog`."""
    rows = []
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        if header[: len(LOG_COLUMNS)] != LOG_COLUMNS:
            raise ValueError(f"{path}: not a tick log (columns {header[:5]}...)")
        for line in r:
            row: list[Any] = []
            for name, v in zip(LOG_COLUMNS, line):
                row.append(v if name == "status" else (int(v) if name in ("phase", "sqp_iters") else float(v)))
            rows.append(row)
    return SimLog(rows)


def merge_truth(log: SimLog, sitl_csv: str | Path, T: float) -> SimLog:
    """Fill the tick log's disturbance and applied-thrust columns from the SITL's plant log."""
    data = np.genfromtxt(sitl_csv, delimiter=",", names=True)
    if data.size == 0:
        return log
    data = np.atleast_1d(data)
    t0 = data["t0"]
    i_d = [LOG_COLUMNS.index(c) for c in ("d_x", "d_y", "d_z", "d_n")]
    i_tau = [LOG_COLUMNS.index(c) for c in ("tau_x", "tau_y", "tau_z", "tau_n")]
    for row in log.rows:
        t = row[0]
        sel = (t0 >= t - 1e-7) & (t0 < t + T - 1e-7)
        if not sel.any():
            continue
        w = data["t1"][sel] - t0[sel]
        for j, c in zip(i_d, ("d_x", "d_y", "d_z", "d_n")):
            row[j] = float(np.sum(data[c][sel] * w) / np.sum(w))
        last = np.flatnonzero(sel)[-1]
        for j, c in zip(i_tau, ("tau_x", "tau_y", "tau_z", "tau_n")):
            row[j] = float(data[c][last])
    return log


# ----- companion demo -----------------------------------------------------------------------------
def python_module() -> list[str]:
    return [sys.executable, "-u", "-m"]


def start_sitl(args: list[str], env: dict[str, str] | None = None, timeout_s: float = 60.0):
    """Start ``sitl run ARGS`` (with ``--port 0``); returns (process, (host, port))."""
    proc = subprocess.Popen(python_module() + ["sitl.cli", "run", "--port", "0", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                raise RuntimeError(f"sitl exited ({proc.returncode}): {proc.stderr.read()[-2000:]}")
            continue
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            continue
        if msg.get("event") == "ready":
            return proc, (msg["address"][0], int(msg["address"][1]))
    stop_process(proc)
    raise RuntimeError("sitl did not report ready")


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (for a listener started next)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float | None:
    """A process's resident memory [MB] from /proc (None if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def stop_process(proc: subprocess.Popen | None, timeout_s: float = 10.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
    except ProcessLookupError:
        pass
