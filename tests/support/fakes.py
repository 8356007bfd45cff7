"""Fakes for the daemon tests: a scripted bus on a fake clock, configs, a recording tap.

``Medium`` is the CAN bus as the daemon's environment: frames arrive at chosen (fake) times
carrying chosen receive stamps, opens and sends fail on cue with the real errno values,
and every ``ScriptedBus`` the daemon opens is a view on it. Nothing waits in real time:
``recv(timeout)`` advances the ``FakeClock`` to the next arrival or by the timeout.
"""

from __future__ import annotations

import bisect
import itertools
import uuid
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can

from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.daemon.runtime import Cause
from rtrate.daemon.service import Service
from rtrate.logs.pycan import message_from_frame
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame
from tests.synth import DBC, T0

RATE_ID = 0x0CFF6090
DIAG_ID = 0x18FF6190
PI_ID = 0x0CFF5080
PD_ID = 0x0CFF5181


class FakeClock:
    """Receive clock ``base + t``, monotonic ``t``; ``sleep`` advances ``t`` at once."""

    def __init__(self, base: float = T0 - 0.5) -> None:
        self.base = base
        self.t = 0.0
        self.sleeps: list[float] = []

    def time(self) -> float:
        return self.base + self.t

    def monotonic(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += max(0.0, seconds)

    def set_time(self, wall_s: float) -> None:
        self.t = max(self.t, wall_s - self.base)


class Medium:
    """The scripted bus traffic: arrivals, faults, and what the daemon sent."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.pending: list[tuple[float, int, can.Message | BaseException]] = []
        self.sent: list[tuple[float, can.Message]] = []
        self.open_faults: deque[BaseException] = deque()
        self.send_faults: deque[BaseException | None] = deque()
        self.opens: list[tuple[float, dict[str, Any]]] = []
        self.buses: list[ScriptedBus] = []
        self._seq = 0

    def _push(self, at: float, item: can.Message | BaseException) -> None:
        self._seq += 1
        self.pending.append((at, self._seq, item))
        self.pending.sort(key=lambda entry: (entry[0], entry[1]))

    def deliver(self, frames: Iterable[CanFrame], delay_s: float = 0.0) -> None:
        """Frames arrive ``delay_s`` after their receive stamp (the stamp-to-queue delay)."""
        for frame in frames:
            msg = message_from_frame(frame)
            msg.timestamp = frame.timestamp_s
            msg.is_error_frame = frame.is_error_frame
            self._push(frame.timestamp_s + delay_s, msg)

    def fail_recv_at(self, wall_s: float, err: BaseException) -> None:
        """``recv`` raises ``err`` once the clock reaches ``wall_s``."""
        self._push(wall_s, err)

    def factory(self, **kwargs: Any) -> ScriptedBus:
        """The daemon's ``bus_factory``."""
        self.opens.append((self.clock.t, kwargs))
        if kwargs.get("interface") not in (None, "virtual", "socketcan"):
            raise NotImplementedError(f"CAN interface '{kwargs['interface']}' not supported")
        if self.open_faults:
            raise self.open_faults.popleft()
        # A new socket does not see what arrived while no socket was open.
        now = self.clock.time()
        self.pending = [p for p in self.pending if p[0] >= now or isinstance(p[2], BaseException)]
        bus = ScriptedBus(self, str(kwargs.get("channel", "test")))
        self.buses.append(bus)
        return bus

    def sent_frames(self, arbitration_id: int | None = None) -> list[can.Message]:
        """Messages the daemon sent (of one id)."""
        return [m for _, m in self.sent if arbitration_id is None or m.arbitration_id == arbitration_id]

    def alive_steps(self, arbitration_id: int) -> list[int]:
        """How the alive counter (byte 6, low nibble) moved from each sent frame of one id
        to the next: 1 everywhere when the receiver's E2E check sees no jump."""
        counters = [m.data[6] & 0x0F for m in self.sent_frames(arbitration_id)]
        return [(b - a) % 16 for a, b in itertools.pairwise(counters)]


class ScriptedBus(can.BusABC):
    """One open 'socket' on a :class:`Medium`."""

    def __init__(self, medium: Medium, channel: str) -> None:
        super().__init__(channel=channel)
        self.medium = medium
        self.channel_info = f"scripted {channel}"
        self.closed = False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        medium, clock = self.medium, self.medium.clock
        if self.closed:
            raise can.CanOperationError("Cannot operate on a closed bus")
        wait = 1.0 if timeout is None else timeout
        if not medium.pending or medium.pending[0][0] > clock.time():
            next_at = medium.pending[0][0] if medium.pending else float("inf")
            clock.t += max(0.0, min(wait, next_at - clock.time()))
        if medium.pending and medium.pending[0][0] <= clock.time() + 1e-12:
            _, _, item = medium.pending.pop(0)
            if isinstance(item, BaseException):
                raise item
            return item
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise NotImplementedError

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.medium.send_faults:
            fault = self.medium.send_faults.popleft()
            if fault is not None:
                raise fault
        self.medium.sent.append((self.medium.clock.time(), msg))

    def shutdown(self) -> None:
        super().shutdown()
        self.closed = True


class FakeKernel:
    """The kernel's CAN_BCM senders (rtrate.daemon.bcm.Cyclic) on a :class:`Medium`: each one
    the factory makes runs one job at a time, whose frame j (payload j modulo the job's
    frames) goes out at its start + j·(period + ``lag_s``) on the fake clock, and lands in
    ``medium.sent`` at that time once the job is stopped or :meth:`flush` is called. They do
    not steer (the real sender holds its period on vcan)."""

    def __init__(self, medium: Medium, lag_s: float = 0.0) -> None:
        self.medium = medium
        self.lag_s = lag_s
        self.opens = 0  # senders made
        self.senders: list[FakeSender] = []
        self.jobs: list[tuple[float, int, list[bytes]]] = []  # (start, can id, payloads), all senders
        self.fail_start: BaseException | None = None

    def factory(self, channel: str, monotonic: Any) -> FakeSender:
        """The service's ``cyclic_factory``."""
        del channel, monotonic
        self.opens += 1
        sender = FakeSender(self)
        self.senders.append(sender)
        return sender

    @property
    def steers(self) -> int:
        """steer() calls while a job ran, over all senders."""
        return sum(sender.steers for sender in self.senders)

    @property
    def running(self) -> bool:
        """A job runs on some sender."""
        return any(sender.running for sender in self.senders)

    def flush(self) -> None:
        """Record every running job's frames sent by now."""
        for sender in self.senders:
            sender.flush()


class FakeSender:
    """One sender of a :class:`FakeKernel`."""

    def __init__(self, kernel: FakeKernel) -> None:
        self.kernel = kernel
        self.steers = 0
        self._job: tuple[float, int, bool, list[bytes], float] | None = None
        self._recorded = 0  # frames of the running job already in medium.sent

    def start(self, can_id: int, extended: bool, payloads: Any, period_s: float) -> None:
        kernel = self.kernel
        if kernel.fail_start is not None:
            raise kernel.fail_start
        self.stop()
        self._job = (kernel.medium.clock.t, can_id, extended, list(payloads), period_s)
        self._recorded = 0
        kernel.jobs.append((kernel.medium.clock.t, can_id, list(payloads)))
        self.flush()  # the first frame goes out at once

    def steer(self) -> None:
        if self._job is not None:
            self.steers += 1
            self.flush()

    def stop(self) -> Any:
        from rtrate.daemon.bcm import Stopped

        sent = self.flush()
        self._job = None
        return Stopped(sent, False)

    def close(self) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._job is not None

    def flush(self) -> int:
        """Record the running job's frames sent by now; how many it has sent."""
        if self._job is None:
            return 0
        medium = self.kernel.medium
        start, can_id, extended, payloads, period = self._job
        now = medium.clock.t
        step = period + self.kernel.lag_s
        sent = int((now - start + 1e-12) // step) + 1
        for j in range(self._recorded, sent):
            t = medium.clock.base + start + j * step
            msg = can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=extended,
                              data=payloads[j % len(payloads)])
            bisect.insort(medium.sent, (t, msg), key=lambda entry: entry[0])
        self._recorded = sent
        return sent


def config_text(channel: str, *, interface: str = "virtual", extra: dict[str, str] | None = None) -> str:
    """The bundled config on ``interface``/``channel`` with an absolute DBC path."""
    text = BUNDLED_CONFIG_PATH.read_text(encoding="utf-8")
    text = text.replace("interface: socketcan", f"interface: {interface}")
    text = text.replace("channel: can0", f"channel: {channel}")
    text = text.replace("dbc: ../dbc/rtrate.dbc", f"dbc: {DBC}")
    for old, new in (extra or {}).items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def write_config(path: Path, channel: str, **kwargs: Any) -> Path:
    """Write :func:`config_text` to ``path``."""
    path.write_text(config_text(channel, **kwargs), encoding="utf-8")
    return path


def unique_channel() -> str:
    """A virtual channel no other test uses."""
    return f"rtrate-test-{uuid.uuid4().hex[:10]}"


def make_config(tmp_path: Path, channel: str | None = None, **kwargs: Any) -> Config:
    """A loaded config on a fresh virtual channel (file ``tmp_path/rtrate.yaml``)."""
    return load_config(write_config(tmp_path / "rtrate.yaml", channel or unique_channel(), **kwargs))


# -- the fakes themselves --------------------------------------------------------------


START = T0 - 0.5  # the daemon starts half a second before the sensors


class Tap:
    """Records what the service received and produced, with the fake time of production."""

    def __init__(self, clock: FakeClock | None = None) -> None:
        self.clock = clock
        self.received: list[CanFrame] = []
        self.outputs: list[tuple[CanFrame, bool, Cause, float]] = []
        self.measured: list[object] = []  # the pair of each output, as on_output got it

    def on_received(self, frame: CanFrame) -> None:
        self.received.append(frame)

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause,
                  measured: object) -> None:
        self.outputs.append((frame, sent, cause, self.clock.time() if self.clock else 0.0))
        self.measured.append(measured)

    def frames(self, *causes: Cause) -> list[CanFrame]:
        return [f for f, _, c, _ in self.outputs if not causes or c in causes]


def fill(t: float) -> float:
    return 150.0 + 400.0 * t


def run_until(service: Service, clock: FakeClock, wall_s: float, max_steps: int = 100_000) -> None:
    for _ in range(max_steps):
        if clock.time() >= wall_s:
            return
        service.step()
    raise AssertionError("the loop did not reach the time")
