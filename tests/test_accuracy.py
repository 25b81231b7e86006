"""The foundation's acceptance on simulated drives: physics distance, error sign, outages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import PACKAGED_CONFIG

from whonetd.config import load_config
from whonetd.core.geodesy import geodesic
from whonetd.learn.dataset import log_seconds
from whonetd.run.cli import main
from whonetd.sim import simulate, write_drive


def _physics_vs_truth(tmp_path: Path, **overrides: object) -> tuple[float, float, object]:
    """Physics distance (nominal radius x rear wheels, through our decoder and window) and the
    true distance over the whole seconds of a simulated motorway drive."""
    drive = simulate("motorway", 120.0, seed=11, **overrides)
    log, csv = write_drive(drive, tmp_path / "motorway.asc")
    config = load_config(PACKAGED_CONFIG).with_changes(model=None)
    seconds = log_seconds(log, config)
    physics = float(config.vehicle.wheel_radius_m * seconds.rear_rad.sum())
    truth = np.genfromtxt(csv, delimiter=",", names=True)
    t = seconds.t_end
    true = float(
        np.interp(t[-1], truth["t"], truth["distance_m"])
        - np.interp(t[0] - 1.0, truth["t"], truth["distance_m"])
    )
    return physics, true, drive.motion


def test_nominal_tyres_without_slip_match_the_truth_within_0_2_percent(tmp_path: Path) -> None:
    physics, true, _ = _physics_vs_truth(tmp_path, ideal_tyres=True, slip=False)
    assert true > 2500.0, "a motorway drive covers ground"
    assert physics == pytest.approx(true, rel=2e-3)


@pytest.mark.parametrize("pressure_class", ["A", "E"])
def test_pressure_class_errs_with_the_sign_and_size_the_tyre_model_predicts(
    tmp_path: Path, pressure_class: str
) -> None:
    physics, true, motion = _physics_vs_truth(
        tmp_path, pressure_class=pressure_class, tread_mm=(6.0, 6.0), slip=False
    )
    # The simulator's rolling-radius model: the rear wheels turn at v / r_eff, read with the
    # nominal 0.300 m, so physics over-reads by the speed-weighted mean of 0.300 / r_eff.
    rear_radius = motion.radius_m[2:4].mean(axis=0)
    predicted = float((motion.v_mps * 0.300 / rear_radius).sum() / motion.v_mps.sum() - 1.0)
    measured = physics / true - 1.0
    assert abs(predicted) > 1e-3
    assert np.sign(measured) == np.sign(predicted)
    assert measured == pytest.approx(predicted, abs=3e-4)


def test_slip_adds_the_error_the_slip_model_predicts(tmp_path: Path) -> None:
    physics, true, motion = _physics_vs_truth(tmp_path, pressure_class="E", slip=True)
    # With slip the rear wheels' true angular speed carries radius and slip together.
    predicted = float(
        (0.300 * motion.omega_rad_s[2:4].mean(axis=0)).sum() / motion.v_mps.sum() - 1.0
    )
    no_slip, true_no_slip, _ = _physics_vs_truth(tmp_path, pressure_class="E", slip=False)
    assert physics / true - 1.0 == pytest.approx(predicted, abs=3e-4)
    assert abs(motion.slip[2:4]).mean() > 0.0
    assert physics / true != pytest.approx(no_slip / true_no_slip, abs=1e-5)


def test_outage_status_and_end_of_outage_error_against_the_truth(tmp_path: Path) -> None:
    drive = simulate("mixed", 240.0, seed=5)
    log, csv = write_drive(drive, tmp_path / "mixed.asc")
    out = tmp_path / "fixes.jsonl"
    args = [
        "--replay",
        str(log),
        "--fast",
        "--model",
        "none",
        "--outage",
        "150:60",
        "--output-jsonl",
        str(out),
    ]
    assert main(args) == 0
    fixes = [json.loads(line) for line in out.read_text().splitlines()]
    inside = [f for f in fixes if 150.0 <= f["t"] < 210.0]
    outside = [f for f in fixes if 20.0 <= f["t"] < 150.0 or f["t"] >= 211.0]
    assert len(inside) == 600 and all(f.get("status") == 5 for f in inside)
    assert all(f.get("status") == 6 for f in outside)
    truth = np.genfromtxt(csv, delimiter=",", names=True)
    end = inside[-1]
    i = round(end["t"] * 10)
    error = geodesic(end["lat"], end["lon"], truth["lat"][i], truth["lon"][i])[0]
    travelled = abs(truth["distance_m"][i] - truth["distance_m"][1500])
    # Measured: a 60 s outage after 150 s of calibrating GNSS ends within a few per cent of
    # the distance driven in it (the daemon's issue refines this with more calibration time).
    assert end["outage_s"] == pytest.approx(60.0, abs=0.2)
    assert error < 0.05 * travelled + 10.0, (error, travelled)
