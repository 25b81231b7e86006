"""tools/residual_budget.py: its arithmetic, and one drive's runs end to end.

The budget itself (18 long drives, six runs each) is a study, not a test; this checks that
its sequences, windows and fits mean what its table says.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest
from helpers import tool


@pytest.fixture(scope="module")
def budget() -> ModuleType:
    """tools/residual_budget.py as a module."""
    return tool("residual_budget")


def test_crse_sums_whole_runs_of_consecutive_seconds(budget: ModuleType) -> None:
    """A gap restarts the count; a run shorter than a sequence is dropped."""
    n = budget.SEQUENCE_S
    key = np.concatenate([np.arange(n + 10), np.arange(n + 50, 3 * n + 50)]) * 10
    residual = np.where(np.arange(len(key)) % 2 == 0, 0.01, -0.02)
    seq = budget.crse(key, residual)
    assert len(seq) == 3  # one before the gap (its 10 spare seconds dropped), two after
    assert seq == pytest.approx([n / 2 * 0.03] * 3)


def test_windows_need_every_second_of_the_window(budget: ModuleType) -> None:
    w = budget.WINDOW_S
    key = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11]) * 10
    features = np.arange(len(key) * 40, dtype=np.float64).reshape(len(key), 40) / 1000
    x, ok, slowest = budget.windows(key, features, 0.3)
    assert ok.tolist() == [False] * (w - 1) + [True, True] + [False] * (w - 1) + [True]
    assert len(x) == 3 and x.shape[1] > 40 * w
    # each wheel's 10 w samples, newest second first, less the wheel's mean in the window
    fl = np.concatenate([features[w - 1 - lag, :10] for lag in range(w)]) * 0.3
    np.testing.assert_allclose(x[0, : 10 * w], fl - fl.mean(), atol=1e-12)
    assert slowest[0] == pytest.approx(0.3 * features[0].min())


def test_linear_fit_is_made_on_the_other_drives(budget: ModuleType) -> None:
    """A part that is a linear function of the regressors is removed, out of sample (up to
    the ridge's shrinkage); noise that is not stays; slow windows are left as they were."""
    rng = np.random.default_rng(0)
    coef = rng.normal(size=4)
    drives = []
    for _ in range(3):
        x = rng.normal(size=(200, 4))
        noise = rng.normal(scale=0.1, size=200)
        ok = np.ones(200, dtype=bool)
        slowest = np.where(np.arange(200) < 20, 1.0, 5.0)
        parts = {"lin": x @ coef, "noisy": x @ coef + noise}
        drives.append({"x": x, "ok": ok, "slowest": slowest, "parts": parts})
    for d, left in zip(drives, budget.linear_fit(drives, "lin"), strict=True):
        assert np.max(np.abs(left)) < 0.01 * np.max(np.abs(d["parts"]["lin"]))
    for d, left in zip(drives, budget.linear_fit(drives, "lin", 2.0), strict=True):
        np.testing.assert_array_equal(left[:20], d["parts"]["lin"][:20])
        assert np.max(np.abs(left[20:])) < 0.01 * np.max(np.abs(d["parts"]["lin"]))
    for d, left in zip(drives, budget.linear_fit(drives, "noisy"), strict=True):
        assert 0.07 < float(np.std(left)) < 0.13
        assert float(np.std(left)) < 0.2 * float(np.std(d["parts"]["noisy"]))
    for d, left in zip(drives, budget.linear_fit(drives, "lin", label="noisy"), strict=True):
        assert np.max(np.abs(left)) < 0.05 * np.max(np.abs(d["parts"]["lin"]))  # noise averaged


def test_one_drive_without_texture_and_sensors_has_a_smaller_residual(budget: ModuleType) -> None:
    """Through the trainer's own path: ideal sensors and no texture slip leave less to learn
    (0.012 m against 0.026 m a second on this drive)."""
    runs = {run: budget.residuals("town", 2, 2.0, run) for run in ("all", "texture+sensors")}
    key, res, feats, gnss = budget._align(runs)
    assert len(key) > 90 and feats.shape == (len(key), 40) and gnss.shape == key.shape
    label_error = float(np.mean(np.abs(gnss - res["all"])))
    assert 0.01 < label_error < 0.1  # GNSS labels: a few centimetres a second off the truth
    tyres_alone = float(np.mean(np.abs(res["texture+sensors"])))
    assert tyres_alone < 0.8 * float(np.mean(np.abs(res["all"])))


def test_the_second_stage_fits_the_dropout_terms_through_zero(budget: ModuleType) -> None:
    """What the first fit left, where it is a multiple of the drop-out terms, is removed out
    of sample; a window whose terms are 0 keeps its residual."""
    rng = np.random.default_rng(1)
    drives = []
    for _ in range(3):
        terms = np.where(rng.random((300, 2)) < 0.2, rng.random((300, 2)), 0.0)
        x = np.hstack([rng.normal(size=(300, 5)), terms])
        noise = rng.normal(scale=0.002, size=300)
        left = terms @ np.array([0.15, 0.2]) + noise
        drives.append({"x": x, "ok": np.ones(300, dtype=bool), "left": left, "noise": noise})
    lefts = [d["left"] for d in drives]
    for d, rest in zip(drives, budget.second_stage(drives, lefts, lefts), strict=True):
        quiet = ~d["x"][:, -2:].any(axis=1)
        np.testing.assert_array_equal(rest[quiet], d["left"][quiet])
        assert np.max(np.abs(rest[~quiet] - d["noise"][~quiet])) < 0.005
