"""A log cut into whole seconds, as the trainer and the evaluator need it.

The log runs through the very pipeline the daemon uses (physics only, calibrating), and
an observer records, for every whole second on the fixes' grid: the model's 40 input
features, the integral of the mean rear angular speed, the heading source's increment,
and the filter's heading; plus the GNSS antenna position interpolated to every second
boundary. Nothing is re-implemented here, so training sees exactly what inference sees.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from whonetd.config import Config
from whonetd.core.layout import BINS_PER_SECOND, FEATURES
from whonetd.core.model import PhysicsOnly
from whonetd.core.odometry import OdometryStep
from whonetd.core.pipeline import Observer
from whonetd.core.samples import GnssFix
from whonetd.core.signals import Decoder
from whonetd.core.window import ClosedSecond
from whonetd.core.yawcheck import finding
from whonetd.errors import LogError
from whonetd.run.app import build_pipeline
from whonetd.shell.loaders import load_decoder
from whonetd.shell.record import replay_config
from whonetd.shell.replay import LogFrames, channel_conflict

LOG = logging.getLogger(__name__)

#: A boundary's GNSS position is interpolated only between fixes at most this far apart (s).
MAX_GNSS_BRACKET_S: Final = 0.25


@dataclass(frozen=True)
class LogSeconds:
    """Per-second arrays of one log; second ``i`` spans ``(t_end[i] - 1, t_end[i]]``.

    ``features`` (N, 40) float32 rad/s, wheel-major fl, fr, rl, rr x 10 bins, oldest first;
    ``rear_rad`` (N,) integral of the mean rear angular speed over the second (rad), so the
    physics displacement is ``radius_m * rear_rad`` (with ``odometry_axle = "front"``: the
    odometry's own displacement of the second, the front axle projected to the rear-axle
    centre, over the config's radius); ``dpsi_rad`` (N,) the heading source's
    counter-clockwise increment (raw: gyro bias included); ``heading_deg`` (N,) the filter's
    heading in the middle of the second (deg clockwise from north, NaN while unknown);
    ``valid`` (N,) the second had wheel data throughout; ``gnss_lat``/``gnss_lon`` (N+1,) the
    GNSS antenna position at each boundary ``t_end[0] - 1, t_end[0], ...`` (NaN without GNSS);
    ``contiguous`` (N,) second ``i`` directly follows second ``i-1``.
    """

    path: Path
    start_unix: float
    t_end: np.ndarray
    features: np.ndarray
    rear_rad: np.ndarray
    dpsi_rad: np.ndarray
    heading_deg: np.ndarray
    valid: np.ndarray
    gnss_lat: np.ndarray
    gnss_lon: np.ndarray
    contiguous: np.ndarray
    gyro: bool
    wheel_scale: float = 1.0  # the filter's calibrated wheel scale at the end of the log

    def __len__(self) -> int:
        return len(self.t_end)


class _Recorder(Observer):
    """Pipeline observer collecting the per-second record."""

    def __init__(self) -> None:
        self.seconds: list[ClosedSecond] = []
        self.headings: list[float] = []
        self.dpsi: list[float] = []
        self.ds: list[float] = []
        self._dpsi_acc = 0.0
        self._ds_acc = 0.0
        self._heading_start = math.nan
        self.gnss_t: list[float] = []
        self.gnss_lat: list[float] = []
        self.gnss_lon: list[float] = []
        self.gyro = False

    def on_step(self, step: OdometryStep) -> None:
        self._dpsi_acc += step.dpsi_rad
        self._ds_acc += step.ds_m
        self.gyro = self.gyro or step.gyro

    def on_second(self, second: ClosedSecond, heading_deg: float) -> None:
        self.seconds.append(second)
        self.headings.append(_mid_angle_deg(self._heading_start, heading_deg))
        self.dpsi.append(self._dpsi_acc)
        self.ds.append(self._ds_acc)
        self._dpsi_acc = 0.0
        self._ds_acc = 0.0
        self._heading_start = heading_deg

    def on_gnss(self, fix: GnssFix, fused: bool) -> None:
        self.gnss_t.append(fix.t)
        self.gnss_lat.append(fix.lat)
        self.gnss_lon.append(fix.lon)


def _mid_angle_deg(a: float, b: float) -> float:
    """Circular midpoint of two headings in degrees; the known one when the other is NaN."""
    if math.isnan(a):
        return b
    if math.isnan(b):
        return a
    d = (b - a + 180.0) % 360.0 - 180.0
    return (a + 0.5 * d) % 360.0


def log_seconds(path: Path, config: Config, decoder: Decoder | None = None) -> LogSeconds:
    """Run ``path`` through the physics pipeline and cut it into whole seconds.

    The log is read as a replay reads it: with GNSS from gpsd or NMEA in the config, its
    GNSS is the reference frames that ``whonetd --record`` wrote.
    """
    config = replay_config(config)
    frames = LogFrames(path)
    decoder = decoder or load_decoder(config)
    frames.keep = decoder.frame_ids  # the fast path: unmapped frames never become messages
    recorder = _Recorder()
    # Fixes on the bins' grid whatever the config's output rate, so that a model's labels
    # do not depend on how often the daemon that recorded the log published.
    pipeline = build_pipeline(
        config,
        decoder=decoder,
        corrector=PhysicsOnly(),
        rate_hz=BINS_PER_SECOND,
        observer=recorder,
    )
    for msg in frames:
        pipeline.feed(msg)
    pipeline.finish()
    if pipeline.grid_t0 is None:
        raise LogError(f"{path}: no readable frame in the log")
    found = finding(pipeline.yaw_check)
    if found is not None:  # a model trained on a mirrored gyro learns the mirror
        LOG.warning("%s: %s (%s)", path, found[1], config.label)
    for message, (kept, other) in decoder.channel_conflicts.items():
        advice = "whonetd --replay LOG --channel N --record DIR writes one channel's log"
        text = channel_conflict(message, kept, other, frames.channel_name, advice)
        LOG.warning("%s: %s", path, text)
    t0 = pipeline.grid_t0
    seconds = recorder.seconds
    n = len(seconds)
    index = np.array([s.index for s in seconds], dtype=np.int64)
    t_end = index.astype(np.float64)
    features = (
        np.stack([s.features for s in seconds]).astype(np.float32)
        if n
        else np.zeros((0, FEATURES), dtype=np.float32)
    )
    boundaries = np.concatenate([t_end[:1] - 1.0, t_end]) + t0 if n else np.zeros(0)
    lat, lon = _interpolate_gnss(
        np.array(recorder.gnss_t),
        np.array(recorder.gnss_lat),
        np.array(recorder.gnss_lon),
        boundaries,
    )
    contiguous = np.ones(n, dtype=bool)
    if n:
        contiguous[1:] = np.diff(index) == 1
    return LogSeconds(
        path=path,
        start_unix=t0,
        t_end=t_end,
        features=features,
        rear_rad=(
            np.array(recorder.ds, dtype=np.float64) / config.vehicle.wheel_radius_m
            if config.vehicle.odometry_axle == "front"
            else np.array([s.rear_rad for s in seconds], dtype=np.float64)
        ),
        dpsi_rad=np.array(recorder.dpsi, dtype=np.float64),
        heading_deg=np.array(recorder.headings, dtype=np.float64),
        valid=np.array([s.valid for s in seconds], dtype=bool),
        gnss_lat=lat,
        gnss_lon=lon,
        contiguous=contiguous,
        gyro=recorder.gyro,
        wheel_scale=pipeline.filter.wheel_scale,
    )


def _interpolate_gnss(
    t: np.ndarray, lat: np.ndarray, lon: np.ndarray, at: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of GNSS positions to times ``at``; NaN without close fixes."""
    out_lat = np.full(len(at), np.nan)
    out_lon = np.full(len(at), np.nan)
    if len(t) < 2 or len(at) == 0:
        return out_lat, out_lon
    order = np.argsort(t, kind="stable")
    t, lat, lon = t[order], lat[order], lon[order]
    right = np.searchsorted(t, at, side="left")
    ok = (right > 0) & (right < len(t))
    r = np.clip(right, 1, len(t) - 1)
    left = r - 1
    exact = (right < len(t)) & (t[np.clip(right, 0, len(t) - 1)] == at)
    span = t[r] - t[left]
    ok &= span <= MAX_GNSS_BRACKET_S
    w = np.where(span > 0, (at - t[left]) / np.where(span > 0, span, 1.0), 0.0)
    out_lat[ok] = (lat[left] + w * (lat[r] - lat[left]))[ok]
    out_lon[ok] = (lon[left] + w * (lon[r] - lon[left]))[ok]
    hit = np.clip(right, 0, len(t) - 1)
    out_lat[exact] = lat[hit][exact]
    out_lon[exact] = lon[hit][exact]
    return out_lat, out_lon
