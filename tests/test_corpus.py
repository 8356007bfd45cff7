"""rtrate corpus: discovery, result keys, the per-log task, the table, resume, diff, report.

The per-log task is tested directly (no Dask); the run, diff and report on one small
corpus through a one-worker LocalCluster. The real multi-process cluster, with a worker
killed mid-run, is tests/test_corpus_cluster.py.
"""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from rtrate import __version__
from rtrate.analysis.evaluate import accuracy, load_estimates, load_truth
from rtrate.cli import main
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.corpus import diff as corpus_diff
from rtrate.corpus.deps import require
from rtrate.corpus.discover import discover, is_log_name, truth_for
from rtrate.corpus.keys import PARTIAL_MARK, config_hash
from rtrate.corpus.progress import CorpusProgress
from rtrate.corpus.report import fleet_summary, plot_fleet
from rtrate.corpus.run import read_manifest, run_corpus
from rtrate.corpus.table import CSV_NAME, RUN_TO_RUN_COLUMNS, read_table, write_table
from rtrate.corpus.task import LogJob, process_log
from rtrate.errors import RtrateError, UsageError
from rtrate.replay import replay
from tests.corpus_logs import REPO, Corpus, build_corpus

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")


def bundled() -> Config:
    return load_config(BUNDLED_CONFIG_PATH)


def job(path: Path, run_dir: Path, config: Config | None = None, *,
        truth: Path | None = None, version: str = __version__) -> LogJob:
    config = config or bundled()
    return LogJob(str(path), str(truth) if truth else None, str(run_dir), config,
                  config_hash(config), version)


def comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in RUN_TO_RUN_COLUMNS} for r in rows]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Corpus:
    return build_corpus(tmp_path_factory.mktemp("fleet"), tmp_path_factory, big=3)


@pytest.fixture(scope="module")
def run_dir(corpus: Corpus, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    run_corpus([str(corpus.root)], out, bundled(), workers=1)
    return out


# -- discovery ---------------------------------------------------------------------------

def test_discovery_takes_logs_of_every_format_recursively_and_leaves_the_rest(
        tmp_path: Path) -> None:
    for name in ("a/x.log", "a/b/y.asc", "a/b/z.blf.gz", "a/c.candump", "a/t.trc", "a/m.MF4",
                 "a/x_truth.csv", "a/x.truth.csv", "a/notes.txt", "a/.hidden.log",
                 "a/.git/k.log", "a/v.csv"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    found = [p.path.relative_to(tmp_path).as_posix() for p in discover([str(tmp_path / "a")])]
    assert found == ["a/b/y.asc", "a/b/z.blf.gz", "a/c.candump", "a/m.MF4", "a/t.trc",
                     "a/v.csv", "a/x.log"]
    assert [p.truth for p in discover([str(tmp_path / "a" / "x.log")])] == [
        tmp_path / "a" / "x_truth.csv"]


def test_discovery_globs_explicit_files_duplicates_and_the_run_dir(tmp_path: Path) -> None:
    (tmp_path / "logs" / "run").mkdir(parents=True)
    for name in ("logs/a.log", "logs/b.log.gz", "logs/run/out.log.gz", "logs/odd.bin"):
        (tmp_path / name).write_text("")
    found = discover([str(tmp_path / "logs" / "*.log*"), str(tmp_path / "logs"),
                      str(tmp_path / "logs" / "odd.bin")], exclude=[tmp_path / "logs" / "run"])
    assert [p.path.name for p in found] == ["a.log", "b.log.gz", "odd.bin"]
    with pytest.raises(UsageError, match="no such file"):
        discover([str(tmp_path / "missing.log")])
    with pytest.raises(UsageError, match="matches nothing"):
        discover([str(tmp_path / "*.nothing")])
    with pytest.raises(UsageError, match="no logs found"):
        discover([str(tmp_path / "logs" / "run")], exclude=[tmp_path / "logs" / "run"])


def test_log_names_and_truth_names() -> None:
    assert is_log_name("drive.log.gz") and is_log_name("drive.ASC")
    assert not is_log_name("drive_truth.csv") and not is_log_name(".drive.log")
    assert not is_log_name("drive.txt") and not is_log_name("drive")
    assert truth_for(Path("/nonexistent/x.log")) is None


# -- result keys -------------------------------------------------------------------------

def test_config_hash_follows_what_changes_the_output(tmp_path: Path) -> None:
    base = bundled()
    text = BUNDLED_CONFIG_PATH.read_text()
    moved = tmp_path / "elsewhere.yaml"
    shutil.copyfile(REPO / "dbc" / "rtrate.dbc", tmp_path / "same.dbc")
    moved.write_text("# a comment\n" + text.replace("../dbc/rtrate.dbc", "same.dbc")
                     .replace("log_level: info", "log_level: debug"))
    assert config_hash(load_config(moved)) == config_hash(base)  # path, comments, log level
    changed = replace(base, device=replace(base.device, max_reynolds=1999.0))
    assert config_hash(changed) != config_hash(base)
    kalman = replace(base, estimator=replace(base.estimator, kind="kalman"))
    assert config_hash(kalman) != config_hash(base)
    (tmp_path / "same.dbc").write_text((tmp_path / "same.dbc").read_text() + "\n")
    assert config_hash(load_config(moved)) != config_hash(base)  # the DBC by its content


# -- the per-log task ----------------------------------------------------------------------

def test_task_output_is_replays_output_compressed_and_deterministic(
        corpus: Corpus, tmp_path: Path) -> None:
    log = corpus.logs["paper"]
    result = process_log(job(log, tmp_path / "r1", truth=truth_for(log)))
    row = result.row
    assert not result.cached and row["status"] == "ok", row["reason"]
    direct = replay(log, bundled(), output=tmp_path / "d.log", csv_path=tmp_path / "d.csv")
    assert row["sensor_frames"] == direct.sensor_frames == 4000
    assert row["frames_read"] == direct.frames_read
    assert row["outputs_by_status"] == direct.outputs_by_status
    assert row["rejections"] == direct.rejections
    run1 = tmp_path / "r1"
    assert gzip.decompress((run1 / row["output_log"]).read_bytes()) == (tmp_path / "d.log").read_bytes()
    assert gzip.decompress((run1 / row["output_csv"]).read_bytes()) == (tmp_path / "d.csv").read_bytes()
    # accuracy: the figures `rtrate evaluate` gives for the same CSV and truth
    acc = accuracy(load_estimates(tmp_path / "d.csv"), load_truth(truth_for(log))).to_dict()
    assert row["accuracy"] == pytest.approx(acc)
    assert row["availability"] == pytest.approx(1999 / 1999)
    assert row["duration_s"] == pytest.approx(2.0, abs=0.01)
    # the same log in another run directory: the same bytes under the same names
    again = process_log(job(log, tmp_path / "r2", truth=truth_for(log))).row
    for name in ("output_log", "output_csv"):
        assert (tmp_path / "r2" / again[name]).read_bytes() == (run1 / row[name]).read_bytes()
    assert {k: v for k, v in again.items() if k not in RUN_TO_RUN_COLUMNS} == {
        k: v for k, v in row.items() if k not in RUN_TO_RUN_COLUMNS}
    assert not [p for p in run1.rglob("*") if PARTIAL_MARK in p.name]


def test_task_finds_its_result_in_run_dir_and_recomputes_when_it_is_not_whole(
        corpus: Corpus, tmp_path: Path) -> None:
    log = corpus.logs["slow"]
    first = process_log(job(log, tmp_path, truth=truth_for(log)))
    second = process_log(job(log, tmp_path, truth=truth_for(log)))
    assert second.cached and second.row == first.row
    assert not process_log(job(log, tmp_path)).cached  # without the truth: another result
    (tmp_path / first.row["output_csv"]).unlink()  # an output gone: computed again
    third = process_log(job(log, tmp_path, truth=truth_for(log)))
    assert not third.cached and (tmp_path / first.row["output_csv"]).is_file()


def test_task_counts_restarts_and_the_health_flags_on_the_bus(corpus: Corpus,
                                                              tmp_path: Path) -> None:
    lines = corpus.logs["paper"].read_text().splitlines(keepends=True)
    t0 = float(lines[0][1:lines[0].index(")")])
    gaps = tmp_path / "gaps.log"  # two 60 ms outages of both sensors
    gaps.write_text("".join(line for line in lines if not any(
        a <= float(line[1:line.index(")")]) - t0 < a + 0.06 for a in (0.3, 1.2))))
    for kind in ("isothermal", "kalman"):
        config = bundled()
        config = replace(config, estimator=replace(config.estimator, kind=kind))
        row = process_log(job(gaps, tmp_path / kind, config)).row
        assert (row["status"], row["estimate_restarts"]) == ("ok", 2), kind
    assert process_log(job(corpus.logs["paper_x6"], tmp_path / "x6")).row[
        "estimate_restarts"] == 5  # the pipeline restarts after each 3 s pause
    plain = process_log(job(corpus.logs["paper"], tmp_path / "plain")).row
    assert (plain["health_flags"], plain["health_bits"], plain["filter_resets"]) == ("", 0, 0)
    config = bundled()
    config = replace(config, device=replace(config.device, max_reynolds=1200.0))
    laminar = process_log(job(corpus.logs["paper"], tmp_path / "laminar", config)).row
    assert laminar["health_flags"] == "LAMINAR_LIMIT" and laminar["health_bits"] == 1 << 2


def test_corrupt_and_garbage_logs_are_failed_rows_with_reasons(
        corpus: Corpus, tmp_path: Path) -> None:
    truncated = process_log(job(corpus.logs["truncated"], tmp_path)).row
    assert truncated["status"] == "failed"
    assert "cannot read" in truncated["reason"] and str(corpus.logs["truncated"]) in truncated["reason"]
    garbage = process_log(job(corpus.logs["garbage"], tmp_path)).row
    assert garbage["status"] == "failed" and "no CAN frame" in garbage["reason"]
    # a property of the file: kept, so a re-run does not replay it again
    assert process_log(job(corpus.logs["garbage"], tmp_path)).cached
    assert not (tmp_path / "outputs").exists()  # nothing half-written for a failed log


def test_unreadable_logs_and_foreign_versions_fail_without_being_kept(tmp_path: Path) -> None:
    missing = process_log(job(tmp_path / "gone.log", tmp_path / "run")).row
    assert missing["status"] == "failed" and "cannot read" in missing["reason"]
    log = tmp_path / "one.log"
    log.write_text("(1700000000.000000) can0 0CFF5080#CB13000000000098\n")
    other = process_log(job(log, tmp_path / "run", version="0.0.0-other")).row
    assert other["status"] == "failed" and "same version on every worker" in other["reason"]
    assert not (tmp_path / "run" / "results").exists()


# -- the run, its table and resuming ---------------------------------------------------------

def test_run_table_has_one_row_per_log(corpus: Corpus, run_dir: Path) -> None:
    rows = read_table(run_dir)
    assert [r["input_path"] for r in rows] == sorted(str(p) for p in corpus.logs.values())
    by_path = {r["input_path"]: r for r in rows}
    for name in corpus.good:
        r = by_path[str(corpus.logs[name])]
        assert r["status"] == "ok", r["reason"]
        assert r["config_hash"] == config_hash(bundled()) and r["rtrate_version"] == __version__
        assert r["estimator"] == "isothermal" and r["worker"].startswith("tcp://127.0.0.1:")
        assert r["out_VALID"] > 0 and r["rej_unpaired_pd"] is not None
        assert (r["acc_rms_pct"] is not None) == (name in ("paper", "slow", "abs"))
    for name in ("truncated", "garbage"):
        r = by_path[str(corpus.logs[name])]
        assert r["status"] == "failed" and r["reason"] and r["sensor_frames"] is None
    assert by_path[str(corpus.logs["copy"])]["duplicate_of"] == str(corpus.logs["paper"])
    header = (run_dir / CSV_NAME).read_text().splitlines()[0].split(",")
    assert header == list(rows[0].keys())
    manifest = read_manifest(run_dir)
    assert manifest["logs"] == len(corpus.logs) and manifest["failed"] == 2
    assert manifest["config_hash"] == config_hash(bundled())
    assert not [p for p in run_dir.rglob("*") if PARTIAL_MARK in p.name]


def test_rerun_skips_what_is_in_run_dir_and_recomputes_what_is_missing(
        corpus: Corpus, run_dir: Path, tmp_path: Path) -> None:
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    before = read_table(copy)
    report = run_corpus([str(corpus.root)], copy, bundled(), workers=1)
    assert report.cached == len(corpus.logs) and report.sensor_frames == 0
    assert comparable(read_table(copy)) == comparable(before)
    # an interrupted run: one log's result never written
    paper = next(r for r in before if r["input_path"] == str(corpus.logs["paper_x6"]))
    next((copy / "results").glob(f"{paper['input_sha256']}-*.json")).unlink()
    report = run_corpus([str(corpus.root)], copy, bundled(), workers=1)
    assert report.cached == len(corpus.logs) - 1 and report.sensor_frames == 24000
    assert comparable(read_table(copy)) == comparable(before)


def test_table_round_trip_keeps_types(tmp_path: Path) -> None:
    rows = [{"input_path": "/a.log", "status": "failed", "reason": "x", "sensor_frames": None,
             "availability": None, "rej_new_kind": None}]
    write_table(tmp_path, rows)
    back = read_table(tmp_path)
    assert back[0]["input_path"] == "/a.log" and back[0]["sensor_frames"] is None
    assert "rej_new_kind" in back[0] and "acc_rms_pct" in back[0]


# -- diff -------------------------------------------------------------------------------

def test_diff_of_a_run_against_itself_is_empty(run_dir: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    result = corpus_diff.diff_runs(run_dir, run_dir)
    assert result.passes and result.counts()["identical"] == len(result.logs)
    assert main(["corpus", "diff", str(run_dir), str(run_dir)]) == 0
    assert "nothing differs" in capsys.readouterr().out


def _edit_rates(run: Path, input_path: str, edit: dict[int, tuple[str, str]]) -> None:
    """Change BRAKE_RATE rows of one log's CSV in a copied run: row index → (column, value)."""
    rows = read_table(run)
    row = next(r for r in rows if r["input_path"] == input_path)
    path = run / row["output_csv"]
    lines = gzip.decompress(path.read_bytes()).decode().splitlines(keepends=True)
    header = lines[0].strip().split(",")
    for index, (column, value) in edit.items():
        cells = lines[index + 1].rstrip("\n").split(",")
        cells[header.index(column)] = value
        lines[index + 1] = ",".join(cells) + "\n"
    path.write_bytes(gzip.compress("".join(lines).encode(), mtime=0))
    row["output_sha256"] = "edited"
    write_table(run, rows)


def test_diff_reports_rate_changes_within_and_beyond_the_tolerance(
        corpus: Corpus, run_dir: Path, tmp_path: Path) -> None:
    other = tmp_path / "b"
    shutil.copytree(run_dir, other)
    paper = str(corpus.logs["paper"])
    row = next(r for r in read_table(run_dir) if r["input_path"] == paper)
    csv_rows = gzip.decompress((run_dir / row["output_csv"]).read_bytes()).decode().splitlines()
    value = int(csv_rows[101].split(",")[4])
    _edit_rates(other, paper, {100: ("dpdt_kpa_s", str(value + 3))})
    result = corpus_diff.diff_runs(run_dir, other, 0.0)
    log = next(d for d in result.logs if d.input_path == paper)
    assert not result.passes and log.verdict == corpus_diff.DIFFERS
    assert (log.differing_frames, log.first_index, log.max_abs_delta_rate_kpa_s) == (1, 100, 3.0)
    assert [d.input_path for d in result.logs if d.verdict != corpus_diff.IDENTICAL] == [paper]
    within = corpus_diff.diff_runs(run_dir, other, 3.0)
    assert within.passes
    assert next(d for d in within.logs if d.input_path == paper).verdict == corpus_diff.WITHIN
    assert main(["corpus", "diff", str(run_dir), str(other), "--tolerance-kpa-s", "2.5"]) == 1
    assert main(["corpus", "diff", str(run_dir), str(other), "--tolerance-kpa-s", "3"]) == 0


def test_diff_reports_status_and_rejection_changes_and_logs_in_one_run(
        corpus: Corpus, run_dir: Path, tmp_path: Path) -> None:
    other = tmp_path / "b"
    shutil.copytree(run_dir, other)
    paper = str(corpus.logs["paper"])
    _edit_rates(other, paper, {200: ("status", "DEGRADED"), 201: ("status", "DEGRADED")})
    rows = read_table(other)
    row = next(r for r in rows if r["input_path"] == paper)
    row["rej_crc_error"] = 2
    rows = [r for r in rows if r["input_path"] != str(corpus.logs["slow"])]
    write_table(other, rows)
    result = corpus_diff.diff_runs(run_dir, other, 1000.0)
    log = next(d for d in result.logs if d.input_path == paper)
    assert log.status_changes == {"VALID→DEGRADED": 2}
    assert log.rejection_changes == {"crc_error": [0, 2]}
    assert next(d for d in result.logs if d.input_path == str(corpus.logs["slow"])).verdict == \
        corpus_diff.ONLY_A
    assert not result.passes
    text = result.format()
    assert "VALID→DEGRADED ×2" in text and "crc_error 0 → 2" in text and "only in RUN_A" in text


def test_diff_names_the_config_changes(tmp_path: Path) -> None:
    a = {"rtrate_version": "1", "estimator": "isothermal",
         "config": {"device": {"max_reynolds": "2000.0"}}}
    b = {"rtrate_version": "1", "estimator": "isothermal",
         "config": {"device": {"max_reynolds": "1200.0"}}}
    assert corpus_diff.config_changes(a, b) == ["device.max_reynolds: 2000.0 → 1200.0"]


# -- report -----------------------------------------------------------------------------

def test_report_summarises_the_fleet_and_plots(corpus: Corpus, run_dir: Path,
                                               tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    summary = fleet_summary(run_dir)
    rows = read_table(run_dir)
    unique = [r for r in rows if r["status"] == "ok" and r["duplicate_of"] is None]
    assert (summary.logs, summary.ok, summary.failed, summary.duplicates) == (9, 7, 2, 1)
    assert summary.sensor_frames == sum(r["sensor_frames"] for r in unique)
    assert summary.outputs_by_status["VALID"] == sum(r["out_VALID"] for r in unique)
    assert summary.peak_rate_kpa_s["max"] == max(r["peak_abs_rate_kpa_s"] for r in unique)
    assert summary.accuracy["logs"] == 3
    assert main(["corpus", "report", str(run_dir), "--plot", str(tmp_path / "fleet.png")]) == 0
    out = capsys.readouterr().out
    assert "7 ok, 2 failed, 1 duplicates" in out and str(corpus.logs["garbage"]) in out
    assert (tmp_path / "fleet.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(RtrateError, match="nothing to plot"):
        write_table(tmp_path, [{"input_path": "/x", "status": "failed", "reason": "r"}])
        plot_fleet(tmp_path, tmp_path / "none.png")


# -- command line, progress, dependencies --------------------------------------------------

def test_cli_errors_have_their_exit_codes(tmp_path: Path, corpus: Corpus) -> None:
    out = str(tmp_path / "run")
    assert main(["corpus", "run", str(tmp_path / "missing"), "--out", out]) == 2
    assert main(["corpus", "run", str(corpus.root), "--out", out, "--workers", "0"]) == 2
    assert main(["corpus", "run", str(corpus.root), "--out", out, "--scheduler", "host"]) == 2
    assert main(["corpus", "run", str(corpus.root), "--out", out,
                 "--scheduler", "tcp://[bad"]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text(BUNDLED_CONFIG_PATH.read_text().replace("tube_length_m", "tube_lenght_m"))
    assert main(["corpus", "run", str(corpus.root), "--out", out, "--config", str(bad)]) == 78
    assert main(["corpus", "diff", str(tmp_path), str(tmp_path)]) == 2
    assert main(["corpus", "report", str(tmp_path)]) == 2
    assert not (tmp_path / "run" / "results").exists()


def test_a_log_whose_workers_keep_dying_is_a_failed_row_not_kept(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import types

    import distributed

    from rtrate.corpus import run as corpus_run
    from rtrate.corpus.task import TaskResult

    class Future:
        def __init__(self, key: str, outcome: object) -> None:
            self.key, self.outcome = key, outcome

        def result(self) -> object:
            if isinstance(self.outcome, Exception):
                raise self.outcome
            return self.outcome

        def release(self) -> None:
            pass

    died = distributed.KilledWorker("k", types.SimpleNamespace(address="tcp://127.0.0.1:9"), 3)
    fine = (TaskResult({"status": "ok", "sensor_frames": 10}), "tcp://127.0.0.1:8")

    class Client:
        def map(self, fn: object, jobs: list[LogJob], key: list[str], pure: bool) -> list[Future]:
            return [Future(k, died if i == 0 else fine) for i, k in enumerate(key)]

    monkeypatch.setattr(distributed, "as_completed", iter)
    jobs = [job(tmp_path / f"{n}.log", tmp_path / "run") for n in ("a", "b")]
    results, _ = corpus_run._execute(Client(), jobs, None)
    row, worker, cached = results[0]
    assert row["status"] == "failed" and "died too many times" in row["reason"]
    assert "tcp://127.0.0.1:9" in row["reason"] and (worker, cached) == (None, False)
    assert results[1][0]["status"] == "ok"


def test_progress_bar_counts_logs_and_frame_rate() -> None:
    import io

    stream = io.StringIO()
    bar = CorpusProgress(stream, 40)
    bar.update(10, 1, 2, 500_000, 2.0)
    bar.finish()
    assert stream.getvalue() == ("\rcorpus [######                  ] 10/40 logs, 1 failed, 2 cached, "
                                 "250,000 sensor frames/s \n")


def test_missing_extra_names_the_install_command() -> None:
    with pytest.raises(RtrateError, match=r"pip install 'rtrate\[corpus\]'"):
        require("no_such_module_for_rtrate")


def test_daemon_and_cli_do_not_import_dask_or_pyarrow() -> None:
    code = ("import sys; import rtrate.cli, rtrate.daemon.service, rtrate.replay; "
            "rtrate.cli._build_parser(); "
            "bad = [m for m in ('dask', 'distributed', 'pyarrow') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                          text=True,
                          cwd=REPO, timeout=60, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin"})
    assert done.returncode == 0, done.stdout + done.stderr


def test_result_json_is_plain_and_readable(corpus: Corpus, run_dir: Path) -> None:
    for path in (run_dir / "results").glob("*.json"):
        row = json.loads(path.read_text())
        assert row["rtrate_version"] == __version__ and path.name.startswith(row["input_sha256"])
