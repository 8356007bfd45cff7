"""Build hook: the wheel carries the default config and DBC as package data.

Their one editable copy stays at the top of the tree (config/rtrate.yaml,
dbc/rtrate.dbc); building a wheel copies them to rtrate/_defaults/ in the same
relative layout, where rtrate.defaults finds them after `pip install`. An editable
install reads them from the checkout instead. Everything else is in pyproject.toml.

With RTRATE_COMPILE=1 the Kalman estimator's modules (COMPILED) are also compiled with
mypyc into C extensions (the same source: output bit for bit the same, the step about 4×
faster; bench/kalman_step.py). That needs mypy and a C compiler at build time, so it is
opt-in: ``RTRATE_COMPILE=1 pip install --no-build-isolation .`` (or ``pip wheel``) in an
environment with setuptools, wheel and mypy, or ``make compile`` for an editable checkout
(``make uncompile`` removes the extensions). The wheel is then platform-specific.
Without it rtrate stays pure Python.
"""

import os
from typing import Any
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
DEFAULTS = ("config/rtrate.yaml", "dbc/rtrate.dbc")
COMPILED = (  # the per-PD-sample path of the Kalman estimator
    "rtrate/estimators/kalman/core.py",
    "rtrate/estimators/kalman/model.py",
    "rtrate/estimators/kalman/estimator.py",
    "rtrate/estimators/kalman/health.py",
    "rtrate/estimators/kalman/pitime.py",
    "rtrate/estimators/kalman/prior.py",
    "rtrate/estimators/lagcomp.py",
    "rtrate/estimators/offset.py",
)


def compiled_extensions() -> list[Any]:
    """mypyc's extensions of COMPILED when RTRATE_COMPILE=1, else none."""
    if os.environ.get("RTRATE_COMPILE", "0") != "1":
        return []
    try:
        from mypyc.build import mypycify
    except ModuleNotFoundError:
        raise SystemExit("setup.py: RTRATE_COMPILE=1 needs mypy (mypyc) installed in the build "
                         "environment: pip install mypy, then pip install --no-build-isolation") from None
    # group_name: the shared runtime module goes into the package (rtrate/_estimators__mypyc),
    # where an editable install finds it too, not beside setup.py
    return mypycify([str(ROOT / m) for m in COMPILED], opt_level="3",
                    group_name="rtrate._estimators")


class BuildPyWithDefaults(build_py):
    """build_py, then the defaults into <build>/rtrate/_defaults/ (not for editable installs)."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        for relative in DEFAULTS:
            source = ROOT / relative
            if not source.is_file():
                raise SystemExit(f"setup.py: {source} is missing; the wheel needs it")
            target = Path(self.build_lib) / "rtrate" / "_defaults" / relative
            self.mkpath(str(target.parent))
            self.copy_file(str(source), str(target))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            outputs += [str(Path(self.build_lib) / "rtrate" / "_defaults" / r) for r in DEFAULTS]
        return outputs


setup(cmdclass={"build_py": BuildPyWithDefaults}, ext_modules=compiled_extensions())
