"""`rtrate replay`: the live pipeline over a recorded log, deterministic to the byte."""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import repeat
from operator import itemgetter
from pathlib import Path
from typing import TextIO

import numpy as np

from rtrate.config.args import add_config_argument, config_from_args
from rtrate.config.model import Config
from rtrate.errors import LogFormatError, UsageError
from rtrate.logs.files import (
    MAX_LINE_BYTES,
    TIMESTAMP_LIMIT_S,
    BadLine,
    Batch,
    CandumpWriter,
    DropCount,
    LogReader,
)
from rtrate.pipeline.pipeline import Measured, Pipeline
from rtrate.values import CanFrame, RateStatus

CSV_HEADER = "t_s,p_i_kpa,p_d_kpa,p_b_kpa,dpdt_kpa_s,temperature_c,status\n"
_MAX_REPORTED_BAD_LINES = 20
EXIT_INPUT_STOPPED = 1  # reading ended before the end of the input (rtrate.cli.EXIT_ERROR)
EXIT_STRICT = 4  # malformed input under --strict (rtrate.cli.EXIT_STRICT)
_BEFORE_ANY = -math.inf


@dataclass(slots=True)
class ReplaySummary:
    """What a replay read, rejected and produced, and why its reading stopped if it did."""

    input_path: str
    estimator: str
    channel: str = ""
    channel_reason: str = ""
    frames_read: int = 0  # frames of the replayed channel, every id
    other_channels: int = 0  # frames of other channels (error frames too): not replayed
    sensor_frames: int = 0
    accepted: int = 0
    bad_lines: int = 0
    dropped_by_kernel: int = 0
    clock_resets: int = 0
    first_clock_reset: str = ""
    rejections: dict[str, int] = field(default_factory=dict)
    outputs_by_status: dict[str, int] = field(default_factory=dict)
    bad_line_reports: list[str] = field(default_factory=list)
    diag_frames: int = 0
    notes: list[str] = field(default_factory=list)
    stopped: str | None = None  # why reading ended before the input's end (None: it did not)
    strict_stop: bool = False  # stopped by --strict on a malformed line

    def format(self) -> str:
        """Multi-line human summary."""
        lines = [
            f"replay of {self.input_path} with the {self.estimator} estimator",
            f"  channel            {self.channel} ({self.channel_reason})",
            f"  frames read        {self.frames_read}",
            f"  other channels     {self.other_channels} (not replayed)",
            f"  sensor frames      {self.sensor_frames} ({self.accepted} accepted)",
            f"  malformed lines    {self.bad_lines}",
            f"  clock resets       {self.clock_resets}"
            + (f" (the first {self.first_clock_reset})" if self.first_clock_reset else ""),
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
        lines += [f"  note: {note}" for note in self.notes]
        if self.stopped is None:
            lines.append("  reading            to the end of the input")
        elif self.strict_stop:
            lines.append("  reading stopped    by --strict at the first malformed line")
        else:
            lines.append(f"  reading stopped    {self.stopped}")
        return "\n".join(lines)


class _ClockResets:
    """Counts the frames that restart the output clock: a step forward beyond
    ``timing.timestamp_jump_s`` or back beyond ``timing.max_skew_s`` (rtrate.pipeline.clock)."""

    __slots__ = ("_reader", "count", "first")

    def __init__(self, reader: LogReader) -> None:
        self.count = 0
        self.first = ""
        self._reader = reader

    def scan(self, batch: Batch, last_s: float, jump_s: float, skew_s: float) -> float:
        """:meth:`note` every restart among a batch of frames only; the last timestamp after it."""
        frames: list[CanFrame] = batch.items  # type: ignore[assignment]
        t = np.fromiter(map(_TIMESTAMP, frames), np.float64, len(frames))
        before = np.empty_like(t)
        before[0], before[1:] = last_s, t[:-1]
        # the rule of the frame loop in replay(): forward beyond jump_s or back beyond skew_s
        if last_s != _BEFORE_ANY and np.all(t >= before) and np.all(t - before <= jump_s):
            return float(t[-1])
        for frame in frames:
            last_s = self.follow(frame, last_s, jump_s, skew_s, batch)
        return last_s

    def follow(self, frame: CanFrame, last_s: float, jump_s: float, skew_s: float,
               batch: Batch) -> float:
        """:meth:`note` ``frame`` if it restarts the clock; the last timestamp after it."""
        t_s = frame[0]
        if t_s >= last_s:  # the clock's restart rule (rtrate.pipeline.clock)
            if t_s - last_s > jump_s:
                self.note(t_s, last_s, frame, batch)
            return t_s
        if t_s < last_s - skew_s:
            self.note(t_s, last_s, frame, batch)
            return t_s
        return last_s

    def note(self, t_s: float, last_s: float, frame: CanFrame, batch: Batch) -> None:
        if last_s == _BEFORE_ANY:  # the first frame starts the clock
            return
        self.count += 1
        if not self.first:
            where = self._reader.where(batch.line_of(frame))
            self.first = f"at {where}: {t_s:.6f} s after {last_s:.6f} s"


class _Outputs:
    """The frames replay sends, in order: to the output log a list at a time (:meth:`flush`,
    after each batch of input), to the CSV a row per BRAKE_RATE frame, with the p_i and p_d
    of the pair it was published for (Pipeline.process_many's ``measured``)."""

    __slots__ = ("_csv", "_pending", "_pipeline", "_rate_id", "_summary", "_writer")

    def __init__(self, writer: CandumpWriter | None, csv: TextIO | None, pipeline: Pipeline,
                 summary: ReplaySummary) -> None:
        self._writer, self._csv, self._pipeline, self._summary = writer, csv, pipeline, summary
        self._rate_id = pipeline.rate_frame_id
        self._pending: list[CanFrame] = []

    @property
    def wants_measured(self) -> bool:
        """Whether :meth:`add` needs each frame's pair (for the CSV)."""
        return self._csv is not None

    def add(self, frames: list[CanFrame], measured: list[Measured | None] | None) -> None:
        """Frames to send, and (with a CSV) each one's pair or None; ``measured`` None: no pair."""
        self._pending += frames
        csv = self._csv
        if csv is None:
            return
        rate_id, row = self._rate_id, self._pipeline.csv_row
        pairs = repeat(None) if measured is None else measured
        csv.write("".join([row(frame, m) for frame, m in zip(frames, pairs)
                           if frame.arbitration_id == rate_id]))

    def flush(self) -> None:
        """Write what was added since the last flush to the output log, and count the DIAG frames."""
        pending = self._pending
        if not pending:
            return
        rate_frames = list(map(_ARBITRATION_ID, pending)).count(self._rate_id)
        self._summary.diag_frames += len(pending) - rate_frames
        if self._writer:
            self._writer.write_all(pending)
        pending.clear()

    def idle(self, frames: list[CanFrame], measured: list[Measured | None] | None) -> None:
        """What a silence owes (or the frames before it), written at once: an hour's
        keep-alives never sit in memory."""
        self.add(frames, measured)
        self.flush()


_ARBITRATION_ID = itemgetter(1)
_TIMESTAMP = itemgetter(0)


def _only_frames(items: Sequence[object]) -> bool:
    """True when a batch holds CanFrames only (no bad line, no DROPCOUNT)."""
    return bool(items) and items[0].__class__ is CanFrame and len(set(map(type, items))) == 1


def check_start(start_s: float | None) -> None:
    """UsageError unless ``start_s`` (``--start``) is None or a time in the logs' range."""
    if start_s is not None and not 0.0 <= start_s < TIMESTAMP_LIMIT_S:
        raise UsageError(f"--start {start_s!r}: expected seconds since 1970 below "
                         f"{TIMESTAMP_LIMIT_S:.0f} (the year 2200), as the logs' timestamps")


def choose_channel(
    input_path: Path, config_channel: str, sensor_ids: frozenset[int], requested: str | None,
    *, max_line_bytes: int = MAX_LINE_BYTES,
) -> tuple[str, str]:
    """The channel to replay and why: ``requested`` (``--channel``); else the config's
    ``can.channel`` if the log has a frame on it; else the one channel that carries the
    sensor ids; else the log's only channel. UsageError (exit 2) when that leaves a choice,
    naming each channel with its sensor-frame count.

    Finding the log's channels reads it until a frame of the config's channel, so a log
    without one is read twice. A line or read that fails here is reported by the replay.
    """
    if requested is not None:
        if not requested or requested.split() != [requested]:
            raise UsageError(f"--channel {requested!r}: expected an interface name such as "
                             "can0, or a channel number of an .asc/.blf/.trc file such as 1")
        return requested, "--channel"
    frames: Counter[str] = Counter()
    sensor: Counter[str] = Counter()
    with LogReader(input_path, max_line_bytes=max_line_bytes) as reader:
        try:
            for item in reader:
                if item.__class__ is CanFrame:
                    channel = item.channel
                    if channel == config_channel:
                        return config_channel, "the config's can.channel"
                    frames[channel] += 1
                    if not item.is_error_frame and item.arbitration_id in sensor_ids:
                        sensor[channel] += 1
        except LogFormatError:
            pass  # the replay itself stops there and says why
    carriers = [name for name in frames if sensor[name]]
    if len(carriers) == 1:
        return carriers[0], "the only channel with sensor frames"
    if not carriers and len(frames) <= 1:
        if frames:
            return next(iter(frames)), "the log's only channel"
        return config_channel, "the config's can.channel; the log has no frames"
    ids = ", ".join(f"{i:X}" for i in sorted(sensor_ids))
    listing = ", ".join(f"{name} ({sensor[name]} sensor frames)"
                        for name in sorted(frames, key=_channel_order))
    what = ("carries the sensor ids on more than one channel" if carriers
            else f"has no frame with a sensor id ({ids}) on any channel")
    raise UsageError(f"{input_path} {what}, and none is the config's can.channel "
                     f"'{config_channel}'; choose one with --channel: {listing}")


def _channel_order(name: str) -> tuple[bool, int, str]:
    return (not name.isdigit(), int(name) if name.isdigit() else 0, name)


def replay(
    input_path: Path,
    config: Config,
    *,
    output: Path | None = None,
    csv_path: Path | None = None,
    strict: bool = False,
    progress: TextIO | None = None,
    start_s: float | None = None,
    channel: str | None = None,
    max_line_bytes: int = MAX_LINE_BYTES,
) -> ReplaySummary:
    """Run ``config``'s pipeline over a log; write the frames rtrate would send and a CSV.

    Only one channel's frames reach the pipeline (:func:`choose_channel`), and of those
    only the configured sensor ids and error frames, as the live daemon's kernel filters
    let only those through; ``start_s`` starts the output clock as the daemon's start did
    (default: the first frame's timestamp). Reading stops at the first malformed line
    when ``strict``, and wherever the input cannot be read further: ``stopped`` in the
    summary says where and why. The outputs are kept, complete for what was read, unless
    ``strict`` stopped it or it failed. UsageError for an output that is the input, an
    out-of-range ``start_s`` or an ambiguous channel; LogFormatError (line 0) for an input
    that cannot be opened.
    """
    _refuse_overwriting(input_path, {"--output": output, "--csv": csv_path})
    check_start(start_s)
    pipeline = Pipeline(config)
    sensor_ids = frozenset(
        pipeline.decoder.decoder(q).layout.frame_id for q in pipeline.decoder.quantities
    )
    chosen, why = choose_channel(input_path, config.can.channel, sensor_ids, channel,
                                 max_line_bytes=max_line_bytes)
    summary = ReplaySummary(str(input_path), pipeline.estimator.name, chosen, why)
    reader = LogReader(input_path, id_filter=sensor_ids, channel=chosen,
                       max_line_bytes=max_line_bytes, stop_at_bad=strict)
    jump_s, skew_s = config.timing.timestamp_jump_s, config.timing.max_skew_s
    resets = _ClockResets(reader)
    # outputs go to temporary names beside their final ones, renamed once complete: a run
    # that fails or is interrupted leaves no half file under the name the user gave
    out_tmp = _partial(output) if output else None
    csv_tmp = _partial(csv_path) if csv_path else None
    writer = csv = None
    keep = False
    try:
        writer = CandumpWriter(out_tmp) if out_tmp else None
        csv = csv_tmp.open("w", encoding="ascii", newline="\n") if csv_tmp else None
        if csv:
            csv.write(CSV_HEADER)
        with reader:
            meter = _Progress(progress, reader.total_bytes) if progress else None
            outputs = _Outputs(writer, csv, pipeline, summary)
            # through a silence longer than timing.timestamp_jump_s the daemon's idle ticks keep
            # sending: process() hands those frames here a second at a time (Pipeline.idle_sink)
            pipeline.idle_sink = outputs.idle
            last = _BEFORE_ANY
            if start_s is not None:
                outputs.add(pipeline.start(start_s), None)
                last = start_s
            process, many, add = pipeline.process, pipeline.process_many, outputs.add
            measured_of = pipeline.measured_of if outputs.wants_measured else None
            try:
                for batch in reader.batches():
                    if _only_frames(batch.items):  # at once (numpy through steady stretches)
                        last = resets.scan(batch, last, jump_s, skew_s)
                        measured: list[Measured | None] | None = (
                            [] if measured_of is not None else None)
                        add(many(batch.items, measured), measured)  # type: ignore[arg-type]
                        outputs.flush()
                        if meter:
                            meter.update(reader.bytes_read)
                        continue
                    for item in batch.items:
                        if item.__class__ is CanFrame:
                            last = resets.follow(item, last, jump_s, skew_s, batch)
                            out = process(item)
                            if out:
                                add(out, None if measured_of is None else
                                    [*repeat(None, len(out) - 1), measured_of(out[-1])])
                        elif isinstance(item, BadLine):
                            summary.bad_lines += 1
                            report = f"{item.where()}: {item.reason}: {item.text!r}"
                            if len(summary.bad_line_reports) < _MAX_REPORTED_BAD_LINES:
                                summary.bad_line_reports.append(report)
                            if strict:
                                summary.stopped, summary.strict_stop = report, True
                                break
                        elif isinstance(item, DropCount):
                            summary.dropped_by_kernel += item.count
                    outputs.flush()
                    if meter:
                        meter.update(reader.bytes_read)
                    if summary.strict_stop:
                        break
            except LogFormatError as err:
                summary.stopped = str(err)
            outputs.flush()
            if meter:
                meter.finish()
            stats = reader.stats
        summary.notes = list(reader.notes)
        if stats.other_channel and not stats.frames + stats.skipped_by_filter:
            summary.notes.append(f"no frame of the log is on channel {chosen!r}")
        summary.frames_read = stats.frames + stats.skipped_by_filter
        summary.other_channels = stats.other_channel
        keep = summary.stopped is None or not strict
    finally:
        if writer:
            writer.stop()
        if csv:
            csv.close()
        for tmp, final in ((out_tmp, output), (csv_tmp, csv_path)):
            if tmp is not None and final is not None:
                if keep:
                    os.replace(tmp, final)
                else:
                    tmp.unlink(missing_ok=True)
    summary.clock_resets, summary.first_clock_reset = resets.count, resets.first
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


def relax_gc() -> None:
    """Collect the young generation after 100,000 net allocations, not 700, for a process
    that replays: a block's frames (some 1,300 tuples) alive at once would otherwise start a
    collection per block, a twentieth of replay's time, and replay's frames (short-lived
    tuples of numbers and bytes) make no reference cycles."""
    gc.set_threshold(max(gc.get_threshold()[0], 100_000))


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``replay``."""
    p = sub.add_parser("replay", help="run the pipeline over a recorded CAN log")
    p.add_argument("input", metavar="INPUT", help="candump -L log, or .asc/.blf/.trc/.csv/.mf4")
    add_config_argument(p, estimator=True)
    p.add_argument("--output", metavar="OUT.log", help="candump log of the frames rtrate sends")
    p.add_argument("--csv", metavar="OUT.csv", help="CSV of the estimates")
    p.add_argument("--channel", metavar="NAME",
                   help="the channel to replay (an interface such as can0, or an .asc/.blf/.trc "
                        "channel number such as 1); default: the config's can.channel if the "
                        "log has it, else the one channel carrying the sensor ids")
    p.add_argument("--strict", action="store_true",
                   help="stop at the first malformed line (exit 4), and on a cut or unreadable "
                        "input exit 4 instead of 1; no outputs are kept then")
    p.add_argument("--quiet", action="store_true", help="no summary, no progress bar")
    p.add_argument("--start", type=float, metavar="T_S",
                   help="start the output clock at T_S (the daemon logs its own; default: first frame)")
    p.set_defaults(func=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    """``rtrate replay``: run the pipeline over a recorded log, print the summary; exit 1 if
    the input could not be read to its end (4 with ``--strict``, also for a malformed line)."""
    relax_gc()  # this process only replays
    summary = replay(
        Path(args.input), config_from_args(args),
        output=Path(args.output) if args.output else None,
        csv_path=Path(args.csv) if args.csv else None,
        strict=args.strict,
        progress=None if args.quiet else progress_stream(),
        start_s=args.start,
        channel=args.channel,
    )
    if not args.quiet:
        print(summary.format(), flush=True)
    if summary.stopped is None:
        return 0
    if summary.strict_stop:
        print(f"rtrate: malformed input (--strict): {summary.stopped}", file=sys.stderr)
    else:
        kept = ("; no outputs kept (--strict)" if args.strict
                else "; the outputs hold what was read before" if args.output or args.csv else "")
        print(f"rtrate: error: the input was not read to its end: {summary.stopped}{kept}",
              file=sys.stderr)
    return EXIT_STRICT if args.strict else EXIT_INPUT_STOPPED
