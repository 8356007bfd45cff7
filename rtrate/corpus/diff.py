"""`rtrate corpus diff RUN_A RUN_B`: per log, did a published frame change, and how.

Logs are matched by input path. Per log the verdict is one of

    identical         same output log bytes, same summary
    within_tolerance  only RATE_DpDt values changed, none by more than the tolerance
    differs           anything else changed (below), or the log failed in one run only
    only_in_a/b       the log is in one run's table only

What counts: every BRAKE_RATE frame (replay's CSV of them, compared row by row: time,
status, RATE_DpDt, pressure, temperature, inputs), the rejection counts by verdict, the
frame counts, the health flags seen and the filter resets (from RTRATE_DIAG), and
ok/failed. RTRATE_DIAG frames whose only change is in their other values (Reynolds number,
time constant, filter internals, which follow the estimate) make a log differ from
identical but are within any tolerance; they are noted. The run passes (exit 0) when
no log differs beyond the tolerance and none is in one run only.
"""

from __future__ import annotations

import csv
import gzip
import math
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rtrate.corpus.run import read_manifest
from rtrate.corpus.table import read_table
from rtrate.errors import RtrateError

IDENTICAL, WITHIN, DIFFERS, ONLY_A, ONLY_B = (
    "identical", "within_tolerance", "differs", "only_in_a", "only_in_b")
_SUMMARY_COLUMNS = ("frames_read", "sensor_frames", "accepted", "bad_lines", "dropped_by_kernel",
                    "health_flags", "filter_resets", "estimate_restarts")
_RATE = "dpdt_kpa_s"


@dataclass(slots=True)
class LogDiff:
    """How one log's result changed from RUN_A to RUN_B."""

    input_path: str
    verdict: str
    notes: list[str] = field(default_factory=list)
    frames_a: int | None = None  # BRAKE_RATE frames
    frames_b: int | None = None
    differing_frames: int = 0
    first_index: int | None = None  # 0-based among the BRAKE_RATE frames
    first_t_s: float | None = None
    first_a: str = ""
    first_b: str = ""
    max_abs_delta_rate_kpa_s: float = 0.0
    status_changes: dict[str, int] = field(default_factory=dict)
    rejection_changes: dict[str, list[int | None]] = field(default_factory=dict)

    def format(self) -> str:
        """One or two human lines."""
        if self.verdict in (ONLY_A, ONLY_B):
            return f"{self.input_path}: only in RUN_{self.verdict[-1].upper()}"
        parts = []
        if self.differing_frames:
            parts.append(f"{self.differing_frames} of {self.frames_a}/{self.frames_b} BRAKE_RATE "
                         f"frames differ, first #{self.first_index} at t = {self.first_t_s} s "
                         f"({self.first_a} → {self.first_b}); max |ΔRATE_DpDt| "
                         f"{self.max_abs_delta_rate_kpa_s:g} kPa/s")
        if self.status_changes:
            parts.append("status " + ", ".join(f"{k} ×{v}" for k, v in
                                               sorted(self.status_changes.items())))
        if self.rejection_changes:
            parts.append("rejections " + ", ".join(f"{k} {a} → {b}" for k, (a, b) in
                                                   sorted(self.rejection_changes.items())))
        parts += self.notes
        return f"{self.input_path}: {self.verdict}: " + "; ".join(parts)


@dataclass(slots=True)
class RunDiff:
    """Every log's :class:`LogDiff`, the config changes and the verdict of the run."""

    run_a: str
    run_b: str
    tolerance_kpa_s: float
    logs: list[LogDiff]
    config_changes: list[str]

    @property
    def passes(self) -> bool:
        """True when no log differs beyond the tolerance and none is in one run only."""
        return all(d.verdict in (IDENTICAL, WITHIN) for d in self.logs)

    def counts(self) -> dict[str, int]:
        """Logs per verdict."""
        found = Counter(d.verdict for d in self.logs)
        return {v: found.get(v, 0) for v in (IDENTICAL, WITHIN, DIFFERS, ONLY_A, ONLY_B)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"run_a": self.run_a, "run_b": self.run_b, "tolerance_kpa_s": self.tolerance_kpa_s,
                "passes": self.passes, "counts": self.counts(),
                "config_changes": self.config_changes,
                "logs": [asdict(d) for d in self.logs if d.verdict != IDENTICAL]}

    def format(self) -> str:
        """The human report."""
        c = self.counts()
        lines = [(f"corpus diff {self.run_a} → {self.run_b} "
                 f"(tolerance {self.tolerance_kpa_s:g} kPa/s)")]
        lines += [f"  config: {change}" for change in self.config_changes]
        lines.append(f"  {len(self.logs)} logs: {c[IDENTICAL]} identical, {c[WITHIN]} within "
                     f"tolerance, {c[DIFFERS]} differ, {c[ONLY_A]} only in RUN_A, "
                     f"{c[ONLY_B]} only in RUN_B")
        lines += [f"  {d.format()}" for d in self.logs if d.verdict != IDENTICAL]
        beyond = c[DIFFERS] + c[ONLY_A] + c[ONLY_B]
        lines.append("result: nothing differs beyond the tolerance" if self.passes else
                     f"result: {beyond} logs differ beyond the tolerance")
        return "\n".join(lines)


def diff_runs(run_a: Path, run_b: Path, tolerance_kpa_s: float = 0.0) -> RunDiff:
    """Compare two finished runs log by log."""
    rows_a = {r["input_path"]: r for r in read_table(run_a)}
    rows_b = {r["input_path"]: r for r in read_table(run_b)}
    logs = []
    for path in sorted(rows_a.keys() | rows_b.keys()):
        a, b = rows_a.get(path), rows_b.get(path)
        if a is None:
            logs.append(LogDiff(path, ONLY_B))
        elif b is None:
            logs.append(LogDiff(path, ONLY_A))
        else:
            logs.append(diff_log(run_a, a, run_b, b, tolerance_kpa_s))
    return RunDiff(str(run_a), str(run_b), tolerance_kpa_s, logs,
                   config_changes(read_manifest(run_a), read_manifest(run_b)))


def diff_log(run_a: Path, a: dict[str, Any], run_b: Path, b: dict[str, Any],
             tolerance_kpa_s: float) -> LogDiff:
    """How one log's row and outputs changed."""
    d = LogDiff(a["input_path"], IDENTICAL)
    beyond = changed = False
    if a.get("input_sha256") != b.get("input_sha256"):
        d.notes.append("the input itself changed (another sha256 under this path)")
        beyond = True
    if a["status"] != b["status"] or a["status"] != "ok":
        if a["status"] != b["status"]:
            d.notes.append(f"{a['status']} → {b['status']}: {b['reason'] or a['reason']}")
            d.verdict = DIFFERS
        elif a["reason"] != b["reason"]:
            d.notes.append(f"failed in both, the reason changed: {a['reason']!r} → "
                           f"{b['reason']!r}")
            d.verdict = DIFFERS
        if beyond:
            d.verdict = DIFFERS
        return d
    for kind in sorted({k for k in a.keys() | b.keys() if k.startswith("rej_")}):
        if (a.get(kind) or 0) != (b.get(kind) or 0):
            d.rejection_changes[kind.removeprefix("rej_")] = [a.get(kind), b.get(kind)]
            beyond = True
    for name in _SUMMARY_COLUMNS:
        if a.get(name) != b.get(name):
            d.notes.append(f"{name} {a.get(name)!r} → {b.get(name)!r}")
            beyond = True
    if a.get("output_sha256") != b.get("output_sha256"):
        changed = True
        beyond |= _compare_frames(d, run_a / a["output_csv"], run_b / b["output_csv"],
                                  tolerance_kpa_s)
        if not d.differing_frames:
            d.notes.append("only RTRATE_DIAG frames differ (BRAKE_RATE identical)")
    d.verdict = DIFFERS if beyond else WITHIN if changed else IDENTICAL
    return d


def _compare_frames(d: LogDiff, csv_a: Path, csv_b: Path, tolerance_kpa_s: float) -> bool:
    """Fill ``d`` from the BRAKE_RATE rows of both runs; True if beyond the tolerance."""
    beyond = False
    statuses: Counter[str] = Counter()
    n_a = n_b = 0
    rows_a, rows_b = _csv_rows(csv_a), _csv_rows(csv_b)
    index = 0
    while True:
        ra, rb = next(rows_a, None), next(rows_b, None)
        if ra is None and rb is None:
            break
        n_a += ra is not None
        n_b += rb is not None
        if ra != rb:
            d.differing_frames += 1
            if d.first_index is None:
                d.first_index = index
                d.first_t_s = float((ra or rb or {"t_s": "nan"})["t_s"])
                d.first_a, d.first_b = _describe(ra), _describe(rb)
            if ra is None or rb is None:
                beyond = True
            else:
                if ra["status"] != rb["status"]:
                    statuses[f"{ra['status']}→{rb['status']}"] += 1
                delta = _rate_delta(ra, rb)
                if math.isfinite(delta):
                    d.max_abs_delta_rate_kpa_s = max(d.max_abs_delta_rate_kpa_s, delta)
                others = [k for k in ra if k != _RATE and ra[k] != rb.get(k)]
                if others or not delta <= tolerance_kpa_s:
                    beyond = True
        index += 1
    d.frames_a, d.frames_b = n_a, n_b
    d.status_changes = dict(statuses)
    return beyond


def _rate_delta(ra: dict[str, str], rb: dict[str, str]) -> float:
    """|ΔRATE_DpDt| in kPa/s; 0 when both carry none, inf when only one does."""
    va, vb = ra.get(_RATE, ""), rb.get(_RATE, "")
    if not va and not vb:
        return 0.0
    if not va or not vb:
        return math.inf
    return abs(float(va) - float(vb))


def _describe(row: dict[str, str] | None) -> str:
    if row is None:
        return "no frame"
    rate = row.get(_RATE) or "none"
    return f"{row['status']} {rate} kPa/s"


def _csv_rows(path: Path) -> Iterator[dict[str, str]]:
    """The rows of one compressed replay CSV."""
    try:
        with gzip.open(path, "rt", encoding="ascii", newline="") as fh:
            yield from csv.DictReader(fh)
    except (OSError, EOFError, zlib.error, UnicodeDecodeError, csv.Error) as err:
        raise RtrateError(f"{path}: cannot read the run's BRAKE_RATE CSV: {err}") from err


def config_changes(manifest_a: dict[str, Any], manifest_b: dict[str, Any]) -> list[str]:
    """The config values, estimator and rtrate version that differ between two runs."""
    changes = []
    for key in ("rtrate_version", "estimator"):
        if manifest_a.get(key) != manifest_b.get(key):
            changes.append(f"{key}: {manifest_a.get(key)} → {manifest_b.get(key)}")
    flat_a, flat_b = _flatten(manifest_a.get("config", {})), _flatten(manifest_b.get("config", {}))
    for key in sorted(flat_a.keys() | flat_b.keys()):
        if flat_a.get(key) != flat_b.get(key):
            changes.append(f"{key}: {flat_a.get(key, '(none)')} → {flat_b.get(key, '(none)')}")
    return changes


def _flatten(value: Any, prefix: str = "") -> dict[str, str]:
    if isinstance(value, dict):
        out: dict[str, str] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: str(value)}


__all__ = ["DIFFERS", "IDENTICAL", "ONLY_A", "ONLY_B", "WITHIN", "LogDiff", "RunDiff",
           "config_changes", "diff_log", "diff_runs"]
