"""Fault corpus: timestamps. A lone frame far in the future, a real jump, frames backwards,
repeated stamps. Work and memory stay bounded; counters account for every frame."""

from __future__ import annotations

import asyncio
import tracemalloc
from pathlib import Path

import can
import pytest
from helpers import PACKAGED_CONFIG, T0, encode, straight_drive, write_asc

from whonetd.config import load_config
from whonetd.core.pipeline import TIME_JUMP_S, Pipeline
from whonetd.core.samples import WheelSpeeds
from whonetd.core.window import MAX_WALK_S, Window
from whonetd.run.app import RunOptions, build_pipeline, replay

CONFIG = load_config(PACKAGED_CONFIG).with_changes(model=None)


def pipeline() -> Pipeline:
    """The reference pipeline, physics only."""
    return build_pipeline(CONFIG)


def run(frames: list[can.Message]) -> Pipeline:
    """Feed every frame and finish; the pipeline for its counters."""
    p = pipeline()
    for msg in frames:
        p.feed(msg)
    p.finish()
    return p


def wheel(t: float, w: float = 50.0) -> can.Message:
    """One reference wheel frame at ``t``."""
    speeds = {f"WHEEL_SPEED_{k}": w for k in ("FL", "FR", "RL", "RR")}
    return encode("WHEEL_SPEEDS", t, **speeds)


def test_the_window_jumps_a_long_gap_instead_of_walking_it() -> None:
    """Finding 2: close_through walked every 0.1 s bin of the gap (4.4 GB at +1e7 s)."""
    window = Window(T0)
    window.add(WheelSpeeds(T0 + 0.05, 1.0, 1.0, 1.0, 1.0))
    closed = window.add(WheelSpeeds(T0 + 1e5, 1.0, 1.0, 1.0, 1.0))
    assert len(closed) <= 2  # the second in progress, not 100,000 empty ones
    assert window.jumps == 1 and window.empty_bins < 20
    later = window.close_through_time(T0 + 1e5 + 2.0)
    assert [s.index for s in later] == [100_000, 100_001, 100_002]  # on the same grid


def test_a_gap_under_the_walk_limit_is_walked_as_before() -> None:
    window = Window(T0)
    window.add(WheelSpeeds(T0 + 0.05, 1.0, 1.0, 1.0, 1.0))
    closed = window.add(WheelSpeeds(T0 + MAX_WALK_S - 1.0, 1.0, 1.0, 1.0, 1.0))
    assert len(closed) == int(MAX_WALK_S - 2) and window.jumps == 0


@pytest.mark.parametrize("ahead_s", [1e5, 1e7, 1e12])
def test_a_lone_frame_far_in_the_future_is_a_counted_outlier(ahead_s: float) -> None:
    frames = straight_drive(10.0)
    clean = run(frames)
    bad = [*frames[:200], wheel(T0 + ahead_s), *frames[200:]]
    tracemalloc.start()
    try:
        p = run(bad)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50e6
    assert p.counters.time_outliers == 1 and p.counters.time_jumps == 0
    assert p.counters.out_of_order == 0  # the frames after it are not "older than the last"
    assert p.counters.fixes == clean.counters.fixes
    assert p.decoder.counters.frames == len(bad)  # every input accounted for
    assert p.latest is not None and clean.latest is not None
    assert p.latest.lat == pytest.approx(clean.latest.lat, abs=1e-9)


@pytest.mark.parametrize("stamp", [0.0, T0 - 1e6, T0 + 1e7])
def test_a_bad_timestamp_on_the_very_first_frame_does_not_start_the_grid(stamp: float) -> None:
    frames = straight_drive(10.0)
    clean = run(frames)
    p = run([wheel(stamp), *frames])
    assert p.counters.time_outliers == 1 and p.counters.time_jumps == 0
    assert p.grid_t0 == clean.grid_t0 and p.counters.out_of_order == 0
    assert p.counters.fixes == clean.counters.fixes
    assert p.decoder.counters.frames == len(frames) + 1
    assert p.latest is not None and clean.latest is not None
    assert p.latest.lat == pytest.approx(clean.latest.lat, abs=1e-9)


def test_the_first_frame_waits_for_the_second_or_the_clock() -> None:
    frames = straight_drive(2.0)
    p = pipeline()
    assert p.feed(frames[0]) == [] and p.grid_t0 is None  # nothing yet agrees with it
    p.feed(frames[1])
    assert p.grid_t0 == frames[0].timestamp and p.counters.time_jumps == 0
    live = pipeline()
    live.feed(frames[0])
    live.advance(frames[0].timestamp - 3 * TIME_JUMP_S)  # a clock far from it: still held
    assert live.grid_t0 is None
    live.advance(frames[0].timestamp + 0.5)  # the clock agrees
    assert live.grid_t0 == frames[0].timestamp and live.last_frame_t == frames[0].timestamp
    one = run(frames[:1])  # a log of one frame is that frame
    assert one.grid_t0 == frames[0].timestamp and one.counters.time_outliers == 0


def test_a_jump_the_next_frames_confirm_moves_on_without_walking_the_gap() -> None:
    """A log paused for a day: fixes resume after the jump, on the same grid."""
    first = straight_drive(5.0)
    day = 86400.0
    second = [
        can.Message(
            timestamp=m.timestamp + day, arbitration_id=m.arbitration_id, data=m.data, dlc=8
        )
        for m in straight_drive(5.0)
    ]
    p = run(first + second)
    assert p.counters.time_jumps == 1 and p.counters.time_outliers == 0
    assert p.counters.out_of_order == 0 and p.counters.skipped_gaps == 1
    assert p.counters.fixes < 2 * 50 + 20  # both halves, and at most ~1 s bridging the gap
    assert p.latest is not None and p.latest.time_unix > T0 + day


def test_frames_backwards_and_repeated_are_counted() -> None:
    frames = straight_drive(3.0)
    back = [wheel(T0 + 0.5), wheel(T0 + 0.5)]
    p = run(frames[:300] + back + frames[300:])
    assert p.counters.out_of_order == 2
    assert p.decoder.counters.frames == len(frames) + 2


def test_two_buses_interleaved_a_few_ms_out_of_order_lose_no_frame() -> None:
    """Two buses' frames through one socket or merged by a logger come a little out of
    order (each interface's latency): the yaw rate on one bus stamped up to 5 ms before
    the wheel frame already taken from the other. Those frames are taken at the last
    frame's time, counted as reordered; one far older is still dropped."""
    import math

    frames = straight_drive(20.0)
    shuffled = []
    for i, msg in enumerate(frames):
        late = can.Message(
            timestamp=msg.timestamp - (0.001 + 0.004 * (i % 3) / 2),
            arbitration_id=msg.arbitration_id,
            is_extended_id=False,
            data=msg.data,
        )
        shuffled.append(late if msg.arbitration_id == 0x0B1 else msg)
    shuffled.insert(400, wheel(T0 + 1.0))  # seconds old: not a reordering
    clean, mixed = run(frames), run(shuffled)
    assert mixed.counters.out_of_order == 1
    latest, behind = -math.inf, 0
    for msg in shuffled:
        if latest - 0.02 <= msg.timestamp < latest:
            behind += 1
        latest = max(latest, msg.timestamp) if msg.timestamp > latest - 0.02 else latest
    assert mixed.counters.reordered == behind > 0.5 * len(frames) / 3
    assert mixed.decoder.counters.frames == len(shuffled)
    gap = math.hypot(
        clean.filter.east_m - mixed.filter.east_m, clean.filter.north_m - mixed.filter.north_m
    )
    assert gap < 0.05


def test_a_held_frame_is_used_once_the_live_clock_reaches_it() -> None:
    """Live: a frame after a real silence is confirmed by the clock as well as by frames."""
    p = pipeline()
    for msg in straight_drive(2.0):
        p.feed(msg)
    late = T0 + 2.0 + 2 * TIME_JUMP_S
    assert p.feed(wheel(late)) == []  # held: nothing confirms it yet
    p.advance(late - 1.0)  # the clock has come within TIME_JUMP_S of it
    assert p.last_frame_t == late
    assert p.counters.time_outliers == 0


def test_replay_paced_with_an_outlier_does_not_wait_for_it(tmp_path: Path) -> None:
    """The pace skips a jump between frames instead of sleeping (1e7 s at --speed 1000)."""
    frames = straight_drive(2.0)
    bad = [*frames[:100], wheel(T0 + 1e7), *frames[100:]]
    log = write_asc(tmp_path / "outlier.asc", bad)
    options = RunOptions(replay=log, speed=1000.0)
    summary = asyncio.run(asyncio.wait_for(replay(CONFIG, options), 60.0))
    assert summary.fixes == 20
    assert summary.log_s < 3.0


def test_the_live_daemon_survives_a_frame_a_day_ahead() -> None:
    """Live finding 2: RSS grew to 2.5 GB, STATUS went unanswered, SIGTERM was ignored."""
    from whonetd.run.daemon import Daemon, DaemonOptions

    now = [T0]
    daemon = Daemon(CONFIG, DaemonOptions(latency_margin_s=0.25), clock=lambda: now[0], env={})
    frames = straight_drive(4.0)
    for i, msg in enumerate(frames):
        if i == len(frames) // 2:
            daemon._on_frame(wheel(T0 + 86400.0))
        now[0] = float(msg.timestamp)
        daemon._on_frame(msg)
        if i % 50 == 0:
            daemon.tick()
    status = daemon.status()
    assert status["pipeline"]["time_outliers"] == 1
    assert status["pipeline"]["out_of_order"] == 0 and status["late_frames"] < 5
    assert status["fixes"] >= 35
