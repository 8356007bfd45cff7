"""Small synthetic sensor streams for pipeline and replay tests (not the physics simulator)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from rtrate.matrix.e2e import e2e_crc
from rtrate.matrix.layout import MessageLayout, compile_message, load_dbc
from rtrate.values import CanFrame

DBC = Path(__file__).resolve().parent.parent / "dbc" / "rtrate.dbc"
T0 = 1_700_000_000.0


@dataclass
class SensorEncoder:
    """Encodes one sensor message with a running alive counter and the matrix's CRC."""

    layout: MessageLayout
    value_signal: str
    counter_signal: str
    crc_signal: str
    data_id: int
    counter: int = 0

    def frame(self, t_s: float, value_phys: float, *, corrupt_crc: bool = False,
              counter: int | None = None) -> CanFrame:
        sig = self.layout.signal(self.value_signal)
        c = self.counter if counter is None else counter
        self.counter = (c + 1) & 0x0F
        body = self.layout.pack({self.value_signal: sig.to_raw(value_phys), self.counter_signal: c,
                                 self.crc_signal: 0})
        crc = e2e_crc(self.data_id, body)
        if corrupt_crc:
            crc ^= 0x5A
        data = body[:7] + bytes([crc])
        return CanFrame(round(t_s, 6), self.layout.frame_id, data, True, "can0")

    def raw_frame(self, t_s: float, raw: int) -> CanFrame:
        """A frame carrying ``raw`` in the value signal (e.g. a J1939 reserved value)."""
        c = self.counter
        self.counter = (c + 1) & 0x0F
        body = self.layout.pack({self.value_signal: raw, self.counter_signal: c, self.crc_signal: 0})
        return CanFrame(round(t_s, 6), self.layout.frame_id, body[:7] + bytes([e2e_crc(self.data_id, body)]),
                        True, "can0")


def encoders() -> tuple[SensorEncoder, SensorEncoder, SensorEncoder]:
    """PI, PD and TI encoders of the default matrix."""
    db = load_dbc(DBC)
    return (
        SensorEncoder(compile_message(db, "PI_SENSOR"), "PI_Pressure", "PI_Counter", "PI_CRC", 0xFF50),
        SensorEncoder(compile_message(db, "PD_SENSOR"), "PD_Pressure", "PD_Counter", "PD_CRC", 0xFF51),
        SensorEncoder(compile_message(db, "TI_SENSOR"), "TI_Temperature", "TI_Counter", "TI_CRC", 0xFF52),
    )


def stream(
    duration_s: float,
    p_i_kpa: Callable[[float], float],
    p_d_kpa: Callable[[float], float],
    *,
    pd_phase_s: float = 0.0004,
    skip: Callable[[float], bool] = lambda t: False,
) -> list[CanFrame]:
    """PI at 1 kHz from T0, PD at 1 kHz shifted by ``pd_phase_s``; ``skip(t)`` drops frames."""
    pi_enc, pd_enc, _ = encoders()
    frames: list[CanFrame] = []
    n = round(duration_s * 1000)
    for k in range(n):
        t = k * 1e-3
        if not skip(t):
            frames.append(pi_enc.frame(T0 + t, p_i_kpa(t)))
        else:
            pi_enc.counter = (pi_enc.counter + 1) & 0x0F
        td = t + pd_phase_s
        if not skip(td):
            frames.append(pd_enc.frame(T0 + td, p_d_kpa(td)))
        else:
            pd_enc.counter = (pd_enc.counter + 1) & 0x0F
    return frames


def write_candump(frames: Iterable[CanFrame], path: Path) -> Path:
    from rtrate.logs.files import CandumpWriter

    with CandumpWriter(path) as writer:
        for frame in frames:
            writer.write(frame)
    return path
