"""The pure pipeline: estimates, statuses, staleness and keep-alive timing, DIAG, resets."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cantools
import pytest

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.synth import DBC, T0, encoders, stream

DB = cantools.database.load_file(DBC)
RATE = DB.get_message_by_name("BRAKE_RATE")
DIAG = DB.get_message_by_name("RTRATE_DIAG")
RATE_ID = RATE.frame_id & 0x1FFFFFFF
DIAG_ID = DIAG.frame_id & 0x1FFFFFFF
CONFIG = load_config(BUNDLED_CONFIG_PATH)
K = CONFIG.rate_coefficient_per_pa_s()


PI_ID = DB.get_message_by_name("PI_SENSOR").frame_id & 0x1FFFFFFF
PD_ID = DB.get_message_by_name("PD_SENSOR").frame_id & 0x1FFFFFFF


def split_at(frames: list[CanFrame], t_s: float) -> tuple[list[CanFrame], list[CanFrame]]:
    """``frames`` stamped before T0 + ``t_s``, and the rest (a reload between the two)."""
    k = next((i for i, f in enumerate(frames) if f.timestamp_s >= T0 + t_s), len(frames))
    return frames[:k], frames[k:]


def bunched_after(frames: list[CanFrame], t_s: float) -> tuple[list[CanFrame], int]:
    """``frames`` with the first PD frame stamped after ``t_s`` stamped instead 20 µs before
    the next PD frame (a sender or driver catching up), and that frame's index among the
    PD frames."""
    pd = [i for i, f in enumerate(frames) if f.arbitration_id == PD_ID]
    n, k = next((n, i) for n, i in enumerate(pd) if frames[i].timestamp_s > t_s)
    k_next = pd[n + 1]
    late = frames[k]._replace(timestamp_s=frames[k_next].timestamp_s - 20e-6)
    return frames[:k] + frames[k + 1:k_next] + [late] + frames[k_next:], n


def run(frames: list[CanFrame], config=CONFIG) -> tuple[Pipeline, list[CanFrame]]:  # type: ignore[no-untyped-def]
    pipeline = Pipeline(config)
    out: list[CanFrame] = []
    for frame in frames:
        out.extend(pipeline.process(frame))
    return pipeline, out


def rate_frames(out: list[CanFrame]) -> list[tuple[float, dict]]:  # type: ignore[type-arg]
    return [(f.timestamp_s, RATE.decode(f.data, decode_choices=False)) for f in out if f.arbitration_id == RATE_ID]


def test_steady_fill_gives_the_isothermal_rate_on_every_pd_sample() -> None:
    frames = stream(0.05, lambda t: 200.0, lambda t: 1.0)
    pipeline, out = run(frames)
    rates = rate_frames(out)
    pd_times = [f.timestamp_s for f in frames if f.arbitration_id == 0x0CFF5181]
    valid = [(t, v) for t, v in rates if v["RATE_Status"] == RateStatus.VALID]
    # one estimate per PD sample, stamped with that PD frame's timestamp
    assert [t for t, _ in valid] == pd_times
    expected_kpa_s = K * 200e3 * 1e3 / 1e3  # K p_i p_d in Pa/s → kPa/s
    for _, v in valid:
        assert v["RATE_DpDt"] == pytest.approx(expected_kpa_s, abs=0.5)
        assert v["RATE_Pressure"] == pytest.approx(201.0, abs=0.01)
        assert v["RATE_Temperature"] == 20  # ambient 293 K
    # the only other BRAKE_RATE frame is the INITIALISING one at start
    assert [v["RATE_Status"] for _, v in rates if v["RATE_Status"] != 0] == [RateStatus.INITIALISING]
    assert pipeline.counters.accepted == len(frames)


def test_counters_and_crcs_of_the_output_are_consecutive_and_valid() -> None:
    from rtrate.matrix.e2e import e2e_crc

    _, out = run(stream(0.03, lambda t: 150.0, lambda t: 0.5))
    counters = [f.data[6] & 0x0F for f in out if f.arbitration_id == RATE_ID]
    assert counters == [i % 16 for i in range(len(counters))]
    assert all(e2e_crc(0xFF60, f.data) == f.data[7] for f in out if f.arbitration_id == RATE_ID)


def test_outage_gives_invalid_input_keepalives_then_recovers() -> None:
    # both sensors silent from 20 ms to 60 ms
    frames = stream(0.1, lambda t: 200.0, lambda t: 1.0, skip=lambda t: 0.020 <= t < 0.060)
    pipeline, out = run(frames)
    rates = rate_frames(out)
    invalid = [round(t - T0, 4) for t, v in rates if v["RATE_Status"] == RateStatus.INVALID_INPUT]
    last_pd_before = 0.0194
    # first keep-alive stale_timeout after the last valid pair, then every 10 ms
    assert invalid == [round(last_pd_before + 0.005 + 0.010 * k, 4) for k in range(4)]
    for t, v in rates:
        if v["RATE_Status"] == RateStatus.INVALID_INPUT:
            raw = RATE.decode(next(f.data for f in out if f.timestamp_s == t and f.arbitration_id == RATE_ID),
                              decode_choices=False, scaling=False)
            assert raw["RATE_DpDt"] == 0xFE00 and raw["RATE_Pressure"] == 0xFE00
    # valid output returns with the first pair after the outage; counters were resynchronised
    after = [v for t, v in rates if t > T0 + 0.060]
    assert after and all(v["RATE_Status"] == RateStatus.VALID for v in after)
    assert pipeline.counters.resets == 1


def test_pd_without_fresh_pi_is_never_published_as_valid() -> None:
    # PI stops at 30 ms; PD goes on
    pi_enc, pd_enc, _ = encoders()
    frames = []
    for k in range(60):
        t = T0 + k * 1e-3
        if k < 30:
            frames.append(pi_enc.frame(t, 200.0))
        frames.append(pd_enc.frame(t + 0.0004, 1.0))
    pipeline, out = run(frames)
    rates = rate_frames(out)
    last_valid = max(t for t, v in rates if v["RATE_Status"] == RateStatus.VALID)
    # PI at 29 ms pairs PD samples up to 31 ms (skew ≤ 2 ms): the last is at 30.4 ms
    assert last_valid == pytest.approx(T0 + 0.0304, abs=1e-6)
    later = [v["RATE_Status"] for t, v in rates if t > last_valid]
    assert later and set(later) == {RateStatus.INVALID_INPUT}
    assert pipeline.counters.unpaired > 0


def test_initialising_keepalive_before_the_first_pair() -> None:
    pd_enc = encoders()[1]
    frames = [pd_enc.frame(T0 + k * 1e-3, 1.0) for k in range(25)]
    _, out = run(frames)
    statuses = [(round(t - T0, 4), v["RATE_Status"]) for t, v in rate_frames(out)]
    assert statuses == [(0.0, 3), (0.01, 3), (0.02, 3)]
    raw = RATE.decode(out[0].data, decode_choices=False, scaling=False)
    assert raw["RATE_DpDt"] == 0xFFFF and raw["RATE_Pressure"] == 0xFFFF


def test_diag_pages_every_20_ms_each_every_100_ms_decode_with_cantools() -> None:
    frames = stream(0.21, lambda t: 200.0, lambda t: 1.0)
    _, out = run(frames)
    diag = [f for f in out if f.arbitration_id == DIAG_ID]
    assert [round(f.timestamp_s - T0, 4) for f in diag] == [round(0.02 * n, 4) for n in range(1, 11)]
    pages = [DIAG.decode(f.data, decode_choices=False) for f in diag]
    assert [p["DIAG_Page"] for p in pages] == [0, 1, 2, 3, 4] * 2
    assert pages[0]["DIAG_Estimator"] == 0
    assert pages[0]["DIAG_TimeConstant"] == pytest.approx(1e3 / (K * 200e3), abs=0.002)
    # a cycle's pages report the snapshot of its page 0: frames accepted before t = 0.12 s,
    # 120 PI + 120 PD (the one at 0.12 s itself comes after)
    assert pages[6]["DIAG_RxSensorFrames"] == 240
    assert pages[6]["DIAG_RxRejected"] == 0
    assert (pages[9]["DIAG_RxOverflow"], pages[9]["DIAG_RxShed"], pages[9]["DIAG_TxLate"]) == (0, 0, 0)


def test_crc_errors_and_reserved_values_are_rejected_not_published() -> None:
    pi_enc, pd_enc, _ = encoders()
    frames = [pi_enc.frame(T0, 200.0), pd_enc.frame(T0 + 0.0004, 1.0, corrupt_crc=True),
              pd_enc.raw_frame(T0 + 0.0005, 0xFE00), pd_enc.raw_frame(T0 + 0.0006, 0xFFFF)]
    pipeline, out = run(frames)
    assert [v["RATE_Status"] for _, v in rate_frames(out)] == [RateStatus.INITIALISING]
    counts = {v.value: n for v, n in pipeline.decoder.counts.items() if n}
    assert counts == {"valid": 1, "crc_error": 1, "error_indicator": 1, "not_available": 1}


def test_saturated_rate_is_degraded_and_laminar_limit_is_degraded() -> None:
    # p_d = 30 kPa at p_i = 200 kPa: K p_i p_d ≈ 45 MPa/s, beyond RATE_DpDt's range (with a
    # differential sensor of ±32 kPa: the bundled ±5 kPa one rejects 30 kPa, test below)
    wide = replace(CONFIG, device=replace(CONFIG.device, pd_full_scale_pa=32000.0))
    _, out = run(stream(0.01, lambda t: 200.0, lambda t: 30.0), wide)
    statuses = {v["RATE_Status"] for _, v in rate_frames(out)} - {RateStatus.INITIALISING}
    assert statuses == {RateStatus.DEGRADED}
    # p_d = 2 kPa at 200 kPa: 3000 kPa/s, Re above 2000 but encodable
    _, out = run(stream(0.01, lambda t: 200.0, lambda t: 2.0))
    values = [v for _, v in rate_frames(out) if v["RATE_Status"] != RateStatus.INITIALISING]
    assert {v["RATE_Status"] for v in values} == {RateStatus.DEGRADED}
    assert values[0]["RATE_DpDt"] == pytest.approx(K * 200e3 * 2e3 / 1e3, abs=1)


def test_time_going_backwards_restarts_cleanly() -> None:
    first = stream(0.02, lambda t: 200.0, lambda t: 1.0)
    second = [CanFrame(f.timestamp_s - 10.0, f.arbitration_id, f.data, True, "can0") for f in first]
    pipeline, out = run(first + second)
    rates = rate_frames(out)
    # after the jump: INITIALISING keep-alive at the new start, then VALID again
    jumped = [v["RATE_Status"] for t, v in rates if t < T0]
    assert jumped[0] == RateStatus.INITIALISING and RateStatus.VALID in jumped
    assert pipeline.counters.resets == 1


def test_stop_frame_is_not_available() -> None:
    pipeline, _ = run(stream(0.005, lambda t: 200.0, lambda t: 1.0))
    frame = pipeline.stop_frame(T0 + 1.0)
    decoded = RATE.decode(frame.data, decode_choices=False, scaling=False)
    assert decoded["RATE_Status"] == RateStatus.NOT_AVAILABLE and decoded["RATE_DpDt"] == 0xFFFF


def test_bad_mapping_in_config_is_a_config_error(tmp_path: Path) -> None:
    from rtrate.config.model import parse_config
    from rtrate.errors import ConfigError

    config = parse_config(f"can: {{dbc: {DBC}, inputs: {{p_d: {{signal: PD_Presure}}}}}}")
    with pytest.raises(ConfigError) as info:
        Pipeline(config)
    assert info.value.key_path == "can.inputs.p_d" and "PD_Presure" in str(info.value)


def test_a_frame_without_a_finite_timestamp_is_dropped_and_counted() -> None:
    """No time to act on: nothing due, nothing decoded (the clock would otherwise loop or raise)."""
    frames = stream(0.02, lambda t: 200.0, lambda t: 1.0)
    bad = [f._replace(timestamp_s=t) for f, t in zip(frames[:3], (math.nan, math.inf, -math.inf))]
    pipeline, out = run(bad[:1] + frames[:10] + bad[1:] + frames[10:])
    _, clean = run(frames)
    assert out == clean
    assert pipeline.counters.bad_timestamps == 3


def test_a_pipeline_that_carries_on_goes_on_with_the_totals_inputs_and_unreported_sticky_bits() -> None:
    # the daemon's reload, between two frames of one stream (the new pipeline is not
    # started: its clock goes on): the new pipeline's totals start from the old one's; a TX
    # drop and a bus reopen that the old one's DIAG had not reported yet are in the next
    # page 0; the PI sample held before the reload pairs the first PD sample after it, and
    # a PI frame lost right across it is counted lost
    from rtrate.values import HEALTH_BUS_REOPENED, HEALTH_TX_DROPS

    frames = stream(0.15, lambda t: 200.0, lambda t: 1.0)
    first, second = split_at(frames, 0.0495)  # to PI 49 ms and PD 49.4 ms
    assert second[0].arbitration_id == PI_ID and second[1].arbitration_id == PD_ID
    old, _ = run(first)
    old.note_tx_dropped(2)
    old.note_bus_reopen()
    old.note_shed(7)
    old.note_tx_late(3)
    old.note_kernel_drops(4)
    before, statuses = old.counters, old.outputs_by_status
    new = Pipeline(CONFIG)
    new.carry_on(old)
    assert new.counters == before and new.outputs_by_status == statuses
    # the PI frame of 50 ms is lost: the PD sample of 50.4 ms pairs with the one of 49 ms,
    # held from before the reload, and the PI frame of 51 ms shows the counter gap
    out: list[CanFrame] = []
    for frame in second[1:]:
        out += new.process(frame)
    after = new.counters
    assert after.accepted == len(frames) - 1 and after.rejected == 0
    assert after.lost_frames == 1 and after.unpaired == 0
    assert after.tx_dropped == 2 and after.rx_shed == 7 and after.tx_late == 3
    # RTRATE_DIAG's figures are the totals' (the snapshot writes them out for speed)
    snap = new._diag_snapshot(False, False)
    assert (snap.rx_sensor_frames, snap.rx_rejected, snap.lost_frames, snap.bus_errors,
            snap.tx_dropped, snap.bus_reopens, snap.rx_overflow, snap.rx_shed, snap.tx_late) == (
        after.accepted, after.rejected, after.lost_frames, after.bus_errors, after.tx_dropped,
        after.bus_reopens, after.rx_overflow, after.rx_shed, after.tx_late)
    # the old cycle's pages 2 to 4 at 60, 80, 100 ms (its page-0 snapshot), then a new cycle
    diag = [(round(f.timestamp_s - T0, 4), DIAG.decode(f.data, decode_choices=False))
            for f in out if f.arbitration_id == DIAG_ID]
    assert [(t, p["DIAG_Page"]) for t, p in diag] == [(0.06, 2), (0.08, 3), (0.1, 4), (0.12, 0),
                                                       (0.14, 1)]
    bits = HEALTH_TX_DROPS | HEALTH_BUS_REOPENED
    assert diag[3][1]["DIAG_Health"] & bits == bits
    assert diag[4][1]["DIAG_RxSensorFrames"] > before.accepted
    assert diag[4][1]["DIAG_LostFrames"] == 1


def test_a_pipeline_that_carries_on_checks_an_input_that_decodes_otherwise_afresh() -> None:
    # PI's sensor range changed at the reload: its next frame is accepted whatever its
    # counter (no frame counted lost across the gap), and the PI sample held before the
    # reload pairs nothing after it; PD, unchanged, goes on
    frames = stream(0.1, lambda t: 200.0, lambda t: 1.0)
    first, second = split_at(frames, 0.0495)
    old, _ = run(first)
    wider = replace(CONFIG, device=replace(CONFIG.device, pi_max_pa=CONFIG.device.pi_max_pa * 1.1))
    new = Pipeline(wider)
    new.carry_on(old)
    for frame in second[1:6]:  # (the PI frame of 50 ms lost) PD 50.4, PI 51, PD 51.4, ...
        new.process(frame)
    after = new.counters
    assert after.unpaired == 1 and after.lost_frames == 0 and after.rejected == 0


def test_a_reload_that_restarts_the_output_clock_starts_the_inputs_afresh() -> None:
    # a reload with another timing section during an input outage (100 to 108.5 ms, longer
    # than the stale timeout): the new clock never saw the inputs go stale, so their state
    # does not go on either; after the outage the counters are checked afresh, as by one
    # pipeline that reset them when the inputs went stale
    frames = stream(0.15, lambda t: 200.0, lambda t: 1.0, skip=lambda t: 0.1 <= t < 0.1085)
    one, _ = run(frames)
    first, second = split_at(frames, 0.1)
    old, _ = run(first)
    other = replace(CONFIG, timing=replace(CONFIG.timing,
                                           temperature_stale_s=2.0 * CONFIG.timing.temperature_stale_s))
    new = Pipeline(other)
    new.carry_on(old)
    new.start(T0 + 0.1)  # (what the daemon does when the clock did not go on)
    for frame in second:
        new.process(frame)
    assert (new.counters.rejected, new.counters.lost_frames) == (
        one.counters.rejected, one.counters.lost_frames) == (0, 0)


@pytest.mark.parametrize("kind", ["isothermal", "kalman"])
def test_a_pipeline_that_carries_on_with_the_same_config_sends_what_one_pipeline_would(kind: str) -> None:
    # a reload between two frames, the config unchanged: the bus carries what it would have
    # without the reload, byte for byte (keep-alives, DIAG pages and their totals, estimates),
    # also across an input outage (a RESET and INVALID_INPUT keep-alives) after the reload
    config = replace(CONFIG, estimator=replace(CONFIG.estimator, kind=kind))
    frames = stream(0.3, lambda t: 200.0 + 300.0 * t, lambda t: 1.0 + 2.0 * t,
                    skip=lambda t: 0.03 < t < 0.033 or 0.2 < t < 0.24)
    _, whole = run(frames, config)
    for cut_s in (0.05, 0.125, 0.2):  # (the last in the outage: DIAG page 0 at 0.22 s)
        first, second = split_at(frames, cut_s)
        old, out = run(first, config)
        new = Pipeline(config)
        assert new.carry_on(old)
        for frame in second:
            out += new.process(frame)
        assert out == whole, cut_s


@pytest.mark.parametrize("kind", ["isothermal", "kalman"])
def test_a_reload_that_changes_only_the_daemons_shedding_age_goes_on_as_one_pipeline(kind: str) -> None:
    # shed_after_s is read by the daemon's loop alone: the estimator and the output clock
    # go on, and the bus carries what one pipeline would have sent
    config = replace(CONFIG, estimator=replace(CONFIG.estimator, kind=kind))
    frames = stream(0.1, lambda t: 200.0 + 300.0 * t, lambda t: 1.0 + 2.0 * t)
    _, whole = run(frames, config)
    first, second = split_at(frames, 0.05)
    old, out = run(first, config)
    new = Pipeline(replace(config, timing=replace(config.timing, shed_after_s=0.5)))
    assert new.carry_on(old) and new.clock.started and new.estimator is old.estimator
    for frame in second:
        out += new.process(frame)
    assert out == whole


def test_a_reload_to_another_estimator_does_not_report_the_old_ones_figures() -> None:
    # kalman -> isothermal, the timing unchanged (the output clock goes on): until the new
    # estimator's first estimate, a new DIAG snapshot reports none, not the Kalman filter's
    # h_i·S_i (the running cycle's pages still report the snapshot its page 0 took)
    kalman = replace(CONFIG, estimator=replace(CONFIG.estimator, kind="kalman"))
    old, _ = run(stream(0.05, lambda t: 200.0, lambda t: 1.0), kalman)
    assert old.last_estimate is not None and old.last_estimate.heat_transfer_w_k > 0.0
    new = Pipeline(CONFIG)
    assert not new.carry_on(old) and new.clock.started
    snap = new._diag_snapshot(False, True)
    assert new.last_estimate is None and snap.heat_transfer_w_k == 0.0 and snap.estimator_kind == 0


def test_a_reload_keeps_the_output_clock_and_status_only_on_the_same_bus_and_min_p_i() -> None:
    # the same config on another channel: the clock starts anew (the caller starts it);
    # the same one with a higher min_p_i_pa: the clock and the last status go on, but the PI
    # sample held under the old threshold pairs nothing
    frames = stream(0.06, lambda t: 200.0, lambda t: 1.0)
    first, second = split_at(frames, 0.0495)
    old, _ = run(first)
    moved = Pipeline(replace(CONFIG, can=replace(CONFIG.can, channel="can9")))
    assert moved.carry_on(old) and not moved.clock.started
    iso = CONFIG.estimator.isothermal
    stricter = replace(CONFIG, estimator=replace(CONFIG.estimator,
                                                 isothermal=replace(iso, min_p_i_pa=iso.min_p_i_pa + 1.0)))
    new = Pipeline(stricter)
    new.carry_on(old)
    assert new.clock.started and new.last_status is old.last_status is RateStatus.VALID
    new.process(next(f for f in second if f.arbitration_id == PD_ID))
    assert new.counters.unpaired == 1


@pytest.mark.parametrize("kind", ["isothermal", "kalman"])
def test_a_pd_frame_stamped_right_after_the_one_before_gives_no_rate_spike(kind: str) -> None:
    # a sender that stalled and caught up: the PD frame sampled at 30.4 ms is stamped 20 µs
    # before the next one (31.4 ms), its counter in sequence. dp_b/dt's difference quotient
    # over 20 µs would multiply Δp_d by 50 (seen in the demo: 12,707 kPa/s published VALID
    # where 260 were true); it is taken over half the matrix's 1 ms period at least
    rate_output = {"estimator": replace(CONFIG.estimator, kind=kind, rate_output="dpb_dt")}
    config = replace(CONFIG, **rate_output)
    frames = stream(0.06, lambda t: 200.0 + 100.0 * t, lambda t: 1.0 + 50.0 * t)
    bunched, n = bunched_after(frames, T0 + 0.030)
    _, out = run(bunched, config)
    rates = {round((t - T0) * 1e6): v["RATE_DpDt"] for t, v in rate_frames(out)
             if v["RATE_Status"] in (RateStatus.VALID, RateStatus.DEGRADED)}
    late, following = [f for f in bunched if f.arbitration_id == PD_ID][n:n + 2]
    t_late, t_next = (round((f.timestamp_s - T0) * 1e6) for f in (late, following))
    assert t_next - t_late == 20
    # from one PD sample to the next the rate moves by some 200-500 kPa/s here (dp_d/dt is
    # 50 kPa/s); the quotient over 20 µs would add some 2,500
    assert abs(rates[t_next] - rates[t_late]) < 1000.0, (rates[t_late], rates[t_next])


@pytest.fixture(scope="module")
def paper_frames() -> list[CanFrame]:
    from rtrate.sim.scenarios import load_scenario
    from rtrate.sim.simulation import simulate

    return list(simulate(load_scenario("paper"), seed=1).frames)


@pytest.mark.parametrize("kind", ["isothermal", "kalman"])
def test_a_bunched_pd_stamp_in_a_simulated_drive_moves_the_published_rate_by_a_count_or_two(
        kind: str, paper_frames: list[CanFrame]) -> None:
    # the same catch-up as above on the simulator's physics (filling at 0.35 s, holding at
    # 0.6 s, releasing at 1.2 s): with the quotient's floor (without it the isothermal
    # rate moves 335 kPa/s at 0.35 s), and the Kalman filter's own steps over the stamps'
    # 20 µs and 1.98 ms instead of 1 ms each, dp_b/dt stays within a few counts of
    # RATE_DpDt (1 kPa/s) of what the evenly stamped drive gives, for 300 samples. (In the
    # first 5 ms after a valve switching, where the rate itself swings by thousands of kPa/s
    # from one sample to the next, such a stamp moves it by as much: 2,785 kPa/s at 53 ms.)
    config = replace(CONFIG, estimator=replace(CONFIG.estimator, kind=kind, rate_output="dpb_dt"))
    frames = paper_frames
    t0 = frames[0].timestamp_s

    def rates(log: list[CanFrame]) -> list[float]:
        _, out = run(log, config)
        return [v["RATE_DpDt"] for _, v in rate_frames(out)]

    even = rates(frames)
    for at_s in (0.35, 0.6, 1.2):
        log, n = bunched_after(frames, t0 + at_s)
        bunched = rates(log)
        assert len(bunched) == len(even)
        # (n: the bunched frame's index among the PD frames; one BRAKE_RATE frame per PD
        # sample on this drive)
        moved = max(abs(b - e) for b, e in zip(bunched[n:n + 300], even[n:n + 300]))
        assert moved <= 5.0, (at_s, moved)
