"""The daemon's main loop and lifecycle: one thread, every error handled in it.

Tick rule (why live output equals replay output). A received frame goes to
``Pipeline.process``, which first emits the periodic frames due up to the frame's receive
timestamp -- exactly what replay does. Only when ``recv`` times out (the socket queue was
empty) does the loop call ``Pipeline.advance(now - timing.max_skew_s)``, ``now`` read from
the receive clock (``time.time()``: CLOCK_REALTIME, as SocketCAN's SO_TIMESTAMPNS and the
virtual bus). A frame stamped before the tick was already queued, and the hold-back covers
the stamp-to-queue delay, so an idle tick never emits a keep-alive or DIAG that a later
frame would have changed: the frames and their timestamps are the ones replay computes
for the same received frames. A receive-clock jump beyond ``timing.timestamp_jump_s``
between ticks (clock step, stalled process) lets the inputs go stale and restarts the
output clock instead of emitting a burst of back-dated frames.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import can

from rtrate.config.model import Config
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
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus

log = logging.getLogger("rtrate.daemon")


class Service:
    """``rtrate run``: bus ↔ pipeline, sd_notify, faults, reload; see the module docstring."""

    def __init__(self, config: Config, *, load_config: Callable[[], Config] | None = None,
                 notifier: SdNotifier | None = None, control: Control | None = None,
                 clock: Clock | None = None, bus_factory: BusFactory = can.Bus,
                 timing: LoopTiming | None = None, tx: TxPolicy | None = None,
                 tap: Tap | None = None, on_config: Callable[[Config], None] | None = None,
                 hold_back_s: float | None = None, sys_net: Path = SYS_CLASS_NET) -> None:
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
        self._steps = 0
        self._steps_at_ping = 0
        self._next_watchdog = 0.0
        self._next_status = 0.0
        self._logged_status: RateStatus | None = None
        interval = self.notifier.watchdog_interval_s()
        self._watchdog_period = interval / 3.0 if interval else None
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
                 "kernel" if s.kernel_filtered else "software", now,
                 f"ping every {self._watchdog_period:.2f} s" if self._watchdog_period else "off")

    def step(self) -> None:
        """One iteration: reload if asked, receive or tick, keep systemd informed."""
        if self.control.reload_requested:
            self.control.reload_requested = False
            self.reload()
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
        try:
            frame = bus.recv(self.timing.recv_timeout_s)
        except BusFault as fault:
            self._on_fault(fault)
            return
        self._rx_errors_in_row = 0
        if frame is None:
            self._tick()
        else:
            self._on_frame(frame)
        if bus.healthy and not self._backoff.at_initial and self._bus is bus:
            self._backoff.reset()

    def _on_frame(self, frame: CanFrame) -> None:
        self.stats.rx_frames += 1
        if self._tap is not None:
            self._tap.on_received(frame)
        self._ref_t = frame.timestamp_s
        self._emit(self._pipeline_call(lambda p: p.process(frame)), Cause.FRAME)
        if frame.is_error_frame:
            self._on_error_frame(frame)

    def _tick(self) -> None:
        now = self.clock.time() - self.hold_back_s
        ref = self._ref_t
        if abs(now - ref) > self.config.timing.timestamp_jump_s:
            self._throttle.log("clock-jump", self.clock.monotonic(), logging.WARNING,
                               "receive clock moved %+.3f s between ticks (clock step or stalled "
                               "loop); inputs treated as stale, output clock restarted", now - ref)
            stale_t = ref + self.config.timing.stale_timeout_s
            out = self._pipeline_call(lambda p: p.advance(stale_t) + p.start(now))
            self._ref_t = now
        else:
            out = self._pipeline_call(lambda p: p.advance(now))
            self._ref_t = max(ref, now)
        self._emit(out, Cause.TICK)

    def _down_step(self) -> None:
        mono = self.clock.monotonic()
        if mono >= self._reopen_at:
            self._try_reopen()
            if self._bus is not None:
                return
        self.clock.sleep(max(0.0, min(self._reopen_at - mono, self.timing.recv_timeout_s)))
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
            self.pipeline = Pipeline(self.config)
            now = self.clock.time()
            self._ref_t = now
            return self.pipeline.start(now)

    # -- transmit path ------------------------------------------------------------------
    def _emit(self, frames: list[CanFrame], cause: Cause) -> None:
        pipeline = self.pipeline
        rate_id = pipeline.rate_frame_id
        for frame in frames:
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
            if self._tap is not None:
                self._tap.on_output(pipeline, frame, sent, cause)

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
        self._down_since = None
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
        """SIGHUP: re-read the config; keep the running one if the new one is invalid."""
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
            config = self._load_config()
            pipeline = Pipeline(config)
        except (ConfigError, DbcError) as err:
            self.stats.reload_failures += 1
            log.error("reload rejected, keeping the running configuration: %s", err)
            return False
        settings = BusSettings.from_config(config, sensor_ids(pipeline))
        new_bus: LiveBus | None = None
        reopen = settings != self.settings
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
            if self._bus is not None:
                self._bus.close()
            self._bus = new_bus
            if new_bus is None:
                self._down_since = self.clock.monotonic()
                self._reopen_at = self._down_since + self._backoff.next_delay()
            else:
                self._down_since = None
        self.config, self.pipeline, self.settings = config, pipeline, settings
        self.stats.reloads += 1
        now = self.clock.time()
        self._ref_t = now
        self._emit(self._pipeline_call(lambda p: p.start(now)), Cause.START)
        if self._on_config is not None:
            self._on_config(config)
        log.info("configuration reloaded from %s (%s)", config.source or "<memory>",
                 "bus reopened" if reopen else "bus unchanged")
        return True

    # -- systemd ------------------------------------------------------------------------
    def _housekeeping(self) -> None:
        mono = self.clock.monotonic()
        if self._watchdog_period is not None and mono >= self._next_watchdog:
            if self._steps > self._steps_at_ping:  # only while the loop makes progress
                self.notifier.watchdog()
                self._steps_at_ping = self._steps
            self._next_watchdog = mono + self._watchdog_period
        status = self.pipeline.last_status
        if status is not self._logged_status:
            self._log_status_change(status, mono)
        if mono >= self._next_status:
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
