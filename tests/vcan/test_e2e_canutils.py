"""End to end on real SocketCAN with real clients: canplayer feeds ``rtrate run``, candump records.

Run with ``make test-vcan`` (inside the tools/vcan-vm VM where the host kernel has no CAN).

What is compared, and why it proves live == replay
---------------------------------------------------
``rtrate simulate`` writes a sensor log (paper scenario, 2 s, with the simulator's
unrelated vehicle traffic). ``canplayer`` plays it into the interface at its real pace while
``rtrate run`` (a subprocess with a temporary config: socketcan, the vcan interface, the
absolute DBC path) serves the interface. Two recorders listen on the same interface, both
``candump -L`` (C: under emulation a Python recorder would take the CPU the daemon needs):

* on the BRAKE_RATE and RTRATE_DIAG ids: what rtrate sent (the comparison's "live" side);
* on the PI/PD ids: the sensor frames exactly as the daemon received them. The kernel stamps
  a frame once (at netif_rx) and every socket gets that stamp; candump prints it cut to the
  microsecond, and the daemon cuts it the same way (``rtrate.daemon.rawcan.kernel_stamp_s``),
  so this recording carries the daemon's pipeline times bit for bit.

``rtrate replay RECEIVED.log --start T`` then runs the pipeline over the received frames,
starting its output clock at the ``T`` the daemon logged ("output clock started at T").
The daemon's pipeline saw exactly these inputs: ``start(T)`` and then one ``process(frame)``
per received frame in arrival order, plus idle-tick ``advance(now - hold_back)`` calls that
emit only what a later ``process`` would have emitted in the same order (the daemon's tick
rule). The pipeline is pure (time comes only from the frames and ``T``), so the frames rtrate
sent must be, byte for byte -- ids, values, statuses, alive counters and CRCs -- the replay's
output, followed only by what the idle ticks emitted after the last input (INVALID_INPUT
keep-alives, DIAG pages) and the NOT_AVAILABLE frame of the orderly stop. Byte equality of the
whole sequence (counters included) also proves no output frame was dropped or reordered, and
the decoded values (cantools, dbc/rtrate.dbc) are therefore equal as well.

T is logged to 1 us, and the output clock starts on its microsecond grid (rtrate.pipeline.clock),
so the logged T is the start itself. ``_replay_outputs`` still retries with starts within
+-0.5 us of the logged one should the first replay differ, and says so.

The tick rule holds while the kernel queues each frame within the hold-back (max_skew, 2 ms)
of its stamp. Beside a CPU-bound job on the host, a guest CPU can stall between the two:
the daemon then counts the frame as overtaken (its stop line; its log has the first one's
stamp). Where live and replay then differ, they are compared up to that stamp only and the
run is played again, LIVE_ATTEMPTS runs at most: the test fails if live and replay differ
anywhere else, or before the first such frame, or if no run kept the rule.

The flood variant plays the same log while cangen floods unrelated ids (29-bit ids, an
11-bit id equal to the low bits of PI's id, a 29-bit id one bit off PI's) at the frame rate
of a saturated 1 Mbit/s bus scaled like the sensor pace (SLOWDOWN, below): the daemon's
receive count, its accepted count, DIAG page 1 (RxSensorFrames, RxRejected, LostFrames) and
the replay equality must be unchanged. The flood starts after the daemon: python-can binds
its socket before it installs the receive filters (python-can issues #1413, #1708), so a
flood running while the daemon opens the bus puts a few unrelated frames into its queue;
the daemon hands them to the pipeline (its software id check is skipped for socketcan) and
their timestamps, older than the start, restart the pipeline's output clock.

Pace: inside tools/vcan-vm (software emulation) the daemon cannot keep up with 2,000 sensor
frames/s, so the log is played SLOWDOWN (default 8) times slower there; see ``_slowdown``.

The link test takes the interface down and up during a run and checks the candump record:
valid output before, INVALID_INPUT keep-alives, silence while down, the keep-alives again
after the daemon's reopen, valid output when the sensors return, DIAG_BusReopens = 1.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import re
import shutil
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from rtrate.config.model import load_config
from rtrate.pipeline.setup import SENSOR_RANGE_MARGIN
from tests.support.vcan import (
    CAN_EFF_FLAG,
    CAN_FRAME,
    DBC,
    DEGRADED,
    DIAG_DATA_ID,
    DIAG_ID,
    INVALID_INPUT,
    NOT_AVAILABLE,
    OUTPUT_IDS,
    PD_ID,
    PI_ID,
    RATE_DATA_ID,
    RATE_ID,
    SENSOR_IDS,
    VALID,
    Candump,
    DaemonProcess,
    Frame,
    can_tx_frames,
    diag_page,
    e2e_ok,
    open_raw,
    parse_candump,
    rate_status,
    rtrate_cmd,
    stop_figures,
    vcan_config,
    write_candump,
)

pytestmark = pytest.mark.vcan

# Emulated VMs are slow (Python start-up with numpy takes seconds): generous waits that
# only bound a failure.
START_TIMEOUT_S = 180.0
WAIT_S = 60.0


def _slowdown() -> float:
    """Pace of the sensor log: 1 = real time (1 kHz PI and PD), k = k times slower.

    ``$RTRATE_E2E_SLOWDOWN``; default 1 on a host whose kernel has CAN, 8 inside the
    tools/vcan-vm VM: under software emulation (qemu TCG) the daemon needs about twice the
    CPU of a bare raw-socket loop per sensor frame (bench/load_vcan.py), so at real pace it
    falls behind and sheds frames, and this comparison cannot hold. At a quarter of the
    pace it keeps up on a quiet machine, but not with another CPU-bound process beside the
    VM; at an eighth it keeps up with one (the margin CI needs on a shared machine). The
    log's timestamps are stretched by k and the config's max_skew_s, stale_timeout_s and
    shed_after_s with them,
    so the pipeline sees the same pairing and staleness.
    """
    text = os.environ.get("RTRATE_E2E_SLOWDOWN", "")
    if text:
        return float(text)
    return 8.0 if os.environ.get("RTRATE_VCAN_VM") == "1" else 1.0


SLOWDOWN = _slowdown()

def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        message = f"{name} not found (install can-utils)"
        if os.environ.get("RTRATE_VCAN_REQUIRE", "") not in ("", "0"):
            pytest.fail(message, pytrace=False)
        pytest.skip(message)
    return path


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.01)


def _stale_keepalive_after(path: Path, after_s: float) -> bool:
    """True once candump's record at ``path`` holds an INVALID_INPUT BRAKE_RATE frame stamped
    after ``after_s`` (candump flushes its file in blocks: this may lag a little)."""
    frames, _ = parse_candump(path)
    return any(f.can_id == RATE_ID and f.t > after_s and rate_status(f.data) == INVALID_INPUT
               for f in frames)


def write_config(path: Path, iface: str) -> Path:
    """The bundled config on socketcan/``iface`` with the absolute DBC path.

    ``timing.timestamp_jump_s`` goes from 1 to 5 s: the pipeline restarts when a frame comes
    more than that after the previous one (or the start); in an emulated VM the first frame
    may come more than 1 s after the daemon's start, and although ``replay --start`` sends
    the idle ticks' keep-alives through such a gap as the daemon does, the frames due within
    the hold-back before the restarting frame depend on the loop's timing there. ``max_skew_s`` and
    ``stale_timeout_s`` are multiplied by SLOWDOWN, as the log's time is, and so is the
    daemon's ``shed_after_s``. Nothing else changes.
    """
    return vcan_config(path, iface, scale=SLOWDOWN, settings={
        "timestamp_jump_s": "5.0", "shed_after_s": repr(0.1 * SLOWDOWN)})


def canplayer(log: Path, iface: str) -> subprocess.CompletedProcess[str]:
    """Play ``log`` (recorded on can0) into ``iface`` at its real pace; wait for the end."""
    return subprocess.run([_tool("canplayer"), "-I", str(log), f"{iface}=can0"],
                          capture_output=True, text=True, timeout=WAIT_S, check=False)


@contextlib.contextmanager
def flood(iface: str) -> Iterator[None]:
    """cangen floods of unrelated ids: 5,000/SLOWDOWN frames/s nominal (at SLOWDOWN 1 the
    frame rate of a saturated 1 Mbit/s bus, scaled like the sensor pace otherwise).

    29-bit ids counting up from 0 (4 per burst), the 11-bit id 0x080 (PI_SENSOR's low 11
    bits) and the 29-bit id 0x1CFF5080 (PI_SENSOR's with bit 28 set), 8 random bytes. The
    generators run at nice 19: they stand for other ECUs on the bus, whose traffic costs the
    gateway interrupt time but none of its processes' CPU time.
    """
    cangen = _tool("cangen")
    k = SLOWDOWN
    specs = (["-e", "-I", "i", "-c", "4", "-g", f"{k:g}"],
             ["-I", "080", "-c", "1", "-g", f"{2 * k:g}"],
             ["-e", "-I", "1CFF5080", "-c", "1", "-g", f"{2 * k:g}"])
    nice = shutil.which("nice")
    prefix = [nice, "-n", "19"] if nice else []
    procs = [subprocess.Popen([*prefix, cangen, iface, "-L", "8", "-D", "r", "-i", *spec],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for spec in specs]
    try:
        time.sleep(0.2)
        for proc in procs:
            assert proc.poll() is None, f"cangen failed: {proc.communicate()[1]!r}"
        yield
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=10)


# -- fixtures -----------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorLog:
    path: Path  # the simulator's log, timestamps stretched by SLOWDOWN
    sensor_frames: int
    lines: list[str]  # its lines


@pytest.fixture(scope="module")
def sensor_log(tmp_path_factory: pytest.TempPathFactory) -> SensorLog:
    """``rtrate simulate`` of the paper scenario (2 s, PI/PD at 1 kHz, unrelated traffic)."""
    out = tmp_path_factory.mktemp("e2e-sim")
    log = out / "paper.log"
    proc = subprocess.run([*rtrate_cmd(), "simulate", "--scenario", "paper", "--seed", "3",
                           "--output", str(log), "--truth", str(out / "truth.csv")],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    frames, _ = parse_candump(log)
    sensor = sum(1 for f in frames if f.can_id in SENSOR_IDS)
    assert sensor > 3000, f"unexpected simulator log: {sensor} sensor frames"
    t0 = frames[0].t
    lines = []
    for line in log.read_text(encoding="ascii").splitlines():
        stamp, _, rest = line.partition(" ")
        if stamp.startswith("("):
            lines.append(f"({t0 + (float(stamp[1:-1]) - t0) * SLOWDOWN:017.6f}) {rest}")
    paced = out / "paced.log"
    paced.write_text("".join(line + "\n" for line in lines), encoding="ascii")
    return SensorLog(paced, sensor, lines)


# -- the comparison -----------------------------------------------------------------------
@dataclass
class Replay:
    frames: list[Frame]
    sensor_frames: int
    accepted: int
    unpaired: int  # PD samples with no PI sample within max_skew: no BRAKE_RATE frame
    estimates: int  # CSV rows with a p_d: BRAKE_RATE frames caused by a PD sample
    start_s: float
    summary: str


REPLAY_SUMMARY = re.compile(r"sensor frames\s+(\d+) \((\d+) accepted\)")
REPLAY_UNPAIRED = re.compile(r"unpaired_pd\s+(\d+)")


def _run_replay(received: Path, config: Path, start: str, out: Path) -> Replay:
    csv = out.with_suffix(".csv")
    proc = subprocess.run([*rtrate_cmd(), "replay", str(received), "--config", str(config),
                           "--start", start, "--output", str(out), "--csv", str(csv)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    match = REPLAY_SUMMARY.search(proc.stdout)
    assert match, proc.stdout
    unpaired = REPLAY_UNPAIRED.search(proc.stdout)
    frames, other = parse_candump(out)
    assert not other, other
    rows = csv.read_text(encoding="ascii").splitlines()[1:]
    estimates = sum(1 for row in rows if row.split(",")[2])  # p_d_kpa set: caused by a PD
    return Replay(frames, int(match.group(1)), int(match.group(2)),
                  int(unpaired.group(1)) if unpaired else 0, estimates, float(start), proc.stdout)


def _pipeline_outputs(received: list[Frame], start_s: float, config: Path) -> list[tuple[int, bytes]]:
    """The outputs of rtrate's pipeline for ``received`` from ``start_s`` (replay's loop)."""
    from rtrate.config.model import load_config
    from rtrate.pipeline.pipeline import Pipeline
    from rtrate.values import CanFrame

    pipeline = Pipeline(load_config(config))
    out = pipeline.start(start_s)
    for f in received:
        out.extend(pipeline.process(CanFrame(f.t, f.can_id, f.data, True, "can0")))
    return [(o.arbitration_id, o.data) for o in out]


def _replay_outputs(received: list[Frame], received_log: Path, start_text: str, config: Path,
                    live: list[Frame], tmp: Path) -> Replay:
    """``rtrate replay --start T`` of the received frames; on a mismatch at the logged
    (1 us) start, the start within +-0.5 us for which the pipeline reproduces the live output
    (the order of a periodic frame due within 1 us of a frame's timestamp depends on it)."""
    replay = _run_replay(received_log, config, start_text, tmp / "replay.log")
    if _match(live, replay.frames) is not None:
        return replay
    logged = float(start_text)
    for step in (1, -1, 2, -2, 3, -3, 4, -4, 5, -5):
        start = logged + step * 1e-7
        keys = _pipeline_outputs(received, start, config)
        if _match(live, [Frame(0.0, can_id, data) for can_id, data in keys]) is not None:
            print(f"live output matched with the start at {step * 0.1:+.1f} us from the logged "
                  f"{start_text} (the daemon logs its start rounded to 1 us)")
            return _run_replay(received_log, config, repr(start), tmp / "replay.log")
    return replay


def _same(live: Frame, replay: Frame) -> bool:
    """The same frame; for DIAG page 4 (the live daemon's real-time counters, which replay
    cannot know: 0 there) the same page and alive counter."""
    if live.can_id == replay.can_id == DIAG_ID and diag_page(live.data) == 4:
        return diag_page(replay.data) == 4 and live.data[6] == replay.data[6]
    return live.key == replay.key


def _match_message(live: list[Frame], replay: list[Frame]) -> tuple[int, list[Frame]] | None:
    """One message's live frames against replay's, in order: (live frames matched, replay
    frames the daemon withheld), or None at the first difference. Only VALID or DEGRADED
    BRAKE_RATE frames may be missing from live: the ones the daemon did not send because
    their inputs were older than the stale timeout when they were due (it counts them as
    late); everything it sent is the replay's frame, byte for byte."""
    i, withheld = 0, []
    for frame in replay:
        if i < len(live) and _same(live[i], frame):
            i += 1
        elif frame.can_id == RATE_ID and rate_status(frame.data) in (VALID, DEGRADED):
            withheld.append(frame)
        else:
            return None
    return i, withheld


def _by_message(frames: list[Frame]) -> dict[int, list[Frame]]:
    out: dict[int, list[Frame]] = {}
    for frame in frames:
        out.setdefault(frame.can_id, []).append(frame)
    return out


def _match(live: list[Frame], replay: list[Frame]
           ) -> tuple[list[Frame], list[Frame], list[Frame]] | None:
    """Live against replay message by message (:func:`_match_message`): (the live frames
    matched, the replay frames withheld, the live frames after replay's last), or None.

    Within a message the order is replay's; between messages it may differ: idle, the
    kernel sends the BRAKE_RATE keep-alives on its own timer while the loop sends the
    RTRATE_DIAG pages (rtrate.daemon.bcm), and each receiver checks each message's alive
    counter on its own."""
    live_by, replay_by = _by_message(live), _by_message(replay)
    counts: dict[int, int] = {}
    withheld: list[Frame] = []
    for can_id in live_by.keys() | replay_by.keys():
        result = _match_message(live_by.get(can_id, []), replay_by.get(can_id, []))
        if result is None:
            return None
        counts[can_id], held = result
        withheld += held
    matched: list[Frame] = []
    tail: list[Frame] = []
    for frame in live:
        if counts.get(frame.can_id, 0) > 0:
            counts[frame.can_id] -= 1
            matched.append(frame)
        else:
            tail.append(frame)
    return matched, withheld, tail


def _first_difference(live: list[Frame], replay: list[Frame], log: str = "") -> str:
    """Where :func:`_match` fails: the message, the frames around it on both sides, the log."""
    live_by, replay_by = _by_message(live), _by_message(replay)
    for can_id in sorted(live_by.keys() | replay_by.keys()):
        lives, replays = live_by.get(can_id, []), replay_by.get(can_id, [])
        if _match_message(lives, replays) is not None:
            continue
        i = j = 0
        skip: int | None = None  # the first replay frame taken as withheld
        skip_i = 0
        while j < len(replays):
            if i < len(lives) and _same(lives[i], replays[j]):
                i += 1
            elif not (can_id == RATE_ID and rate_status(replays[j].data) in (VALID, DEGRADED)):
                break
            elif skip is None:
                skip, skip_i = j, i
            j += 1
        lo_i, lo_j = max(0, i - 4), max(0, j - 4)

        def rows(side: str, frames: list[Frame]) -> list[str]:
            return [f"  {side} {f.can_id:08X}#{f.data.hex()}  t={f.t:.6f}" for f in frames]

        # (where live first parts from replay: a withheld frame, or the first of a shift)
        first = [] if skip is None else (
            [f"the first replay frame taken as withheld is {skip}, at live frame {skip_i}:"]
            + rows("live  ", lives[max(0, skip_i - 4):skip_i + 4])
            + rows("replay", replays[max(0, skip - 4):skip + 4]))
        return "\n".join(
            [(f"{can_id:08X}: live frame {i} of {len(lives)} does not follow replay frame {j} "
             f"of {len(replays)}:")]
            + rows("live  ", lives[lo_i:i + 4]) + rows("replay", replays[lo_j:j + 4])
            + first + ([log] if log else []))
    return "no difference"


def _losses(live: list[Frame], received: list[Frame], log: str) -> str:
    """When the daemon lost frames: DIAG page 1 per 100 ms against what the bus carried."""
    rows = []
    prev_rx = prev_lost = None
    for f in live:
        if f.can_id != DIAG_ID or diag_page(f.data) != 1:
            continue
        rx, lost = f.data[1] | f.data[2] << 8, f.data[5]
        on_bus = sum(1 for r in received if r.t <= f.t)
        if prev_rx is not None and (rx - prev_rx, lost - prev_lost) != (0, 0):
            rows.append(f"  t={f.t:.3f} RxSensorFrames {rx} (+{rx - prev_rx}) LostFrames {lost} "
                        f"on the bus so far {on_bus}")
        prev_rx, prev_lost = rx, lost
    return (f"the daemon lost sensor frames (kernel receive queue overflow: it did not keep "
            f"up):\n{log}\nDIAG page 1 over the run:\n" + "\n".join(rows[-60:]))


def _decode(db: Any, frames: list[Frame]) -> list[dict[str, Any]]:
    return [db.decode_message(f.can_id, f.data, decode_choices=False) for f in frames]


def _check_e2e(frames: list[Frame], withheld: int = 0) -> None:
    """CRCs right and alive counters +1 mod 16 per message: nothing altered, and nothing lost
    but the ``withheld`` BRAKE_RATE frames (late estimates the daemon counted)."""
    for can_id, data_id in ((RATE_ID, RATE_DATA_ID), (DIAG_ID, DIAG_DATA_ID)):
        mine = [f for f in frames if f.can_id == can_id]
        assert mine, f"no {can_id:08X} frames"
        assert all(e2e_ok(f.data, data_id) for f in mine), f"CRC error in {can_id:08X}"
        counters = [f.data[6] & 0x0F for f in mine]
        missing = sum((b - a - 1) % 16 for a, b in itertools.pairwise(counters))
        expected = withheld if can_id == RATE_ID else 0
        assert missing <= expected, f"{can_id:08X}: {missing} frames missing by their alive " \
            f"counters, {expected} withheld by the daemon (frames lost?)"


def _last_diag(frames: list[Frame], db: Any, page: int) -> dict[str, Any]:
    pages = [f for f in frames if f.can_id == DIAG_ID and diag_page(f.data) == page]
    assert pages, f"no DIAG page {page}"
    return db.decode_message(DIAG_ID, pages[-1].data, decode_choices=False)


class _Rerun(Exception):
    """A run whose bus did not behave as the comparison needs it to: play again."""


class _Overtaken(_Rerun):
    """The daemon counted frames the kernel queued after a tick had sent a periodic frame
    due after their stamps (rtrate.daemon.service, the tick rule): replay, which has only
    the stamps, cannot reproduce what it sent from there."""


class _Reordered(_Rerun):
    """The bus delivered canplayer's sensor frames in another order than it played them,
    to candump and to the daemon alike (seen twice beside two CPU hogs, as DIAG_LostFrames
    2 and one counter_jump: one swapped pair of one message). Live still equals replay of
    what was received; but the counts this test expects of the log as played (no frame
    lost, one estimate per paired PD frame) do not hold for that order."""


def _order_difference(played: list[Frame], received: list[Frame]) -> str | None:
    """Where ``received`` (all of ``played``'s frames) first parts from ``played``'s order:
    the received frames around it with their times from the first and alive counters."""
    i = next((k for k, (a, b) in enumerate(zip(played, received)) if a.key != b.key), None)
    if i is None:
        return None
    near = [(round(f.t - received[0].t, 6), f"{f.can_id:08X}", f.data[6] & 0x0F)
            for f in received[max(0, i - 2):i + 3]]
    moved = next((k for k in range(i + 1, len(played)) if played[k].key == received[i].key), -1)
    return (f"received frame {i} is played frame {moved}; received around it (s after the "
            f"first, id, alive counter): {near}")


# runs of the live == replay tests: one more each time the daemon says the kernel queued a
# frame behind a tick (a CPU stalled between stamping and queueing: a loaded host)
LIVE_ATTEMPTS = 3
_OVERTAKEN_AT = re.compile(r"frame\(s\) stamped (\d+\.\d+) reached the loop")


def _live_runs(sensor_log: SensorLog, iface: str, tmp_path: Path, *, with_flood: bool) -> None:
    """:func:`_live_run` until the tick rule held through a run, at most LIVE_ATTEMPTS times."""
    reasons = []
    for attempt in range(1, LIVE_ATTEMPTS + 1):
        run_dir = tmp_path / f"run{attempt}"
        run_dir.mkdir()
        try:
            _live_run(sensor_log, iface, run_dir, with_flood=with_flood)
            return
        except _Rerun as err:
            reasons.append(str(err))
            print(f"\nrun {attempt}: {err}")
    pytest.fail(f"in each of {LIVE_ATTEMPTS} runs the bus did not carry what the comparison "
                f"needs: " + "; ".join(reasons))


def _live_run(sensor_log: SensorLog, iface: str, tmp_path: Path, *, with_flood: bool) -> None:
    import cantools

    db = cantools.database.load_file(str(DBC))
    config = write_config(tmp_path / "rtrate.yaml", iface)
    out_dump = Candump(iface, OUTPUT_IDS, tmp_path / "live_out.log", tool=_tool("candump"))
    in_dump = Candump(iface, SENSOR_IDS, tmp_path / "live_in_candump.log",
                      tool=_tool("candump"))
    daemon: DaemonProcess | None = None
    try:
        daemon = DaemonProcess(config, cwd=tmp_path, timeout_s=START_TIMEOUT_S)
        # The flood starts once the daemon is up: python-can binds its socket before it sets
        # the receive filters, so frames sent in between reach the daemon unfiltered (a few
        # of a flood; see the module docstring) -- that open-time race is not this test's.
        with flood(iface) if with_flood else contextlib.nullcontext():
            tx_before, play_start = can_tx_frames(), time.monotonic()
            played = canplayer(sensor_log.path, iface)
            assert played.returncode == 0, played.stderr
            tx_after, play_s = can_tx_frames(), time.monotonic() - play_start
            end = time.time()
        # The daemon has handled the last input once its stale keep-alive is out.
        wait_until(lambda: _stale_keepalive_after(out_dump.path, end),
                   "the INVALID_INPUT keep-alive after the last sensor frame")
        time.sleep(0.1)
        rc = daemon.stop()
    finally:
        if daemon is not None:
            daemon.stop()
        live, live_other = out_dump.stop()
        received, in_other = in_dump.stop()
    log = daemon.log()
    assert rc == 0, f"rtrate run exited {rc}:\n{log}"
    # no DROPCOUNT (a recorder lost frames), no errors
    assert not live_other and not in_other, (live_other, in_other)
    assert len(received) == sensor_log.sensor_frames, "canplayer did not deliver every frame"

    # The daemon received exactly the sensor frames: the kernel filters kept the rest out
    # (the simulator's unrelated traffic and, with_flood, cangen's), and it lost none.
    stopped = stop_figures(log)
    assert stopped, log
    assert int(stopped["rx"]) == len(received), _losses(live, received, log)
    assert int(stopped["dropped"]) == 0 and int(stopped["bus"]) == 0, log
    assert int(stopped["tx"]) == len(live), "candump did not record every frame rtrate sent"

    received_log = tmp_path / "received.log"
    write_candump(received_log, received, "can0")
    start_text = daemon.start_text
    # More than shed_after_s behind, the daemon skips frames unprocessed: then its state is
    # no longer replay's, and this comparison cannot hold (the frames it sent were all
    # fresh, but that is another test's point).
    assert int(stopped["shed"]) == 0, f"the daemon fell behind and shed frames:\n{log}"
    replay = _replay_outputs(received, received_log, start_text, config, live, tmp_path)
    matched = _match(live, replay.frames)
    overtaken = int(stopped["overtaken"])
    if overtaken and (matched is None or len(matched[1]) != int(stopped["late"])):
        # live parted from replay where the daemon said it might: up to the first frame it
        # counted, the two are still the same (what the bus carried after it is the tail)
        first = _OVERTAKEN_AT.search(log)
        assert first is not None, log
        before = [f for f in replay.frames if f.t < float(first.group(1))]
        head = _match(live, before)
        assert head is not None, _first_difference(live, before, log)
        assert len(head[1]) <= int(stopped["late"]), (
            f"{len(head[1])} VALID frames missing before {first.group(1)}, {stopped['late']} late")
        raise _Overtaken(f"{overtaken} frames came after a tick that had sent a periodic "
                         f"frame due after their stamps, the first stamped {first.group(1)}; "
                         f"live equals replay's {len(before)} frames before it")
    assert matched is not None, _first_difference(live, replay.frames, log)
    matched_live, withheld, tail = matched
    # (on a failure: when the unmatched frames lie, what the bus carried after replay's
    # last frame, and the daemon's log: under a CPU hog beside the VM this failed once)
    assert len(withheld) == int(stopped["late"]), (
        f"{len(withheld)} VALID/DEGRADED frames of replay not on the bus, {stopped['late']} "
        f"counted late; unmatched at {[round(f.t - live[0].t, 4) for f in withheld[:8]]} .. "
        f"{[round(f.t - live[0].t, 4) for f in withheld[-3:]]} s after the first frame on "
        f"the bus; {len(tail)} frames after replay's last; stop line {stopped}; log:\n{log}")
    sent = [f for f in replay.frames if f not in withheld]
    # The same, decoded with cantools: values and statuses, frame by frame (DIAG page 4,
    # the daemon's own real-time counters, is 0 in replay: checked against its stop line).
    def common(frames: list[Frame]) -> list[Frame]:
        return [f for f in frames if not (f.can_id == DIAG_ID and diag_page(f.data) == 4)]

    def decoded(frames: list[Frame]) -> dict[int, list[dict[str, Any]]]:
        return {can_id: _decode(db, mine) for can_id, mine in _by_message(common(frames)).items()}

    assert decoded(matched_live) == decoded(sent)
    behind = _last_diag(live, db, 4)
    assert (behind["DIAG_TxLate"], behind["DIAG_RxShed"], behind["DIAG_RxOverflow"]) == (
        int(stopped["late"]) % 250, int(stopped["shed"]) % 64000, 0), (behind, stopped)

    assert tail and tail[-1].can_id == RATE_ID and rate_status(tail[-1].data) == NOT_AVAILABLE
    assert {rate_status(f.data) for f in tail[:-1] if f.can_id == RATE_ID} == {INVALID_INPUT}
    _check_e2e(live, len(withheld))

    # The counts below are those of the log in the order canplayer played it.
    as_played = [f for f in parse_candump(sensor_log.path)[0] if f.can_id in SENSOR_IDS]
    reordered = _order_difference(as_played, received)
    if reordered is not None:
        raise _Reordered(f"live equals replay of the {len(received)} sensor frames received, "
                         f"but not in the order played: {reordered}")

    # One BRAKE_RATE frame per PD sample (paired with a PI sample within max_skew).
    statuses = Counter(rate_status(f.data) for f in live if f.can_id == RATE_ID)
    pd_frames = sum(1 for f in received if f.can_id == PD_ID)
    # ... except those beyond the differential sensor's range (a valve-opening spike): rejected
    device = load_config(config).device
    widen_kpa = (1 + SENSOR_RANGE_MARGIN) / 1e3
    beyond_pd = sum(1 for f in received if f.can_id == PD_ID and abs(db.decode_message(
        PD_ID, f.data)["PD_Pressure"]) > device.pd_full_scale_pa * widen_kpa + 1e-9)
    beyond_pi = sum(1 for f in received if f.can_id == PI_ID and db.decode_message(
        PI_ID, f.data)["PI_Pressure"] > device.pi_max_pa * widen_kpa + 1e-9)
    assert replay.estimates == pd_frames - replay.unpaired - beyond_pd, replay.summary
    assert statuses[VALID] + statuses[DEGRADED] > pd_frames // 2, statuses
    assert int(stopped["ok"]) == replay.accepted
    assert replay.sensor_frames == len(received)
    rx = _last_diag(live, db, 1)
    assert rx["DIAG_RxSensorFrames"] == replay.accepted % 64000
    assert rx["DIAG_LostFrames"] == 0 and rx["DIAG_RxRejected"] == beyond_pi + beyond_pd
    bus_rate = ""
    if tx_before is not None and tx_after is not None:
        bus_rate = f"; {(tx_after - tx_before) / play_s:.0f} frames/s on the bus while playing"
    print(f"\nlive == replay{' under a flood' if with_flood else ''}: {len(matched_live)} frames; "
          f"{replay.estimates} BRAKE_RATE estimates for {pd_frames} PD frames ({replay.unpaired} "
          f"unpaired); {len(withheld)} estimates withheld as late; statuses "
          f"{dict(sorted(statuses.items()))}; tail {len(tail)}; pace 1/{SLOWDOWN:g}; "
          f"first sensor frame {received[0].t - replay.start_s:.3f} s after the start{bus_rate}; "
          f"{overtaken} frames overtaken by a tick")


# -- the tests ----------------------------------------------------------------------------
def test_canplayer_into_rtrate_run_equals_replay_of_the_received_frames(
        sensor_log: SensorLog, vcan_channel: str, tmp_path: Path) -> None:
    _live_runs(sensor_log, vcan_channel, tmp_path, with_flood=False)


def test_flood_of_unrelated_ids_is_kept_out_and_changes_nothing(
        sensor_log: SensorLog, vcan_channel: str, tmp_path: Path) -> None:
    _live_runs(sensor_log, vcan_channel, tmp_path, with_flood=True)


def test_link_down_and_up_during_a_run_is_survived(
        sensor_log: SensorLog, vcan_channel: str, tmp_path: Path, ip_tool: str) -> None:
    import cantools

    ip = ip_tool
    db = cantools.database.load_file(str(DBC))
    iface = vcan_channel
    # The log in two parts: canplayer ends at ENETDOWN, so it plays one before, one after.
    frames_lines = [ln for ln in sensor_log.lines if ln.startswith("(")]
    t0 = float(frames_lines[0].split()[0][1:-1])
    part1, part2 = tmp_path / "part1.log", tmp_path / "part2.log"
    part1.write_text("".join(ln + "\n" for ln in frames_lines
                             if float(ln.split()[0][1:-1]) < t0 + 0.6 * SLOWDOWN), encoding="ascii")
    part2.write_text("".join(ln + "\n" for ln in frames_lines
                             if float(ln.split()[0][1:-1]) >= t0 + 0.6 * SLOWDOWN), encoding="ascii")
    config = write_config(tmp_path / "rtrate.yaml", iface)
    dump = Candump(iface, OUTPUT_IDS, tmp_path / "live_out.log", tool=_tool("candump"))
    daemon: DaemonProcess | None = None
    marks: dict[str, float] = {}
    try:
        daemon = DaemonProcess(config, cwd=tmp_path, timeout_s=START_TIMEOUT_S)
        assert canplayer(part1, iface).returncode == 0
        time.sleep(0.3)  # the inputs go stale: INVALID_INPUT keep-alives every 10 ms
        marks["down_start"] = time.time()
        subprocess.run([ip, "link", "set", "down", "dev", iface], check=True, timeout=30)
        marks["down_done"] = time.time()
        try:
            daemon.wait_for(re.compile(r"CAN bus fault: .*bus closed"))
            time.sleep(0.6)  # reopen attempts fail while down, backing off
        finally:
            marks["up_start"] = time.time()
            subprocess.run([ip, "link", "set", "up", "dev", iface], check=True, timeout=30)
        daemon.wait_for(re.compile(r"CAN bus \S+ reopened after"))
        marks["reopened"] = time.time()
        time.sleep(0.3)  # keep-alives again
        marks["part2"] = time.time()
        assert canplayer(part2, iface).returncode == 0
        time.sleep(0.2)
        rc = daemon.stop()
    finally:
        if daemon is not None:
            daemon.stop()
        subprocess.run([ip, "link", "set", "up", "dev", iface], check=False, timeout=30)
        live, other = dump.stop()
    log = daemon.log()
    assert rc == 0, log
    assert not other, other
    assert "CAN bus fault" in log  # the daemon saw the interface go down

    rate = [f for f in live if f.can_id == RATE_ID]
    before = [f for f in live if f.t < marks["down_start"]]
    during = [f for f in live if marks["down_done"] < f.t < marks["up_start"]]
    after = [f for f in live if f.t > marks["up_start"]]
    s_before = [rate_status(f.data) for f in before if f.can_id == RATE_ID]
    assert VALID in s_before and s_before[-1] == INVALID_INPUT, s_before[-5:]
    assert s_before.count(INVALID_INPUT) >= 10, "keep-alives every 10 ms once the inputs are stale"
    assert not during, f"{len(during)} frames on the bus while the interface was down"
    resumed = [rate_status(f.data) for f in after if f.can_id == RATE_ID and f.t < marks["part2"]]
    assert len(resumed) >= 10 and set(resumed) == {INVALID_INPUT}, resumed
    gap = after[0].t - before[-1].t
    assert gap > marks["up_start"] - marks["down_done"], gap
    later = [rate_status(f.data) for f in after if f.can_id == RATE_ID and f.t >= marks["part2"]]
    assert VALID in later and later[-1] == NOT_AVAILABLE, later[-5:]
    stopped = stop_figures(log)
    assert stopped, log
    # E2E intact on each side; the frames produced while down were dropped (counter gap).
    for part in (before, after):
        _check_e2e(part, int(stopped["late"]))
    bus = _last_diag(live, db, 2)
    assert bus["DIAG_BusReopens"] == 1 and bus["DIAG_TxDropped"] >= 1, bus
    assert int(stopped["reopens"]) == 1 and int(stopped["bus"]) >= 1, log
    # A frame whose write the kernel accepted just as the link went down is counted as sent
    # but never looped back to candump: at most that one frame may be missing.
    # (on a failure: where the alive counter on the bus skips, and what the daemon logged
    # about the link and its kernel keep-alives)
    skips = [(round(a.t - marks["down_start"], 4), a.data[6] & 0x0F, b.data[6] & 0x0F)
             for a, b in itertools.pairwise(rate) if (b.data[6] - a.data[6]) % 16 != 1]
    notes = [line for line in log.splitlines()
             if re.search(r"kernel|fault|reopen|late|stopped", line)]
    assert 0 <= int(stopped["tx"]) - len(live) <= 1, (
        f"candump recorded {len(live)} of the {stopped['tx']} frames rtrate sent; marks "
        f"{ {k: round(v - marks['down_start'], 4) for k, v in marks.items()} }; BRAKE_RATE "
        f"counter skips (s after down, from, to) {skips}; log:\n" + "\n".join(notes[-40:]))
    print(f"link down {marks['up_start'] - marks['down_done']:.2f} s; reopened "
          f"{marks['reopened'] - marks['up_start']:.2f} s after up; {len(rate)} BRAKE_RATE "
          f"frames ({len(before)} frames before, {len(after)} after); silent on the bus for "
          f"{gap:.2f} s; tx dropped while down {stopped['dropped']}")


def test_kernel_receive_queue_drops_are_counted_exactly(vcan_channel: str, tmp_path: Path) -> None:
    """The daemon stopped (SIGSTOP) while 5,000 sensor frames arrive: its socket's receive
    queue overflows; once it runs again (and a few more frames carry the kernel's count),
    kernel drops (SO_RXQ_OVFL) + frames it read = frames sent, in its log and stop line."""
    iface = vcan_channel
    config = write_config(tmp_path / "rtrate.yaml", iface)
    daemon = DaemonProcess(config, cwd=tmp_path, timeout_s=START_TIMEOUT_S)
    sent = 0
    try:
        daemon.signal(signal.SIGSTOP)
        sock = open_raw(iface)
        try:
            payload = CAN_FRAME.pack(PI_ID | CAN_EFF_FLAG, 8, bytes(8))
            for _ in range(5000):
                try:
                    sock.send(payload)
                    sent += 1
                except OSError as err:  # ENOBUFS: this sender's own queue; not sent
                    if err.errno != errno.ENOBUFS:
                        raise
                    time.sleep(0.001)
        finally:
            sock.close()
        daemon.signal(signal.SIGCONT)
        time.sleep(2.0)  # it reads what was queued
        # the kernel attaches its running drop count to the frames it queues after the
        # drops (SO_RXQ_OVFL), so the daemon learns of them with the next frames
        sock = open_raw(iface)
        try:
            for _ in range(20):
                sock.send(payload)
                sent += 1
                time.sleep(0.01)
        finally:
            sock.close()
        daemon.wait_for(re.compile(r"the kernel dropped \d+ received frames"), WAIT_S)
        time.sleep(1.0)
        rc = daemon.stop()
    finally:
        daemon.signal(signal.SIGCONT)
        daemon.stop()
    log = daemon.log()
    assert rc == 0, log
    figures = stop_figures(log)
    assert figures, log
    assert int(figures["kernel_drops"]) > 0, log
    assert int(figures["kernel_drops"]) + int(figures["rx"]) == sent, (sent, figures)
    print(f"\n{sent} frames sent while stopped: {figures['rx']} read, "
          f"{figures['kernel_drops']} dropped by the kernel, {figures['shed']} shed")
