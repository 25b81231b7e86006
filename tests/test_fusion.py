"""The EKF on synthetic drives generated here: calibration, gating, outages, persistence, edges.

Each drive is integrated at 50 Hz from a speed and yaw-rate profile (corners of 90 degrees
between straight legs, the way a route from A to B looks), then reported at 10 Hz the way
the pipeline feeds the filter: wheel odometry that under-reads distance by 0.9 % and a gyro
reading -0.4 deg/s with no rotation (the RAV4 of issue 4), and a GNSS antenna 1.2 m ahead of
the rear axle whose fixes carry a 3 m Gauss-Markov error (tau 60 s) plus 0.3 m white noise,
with a Doppler course and speed (0.1 m/s white noise per axis).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import statistics
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from whonetd.core.fusion import (
    N_STATES,
    SNAPSHOT_VERSION,
    Filter,
    FilterConfig,
    States,
    UpdateResult,
    receiver_transition,
)

DT_S = 0.1  # filter step, s
SUBSTEPS = 5  # truth integration steps per filter step
ODO_FACTOR = 0.991  # odometry reports 0.991 of the true distance (under-reads 0.9 %)
TRUE_SCALE = 1.0 / ODO_FACTOR  # what the wheel scale must converge to
BIAS_DEG_S = -0.4  # gyro bias, deg/s, counter-clockwise positive
ANTENNA_M = 1.2
GNSS_SIGMA_M = 3.0


@dataclass
class Drive:
    """Truth at the end of each 10 Hz step and what the sensors said over it."""

    east: np.ndarray  # m, rear axle
    north: np.ndarray
    track: np.ndarray  # rad, clockwise from north
    ds: np.ndarray  # m, odometry over the step, before any scale
    dpsi: np.ndarray  # rad, integrated gyro reading over the step, CCW
    fix_e: np.ndarray  # m, antenna fix
    fix_n: np.ndarray
    course: np.ndarray  # deg
    speed: np.ndarray  # m/s, unsigned
    slow: np.ndarray  # m, (n, 2): the receiver's Gauss-Markov error in each fix

    def __len__(self) -> int:
        return len(self.ds)

    def t(self, j: int) -> float:
        return (j + 1) * DT_S


def make_drive(
    duration_s: float,
    seed: int,
    *,
    straight: bool = False,
    speed_mps: float | None = None,
    reverse: tuple[float, float, float] | None = None,
    tau_s: float = 60.0,
    track0_rad: float = 0.3,
) -> Drive:
    """A synthetic drive; ``reverse`` = (start s, end s, speed m/s < 0) replaces the profile."""
    rng = np.random.default_rng(seed)
    n = round(duration_s / DT_S)
    speed = np.empty(n)
    yaw = np.empty(n)
    k, v, sign, leg = 0, 12.0, 1.0, True
    while k < n:
        if straight or leg:
            seg = int(rng.uniform(15, 40) / DT_S)
            target = speed_mps or rng.uniform(11, 20)
            turn = 0.0 if straight else rng.uniform(-0.015, 0.015)
        else:
            rate = rng.uniform(0.15, 0.3)
            seg = int(math.pi / 2 / rate / DT_S)
            target, turn, sign = 8.0, sign * rate, -sign
        leg = not leg
        for j in range(k, min(k + seg, n)):
            v += (target - v) * 0.03
            speed[j] = v
            yaw[j] = turn
        k += seg
    if reverse is not None:
        i0, i1 = round(reverse[0] / DT_S), round(reverse[1] / DT_S)
        speed[i0:i1] = reverse[2]
        yaw[i0:i1] = 0.03
    east = np.empty(n)
    north = np.empty(n)
    track = np.empty(n)
    ds = np.empty(n)
    ve = np.empty(n)
    vn = np.empty(n)
    e = nn = 0.0
    psi = track0_rad
    h = DT_S / SUBSTEPS
    for j in range(n):
        # the rear axle slides to the outside of the turn at its slip angle (clockwise in a
        # left turn, where yaw > 0): the filter's own coefficient
        slip = math.radians(FilterConfig.rear_slip_deg_per_mps2) * speed[j] * yaw[j]
        for _ in range(SUBSTEPS):
            mid = psi - 0.5 * yaw[j] * h + slip
            e += speed[j] * h * math.sin(mid)
            nn += speed[j] * h * math.cos(mid)
            psi -= yaw[j] * h
        east[j], north[j], track[j] = e, nn, psi
        ds[j] = speed[j] * DT_S * ODO_FACTOR
        # antenna velocity: v * travel + a * (clockwise track rate) * right
        ve[j] = speed[j] * math.sin(psi + slip) - ANTENNA_M * yaw[j] * math.cos(psi)
        vn[j] = speed[j] * math.cos(psi + slip) + ANTENNA_M * yaw[j] * math.sin(psi)
    dpsi = (yaw + math.radians(BIAS_DEG_S)) * DT_S + rng.normal(0.0, 1.5e-4, n)
    phi = math.exp(-DT_S / tau_s)
    gm = np.empty((n, 2))
    g = rng.normal(0.0, GNSS_SIGMA_M, 2)
    for j in range(n):
        g = phi * g + rng.normal(0.0, GNSS_SIGMA_M * math.sqrt(1.0 - phi * phi), 2)
        gm[j] = g
    fix_e = east + ANTENNA_M * np.sin(track) + gm[:, 0] + rng.normal(0.0, 0.3, n)
    fix_n = north + ANTENNA_M * np.cos(track) + gm[:, 1] + rng.normal(0.0, 0.3, n)
    ve += rng.normal(0.0, 0.1, n)
    vn += rng.normal(0.0, 0.1, n)
    course = np.degrees(np.arctan2(ve, vn)) % 360.0
    return Drive(east, north, track, ds, dpsi, fix_e, fix_n, course, np.hypot(ve, vn), gm)


def offset(*, east: float = 0.0, track: float = 0.0) -> np.ndarray:
    """A state-vector offset moving the position east (m) and turning the track (rad)."""
    d = np.zeros(N_STATES)
    d[States.EAST_M], d[States.TRACK_RAD] = east, track
    return d


def config(**kw) -> FilterConfig:
    return FilterConfig(antenna_forward_m=ANTENNA_M, **kw)


def run(
    flt: Filter,
    drive: Drive,
    *,
    start: int = 0,
    stop: int | None = None,
    gnss_until_s: float = math.inf,
    course: bool = True,
) -> tuple[np.ndarray, np.ndarray, Counter]:
    """Feed steps [start, stop); GNSS only before ``gnss_until_s``. Returns error, eph, results."""
    stop = len(drive) if stop is None else stop
    err = np.empty(stop - start)
    eph = np.empty(stop - start)
    results: Counter = Counter()
    for i, j in enumerate(range(start, stop)):
        flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
        if drive.t(j) < gnss_until_s:
            results[flt.update_position(drive.fix_e[j], drive.fix_n[j], GNSS_SIGMA_M)] += 1
            if course:
                flt.update_course(drive.course[j], drive.speed[j])
        err[i] = math.hypot(flt.east_m - drive.east[j], flt.north_m - drive.north[j])
        eph[i] = flt.eph_m()
    return err, eph, results


def scale_error(flt: Filter) -> float:
    return abs(flt.wheel_scale / TRUE_SCALE - 1.0)


def bias_error_deg_s(flt: Filter) -> float:
    return abs(math.degrees(flt.yaw_bias_rad_s) - BIAS_DEG_S)


def track_error_deg(flt: Filter, drive: Drive, j: int) -> float:
    return abs((flt.track_deg - math.degrees(drive.track[j]) + 180.0) % 360.0 - 180.0)


# --- (1) calibration ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2])
def test_calibrates_from_positions_alone(seed):
    """Fixes only, no course or speed: scale within 0.2 % and bias within 0.05 deg/s in 10 min."""
    drive = make_drive(600.0, seed)
    flt = Filter(config())
    _, _, results = run(flt, drive, stop=3000, course=False)
    assert bias_error_deg_s(flt) < 0.05  # after 5 minutes
    run(flt, drive, start=3000, course=False)
    assert scale_error(flt) < 0.002
    assert bias_error_deg_s(flt) < 0.05
    assert results[UpdateResult.REJECTED] == 0


def test_calibration_report_shows_how_far_the_calibration_has_come():
    """The report starts at the priors' sigmas, which shrink with fixes; uncalibrated they
    are exactly 0 (nothing is being learnt)."""
    fresh = Filter(config()).calibration()
    assert fresh == {
        "wheel_scale": 1.0,
        "wheel_scale_sigma": 0.03,
        "yaw_bias_deg_s": 0.0,
        "yaw_bias_sigma_deg_s": 1.0,
        "yaw_scale_error": 0.0,
        "yaw_scale_error_sigma": 0.02,
    }
    drive = make_drive(120.0, 5)
    flt = Filter(config())
    run(flt, drive, course=False)
    learnt = flt.calibration()
    assert learnt["wheel_scale"] == pytest.approx(TRUE_SCALE, abs=0.003)
    assert learnt["wheel_scale_sigma"] < 0.01
    assert learnt["yaw_bias_deg_s"] == pytest.approx(BIAS_DEG_S, abs=0.1)
    assert learnt["yaw_bias_sigma_deg_s"] < 0.1
    frozen = Filter(config(calibrate=False))
    run(frozen, drive, course=False)
    assert {k: v for k, v in frozen.calibration().items() if "sigma" in k} == {
        "wheel_scale_sigma": 0.0,
        "yaw_bias_sigma_deg_s": 0.0,
        "yaw_scale_error_sigma": 0.0,
    }


@pytest.mark.parametrize("seed", [3, 4])
def test_calibrates_in_minutes_with_doppler(seed):
    """Fixes with course and speed: scale within 0.2 % and bias within 0.05 deg/s in 3 min."""
    drive = make_drive(180.0, seed)
    flt = Filter(config())
    run(flt, drive)
    assert scale_error(flt) < 0.002
    assert bias_error_deg_s(flt) < 0.05
    assert math.sqrt(flt.P[States.WHEEL_SCALE, States.WHEEL_SCALE]) < 0.002


# --- (2) gating ----------------------------------------------------------------------------


def test_rejects_a_100_m_jump_and_accepts_the_fixes_after_it():
    drive = make_drive(120.0, 5)
    flt = Filter(config())
    run(flt, drive, stop=600)
    for j in range(600, 610):  # one second of multipath 100 m east
        flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
        jumped = flt.update_position(drive.fix_e[j] + 100.0, drive.fix_n[j], GNSS_SIGMA_M)
        assert jumped is UpdateResult.REJECTED
    err, _, results = run(flt, drive, start=610)
    assert results[UpdateResult.ACCEPTED] == len(drive) - 610
    assert err.max() < 10.0


def _moved(drive: Drive, east: float | np.ndarray, north: float | np.ndarray = 0.0) -> Drive:
    """The drive with every fix moved by ``east``, ``north`` (m; per step where arrays): a
    reflection on the fixes, the truth unchanged."""
    return dataclasses.replace(drive, fix_e=drive.fix_e + east, fix_n=drive.fix_n + north)


@pytest.mark.parametrize("seed", [5, 7])
def test_a_step_in_the_fixes_is_split_after_two_seconds_and_eph_covers_it(seed):
    """Fixes that step by 6.7 m for 20 s (multipath): after two seconds the step is split
    between position and receiver error instead of 5 s of rejections and a re-initialisation
    onto it; the step back likewise; every fix stays within its eph, the bias kept."""
    drive = make_drive(120.0, seed)
    flt = Filter(config())
    run(flt, drive, stop=600)
    err, eph, results = run(flt, _moved(drive, 6.0, -3.0), start=600, stop=800)
    assert results[UpdateResult.INITIALISED] == 1 and results[UpdateResult.REJECTED] == 20
    after_err, after_eph, after = run(flt, drive, start=800)
    # A step back within a minute of a split needs twice the run; by then the receiver
    # error's variance has grown enough for the fixes to pass the gate again.
    assert after[UpdateResult.REJECTED] <= 41 and after[UpdateResult.ACCEPTED] >= 359
    assert flt.steps_absorbed in (1, 2)
    assert np.all(err <= eph) and np.all(after_err <= after_eph)
    assert bias_error_deg_s(flt) < 0.05
    old = Filter(config(step_rejections=0))  # without the split: rejections, then a reinit
    run(old, drive, stop=600)
    _, _, old_results = run(old, _moved(drive, 6.0, -3.0), start=600, stop=800)
    assert old_results[UpdateResult.REJECTED] >= 50


def test_a_jump_inside_the_gate_is_split_at_once_and_widens_eph():
    """Fixes that jump by 2 m (a reflection smaller than the gate) pass it beyond its 99 %
    point: the jump goes in as variance before the fix is fused, so eph grows to cover both
    readings; without the split eph does not move, nor in the smooth (second-order) model.
    A receiver that keeps to its model (every drive here, 5 minutes each) never jumps."""
    drive = make_drive(120.0, 5)
    eph_after = {}
    for jump_chi2 in (FilterConfig.jump_chi2, math.inf):
        flt = Filter(config(jump_chi2=jump_chi2))
        run(flt, drive, stop=600)
        before = flt.eph_m()
        err, eph, results = run(flt, _moved(drive, 1.6, 1.2), start=600, stop=800)
        assert results[UpdateResult.ACCEPTED] == 200 and flt.steps_absorbed == 0
        assert np.all(err <= eph) and bias_error_deg_s(flt) < 0.05
        eph_after[jump_chi2] = eph[0] - before
    assert eph_after[FilterConfig.jump_chi2] > 0.5 and eph_after[math.inf] < 0.05
    smooth = Filter(config(gnss_order=2))
    run(smooth, drive, stop=600)
    run(smooth, _moved(drive, 1.6, 1.2), start=600, stop=800)
    assert smooth.jumps_absorbed == 0
    for seed in (1, 2):
        steady = Filter(config())
        run(steady, make_drive(300.0, seed))
        assert steady.jumps_absorbed == 0


@pytest.mark.parametrize("period_s", [1.0, 4.0])
def test_fixes_that_flip_between_two_tracks_are_not_split_by_turns(period_s):
    """Reflections that come and go every second are rejected as before (a split needs a
    two-second run); every 4 s, each split doubles the run the next one needs, so the
    filter does not wander from split to split, and every fix stays within its eph."""
    drive = make_drive(200.0, 5)
    flt = Filter(config())
    run(flt, drive, stop=600)
    period = round(period_s / DT_S)
    flips = np.where((np.arange(len(drive)) - 600) // period % 2 == 1, 6.0, 0.0)
    err, eph, _ = run(flt, _moved(drive, flips), start=600, stop=1800)
    assert flt.steps_absorbed == (0 if period_s < 2.0 else 2)
    # at most the 6 m between the tracks plus the receiver's own 3 m sigma off
    assert max(err) < 9.0 and np.all(err <= eph)


def test_scattered_outliers_are_no_step():
    """Fixes 8 m off to alternate sides for a second are rejected, not split."""
    drive = make_drive(120.0, 5)
    flt = Filter(config())
    run(flt, drive, stop=600)
    for k, j in enumerate(range(600, 610)):
        flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
        side = 8.0 if k % 2 else -8.0
        r = flt.update_position(drive.fix_e[j] + side, drive.fix_n[j], GNSS_SIGMA_M)
        assert r is UpdateResult.REJECTED
    assert flt.steps_absorbed == 0


def test_reinitialises_after_persistent_rejections():
    """A filter that really is off (GNSS 200 m away for seconds) re-initialises on the fixes."""
    drive = make_drive(120.0, 6)
    flt = Filter(config())
    run(flt, drive, stop=300)
    flt.restore(flt.snapshot() | {"x": (flt.x + offset(east=200.0)).tolist()}, off_s=0.0)
    results = []
    for j in range(300, 400):
        flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
        results.append(flt.update_position(drive.fix_e[j], drive.fix_n[j], GNSS_SIGMA_M))
    first = results.index(UpdateResult.INITIALISED)
    assert set(results[:first]) == {UpdateResult.REJECTED}
    assert 5.0 <= first * DT_S <= 6.0  # FilterConfig.reinit_after_s
    assert set(results[first + 1 :]) == {UpdateResult.ACCEPTED}
    assert math.hypot(flt.east_m - drive.east[399], flt.north_m - drive.north[399]) < 10.0


# --- (3) --no-calibrate ------------------------------------------------------------------


def test_no_calibrate_keeps_scale_one_and_bias_zero_exactly():
    drive = make_drive(120.0, 7)
    flt = Filter(config(calibrate=False))
    run(flt, drive)
    assert flt.wheel_scale == 1.0
    assert flt.yaw_bias_rad_s == 0.0
    assert not flt.P[States.CALIBRATION, :].any()
    assert not flt.P[:, States.CALIBRATION].any()
    assert flt.update_speed(15.0) is UpdateResult.IGNORED


# --- (4) and (5) outages -----------------------------------------------------------------


def outage_errors(drive: Drive, gnss_s: float, outage_s: float) -> tuple[float, float]:
    """End errors (m) of the calibrated and the uncalibrated filter after the outage."""
    stop = round((gnss_s + outage_s) / DT_S)
    ends = []
    for calibrate in (True, False):
        flt = Filter(config(calibrate=calibrate))
        err, _, _ = run(flt, drive, stop=stop, gnss_until_s=gnss_s)
        ends.append(float(err[-1]))
    return ends[0], ends[1]


@pytest.mark.parametrize("seed", [8, 9])
def test_120_s_outage_error_at_least_10x_below_uncalibrated(seed):
    drive = make_drive(300.0 + 120.0, seed)
    calibrated, uncalibrated = outage_errors(drive, 300.0, 120.0)
    assert calibrated * 10.0 < uncalibrated
    assert calibrated < 25.0


def test_rav4_story_40_s_outage_after_20_s_of_gnss():
    """Issue 4: uncalibrated about 94 m off after 40 s; calibrated from 20 s of this harsh
    receiver (3 m Gauss-Markov, tau 60 s) the dead reckoning (end error with the receiver's
    error at the outage start taken out) is a few metres (measured 2.9-17 m, median 7.8)."""
    dr, unc = [], []
    for seed in (10, 11, 12, 13):
        drive = make_drive(60.0, seed, straight=True, speed_mps=15.0)
        flt = Filter(config())
        run(flt, drive, stop=600, gnss_until_s=20.0)
        end = np.array([flt.east_m - drive.east[-1], flt.north_m - drive.north[-1]])
        dr.append(float(np.hypot(*(end - drive.slow[198]))))
        unc.append(outage_errors(drive, 20.0, 40.0)[1])
    assert all(50.0 < u < 150.0 for u in unc)
    assert statistics.median(dr) < 10.0, dr


# --- (6) persistence -----------------------------------------------------------------------


def test_snapshot_restore_round_trip_and_covariance_growth():
    drive = make_drive(60.0, 11)
    flt = Filter(config())
    run(flt, drive)
    snap = json.loads(json.dumps(flt.snapshot()))
    back = Filter(config())
    back.restore(snap, off_s=0.0)
    assert back.initialised and back.heading_known
    np.testing.assert_array_equal(back.x, flt.x)
    grown = back.P - flt.P
    cfg = config()
    pos = States.POSITION_M
    np.testing.assert_allclose(np.diag(grown)[pos], cfg.off_position_sigma_m**2)
    assert grown[States.TRACK_RAD, States.TRACK_RAD] == pytest.approx(
        math.radians(cfg.off_track_sigma_deg) ** 2
    )
    np.testing.assert_allclose(grown[States.CALIBRATION, States.CALIBRATION], 0.0)
    assert back.eph_m() > flt.eph_m()

    hour, week = Filter(config()), Filter(config())
    hour.restore(snap, off_s=3600.0)
    week.restore(snap, off_s=7 * 86400.0)
    cap = cfg.off_position_sigma_m + cfg.off_position_cap_m
    assert back.eph_m() < hour.eph_m() < week.eph_m()
    assert week.P[States.EAST_M, States.EAST_M] == pytest.approx(
        flt.P[States.EAST_M, States.EAST_M] + cap**2
    )


def test_restore_rejects_a_malformed_snapshot():
    flt = Filter(config())
    with pytest.raises(ValueError, match="version 1 expects x of 5 and P of 5x5"):
        flt.restore({"x": [0.0] * 4, "P": np.eye(N_STATES).tolist(), "initialised": True}, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        flt.restore({"x": [math.nan] * 5, "P": np.eye(5).tolist(), "initialised": True}, 0.0)
    with pytest.raises(ValueError, match="missing or malformed"):
        flt.restore({"x": [0.0] * 5}, 0.0)
    assert not flt.initialised


def test_uncalibrated_restore_stays_frozen():
    flt = Filter(config())
    run(flt, make_drive(60.0, 12))
    frozen = Filter(config(calibrate=False))
    frozen.restore(flt.snapshot(), off_s=10.0)
    assert frozen.wheel_scale == 1.0
    assert frozen.yaw_bias_rad_s == 0.0


# --- (7) eph -----------------------------------------------------------------------------


def test_eph_grows_through_an_outage_and_shrinks_after():
    drive = make_drive(240.0, 13)
    flt = Filter(config())
    assert flt.eph_m() == math.inf
    _, eph, _ = run(flt, drive, stop=1800, gnss_until_s=120.0)
    outage = eph[1200:]
    assert np.all(np.diff(outage) >= 0.0)
    assert outage[-1] > 2.0 * outage[0]
    _, after, _ = run(flt, drive, start=1800)
    assert after[-1] < outage[-1]


# --- (8) bad input -----------------------------------------------------------------------


def test_non_finite_input_is_ignored_and_state_stays_finite():
    drive = make_drive(60.0, 14)
    flt = Filter(config())
    run(flt, drive, stop=300)
    x, p = flt.x, flt.P
    nan, inf = math.nan, math.inf
    assert flt.update_position(nan, 0.0, 3.0) is UpdateResult.IGNORED
    assert flt.update_position(0.0, inf, 3.0) is UpdateResult.IGNORED
    assert flt.update_position(0.0, 0.0, nan) is UpdateResult.IGNORED
    assert flt.update_position(0.0, 0.0, -1.0) is UpdateResult.IGNORED
    assert flt.update_course(nan, 10.0) is UpdateResult.IGNORED
    assert flt.update_course(90.0, inf) is UpdateResult.IGNORED
    assert flt.update_speed(nan) is UpdateResult.IGNORED
    flt.predict(nan, 0.0, DT_S, gyro=True)
    flt.predict(1.0, inf, DT_S, gyro=True)
    flt.predict(1.0, 0.0, nan, gyro=False)
    flt.predict(50.0, 0.0, DT_S, gyro=True)  # 500 m/s
    flt.displace(nan)
    assert flt.ignored_inputs == 12
    np.testing.assert_array_equal(flt.x, x)
    np.testing.assert_array_equal(flt.P, p)
    err, _, _ = run(flt, drive, start=300)
    assert err.max() < 10.0


def test_non_finite_state_falls_back_to_the_last_good_one():
    drive = make_drive(30.0, 15)
    flt = Filter(config())
    run(flt, drive, stop=200)
    good = flt.x
    flt._x[States.TRACK_RAD] = math.nan  # what a numerical blow-up would leave
    flt.predict(1.0, 0.0, DT_S, gyro=True)
    assert np.all(np.isfinite(flt.x)) and np.all(np.isfinite(flt.P))
    np.testing.assert_array_equal(flt.x, good)
    assert flt.finite_resets == 1


# --- (9) reversing and heading ----------------------------------------------------------


def test_reversing_moves_backwards_and_course_keeps_the_nose():
    """Reverse at 4 m/s for 15 s: the course points behind the nose and must not flip it."""
    drive = make_drive(90.0, 16, straight=True, speed_mps=10.0, reverse=(40.0, 55.0, -4.0))
    flt = Filter(config())
    run(flt, drive, stop=390)
    assert flt.speed_mps > 0.0
    before = (flt.east_m, flt.north_m, flt.track_deg)
    err, _, results = run(flt, drive, start=390, stop=550)
    assert flt.speed_mps < 0.0
    moved = np.array([flt.east_m - before[0], flt.north_m - before[1]])
    nose = np.array([math.sin(math.radians(before[2])), math.cos(math.radians(before[2]))])
    true_moved = np.array([drive.east[549] - drive.east[389], drive.north[549] - drive.north[389]])
    assert moved @ nose < -45.0  # 1 s at 10 m/s forwards, then 15 s at 4 m/s backwards
    assert np.hypot(*(moved - true_moved)) < 2.0
    assert track_error_deg(flt, drive, 549) < 2.0
    assert err.max() < 8.0
    assert results[UpdateResult.REJECTED] == 0
    course_back = (math.degrees(drive.track[549]) + 180.0) % 360.0
    assert flt.update_course(course_back, 4.0, reversing=True) is UpdateResult.ACCEPTED
    assert flt.update_course(course_back, 4.0) is UpdateResult.ACCEPTED  # sign of the last ds
    assert track_error_deg(flt, drive, 549) < 2.0


@pytest.mark.parametrize("true_track_deg", [30.0, 200.0])
def test_heading_from_two_fixes_without_course(true_track_deg):
    drive = make_drive(
        30.0, 17, straight=True, speed_mps=12.0, track0_rad=math.radians(true_track_deg)
    )
    flt = Filter(config())
    _, _, results = run(flt, drive, stop=20, course=False)
    assert results[UpdateResult.INITIALISED] == 1
    assert not flt.heading_known
    run(flt, drive, start=20, course=False)
    assert flt.heading_known
    assert track_error_deg(flt, drive, len(drive) - 1) < 5.0


def test_heading_from_the_first_course():
    drive = make_drive(10.0, 18, track0_rad=math.radians(250.0))
    flt = Filter(config())
    flt.predict(drive.ds[0], drive.dpsi[0], DT_S, gyro=True)
    assert flt.update_position(drive.fix_e[0], drive.fix_n[0], GNSS_SIGMA_M) is (
        UpdateResult.INITIALISED
    )
    assert flt.update_course(drive.course[0], drive.speed[0]) is UpdateResult.INITIALISED
    assert flt.heading_known
    assert track_error_deg(flt, drive, 0) < 2.0
    assert flt.update_course(drive.course[0], 2.0) is UpdateResult.IGNORED  # too slow


def test_wheel_heading_holds_the_bias_and_scales_the_turn():
    # a 10 m/s^2 turn: the nose alone here (the slide is tested with the corner below)
    flt = Filter(config(rear_slip_deg_per_mps2=0.0))
    flt.update_position(0.0, 0.0, 1.0)
    flt.update_course(90.0, 10.0)
    bias = flt.yaw_bias_rad_s
    p_bias = flt.P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S]
    east, north = flt.east_m, flt.north_m
    flt.predict(1.0, 0.1, DT_S, gyro=False)  # left turn of 0.1 rad from the wheels
    assert flt.track_deg == pytest.approx(90.0 - math.degrees(0.1))
    assert flt.east_m - east == pytest.approx(math.sin(math.radians(90.0) - 0.05))
    assert flt.north_m - north == pytest.approx(math.cos(math.radians(90.0) - 0.05))
    assert flt.yaw_bias_rad_s == bias
    assert flt.P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] > p_bias  # random walk only
    assert flt.P[States.TRACK_RAD, States.YAW_BIAS_RAD_S] == 0.0


def _circle(flt: Filter, speed_mps: float, rate_rad_s: float, duration_s: float) -> np.ndarray:
    """Drive ``flt`` (at the origin, nose north, exact calibration) round a left-hand circle,
    the true rear axle sliding out at 0.5 deg per m/s^2; the true position at the end."""
    slip = math.radians(0.5) * speed_mps * rate_rad_s  # clockwise, to the outside
    e = n = 0.0
    psi = 0.0
    for _ in range(round(duration_s / DT_S)):
        mid = psi - 0.5 * rate_rad_s * DT_S + slip
        e += speed_mps * DT_S * math.sin(mid)
        n += speed_mps * DT_S * math.cos(mid)
        psi -= rate_rad_s * DT_S
        flt.predict(speed_mps * DT_S, rate_rad_s * DT_S, DT_S, gyro=True)
    return np.array([e, n])


def test_the_rear_axle_slides_out_of_a_corner_at_its_slip_angle():
    """A 1.5 m/s^2 corner: the filter moves the rear axle 0.75 deg outside its nose, so the
    dead reckoning follows a sliding car where moving along the nose drifts off; the course
    over ground it predicts is the travel's."""
    ends = {}
    for k in (0.5, 0.0):
        flt = Filter(FilterConfig(calibrate=False, rear_slip_deg_per_mps2=k))
        flt.update_position(0.0, 0.0, 0.05)
        flt.update_course(0.0, 15.0)
        truth = _circle(flt, 15.0, 0.1, 30.0)
        ends[k] = math.hypot(flt.east_m - truth[0], flt.north_m - truth[1])
        if k:
            # the true course: the nose (track) plus the slip; fusing it moves the track by
            # almost nothing
            track = flt.track_deg
            course = (track + math.degrees(math.radians(0.5) * 15.0 * 0.1)) % 360.0
            assert flt.update_course(course, 15.0) is UpdateResult.ACCEPTED
            assert abs((flt.track_deg - track + 180.0) % 360.0 - 180.0) < 0.01
    assert ends[0.5] < 0.05
    assert ends[0.0] > 3.0


def test_displace_moves_along_the_nose_times_the_scale():
    flt = Filter(config())
    flt.update_position(0.0, 0.0, 1.0)
    flt.update_course(0.0, 10.0)
    north = flt.north_m
    flt.displace(0.5)
    assert flt.north_m - north == pytest.approx(0.5 * flt.wheel_scale)
    assert flt.east_m == pytest.approx(0.0, abs=1e-12)


def test_standing_still_measures_the_gyro_bias_and_holds_the_heading():
    """Zero angular-rate update: 20 s at a red light learn the RAV4's -0.4 deg/s."""
    rng = np.random.default_rng(19)
    flt = Filter(config())
    flt.update_position(0.0, 0.0, 3.0)
    flt.update_course(45.0, 10.0)
    bias = math.radians(BIAS_DEG_S)
    for _ in range(200):
        flt.predict(0.0, (bias + rng.normal(0.0, 1.5e-3)) * DT_S, DT_S, gyro=True)
    assert bias_error_deg_s(flt) < 0.02
    assert abs(flt.track_deg - 45.0) < 0.1  # only the first second integrated the bias

    uncalibrated = Filter(config(calibrate=False))
    uncalibrated.update_position(0.0, 0.0, 3.0)
    uncalibrated.update_course(45.0, 10.0)
    for _ in range(200):
        uncalibrated.predict(0.0, bias * DT_S, DT_S, gyro=True)
    assert uncalibrated.track_deg == pytest.approx(45.0 - BIAS_DEG_S * 20.0)


def _stop_after_an_outage(batch_s: float) -> list[tuple[float, float]]:
    """Positions at each 0.1 s step of a 10 s stop that follows 90 s of dead reckoning
    with a bias still uncertain (the prior's 1 deg/s; truly 0.05): by then the position is
    correlated with the bias."""
    rng = np.random.default_rng(7)
    flt = Filter(config(zaru_batch_s=batch_s))
    flt.update_position(0.0, 0.0, 3.0)
    flt.update_course(0.0, 15.0)
    bias = math.radians(0.05)
    for _ in range(900):
        flt.predict(1.5, (bias + rng.normal(0.0, 1e-3)) * DT_S, DT_S, gyro=True)
    positions = []
    for _ in range(100):
        flt.predict(0.0, (bias + rng.normal(0.0, 1e-3)) * DT_S, DT_S, gyro=True)
        positions.append((flt.east_m, flt.north_m))
    return positions


def test_a_stop_after_an_outage_moves_the_position_once_a_second():
    """Learning the bias at a stop moves the position (it is correlated with the bias after
    an outage); fused as 1 s means it moves in ten steps to where sample by sample it goes
    in a hundred: the same estimate, without the dot dancing at a red light."""
    batched, sampled = _stop_after_an_outage(1.0), _stop_after_an_outage(0.0)

    def moves(positions: list[tuple[float, float]]) -> list[float]:
        return [math.dist(a, b) for a, b in itertools.pairwise(positions)]

    assert math.dist(sampled[0], sampled[-1]) > 5.0  # the correction this is about
    assert sum(m > 1e-9 for m in moves(batched)) <= 9  # ~1 s of standing before the first
    assert sum(m > 1e-9 for m in moves(sampled)) > 80
    assert math.dist(batched[-1], sampled[-1]) < 0.05 * math.dist(sampled[0], sampled[-1])
    assert sum(moves(batched)) < 0.5 * sum(moves(sampled))


def test_turning_on_the_spot_is_not_taken_for_a_bias():
    """Wheels read zero while creeping (below the sensors' threshold) but the car turns."""
    flt = Filter(config())
    flt.update_position(0.0, 0.0, 3.0)
    flt.update_course(0.0, 10.0)
    for _ in range(50):
        flt.predict(0.0, math.radians(-5.0) * DT_S, DT_S, gyro=True)  # 5 deg/s to the right
    assert flt.track_deg == pytest.approx(25.0, abs=0.5)
    assert flt.yaw_bias_rad_s == 0.0


@pytest.mark.parametrize("course", [True, False])
def test_towed_car_recovers_position_and_heading_keeping_the_calibration(course):
    """Restored 500 m and 115 degrees off: re-initialised twice (position, then heading)."""
    drive = make_drive(120.0, 20)
    flt = Filter(config())
    run(flt, drive, stop=600)
    snap = flt.snapshot()
    x = np.array(snap["x"]) + offset(east=500.0, track=2.0)
    towed = Filter(config())
    towed.restore(snap | {"x": x.tolist()}, off_s=3600.0)
    err, _, results = run(towed, drive, start=600, course=course)
    assert results[UpdateResult.INITIALISED] == 2
    assert err[300:].max() < 10.0  # from 30 s after the restart
    assert scale_error(towed) < 0.005
    assert bias_error_deg_s(towed) < 0.05


def test_a_creeping_turn_after_calibration_is_not_taken_for_a_bias():
    """Once the bias is known, 0.5 deg/s with still wheels is outside the bias gate: a turn."""
    flt = Filter(config())
    flt.update_position(0.0, 0.0, 3.0)
    flt.update_course(0.0, 10.0)
    bias = math.radians(BIAS_DEG_S)
    for _ in range(300):
        flt.predict(0.0, bias * DT_S, DT_S, gyro=True)
    learned = flt.yaw_bias_rad_s
    track = flt.track_deg
    for _ in range(100):
        flt.predict(0.0, (bias + math.radians(0.5)) * DT_S, DT_S, gyro=True)
    assert flt.yaw_bias_rad_s == pytest.approx(learned, abs=math.radians(0.005))
    assert (track - flt.track_deg) % 360.0 == pytest.approx(5.0, abs=0.1)  # 10 s at 0.5 deg/s


@pytest.mark.slow
def test_simulated_drive_outage_through_the_daemon(tmp_path):
    """whonet-sim's car (drifting MEMS gyro, tyre radii, slip, 2 m Gauss-Markov GNSS) replayed
    through the command line: a 120 s outage after 300 s of GNSS ends at least 10x closer to
    the truth than with --no-calibrate (measured: 4.5 m against 545 m)."""
    sim = pytest.importorskip("whonetd.sim")
    from whonetd.core.geodesy import geodesic
    from whonetd.run.cli import main

    drive = sim.simulate("country", 420.0, seed=5, yaw_bias_deg_s=BIAS_DEG_S, pressure_class="A")
    log, csv = sim.write_drive(drive, tmp_path / "country.asc")
    truth = np.genfromtxt(csv, delimiter=",", names=True)
    ends = []
    for flags in ([], ["--no-calibrate"]):
        out = tmp_path / "fixes.jsonl"
        args = ["--replay", str(log), "--fast", "--model", "none", "--outage", "300:120"]
        assert main([*args, "--output-jsonl", str(out), *flags]) == 0
        fixes = [json.loads(line) for line in out.read_text().splitlines()]
        end = [f for f in fixes if 300.0 <= f["t"] < 420.0][-1]
        i = round(end["t"] * 10)
        ends.append(geodesic(end["lat"], end["lon"], truth["lat"][i], truth["lon"][i])[0])
    calibrated, uncalibrated = ends
    assert calibrated * 10.0 < uncalibrated, ends


# --- (10) receiver error states and snapshot versions --------------------------------------


def test_first_fix_makes_position_and_receiver_error_anticorrelated():
    """Only their sum is seen: P(pos, rx) = -sigma^2, so eph is the receiver's, not less."""
    flt = Filter(config())
    flt.update_position(10.0, 20.0, 2.0)
    P = flt.P
    np.testing.assert_allclose(P[States.RECEIVER_M, States.RECEIVER_M], 4.0 * np.eye(2))
    np.testing.assert_allclose(P[States.POSITION_M, States.RECEIVER_M], -4.0 * np.eye(2))
    assert flt.eph_m() > EPH_95 * 2.0


EPH_95 = 2.4477


def test_fix_differences_calibrate_while_absolute_position_stays_uncertain():
    """20 s of fixes, no course: heading and bias come from the track, eph stays > 2 sigma."""
    drive = make_drive(20.0, 21, straight=True, speed_mps=20.0)
    flt = Filter(config())
    run(flt, drive, course=False)
    assert track_error_deg(flt, drive, len(drive) - 1) < 1.0
    assert math.sqrt(flt.P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S]) < math.radians(0.1)
    assert flt.eph_m() > 2.0 * GNSS_SIGMA_M  # the 3 m slow error is not averaged away


def test_receiver_error_decays_as_gauss_markov_without_fixes():
    flt = Filter(config())
    flt.update_position(0.0, 0.0, 2.0)
    flt._x[States.RECEIVER_EAST_M] = 1.0
    tau = flt.config.gnss_tau_s
    for _ in range(100):
        flt.predict(0.0, 0.0, tau / 100, gyro=False)
    assert flt.receiver_error_m[0] == pytest.approx(math.exp(-1.0), rel=1e-6)
    assert flt.P[States.RECEIVER_EAST_M, States.RECEIVER_EAST_M] == pytest.approx(4.0, rel=1e-6)


def test_uncertainty_grows_with_time_not_only_distance():
    """Creeping at 0.1 m/s for 100 s adds 10 m; the time term must dominate it."""
    flt = Filter(config())
    flt.update_position(0.0, 0.0, 2.0)
    flt.update_course(0.0, 10.0)
    before = flt.eph_m()
    for _ in range(1000):
        flt.predict(0.01, 0.0, DT_S, gyro=True)
    grown = flt.P[States.EAST_M, States.EAST_M] + flt.P[States.NORTH_M, States.NORTH_M]
    assert flt.eph_m() > before
    assert grown > 4.0 + 4.0 + 100.0 * flt.config.position_var_m2_per_s


def test_version_1_snapshot_migrates_keeping_position_and_calibration():
    old = {
        "version": 1,
        "x": [100.0, -50.0, 1.0, 1.012, math.radians(-0.4)],
        "P": np.diag([4.0, 4.0, 1e-4, 1e-6, 1e-8]).tolist(),
        "initialised": True,
        "heading_known": True,
    }
    flt = Filter(config())
    flt.restore(json.loads(json.dumps(old)), off_s=0.0)
    np.testing.assert_array_equal(flt.x[:5], old["x"])
    assert flt.receiver_error_m == (0.0, 0.0)
    assert flt.P[States.RECEIVER_EAST_M, States.RECEIVER_EAST_M] == flt.config.gnss_sigma_m**2
    assert flt.yaw_scale_error == 0.0
    assert flt.P[States.YAW_SCALE_ERROR, States.YAW_SCALE_ERROR] == flt.config.yaw_scale_sigma0**2
    assert flt.snapshot()["version"] == SNAPSHOT_VERSION
    assert len(flt.snapshot()["x"]) == N_STATES


def _older_snapshot(snap: dict, version: int, states: int) -> dict:
    """``snap`` as an older version that held only its first ``states`` states."""
    return {
        "version": version,
        "states": states,
        "x": snap["x"][:states],
        "P": [row[:states] for row in snap["P"][:states]],
        "initialised": True,
        "heading_known": True,
    }


def test_version_2_snapshot_migrates_keeping_everything_it_holds():
    """An upgrade from the seven-state filter keeps position, heading, calibration and the
    receiver error with their covariances; the yaw-rate scale error starts at its prior."""
    flt = Filter(config())
    run(flt, make_drive(30.0, 22))
    snap = flt.snapshot()
    old = _older_snapshot(snap, 2, 7)
    upgraded = Filter(config())
    upgraded.restore(json.loads(json.dumps(old)), off_s=0.0)
    np.testing.assert_array_equal(upgraded.x[:7], old["x"])
    P = upgraded.P
    assert P[States.EAST_M, States.RECEIVER_EAST_M] == old["P"][0][5]
    assert P[States.YAW_SCALE_ERROR, States.YAW_SCALE_ERROR] == config().yaw_scale_sigma0 ** 2
    assert not P[States.YAW_SCALE_ERROR, : States.YAW_SCALE_ERROR].any()
    frozen = Filter(config(calibrate=False))
    frozen.restore(json.loads(json.dumps(old)), 0.0)
    assert frozen.yaw_scale_error == 0.0 and frozen.P[States.YAW_SCALE_ERROR].sum() == 0.0


def test_version_3_snapshot_migrates_and_each_order_takes_the_rate_it_carries():
    """An upgrade from the eight-state filter keeps all it holds; the receiver error's rate
    starts at zero, with its stationary variance at second order and held (zero) at first.
    A second-order snapshot restored into a first-order filter drops the rate."""
    flt = Filter(config())
    run(flt, make_drive(30.0, 23))
    snap = flt.snapshot()
    old = _older_snapshot(snap, 3, 8)
    rate = States.RECEIVER_RATE_MPS
    for order, var in ((1, 0.0), (2, (config().gnss_sigma_m / config().gnss_tau_s) ** 2)):
        upgraded = Filter(config(gnss_order=order))
        upgraded.restore(json.loads(json.dumps(old)), off_s=0.0)
        np.testing.assert_array_equal(upgraded.x[:8], old["x"])
        np.testing.assert_array_equal(upgraded.P[:2, 2:8], np.array(old["P"])[:2, 2:8])
        assert not upgraded.x[rate].any()
        np.testing.assert_array_equal(np.diag(upgraded.P)[rate], [var, var])
    smooth = Filter(config(gnss_order=2))
    run(smooth, make_drive(30.0, 23))
    assert np.diag(smooth.P)[rate].min() > 0.0
    rough = Filter(config())
    rough.restore(json.loads(json.dumps(smooth.snapshot())), off_s=0.0)
    assert not rough.x[rate].any() and not rough.P[rate].any()


def test_second_order_receiver_error_decays_with_its_rate_and_keeps_its_variance():
    """At second order a receiver error with no rate decays as (1 + u) e^-u over u time
    constants (first order: e^-u); the transition keeps the stationary covariance."""
    flt = Filter(config(gnss_order=2))
    flt.update_position(0.0, 0.0, 2.0)
    flt._x[States.RECEIVER_EAST_M] = 1.0
    tau = flt.config.gnss_tau_s
    for _ in range(100):
        flt.predict(0.0, 0.0, tau / 100, gyro=False)
    assert flt.receiver_error_m[0] == pytest.approx(2.0 * math.exp(-1.0), rel=1e-6)
    for order, rate_var in ((1, 0.0), (2, (2.0 / 60.0) ** 2)):
        phi, q = receiver_transition(order, 60.0, 2.0, 0.7)
        stationary = np.diag([4.0, rate_var])
        np.testing.assert_allclose(phi @ stationary @ phi.T + q, stationary, atol=1e-12)


def test_second_order_receiver_differences_are_smaller_over_seconds():
    """With the same sigma and time constant, the second-order receiver's error changes
    less over 20 s (a third as much: 1 - (1 + u) e^-u against 1 - e^-u at u = 1/3), so the
    track of 20 s of fixes calibrates more: its yaw-rate bias sigma ends lower."""
    sigmas = {}
    for order in (1, 2):
        flt = Filter(config(gnss_order=order))
        run(flt, make_drive(20.0, 24))
        sigmas[order] = math.sqrt(flt.P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S])
    assert sigmas[2] < 0.8 * sigmas[1]


def _with_yaw_scale_error(drive: Drive, error: float) -> Drive:
    """The same drive with a gyro that reads (1 + error) times every turn."""
    turns = -np.diff(np.concatenate([[drive.track[0]], drive.track]))
    turns[0] = 0.0
    return dataclasses.replace(drive, dpsi=drive.dpsi + error * turns)


def test_the_yaw_rate_sensors_sensitivity_is_calibrated_from_the_turns():
    """A gyro 1 % too sensitive, 10 minutes of turns with GNSS: the error is learnt to
    0.2 %, and a 90 degree turn after an outage then leaves 0.2 deg of heading error, not 0.9.
    Uncalibrated, it stays exactly 0."""
    drive = _with_yaw_scale_error(make_drive(600.0, 31), 0.01)
    flt = Filter(config())
    run(flt, drive)
    assert flt.yaw_scale_error == pytest.approx(0.01, abs=0.002)
    sigma = math.sqrt(flt.P[States.YAW_SCALE_ERROR, States.YAW_SCALE_ERROR])
    assert sigma < 0.5 * config().yaw_scale_sigma0
    frozen = Filter(config(calibrate=False))
    run(frozen, drive)
    assert frozen.yaw_scale_error == 0.0


def good_snapshot() -> dict:
    flt = Filter(config())
    run(flt, make_drive(30.0, 22))
    return flt.snapshot()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"version": 9}, "version 9 unknown"),
        ({"initialised": 1}, "booleans"),
        ({"x": [0.0] * N_STATES}, "wheel scale out of range"),
        ({"states": 7, "P": (-np.eye(N_STATES)).tolist()}, "positive definite"),
    ],
)
def test_bad_snapshot_fields_raise_the_state_error_and_leave_the_filter(change, message):
    from whonetd.errors import SnapshotError, StateError

    flt = Filter(config())
    with pytest.raises(SnapshotError, match=message) as err:
        flt.restore(good_snapshot() | change, 0.0)
    assert isinstance(err.value, StateError) and isinstance(err.value, ValueError)
    assert not flt.initialised


def test_a_tyre_reset_keeps_the_gyros_sensitivity_and_a_new_car_drops_it():
    """?CALIBRATION reset (new tyres) resets wheel scale and bias only; a state file of another
    car (``yaw_scale=True``) drops the sensitivity as well, back to its prior."""
    flt = Filter(config())
    run(flt, _with_yaw_scale_error(make_drive(300.0, 31), 0.01))
    learnt = flt.yaw_scale_error
    assert learnt > 0.005
    flt.reset_calibration()
    assert flt.wheel_scale == 1.0 and flt.yaw_bias_rad_s == 0.0
    assert flt.yaw_scale_error == learnt
    flt.reset_calibration(yaw_scale=True)
    assert flt.yaw_scale_error == 0.0
    assert flt.P[States.YAW_SCALE_ERROR, States.YAW_SCALE_ERROR] == config().yaw_scale_sigma0 ** 2


def test_a_yaw_rate_scale_error_beyond_20_percent_is_refused():
    from whonetd.errors import SnapshotError

    snap = good_snapshot()
    x = np.array(snap["x"])
    x[States.YAW_SCALE_ERROR] = 0.5
    with pytest.raises(SnapshotError, match="yaw-rate scale error out of range"):
        Filter(config()).restore(snap | {"x": x.tolist()}, 0.0)


def test_asymmetric_or_out_of_range_covariance_and_track_are_refused():
    from whonetd.errors import SnapshotError

    snap = good_snapshot()
    P = np.array(snap["P"])
    P[0, 1] += 1.0
    with pytest.raises(SnapshotError, match="not symmetric"):
        Filter(config()).restore(snap | {"P": P.tolist()}, 0.0)
    x = np.array(snap["x"])
    x[States.TRACK_RAD] = 7.0
    with pytest.raises(SnapshotError, match="track out of range"):
        Filter(config()).restore(snap | {"x": x.tolist()}, 0.0)


def test_the_fixes_before_the_heading_count_once_two_fixes_give_it():
    """A smooth receiver's fixes before the heading is known (until two are 30 m apart)
    only move the position. Once two give the heading, the filter with ``heading_rewind``
    goes back to the first with it and takes the odometry and fixes since again: after 8 s
    of fixes its heading and bias are as certain as those of a filter that knew the heading
    from the first fix, more than without going back, and its bias is as near the truth. In
    the bank only the smooth model goes back (a rough receiver's first fixes may be a
    reflection that nothing yet weighs), and not its scoring twin, so that going back gives
    neither model a better score."""

    def after(rewind: bool, order: int = 2, known: bool = False) -> Filter:
        drive = make_drive(8.0, 3, straight=True, speed_mps=20.0)
        flt = Filter(config(gnss_order=order, heading_rewind=rewind))
        for j in range(len(drive)):
            flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
            flt.update_position(drive.fix_e[j], drive.fix_n[j], GNSS_SIGMA_M)
            if known and j == 0:
                flt._set_heading(drive.track[0], math.radians(5.0) ** 2)
        return flt

    def sigmas(flt: Filter) -> tuple[float, float]:
        P = flt.P
        return (
            math.degrees(math.sqrt(P[States.TRACK_RAD, States.TRACK_RAD])),
            math.degrees(math.sqrt(P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S])),
        )

    back, stay, known = after(True), after(False), after(False, known=True)
    assert back.heading_known and stay.heading_known
    (h_back, b_back), (h_stay, b_stay), (h_known, b_known) = (
        sigmas(back),
        sigmas(stay),
        sigmas(known),
    )
    assert b_back < 0.8 * b_stay and h_back < h_stay
    assert b_back == pytest.approx(b_known, rel=0.1) and h_back == pytest.approx(h_known, rel=0.1)
    assert bias_error_deg_s(back) < 3.0 * b_back
    from whonetd.core.bank import FilterBank

    bank = FilterBank(config())
    assert [f.config.heading_rewind for f in bank.members] == [False, True]
    assert not any(f.config.heading_rewind for f in bank.scorers)


def test_late_fixes_before_the_heading_are_moved_on_when_the_filter_goes_back():
    """Fixes 0.1 s late (each the antenna's position one step before, with ``lag_s``): the
    filter cannot move them on before it knows its heading, and does when it goes back over
    them with it, so that it ends where on-time fixes take it, not where the same fixes
    taken as on time (2 m behind at 20 m/s) do."""

    def end(late: bool, lag: bool) -> Filter:
        drive = make_drive(8.0, 3, straight=True, speed_mps=20.0)
        flt = Filter(config(gnss_order=2, heading_rewind=True))
        for j in range(1, len(drive)):
            flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
            k = j - 1 if late else j
            flt.update_position(
                drive.fix_e[k], drive.fix_n[k], GNSS_SIGMA_M, DT_S if late and lag else 0.0
            )
        return flt

    on_time, moved_on, taken_as_on_time = end(False, False), end(True, True), end(True, False)
    assert np.hypot(*(moved_on.x[:2] - on_time.x[:2])) < 0.3  # the fixes' own noise differs
    assert abs(moved_on.track_deg - on_time.track_deg) < 0.5
    assert np.hypot(*(taken_as_on_time.x[:2] - on_time.x[:2])) > 1.5
