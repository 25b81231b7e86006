"""Named model inputs after the paper's 40 wheel samples, computed from those samples.

Min-max normalised over the whole speed range (0-110 rad/s), the small differences that
carry slip are lost in the 40 raw samples: a driven axle reading 0.5 % fast is 0.004 of the
normalised range. These features hand the network those differences on their own scale
(contract section 6: named in the sidecar's ``features``, in order, after the 40 samples).
Each is a function of one step's 40 samples (rad/s, wheel-major fl, fr, rl, rr x 10 bins),
so the daemon, the trainer and the evaluator compute them from the very same window.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Final

import numpy as np

from whonetd.core.layout import BIN_S, BINS_PER_SECOND, FEATURES, WHEEL_ORDER

_EDGE_BINS: Final = 2  # bins averaged at each end of the second for the acceleration
_ACCEL_SPAN_S: Final = (BINS_PER_SECOND - _EDGE_BINS) * BIN_S  # centre to centre of the ends


def _wheels(x: np.ndarray) -> np.ndarray:
    """``[..., 40]`` -> ``[..., 4, 10]`` (wheel, bin), float64."""
    return np.asarray(x, dtype=np.float64).reshape(*x.shape[:-1], len(WHEEL_ORDER), -1)


def _accel(x: np.ndarray) -> np.ndarray:
    """Change of the four wheels' mean angular speed across the second (rad/s^2)."""
    w = _wheels(x).mean(axis=-2)
    return (w[..., -_EDGE_BINS:].mean(axis=-1) - w[..., :_EDGE_BINS].mean(axis=-1)) / _ACCEL_SPAN_S


def _axle_diff(x: np.ndarray) -> np.ndarray:
    """Front axle's mean minus the rear axle's over the second (rad/s): slip of the driven
    axle under traction or braking, and the front's longer path in a turn."""
    w = _wheels(x).mean(axis=-1)
    return (w[..., 0] + w[..., 1] - w[..., 2] - w[..., 3]) / 2.0


def _side_diff(x: np.ndarray) -> np.ndarray:
    """Right wheels' mean minus the left's over the second (rad/s): the turn, positive left."""
    w = _wheels(x).mean(axis=-1)
    return (w[..., 1] + w[..., 3] - w[..., 0] - w[..., 2]) / 2.0


def _speed(x: np.ndarray) -> np.ndarray:
    """The four wheels' mean angular speed over the second (rad/s)."""
    return _wheels(x).mean(axis=(-2, -1))


def _braking(x: np.ndarray) -> np.ndarray:
    """The deceleration alone (rad/s^2, 0 or negative): braking slip is one-sided, and the
    tyre curve makes it grow faster than the braking force."""
    return np.minimum(_accel(x), 0.0)


def _speed_sq(x: np.ndarray) -> np.ndarray:
    """Speed squared: the rolling radius grows with it (centrifugal growth of the tyre)."""
    return _speed(x) ** 2


def _braking_sq(x: np.ndarray) -> np.ndarray:
    """Deceleration squared: the braking slip's curvature."""
    return _braking(x) ** 2


def _braking_x_speed(x: np.ndarray) -> np.ndarray:
    """Deceleration times speed: slip is a share of the speed, so its metres grow with both."""
    return _braking(x) * _speed(x)


def _accel_abs_x_speed(x: np.ndarray) -> np.ndarray:
    """Size of the acceleration times speed: traction or braking slip in metres a second."""
    return np.abs(_accel(x)) * _speed(x)


def _turn_abs(x: np.ndarray) -> np.ndarray:
    """Size of the side difference: a turn either way lengthens the outer wheels' path."""
    return np.abs(_side_diff(x))


def _turn_abs_x_speed(x: np.ndarray) -> np.ndarray:
    """Size of the side difference times speed: cornering slip and load transfer."""
    return _turn_abs(x) * _speed(x)


#: Every name a sidecar's ``features`` may hold, with the function computing it. The first
#: three are differences the raw samples hide; the rest are the nonlinear terms of the tyres'
#: slip and radius (docs/whonet.md, "The linear part"): the radius grows with speed squared,
#: slip with the traction or braking force and more than linearly under braking, a turn's
#: path difference with its size at speed.
EXTRA: Final[dict[str, Callable[[np.ndarray], np.ndarray]]] = {
    "accel_rad_s2": _accel,
    "axle_diff_rad_s": _axle_diff,
    "side_diff_rad_s": _side_diff,
    "speed_rad_s": _speed,
    "speed_sq": _speed_sq,
    "braking_rad_s2": _braking,
    "braking_sq": _braking_sq,
    "braking_x_speed": _braking_x_speed,
    "accel_abs_x_speed": _accel_abs_x_speed,
    "turn_abs_rad_s": _turn_abs,
    "turn_abs_x_speed": _turn_abs_x_speed,
}
NAMES: Final[tuple[str, ...]] = tuple(EXTRA)
#: The differences alone (the ``--features`` the variants table calls "the named features").
DIFFERENCES: Final[tuple[str, ...]] = NAMES[:3]


def unknown(names: Sequence[str]) -> list[str]:
    """The names in ``names`` that this module does not compute."""
    return [n for n in names if n not in EXTRA]


def extend(x: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """``[..., 40]`` raw samples -> ``[..., 40 + len(names)]`` float32, the names appended."""
    if x.shape[-1] != FEATURES:
        raise ValueError(f"expected {FEATURES} wheel samples on the last axis, got {x.shape}")
    if not names:
        return np.asarray(x, dtype=np.float32)
    extra = [EXTRA[n](x)[..., None] for n in names]
    return np.concatenate([np.asarray(x, dtype=np.float64), *extra], axis=-1).astype(np.float32)
