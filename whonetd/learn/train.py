"""whonet-train: fit WhONet on logs that carry GNSS and write MODEL.onnx with its sidecar.

The label of each whole second is the paper's equation 11 with the sign of contract
section 6: the GNSS displacement of the second minus the physics displacement
``radius_m x`` the integral of the mean rear wheel angular speed over the second,
``radius_m`` being a rolling radius fitted by least squares on the training seconds.
By default (``--drive-scale``) the GNSS displacement is first divided by the drive's own
wheel scale (its least-squares radius over ``radius_m``): the filter calibrates that scale
online and multiplies physics + correction by it, so the network is left with what a
scale cannot explain (slip, speed and load effects, sensor drop-out) rather than each
drive's tyre pressure and wear, which one window of wheel speeds does not show. On the
simulated corpus this cut the held-out error the network added in town and sharp turns and
improved every other group (see :func:`drive_scales`).

The GNSS displacement starts from the geodesic between the antenna's positions at the two
ends of the second (WGS84 through pyproj, the paper's Vincenty distance). Its sign is that
of its projection on the vehicle's mid-second heading, so reversing is negative. The
antenna sits ``a = antenna_forward_m`` ahead of the rear axle. Projecting its displacement
on the mid-second heading gives the rear axle's to first order (the antenna's extra motion
``a x`` the change of the heading's unit vector is perpendicular to it), but a heading error
``d`` still costs ``d**2/2`` of the distance. So the magnitude is computed without the
heading, exactly for a second driven on a circular arc of heading change ``theta`` (the
heading source's increment): the antenna and the rear axle turn about the same centre, so
the rear axle's chord is ``sqrt(c_a**2 - (2 a sin(theta/2))**2)`` for the antenna's chord
``c_a``, and the path the wheels rolled is that chord times ``(theta/2) / sin(theta/2)``.
On the simulated corpus this takes the label's mean error in sharp turns from -6.2 cm to
-0.3 cm per second (against the true path length). Below 1 m, where the antenna's noise is
most of the displacement, the plain projection on the heading is used instead: a random
sign on the noise's full length would double the label's noise at standstill. Seconds
without a fix at both ends, without a heading, or with incomplete wheel data are skipped.

The ONNX graph is built directly from the trained weights with the ``onnx`` helper API
(``RNN``/``GRU``/``LSTM`` or ``Gemm`` operators), not through torch's exporter: it needs no
onnxscript, works offline, and the same weights always give the same bytes.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np

from whonetd.core.layout import BINS_PER_SECOND, FEATURES, WHEEL_ORDER, WINDOW_S
from whonetd.core.model import (
    ARCHITECTURES,
    INPUT_NAME,
    OUTPUT_NAME,
    Sidecar,
    load_model,
    sidecar_path,
)
from whonetd.errors import WhonetError

LOG = logging.getLogger(__name__)

LEARNING_RATE: Final = 0.0007  # Adamax, Table 3
BATCH_SIZE: Final = 128  # Table 3
DROPOUT: Final = 0.05  # Table 3
HIDDEN_UNITS: Final = 72  # Table 3
# Figure 2 unrolls 2 steps (X1 = the second corrected, X2 = the second before). On the
# simulated corpus (20 h, whole-drive validation split, drive-scaled GNSS labels, seed 0)
# the validation MAE was 0.0632 m (1 step), 0.0627 (2), 0.0611 (5), 0.0611 (8), 0.0617 (12):
# five seconds let the network tell a stop from a crawl below the wheel sensors' drop-out
# speed and see the braking or acceleration that slip follows. A 5-step correct() takes
# 12 us (2 steps: 9).
SEQ_LEN: Final = 5
OPSET: Final = 17
IR_VERSION: Final = 8  # readable by every onnxruntime since 1.10
RADIUS_TRIM_M: Final = 1.0  # least-squares radius refit without residuals beyond this (GNSS jumps)
PROJECT_BELOW_M: Final = 1.0  # shorter GNSS displacements (mostly noise) are projected instead
BLOCK_S: Final = 60  # validation blocks of a single log, seconds
MIN_SCALE_SECONDS: Final = 60  # a drive's own wheel scale needs this many labelled seconds


class LogArrays(Protocol):
    """Per whole second of one log (what :func:`whonetd.learn.dataset.log_seconds` returns)."""

    features: np.ndarray  # (N, 40) float32 raw rad/s, wheel-major, oldest bin first
    rear_rad: np.ndarray  # (N,) integral of the mean rear wheel angular speed, rad
    heading_deg: np.ndarray  # (N,) heading mid-second, deg clockwise from north, NaN unknown
    gnss_lat: np.ndarray  # (N+1,) antenna latitude at the second boundaries, NaN no fix
    gnss_lon: np.ndarray  # (N+1,)
    valid: np.ndarray  # (N,) bool, every bin had wheel data
    contiguous: np.ndarray  # (N,) bool, second i directly follows second i-1
    dpsi_rad: np.ndarray  # (N,) heading change over the second, counter-clockwise, rad


@dataclass
class Drive:
    """One log reduced to what training needs: per-second arrays and its GNSS displacement."""

    name: str
    features: np.ndarray  # (N, 40) float32 rad/s
    rear_rad: np.ndarray  # (N,) rad
    gnss_m: np.ndarray  # (N,) signed GNSS path length of the rear axle, m; NaN unusable
    valid: np.ndarray  # (N,) bool wheel data complete
    usable: np.ndarray  # (N,) bool: valid, a fix at both ends and a heading
    contiguous: np.ndarray  # (N,) bool: second i directly follows second i-1


@dataclass
class TrainingSet:
    """Windows, labels and bookkeeping of a set of drives for one radius and seq_len."""

    x: np.ndarray  # (M, seq_len, 40) float32 raw rad/s
    y: np.ndarray  # (M,) float32 label, m: GNSS minus physics displacement
    physics_m: np.ndarray  # (M,) physics displacement, m
    gnss_m: np.ndarray  # (M,) GNSS displacement (divided by the drive's scale), m
    drive: np.ndarray  # (M,) index of the drive each window came from
    seconds: int = 0  # usable seconds (labels) in these drives
    drives: int = 0


def gnss_displacement(
    lat: np.ndarray,
    lon: np.ndarray,
    heading_deg: np.ndarray,
    dpsi_rad: np.ndarray | None = None,
    antenna_forward_m: float = 0.0,
) -> np.ndarray:
    """Signed rear-axle path length of each second from N+1 antenna fixes (m); NaN in gaps.

    ``heading_deg`` (mid-second, clockwise from north) gives the sign; ``dpsi_rad``, the
    heading change over the second, turns chords into arcs and removes the antenna's
    lever arm (module docstring). Without it the result is the plain signed chord.
    """
    from whonetd.core.geodesy import WGS84

    lat1, lon1, lat2, lon2 = lat[:-1], lon[:-1], lat[1:], lon[1:]
    ok = np.isfinite(lat1) & np.isfinite(lon1) & np.isfinite(lat2) & np.isfinite(lon2)
    ok &= np.isfinite(heading_deg)
    out = np.full(len(heading_deg), np.nan)
    if not ok.any():
        return out
    az, _, dist = WGS84.inv(lon1[ok], lat1[ok], lon2[ok], lat2[ok])
    dist = np.asarray(dist, dtype=np.float64)
    sign = np.where(np.cos(np.radians(np.asarray(az) - heading_deg[ok])) < 0.0, -1.0, 1.0)
    if dpsi_rad is None:
        out[ok] = sign * dist
        return out
    half = 0.5 * np.nan_to_num(np.asarray(dpsi_rad, dtype=np.float64)[ok])
    lever = 2.0 * antenna_forward_m * np.sin(half)
    chord = np.sqrt(np.maximum(dist**2 - lever**2, 0.0))
    small = np.abs(half) < 1e-6
    arc = np.where(small, 1.0, half / np.where(small, 1.0, np.sin(half)))
    projected = dist * np.cos(np.radians(np.asarray(az) - heading_deg[ok]))
    out[ok] = np.where(dist < PROJECT_BELOW_M, projected, sign * chord * arc)
    return out


def drive_from_arrays(name: str, seconds: LogArrays, antenna_forward_m: float = 0.0) -> Drive:
    """Compute a log's GNSS displacement and which seconds can carry a label."""
    features = np.asarray(seconds.features, dtype=np.float32)
    rear = np.asarray(seconds.rear_rad, dtype=np.float64)
    valid = np.asarray(seconds.valid, dtype=bool) & np.isfinite(features).all(axis=1)
    valid &= np.isfinite(rear)
    gnss = gnss_displacement(
        np.asarray(seconds.gnss_lat, dtype=np.float64),
        np.asarray(seconds.gnss_lon, dtype=np.float64),
        np.asarray(seconds.heading_deg, dtype=np.float64),
        getattr(seconds, "dpsi_rad", None),
        antenna_forward_m,
    )
    contiguous = np.asarray(seconds.contiguous, dtype=bool).copy()
    # after a gap, boundary i is the end of the previous second, not the start of second i
    starts_ok = contiguous.copy()
    if len(starts_ok):
        starts_ok[0] = True
    gnss[~starts_ok] = np.nan
    return Drive(name, features, rear, gnss, valid, valid & np.isfinite(gnss), contiguous)


def fit_radius(gnss_m: np.ndarray, rear_rad: np.ndarray) -> float:
    """Least-squares rolling radius (equation 11): argmin_r sum (gnss - r*theta)^2, in m.

    Refitted once without the seconds whose residual exceeds ``RADIUS_TRIM_M`` (a GNSS jump
    would otherwise pull the radius).
    """
    g = np.asarray(gnss_m, dtype=np.float64)
    th = np.asarray(rear_rad, dtype=np.float64)
    keep = np.isfinite(g) & np.isfinite(th)
    g, th = g[keep], th[keep]
    den = float(th @ th)
    if den <= 0:
        raise ValueError("no wheel rotation in the training seconds: cannot fit a radius")
    radius = float(g @ th) / den
    inliers = np.abs(g - radius * th) <= RADIUS_TRIM_M
    den_in = float(th[inliers] @ th[inliers])
    return float(g[inliers] @ th[inliers]) / den_in if den_in > 0 else radius


def sliding_all(flags: np.ndarray, width: int) -> np.ndarray:
    """``out[j]`` = all of ``flags[j : j + width]`` (length ``len(flags) - width + 1``)."""
    return np.lib.stride_tricks.sliding_window_view(flags, width).all(axis=1)


def drive_scales(drives: Sequence[Drive], radius_m: float) -> np.ndarray:
    """Each drive's wheel scale ``k = r_drive / radius_m`` (1 for drives too short to fit).

    The filter calibrates this scale online from GNSS and multiplies physics + correction
    by it (contract section 6), so labels taken after dividing the GNSS displacement by it
    leave the network only what the scale cannot explain (slip, speed and load effects,
    sensor drop-out) instead of each drive's tyre pressure and wear, which the wheel
    speeds of one window do not show.
    """
    out = np.ones(len(drives))
    for i, d in enumerate(drives):
        if int(d.usable.sum()) < MIN_SCALE_SECONDS:
            continue
        theta = d.rear_rad[d.usable]
        if float(theta @ theta) <= 0:
            continue
        out[i] = fit_radius(d.gnss_m[d.usable], theta) / radius_m
    return out


def build_training_set(
    drives: Sequence[Drive],
    seq_len: int,
    radius_m: float,
    scales: np.ndarray | None = None,
) -> TrainingSet:
    """Windows of ``seq_len`` consecutive valid seconds ending on a usable one, with labels.

    The label is ``gnss / scale - radius_m * theta``, ``scale`` per drive (1 without).
    """
    xs, ys, phys, gnss, idx = [], [], [], [], []
    seconds = 0
    for d, drive in enumerate(drives):
        n = len(drive.features)
        seconds += int(drive.usable.sum())
        if n < seq_len:
            continue
        # the window's seconds are all valid and follow each other without a gap
        history_ok = np.zeros(n, dtype=bool)
        history_ok[seq_len - 1 :] = sliding_all(drive.valid, seq_len)
        if seq_len > 1:
            history_ok[seq_len - 1 :] &= sliding_all(drive.contiguous[1:], seq_len - 1)
        ends = np.flatnonzero(drive.usable & history_ok)
        if len(ends) == 0:
            continue
        offsets = np.arange(-seq_len + 1, 1)
        xs.append(drive.features[ends[:, None] + offsets[None, :]])
        p = radius_m * drive.rear_rad[ends]
        g = drive.gnss_m[ends] / (1.0 if scales is None else float(scales[d]))
        phys.append(p)
        gnss.append(g)
        ys.append(g - p)
        idx.append(np.full(len(ends), d))
    if not xs:
        empty = np.zeros((0, seq_len, FEATURES), dtype=np.float32)
        z = np.zeros(0, dtype=np.float32)
        return TrainingSet(empty, z, z, z, np.zeros(0, dtype=np.int64), seconds, len(drives))
    return TrainingSet(
        x=np.concatenate(xs).astype(np.float32),
        y=np.concatenate(ys).astype(np.float32),
        physics_m=np.concatenate(phys).astype(np.float32),
        gnss_m=np.concatenate(gnss).astype(np.float32),
        drive=np.concatenate(idx),
        seconds=seconds,
        drives=len(drives),
    )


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


def feature_range(drives: Sequence[Drive]) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature min and max (rad/s) over the valid seconds of the training drives."""
    rows = [d.features[d.valid] for d in drives if d.valid.any()]
    if not rows:
        raise ValueError("no valid second in the training drives")
    allrows = np.concatenate(rows)
    return allrows.min(axis=0).astype(np.float32), allrows.max(axis=0).astype(np.float32)


def normalise(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The run-time normalisation, for training (same guard: see whonetd.core.model.Normaliser)."""
    from whonetd.core.model import Normaliser

    return Normaliser(lo, hi)(x)


@dataclass
class TrainResult:
    """Trained weights and what happened on the way."""

    weights: dict[str, np.ndarray]
    parameters: int
    best_epoch: int
    epochs_run: int
    train_mae_m: float
    val_mae_m: float | None
    history: list[tuple[float, float | None]] = field(default_factory=list)


def train_model(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray | None = None,
    y_val: np.ndarray | None = None,
    *,
    architecture: str = "rnn",
    hidden_units: int = HIDDEN_UNITS,
    epochs: int = 200,
    patience: int = 25,
    seed: int = 0,
    batch_size: int = BATCH_SIZE,
    learning_rate: float = LEARNING_RATE,
    dropout: float = DROPOUT,
    progress: bool = True,
) -> TrainResult:
    """Adamax on MAE over normalised windows ``[M, seq_len, 40]``; early stop on val MAE.

    Deterministic for a seed: seeded init and shuffling, deterministic algorithms, one thread.
    Returns the weights of the epoch with the best validation MAE (training MAE without val).
    """
    import torch
    from tqdm import tqdm

    from whonetd.learn.nets import WhoNet

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    seq_len = x_train.shape[1]
    net = WhoNet(architecture, hidden_units, seq_len, dropout)
    opt = torch.optim.Adamax(net.parameters(), lr=learning_rate)
    xt = torch.from_numpy(np.ascontiguousarray(x_train, dtype=np.float32))
    yt = torch.from_numpy(np.ascontiguousarray(y_train, dtype=np.float32)).reshape(-1, 1)
    has_val = x_val is not None and y_val is not None and len(x_val) > 0
    xv = torch.from_numpy(np.ascontiguousarray(x_val, dtype=np.float32)) if has_val else None
    yv = (
        torch.from_numpy(np.ascontiguousarray(y_val, dtype=np.float32)).reshape(-1, 1)
        if has_val
        else None
    )
    gen = torch.Generator().manual_seed(seed)

    def mae(x: torch.Tensor, y: torch.Tensor) -> float:
        net.eval()
        with torch.no_grad():
            out = float(torch.mean(torch.abs(net(x) - y)))
        net.train()
        return out

    best = math.inf
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    best_epoch = 0
    history: list[tuple[float, float | None]] = []
    bar = tqdm(range(1, epochs + 1), desc="whonet-train", unit="epoch", disable=not progress)
    epoch = 0
    for epoch in bar:
        net.train()
        perm = torch.randperm(len(xt), generator=gen)
        for start in range(0, len(xt), batch_size):
            b = perm[start : start + batch_size]
            opt.zero_grad()
            loss = torch.mean(torch.abs(net(xt[b]) - yt[b]))
            loss.backward()
            opt.step()
        train_mae = mae(xt, yt)
        val_mae = mae(xv, yv) if xv is not None and yv is not None else None
        history.append((train_mae, val_mae))
        score = val_mae if val_mae is not None else train_mae
        if score < best - 1e-6:
            best, best_epoch = score, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        bar.set_postfix(train=f"{train_mae:.4f}", val="-" if val_mae is None else f"{val_mae:.4f}")
        if epoch - best_epoch >= patience:
            break
    bar.close()
    net.load_state_dict(best_state)
    train_mae = mae(xt, yt)
    val_mae = mae(xv, yv) if xv is not None and yv is not None else None
    return TrainResult(
        weights=net.numpy_weights(),
        parameters=net.parameter_count(),
        best_epoch=best_epoch,
        epochs_run=epoch,
        train_mae_m=train_mae,
        val_mae_m=val_mae,
        history=history,
    )


# ---------------------------------------------------------------------------------------------
# ONNX graph from the weights

_GRU_TORCH_TO_ONNX: Final = (1, 0, 2)  # torch gates r, z, n -> ONNX z, r, h
_LSTM_TORCH_TO_ONNX: Final = (0, 3, 1, 2)  # torch gates i, f, g, o -> ONNX i, o, f, c


def _reorder(w: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """Reorder the gate blocks stacked on axis 0."""
    blocks = np.split(w, len(order), axis=0)
    return np.concatenate([blocks[i] for i in order], axis=0)


def onnx_model_bytes(weights: dict[str, np.ndarray], architecture: str, seq_len: int) -> bytes:
    """Self-contained ONNX: float32 ``wheels [batch, seq_len, 40]`` -> ``correction [batch, 1]``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if architecture not in ARCHITECTURES:
        raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
    w = {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}
    inits: list[Any] = []
    nodes: list[Any] = []

    def init(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    if architecture == "idnn":
        nodes.append(helper.make_node("Flatten", [INPUT_NAME], ["flat"], axis=1))
        nodes.append(
            helper.make_node(
                "Gemm",
                ["flat", init("hidden_W", w["hidden.weight"]), init("hidden_B", w["hidden.bias"])],
                ["pre"],
                transB=1,
            )
        )
        nodes.append(helper.make_node("Tanh", ["pre"], ["h"]))
    else:
        hidden = w["rnn.weight_hh_l0"].shape[1]
        wi, wh = w["rnn.weight_ih_l0"], w["rnn.weight_hh_l0"]
        bi, bh = w["rnn.bias_ih_l0"], w["rnn.bias_hh_l0"]
        attrs: dict[str, Any] = {"hidden_size": hidden}
        if architecture == "gru":
            order: Sequence[int] = _GRU_TORCH_TO_ONNX
            attrs["linear_before_reset"] = 1
        elif architecture == "lstm":
            order = _LSTM_TORCH_TO_ONNX
        else:
            order = (0,)
        wi, wh, bi, bh = (_reorder(a, order) for a in (wi, wh, bi, bh))
        op = {"rnn": "RNN", "gru": "GRU", "lstm": "LSTM"}[architecture]
        nodes.append(helper.make_node("Transpose", [INPUT_NAME], ["steps"], perm=[1, 0, 2]))
        nodes.append(
            helper.make_node(
                op,
                [
                    "steps",
                    init("W", wi[None]),
                    init("R", wh[None]),
                    init("B", np.concatenate([bi, bh])[None]),
                ],
                ["", "h_last"],
                **attrs,
            )
        )
        nodes.append(
            helper.make_node("Squeeze", ["h_last", init("axis0", np.array([0], np.int64))], ["h"])
        )
    nodes.append(
        helper.make_node(
            "Gemm",
            ["h", init("head_W", w["head.weight"]), init("head_B", w["head.bias"])],
            [OUTPUT_NAME],
            transB=1,
        )
    )
    graph = helper.make_graph(
        nodes,
        f"whonet_{architecture}",
        [
            helper.make_tensor_value_info(
                INPUT_NAME, TensorProto.FLOAT, ["batch", seq_len, FEATURES]
            )
        ],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", 1])],
        inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="whonetd",
        doc_string="WhONet: metres to add to the physics displacement of the last second",
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model.SerializeToString()


def export_onnx(
    weights: dict[str, np.ndarray], path: Path, *, architecture: str, seq_len: int
) -> int:
    """Write the self-contained ONNX file; return its size in bytes."""
    data = onnx_model_bytes(weights, architecture, seq_len)
    path.write_bytes(data)
    return len(data)


def write_sidecar(path: Path, sidecar: Sidecar) -> None:
    """Write ``MODEL.json`` (indented, newline-terminated) beside ``MODEL.onnx``."""
    sidecar_path(path).write_text(json.dumps(sidecar.to_dict(), indent=2) + "\n", encoding="utf-8")


def utc_now_iso() -> str:
    """Current UTC time, ISO 8601 to the second with a Z (the sidecar's ``created``)."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


# ---------------------------------------------------------------------------------------------
# the command


def _summary(drives: Sequence[Drive]) -> dict[str, Any]:
    """Drives, hours of usable labels and km travelled (|GNSS displacement| summed)."""
    seconds = sum(int(d.usable.sum()) for d in drives)
    km = sum(float(np.nansum(np.abs(d.gnss_m[d.usable]))) for d in drives) / 1000.0
    return {"drives": len(drives), "hours": round(seconds / 3600.0, 3), "km": round(km, 2)}


def _metrics(
    corrector: Any, data: TrainingSet, nominal_radius_m: float, radius_m: float, split: str
) -> dict[str, Any]:
    """MAE/RMSE of the exported model's label prediction vs the physics-only residual."""
    if len(data.y) == 0:
        return {"split": split, "seconds": 0}
    pred = corrector.correct_batch(data.x).astype(np.float64)
    y = data.y.astype(np.float64)
    err = y - pred
    theta = data.physics_m.astype(np.float64) / radius_m
    nominal = data.gnss_m.astype(np.float64) - nominal_radius_m * theta
    mae, phys = float(np.mean(np.abs(err))), float(np.mean(np.abs(y)))
    return {
        "split": split,
        "seconds": len(y),
        "mae_m": round(mae, 5),
        "physics_mae_m": round(phys, 5),
        "nominal_radius_physics_mae_m": round(float(np.mean(np.abs(nominal))), 5),
        "rmse_m": round(float(np.sqrt(np.mean(err**2))), 5),
        "physics_rmse_m": round(float(np.sqrt(np.mean(y**2))), 5),
        "mae_reduction": round(1.0 - mae / phys, 4) if phys > 0 else None,
    }


def _parser() -> argparse.ArgumentParser:
    """The command line of whonet-train."""
    p = argparse.ArgumentParser(
        prog="whonet-train",
        description="Train WhONet on CAN logs carrying GNSS; write MODEL.onnx and MODEL.json.",
    )
    p.add_argument("--config", type=Path, help="whonetd config (DBC, signal mapping, vehicle)")
    p.add_argument("-o", "--output", type=Path, required=True, help="MODEL.onnx to write")
    p.add_argument("logs", type=Path, nargs="+", metavar="LOG", help="CAN logs with GNSS")
    p.add_argument("--arch", choices=ARCHITECTURES, default="rnn")
    p.add_argument("--hidden", type=int, default=HIDDEN_UNITS, help="hidden units (72)")
    p.add_argument(
        "--seq-len", type=int, default=SEQ_LEN, help=f"seconds per input window ({SEQ_LEN})"
    )
    p.add_argument("--epochs", type=int, default=200, help="maximum epochs (200)")
    p.add_argument("--patience", type=int, default=25, help="early-stop patience, epochs (25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.2, help="held-out share (0.2)")
    p.add_argument("--manifest", type=Path, help="whonet-sim manifest.json describing the logs")
    p.add_argument("--what", help="what the logs are, for the sidecar's trained_on")
    p.add_argument(
        "--drive-scale",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="label after each drive's own wheel scale, as the filter calibrates it (on)",
    )
    p.add_argument("--workers", type=int, default=1, help="processes reading logs (1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _read_drives(
    logs: Sequence[Path],
    config: Any,
    progress: bool,
    read: Callable[[Path, Any], Any],
    workers: int = 1,
) -> list[Drive]:
    """Extract the per-second arrays of every log (in ``workers`` processes; order kept)."""
    from tqdm import tqdm

    antenna = float(config.vehicle.antenna_forward_m)
    bar = tqdm(total=len(logs), desc="reading logs", unit="log", disable=not progress)
    drives = []
    if workers <= 1 or len(logs) <= 1:
        for path in logs:
            drives.append(drive_from_arrays(path.name, read(path, config), antenna))
            bar.update()
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(logs))) as pool:
            for path, seconds in zip(logs, pool.map(read, logs, [config] * len(logs)), strict=True):
                drives.append(drive_from_arrays(path.name, seconds, antenna))
                bar.update()
    bar.close()
    return drives


def _describe_manifest(manifest: Path, logs: Sequence[Path]) -> dict[str, Any]:
    """Scenario counts and corpus seed of the logs, from a whonet-sim manifest."""
    try:
        data = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise WhonetError(f"{manifest}: cannot read manifest: {err}") from err
    wanted = {p.resolve() for p in logs}
    scenarios: dict[str, int] = {}
    for entry in data.get("files", []):
        log = (manifest.parent / str(entry.get("log", ""))).resolve()
        if log in wanted:
            name = str(entry.get("scenario", "?"))
            scenarios[name] = scenarios.get(name, 0) + 1
    out: dict[str, Any] = {"scenarios": dict(sorted(scenarios.items()))}
    for key in ("seed", "generator", "vehicle"):
        if key in data:
            out[f"corpus_{key}"] = data[key]
    return out


def require_train_extra() -> None:
    """Fail in one line, before any work, when torch or onnx (the ``train`` extra) is absent."""
    for name in ("torch", "onnx"):
        try:
            importlib.import_module(name)
        except ImportError:
            raise WhonetError(
                f"training needs the train extra ({name} is not installed): "
                "pip install 'whonetd[train]'"
            ) from None


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Train and write the model pair; return the sidecar as written."""
    from whonetd.config import default_config_path, load_config
    from whonetd.learn import dataset

    if args.seq_len < 1:
        raise WhonetError(f"--seq-len must be >= 1, got {args.seq_len}")
    if not 0 <= args.val_fraction < 1:
        raise WhonetError(f"--val-fraction must be in [0, 1), got {args.val_fraction}")
    require_train_extra()
    config_path = args.config or default_config_path()
    config = load_config(config_path)
    progress = not args.no_progress
    started = time.monotonic()
    drives = _read_drives(args.logs, config, progress, dataset.log_seconds, args.workers)
    train_drives, val_drives = split_drives(drives, args.val_fraction, args.seed)
    usable = [d for d in train_drives if d.usable.any()]
    if not usable:
        raise WhonetError("no second with GNSS at both ends in the training logs")
    radius = fit_radius(
        np.concatenate([d.gnss_m[d.usable] for d in usable]),
        np.concatenate([d.rear_rad[d.usable] for d in usable]),
    )
    train_scales = drive_scales(train_drives, radius) if args.drive_scale else None
    val_scales = drive_scales(val_drives, radius) if args.drive_scale else None
    train_set = build_training_set(train_drives, args.seq_len, radius, train_scales)
    val_set = build_training_set(val_drives, args.seq_len, radius, val_scales)
    if len(train_set.y) == 0:
        raise WhonetError(f"no training window of {args.seq_len} valid seconds in the logs")
    lo, hi = feature_range(train_drives)
    result = train_model(
        normalise(train_set.x, lo, hi),
        train_set.y,
        normalise(val_set.x, lo, hi) if len(val_set.y) else None,
        val_set.y if len(val_set.y) else None,
        architecture=args.arch,
        hidden_units=args.hidden,
        epochs=args.epochs,
        patience=args.patience,
        seed=args.seed,
        progress=progress,
    )
    out: Path = args.output
    out.parent.mkdir(parents=True, exist_ok=True)
    size = export_onnx(result.weights, out, architecture=args.arch, seq_len=args.seq_len)
    trained_on: dict[str, Any] = {
        "what": args.what or "CAN logs with GNSS",
        **_summary(train_drives),
        "validation": _summary(val_drives),
        "seed": args.seed,
        "label": (
            "GNSS path length of the second / the drive's wheel scale - radius_m x rear angle"
            if args.drive_scale
            else "GNSS path length of the second - radius_m x rear angle"
        ),
    }
    if train_scales is not None:
        trained_on["drive_scale_range"] = [
            round(float(train_scales.min()), 5),
            round(float(train_scales.max()), 5),
        ]
    if args.manifest:
        trained_on.update(_describe_manifest(args.manifest, args.logs))
    sidecar = Sidecar(
        seq_len=args.seq_len,
        radius_m=round(radius, 6),
        feature_min=lo,
        feature_max=hi,
        architecture=args.arch,
        hidden_units=args.hidden,
        format=1,
        sample_rate_hz=BINS_PER_SECOND,
        window_s=WINDOW_S,
        wheel_order=WHEEL_ORDER,
        parameters=result.parameters,
        trained_on=trained_on,
        metrics={},
        created=utc_now_iso(),
    )
    write_sidecar(out, sidecar)
    # metrics come from the exported file itself, through the run-time loader
    corrector = load_model(out, wheel_radius_m=config.vehicle.wheel_radius_m)
    nominal = config.vehicle.wheel_radius_m
    held = val_set if len(val_set.y) else train_set
    metrics = _metrics(
        corrector, held, nominal, radius, "validation" if held is val_set else "train"
    )
    metrics["train_mae_m"] = round(result.train_mae_m, 5)
    metrics["best_epoch"] = result.best_epoch
    metrics["epochs_run"] = result.epochs_run
    metrics["training_s"] = round(time.monotonic() - started, 1)
    final = replace(sidecar, metrics=metrics)
    write_sidecar(out, final)
    LOG.info("wrote %s (%d bytes) and %s", out, size, sidecar_path(out))
    return final.to_dict()


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: exit 0 on success, 2 with one line on a setup error."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="whonet-train: %(message)s")
    try:
        side = run(args)
    except WhonetError as err:
        print(f"whonet-train: {err}", file=sys.stderr)
        return 2
    m = side["metrics"]
    print(
        f"whonet-train: wrote {args.output}: {side['architecture']} {side['hidden_units']} units, "
        f"seq_len {side['seq_len']}, {side['parameters']} parameters, radius "
        f"{side['radius_m']:.4f} m; {m.get('split')} MAE {m.get('mae_m')} m "
        f"vs physics {m.get('physics_mae_m')} m over {m.get('seconds')} s",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
