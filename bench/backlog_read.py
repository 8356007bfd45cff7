"""The daemon's two socket reads on real SocketCAN (vcan): a backlog read frame by frame or in one recvmmsg.

    tools/vcan-vm -- $PWD/.venv/bin/python bench/backlog_read.py [--channel vcan0] [--rounds 100]

When the daemon is behind it reads what is queued at once (rtrate.daemon.bus.LiveBus
.recv_queued_many). Two ways exist: ``RawCanSocket.read_queued``, one ``recvmsg`` per frame
(the path of a single read), and ``RawCanSocket.read_many``, one ``recvmmsg`` through ctypes
for up to 64 frames. Per backlog size (0, 1, 2, 4, 8, 32 frames queued, PI_SENSOR frames
sent by another socket just before), this prints the wall time of reading the whole
backlog until the queue is empty, both ways, median of ``--rounds`` rounds, in µs: under
emulation a ctypes call costs more than a recvmsg, so the batch read only pays from a few
frames on. The rounds alternate between the two ways, so both see the same machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rtrate.daemon.rawcan import BATCH_MAX, RawCanSocket

SIZES = (0, 1, 2, 4, 8, 32)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--rounds", type=int, default=100)
    args = parser.parse_args(argv)
    tx = can.Bus(interface="socketcan", channel=args.channel, ignore_config=True)
    rx = can.Bus(interface="socketcan", channel=args.channel, ignore_config=True)
    try:
        raw = RawCanSocket(rx.socket, args.channel)
        msg = can.Message(arbitration_id=0x0CFF5080, data=bytes(8), is_extended_id=True)

        def one_by_one() -> int:
            count = 0
            while raw.read_queued() is not None:
                count += 1
            return count

        def batched() -> int:
            count = 0
            while frames := raw.read_many(BATCH_MAX):
                count += len(frames)
            return count

        ways: dict[str, Callable[[], int]] = {"recvmsg per frame": one_by_one,
                                               "recvmmsg": batched}
        print(f"backlog_read on {args.channel}: the whole backlog read until empty, median "
              f"of {args.rounds} rounds (µs)")
        print("| frames queued | " + " | ".join(ways) + " | ratio |")
        print("|---|" + "---|" * (len(ways) + 1))
        for size in SIZES:
            times: dict[str, list[float]] = {name: [] for name in ways}
            for _ in range(args.rounds):
                for name, read in ways.items():
                    for _ in range(size):
                        tx.send(msg)
                    time.sleep(0.002)  # the frames are queued; the reader wakes as from a wait
                    t0 = time.perf_counter()
                    got = read()
                    times[name].append(time.perf_counter() - t0)
                    if got != size:
                        raise SystemExit(f"{name}: read {got} of {size} frames queued")
            medians = [statistics.median(v) * 1e6 for v in times.values()]
            print(f"| {size} | " + " | ".join(f"{m:.0f}" for m in medians)
                  + f" | {medians[0] / medians[1]:.2f} |")
    finally:
        tx.shutdown()
        rx.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
