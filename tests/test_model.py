"""The run-time model: onnxruntime vs numpy parity, sidecar refusals, radius warning."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from whonetd.core.layout import FEATURES
from whonetd.core.model import NUMPY_NETS, NumpyCorrector, PhysicsOnly, Sidecar, parameter_count
from whonetd.errors import ModelError
from whonetd.shell.loaders import load_model

onnx = pytest.importorskip("onnx")

from whonetd.learn.export import onnx_model_bytes  # noqa: E402  (needs the onnx package)

ARCHS = ("rnn", "gru", "lstm", "idnn")
HIDDEN = 8


def random_weights(
    arch: str, hidden: int, seq_len: int, seed: int = 0, width: int = FEATURES
) -> dict[str, np.ndarray]:
    """Torch-named weights of a small random network on ``width`` inputs (no torch needed)."""
    rng = np.random.default_rng(seed)

    def r(*shape: int) -> np.ndarray:
        return (0.3 * rng.standard_normal(shape)).astype(np.float32)

    if arch == "idnn":
        w = {"hidden.weight": r(hidden, seq_len * width), "hidden.bias": r(hidden)}
    else:
        gates = {"rnn": 1, "gru": 3, "lstm": 4}[arch]
        w = {
            "rnn.weight_ih_l0": r(gates * hidden, width),
            "rnn.weight_hh_l0": r(gates * hidden, hidden),
            "rnn.bias_ih_l0": r(gates * hidden),
            "rnn.bias_hh_l0": r(gates * hidden),
        }
    w["head.weight"] = r(1, hidden)
    w["head.bias"] = r(1)
    return w


def sidecar_dict(seq_len: int = 2, arch: str = "rnn", radius_m: float = 0.30) -> dict:
    """A valid sidecar: min 0 and max 40 rad/s on every feature."""
    return {
        "format": 1,
        "architecture": arch,
        "hidden_units": HIDDEN,
        "seq_len": seq_len,
        "sample_rate_hz": 10,
        "window_s": 1,
        "wheel_order": ["fl", "fr", "rl", "rr"],
        "radius_m": radius_m,
        "min": [0.0] * FEATURES,
        "max": [40.0] * FEATURES,
        "parameters": parameter_count(arch, HIDDEN, seq_len),
        "trained_on": {"what": "test"},
        "metrics": {},
        "created": "2026-12-12T00:00:00Z",
    }


def write_pair(
    tmp_path: Path,
    arch: str = "rnn",
    seq_len: int = 2,
    side: dict | None = None,
    name: str = "m",
) -> tuple[Path, dict[str, np.ndarray]]:
    """Write MODEL.onnx and MODEL.json; return the model path and its weights."""
    weights = random_weights(arch, HIDDEN, seq_len)
    path = tmp_path / f"{name}.onnx"
    path.write_bytes(onnx_model_bytes(weights, arch, seq_len))
    path.with_suffix(".json").write_text(json.dumps(side or sidecar_dict(seq_len, arch)))
    return path, weights


def raw_windows(n: int, seq_len: int, seed: int = 1) -> np.ndarray:
    """Raw wheel speeds in rad/s, 0..40."""
    return (40.0 * np.random.default_rng(seed).random((n, seq_len, FEATURES))).astype(np.float32)


@pytest.mark.parametrize("seq_len", [1, 2, 3])
@pytest.mark.parametrize("arch", ARCHS)
def test_numpy_matches_onnxruntime(tmp_path, arch, seq_len):
    path, weights = write_pair(tmp_path, arch, seq_len)
    onnx_corr = load_model(path, wheel_radius_m=0.30)
    side = Sidecar.from_dict(sidecar_dict(seq_len, arch), "test")
    numpy_corr = NumpyCorrector(NUMPY_NETS[arch](weights), side)
    x = raw_windows(64, seq_len)
    np.testing.assert_allclose(onnx_corr.correct_batch(x), numpy_corr.correct_batch(x), atol=1e-5)
    for row in x[:5]:
        assert abs(onnx_corr.correct(row) - numpy_corr.correct(row)) <= 1e-5


def test_correct_uses_the_bound_buffer_afresh_each_call(tmp_path):
    path, _ = write_pair(tmp_path)
    corr = load_model(path, wheel_radius_m=0.30)
    x = raw_windows(4, 2)
    singles = np.array([corr.correct(row) for row in x])
    np.testing.assert_allclose(singles, corr.correct_batch(x), atol=1e-6)
    assert len(set(singles.round(6))) == 4
    assert corr.name == "whonet" and corr.seq_len == 2 and corr.radius_m == pytest.approx(0.30)


def test_normalisation_is_min_max_not_clipped(tmp_path):
    side = sidecar_dict()
    side["min"] = [10.0] * FEATURES
    side["max"] = [10.0] * 20 + [30.0] * 20  # half of the features constant: guarded span
    path, weights = write_pair(tmp_path, side=side)
    corr = load_model(path, wheel_radius_m=0.30)
    x = raw_windows(3, 2) + 50.0  # beyond max: not clipped
    span = np.array([1.0] * 20 + [20.0] * 20, dtype=np.float32)
    expected = NUMPY_NETS["rnn"](weights).forward((x - 10.0) / span)
    np.testing.assert_allclose(corr.correct_batch(x), expected, atol=1e-5)


@pytest.mark.parametrize("arch", ["rnn", "idnn"])
def test_standing_still_gets_no_correction(tmp_path, arch):
    path, weights = write_pair(tmp_path, arch)
    onnx_corr = load_model(path, wheel_radius_m=0.30)
    side = Sidecar.from_dict(sidecar_dict(2, arch), "test")
    numpy_corr = NumpyCorrector(NUMPY_NETS[arch](weights), side)
    still = np.zeros((2, FEATURES), np.float32)
    assert abs(NUMPY_NETS[arch](weights).forward(still[None])[0]) > 1e-3  # the net alone
    assert onnx_corr.correct(still) == 0.0 and numpy_corr.correct(still) == 0.0
    batch = np.stack([still, raw_windows(1, 2)[0], still])
    for corr in (onnx_corr, numpy_corr):
        out = corr.correct_batch(batch)
        assert out[0] == 0.0 and out[2] == 0.0 and out[1] != 0.0
    creeping = still.copy()
    creeping[0, 20] = 0.5  # one rear bin moved: the network decides
    assert onnx_corr.correct(creeping) != 0.0


@pytest.mark.parametrize("arch", ["rnn", "gru"])
def test_a_window_slower_than_the_model_serves_is_not_corrected(tmp_path, arch):
    """min_speed_mps 2: a wheel sample below 2 m/s anywhere in the window and the model
    leaves the second alone (NaN: not applied, in the daemon; 0 in a batch)."""
    side = sidecar_dict(2, arch)
    side["min_speed_mps"] = 2.0
    path, weights = write_pair(tmp_path, arch, side=side)
    onnx_corr = load_model(path, wheel_radius_m=0.30)
    numpy_corr = NumpyCorrector(NUMPY_NETS[arch](weights), Sidecar.from_dict(side, "test"))
    fast = np.full((2, FEATURES), 20.0, np.float32)  # 6 m/s on every wheel
    slow = fast.copy()
    slow[0, 25] = 6.0  # one old rear bin at 1.8 m/s
    edge = fast.copy()
    edge[0, 25] = 6.7  # 2.01 m/s: served
    for corr in (onnx_corr, numpy_corr):
        assert np.isfinite(corr.correct(fast)) and corr.correct(fast) != 0.0
        assert np.isnan(corr.correct(slow))
        assert np.isfinite(corr.correct(edge))
        out = corr.correct_batch(np.stack([fast, slow, edge]))
        assert out[1] == 0.0 and out[0] != 0.0 and out[2] != 0.0
        assert corr.correct(np.zeros((2, FEATURES), np.float32)) == 0.0  # still, as before
    plain = load_model(write_pair(tmp_path, arch, name="plain")[0], wheel_radius_m=0.30)
    assert np.isfinite(plain.correct(slow))  # without the key: every speed is served


def test_refuses_a_negative_min_speed(tmp_path):
    assert refusal(tmp_path, min_speed_mps=-1) == (
        f"{tmp_path / 'm.json'}: min_speed_mps must be a number >= 0, got -1"
    )
    assert refusal(tmp_path, min_speed_mps="2") == (
        f'{tmp_path / "m.json"}: min_speed_mps must be a number >= 0, got "2"'
    )


def test_physics_only_corrects_nothing():
    corr = PhysicsOnly()
    assert corr.name == "physics" and corr.radius_m is None
    assert corr.correct(np.ones((1, FEATURES), np.float32)) == 0.0
    assert corr.correct_batch(np.ones((3, 1, FEATURES), np.float32)).tolist() == [0.0] * 3


def test_parameter_count_rule_vs_table2():
    """Table 2 is Keras (one bias per gate); torch adds gates*hidden; IDNN is the same at T=1."""
    table2 = {  # hidden: (RNN, GRU, LSTM, IDNN)
        32: (2369, 7041, 9377, 1345),
        48: (4321, 12865, 17137, 2017),
        64: (6785, 20225, 26945, 2689),
        72: (8209, 24481, 32617, 3025),
        128: (21761, 65025, 86657, 5377),
        256: (76289, 228353, 304385, 10753),
        512: (283649, 849921, 1133057, 21505),
    }
    extra_bias_gates = {"rnn": 1, "gru": 3, "lstm": 4, "idnn": 0}
    for hidden, counts in table2.items():
        for arch, keras in zip(ARCHS, counts, strict=True):
            torch_count = parameter_count(arch, hidden, seq_len=1)
            assert torch_count == keras + extra_bias_gates[arch] * hidden, (arch, hidden)
    assert parameter_count("rnn", 72) == 8281
    assert parameter_count("idnn", 72, seq_len=2) == 80 * 72 + 72 + 73


def refusal(tmp_path: Path, **changes: object) -> str:
    """The ModelError message of a pair whose sidecar has ``changes``."""
    side = sidecar_dict()
    side.update(changes)
    path, _ = write_pair(tmp_path, side=side)
    with pytest.raises(ModelError) as info:
        load_model(path, wheel_radius_m=0.30)
    return str(info.value)


def test_refuses_missing_model(tmp_path):
    with pytest.raises(ModelError) as info:
        load_model(tmp_path / "none.onnx", wheel_radius_m=0.30)
    assert str(info.value) == f"{tmp_path / 'none.onnx'}: model file not found"


def test_refuses_missing_sidecar(tmp_path):
    path, _ = write_pair(tmp_path)
    path.with_suffix(".json").unlink()
    with pytest.raises(ModelError) as info:
        load_model(path, wheel_radius_m=0.30)
    assert str(info.value) == (
        f"{tmp_path / 'm.json'}: model sidecar not found (every MODEL.onnx needs its MODEL.json)"
    )


def test_refuses_sidecar_that_is_not_json(tmp_path):
    path, _ = write_pair(tmp_path)
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(ModelError, match=r"m\.json: not valid JSON: "):
        load_model(path, wheel_radius_m=0.30)


def test_refuses_seq_len_of_wrong_type(tmp_path):
    side = tmp_path / "m.json"
    assert refusal(tmp_path, seq_len="2") == f'{side}: seq_len must be an integer >= 1, got "2"'
    assert refusal(tmp_path, seq_len=2.0) == f"{side}: seq_len must be an integer >= 1, got 2.0"
    assert refusal(tmp_path, seq_len=0) == f"{side}: seq_len must be an integer >= 1, got 0"


def test_refuses_wrong_sample_rate(tmp_path):
    assert refusal(tmp_path, sample_rate_hz=50) == (
        f"{tmp_path / 'm.json'}: sample_rate_hz must be 10, got 50"
    )


def test_refuses_wrong_window(tmp_path):
    assert refusal(tmp_path, window_s=2) == f"{tmp_path / 'm.json'}: window_s must be 1, got 2"


def test_refuses_wrong_wheel_order(tmp_path):
    assert refusal(tmp_path, wheel_order=["rl", "rr", "fl", "fr"]) == (
        f'{tmp_path / "m.json"}: wheel_order must be ["fl", "fr", "rl", "rr"], '
        f'got ["rl", "rr", "fl", "fr"]'
    )


def test_refuses_min_of_wrong_length(tmp_path):
    assert refusal(tmp_path, min=[0.0] * 39) == (
        f"{tmp_path / 'm.json'}: min must be a list of 40 numbers, got a list of 39"
    )


def test_refuses_missing_key(tmp_path):
    side = sidecar_dict()
    del side["radius_m"]
    path, _ = write_pair(tmp_path, side=side)
    with pytest.raises(ModelError) as info:
        load_model(path, wheel_radius_m=0.30)
    assert str(info.value) == f"{tmp_path / 'm.json'}: missing key 'radius_m'"


def test_refuses_graph_whose_seq_len_differs_from_the_sidecar(tmp_path):
    path, _ = write_pair(tmp_path, seq_len=2, side=sidecar_dict(seq_len=3))
    with pytest.raises(ModelError) as info:
        load_model(path, wheel_radius_m=0.30)
    assert str(info.value) == (
        f"{path}: input 'wheels' must have shape [batch, 3, 40] "
        "(seq_len and features from the sidecar), got ['batch', 2, 40]"
    )


def test_refuses_external_data(tmp_path):
    path, _ = write_pair(tmp_path)
    model = onnx.load(str(path))
    onnx.save(model, str(path), save_as_external_data=True, location="m.data", size_threshold=0)
    assert (tmp_path / "m.data").exists()
    with pytest.raises(ModelError) as info:
        load_model(path, wheel_radius_m=0.30)
    assert str(info.value) == (
        f"{path}: tensor 'W' is stored as external data; the model must be one self-contained file"
    )


def test_refuses_a_file_that_is_not_onnx(tmp_path):
    path, _ = write_pair(tmp_path)
    path.write_bytes(b"not an onnx model at all")
    with pytest.raises(ModelError, match=r"m\.onnx: onnxruntime cannot load the model: "):
        load_model(path, wheel_radius_m=0.30)


def test_warns_when_trained_on_another_car(tmp_path, caplog):
    path, _ = write_pair(tmp_path, side=sidecar_dict(radius_m=0.33))
    with caplog.at_level(logging.WARNING, logger="whonetd.core.model"):
        load_model(path, wheel_radius_m=0.30)
    assert [r.getMessage() for r in caplog.records] == [
        f"{path}: model was trained on another car: its radius_m 0.3300 m is 10.0 % from "
        "wheel_radius_m 0.3000 m"
    ]


def test_no_warning_within_five_percent(tmp_path, caplog):
    path, _ = write_pair(tmp_path, side=sidecar_dict(radius_m=0.31))
    with caplog.at_level(logging.WARNING, logger="whonetd.core.model"):
        load_model(path, wheel_radius_m=0.30)
    assert caplog.records == []


def test_sidecar_round_trips():
    side = Sidecar.from_dict(sidecar_dict(), "test")
    again = Sidecar.from_dict(json.loads(json.dumps(side.to_dict())), "test")
    assert again.to_dict() == side.to_dict()
    assert side.seq_len == 2 and side.feature_max.dtype == np.float32
    assert side.min_speed_mps == 0.0 and side.to_dict()["min_speed_mps"] == 0.0
    faster = Sidecar.from_dict({**sidecar_dict(), "min_speed_mps": 2}, "test")
    assert Sidecar.from_dict(faster.to_dict(), "test").min_speed_mps == 2.0
    assert "min_speed_mps" not in faster.extra


SHIPPED = Path(__file__).resolve().parents[1] / "whonetd" / "data" / "models" / "whonet.onnx"


@pytest.mark.skipif(not SHIPPED.exists(), reason="shipped model not built yet")
def test_shipped_model_loads_and_corrects():
    corr = load_model(SHIPPED, wheel_radius_m=0.30)
    side = json.loads(SHIPPED.with_suffix(".json").read_text())
    width = FEATURES + len(side["features"])
    skip = "linear" in side["trained_on"]  # the linear part, fitted before the network
    assert side["parameters"] == parameter_count(
        side["architecture"], side["hidden_units"], side["seq_len"], width, skip=skip
    )
    assert SHIPPED.stat().st_size < 200_000
    steps = np.full((corr.seq_len, FEATURES), 30.0, np.float32)
    assert np.isfinite(corr.correct(steps))


@pytest.mark.parametrize(
    ("holdout", "level", "text"),
    [
        (
            {
                "drives": 3,
                "windows": 9,
                "reference": "truth",
                "outage_s": 120.0,
                "mean_end_error_2d_m": {"model": 4.1, "filter": 5.2},
                "mean_along_track_m": {"model": 2.0, "filter": 3.5},
                "model_worse": False,
            },
            logging.INFO,
            "m.onnx: held out 3 drives, 9 outages of 120 s (truth reference): mean end error "
            "4.10 m with the model vs 5.20 m with the filter alone (along-track 2.00 vs 3.50 m)",
        ),
        (None, logging.WARNING, "m.onnx: no held-out end-to-end result in its sidecar"),
    ],
)
def test_the_daemon_logs_the_held_out_result_at_start(tmp_path, caplog, holdout, level, text):
    from helpers import REFERENCE_CONFIG, write_config

    from whonetd.config import load_config
    from whonetd.run.app import build_corrector

    side = sidecar_dict()
    side["metrics"] = {"holdout": holdout} if holdout else {}
    path, _ = write_pair(tmp_path, side=side)
    text_config = REFERENCE_CONFIG.replace('path = "none"', f'path = "{path}"')
    config = load_config(write_config(tmp_path / "c.toml", text_config))
    with caplog.at_level(logging.INFO, logger="whonetd.run.app"):
        build_corrector(config)
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [(level, f"model {text}")]


def features_pair(tmp_path: Path, arch: str, names: list[str]) -> tuple[Path, dict, dict]:
    """A model pair on the 40 samples plus ``names``: path, sidecar dict, weights."""
    width = FEATURES + len(names)
    weights = random_weights(arch, HIDDEN, 2, width=width)
    side = sidecar_dict(2, arch)
    side["features"] = names
    side["min"] = [0.0] * FEATURES + [-2.0] * len(names)
    side["max"] = [40.0] * FEATURES + [2.0] * len(names)
    side["parameters"] = parameter_count(arch, HIDDEN, 2, width)
    path = tmp_path / "f.onnx"
    path.write_bytes(onnx_model_bytes(weights, arch, 2))
    path.with_suffix(".json").write_text(json.dumps(side))
    return path, side, weights


@pytest.mark.parametrize("arch", ["rnn", "idnn"])
def test_a_model_with_named_features_computes_them_from_the_wheel_samples(tmp_path, arch):
    from whonetd.core.features import extend

    names = ["axle_diff_rad_s", "accel_rad_s2", "side_diff_rad_s"]
    path, side, weights = features_pair(tmp_path, arch, names)
    corr = load_model(path, wheel_radius_m=0.30)
    assert corr.sidecar.width == FEATURES + 3 and corr.sidecar.to_dict()["features"] == names
    x = raw_windows(32, 2)
    got = corr.correct_batch(x)
    net = NUMPY_NETS[arch](weights)
    lo, hi = np.array(side["min"]), np.array(side["max"])
    want = net.forward((extend(x, names) - lo) / (hi - lo))
    np.testing.assert_allclose(got, want, atol=1e-5)
    twin = NumpyCorrector(net, Sidecar.from_dict(side, "test"))
    np.testing.assert_allclose(twin.correct_batch(x), got, atol=1e-5)
    assert corr.correct(x[3]) == pytest.approx(float(got[3]), abs=1e-5)
    # the features matter: a window that differs only in its axle difference corrects otherwise
    y = x.copy()
    y[:, :, 20:] += 0.5  # rear wheels 0.5 rad/s faster
    assert np.abs(corr.correct_batch(y) - got).max() > 1e-4


def test_refuses_features_whose_range_or_graph_does_not_match(tmp_path):
    path, side, _ = features_pair(tmp_path, "rnn", ["axle_diff_rad_s"])
    side["min"] = [0.0] * FEATURES
    path.with_suffix(".json").write_text(json.dumps(side))
    with pytest.raises(ModelError, match="min must be a list of 41 numbers, got a list of 40"):
        load_model(path, wheel_radius_m=0.30)
    side["min"] = [0.0] * (FEATURES + 1)
    side["features"] = ["axle_diff_rad_s", "axle_diff_rad_s"]
    path.with_suffix(".json").write_text(json.dumps(side))
    with pytest.raises(ModelError, match="features name one twice"):
        load_model(path, wheel_radius_m=0.30)
    side["features"] = []  # the graph takes 41 inputs, the sidecar says 40
    side["min"], side["max"] = side["min"][:FEATURES], side["max"][:FEATURES]
    path.with_suffix(".json").write_text(json.dumps(side))
    with pytest.raises(
        ModelError, match=r"must have shape \[batch, 2, 40\].*got \['batch', 2, 41\]"
    ):
        load_model(path, wheel_radius_m=0.30)


def test_refuses_a_feature_name_the_pipeline_does_not_compute(tmp_path):
    side = sidecar_dict()
    side["features"] = ["yaw_rate_rad_s"]
    path, _ = write_pair(tmp_path, side=side)
    with pytest.raises(ModelError, match=r"m\.json: feature 'yaw_rate_rad_s' is not one this "):
        load_model(path, wheel_radius_m=0.30)
    side["features"] = []
    path, _ = write_pair(tmp_path, side=side)
    assert load_model(path, wheel_radius_m=0.30).sidecar.to_dict()["features"] == []


@pytest.mark.parametrize(
    "names",
    [
        (),
        ("speed_sq",),
        ("turn_abs_x_speed", "accel_rad_s2"),
        ("zero_share",),
        ("dropout_starts", "speed_sq"),  # a drop-out term first: the general path
        ("wheel_jerk_x_braking", "zero_share"),  # jerk without products, then a drop-out term
        ("speed_sq", "wheel_jerk_rad_s"),
    ],
)
def test_step_inputs_equal_the_normalised_inputs_of_every_window(names):
    from whonetd.core.features import NAMES
    from whonetd.core.model import Normaliser, StepInputs

    rng = np.random.default_rng(7)
    for chosen in (names, NAMES):
        width = FEATURES + len(chosen)
        side = Sidecar.from_dict(
            {
                **sidecar_dict(seq_len=3),
                "features": list(chosen),
                "min": list(rng.uniform(-50, 0, width)),
                "max": list(rng.uniform(1, 1e4, width)),
                "parameters": parameter_count("rnn", HIDDEN, 3, width),
            },
            "test",
        )
        step, norm = StepInputs(side), Normaliser(side.feature_min, side.feature_max)
        out = np.full((3, width), np.nan, np.float32)
        windows = [
            rng.normal(0.0, 60.0, (3, FEATURES)),  # either sign: reversing, braking, turns
            np.zeros((3, FEATURES)),
            np.full((3, FEATURES), 110.0),  # the top of the speed range, squared
            np.where(rng.random((3, FEATURES)) < 0.3, 0.0, 2.5),  # near walking pace
        ]
        for window in windows:
            x = window.astype(np.float32)
            expected = norm(side.inputs(x))
            np.testing.assert_allclose(step(x, out), expected, rtol=1e-5, atol=1e-5)
