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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.config import Config, default_config_path, load_config
from whonetd.core.layout import FEATURES
from whonetd.core.window import correctable
from whonetd.errors import ConfigError, LogError, WhonetError
from whonetd.evaluation import metrics
from whonetd.evaluation.metrics import CHALLENGING_GROUPS, LONG_OUTAGES_S, STAT_KEYS
from whonetd.learn.cluster import Log, log_argument, log_name, log_stem, on_local_file
from whonetd.learn.export import utc_now_iso
from whonetd.learn.labels import fit_radius
from whonetd.learn.parallel import map_logs
from whonetd.run.args import Parser
from whonetd.sim.manifest import MANIFEST_NAME, Manifest, read_manifest

LOG = logging.getLogger(__name__)

EXIT_SETUP: Final = 2
METHODS: Final = ("physics", "calibrated", "whonet", "whonet_calibrated")
METHOD_TITLES: Final = {
    "physics": "Physics",
    "calibrated": "Calibrated",
    "whonet": "WhONet",
    "whonet_calibrated": "WhONet+cal",
}
MIN_FIT_TRAVEL_M: Final = 30.0  # corrected travel needed to refit WhONet's wheel scale
CALIBRATION_WINDOW_S: Final = 300  # reference seconds before a sequence the radius is fitted on
MIN_FIT_ROTATION_RAD: Final = 100.0  # rear-wheel rotation (about 30 m) needed to refit a radius
MIN_BIAS_SECONDS: Final = 30  # reference seconds needed to estimate the gyro bias for DR
TRUTH_HEADER_MAX_CHARS: Final = 4096  # a header line longer than this is no truth CSV
TRUTH_SLACK_S: Final = 1e-6  # a boundary this far outside the truth's time span still counts
BATCH: Final = 4096  # windows per onnxruntime call
LONG_GROUP_ORDER: Final = ("town", "country", "mixed")
HEADING_MODES: Final = ("debiased", "raw")
_TRUTH_NEEDED: Final = ("t", "lat", "lon", "track_deg", "distance_m")


# ---------------------------------------------------------------------------------------------
# one log, on a dense grid of whole seconds


@dataclass
class EvalLog:
    """One log on a gap-free grid of whole seconds, with its reference.

    Position ``p`` is the second ``(first_s - 1 + p, first_s + p]`` of the log (seconds
    since its first frame); seconds the pipeline did not close are ``present = False``.
    Per second (K,): ``features`` (K, 40) rad/s, ``rear_rad``, ``dpsi_rad`` (raw heading
    source, CCW), ``ref_m`` signed reference displacement (NaN unknown). Per boundary (K+1,):
    ``ref_lat``, ``ref_lon`` rear-axle reference position, ``ref_heading_deg`` (CW from north).
    """

    path: Path
    group: str
    reference: str  # "truth" or "gnss"
    first_s: int
    features: np.ndarray
    rear_rad: np.ndarray
    dpsi_rad: np.ndarray
    present: np.ndarray
    valid: np.ndarray
    ref_m: np.ndarray
    ref_lat: np.ndarray
    ref_lon: np.ndarray
    ref_heading_deg: np.ndarray

    def __len__(self) -> int:
        return len(self.rear_rad)

    @property
    def usable(self) -> np.ndarray:
        """Seconds that can be scored: closed, valid wheel data, finite reference."""
        return (
            self.present
            & self.valid
            & np.isfinite(self.ref_m)
            & np.isfinite(self.rear_rad)
            & np.isfinite(self.dpsi_rad)
            & np.isfinite(self.ref_lat[:-1])
            & np.isfinite(self.ref_lat[1:])
            & np.isfinite(self.ref_heading_deg[:-1])
        )

    @property
    def ref_dpsi_rad(self) -> np.ndarray:
        """The reference heading's CCW increment over each second (rad), NaN unknown."""
        return -np.radians(metrics.wrap_deg(np.diff(self.ref_heading_deg)))


def read_truth(path: Path) -> dict[str, np.ndarray]:
    """whonet-sim's ground-truth CSV as columns; LogError naming the file on a bad one."""
    try:
        with path.open(encoding="utf-8") as fh:
            header = [h.strip() for h in fh.readline().split(",")]
            missing = [c for c in _TRUTH_NEEDED if c not in header]
            if missing:
                raise LogError(f"{path}: ground truth lacks column(s) {', '.join(missing)}")
            data = np.loadtxt(fh, delimiter=",", ndmin=2, dtype=np.float64)
    except OSError as err:
        raise LogError(f"{path}: cannot read ground truth: {err.strerror or err}") from None
    except ValueError as err:
        raise LogError(f"{path}: bad ground-truth row: {err}") from None
    if data.shape[0] < 2 or data.shape[1] != len(header):
        raise LogError(f"{path}: ground truth needs >= 2 rows of {len(header)} columns")
    cols = {name: data[:, i] for i, name in enumerate(header)}
    if np.any(np.diff(cols["t"]) <= 0):
        raise LogError(f"{path}: ground-truth t is not increasing")
    return cols


def truth_path(log: Path) -> Path | None:
    """The ground-truth CSV beside a log (``LOG`` with ``.csv``), None when absent.

    Recognised by its header (``t,lat,lon,track_deg,speed_mps,distance_m``), never by the
    name alone: a python-can CSV log beside ``drive.blf`` is another log, not the truth.
    """
    csv = log.with_suffix(".csv")
    if csv == log or not csv.is_file():
        return None
    try:
        with csv.open(encoding="utf-8", errors="replace") as fh:
            header = [h.strip() for h in fh.readline(TRUTH_HEADER_MAX_CHARS).split(",")]
    except OSError:
        return None
    return csv if all(column in header for column in _TRUTH_NEEDED) else None


def _interp_heading(t: np.ndarray, track_deg: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Headings (deg CW) interpolated along the shorter arc at times ``at``."""
    unwrapped = np.degrees(np.unwrap(np.radians(track_deg)))
    return np.interp(at, t, unwrapped) % 360.0


def dense_log(
    seconds: Any,
    truth: dict[str, np.ndarray] | None,
    *,
    path: Path,
    group: str,
    antenna_forward_m: float,
) -> EvalLog:
    """Put a :class:`~whonetd.learn.dataset.LogSeconds` and its reference on a dense second grid."""
    from whonetd.core.geodesy import WGS84
    from whonetd.learn.labels import gnss_displacement

    idx = np.asarray(seconds.t_end, dtype=np.float64).round().astype(np.int64)
    n = int(idx[-1] - idx[0] + 1) if len(idx) else 0
    first = int(idx[0]) if len(idx) else 1
    pos = idx - first
    present = np.zeros(n, dtype=bool)
    present[pos] = True

    def spread(values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        out = np.full((n, *np.shape(values)[1:]), fill, dtype=np.float64)
        out[pos] = values
        return out

    features = np.zeros((n, np.shape(seconds.features)[1] if len(idx) else FEATURES), np.float32)
    features[pos] = seconds.features
    valid = np.zeros(n, dtype=bool)
    valid[pos] = np.asarray(seconds.valid, dtype=bool)
    rear = spread(np.asarray(seconds.rear_rad))
    dpsi = spread(np.asarray(seconds.dpsi_rad))
    boundaries = first - 1.0 + np.arange(n + 1)
    if truth is not None:
        t = truth["t"]
        inside = (boundaries >= t[0] - TRUTH_SLACK_S) & (boundaries <= t[-1] + TRUTH_SLACK_S)
        dist = np.where(inside, np.interp(boundaries, t, truth["distance_m"]), np.nan)
        lat = np.where(inside, np.interp(boundaries, t, truth["lat"]), np.nan)
        lon = np.where(inside, np.interp(boundaries, t, truth["lon"]), np.nan)
        heading = np.where(inside, _interp_heading(t, truth["track_deg"], boundaries), np.nan)
        ref_m = np.diff(dist)
        kind = "truth"
    else:
        # GNSS boundary k is the end of second k-1 and the start of second k
        glat = np.full(n + 1, np.nan)
        glon = np.full(n + 1, np.nan)
        if len(idx):
            glat[0], glon[0] = seconds.gnss_lat[0], seconds.gnss_lon[0]
            glat[pos + 1] = seconds.gnss_lat[1:]
            glon[pos + 1] = seconds.gnss_lon[1:]  # after a gap a start boundary stays NaN
        mid = spread(np.asarray(seconds.heading_deg))
        ref_m = gnss_displacement(glat, glon, mid)
        half = np.degrees(dpsi) / 2.0  # the filter's heading turns by -dpsi (CW degrees)
        start_h = (mid + half) % 360.0
        end_h = (mid - half) % 360.0
        heading = np.full(n + 1, np.nan)
        heading[1:] = end_h
        heading[:-1] = np.where(np.isfinite(start_h), start_h, heading[:-1])
        lat, lon = glat.copy(), glon.copy()
        ok = np.isfinite(glat) & np.isfinite(glon) & np.isfinite(heading)
        if ok.any() and antenna_forward_m != 0.0:
            back = (heading[ok] + 180.0) % 360.0
            lon_ok, lat_ok, _ = WGS84.fwd(
                glon[ok], glat[ok], back, np.full(int(ok.sum()), antenna_forward_m)
            )
            lat[ok], lon[ok] = lat_ok, lon_ok
        kind = "gnss"
    return EvalLog(
        path=path,
        group=group,
        reference=kind,
        first_s=first,
        features=features,
        rear_rad=rear,
        dpsi_rad=dpsi,
        present=present,
        valid=valid,
        ref_m=ref_m,
        ref_lat=lat,
        ref_lon=lon,
        ref_heading_deg=heading,
    )


# ---------------------------------------------------------------------------------------------
# groups from manifests


class Manifests:
    """Scenario of a log from a whonet-sim ``manifest.json`` in its folder or the one above."""

    def __init__(self) -> None:
        self._cache: dict[Path, Manifest] = {}

    def group(self, log: Path) -> str:
        """The log's scenario in the nearest manifest listing it, else its file name stem."""
        resolved = log.resolve()
        for folder in (resolved.parent, resolved.parent.parent):
            path = folder / MANIFEST_NAME
            if path.is_file():
                if path not in self._cache:
                    self._cache[path] = read_manifest(path)
                scenario = self._cache[path].scenario(resolved)
                if scenario is not None:
                    return scenario
        return log.stem


# ---------------------------------------------------------------------------------------------
# methods and sequences


def whonet_corrections(log: EvalLog, corrector: Any) -> np.ndarray:
    """The model's correction of each second (m); 0 without ``seq_len`` valid seconds of history.

    A second is corrected when :func:`whonetd.core.window.correctable` says so (it and the
    ``seq_len - 1`` seconds before it closed with valid wheel data), the rule the trainer
    and the daemon use; other seconds (the start of a log, after a gap) get no correction.
    """
    n, seq = len(log), int(corrector.seq_len)
    out = np.zeros(n, dtype=np.float64)
    ok = log.present & log.valid & np.isfinite(log.features).all(axis=1)
    ends = np.flatnonzero(correctable(ok, seq))
    offsets = np.arange(-seq + 1, 1)
    for start in range(0, len(ends), BATCH):
        chunk = ends[start : start + BATCH]
        x = log.features[chunk[:, None] + offsets[None, :]].astype(np.float32)
        out[chunk] = corrector.correct_batch(x).astype(np.float64)
    out[~np.isfinite(out)] = 0.0
    return out


@dataclass
class SequenceResult:
    """One scored sequence: per-method per-second predictions and the metrics derived."""

    log: str
    group: str
    outage_s: int
    start_s: float  # seconds since the log's first frame at the sequence start
    ref_m: np.ndarray  # (L,) reference displacement
    ref_path: np.ndarray  # (L+1, 2) reference east/north from the start position, m
    heading0_deg: float
    dpsi_rad: np.ndarray  # (L,) heading increments used for dead reckoning (all methods)
    predicted_m: dict[str, np.ndarray]
    radius_m: dict[str, float]
    distance_m: float = 0.0
    crse: dict[str, float] = field(default_factory=dict)
    cte: dict[str, float] = field(default_factory=dict)
    end_error_m: dict[str, float] = field(default_factory=dict)

    def errors(self, method: str) -> np.ndarray:
        """Per-second error, predicted minus reference (m)."""
        return self.predicted_m[method] - self.ref_m

    def path(self, method: str) -> np.ndarray:
        """Dead-reckoned east/north of the method from the reference start (m), (L+1, 2)."""
        return metrics.dead_reckon(
            self.predicted_m[method], self.dpsi_rad, self.heading0_deg, tuple(self.ref_path[0])
        )


def _local_path(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """East/north metres of every point from the first one, along WGS84 geodesics."""
    from whonetd.core.geodesy import WGS84

    az, _, dist = WGS84.inv(np.full(len(lat), lon[0]), np.full(len(lat), lat[0]), lon, lat)
    az = np.radians(np.asarray(az))
    dist = np.asarray(dist)
    return np.stack([dist * np.sin(az), dist * np.cos(az)], axis=1)


@dataclass
class LogSummary:
    """What happened to one log, for the report's metadata."""

    log: str
    group: str
    reference: str
    seconds: int
    usable_seconds: int
    sequences: dict[int, dict[str, int]]


def evaluate_log(
    log: EvalLog,
    physics_radius_m: float,
    corrections: np.ndarray | None,
    heading: str = "debiased",
    target: str = "physics",
) -> tuple[list[SequenceResult], LogSummary]:
    """Score every sequence of one log with each method (whonet only with ``corrections``)."""
    usable = log.usable
    ref_dpsi = log.ref_dpsi_rad
    results: list[SequenceResult] = []
    counts: dict[int, dict[str, int]] = {}
    for length in metrics.outage_lengths(log.group):
        evaluated = skipped = 0
        for s in metrics.sequence_starts(len(log), length):
            span = slice(s, s + length)
            if not usable[span].all():
                skipped += 1
                continue
            evaluated += 1
            results.append(
                _score(
                    log, s, length, usable, ref_dpsi, physics_radius_m, corrections, heading, target
                )
            )
        counts[length] = {"evaluated": evaluated, "skipped": skipped}
    summary = LogSummary(
        log=str(log.path),
        group=log.group,
        reference=log.reference,
        seconds=int(log.present.sum()),
        usable_seconds=int(usable.sum()),
        sequences=counts,
    )
    return results, summary


def _score(
    log: EvalLog,
    s: int,
    length: int,
    usable: np.ndarray,
    ref_dpsi: np.ndarray,
    physics_radius_m: float,
    corrections: np.ndarray | None,
    heading: str,
    target: str = "physics",
) -> SequenceResult:
    """Metrics of the sequence starting at grid position ``s``."""
    span = slice(s, s + length)
    before = slice(max(0, s - CALIBRATION_WINDOW_S), s)
    fit = usable[before]
    radius = fit_radius(
        log.ref_m[before][fit], log.rear_rad[before][fit], min_rotation_rad=MIN_FIT_ROTATION_RAD
    )
    rear = log.rear_rad[span]
    predicted = {
        "physics": physics_radius_m * rear,
        "calibrated": (radius or physics_radius_m) * rear,
    }
    radii = {"physics": physics_radius_m, "calibrated": radius or physics_radius_m}
    if corrections is not None:
        corrected = physics_radius_m * log.rear_rad + corrections
        predicted["whonet"] = corrected[span]
        radii["whonet"] = physics_radius_m
        if target == "calibrated":
            # the filter calibrates its scale on what the correction leaves to the wheels
            physics = physics_radius_m * log.rear_rad
            scale = fit_radius(
                log.ref_m[before][fit] - corrections[before][fit],
                physics[before][fit],
                min_rotation_rad=MIN_FIT_TRAVEL_M,
            )
            predicted["whonet_calibrated"] = (scale or 1.0) * physics[span] + corrections[span]
        else:
            scale = fit_radius(
                log.ref_m[before][fit], corrected[before][fit], min_rotation_rad=MIN_FIT_TRAVEL_M
            )
            predicted["whonet_calibrated"] = (scale or 1.0) * corrected[span]
        radii["whonet_calibrated"] = (scale or 1.0) * physics_radius_m
    dpsi = log.dpsi_rad[span].copy()
    if heading == "debiased":
        known = fit & np.isfinite(ref_dpsi[before])
        if known.sum() >= MIN_BIAS_SECONDS:
            dpsi -= float(np.mean(log.dpsi_rad[before][known] - ref_dpsi[before][known]))
    ref = log.ref_m[span]
    result = SequenceResult(
        log=str(log.path),
        group=log.group,
        outage_s=length,
        start_s=float(log.first_s - 1 + s),
        ref_m=ref,
        ref_path=_local_path(log.ref_lat[s : s + length + 1], log.ref_lon[s : s + length + 1]),
        heading0_deg=float(log.ref_heading_deg[s]),
        dpsi_rad=dpsi,
        predicted_m=predicted,
        radius_m=radii,
        distance_m=float(np.sum(np.abs(ref))),
    )
    for method in predicted:
        e = result.errors(method)
        result.crse[method] = metrics.crse(e)
        result.cte[method] = metrics.cte(e)
        end = result.path(method)[-1]
        result.end_error_m[method] = float(np.hypot(*(end - result.ref_path[-1])))
    return result


def group_order(groups: Iterable[str]) -> list[str]:
    """Challenging groups in the paper's order, then town, country, mixed, then the rest."""
    known = (*CHALLENGING_GROUPS, *LONG_GROUP_ORDER)
    present = set(groups)
    return [g for g in known if g in present] + sorted(present - set(known))


def aggregate(results: Sequence[SequenceResult], methods: Sequence[str]) -> list[dict[str, Any]]:
    """The contract's rows: one per group, outage length and method with its STATS."""
    rows: list[dict[str, Any]] = []
    by_key: dict[tuple[str, int], list[SequenceResult]] = {}
    for r in results:
        by_key.setdefault((r.group, r.outage_s), []).append(r)
    for group in group_order(g for g, _ in by_key):
        for outage in sorted(o for g, o in by_key if g == group):
            seqs = by_key[(group, outage)]
            for method in methods:
                rows.append(
                    {
                        "group": group,
                        "outage_s": int(outage),
                        "method": method,
                        "sequences": len(seqs),
                        "distance_m": metrics.stats([r.distance_m for r in seqs]),
                        "crse": metrics.stats([r.crse[method] for r in seqs]),
                        "cte": metrics.stats([r.cte[method] for r in seqs]),
                        "end_error_2d_m": metrics.stats([r.end_error_m[method] for r in seqs]),
                    }
                )
    return rows


def acceptance(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """How much the model helps, when there are whonet rows.

    Per group with 180 s sequences: WhONet's mean CRSE over physics' (pass at most 0.3); per
    challenging group: WhONet's max CRSE against physics' (pass when lower).
    """
    table = {(r["group"], r["outage_s"], r["method"]): r for r in rows}
    long_groups: dict[str, Any] = {}
    challenging: dict[str, Any] = {}
    for (group, outage, method), row in table.items():
        if method != "whonet":
            continue
        phys = table[(group, outage, "physics")]
        if outage == max(LONG_OUTAGES_S) and group not in CHALLENGING_GROUPS:
            ratio = row["crse"]["mean"] / phys["crse"]["mean"] if phys["crse"]["mean"] else None
            long_groups[group] = {
                "sequences": row["sequences"],
                "whonet_mean_crse": row["crse"]["mean"],
                "physics_mean_crse": phys["crse"]["mean"],
                "ratio": ratio,
                "pass": ratio is not None and ratio <= 0.3,
            }
            cal = table.get((group, outage, "whonet_calibrated"))
            if cal is not None and phys["crse"]["mean"]:
                long_groups[group]["whonet_calibrated_ratio"] = (
                    cal["crse"]["mean"] / phys["crse"]["mean"]
                )
        if group in CHALLENGING_GROUPS:
            challenging[group] = {
                "outage_s": outage,
                "sequences": row["sequences"],
                "whonet_max_crse": row["crse"]["max"],
                "physics_max_crse": phys["crse"]["max"],
                "pass": row["crse"]["max"] < phys["crse"]["max"],
            }
            cal = table.get((group, outage, "whonet_calibrated"))
            if cal is not None:
                challenging[group]["whonet_calibrated_max_crse"] = cal["crse"]["max"]
    return {
        "mean_crse_180s_ratio": long_groups,
        "challenging_max_crse": challenging,
        "whonet_calibrated_vs_calibrated": learned_vs_calibrated(table),
    }


#: Issue 9's targets: WhONet on the calibrated odometry against the calibration alone.
CALIBRATED_TARGET_RATIO: Final = 0.7


def learned_vs_calibrated(table: dict[tuple[str, int, str], dict[str, Any]]) -> dict[str, Any]:
    """``whonet_calibrated`` over ``calibrated``: mean CRSE at 180 s per long group, max CRSE
    per challenging group (10 s); each passes at <= 0.7."""
    out: dict[str, Any] = {}
    for (group, outage, method), row in table.items():
        if method != "whonet_calibrated":
            continue
        cal = table[(group, outage, "calibrated")]
        if group in CHALLENGING_GROUPS:
            stat = "max"
        elif outage == max(LONG_OUTAGES_S):
            stat = "mean"
        else:
            continue
        ratio = row["crse"][stat] / cal["crse"][stat] if cal["crse"][stat] else None
        out[group] = {
            "outage_s": outage,
            "stat": stat,
            "sequences": row["sequences"],
            "whonet_calibrated_crse": row["crse"][stat],
            "calibrated_crse": cal["crse"][stat],
            "ratio": ratio,
            "pass": ratio is not None and ratio <= CALIBRATED_TARGET_RATIO,
        }
    return out


# ---------------------------------------------------------------------------------------------
# report: markdown and figures


def _f(value: float | None, digits: int = 2) -> str:
    """A number for a table cell; a dash for None."""
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def markdown(
    rows: Sequence[dict[str, Any]],
    meta: dict[str, Any],
    accept: dict[str, Any],
    figures: Sequence[str],
) -> str:
    """The report in the layout of the paper's Tables 4-9 and A8-A15."""
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    methods = methods or list(METHODS[:2])
    table = {(r["group"], r["outage_s"], r["method"]): r for r in rows}
    keys = sorted({(r["group"], r["outage_s"]) for r in rows}, key=lambda k: (0, k))
    order = {g: i for i, g in enumerate(group_order(g for g, _ in keys))}
    keys.sort(key=lambda k: (order[k[0]], k[1]))
    lines = [
        "# whonet-eval report",
        "",
        f"Command: `{_short_command(meta['command'], [g['log'] for g in meta['logs']])}`",
        "",
        f"- config: `{meta['config']}`; model: `{meta['model']}`"
        f" (physics radius {meta['physics_radius_m']:.4f} m, from {meta['physics_radius_from']})",
        f"- logs: {len(meta['logs'])} ({meta['references']}); sequences scored: "
        f"{meta['sequences_scored']}, skipped: {meta['sequences_skipped']}",
        f"- dead-reckoning heading for the end error: {meta['heading']}",
        "",
        "Position estimation error (m) per test sequence: CTE = |sum of e|, CRSE = sum of |e|,",
        "e = predicted minus reference displacement of each second; total distance travelled =",
        "sum of |reference displacement| per sequence; sigma is the population std (eq. 19).",
        "",
    ]
    head_cte = " | ".join(f"CTE {METHOD_TITLES[m]}" for m in methods)
    head_crse = " | ".join(f"CRSE {METHOD_TITLES[m]}" for m in methods)
    for group, outage in keys:
        lines += [
            f"## {group}: {outage} s outages",
            "",
            f"| Metric | {head_cte} | {head_crse} | Total distance travelled (m) | Sequences |",
            "|---" * (3 + 2 * len(methods)) + "|",
        ]
        first = table[(group, outage, methods[0])]
        for stat, label in zip(STAT_KEYS, ("Max", "Min", "μ", "σ"), strict=True):
            ctes = " | ".join(_f(table[(group, outage, m)]["cte"][stat]) for m in methods)
            crses = " | ".join(_f(table[(group, outage, m)]["crse"][stat]) for m in methods)
            seqs = str(first["sequences"]) if stat == "max" else ""
            lines.append(
                f"| {label} | {ctes} | {crses} | {_f(first['distance_m'][stat], 0)} | {seqs} |"
            )
        lines.append("")
    lines += [
        "## 2-D horizontal position error at the end of the outage (m)",
        "",
        "| Group | Outage (s) | Sequences | "
        + " | ".join(f"μ {METHOD_TITLES[m]}" for m in methods)
        + " | "
        + " | ".join(f"Max {METHOD_TITLES[m]}" for m in methods)
        + " |",
        "|---" * (3 + 2 * len(methods)) + "|",
    ]
    for group, outage in keys:
        means = " | ".join(_f(table[(group, outage, m)]["end_error_2d_m"]["mean"]) for m in methods)
        maxes = " | ".join(_f(table[(group, outage, m)]["end_error_2d_m"]["max"]) for m in methods)
        n = table[(group, outage, methods[0])]["sequences"]
        lines.append(f"| {group} | {outage} | {n} | {means} | {maxes} |")
    lines.append("")
    if "whonet" in methods:
        lines += [
            "## WhONet's error reduction against the physics model (%)",
            "",
            "| Group | Outage (s) | μ CRSE | Max CRSE | μ CTE | Max CTE | μ end error "
            "| WhONet+cal: μ CRSE | Max CRSE |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for group, outage in keys:
            w, p = table[(group, outage, "whonet")], table[(group, outage, "physics")]
            cells = [
                metrics.reduction_percent(w[k][s], p[k][s])
                for k, s in (
                    ("crse", "mean"),
                    ("crse", "max"),
                    ("cte", "mean"),
                    ("cte", "max"),
                    ("end_error_2d_m", "mean"),
                )
            ]
            cal = table.get((group, outage, "whonet_calibrated"))
            cells += [
                metrics.reduction_percent(cal["crse"][s], p["crse"][s]) if cal else None
                for s in ("mean", "max")
            ]
            lines.append(f"| {group} | {outage} | " + " | ".join(_f(c, 0) for c in cells) + " |")
        lines += ["", "## Does the model help? Ratios against the odometry alone", ""]
        lines += _acceptance_lines(accept)
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{name}]({name})" for name in figures]
        lines.append("")
    return "\n".join(lines) + "\n"


def _short_command(command: str, logs: Sequence[str], keep: int = 4) -> str:
    """The command line with a long list of logs cut down (report.json keeps it whole)."""
    if len(logs) <= keep + 1:
        return command
    names, seen, words = set(logs), 0, []
    for word in command.split(" "):
        if word in names:
            seen += 1
            if seen > keep:
                continue
        words.append(word)
    return " ".join([*words, f"... ({len(logs)} logs)"])


def _acceptance_lines(accept: dict[str, Any]) -> list[str]:
    """The acceptance checks as small tables."""
    lines = [
        "WhONet on the calibrated odometry over the calibration alone, as the daemon runs "
        "(mean CRSE at 180 s, max CRSE at 10 s; pass when the ratio is at most "
        f"{CALIBRATED_TARGET_RATIO:g}, the model removing at least "
        f"{100 * (1 - CALIBRATED_TARGET_RATIO):.0f} % of what calibration leaves):",
        "",
        "| Group | Outage (s) | Statistic | Sequences | CRSE WhONet+cal | CRSE Calibrated "
        "| Ratio | Pass |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for group, a in accept.get("whonet_calibrated_vs_calibrated", {}).items():
        lines.append(
            f"| {group} | {a['outage_s']} | {a['stat']} | {a['sequences']} "
            f"| {_f(a['whonet_calibrated_crse'])} | {_f(a['calibrated_crse'])} "
            f"| {_f(a['ratio'])} | {'yes' if a['pass'] else 'no'} |"
        )
    lines += [
        "",
        "WhONet's mean CRSE at 180 s over the physics model's (pass when at most 0.30, a "
        "reduction of 70 % or more; the paper reports up to 93 % after 180 s):",
        "",
        "| Group | Sequences | μ CRSE WhONet | μ CRSE Physics | Ratio | Pass | Ratio WhONet+cal |",
        "|---|---|---|---|---|---|---|",
    ]
    for group, a in accept["mean_crse_180s_ratio"].items():
        lines.append(
            f"| {group} | {a['sequences']} | {_f(a['whonet_mean_crse'])} | "
            f"{_f(a['physics_mean_crse'])} | {_f(a['ratio'])} | {'yes' if a['pass'] else 'no'} "
            f"| {_f(a.get('whonet_calibrated_ratio'))} |"
        )
    lines += [
        "",
        "WhONet's max CRSE in each challenging scenario against the physics model's "
        "(target: lower):",
        "",
        "| Group | Outage (s) | Sequences | Max CRSE WhONet | Max CRSE Physics | Pass "
        "| Max CRSE WhONet+cal |",
        "|---|---|---|---|---|---|---|",
    ]
    for group, a in accept["challenging_max_crse"].items():
        lines.append(
            f"| {group} | {a['outage_s']} | {a['sequences']} | {_f(a['whonet_max_crse'])} | "
            f"{_f(a['physics_max_crse'])} | {'yes' if a['pass'] else 'no'} "
            f"| {_f(a.get('whonet_calibrated_max_crse'))} |"
        )
    lines.append("")
    return lines


_COLOURS: Final = {
    "physics": "tab:red",
    "calibrated": "tab:orange",
    "whonet": "tab:blue",
    "whonet_calibrated": "tab:green",
}
_STYLES: Final = {"physics": "--", "calibrated": "-.", "whonet": "-", "whonet_calibrated": ":"}


#: The one line whonet-eval says when it writes the report without figures.
FIGURES_SKIPPED: Final = (
    "figures skipped: matplotlib is not installed (pip install 'whonetd[plots]')"
)


def plots_available() -> bool:
    """Whether matplotlib (the ``plots`` extra) can be imported."""
    try:
        import matplotlib  # noqa: F401 - only probing that the extra is installed
    except ImportError:
        return False
    return True


def write_figures(
    out: Path, results: Sequence[SequenceResult], methods: Sequence[str]
) -> list[str]:
    """PNG figures like the paper's: growth of CRSE/CTE, bar summaries, sample trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []
    by_key: dict[tuple[str, int], list[SequenceResult]] = {}
    for r in results:
        by_key.setdefault((r.group, r.outage_s), []).append(r)
    groups = group_order(g for g, _ in by_key)

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)

    # Figures 5-13: mean CRSE and CTE growing over the outage
    for group in groups:
        for outage in sorted(o for g, o in by_key if g == group):
            seqs = by_key[(group, outage)]
            fig, axes = plt.subplots(1, 2, figsize=(10, 4))
            t = np.arange(1, outage + 1)
            for method in methods:
                crse = np.mean([metrics.crse_curve(r.errors(method)) for r in seqs], axis=0)
                cte = np.mean([metrics.cte_curve(r.errors(method)) for r in seqs], axis=0)
                colour = _COLOURS[method]
                axes[0].plot(t, crse, color=colour, label=METHOD_TITLES[method])
                axes[1].plot(t, cte, color=colour, label=METHOD_TITLES[method])
            for ax, what in zip(axes, ("mean CRSE (m)", "mean CTE (m)"), strict=True):
                ax.set_xlabel("time into the outage (s)")
                ax.set_ylabel(what)
                ax.grid(alpha=0.3)
                ax.legend()
            fig.suptitle(f"{group}: {outage} s outages ({len(seqs)} sequences)")
            save(fig, f"growth_{group}_{outage}s.png")
    # Figures 4-12: per outage length, the mean (and for 10 s the max) CRSE and CTE per group
    for outage in sorted({o for _, o in by_key}):
        gs = [g for g in groups if (g, outage) in by_key]
        stat = "max" if outage == 10 else "mean"
        fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(gs) + 4), 4))
        width = 0.8 / len(methods)
        x = np.arange(len(gs))
        for i, method in enumerate(methods):
            for ax, metric in zip(axes, ("crse", "cte"), strict=True):
                values = []
                for g in gs:
                    per_seq = [getattr(r, metric)[method] for r in by_key[(g, outage)]]
                    values.append(metrics.stats(per_seq)[stat])
                ax.bar(
                    x + (i - (len(methods) - 1) / 2) * width,
                    values,
                    width,
                    color=_COLOURS[method],
                    label=METHOD_TITLES[method],
                )
        for ax, metric in zip(axes, ("CRSE", "CTE"), strict=True):
            ax.set_xticks(x, gs, rotation=30, ha="right")
            ax.set_ylabel(f"{stat} {metric} (m)")
            ax.grid(axis="y", alpha=0.3)
            ax.legend()
        fig.suptitle(f"{stat} CRSE and CTE per group, {outage} s outages")
        save(fig, f"{stat}_crse_cte_{outage}s.png")
    # Figure 14: a sample trajectory per group (its longest sequence, longest outage)
    for group in groups:
        outage = max(o for g, o in by_key if g == group)
        sample = max(by_key[(group, outage)], key=lambda r: r.distance_m)
        fig, ax = plt.subplots(figsize=(6, 6))
        ref = sample.ref_path
        ax.plot(ref[:, 0], ref[:, 1], color="black", lw=2, label="reference")
        for method in methods:
            p = sample.path(method)
            ax.plot(
                p[:, 0],
                p[:, 1],
                _STYLES[method],
                color=_COLOURS[method],
                label=METHOD_TITLES[method],
            )
        ax.plot(ref[0, 0], ref[0, 1], "ko")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_title(
            f"{group}: {Path(sample.log).name} from {sample.start_s:.0f} s, {outage} s outage, "
            f"{sample.distance_m:.0f} m",
            fontsize=9,
        )
        save(fig, f"trajectory_{group}.png")
    return names


# ---------------------------------------------------------------------------------------------
# the command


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
    accept = acceptance(rows) if corrector is not None else {}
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
