"""The options the offline commands share: ``--config``, ``--estimator``; checked number types."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from rtrate.config.model import BUNDLED_CONFIG_PATH, ESTIMATORS, Config, load_config


def add_config_argument(p: argparse.ArgumentParser, *, estimator: bool = False) -> None:
    """``--config FILE`` (default: the bundled config) and, if asked, ``--estimator KIND``."""
    p.add_argument(
        "--config", metavar="FILE",
        help=f"YAML configuration (default: the bundled {BUNDLED_CONFIG_PATH.name})",
    )
    if estimator:
        p.add_argument("--estimator", choices=ESTIMATORS, help="override estimator.kind")


def config_from_args(args: argparse.Namespace) -> Config:
    """The config ``--config`` names (or the bundled one), with ``--estimator`` applied."""
    path = Path(args.config) if args.config else BUNDLED_CONFIG_PATH
    config = load_config(path)
    estimator = getattr(args, "estimator", None)
    if estimator:
        config = replace(config, estimator=replace(config.estimator, kind=estimator))
    return config


def seed(text: str) -> int:
    """argparse type of ``--seed``: an integer 0 ≤ N < 2**64 (numpy's seeds are non-negative)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= value < 2**64:
        raise argparse.ArgumentTypeError(f"expected an integer from 0 to 2**64 - 1, got {text}")
    return value


def real_in(lo: float, hi: float, unit: str, *, lo_open: bool = False) -> Callable[[str], float]:
    """argparse type of a finite number in [lo, hi] (``lo_open``: lo excluded), in ``unit``."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {unit}, got {text!r}") from None
        too_low = value < lo or (lo_open and value == lo)
        if not math.isfinite(value) or too_low or value > hi:
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(f"expected a number in {left}{lo:g}, {hi:g}] {unit}, "
                                             f"got {text}")
        return value
    return parse
