"""``companion simulate``: the whole mission in closed loop with the SITL's plant, in-process.

The controller ticks every T of its model; the plant integrates the accurate model (with the
scenario's disturbance and faults) over the tick with the command held.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.core.dtmodel import RK4DTModel
from companion.core.dynamics import Dynamics
from companion.core.mission import Mission, phase_kind
from companion.models_io import ModelFile, load_model, resolve_model_path
from sitl.faults import AXES, KINDS, ThrusterFault
from sitl.mismatch import PlantSpec
from sitl.plant import Plant
from sitl.scenario import Scenario, load_scenario

#: Errors are measured after this settling time in each phase [s] (the paper shows no transient).
SETTLE_S = 20.0
#: A velocity violation is counted when the plant leaves the box by more than this fraction.
VELOCITY_TOLERANCE = 0.01

LOG_COLUMNS = (
    ["t", "phase"] + ["x", "y", "z", "psi", "u", "v", "w", "r"] + ["tau_x", "tau_y", "tau_z", "tau_n"]
    + ["d_x", "d_y", "d_z", "d_n"] + ["x_ref", "y_ref", "z_ref", "psi_ref"]
    + ["dhat_x", "dhat_y", "dhat_z", "dhat_n", "dhat_at_bound", "solve_ms", "sqp_iters", "status"]
)


def load_dt_model(name: str, params):
    """``nn1``/``nn2``/... from config/models, or ``rk4-T1-h0.25`` (RK4 baseline: step T, substep h).

    ``rk4`` alone is T = h = 1; ``rk4-T0.25`` is T = h = 0.25.
    """
    return load_dt_model_file(name, params)[0]


def load_dt_model_file(name: str, params) -> tuple[Any, ModelFile | None]:
    """The model of :func:`load_dt_model` and its file (None for an RK4 model): read once, for the
    controller table it names and the range it was trained over."""
    if name.startswith("rk4"):
        fields = dict(f[0:1] and (f[0], f[1:]) for f in name.split("-")[1:])
        try:
            T = float(fields.get("T", 1.0))
            h = float(fields.get("h", T))
        except ValueError:
            raise ValueError(f"bad RK4 model name {name!r}: expected rk4-T<step>-h<substep>") from None
        return RK4DTModel(Dynamics(params), T, h), None
    mf = load_model(resolve_model_path(name))
    return mf.model, mf


def trained_disturbance_bound(mf: ModelFile | None) -> np.ndarray | None:
    """|d| per axis the network of model file ``mf`` was trained for (its combined input tau + d); None
    for RK4 models (any input) and files that do not record it."""
    if mf is None:
        return None
    ranges = mf.meta.get("ranges", {})
    bound = ranges.get("disturbance_bound") if isinstance(ranges, dict) else None
    if not (isinstance(bound, list) and len(bound) == 4):
        return None
    return np.asarray(bound, dtype=float)


def observer_bound(configured, mf: ModelFile | None) -> tuple[np.ndarray, list[str]]:
    """The observer's bound for the model of file ``mf``: the configured one, capped per axis where the
    network was trained over less (an estimate beyond it would feed the network an input it never
    saw). Returns the bound and the axes capped (named, for the run's summary)."""
    bound = np.asarray(configured, dtype=float)
    trained = trained_disturbance_bound(mf)
    if trained is None:
        return bound, []
    capped = [name for name, b, tr in zip("XYZN", bound, trained) if b > tr + 1e-9]
    return np.minimum(bound, trained), capped


def controller_key(name: str, mf: ModelFile | None = None) -> str:
    """The controller.toml table of model ``name``: its own name, or for a model file the name it records
    (a file trained as nn1 and saved elsewhere flies with nn1's settings). ``mf``: its file, when read."""
    stem = Path(name).stem
    if name.startswith("rk4") or not (name.endswith(".json") or Path(name).exists()):
        return stem
    from companion.config import controller_tables

    if stem in controller_tables():
        return stem
    return (mf if mf is not None else load_model(resolve_model_path(name))).name


@dataclass
class SimLog:
    rows: list[list[Any]]

    def column(self, name: str) -> np.ndarray:
        i = LOG_COLUMNS.index(name)
        return np.array([r[i] for r in self.rows], dtype=float)

    def statuses(self) -> list[str]:
        """The solve status of each tick (the last column, text)."""
        return [str(r[-1]) for r in self.rows]


def simulate(
    model_name: str = "nn1",
    scenario: str | Scenario = "nominal",
    mission: str | Mission = "paper",
    max_time_s: float = 3000.0,
    horizon: int | None = None,
    qp_backend: str | None = None,
    progress=None,
    phases: int | None = None,
    encoding: str = "none",
    controller: dict[str, Any] | None = None,
    on_tick=None,
    solver=None,
    deadline_fraction: float | None = None,
    tlog=None,
    actuation_delay_s: float = 0.0,
    plant: PlantSpec | None = None,
    seed: int | None = None,
    faults: tuple[ThrusterFault, ...] = (),
    max_wall_s: float | None = None,
) -> tuple[dict[str, Any], SimLog]:
    """Run the mission; returns the summary (the ``--json`` object) and the per-tick log.

    ``encoding``: pass each command through a transport's encoding first (``rc_override``,
    ``manual_control``, ``can_array``, ``can_raw``), to see what its quantisation does.
    ``controller``: overrides of controller.toml's settings (``velocity_margin=...``, ...).
    ``on_tick``: called with each tick's ``TickOutput`` (benchmarks read the timings there).
    ``solver``: ``solver(model, params, settings)`` -> the MPC to use instead of NNSQP (benchmark peers).
    ``deadline_fraction``: give each tick's solve this fraction of T of wall clock (as the companion does
    in real time); None: unbounded, which keeps runs reproducible.
    ``tlog``: a path or a ``companion.link.mavlink.TlogWriter``: each tick's ``nmpc_tick`` record
    (docs/mavlink.md) and the phase STATUSTEXTs go into it as the companion sends them (system 1,
    component 1, stamped on the vehicle clock from now), for ``companion report``. Same results.
    ``actuation_delay_s``: each command acts on the plant this long after the sample it answers (a
    slow link; the previous command acts meanwhile). The controller compensates it only when its
    ``input_delay_s`` says so (``controller={"input_delay_s": ...}``).
    ``plant``: the plant's vehicle relative to the model's (replaces the scenario's ``[plant]``).
    ``seed``: the disturbance's seed instead of the scenario's. ``faults``: thruster faults added to the
    scenario's. ``max_wall_s``: raise :class:`SimulationTimeout` once the run has taken this much wall time.
    """
    if not 0.0 <= actuation_delay_s <= 10.0:
        raise ValueError(f"actuation_delay_s must be in [0, 10] s, got {actuation_delay_s}")
    if seed is not None and not (isinstance(seed, int) and 0 <= seed < 2**63):
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    from companion.link.thrust import round_trip

    params = load_vehicle()
    model, model_file = load_dt_model_file(model_name, params)
    overrides = dict(controller or {})
    for key, value in (("horizon", horizon), ("qp_backend", qp_backend)):
        if value is not None:
            overrides[key] = value
    ctrl = load_controller(controller_key(model_name, model_file), overrides=overrides)
    scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if plant is not None:
        scen = dataclasses.replace(scen, plant=plant)
    if seed is not None:
        scen = dataclasses.replace(scen, seed=seed)
    if faults:
        scen = dataclasses.replace(scen, faults=scen.faults + tuple(faults))
    plant_params = scen.plant.apply(params)
    mis = mission if isinstance(mission, Mission) else load_mission(mission)
    if phases is not None:
        if not 1 <= phases <= len(mis.phases):
            raise ValueError(f"phases must be in 1..{len(mis.phases)} for mission {mis.name!r}, got {phases}")
        mis = Mission(mis.name, mis.phases[:phases], mis.start_position, mis.start_yaw, mis.hold_s)
    x0 = np.zeros(8)
    x0[:3] = mis.start_position
    x0[3] = mis.start_yaw
    sim_plant = Plant(plant_params, scen.make_disturbance(), scen.faults, x0=x0)
    mpc = solver(model, params, ctrl.nmpc) if solver is not None else None
    bound, capped = observer_bound(ctrl.observer_bound, model_file)
    ap = Autopilot(model, params, ctrl.nmpc, mis, ctrl.observer_gain, bound, mpc=mpc)
    failed_now: set[int] = set()
    T = model.T
    rows: list[list[Any]] = []
    k = 0
    completed = False
    recorder, own_writer = _tlog_recorder(tlog)
    wall_end = None if max_wall_s is None else time.perf_counter() + max_wall_s
    acting = np.zeros(4)
    in_flight: deque[tuple[float, np.ndarray]] = deque()  # (time it starts to act, command)
    try:
        while True:
            t = k * T
            x = sim_plant.x.copy()
            if wall_end is not None and time.perf_counter() > wall_end:
                raise SimulationTimeout(f"the run took more than {max_wall_s:g} s of wall time (at t = {t:g} s)")
            # The controller learns of failed thrusters as the vehicle reports them (at the tick).
            failed = {f.axis for f in scen.faults if f.kind == "failed" and f.active(t)}
            if failed != failed_now:
                ap.set_failed_axes(failed)
                failed_now = failed
            out = ap.tick(t, x, None if deadline_fraction is None else deadline_fraction * T)
            if on_tick is not None:
                on_tick(out)
            if recorder is not None:
                for ev in out.events:
                    recorder.event(ev.index, ev.name, ev.kind, ev.t, ev.reason)
            if out.finished:
                completed = not ap.runner.failed
                break
            if t >= max_time_s:
                break
            cmd = round_trip(out.tau, encoding, params.full_scale_array)
            if actuation_delay_s > 0.0:
                in_flight.append((t + actuation_delay_s, cmd))
                s, end = t, t + T
                while end - s > 1e-9:
                    while in_flight and in_flight[0][0] <= s + 1e-9:
                        acting = in_flight.popleft()[1]
                    upto = min(end, in_flight[0][0]) if in_flight else end
                    step = sim_plant.step(acting, upto - s)
                    s = upto
            else:
                step = sim_plant.step(cmd, T)
            res = out.result
            rows.append(
                [t, out.phase, *x, *step.tau_applied, *step.disturbance, *out.reference[:4], *out.d_hat,
                 out.at_bound, out.solve_ms, res.iterations if res else 0, res.status if res else "none"]
            )
            if recorder is not None:
                recorder.tick(t, out.phase, -1, recorder.mode, x, out.reference, cmd, out.d_hat, out.solve_ms,
                              *rows[-1][-2:], out.kind)
            if progress and k % 50 == 0:
                progress(t, out.phase_name)
            k += 1
    finally:
        if own_writer is not None:
            own_writer.close()
    log = SimLog(rows)
    summary = summarize(log, mis, params, model_name, scen.name, completed, ctrl.nmpc.qp_backend, T)
    summary["horizon"] = ctrl.nmpc.horizon
    summary["T"] = T
    summary["encoding"] = encoding
    summary["seed"] = scen.seed if scen.disturbance_kind != "none" else None
    summary["plant"] = scen.plant.as_dict()
    summary["faults"] = [fault_text(f) for f in scen.faults]
    summary["observer_bound"] = [round(float(b), 6) for b in bound]
    if capped:
        summary["observer_bound_capped_by_model"] = capped
    return summary, log


class SimulationTimeout(RuntimeError):
    """A run of :func:`simulate` went past its ``max_wall_s``."""


def fault_text(fault: ThrusterFault) -> str:
    """``Y:failed@300`` (the ``--fault`` form): axis, kind, start and, for stuck / weakened, the value."""
    axis = next(k for k, v in AXES.items() if v == fault.axis)
    value = f":{exact_number(fault.value)}" if fault.kind != "failed" else ""
    return f"{axis}:{fault.kind}{value}@{exact_number(fault.start_s)}"


def exact_number(v: float) -> str:
    """``300`` for 300.0, ``0.5`` for 0.5, the shortest text that reads back as the same float otherwise."""
    short = f"{v:g}"
    return short if float(short) == v else repr(float(v))


def parse_fault(text: str) -> ThrusterFault:
    """``AXIS:KIND[:VALUE][@START]``: ``Y:failed@300``, ``X:weakened:0.5``, ``N:stuck:2@100``."""
    body, _, start = text.partition("@")
    parts = body.split(":")
    hint = "expected AXIS:KIND[:VALUE][@START], e.g. Y:failed@300 or X:weakened:0.5"
    if len(parts) not in (2, 3) or parts[0].upper() not in AXES or parts[1] not in KINDS:
        raise ValueError(f"fault {text!r}: {hint} (axes {', '.join(AXES)}, kinds {', '.join(KINDS)})")
    try:
        value = float(parts[2]) if len(parts) == 3 else 0.0
        start_s = float(start) if start else 0.0
    except ValueError:
        raise ValueError(f"fault {text!r}: {hint}") from None
    if parts[1] == "failed" and len(parts) == 3:
        raise ValueError(f"fault {text!r}: a failed thruster takes no value")
    if parts[1] != "failed" and len(parts) != 3:
        raise ValueError(f"fault {text!r}: a {parts[1]} thruster needs a value")
    if not (np.isfinite(value) and np.isfinite(start_s) and start_s >= 0):
        raise ValueError(f"fault {text!r}: the value must be finite and the start >= 0")
    return ThrusterFault(AXES[parts[0].upper()], parts[1], start_s, value)


def _tlog_recorder(tlog):
    """(recorder, the writer to close here or None) for ``simulate(tlog=...)``; pymavlink only if asked."""
    if tlog is None:
        return None, None
    from companion.link.mavlink import TlogWriter
    from companion.link.telemetry import TlogRecorder

    writer = tlog if isinstance(tlog, TlogWriter) else TlogWriter(tlog)
    return TlogRecorder(writer, system_id=1, component_id=1), (None if writer is tlog else writer)


def _stats(values: np.ndarray) -> dict[str, float]:
    if len(values) == 0:
        return {"median": 0.0, "p95": 0.0, "p99": 0.0, "max": 0.0}
    return {
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }


@dataclass(frozen=True)
class PhaseTable:
    """A run's phase names and kinds (``trajectory``/``setpoint``) without its Mission, for
    :func:`summarize` (a run read back from a telemetry log)."""

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    hold_s: float = 0.0


def summarize(log: SimLog, mission: Mission | PhaseTable, params, model: str, scenario: str, completed: bool,
              backend: str, T: float) -> dict[str, Any]:
    t = log.column("t")
    phase = log.column("phase").astype(int)
    pos = np.column_stack([log.column(c) for c in ("x", "y", "z")])
    ref = np.column_stack([log.column(c) for c in ("x_ref", "y_ref", "z_ref")])
    tau = np.column_stack([log.column(c) for c in ("tau_x", "tau_y", "tau_z", "tau_n")])
    vel = np.column_stack([log.column(c) for c in ("u", "v", "w", "r")])
    solve_ms = log.column("solve_ms")
    iters = log.column("sqp_iters")
    status = np.array(log.statuses(), dtype=object)
    phases = []
    if isinstance(mission, PhaseTable):
        info = list(zip(mission.names, mission.kinds, strict=True))
    else:
        info = [(spec.name, phase_kind(spec)) for spec in mission.phases]
    for i, (name, kind) in enumerate(info):
        sel = phase == i
        if not sel.any():
            continue
        t_phase = t[sel] - t[sel][0]
        win = sel.copy()
        win[sel] = t_phase >= SETTLE_S
        err = pos[win] - ref[win]
        entry = {
            "name": name,
            "kind": kind,
            "duration_s": float(t_phase[-1] + T),
            "max_abs_err_m": np.abs(err).max(axis=0).tolist() if len(err) else [None] * 3,
            "rms_err_m": np.sqrt((err**2).mean(axis=0)).tolist() if len(err) else [None] * 3,
            "max_3d_err_m": float(np.linalg.norm(err, axis=1).max()) if len(err) else None,
            # The whole phase, its first SETTLE_S included: what a join costs shows here.
            "max_3d_err_whole_m": float(np.linalg.norm(pos[sel] - ref[sel], axis=1).max()),
            # How the SQP did in this phase (all its ticks): ticks not "converged", iterations, tick time.
            "ticks": int(sel.sum()),
            "not_converged": int(np.count_nonzero(status[sel] != "converged")),
            "sqp_iterations_median": float(np.median(iters[sel])),
            "tick_ms_median": float(np.median(solve_ms[sel])),
        }
        phases.append(entry)
    lim_v = params.speed_limit_array
    excess = np.abs(vel) / lim_v - 1.0
    bound_bits = log.column("dhat_at_bound").astype(int) if "dhat_at_bound" in LOG_COLUMNS and len(t) else \
        np.zeros(0, dtype=int)
    return {
        "model": model,
        "scenario": scenario,
        "completed": bool(completed),
        "sim_time_s": float(t[-1] + T) if len(t) else 0.0,
        "hold_s": mission.hold_s,
        "phases": phases,
        "violations": {
            "input": int(np.sum(np.any(np.abs(tau) > params.thrust_limit_array + 1e-9, axis=1))),
            "velocity": int(np.sum(np.any(excess > VELOCITY_TOLERANCE, axis=1))),
            "max_velocity_excess": float(max(0.0, excess.max())) if len(excess) else 0.0,
        },
        "tick_ms": _stats(solve_ms),
        "sqp_iterations": {"median": float(np.median(iters)), "max": int(iters.max())} if len(iters) else {},
        "qp_solver": backend,
        # Ticks whose disturbance estimate sat at the observer's bound, per axis (X, Y, Z, N).
        "observer_at_bound": [int(np.count_nonzero(bound_bits & (1 << i))) for i in range(4)],
    }


def write_log(path: str | Path, log: SimLog) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(LOG_COLUMNS)
        for row in log.rows:
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])
