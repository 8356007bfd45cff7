"""The bundled defaults: found in the checkout or a wheel; ``rtrate config --write DIR``.

That an installed wheel finds them is tests/test_wheel.py's job; here the lookup and
the writing.
"""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from rtrate import cli, defaults
from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.errors import RtrateError
from rtrate.sim.canlog import DEFAULT_DBC_PATH

REPO = Path(__file__).resolve().parent.parent


def test_in_the_checkout_the_defaults_are_the_top_level_files() -> None:
    assert BUNDLED_CONFIG_PATH == REPO / "config" / "rtrate.yaml"
    assert DEFAULT_DBC_PATH == defaults.BUNDLED_DBC_PATH == REPO / "dbc" / "rtrate.dbc"
    assert load_config(BUNDLED_CONFIG_PATH).can.dbc_path == DEFAULT_DBC_PATH


def test_package_data_wins_when_present(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    packaged = tmp_path / "_defaults"
    monkeypatch.setattr(defaults, "PACKAGED_ROOT", packaged)
    assert defaults.defaults_root() == defaults.CHECKOUT_ROOT
    (packaged / "config").mkdir(parents=True)
    (packaged / "config" / "rtrate.yaml").write_text("version: 1\n")
    assert defaults.defaults_root() == packaged


def test_config_write_gives_a_commented_config_and_the_dbc(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "etc" / "rtrate"
    assert cli.main(["config", "--write", str(target)]) == 0
    config_path, dbc_path = target / "rtrate.yaml", target / "rtrate.dbc"
    assert capsys.readouterr().out.split() == [str(config_path), str(dbc_path)]
    assert dbc_path.read_bytes() == DEFAULT_DBC_PATH.read_bytes()
    written = config_path.read_text().splitlines()
    bundled = BUNDLED_CONFIG_PATH.read_text().splitlines()
    header = [line for line in written if line not in bundled]
    assert header[-1] == "  dbc: rtrate.dbc"
    assert all(line.startswith("#") for line in header[:-1])
    assert [line for line in bundled if line not in written] == ["  dbc: ../dbc/rtrate.dbc"]
    assert load_config(config_path).can.dbc_path == dbc_path.resolve()
    for path in (config_path, dbc_path):  # readable by the service's DynamicUser= UID
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert sorted(p.name for p in target.iterdir()) == ["rtrate.dbc", "rtrate.yaml"]


def test_config_write_refuses_to_replace_without_force(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "rtrate.yaml").write_text("mine\n")
    assert cli.main(["config", "--write", str(tmp_path)]) == 2
    assert "already exist; --force replaces them" in capsys.readouterr().err
    assert (tmp_path / "rtrate.yaml").read_text() == "mine\n"
    assert not (tmp_path / "rtrate.dbc").exists()
    assert cli.main(["config", "--write", str(tmp_path), "--force"]) == 0
    assert load_config(tmp_path / "rtrate.yaml")


def test_config_without_options_prints_the_bundled_paths(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["config"]) == 0
    assert capsys.readouterr().out.split() == ["config", str(BUNDLED_CONFIG_PATH),
                                               "dbc", str(DEFAULT_DBC_PATH)]
    assert cli.main(["config", "--force"]) == 2


@pytest.mark.parametrize("text", ["version: 1\n", "  dbc: ../dbc/rtrate.dbc\n  dbc: ../dbc/rtrate.dbc\n"])
def test_the_dbc_line_must_be_there_once(text: str) -> None:
    with pytest.raises(RtrateError, match="expected one line"):
        defaults.installable_config_text(text)
