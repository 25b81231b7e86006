"""The evaluation metrics against hand computation, sequence cutting, radius refit, end error."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from whonetd.evaluation import metrics
from whonetd.evaluation.reference import EvalLog
from whonetd.evaluation.scoring import evaluate_log
from whonetd.learn.labels import fit_radius

GEOD = Geod(ellps="WGS84")


# --- CRSE, CTE and their statistics ---------------------------------------------------------


def test_crse_and_cte_by_hand():
    e = np.array([0.5, -0.2, 0.1])
    assert metrics.crse(e) == pytest.approx(0.8)  # sqrt(0.25) + sqrt(0.04) + sqrt(0.01)
    assert metrics.cte(e) == pytest.approx(0.4)  # |0.5 - 0.2 + 0.1|
    assert metrics.cte(-e) == pytest.approx(0.4)  # an underestimate counts the same
    np.testing.assert_allclose(metrics.crse_curve(e), [0.5, 0.7, 0.8])
    np.testing.assert_allclose(metrics.cte_curve(e), [0.5, 0.3, 0.4])


def test_stats_use_the_population_std_of_equation_19():
    s = metrics.stats([1.0, 2.0, 3.0, 4.0])
    assert list(s) == ["max", "min", "mean", "std"]
    assert s["max"] == 4.0 and s["min"] == 1.0 and s["mean"] == 2.5
    assert s["std"] == pytest.approx(math.sqrt(1.25))  # divided by N = 4, not N - 1
    assert metrics.stats([0.8])["std"] == 0.0
    with pytest.raises(ValueError):
        metrics.stats([])


def test_reduction_percent():
    assert metrics.reduction_percent(1.0, 4.0) == pytest.approx(75.0)
    assert metrics.reduction_percent(1.0, 0.0) is None


# --- sequences ---------------------------------------------------------------------------------


def test_outage_lengths_challenging_vs_long():
    for group in (
        "motorway",
        "roundabout",
        "acceleration_changes",
        "hard_brake",
        "sharp_turns",
        "wet_road",
    ):
        assert metrics.outage_lengths(group) == (10,)
    for group in ("town", "country", "mixed", "drive_0001"):
        assert metrics.outage_lengths(group) == (30, 60, 120, 180)


def test_sequence_starts_are_non_overlapping_from_the_first_second():
    assert metrics.sequence_starts(65, 30) == [0, 30]
    assert metrics.sequence_starts(60, 30) == [0, 30]
    assert metrics.sequence_starts(59, 30) == [0]
    assert metrics.sequence_starts(9, 10) == []
    assert metrics.sequence_starts(400, 180) == [0, 180]


def straight_log(
    n: int,
    *,
    radius_m: float = 0.30,
    speed_mps: float = 10.0,
    group: str = "town",
    first_s: int = 1,
) -> EvalLog:
    """A synthetic straight drive north, reference exact, wheels at ``radius_m``."""
    dist = speed_mps * np.arange(n + 1.0)
    lon, lat, _ = GEOD.fwd(np.full(n + 1, -1.5), np.full(n + 1, 52.4), np.zeros(n + 1), dist)
    return EvalLog(
        path=Path(f"{group}.asc"),
        group=group,
        reference="truth",
        first_s=first_s,
        features=np.full((n, 40), speed_mps / radius_m, np.float32),
        rear_rad=np.full(n, speed_mps / radius_m),
        dpsi_rad=np.zeros(n),
        present=np.ones(n, bool),
        valid=np.ones(n, bool),
        ref_m=np.full(n, speed_mps),
        ref_lat=np.asarray(lat),
        ref_lon=np.asarray(lon),
        ref_heading_deg=np.zeros(n + 1),
    )


def test_evaluate_log_cuts_sequences_and_skips_bad_ones():
    log = straight_log(400, first_s=1)
    log.valid[200] = False  # inside the second 180 s sequence and the seventh 30 s one
    results, summary = evaluate_log(log, 0.30, None)
    assert {r.outage_s for r in results} == {30, 60, 120, 180}
    starts = {k: [r.start_s for r in results if r.outage_s == k] for k in (30, 60, 120, 180)}
    assert starts[180] == [0.0]  # 180-360 holds the invalid second; 360-400 is too short
    assert starts[120] == [0.0, 240.0]
    assert starts[30] == [30.0 * i for i in range(13) if i != 6]
    assert summary.sequences[180] == {"evaluated": 1, "skipped": 1}
    assert summary.sequences[30] == {"evaluated": 12, "skipped": 1}
    assert summary.usable_seconds == 399
    # a challenging group: 10 s only
    results, summary = evaluate_log(straight_log(35, group="hard_brake"), 0.30, None)
    assert [r.start_s for r in results] == [0.0, 10.0, 20.0]
    assert set(summary.sequences) == {10}


def test_a_missing_reference_second_skips_the_sequence():
    log = straight_log(60)
    log.ref_m[45] = np.nan
    results, _ = evaluate_log(log, 0.30, None)
    assert [(r.outage_s, r.start_s) for r in results] == [(30, 0.0)]


def test_sequence_metrics_by_hand():
    log = straight_log(30)
    log.ref_m[:3] = [10.5, 9.8, 10.1]  # physics says 10 m each second
    (result,), _ = evaluate_log(log, 0.30, np.zeros(30))
    assert result.crse["physics"] == pytest.approx(0.8)
    assert result.cte["physics"] == pytest.approx(0.4)
    assert result.distance_m == pytest.approx(300.4)
    assert set(result.crse) == {"physics", "calibrated", "whonet", "whonet_calibrated"}


# --- calibrated radius -------------------------------------------------------------------------


def test_fit_radius_recovers_a_known_radius():
    rng = np.random.default_rng(3)
    theta = rng.uniform(0.0, 90.0, 300)
    d = 0.3123 * theta + rng.normal(0.0, 0.05, 300)
    assert fit_radius(d, theta) == pytest.approx(0.3123, abs=2e-4)
    d[5] = np.nan  # ignored
    assert fit_radius(d, theta) == pytest.approx(0.3123, abs=2e-4)
    assert fit_radius(d[:3], theta[:3], min_rotation_rad=1e6) is None
    assert fit_radius(np.zeros(4), np.zeros(4)) is None


def test_calibrated_method_refits_on_the_300_s_before_each_sequence():
    # the tyres roll at 0.31 m while the physics model assumes 0.30 m
    log = straight_log(400, radius_m=0.31)
    results, _ = evaluate_log(log, 0.30, None)
    by_start = {r.start_s: r for r in results if r.outage_s == 30}
    first = by_start[0.0]
    assert first.radius_m["calibrated"] == 0.30  # nothing before the first sequence
    assert first.crse["calibrated"] == pytest.approx(first.crse["physics"])
    assert first.crse["physics"] == pytest.approx(30 * 10.0 * (1 - 0.30 / 0.31))
    for start in (30.0, 330.0):  # 30 s of history, then a full 300 s window
        r = by_start[start]
        assert r.radius_m["calibrated"] == pytest.approx(0.31, rel=1e-9)
        assert r.crse["calibrated"] == pytest.approx(0.0, abs=1e-9)
        assert r.end_error_m["calibrated"] == pytest.approx(0.0, abs=1e-3)


# --- dead reckoning and the 2-D end error ------------------------------------------------------


def test_dead_reckoning_follows_a_circle_with_the_midpoint_heading():
    radius, step = 50.0, math.radians(10.0)  # a left turn, 10 degrees a second
    chord = 2 * radius * math.sin(step / 2)
    path = metrics.dead_reckon(np.full(36, chord), np.full(36, step), 0.0)
    centre = np.array([-radius, 0.0])  # heading north, turning left: centre to the west
    np.testing.assert_allclose(np.hypot(*(path - centre).T), radius, atol=1e-9)
    np.testing.assert_allclose(path[9], [-radius, radius], atol=1e-9)  # a quarter turn
    np.testing.assert_allclose(path[-1], [0.0, 0.0], atol=1e-9)  # back at the start
    # reversing retraces the arc backwards
    back = metrics.dead_reckon(np.full(9, -chord), np.full(9, -step), 0.0)
    np.testing.assert_allclose(back[-1], [-radius, -radius], atol=1e-9)


def test_end_error_on_a_synthetic_circle():
    """A drive on a circle: exact wheels give no end error, 2 % short wheels a known one."""
    n, radius, step = 30, 80.0, math.radians(6.0)
    chord = 2 * radius * math.sin(step / 2)
    lat, lon, head = [52.4], [-1.5], [90.0]
    for _ in range(n):  # along the chord at the midpoint heading (clockwise turn: right)
        mid = head[-1] + math.degrees(step) / 2
        x, y, _ = GEOD.fwd(lon[-1], lat[-1], mid, chord)
        lon.append(x)
        lat.append(y)
        head.append(head[-1] + math.degrees(step))
    log = straight_log(n)
    log.ref_m[:] = chord
    log.rear_rad[:] = chord / 0.30
    log.dpsi_rad[:] = -step  # clockwise
    log.ref_lat, log.ref_lon, log.ref_heading_deg = np.array(lat), np.array(lon), np.array(head)
    (exact,), _ = evaluate_log(log, 0.30, None)
    # millimetres: true north turns (meridian convergence) while the plane's does not
    assert exact.end_error_m["physics"] == pytest.approx(0.0, abs=1e-2)
    ref_end = exact.ref_path[-1]
    assert np.hypot(*ref_end) == pytest.approx(2 * radius * math.sin(n * step / 2), rel=1e-5)
    (short,), _ = evaluate_log(log, 0.30 * 0.98, None)
    # every step 2 % short: the path is the circle scaled by 0.98 about the start
    assert short.end_error_m["physics"] == pytest.approx(0.02 * np.hypot(*ref_end), rel=1e-3)
