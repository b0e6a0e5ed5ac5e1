"""Helpers for tests that run the SITL (in a thread or as a process) on real loopback sockets."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

import numpy as np

from companion.config import load_vehicle
from companion.link import mavlink
from companion.link.mavlink import Endpoint, mav
from sitl.scenario import load_scenario
from sitl.vehicle import SitlOptions, SitlVehicle


class CapturedEndpoint:
    """An Endpoint's encoder and send, keeping the messages (no socket: the wire format is pymavlink's)."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        self.encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.sent: list = []

    def send(self, msg) -> None:
        self.sent.append(msg)


def run_companion(comp, max_wall_s: float = 120.0) -> bool:
    """``comp.run(start=True)`` in a thread of its own, joined within ``max_wall_s`` + 30 s (the test fails if
    it is still running then); whether the mission completed."""
    result = {}
    th = threading.Thread(target=lambda: result.setdefault("ok", comp.run(start=True, max_wall_s=max_wall_s)))
    th.start()
    th.join(timeout=max_wall_s + 30.0)
    assert not th.is_alive(), "the companion did not stop"
    return bool(result.get("ok"))


@contextmanager
def sitl_thread(scenario: str = "nominal", can=None, **options):
    """A SitlVehicle serving on 127.0.0.1 (free port) in a background thread."""
    opts = SitlOptions(bind=("127.0.0.1", 0), **options)
    vehicle = SitlVehicle(load_vehicle(), load_scenario(scenario), opts, can=can)
    th = threading.Thread(target=vehicle.run, daemon=True)
    th.start()
    try:
        yield vehicle
    finally:
        vehicle.stop()
        th.join(timeout=5)
        assert not th.is_alive(), "the SITL did not stop"


def fly_lockstep(ap, params, before_tick=None, max_wall_s: float = 120.0, ticks: list | None = None,
                 **sitl_options):
    """The companion flying ``ap``'s mission against a lockstep SITL thread (no ground-station link).

    ``before_tick(comp)`` runs before each tick (to inject faults by tick count). ``ticks``: gets
    (t, phase, x, reference now) of each tick that solved. ``sitl_options`` go to :func:`sitl_thread`
    (``link_latency_ms=...``). Returns the companion, whether the mission completed, and every thrust
    command it sent.
    """
    from companion.app.config import GcsConfig
    from companion.runtime import Companion, CompanionConfig

    start = np.r_[ap.runner.mission.start_position, 0, 0, 0, 0, 0]
    with sitl_thread(sitl_options.pop("scenario", "nominal"), lockstep=True, initial=start, **sitl_options) as v:
        comp = Companion(CompanionConfig(vehicle_address=v.ep.address, lockstep=True, gcs=GcsConfig(enabled=False)),
                         ap, params.full_scale_array)
        sent = []
        real_send = comp.output.send
        comp.output.send = lambda tau: (sent.append(np.array(tau)), real_send(tau))
        real_tick = comp._tick

        def tick(sample):
            if before_tick is not None:
                before_tick(comp)
            tau, out = real_tick(sample)
            if ticks is not None and out is not None and not out.finished:
                ticks.append((sample.t, out.phase, np.array(sample.x), np.array(out.reference)))
            return tau, out

        comp._tick = tick
        done = comp.run(start=True, max_wall_s=max_wall_s)
    return comp, done, sent


class Client:
    """A ground-station-like MAVLink client (sysid 255 by default) talking to the vehicle."""

    def __init__(self, address, system_id: int = 255, component_id: int = 190) -> None:
        self.ep = Endpoint(peers=[tuple(address)], system_id=system_id, component_id=component_id,
                           learn_peers=False)
        self.ep.send(self.ep.encoder.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
        self.inbox: list = []

    def close(self) -> None:
        self.ep.close()

    def send(self, msg) -> None:
        self.ep.send(msg)

    def wait(self, kind: str, timeout: float = 3.0, pred=lambda m: True, past: bool = False):
        """The next ``kind`` message (from now on) that satisfies ``pred``, or None.

        ``past``: also accept one already received (and kept in ``inbox``).
        """
        if past:
            for m in self.inbox:
                if m.get_type() == kind and pred(m):
                    return m
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            batch = [rx.msg for rx in self.ep.poll(0.02)]
            self.inbox.extend(batch)
            for m in batch:
                if m.get_type() == kind and pred(m):
                    return m
        return None

    def command(self, command: int, *params: float, timeout: float = 3.0):
        self.send(mavlink.command_long(self.ep, (1, 1), command, *params))
        return self.wait("COMMAND_ACK", timeout, lambda m: m.command == command)

    def override(self, n: np.ndarray, target: int = 1) -> None:
        from companion.link import thrust

        self.send(self.ep.encoder.rc_channels_override_encode(target, 1, *thrust.to_rc_channels(n)))

    def param_set(self, name: str, value: float):
        self.send(self.ep.encoder.param_set_encode(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32))
        return self.wait("PARAM_VALUE", 3.0, lambda m: mavlink.param_id(m) == name)
