"""Steady runs: :meth:`Pipeline.process_many` over a batch of frames, numpy where nothing but estimates happen.

Most of a recording is *steady*: PI and PD frames in time order, each CRC-valid with the next
alive counter and a value in range, every PD frame paired, and no keep-alive, RTRATE_DIAG
page 0 or restart due before the next frame. There :meth:`Pipeline.process` does the same
steps for every frame (decode; hold the PI sample; pair the PD sample, estimate, encode),
and :class:`SteadyRuns` does them with numpy for a whole stretch of a batch at once. Every
other frame goes to ``process`` on its own, so the frames out, byte for byte, and the
pipeline's state after the batch are those of ``process`` frame by frame
(tests/test_steady_runs.py pins the two with hypothesis).

A frame k belongs to a steady run starting at s <= k when all of these hold:

    batch  a classic data frame of PI or PD, 8 bytes, CRC valid, raw value valid outright
           (decode.py's SteadyForm); PI: p_i >= min_p_i; alive counter = the previous frame of
           its input in the batch + 1 (mod 16); t_k finite, t_k >= t_(k−1); PD: |t_k − t_j| <=
           max_skew for the latest PI frame j before it; t_k < t_p + stale_quiet for the latest
           PD frame p before it (what OutputClock.note_pair makes quiet)
    run    t_s >= clock.last_t; frames up to the run's first PD frame t_k < clock.t_limit
           (the next DIAG page, or the bound beyond which a frame could be a jump) and t_k <
           clock.quiet_until; the later ones t_k < clock.span_limit (the next page 0, or that
           bound), once a DIAG cycle has its snapshot; the run's first PI and first PD frames
           carry the counter their decoders expect; no PD frame comes before the run's first
           PI frame (so each PD frame pairs with a PI frame of its run, the pair _Batch
           computed)

Pages 1 to 4 of RTRATE_DIAG report the snapshot their cycle's page 0 took, so they need
nothing of what happened since: a run ticks them in passing, where ``process`` would (the
first frame at or after each due time; Pipeline.tick_in_run), with the clock noting the
last pair before each tick as the pairs' own publication does. The batch conditions keep a
keep-alive from falling due there (a pair within stale_quiet before every frame), and the
run's first pair comes before its first tick, so the keep-alive a tick checks is always the
pairs' one. Pages 0 (every diag period: 100 ms) still end runs: their snapshot counts what
the frames before them did.

The batch conditions look at neighbours that may lie before s, in which case the run
conditions judge the same thing from the pipeline's state; both must hold, so a frame is
only ever taken as steady when ``process`` would find it so. A run shorter than MIN_RUN
frames costs more in numpy calls than ``process`` does and goes frame by frame.

The numpy work is done once per batch, for every frame as if it were steady (checks,
values, each PD frame's pair, estimate and payload but for its alive counter); a run then
only takes its slice: the alive counters of its BRAKE_RATE frames (EncodedBatch.stamp) and
the state it leaves. That needs a numpy form of every step: the decoders' SteadyForm, the
estimator's ``rates_many`` (the isothermal one without lag compensation) and the encoder's
``encode_valid_many``. An estimator without one (Kalman, lag compensation) carries state
from sample to sample: there a run decodes and pairs with numpy as above and publishes its
pairs one by one in order (``Pipeline.publish``, what ``process`` does with a pair), ending
early after a pair that could not be noted fresh (an estimate that cannot be encoded), after
which only ``process`` knows when the next keep-alive is due. With a container temperature
input :func:`steady_runs` gives None, and process_many goes frame by frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache
from itertools import repeat
from typing import TYPE_CHECKING

import numpy as np

from rtrate.matrix.decode import SensorDecoder, SteadyForm
from rtrate.matrix.e2e import CrcTables
from rtrate.matrix.encode import EncodedBatch
from rtrate.values import CanFrame, Quantity, RateStatus

if TYPE_CHECKING:
    from rtrate.pipeline.pipeline import Pipeline

MIN_RUN = 24  # frames; below, process() frame by frame is the cheaper
_ZERO_C_K = 273.15
_KPA = 1e-3
_new = tuple.__new__
_FALSE = repeat(False)
_STATUS = (RateStatus.VALID, RateStatus.DEGRADED)


@lru_cache(maxsize=16)
def _np_tables(tables: CrcTables) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return tuple(np.array(table, np.uint8) for table in tables)  # type: ignore[return-value]


class _Input:
    """One sensor input's numpy form."""

    __slots__ = ("decoder", "ext", "form", "ident", "tables")

    def __init__(self, decoder: SensorDecoder, form: SteadyForm) -> None:
        self.decoder, self.form = decoder, form
        self.ident, self.ext = decoder.layout.frame_id, decoder.layout.is_extended
        self.tables = _np_tables(form.tables)


class _Batch:
    """The batch conditions of every frame (module docstring), and each PD frame's estimate and
    payload as a steady run would give them (the pair with the latest PI frame before it)."""

    __slots__ = ("bad", "byte6", "encoded", "is_pd", "is_pi", "n", "next_pd", "next_pi", "p_d",
                 "p_i", "p_i_t", "pd_at", "pi_at", "t", "t_pd", "value")

    def __init__(self, frames: Sequence[CanFrame], runs: SteadyRuns) -> None:
        p_i, p_d = runs.p_i, runs.p_d
        n = self.n = len(frames)
        times, ids, payloads, extended, _, error, remote, fd = zip(*frames)
        t = self.t = np.array(times, np.float64)
        ident = np.array(ids, np.int64)
        joined = b"".join(payloads)
        plain: np.ndarray | None = None  # which frames are classic data frames of 8 bytes; None: all
        if len(joined) != 8 * n or max(map(len, payloads)) != 8:
            plain = np.fromiter(map(len, payloads), np.int64, n) == 8
            joined = b"".join(p if len(p) == 8 else bytes(8) for p in payloads)  # zeros: never steady
        if any(error) or any(remote) or any(fd):
            flagged = np.array(error, np.bool_) | np.array(remote, np.bool_) | np.array(fd, np.bool_)
            plain = ~flagged if plain is None else plain & ~flagged
        is_pi, is_pd = ident == p_i.ident, ident == p_d.ident
        if not all(extended) or not p_i.ext or not p_d.ext:
            ext = np.array(extended, np.bool_)
            is_pi &= ext == p_i.ext
            is_pd &= ext == p_d.ext
        if plain is not None:
            is_pi &= plain
            is_pd &= plain
        self.is_pi, self.is_pd = is_pi, is_pd
        data = np.frombuffer(joined, np.uint8).reshape(n, 8)
        # the E2E_FIELDS of each payload: bytes 0-1, 2-3, 4-5 (little endian), 6, 7
        fields = np.frombuffer(joined, _FIELDS)
        b01, b23, b45 = fields["b01"], fields["b23"], fields["b45"]
        byte6 = self.byte6 = data[:, 6]
        ok = np.zeros(n, np.bool_)
        value = self.value = np.zeros(n, np.float64)
        for sensor, mask in ((p_i, is_pi), (p_d, is_pd)):
            low, mid, high, tail = sensor.tables
            form = sensor.form
            # crc = low[bytes 0-1] ^ mid[bytes 2-3] ^ high[bytes 4-5] ^ tail[byte 6]
            good = mask & ((low[b01] ^ mid[b23] ^ high[b45] ^ tail[byte6]) == data[:, 7])
            good &= (form.raw_lo <= b01) & (b01 <= form.raw_hi)
            # si = raw * scale + offset
            np.copyto(value, b01 * form.scale + form.offset, where=mask)
            # alive counter: the previous frame of this input + 1 (so 0 to 15; the input's first
            # frame in the batch is the first of its run, and _run_end checks it)
            at = np.flatnonzero(mask)
            good[at[1:]] &= byte6[at[1:]] == ((byte6[at[:-1]] + 1) & 0x0F)
            ok |= good
        ok &= ~is_pi | (value >= runs.min_p_i_pa)
        ok &= np.isfinite(t)
        ok[1:] &= t[1:] >= t[:-1]
        index = np.arange(n)
        # the latest PI frame at or before k; the latest PD frame before k (-1: none)
        prev_pi = np.maximum.accumulate(np.where(is_pi, index, -1))
        prev_pd = np.empty(n, np.int64)
        prev_pd[0] = -1
        prev_pd[1:] = np.maximum.accumulate(np.where(is_pd, index, -1))[:-1]
        pd_at = self.pd_at = np.flatnonzero(is_pd)
        self.pi_at = np.flatnonzero(is_pi)
        j = prev_pi[pd_at]
        t_pd = self.t_pd = t[pd_at]
        self.p_i_t, self.p_i, self.p_d = t[j], value[j], value[pd_at]
        ok[pd_at] &= (j >= 0) & (np.abs(t_pd - self.p_i_t) <= runs.max_skew_s)
        ok &= (prev_pd < 0) | (t < t[prev_pd] + runs.stale_quiet_s)
        self.bad = np.flatnonzero(~ok)
        # the first PI / PD frame at or after k (n: none)
        self.next_pi = np.minimum.accumulate(np.where(is_pi, index, n)[::-1])[::-1]
        self.next_pd = np.minimum.accumulate(np.where(is_pd, index, n)[::-1])[::-1]
        # every PD frame's estimate and payload as a steady run gives them (with a numpy
        # estimator; else the run publishes pair by pair, SteadyRuns._publish_each)
        self.encoded: EncodedBatch | None = None
        if runs.rates_many is not None and runs.encode_many is not None:
            rate_pa_s, p_b_pa, degraded = runs.rates_many(self.p_i, self.p_d)
            self.encoded = runs.encode_many(rate_pa_s * _KPA, p_b_pa * _KPA, degraded,
                                            runs.theta_a_k - _ZERO_C_K)


_FIELDS = np.dtype([("b01", "<u2"), ("b23", "<u2"), ("b45", "<u2"), ("b6", "u1"), ("b7", "u1")])


class SteadyRuns:
    """:meth:`Pipeline.process_many`'s numpy path; see the module docstring."""

    def __init__(self, pipeline: Pipeline, p_i: _Input, p_d: _Input,
                 rates_many: Callable[[np.ndarray, np.ndarray],
                                      tuple[np.ndarray, np.ndarray, np.ndarray]] | None,
                 encode_many: Callable[[np.ndarray, np.ndarray, np.ndarray, float],
                                       EncodedBatch] | None,
                 theta_a_k: float) -> None:
        self._pipeline = pipeline
        self.p_i, self.p_d = p_i, p_d
        self.rates_many = rates_many
        self.encode_many = encode_many
        self.theta_a_k = theta_a_k
        self.min_p_i_pa = pipeline.min_p_i_pa
        self.max_skew_s = pipeline.pairer.max_skew_s
        self.stale_quiet_s = pipeline.clock.stale_quiet_s

    def process(self, frames: Sequence[CanFrame], out: list[CanFrame],
                measured: list[tuple[float, float] | None] | None) -> None:
        """Append to ``out`` what ``pipeline.process`` gives for each of ``frames``, in order
        (and to ``measured`` the pair of each, as Pipeline.process_many says)."""
        each = self._pipeline.process_each
        batch = _Batch(frames, self)
        n, bad = batch.n, batch.bad.tolist()
        bad.append(n)
        s, next_bad = 0, 0
        while s < n:
            while bad[next_bad] < s:
                next_bad += 1
            e = self._run_end(batch, s, bad[next_bad])
            if e - s < MIN_RUN:
                each(frames[s:e + 1], out, measured)  # the short run and the frame that ends it
                s = e + 1
            else:
                s = self._steady(batch, s, e, out, measured)

    def _run_end(self, batch: _Batch, s: int, e: int) -> int:
        """The end of the steady run from ``s`` (module docstring), at most ``e``.

        A PD frame before the run's first PI frame ends it (so that every PD frame of a run
        pairs with a PI frame of it, as _Batch computed): it goes frame by frame. Once the
        run's first pair is noted (before the next RTRATE_DIAG page) the run may go on to the
        clock's span_limit, ticking pages 1 to 4 in passing.
        """
        pipeline = self._pipeline
        clock = pipeline.clock
        t = batch.t
        if e <= s or t[s] < clock.last_t:
            return s
        near = s + int(np.searchsorted(t[s:e], clock.t_limit, "left"))  # before the next page
        first_pd, first_pi = int(batch.next_pd[s]), int(batch.next_pi[s])
        if first_pd < first_pi:
            return min(first_pd, near)
        upto = min(first_pd + 1, near)  # the frames judged on the clock's quiet_until
        quiet = s + int(np.searchsorted(t[s:upto], clock.quiet_until, "left"))
        if quiet < upto:
            e = quiet
        elif first_pd < near and pipeline.diag_cycle_open:
            after = first_pd + 1
            e = after + int(np.searchsorted(t[after:e], clock.span_limit, "left"))
        else:
            e = near
        if first_pi < e and batch.byte6[first_pi] != self.p_i.decoder.expected_counter:
            e = first_pi
        if first_pd < e and batch.byte6[first_pd] != self.p_d.decoder.expected_counter:
            e = first_pd
        return e

    def _steady(self, batch: _Batch, s: int, e: int, out: list[CanFrame],
                measured: list[tuple[float, float] | None] | None) -> int:
        """Frames s to e − 1, a steady run: their outputs and the pipeline's state after them.

        Returns where the run ended: e, or earlier when a pair published one by one was not
        noted fresh (an estimate that could not be encoded: INVALID_INPUT), after which the
        clock may owe a keep-alive that only ``process`` knows when to send.
        """
        pipeline = self._pipeline
        t, value, byte6 = batch.t, batch.value, batch.byte6
        pd_a, pd_b = np.searchsorted(batch.pd_at, (s, e)).tolist()
        # where process ticks the pages due in the run out: the first frame at or after each
        dues = pipeline.clock.diag_due_until(float(t[e - 1]))
        ticks = list(dict.fromkeys((s + np.searchsorted(t[s:e], dues, "left")).tolist())) if dues else []
        encoded = batch.encoded
        if encoded is None and pd_b > pd_a:
            published = self._publish_each(batch, pd_a, pd_b, ticks, out, measured)
            if published < pd_b:  # stopped early: the run ends with that PD frame
                pd_b, e = published, int(batch.pd_at[published - 1]) + 1
        pi_a, pi_b = np.searchsorted(batch.pi_at, (s, e)).tolist()
        if pi_b > pi_a:
            last = int(batch.pi_at[pi_b - 1])
            self.p_i.decoder.accept_steady(pi_b - pi_a, int(byte6[last]))
            pipeline.pairer.add_p_i(float(t[last]), float(value[last]))
        if pd_b > pd_a:
            last = int(batch.pd_at[pd_b - 1])
            self.p_d.decoder.accept_steady(pd_b - pd_a, int(byte6[last]))
        if encoded is not None and pd_b > pd_a:
            produced = list(map(_new, repeat(CanFrame), zip(
                batch.t_pd[pd_a:pd_b].tolist(), repeat(pipeline.rate_frame_id),
                encoded.stamp(pd_a, pd_b), repeat(pipeline.rate_frame_extended),
                repeat(pipeline.channel), _FALSE, _FALSE, _FALSE)))
            pairs = (list(zip(batch.p_i[pd_a:pd_b].tolist(), batch.p_d[pd_a:pd_b].tolist()))
                     if measured is not None else None)
            self._merge(batch, pd_a, pd_b, produced, pairs, ticks, out, measured)
            status = encoded.status[pd_a:pd_b]
            degraded = int(np.count_nonzero(status))
            k = pd_b - 1
            last_pair = (float(batch.t_pd[k]), float(batch.p_i[k]), float(batch.p_d[k]), None,
                         float(batch.p_i_t[k]))
            pipeline.note_steady_outputs(last_pair, produced[-1], _STATUS[int(status[-1])],
                                         pd_b - pd_a - degraded, degraded)
        pipeline.clock.last_t = float(t[e - 1])
        return e

    def _tick_pages(self, batch: _Batch, k: int, out: list[CanFrame],
                    measured: list[tuple[float, float] | None] | None) -> None:
        """The pages process ticks out at frame k of a run, appended to ``out``."""
        pages = self._pipeline.tick_in_run(float(batch.t[k - 1]), float(batch.t[k]))
        out += pages
        if measured is not None:
            measured += [None] * len(pages)

    def _merge(self, batch: _Batch, pd_a: int, pd_b: int, produced: list[CanFrame],
               pairs: list[tuple[float, float]] | None, ticks: list[int], out: list[CanFrame],
               measured: list[tuple[float, float] | None] | None) -> None:
        """The run's BRAKE_RATE frames (``produced``, of its PD frames pd_a to pd_b − 1, and
        their ``pairs``) into ``out`` with the pages ticked at the frames ``ticks`` in their
        places, the clock noting the last pair before each tick and at the end as the pairs'
        own publication would have."""
        note_pair = self._pipeline.clock.note_pair
        t_pd = batch.t_pd
        done = pd_a  # the PD frames (of the batch's) whose outputs are in out
        before = np.searchsorted(batch.pd_at, ticks).tolist() if ticks else []
        for k, j in zip(ticks, before):
            out += produced[done - pd_a:j - pd_a]
            if measured is not None and pairs is not None:  # (pairs: None without measured)
                measured += pairs[done - pd_a:j - pd_a]
            note_pair(float(t_pd[j - 1]))  # the run's first pair comes before its first tick
            self._tick_pages(batch, k, out, measured)
            done = j
        out += produced[done - pd_a:]
        if measured is not None and pairs is not None:
            measured += pairs[done - pd_a:]
        if done < pd_b:
            note_pair(float(t_pd[pd_b - 1]))

    def _publish_each(self, batch: _Batch, pd_a: int, pd_b: int, ticks: list[int],
                      out: list[CanFrame],
                      measured: list[tuple[float, float] | None] | None) -> int:
        """The run's PD frames pd_a to pd_b − 1 (of the batch's), each pair published as
        ``process`` publishes it (an estimator without a numpy form: Kalman, lag
        compensation), and the pages ticked at the frames ``ticks`` in their places; returns
        the PD frame after the last one published, earlier than pd_b when a pair was not
        noted fresh (see _steady): the pages of later ticks are then not sent."""
        pipeline = self._pipeline
        publish, clock, measured_of = pipeline.publish, pipeline.clock, pipeline.measured_of
        pairs = zip(batch.t_pd[pd_a:pd_b].tolist(), batch.p_i[pd_a:pd_b].tolist(),
                    batch.p_d[pd_a:pd_b].tolist(), repeat(None),
                    batch.p_i_t[pd_a:pd_b].tolist())
        pending = iter(ticks)
        tick = next(pending, batch.n)
        for k, (at, pair) in enumerate(zip(batch.pd_at[pd_a:pd_b].tolist(), pairs), pd_a + 1):
            while tick <= at:  # a page due at a PD frame goes before its estimate
                self._tick_pages(batch, tick, out, measured)
                tick = next(pending, batch.n)
            frame = publish(pair)
            out.append(frame)
            if measured is not None:
                measured.append(measured_of(frame))
            if clock.last_pair_t != pair[0]:
                return k
        while tick < batch.n:  # ticks after the run's last PD frame (all before its end)
            self._tick_pages(batch, tick, out, measured)
            tick = next(pending, batch.n)
        return pd_b


def steady_runs(pipeline: Pipeline) -> SteadyRuns | None:
    """The numpy path of ``pipeline``, or None where a step has no numpy form."""
    decoder = pipeline.decoder
    encode_many = pipeline.rate_encoder.encode_valid_many
    rates_many = getattr(pipeline.estimator, "rates_many", None)
    if Quantity.THETA_I in decoder.quantities:
        return None
    inputs = []
    for quantity in (Quantity.P_I, Quantity.P_D):
        sensor = decoder.decoder(quantity)
        if sensor.steady is None:
            return None
        inputs.append(_Input(sensor, sensor.steady))
    if inputs[0].ident == inputs[1].ident and inputs[0].ext == inputs[1].ext:
        return None
    return SteadyRuns(pipeline, inputs[0], inputs[1], rates_many, encode_many, pipeline.config.ambient.temperature_k)
