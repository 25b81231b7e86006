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
  be a perfect teacher, 0 a label that teaches nothing about the residual).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from whonetd.config import load_config, packaged_config_path
from whonetd.learn.dataset import log_seconds
from whonetd.learn.labels import drive_scales
from whonetd.learn.train import labelled_drive

KINDS = ("gnss", "rts")


def label_errors(log: Path, config_path: Path) -> dict[str, float]:
    """The figures of one log (module docstring)."""
    config = load_config(config_path)
    seconds = log_seconds(log, config)
    radius = config.vehicle.wheel_radius_m
    truth = labelled_drive(log, seconds, config, "truth")
    (scale,) = drive_scales([truth], radius)
    physics = radius * scale * truth.rear_rad
    out: dict[str, float] = {"seconds": 0.0}
    drives = {kind: labelled_drive(log, seconds, config, kind) for kind in KINDS}
    keep = truth.usable.copy()
    for drive in drives.values():
        keep &= drive.usable
    true_res = truth.gnss_m[keep] - physics[keep]
    out["seconds"] = float(keep.sum())
    out["true residual"] = float(np.mean(np.abs(true_res)))
    for kind, drive in drives.items():
        label = drive.gnss_m[keep]
        out[f"{kind} error"] = float(np.mean(np.abs(label - truth.gnss_m[keep])))
        out[f"{kind} residual corr"] = float(np.corrcoef(label - physics[keep], true_res)[0, 1])
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Print one markdown row per log."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=packaged_config_path())
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    args = parser.parse_args(argv)
    columns = ["seconds", "true residual"]
    columns += [f"{k} {what}" for what in ("error", "residual corr") for k in KINDS]
    print("| log | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * len(columns))
    for log in args.logs:
        row = label_errors(log, args.config)
        cells = [f"{row['seconds']:.0f}"]
        cells += [f"{row[c]:.4f} m" if "corr" not in c else f"{row[c]:.2f}" for c in columns[1:]]
        print(f"| {log.stem} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
