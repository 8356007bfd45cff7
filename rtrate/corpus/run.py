"""`rtrate corpus run`: every log of a corpus through replay on Dask, one task per log.

The default is a LocalCluster of worker processes on this machine (one thread each: the
replay is CPU-bound Python), bound to 127.0.0.1 with no dashboard; ``--scheduler
tcp://host:8786`` uses an existing cluster instead, whose workers must see the inputs and
RUN_DIR under the same paths and run the same rtrate version. A worker that dies has its
logs re-run on another (Dask reschedules them); a log that kills three workers becomes a
failed row. Results already in RUN_DIR for the same (input sha256, config hash, rtrate
version) are not replayed again, so an interrupted run resumes. The table is written
once, at the end, under temporary names renamed when complete.

    RUN_DIR/summary.parquet, summary.csv   one row per log (rtrate.corpus.table)
    RUN_DIR/run.json                       the run: version, config hash and values, counts
    RUN_DIR/results/<key>.json             one log's result (the resume marker)
    RUN_DIR/outputs/<key>.log.gz, .csv.gz  the frames rtrate sends and replay's CSV
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from rtrate import __version__
from rtrate.config.model import Config
from rtrate.corpus.deps import require
from rtrate.corpus.discover import LogInput, discover
from rtrate.corpus.keys import PARTIAL_MARK, canonical_config, config_hash, partial_name
from rtrate.corpus.progress import CorpusProgress
from rtrate.corpus.table import table_rows, write_table
from rtrate.corpus.task import OUTPUTS_DIR, RESULTS_DIR, LogJob, TaskResult, process_log
from rtrate.errors import RtrateError, UsageError

MANIFEST_NAME = "run.json"
_LOCK_NAME = ".lock"
_DASK_LOGGERS = ("distributed", "tornado", "asyncio", "bokeh")


@dataclass(frozen=True, slots=True)
class RunReport:
    """What a corpus run did."""

    run_dir: Path
    logs: int
    ok: int
    failed: int
    cached: int
    duplicates: int
    sensor_frames: int  # of the logs replayed in this run (cached ones left out)
    processing_s: float  # first task submitted to last result
    workers: int
    parquet: Path
    csv: Path

    def format(self) -> str:
        """A short human summary."""
        rate = self.sensor_frames / self.processing_s if self.processing_s > 0 else 0.0
        return "\n".join([
            (f"corpus run: {self.logs} logs: {self.ok} ok ({self.cached} found in RUN_DIR), "
            f"{self.failed} failed, {self.duplicates} duplicates"),
            (f"  {self.sensor_frames:,} sensor frames replayed in {self.processing_s:.1f} s "
            f"on {self.workers} workers ({rate:,.0f} frames/s)"),
            f"  table: {self.parquet} and {self.csv.name}",
        ])


def run_corpus(
    inputs: Sequence[str], run_dir: Path, config: Config, *,
    scheduler: str | None = None, workers: int | None = None,
    progress: TextIO | None = None, debug: bool = False,
) -> RunReport:
    """Replay every log ``inputs`` name into ``run_dir`` and write the table."""
    from rtrate.pipeline.pipeline import Pipeline

    if scheduler is not None and workers is not None:
        raise UsageError("--scheduler and --workers exclude each other (the cluster has its own)")
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: expected 1 or more")
    if scheduler is not None and "://" not in scheduler:
        raise UsageError(f"--scheduler {scheduler}: expected an address like tcp://host:8786")
    run_dir = run_dir.absolute()
    logs = discover(inputs, exclude=[run_dir])
    Pipeline(config)  # a config or DBC error ends the run here (exit 78), not in every task
    cfg_hash = config_hash(config)
    run_dir.mkdir(parents=True, exist_ok=True)
    started = datetime.now(UTC)
    with _run_lock(run_dir):
        jobs = [LogJob(str(log.path), str(log.truth) if log.truth else None, str(run_dir),
                       config, cfg_hash, __version__) for log in logs]
        with _client(scheduler, workers, debug) as client:
            n_workers = len(client.scheduler_info().get("workers", {}))
            results, processing_s = _execute(client, jobs, progress)
        rows = table_rows([(job.input_path, results[i][0], results[i][1])
                           for i, job in enumerate(jobs)])
        parquet, csv_path = write_table(run_dir, rows)
        ok = sum(r["status"] == "ok" for r in rows)
        cached = sum(1 for i in range(len(jobs)) if results[i][2])
        frames = sum(int(results[i][0].get("sensor_frames") or 0)
                     for i in range(len(jobs)) if not results[i][2])
        report = RunReport(run_dir, len(rows), ok, len(rows) - ok, cached,
                           sum(r["duplicate_of"] is not None for r in rows), frames,
                           processing_s, n_workers, parquet, csv_path)
        _write_manifest(run_dir, config, cfg_hash, inputs, logs, report, started)
        _remove_leftovers(run_dir)
    return report


def _run_on_worker(job: LogJob) -> tuple[TaskResult, str | None]:
    """The Dask task: one log, and the address of the worker that ran it."""
    result = process_log(job)
    try:
        from distributed import get_worker

        address: str | None = get_worker().address
    except (ImportError, ValueError):  # called outside a worker
        address = None
    return result, address


def _execute(
    client: Any, jobs: list[LogJob], progress: TextIO | None,
) -> tuple[dict[int, tuple[dict[str, Any], str | None, bool]], float]:
    """Submit one task per log, gather (row, worker, cached) by job index as they finish."""
    distributed = require("distributed")
    token = uuid.uuid4().hex[:12]  # a fresh key per run: never a result held from another
    keys = [f"rtrate-log-{token}-{i:06d}" for i in range(len(jobs))]
    meter = CorpusProgress(progress, len(jobs)) if progress else None
    t0 = time.perf_counter()
    futures = client.map(_run_on_worker, jobs, key=keys, pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    results: dict[int, tuple[dict[str, Any], str | None, bool]] = {}
    frames = failed = cached_count = 0
    for future in distributed.as_completed(futures):
        i = index[future.key]
        try:
            task, worker = future.result()
            results[i] = (task.row, worker, task.cached)
        except distributed.KilledWorker as err:
            results[i] = (_lost_row(jobs[i], f"the worker running it died {_deaths(err)} "
                                    "(killed, or out of memory); not kept: a re-run tries "
                                    "again"), None, False)
        except (OSError, TimeoutError, distributed.CancelledError) as err:
            raise RtrateError(f"lost the Dask cluster during the run ({type(err).__name__}: "
                              f"{err}); the results so far are kept in the run directory, "
                              "run the same command again to resume") from err
        future.release()
        row, _, cached = results[i]
        failed += row.get("status") != "ok"
        cached_count += cached
        if not cached:
            frames += int(row.get("sensor_frames") or 0)
        if meter:
            meter.update(len(results), failed, cached_count, frames, time.perf_counter() - t0)
    if meter:
        meter.finish()
    return results, time.perf_counter() - t0


def _deaths(err: Exception) -> str:
    try:
        text = str(err)
    except Exception:  # noqa: BLE001 - a message that cannot be rendered is no reason to stop
        text = ""
    return "too many times" if not text else f"too many times ({text})"


def _lost_row(job: LogJob, reason: str) -> dict[str, Any]:
    return {"input_path": job.input_path, "status": "failed", "reason": reason,
            "rtrate_version": job.version, "config_hash": job.config_hash,
            "estimator": job.config.estimator.kind, "truth_path": job.truth_path}


@contextlib.contextmanager
def _client(scheduler: str | None, workers: int | None, debug: bool) -> Iterator[Any]:
    """A Dask client on the given scheduler, or on a LocalCluster on 127.0.0.1."""
    distributed = require("distributed")
    level = logging.DEBUG if debug else logging.ERROR
    saved = {name: logging.getLogger(name).level for name in _DASK_LOGGERS}
    for name in _DASK_LOGGERS:
        logging.getLogger(name).setLevel(level)
    try:
        with contextlib.ExitStack() as stack:
            if scheduler is None:
                n = workers or len(os.sched_getaffinity(0))
                try:
                    # no dashboard; the scheduler's HTTP server (health routes) is still
                    # started, so it gets a free port on loopback instead of 8787
                    cluster = stack.enter_context(distributed.LocalCluster(
                        n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None,
                        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                        silence_logs=False if debug else logging.ERROR))
                except (OSError, RuntimeError, TimeoutError) as err:
                    raise RtrateError(f"cannot start the local Dask cluster of {n} workers: "
                                      f"{err}") from err
                client = stack.enter_context(distributed.Client(cluster))
            else:
                try:
                    client = stack.enter_context(distributed.Client(scheduler, timeout="30s"))
                except ValueError as err:
                    raise UsageError(f"--scheduler {scheduler}: {err}") from err
                except (OSError, TimeoutError) as err:
                    raise RtrateError(f"cannot reach the Dask scheduler at {scheduler}: "
                                      f"{err}") from err
            yield client
    finally:
        for name, old in saved.items():
            logging.getLogger(name).setLevel(old)


@contextlib.contextmanager
def _run_lock(run_dir: Path) -> Iterator[None]:
    """Hold RUN_DIR/.lock: two runs writing one table would mix their rows."""
    with open(run_dir / _LOCK_NAME, "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            raise UsageError(f"{run_dir}: another `rtrate corpus run` is using this "
                             "directory") from err
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _write_manifest(run_dir: Path, config: Config, cfg_hash: str, inputs: Sequence[str],
                    logs: list[LogInput], report: RunReport, started: datetime) -> None:
    manifest = {
        "rtrate_version": __version__, "config_hash": cfg_hash,
        "config_source": str(config.source) if config.source else None,
        "estimator": config.estimator.kind, "config": canonical_config(config),
        "inputs": list(inputs), "logs": len(logs), "ok": report.ok, "failed": report.failed,
        "cached": report.cached, "duplicates": report.duplicates,
        "sensor_frames_replayed": report.sensor_frames, "processing_s": report.processing_s,
        "workers": report.workers, "started_utc": started.isoformat(timespec="seconds"),
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    final = run_dir / MANIFEST_NAME
    tmp = partial_name(final)
    try:
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def read_manifest(run_dir: Path) -> dict[str, Any]:
    """RUN_DIR/run.json, or {} when absent or unreadable."""
    try:
        data = json.loads((run_dir / MANIFEST_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _remove_leftovers(run_dir: Path) -> None:
    """Temporary files of tasks that died (every task of this run has finished)."""
    for sub in (RESULTS_DIR, OUTPUTS_DIR, "."):
        folder = run_dir / sub
        if folder.is_dir():
            for path in folder.iterdir():
                if PARTIAL_MARK in path.name:
                    path.unlink(missing_ok=True)
