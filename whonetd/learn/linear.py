"""The linear part of the learned correction: a ridge fit of the labels on the named features.

Labels from GNSS are noisy (about 5 cm a second) beside the residual they teach (about 3 cm),
and a network trained on them by MAE learns little of it. The part of the residual that
the tyres' slip and radius make is close to linear in a few terms of the last second's
wheel speeds (:mod:`whonetd.core.features`), and least squares averages the label noise out
in one solve. The network then starts from this fit and learns only what it leaves
(:func:`whonetd.learn.loop.train_model`); the fit is its linear skip (docs/whonet.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from whonetd.core.layout import FEATURES

RIDGE: Final = 1e-3  # penalty per training row on standardised columns: barely more than none


@dataclass(frozen=True)
class LinearFit:
    """``y = weight . x_last + bias`` on the normalised inputs of a window's last step."""

    weight: np.ndarray  # (F,) float32: zeros on the 40 wheel samples, fitted on the names
    bias: float
    mae_before_m: float  # the training labels' mean absolute, per group
    mae_after_m: float  # what the fit leaves of it


def ridge_through_origin(x: np.ndarray, y: np.ndarray, ridge: float = RIDGE) -> np.ndarray:
    """Coefficients of ``y`` on the columns of ``x`` with no intercept, each column's penalty
    ``ridge`` per row times its variance: the linear part's second stage."""
    gram = x.T @ x + ridge * len(x) * np.diag(x.var(axis=0))
    return np.linalg.lstsq(gram, x.T @ y, rcond=None)[0]


def fit_linear(
    x: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray | None = None,
    fit_on: np.ndarray | None = None,
    ridge: float = RIDGE,
    everywhere: Sequence[int] = (),
    origin: np.ndarray | None = None,
) -> LinearFit:
    """Ridge fit of ``y`` on the named features of the last step of normalised windows
    ``x [M, seq_len, F]`` (F > 40); with ``groups`` (``(G, K)`` window indices) the summed
    label of each group on its summed features, as the network is trained. ``fit_on``
    (``[M]`` bool) keeps the windows to fit on (a group only where all of its are kept): the
    seconds near walking pace, where the sensors and not the tyres make the error, are
    heavy-tailed and would spoil the fit of the rest; the network learns them.

    ``everywhere`` (indices among the named features) are left out of that fit and fitted
    afterwards, on every window, to what it leaves, through ``origin`` (their normalised
    values at raw 0, default 0): the sensors' drop-out terms, which are 0 on every window the
    first fit is made on and explain what the slow ones miss."""
    if x.ndim != 3 or x.shape[2] <= FEATURES:
        raise ValueError(f"a linear part needs named features after the 40 samples, got {x.shape}")
    every = np.asarray(x[:, -1, FEATURES:], dtype=np.float64)
    every_target = np.asarray(y, dtype=np.float64)
    keep = np.ones(len(x), dtype=bool) if fit_on is None else np.asarray(fit_on, dtype=bool)
    count = 1
    if groups is not None:
        every, every_target = every[groups].sum(axis=1), every_target[groups].sum(axis=1)
        count = groups.shape[1]
        keep = keep[groups].all(axis=1)
    if not keep.any():
        raise ValueError("no window to fit the linear part on")
    last, target = every[keep], every_target[keep]
    mean, spread = last.mean(axis=0), last.std(axis=0)
    used = spread > 0
    used[list(everywhere)] = False
    z = (last[:, used] - mean[used]) / spread[used]
    gram = z.T @ z + ridge * len(z) * np.eye(z.shape[1])
    coef = np.linalg.solve(gram, z.T @ (target - target.mean()))
    weight = np.zeros(x.shape[2], dtype=np.float64)
    named = weight[FEATURES:]
    named[used] = coef / spread[used]
    bias = (target.mean() - named @ mean) / count
    left = target - last @ named - bias * count
    if len(everywhere):
        cols = list(everywhere)
        zero = np.zeros(len(cols)) if origin is None else np.asarray(origin, dtype=np.float64)
        terms = every[:, cols] - zero * count
        rest = every_target - every @ named - bias * count
        named[cols] = ridge_through_origin(terms, rest, ridge)
        bias -= float(named[cols] @ zero)
    return LinearFit(
        weight=weight.astype(np.float32),
        bias=float(bias),
        mae_before_m=float(np.mean(np.abs(target))),
        mae_after_m=float(np.mean(np.abs(left))),
    )
