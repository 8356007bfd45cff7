"""``rtrate demo``: simulator → sensor ECU → private virtual bus → the live daemon → files.

Threads: the daemon's service loop (the same ``Service`` as ``rtrate run``), a simulated
sensor ECU sending the simulator's frames at their real pace (relative timing from the
log, so the daemon sees wall-clock receive timestamps), and the main thread (display,
Ctrl-C). An exception in any thread ends the demo with an error in the main thread.

Files in OUT:
    received.log   candump -L of what the daemon received (live clock)
    sent.log       candump -L of what the daemon sent (live clock)
    live.csv       replay's CSV columns; times mapped to the simulator's clock
    truth.csv      the simulator's truth (+ truth.meta.json with the valve switches)
    live.png       ``rtrate plot`` of live.csv against the truth
Then it checks that the pipeline replayed over received.log (started at the daemon's
start time) gives the daemon's output frames byte for byte, and prints the accuracy.
"""

from __future__ import annotations

import gc
import logging
import statistics
import threading
import time
import uuid
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple, TextIO

import can
import numpy as np

from rtrate.config.model import Config, load_config
from rtrate.daemon.display import LiveDisplay, Reading
from rtrate.daemon.runtime import Cause
from rtrate.daemon.service import Service
from rtrate.daemon.signals import Control, installed
from rtrate.errors import RtrateError
from rtrate.logs.files import CandumpWriter
from rtrate.logs.pycan import message_from_frame
from rtrate.pipeline.pipeline import Measured, Pipeline
from rtrate.replay import CSV_HEADER
from rtrate.values import CanFrame, RateStatus

log = logging.getLogger("rtrate.demo")
LEAD_S = 0.05  # the ECU starts this long after the daemon is ready (INITIALISING shows)
TAIL_S = 0.1  # the daemon keeps running this long after the last sensor frame
# The virtual bus stamps a frame in the sender's thread before queueing it, so a garbage
# collection or a GIL hand-over there can delay a stamped frame by milliseconds (the kernel
# stamps and queues SocketCAN frames together): idle ticks stay further behind here.
VIRTUAL_HOLD_BACK_S = 0.02
DISPLAY_PERIOD_S = 0.1


@dataclass(frozen=True, slots=True)
class DemoOptions:
    """What ``rtrate demo`` was asked to do."""

    scenario: str
    overrides: tuple[str, ...]
    seed: int
    config_path: Path
    out_dir: Path
    speed: float = 1.0
    plot: bool = True
    estimator: str | None = None  # overrides estimator.kind


class Recorder:
    """The daemon's tap: what it received and produced (kept in memory, written at the end)."""

    def __init__(self) -> None:
        self.received: list[CanFrame] = []
        self.outputs: list[tuple[CanFrame, bool, Cause]] = []
        self.csv_rows: list[str] = []
        self.latency_s: list[float] = []

    def on_received(self, frame: CanFrame) -> None:
        """Keep a received frame."""
        self.received.append(frame)

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause,
                  measured: Measured | None) -> None:
        """Keep an output frame, its CSV row, and the frame-to-output latency."""
        self.outputs.append((frame, sent, cause))
        if frame.arbitration_id == pipeline.rate_frame_id and cause is not Cause.STOP:
            self.csv_rows.append(pipeline.csv_row(frame, measured))
            if cause is Cause.FRAME and measured is not None:
                self.latency_s.append(time.time() - frame.timestamp_s)


class Worker(threading.Thread):
    """A thread that keeps its exception for the main thread instead of dying silently."""

    def __init__(self, name: str, target: Callable[[], None]) -> None:
        super().__init__(name=name, daemon=True)
        self._work = target
        self.error: BaseException | None = None

    def run(self) -> None:
        """Run the target; keep whatever it raises."""
        try:
            self._work()
        except BaseException as err:  # noqa: BLE001 - handed to the main thread
            self.error = err

    def reraise(self) -> None:
        """Raise the thread's error in the caller's thread (RtrateError as it is)."""
        err = self.error
        if err is None:
            return
        if isinstance(err, RtrateError):
            raise err
        log.error("the %s thread failed", self.name, exc_info=err)
        raise RtrateError(f"demo: the {self.name} thread failed: {err!r}") from err


class SensorEcu:
    """Sends the simulator's frames on the virtual bus with their logged relative timing."""

    def __init__(self, channel: str, frames: tuple[CanFrame, ...], speed: float,
                 stop: threading.Event) -> None:
        self._channel = channel
        self._frames = frames
        self.speed = speed
        self._stop = stop
        self.t_first_s = frames[0].timestamp_s
        self.w0_s = 0.0  # wall time of the first frame
        self.sent = 0

    def to_sim_s(self, wall_s: float) -> float:
        """A live (wall-clock) time on the simulator's clock."""
        return self.t_first_s + (wall_s - self.w0_s) * self.speed

    def run(self) -> None:
        """Send every frame at its time (the thread's body)."""
        bus = can.Bus(interface="virtual", channel=self._channel, ignore_config=True)
        try:
            self.w0_s = time.time() + LEAD_S
            for frame in self._frames:
                if self._stop.is_set():
                    break
                delay = self.w0_s + (frame.timestamp_s - self.t_first_s) / self.speed - time.time()
                if delay > 0:
                    time.sleep(delay)
                bus.send(message_from_frame(frame))
                self.sent += 1
        finally:
            bus.shutdown()


def demo_config(path: Path, estimator: str | None = None) -> Config:
    """The configuration at ``path`` with the bus replaced by a private virtual channel."""
    config = load_config(path)
    if estimator is not None:
        config = replace(config, estimator=replace(config.estimator, kind=estimator))
    channel = f"rtrate-demo-{uuid.uuid4().hex[:8]}"
    return replace(config, can=replace(config.can, interface="virtual", channel=channel,
                                       bitrate=None, receive_own_messages=False))


class ReplayCheck(NamedTuple):
    """The daemon's output against the pure pipeline over the frames it received."""

    compared: int  # the pipeline's output frames
    mismatch: int | None  # index of the first that differs, None when none does
    first_unsent: int | None  # index of the first the daemon did not send (late, dropped)


def replay_check(config: Config, recorder: Recorder) -> ReplayCheck:
    """Live against the pure pipeline over the received frames, frame by frame.

    Every output is compared, sent or not: a frame withheld as late or dropped is still the
    pipeline's. From the first one the daemon did not send on, its RTRATE_DIAG pages count
    that (late, dropped, the sticky TX bit), which a pipeline that sends everything cannot
    know, so from there a DIAG page must match in time and identifier only; every
    BRAKE_RATE frame must match byte for byte.
    """
    outputs = [(frame, sent) for frame, sent, cause in recorder.outputs if cause is not Cause.STOP]
    if not outputs:
        return ReplayCheck(0, None, None)
    unsent = next((i for i, (_, sent) in enumerate(outputs) if not sent), None)
    pipeline = Pipeline(config)
    rate_id = pipeline.rate_frame_id
    expected = pipeline.start(outputs[0][0].timestamp_s)  # the daemon's start, its first output
    for frame in recorder.received:
        expected.extend(pipeline.process(frame))
    for index, ((a, _), b) in enumerate(zip(outputs, expected)):
        if a == b or (unsent is not None and index > unsent and a.arbitration_id != rate_id
                      and (a.arbitration_id, a.timestamp_s) == (b.arbitration_id, b.timestamp_s)):
            continue
        return ReplayCheck(len(expected), index, unsent)
    short = None if len(outputs) >= len(expected) else len(outputs)
    return ReplayCheck(len(expected), short, unsent)


def run_demo(options: DemoOptions, out: TextIO) -> int:
    """Run the demo, write its files, print the summary; 0, or 130 when interrupted."""
    from rtrate.sim.output import meta_path_for, write_truth_csv, write_truth_meta
    from rtrate.sim.scenarios import load_scenario
    from rtrate.sim.simulation import simulate

    scenario = load_scenario(options.scenario, options.overrides)
    config = demo_config(options.config_path, options.estimator)
    out.write(f"rtrate demo: simulating {scenario.name} (seed {options.seed}, "
              f"{scenario.duration_s:g} s) ...\n")
    out.flush()
    sim = simulate(scenario, options.seed)
    if not sim.frames:
        raise RtrateError(f"scenario {scenario.name} produced no CAN frames")
    options.out_dir.mkdir(parents=True, exist_ok=True)

    control = Control()
    recorder = Recorder()
    service = Service(config, control=control, tap=recorder, hold_back_s=VIRTUAL_HOLD_BACK_S)
    ready = threading.Event()
    # The simulation's objects would make every full garbage collection take ~10 ms, long
    # enough to hold the sensor ECU between the virtual bus's timestamp and its queue.
    gc.collect()
    gc.freeze()

    def serve() -> None:
        service.start()
        ready.set()
        try:
            while not control.stop_requested:
                service.step()
        finally:
            service.stop()

    daemon = Worker("rtrate-daemon", serve)
    ecu_stop = threading.Event()
    ecu = SensorEcu(config.can.channel, sim.frames, options.speed, ecu_stop)
    sensor = Worker("sensor-ecu", ecu.run)
    display = LiveDisplay(out, tty=out.isatty(), duration_s=scenario.duration_s)
    signals: AbstractContextManager[Control] = (
        installed(control, reload=False)
        if threading.current_thread() is threading.main_thread() else nullcontext(control))
    out.write(f"daemon on virtual bus {config.can.channel}; sensor ECU sends {len(sim.frames)} "
              f"frames at {options.speed:g}x real time\n")
    with signals:
        daemon.start()
        while not ready.wait(0.05):
            if not daemon.is_alive():
                daemon.reraise()
                raise RtrateError("demo: the daemon stopped before it was ready")
        sensor.start()
        tail_until: float | None = None
        while daemon.is_alive() and not control.stop_requested:
            time.sleep(DISPLAY_PERIOD_S)
            _show(display, service, ecu)
            if not sensor.is_alive():
                tail_until = tail_until or time.monotonic() + TAIL_S
                if sensor.error is not None or time.monotonic() >= tail_until:
                    break
        interrupted = control.stop_reason in ("SIGINT", "SIGTERM")
        ecu_stop.set()
        control.request_stop("demo finished")
        sensor.join(5.0)
        daemon.join(5.0)
    display.finish()
    daemon.reraise()
    sensor.reraise()

    d = options.out_dir
    to_sim = sim_clock(recorder.received, sim.frames, ecu)
    files = _write_files(d, recorder, to_sim)
    write_truth_csv(sim, d / "truth.csv")
    write_truth_meta(sim, meta_path_for(d / "truth.csv"))
    check = replay_check(config, recorder)
    _summary(out, options, service, ecu, recorder, check)
    _evaluate(out, d, options.plot, f"rtrate demo (live): {scenario.name}, seed {options.seed}")
    out.write("  files: " + ", ".join(str(p) for p in files + [d / "truth.csv"]) + "\n")
    if check.mismatch is not None:
        raise RtrateError(f"live output differs from the pipeline over the received frames at "
                          f"output frame {check.mismatch} of {check.compared}")
    return 130 if interrupted else 0


def _show(display: LiveDisplay, service: Service, ecu: SensorEcu) -> None:
    frame = service.last_rate_frame
    if frame is None or ecu.w0_s == 0.0:
        return
    rate, pressure, status, _ = service.pipeline.describe_rate_frame(frame.data)
    display.show(Reading(ecu.to_sim_s(frame.timestamp_s) - ecu.t_first_s, rate, pressure, status,
                         service.stats.rx_frames, service.stats.tx_frames))


def sim_clock(received: list[CanFrame], sent: tuple[CanFrame, ...],
              ecu: SensorEcu) -> Callable[[float], float]:
    """Live time → simulator time: through the received frames' own stamps where they match.

    The i-th received frame is the i-th sent frame that passed the filter (the virtual bus
    loses nothing and keeps the order), so a BRAKE_RATE frame stamped with a PD frame's
    receive time maps to that PD sample's simulated time; between frames the map is
    linear, outside them it runs at the demo's speed. The ECU's pacing jitter thus stays out
    of the accuracy figures (the daemon's own latency is reported separately).
    """
    rx = [f for f in received if not f.is_error_frame]
    wanted = {(f.arbitration_id, f.is_extended_id) for f in rx}
    tx = [f for f in sent if (f.arbitration_id, f.is_extended_id) in wanted][:len(rx)]
    if len(rx) < 2 or [(f.arbitration_id, f.data) for f in rx] != [(f.arbitration_id, f.data) for f in tx]:
        return ecu.to_sim_s
    live = np.array([f.timestamp_s for f in rx])
    simulated = np.array([f.timestamp_s for f in tx])
    if np.any(np.diff(live) < 0):
        return ecu.to_sim_s
    speed = ecu.speed

    def to_sim(t_s: float) -> float:
        if t_s <= live[0]:
            return float(simulated[0] + (t_s - live[0]) * speed)
        if t_s >= live[-1]:
            return float(simulated[-1] + (t_s - live[-1]) * speed)
        return float(np.interp(t_s, live, simulated))

    return to_sim


def _write_files(d: Path, recorder: Recorder, to_sim: Callable[[float], float]) -> list[Path]:
    with CandumpWriter(d / "received.log") as writer:
        for frame in recorder.received:
            writer.write(frame)
    with CandumpWriter(d / "sent.log") as writer:
        for frame, sent, _ in recorder.outputs:
            if sent:
                writer.write(frame)
    csv_path = d / "live.csv"
    try:
        with csv_path.open("w", encoding="ascii", newline="\n") as fh:
            fh.write(CSV_HEADER)
            for row in recorder.csv_rows:
                stamp, rest = row.split(",", 1)
                fh.write(f"{to_sim(float(stamp)):.6f},{rest}")
    except OSError as err:
        raise RtrateError(f"{csv_path}: cannot write: {err.strerror}") from err
    return [d / "received.log", d / "sent.log", csv_path]


def _summary(out: TextIO, options: DemoOptions, service: Service, ecu: SensorEcu,
             recorder: Recorder, check: ReplayCheck) -> None:
    stats = service.stats
    by_status = service.pipeline.outputs_by_status
    statuses = ", ".join(f"{s.name} {by_status[s]}" for s in RateStatus if by_status[s])
    out.write(f"sensor ECU sent {ecu.sent} frames; the daemon received {stats.rx_frames} "
              f"(others filtered), sent {stats.tx_frames}, dropped {stats.tx_dropped}\n")
    out.write(f"  BRAKE_RATE by status: {statuses}\n")
    lat = sorted(recorder.latency_s)
    if lat:
        p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
        out.write(f"  latency sensor frame -> BRAKE_RATE sent: p50 {statistics.median(lat) * 1e6:.0f} us, "
                  f"p99 {p99 * 1e6:.0f} us ({len(lat)} estimates)\n")
    verdict = ("identical" if check.mismatch is None
               else f"DIFFERENT from output frame {check.mismatch}")
    out.write(f"  live vs pipeline over the received frames: {check.compared} output frames "
              f"{verdict}\n")
    if check.first_unsent is not None:
        out.write(f"    (the daemon did not send {stats.tx_late} late and {stats.tx_dropped} "
                  f"dropped frames, the first at output frame {check.first_unsent}; the "
                  f"RTRATE_DIAG pages after it, which count them, compared by time only)\n")
    out.flush()


def _evaluate(out: TextIO, d: Path, plot: bool, title: str) -> None:
    from rtrate.analysis.evaluate import accuracy, load_estimates, load_truth

    estimates, truth = load_estimates(d / "live.csv"), load_truth(d / "truth.csv")
    out.write(accuracy(estimates, truth).format() + "\n")
    if plot:
        from rtrate.analysis.plotting import plot_comparison

        try:
            png = plot_comparison(d / "live.csv", d / "truth.csv", d / "live.png", title)
        except RtrateError as err:  # matplotlib missing: the rest of the demo stands
            out.write(f"  no plot: {err}\n")
        else:
            out.write(f"  plot: {png}\n")
    out.flush()
