"""Honest uncertainty on simulated drives (issue 8, contract section 4): ``eph`` covers the
error without being inflated, through outages and wheel gaps; without wheel data the fixes
follow GNSS alone (``corrector`` "gnss", status 1) and dead reckoning returns with the wheels.

Each drive is whonet-sim's car with the consumer receiver, fed frame by frame through the
pipeline the daemon runs (physics only), with frames cut out where a gap is wanted.
"""

from __future__ import annotations

import dataclasses
import itertools
import statistics
from collections.abc import Iterator

import can
import numpy as np
import pytest
from pyproj import Geod

from whonetd.config import load_config, packaged_config_path
from whonetd.core.fix import Fix
from whonetd.core.model import PhysicsOnly
from whonetd.core.pipeline import Outage
from whonetd.core.samples import GnssFix
from whonetd.run.app import build_pipeline
from whonetd.sim import Drive, simulate

WHEEL_IDS = (0x0B0, 0x0B1)  # WHEEL_SPEEDS, YAW_RATE
T0 = 1_700_000_000.0
GEOD = Geod(ellps="WGS84")


def frames(
    drive: Drive, cut: tuple[float, float] | None, wheels: bool = True
) -> Iterator[can.Message]:
    """The drive's frames; wheel and yaw frames dropped inside ``cut`` (or everywhere)."""
    f = drive.frames
    for t, ident, data in zip(f.t_s, f.ids, f.data, strict=True):
        is_wheel = int(ident) in WHEEL_IDS
        if is_wheel and (not wheels or (cut is not None and cut[0] <= t < cut[1])):
            continue
        yield can.Message(
            timestamp=T0 + float(t),
            arbitration_id=int(ident),
            data=bytes(data),
            is_extended_id=False,
        )


def replay(
    drive: Drive,
    *,
    cut: tuple[float, float] | None = None,
    wheels: bool = True,
    outages: tuple[Outage, ...] = (),
) -> list[Fix]:
    """Every fix of the drive through the pipeline."""
    pipeline = build_pipeline(
        load_config(packaged_config_path()), corrector=PhysicsOnly(), outages=outages
    )
    out: list[Fix] = []
    for msg in frames(drive, cut, wheels):
        out += pipeline.feed(msg)
    return out + pipeline.finish()


def errors(drive: Drive, fixes: list[Fix]) -> np.ndarray:
    """2-D distance (m) of each fix with a position from the true rear axle at its time."""
    truth = drive.truth
    t = np.array([f.t for f in fixes])
    lat, lon = np.interp(t, truth["t"], truth["lat"]), np.interp(t, truth["t"], truth["lon"])
    lat_fix = np.array([f.lat for f in fixes], dtype=float)
    lon_fix = np.array([f.lon for f in fixes], dtype=float)
    return np.asarray(GEOD.inv(lon, lat, lon_fix, lat_fix)[2])


SEEDS = (3, 4, 5)


@pytest.fixture(scope="module")
def drives() -> list[Drive]:
    """Four minutes of country roads each, the consumer receiver, a 0.4 deg/s gyro bias."""
    return [
        simulate("country", 240.0, seed=s, gnss_receiver="consumer", yaw_bias_deg_s=0.4)
        for s in SEEDS
    ]


@pytest.fixture(scope="module")
def country(drives: list[Drive]) -> Drive:
    return drives[0]


def test_eph_is_honest_through_an_outage_and_a_wheel_gap(drives):
    """Wheels cut for 60 s at 60 s (GNSS on), GNSS cut for 60 s at 150 s: over the three
    drives at most 10 % of fixes lie farther from the truth than their eph, and eph is not
    inflated (median eph / median error < 4; measured 0.04 %, one fix, and 2.5). Each wheel
    gap stays within 15 m of the truth (measured 2.1-6.7 m), its fixes say "gnss" and status
    1."""
    err_all, eph_all = [], []
    for drive in drives:
        fixes = replay(drive, cut=(60.0, 120.0), outages=(Outage(150.0, 60.0),))
        placed = [f for f in fixes if f.mode == 2]
        err = errors(drive, placed)
        err_all += list(err)
        eph_all += [f.eph_m for f in placed]
        in_gap = np.array([60.0 <= f.t < 120.0 for f in placed])
        assert err[in_gap].max() < 15.0
        gap = [f for f in placed if 61.0 <= f.t < 120.0]
        assert {f.corrector for f in gap} == {"gnss"} and {f.status for f in gap} == {1}
        after = [f for f in placed if 125.0 <= f.t < 150.0]
        assert {f.corrector for f in after} == {"physics"} and {f.status for f in after} == {6}
        assert {f.status for f in placed if 151.0 <= f.t < 210.0} == {5}
    err, eph = np.array(err_all), np.array(eph_all)
    assert np.mean(err > eph) <= 0.10
    assert np.median(eph) / np.median(err) < 4.0


def test_a_gnss_only_log_follows_the_fixes(drives):
    """No wheel frame at all: within 5 m of the truth in the median (measured 1.0-2.7 m)."""
    for drive in drives:
        fixes = replay(drive, wheels=False)
        placed = [f for f in fixes if f.mode == 2]
        assert len(placed) > 0.9 * len(fixes)
        err = errors(drive, placed)
        assert statistics.median(err) < 5.0
        assert {f.corrector for f in placed} == {"gnss"}
        assert {f.status for f in placed[5:]} == {1}
        assert np.mean(err > np.array([f.eph_m for f in placed])) <= 0.10


def test_fixes_before_any_position_carry_no_status(country):
    fixes = replay(country, outages=(Outage(0.0, 5.0),))
    early = [f for f in fixes if f.t < 5.0]
    assert early and all(f.mode == 1 and f.status is None for f in early)
    assert all("status" not in f.tpv() for f in early)
    assert fixes[-1].mode == 2 and fixes[-1].status == 6


def test_coasting_without_gnss_drops_to_mode_1_past_1_km(country):
    """No wheels and GNSS cut after 30 s: eph grows with time until the fix is no position."""
    fixes = replay(country, wheels=False, outages=(Outage(30.0, 1000.0),))
    late = [f for f in fixes if f.t > 31.0]
    ephs = [f.eph_m for f in late if f.mode == 2]
    assert all(b >= a for a, b in itertools.pairwise(ephs))
    assert late[-1].mode == 1 and late[-1].status is None and late[-1].lat is None
    assert {f.status for f in late if f.mode == 2} == {5}


def late_gnss_errors(drive: Drive, *, epoch: bool, latency_s: float = 0.12) -> np.ndarray:
    """Errors of the fixes while GNSS is fused, each GNSS fix arriving ``latency_s`` after its
    epoch through Pipeline.feed_gnss (as from gpsd), with or without its receiver UTC."""
    pipeline = build_pipeline(load_config(packaged_config_path()), corrector=PhysicsOnly())
    waiting: list[GnssFix] = []
    out: list[Fix] = []
    for msg in frames(drive, None):
        while waiting and waiting[0].t + latency_s <= msg.timestamp:
            fix = waiting.pop(0)
            utc = fix.t - 0.0068 if epoch else None  # the sim's frames follow the epoch
            out += pipeline.feed_gnss(dataclasses.replace(fix, t=fix.t + latency_s, utc_s=utc))
        if msg.arbitration_id in (0x3C0, 0x3C1):
            waiting += [s for s in pipeline.decoder.decode(msg) if isinstance(s, GnssFix)]
            continue
        out += pipeline.feed(msg)
    if epoch:
        assert pipeline.counters.gnss_epoch_compensated > 1000
    placed = [f for f in out if f.mode == 2 and f.t > 20.0]
    return errors(drive, placed)


def test_a_late_fix_is_fused_at_its_own_epoch(country):
    """120 ms of latency at 15-25 m/s drags the fixes behind the car (median error 1.6 m on
    time, 3.1 m late) unless each is fused at its receiver time (1.6 m again)."""
    on_time = errors(country, [f for f in replay(country) if f.mode == 2 and f.t > 20.0])
    late = late_gnss_errors(country, epoch=False)
    compensated = late_gnss_errors(country, epoch=True)
    assert np.median(late) > np.median(on_time) + 0.5
    assert np.median(compensated) < np.median(on_time) + 0.2


def test_receiver_time_of_nmea_and_gpsd_fixes():
    from whonetd.core.nmea import utc_near
    from whonetd.shell.gnss import fix_from_tpv

    midnight = 1_797_120_000.0  # 2026-12-13T00:00:00Z
    assert utc_near(86399.9, midnight + 0.05) == pytest.approx(midnight - 0.1)  # day before
    assert utc_near(0.0, midnight + 0.12) == pytest.approx(midnight)
    tpv = {"class": "TPV", "mode": 3, "lat": 52.4, "lon": -1.5, "time": "2026-12-13T00:00:00.100Z"}
    fix = fix_from_tpv(tpv, midnight + 0.2, None)
    assert isinstance(fix, GnssFix) and fix.utc_s == pytest.approx(midnight + 0.1)
    bad = fix_from_tpv(tpv | {"time": "yesterday"}, midnight + 0.2, None)
    assert isinstance(bad, GnssFix) and bad.utc_s is None
