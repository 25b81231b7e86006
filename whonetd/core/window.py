"""10 Hz resampling of the four wheel speeds and the rolling window of whole seconds.

Bins lie on the fixes' grid: bin ``b`` holds the frames stamped in
``(t0 + (b-1)/10, t0 + b/10]``, so the fix at ``t0 + b/10`` and the bin it closes see the
same frames. Each bin is the mean of its frames, which makes the window indifferent to
50 or 100 Hz input and to timing jitter. An empty bin (lost frames) repeats the last
value; a second with too many of them is marked invalid and gets no correction.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Final

import numpy as np

from whonetd.core.layout import BIN_S, BINS_PER_SECOND, FEATURES, WHEEL_ORDER, wheel_features
from whonetd.core.samples import WheelSpeeds

#: A second with more empty bins than this is not fit for the model.
MAX_EMPTY_BINS: Final = 3
#: A frame this close to a grid point counts as stamped at it (s): above float64's
#: resolution of POSIX timestamps (0.24 us), below any CAN frame spacing.
GRID_EPS_S: Final = 1e-5
#: A gap between bins longer than this is jumped over, not walked bin by bin: its seconds
#: would all be empty (unfit for the model), and a frame stamped a day ahead would
#: otherwise cost a million bins of work and memory (s).
MAX_WALK_S: Final = 60.0
_MAX_WALK_BINS: Final = round(MAX_WALK_S * BINS_PER_SECOND)
_RL: Final = wheel_features("rl")
_RR: Final = wheel_features("rr")


def grid_index(t: float, t0: float, step_s: float) -> int:
    """The grid point at or after ``t``: index ``i`` with ``t0 + (i-1)*step < t <= t0 + i*step``."""
    return math.ceil((t - t0 - GRID_EPS_S) / step_s)


def correctable(valid: np.ndarray, seq_len: int, follows: np.ndarray | None = None) -> np.ndarray:
    """Which seconds the model corrects: the one rule of the trainer, evaluator and daemon.

    Second ``j`` is corrected when it and the ``seq_len - 1`` seconds before it are all
    ``valid`` and each follows the one before without a gap (``follows[i]``: second ``i``
    directly follows second ``i - 1``; None when they all do). The first ``seq_len - 1``
    seconds never are: the model needs that much history.
    """
    flags = np.asarray(valid, dtype=bool)
    out = np.zeros(len(flags), dtype=bool)
    if len(flags) < seq_len:
        return out
    ok = np.lib.stride_tricks.sliding_window_view(flags, seq_len).all(axis=1)
    if follows is not None and seq_len > 1:
        links = np.asarray(follows, dtype=bool)[1:]
        ok &= np.lib.stride_tricks.sliding_window_view(links, seq_len - 1).all(axis=1)
    out[seq_len - 1 :] = ok
    return out


@dataclass(frozen=True, slots=True)
class ClosedSecond:
    """One whole second ``index`` s after t0: its 40 features (rad/s), the integral of the
    mean rear angular speed over it (rad), whether it is fit for the model, and the last
    ``seq_len`` seconds as the model's [seq_len, 40] input (None unless :func:`correctable`
    says the second is corrected)."""

    index: int
    features: np.ndarray
    rear_rad: float
    valid: bool
    steps: np.ndarray | None


class Window:
    """Accumulates wheel samples into 0.1 s bins and hands out closed seconds."""

    def __init__(self, t0: float, seq_len: int = 1) -> None:
        self.t0 = t0
        self._bin = 0
        self._sums = [0.0, 0.0, 0.0, 0.0]
        self._count = 0
        self._last = (0.0, 0.0, 0.0, 0.0)
        self._second = np.zeros((len(WHEEL_ORDER), BINS_PER_SECOND), dtype=np.float32)
        self._empty = 0
        self._seen_any = False
        self._seconds: deque[np.ndarray] = deque(maxlen=max(1, seq_len))
        self._valid: deque[bool] = deque(maxlen=max(1, seq_len))
        self.seq_len = max(1, seq_len)
        self.empty_bins = 0
        self.jumps = 0  # gaps longer than MAX_WALK_S jumped over

    def add(self, s: WheelSpeeds) -> list[ClosedSecond]:
        """Put one sample in its bin; returns the seconds that closed before it."""
        b = grid_index(s.t, self.t0, BIN_S)
        closed = self.close_through(b - 1) if b > self._bin else []
        if b >= self._bin:
            sums = self._sums
            sums[0] += s.fl
            sums[1] += s.fr
            sums[2] += s.rl
            sums[3] += s.rr
            self._count += 1
        return closed

    def close_through_time(self, t: float) -> list[ClosedSecond]:
        """Close every bin that ends at or before ``t`` (all its frames have been seen)."""
        return self.close_through(math.floor((t - self.t0 + GRID_EPS_S) / BIN_S))

    def close_through(self, last_bin: int) -> list[ClosedSecond]:
        """Close bins up to and including ``last_bin``; returns the seconds completed.

        A gap of more than :data:`MAX_WALK_S` is jumped: the current second is closed, the
        history the model sees starts afresh, and closing resumes at the second holding
        ``last_bin``; the work is bounded whatever the gap.
        """
        closed: list[ClosedSecond] = []
        if last_bin - self._bin > _MAX_WALK_BINS:
            while self._bin <= last_bin and (self._bin - 1) % BINS_PER_SECOND != 0:
                closed_second = self._close_bin()
                if closed_second is not None:
                    closed.append(closed_second)
            self._jump(last_bin)
        while self._bin <= last_bin:
            closed_second = self._close_bin()
            if closed_second is not None:
                closed.append(closed_second)
        return closed

    def _jump(self, last_bin: int) -> None:
        """Skip to the first bin of the second holding ``last_bin``, counting the jump."""
        start = last_bin - (last_bin - 1) % BINS_PER_SECOND
        if start <= self._bin:
            return
        self.jumps += 1
        self._bin = start
        self._sums = [0.0, 0.0, 0.0, 0.0]
        self._count = 0
        self._empty = 0
        self._seconds.clear()

    def _close_bin(self) -> ClosedSecond | None:
        b = self._bin
        if self._count:
            n = self._count
            self._last = (
                self._sums[0] / n,
                self._sums[1] / n,
                self._sums[2] / n,
                self._sums[3] / n,
            )
            self._seen_any = True
        elif b > 0:
            self._empty += 1
            self.empty_bins += 1
        self._sums = [0.0, 0.0, 0.0, 0.0]
        self._count = 0
        self._bin = b + 1
        if b <= 0:
            self._empty = 0
            return None
        k = (b - 1) % BINS_PER_SECOND
        self._second[:, k] = self._last
        if k != BINS_PER_SECOND - 1:
            return None
        features = self._second.reshape(FEATURES).copy()
        valid = self._seen_any and self._empty <= MAX_EMPTY_BINS
        self._empty = 0
        self._seconds.append(features)
        self._valid.append(valid)
        rear_sum = features[_RL].sum() + features[_RR].sum()
        rear = float(rear_sum * 0.5 * BIN_S)
        fit = valid and correctable(np.fromiter(self._valid, bool), self.seq_len)[-1]
        steps = np.stack(self._seconds) if fit else None
        return ClosedSecond(b // BINS_PER_SECOND, features, rear, valid, steps)
