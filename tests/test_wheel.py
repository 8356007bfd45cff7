"""The wheel: lean (only what the daemon runs), carrying its defaults, working after pip install.

The slow test builds the wheel (tools/build-wheel), installs it with pip into a fresh
venv in tmp_path, outside the checkout and without PYTHONPATH, as an integrator would
(dependencies from the package index, through pip's cache), and runs the commands with
no --config or --dbc. It also measures the venv (goal <= 120 MB; with filterpy's
scipy/matplotlib chain it was 359 MB).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.errors import UsageError
from rtrate.estimators.kalman.estimator import KalmanEstimator, reference_core

REPO = Path(__file__).resolve().parent.parent
MAX_VENV_MB = 120


def test_a_filterpy_core_without_the_extra_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    # filterpy "not installed": the import system refuses it while sys.modules holds None
    for name in ("filterpy", "filterpy.kalman"):
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.delitem(sys.modules, "rtrate.estimators.kalman.reference", raising=False)
    config = load_config(BUNDLED_CONFIG_PATH)
    for core in ("filterpy-ekf", "filterpy-ukf"):
        with pytest.raises(UsageError, match=r"pip install 'rtrate\[reference\]'"):
            KalmanEstimator(config, core=core)
    KalmanEstimator(config)  # the lean core needs no filterpy


def test_an_unknown_core_is_a_usage_error() -> None:
    with pytest.raises(UsageError, match="unknown Kalman core 'ukf'"):
        reference_core("ukf")


def _du_mb(path: Path) -> float:
    """Disk usage of a tree in MB (10⁶ bytes), counted as du does: allocated blocks."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            st = os.lstat(os.path.join(root, name))
            total += st.st_blocks * 512
    return total / 1e6


@pytest.mark.slow
def test_the_wheel_installed_in_a_fresh_venv_runs_without_path_arguments(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    built = subprocess.run([str(REPO / "tools" / "build-wheel"), str(dist), sys.executable],
                           capture_output=True, text=True, timeout=600, check=False)
    assert built.returncode == 0, built.stderr
    wheel = Path(built.stdout.split()[-1])

    with zipfile.ZipFile(wheel) as zf:  # one copy in the tree, the same bytes in the wheel
        assert zf.read("rtrate/_defaults/config/rtrate.yaml") == (REPO / "config/rtrate.yaml").read_bytes()
        assert zf.read("rtrate/_defaults/dbc/rtrate.dbc") == (REPO / "dbc/rtrate.dbc").read_bytes()
        metadata = zf.read(next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA")))
    requires = [line for line in metadata.decode().splitlines() if line.startswith("Requires-Dist:")]
    assert [r for r in requires if "filterpy" in r] == ['Requires-Dist: filterpy>=1.4.5; extra == "reference"']

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "JOURNAL_STREAM")}
    pip = subprocess.run([str(venv / "bin/python"), "-m", "pip", "install", "--quiet", str(wheel)],
                         capture_output=True, text=True, env=env, timeout=900, check=False)
    assert pip.returncode == 0, pip.stderr
    work = tmp_path / "work"
    work.mkdir()

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(venv / "bin/rtrate"), *args], capture_output=True, text=True,
                              env=env, cwd=work, timeout=300, check=False)

    where = run("config")
    assert where.returncode == 0, where.stderr
    site = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    assert where.stdout.split() == ["config", str(site / "rtrate/_defaults/config/rtrate.yaml"),
                                    "dbc", str(site / "rtrate/_defaults/dbc/rtrate.dbc")]

    design = run("design", "--json")
    assert design.returncode == 0, design.stderr
    assert json.loads(design.stdout)
    sim = run("simulate", "--scenario", "paper", "--set", "duration_s=0.3", "--seed", "1",
              "--output", "paper.log", "--truth", "truth.csv")
    assert sim.returncode == 0, sim.stderr
    for estimator in ("isothermal", "kalman"):  # the lean Kalman core: no filterpy needed
        replay = run("replay", "paper.log", "--estimator", estimator,
                     "--output", f"{estimator}.log", "--csv", f"{estimator}.csv")
        assert replay.returncode == 0, replay.stderr
        assert (work / f"{estimator}.log").stat().st_size > 0
    written = run("config", "--write", "etc")
    assert written.returncode == 0, written.stderr
    assert run("design", "--config", "etc/rtrate.yaml").returncode == 0

    lean = subprocess.run(
        [str(venv / "bin/python"), "-c",
         ("import importlib.util as u\n"
         "print(*[m for m in ('filterpy', 'scipy', 'matplotlib') if u.find_spec(m)])\n"
         "from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config\n"
         "from rtrate.estimators.kalman.estimator import KalmanEstimator\n"
         "try:\n    KalmanEstimator(load_config(BUNDLED_CONFIG_PATH), core='filterpy-ekf')\n"
         "except Exception as err:\n    print(type(err).__name__, err)\n")],
        capture_output=True, text=True, env=env, cwd=work, timeout=300, check=False)
    assert lean.returncode == 0, lean.stderr
    found, message = lean.stdout.split("\n", 1)
    assert found == ""  # none of the reference chain is installed
    assert message.startswith("UsageError") and "rtrate[reference]" in message

    size_mb = _du_mb(venv)
    print(f"venv of `pip install rtrate`: {size_mb:.0f} MB")
    assert size_mb <= MAX_VENV_MB, f"the gateway venv is {size_mb:.0f} MB (goal <= {MAX_VENV_MB})"
