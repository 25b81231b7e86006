"""The rest of a powertrain bus: periodic frames of other IDs between the mapped ones.

A real vehicle bus carries engine, gearbox, brake and body messages at 10 ms to 1 s
periods, mostly with eight data bytes, and the few frames whonetd maps are a small share
of it. ``whonet-sim --bus-traffic FPS`` merges such traffic into a drive, so that replay
and the benchmark see the frames a decoder must drop, not only the ones it keeps.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from whonetd.sim.asc import Frames

#: Periods (s) of a powertrain bus's messages and their share of the message count.
PERIOD_MIX: Final = ((0.01, 0.2), (0.02, 0.25), (0.05, 0.15), (0.1, 0.25), (0.5, 0.1), (1.0, 0.05))
#: DLCs and their shares (most powertrain frames carry eight bytes).
DLC_MIX: Final = (
    (8, 0.7),
    (7, 0.05),
    (6, 0.05),
    (5, 0.05),
    (4, 0.05),
    (3, 0.04),
    (2, 0.04),
    (1, 0.02),
)
#: Standard IDs drawn from this range (powertrain messages sit low: high priority).
ID_RANGE: Final = (0x080, 0x6FF)
#: Timing jitter of each frame around its period (s, uniform +-).
JITTER_S: Final = 0.0003


def bus_traffic(duration_s: float, frames_per_s: float, seed: int, taken: set[int]) -> Frames:
    """Periodic frames of IDs outside ``taken`` at about ``frames_per_s`` in all, for
    ``duration_s`` seconds; the same bytes for a seed."""
    rng = np.random.default_rng([int(seed), 0xB05])
    periods = np.array([p for p, _ in PERIOD_MIX])
    shares = np.array([w for _, w in PERIOD_MIX])
    mean_rate = float(np.sum(shares / periods))  # frames/s of one message, on average
    count = max(1, round(frames_per_s / mean_rate))
    free = np.array([i for i in range(ID_RANGE[0], ID_RANGE[1] + 1) if i not in taken])
    ids = np.sort(rng.choice(free, size=min(count, len(free)), replace=False))
    dlcs = np.array([d for d, _ in DLC_MIX])
    dlc_p = np.array([w for _, w in DLC_MIX])
    parts_t, parts_id, parts_data, parts_dlc = [], [], [], []
    per_message = np.repeat(periods, np.round(shares * len(ids)).astype(int))
    per_message = np.resize(per_message, len(ids))  # the rounding may leave one short or over
    for frame_id, period in zip(ids, rng.permutation(per_message).tolist(), strict=True):
        dlc = int(rng.choice(dlcs, p=dlc_p / dlc_p.sum()))
        k = np.arange(int(duration_s / period))
        t = rng.uniform(0, period) + k * period + rng.uniform(-JITTER_S, JITTER_S, len(k))
        t = t[(t >= 0) & (t < duration_s)]
        data = np.broadcast_to(rng.integers(0, 256, 8, dtype=np.uint8), (len(t), 8)).copy()
        data[:, 0] = np.arange(len(t)) % 16  # a rolling counter, as real messages carry
        data[:, 1] = rng.integers(0, 256, len(t), dtype=np.uint8)  # a changing signal
        parts_t.append(t)
        parts_id.append(np.full(len(t), frame_id, dtype=np.int64))
        parts_data.append(data)
        parts_dlc.append(np.full(len(t), dlc, dtype=np.int64))
    return Frames(
        np.concatenate(parts_t),
        np.concatenate(parts_id),
        np.concatenate(parts_data),
        np.concatenate(parts_dlc),
    )


def with_bus_traffic(frames: Frames, frames_per_s: float, seed: int) -> Frames:
    """``frames`` with other traffic merged in, so that the whole bus carries about
    ``frames_per_s``; the drive's own frames are unchanged and keep their order."""
    duration_s = float(frames.t_s[-1]) if len(frames) else 0.0
    own_rate = len(frames) / duration_s if duration_s > 0 else 0.0
    other = frames_per_s - own_rate
    if other <= 0 or duration_s <= 0:
        return frames
    extra = bus_traffic(duration_s, other, seed, {int(i) for i in np.unique(frames.ids)})
    own_dlc = frames.dlc if frames.dlc is not None else np.full(len(frames), 8, dtype=np.int64)
    t = np.concatenate([frames.t_s, extra.t_s])
    order = np.argsort(t, kind="stable")
    assert extra.dlc is not None
    return Frames(
        t[order],
        np.concatenate([frames.ids, extra.ids])[order],
        np.concatenate([frames.data, extra.data])[order],
        np.concatenate([own_dlc, extra.dlc])[order],
    )
