"""Build hook: the wheel carries the default config and DBC as package data.

Their one editable copy stays at the top of the tree (config/rtrate.yaml,
dbc/rtrate.dbc); building a wheel copies them to rtrate/_defaults/ in the same
relative layout, where rtrate.defaults finds them after `pip install`. An editable
install reads them from the checkout instead. Everything else is in pyproject.toml.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
DEFAULTS = ("config/rtrate.yaml", "dbc/rtrate.dbc")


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


setup(cmdclass={"build_py": BuildPyWithDefaults})
