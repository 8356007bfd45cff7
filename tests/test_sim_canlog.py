"""Frames of the simulator: DBC encoding, E2E, saturation, losses, background traffic."""

from __future__ import annotations

from pathlib import Path

import cantools
import numpy as np
import pytest

from rtrate.matrix.e2e import AliveCounterChecker, CounterVerdict, e2e_crc
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.sensors import first_order_lag, sampling_times_s
from rtrate.sim.simulation import SimResult, simulate

DBC = Path(__file__).resolve().parents[1] / "dbc" / "rtrate.dbc"
SENSORS = {0x0CFF5080: ("PI_SENSOR", 0xFF50), 0x0CFF5181: ("PD_SENSOR", 0xFF51),
           0x18FF5282: ("TI_SENSOR", 0xFF52)}


@pytest.fixture(scope="module")
def db() -> cantools.database.Database:
    return cantools.database.load_file(str(DBC))


@pytest.fixture(scope="module")
def short_paper() -> SimResult:
    return simulate(load_scenario("paper", ["duration_s=0.5"]), seed=11)


@pytest.fixture(scope="module")
def lossy() -> SimResult:
    return simulate(load_scenario("lost_frames", ["duration_s=1.2"]), seed=2)


def _sensor_frames(result: SimResult, frame_id: int) -> list:  # type: ignore[type-arg]
    return [f for f in result.frames if f.arbitration_id == frame_id]


def test_frames_decode_with_cantools_and_pass_e2e(short_paper: SimResult, db) -> None:  # type: ignore[no-untyped-def]
    for frame_id, (name, data_id) in SENSORS.items():
        frames = _sensor_frames(short_paper, frame_id)
        assert frames, name
        checker = AliveCounterChecker()
        prefix = name.split("_")[0]
        for frame in frames:
            assert frame.is_extended_id and len(frame.data) == 8
            assert e2e_crc(data_id, frame.data[:7]) == frame.data[7]
            decoded = db.decode_message(frame.arbitration_id | 0x80000000, frame.data)
            assert decoded[f"{prefix}_CRC"] == frame.data[7]
            assert checker.check(int(decoded[f"{prefix}_Counter"])) is CounterVerdict.VALID
        assert checker.lost_frames == 0


def test_values_match_the_sensor_streams(short_paper: SimResult, db) -> None:  # type: ignore[no-untyped-def]
    pi = [db.decode_message(0x8CFF5080, f.data)["PI_Pressure"] * 1e3
          for f in _sensor_frames(short_paper, 0x0CFF5080)]
    pd = [db.decode_message(0x8CFF5181, f.data)["PD_Pressure"] * 1e3
          for f in _sensor_frames(short_paper, 0x0CFF5181)]
    ti = [db.decode_message(0x98FF5282, f.data)["TI_Temperature"] + 273.15
          for f in _sensor_frames(short_paper, 0x18FF5282)]
    streams = short_paper.streams
    assert np.max(np.abs(np.array(pi) - streams["pi"].value)) <= 10.0 + 1e-6  # 20 Pa/bit
    assert np.max(np.abs(np.array(pd) - streams["pd"].value)) <= 0.5 + 1e-6  # 1 Pa/bit
    assert np.max(np.abs(np.array(ti) - streams["ti"].value)) <= 0.015625 + 1e-6
    # noise is what the defaults say: PI 30 Pa, PD 2 Pa, both around the truth
    assert np.std(streams["pd"].value - streams["pd"].true_value) == pytest.approx(2.0, rel=0.2)
    assert np.std(streams["pi"].value - streams["pi"].true_value) == pytest.approx(30.0, rel=0.15)


def test_timing_phase_latency_jitter(short_paper: SimResult) -> None:
    pi, pd = short_paper.streams["pi"], short_paper.streams["pd"]
    assert pi.phase_s != pd.phase_s  # independent phases
    delay = pi.timestamp_s - pi.sample_time_s
    assert np.all(delay >= 2.0e-4) and np.all(delay <= 2.5e-4 + 1e-12)
    assert np.allclose(np.diff(pi.sample_time_s), 1e-3)
    stamps = [f.timestamp_s for f in short_paper.frames]
    assert stamps == sorted(stamps)
    assert stamps[0] >= short_paper.t0_s


def test_background_traffic_present(short_paper: SimResult) -> None:
    ids = {f.arbitration_id for f in short_paper.frames}
    assert {0x0CF00400, 0x18FEF100} <= ids
    eec1 = [f for f in short_paper.frames if f.arbitration_id == 0x0CF00400]
    assert 45 <= len(eec1) <= 51  # 10 ms over 0.5 s


def test_lost_frames_and_outages_show_as_counter_gaps(lossy: SimResult) -> None:
    pd = lossy.streams["pd"]
    assert (~pd.sent).sum() >= 12  # the 12 ms outage at 0.25 s plus random losses
    verdicts = []
    checker = AliveCounterChecker()
    for frame in _sensor_frames(lossy, 0x0CFF5181):
        verdicts.append(checker.check(frame.data[6] & 0x0F))
    assert CounterVerdict.COUNTER_JUMP in verdicts  # the outage is longer than 3 frames
    assert checker.lost_frames > 0
    window = (pd.sample_time_s >= 0.25) & (pd.sample_time_s < 0.262)
    assert not pd.sent[window].any()
    assert len(_sensor_frames(lossy, 0x0CFF5181)) == int(pd.sent.sum())


def test_saturation_never_produces_reserved_values() -> None:
    # PD read 40 kPa high (above its 32.255 kPa top); PI at 1.2 MPa read 100 kPa high
    # (above its 1285.1 kPa top); TI 50 K high (still valid)
    s = load_scenario("paper", ["duration_s=0.2", "sensors.pd.offset_pa=40000",
                                "sensors.pd.adc_max_pa=50000", "supply.pressure_pa=1.2e6",
                                "initial.pressure_pa=1.2e6", "sensors.pi.offset_pa=1e5",
                                "sensors.pi.adc_max_pa=2e6", "sensors.ti.offset_k=50",
                                "background.enabled=false"])
    result = simulate(s, seed=1)
    raws = {fid: [int.from_bytes(f.data[:2], "little") for f in _sensor_frames(result, fid)]
            for fid in SENSORS}
    assert set(raws[0x0CFF5181]) == {0xFAFF}  # clipped at the top of the valid range
    assert set(raws[0x0CFF5080]) == {0xFAFF}
    assert max(raws[0x18FF5282]) < 0xFB00
    negative = simulate(load_scenario("paper", ["duration_s=0.05", "sensors.pd.offset_pa=-40000",
                                                "sensors.pd.adc_min_pa=-50000"]), seed=1)
    assert {int.from_bytes(f.data[:2], "little")
            for f in _sensor_frames(negative, 0x0CFF5181)} == {0}


def test_sampling_and_lag_helpers() -> None:
    t = sampling_times_s(1e-3, 2.5e-4, 100.0, 0.01)
    assert t[0] == 2.5e-4 and t.size == 10
    assert t[1] - t[0] == pytest.approx(1e-3 * (1 + 1e-4))
    grid = np.arange(0, 10.0, 1e-3)
    step = np.where(grid > 1.0, 1.0, 0.0)
    lagged = first_order_lag(grid, step, 2.0)
    assert lagged[0] == 0.0
    assert lagged[np.searchsorted(grid, 3.0)] == pytest.approx(1 - np.exp(-1.0), abs=2e-3)
