"""Issue 8's calibration benchmark: 20 s of GNSS (``--gnss-s``), then a 40 s outage, per receiver.

For each receiver variant and seed a motorway drive (gentle curves, 23-27 m/s) is simulated
with a yaw-rate bias drawn in +-0.6 deg/s and a wheel scale error in +-3 % (the config's
``wheel_radius_m`` off the tyre's). GNSS is used from ``GNSS_START_S`` for ``GNSS_S``
seconds, then ignored for ``OUTAGE_S`` (``--outage`` windows). Per run:

- ``end``: the 2-D distance of the last fix of the outage from the truth, replayed through
  ``whonetd --replay LOG --fast --model none`` (the command line, as a user runs it);
- ``dr``: the same with the receiver's slow error at the outage start taken out (the
  simulator knows it): what the dead reckoning itself got wrong;
- ``floor_dr``: the dead-reckoning error of a separate batch fit, generalised least squares
  of start position, heading, yaw-rate bias and wheel scale to the same fixes with the
  receiver's true error covariance from the simulator, dead-reckoned from the fit (with the
  simulated car's own slip angle in corners);
- the filter's yaw-rate bias and wheel scale after 5, 10, 20, 40 and 60 s of GNSS (the
  same Pipeline.feed the daemon runs, GNSS not cut) against the truth;
- ``eph_ratio``, ``beyond_eph`` and ``outage_eph_ratio``: whether ``eph`` is honest over the
  drive's fixes with a position, up to the outage's end (issue 8: at most 10 % of fixes
  farther from the truth than their ``eph``, median ``eph`` over median error below 4):
  that ratio, the share beyond, and the ratio over the outage's fixes alone;
- ``floor_eph_ratio`` and ``floor_beyond_eph``: the same two for the floor's fit, at the
  filter's fix times, with the 95 % radius of the fit's own covariance: what an ``eph``
  honest by the receiver's true covariance scores on the drive. A slow receiver error is
  one draw per drive, so even this radius leaves single drives beyond on most of their
  fixes; the criterion "at most 10 % on every drive" is measured against it;
- ``dr_late`` and ``dr_late_epoch``: the dead-reckoning error when each fix arrives
  50-150 ms after its epoch, as from gpsd or an NMEA receiver (Pipeline.feed_gnss), fused
  at its arrival (no receiver time) or at its own epoch (the receiver's UTC given).

    python tools/calibration_study.py --out /tmp/calibration-study          # 20 seeds
    python tools/calibration_study.py --seeds 3 --out /tmp/cs               # quick look
    python tools/calibration_study.py --no-sideslip --out /tmp/cs-flat      # cars that do not slide
    python tools/calibration_study.py --gnss-s 5 --out /tmp/cs-5s           # 5 s of GNSS, not 20
    python tools/calibration_study.py --filter heading_init_distance_m=15 --out /tmp/cs-h15

``--filter KEY=VALUE`` (repeatable) and ``--receiver-orders`` are experiments on the filter:
a FilterConfig field, or the bank's filters, for every replay of the run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import statistics
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
from pyproj import Transformer
from tqdm import tqdm

from whonetd.config import load_config, packaged_config_path
from whonetd.core import pipeline as pipeline_module
from whonetd.core.bank import FilterBank
from whonetd.core.fix import Fix
from whonetd.core.fusion import EPH_95_FACTOR, FilterConfig, States
from whonetd.core.odometry import Odometry
from whonetd.core.pipeline import Outage
from whonetd.core.samples import GnssFix, WheelSpeeds, YawRate
from whonetd.run.app import build_pipeline
from whonetd.run.cli import main as whonetd
from whonetd.shell.loaders import load_decoder
from whonetd.shell.replay import LogFrames
from whonetd.sim import Drive, simulate, vehicle, write_drive
from whonetd.sim import sensors as sim_sensors

SCENARIO = "motorway"
GNSS_START_S = 20.0  # s of driving before the first fix is used
GNSS_S = 20.0
OUTAGE_S = 40.0
CONVERGENCE_S = (5.0, 10.0, 20.0, 40.0, 60.0)
MAX_BIAS_DEG_S = 0.6
MAX_SCALE_ERROR = 0.03
ANTENNA_M = 1.2
DR_TARGET_M = 3.0
FLOOR_FACTOR = 1.5
GNSS_IDS = (0x3C0, 0x3C1)  # GNSS_POSITION, GNSS_STATUS
GNSS_FRAME_AFTER_EPOCH_S = 0.0068  # the simulator sends a fix's frames this long after its epoch
LATENCY_S = (0.05, 0.15)  # gpsd/NMEA: a fix arrives this long after its epoch (uniform)


@dataclass(frozen=True)
class Variant:
    """A receiver and what the config maps of it."""

    receiver: str
    course: bool  # speed and course over ground mapped (gnss_speed, gnss_course roles)


VARIANTS = {
    "positions": Variant("consumer", course=False),
    "speed_course": Variant("consumer_5hz", course=True),
    "harsh": Variant("urban", course=False),
    "harsh_flicker": Variant("urban_flicker", course=False),
    # 1 Hz receivers, run only when named (--variant): not issue 8's four
    "positions_1hz": Variant("consumer_1hz", course=False),
    "speed_course_1hz": Variant("consumer_1hz", course=True),
    "harsh_1hz": Variant("urban_1hz", course=False),
    # the consumer receiver's other two pairings of rate and roles, run only when named
    "positions_5hz": Variant("consumer_5hz", course=False),
    "speed_course_10hz": Variant("consumer", course=True),
}
DEFAULT_VARIANTS = ("positions", "speed_course", "harsh", "harsh_flicker")


@dataclass(frozen=True)
class Run:
    """One drive of one variant: its errors (m) and the filter's calibration over time."""

    variant: str
    seed: int
    yaw_bias_deg_s: float
    scale_error: float
    true_scale: float
    true_bias_deg_s: float
    end_m: float
    dr_m: float
    floor_dr_m: float
    end_eph_m: float | None
    eph_ratio: float  # median eph / median error over the fixes with a position
    beyond_eph: float  # share of those fixes farther from the truth than their eph
    outage_eph_ratio: float  # median eph / median error over the outage's fixes
    floor_eph_ratio: float  # eph_ratio of the floor's fit with its own 95 % radius
    floor_beyond_eph: float  # beyond_eph of the floor's fit
    dr_late_m: float
    dr_late_epoch_m: float
    bias_error_deg_s: list[float]  # |estimate - the gyro's bias then| after each CONVERGENCE_S
    scale_error_pct: list[float]
    bias_sigma_deg_s: list[float]
    scale_sigma_pct: list[float]


def config_text(
    dbc: Path, radius_m: float, course: bool, car: vehicle.Car = vehicle.HATCHBACK
) -> str:
    """A config for the reference layout with this wheel radius, speed/course mapped or not,
    for ``car``'s track (and odometry from its free-rolling front axle if it is rear-driven,
    as ``whonetd/data/van.toml``; an all-wheel-drive car keeps the rear axle, as
    ``whonetd/data/suv.toml``)."""
    lines = [
        "[can]",
        f'dbc = ["{dbc}"]',
        "[signals]",
        *(f'wheel_{w} = "WHEEL_SPEEDS.WHEEL_SPEED_{w.upper()}"' for w in ("fl", "fr", "rl", "rr")),
        'yaw_rate = "YAW_RATE.YAW_RATE"',
        'gnss_lat = "GNSS_POSITION.LATITUDE"',
        'gnss_lon = "GNSS_POSITION.LONGITUDE"',
        'gnss_fix = "GNSS_STATUS.FIX_TYPE"',
        'gnss_hdop = "GNSS_STATUS.HDOP"',
    ]
    if course:
        lines += ['gnss_speed = "GNSS_STATUS.SPEED"', 'gnss_course = "GNSS_STATUS.COURSE"']
    lines += [
        "[vehicle]",
        f"wheel_radius_m = {radius_m!r}",
        f"track_width_m = {car.track_m!r}",
        f"antenna_forward_m = {ANTENNA_M}",
    ]
    if car.drive == "rear":
        lines += ['odometry_axle = "front"', f"wheelbase_m = {car.wheelbase_m!r}"]
    lines += [
        "[model]",
        'path = "none"',
    ]
    return "\n".join(lines) + "\n"


def packaged_dbc() -> Path:
    """The reference DBC the packaged config names."""
    return load_config(packaged_config_path()).can.dbc[0]


def to_plane(drive: Drive) -> Transformer:
    """WGS84 lon/lat to the simulator's tangent plane (m east, north)."""
    p = drive.params
    proj = f"+proj=aeqd +lat_0={p.lat0} +lon_0={p.lon0} +ellps=WGS84 +units=m"
    return Transformer.from_crs("EPSG:4326", proj, always_xy=True)


def true_at(drive: Drive, t: float | np.ndarray) -> np.ndarray:
    """True rear-axle position (m, sim plane; (2, n) for n times) at ``t`` s from the first
    frame."""
    m = drive.motion
    return np.array([np.interp(t, m.t_s, m.east_m), np.interp(t, m.t_s, m.north_m)])


def slow_error_at(drive: Drive, t: float) -> np.ndarray:
    """The receiver's slow error (m, east/north) at ``t``."""
    g = drive.gnss
    assert g is not None and g.error is not None
    return np.array([np.interp(t, g.t_s, g.error.slow_m[i]) for i in range(2)])


def end_to_end(log: Path, config: Path, out: Path, gnss_s: float = GNSS_S) -> list[dict[str, Any]]:
    """The command line's fixes with a position, up to the outage's last (``gnss_s`` s of
    GNSS before it)."""
    argv = ["--config", str(config), "--replay", str(log), "--fast", "--model", "none"]
    argv += ["--outage", f"0:{GNSS_START_S:g}"]
    argv += ["--outage", f"{GNSS_START_S + gnss_s:g}:{OUTAGE_S:g}"]
    argv += ["--output-jsonl", str(out)]
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        status = whonetd(argv)
    if status != 0:
        raise RuntimeError(f"whonetd {' '.join(argv)} exited {status}: {stderr.getvalue()}")
    end_t = GNSS_START_S + gnss_s + OUTAGE_S
    fixes = [json.loads(line) for line in out.read_text().splitlines()]
    return [f for f in fixes if f["t"] < end_t - 1e-6 and f.get("lat") is not None]


def honesty(
    drive: Drive, plane: Transformer, fixes: list[dict[str, Any]], gnss_s: float = GNSS_S
) -> tuple[float, float, float]:
    """(median eph / median error, share of fixes beyond their eph, the ratio over the
    outage's fixes alone) of the fixes against the truth; ``plane`` is :func:`to_plane`'s."""
    east, north = plane.transform([f["lon"] for f in fixes], [f["lat"] for f in fixes])
    t = np.array([f["t"] for f in fixes])
    err = np.hypot(*(np.array([east, north]) - true_at(drive, t)))
    eph = np.array([f["eph"] for f in fixes])
    out = t >= GNSS_START_S + gnss_s
    return (
        float(np.median(eph) / np.median(err)),
        float(np.mean(err > eph)),
        float(np.median(eph[out]) / np.median(err[out])),
    )


def convergence(log: Path, config: Path) -> list[tuple[float, float, float, float]]:
    """(scale, bias rad/s, their sigmas) of the filter after each of CONVERGENCE_S of GNSS."""
    pipeline = build_pipeline(load_config(config), outages=outages_of_study()[:1])
    marks = [GNSS_START_S + s for s in CONVERGENCE_S]
    out: list[tuple[float, float, float, float]] = []
    t0: float | None = None
    for msg in LogFrames(log):
        t0 = msg.timestamp if t0 is None else t0
        while marks and msg.timestamp - t0 >= marks[0]:  # every frame before is in the filter
            flt = pipeline.filter
            p = flt.P
            sigmas = (
                math.sqrt(p[States.WHEEL_SCALE, States.WHEEL_SCALE]),
                math.sqrt(p[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S]),
            )
            out.append((flt.wheel_scale, flt.yaw_bias_rad_s, *sigmas))
            marks.pop(0)
        pipeline.feed(msg)
    return out


def late_gnss_end(
    log: Path, config: Path, seed: int, *, epoch: bool, gnss_s: float = GNSS_S
) -> tuple[float, float, float]:
    """(t, lat, lon) of the outage's last fix when the log's GNSS arrives 50-150 ms late
    through Pipeline.feed_gnss; ``epoch`` gives each fix its receiver UTC (the epoch on the
    frames' clock), else it is fused at its arrival."""
    pipeline = build_pipeline(load_config(config), outages=outages_of_study(gnss_s))
    rng = np.random.default_rng(seed)
    waiting: list[tuple[float, GnssFix]] = []
    fixes: list[Fix] = []
    t0: float | None = None
    for msg in LogFrames(log):
        t0 = msg.timestamp if t0 is None else t0
        while waiting and waiting[0][0] <= msg.timestamp:
            arrival, fix = waiting.pop(0)
            utc = fix.t - GNSS_FRAME_AFTER_EPOCH_S if epoch else None
            fixes += pipeline.feed_gnss(dataclasses.replace(fix, t=arrival, utc_s=utc))
        if msg.arbitration_id in GNSS_IDS:
            for sample in pipeline.decoder.decode(msg):
                if isinstance(sample, GnssFix):
                    waiting.append((sample.t + float(rng.uniform(*LATENCY_S)), sample))
            continue
        fixes += pipeline.feed(msg)
    assert t0 is not None
    end_t = GNSS_START_S + gnss_s + OUTAGE_S
    last = [f for f in fixes if f.t < end_t - 1e-6 and f.lat is not None][-1]
    assert last.lat is not None and last.lon is not None
    return last.t, last.lat, last.lon


def parse_filter_overrides(pairs: Sequence[str]) -> dict[str, float | int | bool]:
    """``KEY=VALUE`` pairs as FilterConfig fields with values of their type; ValueError
    naming an unknown field or a value that does not parse."""
    fields = {f.name: f for f in dataclasses.fields(FilterConfig)}
    defaults = FilterConfig()
    out: dict[str, float | int | bool] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"{pair!r}: not KEY=VALUE with KEY one of FilterConfig's fields")
        kind = type(getattr(defaults, key))
        try:
            if kind is bool:
                if text not in ("true", "false"):
                    raise ValueError(text)
                out[key] = text == "true"
            else:
                out[key] = kind(text)
        except ValueError:
            raise ValueError(f"{pair!r}: {key} takes a {kind.__name__}") from None
    return out


@contextlib.contextmanager
def filter_variant(
    overrides: dict[str, float | int | bool], orders: Sequence[int] | None
) -> Iterator[None]:
    """Every pipeline built inside runs its filter with ``overrides`` on FilterConfig's
    defaults and, unless None, a bank of receiver ``orders``: the study's experiments on the
    filter, without a patch of the package (the daemon's config has no such keys)."""
    if not overrides and orders is None:
        yield
        return

    changes: dict[str, Any] = dict(overrides)

    def config(**kwargs: Any) -> FilterConfig:
        return dataclasses.replace(FilterConfig(**kwargs), **changes)

    def bank(cfg: FilterConfig) -> FilterBank:
        return FilterBank(cfg) if orders is None else FilterBank(cfg, tuple(orders))

    with (
        mock.patch.object(pipeline_module, "FilterConfig", config),
        mock.patch.object(pipeline_module, "FilterBank", bank),
    ):
        yield


def outages_of_study(gnss_s: float = GNSS_S) -> tuple[Outage, Outage]:
    """GNSS ignored before the study's ``gnss_s`` s of it and through its outage."""
    return Outage(0.0, GNSS_START_S), Outage(GNSS_START_S + gnss_s, OUTAGE_S)


def odometry_steps(log: Path, config: Path) -> np.ndarray:
    """(t from the first frame, ds m, dpsi rad) of every odometry step the pipeline sees."""
    cfg = load_config(config)
    decoder = load_decoder(cfg)
    veh = cfg.vehicle
    odo = Odometry(veh.wheel_radius_m, veh.track_width_m, veh.odometry_axle, veh.wheelbase_m)
    rows = []
    t0: float | None = None
    for msg in LogFrames(log):
        t0 = msg.timestamp if t0 is None else t0
        for sample in decoder.decode(msg):
            if isinstance(sample, YawRate):
                odo.yaw(sample)
            elif isinstance(sample, WheelSpeeds):
                step = odo.wheel(sample)
                if step is not None:
                    rows.append((step.t - t0, step.ds_m, step.dpsi_rad))
    return np.array(rows)


def _dead_reckon(
    theta: np.ndarray, steps: np.ndarray, t_s: np.ndarray, car: vehicle.Car | None
) -> np.ndarray:
    """Antenna positions (2, len(t_s)) from parameters (e0, n0, heading0 CCW from east, bias
    rad/s, scale) integrating ``steps`` from their first time; also the rear axle at the end.
    The rear axle slides as ``car``'s does in the simulator (:func:`vehicle.rear_slip_angle_rad`
    of the step's lateral acceleration); None: along its heading."""
    e0, n0, h0, bias, scale = theta
    t, ds, dpsi = steps.T
    dt = np.diff(np.concatenate([[t[0]], t]))
    turn = dpsi - bias * dt
    h = h0 + np.cumsum(turn)
    mid = h - 0.5 * turn
    if car is not None:
        safe = np.where(dt > 0.0, dt, np.inf)
        mid = mid + vehicle.rear_slip_angle_rad(scale * ds * turn / (safe * safe), car)
    e = e0 + np.cumsum(scale * ds * np.cos(mid))
    n = n0 + np.cumsum(scale * ds * np.sin(mid))
    ei, ni, hi = (np.interp(t_s, t, v) for v in (e, n, h))
    return np.stack([ei + ANTENNA_M * np.cos(hi), ni + ANTENNA_M * np.sin(hi), ei, ni])


def _jacobian(
    f: Callable[[np.ndarray], np.ndarray], theta: np.ndarray, at: np.ndarray
) -> np.ndarray:
    """Forward differences of ``f`` (theta -> (2, n)), whose value at ``theta`` is ``at``:
    (2, n, len(theta)), each parameter moved by 1e-6 of itself (at least 1e-6)."""
    jac = np.empty((*at.shape, len(theta)))
    for k in range(len(theta)):
        d = np.zeros(len(theta))
        d[k] = 1e-6 * max(1.0, abs(theta[k]))
        jac[..., k] = (f(theta + d) - at) / d[k]
    return jac


@dataclass(frozen=True)
class FloorFit:
    """The batch GLS fit of :func:`floor_fit`: its parameters (e0, n0, heading0 CCW from
    east, bias rad/s, scale), their covariance, and what it dead-reckons from."""

    theta: np.ndarray
    cov: np.ndarray
    steps: np.ndarray
    car: vehicle.Car | None

    def _rear_axle(self, theta: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        return _dead_reckon(theta, self.steps, t_s, self.car)[2:]

    def rear_axle(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fit's rear-axle positions (2, n) at ``t_s``, and their 95 % radius by the
        fit's own covariance, as the filter's ``eph`` (largest eigenvalue of the 2x2)."""
        pos = self._rear_axle(self.theta, t_s)
        jac = _jacobian(lambda theta: self._rear_axle(theta, t_s), self.theta, pos)
        a, b, c = (
            np.einsum("tk,kl,tl->t", jac[i], self.cov, jac[j]) for i, j in ((0, 0), (0, 1), (1, 1))
        )
        largest = 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)
        return pos, EPH_95_FACTOR * np.sqrt(np.maximum(largest, 0.0))


def floor_fit(drive: Drive, steps: np.ndarray, gnss_s: float = GNSS_S) -> FloorFit:
    """The batch GLS fit to ``gnss_s`` s of fixes with the receiver's true covariance."""
    g = drive.gnss
    assert g is not None and g.error is not None
    t_end = GNSS_START_S + gnss_s
    sel = (g.t_s >= GNSS_START_S) & (g.t_s < t_end)
    t_fix = g.t_s[sel]
    z = np.stack([g.east_m[sel], g.north_m[sel]])
    rx = sim_sensors.RECEIVERS[drive.params.gnss_receiver]
    cov = sim_sensors.receiver_covariance(rx, g.error.slow_sigma_m, t_fix)
    w = np.linalg.inv(cov)  # the same for both axes (independent, identical processes)
    run = steps[steps[:, 0] > GNSS_START_S - 1.0]
    car = vehicle.CARS[drive.params.vehicle] if drive.params.sideslip else None
    # Start: position at the first fix, heading from the chord, no bias, unit scale.
    chord = z[:, -1] - z[:, 0]
    theta = np.array([z[0, 0], z[1, 0], math.atan2(chord[1], chord[0]), 0.0, 1.0])
    normal = np.eye(5)  # the information of theta, from the last iteration's Jacobian
    for _ in range(8):
        fixes = _dead_reckon(theta, run, t_fix, car)[:2]
        r = z - fixes
        jac = _jacobian(lambda th: _dead_reckon(th, run, t_fix, car)[:2], theta, fixes)
        normal = jac[0].T @ w @ jac[0] + jac[1].T @ w @ jac[1]
        rhs = jac[0].T @ w @ r[0] + jac[1].T @ w @ r[1]
        step = np.linalg.solve(normal, rhs)
        theta = theta + step
        if np.max(np.abs(step)) < 1e-9:
            break
    return FloorFit(theta, np.linalg.inv(normal), run, car)


def floor_honesty(fit: FloorFit, drive: Drive, t_s: np.ndarray) -> tuple[float, float]:
    """(median radius / median error, share of times beyond the radius) of the floor's fit
    at the filter's fix times ``t_s``: what an ``eph`` honest by the receiver's true
    covariance gives on this drive."""
    pos, radius = fit.rear_axle(t_s)
    err = np.hypot(*(pos - true_at(drive, t_s)))
    return float(np.median(radius) / np.median(err)), float(np.mean(err > radius))


def study_run(
    variant: str,
    seed: int,
    out: Path,
    dbc: Path,
    *,
    sideslip: bool = True,
    gnss_s: float = GNSS_S,
    car: str = "hatchback",
    yaw_lsb_deg_s: float = 0.0,
) -> Run:
    """Simulate, replay, fit and score one drive of one variant with ``gnss_s`` s of GNSS
    before the outage; ``sideslip`` False keeps the rear axle on its nose in corners (the
    simulator's ``sideslip``); ``car`` the simulator's vehicle; ``yaw_lsb_deg_s`` the gyro's
    resolution on the bus (the simulator's). Up to 20 s of GNSS, a seed's drive is the same
    drive."""
    spec = VARIANTS[variant]
    rng = np.random.default_rng([seed, list(VARIANTS).index(variant)])
    bias = float(rng.uniform(-MAX_BIAS_DEG_S, MAX_BIAS_DEG_S))
    scale_err = float(rng.uniform(-MAX_SCALE_ERROR, MAX_SCALE_ERROR))
    duration = GNSS_START_S + max(gnss_s + OUTAGE_S, max(CONVERGENCE_S)) + 1.0
    drive = simulate(
        SCENARIO,
        duration,
        seed,
        yaw_bias_deg_s=bias,
        gnss_receiver=spec.receiver,
        sideslip=sideslip,
        vehicle=car,
        yaw_lsb_deg_s=yaw_lsb_deg_s,
    )
    stem = out / f"{variant}-{seed}"
    log, _ = write_drive(drive, stem.with_suffix(".asc"))
    config = stem.with_suffix(".toml")
    preset = vehicle.CARS[car]
    radius = preset.nominal_radius_m * (1.0 + scale_err)
    config.write_text(config_text(dbc, radius, spec.course, preset))
    end_t = GNSS_START_S + gnss_s + OUTAGE_S
    # End to end through the command line.
    fixes = end_to_end(log, config, stem.with_suffix(".jsonl"), gnss_s)
    last = fixes[-1]
    plane = to_plane(drive)
    eph_ratio, beyond_eph, outage_eph_ratio = honesty(drive, plane, fixes, gnss_s)
    east, north = plane.transform(last["lon"], last["lat"])
    err = np.array([east, north]) - true_at(drive, last["t"])
    slow = slow_error_at(drive, GNSS_START_S + gnss_s)
    # The floor.
    steps = odometry_steps(log, config)
    fit = floor_fit(drive, steps, gnss_s)
    floor_err = fit.rear_axle(np.array([end_t - 0.1]))[0][:, 0] - true_at(drive, end_t - 0.1) - slow
    floor_eph_ratio, floor_beyond_eph = floor_honesty(fit, drive, np.array([f["t"] for f in fixes]))
    # The truth the calibration should reach: true distance over odometry distance over the
    # same time; the gyro's bias as set plus the Earth's rotation (the run's record).
    sel = (steps[:, 0] >= GNSS_START_S) & (steps[:, 0] < duration - 1.0)
    m = drive.motion
    true_dist = np.interp(steps[sel, 0][-1], m.t_s, m.distance_m) - np.interp(
        steps[sel, 0][0] - 0.02, m.t_s, m.distance_m
    )
    true_scale = float(true_dist / np.sum(steps[sel, 1]))
    true_bias = bias + drive.info["yaw_earth_rate_deg_s"]
    # what the filter's bias should be at each mark: the set bias and the Earth's rate, and
    # the gyro's slow drift (0.02 deg/s over 600 s), which a constant truth would count as
    # the filter's error
    assert drive.yaw_bias is not None
    bias_truth = [
        math.degrees(float(np.interp(GNSS_START_S + s, *drive.yaw_bias))) for s in CONVERGENCE_S
    ]
    conv = convergence(log, config)
    late = {}
    for epoch in (False, True):
        t_late, lat, lon = late_gnss_end(log, config, seed, epoch=epoch, gnss_s=gnss_s)
        e_late, n_late = plane.transform(lon, lat)
        late[epoch] = np.array([e_late, n_late]) - true_at(drive, t_late) - slow
    return Run(
        variant=variant,
        seed=seed,
        yaw_bias_deg_s=round(bias, 4),
        scale_error=round(scale_err, 5),
        true_scale=round(true_scale, 6),
        true_bias_deg_s=round(true_bias, 5),
        end_m=round(float(np.hypot(*err)), 3),
        dr_m=round(float(np.hypot(*(err - slow))), 3),
        floor_dr_m=round(float(np.hypot(*floor_err)), 3),
        end_eph_m=last.get("eph"),
        eph_ratio=round(eph_ratio, 3),
        beyond_eph=round(beyond_eph, 4),
        outage_eph_ratio=round(outage_eph_ratio, 3),
        floor_eph_ratio=round(floor_eph_ratio, 3),
        floor_beyond_eph=round(floor_beyond_eph, 4),
        dr_late_m=round(float(np.hypot(*late[False])), 3),
        dr_late_epoch_m=round(float(np.hypot(*late[True])), 3),
        bias_error_deg_s=[
            round(abs(math.degrees(b) - truth), 4)
            for (_, b, _, _), truth in zip(conv, bias_truth, strict=True)
        ],
        scale_error_pct=[round(100 * abs(s / true_scale - 1.0), 4) for s, _, _, _ in conv],
        bias_sigma_deg_s=[round(math.degrees(sb), 4) for _, _, _, sb in conv],
        scale_sigma_pct=[round(100 * ss, 4) for _, _, ss, _ in conv],
    )


def summary(runs: list[Run]) -> dict[str, dict[str, Any]]:
    """Per variant: medians and p90 of the errors, and the convergence medians."""
    out: dict[str, dict[str, Any]] = {}
    for variant in VARIANTS:
        rs = [r for r in runs if r.variant == variant]
        if not rs:
            continue

        def p90(v: list[float]) -> float:
            return float(np.percentile(v, 90))

        dr = [r.dr_m for r in rs]
        late = [r.dr_late_m for r in rs]
        late_epoch = [r.dr_late_epoch_m for r in rs]
        floor = [r.floor_dr_m for r in rs]
        out[variant] = {
            "receiver": VARIANTS[variant].receiver,
            "course": VARIANTS[variant].course,
            "runs": len(rs),
            "end_median_m": round(statistics.median(r.end_m for r in rs), 2),
            "end_p90_m": round(p90([r.end_m for r in rs]), 2),
            "dr_median_m": round(statistics.median(dr), 2),
            "dr_p90_m": round(p90(dr), 2),
            "floor_dr_median_m": round(statistics.median(floor), 2),
            "floor_dr_p90_m": round(p90(floor), 2),
            "dr_late_median_m": round(statistics.median(late), 2),
            "dr_late_p90_m": round(p90(late), 2),
            "dr_late_epoch_median_m": round(statistics.median(late_epoch), 2),
            "dr_late_epoch_p90_m": round(p90(late_epoch), 2),
            "eph_ratio_median": round(statistics.median(r.eph_ratio for r in rs), 2),
            "eph_ratio_max": round(max(r.eph_ratio for r in rs), 2),
            "outage_eph_ratio_median": round(statistics.median(r.outage_eph_ratio for r in rs), 2),
            "beyond_eph_share": round(statistics.mean(r.beyond_eph for r in rs), 3),
            "beyond_eph_max": round(max(r.beyond_eph for r in rs), 3),
            "beyond_eph_drives_over_10pct": sum(r.beyond_eph > 0.1 for r in rs),
            "floor_eph_ratio_median": round(statistics.median(r.floor_eph_ratio for r in rs), 2),
            "floor_beyond_eph_share": round(statistics.mean(r.floor_beyond_eph for r in rs), 3),
            "floor_beyond_eph_max": round(max(r.floor_beyond_eph for r in rs), 3),
            "floor_beyond_eph_drives_over_10pct": sum(r.floor_beyond_eph > 0.1 for r in rs),
            "bias_error_median_deg_s": [
                round(statistics.median(r.bias_error_deg_s[i] for r in rs), 3)
                for i in range(len(CONVERGENCE_S))
            ],
            "scale_error_median_pct": [
                round(statistics.median(r.scale_error_pct[i] for r in rs), 3)
                for i in range(len(CONVERGENCE_S))
            ],
            "bias_sigma_median_deg_s": [
                round(statistics.median(r.bias_sigma_deg_s[i] for r in rs), 3)
                for i in range(len(CONVERGENCE_S))
            ],
            "scale_sigma_median_pct": [
                round(statistics.median(r.scale_sigma_pct[i] for r in rs), 3)
                for i in range(len(CONVERGENCE_S))
            ],
        }
    return out


def markdown(summ: dict[str, dict[str, Any]]) -> str:
    """The two tables: errors after the outage, and convergence against seconds of GNSS."""
    lines = [
        "| variant | receiver | runs | end error median (p90) m | DR error median (p90) m "
        "| floor DR median (p90) m |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in summ.items():
        rx = s["receiver"] + (" + speed/course" if s["course"] else ", positions only")
        lines.append(
            f"| {name} | {rx} | {s['runs']} | {s['end_median_m']:.2f} ({s['end_p90_m']:.2f}) "
            f"| {s['dr_median_m']:.2f} ({s['dr_p90_m']:.2f}) "
            f"| {s['floor_dr_median_m']:.2f} ({s['floor_dr_p90_m']:.2f}) |"
        )
    lines += [
        "",
        "| variant | DR error, fixes on time | fixes 50-150 ms late, fused at arrival "
        "| late, fused at their epoch |",
        "|---|---|---|---|",
    ]
    for name, s in summ.items():
        lines.append(
            f"| {name} | {s['dr_median_m']:.2f} ({s['dr_p90_m']:.2f}) "
            f"| {s['dr_late_median_m']:.2f} ({s['dr_late_p90_m']:.2f}) "
            f"| {s['dr_late_epoch_median_m']:.2f} ({s['dr_late_epoch_p90_m']:.2f}) |"
        )
    lines += [
        "",
        "| variant | median eph / median error, per drive: median (max) | the outage's fixes "
        "alone | fixes beyond their eph: all drives (worst drive) | drives over 10 % "
        "| the floor's fit by its own 95 % radius: ratio, beyond (worst), drives over 10 % |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in summ.items():
        lines.append(
            f"| {name} | {s['eph_ratio_median']:.2f} ({s['eph_ratio_max']:.2f}) "
            f"| {s['outage_eph_ratio_median']:.2f} "
            f"| {100 * s['beyond_eph_share']:.1f} % ({100 * s['beyond_eph_max']:.1f} %) "
            f"| {s['beyond_eph_drives_over_10pct']} "
            f"| {s['floor_eph_ratio_median']:.2f}, {100 * s['floor_beyond_eph_share']:.1f} % "
            f"({100 * s['floor_beyond_eph_max']:.1f} %), "
            f"{s['floor_beyond_eph_drives_over_10pct']} |"
        )
    head = " | ".join(f"{s:g} s" for s in CONVERGENCE_S)
    lines += [
        "",
        f"| variant | quantity (median over runs) | {head} |",
        "|---|---|" + "---|" * len(CONVERGENCE_S),
    ]
    for name, s in summ.items():
        for key, label in (
            ("bias_error_median_deg_s", "yaw-rate bias error (deg/s)"),
            ("bias_sigma_median_deg_s", "yaw-rate bias sigma (deg/s)"),
            ("scale_error_median_pct", "wheel scale error (%)"),
            ("scale_sigma_median_pct", "wheel scale sigma (%)"),
        ):
            cells = " | ".join(f"{v:.3f}" for v in s[key])
            lines.append(f"| {name} | {label} | {cells} |")
    return "\n".join(lines)


def plot(summ: dict[str, dict[str, Any]], path: Path) -> None:
    """Bias and scale error (median over runs) against seconds of GNSS."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, s in summ.items():
        axes[0].plot(CONVERGENCE_S, s["bias_error_median_deg_s"], "o-", label=name)
        axes[1].plot(CONVERGENCE_S, s["scale_error_median_pct"], "o-", label=name)
    axes[0].set(xlabel="s of GNSS", ylabel="|yaw-rate bias error| (deg/s), median")
    axes[1].set(xlabel="s of GNSS", ylabel="|wheel scale error| (%), median")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(
    seeds: Sequence[int],
    variants: Sequence[str],
    out: Path,
    *,
    sideslip: bool = True,
    gnss_s: float = GNSS_S,
    car: str = "hatchback",
    yaw_lsb_deg_s: float = 0.0,
) -> dict[str, Any]:
    """Every variant and seed; the JSON-able report."""
    out.mkdir(parents=True, exist_ok=True)
    dbc = packaged_dbc()
    runs = []
    jobs = [(v, s) for v in variants for s in seeds]
    for variant, seed in tqdm(jobs, desc="drives", unit="drive"):
        runs.append(
            study_run(
                variant,
                seed,
                out,
                dbc,
                sideslip=sideslip,
                gnss_s=gnss_s,
                car=car,
                yaw_lsb_deg_s=yaw_lsb_deg_s,
            )
        )
    summ = summary(runs)
    checks = {}
    for name in summ:
        # on the unrounded medians: 3.0045 m is not within 3 m, though it prints as 3.00
        dr = statistics.median(r.dr_m for r in runs if r.variant == name)
        if name.startswith("harsh"):
            floor = statistics.median(r.floor_dr_m for r in runs if r.variant == name)
            checks[name] = dr <= FLOOR_FACTOR * floor
        else:
            checks[name] = dr <= DR_TARGET_M
    return {
        "scenario": SCENARIO,
        "gnss_start_s": GNSS_START_S,
        "gnss_s": gnss_s,
        "outage_s": OUTAGE_S,
        "convergence_s": list(CONVERGENCE_S),
        "seeds": list(seeds),
        "sideslip": sideslip,
        "vehicle": car,
        "yaw_lsb_deg_s": yaw_lsb_deg_s,
        "summary": summ,
        "checks": checks,
        "runs": [asdict(r) for r in runs],
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run the study, print the tables, write JSON and the plot."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("calibration-study"))
    parser.add_argument("--seeds", type=int, default=20, help="seeds per variant")
    parser.add_argument(
        "--first-seed", type=int, default=1, help="seeds run from this one (fresh drives: 21)"
    )
    parser.add_argument("--variant", action="append", choices=list(VARIANTS))
    parser.add_argument(
        "--no-sideslip", action="store_true", help="the rear axle does not slide in corners"
    )
    parser.add_argument(
        "--vehicle",
        choices=list(vehicle.CARS),
        default="hatchback",
        help="the simulator's car (a rear-driven one runs on its front axle's odometry)",
    )
    parser.add_argument(
        "--yaw-lsb",
        type=float,
        default=0.0,
        metavar="DEG_S",
        help="the gyro's resolution on the bus, deg/s (default 0: the reference layout's; "
        "Toyota's 10-bit yaw rate is 0.244)",
    )
    parser.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an experiment: FilterConfig's KEY set to VALUE in every replay (repeatable)",
    )
    parser.add_argument(
        "--receiver-orders",
        help="an experiment: the bank's receiver orders, comma-separated (default 1,2)",
    )
    parser.add_argument(
        "--gnss-s",
        type=float,
        default=GNSS_S,
        help=f"seconds of GNSS before the outage (default {GNSS_S:g}; the targets are for it)",
    )
    args = parser.parse_args(argv)
    if not 0.0 < args.gnss_s <= max(CONVERGENCE_S):
        parser.error(f"--gnss-s {args.gnss_s:g}: not in (0, {max(CONVERGENCE_S):g}] s")
    try:
        overrides = parse_filter_overrides(args.filter)
        orders = None
        if args.receiver_orders is not None:
            orders = [int(o) for o in args.receiver_orders.split(",")]
            if not orders or any(o not in (1, 2) for o in orders):
                raise ValueError(f"--receiver-orders {args.receiver_orders}: orders are 1 and 2")
    except ValueError as err:
        parser.error(str(err))
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    with filter_variant(overrides, orders):
        report = run(
            seeds,
            args.variant or list(DEFAULT_VARIANTS),
            args.out,
            sideslip=not args.no_sideslip,
            gnss_s=args.gnss_s,
            car=args.vehicle,
            yaw_lsb_deg_s=args.yaw_lsb,
        )
    report["filter_overrides"] = overrides
    report["receiver_orders"] = orders
    (args.out / "calibration_study.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(report["summary"], args.out / "convergence.png")
    print(markdown(report["summary"]))
    verdict = ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in report["checks"].items())
    window = "" if args.gnss_s == GNSS_S else f"; set for {GNSS_S:g} s of GNSS, not {args.gnss_s:g}"
    print(
        f"\ntargets (DR median <= {DR_TARGET_M:g} m; harsh <= {FLOOR_FACTOR:g}x floor{window}): "
        f"{verdict}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
