"""Training windows: ``seq_len`` consecutive valid seconds ending on a labelled one, the
validation split by whole drives, and the features' range for the sidecar's normalisation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from whonetd.core.features import extend
from whonetd.core.layout import FEATURES
from whonetd.core.model import slow_windows
from whonetd.core.window import correctable
from whonetd.learn.labels import Drive

BLOCK_S: Final = 60  # validation blocks of a single log, seconds


@dataclass
class TrainingSet:
    """Windows, labels and bookkeeping of a set of drives for one radius and seq_len."""

    x: np.ndarray  # (M, seq_len, 40) float32 raw rad/s
    y: np.ndarray  # (M,) float32 label, m: GNSS minus physics displacement
    physics_m: np.ndarray  # (M,) physics displacement, m
    gnss_m: np.ndarray  # (M,) GNSS displacement (divided by the drive's scale), m
    drive: np.ndarray  # (M,) index of the drive each window came from
    end: np.ndarray  # (M,) the labelled second each window ends on, within its drive
    seconds: int = 0  # usable seconds (labels) in these drives
    drives: int = 0


def build_training_set(
    drives: Sequence[Drive],
    seq_len: int,
    radius_m: float,
    scales: np.ndarray | None = None,
    target: str = "physics",
    min_speed_mps: float = 0.0,
) -> TrainingSet:
    """Windows of ``seq_len`` consecutive valid seconds ending on a usable one, with labels.

    ``scale`` per drive (1 without): for ``target`` ``physics`` the label is
    ``gnss / scale - radius_m * theta`` (the daemon multiplies physics + output by the
    filter's scale), for ``calibrated`` ``gnss - scale * radius_m * theta`` (the residual
    after the calibration, added to the calibrated distance as it is). ``physics_m`` is
    the displacement the label is relative to. Windows with a wheel sample below
    ``min_speed_mps`` are left out, as the model will leave them (:func:`slow_windows`).
    """
    xs, ys, phys, gnss, idx, last = [], [], [], [], [], []
    seconds = 0
    for d, drive in enumerate(drives):
        n = len(drive.features)
        seconds += int(drive.usable.sum())
        if n < seq_len:
            continue
        history_ok = correctable(drive.valid, seq_len, drive.contiguous)
        ends = np.flatnonzero(drive.usable & history_ok)
        if len(ends) == 0:
            continue
        x = drive.features[ends[:, None] + np.arange(-seq_len + 1, 1)[None, :]]
        served = ~slow_windows(x, radius_m, min_speed_mps)
        ends, x = ends[served], x[served]
        if len(ends) == 0:
            continue
        xs.append(x)
        k = 1.0 if scales is None else float(scales[d])
        p = radius_m * drive.rear_rad[ends]
        g = drive.gnss_m[ends]
        if target == "calibrated":
            p = k * p
        else:
            g = g / k
        phys.append(p)
        gnss.append(g)
        ys.append(g - p)
        idx.append(np.full(len(ends), d))
        last.append(ends)
    if not xs:
        empty = np.zeros((0, seq_len, FEATURES), dtype=np.float32)
        z = np.zeros(0, dtype=np.float32)
        none = np.zeros(0, dtype=np.int64)
        return TrainingSet(empty, z, z, z, none, none, seconds, len(drives))
    return TrainingSet(
        x=np.concatenate(xs).astype(np.float32),
        y=np.concatenate(ys).astype(np.float32),
        physics_m=np.concatenate(phys).astype(np.float32),
        gnss_m=np.concatenate(gnss).astype(np.float32),
        drive=np.concatenate(idx),
        end=np.concatenate(last),
        seconds=seconds,
        drives=len(drives),
    )


def label_groups(data: TrainingSet, seconds: int) -> np.ndarray:
    """Runs of ``seconds`` windows ending on consecutive seconds of one drive, ``(G, seconds)``
    indices into ``data``, not overlapping.

    The GNSS label of a second is the difference of two fixes, so the labels of consecutive
    seconds telescope: their sum has the error of one label, while a correction that holds
    for several seconds adds up in it. Training on the sums raises what is learnt against
    the fixes' noise; each window still gets its own step of the network.
    """
    if seconds < 1:
        raise ValueError(f"seconds must be >= 1, got {seconds}")
    groups: list[np.ndarray] = []
    i, n = 0, len(data.y)
    while i + seconds <= n:
        j = i + seconds - 1
        if data.drive[j] == data.drive[i] and data.end[j] - data.end[i] == seconds - 1:
            groups.append(np.arange(i, i + seconds))
            i += seconds
        else:
            i += 1
    return np.array(groups, dtype=np.int64).reshape(-1, seconds)


def split_drives(
    drives: Sequence[Drive], val_fraction: float, seed: int
) -> tuple[list[Drive], list[Drive]]:
    """Hold out whole drives (or, for a single drive, whole 60 s blocks) for validation.

    Whole units keep the neighbouring, strongly correlated seconds of a validation second
    out of training. Units are drawn in a seeded order until ``val_fraction`` of the
    usable seconds is held out; at least one unit stays in training.
    """
    if val_fraction <= 0:
        return list(drives), []
    units = list(drives) if len(drives) >= 2 else _blocks(drives[0], BLOCK_S) if drives else []
    if len(units) < 2:
        return list(drives), []
    total = sum(int(u.usable.sum()) for u in units)
    order = np.random.default_rng(seed).permutation(len(units))
    held: set[int] = set()
    count = 0
    for i in order[:-1]:
        if count >= val_fraction * total:
            break
        held.add(int(i))
        count += int(units[i].usable.sum())
    train = [u for i, u in enumerate(units) if i not in held]
    val = [u for i, u in enumerate(units) if i in held]
    return train, val


def _blocks(drive: Drive, block_s: int) -> list[Drive]:
    """Cut one drive into contiguous blocks of ``block_s`` seconds."""
    out = []
    for start in range(0, len(drive.features), block_s):
        s = slice(start, start + block_s)
        out.append(
            Drive(
                f"{drive.name}[{start}:{start + block_s}]",
                drive.features[s],
                drive.rear_rad[s],
                drive.gnss_m[s],
                drive.valid[s],
                drive.usable[s],
                drive.contiguous[s],
            )
        )
    return out


def feature_range(
    drives: Sequence[Drive], names: Sequence[str] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """Per-input min and max over the valid seconds of the training drives: the 40 wheel
    samples (rad/s), then the named features (:mod:`whonetd.core.features`)."""
    rows = [extend(d.features[d.valid], names) for d in drives if d.valid.any()]
    if not rows:
        raise ValueError("no valid second in the training drives")
    allrows = np.concatenate(rows)
    return allrows.min(axis=0).astype(np.float32), allrows.max(axis=0).astype(np.float32)


def normalise(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The run-time normalisation, for training (same guard: see whonetd.core.model.Normaliser)."""
    from whonetd.core.model import Normaliser

    return Normaliser(lo, hi)(x)
