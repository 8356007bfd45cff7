"""Config files rtrate must refuse with a clear error, shared by the loader and reload tests.

Each case turns a good config (the text of ``tests.support.fakes.config_text``) into a bad
one at a path: issue 12's config fuzz cases (non-UTF-8, huge integers, ``!!int 1.5``, deep
nesting, NUL in ``can.dbc``, absurd or zero physics, wrong channel types, billion laughs,
duplicate keys, an empty file, ``/dev/zero``) plus the DBC failures a config can lead to.
``key_path`` is the ConfigError's key path ('' for file-level errors); DBC cases have
``dbc=True``: the config loads and building the pipeline raises DbcError.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tests.support.fakes import DBC

Make = Callable[[Path, str], None]


@dataclass(frozen=True)
class BadConfig:
    """One refused config: how to make it, and what the error must say."""

    id: str
    make: Make
    key_path: str
    fragment: str
    dbc: bool = False


def _replaced(old: str, new: str | bytes) -> Make:
    def make(path: Path, good: str) -> None:
        assert old in good, old
        raw = good.encode("utf-8")
        replacement = new if isinstance(new, bytes) else new.encode("utf-8")
        path.write_bytes(raw.replace(old.encode("utf-8"), replacement, 1))
    return make


def _prefixed(text: str) -> Make:
    def make(path: Path, good: str) -> None:
        path.write_text(text + good, encoding="utf-8")
    return make


def _written(data: bytes) -> Make:
    def make(path: Path, good: str) -> None:
        path.write_bytes(data)
    return make


def _linked(target: str) -> Make:
    def make(path: Path, good: str) -> None:
        path.unlink(missing_ok=True)
        path.symlink_to(target)
    return make


def _padded(n_bytes: int) -> Make:
    def make(path: Path, good: str) -> None:
        path.write_text(good + "#" * n_bytes + "\n", encoding="utf-8")
    return make


def _with_dbc(dbc_text: str | None, target: str | None = None) -> Make:
    """The good config pointing at a DBC written beside it (or at ``target``)."""
    def make(path: Path, good: str) -> None:
        dbc = path.with_name("bad.dbc")
        if dbc_text is not None:
            dbc.write_text(dbc_text, encoding="cp1252")
        where = target or str(dbc)
        assert f"dbc: {DBC}" in good
        path.write_text(good.replace(f"dbc: {DBC}", f"dbc: {where}"), encoding="utf-8")
    return make


def _without_message(name: str) -> str:
    """The project's DBC without message ``name`` (its BO_ block and references)."""
    text = DBC.read_text(encoding="cp1252")
    blocks = text.split("\n\n")
    kept = [b for b in blocks if not b.startswith("BO_ ") or f" {name}:" not in b.split("\n")[0]]
    frame_id = next(b.split()[1] for b in blocks if b.startswith("BO_ ") and f" {name}:" in b)
    lines = [ln for ln in "\n\n".join(kept).split("\n") if f" {frame_id} " not in ln]
    return "\n".join(lines)


_LAUGHS = "".join(
    f"{name}: &{name} [{', '.join([prev] * 9)}]\n"
    for name, prev in zip("abcdefghi", ['"lol"', "*a", "*b", "*c", "*d", "*e", "*f", "*g", "*h"])
)

CASES: tuple[BadConfig, ...] = (
    BadConfig("not-utf8", _replaced("# rtrate configuration", b"# rtrate configuration caf\xe9"),
              "", "not UTF-8 text: byte 0xe9 at line 1, column 27"),
    BadConfig("integer-over-1e308", _replaced("container_volume_m3: 4.0e-5",
              "container_volume_m3: 1" + "0" * 400), "device.container_volume_m3",
              "an integer of 401 characters"),
    BadConfig("integer-over-4300-digits", _replaced("tube_channels: 54",
              "tube_channels: 1" + "0" * 5000), "device.tube_channels",
              "an integer of 5001 characters"),
    BadConfig("bang-int-1.5", _replaced("tube_channels: 54", "tube_channels: !!int 1.5"),
              "device.tube_channels", "cannot read '1.5' as !!int"),
    BadConfig("nesting-3000-deep", _replaced("log_level: info",
              "log_level: " + "[" * 3000 + "]" * 3000), "log_level" + "[0]" * 31,
              "nested deeper than 32 levels"),
    BadConfig("nul-in-can.dbc", _replaced(f"dbc: {DBC}", f'dbc: "{DBC}\\0x"'), "can.dbc",
              "expected a non-empty string without control characters"),
    BadConfig("raw-nul-byte", _replaced("log_level: info", b"log_level: info\x00"), "",
              "not valid YAML at line 4, column 16: character #x0000 is not allowed"),
    BadConfig("sutherland-t0-1e308", _replaced("sutherland_t0_k: 273.15", "sutherland_t0_k: 1e308"),
              "gas.sutherland_t0_k", "expected a value <= 1000 in K"),
    BadConfig("gas-constant-1e300", _replaced("gas_constant_j_kg_k: 287.0",
              "gas_constant_j_kg_k: 1e300"), "gas.gas_constant_j_kg_k", "expected a value <= 5000"),
    BadConfig("heat-transfer-0", _replaced("heat_transfer_w_k: 1.12", "heat_transfer_w_k: 0"),
              "device.heat_transfer_w_k", "expected a value >= 0.001 in W/K, got 0"),
    BadConfig("bool-for-a-number", _replaced("container_volume_m3: 4.0e-5",
              "container_volume_m3: yes"), "device.container_volume_m3",
              "expected a number in m³, got bool True"),
    BadConfig("channel-with-a-space", _replaced("channel: rtrate-", "channel: rtrate- "),
              "can.channel", "without spaces or control characters"),
    BadConfig("channel-a-mapping", _replaced("channel: rtrate-", "channel: {a: 1}\n  #"),
              "can.channel", "expected a channel name (a string), got dict {'a': 1}"),
    BadConfig("channel-nan", _replaced("channel: rtrate-", "channel: .nan\n  #"),
              "can.channel", "expected a channel name (a string), got float nan"),
    BadConfig("billion-laughs", _prefixed(_LAUGHS), "e[0]",
              "aliases stand for more than 10000 nodes"),
    BadConfig("recursive-alias", _replaced("log_level: info", "log_level: &x [*x]"),
              "log_level[0]", "refers to a node that contains it"),
    BadConfig("python-tag", _replaced("log_level: info", "log_level: !!python/name:os.system info"),
              "log_level", "is not supported"),
    BadConfig("duplicate-stale-timeout", _replaced("stale_timeout_s: 0.005",
              "stale_timeout_s: 0.005\n  stale_timeout_s: 5.0"), "timing.stale_timeout_s",
              "duplicate key: written at line"),
    BadConfig("duplicate-section", _prefixed("timing: {}\n"), "timing", "duplicate key"),
    BadConfig("empty-file", _written(b""), "", "the config is empty"),
    BadConfig("only-comments", _written(b"# nothing here\n"), "", "the config is empty"),
    BadConfig("dev-zero", _linked("/dev/zero"), "", "larger than 256 KiB, the limit for a config file"),
    BadConfig("dev-urandom", _linked("/dev/urandom"), "", "larger than 256 KiB"),
    BadConfig("over-256-KiB", _padded(256 * 1024), "", "larger than 256 KiB"),
    BadConfig("dbc-dev-zero", _with_dbc(None, "/dev/zero"), "can.dbc",
              "larger than 4 MiB, the limit for a DBC file", dbc=True),
    BadConfig("dbc-garbage", _with_dbc("BO_ 1 X: 8 Y\n SG_ \x00 ???\n"), "can.dbc",
              "not a valid DBC file: DBC: \"Invalid syntax at line 2", dbc=True),
    BadConfig("dbc-empty", _with_dbc(""), "can.dbc", "not a valid DBC file: it is empty", dbc=True),
    BadConfig("dbc-missing", _with_dbc(None, "/nonexistent/rtrate.dbc"), "can.dbc",
              "cannot read the DBC file: No such file or directory", dbc=True),
    BadConfig("dbc-without-brake-rate", _with_dbc(_without_message("BRAKE_RATE")),
              "can.outputs.brake_rate.message", "BRAKE_RATE", dbc=True),
)

CONFIG_CASES = tuple(case for case in CASES if not case.dbc)
DBC_CASES = tuple(case for case in CASES if case.dbc)
