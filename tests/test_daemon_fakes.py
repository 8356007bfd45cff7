"""Checks of the daemon tests' own fakes (tests/support/fakes.py)."""

from __future__ import annotations

import pytest

from tests.support.fakes import PI_ID, CanFrame, FakeClock, Medium


def test_scripted_bus_delivers_at_arrival_and_advances_the_clock_on_timeouts() -> None:
    clock = FakeClock(base=100.0)
    medium = Medium(clock)
    bus = medium.factory(channel="x")
    medium.deliver([CanFrame(100.005, PI_ID, bytes(8))], delay_s=0.001)
    assert bus.recv(0.002) is None and clock.time() == pytest.approx(100.002)
    assert bus.recv(0.002) is None and clock.time() == pytest.approx(100.004)
    msg = bus.recv(0.002)
    assert msg is not None and msg.timestamp == 100.005 and clock.time() == pytest.approx(100.006)


def test_frames_that_arrived_while_no_bus_was_open_are_lost() -> None:
    clock = FakeClock(base=100.0)
    medium = Medium(clock)
    medium.deliver([CanFrame(100.001, PI_ID, bytes(8)), CanFrame(100.010, PI_ID, bytes(8))])
    clock.t = 0.005
    bus = medium.factory(channel="x")
    msg = bus.recv(0.01)
    assert msg is not None and msg.timestamp == 100.010
