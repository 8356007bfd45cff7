"""A small corpus of simulated vehicle logs for the corpus tests (built once per session).

Base logs come from the physics simulator (paper, slow_ramp and abs scenarios, each with
its truth table); longer ones repeat a base log with its timestamps shifted, as a vehicle
recording several brake cycles a few seconds apart; the bad ones are a truncated .gz and
a file of random bytes; one log is a byte copy of another.
"""

from __future__ import annotations

import gzip
import random
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from rtrate.sim.output import meta_path_for, write_log, write_truth_csv, write_truth_meta
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import simulate

REPO = Path(__file__).resolve().parent.parent
_BASE: dict[str, Path] = {}


@dataclass(frozen=True)
class Corpus:
    """Where the corpus lies and its logs by short name."""

    root: Path
    logs: dict[str, Path]

    @property
    def good(self) -> list[str]:
        """Names of the logs that replay (not the corrupt ones)."""
        return [n for n in self.logs if n not in ("truncated", "garbage")]


def base_logs(factory: pytest.TempPathFactory) -> dict[str, Path]:
    """paper, slow_ramp (its first 1.5 s: the slow apply) and abs, simulated once per
    test session (log + truth + sidecar)."""
    if not _BASE:
        where = factory.mktemp("corpus-base")
        for scenario, overrides in (("paper", []), ("slow_ramp", ["duration_s=1.5"]),
                                    ("abs", [])):
            result = simulate(load_scenario(scenario, overrides), 0)
            log, truth = where / f"{scenario}.log", where / f"{scenario}_truth.csv"
            write_log(result, log)
            write_truth_csv(result, truth)
            write_truth_meta(result, meta_path_for(truth))
            _BASE[scenario] = log
    return _BASE


def repeated(source: Path, target: Path, times: int, gap_s: float = 3.0) -> Path:
    """``source`` ``times`` times in a row, each copy shifted to start ``gap_s`` after the
    last one ended (a gap longer than timing.timestamp_jump_s: the pipeline restarts)."""
    lines = source.read_text(encoding="ascii").splitlines()
    stamps = [float(line[1:line.index(")")]) for line in lines]
    span = stamps[-1] - stamps[0] + gap_s
    out = []
    for k in range(times):
        for t, line in zip(stamps, lines, strict=True):
            out.append(f"({t + k * span:.6f}){line[line.index(')') + 1:]}\n")
    text = "".join(out)
    if target.name.endswith(".gz"):
        with gzip.GzipFile(target, "wb", mtime=0) as fh:
            fh.write(text.encode("ascii"))
    else:
        target.write_text(text, encoding="ascii")
    return target


def with_truth(source: Path, target: Path) -> Path:
    """Copy a base log with its truth table and sidecar under ``target``'s name."""
    shutil.copyfile(source, target)
    truth = source.with_name(source.stem + "_truth.csv")
    target_truth = target.with_name(target.stem + "_truth.csv")
    shutil.copyfile(truth, target_truth)
    shutil.copyfile(meta_path_for(truth), meta_path_for(target_truth))
    return target


def build_corpus(root: Path, factory: pytest.TempPathFactory, *, big: int = 30) -> Corpus:
    """The test corpus under ``root``: 9 logs in vehicle directories, plus files that are
    not logs (a README, a hidden file) that discovery must leave out."""
    base = base_logs(factory)
    for d in ("v01", "v02", "v03", "v04", "bad"):
        (root / d).mkdir(parents=True, exist_ok=True)
    logs = {
        "paper": with_truth(base["paper"], root / "v01" / "paper.log"),
        "slow": with_truth(base["slow_ramp"], root / "v01" / "slow.log"),
        "abs": with_truth(base["abs"], root / "v04" / "abs.log"),
        "paper_x6": repeated(base["paper"], root / "v02" / "paper_x6.log", 6),
        "slow_x3": repeated(base["slow_ramp"], root / "v02" / "slow_x3.log.gz", 3),
        "big": repeated(base["abs"], root / "v03" / "abs_big.log.gz", big),
        "copy": root / "v03" / "paper_copy.log",
    }
    shutil.copyfile(logs["paper"], logs["copy"])
    whole = gzip.compress(logs["paper_x6"].read_bytes(), mtime=0)
    truncated = root / "bad" / "truncated.log.gz"
    truncated.write_bytes(whole[: len(whole) // 2])
    garbage = root / "bad" / "garbage.log"
    garbage.write_bytes(random.Random(7).randbytes(20_000))
    logs["truncated"], logs["garbage"] = truncated, garbage
    (root / "v01" / "README.txt").write_text("not a log\n")
    (root / "v02" / ".hidden.log").write_text("not read\n")
    return Corpus(root, logs)
