"""Issue 4's acceptance: the filter's 2-D error at the end of 120 s GNSS outages vs uncalibrated.

For a few simulated drives with a yaw-rate bias and a tyre-pressure class off the placard,
each log is replayed through ``whonetd --replay LOG --fast --outage START:120 ...`` (the
command line, as a user runs it) twice: with the filter calibrating (``--model`` as given,
physics by default) and as uncalibrated odometry (``--no-calibrate --model none``). The last
fix inside each window is compared with the simulator's ground truth (rear-axle centre) at
the same time, as a 2-D distance and split along the true track (positive: ahead of the
car) and across it (positive: to its right). Prints a markdown table and writes the figures
as JSON.

    python tools/outage_study.py --out /tmp/outage-study
    python tools/outage_study.py --quick          # one short drive, one outage

Issue 9's check of a learned model on the car it was trained for (``--learned MANIFEST``):
every test drive of a whonet-sim corpus is replayed through the ``whonetd`` command line with
120 s outages (the first after 180 s of GNSS, then one every 180 s) with the filter alone
(``--model none``) and with ``--model``; the last fix inside each window is scored against
the truth: its 2-D error and its along-track part (projected on the true heading). It passes
when the mean |along-track| error is at least 30 % lower with the model and the mean 2-D
error not higher.

    python tools/outage_study.py --learned VAN/manifest.json --config whonetd/data/van.toml \
        --model van.onnx --out /tmp/van-study

It also reports each outage's distance error (what a distance correction changes), and with
``--exact-distance`` a third replay whose every second's distance is made the truth's by an
oracle in place of the model: the along-track error left then is what no distance
correction can remove.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import statistics
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from whonetd.config import load_config, packaged_config_path
from whonetd.core.fix import Fix
from whonetd.core.geodesy import WGS84, geodesic
from whonetd.core.layout import CORRECTOR_WHONET
from whonetd.core.odometry import OdometryStep
from whonetd.core.pipeline import Observer, Outage, Pipeline
from whonetd.core.window import ClosedSecond, grid_index
from whonetd.run.app import build_pipeline
from whonetd.run.cli import main as whonetd
from whonetd.shell.record import replay_config
from whonetd.shell.replay import LogFrames
from whonetd.sim import simulate, write_drive

OUTAGE_S = 120.0
REQUIRED_RATIO = 10.0


@dataclass(frozen=True)
class DrivePlan:
    """One simulated drive and where its outages start (s from the first frame)."""

    scenario: str
    seed: int
    yaw_bias_deg_s: float
    pressure_class: str
    duration_s: float
    outage_starts_s: tuple[float, ...]

    @property
    def name(self) -> str:
        """File stem of the drive's log."""
        return f"{self.scenario}-{self.seed}"


#: Five minutes of GNSS before the first outage, three before the second.
DRIVES = (
    DrivePlan("country", 1, 0.40, "A", 730.0, (300.0, 600.0)),
    DrivePlan("mixed", 2, -0.30, "E", 730.0, (300.0, 600.0)),
    DrivePlan("town", 3, 0.25, "D", 730.0, (300.0, 600.0)),
    DrivePlan("motorway", 4, -0.50, "B", 730.0, (300.0, 600.0)),
)
QUICK = (DrivePlan("country", 1, 0.40, "A", 305.0, (180.0,)),)

METHODS = {
    "filter": [],
    "uncalibrated": ["--no-calibrate", "--model", "none"],
}


@dataclass(frozen=True)
class OutageResult:
    """The end-of-outage error of one method in one window of one drive."""

    drive: str
    scenario: str
    seed: int
    yaw_bias_deg_s: float
    pressure_class: str
    outage_start_s: float
    outage_s: float
    method: str
    end_t_s: float
    end_error_2d_m: float
    end_along_track_m: float
    end_cross_track_m: float
    max_error_2d_m: float
    end_eph_m: float | None


def read_truth(csv: Path) -> dict[str, np.ndarray]:
    """The simulator's ground-truth CSV as columns."""
    data = np.genfromtxt(csv, delimiter=",", names=True)
    return {name: np.asarray(data[name]) for name in data.dtype.names or ()}


def error_m(truth: dict[str, np.ndarray], fix: dict[str, Any]) -> float:
    """2-D distance (m) of a TPV from the true rear-axle centre at the TPV's ``t``."""
    return error_parts_m(truth, fix)[0]


def error_parts_m(truth: dict[str, np.ndarray], fix: dict[str, Any]) -> tuple[float, float, float]:
    """(2-D, along-track, cross-track) error (m) of a TPV against the truth at its ``t``:
    along is positive ahead of the true rear axle, cross positive to its right."""
    lat = float(np.interp(fix["t"], truth["t"], truth["lat"]))
    lon = float(np.interp(fix["t"], truth["t"], truth["lon"]))
    track = np.interp(fix["t"], truth["t"], np.unwrap(np.radians(truth["track_deg"])))
    dist, az = geodesic(lat, lon, fix["lat"], fix["lon"])
    rel = np.radians(az) - track
    return dist, float(dist * np.cos(rel)), float(dist * np.sin(rel))


def replay(log: Path, jsonl: Path, config: Path, outages: Sequence[str], extra: list[str]) -> None:
    """``whonetd --replay LOG --fast`` in this process; raises if it does not exit 0."""
    argv = ["--config", str(config), "--replay", str(log), "--fast", "--output-jsonl", str(jsonl)]
    for window in outages:
        argv += ["--outage", window]
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        status = whonetd([*argv, *extra])
    if status != 0:
        raise RuntimeError(f"whonetd {' '.join(argv + extra)} exited {status}: {stderr.getvalue()}")


class ExactDistance(Observer):
    """An oracle in place of the model: each closed second's correction makes the distance
    the filter dead-reckons over it the truth's, so an outage run with it shows the best
    any distance correction (WhONet's kind) can do. The filter's heading is untouched."""

    name = CORRECTOR_WHONET
    seq_len = 1
    radius_m: float | None = None
    target = "calibrated"

    def __init__(self, truth: dict[str, np.ndarray]) -> None:
        self.truth = truth
        self.pipeline: Pipeline | None = None
        self._ds: dict[int, float] = {}  # raw odometry metres per second index
        self._next = 0.0

    def on_step(self, step: OdometryStep) -> None:
        """Bucket the odometry's raw displacement by the second its end lies in: second ``k``
        is ``(k - 1, k]`` s after the first frame, as :class:`ClosedSecond` counts, and closes
        when the first sample after it arrives, before that sample's own step."""
        assert self.pipeline is not None and self.pipeline.grid_t0 is not None
        k = grid_index(step.t, self.pipeline.grid_t0, 1.0)
        self._ds[k] = self._ds.get(k, 0.0) + step.ds_m

    def on_second(self, second: ClosedSecond, heading_deg: float) -> None:
        """The true distance of the second minus what the filter dead-reckoned over it."""
        assert self.pipeline is not None
        k = second.index
        true = np.interp([k - 1.0, k], self.truth["t"], self.truth["distance_m"])
        scale = self.pipeline.filter.wheel_scale
        self._next = float(true[1] - true[0]) - scale * self._ds.pop(k, 0.0)

    def correct(self, steps: np.ndarray) -> float:
        """The metres that make the second's distance exact."""
        return self._next


def replay_exact(
    log: Path, jsonl: Path, config: Path, starts: Sequence[float], truth: dict[str, np.ndarray]
) -> None:
    """The replay of :func:`replay` with :class:`ExactDistance` as the corrector, in process
    through the same pipeline (``whonetd`` has no oracle to load)."""
    oracle = ExactDistance(truth)
    outages = tuple(Outage(start, OUTAGE_S) for start in starts)
    cfg = replay_config(load_config(config))
    pipeline = build_pipeline(cfg, corrector=oracle, outages=outages, observer=oracle)
    oracle.pipeline = pipeline
    fixes: list[Fix] = []
    for msg in LogFrames(log):
        fixes += pipeline.feed(msg)
    fixes += pipeline.finish()
    jsonl.write_text("".join(json.dumps(f.tpv()) + "\n" for f in fixes), encoding="utf-8")


def study_drive(
    plan: DrivePlan, out: Path, config: Path, model: str | None, progress: tqdm | None = None
) -> list[OutageResult]:
    """Simulate one drive, replay it per method, score the end of every outage."""
    drive = simulate(
        plan.scenario,
        plan.duration_s,
        plan.seed,
        yaw_bias_deg_s=plan.yaw_bias_deg_s,
        pressure_class=plan.pressure_class,
    )
    log, csv = write_drive(drive, out / f"{plan.name}.asc")
    truth = read_truth(csv)
    windows = [f"{start:g}:{OUTAGE_S:g}" for start in plan.outage_starts_s]
    results = []
    for method, flags in METHODS.items():
        extra = list(flags)
        if method == "filter" and model is not None:
            extra += ["--model", model]
        jsonl = out / f"{plan.name}.{method}.jsonl"
        replay(log, jsonl, config, windows, extra)
        if progress is not None:
            progress.update()
        fixes = [json.loads(line) for line in jsonl.read_text().splitlines()]
        for start in plan.outage_starts_s:
            inside = [
                f for f in fixes if start <= f["t"] < start + OUTAGE_S and f.get("mode", 1) >= 2
            ]
            if not inside:
                raise RuntimeError(f"{log}: no fix inside the outage at {start} s ({method})")
            errors = [error_m(truth, f) for f in inside]
            end = inside[-1]
            _, along, cross = error_parts_m(truth, end)
            results.append(
                OutageResult(
                    drive=plan.name,
                    scenario=plan.scenario,
                    seed=plan.seed,
                    yaw_bias_deg_s=plan.yaw_bias_deg_s,
                    pressure_class=plan.pressure_class,
                    outage_start_s=start,
                    outage_s=OUTAGE_S,
                    method=method,
                    end_t_s=float(end["t"]),
                    end_error_2d_m=round(errors[-1], 3),
                    end_along_track_m=round(along, 3),
                    end_cross_track_m=round(cross, 3),
                    max_error_2d_m=round(max(errors), 3),
                    end_eph_m=end.get("eph"),
                )
            )
    return results


def ratios(results: list[OutageResult]) -> list[dict[str, Any]]:
    """One row per outage: filter vs uncalibrated end error and their ratio."""
    rows = []
    keyed = {(r.drive, r.outage_start_s, r.method): r for r in results}
    for (drive, start, method), res in keyed.items():
        if method != "filter":
            continue
        unc = keyed[(drive, start, "uncalibrated")]
        rows.append(
            {
                "drive": drive,
                "yaw_bias_deg_s": res.yaw_bias_deg_s,
                "pressure_class": res.pressure_class,
                "outage_start_s": start,
                "filter_end_error_m": res.end_error_2d_m,
                "filter_end_along_track_m": res.end_along_track_m,
                "filter_end_cross_track_m": res.end_cross_track_m,
                "uncalibrated_end_error_m": unc.end_error_2d_m,
                "ratio": round(unc.end_error_2d_m / max(res.end_error_2d_m, 1e-3), 2),
                "filter_end_eph_m": res.end_eph_m,
            }
        )
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table for the README."""
    lines = [
        "| drive | yaw bias (deg/s) | tyres | outage | filter end error 2-D (m) "
        "| along / across track (m) | uncalibrated end error (m) | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        start = row["outage_start_s"]
        lines.append(
            f"| {row['drive']} | {row['yaw_bias_deg_s']:+.2f} | {row['pressure_class']} "
            f"| {start:g}-{start + OUTAGE_S:g} s | {row['filter_end_error_m']:.1f} "
            f"| {row['filter_end_along_track_m']:+.1f} / {row['filter_end_cross_track_m']:+.1f} "
            f"| {row['uncalibrated_end_error_m']:.1f} | {row['ratio']:.1f}x |"
        )
    return "\n".join(lines)


def run(
    plans: Sequence[DrivePlan],
    out: Path,
    config: Path,
    model: str | None,
    show_progress: bool = False,
) -> dict[str, Any]:
    """The whole study: every drive, every method; the JSON-able report."""
    out.mkdir(parents=True, exist_ok=True)
    results: list[OutageResult] = []
    total = len(plans) * len(METHODS)
    with tqdm(total=total, desc="replays", unit="run", disable=not show_progress) as progress:
        for plan in plans:
            results += study_drive(plan, out, config, model, progress)
    rows = ratios(results)
    values = [row["ratio"] for row in rows]
    return {
        "outage_s": OUTAGE_S,
        "required_ratio": REQUIRED_RATIO,
        "min_ratio": min(values),
        "median_ratio": statistics.median(values),
        "passed": all(v >= REQUIRED_RATIO for v in values),
        "rows": rows,
        "results": [asdict(r) for r in results],
        "drives": [asdict(p) for p in plans],
    }


LEARNED_ALONG_REDUCTION = 0.30  # a learned model must cut the along-track end error by 30 %


def learned_study(
    manifest: Path,
    out: Path,
    config: Path,
    model: str,
    show_progress: bool = False,
    exact: bool = False,
) -> dict[str, Any]:
    """Filter alone vs filter + model on a corpus's test drives, 120 s outages through the CLI;
    with ``exact``, also the filter with :class:`ExactDistance` (the bound of the model's kind).
    """
    from whonetd.learn.holdout import GAP_S, WARMUP_S, windows

    doc = json.loads(manifest.read_text(encoding="utf-8"))
    drives = [f for f in doc["files"] if f["split"] == "test"]
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    methods = ("filter", "model", "exact") if exact else ("filter", "model")
    total = len(methods) * len(drives)
    with tqdm(total=total, desc="replays", unit="run", disable=not show_progress) as bar:
        for entry in drives:
            log = manifest.parent / entry["log"]
            starts = [o.start_s for o in windows(entry["duration_s"], OUTAGE_S, WARMUP_S, GAP_S)]
            if not starts:
                bar.update(len(methods))
                continue
            truth = read_truth(log.with_suffix(".csv"))
            ends: dict[str, list[dict[str, Any]]] = {}
            spans: dict[str, list[float]] = {}
            for method in methods:
                jsonl = out / f"{log.stem}.{method}.jsonl"
                if method == "exact":
                    replay_exact(log, jsonl, config, starts, truth)
                else:
                    outages = [f"{start:g}:{OUTAGE_S:g}" for start in starts]
                    flag = "none" if method == "filter" else model
                    replay(log, jsonl, config, outages, ["--model", flag])
                bar.update()
                fixes = [json.loads(line) for line in jsonl.read_text().splitlines()]
                inside = [
                    [f for f in fixes if start <= f["t"] < start + OUTAGE_S and f["mode"] >= 2]
                    for start in starts
                ]
                ends[method] = [window[-1] for window in inside]
                spans[method] = [distance_error_m(truth, window) for window in inside]
            for k, start in enumerate(starts):
                row: dict[str, Any] = {"drive": log.stem, "scenario": entry["scenario"]}
                row["outage_start_s"] = start
                for method in methods:
                    e2, along_m = end_and_along_m(truth, ends[method][k])
                    row[f"{method}_end_error_m"] = round(e2, 3)
                    row[f"{method}_along_track_m"] = round(along_m, 3)
                    row[f"{method}_distance_error_m"] = round(spans[method][k], 3)
                rows.append(row)
    if not rows:
        raise RuntimeError(f"{manifest}: no test drive long enough for a {OUTAGE_S:g} s outage")

    def mean(key: str) -> float:
        return float(np.mean([abs(r[key]) for r in rows]))

    along = {m: round(mean(f"{m}_along_track_m"), 3) for m in methods}
    end = {m: round(mean(f"{m}_end_error_m"), 3) for m in methods}
    dist = {m: round(mean(f"{m}_distance_error_m"), 3) for m in methods}
    signed = np.array([(r["filter_distance_error_m"], r["filter_along_track_m"]) for r in rows])
    corr = float(np.corrcoef(signed.T)[0, 1]) if len(rows) > 2 else math.nan
    reduction = 1.0 - along["model"] / along["filter"] if along["filter"] else 0.0
    return {
        "outage_s": OUTAGE_S,
        "manifest": str(manifest),
        "model": model,
        "windows": len(rows),
        "mean_abs_along_track_m": along,
        "mean_end_error_2d_m": end,
        "along_track_reduction": round(reduction, 4),
        "mean_abs_distance_error_m": dist,
        "filter_distance_along_track_correlation": round(corr, 3),
        "passed": reduction >= LEARNED_ALONG_REDUCTION and end["model"] <= end["filter"],
        "rows": rows,
    }


def distance_error_m(truth: dict[str, np.ndarray], fixes: list[dict[str, Any]]) -> float:
    """Distance the fixes travelled over the window minus the truth's (m, signed): what a
    distance correction (WhONet's output) can change, unlike the heading's share of the
    end error. Both paths are sums of 1 s chords between the window's first and last fix,
    each projected on the heading (``track``) at its middle. So reversing subtracts, and
    moves of the estimate that are not travel (a 10 Hz fix's jitter, the filter's
    corrections sideways or back and forth while the car stands) add next to nothing."""
    t = np.array([f["t"] for f in fixes])
    grid = np.arange(t[0], t[-1] + 1e-6, 1.0)
    if grid[-1] < t[-1] - 1e-6:
        grid = np.append(grid, t[-1])
    mid = 0.5 * (grid[:-1] + grid[1:])

    def path(ts: np.ndarray, lat: np.ndarray, lon: np.ndarray, track_deg: np.ndarray) -> float:
        la, lo = np.interp(grid, ts, lat), np.interp(grid, ts, lon)
        azimuth, _, chords = WGS84.inv(lo[:-1], la[:-1], lo[1:], la[1:])
        track = np.radians(track_deg)
        heading = np.arctan2(np.interp(mid, ts, np.sin(track)), np.interp(mid, ts, np.cos(track)))
        heading = np.where(np.isnan(heading), np.radians(azimuth), heading)  # no track: unsigned
        return float(np.sum(chords * np.cos(np.radians(azimuth) - heading)))

    columns = (np.array([f.get(k, math.nan) for f in fixes]) for k in ("lat", "lon", "track"))
    ours = path(t, *columns)
    return ours - path(truth["t"], truth["lat"], truth["lon"], truth["track_deg"])


def end_and_along_m(truth: dict[str, np.ndarray], fix: dict[str, Any]) -> tuple[float, float]:
    """2-D error of a TPV and its signed along-track part (on the true heading), m."""
    lat = float(np.interp(fix["t"], truth["t"], truth["lat"]))
    lon = float(np.interp(fix["t"], truth["t"], truth["lon"]))
    track = float(truth["track_deg"][int(np.argmin(np.abs(truth["t"] - fix["t"])))])
    dist, az = geodesic(lat, lon, fix["lat"], fix["lon"])
    return dist, dist * math.cos(math.radians(az - track))


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run the study, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outage-study"), help="work directory")
    parser.add_argument("--json", type=Path, help="report path (default OUT/outage_study.json)")
    parser.add_argument("--config", type=Path, default=packaged_config_path())
    parser.add_argument("--model", help="model for the filter run (default: none, physics)")
    parser.add_argument("--quick", action="store_true", help="one short drive, one outage")
    parser.add_argument(
        "--learned",
        type=Path,
        metavar="MANIFEST",
        help="filter alone vs --model on this corpus's test drives (120 s outages)",
    )
    parser.add_argument(
        "--exact-distance",
        action="store_true",
        help="with --learned: also replay with every second's distance made the truth's",
    )
    args = parser.parse_args(argv)
    model = args.model or "none"
    if args.learned is not None:
        learned = learned_study(
            args.learned, args.out, args.config, model, True, exact=args.exact_distance
        )
        path = args.json or args.out / "learned_study.json"
        path.write_text(json.dumps(learned, indent=2) + "\n", encoding="utf-8")
        a, e = learned["mean_abs_along_track_m"], learned["mean_end_error_2d_m"]
        print(
            f"{learned['windows']} outages of {OUTAGE_S:g} s: mean |along-track| end error "
            f"{a['model']:.2f} m with the model vs {a['filter']:.2f} m with the filter alone "
            f"({100 * learned['along_track_reduction']:.0f} % lower, required "
            f"{100 * LEARNED_ALONG_REDUCTION:.0f} %); 2-D {e['model']:.2f} vs {e['filter']:.2f} m: "
            f"{'PASS' if learned['passed'] else 'FAIL'}; figures in {path}"
        )
        d = learned["mean_abs_distance_error_m"]
        print(
            f"distance travelled in the outages (what the model corrects): mean |error| "
            f"{d['model']:.2f} m with the model vs {d['filter']:.2f} m alone; correlation of "
            f"the filter's distance error with its along-track end error "
            f"{learned['filter_distance_along_track_correlation']:.2f}"
        )
        if "exact" in a:
            print(
                f"every second's distance exact: mean |along-track| {a['exact']:.2f} m, 2-D "
                f"{e['exact']:.2f} m, distance error {d['exact']:.2f} m (the bound of any "
                f"distance correction)"
            )
        return 0 if learned["passed"] else 1
    report = run(QUICK if args.quick else DRIVES, args.out, args.config, model, True)
    path = args.json or args.out / "outage_study.json"
    path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(markdown(report["rows"]))
    print(
        f"\nmin ratio {report['min_ratio']:.1f}x, median {report['median_ratio']:.1f}x "
        f"(required {REQUIRED_RATIO:g}x): {'PASS' if report['passed'] else 'FAIL'}; "
        f"figures in {path}"
    )
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
