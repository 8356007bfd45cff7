"""Write calibrated values into a copy of the config, line by line, so comments survive.

The config stores the tube's geometry, not K, so a fitted K is written as an *effective*
``device.tube_radius_m`` that reproduces it with the configured n, L and V
(K ∝ r⁴: r_eff = r (K_fit/K_cfg)^(1/4)); a fitted h_i·S_i goes to
``device.heat_transfer_w_k``. Only the value token of those lines changes: indentation,
the user's trailing comment (kept at its column where the new value fits) and every other
line stay byte for byte. A one-line ``# rtrate calibrate: ...`` note above each edited
key records where the value came from (a previous note there is replaced, not stacked).
A key that is absent is added at the end of the ``device:`` block. A ``device:`` written
in flow style (``device: {...}``) cannot be edited this way and is refused. The result
is parsed with the config loader before it is written, and must reproduce the fitted K
and h_i·S_i.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

from rtrate.config.model import Config, parse_config
from rtrate.errors import CalibrationError, ConfigError

NOTE_PREFIX = "# rtrate calibrate:"
_SECTION = re.compile(r"^(?P<name>[A-Za-z_][\w]*)[ \t]*:[ \t]*(?P<rest>[^#]*?)[ \t]*(#.*)?$")
_KEY = re.compile(
    r"^(?P<indent>[ ]+)(?P<key>[A-Za-z_][\w]*)(?P<colon>[ \t]*:)(?P<sp>[ \t]*)"
    r"(?P<value>[^#]*?)(?P<tail>[ \t]*#.*)?$")


@dataclass(frozen=True, slots=True)
class Edit:
    """One value to set in the ``device`` section, with its provenance note."""

    key: str
    value: float
    note: str


def format_number(value: float) -> str:
    """A YAML float with 7 significant digits that every YAML reader takes as a float."""
    text = f"{value:.6e}" if value != 0.0 and abs(value) < 1e-2 else f"{value:.7g}"
    if "e" in text and "." not in text.split("e")[0]:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    elif "e" not in text and "." not in text:
        text += ".0"
    return text


def _newline(text: str) -> str:
    return "\r\n" if "\r\n" in text else "\n"


def edit_device_values(text: str, edits: list[Edit], where: str = "<config>") -> str:
    """``text`` with each edit's key set in the top-level ``device:`` block."""
    nl = _newline(text)
    lines = text.splitlines()
    start = None
    for i, line in enumerate(lines):
        m = _SECTION.match(line)
        if m and m.group("name") == "device":
            if m.group("rest"):
                raise CalibrationError(
                    f"{where}:{i + 1}: device is written in flow style ({m.group('rest')[:40]}...); "
                    "expected a block mapping ('device:' with one key per line) to edit values "
                    "line by line — convert it, or set the values by hand")
            start = i
            break
    if start is None:
        lines += ["", "device:"]
        start = len(lines) - 1
    end = len(lines)
    for j in range(start + 1, len(lines)):
        line = lines[j]
        if line.strip() and not line[0].isspace() and not line.lstrip().startswith("#"):
            end = j
            break
    indent = None
    for j in range(start + 1, end):
        m = _KEY.match(lines[j])
        if m:
            indent = m.group("indent")
            break
    indent = indent or "  "
    for edit in edits:
        lines, end = _set(lines, start, end, indent, edit)
    out = nl.join(lines)
    return out + nl if text.endswith(("\n", "\r")) or not text else out


def _set(lines: list[str], start: int, end: int, indent: str, edit: Edit) -> tuple[list[str], int]:
    """Set one key inside lines[start+1:end]; returns the lines and the block's new end."""
    value = format_number(edit.value)
    note = f"{indent}{NOTE_PREFIX} {edit.note}"
    for j in range(start + 1, end):
        m = _KEY.match(lines[j])
        if not m or m.group("indent") != indent or m.group("key") != edit.key:
            continue
        prefix = f"{indent}{edit.key}{m.group('colon')}{m.group('sp') or ' '}"
        tail = m.group("tail") or ""
        if tail:
            column = len(m.group(0)) - len(tail.lstrip(" \t"))
            comment = tail.lstrip(" \t")
            pad = max(1, column - len(prefix) - len(value))
            new = f"{prefix}{value}{' ' * pad}{comment}"
        else:
            new = f"{prefix}{value}"
        lines[j] = new
        if j - 1 > start and lines[j - 1].lstrip().startswith(NOTE_PREFIX):
            lines[j - 1] = note
        else:
            lines.insert(j, note)
            end += 1
        return lines, end
    # absent: append after the block's last non-blank line
    last = start
    for j in range(start + 1, end):
        if lines[j].strip():
            last = j
    lines[last + 1:last + 1] = [note, f"{indent}{edit.key}: {value}"]
    return lines, end + 2


@dataclass(frozen=True, slots=True)
class WriteReport:
    """What was written where."""

    path: Path
    edits: tuple[Edit, ...]
    warnings: tuple[str, ...]


def write_config(config: Config, source_text: str, out_path: Path, edits: list[Edit], *,
                 k_expected: float, heat_transfer_expected: float) -> WriteReport:
    """Write the edited config to ``out_path`` (atomically) after checking it round-trips."""
    where = str(config.source) if config.source else "<config>"
    text = edit_device_values(source_text, edits, where)
    try:
        check = parse_config(text, source=out_path)
    except ConfigError as err:
        raise CalibrationError(f"the edited config would not load: {err}") from err
    k_new = check.rate_coefficient_per_pa_s()
    if abs(k_new / k_expected - 1.0) > 1e-5:
        raise CalibrationError(f"the edited config gives K = {k_new:.7g} 1/(Pa·s), expected "
                               f"{k_expected:.7g}; not written")
    if abs(check.device.heat_transfer_w_k - heat_transfer_expected) > 1e-6 * max(1.0, heat_transfer_expected):
        raise CalibrationError("the edited config does not carry the fitted h_i·S_i; not written")
    warnings: list[str] = []
    moved = config.source is not None and out_path.resolve().parent != config.source.resolve().parent
    if moved and check.can.dbc_path != config.can.dbc_path:
            warnings.append(f"relative paths resolve against {out_path.parent}: can.dbc now points "
                        f"to {check.can.dbc_path} (was {config.can.dbc_path})")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.name}.", dir=out_path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, out_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return WriteReport(out_path, tuple(edits), tuple(warnings))
