"""``rtrate corpus run | diff | report``: replay a corpus of logs on Dask, compare, summarise.

Registering the subcommands imports neither Dask nor pyarrow (the ``corpus`` extra): they
are imported when a corpus command runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rtrate.config.args import add_config_argument, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``corpus`` with its subcommands ``run``, ``diff`` and ``report``."""
    corpus = sub.add_parser("corpus", help="replay a corpus of logs on Dask; diff and report runs")
    commands = corpus.add_subparsers(dest="corpus_command", metavar="SUBCOMMAND", required=True)

    p = commands.add_parser("run", help="every log through replay, one Dask task per log")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="log files, directories (searched recursively) or globs")
    p.add_argument("--out", required=True, type=Path, metavar="RUN_DIR",
                   help="directory for the table, the outputs and the resume markers")
    add_config_argument(p, estimator=True)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="an existing Dask scheduler, e.g. tcp://host:8786 (default: a "
                            "LocalCluster on this machine)")
    where.add_argument("--workers", type=int, metavar="N",
                       help="worker processes of the LocalCluster (default: the CPUs available)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=run_run)

    p = commands.add_parser("diff", help="per log, what changed between two runs (exit 1 if any)")
    p.add_argument("run_a", type=Path, metavar="RUN_A")
    p.add_argument("run_b", type=Path, metavar="RUN_B")
    p.add_argument("--tolerance-kpa-s", type=float, default=0.0, metavar="X",
                   help="RATE_DpDt changes up to X kPa/s (everything else equal) do not count")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run_diff)

    p = commands.add_parser("report", help="fleet summary of a run")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--plot", type=Path, metavar="OUT.png",
                   help="availability and peak-rate distributions (needs the plot extra)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run_report)


def run_run(args: argparse.Namespace) -> int:
    """``rtrate corpus run``: 0 when the run completed (failed logs are rows of the table)."""
    from rtrate.corpus.progress import progress_stream
    from rtrate.corpus.run import run_corpus

    report = run_corpus(
        args.inputs, args.out, config_from_args(args), scheduler=args.scheduler,
        workers=args.workers, progress=None if args.quiet else progress_stream(),
        debug=args.log_level == "debug",
    )
    if not args.quiet:
        print(report.format())
    return 0


def run_diff(args: argparse.Namespace) -> int:
    """``rtrate corpus diff``: 0 when nothing differs beyond the tolerance, 1 otherwise."""
    import json

    from rtrate.corpus.diff import diff_runs
    from rtrate.errors import UsageError

    if not args.tolerance_kpa_s >= 0.0:
        raise UsageError(f"--tolerance-kpa-s {args.tolerance_kpa_s}: expected 0 or more kPa/s")
    result = diff_runs(args.run_a, args.run_b, args.tolerance_kpa_s)
    print(json.dumps(result.to_dict(), indent=1) if args.json else result.format())
    return 0 if result.passes else 1


def run_report(args: argparse.Namespace) -> int:
    """``rtrate corpus report``: the fleet summary (and a plot)."""
    import json

    from rtrate.corpus.report import fleet_summary, plot_fleet

    summary = fleet_summary(args.run_dir)
    print(json.dumps(summary.to_dict(), indent=1) if args.json else summary.format())
    if args.plot:
        plot_fleet(args.run_dir, args.plot)
        if not args.json:
            print(f"plot: {args.plot}")
    return 0
