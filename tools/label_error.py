"""How close each kind of training label comes to the truth, on simulated logs.

    python tools/label_error.py --config whonetd/data/whonetd.toml LOG.asc [LOG.asc ...]

Each LOG needs the simulator's truth beside it (LOG.csv). Per log, every second the trainer
would label is labelled three ways, exactly as ``whonet-train --labels`` does
(:func:`whonetd.learn.train.labelled_drive`): ``gnss`` (per-second GNSS differences),
``rts`` (the drive's forward-backward smoothed trajectory) and ``truth`` (the true path
length). What the network learns is the residual after the drive's wheel scale, so beside
the label's own error the table gives how well its residual follows the true residual:

- ``true residual``: mean absolute of truth minus the scaled physics distance, the thing to
  learn;
- ``error``: mean absolute of label minus truth;
- ``residual corr``: correlation of the label's residual with the true residual (1 would
  be a perfect teacher, 0 a label that teaches nothing about the residual);
- ``explained`` and ``fit mean abs``: how much of the true residual is a function of what
  the wheel speeds show of the second at all. A least-squares fit on simple functions of
  the 40 wheel samples (speed, speed squared, acceleration and its size, turn rate and its
  size, the front-minus-rear axle difference, acceleration and turn size times speed) is
  made on the *other* logs given and applied to this one: the share of the residual's
  variance it explains, and the residual's mean absolute left after it (against ``true
  residual`` before). The first says whether anything is predictable, the second whether
  the typical second is, which is what the paper's CRSE (a sum of absolute errors) counts;
- ``model mean abs`` (with ``--model``, a model of target ``calibrated``): the residual's
  mean absolute left after that model's correction, on the seconds it can correct.

    python tools/label_error.py --model /tmp/truth/whonet.onnx LOG.asc [LOG.asc ...]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from whonetd.config import Config, load_config, packaged_config_path
from whonetd.core.features import feature
from whonetd.core.model import BatchCorrector
from whonetd.learn.dataset import log_seconds
from whonetd.learn.labels import drive_scales
from whonetd.learn.train import labelled_drive
from whonetd.learn.windows import build_training_set
from whonetd.shell.loaders import load_model

KINDS = ("gnss", "rts")


def wheel_terms(features: np.ndarray, radius_m: float) -> np.ndarray:
    """Per second, simple functions of the 40 wheel samples (wheel-major fl, fr, rl, rr x
    10 bins of 0.1 s, rad/s), with a constant: the regressors of ``explained``. Speed,
    acceleration and the differences are the model's named features (m/s here)."""
    w = np.asarray(features, dtype=np.float64)
    speed = w.mean(axis=1) * radius_m
    accel = feature("accel_rad_s2", w) * radius_m
    turn = feature("side_diff_rad_s", w) * radius_m  # right minus left: positive turning left
    axle = feature("axle_diff_rad_s", w) * radius_m
    return np.column_stack(
        [
            np.ones(len(w)),
            speed,
            speed**2,
            accel,
            np.abs(accel),
            turn,
            np.abs(turn),
            axle,
            np.abs(accel) * speed,
            np.abs(turn) * speed,
        ]
    )


def label_errors(
    log: Path, config: Config, corrector: BatchCorrector | None = None
) -> dict[str, Any]:
    """The figures of one log (module docstring); ``corrector`` adds the model's columns."""
    seconds = log_seconds(log, config)
    radius = config.vehicle.wheel_radius_m
    truth = labelled_drive(log, seconds, config, "truth")
    scale_of = drive_scales([truth], radius)
    scale = float(scale_of[0])
    physics = radius * scale * truth.rear_rad
    drives = {kind: labelled_drive(log, seconds, config, kind) for kind in KINDS}
    keep = truth.usable.copy()
    for drive in drives.values():
        keep &= drive.usable
    true_res = truth.gnss_m[keep] - physics[keep]
    out: dict[str, Any] = {
        "seconds": float(keep.sum()),
        "true residual": float(np.mean(np.abs(true_res))),
        "_terms": wheel_terms(truth.features[keep], radius * scale),
        "_residual": true_res,
    }
    if corrector is not None:
        windows = build_training_set([truth], corrector.seq_len, radius, scale_of, "calibrated")
        y = windows.y.astype(np.float64)
        out["model before"] = float(np.mean(np.abs(y)))
        out["model mean abs"] = float(np.mean(np.abs(y - corrector.correct_batch(windows.x))))
    for kind, drive in drives.items():
        label = drive.gnss_m[keep]
        out[f"{kind} error"] = float(np.mean(np.abs(label - truth.gnss_m[keep])))
        out[f"{kind} residual corr"] = float(np.corrcoef(label - physics[keep], true_res)[0, 1])
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Print one markdown row per log."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=packaged_config_path())
    parser.add_argument("--model", type=Path, help="also the residual after this model")
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    args = parser.parse_args(argv)
    columns = ["seconds", "true residual", "explained", "fit mean abs"]
    if args.model is not None:
        columns += ["model before", "model mean abs"]
    columns += [f"{k} {what}" for what in ("error", "residual corr") for k in KINDS]
    config = load_config(args.config)
    corrector = None
    if args.model is not None:
        corrector = load_model(args.model, wheel_radius_m=config.vehicle.wheel_radius_m)
        if corrector.target != "calibrated":
            parser.error(f"{args.model}: target {corrector.target}, not calibrated")
    rows = [label_errors(log, config, corrector) for log in args.logs]
    for i, row in enumerate(rows):
        others = [r for j, r in enumerate(rows) if j != i]
        if not others:
            row["explained"] = row["fit mean abs"] = float("nan")
            continue
        x = np.vstack([r["_terms"] for r in others])
        coef, *_ = np.linalg.lstsq(x, np.concatenate([r["_residual"] for r in others]), rcond=None)
        left = row["_residual"] - row["_terms"] @ coef
        row["explained"] = float(1.0 - left.var() / row["_residual"].var())
        row["fit mean abs"] = float(np.mean(np.abs(left)))
    print("| log | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for log, row in zip(args.logs, rows, strict=True):
        cells = [f"{row['seconds']:.0f}"]
        cells += [
            f"{row[c]:.2f}" if c.endswith(("corr", "explained")) else f"{row[c]:.4f} m"
            for c in columns[1:]
        ]
        print(f"| {log.stem} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
