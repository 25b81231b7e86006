"""The linear part of the learned correction (whonetd.learn.linear) and the network's skip."""

from __future__ import annotations

import numpy as np
import pytest

from whonetd.core.layout import FEATURES
from whonetd.core.model import NUMPY_NETS, parameter_count
from whonetd.learn.linear import fit_linear

NAMED = 3


def windows(n: int, seed: int = 0) -> np.ndarray:
    """``n`` normalised windows of 2 steps with 3 named features after the 40 samples."""
    return np.random.default_rng(seed).random((n, 2, FEATURES + NAMED)).astype(np.float32)


def test_the_fit_recovers_a_linear_label_through_noise_ten_times_its_size():
    x = windows(100_000)
    true_w, true_b = np.array([0.02, -0.01, 0.005]), 0.003
    clean = x[:, -1, FEATURES:] @ true_w + true_b
    noisy = clean + np.random.default_rng(1).normal(0.0, 0.1, len(x))
    fit = fit_linear(x, noisy)
    assert fit.weight.shape == (FEATURES + NAMED,) and not fit.weight[:FEATURES].any()
    np.testing.assert_allclose(fit.weight[FEATURES:], true_w, atol=4e-3)  # 3.5 standard errors
    assert fit.bias == pytest.approx(true_b, abs=4e-3)
    assert fit.mae_after_m < fit.mae_before_m
    earlier_step = x[:, 0, FEATURES:] @ true_w  # the fit reads the last step only
    assert np.corrcoef(x[:, -1] @ fit.weight, earlier_step)[0, 1] < 0.05


def test_with_groups_the_fit_is_of_summed_labels_on_summed_features():
    x = windows(3_000, seed=2)
    y = x[:, -1, FEATURES:] @ np.array([0.04, 0.0, -0.02]) + 0.01
    groups = np.arange(3_000).reshape(-1, 5)
    fit = fit_linear(x, y, groups, ridge=0.0)
    np.testing.assert_allclose(fit.weight[FEATURES:], [0.04, 0.0, -0.02], atol=1e-6)
    assert fit.bias == pytest.approx(0.01, abs=1e-6)  # per window, not per group of five
    assert fit.mae_after_m == pytest.approx(0.0, abs=1e-6)


def test_a_constant_feature_gets_no_weight_and_no_named_features_is_an_error():
    x = windows(500, seed=3)
    x[:, :, FEATURES + 1] = 0.5
    fit = fit_linear(x, x[:, -1, FEATURES] * 0.1)
    assert fit.weight[FEATURES + 1] == 0.0 and np.isfinite(fit.weight).all()
    with pytest.raises(ValueError, match="needs named features"):
        fit_linear(x[:, :, :FEATURES], np.zeros(500))


@pytest.mark.parametrize("arch", ["rnn", "gru", "idnn"])
def test_the_skip_is_the_same_in_torch_onnx_and_numpy(arch):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import onnxruntime as ort

    from whonetd.core.model import INPUT_NAME
    from whonetd.learn.export import onnx_model_bytes
    from whonetd.learn.nets import WhoNet

    torch.manual_seed(0)
    net = WhoNet(arch, 8, seq_len=3, inputs=FEATURES + NAMED, skip=True).eval()
    torch.nn.init.normal_(net.skip.weight)
    assert net.parameter_count() == parameter_count(arch, 8, 3, FEATURES + NAMED, skip=True)
    x = np.random.default_rng(4).random((6, 3, FEATURES + NAMED)).astype(np.float32)
    with torch.no_grad():
        expected = net(torch.from_numpy(x)).numpy()[:, 0]
        without = expected - x[:, -1] @ net.skip.weight.numpy()[0]
    assert np.abs(expected - without).max() > 0.1  # the skip adds something to compare
    weights = net.numpy_weights()
    session = ort.InferenceSession(onnx_model_bytes(weights, arch, 3))
    assert session.get_outputs()[0].shape == ["batch", 1]
    got = session.run(None, {INPUT_NAME: x})[0][:, 0]
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_allclose(NUMPY_NETS[arch](weights).forward(x), expected, atol=1e-5)


def test_training_starts_from_the_linear_part_and_keeps_it_unless_beaten():
    pytest.importorskip("torch")
    from functools import partial

    from whonetd.learn.loop import train_model

    x = windows(2_000, seed=5)
    y = (x[:, -1, FEATURES:] @ np.array([0.05, -0.03, 0.02]) + 0.01).astype(np.float32)
    fit = fit_linear(x[:1_500], y[:1_500])
    train = partial(
        train_model, x[:1_500], y[:1_500], x[1_500:], y[1_500:], hidden_units=8, linear=fit
    )
    result = train(epochs=0, progress=False)
    assert result.best_epoch == 0
    np.testing.assert_array_equal(result.weights["skip.weight"][0], fit.weight)
    assert not result.weights["head.weight"].any()
    assert result.val_mae_m == pytest.approx(0.0, abs=1e-4)  # the label is linear: all but exact
    trained = train(epochs=3, progress=False)
    np.testing.assert_array_equal(trained.weights["skip.weight"][0], fit.weight)  # frozen
    assert trained.val_mae_m <= result.val_mae_m + 1e-6  # an epoch is kept only if better


def test_the_fit_leaves_out_the_windows_it_is_told_to():
    x = windows(4_000, seed=6)
    y = x[:, -1, FEATURES:] @ np.array([0.03, 0.01, -0.02])
    slow = np.zeros(4_000, dtype=bool)
    slow[::4] = True
    y[slow] += 5.0  # walking-pace seconds: large, and nothing the named features explain
    fit = fit_linear(x, y, fit_on=~slow, ridge=0.0)
    np.testing.assert_allclose(fit.weight[FEATURES:], [0.03, 0.01, -0.02], atol=1e-6)
    groups = np.arange(4_000).reshape(-1, 4)  # every group holds one slow window
    with pytest.raises(ValueError, match="no window to fit"):
        fit_linear(x, y, groups, fit_on=~slow)


def test_the_dropout_terms_are_fitted_on_every_window_to_what_the_first_fit_leaves():
    rng = np.random.default_rng(4)
    x = windows(20_000, seed=4)
    fast = rng.random(len(x)) < 0.7
    origin = np.array([0.1])
    x[fast, -1, FEATURES + 2] = origin[0]  # the drop-out term at raw 0 wherever it is fast
    lost = 0.3 * (x[:, -1, FEATURES + 2] - origin[0])  # metres the sensors miss when slow
    y = 0.02 * x[:, -1, FEATURES] + 0.004 + lost + rng.normal(0.0, 0.01, len(x))
    y[~fast] += rng.standard_t(2, (~fast).sum()) * 0.01  # heavy-tailed near walking pace
    fit = fit_linear(x, y, fit_on=fast, everywhere=[2], origin=origin)
    np.testing.assert_allclose(fit.weight[FEATURES:], [0.02, 0.0, 0.3], atol=3e-3)
    assert fit.bias == pytest.approx(0.004 - 0.3 * origin[0], abs=3e-3)
    plain = fit_linear(x, y, fit_on=fast)  # without: the term is constant where it is fitted
    assert plain.weight[FEATURES + 2] == 0.0
