"""whonet-train: fit WhONet on logs that carry GNSS and write MODEL.onnx with its sidecar.

The pieces live beside it: :mod:`whonetd.learn.labels` (the label of each second and the
radius fit), :mod:`whonetd.learn.windows` (windows, split, normalisation range),
:mod:`whonetd.learn.loop` (the torch loop) and :mod:`whonetd.learn.export` (ONNX and sidecar).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.core import car
from whonetd.core.features import DROPOUT, extend, unknown
from whonetd.core.features import NAMES as FEATURE_NAMES
from whonetd.core.fix import Fix
from whonetd.core.layout import BINS_PER_SECOND, FEATURES, WHEEL_ORDER, WINDOW_S
from whonetd.core.model import (
    ARCHITECTURES,
    EXTRA_FEATURES,
    TARGETS,
    BatchCorrector,
    Sidecar,
    sidecar_path,
    slow_windows,
)
from whonetd.errors import WhonetError
from whonetd.learn import cluster, holdout
from whonetd.learn.cluster import Log
from whonetd.learn.export import export_onnx, utc_now_iso, write_sidecar
from whonetd.learn.labels import (
    RADIUS_TRIM_M,
    Drive,
    drive_from_arrays,
    drive_scales,
    fit_radius,
)
from whonetd.learn.linear import fit_linear
from whonetd.learn.loop import HIDDEN_UNITS, train_model
from whonetd.learn.parallel import map_logs
from whonetd.learn.windows import (
    TrainingSet,
    build_training_set,
    feature_range,
    label_groups,
    normalise,
    split_drives,
)
from whonetd.shell.loaders import load_model
from whonetd.shell.ratelimit import log_each_message_once
from whonetd.sim.manifest import read_manifest

LOG = logging.getLogger(__name__)

EXIT_WORSE: Final = 1  # the model was worse than the filter alone and was not written

# Figure 2 unrolls 2 steps (X1 = the second corrected, X2 = the second before). On the
# simulated corpus (20 h, whole-drive validation split, drive-scaled GNSS labels, seed 0)
# the validation MAE was 0.0632 m (1 step), 0.0627 (2), 0.0611 (5), 0.0611 (8), 0.0617 (12):
# five seconds let the network tell a stop from a crawl below the wheel sensors' drop-out
# speed and see the braking or acceleration that slip follows. A 5-step correct() takes
# 12 us (2 steps: 9).
SEQ_LEN: Final = 5
PAPER_HIDDEN: Final = 72  # Table 3
PAPER_SEQ_LEN: Final = 2  # Figure 2 and equations 14-15: X1 = X_t|t-0.9, X2 = X_t-1|t-1.9
LABEL_NAMES: Final = {
    "gnss": "GNSS path length of the second",
    "rts": "path length of the second on the RTS-smoothed drive",
    "truth": "true path length of the second (simulator)",
}
LABEL_TEXT: Final = {
    ("physics", True): "{} / the drive's wheel scale - radius_m x rear angle",
    ("physics", False): "{} - radius_m x rear angle",
    ("calibrated", True): "{} - the drive's wheel scale x radius_m x rear angle",
    ("calibrated", False): "{} - radius_m x rear angle",
}


def _summary(drives: Sequence[Drive]) -> dict[str, Any]:
    """Drives, hours of usable labels and km travelled (|GNSS displacement| summed)."""
    seconds = sum(int(d.usable.sum()) for d in drives)
    km = sum(float(np.nansum(np.abs(d.gnss_m[d.usable]))) for d in drives) / 1000.0
    return {"drives": len(drives), "hours": round(seconds / 3600.0, 3), "km": round(km, 2)}


def _metrics(
    corrector: BatchCorrector,
    data: TrainingSet,
    nominal_radius_m: float,
    radius_m: float,
    split: str,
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
    p.add_argument(
        "logs",
        type=cluster.log_argument,
        nargs="+",
        metavar="LOG",
        help="CAN logs with GNSS: paths or fsspec URLs",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="decode and label the logs on this Dask cluster (tcp://host:8786; fleet extra)",
    )
    p.add_argument(
        "--arch",
        choices=(*ARCHITECTURES, "paper"),
        default="rnn",
        help="network (rnn); paper: the seed paper's exact configuration (RNN, 72 tanh units, "
        "40 inputs, 2 steps, Adamax 0.0007, MAE, batch 128, dropout 0.05, labels from "
        "per-second GNSS relative to physics, no drive scale)",
    )
    p.add_argument(
        "--target",
        choices=TARGETS,
        default="calibrated",
        help="what the output corrects: the calibrated odometry (calibrated, default) or "
        "the physics model before the wheel scale (physics, the paper's)",
    )
    p.add_argument(
        "--labels",
        choices=LABEL_SOURCES,
        default="gnss",
        help="per-second reference distance: gnss (per-second GNSS differences, the paper's, "
        "default), rts (the drive's forward-backward smoothed trajectory of GNSS and "
        "odometry: closer to the true distance, but its residual after the scale carries "
        "less of the per-second error; docs/whonet.md) or truth (the simulator's LOG.csv: "
        "the ceiling, for studies)",
    )
    p.add_argument(
        "--features",
        type=_feature_names,
        default=None,
        metavar="NAME,...",
        help="named inputs after the 40 wheel samples, comma-separated, or none (default: "
        "with neither --features nor --linear, two models are trained, every name with the "
        "linear part and the network alone, and the one better on the held-out drives is "
        f"kept; known: {', '.join(EXTRA_FEATURES)})",
    )
    p.add_argument(
        "--label-seconds",
        type=int,
        default=LABEL_SECONDS,
        metavar="K",
        help="train on sums of K consecutive seconds' outputs against their summed labels "
        f"({LABEL_SECONDS}; 1: every second alone, the paper's): a sum of GNSS labels has "
        "the error of one label",
    )
    p.add_argument(
        "--min-speed",
        type=float,
        default=MIN_SPEED_MPS,
        metavar="M/S",
        help="train and correct only windows whose every wheel sample is at least this fast "
        f"({MIN_SPEED_MPS:g}: all): near walking pace the sensors, not the tyres, make the error",
    )
    p.add_argument(
        "--linear",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="fit the labels' linear part on the named features by least squares first, and "
        "train the network on what it leaves, as its skip (on where --features names any; "
        'without either option, see --features; docs/whonet.md, "The linear part")',
    )
    p.add_argument(
        "--linear-min-speed",
        type=float,
        default=LINEAR_MIN_SPEED_MPS,
        metavar="M/S",
        help="fit the linear part only on windows whose every wheel sample is at least this "
        f"fast ({LINEAR_MIN_SPEED_MPS:g}); the network serves the slower ones",
    )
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
    p.add_argument(
        "--force",
        action="store_true",
        help="write the model even when it is worse than the filter alone on held-out drives",
    )
    p.add_argument(
        "--holdout-outage",
        type=float,
        default=holdout.OUTAGE_S,
        metavar="SECONDS",
        help=f"assumed outages replayed on the held-out drives ({holdout.OUTAGE_S:g})",
    )
    p.add_argument(
        "--holdout-warmup",
        type=float,
        default=holdout.WARMUP_S,
        metavar="SECONDS",
        help=f"GNSS before the first of them, to calibrate ({holdout.WARMUP_S:g})",
    )
    return p


LABEL_SOURCES: Final = ("rts", "gnss", "truth")
#: ``--label-seconds`` when not given: won the held-out gate on both simulated cars and cut the
#: van's along-track error twice as much as 1 (docs/whonet.md).
LABEL_SECONDS: Final = 5
#: ``--min-speed`` when not given (docs/whonet.md, "What the residual is made of").
MIN_SPEED_MPS: Final = 0.0
#: ``--linear-min-speed`` when not given: a 48-tooth sensor on a 0.3 m wheel gives fewer than one
#: edge per 20 ms frame below it (tools/residual_budget.py).
LINEAR_MIN_SPEED_MPS: Final = 2.0
#: The features of the linear part when neither ``--features`` nor ``--linear`` is given: every
#: name (docs/whonet.md, "The linear part", measures each choice).
DEFAULT_FEATURES: Final[tuple[str, ...]] = FEATURE_NAMES


@dataclass(frozen=True)
class Candidate:
    """One model the trainer fits: its named inputs and whether a linear part comes first."""

    name: str
    features: tuple[str, ...]
    linear: bool


#: Trained side by side when neither ``--features`` nor ``--linear`` is given, in the order of
#: preference: the first the held-out drives find not worse than the filter alone is kept
#: (:func:`choose`). On the hatchback that is the linear part, on the van the network alone
#: (docs/whonet.md, "Which model a car gets").
DEFAULT_CANDIDATES: Final = (
    Candidate("linear part + network", DEFAULT_FEATURES, True),
    Candidate("network alone", (), False),
)


def candidates(args: argparse.Namespace) -> tuple[Candidate, ...]:
    """The models to train for these options: the two defaults, or the one asked for."""
    if args.features is None and args.linear is None:
        return DEFAULT_CANDIDATES
    features = DEFAULT_FEATURES if args.features is None else args.features
    linear = bool(features) if args.linear is None else args.linear
    if linear and not features:
        raise WhonetError("--linear fits the named features: give --features, or --no-linear")
    name = "linear part + network" if linear else "network"
    return (Candidate(name, features, linear),)


def _feature_names(text: str) -> tuple[str, ...]:
    """``--features``: comma-separated names the pipeline computes, or ``none``."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names in ((), ("none",)):
        return ()
    bad = unknown(names)
    if bad:
        raise argparse.ArgumentTypeError(
            f"unknown feature {bad[0]!r} (known: {', '.join(EXTRA_FEATURES)})"
        )
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a feature is named twice in {text!r}")
    return names


def labelled_drive(path: Path, seconds: Any, config: Any, source: str) -> Drive:
    """A log's per-second arrays with the reference distance of ``source`` in ``gnss_m``.

    The GNSS label decides which seconds are usable (a fix at both ends and a heading) for
    every source, so the three see the same seconds.
    """
    antenna = float(config.vehicle.antenna_forward_m)
    drive = drive_from_arrays(path.name, seconds, antenna)
    if source == "gnss":
        return drive
    if source == "rts":
        from whonetd.learn.smoothing import smoothed_displacement

        ref = smoothed_displacement(seconds, config.vehicle.wheel_radius_m, antenna)
    else:
        from whonetd.evaluation.reference import read_truth, truth_path

        csv = truth_path(path)
        if csv is None:
            raise WhonetError(f"{path}: --labels truth needs the simulator's truth beside it")
        truth = read_truth(csv)
        t_end = np.asarray(seconds.t_end, dtype=np.float64)
        dist = truth["distance_m"]
        ref = np.interp(t_end, truth["t"], dist) - np.interp(t_end - 1.0, truth["t"], dist)
    usable = drive.usable & np.isfinite(ref)
    return replace(drive, gnss_m=np.where(usable, ref, np.nan), usable=usable)


def _drive_of(path: Path, *, read: Callable[..., Any], config: Any, labels: str) -> Drive:
    """One log decoded and labelled (in a worker process or on a Dask worker)."""
    return labelled_drive(path, read(path, config), config, labels)


def _read_drives(
    logs: Sequence[Log],
    config: Any,
    progress: bool,
    read: Callable[..., Any],
    workers: int = 1,
    labels: str = "gnss",
    scheduler: str | None = None,
) -> list[Drive]:
    """Decode and label every log, order kept: on the Dask cluster at ``scheduler``, else in
    ``workers`` local processes. A URL is copied to the machine that reads it."""
    work = partial(
        cluster.on_local_file, partial(_drive_of, read=read, config=config, labels=labels)
    )
    return list(
        map_logs(work, logs, workers, desc="reading logs", progress=progress, scheduler=scheduler)
    )


def _describe_manifest(path: Path, logs: Sequence[Log]) -> dict[str, Any]:
    """Scenario counts and corpus seed of the logs, from a whonet-sim manifest."""
    manifest = read_manifest(path)
    scenarios: dict[str, int] = {}
    for log in logs:
        if isinstance(log, Path) and log.resolve() in manifest.entries:
            name = manifest.scenario(log) or "?"
            scenarios[name] = scenarios.get(name, 0) + 1
    out: dict[str, Any] = {"scenarios": dict(sorted(scenarios.items()))}
    for key in ("seed", "generator", "vehicle"):
        if key in manifest.data:
            out[f"corpus_{key}"] = manifest.data[key]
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


@dataclass(frozen=True)
class _Data:
    """The labelled drives, split, with the radius fitted on the training ones."""

    train_drives: Sequence[Drive]
    val_drives: Sequence[Drive]
    paths: dict[int, Log]
    radius: float
    train_scales: np.ndarray | None
    train_set: TrainingSet
    val_set: TrainingSet
    # each held-out log's filter-alone fixes, replayed once for every candidate model
    filter_fixes: dict[str, dict[int, Fix]] = field(default_factory=dict)


def _prepare(args: argparse.Namespace, config: Any, progress: bool) -> _Data:
    """Read and label the logs, split whole drives, fit the radius, cut the windows."""
    from whonetd.learn import dataset

    drives = _read_drives(
        args.logs, config, progress, dataset.log_seconds, args.workers, args.labels, args.scheduler
    )
    paths = {id(d): path for d, path in zip(drives, args.logs, strict=True)}
    train_drives, val_drives = split_drives(drives, args.val_fraction, args.seed)
    usable = [d for d in train_drives if d.usable.any()]
    if not usable:
        raise WhonetError("no second with GNSS at both ends in the training logs")
    radius = fit_radius(
        np.concatenate([d.gnss_m[d.usable] for d in usable]),
        np.concatenate([d.rear_rad[d.usable] for d in usable]),
        trim_m=RADIUS_TRIM_M,
    )
    if radius is None:
        raise WhonetError("no wheel rotation in the training seconds: cannot fit a radius")
    train_scales = drive_scales(train_drives, radius) if args.drive_scale else None
    val_scales = drive_scales(val_drives, radius) if args.drive_scale else None
    train_set = build_training_set(
        train_drives, args.seq_len, radius, train_scales, args.target, args.min_speed
    )
    val_set = build_training_set(
        val_drives, args.seq_len, radius, val_scales, args.target, args.min_speed
    )
    if len(train_set.y) == 0:
        raise WhonetError(f"no training window of {args.seq_len} valid seconds in the logs")
    return _Data(train_drives, val_drives, paths, radius, train_scales, train_set, val_set)


def _fit(
    cand: Candidate, args: argparse.Namespace, config: Any, data: _Data, file: Path
) -> Sidecar:
    """Train one candidate, write its pair as ``file`` and score it on held-out drives."""
    progress = not args.no_progress
    started = time.monotonic()
    train_set, val_set, radius = data.train_set, data.val_set, data.radius
    lo, hi = feature_range(data.train_drives, cand.features)
    has_val = len(val_set.y) > 0

    def groups(windows: TrainingSet) -> np.ndarray | None:
        return None if args.label_seconds == 1 else label_groups(windows, args.label_seconds)

    x_train = normalise(extend(train_set.x, cand.features), lo, hi)
    linear = None
    if cand.linear:
        fast = ~slow_windows(train_set.x, radius, args.linear_min_speed)
        everywhere = [i for i, n in enumerate(cand.features) if n in DROPOUT]
        zero = normalise(np.zeros((1, FEATURES + len(cand.features)), np.float32), lo, hi)
        try:
            linear = fit_linear(
                x_train,
                train_set.y,
                groups(train_set),
                fast,
                everywhere=everywhere,
                origin=zero[0, FEATURES:][everywhere],
            )
        except ValueError:  # every window (or every group of --label-seconds) has a slow one
            raise NoFastWindow(
                f"--linear: no training window at or above --linear-min-speed "
                f"{args.linear_min_speed:g} m/s to fit on (lower it, or --no-linear)"
            ) from None
    result = train_model(
        x_train,
        train_set.y,
        normalise(extend(val_set.x, cand.features), lo, hi) if has_val else None,
        val_set.y if has_val else None,
        architecture=args.arch,
        hidden_units=args.hidden,
        epochs=args.epochs,
        patience=args.patience,
        seed=args.seed,
        progress=progress,
        train_groups=groups(train_set),
        val_groups=groups(val_set) if has_val else None,
        linear=linear,
    )
    trained_on: dict[str, Any] = {
        "what": args.what or "CAN logs with GNSS",
        **_summary(data.train_drives),
        "validation": _summary(data.val_drives),
        "seed": args.seed,
        "label": LABEL_TEXT[(args.target, bool(args.drive_scale))].format(LABEL_NAMES[args.labels]),
        "labels": args.labels,
        "label_seconds": args.label_seconds,
    }
    if linear is not None:
        trained_on["linear"] = {
            "train_mae_before_m": round(linear.mae_before_m, 5),
            "train_mae_after_m": round(linear.mae_after_m, 5),
        }
    if data.train_scales is not None:
        trained_on["drive_scale_range"] = [
            round(float(data.train_scales.min()), 5),
            round(float(data.train_scales.max()), 5),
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
        target=args.target,
        features=cand.features,
        min_speed_mps=float(args.min_speed),
        extra={"car": car.identity(config, [d.wheel_scale for d in data.train_drives])},
    )
    export_onnx(result.weights, file, architecture=args.arch, seq_len=args.seq_len)
    write_sidecar(file, sidecar)
    # metrics come from the exported file itself, through the run-time loader
    corrector = load_model(file, wheel_radius_m=config.vehicle.wheel_radius_m)
    held = val_set if has_val else train_set
    metrics = _metrics(
        corrector,
        held,
        config.vehicle.wheel_radius_m,
        radius,
        "validation" if has_val else "train",
    )
    metrics["train_mae_m"] = round(result.train_mae_m, 5)
    metrics["best_epoch"] = result.best_epoch
    metrics["epochs_run"] = result.epochs_run
    metrics["holdout"] = _holdout(
        [
            (data.paths[id(d)], float(len(d.features)))
            for d in data.val_drives
            if id(d) in data.paths
        ],
        config,
        corrector,
        (args.holdout_outage, args.holdout_warmup),
        progress,
        data.filter_fixes,
    )
    metrics["training_s"] = round(time.monotonic() - started, 1)
    metrics["gate"] = gate(metrics)
    final = replace(sidecar, metrics=metrics)
    write_sidecar(file, final)
    return final


class NoFastWindow(WhonetError):
    """No training window is fast enough to fit the linear part on."""


def score(metrics: dict[str, Any]) -> float:
    """What the gate measured, in metres (lower is better): the held-out end error with the
    model, or without outage windows the MAE it was gated by (inf without either)."""
    h = metrics.get("holdout") or {}
    if h.get("windows"):
        return float(h["mean_end_error_2d_m"]["model"])
    mae = metrics.get("mae_m")
    return float("inf") if mae is None else float(mae)


def choose(fitted: Sequence[Sidecar]) -> int:
    """Index of the model to keep: the first (in the candidates' order) not worse than the
    filter alone, else the best score (written only with --force).

    The held-out end error is a gate, not a ranking: it is mostly the heading's, which no
    distance correction changes, so two models that both pass differ in it by noise (0.2 %
    on the hatchback, the order flipping with the filter), where whonet-eval's CRSE, the
    distance they correct, tells them apart by up to 40 % (docs/whonet.md, "Which model a
    car gets"). The candidates come in the order of that measured preference."""
    for i, side in enumerate(fitted):
        if not side.metrics["gate"]["worse"]:
            return i
    return min(range(len(fitted)), key=lambda i: score(fitted[i].metrics))


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Train the candidate models, keep the one the held-out drives prefer, and write its
    pair; return its sidecar as written."""
    from whonetd.config import default_config_path, load_config

    if args.seq_len < 1:
        raise WhonetError(f"--seq-len must be >= 1, got {args.seq_len}")
    if args.label_seconds < 1:
        raise WhonetError(f"--label-seconds must be >= 1, got {args.label_seconds}")
    if args.min_speed < 0:
        raise WhonetError(f"--min-speed must be >= 0, got {args.min_speed}")
    if args.linear_min_speed < 0:
        raise WhonetError(f"--linear-min-speed must be >= 0, got {args.linear_min_speed}")
    if not 0 <= args.val_fraction < 1:
        raise WhonetError(f"--val-fraction must be in [0, 1), got {args.val_fraction}")
    require_train_extra()
    config_path = args.config or default_config_path()
    config = load_config(config_path)
    progress = not args.no_progress
    started = time.monotonic()
    if args.arch == "paper":
        args.arch, args.hidden, args.seq_len = "rnn", PAPER_HIDDEN, PAPER_SEQ_LEN
        args.target, args.labels, args.drive_scale = "physics", "gnss", False
        args.features, args.label_seconds, args.min_speed = (), 1, 0.0
        args.linear = False
    todo = candidates(args)
    data = _prepare(args, config, progress)
    out: Path = args.output
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".whonet-train-") as tmp:
        files = [Path(tmp) / str(i) / out.name for i in range(len(todo))]
        fitted: list[tuple[int, Sidecar]] = []  # (index into todo, its sidecar) per model
        report: list[dict[str, Any]] = []
        for i, (cand, file) in enumerate(zip(todo, files, strict=True)):
            if progress and len(todo) > 1:
                print(f"whonet-train: model {i + 1} of {len(todo)}: {cand.name}", file=sys.stderr)
            file.parent.mkdir()
            entry: dict[str, Any] = {
                "name": cand.name,
                "features": list(cand.features),
                "linear": cand.linear,
            }
            report.append(entry)
            try:
                side = _fit(cand, args, config, data, file)
            except NoFastWindow as err:
                if len(todo) == 1:
                    raise
                entry["skipped"] = str(err)
                continue
            fitted.append((i, side))
            entry.update(
                score_m=round(score(side.metrics), 5),
                worse=side.metrics["gate"]["worse"],
                best_epoch=side.metrics["best_epoch"],
                training_s=side.metrics["training_s"],
            )
        best, chosen = fitted[choose([side for _, side in fitted])]
        metrics = {**chosen.metrics, "training_s": round(time.monotonic() - started, 1)}
        if len(todo) > 1:
            name = todo[best].name
            metrics["choice"] = {"by": metrics["gate"]["by"], "kept": name, "candidates": report}
        final = replace(chosen, metrics=metrics)
        if metrics["gate"]["worse"] and not args.force:
            raise ModelWorse(final.to_dict())
        file = files[best]
        write_sidecar(file, final)
        os.replace(file, out)
        os.replace(sidecar_path(file), sidecar_path(out))
    LOG.info("wrote %s (%d bytes) and %s", out, out.stat().st_size, sidecar_path(out))
    return final.to_dict()


class ModelWorse(WhonetError):
    """The trained model is worse than the filter alone on held-out data (not written)."""

    def __init__(self, sidecar: dict[str, Any]) -> None:
        super().__init__(sidecar["metrics"]["gate"]["reason"])
        self.sidecar = sidecar


def _replay_held_out(
    path: Path, *, config: Any, corrector: Any, outages: Any, filter_fixes: dict[int, Fix] | None
) -> tuple[list[holdout.WindowResult], str, dict[int, Fix]]:
    """One held-out log's outage windows, against the simulator's truth beside it if any."""
    from whonetd.evaluation.reference import truth_path

    csv = truth_path(path)
    truth = holdout.truth_reference(csv) if csv is not None else None
    return holdout.replay_windows(path, config, corrector, outages, truth, filter_fixes)


def _holdout(
    logs: Sequence[tuple[Log, float]],
    config: Any,
    corrector: Any,
    timing: tuple[float, float],
    progress: bool,
    filter_fixes: dict[str, dict[int, Fix]],
) -> dict[str, Any]:
    """Replay the held-out logs end to end with outages, filter alone vs filter + model.

    ``timing`` is (outage, warm-up) in seconds. A log given by URL is replayed from a local
    copy, as it was read. ``filter_fixes`` keeps each log's filter-alone fixes for the next
    candidate (the key holds the timing), which then replays the model alone.
    """
    from tqdm import tqdm

    results: list[holdout.WindowResult] = []
    kinds: set[str] = set()
    for log, duration in tqdm(logs, desc="held-out replays", unit="log", disable=not progress):
        outage_s, warmup_s = timing
        outages = holdout.windows(duration, outage_s, warmup_s, holdout.GAP_S)
        if not outages:
            continue
        key = f"{log} {outage_s:g} {warmup_s:g}"
        replay = partial(
            _replay_held_out,
            config=config,
            corrector=corrector,
            outages=outages,
            filter_fixes=filter_fixes.get(key),
        )
        windows, kind, filter_fixes[key] = cluster.on_local_file(replay, log)
        results += windows
        kinds.add(kind)
    summary = holdout.summarise(results, len(logs), "+".join(sorted(kinds)) or "none")
    summary["outage_s"], summary["warmup_s"] = timing
    return summary


def gate(metrics: dict[str, Any]) -> dict[str, Any]:
    """Whether the model is worse than the filter alone, and on what evidence.

    End to end on held-out drives when there were outage windows to replay; else the
    per-second MAE of the held-out (or, without any, the training) labels against
    physics alone; never "not worse" without a measurement saying so.
    """
    h = metrics.get("holdout") or {}
    if h.get("windows"):
        e = h["mean_end_error_2d_m"]
        worse = bool(h["model_worse"])
        reason = (
            f"held-out end error after {h['outage_s']:g} s outages {e['model']:.3f} m with the "
            f"model vs {e['filter']:.3f} m with the filter alone over {h['windows']} outages "
            f"of {h['drives']} drives"
        )
        return {"by": "holdout", "worse": worse, "reason": reason}
    mae, phys = metrics.get("mae_m"), metrics.get("physics_mae_m")
    if mae is None or phys is None:
        return {"by": "none", "worse": True, "reason": "no labelled second to measure the model on"}
    return {
        "by": f"{metrics['split']} MAE",
        "worse": bool(mae > phys),
        "reason": f"{metrics['split']} MAE {mae:.5f} m with the model vs {phys:.5f} m physics "
        f"alone over {metrics['seconds']} s (no held-out drive long enough for an outage)",
    }


def describe_choice(choice: dict[str, Any]) -> str:
    """One line: which candidate was kept, and each one's score."""
    parts = []
    for c in choice["candidates"]:
        if "score_m" not in c:
            parts.append(f"{c['name']} not trained ({c['skipped']})")
            continue
        worse = ", worse than the filter alone" if c["worse"] else ""
        parts.append(f"{c['name']} {c['score_m']:.3f} m{worse}")
    return f"kept {choice['kept']} by {choice['by']}: {'; '.join(parts)}"


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: exit 0 on success, 2 with one line on a setup error."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="whonet-train: %(message)s")
    log_each_message_once()
    try:
        side = run(args)
    except ModelWorse as err:
        if "choice" in err.sidecar["metrics"]:
            print(
                f"whonet-train: {describe_choice(err.sidecar['metrics']['choice'])}",
                file=sys.stderr,
            )
        print(
            f"whonet-train: not written: the model is worse than the filter alone: {err} "
            "(--force writes it anyway)",
            file=sys.stderr,
        )
        return EXIT_WORSE
    except WhonetError as err:
        print(f"whonet-train: {err}", file=sys.stderr)
        return 2
    m = side["metrics"]
    if "choice" in m:
        print(f"whonet-train: {describe_choice(m['choice'])}", file=sys.stderr)
    if m["gate"]["worse"]:
        print(
            f"whonet-train: WARNING: written with --force although worse: {m['gate']['reason']}",
            file=sys.stderr,
        )
    else:
        print(
            f"whonet-train: not worse than the filter alone: {m['gate']['reason']}", file=sys.stderr
        )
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
