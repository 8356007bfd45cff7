"""The run's table: one row per input log, as Parquet (pyarrow) and CSV in RUN_DIR.

Rows are sorted by input path and the columns are fixed (rejections by verdict and
BRAKE_RATE outputs by status each get one column per kind, 0 when none), so two runs over
the same corpus give tables that compare column by column; only ``wall_time_s``,
``cpu_time_s`` and ``worker`` differ from run to run. A log whose content equals an earlier one's (same
sha256) names it in ``duplicate_of``. Counts of a failed log are empty (null), not 0.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from rtrate.corpus.deps import require
from rtrate.corpus.keys import partial_name
from rtrate.errors import RtrateError, UsageError
from rtrate.matrix.decode import Verdict
from rtrate.values import RateStatus

PARQUET_NAME = "summary.parquet"
CSV_NAME = "summary.csv"
RUN_TO_RUN_COLUMNS = ("wall_time_s", "cpu_time_s", "worker")  # vary from run to run

REJECTIONS = tuple(v.value for v in Verdict if v not in (Verdict.VALID, Verdict.IGNORED)) + (
    "implausible_p_i", "unpaired_pd")
STATUSES = tuple(s.name for s in RateStatus)

_S, _I, _F = "string", "int64", "float64"
_HEAD: tuple[tuple[str, str], ...] = (
    ("input_path", _S), ("input_size_bytes", _I), ("input_sha256", _S), ("duplicate_of", _S),
    ("status", _S), ("reason", _S),
    ("frames_read", _I), ("sensor_frames", _I), ("accepted", _I), ("bad_lines", _I),
    ("first_bad_line", _S), ("dropped_by_kernel", _I),
)
_MIDDLE: tuple[tuple[str, str], ...] = (
    ("diag_frames", _I), ("availability", _F), ("peak_abs_rate_kpa_s", _F),
    ("filter_resets", _I), ("estimate_restarts", _I), ("health_bits", _I), ("health_flags", _S),
    ("t_first_s", _F), ("t_last_s", _F), ("duration_s", _F),
    ("wall_time_s", _F), ("cpu_time_s", _F), ("worker", _S),
    ("rtrate_version", _S), ("config_hash", _S), ("estimator", _S),
    ("output_log", _S), ("output_csv", _S), ("output_sha256", _S),
    ("truth_path", _S), ("truth_sha256", _S),
)


def accuracy_columns() -> tuple[tuple[str, str], ...]:
    """``acc_<field>`` for each figure of rtrate.analysis.evaluate.Accuracy."""
    from rtrate.analysis.evaluate import Accuracy

    return tuple((f"acc_{f.name}", _I if f.type in (int, "int") else _F)
                 for f in dataclasses.fields(Accuracy)) + (("accuracy_note", _S),)


def columns(extra_rejections: Iterable[str] = ()) -> tuple[tuple[str, str], ...]:
    """Column names and types; rejection kinds beyond the known ones get a column too."""
    rejections = REJECTIONS + tuple(sorted(set(extra_rejections) - set(REJECTIONS)))
    return (_HEAD + tuple((f"rej_{r}", _I) for r in rejections)
            + tuple((f"out_{s}", _I) for s in STATUSES) + _MIDDLE + accuracy_columns())


def table_rows(results: Sequence[tuple[str, dict[str, Any], str | None]]) -> list[dict[str, Any]]:
    """Flat rows from (input path, result, worker), sorted by input path."""
    rows = []
    first_of: dict[str, str] = {}
    for path, result, worker in sorted(results, key=lambda r: r[0]):
        row = flat_row(path, result, worker)
        sha = row["input_sha256"]
        if sha:
            original = first_of.setdefault(sha, path)
            row["duplicate_of"] = original if original != path else None
        rows.append(row)
    return rows


def flat_row(path: str, result: dict[str, Any], worker: str | None) -> dict[str, Any]:
    """One table row of a task's result, its reasons naming ``path`` (the task may have run
    on an identical copy under another name)."""
    ok = result.get("status") == "ok"
    row: dict[str, Any] = {name: result.get(name) for name, _ in _HEAD + _MIDDLE}
    row["input_path"], row["worker"], row["duplicate_of"] = path, worker, None
    source = str(result.get("input_path") or path)
    for name in ("reason", "first_bad_line", "accuracy_note"):
        text = result.get(name)
        row[name] = text.replace(source, path) if isinstance(text, str) else text
    rejections = result.get("rejections") or {}
    for kind in set(REJECTIONS) | set(rejections):
        row[f"rej_{kind}"] = int(rejections.get(kind, 0)) if ok else None
    outputs = result.get("outputs_by_status") or {}
    for status in STATUSES:
        row[f"out_{status}"] = int(outputs.get(status, 0)) if ok else None
    figures = result.get("accuracy") or {}
    for name, _ in accuracy_columns():
        if name.startswith("acc_"):
            row[name] = figures.get(name.removeprefix("acc_"))
    row["accuracy_note"] = row["accuracy_note"] or ""
    return row


def write_table(run_dir: Path, rows: list[dict[str, Any]]) -> tuple[Path, Path]:
    """Write ``summary.parquet`` and ``summary.csv`` (each via a temporary name)."""
    pa = require("pyarrow")
    pq = require("pyarrow.parquet")
    extra = {k.removeprefix("rej_") for row in rows for k in row if k.startswith("rej_")}
    cols = columns(extra)
    schema = pa.schema([(name, getattr(pa, kind)()) for name, kind in cols])
    table = pa.Table.from_pylist([{name: row.get(name) for name, _ in cols} for row in rows],
                                 schema=schema)
    parquet, csv_path = run_dir / PARQUET_NAME, run_dir / CSV_NAME
    tmp = partial_name(parquet)
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, parquet)
    finally:
        tmp.unlink(missing_ok=True)
    text = io.StringIO(newline="")
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(name for name, _ in cols)
    for row in rows:
        writer.writerow(_csv_value(row.get(name)) for name, _ in cols)
    tmp = partial_name(csv_path)
    try:
        tmp.write_text(text.getvalue(), encoding="utf-8")
        os.replace(tmp, csv_path)
    finally:
        tmp.unlink(missing_ok=True)
    return parquet, csv_path


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def read_table(run_dir: Path) -> list[dict[str, Any]]:
    """The rows of a finished run's ``summary.parquet``."""
    path = run_dir / PARQUET_NAME
    if not path.is_file():
        raise UsageError(f"{run_dir}: no {PARQUET_NAME} (not a finished `rtrate corpus run` "
                         "directory?)")
    pq = require("pyarrow.parquet")
    try:
        rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    except Exception as err:  # third-party boundary: pyarrow's errors have no common base
        raise RtrateError(f"{path}: cannot read the table: {type(err).__name__}: {err}") from err
    return rows
