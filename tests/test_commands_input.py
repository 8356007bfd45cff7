"""The other commands' bad inputs (issue 12, point 12): clean errors, checked arguments.

``evaluate`` with an empty, header-only or malformed truth CSV, ``plot`` to an unknown
format or into a missing directory (it never creates one), ``simulate --seed -1``, ``design
--max-rate -1`` and ``evaluate --mask-ms nan``: each a one-line error with the documented
exit status, never a traceback and never a silently wrong answer.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from rtrate import cli

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A short simulated run replayed: (replay CSV, truth CSV)."""
    d = tmp_path_factory.mktemp("run")
    log, truth, rep = d / "sim.log", d / "truth.csv", d / "replay.csv"
    assert cli.main(["simulate", "--set", "duration_s=0.3", "--output", str(log),
                     "--truth", str(truth)]) == 0
    assert cli.main(["replay", str(log), "--csv", str(rep)]) == 0
    return rep, truth


def _fails(argv: list[str], code: int, fragment: str, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err, err


def _usage(argv: list[str], fragment: str, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == cli.EXIT_USAGE
    assert fragment in capsys.readouterr().err


@pytest.mark.parametrize(("content", "fragment"), [
    (b"", "empty file (expected a truth CSV written by rtrate simulate"),
    (b"t_s,dpb_dt_pa_s,dpi_dt_pa_s,p_b_pa,theta_i_k\n", "truth CSV has a header but no data rows"),
    (b"t_s,dpb_dt_pa_s\n1,2\n", "truth CSV lacks column(s) dpi_dt_pa_s, p_b_pa, theta_i_k"),
    (b"t_s,dpb_dt_pa_s,dpi_dt_pa_s,p_b_pa,theta_i_k\n1,2,3,4,5\n2,2,x,4,5\n",
     "t.csv:3: expected finite numbers"),
    (b"t_s,dpb_dt_pa_s,dpi_dt_pa_s,p_b_pa,theta_i_k\n1,2,3,4,5\n2,nan,3,4,5\n",
     "t.csv:3: expected finite numbers"),
    (b"t_s,dpb_dt_pa_s,dpi_dt_pa_s,p_b_pa,theta_i_k\n1,2,3,4,5\n1,2,3,4,5\n",
     "t.csv:3: t_s 1.0 does not increase"),
    (b"t_s,dpb_dt_pa_s,dpi_dt_pa_s,p_b_pa,theta_i_k\n1,2,3,4,5\xff\n", "cannot read truth CSV"),
])
def test_evaluate_and_plot_with_a_bad_truth_csv(
        tmp_path: Path, runs: tuple[Path, Path], capsys: pytest.CaptureFixture[str],
        content: bytes, fragment: str) -> None:
    truth = tmp_path / "t.csv"
    truth.write_bytes(content)
    rep = str(runs[0])
    _fails(["evaluate", rep, str(truth)], cli.EXIT_ERROR, fragment, capsys)
    _fails(["plot", rep, str(truth), "--output", str(tmp_path / "p.png")], cli.EXIT_ERROR,
           fragment, capsys)
    assert not (tmp_path / "p.png").exists()


_HEADER = b"t_s,p_i_kpa,p_d_kpa,p_b_kpa,dpdt_kpa_s,temperature_c,status\n"


@pytest.mark.parametrize(("content", "fragment"), [
    (b"t_s,dpb_dt_pa_s\n1,2\n", "r.csv: not a replay CSV (`rtrate replay --csv`): line 1 lacks"),
    (_HEADER + b"1,2,3,4\n", "r.csv:2: expected 7 columns as in line 1"),
    (_HEADER + b"1,2,3,4,5,6,VALID,8\n", "r.csv:2: expected 7 columns as in line 1"),
    (_HEADER + b"1,2,3,4,5,6,VALID\n2,2,3,4,five,6,VALID\n", "r.csv:3: expected numbers"),
    (_HEADER + b"1,2,3,4\xff,5,6,VALID\n", "cannot read replay CSV"),
])
def test_evaluate_and_plot_with_a_bad_replay_csv(
        tmp_path: Path, runs: tuple[Path, Path], capsys: pytest.CaptureFixture[str],
        content: bytes, fragment: str) -> None:
    """Before: a KeyError's bare column name ("cannot read replay CSV: 'p_d_kpa'"), a short
    row read as NaN, a UnicodeDecodeError traceback."""
    rep = tmp_path / "r.csv"
    rep.write_bytes(content)
    _fails(["evaluate", str(rep), str(runs[1])], cli.EXIT_ERROR, fragment, capsys)
    _fails(["plot", str(rep), str(runs[1]), "--output", str(tmp_path / "p.png")],
           cli.EXIT_ERROR, fragment, capsys)


def test_evaluate_with_a_bad_sidecar(tmp_path: Path, runs: tuple[Path, Path],
                                     capsys: pytest.CaptureFixture[str]) -> None:
    truth = tmp_path / "t.csv"
    truth.write_bytes(runs[1].read_bytes())
    (tmp_path / "t.meta.json").write_text('{"valve_switches": [{"at": 1}]}')
    _fails(["evaluate", str(runs[0]), str(truth)], cli.EXIT_ERROR,
           "t.meta.json: not a truth sidecar of rtrate simulate", capsys)
    (tmp_path / "t.meta.json").write_text("{")
    _fails(["evaluate", str(runs[0]), str(truth)], cli.EXIT_ERROR, "not a truth sidecar", capsys)


def test_plot_refuses_an_unknown_format_and_a_missing_directory(
        tmp_path: Path, runs: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    rep, truth = (str(p) for p in runs)
    _fails(["plot", rep, truth, "--output", str(tmp_path / "p.xyz")], cli.EXIT_USAGE,
           "p.xyz: format 'xyz'; expected an image file name ending in one of", capsys)
    _fails(["plot", rep, truth, "--output", str(tmp_path / "p")], cli.EXIT_USAGE,
           "no suffix", capsys)
    missing = tmp_path / "no" / "such"
    _fails(["plot", rep, truth, "--output", str(missing / "p.png")], cli.EXIT_ERROR,
           f"directory {missing} does not exist (create it first", capsys)
    assert not (tmp_path / "no").exists()  # it used to create the directories silently
    assert list(tmp_path.iterdir()) == []
    assert cli.main(["plot", rep, truth, "--output", str(tmp_path / "p.svg")]) == 0
    assert (tmp_path / "p.svg").read_bytes().startswith(b"<?xml")


def test_simulate_checks_seed_t0_and_plot_before_simulating(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = ["--output", str(tmp_path / "s.log"), "--truth", str(tmp_path / "s.csv")]
    _usage(["simulate", "--seed", "-1", *out], "argument --seed: expected an integer from 0", capsys)
    _usage(["simulate", "--seed", str(2**64), *out], "argument --seed", capsys)
    _usage(["demo", "--seed", "-1"], "argument --seed: expected an integer from 0", capsys)
    _fails(["simulate", "--t0", "nan", *out], cli.EXIT_ERROR, "--t0: expected a timestamp", capsys)
    _fails(["simulate", *out, "--plot", str(tmp_path / "q.xyz")], cli.EXIT_USAGE,
           "--plot", capsys)
    assert list(tmp_path.iterdir()) == []  # refused before anything was simulated or written


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf", "1e9", "fast"])
def test_design_validates_max_rate(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    # -1 used to say "within limits"
    _usage(["design", "--max-rate", value], "argument --max-rate: expected a number", capsys)


@pytest.mark.parametrize("value", ["nan", "-1", "inf", "2000"])
def test_evaluate_validates_mask_ms(runs: tuple[Path, Path], value: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    _usage(["evaluate", *(str(p) for p in runs), "--mask-ms", value],
           "argument --mask-ms: expected a number in [0, 1000] ms", capsys)


def test_evaluate_reports_the_mask_it_used(runs: tuple[Path, Path],
                                           capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert cli.main(["evaluate", *(str(p) for p in runs), "--mask-ms", "12.5"]) == 0
    assert "without the 12.5 ms after valve switching" in capsys.readouterr().out
