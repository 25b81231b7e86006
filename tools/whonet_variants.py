"""Train WhONet variants on one corpus and score each against the calibrated filter.

    python tools/whonet_variants.py --corpus DIR --out OUT [--variant NAME ...]

DIR is a ``whonet-sim --corpus`` directory. Each variant is one ``whonet-train`` run on the
corpus's train split (``--force``: a variant worse than the filter alone is kept, as the
point is to measure it) and one ``whonet-eval`` on its test split; the table printed (and
written to OUT/variants.md and OUT/variants.json) holds the ratios whonet-eval's
acceptance computes, ``whonet_calibrated`` over ``calibrated``: max CRSE at 10 s for the
six challenging scenarios and mean CRSE at 180 s for town, country and mixed. The
``truth`` variant learns from the simulator's true distances: no label can do better, so
it is the ceiling of what the network can learn from its inputs.

Every variant shares the protocol (``--epochs``, ``--patience``, training seed 0) so the
rows differ in the one thing each names. Several minutes per variant on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from whonetd.config import packaged_config_path
from whonetd.core.features import DIFFERENCES, NAMES, PRODUCTS
from whonetd.evaluation.evaluate import main as whonet_eval
from whonetd.learn.train import main as whonet_train
from whonetd.sim.routes import SCENARIOS

FEATURES = ["--features", ",".join(DIFFERENCES)]  # the three the rows call "named features"
TERMS = ["--features", ",".join(PRODUCTS)]  # and the tyre terms of the linear part
EVERY = ["--features", ",".join(NAMES)]  # and the sensors' drop-out terms
ONE_S = ["--label-seconds", "1"]  # per-second labels, the paper's (the default before)
FAST = ["--min-speed", "2"]  # leave the seconds near walking pace (residual_budget.py)
LINEAR = ["--linear", *TERMS]
SUM5 = ["--label-seconds", "5"]  # the default, named so the rows say what they measure

#: name -> (whonet-train options beyond the protocol, what the row shows)
VARIANTS: dict[str, tuple[list[str], str]] = {
    "gnss": (
        ["--labels", "gnss", *ONE_S],
        "GNSS labels per second, target calibrated, RNN 72, 5 steps",
    ),
    "rts": (["--labels", "rts", *ONE_S], "RTS-smoothed labels, same"),
    "truth": (["--labels", "truth", *ONE_S], "true distances as labels (the ceiling), same"),
    "paper": (["--arch", "paper"], "--arch paper (the seed's exact configuration)"),
    "features": (
        ["--labels", "gnss", *ONE_S, *FEATURES],
        "GNSS labels per second plus the named features (acceleration, axle and side differences)",
    ),
    "truth_features": (
        ["--labels", "truth", *ONE_S, *FEATURES],
        "true distances as labels, plus the named features (the ceiling with them)",
    ),
    "gnss_sum5": (
        ["--labels", "gnss", *SUM5],
        "GNSS labels summed over 5 s (--label-seconds 5; the default before the linear part)",
    ),
    "gnss_sum5_features": (
        ["--labels", "gnss", *SUM5, *FEATURES],
        "GNSS labels summed over 5 s, plus the named features",
    ),
    "gnss_sum5_fast": (
        ["--labels", "gnss", *SUM5, *FAST],
        "GNSS labels summed over 5 s, no correction where a wheel is below 2 m/s",
    ),
    "truth_fast": (
        ["--labels", "truth", *ONE_S, *FAST],
        "true distances as labels, no correction where a wheel is below 2 m/s (its ceiling)",
    ),
    "gnss_sum5_features_fast": (
        ["--labels", "gnss", *SUM5, *FEATURES, *FAST],
        "GNSS labels summed over 5 s, the named features, none below 2 m/s",
    ),
    "truth_features_fast": (
        ["--labels", "truth", *ONE_S, *FEATURES, *FAST],
        "true distances as labels, the named features, none below 2 m/s (their ceiling)",
    ),
    "gnss_sum5_linear": (
        ["--labels", "gnss", *SUM5, *LINEAR],
        "GNSS labels summed over 5 s, the linear part on every named feature (fitted at 2 m/s "
        "and up), the network on every window",
    ),
    "gnss_sum5_linear_fast": (
        ["--labels", "gnss", *SUM5, *LINEAR, *FAST],
        "the same, none below 2 m/s",
    ),
    "gnss_sum5_linear_only": (
        ["--labels", "gnss", *SUM5, *LINEAR, *FAST, "--epochs", "0"],
        "the same, the linear part alone (no epoch of the network)",
    ),
    "gnss_sum5_linear_dropout": (
        ["--labels", "gnss", *SUM5, "--linear", *EVERY],
        "GNSS labels summed over 5 s, the linear part on the tyre terms (at 2 m/s and up) and "
        "on the sensors' drop-out terms (on every window), the network on every window",
    ),
    "truth_linear": (
        ["--labels", "truth", *ONE_S, *LINEAR, *FAST],
        "true distances as labels, the linear part, none below 2 m/s (its ceiling)",
    ),
}
GROUPS = SCENARIOS  # the challenging six (10 s), then town, country, mixed (180 s)


def split(corpus: Path, name: str) -> list[str]:
    """The logs of one split of a whonet-sim corpus, from its manifest."""
    manifest = json.loads((corpus / "manifest.json").read_text(encoding="utf-8"))
    return [str(corpus / f["log"]) for f in manifest["files"] if f["split"] == name]


def run_quiet(entry: Any, argv: list[str]) -> None:
    """Run a console entry point in-process; its stderr is shown only when it fails."""
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        status = entry(argv)
    if status != 0:
        raise RuntimeError(f"{' '.join(argv[:4])} ... exited {status}: {stderr.getvalue()}")


def measure(name: str, corpus: Path, out: Path, args: argparse.Namespace) -> dict[str, float]:
    """Train variant ``name``, evaluate it, return ratio per group."""
    options, _ = VARIANTS[name]
    model = out / name / "whonet.onnx"
    config = str(args.config)
    train = ["--config", config, "-o", str(model), "--force", "--no-progress"]
    train += ["--epochs", str(args.epochs), "--patience", str(args.patience), "--seed", "0"]
    train += ["--workers", str(args.jobs), "--manifest", str(corpus / "manifest.json")]
    train += ["--features", "none", "--no-linear"]  # what the rows without them measured
    train += options  # last, so that a variant may override the protocol (--epochs 0)
    run_quiet(whonet_train, [*train, *split(corpus, "train")])
    report = out / name / "eval"
    evaluate = ["--config", config, "--model", str(model), "--out", str(report)]
    evaluate += ["--jobs", str(args.jobs), "--no-figures", "--no-progress"]
    run_quiet(whonet_eval, [*evaluate, *split(corpus, "test")])
    document = json.loads((report / "report.json").read_text(encoding="utf-8"))
    against = document["acceptance"]["whonet_calibrated_vs_calibrated"]
    return {group: float(a["ratio"]) for group, a in against.items() if a.get("ratio") is not None}


def table(results: dict[str, dict[str, float]]) -> str:
    """Markdown: one row per variant, one column per group."""
    lines = [
        "| variant | " + " | ".join(GROUPS) + " |",
        "|---|" + "---|" * len(GROUPS),
    ]
    for name, ratios in results.items():
        cells = [f"{ratios[g]:.2f}" if g in ratios else "-" for g in GROUPS]
        lines.append(f"| {VARIANTS[name][1]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Train and score each variant asked for; print and write the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", type=Path, required=True, help="whonet-sim corpus directory")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--variant", action="append", choices=sorted(VARIANTS))
    parser.add_argument("--config", type=Path, default=packaged_config_path())
    parser.add_argument("--epochs", type=int, default=15)
    parser.add_argument("--patience", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, float]] = {}
    for name in args.variant or list(VARIANTS):
        print(f"whonet_variants: {name} ...", file=sys.stderr, flush=True)
        results[name] = measure(name, args.corpus, args.out, args)
        (args.out / "variants.json").write_text(json.dumps(results, indent=1) + "\n")
    text = table(results)
    (args.out / "variants.md").write_text(text, encoding="utf-8")
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
