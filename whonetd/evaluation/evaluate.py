"""whonet-eval: the paper's evaluation protocol (section 3.5) on held-out logs.

Each log is cut into whole seconds through the daemon's own pipeline
(:func:`whonetd.learn.dataset.log_seconds`). The reference is the ground-truth CSV beside the log
(``LOG`` with ``.csv``, from whonet-sim) where there is one, else the log's own GNSS:

- truth: the reference displacement of a second is the difference of ``distance_m``
  (linearly interpolated) at its two boundaries; positions and headings at the boundaries
  are the CSV's ``lat``/``lon``/``track_deg``, interpolated the same way (the CSV's ``t``
  and the seconds' ``t_end`` both count from the log's first frame);
- GNSS: the antenna positions at the boundaries are moved back to the rear axle by
  ``antenna_forward_m`` along the filter's boundary headings; the reference displacement
  is the signed chord between them (:func:`whonetd.learn.labels.gnss_displacement` without
  the heading change, so not the trainer's arc-corrected label: the geodesic, its sign
  from the filter's mid-second heading).

The seconds are cut into non-overlapping sequences from the log's first whole second (10 s
for the challenging groups, else 30, 60, 120 and 180 s); a sequence with a missing, invalid
or reference-less second is skipped and counted. Per sequence and method, ``e`` = predicted
minus reference displacement of each second; CRSE, CTE, the distance travelled (sum of
|reference displacement|) and the 2-D error of the dead-reckoned end position follow
(:mod:`whonetd.evaluation.metrics`). Methods: ``physics`` (radius x rear rotation), ``calibrated``
(radius refitted on the 300 s of reference before the sequence) and ``whonet`` (physics plus
the model's correction, none while the model lacks ``seq_len`` seconds of history).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any, Final

from whonetd.config import Config, default_config_path, load_config
from whonetd.errors import ConfigError, LogError, WhonetError
from whonetd.evaluation.figures import FIGURES_SKIPPED, plots_available, write_figures
from whonetd.evaluation.reference import EvalLog, Manifests, dense_log, read_truth, truth_path
from whonetd.evaluation.report import markdown
from whonetd.evaluation.scoring import (
    CALIBRATION_WINDOW_S,
    HEADING_MODES,
    METHODS,
    MIN_FIT_ROTATION_RAD,
    LogSummary,
    SequenceResult,
    acceptance,
    aggregate,
    evaluate_log,
    whonet_corrections,
)
from whonetd.learn.cluster import Log, log_argument, log_name, log_stem, on_local_file
from whonetd.learn.export import utc_now_iso
from whonetd.learn.parallel import map_logs
from whonetd.run.args import Parser
from whonetd.shell.ratelimit import log_each_message_once

LOG = logging.getLogger(__name__)

EXIT_SETUP: Final = 2


def build_parser() -> argparse.ArgumentParser:
    """The command line of whonet-eval."""
    p = Parser(
        prog="whonet-eval",
        description="The WhONet paper's evaluation (CRSE, CTE, end-of-outage error) of the "
        "physics model, a calibrated physics model and WhONet on held-out CAN logs.",
    )
    p.add_argument(
        "--config", type=Path, help="whonetd config (default: /etc/whonetd or the packaged one)"
    )
    p.add_argument("--model", help="ONNX model (default: the config's), or 'none': no whonet rows")
    p.add_argument("--out", type=Path, required=True, help="directory for the report and figures")
    p.add_argument(
        "logs",
        type=log_argument,
        nargs="+",
        metavar="LOG",
        help="CAN logs to evaluate: paths or fsspec URLs",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="decode the logs on this Dask cluster (tcp://host:8786; fleet extra)",
    )
    p.add_argument(
        "--heading",
        choices=HEADING_MODES,
        default="debiased",
        help="dead-reckoning heading for the end error: the raw heading source less the gyro "
        "bias seen on the reference of the 300 s before (debiased, default) or raw",
    )
    p.add_argument("--jobs", type=int, default=1, help="processes reading logs (default 1)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _read_one(job: tuple[Log, Config, str]) -> EvalLog:
    """Cut one log into seconds and attach its reference (runs in worker processes too;
    a URL is copied to the machine that reads it, with its truth CSV)."""
    log, config, group = job
    return on_local_file(partial(_read_path, config=config, group=group, name=log_name(log)), log)


def _read_path(path: Path, *, config: Config, group: str, name: str) -> EvalLog:
    from whonetd.learn.dataset import log_seconds

    seconds = log_seconds(path, config)
    csv = truth_path(path)
    truth = read_truth(csv) if csv is not None else None
    return dense_log(
        seconds,
        truth,
        path=path if path.name == name else Path(name),
        group=group,
        antenna_forward_m=config.vehicle.antenna_forward_m,
    )


def _json_ready(value: Any) -> Any:
    """Replace non-finite floats by None so the report is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


def run(args: argparse.Namespace, argv: Sequence[str]) -> dict[str, Any]:
    """Evaluate the logs, write the report; return the report's JSON document."""
    from whonetd.shell.loaders import load_model

    config_path: Path = args.config or default_config_path()
    config = load_config(config_path)
    if args.jobs < 1:
        raise ConfigError(f"command line: --jobs {args.jobs}: must be >= 1")
    for log in args.logs:
        if isinstance(log, Path) and not log.is_file():
            raise LogError(f"{log}: no such log file")
    model_path: Path | None
    if args.model is None:
        model_path = config.model
    else:
        model_path = None if args.model == "none" else Path(args.model)
    corrector = None
    if model_path is not None:
        corrector = load_model(model_path, wheel_radius_m=config.vehicle.wheel_radius_m)
    physics_radius = corrector.radius_m if corrector is not None else None
    radius_from = "the model's sidecar" if physics_radius else f"{config_path} [vehicle]"
    physics_radius = physics_radius or config.vehicle.wheel_radius_m
    methods = list(METHODS) if corrector is not None else list(METHODS[:2])
    manifests = Manifests()
    jobs = [
        (log, config, manifests.group(log) if isinstance(log, Path) else log_stem(log))
        for log in args.logs
    ]
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{out}: cannot create the output directory: {err.strerror}") from None

    results: list[SequenceResult] = []
    summaries: list[LogSummary] = []
    reading = map_logs(
        _read_one,
        jobs,
        args.jobs,
        desc="whonet-eval",
        progress=not args.no_progress,
        scheduler=args.scheduler,
    )
    for log in reading:
        corrections = whonet_corrections(log, corrector) if corrector is not None else None
        target = corrector.target if corrector is not None else "physics"
        seqs, summary = evaluate_log(log, physics_radius, corrections, args.heading, target)
        results += seqs
        summaries.append(summary)
    rows = aggregate(results, methods)
    accept: dict[str, Any] = {}
    if corrector is not None:
        windowed = [r for r in results if r.calibrated]
        accept = acceptance(rows, aggregate(windowed, ["calibrated", "whonet_calibrated"]))
    references = sorted({s.reference for s in summaries})
    meta: dict[str, Any] = {
        "command": " ".join(["whonet-eval", *argv]),
        "created": utc_now_iso(),
        "config": str(config_path),
        "model": str(model_path) if model_path is not None else "none",
        "methods": methods,
        "physics_radius_m": physics_radius,
        "physics_radius_from": radius_from,
        "heading": args.heading,
        "references": ", ".join(
            f"{sum(s.reference == k for s in summaries)} {k}" for k in references
        ),
        "sequences_scored": len(results),
        "sequences_skipped": sum(c["skipped"] for s in summaries for c in s.sequences.values()),
        "definitions": {
            "error": "predicted minus reference displacement of each second, m",
            "crse": "sum over the sequence of |error| (equation 16)",
            "cte": "|sum over the sequence of error| (equation 17, as the tables print it)",
            "distance_m": "sum over the sequence of |reference displacement|",
            "end_error_2d_m": "distance between the dead-reckoned and the reference position "
            "at the end of the sequence, starting from the reference position and heading",
            "std": "population standard deviation over the sequences (equation 19)",
            "calibrated": f"radius least-squares fitted on the reference of the "
            f"{CALIBRATION_WINDOW_S} s before each sequence (physics radius with less than "
            f"{MIN_FIT_ROTATION_RAD:g} rad of wheel rotation there)",
            "whonet": "physics plus the model's correction; no correction for a second "
            "without seq_len closed valid seconds ending at it",
            "whonet_calibrated": "the model's correction on the calibrated odometry, as the "
            "daemon applies it: with the sidecar's target calibrated, a wheel scale "
            f"least-squares fitted on the reference less the correction of the "
            f"{CALIBRATION_WINDOW_S} s before each sequence times physics, plus the "
            "correction; with target physics, the whonet displacement times a wheel scale "
            "fitted on it (1 for the first sequence)",
            "skipped": "sequences with a missing or invalid second or one without reference",
        },
        "logs": [
            {
                "log": s.log,
                "group": s.group,
                "reference": s.reference,
                "seconds": s.seconds,
                "usable_seconds": s.usable_seconds,
                "sequences": {str(k): v for k, v in s.sequences.items()},
            }
            for s in summaries
        ],
    }
    if corrector is not None:
        meta["model_seq_len"] = int(corrector.seq_len)
        meta["model_target"] = corrector.target
    shown = methods
    figures: list[str] = []
    if not args.no_figures and results:
        if plots_available():
            figures = write_figures(out, results, shown)
        else:
            meta["figures_skipped"] = FIGURES_SKIPPED
            print(f"whonet-eval: {FIGURES_SKIPPED}", file=sys.stderr)
    meta["figures"] = figures
    document: dict[str, Any] = {"results": rows, "meta": meta}
    if accept:
        document["acceptance"] = accept
    document = _json_ready(document)
    (out / "report.json").write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")
    (out / "report.md").write_text(markdown(rows, meta, accept, figures), encoding="utf-8")
    return document


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: 0 on success, 2 with one line naming the file on a setup error."""
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING, format="whonet-eval: %(message)s")
    log_each_message_once()
    try:
        args = build_parser().parse_args(argv)
        document = run(args, argv)
    except WhonetError as err:
        print(f"whonet-eval: {err}", file=sys.stderr)
        return EXIT_SETUP
    except KeyboardInterrupt:
        return 130
    meta = document["meta"]
    print(
        f"whonet-eval: {len(meta['logs'])} logs, {meta['sequences_scored']} sequences "
        f"({meta['sequences_skipped']} skipped), {len(document['results'])} rows; "
        f"wrote {args.out / 'report.md'}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
