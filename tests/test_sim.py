"""whonet-sim: determinism, the log read back by python-can, decoded values against the truth."""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from datetime import UTC, datetime
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from pyproj import Geod

from whonetd.sim import SCENARIOS, TRUTH_COLUMNS, sensors, simulate, vehicle, write_drive
from whonetd.sim import asc as sim_asc
from whonetd.sim.cli import main

DBC = Path(__file__).resolve().parents[1] / "whonetd" / "data" / "dbc" / "whonet.dbc"
G = 9.80665


@pytest.fixture
def utc(monkeypatch: pytest.MonkeyPatch):
    """Run with TZ=UTC (python-can's ASCReader takes the header date as local time)."""
    monkeypatch.setenv("TZ", "UTC")
    time.tzset()
    yield
    monkeypatch.undo()
    time.tzset()


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC))


def _read(path: Path, db, relative: bool = True):
    """Frames of a log through python-can, decoded with cantools: {name: (t, {signal: array})}."""
    rows: dict[str, list] = {}
    for msg in can.LogReader(str(path), relative_timestamp=relative):
        name = db.get_message_by_frame_id(msg.arbitration_id).name
        rows.setdefault(name, []).append(
            (msg.timestamp, db.decode_message(msg.arbitration_id, msg.data, decode_choices=False))
        )
    out = {}
    for name, items in rows.items():
        t = np.array([i[0] for i in items])
        sig = {k: np.array([i[1][k] for i in items], dtype=float) for k in items[0][1]}
        out[name] = (t, sig)
    return out


def _truth(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _physics_distance(t: np.ndarray, sig: dict[str, np.ndarray], end_s: float) -> float:
    """R_nom x mean rear wheel speed, each reading held over the interval it closes."""
    rear = vehicle.NOMINAL_RADIUS_M * 0.5 * (sig["WHEEL_SPEED_RL"] + sig["WHEEL_SPEED_RR"])
    cum = np.concatenate([[0.0], np.cumsum(rear[1:] * np.diff(t))])
    return float(np.interp(end_s, t, cum) - np.interp(t[0], t, cum))


def test_list_prints_one_scenario_a_line(capsys):
    assert main(["--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == list(SCENARIOS)
    for name in (
        "motorway",
        "roundabout",
        "acceleration_changes",
        "hard_brake",
        "sharp_turns",
        "wet_road",
        "town",
        "country",
        "mixed",
    ):
        assert name in lines


def test_same_seed_gives_same_bytes(tmp_path):
    a, b, c = tmp_path / "a.asc", tmp_path / "b.asc", tmp_path / "c.asc"
    assert main(["--scenario", "mixed", "--duration", "20", "--seed", "4", "-o", str(a)]) == 0
    assert main(["--scenario", "mixed", "--duration", "20", "--seed", "4", "-o", str(b)]) == 0
    assert main(["--scenario", "mixed", "--duration", "20", "--seed", "5", "-o", str(c)]) == 0
    assert a.read_bytes() == b.read_bytes()
    assert a.with_suffix(".csv").read_bytes() == b.with_suffix(".csv").read_bytes()
    assert a.read_bytes() != c.read_bytes()
    assert a.read_text().splitlines()[0] != c.read_text().splitlines()[0]  # date from the seed


def test_logreader_reads_every_frame_with_absolute_utc_timestamps(tmp_path, db, utc):
    drive = simulate("roundabout", 30.0, seed=7)
    log, _ = write_drive(drive, tmp_path / "r.asc")
    msgs = list(can.LogReader(str(log), relative_timestamp=False))
    assert len(msgs) == len(drive.frames)
    start = drive.params.start_epoch_s
    header = log.read_text().splitlines()[0]
    assert header == "date " + datetime.fromtimestamp(start, tz=UTC).strftime(
        "%a %b %d %H:%M:%S.000 %Y"
    )
    t_abs = np.array([m.timestamp for m in msgs])
    assert t_abs[0] == pytest.approx(start, abs=1e-6)
    assert np.allclose(t_abs - start, drive.frames.t_s, atol=2e-6)
    assert np.all(np.diff(t_abs) >= 0)
    assert {m.dlc for m in msgs} == {8}
    rel = np.array([m.timestamp for m in can.LogReader(str(log))])  # default: relative
    assert rel[0] == 0.0 and np.allclose(rel, t_abs - start, atol=2e-6)
    ids = np.array([m.arbitration_id for m in msgs])
    for fid, hz in ((0xB0, 50), (0xB1, 50), (0x3C0, 10), (0x3C1, 10)):
        t = t_abs[ids == fid]
        assert 1.0 / np.median(np.diff(t)) == pytest.approx(hz, rel=0.01)
        assert len(t) == pytest.approx(30.0 * hz, abs=2)
    wheel_gaps = np.diff(t_abs[ids == 0xB0])
    assert wheel_gaps.std() > 0  # jitter


def test_csv_columns_rate_and_start(tmp_path):
    drive = simulate("town", 25.0, seed=2)
    _, path = write_drive(drive, tmp_path / "t.asc")
    with path.open() as fh:
        header = fh.readline().strip()
    assert header == ",".join(TRUTH_COLUMNS) == "t,lat,lon,track_deg,speed_mps,distance_m"
    truth = _truth(path)
    assert truth["t"][0] == 0.0 and np.allclose(np.diff(truth["t"]), 0.1)
    assert truth["t"][-1] == pytest.approx(25.0)
    assert truth["lat"].min() > 52.2 and truth["lat"].max() < 52.6  # Coventry area
    assert truth["lon"].min() > -1.8 and truth["lon"].max() < -1.2
    assert np.all((truth["track_deg"] >= 0) & (truth["track_deg"] < 360))


def test_vectorised_encoder_matches_cantools(db):
    rng = np.random.default_rng(0)
    vals = {f"WHEEL_SPEED_{w}": rng.uniform(-299, 299, 50) for w in ("FL", "FR", "RL", "RR")}
    vals["WHEEL_SPEED_FL"][0] = -0.004  # rounds to zero
    ours = sim_asc.encode(db, "WHEEL_SPEEDS", vals)
    gnss = {"LATITUDE": rng.uniform(52, 53, 50), "LONGITUDE": rng.uniform(-2, -1, 50)}
    ours_g = sim_asc.encode(db, "GNSS_POSITION", gnss)
    st = {
        "FIX_TYPE": np.full(50, 3.0),
        "NUM_SATS": rng.integers(5, 15, 50).astype(float),
        "HDOP": rng.uniform(0.5, 2, 50),
        "SPEED": rng.uniform(0, 40, 50),
        "COURSE": rng.uniform(0, 359.99, 50),
    }
    ours_s = sim_asc.encode(db, "GNSS_STATUS", st)
    for i in range(50):
        ref = db.encode_message("WHEEL_SPEEDS", {k: round(v[i], 2) for k, v in vals.items()})
        assert bytes(ours[i]) == ref
        ref = db.encode_message("GNSS_POSITION", {k: round(v[i], 7) for k, v in gnss.items()})
        assert bytes(ours_g[i]) == ref
        back = db.decode_message("GNSS_STATUS", bytes(ours_s[i]), decode_choices=False)
        assert back["SPEED"] == pytest.approx(st["SPEED"][i], abs=0.005)
        assert back["COURSE"] == pytest.approx(st["COURSE"][i], abs=0.005)


def test_nominal_tyres_without_slip_physics_matches_truth_within_0_2_percent(tmp_path, db):
    drive = simulate("motorway", 90.0, seed=3, ideal_tyres=True, slip=False)
    log, csv_path = write_drive(drive, tmp_path / "m.asc")
    t, sig = _read(log, db)["WHEEL_SPEEDS"]
    truth = _truth(csv_path)
    phys = _physics_distance(t, sig, 90.0)
    assert truth["distance_m"][-1] > 2000
    assert phys == pytest.approx(truth["distance_m"][-1], rel=0.002)


def test_pressure_class_and_slip_error_has_predicted_sign_and_size(tmp_path, db):
    """Class E (1.8 bar) shrinks the rear rolling radius: the physics model overestimates.

    On a motorway the static radius change (E: -0.34 %, A: +0.26 %) dominates; centrifugal
    growth adds about 0.13 % at 90 km/h and slip little; the model's own
    prediction (true rear wheel speeds x nominal radius) holds to 0.05 % after the sensors.
    """
    errs = {}
    for pc in ("A", "E"):
        drive = simulate(
            "motorway",
            90.0,
            seed=8,
            pressure_class=pc,
            tread_mm=(6.0, 6.0),
            pressure_spread_bar=0.0,
            slip=True,
        )
        log, csv_path = write_drive(drive, tmp_path / f"{pc}.asc")
        t, sig = _read(log, db)["WHEEL_SPEEDS"]
        true_d = _truth(csv_path)["distance_m"][-1]
        rel = _physics_distance(t, sig, 90.0) / true_d - 1
        predicted = drive.predicted_physics_distance_m() / true_d - 1
        assert rel == pytest.approx(predicted, abs=5e-4)  # sensors add no bias
        static = vehicle.NOMINAL_RADIUS_M / drive.info["rear_radius_m"] - 1
        assert rel == pytest.approx(static, abs=2e-3)  # radius dominates; slip, speed add little
        errs[pc] = rel
    assert errs["E"] > 0.0012
    assert errs["A"] < -0.003
    assert errs["E"] - errs["A"] == pytest.approx(0.0060, abs=0.0005)


def test_braking_slip_makes_rear_wheels_read_slow(db):
    """Hard brakes: braking slip on the rear wheels (and ABS on low friction) under-read."""
    slip = simulate("hard_brake", 90.0, seed=1, ideal_tyres=True)
    none = simulate("hard_brake", 90.0, seed=1, ideal_tyres=True, slip=False)
    m = slip.motion
    braking = (m.a_x_mps2 < -4.0) & (m.v_mps > 3.0)
    assert braking.any()
    assert np.all(m.slip[2:, braking] < 0.0)
    assert slip.predicted_physics_distance_m() < none.predicted_physics_distance_m()
    wet = simulate("hard_brake", 120.0, seed=1, surface="wet")
    assert wet.info["abs_active_s"] > 0.5
    abs_slip = wet.motion.slip[2:, wet.motion.abs_active]
    assert abs_slip.min() < -0.1  # ABS lets the wheels cycle deep into slip


def test_reversing_gives_negative_speeds_and_decreasing_distance(tmp_path, db):
    drive = next(
        d for s in range(20) if (d := simulate("town", 120.0, seed=s)).info["reversing_s"] > 3
    )
    log, csv_path = write_drive(drive, tmp_path / "rev.asc")
    truth = _truth(csv_path)
    back = truth["speed_mps"] < -0.8
    assert back.any()
    assert np.all(np.diff(truth["distance_m"])[back[1:]] < 0)
    t, sig = _read(log, db)["WHEEL_SPEEDS"]
    v = np.interp(t, truth["t"], truth["speed_mps"])
    for w in ("FL", "FR", "RL", "RR"):
        assert np.all(sig[f"WHEEL_SPEED_{w}"][v < -0.9] < 0)
        assert np.all(sig[f"WHEEL_SPEED_{w}"][v > 0.9] > 0)


def test_hard_brake_reaches_minus_0_45_g(tmp_path, db):
    drive = simulate("hard_brake", 60.0, seed=5)
    assert drive.info["min_accel_g"] <= -0.45
    log, _ = write_drive(drive, tmp_path / "hb.asc")
    _, sig = _read(log, db)["YAW_RATE"]
    assert sig["ACCEL_X"].min() <= -0.45 * G


def test_turn_wheel_speeds_differ_inner_outer_and_front_rear():
    drive = simulate("sharp_turns", 60.0, seed=2, sensor_noise=False, slip=False, ideal_tyres=True)
    m = drive.motion
    left = (m.yaw_rate_rad_s > 0.3) & (m.v_mps > 3)
    right = (m.yaw_rate_rad_s < -0.3) & (m.v_mps > 3)
    assert left.any() and right.any()
    fl, fr, rl, rr = m.omega_rad_s
    assert np.all(fr[left] > fl[left]) and np.all(rr[left] > rl[left])
    assert np.all(fl[right] > fr[right]) and np.all(rl[right] > rr[right])
    assert np.all(fl[left] > rl[left]) and np.all(fr[right] > rr[right])  # steered fronts
    # rear difference over the track is the yaw rate (the heading source without a gyro)
    r = (rr - rl) * vehicle.NOMINAL_RADIUS_M / vehicle.TRACK_M
    assert np.allclose(r[left], m.yaw_rate_rad_s[left], rtol=1e-9)


def test_wheel_readings_drop_to_zero_below_walking_pace(db, tmp_path):
    drive = simulate("town", 150.0, seed=3, dropout_speed_mps=0.8)
    log, _csv_path = write_drive(drive, tmp_path / "slow.asc")
    t, sig = _read(log, db)["WHEEL_SPEEDS"]
    v = np.abs(np.interp(t, drive.motion.t_s, drive.motion.v_mps))
    rl = sig["WHEEL_SPEED_RL"]
    recent = np.max(np.lib.stride_tricks.sliding_window_view(np.pad(v, (10, 0)), 11), axis=1)
    assert (recent < 0.4).sum() > 100
    assert np.all(rl[recent < 0.4] == 0.0)  # slower than walking pace for 0.2 s: reads 0
    assert np.all(rl[v > 1.2] != 0.0)
    assert np.all(np.abs(np.round(rl * 100) - rl * 100) < 1e-6)  # 0.01 rad/s resolution


def test_a_coarse_gyro_sends_whole_steps_of_its_resolution(db, tmp_path):
    """``yaw_lsb_deg_s``: the yaw rate on the bus is rounded to the ECU's resolution (then to
    the reference layout's 0.0001 rad/s), and still averages to the bias over a straight."""
    drive = simulate("motorway", 60.0, seed=6, yaw_bias_deg_s=0.4, yaw_lsb_deg_s=0.244)
    assert drive.info["yaw_lsb_deg_s"] == 0.244
    log, _ = write_drive(drive, tmp_path / "q.asc")
    t, sig = _read(log, db)["YAW_RATE"]
    steps = np.degrees(sig["YAW_RATE"]) / 0.244
    assert np.max(np.abs(steps - np.round(steps))) < 0.03  # whole steps, to the layout's LSB
    assert len(np.unique(np.round(steps))) >= 3
    true_r = np.interp(t, drive.motion.t_s, drive.motion.yaw_rate_rad_s)
    err = np.degrees(sig["YAW_RATE"] - true_r * (1 + drive.params.yaw_scale_error))
    assert err.mean() == pytest.approx(0.4 + drive.info["yaw_earth_rate_deg_s"], abs=0.1)
    fine = simulate("motorway", 60.0, seed=6, yaw_bias_deg_s=0.4)
    assert "yaw_lsb_deg_s" not in fine.info


def test_yaw_rate_bias_and_gnss_error(db, tmp_path):
    drive = simulate("motorway", 120.0, seed=6, yaw_bias_deg_s=0.4)
    log, csv_path = write_drive(drive, tmp_path / "y.asc")
    frames = _read(log, db)
    t, sig = frames["YAW_RATE"]
    true_r = np.interp(t, drive.motion.t_s, drive.motion.yaw_rate_rad_s)
    err = np.degrees(sig["YAW_RATE"] - true_r * (1 + drive.params.yaw_scale_error))
    assert err.mean() == pytest.approx(0.4 + drive.info["yaw_earth_rate_deg_s"], abs=0.1)
    # the recorded bias is the readings' own, drift included: over 10 s windows the readings
    # less the scaled true rate average to it within their white noise (0.08 deg/s at 50 Hz)
    assert drive.yaw_bias is not None
    bias_deg_s = np.degrees(np.interp(t, *drive.yaw_bias))
    windows = np.arange(len(t)) // 500
    for w in np.unique(windows)[:-1]:
        sel = windows == w
        assert err[sel].mean() == pytest.approx(bias_deg_s[sel].mean(), abs=0.015)
    assert np.ptp(bias_deg_s) > 0.001  # it drifts
    tp, pos = frames["GNSS_POSITION"]
    ts, st = frames["GNSS_STATUS"]
    assert len(tp) == len(ts) and np.all(np.abs(ts - tp) < 0.1)
    assert np.all(st["FIX_TYPE"] == 3)
    assert np.all((st["HDOP"] > 0.5) & (st["HDOP"] < 2))
    assert 0.5 < drive.info["gnss_error_rms_m"] < 8.0
    truth = _truth(csv_path)
    lat = np.interp(tp, truth["t"], truth["lat"])
    lon = np.interp(tp, truth["t"], truth["lon"])
    _, _, dist = Geod(ellps="WGS84").inv(lon, lat, pos["LONGITUDE"], pos["LATITUDE"])
    assert 1.0 < np.sqrt(np.mean(dist**2)) < 8.0  # ~3 m of GNSS error plus the antenna
    speed = np.interp(ts, truth["t"], truth["speed_mps"])
    assert np.allclose(st["SPEED"], np.abs(speed), atol=0.5)


def test_noise_free_gnss_is_the_antenna_ahead_of_the_rear_axle(db, tmp_path):
    drive = simulate("country", 120.0, seed=4, sensor_noise=False, antenna_forward_m=1.2)
    log, csv_path = write_drive(drive, tmp_path / "ant.asc")
    tp, pos = _read(log, db)["GNSS_POSITION"]
    truth = _truth(csv_path)
    geod = Geod(ellps="WGS84")
    lat = np.interp(tp, truth["t"], truth["lat"])
    lon = np.interp(tp, truth["t"], truth["lon"])
    track = np.interp(tp, truth["t"], np.unwrap(np.radians(truth["track_deg"])))
    az, _, dist = geod.inv(lon, lat, pos["LONGITUDE"], pos["LATITUDE"])
    v = np.interp(tp, truth["t"], truth["speed_mps"])
    moving = v > 5
    rel = np.radians(az) - track
    # the fix is for its epoch, 6.8 ms before the frame that carries it
    along = dist * np.cos(rel) + 0.0068 * v
    assert np.abs(along[moving] - 1.2).max() < 0.05
    assert np.abs(dist * np.sin(rel))[moving].max() < 0.05
    # truth track is the heading the positions move along
    az_step, _, _ = geod.inv(
        truth["lon"][:-1], truth["lat"][:-1], truth["lon"][1:], truth["lat"][1:]
    )
    fwd = truth["speed_mps"][:-1] > 3
    diff = ((az_step - truth["track_deg"][:-1]) + 180) % 360 - 180
    assert abs(diff[fwd].mean()) < 0.2 and np.abs(diff[fwd]).max() < 3


def test_example_log_is_current():
    """examples/drive.asc is what tools/make_example_log.py makes (same seed, same bytes)."""
    example = Path(__file__).resolve().parents[1] / "examples" / "drive.asc"
    drive = simulate("mixed", 180.0, seed=2)
    start = sim_asc.start_datetime(drive.params.start_epoch_s)
    assert example.read_text() == sim_asc.asc_text(drive.frames, start)
    assert example.stat().st_size < 2_000_000


def test_unknown_override_and_scenario_are_refused():
    with pytest.raises(TypeError, match="tyre_colour"):
        simulate("town", 10.0, 1, tyre_colour="red")
    with pytest.raises(ValueError, match="unknown scenario"):
        simulate("moon", 10.0, 1)


def test_cli_bad_output_is_one_line_exit_2(tmp_path, capsys):
    assert main(["--scenario", "town", "-o", str(tmp_path / "x.txt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("whonet-sim: ")


def _tiny_corpus(root: Path, workers: int) -> int:
    """A corpus of a few seconds per drive: every scenario once in the test split."""
    tiny = "--hours 0.01 --test-hours 0 --short-per-scenario 1 --short-seconds 12 15"
    return main(
        [
            "--corpus",
            str(root),
            "--seed",
            "3",
            *tiny.split(),
            "--long-seconds",
            "20",
            "25",
            "--workers",
            str(workers),
        ]
    )


def test_corpus_manifest_structure(tmp_path):
    root = tmp_path / "corpus"
    assert _tiny_corpus(root, workers=2) == 0
    doc = json.loads((root / "manifest.json").read_text())
    files = doc["files"]
    assert {f["split"] for f in files} == {"train", "test"}
    test_sc = {f["scenario"] for f in files if f["split"] == "test"}
    assert test_sc == set(SCENARIOS)
    for f in files:
        assert (root / f["log"]).is_file() and (root / f["truth"]).is_file()
        assert not Path(f["log"]).is_absolute()
        assert Path(f["log"]).parts[0] == f["split"]
        for key in (
            "tyre_pressure_class",
            "rear_radius_m",
            "friction",
            "yaw_bias_deg_s",
            "duration_s",
            "distance_m",
            "seed",
        ):
            assert key in f
    again = tmp_path / "again"
    assert _tiny_corpus(again, workers=1) == 0
    assert (again / "manifest.json").read_bytes() == (root / "manifest.json").read_bytes()


def test_default_corpus_plan_is_paper_scale_and_covers_every_scenario():
    from whonetd.sim.corpus import plan_corpus

    jobs = plan_corpus(1, 20.0, 5.0)
    train = [j for j in jobs if j.split == "train"]
    test = [j for j in jobs if j.split == "test"]
    assert sum(j.duration_s for j in train) / 3600 == pytest.approx(20.0, abs=0.1)
    assert sum(j.duration_s for j in test) / 3600 >= 5.0
    for sc in SCENARIOS[:6]:
        short = [j for j in test if j.scenario == sc]
        assert len(short) >= 5 and all(60 <= j.duration_s <= 180 for j in short)
    for sc in ("town", "country", "mixed"):
        assert [j for j in test if j.scenario == sc and j.duration_s >= 900]
    assert {j.scenario for j in train} == set(SCENARIOS)
    assert len({j.seed for j in jobs}) == len(jobs)
    assert plan_corpus(1, 20.0, 5.0) == jobs


@pytest.mark.parametrize("name", ["consumer", "consumer_5hz", "consumer_1hz"])
def test_consumer_receiver_differences_match_the_measured_real_receiver(name):
    """Issue 8's u-blox: differences off 0.22 m over 1 s, 0.31 m over 5 s, 0.40 m over 20 s."""
    rx = sensors.RECEIVERS[name]
    rng = np.random.default_rng(3)
    err = sensors.receiver_error(rng, round(4 * 3600 / rx.period_s), rx, slow_sigma_m=1.06)
    for lag_s, measured in ((1.0, 0.22), (5.0, 0.31), (20.0, 0.40)):
        k = round(lag_s / rx.period_s)
        diff = err.total_m[:, k:] - err.total_m[:, :-k]
        rms = float(np.sqrt(np.mean(np.sum(diff**2, axis=0))))
        assert rms == pytest.approx(measured, rel=0.2), lag_s
    assert float(np.sqrt(np.mean(np.sum(err.slow_m**2, axis=0)))) == pytest.approx(1.5, rel=0.3)


def test_receiver_covariance_is_the_simulated_process():
    """The covariance the calibration floor is told matches the urban receivers' samples
    (the flickering one: every part of the process)."""
    rx = sensors.RECEIVERS["urban_flicker"]
    rng = np.random.default_rng(4)
    lags = (0, 1, 5, 25, 150)  # 5: a second, where the flicker is half its variance
    runs = np.concatenate(
        [sensors.receiver_error(rng, max(lags) + 1, rx, 2.5).total_m for _ in range(2000)]
    )
    cov = sensors.receiver_covariance(rx, 2.5, np.arange(max(lags) + 1) * rx.period_s)
    for k in lags:
        sample = float(np.mean(runs[:, 0] * runs[:, k]))
        assert sample == pytest.approx(cov[0, k], rel=0.2, abs=0.2), k


def test_drive_exposes_the_receivers_slow_error_and_rate():
    drive = simulate("motorway", 30.0, seed=2, gnss_receiver="urban")
    assert drive.gnss is not None and drive.gnss.error is not None
    assert np.allclose(np.diff(drive.gnss.t_s), 0.2, atol=0.01)
    assert drive.gnss.error.slow_m.shape == (2, len(drive.gnss.t_s))
    assert 2.0 <= drive.info["gnss_slow_sigma_m"] <= 3.0
    with pytest.raises(ValueError, match="gnss_receiver"):
        simulate("motorway", 5.0, seed=2, gnss_receiver="nope")


@pytest.mark.parametrize(("name", "driven", "free"), [("hatchback", 0, 2), ("van", 2, 0)])
def test_the_driven_axle_slips_under_traction_and_the_free_one_does_not(name, driven, free):
    from whonetd.sim.drive import simulate

    m = simulate("acceleration_changes", 90.0, 3, vehicle=name, sensor_noise=False).motion
    pulling = (m.a_x_mps2 > 0.8) & (m.v_mps > 3.0)
    assert pulling.sum() > 100
    assert np.median(m.slip[driven][pulling]) > 0.003  # a driven wheel turns faster
    assert abs(np.median(m.slip[free][pulling])) < 0.001  # surface texture only


def test_the_suv_has_no_free_axle_and_each_slips_less_than_a_two_wheel_drive_one():
    """All-wheel drive: under traction every wheel reads fast, by less than the one driven
    axle of the same drive in the hatchback, which carries all the force."""
    from whonetd.sim.drive import simulate

    suv = simulate("acceleration_changes", 90.0, 3, vehicle="suv", sensor_noise=False)
    car = simulate("acceleration_changes", 90.0, 3, sensor_noise=False)
    assert suv.info["drive"] == "all"
    m = suv.motion
    pulling = (m.a_x_mps2 > 0.8) & (m.v_mps > 3.0)
    assert pulling.sum() > 100
    slips = [float(np.median(m.slip[i][pulling])) for i in range(4)]
    assert min(slips) > 0.003
    assert max(slips) < float(np.median(car.motion.slip[0][pulling]))


def test_all_wheel_drive_shares_traction_like_the_weight():
    from whonetd.sim.vehicle import HATCHBACK, longitudinal_forces_n

    awd = dataclasses.replace(HATCHBACK, drive="all")
    f = longitudinal_forces_n(np.array([20.0]), np.array([2.0]), awd)[:, 0]
    assert f[0] == pytest.approx(f[1]) and f[2] == pytest.approx(f[3]) and f[2] > 0
    assert f[0] / (f[0] + f[2]) == pytest.approx(HATCHBACK.front_weight)


def test_van_load_shrinks_the_rear_radius_and_speed_grows_it():
    from whonetd.sim.vehicle import VAN, Tyres, rolling_radius, static_loads_n

    tyres = Tyres((3.8,) * 4, (6.0,) * 4)  # type: ignore[arg-type]

    def rear(payload: float, speed: float) -> float:
        loads = static_loads_n(VAN, payload)[:, None]
        return float(rolling_radius(tyres, loads, np.array([speed]), True, VAN, payload)[2, 0])

    assert rear(0.0, 0.0) == pytest.approx(VAN.nominal_radius_m, abs=1e-4)
    assert rear(1000.0, 0.0) < rear(0.0, 0.0) - 5e-4  # a tonne on the rear axle
    assert rear(0.0, 30.0) == pytest.approx(rear(0.0, 0.0) * (1 + 2e-6 * 900), rel=1e-4)


def tiny_corpus(root: Path, *options: str) -> dict:
    """A one-file corpus (72 s of training, no test split) with ``options``; its manifest."""
    argv = ["--corpus", str(root), "--seed", "2", "--workers", "1", *options]
    argv += ["--hours", "0.02", "--test-hours", "0", "--short-per-scenario", "0"]
    argv += ["--short-seconds", "60", "60", "--long-seconds", "60", "60"]
    assert main(argv) == 0
    return json.loads((root / "manifest.json").read_text())


def test_van_corpus_is_one_car(tmp_path, capsys):
    manifest = tiny_corpus(tmp_path / "van", "--vehicle", "van")
    assert manifest["vehicle"] == "van"
    assert {f["vehicle"] for f in manifest["files"]} == {"van"}
    assert all(0.8 <= f["wheel_dropout_speed_mps"] <= 1.0 for f in manifest["files"])
    assert all(f["nominal_radius_m"] == 0.345 and f["drive"] == "rear" for f in manifest["files"])


@pytest.mark.parametrize(("receiver", "rate_hz"), [("legacy", 10), ("consumer", 10), ("urban", 5)])
def test_receiver_option_sets_the_gnss_of_one_drive(tmp_path, receiver, rate_hz):
    from helpers import REFERENCE_DBC

    out = tmp_path / "d.asc"
    argv = ["--scenario", "motorway", "--duration", "20", "--seed", "3", "-o", str(out)]
    assert main([*argv, "--receiver", receiver, "--info"]) == 0
    position = cantools.database.load_file(REFERENCE_DBC).get_message_by_name("GNSS_POSITION")
    with can.LogReader(out) as reader:
        fixes = [m for m in reader if m.arbitration_id == position.frame_id]
    assert abs(len(fixes) - 20 * rate_hz) <= 2


def test_receiver_option_reaches_every_file_of_a_corpus(tmp_path, capsys):
    manifest = tiny_corpus(tmp_path / "c", "--receiver", "consumer_5hz")
    assert {f["gnss_receiver"] for f in manifest["files"]} == {"consumer_5hz"}


def test_texture_off_removes_only_the_fast_random_slip():
    base = simulate("country", 60.0, seed=5, surface="gravel")
    smooth = simulate("country", 60.0, seed=5, surface="gravel", texture=False)
    np.testing.assert_array_equal(base.motion.v_mps, smooth.motion.v_mps)
    np.testing.assert_array_equal(base.gnss.east_m, smooth.gnss.east_m)  # other streams unchanged
    fast = base.motion.slip - smooth.motion.slip
    moving = np.abs(base.motion.v_mps) > 1.0
    assert 0.004 < float(np.std(fast[:, moving])) < 0.012  # gravel's 0.8 % RMS
    assert smooth.info["texture"] is False and base.info["texture"] is True


def test_ideal_wheel_sensors_report_the_exact_mean_angular_speed():
    kw = {"ideal_tyres": True, "slip": False}
    real = simulate("town", 120.0, seed=3, **kw)
    ideal = simulate("town", 120.0, seed=3, ideal_wheel_sensors=True, **kw)
    db = sim_asc.load_reference_dbc()
    wheel = db.get_message_by_name("WHEEL_SPEEDS").frame_id

    def rear_distance(drive):
        f = drive.frames
        rows = [db.decode_message(wheel, bytes(d)) for d in f.data[f.ids == wheel]]
        w = [(r["WHEEL_SPEED_RL"] + r["WHEEL_SPEED_RR"]) / 2 for r in rows]
        return float(np.sum(np.abs(w)) * sensors.WHEEL_PERIOD_S * vehicle.NOMINAL_RADIUS_M)

    true = float(np.sum(np.abs(np.diff(ideal.truth["distance_m"]))))
    # town stops: the tone ring reads 0 below walking pace and loses distance; exact does not
    assert abs(rear_distance(ideal) - true) < 0.0005 * true
    assert rear_distance(real) < rear_distance(ideal) - 0.001 * true
    assert ideal.info["ideal_wheel_sensors"] is True


def _travel_less_heading(motion) -> tuple[np.ndarray, np.ndarray]:
    """Per physics step of a moving car: (direction of the rear axle's travel less its
    heading, rad; the lateral acceleration, m/s^2)."""
    travel = np.arctan2(np.diff(motion.north_m), np.diff(motion.east_m))
    heading = 0.5 * (motion.heading_rad[1:] + motion.heading_rad[:-1])
    slip = (travel - heading + np.pi) % (2 * np.pi) - np.pi
    moving = 0.5 * (motion.v_mps[1:] + motion.v_mps[:-1]) > 1.0
    return slip[moving], 0.5 * (motion.a_y_mps2[1:] + motion.a_y_mps2[:-1])[moving]


def test_the_rear_axle_slides_out_of_a_corner_at_its_slip_angle():
    """In a corner the rear axle travels at 0.5 deg per m/s^2 of lateral acceleration to the
    outside of its heading (0.6 for the van), and the GNSS course is that travel, not the
    nose; ``sideslip=False`` moves it along the nose."""
    base = simulate("roundabout", 120.0, seed=3, sensor_noise=False)
    flat = simulate("roundabout", 120.0, seed=3, sensor_noise=False, sideslip=False)
    slip, a_y = _travel_less_heading(base.motion)
    cornering = np.abs(a_y) > 2.0
    assert cornering.sum() > 500
    np.testing.assert_allclose(slip[cornering], -np.radians(0.5) * a_y[cornering], atol=2e-4)
    flat_slip, _ = _travel_less_heading(flat.motion)
    assert np.abs(flat_slip).max() < 1e-6
    assert base.info["sideslip"] is True and flat.info["sideslip"] is False
    # the wheels and the gyro see the body: the same with and without the slide
    np.testing.assert_array_equal(base.motion.omega_rad_s, flat.motion.omega_rad_s)
    # the course over ground is the travel's: in a left turn (a_y > 0) further clockwise
    g, fg = base.gnss, flat.gnss
    assert g is not None and fg is not None
    d_course = np.radians((g.course_deg - fg.course_deg + 180.0) % 360.0 - 180.0)
    a_fix = np.interp(g.t_s, base.motion.t_s, base.motion.a_y_mps2)
    turn = np.abs(a_fix) > 2.0
    np.testing.assert_allclose(d_course[turn], np.radians(0.5) * a_fix[turn], atol=3e-3)
    van = simulate("roundabout", 60.0, seed=3, sensor_noise=False, vehicle="van")
    van_slip, van_a_y = _travel_less_heading(van.motion)
    ok = np.abs(van_a_y) > 1.0
    np.testing.assert_allclose(van_slip[ok], -np.radians(0.6) * van_a_y[ok], atol=2e-4)
