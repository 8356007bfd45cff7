"""One log of a corpus: replay it, keep its outputs, summarise it in one row.

Deterministic and idempotent: the outputs are named by the result key (input sha256,
config hash, rtrate version), so two workers running the same log write the same bytes
to the same names; every file is written under a temporary name (host and pid in it) and
renamed once complete, the result JSON last, so a worker killed at any point leaves no
file under a final name that is not whole, and the result JSON's presence means the
outputs are there. A log whose result is already in RUN_DIR is not replayed again.

Nothing here imports Dask: a worker calls :func:`process_log` and the run gathers its
:class:`TaskResult`.

What a row says beyond :class:`rtrate.replay.ReplaySummary`:

    availability         VALID or DEGRADED BRAKE_RATE frames / those with a measurement
    peak_abs_rate_kpa_s  max |RATE_DpDt| over the VALID and DEGRADED frames
    health_bits          OR of DIAG_Health over the RTRATE_DIAG page-0 frames: the flags
                         as the bus carried them, one snapshot per diag period (100 ms), so
                         a flag set for less than that may not show
    filter_resets        page-0 frames where HEALTH_FILTER_RESET rises: a lower bound, for
                         the same reason (a reset re-converges within a few ms)
    estimate_restarts    times BRAKE_RATE went back to VALID or DEGRADED after INITIALISING
                         or INVALID_INPUT, having published before: exact, from every frame
                         (each pipeline restart after a timestamp jump, each outage of the
                         inputs; a Kalman reset without an outage is not one)
    t_first_s, t_last_s  the first and last BRAKE_RATE timestamps; duration_s between them
"""

from __future__ import annotations

import csv
import gzip
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from rtrate import __version__, values
from rtrate.config.model import Config
from rtrate.corpus.keys import partial_name, result_key, sha256_file
from rtrate.errors import ConfigError, DbcError, RtrateError

RESULTS_DIR = "results"
OUTPUTS_DIR = "outputs"
PUBLISHED = ("VALID", "DEGRADED")
_INTERRUPTIONS = ("INITIALISING", "INVALID_INPUT")
HEALTH_FLAGS: dict[int, str] = {
    getattr(values, name): name.removeprefix("HEALTH_")
    for name in sorted(dir(values)) if name.startswith("HEALTH_")
}
_GZIP_LEVEL = 6
_COPY_BYTES = 1 << 20


@dataclass(frozen=True, slots=True)
class LogJob:
    """What a worker needs for one log (paths must be the same on every worker)."""

    input_path: str
    truth_path: str | None
    run_dir: str
    config: Config
    config_hash: str
    version: str  # the client's rtrate version; a worker with another one refuses


@dataclass(frozen=True, slots=True)
class TaskResult:
    """One log's row; ``cached`` when it was found in RUN_DIR, not computed."""

    row: dict[str, Any]
    cached: bool = False


class _Failed(Exception):
    """A log that cannot be replayed; ``cache`` when the reason is the log's own content."""

    def __init__(self, reason: str, *, cache: bool) -> None:
        super().__init__(reason)
        self.reason, self.cache = reason, cache


def process_log(job: LogJob) -> TaskResult:
    """Replay one log into RUN_DIR, or find its result there; never raises for the log's sake."""
    started, cpu_started = time.perf_counter(), time.thread_time()
    row: dict[str, Any] = {
        "input_path": job.input_path, "input_size_bytes": None, "input_sha256": None,
        "status": "failed", "reason": "", "rtrate_version": job.version,
        "config_hash": job.config_hash, "estimator": job.config.estimator.kind,
        "truth_path": job.truth_path, "truth_sha256": None,
    }
    cache = False
    try:
        if __version__ != job.version:
            raise _Failed(f"the worker runs rtrate {__version__}, the client {job.version}: "
                          "install the same version on every worker", cache=False)
        try:
            row["input_size_bytes"] = os.stat(job.input_path).st_size
            row["input_sha256"] = sha256_file(Path(job.input_path))
            if job.truth_path:
                row["truth_sha256"] = sha256_file(Path(job.truth_path))
        except OSError as err:
            raise _Failed(f"{err.filename}: cannot read: {err.strerror}", cache=False) from err
        key = result_key(row["input_sha256"], job.config_hash, job.version)
        found = _cached_result(Path(job.run_dir), key, row["truth_sha256"])
        if found is not None:
            return TaskResult(found, cached=True)
        row.update(_replay_into(job, key))
        row["status"] = "ok"
    except _Failed as failure:
        row["reason"], cache = failure.reason, failure.cache
    except Exception as err:  # noqa: BLE001 - a bug must fail the row, not the whole run
        row["reason"] = f"internal error: {type(err).__name__}: {err}"
    row["wall_time_s"] = time.perf_counter() - started
    row["cpu_time_s"] = time.thread_time() - cpu_started  # this task's own CPU time
    if row["status"] == "ok" or cache:
        key = result_key(row["input_sha256"], job.config_hash, job.version)
        try:
            _write_result(Path(job.run_dir), key, row)
        except OSError as err:  # RUN_DIR full or not writable from this worker
            row.update(status="failed", reason=f"cannot write the result into {job.run_dir}: "
                                               f"{err.strerror or err}")
    return TaskResult(row)


def _replay_into(job: LogJob, key: str) -> dict[str, Any]:
    """Replay into a local scratch directory, then compress the outputs into RUN_DIR."""
    from rtrate.replay import replay

    run_dir = Path(job.run_dir)
    scratch = Path(tempfile.mkdtemp(prefix=f"rtrate-corpus-{key[:12]}-"))
    try:
        out_log, out_csv = scratch / "out.log", scratch / "out.csv"
        try:
            summary = replay(Path(job.input_path), job.config, output=out_log, csv_path=out_csv)
        except (ConfigError, DbcError) as err:  # the worker's environment, not the log
            raise _Failed(f"configuration on the worker: {err}", cache=False) from err
        except RtrateError as err:
            raise _Failed(str(err), cache=True) from err
        except OSError as err:
            raise _Failed(f"{err.filename or job.input_path}: {err.strerror or err}",
                          cache=False) from err
        if summary.stopped is not None:  # cut or unreadable beyond some point: not the whole log
            raise _Failed(f"{job.input_path}: cannot read to its end ({summary.frames_read} "
                          f"frames read): {summary.stopped}", cache=True)
        if summary.frames_read == 0:
            first = (f"; first: {_clip(summary.bad_line_reports[0])}"
                     if summary.bad_line_reports else "")
            raise _Failed(f"{job.input_path}: no CAN frame in the log ({summary.bad_lines} "
                          f"malformed lines{first})", cache=True)
        fields: dict[str, Any] = {
            "frames_read": summary.frames_read, "sensor_frames": summary.sensor_frames,
            "accepted": summary.accepted, "bad_lines": summary.bad_lines,
            "first_bad_line": _clip(summary.bad_line_reports[0]) if summary.bad_line_reports else "",
            "dropped_by_kernel": summary.dropped_by_kernel,
            "rejections": dict(sorted(summary.rejections.items())),
            "outputs_by_status": dict(summary.outputs_by_status),
            "diag_frames": summary.diag_frames, "estimator": summary.estimator,
        }
        fields.update(_diag_health(out_log, job.config))
        fields.update(_estimate_figures(out_csv))
        if job.truth_path:
            fields.update(_accuracy(out_csv, Path(job.truth_path)))
        log_name, csv_name = f"{OUTPUTS_DIR}/{key}.log.gz", f"{OUTPUTS_DIR}/{key}.csv.gz"
        fields["output_sha256"] = _compress_into(out_log, run_dir / log_name)
        _compress_into(out_csv, run_dir / csv_name)
        fields["output_log"], fields["output_csv"] = log_name, csv_name
        return fields
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def result_path(run_dir: Path, key: str, truth_sha256: str | None) -> Path:
    """Where one result is kept: by its key, and by its truth table when it has one (the
    same log with and without a truth beside it has two results, sharing the outputs)."""
    truth = f"-truth-{truth_sha256[:16]}" if truth_sha256 else ""
    return run_dir / RESULTS_DIR / f"{key}{truth}.json"


def _cached_result(run_dir: Path, key: str, truth_sha256: str | None) -> dict[str, Any] | None:
    """The row stored for ``key``, if it is whole and still true (same truth, outputs there)."""
    path = result_path(run_dir, key, truth_sha256)
    try:
        row = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(row, dict) or row.get("truth_sha256") != truth_sha256:
        return None
    if row.get("status") == "ok" and not all(
            (run_dir / str(row.get(k))).is_file() for k in ("output_log", "output_csv")):
        return None
    return row


def _write_result(run_dir: Path, key: str, row: dict[str, Any]) -> None:
    _atomic_write(result_path(run_dir, key, row["truth_sha256"]),
                  (json.dumps(row, sort_keys=True, indent=1) + "\n").encode("utf-8"))


def _atomic_write(final: Path, data: bytes) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_name(final)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def _compress_into(source: Path, final: Path) -> str:
    """gzip ``source`` to ``final`` (no name, mtime 0: the same bytes every time) via a
    temporary name; returns the sha256 of the uncompressed bytes."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_name(final)
    digest = hashlib.sha256()
    try:
        with open(source, "rb") as src, open(tmp, "wb") as raw, gzip.GzipFile(
                filename="", mode="wb", fileobj=raw, compresslevel=_GZIP_LEVEL, mtime=0) as gz:
            while chunk := src.read(_COPY_BYTES):
                digest.update(chunk)
                gz.write(chunk)
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    return digest.hexdigest()


@lru_cache(maxsize=8)
def _diag_signals(dbc_path: Path, message: str) -> tuple[bytes, Any, Any]:
    """The candump id tag of RTRATE_DIAG and its DIAG_Page and DIAG_Health signals."""
    from rtrate.matrix.layout import compile_message, load_dbc

    layout = compile_message(load_dbc(dbc_path), message)
    tag = f" {layout.frame_id:{'08X' if layout.is_extended else '03X'}}#".encode("ascii")
    return tag, layout.signal("DIAG_Page"), layout.signal("DIAG_Health")


def _diag_health(out_log: Path, config: Config) -> dict[str, Any]:
    """The health flags and FILTER_RESET rises seen on the page-0 RTRATE_DIAG frames."""
    tag, page_signal, health_signal = _diag_signals(config.can.dbc_path, config.can.diag.message)
    seen = previous = resets = 0
    reset_bit = values.HEALTH_FILTER_RESET
    with open(out_log, "rb") as fh:
        for line in fh:
            if tag in line:
                data = bytes.fromhex(line.rsplit(b"#", 1)[1].strip().decode("ascii"))
                if page_signal.raw(data) == 0:
                    bits = health_signal.raw(data)
                    seen |= bits
                    resets += bool(bits & reset_bit and not previous & reset_bit)
                    previous = bits
    return {"health_bits": seen, "health_flags": health_flag_names(seen), "filter_resets": resets}


def _clip(text: str, limit: int = 160) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def health_flag_names(bits: int) -> str:
    """``bits`` as flag names joined by '|' (e.g. ``FILTER_RESET|LAMINAR_LIMIT``)."""
    return "|".join(name for bit, name in sorted(HEALTH_FLAGS.items()) if bits & bit)


def _estimate_figures(out_csv: Path) -> dict[str, Any]:
    """Availability, peak |rate|, restarts and the time span of the BRAKE_RATE frames."""
    measured = published = restarts = 0
    peak = -math.inf
    first = last = None
    has_published = interrupted = False
    with open(out_csv, newline="", encoding="ascii") as fh:
        for row in csv.DictReader(fh):
            t = float(row["t_s"])
            first = t if first is None else first
            last = t
            status = row["status"]
            if status in PUBLISHED:
                restarts += has_published and interrupted
                has_published, interrupted = True, False
            elif status in _INTERRUPTIONS:
                interrupted = True
            if not row["p_d_kpa"]:
                continue  # a keep-alive or marker: no measurement behind it
            measured += 1
            if row["status"] in PUBLISHED:
                published += 1
                if row["dpdt_kpa_s"]:
                    peak = max(peak, abs(float(row["dpdt_kpa_s"])))
    return {
        "availability": published / measured if measured else None,
        "peak_abs_rate_kpa_s": peak if peak > -math.inf else None,
        "estimate_restarts": restarts,
        "t_first_s": first, "t_last_s": last,
        "duration_s": round(last - first, 6) if first is not None and last is not None else 0.0,
    }


def _accuracy(out_csv: Path, truth: Path) -> dict[str, Any]:
    """``rtrate evaluate``'s figures against the truth beside the log (``acc_`` columns)."""
    from rtrate.analysis.evaluate import accuracy, load_estimates, load_truth

    try:
        figures = accuracy(load_estimates(out_csv), load_truth(truth)).to_dict()
    except RtrateError as err:
        return {"accuracy": None, "accuracy_note": str(err)}
    clean = {k: (v if isinstance(v, int) or math.isfinite(v) else None) for k, v in figures.items()}
    return {"accuracy": clean, "accuracy_note": ""}
