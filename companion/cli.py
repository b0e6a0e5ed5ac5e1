"""The ``companion`` command line. Subcommands import what they need lazily (no torch unless training)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _cmd_train(args: argparse.Namespace) -> int:
    from companion.training.pipeline import train

    overrides = {}
    for key in ("train_samples", "test_samples", "lm_iterations", "adam_steps", "hidden", "restarts"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    summary = train(
        args.model,
        config_path=args.config,
        out_dir=args.out,
        overrides=overrides or None,
        quiet=args.quiet,
        time_limit_s=args.time_limit if args.time_limit else float("inf"),
    )
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        names = ("x", "y", "z", "psi", "u", "v", "w", "r")
        print(f"model {summary['name']}: T = {summary['T']} s, {summary['hidden']} neurons -> {summary['path']}")
        print(f"  held-out MSE {summary['test_mse']:.3e} (train {summary['train_mse']:.3e})")
        print("  per output: " + ", ".join(f"{n} {v:.1e}" for n, v in zip(names, summary["test_mse_per_output"])))
        print(f"  {summary['samples']['train']} train / {summary['samples']['test']} held-out samples, "
              f"{summary['wall_s']:.0f} s")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "model":
        from companion.bench import model as bench_model

        res = bench_model.run(models_dir=args.models_dir)
        print(json.dumps(res, indent=1) if args.json else bench_model.format_table(res))
        return 0
    raise SystemExit(f"unknown benchmark {args.what!r}")


def _cmd_demo(args: argparse.Namespace) -> int:
    from companion.bench import model as bench_model

    print("Table 2 of the paper, reproduced (companion bench model):")
    print(bench_model.format_table(bench_model.run()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="regenerate a neural DT model (needs torch)")
    p.add_argument("--model", required=True, help="model name in config/training.toml (nn1, nn2, ...)")
    p.add_argument("--config", help="training config (default config/training.toml)")
    p.add_argument("--out", help="output folder (default config/models)")
    p.add_argument("--train-samples", type=int)
    p.add_argument("--test-samples", type=int)
    p.add_argument("--lm-iterations", type=int)
    p.add_argument("--adam-steps", type=int)
    p.add_argument("--hidden", type=int)
    p.add_argument("--restarts", type=int)
    p.add_argument("--time-limit", type=float, help="wall-clock budget for the fit [s]")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("what", choices=["model"])
    p.add_argument("--json", action="store_true")
    p.add_argument("--models-dir", help="folder with the model files (default config/models)")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("demo", help="the paper's mission on the bundled SITL")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, KeyError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
