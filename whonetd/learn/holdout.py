"""The trainer's gate: held-out drives replayed end to end, filter alone against filter + model.

Each held-out log runs through the daemon's own pipeline twice in one pass over its frames,
with assumed GNSS outages of ``outage_s`` (the first after ``warmup_s`` of GNSS so the
filter has calibrated, then one every ``outage_s + gap_s``): once with the physics model
alone (the filter calibrating, as ``--model none``) and once with the candidate model. The
last fix inside each window is compared with the reference at its time: the simulator's
ground truth beside the log (``LOG.csv``) when there is one, else the log's own GNSS,
moved from the antenna to the rear axle. The 2-D end error and its along-track part (the
error projected on the reference heading, what odometry's distance controls) are averaged
over all windows of all held-out drives; the model is worse than the filter alone when its
mean 2-D end error is larger.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.config import Config
from whonetd.core.fix import Fix
from whonetd.core.geodesy import WGS84
from whonetd.core.model import Corrector, PhysicsOnly
from whonetd.core.pipeline import Outage
from whonetd.shell.replay import LogFrames

OUTAGE_S: Final = 120.0
WARMUP_S: Final = 180.0  # GNSS before the first window: the filter calibrates scale and bias
GAP_S: Final = 60.0  # GNSS between windows


@dataclass(frozen=True)
class Reference:
    """Where the rear-axle centre was: positions and headings at times since the first frame."""

    kind: str  # "truth" or "gnss"
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    track_deg: np.ndarray

    def at(self, t: float) -> tuple[float, float, float] | None:
        """(lat, lon, track_deg) at ``t`` (linear; the nearest sample's track), None outside."""
        if len(self.t) < 2 or not self.t[0] <= t <= self.t[-1]:
            return None
        i = int(np.clip(np.searchsorted(self.t, t), 1, len(self.t) - 1))
        if self.t[i] - self.t[i - 1] > 1.5:
            return None
        lat = float(np.interp(t, self.t, self.lat))
        lon = float(np.interp(t, self.t, self.lon))
        near = i if self.t[i] - t < t - self.t[i - 1] else i - 1
        track = float(self.track_deg[near])
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(track)):
            return None
        return lat, lon, track


def windows(duration_s: float, outage_s: float, warmup_s: float, gap_s: float) -> list[Outage]:
    """The outage windows that fit into a drive of ``duration_s`` seconds."""
    out = []
    start = warmup_s
    while start + outage_s <= duration_s:
        out.append(Outage(start, outage_s))
        start += outage_s + gap_s
    return out


@dataclass(frozen=True)
class WindowResult:
    """One outage window of one drive: each method's end error, 2-D and along-track (m)."""

    log: str
    start_s: float
    end_t_s: float
    end_error_2d_m: dict[str, float]
    along_track_m: dict[str, float]


def end_errors(fix: Fix, ref: tuple[float, float, float]) -> tuple[float, float]:
    """(2-D distance, signed along-track error) of a fix from the reference (m)."""
    lat, lon, track = ref
    assert fix.lat is not None and fix.lon is not None
    az, _, dist = WGS84.inv(lon, lat, fix.lon, fix.lat)
    return float(dist), float(dist * math.cos(math.radians(float(az) - track)))


def truth_reference(csv: Path) -> Reference:
    """The simulator's ground truth (``LOG.csv``) as a reference."""
    from whonetd.evaluation.reference import read_truth

    cols = read_truth(csv)
    return Reference("truth", cols["t"], cols["lat"], cols["lon"], cols["track_deg"])


def replay_windows(
    log: Path,
    config: Config,
    corrector: Corrector,
    outages: Sequence[Outage],
    truth: Reference | None = None,
    filter_fixes: dict[int, Fix] | None = None,
) -> tuple[list[WindowResult], str, dict[int, Fix]]:
    """Replay ``log`` with and without ``corrector`` under ``outages``; score each window.

    Without ``truth`` the reference is the log's own GNSS (decoded in the same pass),
    moved back from the antenna by ``antenna_forward_m`` along the filter run's track.
    ``filter_fixes``, the filter alone's last fix in each window from an earlier replay of
    the same log, config and outages (the same for every candidate model), spares replaying
    it again. Returns the windows, the reference's kind and the filter's fixes.
    """
    from whonetd.core.samples import GnssFix
    from whonetd.run.app import build_pipeline
    from whonetd.shell.loaders import load_decoder

    runs = {"model": build_pipeline(config, corrector=corrector, outages=tuple(outages))}
    if filter_fixes is None:
        runs["filter"] = build_pipeline(config, corrector=PhysicsOnly(), outages=tuple(outages))
    last: dict[str, dict[int, Fix]] = {"model": {}, "filter": dict(filter_fixes or {})}
    gnss_decoder = load_decoder(config) if truth is None else None
    gnss: list[tuple[float, float, float]] = []
    t0: float | None = None

    def keep(name: str, fixes: list[Fix]) -> None:
        for fix in fixes:
            if fix.mode < 2 or fix.lat is None:
                continue
            for k, o in enumerate(outages):
                if o.covers(fix.t):
                    last[name][k] = fix

    for msg in LogFrames(log):
        if t0 is None:
            t0 = float(msg.timestamp)
        for name, pipeline in runs.items():
            keep(name, pipeline.feed(msg))
        if gnss_decoder is not None:
            for sample in gnss_decoder.decode(msg):
                if isinstance(sample, GnssFix) and sample.fix_type >= 2:
                    gnss.append((sample.t - t0, sample.lat, sample.lon))
    for name, pipeline in runs.items():
        keep(name, pipeline.finish())
    out = []
    for k, o in enumerate(outages):
        if k not in last["filter"] or k not in last["model"]:
            continue
        end = last["filter"][k]
        if abs(last["model"][k].t - end.t) > 1e-6:
            continue
        ref = (
            truth.at(end.t)
            if truth is not None
            else _gnss_at(gnss, end.t, end.track_deg, config.vehicle.antenna_forward_m)
        )
        if ref is None:
            continue
        e2, along = {}, {}
        for name in ("filter", "model"):
            e2[name], along[name] = end_errors(last[name][k], ref)
        out.append(WindowResult(log.name, o.start_s, end.t, e2, along))
    return out, "truth" if truth is not None else "gnss", last["filter"]


def _gnss_at(
    gnss: list[tuple[float, float, float]], t: float, track: float | None, antenna_m: float
) -> tuple[float, float, float] | None:
    """The rear axle from the GNSS fix nearest ``t`` (within 0.15 s), None without one."""
    if not gnss or track is None:
        return None
    times = np.array([g[0] for g in gnss])
    i = int(np.argmin(np.abs(times - t)))
    if abs(times[i] - t) > 0.15:
        return None
    _, lat, lon = gnss[i]
    if antenna_m:
        lon, lat, _ = WGS84.fwd(lon, lat, (track + 180.0) % 360.0, antenna_m)
    return float(lat), float(lon), float(track)


def summarise(results: Sequence[WindowResult], drives: int, kind: str) -> dict[str, Any]:
    """The sidecar's ``metrics.holdout``: means over all windows and the verdict."""
    if not results:
        return {"drives": drives, "windows": 0, "reference": kind}

    def mean(values: list[float]) -> float:
        return round(float(np.mean(values)), 3)

    out: dict[str, Any] = {"drives": drives, "windows": len(results), "reference": kind}
    for key in ("end_error_2d_m", "along_track_m"):
        out[f"mean_{key}"] = {
            name: mean(
                [
                    abs(getattr(r, key)[name]) if key == "along_track_m" else getattr(r, key)[name]
                    for r in results
                ]
            )
            for name in ("filter", "model")
        }
    e = out["mean_end_error_2d_m"]
    a = out["mean_along_track_m"]
    out["end_error_ratio"] = round(e["model"] / e["filter"], 4) if e["filter"] > 0 else None
    out["along_track_ratio"] = round(a["model"] / a["filter"], 4) if a["filter"] > 0 else None
    out["model_worse"] = bool(e["model"] > e["filter"])
    return out


def describe(holdout: dict[str, Any] | None) -> str:
    """One line about a sidecar's held-out result (the daemon logs it at start)."""
    if not holdout or not holdout.get("windows"):
        return "no held-out end-to-end result in its sidecar"
    e = holdout["mean_end_error_2d_m"]
    a = holdout["mean_along_track_m"]
    outage = holdout.get("outage_s", OUTAGE_S)
    return (
        f"held out {holdout['drives']} drives, {holdout['windows']} outages of {outage:g} s "
        f"({holdout['reference']} reference): mean end error {e['model']:.2f} m with the model vs "
        f"{e['filter']:.2f} m with the filter alone (along-track {a['model']:.2f} vs "
        f"{a['filter']:.2f} m)"
    )
