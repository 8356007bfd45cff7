"""The bundled default config and DBC, wherever rtrate runs from; ``rtrate config --write``.

One copy of each file exists in the source tree: ``config/rtrate.yaml`` and
``dbc/rtrate.dbc`` at the top of the checkout, edited there. A wheel carries the same
two files as package data under ``rtrate/_defaults/`` (``setup.py`` copies them when
the wheel is built), in the same relative layout, so the config's
``can.dbc: ../dbc/rtrate.dbc`` holds in the checkout and in an installed wheel alike:

    checkout                         installed wheel (site-packages)
    config/rtrate.yaml               rtrate/_defaults/config/rtrate.yaml
    dbc/rtrate.dbc                   rtrate/_defaults/dbc/rtrate.dbc
    rtrate/defaults.py               rtrate/defaults.py

Every command that takes ``--config`` (and ``rtrate simulate``'s ``--dbc``) defaults to
these. ``rtrate config --write DIR`` writes the config for ``/etc/rtrate``: the bundled
text with its comments, ``can.dbc`` pointing at the DBC written beside it, loaded
as the daemon will load it before anything is written.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from rtrate import __version__
from rtrate.errors import RtrateError, UsageError

_PACKAGE_DIR = Path(__file__).resolve().parent
PACKAGED_ROOT = _PACKAGE_DIR / "_defaults"  # in a wheel
CHECKOUT_ROOT = _PACKAGE_DIR.parent  # in the source tree (and an editable install)
CONFIG_NAME = "rtrate.yaml"
DBC_NAME = "rtrate.dbc"
_BUNDLED_DBC_LINE = "  dbc: ../dbc/rtrate.dbc"


def defaults_root() -> Path:
    """The directory holding ``config/`` and ``dbc/``: the wheel's package data, else the checkout."""
    if (PACKAGED_ROOT / "config" / CONFIG_NAME).is_file():
        return PACKAGED_ROOT
    return CHECKOUT_ROOT


BUNDLED_CONFIG_PATH = defaults_root() / "config" / CONFIG_NAME
BUNDLED_DBC_PATH = defaults_root() / "dbc" / DBC_NAME


def installable_config_text(bundled: str) -> str:
    """The bundled config's text for a directory that holds the DBC beside it.

    Only ``can.dbc`` changes (``../dbc/rtrate.dbc`` becomes ``rtrate.dbc``); a header
    says where the file came from. Raises RtrateError if the bundled text no longer has
    exactly one such line (the substitution would silently do nothing).
    """
    lines = bundled.split("\n")
    hits = [i for i, line in enumerate(lines) if line.split("#")[0].rstrip() == _BUNDLED_DBC_LINE]
    if len(hits) != 1:
        raise RtrateError(f"{BUNDLED_CONFIG_PATH}: expected one line {_BUNDLED_DBC_LINE.strip()!r}, "
                          f"found {len(hits)}")
    lines[hits[0]] = lines[hits[0]].replace("../dbc/rtrate.dbc", DBC_NAME, 1)
    header = [
        f"# Written by `rtrate config --write` (rtrate {__version__}) from the bundled default.",
        "# Edit for this vehicle: device constants (rtrate calibrate), can.channel, can.inputs.",
        "# can.dbc is relative to this file's directory: the DBC written beside it.",
    ]
    return "\n".join(header + lines)


def _write_atomically(path: Path, data: bytes) -> None:
    """Write under a temporary name in the same directory, mode 0644, then rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # the service reads it under a DynamicUser= UID
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_defaults(directory: Path, *, force: bool = False) -> tuple[Path, Path]:
    """Write ``rtrate.yaml`` and ``rtrate.dbc`` into ``directory``; (config path, DBC path).

    Refuses (UsageError) to replace existing files unless ``force``. The pair is loaded
    as the daemon will load it (from a temporary directory) before anything is written
    into ``directory``; each file is written under a temporary name and renamed.
    """
    from rtrate.config.model import load_config

    config_path, dbc_path = directory / CONFIG_NAME, directory / DBC_NAME
    if not force:
        existing = [str(p) for p in (config_path, dbc_path) if p.exists() or p.is_symlink()]
        if existing:
            raise UsageError(f"{' and '.join(existing)} already exist; --force replaces them")
    text = installable_config_text(BUNDLED_CONFIG_PATH.read_text(encoding="utf-8")).encode()
    dbc = BUNDLED_DBC_PATH.read_bytes()
    with tempfile.TemporaryDirectory(prefix="rtrate-config-") as tmp:
        (Path(tmp) / DBC_NAME).write_bytes(dbc)
        (Path(tmp) / CONFIG_NAME).write_bytes(text)
        load_config(Path(tmp) / CONFIG_NAME)
    directory.mkdir(mode=0o755, parents=True, exist_ok=True)
    _write_atomically(dbc_path, dbc)
    _write_atomically(config_path, text)
    return config_path, dbc_path


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``config``."""
    p = sub.add_parser(
        "config", help="where the bundled defaults are; write them for /etc/rtrate",
        description="Without options: print the paths of the bundled default config and DBC. "
                    "--write DIR writes a commented rtrate.yaml and rtrate.dbc into DIR "
                    "(e.g. /etc/rtrate), with can.dbc pointing at the DBC beside it.")
    p.add_argument("--write", metavar="DIR", type=Path,
                   help="write rtrate.yaml and rtrate.dbc into DIR (created if missing)")
    p.add_argument("--force", action="store_true", help="replace existing files in DIR")
    p.set_defaults(func=config_command)


def config_command(args: argparse.Namespace) -> int:
    """``rtrate config``: print the bundled paths, or ``--write DIR``."""
    if args.write is None:
        if args.force:
            raise UsageError("--force only applies to --write")
        print(f"config {BUNDLED_CONFIG_PATH}\ndbc    {BUNDLED_DBC_PATH}")
        return 0
    for path in write_defaults(args.write, force=args.force):
        print(path)
    return 0
