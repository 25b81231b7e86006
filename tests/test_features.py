"""The named model inputs after the 40 wheel samples (whonetd.core.features)."""

from __future__ import annotations

import numpy as np
import pytest

from whonetd.core.features import NAMES, extend, unknown
from whonetd.core.layout import FEATURES


def second(fl, fr, rl, rr) -> np.ndarray:
    """One step of 40 samples from four wheels' 10 bins each (rad/s)."""
    bins = [np.broadcast_to(np.asarray(w, dtype=np.float64), (10,)) for w in (fl, fr, rl, rr)]
    return np.concatenate(bins).astype(np.float32)


def named(x: np.ndarray) -> dict[str, float]:
    """The features of one step by name."""
    return dict(zip(NAMES, extend(x, NAMES)[FEATURES:].tolist(), strict=True))


def test_a_driven_rear_axle_reading_fast_is_a_negative_axle_difference():
    f = named(second(50.0, 50.0, 50.3, 50.3))
    assert f["axle_diff_rad_s"] == pytest.approx(-0.3, abs=1e-5)
    assert f["side_diff_rad_s"] == pytest.approx(0.0, abs=1e-5)
    assert f["accel_rad_s2"] == pytest.approx(0.0, abs=1e-5)


def test_a_left_turn_makes_the_right_wheels_faster():
    f = named(second(40.0, 42.0, 39.8, 41.6))
    assert f["side_diff_rad_s"] == pytest.approx((42.0 + 41.6 - 40.0 - 39.8) / 2, abs=1e-5)
    assert f["axle_diff_rad_s"] == pytest.approx((40.0 + 42.0 - 39.8 - 41.6) / 2, abs=1e-5)


def test_acceleration_is_the_change_across_the_second():
    ramp = 30.0 + 5.0 * np.arange(10) * 0.1  # 5 rad/s^2 on every wheel
    f = named(second(ramp, ramp, ramp, ramp))
    assert f["accel_rad_s2"] == pytest.approx(5.0, rel=1e-5)


def test_extend_keeps_the_samples_and_batch_axes():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 100, (3, 5, FEATURES)).astype(np.float32)
    out = extend(x, ("side_diff_rad_s", "accel_rad_s2"))
    assert out.shape == (3, 5, FEATURES + 2) and out.dtype == np.float32
    np.testing.assert_array_equal(out[..., :FEATURES], x)
    one = named(x[1, 2])
    np.testing.assert_allclose(
        out[1, 2, FEATURES:], [one["side_diff_rad_s"], one["accel_rad_s2"]], rtol=1e-5
    )
    np.testing.assert_array_equal(extend(x, ()), x)


def test_unknown_names_are_reported_and_a_wrong_width_is_an_error():
    assert unknown(["axle_diff_rad_s", "yaw_rate_rad_s"]) == ["yaw_rate_rad_s"]
    with pytest.raises(ValueError, match="expected 40 wheel samples"):
        extend(np.zeros((2, 41), np.float32), NAMES)


def test_braking_terms_are_zero_under_traction_and_grow_with_deceleration():
    speed_up = 30.0 + 2.0 * np.arange(10) * 0.1
    f = named(second(speed_up, speed_up, speed_up, speed_up))
    assert f["braking_rad_s2"] == f["braking_sq"] == f["braking_x_speed"] == 0.0
    assert f["accel_abs_x_speed"] == pytest.approx(2.0 * f["speed_rad_s"], rel=1e-5)
    slow_down = 30.0 - 4.0 * np.arange(10) * 0.1
    f = named(second(slow_down, slow_down, slow_down, slow_down))
    assert f["braking_rad_s2"] == pytest.approx(-4.0, rel=1e-5)
    assert f["braking_sq"] == pytest.approx(16.0, rel=1e-5)
    assert f["speed_rad_s"] == pytest.approx(30.0 - 4.0 * 0.45, rel=1e-5)
    assert f["braking_x_speed"] == pytest.approx(-4.0 * f["speed_rad_s"], rel=1e-5)
    assert f["speed_sq"] == pytest.approx(f["speed_rad_s"] ** 2, rel=1e-5)


def test_the_turn_terms_are_the_same_either_way():
    left, right = named(second(40.0, 42.0, 40.0, 42.0)), named(second(42.0, 40.0, 42.0, 40.0))
    assert left["side_diff_rad_s"] == -right["side_diff_rad_s"] == pytest.approx(2.0)
    for name in ("turn_abs_rad_s", "turn_abs_x_speed"):
        assert left[name] == right[name] > 0.0
    assert left["turn_abs_x_speed"] == pytest.approx(2.0 * 41.0, rel=1e-5)


def test_the_dropout_terms_count_starts_and_the_share_of_zeros_of_a_partly_zero_second():
    from whonetd.core.features import DROPOUT, dropout_terms

    moving = second(5.0, 5.0, 5.0, 5.0)
    start = np.r_[np.zeros(4), np.full(6, 2.4)]  # every wheel reads 0, then moves
    starting = second(start, start, start, start)
    crawl = second(np.r_[2.4, 0.0, 2.4, np.zeros(7)], 2.4, 2.4, 2.4)  # one wheel drops out
    rest = second(0.0, 0.0, 0.0, 0.0)
    terms = dropout_terms(np.stack([moving, starting, crawl, rest]), DROPOUT)
    np.testing.assert_allclose(terms[:, 0], [0.0, 1.0, 0.25, 0.0])  # starts per wheel
    np.testing.assert_allclose(terms[:, 1], [0.0, 0.4, 8 / 40, 0.0])  # a stop is not partly 0
    one = named(starting)  # a single step, not a batch
    assert one["dropout_starts"] == pytest.approx(1.0) and one["zero_share"] == pytest.approx(0.4)


def test_the_wheel_jerk_is_zero_on_smooth_speeds_and_measures_cycling():
    """A steady or steadily braking wheel has no second difference; one cycling as under
    ABS (every other bin 1 rad/s low) has 2 rad/s on each of its 8 interior bins."""
    ramp = 30.0 - 4.0 * np.arange(10) * 0.1
    for smooth in (second(30.0, 31.0, 29.0, 30.5), second(ramp, ramp, ramp, ramp)):
        f = named(smooth)
        assert f["wheel_jerk_rad_s"] == pytest.approx(0.0, abs=1e-4)
        assert f["wheel_jerk_x_speed"] == pytest.approx(0.0, abs=1e-2)
    cycling = ramp - np.where(np.arange(10) % 2 == 1, 1.0, 0.0)
    f = named(second(ramp, ramp, cycling, ramp))  # the one wheel cycles
    assert f["wheel_jerk_rad_s"] == pytest.approx(2.0 / 4, rel=1e-4)
    assert f["wheel_jerk_x_speed"] == pytest.approx(
        f["wheel_jerk_rad_s"] * f["speed_rad_s"], rel=1e-4
    )
    assert f["wheel_jerk_x_braking"] == pytest.approx(
        f["wheel_jerk_rad_s"] * f["braking_rad_s2"], rel=1e-4
    )
    assert f["braking_rad_s2"] < 0.0
    speed_up = named(second(*[30.0 + np.where(np.arange(10) % 2, 1.0, 0.0) + np.arange(10)] * 4))
    assert speed_up["wheel_jerk_rad_s"] > 0.0 and speed_up["wheel_jerk_x_braking"] == 0.0
