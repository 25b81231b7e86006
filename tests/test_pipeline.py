"""The pure pipeline: the fix grid, mode and status, outages, reversing, standstill."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest
from helpers import REFERENCE_CONFIG, T0, encode, straight_drive, write_config

from whonetd.config import load_config
from whonetd.core.fix import Fix
from whonetd.core.geodesy import geodesic
from whonetd.core.pipeline import Outage, Pipeline
from whonetd.core.window import ClosedSecond
from whonetd.run.app import Sources, build_pipeline, status_of
from whonetd.shell.outputs import Publisher
from whonetd.sim import simulate


def _pipeline(tmp_path: Path, **kwargs: object) -> Pipeline:
    config = load_config(write_config(tmp_path / "c.toml", REFERENCE_CONFIG))
    return build_pipeline(config, **kwargs)  # type: ignore[arg-type]


def _run(pipeline: Pipeline, frames: list[can.Message]) -> list[Fix]:
    fixes: list[Fix] = []
    for msg in frames:
        fixes += pipeline.feed(msg)
    return fixes + pipeline.finish()


def test_fixes_lie_on_the_grid_of_frame_time_from_the_first_frame(tmp_path: Path) -> None:
    fixes = _run(_pipeline(tmp_path), straight_drive(5.0))
    assert [round(f.t, 6) for f in fixes] == [round(0.1 * i, 6) for i in range(50)]
    assert fixes[12].time_unix == pytest.approx(T0 + 1.2)
    assert fixes[12].tpv()["time"] == "2025-12-12T10:00:01.200Z"


def test_a_fix_includes_every_frame_at_or_before_its_time(tmp_path: Path) -> None:
    pipeline = _pipeline(tmp_path)
    w = 10.0
    wheels = dict(WHEEL_SPEED_FL=w, WHEEL_SPEED_FR=w, WHEEL_SPEED_RL=w, WHEEL_SPEED_RR=w)
    assert pipeline.feed(encode("WHEEL_SPEEDS", T0, **wheels)) == []
    assert pipeline.feed(encode("WHEEL_SPEEDS", T0 + 0.1, **wheels)) == [pipeline.latest]
    # The frame stamped exactly at 0.1 s belongs to the fix at 0.1 s, emitted by the next one.
    [fix] = pipeline.feed(encode("WHEEL_SPEEDS", T0 + 0.12, **wheels))
    assert fix.t == pytest.approx(0.1) and fix.speed_mps == pytest.approx(3.0)


def test_mode_1_until_gnss_then_status_6(tmp_path: Path) -> None:
    fixes = _run(_pipeline(tmp_path), straight_drive(3.0))
    assert fixes[0].mode == 1 and "lat" not in fixes[0].tpv()
    assert all(f.mode == 2 and f.status == 6 for f in fixes[2:])
    tpv = fixes[-1].tpv()
    assert set(tpv) >= {
        "class",
        "device",
        "time",
        "t",
        "mode",
        "status",
        "lat",
        "lon",
        "track",
        "speed",
        "eph",
        "outage_s",
        "corrector",
    }
    assert tpv["corrector"] == "physics" and tpv["speed"] == pytest.approx(20.0, abs=0.01)


def test_a_fix_summary_names_its_status_in_words() -> None:
    """The status line under systemd says what a fix is, never a bare number or None."""
    fix = Fix(1.0, 0.0, 1, None, None, None, None, 0.0, None, 0.0, "physics")
    assert fix.summary() == "no position yet"
    fix = Fix(1.0, 0.0, 2, 6, 52.0, -1.5, 90.0, 20.0, 2.14, 0.0, "physics")
    assert fix.summary() == "mode 2 GNSS, eph 2.1 m"
    fix = Fix(1.0, 0.0, 2, 1, 52.0, -1.5, 90.0, 20.0, 3.0, 0.0, "gnss")
    assert fix.summary() == "mode 2 GNSS only, no wheel data, eph 3.0 m"
    fix = Fix(1.0, 0.0, 2, 5, 52.0, -1.5, 90.0, 20.0, 9.96, 4.0, "whonet")
    assert fix.summary() == "mode 2 dead reckoning, eph 10.0 m"
    fix = Fix(1.0, 0.0, 1, 1, None, None, None, 0.0, 2000.0, 0.0, "gnss")
    assert fix.summary() == "mode 1, no position"


def test_outage_window_turns_fixes_to_status_5(tmp_path: Path) -> None:
    pipeline = _pipeline(tmp_path, outages=(Outage(10.0, 20.0),))
    fixes = _run(pipeline, straight_drive(40.0))
    inside = [f for f in fixes if 10.0 <= f.t < 30.0]
    after = [f for f in fixes if f.t >= 31.0]
    assert inside and all(f.status == 5 for f in inside)
    assert all(f.status == 6 and f.outage_s == 0.0 for f in after)
    last_inside = inside[-1]
    assert last_inside.outage_s == pytest.approx(last_inside.t - 9.903, abs=0.11)
    assert pipeline.counters.gnss_ignored_outage == 200


def test_status_5_when_gnss_stops(tmp_path: Path) -> None:
    frames = [
        m for m in straight_drive(20.0) if not (m.arbitration_id == 0x3C0 and m.timestamp > T0 + 10)
    ]
    fixes = _run(_pipeline(tmp_path), frames)
    assert fixes[95].status == 6 and fixes[150].status == 5
    assert fixes[150].outage_s == pytest.approx(15.0 - 9.903, abs=0.11)


def test_outage_s_after_a_restore_counts_from_the_last_fix_before_the_stop(
    tmp_path: Path,
) -> None:
    first = _pipeline(tmp_path)
    frames = [
        m for m in straight_drive(6.0) if not (m.arbitration_id == 0x3C0 and m.timestamp > T0 + 4)
    ]
    fixes = _run(first, frames)
    assert fixes[-1].status == 5 and fixes[-1].outage_s == pytest.approx(2.0, abs=0.15)
    snap = first.snapshot()
    assert snap is not None and snap["gnss_age_s"] == pytest.approx(fixes[-1].outage_s)
    second = _pipeline(tmp_path)
    second.restore(snap, off_s=600.0)  # ten minutes off, then wheels at rest, no GNSS
    parked = [m for m in straight_drive(2.0, speed_mps=0.0) if m.arbitration_id == 0xB0]
    resumed = _run(second, parked)
    assert all(f.mode == 2 and f.status == 5 for f in resumed)
    assert resumed[0].outage_s == pytest.approx(fixes[-1].outage_s + 600.0, abs=0.01)
    assert resumed[-1].outage_s == pytest.approx(resumed[0].outage_s + resumed[-1].t, abs=0.01)


def test_a_snapshot_between_frames_does_not_change_the_fixes(tmp_path: Path) -> None:
    """The daemon saves its state at wall-clock moments: the fixes must not depend on them."""
    f = simulate("country", 20.0, seed=11, yaw_bias_deg_s=0.3).frames
    frames = [
        can.Message(
            timestamp=T0 + float(t), arbitration_id=int(i), data=bytes(d), is_extended_id=False
        )
        for t, i, d in zip(f.t_s, f.ids, f.data, strict=True)
    ]
    saving = _pipeline(tmp_path)
    fixes: list[Fix] = []
    for k, msg in enumerate(frames):
        fixes += saving.feed(msg)
        if k % 17 == 0:
            saving.snapshot()
    fixes += saving.finish()
    assert [fix.tpv() for fix in fixes] == [fix.tpv() for fix in _run(_pipeline(tmp_path), frames)]


def test_dead_reckoned_distance_matches_the_wheels(tmp_path: Path) -> None:
    frames = [
        m for m in straight_drive(30.0) if not (m.arbitration_id == 0x3C0 and m.timestamp > T0 + 5)
    ]
    fixes = _run(_pipeline(tmp_path), frames)
    a, b = fixes[100], fixes[-1]
    dist, az = geodesic(a.lat, a.lon, b.lat, b.lon)
    assert dist == pytest.approx(20.0 * (b.t - a.t), rel=2e-3)
    assert az == pytest.approx(90.0, abs=0.5)


def test_reversing_moves_backwards_with_negative_speed(tmp_path: Path) -> None:
    pipeline = _pipeline(tmp_path)
    fixes = _run(pipeline, straight_drive(5.0, speed_mps=5.0))
    start = fixes[-1]
    w = -2.0 / 0.30
    back = [
        encode(
            "WHEEL_SPEEDS",
            T0 + 5.0 + i * 0.02,
            WHEEL_SPEED_FL=w,
            WHEEL_SPEED_FR=w,
            WHEEL_SPEED_RL=w,
            WHEEL_SPEED_RR=w,
        )
        for i in range(250)
    ]
    fixes = _run(pipeline, back)
    end = fixes[-1]
    assert end.speed_mps == pytest.approx(-2.0, abs=0.05)
    dist, az = geodesic(start.lat, start.lon, end.lat, end.lon)
    assert dist == pytest.approx(2.0 * (end.t - 5.0) - 5.0 * (5.0 - start.t), abs=0.2)
    assert az == pytest.approx(270.0, abs=2.0), "reversing east-facing car moves west"
    assert end.track_deg == pytest.approx(90.0, abs=1.0), "the nose still points east"


def test_standstill_stays_put(tmp_path: Path) -> None:
    pipeline = _pipeline(tmp_path)
    fixes = _run(pipeline, straight_drive(3.0, speed_mps=5.0))
    start = fixes[-1]
    still = [encode("WHEEL_SPEEDS", T0 + 3.0 + i * 0.02) for i in range(500)]
    end = _run(pipeline, still)[-1]
    assert end.speed_mps == 0.0
    assert geodesic(start.lat, start.lon, end.lat, end.lon)[0] < 0.5


def test_out_of_order_frames_are_counted_not_fatal(tmp_path: Path) -> None:
    pipeline = _pipeline(tmp_path)
    frames = straight_drive(2.0)
    frames.insert(50, encode("WHEEL_SPEEDS", T0 - 5.0))
    fixes = _run(pipeline, frames)
    assert pipeline.counters.out_of_order == 1 and len(fixes) == 20
    counts = pipeline.counts()
    assert counts["out_of_order"] == 1 and counts["fixes"] == 20
    expected = {
        "wheel_gaps",
        "empty_bins",
        "gnss_fused",
        "filter_ignored",
        "gnss_steps",
        "gnss_jumps",
    }
    assert expected <= counts.keys()


class _PlusOne:
    """A stand-in model with a two-second window: +1 cm on every second it is given."""

    name = "whonet"
    seq_len = 2
    radius_m = 0.30
    target = "physics"

    def correct(self, steps: object) -> float:
        return 0.01


def test_corrector_is_whonet_only_once_a_second_was_corrected(tmp_path: Path) -> None:
    fixes = _run(_pipeline(tmp_path, corrector=_PlusOne()), straight_drive(4.0))
    by_t = {round(f.t, 1): f.tpv()["corrector"] for f in fixes}
    # second 1 closes at t=1.0 with one second of history: not enough for seq_len 2
    assert {by_t[t] for t in (0.0, 0.5, 1.0, 1.9)} == {"physics"}
    # second 2 closes at t=2.0 with two: corrected, and so is every second after it
    assert {by_t[t] for t in (2.0, 2.5, 3.0, 3.9)} == {"whonet"}


class _PlusOneCalibrated(_PlusOne):
    """The same correction relative to the calibrated odometry."""

    target = "calibrated"


@pytest.mark.parametrize(("model", "expected_m"), [(_PlusOne, 0.0102), (_PlusOneCalibrated, 0.01)])
def test_target_says_whether_the_wheel_scale_multiplies_the_correction(
    tmp_path: Path, model: type, expected_m: float
) -> None:
    pipeline = _pipeline(tmp_path, corrector=model())
    _run(pipeline, straight_drive(3.0))
    pipeline._flush()
    for flt in pipeline.filter.members + pipeline.filter.scorers:
        flt._x[3] = 1.02  # a tyre 2 % larger than nominal, as calibration found it
        flt._P[:] = 0.0
    before = pipeline.filter.x[:2].copy()
    steps = np.ones((2, 40), dtype=np.float32)
    pipeline._correct(ClosedSecond(4, steps[1], 1.0, True, steps))
    moved = float(np.hypot(*(pipeline.filter.x[:2] - before)))
    assert moved == pytest.approx(expected_m, abs=1e-6)


def test_front_axle_odometry_is_projected_to_the_rear_axle_centre() -> None:
    from whonetd.core.odometry import Odometry
    from whonetd.core.samples import WheelSpeeds, YawRate

    radius, wheelbase, v, yaw = 0.345, 3.30, 8.0, 0.4  # a tight turn at 8 m/s
    front = float(np.hypot(v, yaw * wheelbase)) / radius  # the front axle's centre, faster
    odo = Odometry(radius, 1.74, "front", wheelbase)
    odo.yaw(YawRate(t=0.0, rad_s=yaw))
    odo.wheel(WheelSpeeds(t=0.0, fl=front, fr=front, rl=v / radius, rr=v / radius))
    step = odo.wheel(WheelSpeeds(t=0.02, fl=front, fr=front, rl=9.0, rr=9.0))  # rears slip
    assert step is not None and step.gyro
    assert step.speed_mps == pytest.approx(v, rel=1e-9)
    assert step.ds_m == pytest.approx(v * 0.02, rel=1e-9)
    rear = Odometry(radius, 1.74)
    rear.wheel(WheelSpeeds(t=0.0, fl=front, fr=front, rl=9.0, rr=9.0))
    assert rear.wheel(WheelSpeeds(t=0.02, fl=front, fr=front, rl=9.0, rr=9.0)).speed_mps == (
        pytest.approx(9.0 * radius)
    )


def test_status_shows_why_frames_were_not_decoded(tmp_path: Path) -> None:
    pipeline = _pipeline(tmp_path)
    good = straight_drive(1.0)
    stamp = good[9].timestamp
    short = can.Message(timestamp=stamp, arbitration_id=0xB0, data=b"\x01", is_extended_id=False)
    _run(pipeline, [*good[:10], short, *good[10:]])
    sources = Sources(mode="replay", bus="replay", interface="", channel="", gnss="can")
    body = status_of(
        pipeline, started=0.0, now=1.0, sources=sources, damaged=0, publisher=Publisher()
    )
    assert body["undecodable"] == 1 and body["decode_reasons"] == {"wrong_dlc": 1}
