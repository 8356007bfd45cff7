"""Registration of the subcommands that live in their own modules.

Each registrar adds one subparser whose ``func`` imports its module only when run, so
``rtrate --help`` stays fast and optional extras (matplotlib) load only when needed.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

Registrar = Callable[["argparse._SubParsersAction[argparse.ArgumentParser]"], None]


def _simulate(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from rtrate.sim import cli as sim_cli

    p = sub.add_parser("simulate", help="physics simulation: CAN log plus ground truth")
    sim_cli.add_arguments(p)
    p.set_defaults(func=sim_cli.run)


REGISTRARS: list[Registrar] = []
