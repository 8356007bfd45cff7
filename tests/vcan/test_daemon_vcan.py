"""The daemon on a real SocketCAN interface (vcan): kernel filters, kernel timestamps, link faults.

Run with ``make test-vcan``. Without CAN in the kernel these tests skip (the fixtures say
why). The link tests need root and ip(8) and skip otherwise; they take a second or two
because the daemon's reopen backoff runs on the real clock.
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Self

import can
import pytest

from rtrate.config.model import load_config
from rtrate.daemon.runtime import Cause
from rtrate.daemon.service import Service
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame
from tests.support.fakes import DIAG_ID, PD_ID, PI_ID, RATE_ID, write_config
from tests.synth import stream

pytestmark = pytest.mark.vcan

SO_RCVBUFFORCE = 33  # asm-generic/socket.h (Python's socket module does not name it)
WAIT_S = 10.0  # generous: emulated VMs are slow; only bounds a failure


class Recorder:
    """Tap: received frames and produced outputs (the service thread appends, the test reads)."""

    def __init__(self) -> None:
        self.received: list[CanFrame] = []
        self.outputs: list[tuple[CanFrame, bool, Cause]] = []

    def on_received(self, frame: CanFrame) -> None:
        self.received.append(frame)

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause,
                  measured: object) -> None:
        self.outputs.append((frame, sent, cause))


class Running:
    """A Service looping in a thread; its exception is re-raised by stop()."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.service.run()
        except BaseException as err:  # noqa: BLE001 - re-raised in the test
            self.error = err

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.service.control.request_stop("test done")
        self.thread.join(WAIT_S)
        assert not self.thread.is_alive(), "service did not stop"
        if self.error is not None:
            raise self.error


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


# Under emulation (tools/vcan-vm) the daemon needs about twice the CPU of a bare raw-socket
# loop per sensor frame, so a test that wants every output on time sends its sensor frames
# this many times slower than 1 kHz and stretches the pairing and freshness limits as much,
# as the e2e tests do (tests/vcan/test_e2e_canutils.py, _slowdown): the daemon then keeps
# up with another CPU-bound process beside the VM.
PACE = 8.0 if os.environ.get("RTRATE_VCAN_VM") == "1" else 1.0


def _service(tmp_path: Path, channel: str, recorder: Recorder, *, kernel: bool = False,
             pace: float = 1.0) -> Service:
    extra = {} if kernel else {"kernel_keepalives: true": "kernel_keepalives: false"}
    if pace != 1.0:  # (the bundled config's values)
        extra |= {"max_skew_s: 0.002": f"max_skew_s: {0.002 * pace!r}",
                  "stale_timeout_s: 0.005": f"stale_timeout_s: {0.005 * pace!r}"}
    cfg = write_config(tmp_path / "rtrate.yaml", channel, interface="socketcan", extra=extra)
    return Service(load_config(cfg), tap=recorder)


def _message(frame: CanFrame) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=True)


def test_kernel_filters_keep_other_traffic_out_and_live_equals_the_pipeline(
        tmp_path: Path, vcan_channel: str, make_bus: Any) -> None:
    recorder = Recorder()
    service = _service(tmp_path, vcan_channel, recorder, pace=PACE)
    frames = stream(0.1, lambda t: 150.0 + 400.0 * t, lambda t: 1.0)
    tx = make_bus()
    ebs = make_bus(can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
    with Running(service):
        wait_until(lambda: bool(recorder.outputs), "the daemon's first output")
        for frame in frames:
            tx.send(_message(frame))
            tx.send(can.Message(arbitration_id=0x0CF00400, data=bytes(8), is_extended_id=True))
            tx.send(can.Message(arbitration_id=PI_ID & 0x7FF, data=bytes(8), is_extended_id=False))
            time.sleep(0.0005 * PACE)
        wait_until(lambda: len(recorder.received) >= len(frames), "all sensor frames")
        time.sleep(0.05)
    assert service.stats.rx_frames == len(frames)  # the kernel dropped everything else
    assert {f.arbitration_id for f in recorder.received} == {PI_ID, PD_ID}
    stamps = [f.timestamp_s for f in recorder.received]
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time()) < 60  # CLOCK_REALTIME
    live = [f for f, _, cause in recorder.outputs if cause is not Cause.STOP]
    pipeline = Pipeline(service.config)
    expected = pipeline.start(live[0].timestamp_s)
    for frame in recorder.received:
        expected.extend(pipeline.process(frame))
    assert service.stats.shed == 0 and service.stats.kernel_drops == 0, service.status_line()
    assert live[:len(expected)] == expected, service.status_line()
    # and the daemon's frames went out on the bus, for the EBS controller
    got = ebs.recv(WAIT_S)
    assert got is not None and got.arbitration_id == RATE_ID


def test_error_frames_reach_the_daemon_through_its_kernel_filter(
        tmp_path: Path, vcan_channel: str, make_bus: Any) -> None:
    recorder = Recorder()
    service = _service(tmp_path, vcan_channel, recorder)
    tx = make_bus()
    with Running(service):
        wait_until(lambda: bool(recorder.outputs), "the daemon's first output")
        try:
            tx.send(can.Message(arbitration_id=0x004, data=bytes(8), is_error_frame=True,
                                is_extended_id=False))
        except can.CanError as err:
            pytest.skip(f"this kernel refuses user-space error frames on vcan: {err}")
        deadline = time.monotonic() + 2.0
        while not service.stats.error_frames and time.monotonic() < deadline:
            time.sleep(0.01)
    if not service.stats.error_frames:
        pytest.skip("this kernel does not loop user-space error frames back on vcan")
    assert service.pipeline.counters.bus_errors >= 1
    assert any(f.is_error_frame for f in recorder.received)


def _run(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


@pytest.fixture
def own_vcan(vcan_channel: str, ip_tool: str) -> Iterator[str]:
    """A private vcan interface the test may take down and delete."""
    ip = ip_tool
    name = f"rtv{uuid.uuid4().hex[:6]}"
    try:
        _run(ip, "link", "add", "dev", name, "type", "vcan")
        _run(ip, "link", "set", "up", "dev", name)
    except subprocess.CalledProcessError as err:
        pytest.skip(f"cannot create {name}: {err.stderr!r}")
    yield name
    subprocess.run([ip, "link", "del", "dev", name], capture_output=True, timeout=30, check=False)


def test_link_down_and_up_reopens_the_bus_and_output_resumes(tmp_path: Path, own_vcan: str,
                                                              ip_tool: str) -> None:
    ip = ip_tool
    recorder = Recorder()
    service = _service(tmp_path, own_vcan, recorder)
    with Running(service):
        wait_until(lambda: service.stats.tx_frames > 5, "keep-alives on the bus")
        _run(ip, "link", "set", "down", "dev", own_vcan)  # ENETDOWN
        wait_until(lambda: service.bus is None, "the daemon to close the bus")
        time.sleep(0.5)  # a few failed reopens (interface down), backing off
        assert service.stats.reopens == 0
        _run(ip, "link", "set", "up", "dev", own_vcan)
        wait_until(lambda: service.stats.reopens == 1, "the reopen")
        sent = service.stats.tx_frames
        wait_until(lambda: service.stats.tx_frames > sent + 5, "output after the reopen")
    assert service.pipeline.counters.bus_reopens == 1
    assert service.stats.bus_faults >= 1


def test_interface_removed_and_recreated_reopens_the_bus(tmp_path: Path, own_vcan: str,
                                                         ip_tool: str) -> None:
    ip = ip_tool
    recorder = Recorder()
    service = _service(tmp_path, own_vcan, recorder)
    with Running(service):
        wait_until(lambda: service.stats.tx_frames > 5, "keep-alives on the bus")
        _run(ip, "link", "del", "dev", own_vcan)  # ENODEV / ENXIO
        wait_until(lambda: service.bus is None, "the daemon to close the bus")
        time.sleep(0.5)
        _run(ip, "link", "add", "dev", own_vcan, "type", "vcan")
        _run(ip, "link", "set", "up", "dev", own_vcan)
        wait_until(lambda: service.stats.reopens == 1, "the reopen")
        sent = service.stats.tx_frames
        wait_until(lambda: service.stats.tx_frames > sent + 5, "output after the reopen")


def test_a_batch_read_gives_what_reads_one_by_one_give(make_bus: Any) -> None:
    """RawCanSocket.read_many (one recvmmsg) on a CAN_RAW socket against read_queued (a
    recvmsg per frame) on another socket of the same interface: the kernel stamps a frame
    once, so both must give the same frames, stamps included, and the same drop count."""
    from rtrate.daemon.rawcan import BATCH_MAX, RawCanSocket

    tx = make_bus()
    batch = RawCanSocket(make_bus().socket, "b")
    alone = RawCanSocket(make_bus().socket, "b")
    sent = [can.Message(arbitration_id=0x0CFF5080 + i % 5, data=bytes([i % 256]) * (i % 9),
                        is_extended_id=True) for i in range(BATCH_MAX + 40)]
    sent += [can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=2,
                         is_extended_id=False),
             can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False)]
    for msg in sent:
        tx.send(msg, timeout=WAIT_S)
    got: list[CanFrame] = []
    deadline = time.monotonic() + WAIT_S
    while len(got) < len(sent) and time.monotonic() < deadline:
        got += batch.read_many(BATCH_MAX)
    expected = []
    while len(expected) < len(sent) and (frame := alone.read(WAIT_S)) is not None:
        expected.append(frame)
    assert got == expected
    assert [(f.arbitration_id, f.data, f.is_remote_frame) for f in got] == \
        [(m.arbitration_id, b"" if m.is_remote_frame else bytes(m.data), m.is_remote_frame)
         for m in sent]
    assert batch.read_many(BATCH_MAX) == []
    assert batch.kernel_drops == alone.kernel_drops == 0
    # skim: the same queue emptied without frames, its count and first and last stamps
    skimmer = RawCanSocket(make_bus().socket, "b")
    for msg in sent:
        tx.send(msg, timeout=WAIT_S)
    time.sleep(0.2)  # all queued (a loopback on this host)
    count, first, last = skimmer.skim()
    again = []
    while len(again) < len(sent) and (frame := alone.read(WAIT_S)) is not None:
        again.append(frame)
    assert count == len(sent) == len(again)
    assert (first, last) == (again[0].timestamp_s, again[-1].timestamp_s)
    assert skimmer.skim() == (0, pytest.approx(float("nan"), nan_ok=True),
                              pytest.approx(float("nan"), nan_ok=True))


def _heard(rx: Any) -> list[Any]:
    """The messages queued on the python-can bus ``rx`` (a link's error, which the socket
    reports once after the link went down, skipped)."""
    import can

    heard = []
    while True:
        try:
            msg = rx.recv(0.0)
        except can.CanOperationError:
            continue
        if msg is None:
            return heard
        heard.append(msg)


def test_a_kernel_job_cycles_its_frames_holds_its_period_and_stop_counts_what_went_out(
        vcan_channel: str, make_bus: Any) -> None:
    """rtrate.daemon.bcm.CyclicSender on the real CAN_BCM: the first frame at once, then
    the sequence over and over, one per period; steered as the loop steers it (at its
    wake-ups, here every 20 ms; the sender re-times the job every STEER_PERIOD_S at most),
    frame j keeps to the first's time + j periods; a stop counts exactly what went out, also
    right after the start."""
    from rtrate.daemon.bcm import CyclicSender

    rx = make_bus(can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
    sender = CyclicSender(vcan_channel)
    payloads = [bytes([i]) * 8 for i in range(5)]
    try:
        sender.start(RATE_ID, True, payloads, 0.010)
        until = time.monotonic() + 1.0
        while time.monotonic() < until:
            sender.steer()
            time.sleep(0.02)
        sent, ambiguous = sender.stop()
        time.sleep(0.03)
        seen = _heard(rx)
        assert [bytes(m.data) for m in seen] == [payloads[j % 5] for j in range(len(seen))]
        # (1 s and the last sleep's overrun: about 101 to 104)
        assert (sent, ambiguous) == (len(seen), False) and 70 <= len(seen) <= 105, sent
        first = seen[0].timestamp
        errors = [m.timestamp - (first + j * 0.010) for j, m in enumerate(seen)]
        # its timer stretches each period by its latency (0.4-0.6 ms under emulation):
        # unsteered the second half would be 20-60 ms late; steered it stays within 10 ms,
        # all but a frame or two: a stall of the emulated CPU delays one (15 ms once, in a
        # quiet CI run) without moving the frames after it
        half = sorted(abs(e) for e in errors[len(errors) // 2:])
        assert half[len(half) * 9 // 10] < 0.010, (sender.lag_s, sender.steers, errors)
        gaps = sorted(b.timestamp - a.timestamp for a, b in itertools.pairwise(seen))
        assert gaps[len(gaps) // 2] == pytest.approx(0.010, abs=0.0005), gaps
        assert sender.steers > 0
        sender.start(RATE_ID, True, payloads, 0.010)
        sent, ambiguous = sender.stop()
        time.sleep(0.03)
        again = [bytes(msg.data) for msg in _heard(rx)]
        assert again == payloads[:len(again)] and 1 <= len(again) <= 2
        assert (sent, ambiguous) == (len(again), False)
    finally:
        sender.close()


def test_a_kernel_job_counts_the_frames_its_full_echo_queue_dropped(
        vcan_channel: str, make_bus: Any) -> None:
    """A loop that does not read the sender's echo socket for a while (stalled): its queue
    overflows, and the frames the kernel dropped from it (SO_RXQ_OVFL) still count as
    sent, so a stop never reports fewer than went out."""
    from rtrate.daemon.bcm import CyclicSender

    rx = make_bus(can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
    sender = CyclicSender(vcan_channel)
    sender._echo.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 0)  # the kernel's least
    try:
        sender.start(RATE_ID, True, [bytes([i]) * 8 for i in range(16)], 0.010)
        time.sleep(0.4)  # about 40 frames, a few of which the echo queue holds
        sent, ambiguous = sender.stop()
        time.sleep(0.03)
        seen = len(_heard(rx))
        assert sender._echo_drops() > 0, "the echo queue did not overflow"
        assert (sent, ambiguous) == (seen, False) and seen >= 30
    finally:
        sender.close()


@pytest.mark.parametrize("count_from", ["kernel", "echo"])
def test_a_stop_counts_what_went_out_from_the_kernels_count_else_from_the_echo(
        vcan_channel: str, make_bus: Any, count_from: str) -> None:
    """The stop takes the kernel's own count (procfs) where it can read it, whatever the
    echo socket heard: here that hears nothing from the start on, as when the loopback
    comes late; where procfs does not say, it counts what the echo socket heard."""
    from rtrate.daemon.bcm import CyclicSender

    rx = make_bus(can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
    sender = CyclicSender(vcan_channel)
    try:
        sender.start(RATE_ID, True, [bytes([i]) * 8 for i in range(16)], 0.010)
        if count_from == "kernel":
            sender._hear(None)  # the echo socket's filter: nothing
        else:
            sender._proc_path = "/proc/net/can-bcm/none"
        time.sleep(0.2)
        sent, ambiguous = sender.stop()
        time.sleep(0.03)
        seen = len(_heard(rx))
        assert (sent, ambiguous) == (seen, False) and seen >= 15, (sent, seen)
    finally:
        sender.close()


def test_a_stop_after_the_link_went_down_counts_the_echoes_not_the_kernel(
        own_vcan: str, ip_tool: str) -> None:
    """A job whose link went down and came back: the kernel's count would include frames
    handed to the interface while it was going down, which it may drop, so the stop counts
    the echoes heard (what a receiver on the interface got)."""
    import can

    from rtrate.daemon.bcm import CyclicSender

    rx = can.Bus(interface="socketcan", channel=own_vcan, ignore_config=True,
                 can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
    sender = CyclicSender(own_vcan)
    try:
        sender.start(RATE_ID, True, [bytes([i]) * 8 for i in range(16)], 0.010)
        time.sleep(0.1)
        _run(ip_tool, "link", "set", "down", "dev", own_vcan)
        time.sleep(0.05)
        _run(ip_tool, "link", "set", "up", "dev", own_vcan)
        time.sleep(0.1)
        sent, ambiguous = sender.stop()
        time.sleep(0.03)
        seen = len(_heard(rx))
        assert sender._link_went_down
        assert (sent, ambiguous) == (seen, False) and seen >= 10, (sent, seen)
    finally:
        sender.close()
        rx.shutdown()


def _divergence(heard: list[Any], produced: list[Any], service: Service) -> str:
    """Where the frames heard on the bus and those the pipeline produced as sent part."""
    i = next((k for k, (m, f) in enumerate(zip(heard, produced)) if bytes(m.data) != f.data),
             min(len(heard), len(produced)))
    rows = [f"heard {len(heard)}, produced as sent {len(produced)}, first difference at {i}"]
    for k in range(max(0, i - 3), min(max(len(heard), len(produced)), i + 5)):
        h = f"{heard[k].timestamp:.6f} {bytes(heard[k].data).hex()}" if k < len(heard) else "-"
        p = f"{produced[k].timestamp_s:.6f} {produced[k].data.hex()}" if k < len(produced) else "-"
        rows.append(f"  {k}: heard {h} | produced {p}")
    stats = service.stats
    rows.append(f"kernel keep-alives {stats.kernel_keepalives}, pages {stats.kernel_pages}, "
                f"ambiguous {stats.kernel_ambiguous}; {service.status_line()}")
    return "\n".join(rows)


def test_idle_keepalives_from_the_kernel_are_the_pipelines_with_counters_in_step(
        tmp_path: Path, vcan_channel: str, make_bus: Any) -> None:
    """The daemon idle, then a burst of sensor frames, then idle again: on the bus every
    BRAKE_RATE frame and RTRATE_DIAG page the pipeline produced, once, in order, whoever
    sent it, and idle most of them from the kernel."""
    recorder = Recorder()
    service = _service(tmp_path, vcan_channel, recorder, kernel=True)
    ebs = make_bus(can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True},
                                {"can_id": DIAG_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
    # room for the whole run's frames, read only at its end (the default queue holds about
    # 250; root may go beyond rmem_max)
    try:
        ebs.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 1 << 22)
    except OSError:
        ebs.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    tx = make_bus()
    frames = stream(0.1, lambda t: 150.0 + 400.0 * t, lambda t: 1.0)
    with Running(service):
        time.sleep(0.6)
        for frame in frames:
            tx.send(_message(frame))
            time.sleep(0.0005)
        wait_until(lambda: len(recorder.received) >= len(frames), "all sensor frames")
        time.sleep(0.6)
    heard = []
    while (msg := ebs.recv(0.2)) is not None:
        heard.append(msg)
    seen = [m for m in heard if m.arbitration_id == RATE_ID]
    produced = [f for f, sent, _ in recorder.outputs if f.arbitration_id == RATE_ID and sent]
    assert [bytes(m.data) for m in seen] == [f.data for f in produced], _divergence(
        seen, produced, service)
    assert service.stats.kernel_keepalives > 60, service.status_line()
    pages = [m for m in heard if m.arbitration_id == DIAG_ID]
    produced_pages = [f for f, sent, _ in recorder.outputs if f.arbitration_id == DIAG_ID and sent]
    assert [bytes(m.data) for m in pages] == [f.data for f in produced_pages], _divergence(
        pages, produced_pages, service)
    assert service.stats.kernel_pages > 20, service.status_line()
    assert all(((b.data[6] - a.data[6]) & 0x0F) == 1 for a, b in itertools.pairwise(pages))
    page_gaps = sorted(b.timestamp - a.timestamp for a, b in itertools.pairwise(pages))
    assert page_gaps[len(page_gaps) // 2] == pytest.approx(0.020, abs=0.002), page_gaps
    # never a repeated alive counter (a frame withheld as late leaves a gap, as it should)
    counters = [m.data[6] & 0x0F for m in seen]
    assert all((b - a) % 16 for a, b in itertools.pairwise(counters)), service.status_line()
    # idle, the kernel keeps the 10 ms period (its timer stretches it by its latency)
    idle = [m.timestamp for m in seen if m.data[4] & 0x0F in (2, 3)]
    gaps = sorted(b - a for a, b in itertools.pairwise(idle) if b - a < 0.05)
    assert gaps[len(gaps) // 2] == pytest.approx(0.010, abs=0.001), gaps
