"""TIMESYNC round trips: the SITL answers as ArduPilot does, the companion measures its vehicle link's
round trip, reports it (NAMED_VALUE_FLOAT link_rtt, the run summary) and says when NMPC_DELAY is off."""

from __future__ import annotations

import time

import numpy as np

from companion.config import load_controller, load_mission, load_vehicle
from companion.core.autopilot import Autopilot
from companion.link.mavlink import mav
from companion.link.timesync import RoundTrip
from companion.sim import load_dt_model
from tests.sitl_helpers import Client, sitl_thread

PARAMS = load_vehicle()


def test_round_trips_are_matched_to_our_requests():
    rt = RoundTrip(window=4, max_pending=3, timeout_s=1.0)
    a = rt.request(now_ns=1_000_000_000)
    b = rt.request(now_ns=1_000_000_000)  # the same clock reading: still a distinct ts1
    assert a != b and a > 0
    assert rt.answer(0, a, now_ns=1_100_000_000) is None  # tc1 = 0 is a request, not an answer
    assert abs(rt.answer(123, a, now_ns=1_250_000_000) - 0.25) < 1e-12
    assert rt.answer(123, a, now_ns=1_300_000_000) is None  # answered twice: the second is not counted
    assert rt.answer(123, 42, now_ns=1_300_000_000) is None  # not a request of ours (forged, or another's)
    assert rt.answer(123, b, now_ns=3_000_000_000) is None  # later than the timeout: lost
    assert rt.count == 1 and rt.unmatched == 3 and rt.median_s == rt.max_s
    first = rt.request(now_ns=4_000_000_000)
    for _ in range(3):
        rt.request(now_ns=4_000_000_000)
    assert rt.answer(1, first, now_ns=4_100_000_000) is None  # pushed out by newer requests
    summary = rt.summary()
    assert summary["sent"] == 6 and summary["answered"] == 1 and summary["median"] == rt.median_s


def test_sitl_answers_timesync_through_its_latency():
    def round_trip(**options) -> tuple[float, object]:
        with sitl_thread(speedup=1.0, **options) as v:
            client = Client(v.ep.address)
            try:
                times, answer = [], None
                for _ in range(3):
                    ts1 = time.monotonic_ns()
                    client.send(client.ep.encoder.timesync_encode(0, ts1))
                    answer = client.wait("TIMESYNC", 2.0, lambda m, ts1=ts1: m.ts1 == ts1 and m.tc1 != 0)
                    assert answer is not None
                    times.append((time.monotonic_ns() - ts1) * 1e-9)
                return float(np.median(times)), answer
            finally:
                client.close()

    base, _ = round_trip()
    delayed, answer = round_trip(link_latency_ms=150.0)
    assert base < 0.1
    assert 0.27 < delayed < 0.45, delayed  # 150 ms each way
    assert answer.tc1 > 0  # the vehicle's clock in ns


def _companion_against_slow_sitl(input_delay_s: float, done) -> object:
    """A real-time companion (not flying) against a SITL with 100 ms each way, until ``done(comp)`` or 15 s."""
    from dataclasses import replace

    from companion.app.config import GcsConfig
    from companion.runtime import Companion, CompanionConfig

    ctrl = load_controller("nn1")
    ap = Autopilot(load_dt_model("nn1", PARAMS), PARAMS, replace(ctrl.nmpc, input_delay_s=input_delay_s),
                   load_mission("paper"), ctrl.observer_gain, ctrl.observer_bound)
    with sitl_thread(speedup=1.0, link_latency_ms=100.0) as v:
        comp = Companion(CompanionConfig(vehicle_address=v.ep.address, gcs=GcsConfig(enabled=False)), ap,
                         PARAMS.full_scale_array)
        comp.start()
        try:
            end = time.monotonic() + 15.0
            while time.monotonic() < end and not done(comp):
                time.sleep(0.1)
        finally:
            comp.stop()
            for th in comp._threads:
                th.join(timeout=3)
            comp.ep.close()
    return comp


def _hints(comp) -> list:
    return [e for e in comp.events if "NMPC_DELAY" in e["text"]]


def test_companion_measures_its_round_trip_and_says_when_nmpc_delay_is_off():
    comp = _companion_against_slow_sitl(0.0, lambda c: bool(_hints(c)))
    rtt = comp.round_trip.median_s
    assert rtt is not None and comp.round_trip.count >= 5
    assert 0.17 < rtt < 0.35, rtt  # 100 ms each way
    hints = _hints(comp)
    assert len(hints) == 1 and hints[0]["severity"] == mav.MAV_SEVERITY_NOTICE
    assert "NMPC_DELAY 0.00 s" in hints[0]["text"]


def test_no_hint_when_nmpc_delay_matches():
    """With NMPC_DELAY at the measured round trip plus solve, nothing is said."""
    comp = _companion_against_slow_sitl(0.2, lambda c: c.round_trip.count >= 7)
    assert comp.round_trip.count >= 7
    assert not _hints(comp)
