"""The trainer: labels from GNSS, the radius fit, windows, splits, torch nets, a tiny run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from whonetd.core.features import NAMES
from whonetd.core.geodesy import WGS84
from whonetd.core.layout import FEATURES
from whonetd.core.model import NUMPY_NETS, parameter_count
from whonetd.learn.labels import (
    RADIUS_TRIM_M,
    drive_from_arrays,
    drive_scales,
    fit_radius,
    gnss_displacement,
)
from whonetd.learn.windows import (
    build_training_set,
    feature_range,
    label_groups,
    normalise,
    split_drives,
)
from whonetd.shell.loaders import load_model

TRUE_RADIUS_M = 0.305


@dataclass
class Seconds:
    """Stand-in for whonetd.learn.dataset.LogSeconds."""

    features: np.ndarray
    rear_rad: np.ndarray
    heading_deg: np.ndarray
    gnss_lat: np.ndarray
    gnss_lon: np.ndarray
    t_end: np.ndarray
    valid: np.ndarray
    contiguous: np.ndarray


def synthetic_drive(seconds: int, seed: int, reverse_from: int | None = None) -> Seconds:
    """A drive whose true displacement is r(v) x wheel angle, r growing with speed (tyre growth).

    The physics model with one fitted radius misses the speed-dependent part, which the
    wheel speeds themselves reveal: a learnable label.
    """
    rng = np.random.default_rng(seed)
    bins = seconds * 10
    accel = np.convolve(rng.standard_normal(bins), np.ones(30) / 30, mode="same") * 3.0
    v = np.clip(np.cumsum(accel) * 0.1 + 12.0, 0.0, 35.0)  # m/s per 0.1 s bin
    if reverse_from is not None:
        v[reverse_from * 10 :] = -2.0
    radius = TRUE_RADIUS_M * (1.0 + 0.002 * np.abs(v))  # dynamic rolling radius, m
    omega = v / radius  # rad/s, the same on every wheel (straight-ish drive)
    wheels = omega[None, :] + 0.01 * rng.standard_normal((4, bins))
    features = wheels.reshape(4, seconds, 10).transpose(1, 0, 2).reshape(seconds, FEATURES)
    rear = wheels[2:].mean(axis=0).reshape(seconds, 10).sum(axis=1) * 0.1
    true_disp = (v * 0.1).reshape(seconds, 10).sum(axis=1)
    heading = np.cumsum(rng.standard_normal(seconds)) * 2.0 % 360.0
    lat = np.empty(seconds + 1)
    lon = np.empty(seconds + 1)
    lat[0], lon[0] = 52.4, -1.5
    for i in range(seconds):  # along the mid-second heading: the rear axle's chord
        lon[i + 1], lat[i + 1], _ = WGS84.fwd(lon[i], lat[i], heading[i], true_disp[i])
    lat[1:] += rng.standard_normal(seconds) * 1e-7  # ~1 cm GNSS noise
    return Seconds(
        features=features.astype(np.float32),
        rear_rad=rear,
        heading_deg=heading,
        gnss_lat=lat,
        gnss_lon=lon,
        t_end=np.arange(1, seconds + 1, dtype=float),
        valid=np.ones(seconds, dtype=bool),
        contiguous=np.ones(seconds, dtype=bool),
    )


def test_gnss_displacement_is_signed_along_the_heading():
    lon1, lat1, _ = WGS84.fwd(-1.5, 52.4, 90.0, 10.0)
    lat = np.array([52.4, lat1, 52.4, np.nan])
    lon = np.array([-1.5, lon1, -1.5, -1.5])
    heading = np.array([90.0, 90.0, 90.0])
    disp = gnss_displacement(lat, lon, heading)
    assert disp[0] == pytest.approx(10.0, abs=1e-6)  # forwards
    assert disp[1] == pytest.approx(-10.0, abs=1e-6)  # backwards: reversing is negative
    assert np.isnan(disp[2])  # no fix at the end of the second
    skewed = gnss_displacement(lat[:2], lon[:2], np.array([60.0]))
    assert skewed[0] == pytest.approx(10.0, abs=1e-6)  # a heading error costs no distance


def test_gnss_displacement_on_an_arc_is_the_rear_axle_path_length():
    """A left turn of 0.6 rad on a 10 m circle, the antenna 1.2 m ahead: 6 m exactly."""
    radius, theta, ahead = 10.0, 0.6, 1.2

    def antenna(phi: float) -> tuple[float, float]:
        east = -radius + radius * np.cos(phi)  # centre 10 m to the left (west) of the start
        north = radius * np.sin(phi)
        heading = -phi  # clockwise from north: a left turn decreases it
        east, north = east + ahead * np.sin(heading), north + ahead * np.cos(heading)
        lon, lat, _ = WGS84.fwd(
            -1.5, 52.4, np.degrees(np.arctan2(east, north)), np.hypot(east, north)
        )
        return lat, lon

    (lat0, lon0), (lat1, lon1) = antenna(0.0), antenna(theta)
    lat, lon = np.array([lat0, lat1]), np.array([lon0, lon1])
    mid = np.array([np.degrees(-theta / 2) % 360.0])
    exact = gnss_displacement(lat, lon, mid, np.array([theta]), antenna_forward_m=ahead)
    assert exact[0] == pytest.approx(radius * theta, abs=1e-4)
    chord = gnss_displacement(lat, lon, mid)  # without the heading change: the antenna's chord
    assert chord[0] == pytest.approx(2 * np.hypot(radius, ahead) * np.sin(theta / 2), abs=1e-4)
    backwards = gnss_displacement(lat, lon, (mid + 180.0) % 360.0, np.array([theta]), ahead)
    assert backwards[0] == pytest.approx(-radius * theta, abs=1e-4)


def test_fit_radius_least_squares_ignores_gnss_jumps():
    theta = np.linspace(1.0, 100.0, 500)
    gnss = 0.31 * theta
    gnss[::50] += 25.0  # ten jumps
    assert fit_radius(gnss, theta, trim_m=RADIUS_TRIM_M) == pytest.approx(0.31, rel=1e-9)
    assert fit_radius(gnss, theta) == pytest.approx(0.3168, abs=1e-4), "untrimmed: the jumps pull"
    assert fit_radius(np.zeros(4), np.zeros(4)) is None


def test_labels_are_gnss_minus_physics_and_windows_need_valid_history():
    seconds = synthetic_drive(30, seed=1)
    seconds.valid[10] = False
    seconds.gnss_lat[20] = np.nan  # seconds 19 and 20 lose a fix at one end
    seconds.contiguous[25] = False  # a gap before second 25: its start boundary is unknown
    drive = drive_from_arrays("d", seconds)
    data = build_training_set([drive], seq_len=2, radius_m=0.3)
    usable = np.flatnonzero(drive.usable)
    assert not {10, 19, 20, 25} & set(usable)
    assert {9, 11, 18, 21, 24, 26} <= set(usable)
    # ends: usable, with the second before valid and adjacent: not 0 (no history),
    # 11 (10 invalid); 26 is fine (25 is valid and 26 follows it)
    expected_ends = [i for i in usable if i >= 1 and i != 11]
    assert 26 in expected_ends
    assert len(data.y) == len(expected_ends)
    np.testing.assert_allclose(data.y, data.gnss_m - data.physics_m, atol=1e-5)
    np.testing.assert_allclose(data.physics_m, 0.3 * seconds.rear_rad[expected_ends], rtol=1e-6)
    np.testing.assert_array_equal(data.x[:, -1], seconds.features[expected_ends])
    np.testing.assert_array_equal(data.x[:, 0], seconds.features[np.array(expected_ends) - 1])


def test_windows_slower_than_min_speed_are_left_out_of_training():
    """A wheel sample below the speed anywhere in a window drops that window only."""
    seconds = synthetic_drive(30, seed=1)
    seconds.features[:] = np.abs(seconds.features) + 10.0  # every wheel above 3 m/s
    seconds.features[12, 25] = 2.0  # one rear bin of second 12 at 0.6 m/s
    drive = drive_from_arrays("d", seconds)
    everything = build_training_set([drive], 2, 0.3)
    fast = build_training_set([drive], 2, 0.3, min_speed_mps=1.0)
    ends = set(everything.end.tolist())
    assert {12, 13} <= ends
    assert set(fast.end.tolist()) == ends - {12, 13}  # the windows ending on 12 and on 13
    assert build_training_set([drive], 2, 0.3, min_speed_mps=0.5).end.tolist() == sorted(ends)


def test_drive_scales_take_each_drives_tyres_out_of_the_label():
    from dataclasses import replace

    base = drive_from_arrays("a", synthetic_drive(200, seed=4))
    bigger = replace(base, name="b", gnss_m=base.gnss_m * 1.01)  # 1 % larger tyres
    short = replace(base, name="c", usable=base.usable & (np.arange(200) < 30))
    radius = fit_radius(base.gnss_m[base.usable], base.rear_rad[base.usable])
    assert radius is not None
    scales = drive_scales([base, bigger, short], radius)
    assert scales[0] == pytest.approx(1.0, abs=1e-6)
    assert scales[1] == pytest.approx(1.01, abs=1e-6)
    assert scales[2] == 1.0  # too few labelled seconds for a scale of its own
    data = build_training_set([base, bigger], 2, radius, scales)
    first, second = data.y[data.drive == 0], data.y[data.drive == 1]
    np.testing.assert_allclose(first, second, atol=1e-5)
    plain = build_training_set([base, bigger], 2, radius)
    assert np.mean(plain.y[plain.drive == 1]) > np.mean(first) + 0.05  # 1 % of ~13 m


def test_split_holds_out_whole_drives_or_blocks():
    drives = [drive_from_arrays(f"d{i}", synthetic_drive(40, seed=i)) for i in range(5)]
    train, val = split_drives(drives, 0.2, seed=3)
    assert len(train) == 4 and len(val) == 1
    assert {d.name for d in train} | {d.name for d in val} == {d.name for d in drives}
    train, val = split_drives(drives[:1], 0.25, seed=3)  # one drive: 60 s blocks
    assert all(len(d.features) <= 60 for d in train + val)
    assert split_drives(drives, 0.0, seed=3) == (drives, [])


def test_feature_range_covers_valid_seconds_only():
    seconds = synthetic_drive(20, seed=2)
    seconds.features[5] = 1000.0
    seconds.valid[5] = False
    lo, hi = feature_range([drive_from_arrays("d", seconds)])
    assert lo.shape == hi.shape == (FEATURES,) and hi.max() < 1000.0


# --- torch -------------------------------------------------------------------------------


def test_torch_parameter_counts_match_table2_plus_torch_bias():
    pytest.importorskip("torch")
    from whonetd.learn.nets import WhoNet

    keras_table2 = {"rnn": 8209, "gru": 24481, "lstm": 32617, "idnn": 3025}  # 72 units
    extra = {"rnn": 72, "gru": 3 * 72, "lstm": 4 * 72, "idnn": 0}  # torch's second bias
    for arch, keras in keras_table2.items():
        net = WhoNet(arch, 72, seq_len=1)
        assert net.parameter_count() == keras + extra[arch] == parameter_count(arch, 72, 1)
    assert WhoNet("rnn", 72, seq_len=2).parameter_count() == 8281


@pytest.mark.parametrize("arch", ["rnn", "gru", "lstm", "idnn"])
def test_torch_matches_numpy(arch):
    torch = pytest.importorskip("torch")
    from whonetd.learn.nets import WhoNet

    torch.manual_seed(0)
    net = WhoNet(arch, 16, seq_len=3).eval()
    x = np.random.default_rng(0).random((8, 3, FEATURES)).astype(np.float32)
    with torch.no_grad():
        expected = net(torch.from_numpy(x)).numpy()[:, 0]
    got = NUMPY_NETS[arch](net.numpy_weights()).forward(x)
    np.testing.assert_allclose(got, expected, atol=1e-5)


def radius_of(drives: list) -> float:
    """The trainer's radius fit over the usable seconds of ``drives``."""
    radius = fit_radius(
        np.concatenate([d.gnss_m[d.usable] for d in drives]),
        np.concatenate([d.rear_rad[d.usable] for d in drives]),
    )
    assert radius is not None
    return radius


def train_tiny(tr, va, lo: np.ndarray, hi: np.ndarray, **options):
    """A 16-unit RNN trained on windows ``tr``, validated on ``va``, normalised by lo/hi."""
    from whonetd.learn.loop import train_model

    x_val = normalise(va.x, lo, hi)
    options = {"hidden_units": 16, "progress": False, **options}
    return train_model(normalise(tr.x, lo, hi), tr.y, x_val, va.y, **options)


def tiny_run(seed: int, epochs: int = 15) -> tuple:
    """Train a small RNN on synthetic drives; return the result and the validation set."""
    drives = [drive_from_arrays(f"d{i}", synthetic_drive(300, seed=i)) for i in range(4)]
    train, val = split_drives(drives, 0.25, seed=seed)
    radius = radius_of(train)
    tr, va = build_training_set(train, 2, radius), build_training_set(val, 2, radius)
    lo, hi = feature_range(train)
    result = train_tiny(tr, va, lo, hi, epochs=epochs, seed=seed)
    return result, va, radius, lo, hi


def test_label_groups_are_runs_of_consecutive_seconds_of_one_drive():
    first, second = synthetic_drive(20, seed=1), synthetic_drive(9, seed=2)
    first.valid[7] = False  # windows ending on 7 and 8 lack a valid history of 2
    data = build_training_set(
        [drive_from_arrays("a", first), drive_from_arrays("b", second)], 2, TRUE_RADIUS_M
    )
    groups = label_groups(data, 3)
    assert groups.shape[1] == 3 and len(np.unique(groups)) == groups.size  # no overlap
    for g in groups:
        assert len(set(data.drive[g])) == 1 and np.array_equal(np.diff(data.end[g]), [1, 1])
    ends_a = [list(data.end[g]) for g in groups if data.drive[g[0]] == 0]
    assert ends_a[:3] == [[1, 2, 3], [4, 5, 6], [9, 10, 11]]  # the gap at 7-8 is skipped
    assert len(label_groups(data, 1)) == len(data.y)


def test_summed_labels_learn_through_gnss_noise_that_single_seconds_drown_in():
    """GNSS positions with 0.45 m of noise: per-second labels are off by 0.5 m, three times
    the residual to learn. Their 5 s sums telescope to one label's error, so the network
    trained on sums gets nearer the true residual than the one trained second by second."""
    pytest.importorskip("torch")

    def noisy(seed: int) -> tuple:
        seconds = synthetic_drive(300, seed=seed)
        clean = drive_from_arrays(f"clean{seed}", seconds)
        seconds.gnss_lat = seconds.gnss_lat + np.random.default_rng(100 + seed).normal(
            0.0, 4e-6, len(seconds.gnss_lat)
        )
        return drive_from_arrays(f"noisy{seed}", seconds), clean

    train = [noisy(i)[0] for i in range(4)]
    val, val_clean = zip(*(noisy(i) for i in (10, 11)), strict=True)
    radius = radius_of(train)
    tr, va = build_training_set(train, 2, radius), build_training_set(list(val), 2, radius)
    truth = build_training_set(list(val_clean), 2, radius)
    lo, hi = feature_range(train)
    assert np.abs(va.y - truth.y).mean() > 2.5 * np.abs(truth.y).mean()
    errors = {}
    for k in (1, 5):
        result = train_tiny(
            tr,
            va,
            lo,
            hi,
            epochs=20,
            patience=20,
            train_groups=label_groups(tr, k) if k > 1 else None,
            val_groups=label_groups(va, k) if k > 1 else None,
        )
        pred = NUMPY_NETS["rnn"](result.weights).forward(normalise(truth.x, lo, hi))
        errors[k] = float(np.abs(pred - truth.y).mean())
    assert errors[5] < 0.8 * errors[1]
    assert errors[5] < 0.8 * float(np.abs(truth.y).mean())  # it learnt the residual


def test_groups_of_one_train_exactly_as_single_seconds():
    pytest.importorskip("torch")
    from whonetd.learn.loop import train_model

    drives = [drive_from_arrays(f"d{i}", synthetic_drive(60, seed=i)) for i in range(2)]
    data = build_training_set(drives, 2, TRUE_RADIUS_M)
    lo, hi = feature_range(drives)
    x = normalise(data.x, lo, hi)
    plain = train_model(x, data.y, hidden_units=8, epochs=2, progress=False)
    ones = train_model(
        x, data.y, hidden_units=8, epochs=2, progress=False, train_groups=label_groups(data, 1)
    )
    for key in plain.weights:
        np.testing.assert_array_equal(plain.weights[key], ones.weights[key])


def test_training_is_deterministic():
    pytest.importorskip("torch")
    a, *_ = tiny_run(seed=7, epochs=3)
    b, *_ = tiny_run(seed=7, epochs=3)
    assert a.weights.keys() == b.weights.keys()
    for key in a.weights:
        np.testing.assert_array_equal(a.weights[key], b.weights[key])
    c, *_ = tiny_run(seed=8, epochs=3)
    assert not np.array_equal(a.weights["head.weight"], c.weights["head.weight"])


def test_tiny_training_exports_a_model_the_pipeline_loads(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from whonetd.core.model import Sidecar
    from whonetd.learn.export import export_onnx, write_sidecar

    result, va, radius, lo, hi = tiny_run(seed=0)
    assert result.parameters == parameter_count("rnn", 16)
    path = tmp_path / "tiny.onnx"
    export_onnx(result.weights, path, architecture="rnn", seq_len=2)
    side = Sidecar(
        seq_len=2,
        radius_m=radius,
        feature_min=lo,
        feature_max=hi,
        hidden_units=16,
        parameters=result.parameters,
    )
    write_sidecar(path, side)
    corr = load_model(path, wheel_radius_m=0.30)
    pred = corr.correct_batch(va.x)
    assert np.abs(pred).max() > 1e-3  # a real, nonzero correction
    assert corr.correct(va.x[0]) == pytest.approx(float(pred[0]), abs=1e-5)
    mae = float(np.mean(np.abs(va.y - pred)))
    assert mae == pytest.approx(result.val_mae_m, rel=1e-3, abs=1e-4)  # ONNX == torch


# --- the command on real logs ------------------------------------------------------------


def test_whonet_train_command_writes_a_loadable_pair(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    from helpers import REFERENCE_CONFIG, straight_drive, write_asc, write_config

    from whonetd.learn.train import main

    config = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    logs = [
        write_asc(tmp_path / "a.asc", straight_drive(40, speed_mps=15.0, radius_m=0.31)),
        write_asc(tmp_path / "b.asc", straight_drive(30, speed_mps=15.5, radius_m=0.31)),
    ]
    out = tmp_path / "out" / "m.onnx"
    argv = ["--config", str(config), "-o", str(out), *map(str, logs)]
    flags = ["--epochs", "2", "--no-progress", "--what", "two straight drives", "--force"]
    assert main([*argv, *flags]) == 0
    assert "whonet-train: wrote" in capsys.readouterr().err
    side = json.loads(out.with_suffix(".json").read_text())
    choice = side["metrics"]["choice"]  # the defaults: two models, the better one kept
    assert [c["name"] for c in choice["candidates"]] == ["linear part + network", "network alone"]
    assert choice["kept"] == "linear part + network" and choice["by"] == "validation MAE"
    assert side["features"] == list(NAMES) and "linear" in side["trained_on"]
    width = FEATURES + len(NAMES)
    assert side["parameters"] == parameter_count("rnn", 72, 5, width, skip=True)
    assert side["seq_len"] == 5 and side["architecture"] == "rnn"
    assert side["radius_m"] == pytest.approx(0.31, rel=2e-3)  # wheels say v/0.31, GNSS says v
    assert side["trained_on"]["what"] == "two straight drives"
    assert side["trained_on"]["drives"] + side["trained_on"]["validation"]["drives"] == 2
    assert side["metrics"]["split"] == "validation" and side["metrics"]["seconds"] > 20
    assert side["created"].endswith("Z")
    assert side["metrics"]["gate"]["by"] == "validation MAE"  # drives too short for an outage
    corr = load_model(out, wheel_radius_m=0.30)
    assert np.isfinite(corr.correct(np.full((5, FEATURES), 48.0, np.float32)))


def two_short_drives(tmp_path: Path) -> list[str]:
    """``--config`` and two 30 s straight logs, as whonet-train arguments."""
    from helpers import REFERENCE_CONFIG, straight_drive, write_asc, write_config

    config = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    logs = [
        write_asc(tmp_path / "a.asc", straight_drive(30, speed_mps=15.0)),
        write_asc(tmp_path / "b.asc", straight_drive(30, speed_mps=12.0)),
    ]
    return ["--config", str(config), *map(str, logs)]


def test_whonet_train_features_and_label_seconds_are_in_the_sidecar(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    from whonetd.learn.train import main

    out = tmp_path / "m.onnx"
    argv = ["-o", str(out), *two_short_drives(tmp_path), "--no-progress"]
    flags = ["--epochs", "1", "--force", "--hidden", "8", "--seq-len", "2"]
    named = ["--features", "side_diff_rad_s, axle_diff_rad_s", "--label-seconds", "3"]
    assert main([*argv, *flags, *named, "--min-speed", "1.5"]) == 0
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["trained_on"]["label_seconds"] == 3
    assert side["min_speed_mps"] == 1.5
    assert side["features"] == ["side_diff_rad_s", "axle_diff_rad_s"]
    assert len(side["min"]) == len(side["max"]) == FEATURES + 2
    assert side["parameters"] == parameter_count("rnn", 8, 2, FEATURES + 2, skip=True)
    corr = load_model(out, wheel_radius_m=0.30)
    assert np.isfinite(corr.correct(np.full((2, FEATURES), 48.0, np.float32)))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, *flags, "--features", "yaw_rate_rad_s"])
    assert exit_info.value.code == 2
    assert "unknown feature 'yaw_rate_rad_s' (known: accel_rad_s2" in capsys.readouterr().err


def test_whonet_train_without_gnss_fails_with_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from helpers import REFERENCE_CONFIG, straight_drive, write_asc, write_config

    from whonetd.learn.train import main

    config = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    log = write_asc(tmp_path / "a.asc", straight_drive(10, gnss=False))
    out = tmp_path / "m.onnx"
    assert main(["--config", str(config), "-o", str(out), str(log), "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        "whonet-train: no second with GNSS at both ends in the training logs\n"
    )
    assert not out.exists()


def _gated_run(
    tmp_path: Path, *flags: str, urls: bool = False, features: tuple[str, ...] = ("none",)
) -> tuple[int, Path]:
    """whonet-train, untrained (--epochs 0), on two straight 60 s drives, 20 s outages;
    ``urls``: the logs are read from an fsspec memory:// store instead of paths;
    ``features``: the --features option, by default none (an untrained net alone)."""
    from helpers import REFERENCE_CONFIG, straight_drive, write_asc, write_config

    from whonetd.learn.train import main

    config = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    logs: list[str] = [
        str(write_asc(tmp_path / f"{name}.asc", straight_drive(60, speed_mps=15.0, radius_m=0.31)))
        for name in ("a", "b")
    ]
    if urls:
        import fsspec

        for i, log in enumerate(logs):
            url = f"memory://{tmp_path.name}/{Path(log).name}"
            with fsspec.open(url, "wb") as dst:
                dst.write(Path(log).read_bytes())
            logs[i] = url
    out = tmp_path / "out" / "m.onnx"
    argv = ["--config", str(config), "-o", str(out), *logs, "--epochs", "0"]
    argv += [f"--features={name}" for name in features]
    argv += ["--val-fraction", "0.5", "--holdout-warmup", "20", "--holdout-outage", "20"]
    status = main([*argv, "--no-progress", *flags])
    return status, out


def test_a_model_worse_than_the_filter_is_not_written(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    status, out = _gated_run(tmp_path)
    err = capsys.readouterr().err
    assert status == 1
    assert "not written: the model is worse than the filter alone: held-out end error" in err
    assert list(out.parent.iterdir()) == []  # neither the pair nor a temporary left behind


def test_force_writes_a_worse_model_and_says_so_in_the_sidecar(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    status, out = _gated_run(tmp_path, "--force")
    assert status == 0
    assert "WARNING: written with --force although worse" in capsys.readouterr().err
    metrics = json.loads(out.with_suffix(".json").read_text())["metrics"]
    h = metrics["holdout"]
    assert h["drives"] == 1 and h["windows"] == 1 and h["reference"] == "gnss"
    assert h["model_worse"] and metrics["gate"] == {**metrics["gate"], "by": "holdout"}
    e = h["mean_end_error_2d_m"]
    assert e["filter"] < e["model"]  # the untrained net pushes the car along


def test_held_out_logs_given_by_url_are_replayed_too(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    pytest.importorskip("fsspec")
    import json

    status, out = _gated_run(tmp_path, "--force", urls=True)
    assert status == 0, capsys.readouterr().err
    h = json.loads(out.with_suffix(".json").read_text())["metrics"]["holdout"]
    assert h["drives"] == 1 and h["windows"] == 1 and h["reference"] == "gnss"


def test_arch_paper_is_the_seed_configuration_and_reproducible(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    from helpers import REFERENCE_CONFIG, straight_drive, write_asc, write_config

    from whonetd.learn.train import main

    config = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    logs = [
        write_asc(tmp_path / f"{n}.asc", straight_drive(30, speed_mps=v, radius_m=0.31))
        for n, v in (("a", 15.0), ("b", 16.0))
    ]
    outs = []
    for run in ("1", "2"):
        out = tmp_path / run / "m.onnx"
        argv = ["--config", str(config), "-o", str(out), *map(str, logs), "--arch", "paper"]
        assert main([*argv, "--epochs", "2", "--no-progress", "--force"]) == 0
        outs.append(out)
    side = json.loads(outs[0].with_suffix(".json").read_text())
    assert (side["architecture"], side["hidden_units"], side["seq_len"]) == ("rnn", 72, 2)
    assert side["target"] == "physics" and side["trained_on"]["labels"] == "gnss"
    assert side["parameters"] == 8281 and len(side["min"]) == 40
    assert side["trained_on"]["label"] == "GNSS path length of the second - radius_m x rear angle"
    assert outs[0].read_bytes() == outs[1].read_bytes()  # same seed, same weights, same bytes


def test_whonet_train_linear_fits_the_named_features_first(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    from whonetd.learn.train import main

    out = tmp_path / "m.onnx"
    argv = ["-o", str(out), *two_short_drives(tmp_path), "--no-progress"]
    flags = ["--epochs", "0", "--force", "--hidden", "8", "--seq-len", "2", "--label-seconds", "1"]
    named = ["--features", "speed_rad_s,speed_sq", "--linear"]
    assert main([*argv, *flags, *named]) == 0
    side = json.loads(out.with_suffix(".json").read_text())
    linear = side["trained_on"]["linear"]
    assert linear["train_mae_after_m"] <= linear["train_mae_before_m"]
    assert side["parameters"] == parameter_count("rnn", 8, 2, FEATURES + 2, skip=True)
    assert side["metrics"]["best_epoch"] == 0  # no epoch: the model is the linear part
    corr = load_model(out, wheel_radius_m=0.30)
    assert np.isfinite(corr.correct(np.full((2, FEATURES), 48.0, np.float32)))
    capsys.readouterr()
    assert main([*argv, *flags, "--linear", "--features", "none"]) == 2
    assert "--linear fits the named features" in capsys.readouterr().err


def test_whonet_train_linear_without_a_fast_window_fails_with_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from whonetd.learn.train import main

    argv = ["-o", str(tmp_path / "m.onnx"), *two_short_drives(tmp_path), "--no-progress"]
    assert main([*argv, "--epochs", "0", "--linear-min-speed", "100", "--linear"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("whonet-train: --linear: no training window") and err.count("\n") == 1
    assert "--linear-min-speed 100 m/s" in err


def test_by_default_a_car_too_slow_for_the_linear_part_gets_the_network_alone(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    from whonetd.learn.train import main

    out = tmp_path / "m.onnx"
    argv = ["-o", str(out), *two_short_drives(tmp_path), "--no-progress", "--force"]
    assert main([*argv, "--epochs", "0", "--hidden", "8", "--linear-min-speed", "100"]) == 0
    side = json.loads(out.with_suffix(".json").read_text())
    choice = side["metrics"]["choice"]
    assert choice["kept"] == "network alone" and side["features"] == []
    linear, alone = choice["candidates"]
    assert linear["skipped"].startswith("--linear: no training window") and "score_m" not in linear
    assert alone["score_m"] == side["metrics"]["mae_m"]  # gated by validation MAE: no outage
    assert "kept network alone by validation MAE: linear part + network not trained" in (
        capsys.readouterr().err
    )


def test_by_default_both_models_are_trained_and_the_held_out_drives_choose(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import json

    status, out = _gated_run(tmp_path, "--force", features=())
    assert status == 0, capsys.readouterr().err
    side = json.loads(out.with_suffix(".json").read_text())
    choice = side["metrics"]["choice"]
    assert choice["by"] == "holdout"
    linear, alone = choice["candidates"]
    assert (linear["linear"], linear["features"]) == (True, list(NAMES))
    assert (alone["linear"], alone["features"]) == (False, [])
    # untrained (--epochs 0): the linear part's fit against a randomly initialised network
    assert alone["worse"] and linear["score_m"] < alone["score_m"]
    assert choice["kept"] == linear["name"] and side["features"] == list(NAMES)
    e = side["metrics"]["holdout"]["mean_end_error_2d_m"]
    assert linear["score_m"] == pytest.approx(e["model"], abs=1e-5)  # the kept one's own figures
    assert "linear" in side["trained_on"] and linear["best_epoch"] == 0
    assert "kept linear part + network by holdout: linear part + network" in capsys.readouterr().err


def test_by_default_neither_model_better_than_the_filter_writes_nothing(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")

    # the linear part refused (no window fast enough to fit it), the untrained net worse
    status, out = _gated_run(tmp_path, "--linear-min-speed", "100", features=())
    err = capsys.readouterr().err
    assert status == 1 and list(out.parent.iterdir()) == []
    assert "kept network alone by holdout: linear part + network not trained" in err
    assert "not written: the model is worse than the filter alone" in err


@pytest.mark.parametrize(
    ("scores", "worse", "kept"),
    [
        ((1.0, 2.0), (False, False), 0),
        (
            (2.0, 1.0),
            (False, False),
            0,
        ),  # both pass: the first, the linear part, whatever noise says
        ((1.0, 2.0), (True, False), 1),  # not worse than the filter beats a lower score
        ((3.0, 2.0), (True, True), 1),  # both worse: the better, written only with --force
    ],
)
def test_choose_keeps_the_first_model_not_worse_than_the_filter(scores, worse, kept):
    from types import SimpleNamespace

    from whonetd.learn.train import choose

    fitted = [
        SimpleNamespace(metrics={"mae_m": m, "gate": {"worse": w}})
        for m, w in zip(scores, worse, strict=True)
    ]
    assert choose(fitted) == kept  # type: ignore[arg-type]
