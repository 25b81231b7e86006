"""The live daemon in this process on python-can's virtual bus, watched through its real socket.

A replayer thread puts a simulated drive's frames on another virtual Bus of the same channel,
in steps of 0.1 s of log. The daemon's clock is the test's :class:`StepClock`: it reads the
time of the step being sent and moves only when the replayer moves it, after the daemon
has taken every frame sent so far. So the daemon sees the drive at its own pace whatever
the machine's load, no fix can overtake a frame still on its way, and nothing in the logic
depends on the wall clock. A client on the Unix socket sends ``?WATCH`` and collects the
TPVs. Every wait is bounded (``TIMEOUT_S`` of wall time); nothing asserts on wall time.
The tests with gpsfake, an NMEA FIFO or a wall-paced sender keep the real clock: gpsfake
and the kernel pace those in real time, outside the test's hands.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import itertools
import json
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from helpers import CALIBRATION_KEYS, free_port, gpsfake, reference_config

from whonetd.config import CanConfig, load_config
from whonetd.core.pipeline import Outage
from whonetd.run.app import build_pipeline
from whonetd.run.daemon import STATE_KEY, Daemon, DaemonOptions
from whonetd.shell import state
from whonetd.shell.backoff import Backoff
from whonetd.shell.live import LiveBus, bus_factory, bus_filters
from whonetd.sim import Drive, simulate

TIMEOUT_S = 30.0  # bound on every wait (wall-clock seconds)
GNSS_IDS = (0x3C0, 0x3C1)
STEP_S = 0.1  # log seconds the replayer sends before it waits for the daemon
#: The daemon's latency margin on the test clock: over one step, so the tick never emits a
#: fix past a frame of the step being delivered.
MARGIN_S = 0.3
#: The margin of the tests on the real clock (gpsfake, NMEA FIFO, wall-paced senders): a
#: frame can sit in the reader's queue that long on a loaded machine.
WALL_MARGIN_S = 2.0


class StepClock:
    """The test's clock: UNIX seconds that move only when set; ``monotonic`` never steps back."""

    def __init__(self, t: float = 1_765_533_600.0) -> None:
        self.t = t
        self.mono = 0.0

    def __call__(self) -> float:
        return self.t

    def monotonic(self) -> float:
        """Seconds for intervals (saves, uptime): the forward moves of the clock summed."""
        return self.mono

    def set(self, t: float) -> None:
        """Move to ``t``; a move back (the clock set back) leaves ``monotonic`` where it was."""
        self.mono += max(0.0, t - self.t)
        self.t = t


Frame = tuple[float, int, bytes]  # seconds since the log's first frame, ID, data


def drive_frames(drive: Drive, without: tuple[int, ...] = ()) -> list[Frame]:
    """The simulated drive's frames, optionally without some IDs (e.g. GNSS)."""
    f = drive.frames
    return [
        (float(t), int(i), bytes(d))
        for t, i, d in zip(f.t_s, f.ids, f.data, strict=True)
        if int(i) not in without
    ]


class Replayer(threading.Thread):
    """Sends frames on a virtual channel stamped ``base + t``, one step of the clock at a time.

    Before each step the clock is set to the step's end; after it the replayer waits until
    the daemon has taken every frame sent (``taken``), then moves on. After the last frame the
    clock runs ``tail_s`` further in silence so the tick emits the last fixes.
    """

    def __init__(
        self,
        channel: str,
        frames: list[Frame],
        clock: StepClock,
        base: float,
        daemon: Daemon,
        step: tuple[float, float] | None = None,
        tail_s: float = 1.0,
    ) -> None:
        super().__init__(name="replayer", daemon=True)
        self.channel, self.frames, self.clock, self.base = channel, frames, clock, base
        self.daemon = daemon
        self.step = step  # (log time, seconds): set the shared clock back by then
        self.tail_s = tail_s
        self.halt = threading.Event()
        self.sent = 0
        self.error: str | None = None

    def _wait(self, done: Callable[[], bool], what: str) -> bool:
        """Wait until ``done()``; False on a halt, and with ``error`` after TIMEOUT_S."""
        deadline = time.monotonic() + TIMEOUT_S
        while not done():
            if self.halt.is_set():
                return False
            if time.monotonic() > deadline:
                self.error = f"gave up waiting for {what} ({self.sent} frames sent)"
                return False
            time.sleep(0.001)
        return True

    def _taken(self) -> bool:
        """The daemon has decoded every frame sent (its decoder outlives a clock step)."""
        return self.daemon.pipeline.decoder.counters.frames >= self.sent

    def _emitted(self) -> bool:
        """The daemon has published its fixes up to the clock's now less the margin."""
        latest = self.daemon.pipeline.latest
        return latest is not None and latest.time_unix >= self.clock() - MARGIN_S - STEP_S

    def run(self) -> None:
        bus = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        try:
            k = 0
            while k < len(self.frames) and not self.halt.is_set():
                end = (math.floor(self.frames[k][0] / STEP_S + 1e-9) + 1) * STEP_S
                if self.step is not None and self.frames[k][0] >= self.step[0]:
                    self.base -= self.step[1]
                    self.step = None
                self.clock.set(self.base + end)
                while k < len(self.frames) and self.frames[k][0] < end - 1e-9:
                    t, frame_id, data = self.frames[k]
                    msg = can.Message(
                        timestamp=self.base + t,
                        arbitration_id=frame_id,
                        data=data,
                        is_extended_id=False,
                    )
                    bus.send(msg)
                    self.sent += 1
                    k += 1
                if not self._wait(self._taken, "the daemon to take the frames"):
                    return
            last = self.frames[-1][0] if self.frames else 0.0
            for n in range(1, round(self.tail_s / STEP_S) + 1):
                self.clock.set(self.base + last + n * STEP_S)
                if not self._wait(self._emitted, "the tick to emit the silence's fixes"):
                    return
        finally:
            bus.shutdown()


@contextlib.contextmanager
def replaying(
    channel: str,
    frames: list[Frame],
    clock: StepClock,
    daemon: Daemon,
    lead_s: float = 0.5,
    step: tuple[float, float] | None = None,
) -> Iterator[Replayer]:
    """A running replayer whose first frame is ``lead_s`` clock seconds after now."""
    rep = Replayer(channel, frames, clock, clock() + lead_s, daemon, step)
    rep.start()
    try:
        yield rep
    finally:
        rep.halt.set()
        rep.join(TIMEOUT_S)
    assert rep.error is None, rep.error


class Client:
    """A gpsd-protocol client on the daemon's Unix socket: TPVs collected, replies queued."""

    def __init__(self) -> None:
        self.tpvs: list[dict[str, Any]] = []
        #: Each reply with how many TPVs came before it on the socket.
        self.replies: asyncio.Queue[tuple[dict[str, Any], int]] = asyncio.Queue()
        #: TPVs received before the last reply :meth:`reply` returned (its reader runs on).
        self.tpvs_before_reply = 0
        self._task: asyncio.Task[None] | None = None

    async def connect(self, path: Path) -> None:
        self.reader, self.writer = await asyncio.open_unix_connection(str(path))
        self._task = asyncio.create_task(self._read())
        assert (await self.reply("VERSION"))["proto_major"] == 3

    async def _read(self) -> None:
        while line := await self.reader.readline():
            obj = json.loads(line)
            if obj["class"] == "TPV":
                self.tpvs.append(obj)
            else:
                await self.replies.put((obj, len(self.tpvs)))

    async def reply(self, cls: str) -> dict[str, Any]:
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                obj, self.tpvs_before_reply = await self.replies.get()
                if obj["class"] == cls:
                    return obj

    async def watch(self) -> None:
        self.writer.write(b'?WATCH={"enable":true,"json":true};\n')
        assert (await self.reply("WATCH"))["enable"] is True

    async def status(self) -> dict[str, Any]:
        self.writer.write(b"?STATUS;\n")
        return await self.reply("STATUS")

    async def close(self) -> None:
        self.writer.close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError):
                await self._task


async def until(condition: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> None:
    """Poll ``condition`` every 10 ms; fail the test after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def running(daemon: Daemon) -> AsyncIterator[asyncio.Task[None]]:
    """Run ``daemon`` until the block ends, then stop it and check it stopped cleanly."""
    stop = asyncio.Event()
    task = asyncio.create_task(daemon.run(stop))
    await until(lambda: daemon.ready.is_set() or task.done())
    if task.done():
        task.result()
    try:
        yield task
    finally:
        stop.set()
        async with asyncio.timeout(TIMEOUT_S):
            await task


@contextlib.asynccontextmanager
async def watching(daemon: Daemon) -> AsyncIterator[Client]:
    """A client connected to the daemon's socket with TPV streaming on."""
    client = Client()
    assert daemon.options.socket is not None
    await client.connect(daemon.options.socket)
    await client.watch()
    try:
        yield client
    finally:
        await client.close()


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short temporary directory (Unix socket paths are limited to 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="wd-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> str:
    """A virtual channel name no other test uses."""
    return f"{request.node.name}-{os.getpid()}-{time.monotonic_ns()}"


def live_config(directory: Path, channel: str, extra: str = "") -> Path:
    """A config for the reference layout on a virtual bus, socket and state in ``directory``."""
    return reference_config(
        directory / "whonetd.toml",
        extra,
        can={"interface": "virtual", "channel": channel},
        vehicle={"antenna_forward_m": 1.2},
        output={"socket": "whonetd.sock", "rate_hz": 10},
        state={"path": "state/state.json"},
    )


def make_daemon(
    config_path: Path,
    clock: Callable[[], float],
    outages: tuple[Outage, ...] = (),
    **kwargs: Any,
) -> Daemon:
    """A daemon on the config's socket and state file, with the test's clock."""
    config = load_config(config_path)
    options = DaemonOptions(
        outages=outages,
        socket=config.output.socket,
        tcp=config.output.tcp,
        state_path=config.state,
        output_jsonl=kwargs.pop("output_jsonl", None),
        latency_margin_s=MARGIN_S if isinstance(clock, StepClock) else WALL_MARGIN_S,
        save_interval_s=0.3,
        backoff_initial_s=kwargs.pop("backoff_initial_s", 0.05),
        backoff_max_s=kwargs.pop("backoff_max_s", 0.2),
    )
    if isinstance(clock, StepClock):
        kwargs.setdefault("monotonic", clock.monotonic)
    return Daemon(config, options, clock=clock, env={}, **kwargs)


def tpv_unix(tpv: dict[str, Any]) -> float:
    """A TPV's ``time`` as UNIX seconds."""
    return datetime.fromisoformat(tpv["time"].replace("Z", "+00:00")).timestamp()


def error_m(drive: Drive, log_t: float, lat: float, lon: float) -> float:
    """Horizontal distance (m) from the drive's true rear-axle centre at ``log_t``."""
    truth = drive.truth
    lat_true = float(np.interp(log_t, truth["t"], truth["lat"]))
    lon_true = float(np.interp(log_t, truth["t"], truth["lon"]))
    north = (lat - lat_true) * 111_132.0
    east = (lon - lon_true) * 111_320.0 * math.cos(math.radians(lat_true))
    return math.hypot(east, north)


def errors_against_truth(
    drive: Drive, tpvs: list[dict[str, Any]], base: float
) -> list[tuple[float, float, int]]:
    """(log time, 2-D error m, status) of every TPV with a position inside the drive."""
    out = []
    for tpv in tpvs:
        log_t = tpv_unix(tpv) - base
        if tpv["mode"] >= 2 and 0.0 <= log_t <= drive.duration_s:
            out.append((log_t, error_m(drive, log_t, tpv["lat"], tpv["lon"]), tpv.get("status")))
    return out


def offline_fixes(daemon: Daemon, frames: list[Frame], base: float) -> list[dict[str, Any]]:
    """The TPVs a fresh pipeline gives for the same frames, with the daemon's origin."""
    pipeline = build_pipeline(daemon.config, origin_unix=daemon.started_unix)
    fixes = []
    for t, frame_id, data in frames:
        msg = can.Message(
            timestamp=base + t, arbitration_id=frame_id, data=data, is_extended_id=False
        )
        fixes += pipeline.feed(msg)
    return [fix.tpv() for fix in fixes + pipeline.finish()]


# --- the drive ---------------------------------------------------------------------------


def test_live_drive_on_virtual_bus_tracks_the_ground_truth(short_dir: Path, channel: str) -> None:
    drive = simulate("country", 30.0, seed=11, yaw_bias_deg_s=0.3)
    frames = drive_frames(drive)
    clock = StepClock()
    daemon = make_daemon(live_config(short_dir, channel), clock)

    async def main() -> tuple[list[dict[str, Any]], dict[str, Any], float]:
        async with running(daemon), watching(daemon) as client:
            with replaying(channel, frames, clock, daemon) as rep:
                await until(lambda: rep.sent == len(frames))
                end = rep.base + frames[-1][0]
                await until(lambda: bool(client.tpvs) and tpv_unix(client.tpvs[-1]) >= end - 0.2)
                # The last frames may still sit in the reader's queue: wait for their delivery.
                await until(lambda: daemon.pipeline.decoder.counters.frames == len(frames))
            status = await client.status()
            # The tick may publish fixes up to the clock's last step after the STATUS reply:
            # keep the TPVs that came before it, the ones the reply's count covers.
            return client.tpvs[: client.tpvs_before_reply], status, rep.base

    tpvs, status, base = asyncio.run(main())
    # One TPV per grid time, 10 Hz, in order, none twice.
    times = [tpv_unix(tpv) for tpv in tpvs]
    steps = np.diff(times)
    assert len(tpvs) >= 290
    assert np.all(np.abs(steps - 0.1) < 2e-3)
    # No position before the first GNSS fix, then fused GNSS fixes all the way.
    assert tpvs[0]["mode"] == 1 and "lat" not in tpvs[0] and "status" not in tpvs[0]
    first_2d = next(i for i, tpv in enumerate(tpvs) if tpv["mode"] == 2)
    assert all(tpv["mode"] == 2 for tpv in tpvs[first_2d:])
    assert all(tpv.get("status") == 6 for tpv in tpvs[first_2d + 10 :])
    assert all(tpv["corrector"] == "physics" and tpv["device"] == "whonetd" for tpv in tpvs)
    # t counts from the daemon's start, not from the first frame.
    assert tpvs[0]["t"] > 0.0
    # Positions track the simulator's rear-axle centre (GNSS error: 2.6 m rms on this drive).
    errors = errors_against_truth(drive, tpvs, base)
    settled = [err for log_t, err, _ in errors if log_t > 5.0]
    assert len(settled) > 200
    assert float(np.median(settled)) < 6.0
    assert max(settled) < 10.0
    # The live path gives what the same frames give the pipeline offline, fix for fix.
    offline = offline_fixes(daemon, frames, base)
    live = {tpv["time"]: tpv for tpv in tpvs}
    common = [tpv for tpv in offline if tpv["time"] in live]
    assert len(common) >= len(offline) - 2
    for ref in common:
        got = live[ref["time"]]
        assert (got["mode"], got.get("status"), got["t"]) == (
            ref["mode"],
            ref.get("status"),
            ref["t"],
        )
        if ref["mode"] == 2:
            assert got["lat"] == pytest.approx(ref["lat"], abs=1e-6)
            assert got["lon"] == pytest.approx(ref["lon"], abs=1e-6)
    # ?STATUS reports what happened.
    assert status["bus"] == "up"
    assert status["frames"] == len(frames)
    assert status["undecodable"] == 0 and status["invalid"] == 0
    assert status["interface"] == "virtual" and status["channel"] == channel
    assert status["model"] == "none" and status["gnss"] == "can"
    assert status["clients"] == 1 and status["restored"] is False
    assert set(status["calibration"]) == CALIBRATION_KEYS
    assert 0.0 <= status["last_wheel_age_s"] < 10.0
    assert status["bus_errors"] == 0 and status["bus_dropped"] == 0
    assert status["fixes"] >= len(tpvs)


def test_live_outage_window_is_dead_reckoning(short_dir: Path, channel: str) -> None:
    drive = simulate("country", 24.0, seed=12)
    frames = drive_frames(drive)
    clock = StepClock()
    outage = Outage(8.0, 10.0)  # seconds from the daemon's start
    jsonl = short_dir / "fixes.jsonl"
    daemon = make_daemon(
        live_config(short_dir, channel), clock, outages=(outage,), output_jsonl=str(jsonl)
    )

    async def main() -> tuple[list[dict[str, Any]], float]:
        async with running(daemon), watching(daemon) as client:
            with replaying(channel, frames, clock, daemon) as rep:
                await until(lambda: rep.sent == len(frames))
                end = rep.base + frames[-1][0]
                await until(lambda: bool(client.tpvs) and tpv_unix(client.tpvs[-1]) >= end - 0.2)
            return client.tpvs, rep.base

    tpvs, base = asyncio.run(main())
    written = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert written[: len(tpvs)] == tpvs  # --output-jsonl holds every published fix
    inside = [tpv for tpv in tpvs if outage.covers(tpv["t"])]
    after = [tpv for tpv in tpvs if tpv["t"] >= outage.start_s + outage.duration_s + 1.0]
    before = [tpv for tpv in tpvs if 5.0 <= tpv["t"] < outage.start_s]
    assert len(inside) == pytest.approx(100, abs=1)
    assert all(tpv.get("status") == 5 and tpv["mode"] == 2 for tpv in inside)
    assert all(tpv.get("status") == 6 for tpv in before) and before
    assert all(tpv.get("status") == 6 and tpv["outage_s"] == 0.0 for tpv in after) and after
    # outage_s counts from the last fused fix before the window and grows through it.
    outage_s = [tpv["outage_s"] for tpv in inside]
    assert outage_s == sorted(outage_s)
    assert outage_s[0] == pytest.approx(0.1, abs=0.15)
    assert outage_s[-1] == pytest.approx(outage.duration_s, abs=0.3)
    # eph grows while dead reckoning; the position stays near the truth (10 s of odometry).
    assert inside[-1]["eph"] > inside[0]["eph"]
    errors = {round(log_t, 1): err for log_t, err, _ in errors_against_truth(drive, inside, base)}
    assert max(errors.values()) < 10.0


def test_clock_set_back_carries_the_state_over(short_dir: Path, channel: str) -> None:
    drive = simulate("country", 16.0, seed=14)
    frames = drive_frames(drive)
    clock = StepClock()
    daemon = make_daemon(live_config(short_dir, channel), clock)

    async def main() -> tuple[list[dict[str, Any]], float]:
        async with running(daemon), watching(daemon) as client:
            with replaying(channel, frames, clock, daemon, step=(8.0, 3600.0)) as rep:
                await until(lambda: rep.sent == len(frames))
                end = rep.base + frames[-1][0]
                await until(lambda: bool(client.tpvs) and tpv_unix(client.tpvs[-1]) >= end - 0.2)
            assert daemon.started_unix is not None
            return client.tpvs, rep.base + 3600.0 - daemon.started_unix

    tpvs, shift = asyncio.run(main())
    assert daemon.clock_steps == 1
    assert daemon.pipeline.counters.out_of_order == 0
    t = [tpv["t"] for tpv in tpvs]
    assert all(0.05 < b - a < 0.15 for a, b in itertools.pairwise(t))  # t from start
    stamps = [tpv_unix(tpv) for tpv in tpvs]
    assert sum(1 for a, b in itertools.pairwise(stamps) if b < a) == 1
    after = [tpv for tpv in tpvs if tpv["t"] - shift > 9.0]
    assert len(after) > 50 and all(tpv["mode"] == 2 and tpv.get("status") == 6 for tpv in after)
    errors = [error_m(drive, tpv["t"] - shift, tpv["lat"], tpv["lon"]) for tpv in after]
    assert max(errors) < 10.0


# --- state across restarts ----------------------------------------------------------------


def test_restart_restores_the_position_with_grown_eph(short_dir: Path, channel: str) -> None:
    drive = simulate("country", 16.0, seed=13)
    clock = StepClock()
    config = live_config(short_dir, channel)
    state_file = short_dir / "state" / "state.json"

    async def first_run() -> dict[str, Any]:
        daemon = make_daemon(config, clock)
        frames = drive_frames(drive)
        async with running(daemon), watching(daemon) as client:
            with replaying(channel, frames, clock, daemon) as rep:
                await until(lambda: rep.sent == len(frames))
                end = rep.base + frames[-1][0]
                await until(lambda: bool(client.tpvs) and tpv_unix(client.tpvs[-1]) >= end - 0.2)
            last = [tpv for tpv in client.tpvs if tpv.get("status") == 6][-1]
        assert daemon.state_saves >= 3  # every 0.3 s of the test clock, and at stop
        return last

    async def second_run() -> tuple[Daemon, list[dict[str, Any]]]:
        daemon = make_daemon(config, clock)
        standstill = [
            (i * 0.02, 0xB0, bytes(8))
            for i in range(150)  # 3 s of wheels at rest, no GNSS
        ]
        async with running(daemon), watching(daemon) as client:
            assert daemon.restored
            with replaying(channel, standstill, clock, daemon) as rep:
                await until(lambda: rep.sent == len(standstill))
                await until(lambda: len(client.tpvs) >= 20)
            tpvs = client.tpvs
        return daemon, tpvs

    last = asyncio.run(first_run())
    saved = json.loads(state_file.read_text())
    assert saved["class"] == "WHONETD_STATE" and "pipeline" in saved["data"]
    daemon, tpvs = asyncio.run(second_run())
    first = tpvs[0]
    assert first["mode"] == 2 and first["status"] == 5
    assert all(tpv["mode"] == 2 and tpv.get("status") == 5 for tpv in tpvs)
    north = (first["lat"] - last["lat"]) * 111_132.0
    east = (first["lon"] - last["lon"]) * 111_320.0 * math.cos(math.radians(last["lat"]))
    assert math.hypot(east, north) < 1.0  # the car stood where it was parked
    assert first["eph"] > last["eph"]  # grown with the time the car was off
    assert first["outage_s"] > 0.0, "status 5: counted from the last fix fused before the stop"
    assert daemon.state_saves >= 1  # frames came, so the state was saved again


def test_corrupt_state_file_is_set_aside(short_dir: Path, channel: str) -> None:
    config = live_config(short_dir, channel)
    state_dir = short_dir / "state"
    state_dir.mkdir()
    (state_dir / "state.json").write_text('{"class": "WHONETD_STATE", "format": 1, "da')
    daemon = make_daemon(config, StepClock())

    async def main() -> None:
        async with running(daemon), watching(daemon) as client:
            status = await client.status()
            assert status["restored"] is False

    asyncio.run(main())
    assert not daemon.restored
    names = sorted(p.name for p in state_dir.iterdir())
    assert len(names) == 1 and names[0].startswith("state.json.corrupt-"), names


def test_state_with_an_unrestorable_snapshot_is_set_aside(short_dir: Path, channel: str) -> None:
    config = live_config(short_dir, channel)
    state_dir = short_dir / "state"
    state_dir.mkdir()
    state.save_state(state_dir / "state.json", {STATE_KEY: {"origin": "nowhere"}})
    daemon = make_daemon(config, StepClock())

    async def main() -> None:
        async with running(daemon), watching(daemon) as client:
            assert (await client.status())["restored"] is False

    asyncio.run(main())
    names = sorted(p.name for p in state_dir.iterdir())
    assert len(names) == 1 and names[0].startswith("state.json.corrupt-"), names


# --- the bus going away -------------------------------------------------------------------


class FlakyBuses:
    """A bus factory: absent at first (ENODEV), then virtual buses opened when the test allows."""

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self.calls = 0
        self.gate = threading.Semaphore(0)
        self.opened: list[can.BusABC] = []

    def __call__(self) -> can.BusABC:
        self.calls += 1
        if self.calls == 1:
            raise can.CanInitializationError("failed to bind: No such device", errno.ENODEV)
        self.gate.acquire(timeout=TIMEOUT_S)
        bus = can.Bus(interface="virtual", channel=self.channel)
        self.opened.append(bus)
        return bus


class Sender(threading.Thread):
    """Wheel frames at rest every 20 ms of wall time on a virtual channel, stamped on send."""

    def __init__(self, channel: str) -> None:
        super().__init__(name="sender", daemon=True)
        self.channel = channel
        self.halt = threading.Event()

    def run(self) -> None:
        bus = can.Bus(interface="virtual", channel=self.channel)
        try:
            while not self.halt.wait(0.02):
                bus.send(can.Message(arbitration_id=0xB0, data=bytes(8), is_extended_id=False))
        finally:
            bus.shutdown()


def test_bus_absent_at_start_then_lost_is_reconnected(short_dir: Path, channel: str) -> None:
    buses = FlakyBuses(channel)
    daemon = make_daemon(
        live_config(short_dir, channel),
        time.time,
        bus=buses,
        backoff_initial_s=1.0,
        backoff_max_s=2.0,
    )
    sender = Sender(channel)

    async def main() -> list[str]:
        seen = []
        async with running(daemon), watching(daemon) as client:
            # can0 missing at start is not fatal: the daemon is up and says so.
            assert daemon.bus.counters.open_failures == 1
            seen.append((await client.status())["bus"])
            await until(lambda: daemon.bus.state == "connecting")
            seen.append((await client.status())["bus"])
            buses.gate.release()
            await until(lambda: daemon.bus.state == "up")
            sender.start()
            await until(lambda: daemon.bus.counters.frames >= 10)
            seen.append((await client.status())["bus"])
            # The interface disappears under the reader.
            buses.opened[0].shutdown()
            await until(lambda: daemon.bus.counters.losses == 1)
            seen.append((await client.status())["bus"])
            frames = daemon.bus.counters.frames
            buses.gate.release()
            await until(lambda: daemon.bus.state == "up")
            await until(lambda: daemon.bus.counters.frames >= frames + 10)
            status = await client.status()
            seen.append(status["bus"])
            assert status["bus_losses"] == 1
            assert status["frames"] >= frames + 10
            assert len(client.tpvs) > 0  # fixes (mode 1: no GNSS here) kept coming
        return seen

    try:
        seen = asyncio.run(main())
    finally:
        sender.halt.set()
        sender.join(TIMEOUT_S)
    assert seen == ["down", "connecting", "up", "down", "up"]
    assert daemon.bus.counters.opens == 2
    assert daemon.bus.state == "down"  # after stop


def test_bad_recv_errors_are_counted_and_survived(short_dir: Path, channel: str) -> None:
    class ErrorBus(can.BusABC):
        """A bus whose recv fails twice with a bus error, delivers an error frame, then frames."""

        def __init__(self) -> None:
            super().__init__(channel="errors")
            self.calls = 0

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            self.calls += 1
            if self.calls <= 2:
                raise can.CanOperationError("Error receiving: bus-off", 5)
            if self.calls == 3:
                return can.Message(is_error_frame=True, timestamp=time.time()), False
            time.sleep(0.01)
            data = bytes(8)
            return can.Message(arbitration_id=0xB0, data=data, is_extended_id=False), False

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise NotImplementedError

    daemon = make_daemon(live_config(short_dir, channel), time.time, bus=ErrorBus)

    async def main() -> dict[str, Any]:
        async with running(daemon), watching(daemon) as client:
            await until(lambda: daemon.bus.counters.frames >= 5)
            return await client.status()

    status = asyncio.run(main())
    assert status["bus"] == "up" and status["bus_errors"] == 3
    assert daemon.bus.counters.recv_errors == 2 and daemon.bus.counters.error_frames == 1
    assert daemon.bus.counters.losses == 0


def test_bus_filters_deliver_only_the_mapped_ids(channel: str) -> None:
    filters = bus_filters([(0xB0, False), (0x18FEF100, True), (0xB0, False)])
    assert filters == [
        {"can_id": 0xB0, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x18FEF100, "can_mask": 0x1FFFFFFF, "extended": True},
    ]
    config = CanConfig(interface="virtual", channel=channel, bitrate=500000)
    got: list[can.Message] = []

    async def main() -> None:
        live = LiveBus(bus_factory(config, [(0xB0, False), (0x18FEF100, True)]), got.append)
        stop = asyncio.Event()
        task = asyncio.create_task(live.run(stop))
        await until(lambda: live.state == "up")
        with can.Bus(interface="virtual", channel=channel) as sender:
            for frame_id, extended in [(0xB0, False), (0x123, False), (0xB0, True)] * 3 + [
                (0x18FEF100, True),
                (0x18FEF100 & 0x7FF, False),
            ]:
                sender.send(can.Message(arbitration_id=frame_id, is_extended_id=extended))
            # A last mapped frame marks the end: the bus keeps the order, so anything the
            # filters let through would arrive before it (no sleep-then-assert-nothing).
            sender.send(can.Message(arbitration_id=0xB0, is_extended_id=False, data=b"\xff"))
            await until(lambda: any(m.data == b"\xff" for m in got))
        stop.set()
        await task

    asyncio.run(main())
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(0xB0, False)] * 3 + [
        (0x18FEF100, True),
        (0xB0, False),
    ]
    assert all(m.timestamp > 0 for m in got)  # the bus's own stamps


def test_a_bus_with_a_descriptor_is_read_in_the_event_loop_and_its_loss_is_survived() -> None:
    """python-can's slcan on a pseudo-terminal (a USB adapter's serial line): frames reach
    on_frame in the loop's own thread, with no reader thread; when the line goes away the
    bus is lost, counted, and reopened once it is back."""
    pytest.importorskip("serial")
    from whonetd.bench.live import open_line

    master, slave, path = open_line()
    config = CanConfig(interface="slcan", channel=path, bitrate=500000)
    got: list[tuple[can.Message, str]] = []

    def on_frame(msg: can.Message) -> None:
        got.append((msg, threading.current_thread().name))

    async def main() -> LiveBus:
        nonlocal master, slave
        live = LiveBus(
            bus_factory(config, [(0xB0, False)]),
            on_frame,
            backoff_initial_s=0.05,
            backoff_max_s=0.1,
        )
        stop = asyncio.Event()
        task = asyncio.create_task(live.run(stop))
        await until(lambda: live.state == "up")
        assert live._session is not None and not live._session.thread.is_alive()
        os.write(master, b"t1230\rt0B02ABCD\rt0B01FF\r")  # 0x123 is filtered out
        await until(lambda: len(got) == 2)
        os.close(master)  # the adapter is unplugged
        os.close(slave)
        await until(lambda: live.counters.losses == 1)
        master, slave, _ = open_line()  # a new line under another name: still down
        stop.set()
        await task
        return live

    try:
        live = asyncio.run(main())
    finally:
        for fd in (master, slave):
            with contextlib.suppress(OSError):
                os.close(fd)
    assert [bytes(m.data) for m, _ in got] == [b"\xab\xcd", b"\xff"]
    assert {name for _, name in got} == {threading.main_thread().name}
    assert live.counters.frames == 2 and live.state == "down"


def test_a_loop_that_falls_behind_drops_frames_counted(channel: str) -> None:
    got: list[can.Message] = []

    async def main() -> LiveBus:
        factory = lambda: can.Bus(interface="virtual", channel=channel)  # noqa: E731
        live = LiveBus(factory, got.append, queue_frames=5)
        stop = asyncio.Event()
        task = asyncio.create_task(live.run(stop))
        await until(lambda: live.state == "up")
        with can.Bus(interface="virtual", channel=channel) as sender:
            for i in range(20):
                sender.send(can.Message(arbitration_id=0xB0, data=[i]))
            deadline = time.monotonic() + TIMEOUT_S  # the loop is stuck: the reader is not
            while live.counters.dropped < 15 and time.monotonic() < deadline:
                time.sleep(0.01)
        await until(lambda: len(got) == 5)
        stop.set()
        await task
        return live

    live = asyncio.run(main())
    assert live.counters.dropped == 15 and live.counters.frames == 5
    assert [m.data[0] for m in got] == [0, 1, 2, 3, 4]  # the oldest kept, in order


def test_a_failing_frame_handler_is_counted_and_survived(
    channel: str, caplog: pytest.LogCaptureFixture
) -> None:
    got: list[int] = []

    def handler(msg: can.Message) -> None:
        if msg.data[0] == 1:
            raise ZeroDivisionError("a bug")
        got.append(msg.data[0])

    async def main() -> LiveBus:
        factory = lambda: can.Bus(interface="virtual", channel=channel)  # noqa: E731
        live = LiveBus(factory, handler)
        stop = asyncio.Event()
        task = asyncio.create_task(live.run(stop))
        await until(lambda: live.state == "up")
        with can.Bus(interface="virtual", channel=channel) as sender:
            for i in range(4):
                sender.send(can.Message(arbitration_id=0xB0, data=[i]))
            await until(lambda: len(got) == 3)
        stop.set()
        await task
        return live

    live = asyncio.run(main())
    assert got == [0, 2, 3] and live.counters.handler_errors == 1
    assert "ZeroDivisionError: a bug" in caplog.text


# --- GNSS from gpsd -----------------------------------------------------------------------


def nmea_sentence(body: str) -> str:
    """``$body*CS`` with its XOR checksum."""
    checksum = 0
    for char in body:
        checksum ^= ord(char)
    return f"${body}*{checksum:02X}"


def parked_nmea(path: Path, lat: float, lon: float, epochs: int) -> Path:
    """An NMEA log of a receiver standing at (lat, lon): RMC, GGA, GSA once a second."""
    lat_text = f"{int(abs(lat)):02d}{(abs(lat) % 1) * 60:08.5f},{'N' if lat >= 0 else 'S'}"
    lon_text = f"{int(abs(lon)):03d}{(abs(lon) % 1) * 60:08.5f},{'E' if lon >= 0 else 'W'}"
    lines = []
    for i in range(epochs):
        hhmmss = f"10{15 + i // 60:02d}{i % 60:02d}"
        lines.append(nmea_sentence(f"GPRMC,{hhmmss}.00,A,{lat_text},{lon_text},0.0,0.0,121226,,,A"))
        lines.append(
            nmea_sentence(f"GPGGA,{hhmmss}.00,{lat_text},{lon_text},1,09,0.9,95.4,M,48.1,M,,")
        )
        lines.append(nmea_sentence("GPGSA,A,3,02,05,07,09,13,15,20,24,30,,,,1.6,0.9,1.3"))
    path.write_text("\r\n".join(lines) + "\r\n", encoding="ascii")
    return path


def test_gnss_from_gpsd_fed_by_gpsfake_is_fused(short_dir: Path, channel: str) -> None:
    lat, lon = 52.40680, -1.51970
    port = free_port()
    # 400 epochs stream for 36 s, longer than the wait: a late connect still sees fixes.
    log = parked_nmea(short_dir / "parked.nmea", lat, lon, epochs=400)
    config = live_config(
        short_dir, channel, extra=f'\n[gnss]\nsource = "gpsd"\ngpsd = "127.0.0.1:{port}"\n'
    )
    daemon = make_daemon(config, time.time)
    assert daemon.gnss is not None
    daemon.gnss.backoff = Backoff(0.05, 0.2)
    sender = Sender(channel)

    async def main() -> tuple[list[dict[str, Any]], dict[str, Any]]:
        async with running(daemon), watching(daemon) as client:
            sender.start()
            with gpsfake(log, port, pace_s=0.03):
                await until(lambda: any(tpv.get("status") == 6 for tpv in client.tpvs))
                status = await client.status()
            return client.tpvs, status

    try:
        tpvs, status = asyncio.run(main())
    finally:
        sender.halt.set()
        sender.join(TIMEOUT_S)
    fused = [tpv for tpv in tpvs if tpv.get("status") == 6]
    assert fused[0]["mode"] == 2
    assert abs(fused[0]["lat"] - lat) < 2e-5 and abs(fused[0]["lon"] - lon) < 3e-5
    assert status["gnss"] == "gpsd" and status["gnss_state"] == "up"
    assert status["gnss_device"].startswith("/dev/pts/")  # gpsfake's receiver, followed
    assert status["last_gnss_fix_age_s"] is not None
    assert daemon.pipeline.counters.gnss_fused >= 1
    # With gpsd as the source the bus filters do not even pass CAN GNSS frames.
    assert {frame_id for frame_id, _ in daemon.pipeline.decoder.frame_ids} == {0xB0, 0xB1}


class FifoReceiver(threading.Thread):
    """A GNSS receiver on a FIFO: writes an NMEA log's lines, one epoch (3 lines) per 0.1 s."""

    def __init__(self, fifo: Path, log: Path) -> None:
        super().__init__(name="receiver", daemon=True)
        self.fifo, self.lines = fifo, log.read_bytes().splitlines(keepends=True)
        self.halt = threading.Event()

    def run(self) -> None:
        fd = None
        while fd is None and not self.halt.is_set():
            try:
                fd = os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:  # ENXIO: the daemon has not opened its end yet
                self.halt.wait(0.02)
        if fd is None:
            return
        try:
            for i in range(0, len(self.lines), 3):
                if self.halt.wait(0.1):
                    return
                with contextlib.suppress(BlockingIOError):
                    os.write(fd, b"".join(self.lines[i : i + 3]))
        except BrokenPipeError:
            return
        finally:
            os.close(fd)


def test_nmea_gnss_fused_and_gpspipe_reads_the_tcp_endpoint(short_dir: Path, channel: str) -> None:
    if shutil.which("gpspipe") is None:
        pytest.skip("gpspipe not installed (apt: gpsd-clients)")
    lat, lon = 52.40680, -1.51970
    fifo = short_dir / "receiver"
    os.mkfifo(fifo)
    log = parked_nmea(short_dir / "parked.nmea", lat, lon, epochs=200)
    extra = f'\n[gnss]\nsource = "nmea"\nnmea = "{fifo}"\n'
    config = live_config(short_dir, channel, extra=extra).read_text(encoding="utf-8")
    config = config.replace("rate_hz = 10\n", 'rate_hz = 10\ntcp = "127.0.0.1:0"\n')
    (short_dir / "whonetd.toml").write_text(config, encoding="utf-8")
    daemon = make_daemon(short_dir / "whonetd.toml", time.time)
    sender, receiver = Sender(channel), FifoReceiver(fifo, log)

    async def main() -> tuple[list[dict[str, Any]], dict[str, Any]]:
        async with running(daemon):
            assert daemon.server is not None and daemon.server.tcp_address is not None
            host, port = daemon.server.tcp_address
            sender.start()
            receiver.start()
            pipe = await asyncio.create_subprocess_exec(
                "gpspipe", "-w", f"{host}:{port}", stdout=subprocess.PIPE
            )
            assert pipe.stdout is not None
            objects: list[dict[str, Any]] = []
            try:
                async with asyncio.timeout(TIMEOUT_S):
                    while not any(o["class"] == "TPV" and o.get("status") == 6 for o in objects):
                        line = await pipe.stdout.readline()
                        assert line, "gpspipe ended"
                        objects.append(json.loads(line))
            finally:
                pipe.terminate()
                await pipe.wait()
            return objects, daemon.status()

    try:
        objects, status = asyncio.run(main())
    finally:
        for thread in (sender, receiver):
            thread.halt.set()
            if thread.ident is not None:
                thread.join(TIMEOUT_S)
    assert [o["class"] for o in objects[:2]] == ["VERSION", "WATCH"]
    fused = [o for o in objects if o["class"] == "TPV" and o.get("status") == 6]
    assert abs(fused[0]["lat"] - lat) < 2e-5 and abs(fused[0]["lon"] - lon) < 3e-5
    assert status["gnss"] == "nmea" and status["gnss_state"] == "up"
    assert daemon.gnss is not None and daemon.gnss.counters["bad_checksum"] == 0
    refused = status["gnss_counters"]  # NMEA's own and its parser's counts reach ?STATUS;
    assert refused["sentences"] > 0 and refused["bad_checksum"] == 0 and refused["opens"] >= 1


def test_the_bus_is_opened_for_can_fd_only_where_a_mapped_frame_is_fd(
    tmp_path: Path, channel: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SocketCAN delivers CAN FD frames only to a socket that asks (python-can's ``fd``), so
    a config mapping a 24-byte frame (Hyundai's CAN FD wheel speeds) opens the bus with it,
    ``[can] fd = false`` turns it off, and the reference layout's classic frames leave the
    flag out (some interfaces take it as a request for FD bit timing). python-can's bus is
    wrapped only to see the arguments the daemon opens it with: SocketCAN is not here."""
    from test_signals import HYUNDAI_CANFD, HYUNDAI_ROLES

    opened: list[dict[str, Any]] = []
    real_bus = can.Bus

    def bus(**kwargs: Any) -> can.BusABC:
        opened.append(kwargs)
        return real_bus(**kwargs)

    monkeypatch.setattr("whonetd.shell.live.can.Bus", bus)
    dbc = tmp_path / "hyundai_canfd.dbc"
    dbc.write_text(HYUNDAI_CANFD)
    roles = "\n".join(f'{role} = "{signal}"' for role, signal in HYUNDAI_ROLES.items())
    fd_text = (
        f'[can]\ninterface = "virtual"\nchannel = "{channel}"\ndbc = ["{dbc}"]\n'
        f"[signals]\n{roles}\n[units]\nwheel_dir_backward = 1\n"
        '[vehicle]\nwheel_radius_m = 0.35\n[model]\npath = "none"\n'
    )
    configs = {
        "fd": fd_text,
        "fd off": fd_text.replace("[can]\n", "[can]\nfd = false\n"),
    }
    for name, text in configs.items():
        path = tmp_path / f"{name.replace(' ', '_')}.toml"
        path.write_text(text)
        Daemon(load_config(path), DaemonOptions(), env={}).bus.factory().shutdown()
    classic = live_config(tmp_path, channel)
    Daemon(load_config(classic), DaemonOptions(), env={}).bus.factory().shutdown()
    assert [kwargs.get("fd") for kwargs in opened] == [True, None, None]
    assert all(kwargs["interface"] == "virtual" for kwargs in opened)
