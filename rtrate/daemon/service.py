"""The daemon's main loop and lifecycle: one thread, every error handled in it.

Wake only for work. The loop blocks in the bus's receive until a frame arrives or its
next deadline is due: the pipeline's next periodic frame (keep-alive, RTRATE_DIAG page)
plus the hold-back below, the watchdog ping, the STATUS= line, at most
``LoopTiming.max_wait_s``. A queued frame is read at once, so the loop works through what
is queued before it sleeps again, and it ticks only when a whole wait passed without one.
A frame read more than DRAIN_AGE_S after its kernel stamp waited behind others: the loop
then reads what is queued after it too (up to MAX_BATCH frames; LiveBus.recv_queued_many,
a backlog in one recvmmsg) and gives them to ``Pipeline.process_many`` at once, which gives
the outputs ``process`` gives frame by frame (numpy through steady stretches), without the
loop's work per frame.

Real time when behind. A sensor frame older than ``timing.shed_after_s`` (100 ms) when read is
shed: counted, not processed, and the pipeline's clock is only advanced to it, so a
backlog costs little more than its reading and the output clock never sees a jump. A frame that
would be sent later than its freshness allows is not sent (counted as late): a VALID or
DEGRADED BRAKE_RATE frame whose inputs are older than ``timing.stale_timeout_s`` on the
receive clock when it is due to go out, and the periodic frames the output clock owes for
the times of shed frames (a burst of back-dated keep-alives helps nobody). A late
keep-alive or DIAG page is still sent: it claims nothing about the inputs. Kernel receive-queue drops (SO_RXQ_OVFL) are counted
and logged. None of this happens while the daemon keeps up.

Idle, the kernel sends the keep-alives and the RTRATE_DIAG pages (``can.kernel_keepalives``,
SocketCAN; the CAN_BCM of rtrate.daemon.bcm), one cyclic job per message. A tick that emits
an idle keep-alive first hands the kernel that one and the fifteen the output clock will
emit after it (Pipeline.planned_keepalives, the pipeline's own frames): idle they differ
only in the 4-bit alive counter, so the kernel cycles through the sixteen for as long as
the silence lasts. A tick that emits an idle DIAG page does the same with the next eighty
pages (Pipeline.planned_diag: five pages, each with each alive counter; one every 20 ms,
rtrate.pipeline.clock). The loop then wakes only every ``LoopTiming.kernel_window_s`` (once
a second instead of a hundred times; sooner for a watchdog that needs it), pings the
watchdog and updates STATUS= when they fall due before its next wake-up, and the senders
hold the kernel's timers to their periods (CyclicSender.steer). A tick that comes later
than the wait asked for by more than ``timing.timestamp_jump_s`` is a clock step or a
stalled loop (_jumped).
The pipeline emits the kernel's frames as usual and _emit skips them (the job's sequence,
then its ``owed``); a frame that arrives, a reload, a stop or a fault stops the jobs and
settles what they sent (_settle), and the pipeline is brought to where the loop's own
ticks would have brought it, so the frames on the bus and the pipeline's outputs are the
same either way (tests/test_daemon_kernel_keepalives.py, and on vcan). What changes: the
two messages' frames may interleave otherwise than the pipeline emitted them (each message
keeps its own order), and their timing is the kernel timers'. A DIAG counter that changes
while the job runs (a frame the loop could not send) stops the DIAG job: the pages the
kernel sent stand for the pipeline's of the same times, and the loop sends the new ones
until a new job takes them.

Tick rule (why live output equals replay output). A received frame goes to
``Pipeline.process``, which first emits the periodic frames due up to the frame's receive
timestamp -- exactly what replay does. Only when the receive times out (the socket queue was
empty) does the loop call ``Pipeline.advance(now - timing.max_skew_s)``, ``now`` read from
the receive clock (``time.time()``: CLOCK_REALTIME, as SocketCAN's SO_TIMESTAMPNS and the
virtual bus). A frame stamped before the tick was already queued, and the hold-back covers
the stamp-to-queue delay, so an idle tick never emits a keep-alive or DIAG that a later
frame would have changed: the frames and their timestamps are the ones replay computes
for the same received frames. That holds while the kernel queues each frame within the
hold-back of its stamp; a frame it queues later than a periodic frame due after its stamp
went out (a CPU stalled between the two, as under a host's load beside an emulated guest)
is counted as ``overtaken`` (STATUS=, the log): from there live output may differ from
replay's. A receive clock that moved between ticks by more than
``timing.timestamp_jump_s`` beyond the wait the loop asked for, or back by more (clock
step, stalled process), lets the inputs go stale and restarts the output clock instead of
emitting a burst of back-dated frames.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path

import can

from rtrate.config.model import Config
from rtrate.daemon.bcm import FIRST_STEER_S, Cyclic, CyclicSender
from rtrate.daemon.bus import (
    SYS_CLASS_NET,
    BusFactory,
    BusFault,
    BusSettings,
    FaultKind,
    LiveBus,
    TxPolicy,
    describe_error_frame,
    open_bus,
)
from rtrate.daemon.runtime import Cause, Clock, LoopTiming, SystemClock, Tap, sensor_ids
from rtrate.daemon.sdnotify import SdNotifier
from rtrate.daemon.signals import Control
from rtrate.daemon.state import Backoff, DaemonStats, ErrorBudget, LogThrottle, status_line
from rtrate.errors import BusError, ConfigError, DbcError, RtrateError
from rtrate.pipeline.clock import DIAG_PAGES
from rtrate.pipeline.pipeline import Measured, Pipeline
from rtrate.values import CanFrame, RateStatus

log = logging.getLogger("rtrate.daemon")

# A frame read this long after its kernel stamp waited behind others: the loop is behind, and
# it takes what is queued after it too, up to MAX_BATCH frames, through one process_many
DRAIN_AGE_S = 0.001
MAX_BATCH = 64
CyclicFactory = Callable[[str, Callable[[], float]], Cyclic]  # (channel, monotonic clock)
# the idle keep-alives the kernel cycles through: one per value of the 4-bit alive counter
# (and the RTRATE_DIAG pages: each page with each alive counter)
KERNEL_CYCLE = 16


class KernelJob:
    """One message's idle frames while the kernel sends them (rtrate.daemon.bcm): its sender,
    the payloads the running job cycles through, and what a stopped one still owes."""

    __slots__ = ("count_field", "cycle", "emitted", "extended", "frame_id", "length", "lenient",
                 "owed", "period_s", "plan", "sender", "what")

    def __init__(self, what: str, plan: Callable[[Pipeline, int], list[CanFrame]], length: int,
                 lenient: bool, count_field: str) -> None:
        """``plan``: the pipeline's next idle frames of the message; ``length``: a job's
        frames; ``lenient``: a frame the kernel sent stands for the pipeline's of the same
        time even if a counter in it changed meanwhile (RTRATE_DIAG, see Service._settle);
        ``count_field``: the DaemonStats field counting the kernel's frames."""
        self.what = what
        self.plan = plan
        self.length = length
        self.lenient = lenient
        self.count_field = count_field
        self.sender: Cyclic | None = None  # while the bus is up and CAN_BCM works
        self.frame_id = -1
        self.extended = False
        self.period_s = 0.0  # the interval of the job's frames
        self.cycle: list[bytes] = []  # the payloads the running job cycles through ([]: none)
        self.emitted = 0  # the job's frames the pipeline has emitted so far
        self.owed: deque[CanFrame] = deque()  # what a stopped job sent, not yet emitted

    def forget(self) -> None:
        """No job runs from here on (what it sent is the caller's to settle)."""
        self.cycle = []
        self.emitted = 0

    def count(self, stats: DaemonStats, frames: int) -> None:
        """Add ``frames`` to the stats' count of this message's kernel frames."""
        setattr(stats, self.count_field, getattr(stats, self.count_field) + frames)


class Service:
    """``rtrate run``: bus ↔ pipeline, sd_notify, faults, reload; see the module docstring."""

    def __init__(self, config: Config, *, load_config: Callable[[], Config] | None = None,
                 notifier: SdNotifier | None = None, control: Control | None = None,
                 clock: Clock | None = None, bus_factory: BusFactory = can.Bus,
                 timing: LoopTiming | None = None, tx: TxPolicy | None = None,
                 tap: Tap | None = None, on_config: Callable[[Config], None] | None = None,
                 hold_back_s: float | None = None, sys_net: Path = SYS_CLASS_NET,
                 background_reload: bool = False,
                 cyclic_factory: CyclicFactory = CyclicSender) -> None:
        self.config = config
        self.pipeline = Pipeline(config)  # ConfigError / DbcError: exit 78 at start
        self.settings = BusSettings.from_config(config, sensor_ids(self.pipeline))
        self.notifier = notifier if notifier is not None else SdNotifier({})
        self.control = control if control is not None else Control()
        self.clock: Clock = clock if clock is not None else SystemClock()
        self.timing = timing or LoopTiming()
        self.stats = DaemonStats()
        self.last_rate_frame: CanFrame | None = None  # read by the demo's display thread
        self._load_config = load_config
        self._bus_factory = bus_factory
        self._tx = tx or TxPolicy()
        self._tap = tap
        self._on_config = on_config
        self._sys_net = sys_net
        self._hold_back_s = hold_back_s  # None: timing.max_skew_s of the running config
        self._bus: LiveBus | None = None
        self._backoff = Backoff(self.timing.backoff_initial_s, self.timing.backoff_max_s)
        self._throttle = LogThrottle(log)
        self._pipeline_budget = ErrorBudget()
        self._reopen_at = 0.0
        self._down_since: float | None = None
        self._rx_errors_in_row = 0
        self._ref_t = 0.0  # the latest receive-clock time handed to the pipeline
        # the latest due time of a periodic frame a tick emitted (or the kernel sent): a frame
        # stamped before it comes after that frame here, before it in replay (_overtaken)
        self._ticked_to = -math.inf
        self._steps = 0
        self._steps_at_ping = 0
        self._next_watchdog = 0.0
        self._next_status = 0.0
        self._logged_status: RateStatus | None = None
        interval = self.notifier.watchdog_interval_s()
        self._watchdog_period = interval / 2.0 if interval else None
        self._kernel_drops_seen = 0
        self._background_reload = background_reload
        self._switch_interval = sys.getswitchinterval()
        self._reload_thread: threading.Thread | None = None
        self._reload_result: tuple[Config, Pipeline] | BaseException | None = None
        self._cyclic_factory = cyclic_factory
        # the idle frames the kernel may send: the keep-alives, the RTRATE_DIAG pages
        self._jobs = (
            KernelJob("keep-alives", Pipeline.planned_keepalives, KERNEL_CYCLE, False,
                      "kernel_keepalives"),
            KernelJob("RTRATE_DIAG pages", Pipeline.planned_diag, DIAG_PAGES * KERNEL_CYCLE, True,
                      "kernel_pages"),
        )
        self._kernel_busy = False  # a job runs, or a stopped one owes frames
        self._first_steer = math.inf  # a wake-up soon after a job started, to learn its latency
        self._asked_wait_s = 0.0  # how long the loop last asked to wait (s)
        self._started = False
        self._stopped = False

    # -- lifecycle ----------------------------------------------------------------------
    @property
    def bus(self) -> LiveBus | None:
        """The open bus, or None while it is down."""
        return self._bus

    def run(self) -> int:
        """Start, loop until a stop is requested, stop; 0 after an orderly stop."""
        self.start()
        try:
            while not self.control.stop_requested:
                self.step()
        finally:
            self.stop()
        return 0

    def start(self) -> None:
        """Open the bus (BusError if impossible), start the pipeline, send READY=1."""
        try:
            self._bus = self._open(self.settings)
        except BusFault as fault:
            raise BusError(f"cannot open the CAN bus: {fault}") from fault
        self._open_cyclic()
        now = self.clock.time()
        self._ref_t = now
        self._emit(self._pipeline_call(lambda p: p.start(now)), Cause.START)
        mono = self.clock.monotonic()
        self._next_watchdog = mono
        self._next_status = mono + self.timing.status_period_s
        self._started = True
        self.notifier.ready(self.status_line())
        s = self.settings
        log.info("running on %s channel %s; inputs %s (%s filters); output clock started at "
                 "%.6f; watchdog %s", s.interface, s.channel,
                 ", ".join(f"0x{i:X}" for i, _ in s.sensor_ids),
                 "kernel" if s.kernel_filtered else "software", self.pipeline.clock.start_s,
                 f"ping every {self._watchdog_period:.2f} s" if self._watchdog_period else "off")

    def step(self) -> None:
        """One iteration: reload if asked, receive or tick, keep systemd informed."""
        if self.control.reload_requested:
            self.control.reload_requested = False
            if self._background_reload:
                self._start_background_reload()
            else:
                self.reload()
        if self._reload_thread is not None and not self._reload_thread.is_alive():
            self._finish_background_reload()
        if self._bus is None:
            self._down_step()
        else:
            self._up_step(self._bus)
        self._steps += 1
        self._housekeeping()

    def stop(self) -> None:
        """STOPPING=1, a last NOT_AVAILABLE frame where possible, close the bus; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self.notifier.stopping()
        try:
            self._end_job(self.clock.time() - self.hold_back_s)
            self._close_cyclic()
            if self._bus is not None and self._started:
                now = self.clock.time()
                self._emit([self.pipeline.stop_frame(now)], Cause.STOP)
        except RtrateError as err:
            log.warning("could not send the NOT_AVAILABLE frame: %s", err)
        finally:
            final = self.status_line()
            if self._bus is not None:
                self._bus.close()
                self._bus = None
        self.notifier.status(f"stopped: {final}")
        log.info("stopped (%s): %s", self.control.stop_reason or "end", final)

    @property
    def hold_back_s(self) -> float:
        """How far idle ticks stay behind the receive clock (s)."""
        if self._hold_back_s is not None:
            return self._hold_back_s
        return self.config.timing.max_skew_s

    def status_line(self) -> str:
        """The STATUS= text."""
        return status_line(self.stats, self.pipeline.counters, self.pipeline.last_status,
                           self.settings.channel, self._bus is not None)

    # -- receive path -------------------------------------------------------------------
    def _up_step(self, bus: LiveBus) -> None:
        self._asked_wait_s = wait = self._wait_s()
        try:
            frame = bus.recv(wait)
        except BusFault as fault:
            self._on_fault(fault)
            return
        self._rx_errors_in_row = 0
        if frame is None:
            self._tick()
        else:
            if self._kernel_busy:  # the inputs are back: the loop sends again
                self._end_job(frame.timestamp_s - self.hold_back_s)
            if self.clock.time() - frame.timestamp_s > DRAIN_AGE_S:
                self._behind(bus, frame)  # it waited behind others: what is queued, at once
            else:
                self._on_frame(frame)
        if bus.kernel_drops != self._kernel_drops_seen:
            self._on_kernel_drops(bus.kernel_drops)
        if bus.healthy and not self._backoff.at_initial and self._bus is bus:
            self._backoff.reset()

    def _wait_s(self) -> float:
        """How long the receive may block: until the next deadline, at most max_wait_s."""
        # the next periodic frame is emitted by a tick at its due time plus the hold-back;
        # while the kernel sends a message's idle frames, not for them: at most the idle
        # window then (the watchdog and STATUS= go with its wake-ups, _housekeeping), and
        # once soon after a job started (its first steer)
        keepalives, pages = self._jobs
        clock = self.pipeline.clock
        mono = self.clock.monotonic()
        if keepalives.cycle or pages.cycle:  # (_kernel_running, inline: this runs every step)
            due = min(math.inf if keepalives.cycle else clock.next_keepalive_s,
                      math.inf if pages.cycle else clock.next_diag_s)
            due += self.hold_back_s - self.clock.time()
            wait = min(self._idle_window_s(), due, self._first_steer - mono)
        else:
            due = clock.next_due_s() + self.hold_back_s - self.clock.time()
            if self._watchdog_period is not None:
                due = min(due, self._next_watchdog - mono)
            wait = min(self.timing.max_wait_s, due, self._next_status - mono)
        return max(0.0, wait)

    def _kernel_running(self) -> bool:
        """A kernel job sends idle frames now."""
        keepalives, pages = self._jobs  # (not any() over them: a generator per call, twice a step)
        return bool(keepalives.cycle or pages.cycle)

    def _idle_window_s(self) -> float:
        """The longest wait while kernel jobs send the idle frames: kernel_window_s, at most
        the watchdog's ping period."""
        window = self.timing.kernel_window_s
        if self._watchdog_period is not None:
            window = min(window, self._watchdog_period)
        return window

    def _behind(self, bus: LiveBus, first: CanFrame) -> None:
        """Behind the bus: ``first`` and what is queued after it (up to MAX_BATCH frames,
        one read), the ones too old shed, the rest through Pipeline.process_many at once."""
        frames = [first]
        fault: BusFault | None = None
        try:
            frames += bus.recv_queued_many(MAX_BATCH - 1)
        except BusFault as err:  # handled once what was read is processed
            fault = err
        oldest_kept = self.clock.time() - self.config.timing.shed_after_s
        if first.timestamp_s < oldest_kept:
            frames = self._shed(frames, oldest_kept)
        if frames:
            self._on_frames(frames)
        if fault is not None:
            self._on_fault(fault)

    def _shed(self, frames: list[CanFrame], oldest_kept: float) -> list[CanFrame]:
        """The loop fell behind: skip the frames read before ``oldest_kept``, too old to matter.

        Sensor frames older than ``shed_after_s`` are counted, not processed (error frames
        are still handled: they carry bus-off); the output clock then runs on to the last
        of them, so the gap never looks like a clock jump, and what it emits for those past
        times is too old to send (counted as late). Returns the frames young enough to
        process.
        """
        shed = 0
        last_t = frames[0].timestamp_s
        tap = self._tap
        k = 0  # the first frame kept
        while k < len(frames) and (frame := frames[k]).timestamp_s < oldest_kept:
            if frame.is_error_frame:
                self._on_frame(frame)
            else:
                shed += 1
                last_t = frame.timestamp_s
                if tap is not None:
                    tap.on_received(frame)
            k += 1
        if not shed:  # only old error frames: handled, nothing skipped
            return frames[k:]
        self.stats.rx_frames += shed
        self.stats.shed += shed
        self.pipeline.note_shed(shed)
        self._throttle.log("shed", self.clock.monotonic(), logging.WARNING,
                           "the loop fell behind: %d sensor frames older than %.0f ms when read "
                           "were shed (%d so far)", shed, self.config.timing.shed_after_s * 1e3,
                           self.stats.shed)
        if last_t > self._ref_t:
            self._ref_t = last_t
            now = self.clock.time()
            late = self._pipeline_call(lambda p: p.advance(last_t))
            for past in late:  # what the clock owed for those times: not a burst of them
                if tap is not None:
                    tap.on_output(self.pipeline, past, False, Cause.TICK, None)
            if late:
                self._count_late(late, now)
        return frames[k:]

    def _on_kernel_drops(self, total: int) -> None:
        new = total - self._kernel_drops_seen
        self._kernel_drops_seen = total
        self.stats.kernel_drops += new
        self.pipeline.note_kernel_drops(new)
        self._throttle.log("kernel-drops", self.clock.monotonic(), logging.WARNING,
                           "the kernel dropped %d received frames (receive queue full: the "
                           "loop did not keep up); %d since start", new, self.stats.kernel_drops)

    def _on_frame(self, frame: CanFrame) -> None:
        self.stats.rx_frames += 1
        if self._tap is not None:
            self._tap.on_received(frame)
        self._ref_t = frame.timestamp_s
        if frame.timestamp_s < self._ticked_to:
            self._overtaken(1, frame.timestamp_s)
        self._emit(self._pipeline_call(lambda p: p.process(frame)), Cause.FRAME)
        if frame.is_error_frame:
            self._on_error_frame(frame)

    def _on_frames(self, frames: list[CanFrame]) -> None:
        """``frames`` through Pipeline.process_many at once: the same outputs as one by one
        (numpy through steady stretches), with the loop's work per frame left out; then the
        error frames among them as :meth:`_on_frame` handles one."""
        self.stats.rx_frames += len(frames)
        tap = self._tap
        if tap is not None:
            for frame in frames:
                tap.on_received(frame)
        self._ref_t = frames[-1].timestamp_s
        ticked_to = self._ticked_to
        if frames[0].timestamp_s < ticked_to:
            self._overtaken(sum(1 for f in frames if f.timestamp_s < ticked_to), frames[0].timestamp_s)
        measured: list[Measured | None] = []
        out = self._pipeline_call(lambda p: p.process_many(frames, measured))
        self._emit(out, Cause.FRAME, measured if len(measured) == len(out) else None)
        bus = self._bus
        for frame in frames:
            if frame.is_error_frame and self._bus is bus:  # not after a bus-off closed it
                self._on_error_frame(frame)

    def _overtaken(self, count: int, stamp_s: float) -> None:
        """``count`` frames, the first stamped ``stamp_s``, reached the loop after a tick had
        emitted a periodic frame due later (at ``_ticked_to``): the kernel queued them more
        than the hold-back after their stamps. Replay, which has only the stamps, emits that
        frame after them, so from here live output may differ from replay's (a keep-alive the
        pair would have made unnecessary, a DIAG page with a count lower by them). Counted
        and logged (throttled): the tick rule of the module docstring did not hold."""
        self.stats.overtaken += count
        self._throttle.log("overtaken", self.clock.monotonic(), logging.WARNING,
                           "%d frame(s) stamped %.6f reached the loop %.1f ms after their stamp, "
                           "after a periodic frame due %.1f ms later had gone out (more than the "
                           "%.1f ms hold-back): live output may differ from replay's from here; "
                           "%d such frames so far", count, stamp_s,
                           (self.clock.time() - stamp_s) * 1e3, (self._ticked_to - stamp_s) * 1e3,
                           self.hold_back_s * 1e3, self.stats.overtaken)

    def _jumped(self, now: float, jump_s: float) -> bool:
        """The receive clock moved from the last time handed to the pipeline by more than
        ``jump_s`` beyond the wait the loop asked for: a clock step, or a stalled loop."""
        gap = now - self._ref_t
        return (gap - self._asked_wait_s if gap > 0.0 else -gap) > jump_s

    def _tick(self) -> None:
        now = self.clock.time() - self.hold_back_s
        jump_s = self.config.timing.timestamp_jump_s
        running = self._kernel_running()
        if running and self._jumped(now, jump_s):
            # a stalled loop or a clock step: the pipeline takes over what the kernel sent
            # meanwhile, not more (a step forward would be a burst of back-dated frames)
            self._end_job(None)
        ref = self._ref_t
        if self._jumped(now, jump_s):
            self._throttle.log("clock-jump", self.clock.monotonic(), logging.WARNING,
                               "receive clock moved %+.3f s between ticks (clock step or stalled "
                               "loop); inputs treated as stale, output clock restarted", now - ref)
            stale_t = ref + self.config.timing.stale_timeout_s
            out = self._pipeline_call(lambda p: p.advance(stale_t) + p.start(now))
            self._ref_t = now
            self._ticked_to = -math.inf  # (a step back: the frames due before it are void)
        else:
            if running:
                self._first_steer = math.inf
                self._steer()
            self._arm(now)
            out = self._pipeline_call(lambda p: p.advance(now))
            self._ref_t = max(ref, now)
        self._emit(out, Cause.TICK)

    def _down_step(self) -> None:
        mono = self.clock.monotonic()
        if mono >= self._reopen_at:
            self._try_reopen()
            if self._bus is not None:
                return
        self._asked_wait_s = wait = max(0.0, min(self._reopen_at - mono, self._wait_s()))
        self.clock.sleep(wait)
        self._tick()  # the pipeline's clock keeps running; its outputs count as dropped

    def _pipeline_call(self, call: Callable[[Pipeline], list[CanFrame]]) -> list[CanFrame]:
        try:
            return call(self.pipeline)
        except Exception as err:  # an estimator bug must not end the output silently
            self.stats.pipeline_errors += 1
            log.exception("pipeline failed; rebuilding it from the running configuration")
            if not self._pipeline_budget.spend(self.clock.monotonic()):
                raise RtrateError(f"the pipeline failed {self.stats.pipeline_errors} times, "
                                  f"too often within a minute; last error: {err!r}") from err
            self._abandon_job()  # its keep-alives were the failed pipeline's
            fresh = Pipeline(self.config)
            fresh.carry_on(self.pipeline, estimator=False)  # (alive counters, totals, sticky bits)
            self.pipeline = fresh
            now = self.clock.time()
            self._ref_t = now
            return self.pipeline.start(now)

    # -- transmit path ------------------------------------------------------------------
    def _emit(self, frames: list[CanFrame], cause: Cause,
              measured: list[Measured | None] | None = None) -> None:
        """Send ``frames`` (unless late); ``measured``: each one's pair for the tap (else the
        pipeline's :meth:`~Pipeline.measured_of`, right for frames of one received frame)."""
        if not frames:
            return
        if cause is Cause.TICK and frames[-1].timestamp_s > self._ticked_to:
            self._ticked_to = frames[-1].timestamp_s  # (a tick's frames come in time order)
        pipeline = self.pipeline
        rate_id = pipeline.rate_frame_id
        now = self.clock.time()
        oldest_fresh = now - self.config.timing.stale_timeout_s
        tap = self._tap
        pair: Measured | None = None
        late: list[CanFrame] = []
        for index, frame in enumerate(frames):
            if tap is not None:
                pair = pipeline.measured_of(frame) if measured is None else measured[index]
            if self._kernel_busy and self._kernels_frame(frame):
                if frame.arbitration_id == rate_id:
                    self.last_rate_frame = frame
                if tap is not None:
                    tap.on_output(pipeline, frame, True, cause, pair)
                continue
            if frame.timestamp_s < oldest_fresh and pipeline.carries_estimate(frame):
                late.append(frame)  # never an old input published as valid
                if tap is not None:
                    tap.on_output(pipeline, frame, False, cause, pair)
                continue
            sent = False
            bus = self._bus
            if bus is not None:
                try:
                    sent = bus.send(frame)
                except BusFault as fault:
                    self._on_fault(fault)
                if not sent and self._bus is not None:
                    self._throttle.log("tx-drop", self.clock.monotonic(), logging.WARNING,
                                       "transmit queue full on %s: frame 0x%X dropped after "
                                       "retries", self.settings.channel, frame.arbitration_id)
            if sent:
                self.stats.tx_frames += 1
            else:
                self.stats.tx_dropped += 1
                pipeline.note_tx_dropped()
            if frame.arbitration_id == rate_id:
                self.last_rate_frame = frame
            if tap is not None:
                tap.on_output(pipeline, frame, sent, cause, pair)
        if late:
            self._count_late(late, now)

    def _kernels_frame(self, frame: CanFrame) -> bool:
        """True if a kernel job sent ``frame`` (its job's next frame, or the next it owes):
        counted as sent, not sent again."""
        for job in self._jobs:
            if frame.arbitration_id != job.frame_id or not (job.cycle or job.owed):
                continue
            owed, cycle = job.owed, job.cycle
            expected = owed[0].data if owed else cycle[job.emitted % len(cycle)]
            if frame.data != expected and not self._kernel_mismatch(job, frame, expected):
                return False
            if job.owed:  # (after a mismatch the job may owe what it did not before)
                job.owed.popleft()
            else:
                job.emitted += 1
            self.stats.tx_frames += 1
            job.count(self.stats, 1)
            return True
        return False

    def _count_late(self, late: list[CanFrame], now: float) -> None:
        """Count and log (throttled, once per emit) the frames not sent as too old when due."""
        self.stats.tx_late += len(late)
        self.pipeline.note_tx_late(len(late))
        self._throttle.log("late", self.clock.monotonic(), logging.WARNING,
                           "%d frames not sent, too old when due (the first 0x%X, %.1f ms old; "
                           "the loop fell behind); %d late so far", len(late), late[0].arbitration_id,
                           (now - late[0].timestamp_s) * 1e3, self.stats.tx_late)

    # -- idle frames from the kernel (rtrate.daemon.bcm) ---------------------------------
    def _arm(self, now: float) -> None:
        """Hand a message's idle frames to the kernel, from the one this tick (to ``now``)
        emits on: that one and the job's next length − 1 (Pipeline.planned_keepalives or
        planned_diag), which the kernel cycles through until the job is stopped (idle they
        differ only in their alive counter, and a DIAG page in its page).

        Nothing changes on the bus but who sends: the job's frames are the pipeline's own,
        skipped by _emit as the pipeline emits them. With both jobs running the loop wakes
        once per idle window (_wait_s). A job starts before the tick's other frames
        are sent, so its frames keep their period whatever they cost. Only one of the
        message's frames may be due by ``now`` (a loop that fell further behind sends them
        itself).
        """
        if self._bus is None:
            return
        pipeline = self.pipeline
        for job in self._jobs:
            if job.sender is None or job.cycle:
                continue
            skip = len(job.owed)  # a stopped job's frames the pipeline has yet to emit
            probe = job.plan(pipeline, skip + 2)[skip:]  # (cheap, to rule out a tick)
            if len(probe) < 2 or not probe[0].timestamp_s <= now < probe[1].timestamp_s:
                continue
            first = probe[0]
            period_s = probe[1].timestamp_s - first.timestamp_s
            cycle = [frame.data for frame in job.plan(pipeline, skip + job.length)[skip:]]
            try:
                job.sender.start(first.arbitration_id, first.is_extended_id, cycle, period_s)
                self._first_steer = self.clock.monotonic() + FIRST_STEER_S
            except OSError as err:
                self._kernel_failed(err)
                return
            job.frame_id, job.extended, job.period_s = first.arbitration_id, first.is_extended_id, period_s
            job.cycle = cycle  # _emit skips the first one in this tick: the kernel sent it
            job.emitted = 0
            self._kernel_busy = True

    def _steer(self) -> None:
        """Let the senders hold the kernel's timers to their periods."""
        for job in self._jobs:
            if job.sender is not None and job.cycle:
                try:
                    job.sender.steer()
                except OSError as err:
                    self._kernel_failed(err)
                    return

    def _end_job(self, upto_s: float | None) -> None:
        """Stop the kernel's jobs (if any run), bring the pipeline level with what they sent
        (:meth:`_settle`), and advance it to ``upto_s`` (a frame arrived: its kernel stamp
        minus the hold-back; a reload or a stop: now minus the hold-back; None: only over
        what the kernel sent). The pipeline so goes where the loop's own ticks would have
        taken it by then (each periodic frame at its due time plus the hold-back): the frame
        that ended the jobs comes after what they would have emitted and before what they
        would not, as without the kernel; and at least over what the kernel sent.
        """
        if not self._kernel_busy:
            return
        for job in self._jobs:
            self._settle(job, job.sender)
        upto = upto_s
        for job in self._jobs:
            if job.owed:
                last = job.owed[-1].timestamp_s
                upto = last if upto is None else max(upto, last)
        if upto is not None:
            target = upto
            self._emit(self._pipeline_call(lambda p: p.advance(target)), Cause.TICK)
            self._ref_t = max(self._ref_t, target)
        for job in self._jobs:
            if job.owed:
                log.error("the pipeline did not emit the %d %s the kernel sent ahead of it; the "
                          "alive counter on the bus is ahead by as many", len(job.owed), job.what)
                job.owed.clear()
        self._kernel_busy = False
        self._first_steer = math.inf

    def _settle(self, job: KernelJob, cyclic: Cyclic | None, at: CanFrame | None = None) -> None:
        """Stop the job (if it runs) and settle what it sent.

        The pipeline emitted the job's first ``emitted`` frames, the kernel sent ``sent``.
        Fewer sent (the kernel's timer lagged the output clock): the rest go out now, late
        (a keep-alive or a DIAG page claims nothing about the inputs). More sent: the job's
        ``owed`` gets those the pipeline has yet to emit (its planned frames; ``at``: the one
        being emitted now, when a DIAG page differed, and the job's period after it), and
        _emit counts them as the kernel's when it does.
        """
        cycle = job.cycle
        if not cycle:
            return
        emitted = job.emitted
        job.forget()
        sent, ambiguous, failure = emitted, False, None
        if cyclic is not None:
            try:
                sent, ambiguous = cyclic.stop()
            except OSError as err:  # what it sent is unknown: taken as what was emitted
                failure = err
        if ambiguous:
            self.stats.kernel_ambiguous += 1
            self._throttle.log("kernel-stop", self.clock.monotonic(), logging.INFO,
                               "stopped a kernel job at the instant one of its frames was due: "
                               "counted as sent (%d such stops)", self.stats.kernel_ambiguous)
        pipeline = self.pipeline
        for index in range(sent, emitted):
            self._send_late(job, CanFrame(self.clock.time(), job.frame_id, cycle[index % len(cycle)],
                                          job.extended, pipeline.channel))
        if sent > emitted:
            owed = job.owed
            kernel = [cycle[i % len(cycle)] for i in range(emitted, sent)]
            if at is not None:
                ahead = [at._replace(timestamp_s=at.timestamp_s + k * job.period_s)
                         for k in range(len(kernel))]
            else:
                ahead = job.plan(pipeline, len(owed) + sent - emitted)[len(owed):]
            if [frame.data for frame in ahead] == kernel:
                owed.extend(ahead)
            elif job.lenient and len(ahead) == len(kernel):
                # a counter changed as the job ended (a send that failed meanwhile): the pages
                # the kernel sent stand for the pipeline's of the same times
                owed.extend(frame._replace(data=data) for frame, data in zip(ahead, kernel))
            else:  # (the pipeline's idle frames changed under a running job: a bug)
                log.error("the kernel sent %d %s the pipeline does not plan; the alive counter "
                          "on the bus is ahead by as many", sent - emitted, job.what)
        if failure is not None:
            self._kernel_failed(failure)

    def _send_late(self, job: KernelJob, frame: CanFrame) -> None:
        """Send a frame _emit took for the kernel's when the kernel did not send it."""
        job.count(self.stats, -1)
        bus = self._bus
        sent = False
        if bus is not None:
            try:
                sent = bus.send(frame)
            except BusFault as fault:
                self._on_fault(fault)
        if not sent:
            self.stats.tx_frames -= 1
            self.stats.tx_dropped += 1
            self.pipeline.note_tx_dropped()

    def _kernel_mismatch(self, job: KernelJob, frame: CanFrame, expected: bytes) -> bool:
        """The pipeline emitted a frame other than the kernel's next one of its job; True if
        ``frame`` is then the kernel's (a DIAG page the kernel sent, see :meth:`_settle`).

        For the keep-alives that is a bug: the job is stopped, and the loop sends from here
        on. A DIAG page differs when a counter changed while the job ran (a send that
        failed): the job is settled, and the pipeline's pages go out from the next one the
        kernel did not send."""
        if job.lenient and not job.owed:
            log.info("RTRATE_DIAG changed under the kernel's job (page %s at %.6f, the kernel "
                     "had %s): the job is stopped", frame.data.hex(), frame.timestamp_s,
                     expected.hex())
            self._settle(job, job.sender, frame)
            return bool(job.owed)
        if job.lenient:
            return True
        log.error("kernel %s handover out of step: the pipeline emitted %s at %.6f, the "
                  "kernel has %s; the kernel's job is stopped", job.what, frame.data.hex(),
                  frame.timestamp_s, expected.hex())
        self._abandon_job(job)
        return False

    def _abandon_job(self, only: KernelJob | None = None) -> None:
        """Stop the kernel's jobs (or ``only`` that one) without settling what they sent
        (their pipeline is gone, or out of step with it)."""
        for job in self._jobs if only is None else (only,):
            job.owed.clear()
            running, cyclic = bool(job.cycle), job.sender
            job.forget()
            if running and cyclic is not None:
                try:
                    cyclic.stop()
                except OSError as err:
                    self._kernel_failed(err)
        self._kernel_busy = any(job.cycle or job.owed for job in self._jobs)

    def _open_cyclic(self) -> None:
        if not self.settings.kernel_keepalives or self._jobs[0].sender is not None:
            return
        senders: list[Cyclic] = []
        try:
            for _ in self._jobs:
                senders.append(self._cyclic_factory(self.settings.channel, self.clock.monotonic))
        except OSError as err:
            for sender in senders:
                sender.close()
            self._throttle.log("kernel-open", self.clock.monotonic(), logging.WARNING,
                               "keep-alives from the kernel are not available on %s (%s): the "
                               "loop sends them", self.settings.channel, err)
            return
        for job, sender in zip(self._jobs, senders):
            job.sender = sender

    def _close_cyclic(self) -> None:
        """Close the kernel's senders (with the bus, or after a failure); what their jobs
        sent is settled first, and the pipeline's later ticks emit those frames as sent."""
        for job in self._jobs:
            cyclic = job.sender
            if cyclic is None:
                continue
            job.sender = None
            self._settle(job, cyclic)
            try:
                cyclic.close()
            except OSError as err:
                log.debug("closing the kernel's sender: %s", err)
        self._kernel_busy = any(job.owed for job in self._jobs)

    def _kernel_failed(self, err: OSError) -> None:
        """A CAN_BCM call failed: the loop sends the idle frames until the bus is reopened."""
        self._throttle.log("kernel-failed", self.clock.monotonic(), logging.WARNING,
                           "keep-alives from the kernel failed on %s (%s): the loop sends them",
                           self.settings.channel, err)
        self._close_cyclic()

    # -- faults -------------------------------------------------------------------------
    def _on_error_frame(self, frame: CanFrame) -> None:
        # The pipeline counted it (DIAG_BusErrors), as replay does; here: log, and bus-off.
        self.stats.error_frames += 1
        classes, bus_off, restarted = describe_error_frame(frame)
        level = logging.INFO if restarted and not bus_off else logging.WARNING
        self._throttle.log(f"error-frame:{classes}", self.clock.monotonic(), level,
                           "CAN error frame on %s: %s (data %s)", self.settings.channel, classes,
                           frame.data.hex())
        if bus_off:  # already counted as an error frame
            self._on_fault(BusFault(FaultKind.LINK, f"{self.settings.channel}: controller is "
                                    "bus-off"), counted=True)

    def _on_fault(self, fault: BusFault, *, counted: bool = False) -> None:
        mono = self.clock.monotonic()
        if fault.kind is FaultKind.FATAL:
            raise BusError(f"{fault} (not recoverable by reopening)") from fault
        if not counted:
            self.pipeline.note_bus_error()
        if fault.kind is FaultKind.RX_ERROR:
            self.stats.rx_errors += 1
            self._rx_errors_in_row += 1
            self._throttle.log("rx-error", mono, logging.WARNING, "receive error: %s", fault)
            if self._rx_errors_in_row < self.timing.rx_error_limit:
                return
            fault = BusFault(FaultKind.LINK, f"{self._rx_errors_in_row} receive errors in a row "
                             f"(last: {fault})", fault.code)
        self.stats.bus_faults += 1
        self._rx_errors_in_row = 0
        if self._bus is not None:
            self._bus.close()
            self._bus = None
        self._close_cyclic()  # after the bus: nothing it owes is sent on a failing bus
        if self._down_since is None:
            self._down_since = mono
        delay = self._backoff.next_delay()
        self._reopen_at = mono + delay
        self._throttle.log("link", mono, logging.WARNING, "CAN bus fault: %s; bus closed, "
                           "reopening in %.1f s", fault, delay)

    def _try_reopen(self) -> None:
        mono = self.clock.monotonic()
        try:
            bus = self._open(self.settings)
        except BusFault as fault:
            if fault.kind is FaultKind.FATAL:
                raise BusError(f"cannot reopen the CAN bus: {fault}") from fault
            delay = self._backoff.next_delay()
            self._reopen_at = mono + delay
            self._throttle.log("reopen", mono, logging.WARNING, "CAN bus still unavailable: %s; "
                               "next attempt in %.1f s", fault, delay)
            return
        down_s = mono - self._down_since if self._down_since is not None else 0.0
        self._bus = bus
        self._open_cyclic()
        self._down_since = None
        self._kernel_drops_seen = 0
        self.stats.reopens += 1
        self.pipeline.note_bus_reopen()
        self._throttle.reset("reopen")
        self._throttle.reset("link")
        log.warning("CAN bus %s reopened after %.1f s down", self.settings.channel, down_s)

    def _open(self, settings: BusSettings) -> LiveBus:
        return open_bus(settings, factory=self._bus_factory, tx=self._tx, sleep=self.clock.sleep,
                        monotonic=self.clock.monotonic, sys_net=self._sys_net)

    # -- reload -------------------------------------------------------------------------
    def reload(self) -> bool:
        """SIGHUP: re-read the config; keep the running one if the new one is invalid.

        Whatever the file holds, a failed reload is logged at error level and counted, and
        the daemon goes on with its running config, pipeline and bus: a bad config on
        SIGHUP never ends the daemon (under systemd that would be a restart loop, since
        only exit 78 stops restarts). The loader's bounded read and alias budget keep the
        build itself bounded in time and memory.
        """
        self.notifier.reloading()
        try:
            ok = self._reload()
        finally:
            self.notifier.ready(self.status_line())
        return ok

    def _reload(self) -> bool:
        if self._load_config is None:
            log.warning("reload requested, but this service has no config file to re-read")
            return False
        try:
            config, pipeline = self._build()
        except Exception as err:  # noqa: BLE001 - nothing in a config file may end the daemon
            self._reload_rejected(err)
            return False
        return self._apply(config, pipeline)

    def _reload_rejected(self, err: BaseException) -> None:
        """Log (at error level) and count a reload that could not be built."""
        self.stats.reload_failures += 1
        if isinstance(err, (ConfigError, DbcError)):
            log.error("reload rejected, keeping the running configuration: %s", err)
        else:  # a bug the loader should have turned into a ConfigError: keep the traceback
            log.error("reload failed, keeping the running configuration: %r", err, exc_info=err)

    def _build(self) -> tuple[Config, Pipeline]:
        assert self._load_config is not None
        config = self._load_config()
        return config, Pipeline(config)

    def _start_background_reload(self) -> None:
        """SIGHUP in the running daemon: build the new pipeline in a thread, keep sending."""
        if self._reload_thread is not None:
            log.info("reload requested while one is being built; the running build re-reads "
                     "the file only once, so request it again when it is done")
            return
        if self._load_config is None:
            log.warning("reload requested, but this service has no config file to re-read")
            return
        self.notifier.reloading()
        self._reload_result = None
        # the builder holds the GIL in long stretches; switch threads every 0.5 ms instead of
        # every 5 ms while it runs, so frames keep their latency
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        self._reload_thread = threading.Thread(target=self._build_in_thread,
                                               name="rtrate-reload", daemon=True)
        self._reload_thread.start()

    def _build_in_thread(self) -> None:
        try:
            self._reload_result = self._build()
        except BaseException as err:  # noqa: BLE001 - handed to the loop, which decides
            self._reload_result = err

    def _finish_background_reload(self) -> None:
        self._reload_thread = None
        sys.setswitchinterval(self._switch_interval)
        result, self._reload_result = self._reload_result, None
        try:
            if isinstance(result, BaseException):
                self._reload_rejected(result)
            elif result is not None:
                self._apply(*result)
        finally:
            self.notifier.ready(self.status_line())

    def _apply(self, config: Config, pipeline: Pipeline) -> bool:
        """Swap in a built pipeline (reopen the bus if its settings changed)."""
        settings = BusSettings.from_config(config, sensor_ids(pipeline))
        new_bus: LiveBus | None = None
        reopen = settings != self.settings
        self._end_job(self.clock.time() - self.hold_back_s)  # settled before the pipeline goes
        if reopen:
            try:
                new_bus = self._open(settings)
            except ConfigError as err:
                self.stats.reload_failures += 1
                log.error("reload rejected, keeping the running configuration: %s", err)
                return False
            except BusFault as fault:
                log.warning("new bus settings cannot be opened yet (%s); retrying with backoff",
                            fault)
            self._close_cyclic()
            if self._bus is not None:
                self._bus.close()
            self._bus = new_bus
            self._kernel_drops_seen = 0
            if new_bus is None:
                self._down_since = self.clock.monotonic()
                self._reopen_at = self._down_since + self._backoff.next_delay()
            else:
                self._down_since = None
        kept = pipeline.carry_on(self.pipeline)
        self.config, self.pipeline, self.settings = config, pipeline, settings
        if new_bus is not None:
            self._open_cyclic()
        self.stats.reloads += 1
        clock_kept = pipeline.clock.started  # (carry_on kept it: the next tick goes on)
        if not clock_kept:
            now = self.clock.time()
            self._ref_t = now
            self._emit(self._pipeline_call(lambda p: p.start(now)), Cause.START)
        if self._on_config is not None:
            self._on_config(config)
        log.info("configuration reloaded from %s (%s; %s; %s)", config.source or "<memory>",
                 "bus reopened" if reopen else "bus unchanged",
                 "estimator kept" if kept else "estimator started anew",
                 "output clock kept" if clock_kept else "output clock restarted")
        return True

    # -- systemd ------------------------------------------------------------------------
    def _housekeeping(self) -> None:
        mono = self.clock.monotonic()
        # while the kernel sends the idle frames, what falls due before the next wake-up
        # (at most an idle window away) is done now
        soon = mono + self._idle_window_s() if self._kernel_running() else mono
        if self._watchdog_period is not None and soon >= self._next_watchdog:
            if self._steps > self._steps_at_ping:  # only while the loop makes progress
                self.notifier.watchdog()
                self._steps_at_ping = self._steps
            self._next_watchdog = mono + self._watchdog_period
        status = self.pipeline.last_status
        if status is not self._logged_status:
            self._log_status_change(status, mono)
        if soon >= self._next_status:
            self.notifier.status(self.status_line())
            self._next_status = mono + self.timing.status_period_s

    def _log_status_change(self, status: RateStatus, mono: float) -> None:
        before = self._logged_status
        self._logged_status = status
        if before is None:
            return
        bad = status in (RateStatus.INVALID_INPUT, RateStatus.DEGRADED)
        self._throttle.log("status", mono, logging.WARNING if bad else logging.INFO,
                           "output status %s -> %s", before.name, status.name)
