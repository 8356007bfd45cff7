"""rtrate corpus on a real Dask cluster: a scheduler and two workers on 127.0.0.1.

The corpus (simulated logs, a truncated .gz, a file of random bytes, a byte copy) goes
through `rtrate corpus run --scheduler`; the worker replaying the largest log is killed
(SIGKILL) while it is at it. The table must come out complete, with that log re-run on
the other worker, no temporary file left in RUN_DIR, and equal to a `--workers 1` run's
(all but the wall time and worker columns). A run diffs empty against itself; after one
config constant changes, the diff names exactly the logs whose replayed output changed.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

from rtrate.cli import main
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.corpus.diff import IDENTICAL, diff_runs
from rtrate.corpus.keys import PARTIAL_MARK, sha256_file
from rtrate.corpus.table import RUN_TO_RUN_COLUMNS, read_table
from rtrate.replay import replay
from tests.corpus_logs import REPO, build_corpus

distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

pytestmark = pytest.mark.slow
LOOPBACK = "127.0.0.1"
_START_TIMEOUT_S = 90.0


@dataclass
class Worker:
    name: str
    process: subprocess.Popen[bytes]
    tmpdir: Path
    address: str = ""


@dataclass
class Cluster:
    address: str
    scheduler: subprocess.Popen[bytes]
    workers: dict[str, Worker]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env.update(extra)
    return env


def _stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=15)


def _wait_for(what: str, ready, timeout_s: float = _START_TIMEOUT_S):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = ready()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    """`dask scheduler` and two `dask worker` processes (one thread, no nanny) on loopback."""
    where = tmp_path_factory.mktemp("dask")
    scheduler_file = where / "scheduler.json"
    started: list[subprocess.Popen[bytes]] = []
    logs = contextlib.ExitStack()
    try:
        scheduler = subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", LOOPBACK, "--port", "0",
             "--no-dashboard", "--dashboard-address", f"{LOOPBACK}:0",
             "--scheduler-file", str(scheduler_file)],
            stdout=logs.enter_context((where / "scheduler.out").open("wb")),
            stderr=subprocess.STDOUT, env=_env())
        started.append(scheduler)
        address = _wait_for("the scheduler file", lambda: scheduler_file.is_file() and json.loads(
            scheduler_file.read_text() or "{}").get("address"))
        workers = {}
        for name in ("wa", "wb"):
            tmpdir = where / f"tmp-{name}"  # where the worker's scratch directories go
            tmpdir.mkdir()
            process = subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", address, "--host", LOOPBACK,
                 "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--dashboard-address", f"{LOOPBACK}:0", "--name", name,
                 "--death-timeout", "60"],
                stdout=logs.enter_context((where / f"{name}.out").open("wb")),
                stderr=subprocess.STDOUT,
                env=_env(TMPDIR=str(tmpdir)))
            started.append(process)
            workers[name] = Worker(name, process, tmpdir)
        with distributed.Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=_START_TIMEOUT_S)
            for worker_address, info in client.scheduler_info()["workers"].items():
                workers[info["name"]].address = worker_address
        yield Cluster(address, scheduler, workers)
    finally:
        for process in reversed(started):
            _stop(process)
        logs.close()


def _rtrate(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rtrate.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(), cwd=REPO)


def _finish(run: subprocess.Popen[str], timeout_s: float = 240.0) -> str:
    out, err = run.communicate(timeout=timeout_s)
    assert run.returncode == 0, f"exit {run.returncode}\n{out}\n{err}"
    return out


def _comparable(run_dir: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in RUN_TO_RUN_COLUMNS}
            for row in read_table(run_dir)]


def _changed_config(tmp_path: Path) -> tuple[Path, Config]:
    """The bundled config with the laminar limit lowered from 2000 to 1200."""
    text = BUNDLED_CONFIG_PATH.read_text()
    assert "max_reynolds: 2000.0" in text
    path = tmp_path / "laminar1200.yaml"
    path.write_text(text.replace("max_reynolds: 2000.0", "max_reynolds: 1200.0")
                    .replace("../dbc/rtrate.dbc", str(REPO / "dbc" / "rtrate.dbc")))
    config = load_config(path)
    base = load_config(BUNDLED_CONFIG_PATH)
    assert config.device == replace(base.device, max_reynolds=1200.0)
    return path, config


def test_cluster_run_survives_a_killed_worker_and_equals_a_one_worker_run(
        cluster: Cluster, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    corpus = build_corpus(tmp_path / "fleet", tmp_path_factory, big=30)
    for pid in [cluster.scheduler.pid] + [w.process.pid for w in cluster.workers.values()]:
        listening = [c.laddr.ip for c in psutil.Process(pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        assert listening and set(listening) == {LOOPBACK}, (pid, listening)

    # the cluster run; the worker replaying the big log is killed while at it
    big_prefix = f"rtrate-corpus-{sha256_file(corpus.logs['big'])[:12]}"
    on_cluster = tmp_path / "on-cluster"
    run = _rtrate("corpus", "run", str(corpus.root), "--out", str(on_cluster),
                  "--scheduler", cluster.address)

    def busy_with_big() -> Worker | None:
        assert run.poll() is None, "the run finished before the big log was started"
        return next((w for w in cluster.workers.values()
                     if any(p.name.startswith(big_prefix) for p in w.tmpdir.iterdir())), None)

    victim = _wait_for("a worker to start on the big log", busy_with_big, 120.0)
    os.kill(victim.process.pid, signal.SIGKILL)
    victim.process.wait(timeout=15)
    out = _finish(run)
    survivor = next(w for w in cluster.workers.values() if w is not victim)
    assert "9 logs: 7 ok" in out and "2 failed" in out, out

    rows = {r["input_path"]: r for r in read_table(on_cluster)}
    assert sorted(rows) == sorted(str(p) for p in corpus.logs.values())  # complete, once each
    big = rows[str(corpus.logs["big"])]
    assert big["status"] == "ok" and big["worker"] == survivor.address  # re-run elsewhere
    assert big["sensor_frames"] == 96_000
    # the killed worker's scratch copy is left in its own TMPDIR, nothing in RUN_DIR
    assert any(p.name.startswith(big_prefix) for p in victim.tmpdir.iterdir())
    assert not [p for p in on_cluster.rglob("*") if PARTIAL_MARK in p.name]
    for name in corpus.good:
        row = rows[str(corpus.logs[name])]
        assert row["status"] == "ok", row["reason"]
        assert (on_cluster / row["output_log"]).is_file()
    assert "cannot read" in rows[str(corpus.logs["truncated"])]["reason"]
    assert "no CAN frame" in rows[str(corpus.logs["garbage"])]["reason"]
    assert rows[str(corpus.logs["copy"])]["duplicate_of"] == str(corpus.logs["paper"])

    # the same corpus on one local worker process: the same table
    one_worker = tmp_path / "one-worker"
    _finish(_rtrate("corpus", "run", str(corpus.root), "--out", str(one_worker),
                    "--workers", "1"))
    assert _comparable(one_worker) == _comparable(on_cluster)

    # diffs: a run against itself and the two runs against each other are empty
    for a, b in ((on_cluster, on_cluster), (one_worker, on_cluster)):
        result = diff_runs(a, b)
        assert result.passes and all(d.verdict == IDENTICAL for d in result.logs)
    assert main(["corpus", "diff", str(one_worker), str(on_cluster)]) == 0

    # one config constant changed, run on the surviving worker: the diff names exactly the
    # logs whose replayed output changes (found here by replaying each log both ways)
    config_path, changed = _changed_config(tmp_path)
    laminar = tmp_path / "laminar"
    _finish(_rtrate("corpus", "run", str(corpus.root), "--out", str(laminar),
                    "--scheduler", cluster.address, "--config", str(config_path)))
    base = load_config(BUNDLED_CONFIG_PATH)
    expected = set()
    for name in corpus.good:
        log = corpus.logs[name]
        outputs = []
        for i, config in enumerate((base, changed)):
            out_log = tmp_path / f"direct-{name}-{i}.log"
            replay(log, config, output=out_log)
            outputs.append(out_log.read_bytes())
        if outputs[0] != outputs[1]:
            expected.add(str(log))
    assert str(corpus.logs["paper"]) in expected and str(corpus.logs["slow"]) not in expected
    result = diff_runs(one_worker, laminar)
    assert {d.input_path for d in result.logs if d.verdict != IDENTICAL} == expected
    assert not result.passes
    assert result.config_changes == ["device.max_reynolds: 2000.0 → 1200.0"]
    paper = next(d for d in result.logs if d.input_path == str(corpus.logs["paper"]))
    assert paper.status_changes == {"VALID→DEGRADED": 108} and paper.max_abs_delta_rate_kpa_s == 0
    assert main(["corpus", "diff", str(one_worker), str(laminar)]) == 1
