"""The paper's evaluation metrics (section 3.2) and the evaluator's small numerical pieces.

Pure functions on numpy arrays, no I/O: per-second errors ``e`` (predicted minus reference
displacement, metres) give CRSE = sum |e| (equation 16) and CTE = |sum e| (equation 17 as the
paper's tables print it, contract section 7); statistics over sequences use the population
standard deviation (equation 19, divided by N). Also: how a drive is cut into test sequences
(section 3.5), the least-squares rolling radius, and planar dead reckoning with the midpoint
heading for the 2-D end-of-outage error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

import numpy as np

#: The paper's challenging scenarios (section 2.1): evaluated on 10 s sequences.
CHALLENGING_GROUPS: Final = (
    "motorway",
    "roundabout",
    "acceleration_changes",
    "hard_brake",
    "sharp_turns",
    "wet_road",
)
CHALLENGING_OUTAGES_S: Final = (10,)
#: Every other group: the longer-term outages of section 4.2.
LONG_OUTAGES_S: Final = (30, 60, 120, 180)
STAT_KEYS: Final = ("max", "min", "mean", "std")


def outage_lengths(group: str) -> tuple[int, ...]:
    """Sequence lengths (s) for a group: 10 for the challenging ones, else 30, 60, 120, 180."""
    return CHALLENGING_OUTAGES_S if group in CHALLENGING_GROUPS else LONG_OUTAGES_S


def sequence_starts(n_seconds: int, length_s: int) -> list[int]:
    """Starts of the non-overlapping ``length_s`` sequences in ``n_seconds`` seconds.

    Sequences begin at the first second (index 0) and follow each other without gap or
    overlap; a trailing remainder shorter than ``length_s`` is no sequence.
    """
    if length_s < 1:
        raise ValueError(f"sequence length must be >= 1 s, got {length_s}")
    return list(range(0, n_seconds - length_s + 1, length_s))


def crse(errors_m: np.ndarray) -> float:
    """Cumulative root squared error (equation 16): sum of sqrt(e^2) = sum |e|, metres."""
    return float(np.sum(np.abs(np.asarray(errors_m, dtype=np.float64))))


def cte(errors_m: np.ndarray) -> float:
    """Cumulative true error (equation 17) as the tables report it: |sum e|, metres."""
    return float(abs(np.sum(np.asarray(errors_m, dtype=np.float64))))


def crse_curve(errors_m: np.ndarray) -> np.ndarray:
    """CRSE after each second of a sequence (the growth curves of Figures 5-13), metres."""
    return np.cumsum(np.abs(np.asarray(errors_m, dtype=np.float64)))


def cte_curve(errors_m: np.ndarray) -> np.ndarray:
    """CTE after each second of a sequence, metres."""
    return np.abs(np.cumsum(np.asarray(errors_m, dtype=np.float64)))


def stats(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Max, min, mean and population std (equations 18 and 19) over the sequences."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("statistics of no sequence")
    mean = float(np.mean(v))
    return {
        "max": float(np.max(v)),
        "min": float(np.min(v)),
        "mean": mean,
        "std": float(math.sqrt(float(np.mean((v - mean) ** 2)))),
    }


def dead_reckon(
    displacement_m: np.ndarray,
    dpsi_rad: np.ndarray,
    heading0_deg: float,
    start_en: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Planar positions (east, north) at every second boundary, ``(N+1, 2)`` metres.

    Second ``k`` moves ``displacement_m[k]`` (signed) along the heading in its middle,
    ``h_k - dpsi_k / 2``, where ``h_0 = heading0_deg`` (clockwise from north) and the heading
    advances by ``dpsi_rad[k]`` (counter-clockwise) over the second.
    """
    d = np.asarray(displacement_m, dtype=np.float64)
    dpsi = np.asarray(dpsi_rad, dtype=np.float64)
    if d.shape != dpsi.shape:
        raise ValueError(f"displacement {d.shape} and dpsi {dpsi.shape} differ in shape")
    turned = np.concatenate([[0.0], np.cumsum(dpsi)])  # CCW rad at each boundary
    heading = math.radians(heading0_deg) - turned  # CW from north
    mid = heading[:-1] - 0.5 * dpsi
    out = np.empty((len(d) + 1, 2))
    out[0] = start_en
    out[1:, 0] = start_en[0] + np.cumsum(d * np.sin(mid))
    out[1:, 1] = start_en[1] + np.cumsum(d * np.cos(mid))
    return out


def wrap_deg(angle_deg: np.ndarray | float) -> np.ndarray:
    """Angles folded into [-180, 180) degrees."""
    return (np.asarray(angle_deg, dtype=np.float64) + 180.0) % 360.0 - 180.0


def reduction_percent(method: float, baseline: float) -> float | None:
    """How much smaller ``method`` is than ``baseline``, in percent; None for a zero baseline."""
    if baseline == 0 or not math.isfinite(baseline) or not math.isfinite(method):
        return None
    return 100.0 * (1.0 - method / baseline)
