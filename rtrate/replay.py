"""`rtrate replay`: the live pipeline over a recorded log, deterministic to the byte."""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from rtrate.config.args import add_config_argument, config_from_args
from rtrate.config.model import Config
from rtrate.errors import LogFormatError, UsageError
from rtrate.logs.files import BadLine, CandumpWriter, DropCount, LogReader
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus

CSV_HEADER = "t_s,p_i_kpa,p_d_kpa,p_b_kpa,dpdt_kpa_s,temperature_c,status\n"
_MAX_REPORTED_BAD_LINES = 20


@dataclass(slots=True)
class ReplaySummary:
    """What a replay read, rejected and produced."""

    input_path: str
    estimator: str
    frames_read: int = 0
    sensor_frames: int = 0
    accepted: int = 0
    bad_lines: int = 0
    dropped_by_kernel: int = 0
    rejections: dict[str, int] = field(default_factory=dict)
    outputs_by_status: dict[str, int] = field(default_factory=dict)
    bad_line_reports: list[str] = field(default_factory=list)
    diag_frames: int = 0

    def format(self) -> str:
        """Multi-line human summary."""
        lines = [
            f"replay of {self.input_path} with the {self.estimator} estimator",
            f"  frames read        {self.frames_read}",
            f"  sensor frames      {self.sensor_frames} ({self.accepted} accepted)",
            f"  malformed lines    {self.bad_lines}",
        ]
        if self.dropped_by_kernel:
            lines.append(f"  kernel drops       {self.dropped_by_kernel} (DROPCOUNT lines)")
        if self.rejections:
            lines.append("  rejections")
            lines += [f"    {k:<20} {v}" for k, v in sorted(self.rejections.items())]
        lines.append("  BRAKE_RATE outputs")
        lines += [f"    {k:<20} {v}" for k, v in self.outputs_by_status.items()]
        lines.append(f"  RTRATE_DIAG        {self.diag_frames}")
        for report in self.bad_line_reports:
            lines.append(f"  bad line: {report}")
        if self.bad_lines > len(self.bad_line_reports):
            lines.append(f"  ... and {self.bad_lines - len(self.bad_line_reports)} more bad lines")
        return "\n".join(lines)


def replay(
    input_path: Path,
    config: Config,
    *,
    output: Path | None = None,
    csv_path: Path | None = None,
    strict: bool = False,
    progress: TextIO | None = None,
    start_s: float | None = None,
) -> ReplaySummary:
    """Run ``config``'s pipeline over a log; write the frames rtrate would send and a CSV.

    Only the configured sensor ids (and error frames) reach the pipeline, as the live
    daemon's kernel filters let only those through; ``start_s`` starts the output clock
    as the daemon's start did (default: the first frame's timestamp). Raises
    LogFormatError on the first malformed line when ``strict``.
    """
    _refuse_overwriting(input_path, {"--output": output, "--csv": csv_path})
    pipeline = Pipeline(config)
    sensor_ids = frozenset(
        pipeline.decoder.decoder(q).layout.frame_id for q in pipeline.decoder.quantities
    )
    summary = ReplaySummary(str(input_path), pipeline.estimator.name)
    # outputs go to temporary names beside their final ones, renamed once complete: a run
    # that fails or is interrupted leaves no half file under the name the user gave
    out_tmp = _partial(output) if output else None
    csv_tmp = _partial(csv_path) if csv_path else None
    writer = CandumpWriter(out_tmp) if out_tmp else None
    csv = csv_tmp.open("w", encoding="ascii", newline="\n") if csv_tmp else None
    complete = False
    try:
        if csv:
            csv.write(CSV_HEADER)
        with LogReader(input_path, id_filter=sensor_ids) as reader:
            meter = _Progress(progress, reader.total_bytes) if progress else None
            # through a silence longer than timing.timestamp_jump_s the daemon's idle ticks keep
            # sending: process() hands those frames here a second at a time (Pipeline.idle_sink)
            pipeline.idle_sink = lambda idle: _write(idle, writer, csv, pipeline, summary)
            if start_s is not None:
                _write(pipeline.start(start_s), writer, csv, pipeline, summary)
            for n, item in enumerate(reader):
                if isinstance(item, CanFrame):
                    out = pipeline.process(item)
                elif isinstance(item, BadLine):
                    summary.bad_lines += 1
                    report = f"{item.source}:{item.line_number}: {item.reason}: {item.text!r}"
                    if strict:
                        raise LogFormatError(item.source, item.line_number, f"{item.reason}: {item.text!r}")
                    if len(summary.bad_line_reports) < _MAX_REPORTED_BAD_LINES:
                        summary.bad_line_reports.append(report)
                    continue
                elif isinstance(item, DropCount):
                    summary.dropped_by_kernel += item.count
                    continue
                else:  # pragma: no cover - LogItem is closed
                    continue
                _write(out, writer, csv, pipeline, summary)
                if meter and n % 4096 == 0:
                    meter.update(reader.bytes_read)
            if meter:
                meter.finish()
            stats = reader.stats
        summary.frames_read = stats.frames + stats.skipped_by_filter
        complete = True
    finally:
        if writer:
            writer.stop()
        if csv:
            csv.close()
        for tmp, final in ((out_tmp, output), (csv_tmp, csv_path)):
            if tmp is not None and final is not None:
                if complete:
                    os.replace(tmp, final)
                else:
                    tmp.unlink(missing_ok=True)
    counters = pipeline.counters
    summary.sensor_frames = counters.sensor_frames
    summary.accepted = counters.accepted
    rejections = Counter({v.value: n for v, n in pipeline.decoder.counts.items() if n and v.value != "valid" and v.value != "ignored"})
    if counters.implausible:
        rejections["implausible_p_i"] = counters.implausible
    if counters.unpaired:
        rejections["unpaired_pd"] = counters.unpaired
    if counters.bad_timestamps:
        rejections["bad_timestamp"] = counters.bad_timestamps
    summary.rejections = dict(rejections)
    summary.outputs_by_status = {
        s.name: pipeline.outputs_by_status[s] for s in RateStatus if pipeline.outputs_by_status[s]
    }
    return summary


def _write(
    out: list[CanFrame], writer: CandumpWriter | None, csv: TextIO | None,
    pipeline: Pipeline, summary: ReplaySummary,
) -> None:
    rate_id = pipeline.rate_frame_id
    for frame in out:
        if writer:
            writer.write(frame)
        if frame.arbitration_id == rate_id:
            if csv:
                csv.write(pipeline.csv_row(frame))
        else:
            summary.diag_frames += 1


class _Progress:
    """A one-line progress bar on a terminal stream."""

    def __init__(self, stream: TextIO, total: int | None) -> None:
        self._stream = stream
        self._total = total or 0

    def update(self, done: int) -> None:
        if self._total <= 0:
            return
        share = min(done / self._total, 1.0)
        bar = "#" * int(share * 30)
        self._stream.write(f"\rreplay [{bar:<30}] {share * 100:5.1f} %")
        self._stream.flush()

    def finish(self) -> None:
        self.update(self._total)
        self._stream.write("\n")
        self._stream.flush()


def progress_stream() -> TextIO | None:
    """stderr when it is a terminal, else None (no progress bar in logs and CI)."""
    return sys.stderr if sys.stderr.isatty() else None


def _refuse_overwriting(input_path: Path, outputs: dict[str, Path | None]) -> None:
    """UsageError (exit 2) if an output is the input (same path, a link to it, a hard link)
    or two outputs are one file; checked before anything is opened."""
    seen: dict[str, Path] = {"the input": input_path}
    for option, path in outputs.items():
        if path is None:
            continue
        for name, other in seen.items():
            if _same_file(path, other):
                raise UsageError(f"{option} {path} is {name} ({other}); refusing to overwrite it")
        seen[option] = path


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist yet: not the same file
        return False


def _partial(path: Path) -> Path:
    """The temporary name a output is written under until it is complete."""
    return path.with_name(f".{path.name}.partial-{os.getpid()}")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``replay``."""
    p = sub.add_parser("replay", help="run the pipeline over a recorded CAN log")
    p.add_argument("input", metavar="INPUT", help="candump -L log, or .asc/.blf/.trc/.csv/.mf4")
    add_config_argument(p, estimator=True)
    p.add_argument("--output", metavar="OUT.log", help="candump log of the frames rtrate sends")
    p.add_argument("--csv", metavar="OUT.csv", help="CSV of the estimates")
    p.add_argument("--strict", action="store_true", help="fail on the first malformed line")
    p.add_argument("--quiet", action="store_true", help="no summary, no progress bar")
    p.add_argument("--start", type=float, metavar="T_S",
                   help="start the output clock at T_S (the daemon logs its own; default: first frame)")
    p.set_defaults(func=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    """``rtrate replay``: run the pipeline over a recorded log, print the summary."""
    summary = replay(
        Path(args.input), config_from_args(args),
        output=Path(args.output) if args.output else None,
        csv_path=Path(args.csv) if args.csv else None,
        strict=args.strict,
        progress=None if args.quiet else progress_stream(),
        start_s=args.start,
    )
    if not args.quiet:
        print(summary.format())
    return 0
