"""Latency of three receive paths for the live daemon, on python-can's virtual bus (or vcan).

    .venv/bin/python bench/receive_path.py [--interface virtual|socketcan] [--channel NAME]
                                           [--frames N] [--paths recv,notifier,asyncio]

A sensor thread sends the simulator's PI/PD frames (paper scenario) at their real pace;
the consumer runs the real pipeline on each frame and sends its outputs on the same bus.
Per path it prints p50/p99/max of two latencies, in microseconds:

* ``rx``: from the frame's receive timestamp (``msg.timestamp``: virtual = time.time() at
  send, socketcan = kernel receive time) to the moment the consumer holds the message;
* ``out``: from the same timestamp to the end of ``bus.send`` of the last output frame.

Paths: ``recv`` = blocking ``bus.recv(timeout)`` loop in the consuming thread;
``notifier`` = ``can.Notifier`` thread putting messages on a queue the consumer reads;
``asyncio`` = ``can.Notifier(loop=...)`` with ``can.AsyncBufferedReader`` (a reader thread
plus ``call_soon_threadsafe`` on the virtual bus, ``loop.add_reader`` on socketcan).
"""

from __future__ import annotations

import argparse
import asyncio
import queue
import statistics
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.pipeline.pipeline import Pipeline
from rtrate.sim.simulation import simulate
from rtrate.values import CanFrame

SENSOR_IDS = (0x0CFF5080, 0x0CFF5181)
RECV_TIMEOUT_S = 0.002


def _sensor_frames(count: int) -> list[CanFrame]:
    result = simulate("paper", 0)
    frames = [f for f in result.frames if f.arbitration_id in SENSOR_IDS]
    return frames[:count]


def _to_message(frame: CanFrame) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                       is_extended_id=frame.is_extended_id)


def _from_message(msg: can.Message) -> CanFrame:
    return CanFrame(msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                    "can0", msg.is_error_frame, msg.is_remote_frame, msg.is_fd)


def _open(interface: str, channel: str) -> can.BusABC:
    return can.Bus(interface=interface, channel=channel, ignore_config=True)


def _sender(bus: can.BusABC, frames: list[CanFrame], start: threading.Event) -> None:
    start.wait()
    t_first = frames[0].timestamp_s
    w0 = time.time() + 0.05
    for frame in frames:
        delay = w0 + (frame.timestamp_s - t_first) - time.time()
        if delay > 0:
            time.sleep(delay)
        bus.send(_to_message(frame), timeout=0.01)


class _Consumer:
    """Runs the pipeline on each message and records both latencies."""

    def __init__(self, bus: can.BusABC, expected: int) -> None:
        self.bus = bus
        self.pipeline = Pipeline(load_config(BUNDLED_CONFIG_PATH))
        self.expected = expected
        self.rx_us: list[float] = []
        self.out_us: list[float] = []

    def handle(self, msg: can.Message) -> None:
        held = time.time()
        self.rx_us.append((held - msg.timestamp) * 1e6)
        for out in self.pipeline.process(_from_message(msg)):
            self.bus.send(_to_message(out), timeout=0.001)
        self.out_us.append((time.time() - msg.timestamp) * 1e6)

    @property
    def done(self) -> bool:
        return len(self.rx_us) >= self.expected


def _run_recv(consumer: _Consumer, deadline: float) -> None:
    while not consumer.done and time.time() < deadline:
        msg = consumer.bus.recv(RECV_TIMEOUT_S)
        if msg is not None:
            consumer.handle(msg)


def _run_notifier(consumer: _Consumer, deadline: float) -> None:
    inbox: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
    notifier = can.Notifier(consumer.bus, [inbox.put], timeout=RECV_TIMEOUT_S)
    try:
        while not consumer.done and time.time() < deadline:
            try:
                msg = inbox.get(timeout=RECV_TIMEOUT_S)
            except queue.Empty:
                continue
            consumer.handle(msg)
    finally:
        notifier.stop()


def _run_asyncio(consumer: _Consumer, deadline: float) -> None:
    async def main() -> None:
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(consumer.bus, [reader], timeout=RECV_TIMEOUT_S,
                                loop=asyncio.get_running_loop())
        try:
            while not consumer.done and time.time() < deadline:
                try:
                    msg = await asyncio.wait_for(reader.get_message(), RECV_TIMEOUT_S * 10)
                except TimeoutError:
                    continue
                consumer.handle(msg)
        finally:
            notifier.stop()

    asyncio.run(main())


PATHS: dict[str, Callable[[_Consumer, float], None]] = {
    "recv": _run_recv, "notifier": _run_notifier, "asyncio": _run_asyncio,
}


def _percentile(values: list[float], share: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(share * len(ordered)))]


def bench(path: str, interface: str, channel: str, frames: list[CanFrame]) -> str:
    """Run one path; the result line."""
    rx_bus = _open(interface, channel)
    tx_bus = _open(interface, channel)
    try:
        consumer = _Consumer(rx_bus, len(frames))
        start = threading.Event()
        sender = threading.Thread(target=_sender, args=(tx_bus, frames, start), daemon=True)
        sender.start()
        start.set()
        deadline = time.time() + (frames[-1].timestamp_s - frames[0].timestamp_s) + 5.0
        PATHS[path](consumer, deadline)
        sender.join(5.0)
    finally:
        rx_bus.shutdown()
        tx_bus.shutdown()
    rx, out = consumer.rx_us, consumer.out_us
    if not rx:
        return f"{path:9s} no frames received"
    return (
        f"{path:9s} n={len(rx):5d}  rx p50 {statistics.median(rx):7.1f}  p99 {_percentile(rx, 0.99):7.1f}"
        f"  max {max(rx):8.1f}   out p50 {statistics.median(out):7.1f}  p99 {_percentile(out, 0.99):7.1f}"
        f"  max {max(out):8.1f}  (us)"
    )


def main() -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--interface", default="virtual", choices=("virtual", "socketcan"))
    parser.add_argument("--channel", default=None, help="default: a unique virtual channel / vcan0")
    parser.add_argument("--frames", type=int, default=4000, help="sensor frames per path (2 per ms)")
    parser.add_argument("--paths", default="recv,notifier,asyncio")
    args = parser.parse_args()
    frames = _sensor_frames(args.frames)
    print(f"{len(frames)} PI/PD frames at their real pace (2 kHz) over {args.interface}; "
          f"python {sys.version.split()[0]}, python-can {can.__version__}")
    for path in args.paths.split(","):
        channel = args.channel or (f"bench-{uuid.uuid4().hex[:8]}" if args.interface == "virtual"
                                   else "vcan0")
        print(bench(path, args.interface, channel, frames), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
