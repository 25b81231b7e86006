"""Named model inputs after the paper's 40 wheel samples, computed from those samples.

Min-max normalised over the whole speed range (0-110 rad/s), the small differences that
carry slip are lost in the 40 raw samples: a driven axle reading 0.5 % fast is 0.004 of the
normalised range. These features hand the network those differences on their own scale
(contract section 6: named in the sidecar's ``features``, in order, after the 40 samples).
Each is a function of one step's 40 samples (rad/s, wheel-major fl, fr, rl, rr x 10 bins),
so the daemon, the trainer and the evaluator compute them from the very same window.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Final

import numpy as np

from whonetd.core.layout import BIN_S, BINS_PER_SECOND, FEATURES, WHEEL_ORDER

_EDGE_BINS: Final = 2  # bins averaged at each end of the second for the acceleration
_ACCEL_SPAN_S: Final = (BINS_PER_SECOND - _EDGE_BINS) * BIN_S  # centre to centre of the ends


def _linear_map() -> np.ndarray:
    """``[40, 4]``: the 40 samples (wheel-major fl, fr, rl, rr x 10 bins) to speed (the four
    wheels' mean), acceleration (the mean's change from the first two bins to the last two),
    axle difference (front minus rear) and side difference (right minus left), all rad/s or
    rad/s^2. All four are linear in the samples, so one product gives them."""
    wheels, bins = len(WHEEL_ORDER), BINS_PER_SECOND
    m = np.zeros((wheels, bins, 4))
    m[:, :, 0] = 1.0 / (wheels * bins)
    m[:, -_EDGE_BINS:, 1] = 1.0 / (wheels * _EDGE_BINS * _ACCEL_SPAN_S)
    m[:, :_EDGE_BINS, 1] = -1.0 / (wheels * _EDGE_BINS * _ACCEL_SPAN_S)
    m[:, :, 2] = np.array([1.0, 1.0, -1.0, -1.0])[:, None] / (2 * bins)
    m[:, :, 3] = np.array([-1.0, 1.0, -1.0, 1.0])[:, None] / (2 * bins)
    return m.reshape(FEATURES, 4)


_LINEAR: Final = _linear_map()


def _second_difference_map() -> np.ndarray:
    """``[40, 32]``: the samples to every wheel's second differences over its 8 interior bins."""
    wheels, bins = len(WHEEL_ORDER), BINS_PER_SECOND
    m = np.zeros((wheels, bins, wheels, bins - 2))
    for w in range(wheels):
        for k in range(bins - 2):
            m[w, k : k + 3, w, k] = (1.0, -2.0, 1.0)
    return m.reshape(FEATURES, -1)


_SECOND_DIFFERENCE: Final = _second_difference_map()
_SECOND_COLUMNS: Final = _SECOND_DIFFERENCE.shape[1]
# The base terms every feature is a product of two of: 1, speed, acceleration, axle and side
# differences, braking (the deceleration alone, 0 or negative), |acceleration|, |side|, and
# the wheel jerk (the mean |second difference| of every wheel's bins).
_ONE, _SPEED, _ACCEL, _AXLE, _SIDE, _BRAKING, _ACCEL_ABS, _SIDE_ABS, _JERK = range(9)

#: Every name a sidecar's ``features`` may hold, as the two base terms whose product it is.
#: The first three are differences the raw samples hide; the rest are the nonlinear terms of
#: the tyres' slip and radius (docs/whonet.md, "The linear part"): the radius grows with speed
#: squared; slip with the traction or braking force, one-sided and more than linearly under
#: braking, and as a share of the speed; a turn either way lengthens the outer wheels' path.
_PRODUCTS: Final[dict[str, tuple[int, int]]] = {
    "accel_rad_s2": (_ACCEL, _ONE),
    "axle_diff_rad_s": (_AXLE, _ONE),
    "side_diff_rad_s": (_SIDE, _ONE),
    "speed_rad_s": (_SPEED, _ONE),
    "speed_sq": (_SPEED, _SPEED),
    "braking_rad_s2": (_BRAKING, _ONE),
    "braking_sq": (_BRAKING, _BRAKING),
    "braking_x_speed": (_BRAKING, _SPEED),
    "accel_abs_x_speed": (_ACCEL_ABS, _SPEED),
    "turn_abs_rad_s": (_SIDE_ABS, _ONE),
    "turn_abs_x_speed": (_SIDE_ABS, _SPEED),
    "wheel_jerk_rad_s": (_JERK, _ONE),
    "wheel_jerk_x_speed": (_JERK, _SPEED),
    "wheel_jerk_x_braking": (_JERK, _BRAKING),
}
#: The tone-ring sensors' drop-out near walking pace (docs/whonet.md, "The sensors' drop-out"):
#: a wheel slower than about 0.5-1 m/s reads 0, so the odometry misses the metres of every
#: start from rest and of the seconds a wheel spends reading 0 while it turns. Counted on
#: the step's own bins: the starts (a 0 bin followed by a moving one), per wheel, and the
#: share of zero samples in a second that is only partly zero.
DROPOUT: Final[tuple[str, ...]] = ("dropout_starts", "zero_share")
#: Wheel speeds cycling within the second, as under ABS and traction control, whose slip is
#: a different function of the deceleration than the tyre curve's (docs/whonet.md, "ABS and
#: traction control"): the mean over the four wheels and the second's interior bins of
#: |second difference| of each wheel's bins (rad/s), and its products with the speed and
#: with the braking.
JERK: Final[tuple[str, ...]] = ("wheel_jerk_rad_s", "wheel_jerk_x_speed", "wheel_jerk_x_braking")
#: The tyre terms; they and the wheel-jerk terms are products of two base terms.
PRODUCTS: Final[tuple[str, ...]] = tuple(n for n in _PRODUCTS if n not in JERK)
NAMES: Final[tuple[str, ...]] = (*PRODUCTS, *JERK, *DROPOUT)
#: The differences alone (the ``--features`` the variants table calls "the named features").
DIFFERENCES: Final[tuple[str, ...]] = NAMES[:3]


def _base(x: np.ndarray) -> np.ndarray:
    """``[..., 40]`` samples -> ``[..., 9]`` base terms (float64), in a handful of operations:
    the daemon computes them for every step of every window it corrects."""
    x = np.asarray(x, dtype=np.float64)
    lin = x @ _LINEAR
    one = np.ones((*lin.shape[:-1], 1))
    braking = np.minimum(lin[..., 1:2], 0.0)
    jerk = np.abs(x @ _SECOND_DIFFERENCE).mean(axis=-1, keepdims=True)
    return np.concatenate([one, lin, braking, np.abs(lin[..., 1::2]), jerk], axis=-1)


def _named(x: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``[..., 40]`` samples -> ``[..., len(names)]`` named features (float64)."""
    products = [i for i, n in enumerate(names) if n in _PRODUCTS]
    out = np.empty((*np.shape(x)[:-1], len(names)))
    if products:
        left, right = _pairs(tuple(names[i] for i in products))
        base = _base(x)
        out[..., products] = base[..., left] * base[..., right]
    dropout = [i for i, n in enumerate(names) if n in DROPOUT]
    if dropout:
        out[..., dropout] = dropout_terms(x, tuple(names[i] for i in dropout))
    return out


def _step_map() -> np.ndarray:
    """``[40, 37]``: a second's zero flags to each wheel's 9 bin-to-bin falls (1 where a zero
    bin is followed by a moving one) before clipping, then to the count of zeros."""
    wheels, bins = len(WHEEL_ORDER), BINS_PER_SECOND
    m = np.zeros((wheels, bins, wheels * (bins - 1) + 1))
    for w in range(wheels):
        for k in range(bins - 1):
            m[w, k, w * (bins - 1) + k] = 1.0
            m[w, k + 1, w * (bins - 1) + k] = -1.0
    m[:, :, -1] = 1.0
    return m.reshape(FEATURES, -1)


_STEP_MAP: Final = _step_map()


def dropout_terms(x: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``[..., 40]`` samples -> ``[..., len(names)]`` of :data:`DROPOUT`'s terms (float64);
    all 0 on a second with no zero sample, the seconds a model mostly corrects. One matrix
    product of the zero flags gives both (the daemon computes them on windows with zeros)."""
    flags = (np.asarray(x) == 0).astype(np.float64)
    falls = flags @ _STEP_MAP
    zeros = falls[..., -1]
    out = np.empty((*zeros.shape, len(names)))
    for i, name in enumerate(names):
        if name == "dropout_starts":  # a zero bin, then a moving one
            out[..., i] = np.maximum(falls[..., :-1], 0.0).sum(axis=-1) / len(WHEEL_ORDER)
        else:  # zero_share
            out[..., i] = np.where(zeros == FEATURES, 0.0, zeros / FEATURES)
    return out


@functools.cache
def _pairs(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The base-term indices of each name's two factors."""
    pairs = np.array([_PRODUCTS[n] for n in names], dtype=np.intp).reshape(-1, 2)
    return pairs[:, 0], pairs[:, 1]


def feature(name: str, x: np.ndarray) -> np.ndarray:
    """One named feature of ``[..., 40]`` samples: ``[...]`` (float64)."""
    return _named(x, (name,))[..., 0]


def unknown(names: Sequence[str]) -> list[str]:
    """The names in ``names`` that this module does not compute."""
    return [n for n in names if n not in NAMES]


def extend(x: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``[..., 40]`` raw samples -> ``[..., 40 + len(names)]`` float32, the names appended."""
    if x.shape[-1] != FEATURES:
        raise ValueError(f"expected {FEATURES} wheel samples on the last axis, got {x.shape}")
    if not names:
        return np.asarray(x, dtype=np.float32)
    out = np.empty((*x.shape[:-1], FEATURES + len(names)), dtype=np.float32)
    out[..., :FEATURES] = x
    out[..., FEATURES:] = _named(x, names)
    return out


#: Width of the augmented step ``[40 samples, 1, |accel|, |side|, |second differences|]``:
#: every named product is a product of two linear functions of it (braking = (accel -
#: |accel|) / 2, the wheel jerk the mean of the last 32).
AUGMENTED: Final = FEATURES + 3 + _SECOND_COLUMNS


def abs_map() -> np.ndarray:
    """``[40, AUGMENTED - 41]``: the samples to the acceleration, the side difference and the
    wheels' second differences, whose absolute values complete the augmented step."""
    return np.concatenate([_LINEAR[:, [_ACCEL - 1, _SIDE - 1]], _SECOND_DIFFERENCE], axis=1)


def factor_maps(names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``[AUGMENTED, len(names)]`` each: the augmented step to each name's two factors, so
    that the features are ``(z @ left) * (z @ right)`` (one product for the daemon's step);
    product names only (not :data:`DROPOUT`'s)."""
    rows = np.zeros((_JERK + 1, AUGMENTED))
    rows[_ONE, FEATURES] = 1.0
    rows[_SPEED : _SIDE + 1, :FEATURES] = _LINEAR.T
    rows[_BRAKING, :FEATURES] = 0.5 * _LINEAR[:, _ACCEL - 1]
    rows[_BRAKING, FEATURES + 1] = -0.5
    rows[_ACCEL_ABS, FEATURES + 1] = 1.0
    rows[_SIDE_ABS, FEATURES + 2] = 1.0
    rows[_JERK, FEATURES + 3 :] = 1.0 / _SECOND_COLUMNS
    left, right = _pairs(tuple(names))
    return rows[left].T.copy(), rows[right].T.copy()
