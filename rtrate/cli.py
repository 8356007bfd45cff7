"""The `rtrate` command line: design, replay, simulate, study, plot, run, calibration tools, corpus.

Exit status: 0 success; 1 runtime error (reported, no traceback), including an input
that cannot be read to its end; 2 usage error; 3 design outside limits (`rtrate design`);
4 malformed input with ``--strict`` (and never without it); 78 configuration error
(EX_CONFIG, the key path in the message). A closed stdout (``rtrate replay ... | head``)
ends the command quietly. Other libraries' log messages (python-can, cantools, ...) show
from warnings up, and all of them with ``--log-level debug``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from rtrate import __version__
from rtrate.errors import ConfigError, DbcError, LogFormatError, RtrateError, UsageError
from rtrate.journal import ArgumentParser, error, setup_logging

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_STRICT = 4
EXIT_CONFIG = 78

log = logging.getLogger("rtrate")


def _build_parser() -> argparse.ArgumentParser:
    from rtrate import defaults, replay
    from rtrate.analysis import cli as analysis_cli
    from rtrate.calib import cli as calib_cli
    from rtrate.corpus import cli as corpus_cli
    from rtrate.daemon import cli as daemon_cli
    from rtrate.sim import cli as sim_cli

    # rtrate.journal's parser: usage errors reach the journal at err priority under systemd
    parser = ArgumentParser(
        prog="rtrate",
        description="Brake pressure change rate from a laminar tube and an isothermal container "
        "(Hu et al., Sensors 2022) over SocketCAN.",
    )
    parser.add_argument("--version", action="version", version=f"rtrate {__version__}")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # each package registers its own subcommands (and imports its heavy parts only when run)
    for package in (analysis_cli, replay, sim_cli, daemon_cli, calib_cli, corpus_cli, defaults):
        package.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rtrate` console script."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    # stderr; under systemd every line carries its journal priority (rtrate.journal), so
    # the fatal errors below, tracebacks and warnings are found by journalctl -p
    setup_logging(args.log_level or "info")
    try:
        return int(args.func(args))
    except ConfigError as err:
        error(f"rtrate: config error: {err}")
        return EXIT_CONFIG
    except DbcError as err:
        error(f"rtrate: DBC error: {err}")
        return EXIT_CONFIG
    except UsageError as err:
        error(f"rtrate: usage error: {err}")
        return EXIT_USAGE
    except LogFormatError as err:  # an input that cannot be read: never exit 4 (only --strict's)
        error(f"rtrate: error: {err}")
        return EXIT_ERROR
    except RtrateError as err:
        error(f"rtrate: error: {err}")
        return EXIT_ERROR
    except BrokenPipeError:  # before OSError, its base: the reader of stdout went away
        _quiet_stdout()
        return EXIT_OK
    except OSError as err:
        where = f" {err.filename}" if err.filename else ""
        error(f"rtrate: error:{where}: {err.strerror or err}")
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 130


def _quiet_stdout() -> None:
    """After a broken pipe: stdout to /dev/null, so that the interpreter's final flush
    does not fail a second time ('Exception ignored ... BrokenPipeError', exit 120)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout is no file descriptor (tests, embedding)
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
