"""Smoke tests against a real SocketCAN interface (vcan) with python-can.

These check the kernel's behaviour that rtrate relies on: frames sent on one
socket arrive on another, kernel receive filters drop other ids, receive
timestamps come from the kernel, and can-utils sees what python-can sends.
Run them with `make test-vcan` where the kernel has no CAN.
"""

from __future__ import annotations

import re
import shutil
import socket
import struct
import subprocess
import time
from typing import Any

import can
import pytest

pytestmark = pytest.mark.vcan

# Emulated VMs are slow: waits are generous, they only bound a failure.
RECV_TIMEOUT = 5.0

CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame
CAN_EFF_FLAG = 0x80000000
CAN_EFF_MASK = 0x1FFFFFFF


def _frames_equal(got: can.Message, sent: can.Message) -> None:
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.dlc == sent.dlc
    assert bytes(got.data) == bytes(sent.data)
    assert not got.is_error_frame
    assert not got.is_remote_frame


def test_send_and_receive_between_two_buses(make_bus: Any, vcan_channel: str) -> None:
    tx = make_bus()
    rx = make_bus()
    frames = [
        can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x18FF50E5, data=b"\xde\xad\xbe\xef", is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    ]
    for msg in frames:
        tx.send(msg, timeout=RECV_TIMEOUT)
    for sent in frames:
        got = rx.recv(timeout=RECV_TIMEOUT)
        assert got is not None, f"frame {sent.arbitration_id:#x} not received"
        _frames_equal(got, sent)
        assert got.channel == vcan_channel
        # On vcan every frame originates on this host, so the kernel sets
        # MSG_DONTROUTE and python-can reports is_rx=False even on another
        # socket: is_rx cannot tell own frames from others' here.
        assert not got.is_rx
    # The sending socket does not get its own frames (receive_own_messages=False)
    # although the kernel loops them back to the other sockets.
    assert tx.recv(timeout=0.2) is None
    assert rx.recv(timeout=0.2) is None


def test_receive_own_messages_when_asked(make_bus: Any) -> None:
    bus = make_bus(receive_own_messages=True)
    bus.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
    got = bus.recv(timeout=RECV_TIMEOUT)
    assert got is not None
    assert got.arbitration_id == 0x321


def test_kernel_filters_drop_other_ids(make_bus: Any) -> None:
    wanted_ext = 0x18FF1234
    wanted_std = 0x345
    filters = [
        {"can_id": wanted_ext, "can_mask": CAN_EFF_MASK, "extended": True},
        {"can_id": wanted_std, "can_mask": 0x7FF, "extended": False},
    ]
    rx = make_bus(can_filters=filters)
    tx = make_bus()
    sent = [
        (0x18FF1235, True),  # other extended id
        (wanted_std, True),  # the standard id's value, but as an extended frame
        (wanted_ext & 0x7FF, False),  # the extended id's low 11 bits (0x234) as a standard frame
        (0x235, False),  # other standard id
        (wanted_ext, True),  # wanted
        (0x00001234, True),  # other extended id with the same low 16 bits
        (wanted_std, False),  # wanted
    ]
    for arb_id, ext in sent:
        tx.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=b"\x00"))

    # Read the raw socket underneath python-can, so its software filter cannot
    # hide frames the kernel let through: exactly the two wanted frames arrive.
    raw = rx.socket
    raw.settimeout(RECV_TIMEOUT)
    received = []
    for _ in range(2):
        can_id, _dlc, _data = CAN_FRAME.unpack(raw.recv(CAN_FRAME.size))
        received.append(can_id)
    assert received == [wanted_ext | CAN_EFF_FLAG, wanted_std]
    raw.settimeout(0.3)
    with pytest.raises(socket.timeout):
        extra = raw.recv(CAN_FRAME.size)
        pytest.fail(f"kernel filter let through {CAN_FRAME.unpack(extra)[0]:#x}")

    # And through python-can itself.
    tx.send(can.Message(arbitration_id=0x18FF1236, is_extended_id=True, data=b"\x01"))
    tx.send(can.Message(arbitration_id=wanted_ext, is_extended_id=True, data=b"\x02"))
    got = rx.recv(timeout=RECV_TIMEOUT)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, bytes(got.data)) == (wanted_ext, True, b"\x02")


def test_receive_timestamps_are_kernel_timestamps(make_bus: Any) -> None:
    tx = make_bus()
    rx = make_bus()
    # The kernel stamps received frames only once some socket asked for stamps, and it turns
    # that on from a work queue (net_enable_timestamp): a frame that arrives before then is
    # stamped when it is read. rx may be the first such socket of a fresh VM, so one frame
    # goes through first, and the measured one is sent after the work queue had its turn.
    tx.send(can.Message(arbitration_id=0x101, data=b"\x00", is_extended_id=False))
    assert rx.recv(timeout=RECV_TIMEOUT) is not None
    time.sleep(0.2)
    before = time.time()
    tx.send(can.Message(arbitration_id=0x100, data=b"\x55", is_extended_id=False))
    after_send = time.time()
    # Read late on purpose: a kernel timestamp is taken when the frame arrives,
    # not when user space reads it.
    time.sleep(0.5)
    read_start = time.time()
    got = rx.recv(timeout=RECV_TIMEOUT)
    assert got is not None
    # Same clock as time.time() (CLOCK_REALTIME), within emulation slack.
    assert abs(got.timestamp - time.time()) < 5.0
    assert before - 0.05 <= got.timestamp <= after_send + 0.05, (
        before,
        got.timestamp,
        after_send,
    )
    assert got.timestamp < read_start - 0.25


def test_candump_sees_frame_from_python_can(make_bus: Any, vcan_channel: str) -> None:
    candump = shutil.which("candump")
    if candump is None:
        pytest.skip("candump not found (install can-utils)")
    arb_id = 0x18FEF100
    payload = bytes.fromhex("1122334455667788")
    tx = make_bus()
    msg = can.Message(arbitration_id=arb_id, data=payload, is_extended_id=True)
    # -L: log format, -n 1: exit after one frame, filter on our id only.
    proc = subprocess.Popen(
        [candump, "-L", "-n", "1", f"{vcan_channel},{arb_id:08X}:{CAN_EFF_MASK:08X}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # candump may not have bound its socket yet: send until it has seen one.
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            tx.send(msg)
            time.sleep(0.05)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    line = out.strip()
    match = re.fullmatch(r"\((\d+\.\d+)\) (\S+) ([0-9A-F]+)#([0-9A-F]*)", line)
    assert match, f"unexpected candump output: {out!r} {err!r}"
    stamp, iface, can_id, data = match.groups()
    assert iface == vcan_channel
    assert int(can_id, 16) == arb_id
    assert len(can_id) == 8  # extended ids are printed with 8 digits
    assert bytes.fromhex(data) == payload
    assert abs(float(stamp) - time.time()) < 60


def test_python_can_receives_frame_from_cansend(make_bus: Any, vcan_channel: str) -> None:
    cansend = shutil.which("cansend")
    if cansend is None:
        pytest.skip("cansend not found (install can-utils)")
    rx = make_bus()
    subprocess.run([cansend, vcan_channel, "1F334455#CAFE"], check=True, timeout=30)
    got = rx.recv(timeout=RECV_TIMEOUT)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, bytes(got.data)) == (
        0x1F334455,
        True,
        b"\xca\xfe",
    )
