"""The ``sitl`` command line: ``sitl run`` serves a simulated vehicle over MAVLink/UDP.

On start it prints one JSON line ``{"event": "ready", "address": [host, port], ...}`` on stdout (the
port is the one bound, useful with ``--port 0``); on exit one ``{"event": "stopped", ...}`` line, with
``link``: what the link faults did (``--link-*``, SIM_LINK_*; docs/reliability.md).
SIGINT and SIGTERM stop it cleanly (the log is flushed and closed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from collections.abc import Sequence

import numpy as np


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.config import load_mission, load_vehicle
    from companion.core.schema import ConfigError
    from companion.link.mavlink import parse_address, resolve_signing_key
    from sitl.mismatch import PlantSpec
    from sitl.scenario import load_scenario
    from sitl.vehicle import SitlOptions, SitlVehicle

    try:
        params = load_vehicle(args.vehicle)
        scenario = load_scenario(args.scenario)
        if args.plant:
            scenario = dataclasses.replace(scenario, plant=PlantSpec.parse(args.plant))
        initial = np.zeros(8)
        if args.mission:
            mission = load_mission(args.mission)
            initial[:3] = mission.start_position
            initial[3] = mission.start_yaw
        if args.initial:
            values = [float(v) for v in args.initial.split(",")]
            if len(values) != 4 or not np.all(np.isfinite(values)):
                raise ValueError("--initial takes four finite numbers x,y,z,psi")
            initial[:4] = values
        out = tuple(parse_address(a) for a in args.out)
        gcs = (args.gcs_sysid, args.gcs_sysid_hi or args.gcs_sysid)
        signing_key = resolve_signing_key(args.signing_key, args.signing_passphrase_env)
        for name in ("link_loss", "link_dup", "link_reorder"):
            if not 0.0 <= getattr(args, name) <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} is a fraction in [0, 1]")
        if not 0.0 <= args.link_latency_ms <= 10_000.0:
            raise ValueError("--link-latency-ms must be in [0, 10000]")
        if not 0 <= args.link_seed <= 16_777_215:
            raise ValueError("--link-seed must be in [0, 16777215]")
        if not args.lockstep_wait_s > 0:
            raise ValueError("--lockstep-wait-s must be positive")
        if not (np.isfinite(args.hull_height) and args.hull_height > 0):
            raise ValueError("--hull-height must be a positive number of metres")
        outages = tuple(_outage(text) for text in args.link_outage_at)
    except (ConfigError, ValueError) as exc:
        print(f"sitl: {exc}", file=sys.stderr)
        return 2
    can = None
    if args.can_interface:
        from companion.link.can import CanInput, CanSettings

        can = CanInput(CanSettings(args.can_interface, args.can_channel, node_id=args.can_node_id),
                       params.thrust_map)
    opts = SitlOptions(bind=(args.bind, args.port), out=out, system_id=args.sysid, lockstep=args.lockstep,
                       speedup=args.speedup, initial=initial, log_path=args.log, gcs_sysid=gcs,
                       signing_key=signing_key, link_loss=args.link_loss, link_dup=args.link_dup,
                       link_reorder=args.link_reorder, link_latency_ms=args.link_latency_ms,
                       link_seed=args.link_seed, link_outages=outages, lockstep_wait_s=args.lockstep_wait_s,
                       hull_height=args.hull_height,
                       esc_reports=0 if args.no_esc_reports else 2 if args.esc_telemetry else 1)
    try:
        vehicle = SitlVehicle(params, scenario, opts, can=can)
    except OSError as exc:
        print(f"sitl: cannot bind {args.bind}:{args.port}: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum, _frame) -> None:
        vehicle.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(json.dumps({"event": "ready", "address": list(vehicle.ep.address), "lockstep": args.lockstep,
                      "scenario": scenario.name, "speedup": args.speedup, "signing": signing_key is not None}),
          flush=True)
    vehicle.run(until_s=args.until)
    print(json.dumps({"event": "stopped", "sim_time_s": vehicle.t, "commands": vehicle.commands,
                      "first_command_wall": vehicle.first_command_wall,
                      "rx_bad": vehicle.ep.stats.rx_bad, "ignored": vehicle.rx_ignored,
                      "rx_unsigned_refused": vehicle.ep.stats.rx_unsigned_refused,
                      "rx_bad_signature": vehicle.ep.stats.rx_bad_signature,
                      "rx_replay": vehicle.ep.stats.rx_replay, "link": vehicle.link_stats()}), flush=True)
    return 0


def _outage(text: str) -> tuple[float, float]:
    """``T:S`` -> (start, duration) [s of vehicle time]."""
    try:
        start, dur = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--link-outage-at {text!r}: expected T:S (start and duration in seconds)") from None
    if not (np.isfinite(start) and np.isfinite(dur) and start >= 0 and dur > 0):
        raise ValueError(f"--link-outage-at {text!r}: start >= 0 and duration > 0 needed")
    return start, dur


def build_parser() -> argparse.ArgumentParser:
    from sitl.plant import HULL_HEIGHT_M

    ap = argparse.ArgumentParser(prog="sitl", description="Simulated AUV (ArduSub-like) over MAVLink 2 / UDP")
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="serve a simulated vehicle")
    run.add_argument("--scenario", default="nominal", help="config/scenarios name or file (default nominal)")
    run.add_argument("--vehicle", default=None, metavar="NAME|FILE",
                     help="the vehicle file, or a name in config/vehicles/ (default paper: the paper's AUV)")
    run.add_argument("--plant", action="append", default=[], metavar="KEY=VALUE",
                     help="the hull differs from --vehicle: mass, damping, weight, buoyancy scale factors (one "
                          "or four numbers) or vehicle=FILE (repeatable; replaces the scenario's [plant])")
    run.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    run.add_argument("--port", type=int, default=14560, help="UDP port (default 14560; 0 picks a free one)")
    run.add_argument("--out", action="append", default=[], metavar="HOST:PORT",
                     help="also send to this address from the start (repeatable), e.g. a ground station")
    run.add_argument("--sysid", type=int, default=1, help="vehicle system id (default 1)")
    run.add_argument("--gcs-sysid", type=int, default=255, help="MAV_GCS_SYSID (default 255)")
    run.add_argument("--gcs-sysid-hi", type=int, default=None, help="MAV_GCS_SYSID_HI (default = --gcs-sysid)")
    run.add_argument("--lockstep", action="store_true", help="advance only as the controller answers")
    run.add_argument("--speedup", type=float, default=1.0, help="real-time factor (default 1)")
    run.add_argument("--mission", default=None, help="start where this mission starts")
    run.add_argument("--initial", default=None, help="initial x,y,z,psi [m, m, m, rad]")
    run.add_argument("--log", default=None, help="CSV of every plant step (the truth)")
    run.add_argument("--hull-height", type=float, default=HULL_HEIGHT_M, metavar="M",
                     help=f"the hull's height [m] (default {HULL_HEIGHT_M:g}): z is the depth of its top, and "
                          "buoyancy, thrust and damping fall to 0 as it leaves the water (-M < z < 0)")
    run.add_argument("--until", type=float, default=None, help="stop at this vehicle time [s]")
    run.add_argument("--can-interface", default=None,
                     help="also take thrust from DroneCAN on this python-can interface")
    run.add_argument("--can-channel", default="can0")
    run.add_argument("--can-node-id", type=int, default=10)
    run.add_argument("--signing-key", metavar="FILE",
                     help="MAVLink 2 signing with the 32-byte key in FILE (chmod 600): commands must be signed")
    run.add_argument("--signing-passphrase-env", metavar="VAR",
                     help="MAVLink 2 signing with the key MAVProxy derives from the passphrase in $VAR")
    faults = run.add_argument_group("link faults (SIM_LINK_* from the start; docs/reliability.md)")
    faults.add_argument("--link-loss", type=float, default=0.0, metavar="F",
                        help="fraction of datagrams dropped, each direction")
    faults.add_argument("--link-dup", type=float, default=0.0, metavar="F",
                        help="fraction of datagrams duplicated, each direction")
    faults.add_argument("--link-reorder", type=float, default=0.0, metavar="F",
                        help="fraction of outgoing datagrams held back and sent after the next one")
    faults.add_argument("--link-latency-ms", type=float, default=0.0, metavar="MS",
                        help="one-way latency, each direction (lockstep: on the vehicle's clock)")
    faults.add_argument("--link-seed", type=int, default=0, help="the faults' random seed (default 0)")
    faults.add_argument("--link-outage-at", action="append", default=[], metavar="T:S",
                        help="no link for S seconds from vehicle time T (repeatable)")
    esc = faults.add_mutually_exclusive_group()
    esc.add_argument("--no-esc-reports", action="store_true",
                     help="send no ESC_INFO / ESC_STATUS, as a stock vehicle (SIM_ESC_REPORT 0)")
    esc.add_argument("--esc-telemetry", action="store_true",
                     help="send ESC_TELEMETRY_1_TO_4 (rpm per motor, as ArduPilot) instead of ESC_INFO / "
                          "ESC_STATUS (SIM_ESC_REPORT 2)")
    run.add_argument("--lockstep-wait-s", type=float, default=0.5, metavar="S",
                     help="lockstep: pass a sample left unanswered this long with the last demand (default 0.5)")
    run.set_defaults(func=_cmd_run)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
