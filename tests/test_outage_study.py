"""Issue 4's accuracy acceptance on simulated drives, end to end through logs and the pipeline.

- tools/outage_study.py's quick plan: one drive with a yaw-rate bias and tyre-pressure class
  A, replayed by the ``whonetd`` command line with a 120 s ``--outage`` after three minutes of
  GNSS; the filter's end-of-outage error is at least 10x below uncalibrated odometry's.
- Calibration convergence: after four minutes of GNSS the filter's wheel scale is within
  0.2 % of the drive's true distance / physics distance and its yaw-rate bias within
  0.05 deg/s of the simulated gyro's (set bias plus the earth's rotation it senses).
"""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from helpers import PACKAGED_CONFIG, REPO, tool

from whonetd.config import load_config
from whonetd.run.app import build_pipeline
from whonetd.shell.replay import LogFrames
from whonetd.sim import simulate, write_drive


def outage_study() -> ModuleType:
    """tools/outage_study.py as a module."""
    return tool("outage_study")


def test_120_s_outage_end_error_is_10x_below_uncalibrated(tmp_path: Path) -> None:
    study = outage_study()
    report = study.run(study.QUICK, tmp_path, PACKAGED_CONFIG, "none")
    (row,) = report["rows"]
    assert row["outage_start_s"] == 180.0 and report["outage_s"] == 120.0
    assert row["ratio"] >= 10.0, row
    assert row["filter_end_error_m"] < 50.0
    assert report["passed"] is True
    by_method = {r["method"]: r for r in report["results"]}
    assert by_method["filter"]["end_t_s"] == pytest.approx(299.9, abs=0.05)
    assert by_method["filter"]["end_eph_m"] > 0.0
    end = by_method["filter"]
    split = math.hypot(end["end_along_track_m"], end["end_cross_track_m"])
    assert split == pytest.approx(end["end_error_2d_m"], abs=0.01)  # along and across: 2-D


@pytest.mark.parametrize(
    ("scenario", "seed", "yaw_bias_deg_s", "pressure_class"),
    [("country", 5, 0.40, "A"), ("mixed", 7, 0.30, "D")],
)
def test_calibration_converges_within_0_2_percent_and_0_05_deg_s(
    tmp_path: Path, scenario: str, seed: int, yaw_bias_deg_s: float, pressure_class: str
) -> None:
    drive = simulate(
        scenario, 240.0, seed, yaw_bias_deg_s=yaw_bias_deg_s, pressure_class=pressure_class
    )
    log, _ = write_drive(drive, tmp_path / "drive.asc")
    pipeline = build_pipeline(load_config(PACKAGED_CONFIG).with_changes(model=None))
    for msg in LogFrames(log):
        pipeline.feed(msg)
    pipeline.finish()
    assert pipeline.counters.gnss_fused > 2000
    true_scale = float(drive.truth["distance_m"][-1]) / drive.predicted_physics_distance_m()
    true_bias = drive.info["yaw_bias_deg_s"] + drive.info["yaw_earth_rate_deg_s"]
    assert abs(true_scale - 1.0) > 5e-4  # the tyres are off nominal: there is something to learn
    assert pipeline.filter.wheel_scale == pytest.approx(true_scale, rel=2e-3)
    assert math.degrees(pipeline.filter.yaw_bias_rad_s) == pytest.approx(true_bias, abs=0.05)


def test_learned_study_scores_filter_model_and_exact_distance(tmp_path: Path) -> None:
    import json

    from test_model import sidecar_dict, write_pair

    study = outage_study()
    root = tmp_path / "van"
    (root / "test").mkdir(parents=True)
    drive = simulate("country", 320.0, 5, vehicle="van")
    write_drive(drive, root / "test" / "0000_country.asc")
    entry = {"log": "test/0000_country.asc", "split": "test", "scenario": "country"}
    entry["duration_s"] = 320.0
    (root / "manifest.json").write_text(json.dumps({"files": [entry]}))
    model, _ = write_pair(tmp_path, seq_len=2, side=sidecar_dict(2, radius_m=0.345))
    config = REPO / "whonetd" / "data" / "van.toml"
    report = study.learned_study(
        root / "manifest.json", tmp_path / "out", config, str(model), exact=True
    )
    assert report["windows"] == 1  # 180-300 s
    [row] = report["rows"]
    assert row["outage_start_s"] == 180.0
    assert row["filter_end_error_m"] >= abs(row["filter_along_track_m"])
    # a random network moves the van differently from the filter alone
    assert row["model_end_error_m"] != row["filter_end_error_m"]
    a = report["mean_abs_along_track_m"]
    assert report["along_track_reduction"] == pytest.approx(1 - a["model"] / a["filter"], abs=1e-3)
    # the van travels about 2 km in the window; the filter's distance is within a few metres
    assert abs(row["filter_distance_error_m"]) < 20.0
    assert report["mean_abs_distance_error_m"]["filter"] == abs(row["filter_distance_error_m"])
    # the oracle makes every second's distance the truth's: only the heading is left
    assert abs(row["exact_distance_error_m"]) < 0.3
    assert row["exact_end_error_m"] >= abs(row["exact_along_track_m"])


def test_distance_error_is_the_length_travelled_not_the_estimates_moves() -> None:
    """2 % long reads +2 % of the distance travelled; 10 Hz jitter, and the estimate moving
    sideways and back and forth while the car stands (a filter correction), add nothing; a
    stretch driven backwards counts negative on both sides."""
    study = outage_study()
    lat0, m_per_deg = 52.0, 111_250.0  # north along a meridian: lat = lat0 + north / m_per_deg
    m_per_deg_lon = m_per_deg * math.cos(math.radians(lat0))
    t = np.arange(0.0, 70.01, 0.1)
    speed = np.select([t < 40.0, t < 50.0], [10.0, 0.0], -2.0)
    north = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * 0.1)])
    zeros = np.zeros_like(t)
    truth = {"t": t, "lat": lat0 + north / m_per_deg, "lon": zeros, "track_deg": zeros}
    rng = np.random.default_rng(0)
    east = 0.05 * rng.standard_normal(t.size)
    standing = (t > 40.05) & (t < 49.95)
    north_fix = 1.02 * north + np.where(standing, 2.0 * rng.standard_normal(t.size), 0.0)
    east += np.where(standing, 3.0 * rng.standard_normal(t.size), 0.0)
    fixes = [
        {"t": float(ti), "lat": lat0 + n / m_per_deg, "lon": e / m_per_deg_lon, "track": 0.0}
        for ti, n, e in zip(t, north_fix, east, strict=True)
    ]
    travelled = float(north[-1])  # 40 s at 10 m/s, 10 s standing, 20 s at 2 m/s backwards
    assert travelled == pytest.approx(400.0 - 40.0, abs=1.0)
    assert study.distance_error_m(truth, fixes) == pytest.approx(0.02 * travelled, abs=0.05)
    assert study.distance_error_m(truth, fixes[:401]) == pytest.approx(0.02 * north[400], abs=0.05)
