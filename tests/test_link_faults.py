"""Link faults injected by the SITL (SIM_LINK_*): loss, duplication, reordering, latency, outages;
lockstep that survives a lost command; a short mission over a lossy link; the bench's JSON."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.link.mavlink import mav
from companion.process import start_sitl, stop_process
from tests.sitl_helpers import Client, sitl_thread
from tests.test_companion_sitl import companion_cmd, mission_file


def _odometry(client: Client, seconds: float) -> list:
    """The ODOMETRY messages that arrive within ``seconds``, in arrival order."""
    end = time.monotonic() + seconds
    got = []
    while time.monotonic() < end:
        got += [rx.msg for rx in client.ep.poll(0.02) if rx.msg.get_type() == "ODOMETRY"]
    return got


def _streamed(seconds: float = 1.5, rate_hz: float = 50.0, speedup: float = 10.0, **options):
    """ODOMETRY pushed to a fixed peer from the start (no request that could itself be lost)."""
    client = Client(("127.0.0.1", 9))  # talks to nobody: it only listens
    try:
        with sitl_thread(speedup=speedup, out=(client.ep.address,), rates={"ODOMETRY": rate_hz},
                         **options) as v:
            msgs = _odometry(client, seconds)
            counters = v.link_stats()
    finally:
        client.close()
    return msgs, counters


def test_loss_drops_about_the_fraction_each_way_and_is_seeded():
    msgs, c = _streamed(link_loss=0.2, link_seed=3)
    t = sorted({m.time_usec for m in msgs})
    expected = (t[-1] - t[0]) // 20_000 + 1  # 50 Hz on the vehicle's clock
    lost = 1.0 - len(t) / expected
    assert expected > 400 and 0.14 < lost < 0.26, (lost, expected)
    assert c["out_dropped"] > 0 and c["in_dropped"] == 0
    # The same seed drops the same samples (one random stream per message id); another seed others.
    again, _ = _streamed(link_loss=0.2, link_seed=3)
    other, _ = _streamed(link_loss=0.2, link_seed=4)
    grid = range(0, 400 * 20_000, 20_000)
    missing = [{g for g in grid if g not in {m.time_usec for m in run}} for run in (msgs, again, other)]
    assert missing[0] == missing[1] and missing[0] != missing[2]
    # In: of what reached the socket, about the fraction is not taken.
    with sitl_thread(speedup=1.0, link_loss=0.2, link_seed=5) as v:
        client = Client(v.ep.address)
        try:
            for _ in range(600):
                client.send(client.ep.encoder.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                                              0, 0, 4))
            time.sleep(0.3)
            arrived = v.ep.stats.rx_messages
            dropped = v.link_stats()["in_dropped"]
        finally:
            client.close()
    assert arrived >= 600 and 0.14 < dropped / arrived < 0.26, (dropped, arrived)


def test_duplication_and_reordering_are_seen_by_a_client():
    msgs, c = _streamed(link_dup=0.1, link_reorder=0.1, link_seed=2)
    t = [m.time_usec for m in msgs]
    repeats = len(t) - len(set(t))
    backwards = sum(1 for a, b in zip(t, t[1:]) if b < a)
    n = len(set(t))
    assert 0.05 * n < repeats < 0.16 * n, (repeats, n)  # duplicated: the same sample twice
    assert backwards > 0.02 * n, (backwards, n)  # held back, sent after the next one
    seqs = {}
    for m in msgs:
        seqs.setdefault(m.time_usec, set()).add(m.get_seq())
    assert all(len(s) == 1 for s in seqs.values())  # a duplicate is the same packet, not a resend
    assert c["out_duplicated"] > 0 and c["reordered"] > 0


def test_latency_delays_each_way():
    def round_trip(**options) -> float:
        with sitl_thread(speedup=1.0, **options) as v:
            client = Client(v.ep.address)
            try:
                times = []
                for _ in range(3):
                    t0 = time.monotonic()
                    ack = client.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HEARTBEAT, timeout=2.0)
                    assert ack is not None
                    times.append(time.monotonic() - t0)
                return float(np.median(times))
            finally:
                client.close()

    base = round_trip()
    delayed = round_trip(link_latency_ms=150.0)
    assert base < 0.1
    assert 0.27 < delayed < 0.45, delayed  # 150 ms in, 150 ms out


def test_outage_silences_both_ways_then_recovers():
    with sitl_thread(speedup=1.0, rates={"ODOMETRY": 20.0}) as v:
        client = Client(v.ep.address)
        try:
            assert client.wait("ODOMETRY", 2.0) is not None
            pv = client.param_set("SIM_LINK_OUT_S", 1.0)  # answered, then silence
            assert pv is not None and pv.param_value == 1.0
            t_set = time.monotonic()
            client.send(client.ep.encoder.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                              1, 0, 0, 0, 0, 0, 0))
            during = _odometry(client, 0.7)
            assert not during and client.wait("COMMAND_ACK", 0.01, past=True) is None
            assert not v.armed  # the arming command was lost on the way in
            first = client.wait("ODOMETRY", 2.0)
            gap = time.monotonic() - t_set
            assert first is not None and 0.9 < gap < 1.6, gap
            assert client.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            c = v.link_stats()
        finally:
            client.close()
    assert c["outage_out"] > 10 and c["outage_in"] >= 1


def _lockstep_client(v) -> Client:
    c = Client(v.ep.address)
    c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, 125_000)
    c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    return c


def test_lockstep_proceeds_after_a_lost_command_and_waits_before_the_first():
    with sitl_thread(lockstep=True, lockstep_wait_s=0.2) as v:
        c = _lockstep_client(v)
        try:
            time.sleep(0.6)
            # No controller has answered yet: the clock waits (and the sample is said again).
            assert v.t == 0.0 and v.link_stats()["lockstep_timeouts"] == 0
            assert v.link_stats()["lockstep_resends"] >= 2
            demand = np.array([0.4, 0.0, 0.0, 0.0])
            for k in range(4):
                c.override(demand)
                assert c.wait("ODOMETRY", 1.0, lambda m, k=k: m.time_usec == (k + 1) * 125_000) is not None
            # Now the command is "lost": after the wait the vehicle goes on with the last demand.
            t0 = time.monotonic()
            m = c.wait("ODOMETRY", 2.0, lambda m: m.time_usec == 6 * 125_000)
            assert m is not None and 0.3 < time.monotonic() - t0 < 1.2
            assert v.link_stats()["lockstep_timeouts"] >= 2
            assert np.allclose(v.demand, demand)
            # Disarmed, nobody is flying: it waits again.
            c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            t_disarmed = v.t
            time.sleep(0.6)
            assert v.t <= t_disarmed + 0.125
        finally:
            c.close()


def test_lockstep_latency_acts_on_the_vehicle_clock(tmp_path):
    log = tmp_path / "plant.csv"
    with sitl_thread(lockstep=True, link_latency_ms=250.0, log_path=log) as v:
        c = _lockstep_client(v)
        try:
            for k in range(12):
                c.override(np.array([0.5 if k >= 2 else 0.0, 0.0, 0.0, 0.0]))
                assert c.wait("ODOMETRY", 1.0, lambda m, k=k: m.time_usec == (k + 1) * 125_000) is not None
        finally:
            c.close()
    with open(log, newline="") as fh:
        rows = [(float(r["t0"]), float(r["n_x"])) for r in csv.DictReader(fh)]
    first = min(t0 for t0, n in rows if n > 0)
    # Sent in answer to the sample at t = 0.25 s; applied two one-way latencies later.
    assert first == pytest.approx(0.25 + 0.5, abs=1e-6)


def test_short_mission_completes_with_5pct_loss(tmp_path):
    mission = mission_file(tmp_path, duration=24.0)
    sitl, (_, port) = start_sitl(["--scenario", "disturbed", "--mission", str(mission), "--lockstep",
                                  "--lockstep-wait-s", "0.125", "--link-loss", "0.05", "--link-seed", "1"])
    try:
        comp = subprocess.run(companion_cmd(port, mission, tmp_path, "--lockstep", "--no-gcs", "--tlog",
                                            str(tmp_path / "run.tlog")),
                              capture_output=True, text=True, timeout=120)
        assert comp.returncode == 0, comp.stderr[-2000:]
    finally:
        stop_process(sitl)
    out, _ = sitl.communicate(timeout=10)
    stopped = next(json.loads(line) for line in out.splitlines() if '"stopped"' in line)
    link = stopped["link"]
    assert link["out_dropped"] > 0 and link["in_dropped"] > 0 and link["lockstep_timeouts"] > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] and summary["counters"]["failsafe_events"] == 0
    assert summary["phases"][0]["max_3d_err_m"] < 0.3


def test_sitl_cli_refuses_bad_fault_flags():
    for flags in (["--link-loss", "1.5"], ["--link-outage-at", "10"], ["--lockstep-wait-s", "0"]):
        res = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--port", "0", *flags],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "sitl:" in res.stderr, (flags, res.stderr)


def test_bench_faults_json_shape(monkeypatch):
    from companion.bench import faults as bench_faults

    monkeypatch.setattr(bench_faults, "MATRIX", (("none", 0.0, ""), ("dup", 0.05, "fraction")))
    monkeypatch.setattr(bench_faults, "SOAK", None)
    res = bench_faults.run(phase3_s=25.0, soak=True, parts=("link",))
    assert set(res) >= {"link", "bad_inputs", "restart", "signing", "soak", "pending"}
    assert [e["fault"] for e in res["link"]] == ["none", "dup"]
    for e in res["link"]:
        assert {"fault", "level", "completed", "max_3d_err_m", "failsafes", "wall_s", "sitl",
                "ratio_to_baseline"} <= set(e)
        assert e["completed"] and e["failsafes"] == 0 and e["max_3d_err_m"] < 0.2
    assert res["link"][0]["ratio_to_baseline"] == 1.0 and res["link"][1]["sitl"]["out_duplicated"] > 0
    assert res["link_info"]["outage_at_s"] > res["link"][0]["phase3_start_s"]
    assert res["soak"] is None and "soak" in res["pending"]  # a placeholder while its function is None
    for key, why in res["pending"].items():
        assert res[key] is None and why.startswith("pending")
