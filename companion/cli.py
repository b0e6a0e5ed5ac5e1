"""The ``companion`` command line. Subcommands import what they need lazily (no torch unless training)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return value


def _cmd_train(args: argparse.Namespace) -> int:
    from companion.train_cli import main as train_main

    return train_main(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from companion.cli_bench import main as bench_main

    return bench_main(args)


def _print_summary(s: dict) -> None:
    print(f"{s['model']} / {s['scenario']}: completed={s['completed']}  sim {s['sim_time_s']:.0f} s  "
          f"N={s.get('horizon')}  QP {s['qp_solver']}")
    for p in s["phases"]:
        err = p["max_abs_err_m"]
        txt = ", ".join("-" if e is None else f"{100 * e:.2f}" for e in err)
        print(f"  {p['name']:<11} {p['kind']:<10} {p['duration_s']:7.1f} s  max |e| (x, y, z) [cm]: {txt}"
              + (f"   max 3D {100 * p['max_3d_err_m']:.2f} cm" if p["max_3d_err_m"] is not None else ""))
    v, tk, it = s["violations"], s["tick_ms"], s["sqp_iterations"]
    if not it:
        print("  no control ticks were run")
        return
    print(f"  violations: input {v['input']}, velocity {v['velocity']} "
          f"(max excess {100 * v['max_velocity_excess']:.2f} %)")
    print(f"  tick [ms]: median {tk['median']:.2f}  p95 {tk['p95']:.2f}  p99 {tk['p99']:.2f}  max {tk['max']:.2f};"
          f"  SQP iterations median {it['median']:.0f}, max {it['max']}")


def _cmd_simulate(args: argparse.Namespace) -> int:
    from companion.config import load_mission, parse_overrides
    from companion.progress import MissionBar, mission_estimate_s
    from companion.sim import PlantSpec, parse_fault, simulate, write_log  # the plant type simulate() takes

    bar = MissionBar(desc=f"{args.model} / {args.scenario}", quiet=args.json,
                     total_s=min(args.max_time, mission_estimate_s(load_mission(args.mission))))
    progress = bar.update

    controller = parse_overrides(args.set)
    if args.input_delay is not None:
        controller["input_delay_s"] = args.input_delay
    plant = PlantSpec.parse(args.plant) if args.plant else None
    faults = tuple(parse_fault(text) for text in args.fault)
    summary, log = simulate(args.model, args.scenario, args.mission, horizon=args.horizon,
                            qp_backend=args.qp_backend, progress=progress, encoding=args.encoding, tlog=args.tlog,
                            controller=controller, actuation_delay_s=args.actuation_delay, plant=plant,
                            seed=args.seed, faults=faults, max_time_s=args.max_time, phases=args.phases,
                            **_setup(args))
    if not args.json:
        bar.close()
    if args.log:
        write_log(args.log, log)
    if args.plots:
        from companion.config import load_vehicle
        from companion.plots import plot_run

        plot_run(log, summary, load_vehicle(args.vehicle), args.plots)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        _print_summary(summary)
    return 0 if summary["completed"] else 1


def _cmd_report(args: argparse.Namespace) -> int:
    """A run's summary and figures from its .tlog (the companion's nmpc_tick records)."""
    from companion.config import load_vehicle
    from companion.report import format_table, report

    summary = report(args.tlog, args.out, mission=args.mission, params=load_vehicle(args.vehicle))
    text = format_table(summary) + f"\n\nfigures in {summary['out_dir']}/"
    print(json.dumps(summary, indent=1) if args.json else text)
    return 0


def _cmd_paper_runs(args: argparse.Namespace) -> int:
    """The paper's six runs (NN-1/NN-2 x three scenarios) in-process, the table and Figures 2-7."""
    from pathlib import Path

    from companion.config import load_mission, load_vehicle
    from companion.plots import plot_run, plot_scenarios
    from companion.progress import MissionBar, mission_estimate_s
    from companion.sim import simulate, write_log

    out = Path(args.out)
    params = load_vehicle(args.vehicle)
    planned_s = mission_estimate_s(load_mission("paper"))
    results = {}
    for model in args.models.split(","):
        logs = {}
        for scenario in args.scenarios.split(","):
            print(f"running {model} / {scenario} ...", file=sys.stderr, flush=True)
            with MissionBar(desc=f"{model} / {scenario}", total_s=planned_s) as bar:
                summary, log = simulate(model, scenario, progress=bar.update, **_setup(args))
            write_log(out / f"{model}-{scenario}.csv", log)
            plot_run(log, summary, params, out)
            logs[scenario] = log
            results[f"{model}/{scenario}"] = summary
            if not args.json:
                _print_summary(summary)
        plot_scenarios(logs, model, out)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        print(f"logs and figures in {out}/")
    return 0 if all(r["completed"] for r in results.values()) else 1


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.process import run_companion

    summary = run_companion(
        model=args.model, mission=args.mission, config=args.config, connect=args.connect, **_setup(args),
        transport=args.transport, lockstep=args.lockstep, start=args.start, log_path=args.log,
        summary_path=args.summary, can_interface=args.can_interface, can_channel=args.can_channel,
        state_source=args.state_source, profile=args.profile, max_wall_s=args.max_wall, quiet=args.quiet,
        dither=False if args.no_dither else None, tlog_path=args.tlog, gcs=args.gcs, gcs_bind=args.gcs_bind,
        state_dir=args.state_dir, log_dir=args.log_dir, no_gcs=args.no_gcs, signing_key=args.signing_key,
        signing_passphrase_env=args.signing_passphrase_env, sign_vehicle_link=args.sign_vehicle_link or None,
        input_delay_s=args.input_delay, vehicle_timeout_s=args.vehicle_timeout,
    )
    if args.json:
        print(json.dumps(summary, indent=1))
    elif args.start:
        _print_summary(summary)
    if summary.get("exit_reason"):  # systemd's Restart=on-failure sees a run that could not go on
        print(f"companion: {summary['exit_reason']}", file=sys.stderr)
        return 1
    return 0 if summary["completed"] or not args.start else 1


def _cmd_gcs(args: argparse.Namespace) -> int:
    """A scriptable ground station: upload / download / clear / start a mission on the companion."""
    from companion.link.gcs_client import GcsClient, GcsError, load_mission_file, save_mission_file
    from companion.link.mavlink import resolve_signing_key

    def log(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    try:
        items = load_mission_file(args.file) if args.action == "upload" else None
        key = resolve_signing_key(args.signing_key, args.signing_passphrase_env)
        with GcsClient(listen=args.listen, connect=args.connect, log=log, signing_key=key) as gcs:
            sysid, compid = gcs.connect(args.timeout)
            log(f"companion {sysid}/{compid} found")
            if args.action == "upload":
                gcs.upload(items)
                print(f"uploaded {len(items)} items ({max(0, len(items) - 1)} after home) from {args.file}")
            elif args.action == "download":
                got = gcs.download()
                if args.file:
                    save_mission_file(got, args.file)
                    print(f"downloaded {len(got)} items to {args.file}")
                else:
                    for it in got:
                        print(f"{it.seq}\t{it.frame}\t{it.command}\t{it.param1:g}\t{it.param2:g}\t{it.param3:g}\t"
                              f"{it.param4:g}\t{it.x:.7f}\t{it.y:.7f}\t{it.z:.2f}")
            elif args.action == "clear":
                gcs.clear()
                print("mission cleared")
            elif args.action == "start":
                gcs.start(args.first)
                print(f"mission started from item {args.first}")
                if args.wait:
                    done = gcs.follow(args.wait, lambda seq: print(f"reached item {seq}", flush=True))
                    print("mission complete" if done else f"not complete after {args.wait:g} s")
                    return 0 if done else 1
    except GcsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """SITL and companion as two processes over UDP, in lockstep: the paper's mission, its results."""
    from companion.bench.demo import run_demo

    summary = run_demo(model=args.model, scenario=args.scenario, mission=args.mission, out_dir=args.out,
                       transport=args.transport, quiet=args.json, speedup=args.speedup, **_setup(args))
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        _print_summary(summary)
        clock = "in lockstep" if args.speedup is None else f"in real time x{args.speedup:g}"
        c = summary.get("counters") or {}
        print(f"  over UDP {clock} ({args.transport}): {summary['sim_time_s']:.0f} s of mission in "
              f"{summary['wall_s']:.1f} s wall ({summary['realtime_factor']:.0f}x real time); "
              f"deadline overruns {c.get('overruns', 0)}, fallbacks {c.get('fallbacks', 0)}")
        print(f"logs and figures in {args.out}/")
    return 0 if summary["completed"] else 1


def _cmd_campaign(args: argparse.Namespace) -> int:
    """Missions x scenarios x seeds x plants x faults x settings, each run a Ray task; resumable; a report."""
    from companion.campaign.cli import main as campaign_main

    return campaign_main(args)


def _setup(args: argparse.Namespace) -> dict:
    """``--vehicle``, ``--controller``, ``--models-dir``, ``--allow-model-mismatch`` as keyword arguments of
    simulate, run_companion and run_demo."""
    from companion.vehicle_setup import setup_kwargs

    kw = setup_kwargs(args)
    kw["controller_file"] = kw.pop("controller")
    return kw


def build_parser() -> argparse.ArgumentParser:
    from companion.vehicle_setup import add_arguments as add_setup_arguments

    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train neural DT models for a vehicle file into a folder (needs torch)")
    from companion.train_cli import add_arguments as add_train_arguments

    add_train_arguments(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    from companion.cli_bench import add_arguments as add_bench_arguments

    add_bench_arguments(p)  # one subcommand per benchmark, each with its own options
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("simulate", help="the whole mission in closed loop, in-process")
    p.add_argument("--model", default="nn1", help="nn1, nn2, nn1-large, nn2-large, rk4, or a model file")
    p.add_argument("--scenario", default="nominal", help="nominal, disturbed, sway-fault, or a scenario file")
    p.add_argument("--mission", default="paper", help="mission name or file (default paper)")
    p.add_argument("--horizon", type=int, help="override N")
    p.add_argument("--qp-backend", help="override the QP backend")
    p.add_argument("--encoding", default="none",
                   choices=["none", "rc_override", "manual_control", "can_array", "can_raw"],
                   help="quantise each command as this transport does (default none)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--log", help="write a CSV, one row per tick")
    p.add_argument("--plots", help="write the figures (PNG) into this folder")
    p.add_argument("--tlog", help="write the tick records and phase texts to this .tlog (see `companion report`)")
    p.add_argument("--actuation-delay", type=float, default=0.0, metavar="S",
                   help="the plant: each command acts this long after its sample (a slow link) [s]")
    p.add_argument("--input-delay", type=float, metavar="S",
                   help="the controller: compensate this delay from sample to command acting (overrides "
                        "controller.toml's input_delay_s) [s]")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a controller.toml [nmpc] key, e.g. --set horizon=20 (repeatable)")
    p.add_argument("--plant", action="append", default=[], metavar="KEY=VALUE",
                   help="the plant is not the model's vehicle: mass, damping, weight, buoyancy scale factors "
                        "(one or four numbers) or vehicle=FILE, e.g. --plant mass=1.05 --plant weight=1.05 "
                        "(repeatable; replaces the scenario's [plant])")
    p.add_argument("--seed", type=int, help="the disturbance's seed instead of the scenario's")
    p.add_argument("--max-time", type=float, default=3000.0, metavar="S",
                   help="stop at this mission time [s] (default 3000); the run is then not completed")
    p.add_argument("--phases", type=int, metavar="K", help="fly only the mission's first K phases")
    p.add_argument("--fault", action="append", default=[], metavar="AXIS:KIND[:VALUE][@START]",
                   help="add a thruster fault, e.g. Y:failed@300 or X:weakened:0.5@100 (repeatable)")
    add_setup_arguments(p)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("report", help="summary table and figures of a run from its .tlog")
    p.add_argument("tlog", help="a .tlog written by `companion run --tlog` or `companion simulate --tlog`")
    p.add_argument("--out", help="folder for summary.json, summary.md and the figures (default <stem>-report/)")
    p.add_argument("--mission", help="the run's mission (name or file), for the phase kinds (default: inferred)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_setup_arguments(p, models=False, controller=False, mismatch=False)  # the run's vehicle, for its limits
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("paper-runs", help="the paper's six runs in-process, with Figures 2-7")
    p.add_argument("--models", default="nn1,nn2")
    p.add_argument("--scenarios", default="nominal,disturbed,sway-fault")
    p.add_argument("--out", default="runs/paper", help="folder for logs and figures")
    p.add_argument("--json", action="store_true")
    add_setup_arguments(p)
    p.set_defaults(func=_cmd_paper_runs)

    p = sub.add_parser("run", help="the companion process: NMPC against a vehicle over MAVLink")
    p.add_argument("--config", help="companion settings (default config/companion.toml)")
    p.add_argument("--connect", metavar="HOST:PORT",
                   help="the vehicle's MAVLink UDP address (overrides companion.toml's [vehicle] address)")
    add_setup_arguments(p)  # --vehicle FILE (default companion.toml's [vehicle] file, else paper), ...
    p.add_argument("--model", default="nn1", help="nn1, nn2, nn1-large, nn2-large or a model file")
    p.add_argument("--mission", help="mission name or file: flown now with --start (default paper), else the "
                                     "MIS_FILE default for AUTO")
    p.add_argument("--start", action="store_true",
                   help="arm and fly the mission at once, exit when it ends (else wait for the ground station)")
    p.add_argument("--gcs", action="append", metavar="HOST:PORT",
                   help="send to this ground station (repeatable; default [gcs] peers, 127.0.0.1:14550)")
    p.add_argument("--gcs-bind", metavar="HOST:PORT", help="local address of the ground-station link")
    p.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing with the 32-byte key in FILE (chmod 600; overrides [signing])")
    p.add_argument("--signing-passphrase-env", metavar="VAR",
                   help="MAVLink 2 signing with the key MAVProxy derives from the passphrase in $VAR")
    p.add_argument("--sign-vehicle-link", action="store_true",
                   help="sign the vehicle link too (the vehicle needs the same key)")
    p.add_argument("--state-dir", help="save parameters and the mission here (default [storage] state_dir; "
                                       "relative: outside a checkout under ~/.local/state/auv-companion)")
    p.add_argument("--log-dir", help="write each run's companion-<time>.tlog here (default [storage] log_dir; '' "
                                     "for none; relative as --state-dir)")
    p.add_argument("--transport", help="rc_override, manual_control, can_array or can_raw")
    p.add_argument("--state-source", choices=["auto", "odometry", "local_position"],
                   help="override the state source (auto: ODOMETRY, else LOCAL_POSITION_NED + ATTITUDE)")
    p.add_argument("--profile", choices=["auto", "onboard", "autopilot"],
                   help="beside an autopilot (onboard) or as the vehicle's autopilot; auto: from the vehicle's "
                        "heartbeat (docs/ardusub.md)")
    p.add_argument("--can-interface", help="python-can interface for can_* (socketcan, virtual, ...)")
    p.add_argument("--can-channel", help="CAN channel (can0, ...)")
    p.add_argument("--lockstep", action="store_true",
                   help="the vehicle's clock waits for us (a lockstep SITL): one command per sample, no deadline")
    p.add_argument("--no-dither", action="store_true", help="plain rounding of PWM / MANUAL_CONTROL commands")
    p.add_argument("--input-delay", type=float, metavar="S",
                   help="time from a state sample to its command acting on the vehicle, compensated by planning "
                        "from the state predicted that far ahead (overrides controller.toml's input_delay_s) [s]")
    p.add_argument("--log", help="CSV, one row per tick (written as it goes)")
    p.add_argument("--summary", help="write the run's summary (JSON) here at the end")
    p.add_argument("--tlog", help="record the MAVLink traffic, both directions, to this .tlog")
    p.add_argument("--max-wall", type=float, help="stop after this many seconds of wall clock")
    p.add_argument("--vehicle-timeout", type=_positive, default=10.0, metavar="S",
                   help="exit with status 1 when no vehicle message arrives within S seconds (default 10)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("gcs", help="a scriptable ground station: upload/download/clear/start a mission")
    p.add_argument("action", choices=["upload", "download", "clear", "start"])
    p.add_argument("file", nargs="?", help="QGC WPL 110 or QGroundControl .plan file (upload: required, told "
                   "apart by content; download: optional, written as a .plan when its name ends in .plan)")
    p.add_argument("--listen", default="127.0.0.1:14550",
                   help="wait for the companion here (udpin, default 127.0.0.1:14550, where it sends)")
    p.add_argument("--connect", help="or talk to the companion's ground-station link at HOST:PORT (udpout)")
    p.add_argument("--first", type=int, default=1, help="start: the first item (default 1)")
    p.add_argument("--wait", type=float, help="start: follow the mission until it completes, up to this many s")
    p.add_argument("--timeout", type=float, default=10.0, help="wait this long for the companion [s]")
    p.add_argument("--signing-key", metavar="FILE", help="sign with the 32-byte key in FILE (chmod 600)")
    p.add_argument("--signing-passphrase-env", metavar="VAR", help="sign with the key of the passphrase in $VAR")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_gcs)

    p = sub.add_parser("demo", help="SITL + companion over UDP in lockstep: the paper's mission")
    p.add_argument("--model", default="nn1")
    p.add_argument("--scenario", default="disturbed")
    p.add_argument("--mission", default="paper")
    p.add_argument("--transport", default="rc_override", help="rc_override or manual_control")
    p.add_argument("--speedup", type=float, help="real time times this factor instead of lockstep")
    p.add_argument("--out", default="runs/demo", help="folder for logs and figures")
    p.add_argument("--json", action="store_true", help="print the same JSON as simulate --json")
    add_setup_arguments(p)  # the companion's vehicle is also the SITL's (unless the scenario's [plant] differs)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("campaign", help="many closed-loop runs (a spec's factors) on Ray, resumable, with a report",
                       description="companion campaign SPEC.toml [--out DIR] [--address ADDR] [--workers N] "
                                   "[--resume] [--json]; companion campaign report DIR; see docs/campaigns.md")
    from companion.campaign.cli import add_arguments as add_campaign_arguments

    add_campaign_arguments(p)
    p.set_defaults(func=_cmd_campaign)

    p = sub.add_parser("identify", help="a vehicle file from logged flights: mass, damping, W - B, command scale")
    from companion.ident.cli import add_arguments as add_identify_arguments
    from companion.ident.cli import main as identify_main

    add_identify_arguments(p)
    p.set_defaults(func=identify_main)
    from companion.cli_common import finish

    finish(parser, sub)  # --version, --config-dir, each subcommand's description with an example
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from companion.cli_common import run_command

    return run_command(build_parser().parse_args(argv))  # expected failures: one line, a non-zero status


if __name__ == "__main__":
    sys.exit(main())
