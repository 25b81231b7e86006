"""Scoring of whonet-eval: each method's per-second displacement over the sequences of a log,
CRSE, CTE and end error per sequence, the table rows per group and the ratios that say
whether the model helps."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from whonetd.core.model import BatchCorrector
from whonetd.core.window import correctable
from whonetd.evaluation import metrics
from whonetd.evaluation.metrics import CHALLENGING_GROUPS, LONG_OUTAGES_S
from whonetd.evaluation.reference import EvalLog
from whonetd.learn.labels import fit_radius

METHODS: Final = ("physics", "calibrated", "whonet", "whonet_calibrated")
MIN_FIT_TRAVEL_M: Final = 30.0  # corrected travel needed to refit WhONet's wheel scale
CALIBRATION_WINDOW_S: Final = 300  # reference seconds before a sequence the radius is fitted on
MIN_FIT_ROTATION_RAD: Final = 100.0  # rear-wheel rotation (about 30 m) needed to refit a radius
MIN_BIAS_SECONDS: Final = 30  # reference seconds needed to estimate the gyro bias for DR
BATCH: Final = 4096  # windows per onnxruntime call
LONG_GROUP_ORDER: Final = ("town", "country", "mixed")
HEADING_MODES: Final = ("debiased", "raw")


def whonet_corrections(log: EvalLog, corrector: BatchCorrector) -> np.ndarray:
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
    calibrated: bool = False  # the calibration window had enough wheel rotation for a fit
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
        calibrated=radius is not None,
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


def _ratio(value: float, baseline: float) -> float | None:
    """``value`` over ``baseline``; None where the baseline is 0."""
    return value / baseline if baseline else None


def acceptance(
    rows: Sequence[dict[str, Any]], calibrated_rows: Sequence[dict[str, Any]] = ()
) -> dict[str, Any]:
    """How much the model helps, when there are whonet rows.

    Per group with 180 s sequences: WhONet's mean CRSE over physics' (pass at most 0.3); per
    challenging group: WhONet's max CRSE against physics' (pass when lower). ``calibrated_rows``
    (:func:`aggregate` of the sequences that had a calibration window) add the learned
    correction's ratio where the calibration exists, beside the one over every sequence.
    """
    table = {(r["group"], r["outage_s"], r["method"]): r for r in rows}
    long_groups: dict[str, Any] = {}
    challenging: dict[str, Any] = {}
    for (group, outage, method), row in table.items():
        if method != "whonet":
            continue
        phys = table[(group, outage, "physics")]
        if outage == max(LONG_OUTAGES_S) and group not in CHALLENGING_GROUPS:
            ratio = _ratio(row["crse"]["mean"], phys["crse"]["mean"])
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
        "whonet_calibrated_vs_calibrated": learned_vs_calibrated(
            table, {(r["group"], r["outage_s"], r["method"]): r for r in calibrated_rows}
        ),
    }


#: The learned correction's targets: WhONet on the calibrated odometry vs the calibration alone.
CALIBRATED_TARGET_RATIO: Final = 0.7


def learned_vs_calibrated(
    table: dict[tuple[str, int, str], dict[str, Any]],
    calibrated_table: dict[tuple[str, int, str], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """``whonet_calibrated`` over ``calibrated``: mean CRSE at 180 s per long group, max CRSE
    per challenging group (10 s); each passes at <= 0.7.

    A log's first sequence has no calibration window, so there both methods run on the
    physics radius and the statistic measures the tyres' uncalibrated error, not the model.
    ``calibrated_table`` (rows of the sequences with a window) gives the same ratio without
    them as ``after_calibration``; ``pass`` stays the ratio over every sequence.
    """
    windowed = calibrated_table or {}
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
        ratio = _ratio(row["crse"][stat], cal["crse"][stat])
        out[group] = {
            "outage_s": outage,
            "stat": stat,
            "sequences": row["sequences"],
            "whonet_calibrated_crse": row["crse"][stat],
            "calibrated_crse": cal["crse"][stat],
            "ratio": ratio,
            "pass": ratio is not None and ratio <= CALIBRATED_TARGET_RATIO,
        }
        later = windowed.get((group, outage, "whonet_calibrated"))
        if later is not None:
            cal_later = windowed[(group, outage, "calibrated")]
            out[group]["after_calibration"] = {
                "sequences": later["sequences"],
                "whonet_calibrated_crse": later["crse"][stat],
                "calibrated_crse": cal_later["crse"][stat],
                "ratio": _ratio(later["crse"][stat], cal_later["crse"][stat]),
            }
    return out
