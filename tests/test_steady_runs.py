"""Pipeline.process_many (numpy through steady runs, rtrate.pipeline.runs) equals Pipeline.process.

A window of the paper scenario's simulated PI/PD frames, disturbed the ways a recording can
be (CRC errors, counter repeats and jumps, lost frames, gaps that make the inputs stale,
pauses of a few ms with the counters running on, timestamp jumps forward and back, frames out of order, values beyond the sensor range or
reserved, PI below its plausible minimum, wrong lengths, error, remote and FD frames, other
ids, p_d at full scale: DEGRADED), is cut into batches at random points. Through
process_many batch by batch and through process frame by frame it gives the same frames in
the same order (with replay's idle sink, which gets what silences owe, in its place among
them), each with the same pair (the CSV's p_i and p_d), the same counters and the same state
after (the frames that follow are the same).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import replace
from itertools import pairwise

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.matrix.e2e import e2e_crc
from rtrate.pipeline.pipeline import Measured, Pipeline
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import simulate
from rtrate.values import CanFrame

PI_ID, PD_ID, OTHER_ID = 0x0CFF5080, 0x0CFF5181, 0x18FEF100
DATA_ID = {PI_ID: 0xFF50, PD_ID: 0xFF51}
CONFIG = load_config(BUNDLED_CONFIG_PATH)
PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=150)


def _sensor_frames() -> list[CanFrame]:
    frames = simulate(load_scenario("paper", []), 1).frames
    return sorted((f for f in frames if f.arbitration_id in DATA_ID), key=lambda f: f.timestamp_s)


FRAMES = _sensor_frames()


def restamped(frame: CanFrame, raw: int | None = None, counter_step: int = 0,
              bad_crc: bool = False) -> CanFrame:
    """``frame`` with another raw value or counter, its CRC made right again (or wrong)."""
    if len(frame.data) != 8 or frame.arbitration_id not in DATA_ID:
        return frame
    data = bytearray(frame.data)
    if raw is not None:
        struct.pack_into("<H", data, 0, raw)
    data[6] = (data[6] + counter_step) & 0x0F
    data[7] = e2e_crc(DATA_ID[frame.arbitration_id], bytes(data)) ^ (0x5A if bad_crc else 0)
    return frame._replace(data=bytes(data))


def disturb(frames: list[CanFrame], where: int, kind: str) -> list[CanFrame]:
    """``frames`` with one disturbance at ``where`` (frames after a time shift shift too)."""
    out = list(frames)
    k = where % len(out)
    f = out[k]
    if kind == "crc":
        out[k] = restamped(f, bad_crc=True)
    elif kind == "repeat":
        out[k] = restamped(f, counter_step=-1)
    elif kind == "jump":
        out[k:] = [restamped(g, counter_step=7) if g.arbitration_id == f.arbitration_id else g
                   for g in out[k:]]
    elif kind == "lose":
        del out[k]
    elif kind == "pi_gap":  # 6 PI frames gone, the later ones numbered on: PD frames unpaired
        gone = [i for i in range(k, len(out)) if out[i].arbitration_id == PI_ID][:6]
        for i in reversed(gone):
            del out[i]
        if gone:
            out[gone[0]:] = [restamped(g, counter_step=-len(gone))
                             if g.arbitration_id == PI_ID else g for g in out[gone[0]:]]
    elif kind == "stale":  # 20 frames gone: the inputs go stale, keep-alives and a reset
        del out[k:k + 20]
    elif kind in SHIFTS:  # a pause (the inputs go stale, counters run on), a silence, steps back
        shift = SHIFTS[kind]
        out[k:] = [g._replace(timestamp_s=round(g.timestamp_s + shift, 6)) for g in out[k:]]
    elif kind == "swap" and k + 1 < len(out):
        out[k], out[k + 1] = out[k + 1], out[k]
    elif kind == "reserved":
        out[k] = restamped(f, raw=0xFE00)
    elif kind == "beyond":
        out[k] = restamped(f, raw=0xFAFF)
    elif kind == "low_pi" and f.arbitration_id == PI_ID:
        out[k] = restamped(f, raw=100)  # 2 kPa: below min_p_i_pa
    elif kind == "full_scale" and f.arbitration_id == PD_ID:
        out[k] = restamped(f, raw=32000 + 5000)  # +5 kPa: at full scale, DEGRADED
    elif kind == "short":
        out[k] = f._replace(data=f.data[:7])
    elif kind == "error":
        out.insert(k, CanFrame(f.timestamp_s, 0x20000004, bytes(8), True, f.channel, True))
    elif kind == "remote":
        out[k] = f._replace(is_remote_frame=True)
    elif kind == "fd":
        out[k] = f._replace(is_fd=True)
    elif kind == "other":
        out.insert(k, CanFrame(f.timestamp_s, OTHER_ID, bytes(8), True, f.channel))
    elif kind == "standard":
        out[k] = f._replace(arbitration_id=f.arbitration_id & 0x7FF, is_extended_id=False)
    return out


SHIFTS = {"pause": 0.0045, "long_pause": 0.012, "gap": 3.0, "back": -5.0, "skew": -0.0015}
KINDS = ("crc", "repeat", "jump", "lose", "pi_gap", "stale", "swap", "reserved", "beyond", "low_pi",
         "full_scale", "short", "error", "remote", "fd", "other", "standard", *SHIFTS)


def run(config: Config, frames: list[CanFrame], cuts: list[int], many: bool,
        prepare: Callable[[Pipeline], None] | None = None,
        ) -> tuple[list[tuple[CanFrame, Measured | None]], Pipeline]:
    """Everything the pipeline sends (the idle sink's frames in their place), each with the
    pair it was published for (the CSV's p_i and p_d), and the pipeline (``prepare``d)."""
    pipeline = Pipeline(config)
    if prepare is not None:
        prepare(pipeline)
    sent: list[tuple[CanFrame, Measured | None]] = []

    def sink(frames: list[CanFrame], measured: list[Measured | None] | None) -> None:
        sent.extend(zip(frames, measured or [None] * len(frames)))

    pipeline.idle_sink = sink
    bounds = [0, *sorted({c % (len(frames) + 1) for c in cuts}), len(frames)]
    for a, b in pairwise(bounds):
        if many:
            measured: list[Measured | None] = []
            out = pipeline.process_many(frames[a:b], measured)
            assert len(measured) == len(out)
            sent += zip(out, measured)
        else:
            for frame in frames[a:b]:
                sent += [(f, pipeline.measured_of(f)) for f in pipeline.process(frame)]
    return sent, pipeline


def assert_same(config: Config, frames: list[CanFrame], cuts: list[int],
                prepare: Callable[[Pipeline], None] | None = None) -> None:
    one, p_one = run(config, frames, cuts, many=False, prepare=prepare)
    many, p_many = run(config, frames, cuts, many=True, prepare=prepare)
    assert many == one
    assert p_many.counters == p_one.counters
    assert p_many.outputs_by_status == p_one.outputs_by_status
    assert p_many.last_status == p_one.last_status
    assert p_many.last_estimate == p_one.last_estimate
    assert p_many.last_measurement == p_one.last_measurement
    assert p_many.last_data_frame == p_one.last_data_frame
    assert p_many.next_due_s() == p_one.next_due_s()
    assert (p_many.clock.last_t, p_many.clock.quiet_until) == (p_one.clock.last_t,
                                                               p_one.clock.quiet_until)
    # the state after: the frames that follow (0.3 s later, and after a second's silence) agree
    tail = FRAMES[:300]
    for shift in (0.3, 1.5):
        t0 = frames[-1].timestamp_s + shift - tail[0].timestamp_s
        later = [f._replace(timestamp_s=round(f.timestamp_s + t0, 6)) for f in tail]
        assert [x for f in later for x in p_many.process(f)] == [
            x for f in later for x in p_one.process(f)]


# estimators without a numpy form: their steady runs publish pair by pair
KALMAN = replace(CONFIG, estimator=replace(CONFIG.estimator, kind="kalman"))
LAG_COMPENSATED = replace(CONFIG, estimator=replace(CONFIG.estimator, rate_output="dpb_dt"))


@pytest.mark.parametrize("config", [CONFIG, KALMAN, LAG_COMPENSATED],
                         ids=["isothermal", "kalman", "lag-compensated"])
@PROPERTY
@given(start=st.integers(0, len(FRAMES) - 1), length=st.integers(1, 1500),
       disturbances=st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(KINDS)),
                             max_size=6),
       cuts=st.lists(st.integers(0, 10**6), max_size=4))
def test_process_many_equals_process(config: Config, start: int, length: int,
                                     disturbances: list[tuple[int, str]], cuts: list[int]) -> None:
    frames = FRAMES[start:start + length] or FRAMES[:length]
    for where, kind in disturbances:
        frames = disturb(frames, where, kind) or frames
    assert_same(config, frames, cuts)


def test_whole_recording_in_large_batches() -> None:
    """The recording through batches of a log reader's size: equal, and mostly in steady runs."""
    assert_same(CONFIG, FRAMES, list(range(1500, len(FRAMES), 1500)))
    pipeline = Pipeline(CONFIG)
    one_by_one = 0
    process = pipeline.process

    def counted(frame: CanFrame) -> list[CanFrame]:
        nonlocal one_by_one
        one_by_one += 1
        return process(frame)

    pipeline.process = counted  # type: ignore[method-assign]
    for a in range(0, len(FRAMES), 1500):
        pipeline.process_many(FRAMES[a:a + 1500])
    # the frames that end a run (a DIAG page 0 due every 100 ms, pages 1-4 ticked within
    # runs; the start) and the short runs: 34 of 4,000
    assert one_by_one < 0.02 * len(FRAMES)


@pytest.mark.parametrize("config", [KALMAN, LAG_COMPENSATED], ids=["kalman", "lag-compensated"])
def test_estimators_without_a_numpy_form_publish_pair_by_pair(config: Config) -> None:
    pipeline = Pipeline(config)
    assert pipeline._steady is not None and pipeline._steady.rates_many is None
    assert_same(config, FRAMES[:3000], [1000, 2000])
    assert_same(config, FRAMES, list(range(1500, len(FRAMES), 1500)))


@pytest.mark.parametrize("config", [KALMAN, LAG_COMPENSATED], ids=["kalman", "lag-compensated"])
@pytest.mark.parametrize("span_s", [0.0005, 0.003, 0.03])
def test_estimates_that_cannot_be_encoded_end_a_run(config: Config, span_s: float) -> None:
    """Rates that are not finite for a while (one pair, a few, long enough for keep-alives):
    INVALID_INPUT frames, the inputs not fresh, and the clock's keep-alives where process
    sends them; a run published pair by pair must end after such a pair."""
    t0 = FRAMES[600].timestamp_s

    def poison(pipeline: Pipeline) -> None:
        update = pipeline._update_values

        def values(*pair: object) -> tuple[object, ...]:
            estimate = update(*pair)  # type: ignore[arg-type]
            if t0 <= estimate[0] < t0 + span_s:
                return (estimate[0], float("nan"), *estimate[2:])
            return tuple(estimate)

        pipeline._update_values = values  # type: ignore[assignment,method-assign]

    frames = FRAMES[:1500]
    assert_same(config, frames, [300, 1200], prepare=poison)
    one, _ = run(config, frames, [], many=False, prepare=poison)
    statuses = {f.data[4] & 0x0F for f, _ in one if f.arbitration_id == 0x0CFF6090}
    assert 2 in statuses  # INVALID_INPUT was sent


def test_a_run_after_a_step_back_within_the_skew() -> None:
    """Frames 20 µs apart, then a step back of 1.5 ms (no restart: within max_skew_s): the run
    that follows lies wholly before the latest timestamp, which must stay the clock's."""
    t0 = FRAMES[0].timestamp_s
    dense = [f._replace(timestamp_s=round(t0 + 20e-6 * i, 6)) for i, f in enumerate(FRAMES[:400])]
    frames = disturb(dense, 200, "skew")[:260]
    assert frames[-1].timestamp_s < frames[199].timestamp_s
    assert_same(CONFIG, frames, [])
