"""The live campaign, :func:`bad_inputs`: the flood, the refused uploads and commands and the fuzz against
the rig while it flies, then the files."""

from __future__ import annotations

import random
import threading
import time
from typing import Any

from companion.bench.bad_inputs.files import file_cases
from companion.bench.bad_inputs.probes import (
    GcsProbe,
    command_cases,
    flood,
    fuzz,
    gcs_hints,
    mission_param_cases,
    sitl_hints,
)
from companion.bench.bad_inputs.rig import LiveRig, Watch
from companion.bench.bad_inputs.wire import GCS_TYPES, SITL_TYPES, VEHICLE_TYPES, hints_for


def bad_inputs(quick: bool = True, seed: int = 1, per_port: int | None = None, per_type: int | None = None,
               flood_s: float | None = None) -> dict[str, Any]:
    """The live campaign (see the module doc): {tried, crashes, bad_commands, by_kind: {...}, ...}.

    ``quick``: 2000 datagrams per port over 3 s and 20 fuzzed messages per type (else 20000 over 10 s at
    least, and 150). The companion flies NN-2 (T = 0.25 s), so the flood spans a dozen ticks or more.
    """
    import tempfile

    rng = random.Random(seed)
    per_port = per_port or (2000 if quick else 20000)
    per_type = per_type or (20 if quick else 150)
    flood_s = flood_s or (3.0 if quick else 10.0)
    by_kind: dict[str, dict[str, Any]] = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp, Watch() as watch, LiveRig(tmp, model="nn2", watch=watch) as rig:
        comp, vehicle = rig.comp, rig.vehicle
        started = rig.wait_ticks(2)
        ticks = {"start": comp.counters.ticks}
        # --- the flood, on the three ports at once (one socket each), while the companion flies ----------
        before = {p: (rig.stats(p).rx_bad, rig.stats(p).rx_packets) for p in rig.ports}
        err0 = watch.errors()
        results: dict[str, dict[str, int]] = {}

        def flood_port(port: str, address, r: random.Random) -> None:
            results[port] = flood(address, per_port, r, rig.stats(port), min_s=flood_s)

        floods = [threading.Thread(target=flood_port, args=(p, a, random.Random(rng.random())), daemon=True)
                  for p, a in rig.ports.items()]
        for th in floods:
            th.start()
        for th in floods:
            th.join()
        time.sleep(0.2)
        ticks["after_flood"] = comp.counters.ticks
        for port in rig.ports:
            stats = rig.stats(port)
            by_kind[f"flood_{port}"] = {"tried": per_port, "crashes": 0, **results.get(port, {}),
                                        "rx_packets": stats.rx_packets - before[port][1],
                                        "rx_bad": stats.rx_bad - before[port][0]}
        by_kind["flood_vehicle_link"]["crashes"] = watch.errors() - err0
        flood_ticked = ticks["after_flood"] - ticks["start"] >= 2
        # --- mission uploads and parameters that must be refused ---------------------------------------
        probe = GcsProbe(comp.gcs.ep.address)
        cases = mission_param_cases(comp)
        wrong = [name for name, case in cases.items() if not case(probe)]
        probe.close()
        by_kind["missions_params"] = {"tried": len(cases), "crashes": 0, "wrong_answers": wrong}
        # --- odd-but-finite command parameters, while flying: refused, nothing changed ---------------------
        probe = GcsProbe(comp.gcs.ep.address)
        cmd_cases = command_cases(comp)
        wrong_cmd = [name for name, case in cmd_cases.items() if not case(probe)]
        probe.close()
        by_kind["commands"] = {"tried": len(cmd_cases), "crashes": 0, "wrong_answers": wrong_cmd}
        wrong += wrong_cmd
        # --- fuzzed messages of every type each side handles --------------------------------------------
        sides = {
            "gcs_link": (GCS_TYPES, comp.gcs.ep.address, gcs_hints(comp), lambda: (255, rng.choice((190, 0, 255)))),
            "vehicle_link": (VEHICLE_TYPES, comp.ep.address, hints_for((255, 191)), lambda: (1, 1)),
            "sitl": (SITL_TYPES, vehicle.ep.address, sitl_hints(), lambda: (rng.choice((255, 254, 42)), 190)),
        }
        for side, (types, address, hints, src) in sides.items():
            err0 = watch.errors()
            n = fuzz(address, types, per_type, rng, hints, src)
            time.sleep(0.5)
            by_kind[f"fuzz_{side}"] = {"tried": n, "crashes": watch.errors() - err0}
        time.sleep(1.0)
        alive = rig.alive()
        ticks["end"] = comp.counters.ticks
    files = file_cases(quick)
    by_kind["files"] = files
    dead = [k for k, ok in alive.items() if not ok]
    crashes = (len(dead) + len(watch.thread_deaths) + sum(watch.handler_errors.values()) + files["crashes"]
               + (0 if started and flood_ticked else 1))
    return {
        "tried": sum(v["tried"] for v in by_kind.values()),
        "crashes": crashes,
        "bad_commands": len(rig.thrust.bad),
        "wrong_answers": len(wrong),
        "by_kind": by_kind,
        "thrust_commands_checked": rig.thrust.seen,
        "demands_checked": rig.thrust.demands,
        "ticks": ticks,
        "ticked_through_flood": bool(started and flood_ticked),
        "not_alive": dead,
        "thread_deaths": watch.thread_deaths,
        "handler_errors": dict(watch.handler_errors),
        "examples": watch.examples[:10],
        "bad_command_examples": rig.thrust.bad[:5],
        "quick": quick,
        "wall_s": round(time.monotonic() - t0, 1),
    }
