"""The nmpc_tick record in a .tlog and ``companion report``: a short in-process run read back."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from companion.config import load_mission
from companion.core.mission import Mission, PhaseEvent
from companion.core.references import TrajectorySpec


def short_mission() -> Mission:
    """The paper's three phases, short: 30 s descent, a 7 m transit, 25 s of an orbit from its target."""
    mis = load_mission("paper")
    descent, transit, _ = mis.phases
    return Mission("short", (replace(descent, duration_s=30.0), replace(transit, target=(14.0, 3.0, 25.0)),
                             TrajectorySpec("inspection", 25.0, "24 - 10*cos(0.05*t)", "3 + 8*sin(0.05*t)",
                                            "25 - 0.025*t")), mis.start_position, mis.start_yaw, 4.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from companion.sim import simulate

    tlog = tmp_path_factory.mktemp("run") / "run.tlog"
    summary, log = simulate("nn1", "nominal", short_mission(), tlog=tlog)
    assert summary["completed"]
    return summary, log, tlog


def _ulp_close(a, b, scale: float) -> None:
    """Equal to float32 precision of values of magnitude ``scale`` (an error of two float32 numbers)."""
    if a is None or b is None:
        assert a is None and b is None
        return
    tol = 2 * float(np.spacing(np.float32(scale)))
    np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=0, atol=tol)


def test_report_reproduces_the_in_process_summary(run, tmp_path):
    from companion.report import report

    summary, log, tlog = run
    out = tmp_path / "rep"
    rep = report(tlog, out)
    scale = float(np.max(np.abs([log.column(c) for c in ("x", "y", "z", "x_ref", "y_ref", "z_ref")])))
    assert [p["name"] for p in rep["phases"]] == ["descent", "transit", "inspection"]
    assert [p["kind"] for p in rep["phases"]] == [p["kind"] for p in summary["phases"]]  # inferred
    for mine, theirs in zip(rep["phases"], summary["phases"], strict=True):
        assert mine["duration_s"] == pytest.approx(theirs["duration_s"], abs=1e-6)
        for key in ("max_abs_err_m", "rms_err_m", "max_3d_err_m"):
            _ulp_close(mine[key], theirs[key], scale)
    assert rep["completed"] and rep["hold_s"] == summary["hold_s"] and rep["T"] == summary["T"]
    assert rep["sim_time_s"] == pytest.approx(summary["sim_time_s"])
    assert rep["ticks"] == len(log.rows) and rep["records_unusable"] == 0
    assert rep["violations"] == summary["violations"]  # nominal: the command is what the plant applied
    assert rep["sqp_iterations"] == summary["sqp_iterations"]
    for key in ("median", "p99", "max"):
        assert rep["tick_ms"][key] == pytest.approx(summary["tick_ms"][key], rel=1e-6)
    figures = sorted(p.name.split("-")[0] for p in out.glob("fig*.png"))
    assert figures == ["fig2", "fig3", "fig4", "fig7"] and all(p.stat().st_size > 10_000 for p in out.glob("*.png"))
    assert json.loads((out / "summary.json").read_text())["phases"] == rep["phases"]
    md = (out / "summary.md").read_text()
    assert "| 2 | transit | setpoint |" in md and "SQP iterations" in md

    # The same kinds from the mission, and the default folder beside the tlog.
    again = report(tlog, mission=short_mission(), plots=False)
    assert [p["kind"] for p in again["phases"]] == ["trajectory", "setpoint", "trajectory"]
    assert again["out_dir"] == str(tlog.with_name("run-report")) and again["kinds_from"] == "mission"


def test_simulate_results_unchanged_by_tlog(run):
    from companion.sim import simulate

    summary, log, _ = run
    plain, plain_log = simulate("nn1", "nominal", short_mission())

    def untimed(phases):  # each phase's median tick time is wall clock
        return [{k: v for k, v in p.items() if k != "tick_ms_median"} for p in phases]

    assert untimed(plain["phases"]) == untimed(summary["phases"]) and plain["violations"] == summary["violations"]
    assert [r[:-3] for r in plain_log.rows] == [r[:-3] for r in log.rows]  # all but the timings/status


def test_mavlogdump_reads_the_records(run):
    _, _, tlog = run
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                           "DEBUG_FLOAT_ARRAY,STATUSTEXT", str(tlog)], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr[-2000:]
    lines = dump.stdout.splitlines()
    assert sum("DEBUG_FLOAT_ARRAY" in ln and "nmpc_tick" in ln for ln in lines) > 50
    assert any("phase 2 transit started at t=" in ln for ln in lines)


def test_tick_record_round_trips():
    from companion.link import mavlink
    from companion.link.telemetry import DATA_LEN, decode_tick_record, status_code, statustext, tick_record

    enc = mavlink.encoder(1, 1)
    x = [1.5, -2.25, 30.125, 0.3, 0.8, -0.01, 0.02, 0.001]
    ref = [1.4, -2.2, 30.0, 0.31, 0.79, 0.0, 0.0, 0.0]
    msg = tick_record(enc, 123.25, 2, 7, 19, x, ref, [10.0, -2.5, 100.0, 0.25], [1, 2, 3, 4], 3.5, 4, "deadline")
    back = mavlink.mav.MAVLink(None).decode(bytearray(mavlink.pack(enc, msg)))
    rec = decode_tick_record(back)
    assert rec is not None and len(back.data) == DATA_LEN and back.data[32:] == [0.0] * (DATA_LEN - 32)
    assert rec["t"] == 123.25 and rec["time_usec"] == 123_250_000
    assert (rec["phase"], rec["item"], rec["mode"], rec["iterations"]) == (2, 7, 19, 4)
    assert rec["status"] == 2 and rec["status_name"] == "deadline" and rec["source"] == (1, 1)
    np.testing.assert_array_equal(rec["x"], np.float32(x))
    np.testing.assert_array_equal(rec["ref"], np.float32(ref))
    assert rec["tau"] == [10.0, -2.5, 100.0, 0.25] and rec["d_hat"] == [1.0, 2.0, 3.0, 4.0]
    assert rec["solve_ms"] == 3.5
    assert rec["err_3d"] == pytest.approx(np.linalg.norm(np.subtract(x[:3], ref[:3])), rel=1e-6)
    assert [status_code(s) for s in ("converged", "trust_region", "max_iterations", "deadline", "fallback",
                                     "restoring", "none", None)] == [0, 0, 1, 2, 3, 4, 4, 4]

    # Bad values go out as NaN, never raise.
    bad = tick_record(enc, math.inf, None, "x", 19, [math.nan, 1e40], None, [1.0] * 9, "?", 1e300, 2.5, object())
    rec = decode_tick_record(mavlink.mav.MAVLink(None).decode(bytearray(mavlink.pack(enc, bad))))
    assert rec is not None and rec["time_usec"] == 0 and math.isnan(rec["t"]) and rec["phase"] is None
    assert rec["item"] is None and all(math.isnan(v) for v in rec["x"] + rec["ref"] + rec["d_hat"])
    assert rec["tau"] == [1.0] * 4 and math.isnan(rec["solve_ms"]) and math.isnan(rec["err_3d"])
    assert rec["status_name"] == "failed" and rec["iterations"] == 2

    # Anything else is not a record.
    assert decode_tick_record(statustext(enc, "phase 1 descent started at t=0.0s")) is None
    other = enc.debug_float_array_encode(0, b"other", 1, [0.0] * DATA_LEN)
    assert decode_tick_record(other) is None
    assert decode_tick_record(enc.debug_float_array_encode(0, b"nmpc_tick", 2, [0.0] * DATA_LEN)) is None


def test_phase_texts_are_the_runtimes_and_parse_back():
    """The texts simulate writes are those the companion sends (runtime.Companion._report_events)."""
    from companion.link.telemetry import parse_phase_text, phase_event_text

    events = [PhaseEvent("completed", -1, "hold", 10.0), PhaseEvent("started", 1, "transit", 110.04),
              PhaseEvent("failed", 1, "transit", 710.0, "target not reached within 600 s (distance 3.20 m)")]
    # The companion formats its phase STATUSTEXTs with the same function (runtime.Companion._report_events).
    import inspect

    from companion import runtime

    assert "phase_event_text(" in inspect.getsource(runtime.Companion._report_events)
    sent = [phase_event_text(e.index, e.name, e.kind, e.t, e.reason) for e in events]
    assert sent[1][0] == "phase 2 transit started at t=110.0s"

    parsed = [parse_phase_text(text[:50]) for text, _ in sent]  # STATUSTEXT keeps 50 characters
    assert [(p.index, p.name, p.kind, p.t) for p in parsed] == [(-1, "hold", "completed", 10.0),
                                                               (1, "transit", "started", 110.0),
                                                               (1, "transit", "failed", 710.0)]
    assert parse_phase_text(b"phase 3 inspection completed at t=9\x00\x00").t == 9.0
    for other in ("Arming motors", "sway thruster failed: underactuated NMPC", "phase", ""):
        assert parse_phase_text(other) is None


def _records_t(path) -> list[float]:
    from companion.report import read_records

    return [r["t"] for r in read_records(path)[0]]


def test_truncated_and_corrupt_tlogs_report_what_is_complete(run, tmp_path):
    from companion.report import report

    _, log, tlog = run
    data = tlog.read_bytes()
    full = _records_t(tlog)
    assert len(full) == len(log.rows)
    k = len(full) // 2
    cut = -1
    for _ in range(k + 1):
        cut = data.index(b"nmpc_tick", cut + 1)  # inside the (k+1)-th record's packet
    short = tmp_path / "cut.tlog"
    short.write_bytes(data[:cut])
    assert _records_t(short) == full[:k]
    rep = report(short, tmp_path / "cut", plots=False)
    assert rep["ticks"] == k and not rep["completed"]

    # Bad bytes in the middle of a packet lose that packet only.
    mid = data.index(b"nmpc_tick", len(data) // 3)
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(data[:mid] + b"\xfd\x09garbage\xfe" + data[mid:])
    got = _records_t(bad)
    assert set(got) <= set(full) and len(got) == len(full) - 1
    assert report(bad, tmp_path / "bad", plots=False)["completed"]


def test_clear_errors(tmp_path, capsys):
    from companion.cli import main
    from companion.link import mavlink
    from companion.link.telemetry import statustext
    from companion.report import report

    with pytest.raises(FileNotFoundError, match="no such tlog"):
        report(tmp_path / "missing.tlog")
    path = tmp_path / "other.tlog"
    writer = mavlink.TlogWriter(path)
    enc = mavlink.encoder(1, 1)
    writer.write(mavlink.pack(enc, enc.heartbeat_encode(12, 3, 0, 19, 4)))
    writer.write(mavlink.pack(enc, statustext(enc, "phase 1 descent started at t=0.0s")))
    writer.close()
    with pytest.raises(ValueError, match=r"no nmpc_tick records in .*other.tlog: was it written by the companion\?"):
        report(path)
    assert main(["report", str(path)]) == 2
    assert "was it written by the companion?" in capsys.readouterr().err
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="no nmpc_tick records"):
        report(empty)


def test_cli_report_json(run, tmp_path, capsys):
    from companion.cli import main

    summary, _, tlog = run
    assert main(["report", str(tlog), "--out", str(tmp_path / "r"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [p["name"] for p in out["phases"]] == [p["name"] for p in summary["phases"]]
    assert (tmp_path / "r" / "summary.md").exists()
    assert main(["report", str(tlog), "--out", str(tmp_path / "r")]) == 0
    assert "| 3 | inspection | trajectory |" in capsys.readouterr().out


def test_simulate_imports_pymavlink_only_for_a_tlog():
    code = ("import sys, companion.sim, companion.cli; "
            "assert 'pymavlink' not in sys.modules and 'torch' not in sys.modules")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
