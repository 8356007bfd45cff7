"""The bus layer: error classification, receive filters, open arguments, bounded sending."""

from __future__ import annotations

import errno
import struct
from pathlib import Path

import can
import pytest
from can.interfaces.socketcan.utils import pack_filters

from rtrate.daemon.bus import (
    BusFault,
    BusSettings,
    FaultKind,
    LiveBus,
    TxPolicy,
    classify,
    describe_error_frame,
    error_number,
    frame_from_message,
    link_problem,
    open_bus,
)
from rtrate.daemon.service import Service, sensor_ids
from rtrate.errors import ConfigError
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame
from tests.support.fakes import PD_ID, PI_ID, FakeClock, Medium, make_config

CAN_EFF_FLAG = 0x80000000
TI_ID = 0x18FF5282


@pytest.mark.parametrize(("err", "during", "kind"), [
    (can.CanOperationError("Failed to transmit: No buffer space", errno.ENOBUFS), "send", FaultKind.TX_BUSY),
    (can.CanOperationError("Transmit buffer full"), "send", FaultKind.TX_BUSY),
    (can.CanTimeoutError("timed out"), "send", FaultKind.TX_BUSY),
    (can.CanOperationError("Failed to transmit", errno.ENETDOWN), "send", FaultKind.LINK),
    (can.CanOperationError("Failed to transmit", errno.ENXIO), "send", FaultKind.LINK),
    (can.CanOperationError("Error receiving", errno.ENETDOWN), "recv", FaultKind.LINK),
    (can.CanOperationError("Error receiving", errno.ENODEV), "recv", FaultKind.LINK),
    (OSError(errno.ENODEV, "No such device"), "open", FaultKind.LINK),
    (OSError(errno.EBADF, "Bad file descriptor"), "recv", FaultKind.LINK),
    (PermissionError(errno.EPERM, "Operation not permitted"), "recv", FaultKind.FATAL),
    (OSError(errno.EAFNOSUPPORT, "Address family not supported"), "open", FaultKind.FATAL),
    (can.CanOperationError("garbled"), "recv", FaultKind.RX_ERROR),
    (AssertionError("only requested a single extra field"), "recv", FaultKind.RX_ERROR),
])
def test_errors_are_classified_by_their_errno(err: BaseException, during: str, kind: FaultKind) -> None:
    assert classify(err, during) is kind


def test_the_errno_is_found_through_the_exception_chain() -> None:
    try:
        try:
            raise OSError(errno.ENETDOWN, "Network is down")
        except OSError as inner:
            raise can.CanOperationError("wrapped") from inner
    except can.CanOperationError as outer:
        assert error_number(outer) == errno.ENETDOWN
    fault = BusFault.from_error(can.CanOperationError("x", errno.ENODEV), "recv", "can0")
    assert fault.kind is FaultKind.LINK and "ENODEV" in str(fault) and fault.code == errno.ENODEV


def test_filters_are_exact_extended_matches_of_the_configured_inputs(tmp_path: Path) -> None:
    config = make_config(tmp_path, "can7", interface="socketcan")  # a Linux interface name
    settings = BusSettings.from_config(config, sensor_ids(Pipeline(config)))
    assert settings.filters() == [
        {"can_id": PI_ID, "can_mask": 0x1FFFFFFF, "extended": True},
        {"can_id": PD_ID, "can_mask": 0x1FFFFFFF, "extended": True},
    ]
    # what python-can's socketcan backend hands to setsockopt(CAN_RAW_FILTER)
    words = struct.unpack("=4I", pack_filters(settings.filters()))
    assert words == (PI_ID | CAN_EFF_FLAG, 0x1FFFFFFF | CAN_EFF_FLAG,
                     PD_ID | CAN_EFF_FLAG, 0x1FFFFFFF | CAN_EFF_FLAG)


def test_the_temperature_input_is_filtered_in_when_enabled(tmp_path: Path) -> None:
    config = make_config(tmp_path, extra={"theta_i: {enabled: false": "theta_i: {enabled: true"})
    assert (TI_ID, True) in BusSettings.from_config(config, sensor_ids(Pipeline(config))).sensor_ids


def test_bus_arguments_are_explicit_and_never_read_canrc(tmp_path: Path) -> None:
    config = make_config(tmp_path, "can7", interface="socketcan",
                         extra={"bitrate: null": "bitrate: 500000"})
    kwargs = BusSettings.from_config(config, [(PI_ID, True)]).bus_kwargs()
    assert kwargs["ignore_config"] is True and kwargs["interface"] == "socketcan"
    assert "bitrate" not in kwargs  # SocketCAN: the interface's bitrate
    assert kwargs["can_filters"] == [{"can_id": PI_ID, "can_mask": 0x1FFFFFFF, "extended": True}]
    pcan = BusSettings("pcan", "PCAN_USBBUS1", 500000, False, ((PI_ID, True),)).bus_kwargs()
    assert pcan["bitrate"] == 500000 and "can_filters" not in pcan


def test_link_state_comes_from_sys_class_net(tmp_path: Path) -> None:
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "flags").write_text("0x40080\n")  # NOARP|ECHO, not UP
    (tmp_path / "can1").mkdir()
    (tmp_path / "can1" / "flags").write_text("0x40081\n")
    down, missing = link_problem("can0", tmp_path), link_problem("can9", tmp_path)
    assert down is not None and down.code == errno.ENETDOWN and down.kind is FaultKind.LINK
    assert missing is not None and missing.code == errno.ENODEV
    assert link_problem("can1", tmp_path) is None


def test_opening_a_missing_socketcan_interface_is_a_link_fault(tmp_path: Path) -> None:
    settings = BusSettings("socketcan", "can9", None, False, ((PI_ID, True),))
    with pytest.raises(BusFault) as info:
        open_bus(settings, sys_net=tmp_path)
    assert info.value.kind is FaultKind.LINK and "does not exist" in str(info.value)


def test_an_unknown_interface_is_a_config_error() -> None:
    settings = BusSettings("no-such-backend", "x", None, False, ((PI_ID, True),))
    with pytest.raises(ConfigError) as info:
        open_bus(settings)
    assert info.value.key_path == "can.interface"


def test_receive_timestamps_are_kept_to_the_microsecond_and_error_frames_marked() -> None:
    msg = can.Message(timestamp=1700000000.1234567891, arbitration_id=PD_ID, data=bytes(8))
    frame = frame_from_message(msg, "can0")
    assert frame.timestamp_s == 1700000000.123457 and frame.channel == "can0"
    err = frame_from_message(can.Message(timestamp=1.0, arbitration_id=0x040, is_error_frame=True,
                                         is_extended_id=False, data=bytes(8)), "can0")
    assert err.is_error_frame and err.is_extended_id  # logio's convention
    assert describe_error_frame(err) == ("bus-off", True, False)
    restarted = CanFrame(1.0, 0x104, bytes(8), True, "can0", is_error_frame=True)
    assert describe_error_frame(restarted) == ("controller,restarted", False, True)


def _live(clock: FakeClock, medium: Medium, interface: str = "virtual") -> LiveBus:
    settings = BusSettings(interface, "test", None, False, ((PI_ID, True), (PD_ID, True)))
    return LiveBus(medium.factory(channel="test"), settings, TxPolicy(), clock.sleep, clock.monotonic)


def test_software_filter_keeps_inputs_and_error_frames_only() -> None:
    clock = FakeClock(base=100.0)
    medium = Medium(clock)
    bus = _live(clock, medium)
    medium.deliver([
        CanFrame(100.001, 0x0CF00400, bytes(8)),
        CanFrame(100.002, PI_ID, bytes(8)),
        CanFrame(100.003, PI_ID & 0x7FF, bytes(8), is_extended_id=False),
        CanFrame(100.004, 0x004, bytes(8), True, "x", is_error_frame=True),
    ])
    got = [bus.recv(0.002) for _ in range(4)]
    kept = [(f.arbitration_id, f.is_error_frame) for f in got if f is not None]
    assert kept == [(PI_ID, False), (0x004, True)]


def test_a_filtered_frame_does_not_end_the_wait_for_a_wanted_one() -> None:
    # python-can's BusABC.recv rule: a frame the filter drops is not a timeout; the wait
    # goes on with the time left, and only a real timeout returns nothing
    clock = FakeClock(base=100.0)
    medium = Medium(clock)
    bus = _live(clock, medium)
    medium.deliver([CanFrame(100.001, 0x0CF00400, bytes(8)), CanFrame(100.004, PI_ID, bytes(8))])
    frame = bus.recv(0.005)
    assert frame is not None and frame.timestamp_s == 100.004
    assert bus.recv(0.002) is None and clock.time() == pytest.approx(100.006)


def test_send_retries_busy_then_tries_once_per_frame_until_one_goes_through() -> None:
    clock = FakeClock(base=100.0)
    medium = Medium(clock)
    bus = _live(clock, medium)
    frame = CanFrame(100.0, 0x0CFF6090, bytes(8))
    medium.send_faults.extend([can.CanOperationError("No buffer space", errno.ENOBUFS)] * 4)
    assert bus.send(frame) is False  # 1 + 2 retries
    assert clock.sleeps == [TxPolicy().retry_sleep_s] * 2
    assert bus.send(frame) is False  # congested: one attempt only
    assert bus.send(frame) is True and len(medium.sent) == 1
    medium.send_faults.append(can.CanOperationError("Failed to transmit", errno.ENETDOWN))
    with pytest.raises(BusFault) as info:
        bus.send(frame)
    assert info.value.kind is FaultKind.LINK


def test_close_is_idempotent() -> None:
    clock = FakeClock(base=100.0)
    medium = Medium(clock)
    bus = _live(clock, medium)
    bus.close()
    bus.close()
    assert bus.closed and medium.buses[0].closed


def test_the_service_names_its_inputs_for_the_kernel_filter(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    service = Service(config)
    assert service.settings.sensor_ids == ((PI_ID, True), (PD_ID, True))
    assert not service.settings.kernel_filtered
