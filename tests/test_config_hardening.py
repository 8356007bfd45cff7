"""Configs that cannot surprise (issue 12, points 10 and 12): every fuzz case a clean error.

Each case of tests/support/badconfigs.py is refused with a ConfigError (exit 78) naming the
key path, or a DbcError naming ``can.dbc``; never a traceback, never accepted. Config, DBC
and scenario files are read with a bounded read; number keys at their limits never crash
the pipeline (no division by zero, no log of zero).
"""

from __future__ import annotations

import math
import os
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
import yaml

from rtrate import cli
from rtrate.config import schema
from rtrate.config.model import load_config, parse_config
from rtrate.errors import ConfigError, DbcError, RtrateError, ScenarioError
from rtrate.matrix.layout import load_dbc
from rtrate.pipeline.pipeline import Pipeline
from rtrate.sim.scenarios import load_scenario
from tests.support.badconfigs import CASES, CONFIG_CASES, DBC_CASES, BadConfig
from tests.support.fakes import config_text, unique_channel
from tests.synth import DBC, stream, write_candump


def _bad(tmp_path: Path, case: BadConfig) -> Path:
    path = tmp_path / "rtrate.yaml"
    case.make(path, config_text(unique_channel()))
    return path


@pytest.mark.parametrize("case", CONFIG_CASES, ids=lambda c: c.id)
def test_each_bad_config_is_a_config_error_naming_the_key_path(tmp_path: Path, case: BadConfig) -> None:
    path = _bad(tmp_path, case)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key_path == case.key_path
    assert case.fragment in str(info.value)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("case", DBC_CASES, ids=lambda c: c.id)
def test_each_bad_dbc_is_refused_naming_the_config_key(tmp_path: Path, case: BadConfig) -> None:
    config = load_config(_bad(tmp_path, case))
    with pytest.raises((DbcError, ConfigError)) as info:
        Pipeline(config)
    assert str(info.value).startswith(case.key_path + ": ")
    assert case.fragment in str(info.value)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_the_command_line_exits_78_without_a_traceback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], case: BadConfig) -> None:
    log = write_candump(stream(0.01, lambda t: 200.0, lambda t: 1.0), tmp_path / "in.log")
    assert cli.main(["replay", str(log), "--config", str(_bad(tmp_path, case))]) == cli.EXIT_CONFIG
    err = capsys.readouterr().err
    assert "Traceback" not in err and case.fragment in err
    assert err.startswith("rtrate: config error: " if not case.dbc or "outputs" in case.key_path
                          else "rtrate: DBC error: can.dbc: ")


def test_a_duplicate_stale_timeout_no_longer_hides_an_outage() -> None:
    # the case: written 0.005 then 5.0; PyYAML kept 5.0, so a 100 ms outage gave no
    # INVALID_INPUT. Now the file is refused, naming the key and both lines.
    with pytest.raises(ConfigError, match=r"^timing\.stale_timeout_s: duplicate key: written at "
                       r"line 2 and again at line 3"):
        parse_config("timing:\n  stale_timeout_s: 0.005\n  stale_timeout_s: 5.0\n")


def _peak_bytes(call: Any) -> int:
    tracemalloc.start()
    try:
        call()
    except RtrateError:
        pass
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return peak


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_config_dbc_and_scenario_reads_are_bounded(device: str) -> None:
    with pytest.raises(ConfigError, match=r"larger than 256 KiB, the limit for a config file"):
        load_config(device)
    with pytest.raises(DbcError, match=r"^can\.dbc: /dev/\w+: cannot read the DBC file: larger "
                       r"than 4 MiB"):
        load_dbc(Path(device))
    with pytest.raises(ScenarioError, match=r"larger than 256 KiB, the limit for a scenario file"):
        load_scenario(Path(device))
    # memory stays at the limit, whatever the file: the limit plus one chunk, not the device
    assert _peak_bytes(lambda: load_config(device)) < 1 * 1024 * 1024
    assert _peak_bytes(lambda: load_dbc(Path(device))) < 6 * 1024 * 1024
    assert _peak_bytes(lambda: load_scenario(Path(device))) < 1 * 1024 * 1024


def test_a_fifo_without_a_writer_does_not_hang_the_read(tmp_path: Path) -> None:
    fifo = tmp_path / "config.fifo"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="the config is empty"):
        load_config(fifo)


# -- scenario files share the loader ----------------------------------------------------

@pytest.mark.parametrize(("content", "fragment"), [
    (b"name: x\ndescription: caf\xe9\n", "not UTF-8 text: byte 0xe9 at line 2, column 17"),
    (b"", "the scenario file is empty"),
    (b"duration_s: 0.1\nduration_s: 5\n", "duration_s: duplicate key: written at line 1"),
    (b"container: {hs_w_k: !!int 1.5}\n", "container.hs_w_k: cannot read '1.5' as !!int"),
    ((b"a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
     b"c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: [*c, *c, *c, *c, *c, *c, *c, *c, *c, *c]\n"),
     "aliases stand for more than 10000 nodes"),
])
def test_scenario_files_are_refused_with_the_file_and_key(
        tmp_path: Path, content: bytes, fragment: str) -> None:
    path = tmp_path / "s.yaml"
    path.write_bytes(content)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: ") and fragment in str(info.value)


def test_a_scenario_text_with_a_nul_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.yaml"
    path.write_text('description: "a\\0b"\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"^description: expected a string \(no control "
                       r"characters but tab and newline\), got str 'a\\x00b'"):
        load_scenario(path)


def test_simulate_with_a_non_utf8_scenario_or_a_dev_zero_dbc_is_a_clean_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = tmp_path / "s.yaml"
    scenario.write_bytes(b"base: paper\n# \xff\n")
    out, truth = str(tmp_path / "o.log"), str(tmp_path / "t.csv")
    assert cli.main(["simulate", "--scenario", str(scenario), "--output", out, "--truth", truth]) == 1
    err = capsys.readouterr().err
    assert "not UTF-8 text: byte 0xff at line 2" in err and "Traceback" not in err
    assert cli.main(["simulate", "--set", "duration_s=0.01", "--dbc", "/dev/zero", "--output", out,
                     "--truth", truth]) == cli.EXIT_CONFIG
    assert "DBC error: --dbc: /dev/zero: cannot read the DBC file: larger than 4 MiB" in \
        capsys.readouterr().err


# -- numbers at their limits -----------------------------------------------------------

def _number_keys(monkeypatch: pytest.MonkeyPatch) -> dict[str, dict[str, Any]]:
    """Every key the config reads with Section.number, and its range (recorded on a parse)."""
    keys: dict[str, dict[str, Any]] = {}
    original = schema.Section.number

    def recording(self: schema.Section, key: str, default: float | None = None, **kw: Any) -> float:
        keys.setdefault(self.key_path(key), kw)
        return original(self, key, default, **kw)

    monkeypatch.setattr(schema.Section, "number", recording)
    parse_config(f"can: {{dbc: {DBC}}}")
    monkeypatch.undo()
    return keys


def test_every_number_key_at_its_limits_runs_the_kalman_pipeline(monkeypatch: pytest.MonkeyPatch) -> None:
    # "zero where the physics divides": heat_transfer_w_k: 0 used to pass the loader and
    # end in "math domain error" in the Kalman filter. Every number key at each end of its
    # range must either be refused by a cross-key rule or run.
    keys = _number_keys(monkeypatch)
    assert len(keys) >= 50
    frames = stream(0.12, lambda t: 101.3 + 3000.0 * t, lambda t: 20.0 * math.sin(40.0 * t))
    ran = 0
    for path, kw in keys.items():
        lo, hi = kw.get("min_value"), kw.get("max_value")
        assert hi is not None, f"{path}: no upper limit"
        ends = [hi] if lo is None else [lo + max(abs(lo) * 1e-9, 1e-12) if kw.get("exclusive_min")
                                        else lo, hi]
        for value in ends:
            tree: dict[str, Any] = {"version": 1, "can": {"dbc": str(DBC)},
                                    "estimator": {"kind": "kalman"}}
            node = tree
            *parents, leaf = path.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = value
            try:
                config = parse_config(yaml.safe_dump(tree))
            except ConfigError as err:
                assert err.key_path.startswith("timing."), err  # only the timing cross-checks
                continue
            pipeline = Pipeline(config)
            for frame in frames:
                pipeline.process(frame)
            ran += 1
    assert ran >= 100


def test_a_dbc_given_on_the_command_line_is_named_by_its_option(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = write_candump(stream(0.01, lambda t: 200.0, lambda t: 1.0), tmp_path / "in.log")
    assert cli.main(["calibrate", str(log), "--reference", str(log), "--reference-signal",
                     "PI_SENSOR.PI_Pressure", "--reference-dbc", "/dev/zero"]) == cli.EXIT_CONFIG
    assert ("DBC error: --reference-dbc: /dev/zero: cannot read the DBC file: larger than 4 MiB"
            in capsys.readouterr().err)
