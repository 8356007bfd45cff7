"""The pure estimation pipeline shared by replay and the live daemon.

    CanFrame → FrameDecoder → value → Pairer → measurement → Estimator → estimate
             → BrakeRateEncoder → CanFrame (BRAKE_RATE), plus RTRATE_DIAG, a page every diag period/5

No I/O and no clock: time comes from the frames' timestamps (and from ``advance(t)``,
which the daemon calls with the receive clock between frames), so the same frames give
the same output frames, bit for bit, live and in replay.

One path per frame, each step a call: the input's compiled ``decode_data`` gives the
value (Pa or K), :meth:`Pairer.pair` the measurement's fields, the estimator's
``update_values`` (:func:`rtrate.estimators.base.values_update`) the estimate's, and
``encode_valid`` the BRAKE_RATE payload; a Measurement or an Estimate with all its fields
is built only when asked for. The :class:`OutputClock` (clock.py) says which keep-alives,
RTRATE_DIAG pages and resets are due; the pipeline renders them. setup.py compiles the
inputs and outputs at start-up.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields, replace

from rtrate.config.model import Config, TimingConfig
from rtrate.estimators import make_estimator
from rtrate.estimators.base import (
    ESTIMATOR_CODES,
    EstimateValues,
    Estimator,
    MeasurementValues,
    values_update,
)
from rtrate.matrix.decode import Verdict
from rtrate.matrix.diag import DiagEncoder, DiagSnapshot
from rtrate.matrix.encode import BrakeRateEncoder
from rtrate.matrix.layout import load_dbc
from rtrate.pipeline.clock import Due, DueKind, OutputClock, grid_s, micros
from rtrate.pipeline.pairing import Pairer
from rtrate.pipeline.runs import MIN_RUN, steady_runs
from rtrate.pipeline.setup import frame_decoder, output_layout
from rtrate.values import (
    HEALTH_BUS_REOPENED,
    HEALTH_INPUTS_STALE,
    HEALTH_TX_DROPS,
    CanFrame,
    Estimate,
    Health,
    Measurement,
    Quantity,
    RateStatus,
)

_STATUS_OF_HEALTH = {
    Health.OK: RateStatus.VALID,
    Health.DEGRADED: RateStatus.DEGRADED,
    Health.INITIALISING: RateStatus.INITIALISING,
}
# bound once: an enum attribute lookup costs 0.3 µs, a global 0.02 µs
_INITIALISING, _INVALID_INPUT = RateStatus.INITIALISING, RateStatus.INVALID_INPUT
_P_I, _P_D, _THETA_I = Quantity.P_I, Quantity.P_D, Quantity.THETA_I
_RESET, _KEEPALIVE = DueKind.RESET, DueKind.KEEPALIVE
_KPA = 1e-3
_ZERO_C_K = 273.15
_isfinite = math.isfinite
# idle_frames hands out what a silence owes in lists of at most this much schedule time
# (about 150 frames a second at the default periods), so an hour of it never sits in memory
IDLE_CHUNK_S = 1.0
# ... and fills a silence only up to this long (a day: 8.6 million keep-alives, about a
# minute of replay): a longer gap is a clock step, not a pause of the recording (``--start 0``
# before epoch stamps would otherwise owe 55 years of keep-alives); it only restarts the clock
MAX_FILLED_SILENCE_S = 86_400.0
_new_tuple = tuple.__new__  # CanFrame(...) without its keyword defaults: 0.21 µs, not 0.66
_STATUS_NAMES = {int(s): s.name for s in RateStatus}
Measured = tuple[float, float]  # (p_i, p_d) in Pa of a published pair
# where a silence's frames go (replay's): the frames, and per frame its Measured or None
# (None for the whole list: no pair among them)
IdleSink = Callable[[list[CanFrame], "list[Measured | None] | None"], None]


@dataclass(slots=True)
class PipelineCounters:
    """Running totals for the summary, RTRATE_DIAG and the systemd status line."""

    frames: int = 0
    sensor_frames: int = 0
    accepted: int = 0
    rejected: int = 0  # sensor frames that gave no sample, for any reason (DIAG_RxRejected)
    beyond_sensor_range: int = 0  # of which: a value outside the sensor's range and its margin
    unpaired: int = 0
    implausible: int = 0  # p_i below estimator.isothermal.min_p_i_pa
    bad_timestamps: int = 0  # frames with a timestamp that is no finite number: dropped
    resets: int = 0
    bus_errors: int = 0
    tx_dropped: int = 0
    bus_reopens: int = 0
    rx_overflow: int = 0  # frames the kernel dropped from the daemon's full receive queue
    rx_shed: int = 0  # sensor frames the daemon read too late and skipped
    tx_late: int = 0  # frames the daemon did not send because they were too old
    lost_frames: int = 0  # input frames missing from the alive counters' sequence

    def plus(self, other: PipelineCounters) -> PipelineCounters:
        """These totals and ``other``'s, field by field."""
        return PipelineCounters(*[getattr(self, name) + getattr(other, name)
                                  for name in _COUNTER_NAMES])


_COUNTER_NAMES = tuple(f.name for f in fields(PipelineCounters))


class Pipeline:
    """Frames in, frames out; see the module docstring."""

    def __init__(self, config: Config, estimator: Estimator | None = None) -> None:
        self.config = config
        db = load_dbc(config.can.dbc_path)
        self.decoder = frame_decoder(db, config)
        can = config.can
        rate_layout = output_layout(db, can.brake_rate.message, "can.outputs.brake_rate.message")
        diag_layout = output_layout(db, can.diag.message, "can.outputs.diag.message")
        self._rate_id = rate_layout.frame_id
        self._rate_ext = rate_layout.is_extended
        self._diag_id = diag_layout.frame_id
        self._diag_ext = diag_layout.is_extended
        self.rate_encoder = BrakeRateEncoder(rate_layout, can.brake_rate.data_id, can.brake_rate.e2e)
        self.diag_encoder = DiagEncoder(diag_layout, can.diag.data_id, can.diag.e2e)
        self.pairer = Pairer(config.timing.max_skew_s, config.timing.temperature_stale_s)
        self.clock = OutputClock(config.timing)
        self._min_p_i_pa = config.estimator.isothermal.min_p_i_pa
        self._channel = can.channel
        self._jump_s = config.timing.timestamp_jump_s
        # replay's: where process() hands what a silence owes before the frame ending it (below)
        self.idle_sink: IdleSink | None = None
        # bound methods of the per-frame steps, looked up once
        self._tick = self.clock.tick
        self._note_pair = self.clock.note_pair
        self._add_p_i = self.pairer.add_p_i
        self._add_theta = self.pairer.add_theta
        self._pair = self.pairer.pair
        self._encode_valid = self.rate_encoder.encode_valid
        # the totals that are not derived from the decoder's and the pairer's counts
        self._counters = PipelineCounters()
        self._carried = PipelineCounters()  # the totals of the pipelines before a reload
        self._status_counts = [0] * 16  # BRAKE_RATE frames per RATE_Status value
        self._pair_values: MeasurementValues | None = None
        self._estimate_values: EstimateValues | Estimate | None = None
        self.last_data_frame: CanFrame | None = None  # the BRAKE_RATE frame of the last pair
        self._rate_status = rate_layout.signal("RATE_Status")
        self._described = tuple(rate_layout.signal(name) for name in
                                ("RATE_DpDt", "RATE_Pressure", "RATE_Temperature"))
        self._last_status = RateStatus.INITIALISING
        self._sticky_bits = 0
        self._diag_cycle: DiagSnapshot | None = None  # what the running DIAG cycle reports
        inputs = {q: self.decoder.decoder(q) for q in self.decoder.quantities}
        # arbitration id → input, for 29-bit and for 11-bit identifiers
        self._ext_inputs: dict[int, Quantity] = {}
        self._std_inputs: dict[int, Quantity] = {}
        for quantity, sensor in inputs.items():
            by_id = self._ext_inputs if sensor.layout.is_extended else self._std_inputs
            by_id[sensor.layout.frame_id] = quantity
        self._p_i_value = inputs[_P_I].decode_data
        self._p_d_value = inputs[_P_D].decode_data
        theta = inputs.get(_THETA_I)  # no identifier maps to THETA_I when it is None
        self._theta_value = theta.decode_data if theta is not None else lambda data: None
        self._use(estimator if estimator is not None else make_estimator(config))

    def _use(self, estimator: Estimator) -> None:
        """Take ``estimator``, and bind what depends on it."""
        self.estimator = estimator
        self._estimator_code = ESTIMATOR_CODES.get(estimator.name, 15)
        self._update_values = values_update(estimator)
        self._steady = steady_runs(self)  # process_many's numpy path, where every step has one

    def carry_on(self, previous: Pipeline, *, estimator: bool = True) -> bool:
        """Go on from ``previous``, the daemon's pipeline before a reload (before this one
        processes anything); True if its estimator was kept.

        Always (:meth:`_carry_counts`): each output message with the same identifier keeps
        its alive counter running, so the receiver's E2E check sees no jump; the totals
        (:attr:`counters`, the RTRATE_DIAG counts, the frames per status) go on from
        ``previous``'s, and the sticky health bits it had not yet reported go into the next
        DIAG cycle. Without ``estimator`` (the rebuild after a pipeline failure, which the
        caller then starts) that is all.

        Where the config's estimator, device, gas, ambient and timing sections are the same,
        and a TI_SENSOR input is configured in both or in neither, ``previous``'s estimator
        goes on with its state: a Kalman filter stays warm and keeps its calibration (h_i·S_i,
        the p_d offset) instead of starting cold at INITIALISING; the time the reload took
        is a gap it bridges, or a reset as after any outage longer than its ``max_gap_s``.

        Where the timing section and the bus (interface, channel) are the same, the output
        goes on where it was (:meth:`_carry_output`): the caller then does not :meth:`start`
        this pipeline, and an EBS sees no INITIALISING frame at a reload that kept the
        estimator. (The timing section is compared without ``shed_after_s``, which only
        the daemon's loop reads.)
        """
        self._carry_counts(previous)
        new, old = self.config, previous.config
        timing = _pipelines_part(new.timing) == _pipelines_part(old.timing)
        same = estimator and timing and (
            (new.estimator, new.device, new.gas, new.ambient)
            == (old.estimator, old.device, old.gas, old.ambient)
            and (new.can.theta_i is None) == (old.can.theta_i is None))
        if same:
            self._use(previous.estimator)
        if (estimator and timing
                and (new.can.interface, new.can.channel) == (old.can.interface, old.can.channel)):
            self._carry_output(previous, same)
        return same

    def _carry_counts(self, previous: Pipeline) -> None:
        """The alive counters of the unchanged output messages, the totals, the sticky bits."""
        if (self._rate_id, self._rate_ext) == (previous._rate_id, previous._rate_ext):
            self.rate_encoder.continue_counter(previous.rate_encoder)
        if (self._diag_id, self._diag_ext) == (previous._diag_id, previous._diag_ext):
            self.diag_encoder.continue_counter(previous.diag_encoder)
        self._carried = previous.counters
        self._status_counts = [a + b for a, b in zip(self._status_counts, previous._status_counts)]
        self._sticky_bits |= previous._sticky_bits

    def _carry_output(self, previous: Pipeline, estimator_kept: bool) -> None:
        """Go on with ``previous``'s output clock (the next keep-alive and RTRATE_DIAG page
        fall due as they would have), its last status and running DIAG cycle, its last
        estimate if the estimator is kept, and the state of each input that decodes as
        before: its alive-counter check (a frame lost across the reload is counted) and the
        sample held for pairing (the first PD sample after the reload pairs with the PI
        sample before it). The inputs go on only with the clock, which says when they went
        stale (and resets them then)."""
        self.clock.carry_on(previous.clock)
        self._last_status = previous._last_status
        if (self._diag_id, self._diag_ext) == (previous._diag_id, previous._diag_ext):
            self._diag_cycle = previous._diag_cycle  # (else the next page takes a snapshot)
        if estimator_kept:
            self._pair_values, self._estimate_values = previous._pair_values, previous._estimate_values
        inputs = self.decoder.carry_on(previous.decoder)
        self.pairer.carry_on(previous.pairer, theta=_THETA_I in inputs,
                             p_i=_P_I in inputs and self._min_p_i_pa == previous._min_p_i_pa)

    # -- frames -----------------------------------------------------------------------
    def process(self, frame: CanFrame) -> list[CanFrame]:
        """Consume one received frame; return the frames to send, in order.

        With :attr:`idle_sink` set (replay), a frame more than ``timing.timestamp_jump_s``
        after the last one first hands the sink :meth:`idle_frames` (what the daemon's idle
        ticks sent through the silence), list by list; the returned frames follow them.
        """
        t, ident, data, extended, _, error_frame, remote_frame, fd_frame = frame
        clock = self.clock
        if clock.last_t <= t < clock.quiet_until:  # nothing due (clock.py); no call: −0.1 µs, 4 %
            clock.last_t = t
            out: list[CanFrame] = []
        elif _isfinite(t):
            if t - clock.last_t > self._jump_s and self.idle_sink is not None:
                for idle in self.idle_frames(t):  # a silence ends: what the daemon sent through it
                    self.idle_sink(idle, None)
            out = self._render(self._tick(t))
        else:  # no time to act on: nothing is due, nothing decoded (only here: NaN and ±inf fail above)
            self._counters.bad_timestamps += 1
            return []
        if not (error_frame or remote_frame or fd_frame):
            quantity = (self._ext_inputs if extended else self._std_inputs).get(ident)
            if quantity is _P_D:
                p_d = self._p_d_value(data)
                if p_d is not None:
                    pair = self._pair(t, p_d)
                    if pair is not None:
                        out.append(self.publish(pair))
                return out
            if quantity is _P_I:
                p_i = self._p_i_value(data)
                if p_i is not None:
                    if p_i >= self._min_p_i_pa:
                        self._add_p_i(t, p_i)
                    else:
                        self._counters.implausible += 1
                return out
            if quantity is _THETA_I:
                theta = self._theta_value(data)
                if theta is not None:
                    self._add_theta(t, theta)
                return out
        # counted there: an error frame (a bus error), another id, an input's remote/FD frame
        self.decoder.decode(frame)
        return out

    def process_many(self, frames: Sequence[CanFrame],
                     measured: list[Measured | None] | None = None) -> list[CanFrame]:
        """:meth:`process` of each frame in order, the frames to send concatenated.

        Steady stretches of the batch (rtrate.pipeline.runs) are computed with numpy, every
        other frame by :meth:`process`: the same frames out, byte for byte, and the same state
        after. What :attr:`idle_sink` gets through a silence follows the frames the batch gave
        before it (they are handed to the sink first), as with process() frame by frame.
        With ``measured``, it gets one item per frame returned (or handed to the sink before
        a silence): the (p_i, p_d) in Pa of the pair a BRAKE_RATE frame was published for,
        else None (:meth:`measured_of` frame by frame; the CSV's columns).
        """
        out: list[CanFrame] = []
        sink = self.idle_sink
        if sink is None:
            self._process_many(frames, out, measured)
            return out

        def in_order(idle: list[CanFrame], none: list[Measured | None] | None) -> None:
            if out:  # what the batch gave before the silence first
                sink(out[:], None if measured is None else measured[:])
                out.clear()
                if measured is not None:
                    measured.clear()
            sink(idle, none)

        self.idle_sink = in_order
        try:
            self._process_many(frames, out, measured)
        finally:
            self.idle_sink = sink
        return out

    def _process_many(self, frames: Sequence[CanFrame], out: list[CanFrame],
                      measured: list[Measured | None] | None) -> None:
        if self._steady is not None and len(frames) >= MIN_RUN:
            self._steady.process(frames, out, measured)
            return
        self.process_each(frames, out, measured)

    def process_each(self, frames: Sequence[CanFrame], out: list[CanFrame],
                     measured: list[Measured | None] | None) -> None:
        """:meth:`process` of each frame, appended to ``out`` (and ``measured``, see process_many)."""
        process = self.process
        for frame in frames:
            result = process(frame)
            if result:
                out += result
                if measured is not None:
                    measured += [None] * len(result)
                    measured[-1] = self.measured_of(result[-1])

    def measured_of(self, frame: CanFrame) -> Measured | None:
        """(p_i, p_d) in Pa of the pair ``frame`` was published for, if it is the last BRAKE_RATE
        frame of a pair (:attr:`last_data_frame`); else None."""
        values = self._pair_values
        if frame is not self.last_data_frame or values is None:
            return None
        return values[1], values[2]

    def start(self, t_s: float) -> list[CanFrame]:
        """Start the clocks at ``t_s`` (the daemon's start; replay starts on its first frame)."""
        return self._render(self.clock.start(t_s))

    def next_due_s(self) -> float:
        """Time of the next periodic frame (keep-alive or RTRATE_DIAG page); -inf before start."""
        return self.clock.next_due_s()

    def advance(self, t_s: float) -> list[CanFrame]:
        """The periodic frames due up to ``t_s``: keep-alives and RTRATE_DIAG."""
        return self._render(self.clock.advance(t_s))

    def planned_keepalives(self, count: int) -> list[CanFrame]:
        """The next ``count`` keep-alives :meth:`advance` will emit if no frame comes first,
        as it will emit them (payloads with their alive counters); [] while pairs are fresh.
        Nothing changes: the daemon hands them to the kernel to send (rtrate.daemon.bcm)."""
        plan = self.clock.idle_keepalives(count)
        if plan is None:
            return []
        status, times = plan
        payloads = self.rate_encoder.peek_markers(status, count)
        head, tail = self._rate_id, (self._rate_ext, self._channel, False, False, False)
        return [_new_tuple(CanFrame, (t, head, data) + tail) for t, data in zip(times, payloads)]

    def planned_diag(self, count: int) -> list[CanFrame]:
        """The next ``count`` RTRATE_DIAG pages :meth:`advance` will emit if no frame comes
        first, as it will emit them; [] while pairs are fresh. Nothing changes (the daemon
        hands them to the kernel to send, as :meth:`planned_keepalives`)."""
        plan = self.clock.idle_diag(count)
        if not plan:
            return []
        # the running cycle's snapshot to its end; idle, the next ones differ only in that
        # the first reports the sticky bits
        snapshot = self._diag_cycle
        with_sticky, without = self._diag_snapshot(True, True), self._diag_snapshot(True, False)
        pages: list[tuple[int, DiagSnapshot]] = []
        for _, page in plan:
            if page == 0 or snapshot is None:
                snapshot, with_sticky = with_sticky, without
            pages.append((page, snapshot))
        payloads = self.diag_encoder.peek(pages)
        head, tail = self._diag_id, (self._diag_ext, self._channel, False, False, False)
        return [_new_tuple(CanFrame, (t, head, data) + tail) for (t, _), data in zip(plan, payloads)]

    def idle_frames(self, t_s: float) -> Iterator[list[CanFrame]]:
        """What the live daemon sends through a silence that a frame stamped ``t_s`` ends.

        Only for a silence longer than ``timing.timestamp_jump_s`` after the last frame
        (shorter ones are :meth:`process`'s: its tick emits what is due up to the frame).
        The daemon's idle ticks go on through any silence, each emitting the periodic frames
        due up to its receive clock held back by ``max_skew_s``; the one due at or after
        ``t_s − max_skew_s`` would tick after the frame arrived, and there is none: the
        frame restarts the output clock (:class:`~rtrate.pipeline.clock.OutputClock`, a gap
        beyond the jump limit). So this is every keep-alive and RTRATE_DIAG page due before
        ``t_s − max_skew_s``, in lists of at most ``IDLE_CHUNK_S`` of schedule time: the
        work and memory of an hour's silence are those of its frames, one list at a time.
        A gap beyond ``MAX_FILLED_SILENCE_S`` is taken for a clock step and gets nothing.
        :meth:`process` hands them to :attr:`idle_sink` (replay's); the daemon never needs to.
        """
        clock = self.clock
        timing = self.config.timing
        if not (clock.started and _isfinite(t_s)
                and self._jump_s < t_s - clock.last_t <= MAX_FILLED_SILENCE_S):
            return
        # due < t − max_skew on the microsecond grid: due <= that minus one microsecond
        limit = grid_s(micros(t_s) - micros(timing.max_skew_s) - 1)
        while (due := clock.next_due_s()) <= limit:
            yield self._render(clock.advance(min(limit, due + IDLE_CHUNK_S)))

    def publish(self, pair: MeasurementValues) -> CanFrame:
        """The BRAKE_RATE frame of one paired measurement's estimate (:meth:`process` of a
        paired PD sample, and the steady runs of rtrate.pipeline.runs without a numpy
        estimator).

        INITIALISING sends the markers (the inputs are fresh all the same); an estimate
        that cannot be encoded (not finite, or beyond a float once scaled) INVALID_INPUT,
        and the inputs then do not count as fresh.
        """
        t = pair[0]
        estimate = self._update_values(*pair)
        self._pair_values = pair
        self._estimate_values = estimate
        status = _STATUS_OF_HEALTH[estimate[4]]
        if status is _INITIALISING:
            self._note_pair(t)
            frame_out = self._marker_frame(t, status)
        else:
            try:
                data, status = self._encode_valid(
                    estimate[1] * _KPA, estimate[2] * _KPA, status, estimate[3] - _ZERO_C_K
                )
            except (ValueError, OverflowError):
                frame_out = self._marker_frame(t, _INVALID_INPUT)
            else:
                self._note_pair(t)
                self._last_status = status
                self._status_counts[status] += 1
                frame_out = _new_tuple(CanFrame, (t, self._rate_id, data, self._rate_ext,
                                                  self._channel, False, False, False))
        self.last_data_frame = frame_out
        return frame_out

    def _render(self, due: Sequence[Due]) -> list[CanFrame]:
        """The frames of what the clock says is due, in order; a RESET forgets the inputs."""
        out: list[CanFrame] = []
        for kind, t_s, status, inputs_stale, page in due:
            if kind is _RESET:
                self._reset_inputs()
            elif kind is _KEEPALIVE:
                out.append(self._marker_frame(t_s, status))
            else:
                out.append(self._diag_frame(t_s, inputs_stale, page))
        return out

    # -- state ------------------------------------------------------------------------
    @property
    def counters(self) -> PipelineCounters:
        """Running totals since construction, and those :meth:`carry_on` took over (a snapshot)."""
        decoder = self.decoder
        sensor_frames = decoder.input_frames
        own = replace(
            self._counters,
            frames=sensor_frames + decoder.ignored_frames + decoder.error_frames,
            sensor_frames=sensor_frames,
            accepted=decoder.accepted_frames - self._counters.implausible,
            rejected=decoder.rejected_frames + self._counters.implausible,
            beyond_sensor_range=decoder.rejected_as(Verdict.BEYOND_SENSOR_RANGE),
            unpaired=self.pairer.unpaired,
            bus_errors=self._counters.bus_errors + decoder.error_frames,
            lost_frames=decoder.lost_frames,
        )
        return own.plus(self._carried)

    @property
    def outputs_by_status(self) -> Counter[RateStatus]:
        """BRAKE_RATE frames sent per RATE_Status since construction, and those :meth:`carry_on`
        took over (a copy)."""
        return Counter({RateStatus(s): n for s, n in enumerate(self._status_counts) if n})

    @property
    def last_status(self) -> RateStatus:
        """RATE_Status of the last BRAKE_RATE frame."""
        return self._last_status

    @property
    def last_estimate(self) -> Estimate | None:
        """The estimator's result for the last pair, or None before the first."""
        values = self._estimate_values
        if values is None or isinstance(values, Estimate):
            return values
        return Estimate(*values)

    @property
    def last_measurement(self) -> Measurement | None:
        """The last pair given to the estimator, or None before the first."""
        values = self._pair_values
        return None if values is None else Measurement(*values)

    @property
    def rate_frame_id(self) -> int:
        """Arbitration id of the BRAKE_RATE output."""
        return self._rate_id

    @property
    def rate_frame_extended(self) -> bool:
        """Whether the BRAKE_RATE output has a 29-bit identifier."""
        return self._rate_ext

    @property
    def channel(self) -> str:
        """The channel the output frames name (can.channel)."""
        return self._channel

    @property
    def min_p_i_pa(self) -> float:
        """PI samples below this are implausible (estimator.isothermal.min_p_i_pa)."""
        return self._min_p_i_pa

    @property
    def diag_cycle_open(self) -> bool:
        """Whether an RTRATE_DIAG cycle has its snapshot (taken at its page 0), which its
        pages 1 to 4 report whatever happens after it."""
        return self._diag_cycle is not None

    def tick_in_run(self, t_before_s: float, t_s: float) -> list[CanFrame]:
        """What :meth:`process` ticks out at a frame stamped ``t_s`` after one stamped
        ``t_before_s`` within a steady run (rtrate.pipeline.runs): the RTRATE_DIAG pages
        due up to ``t_s``, which the run's conditions make pages 1 to 4 only."""
        self.clock.last_t = t_before_s
        return self._render(self._tick(t_s))

    def note_steady_outputs(self, last_pair: MeasurementValues, last_frame: CanFrame,
                            last_status: RateStatus, valid: int, degraded: int) -> None:
        """rtrate.pipeline.runs published ``valid`` + ``degraded`` BRAKE_RATE frames, the last
        ``last_frame`` for ``last_pair``: the state :meth:`publish` leaves after them, but for
        the clock's (the run notes its pairs where its page ticks need them)."""
        self._pair_values = last_pair
        self._estimate_values = self._update_values(*last_pair)
        self._last_status = last_status
        self._status_counts[RateStatus.VALID] += valid
        self._status_counts[RateStatus.DEGRADED] += degraded
        self.last_data_frame = last_frame

    def describe_rate_frame(self, data: bytes) -> tuple[float | None, float | None, int, float | None]:
        """(rate kPa/s, pressure kPa, status, temperature °C) of a BRAKE_RATE payload; None for markers."""
        values: list[float | None] = []
        for sig in self._described:
            raw = sig.raw(data)
            reserved = sig.reserved_from
            values.append(None if reserved is not None and raw >= reserved else sig.physical(raw))
        return values[0], values[1], self._rate_status.raw(data), values[2]

    def csv_row(self, frame: CanFrame, measured: Measured | None) -> str:
        """One replay CSV row for a BRAKE_RATE frame (columns of replay.CSV_HEADER), with the
        (p_i, p_d) in Pa of its pair (:meth:`measured_of`, process_many's ``measured``)."""
        rate, pressure, status, temperature = self.describe_rate_frame(frame.data)
        p_i = f"{measured[0] * _KPA:.3f}" if measured else ""
        p_d = f"{measured[1] * _KPA:.4f}" if measured else ""
        name = _STATUS_NAMES.get(status) or str(status)
        return (
            f"{frame.timestamp_s:.6f},{p_i},{p_d},{_fmt(pressure, 2)},{_fmt(rate, 0)},"
            f"{_fmt(temperature, 0)},{name}\n"
        )

    # -- daemon hooks -----------------------------------------------------------------
    def note_bus_error(self, count: int = 1) -> None:
        """Count CAN error frames / controller errors reported by the bus layer."""
        self._counters.bus_errors += count

    def note_tx_dropped(self, count: int = 1) -> None:
        """Count frames the sender dropped after bounded retries."""
        self._counters.tx_dropped += count
        self._sticky_bits |= HEALTH_TX_DROPS

    def note_bus_reopen(self) -> None:
        """Count a close-and-reopen of the bus after a fault."""
        self._counters.bus_reopens += 1
        self._sticky_bits |= HEALTH_BUS_REOPENED

    def note_kernel_drops(self, count: int) -> None:
        """Count frames the kernel dropped from the full receive queue (SO_RXQ_OVFL)."""
        self._counters.rx_overflow += count

    def note_shed(self, count: int) -> None:
        """Count sensor frames the daemon shed unprocessed (it fell behind)."""
        self._counters.rx_shed += count

    def note_tx_late(self, count: int = 1) -> None:
        """Count frames not sent because they were too old when due to go out."""
        self._counters.tx_late += count

    def carries_estimate(self, frame: CanFrame) -> bool:
        """True for a BRAKE_RATE frame whose RATE_Status is VALID or DEGRADED."""
        return (frame.arbitration_id == self._rate_id and frame.is_extended_id == self._rate_ext
                and self._rate_status.raw(frame.data) <= RateStatus.DEGRADED)

    def stop_frame(self, t_s: float) -> CanFrame:
        """The last BRAKE_RATE frame on shutdown: NOT_AVAILABLE."""
        return self._marker_frame(t_s, RateStatus.NOT_AVAILABLE)

    # -- rendering, and forgetting the inputs -----------------------------------------
    def _reset_inputs(self) -> None:
        """Forget the inputs' state: pairs, decoder counters, the estimator."""
        self.pairer.reset()
        self.decoder.reset_counters()
        self.estimator.reset()
        self._counters.resets += 1

    def _marker_frame(self, t_s: float, status: RateStatus) -> CanFrame:
        """A BRAKE_RATE frame with no estimate: the markers of ``status``."""
        data = self.rate_encoder.encode_marker(status)
        self._last_status = status
        self._status_counts[status] += 1
        return _new_tuple(CanFrame, (t_s, self._rate_id, data, self._rate_ext, self._channel,
                                     False, False, False))

    def _diag_frame(self, t_s: float, inputs_stale: bool, page: int) -> CanFrame:
        """RTRATE_DIAG page ``page`` at ``t_s``; ``inputs_stale``: no pair since start or reset.

        A cycle's five pages report one snapshot, taken at its page 0 (which reports and
        clears the sticky health bits), as when they went out at one instant."""
        snapshot = self._diag_cycle
        if page == 0 or snapshot is None:
            snapshot = self._diag_cycle = self._diag_snapshot(inputs_stale, True)
            self._sticky_bits = 0
        return _new_tuple(CanFrame, (t_s, self._diag_id, self.diag_encoder.encode_page(page, snapshot),
                                     self._diag_ext, self._channel, False, False, False))

    def _diag_snapshot(self, inputs_stale: bool, sticky: bool) -> DiagSnapshot:
        """What RTRATE_DIAG reports now (``sticky``: with the sticky health bits)."""
        estimate = self.last_estimate
        # :attr:`counters`' figures, written out: idle, ten of these a second are most of the
        # cost of a wake-up's advance (2.6 µs each on the host, through counters 8.7)
        own, carried, decoder = self._counters, self._carried, self.decoder
        bits = estimate.health_bits if estimate else 0
        if sticky:
            bits |= self._sticky_bits
        if inputs_stale:
            bits |= HEALTH_INPUTS_STALE
        return DiagSnapshot(
            estimator_kind=self._estimator_code,
            health_bits=bits,
            reynolds=estimate.reynolds if estimate else 0.0,
            time_constant_s=estimate.time_constant_s if estimate else 0.0,
            rx_sensor_frames=decoder.accepted_frames - own.implausible + carried.accepted,
            rx_rejected=decoder.rejected_frames + own.implausible + carried.rejected,
            lost_frames=decoder.lost_frames + carried.lost_frames,
            bus_errors=own.bus_errors + decoder.error_frames + carried.bus_errors,
            tx_dropped=own.tx_dropped + carried.tx_dropped,
            bus_reopens=own.bus_reopens + carried.bus_reopens,
            pd_offset_pa=estimate.pd_offset_pa if estimate else 0.0,
            heat_transfer_w_k=estimate.heat_transfer_w_k if estimate else 0.0,
            temp_innovation_k=estimate.temp_innovation_k if estimate else 0.0,
            rx_overflow=own.rx_overflow + carried.rx_overflow,
            rx_shed=own.rx_shed + carried.rx_shed,
            tx_late=own.tx_late + carried.tx_late,
        )


def _fmt(value: float | None, decimals: int) -> str:
    return "" if value is None else f"{value:.{decimals}f}"


def _pipelines_part(timing: TimingConfig) -> TimingConfig:
    """``timing`` without ``shed_after_s``, the one key only the daemon's loop reads (when
    it skips a backlog): a reload that changes only it keeps the estimator and the clock."""
    return replace(timing, shed_after_s=0.0)
