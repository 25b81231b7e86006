"""The reference of whonet-eval: one log on a dense grid of whole seconds, with the ground
truth beside it or its own GNSS, and the group it belongs to (from a whonet-sim manifest)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.core.layout import FEATURES
from whonetd.errors import LogError
from whonetd.evaluation import metrics
from whonetd.sim.manifest import MANIFEST_NAME, Manifest, read_manifest

TRUTH_HEADER_MAX_CHARS: Final = 4096  # a header line longer than this is no truth CSV
TRUTH_SLACK_S: Final = 1e-6  # a boundary this far outside the truth's time span still counts
_TRUTH_NEEDED: Final = ("t", "lat", "lon", "track_deg", "distance_m")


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
