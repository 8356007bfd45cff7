"""``rtrate design``, ``rtrate evaluate`` and ``rtrate plot``: options and runners."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rtrate.config.args import add_config_argument, config_from_args, real_in

# the range of device.max_rate_pa_s and of RATE_DpDt, in kPa/s
MAX_RATE_KPA_S = real_in(1.0, 32000.0, "kPa/s")
MASK_MS = real_in(0.0, 1000.0, "ms")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the analysis subcommands; each imports its module only when run."""
    p = sub.add_parser("design", help="device design figures and limits (paper §2.2)")
    add_config_argument(p)
    p.add_argument("--max-rate", type=MAX_RATE_KPA_S, metavar="KPA_S",
                   help="maximum rate to check, kPa/s (1 to 32000; default: the config's)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run_design)

    p = sub.add_parser("evaluate", help="accuracy of a replay CSV against a simulator truth CSV")
    p.add_argument("replay_csv", type=Path, metavar="REPLAY.csv")
    p.add_argument("truth_csv", type=Path, metavar="TRUTH.csv")
    p.add_argument("--mask-ms", type=MASK_MS, default=5.0,
                   help="leave out this long after each valve switch in the masked figures "
                        "(0 to 1000 ms, default 5)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run_evaluate)

    p = sub.add_parser("plot", help="plot a replay CSV against a simulator truth CSV (PNG)")
    p.add_argument("replay_csv", type=Path, metavar="REPLAY.csv")
    p.add_argument("truth_csv", type=Path, metavar="TRUTH.csv")
    p.add_argument("--output", "-o", type=Path, required=True, metavar="OUT.png",
                   help="image to write (.png, .svg, .pdf, ...); its directory must exist")
    p.add_argument("--title", default=None)
    p.set_defaults(func=run_plot)


def run_design(args: argparse.Namespace) -> int:
    """``rtrate design``: print the device's design figures and the verdict (exit 3 outside)."""
    from rtrate.analysis.design import EXIT_DESIGN_OUT_OF_LIMITS, design_report, format_report

    config = config_from_args(args)
    max_rate = args.max_rate * 1e3 if args.max_rate is not None else None
    report = design_report(config, max_rate)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2, sort_keys=True))
    else:
        print(format_report(report))
    return 0 if report.ok else EXIT_DESIGN_OUT_OF_LIMITS


def run_evaluate(args: argparse.Namespace) -> int:
    """``rtrate evaluate``: the accuracy summary."""
    from rtrate.analysis.evaluate import accuracy, load_estimates, load_truth

    acc = accuracy(load_estimates(args.replay_csv), load_truth(args.truth_csv), args.mask_ms * 1e-3)
    print(json.dumps(acc.to_dict(), indent=2) if args.json else acc.format())
    return 0


def run_plot(args: argparse.Namespace) -> int:
    """``rtrate plot``: write the PNG and print its path."""
    from rtrate.analysis.plotting import plot_comparison

    print(plot_comparison(args.replay_csv, args.truth_csv, args.output, args.title))
    return 0
