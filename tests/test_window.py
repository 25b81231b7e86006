"""The 10 Hz window: bin means on the fix grid, robust to rate, jitter and lost frames."""

from __future__ import annotations

import numpy as np
import pytest

from whonetd.core.layout import BIN_S
from whonetd.core.samples import WheelSpeeds
from whonetd.core.window import Window, correctable, grid_index

T0 = 1765533600.0


def _feed(window: Window, times: np.ndarray, speed: callable) -> list:
    closed = []
    for t in times:
        v = speed(t - T0)
        closed += window.add(WheelSpeeds(t, v, v + 1.0, v + 2.0, v + 3.0))
    return closed + window.close_through_time(times[-1])


def test_grid_index_puts_a_frame_at_a_bin_end_into_that_bin() -> None:
    assert grid_index(T0, T0, BIN_S) == 0
    assert grid_index(T0 + 0.1, T0, BIN_S) == 1
    assert grid_index(T0 + 0.1000001, T0, BIN_S) == 1, "within float resolution of the point"
    assert grid_index(T0 + 0.10002, T0, BIN_S) == 2
    assert grid_index(T0 + 0.05, T0, BIN_S) == 1


@pytest.mark.parametrize("rate_hz", [50, 100])
def test_bins_are_the_mean_of_their_frames_wheel_major(rate_hz: int) -> None:
    window = Window(T0, seq_len=2)
    times = T0 + np.arange(0, 3.0 + 1e-9, 1.0 / rate_hz)
    closed = _feed(window, times, lambda t: 10.0 * t)
    assert [c.index for c in closed] == [1, 2, 3]
    first = closed[0].features
    assert first.shape == (40,) and first.dtype == np.float32
    # Bin k of second 1 holds frames in (k/10, (k+1)/10]: mean of 10 t over them.
    for k in range(10):
        rel = times - T0
        ts = rel[(rel > k * 0.1 + 1e-5) & (rel <= (k + 1) * 0.1 + 1e-5)]
        assert first[k] == pytest.approx(10.0 * ts.mean(), abs=1e-4)
        assert first[30 + k] == pytest.approx(10.0 * ts.mean() + 3.0, abs=1e-4)
    assert closed[0].steps is None and closed[1].steps.shape == (2, 40)
    assert np.array_equal(closed[2].steps[0], closed[1].features)


def test_rate_and_jitter_do_not_change_the_bins_of_a_steady_speed() -> None:
    rng = np.random.default_rng(3)
    a = _feed(Window(T0), T0 + np.arange(0, 2.0, 0.02) + 0.0, lambda t: 25.0)
    jittered = T0 + np.sort(np.arange(0.0001, 2.0, 0.01) + rng.uniform(-0.003, 0.003, 200))
    b = _feed(Window(T0), jittered, lambda t: 25.0)
    assert np.allclose(a[0].features, b[0].features)
    assert a[0].rear_rad == pytest.approx(0.5 * (27.0 + 28.0) * 1.0, rel=1e-6)


def test_lost_frames_repeat_the_last_bin_and_too_many_invalidate_the_second() -> None:
    times = T0 + np.arange(0, 3.0 + 1e-9, 0.02) + 0.005
    rel = times - T0
    few = times[~((rel > 1.2) & (rel <= 1.4))]  # 2 empty bins in second 2
    many = times[~((rel > 1.2) & (rel <= 1.8))]  # 6 empty bins
    closed_few = _feed(Window(T0), few, lambda t: 10.0 * t)
    closed_many = _feed(Window(T0), many, lambda t: 10.0 * t)
    assert closed_few[1].valid and not closed_many[1].valid
    second = closed_few[1].features
    assert second[2] == second[3] == second[1], "empty bins hold the last value"
    assert closed_many[2].valid


def test_correctable_needs_seq_len_valid_seconds_in_a_row() -> None:
    valid = np.array([1, 1, 1, 0, 1, 1, 1, 1], dtype=bool)
    assert correctable(valid, 1).tolist() == valid.tolist()
    assert correctable(valid, 3).tolist() == [0, 0, 1, 0, 0, 0, 1, 1]
    follows = np.ones(8, dtype=bool)
    follows[6] = False  # a gap before second 6: its history is not the seconds before it
    assert correctable(valid, 3, follows).tolist() == [0, 0, 1, 0, 0, 0, 0, 0]
    assert correctable(valid[:2], 3).tolist() == [0, 0]


def test_the_daemons_window_gives_no_steps_after_an_invalid_second() -> None:
    times = T0 + np.arange(0, 6.0 + 1e-9, 0.02) + 0.005
    rel = times - T0
    lossy = times[~((rel > 1.2) & (rel <= 1.8))]  # second 2 invalid
    closed = _feed(Window(T0, seq_len=2), lossy, lambda t: 10.0 * t)
    assert [c.valid for c in closed] == [True, False, True, True, True, True]
    assert [c.steps is not None for c in closed] == [False, False, False, True, True, True]
    flags = correctable(np.array([c.valid for c in closed]), 2)
    assert flags.tolist() == [c.steps is not None for c in closed], "the evaluator's rule"
