"""Sensors: what the ABS/ESC module and the GNSS receiver make of the true motion.

Every function is pure: true motion and a numpy Generator in, readings out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Final

import numpy as np

from whonetd.sim.vehicle import NOMINAL_RADIUS_M, Motion, ar1, gauss_markov

TEETH: Final = 48  # tone-ring teeth per revolution (the hatchback's and the van's)
WHEEL_PERIOD_S: Final = 0.02  # WHEEL_SPEEDS and YAW_RATE frame period (50 Hz)
GNSS_PERIOD_S: Final = 0.1  # GNSS fix period (10 Hz)
EARTH_RATE_RAD_S: Final = 7.2921159e-5


@dataclass(frozen=True)
class SensorParams:
    """Per-drive sensor errors. Angles in deg/s, distances in m, speeds in m/s."""

    dropout_speed_mps: float = 0.7
    tooth_pitch_sd: float = 0.002
    yaw_bias_deg_s: float = 0.0
    yaw_scale_error: float = 0.0
    yaw_drift_sd_deg_s: float = 0.02
    yaw_drift_tau_s: float = 600.0
    yaw_noise_deg_s: float = 0.08
    yaw_lsb_deg_s: float = 0.0
    accel_bias_mps2: tuple[float, float] = (0.0, 0.0)
    accel_noise_mps2: float = 0.03
    gnss_sigma_m: float = 2.0
    gnss_tau_s: float = 40.0
    gnss_white_m: float = 0.03
    antenna_forward_m: float = 1.2
    jitter_s: float = 0.0003
    noise: bool = True
    ideal_wheels: bool = False
    teeth: int = TEETH
    radius_m: float = NOMINAL_RADIUS_M  # the car's nominal radius, for the drop-out timeout


def frame_times(
    rng: np.random.Generator, duration_s: float, period_s: float, offset_s: float, jitter_s: float
) -> np.ndarray:
    """Send times (s) of a periodic frame: ``k period + offset`` plus clipped Gaussian jitter.

    Bus arbitration and ECU task scheduling delay a periodic frame by a fraction of a
    millisecond at 500 kbit/s; jitter is clipped to +-3 sigma and never reorders frames.
    """
    k = np.arange(int(np.floor((duration_s - offset_s) / period_s)) + 1)
    j = np.clip(rng.normal(0.0, jitter_s, len(k)), -3 * jitter_s, 3 * jitter_s)
    return k * period_s + offset_s + j


def wheel_readings(
    motion: Motion, times_s: np.ndarray, p: SensorParams, rng: np.random.Generator
) -> np.ndarray:
    """Wheel speeds (rad/s, signed, shape ``(4, n)``) as the ABS module reports them.

    Each wheel carries a 48-tooth tone ring read by an active (Hall, direction-sensing)
    sensor. At each frame the module divides the teeth that passed since the last edge
    before the previous frame by the time between those edges (edge-period timing over one
    20 ms frame period), ``w = n 2pi/48 / (t_last - t_first)``. With no edge in the frame
    it reports at most ``2pi/48 / (t - t_last)`` (the speed is no larger than that), and
    once no edge has come for ``(2pi/48) R / v_drop``, or the last two edges were further
    apart than that, it reports 0: below walking pace
    (``dropout_speed_mps``, 0.5-1 m/s) a stopped wheel cannot be told from a slow one.
    Teeth are not evenly spaced (pitch error ``tooth_pitch_sd`` of a pitch, fixed per
    wheel), which adds a ripple at the wheel's rotation frequency. The sign is the wheel's
    sense of rotation at its last edge. CAN quantisation (0.01 rad/s) is applied by the
    frame encoder. ``ideal_wheels`` reports instead each wheel's exact mean angular speed
    over the frame period (no teeth, no drop-out): the reference for what the sensor adds.
    """
    if p.ideal_wheels:
        return _mean_speeds(motion, times_s)
    teeth = p.teeth
    pitch = 2 * np.pi / teeth
    timeout = pitch * p.radius_m / p.dropout_speed_mps
    t = motion.t_s
    out = np.zeros((4, len(times_s)))
    for w in range(4):
        om = motion.omega_rad_s[w]
        travel = np.concatenate([[0.0], np.cumsum(0.5 * (np.abs(om[1:]) + np.abs(om[:-1])))])
        travel *= t[1] - t[0]
        phase = rng.uniform(0.0, 1.0)
        n_edges = int(travel[-1] / pitch) + 2
        idx = np.arange(n_edges)
        err = rng.normal(0.0, p.tooth_pitch_sd, teeth) if p.noise else np.zeros(teeth)
        edge_angle = (idx + phase + err[idx % teeth]) * pitch
        edge_angle = edge_angle[edge_angle <= travel[-1]]
        # travel is non-decreasing; edges at a standstill plateau map to its start
        edge_t = np.interp(edge_angle, travel, t)
        j = np.searchsorted(edge_t, times_s, side="right") - 1
        j0 = np.searchsorted(edge_t, times_s - WHEEL_PERIOD_S, side="right") - 1
        valid = j0 >= 0
        jj, jj0 = np.maximum(j, 0), np.maximum(j0, 0)
        span = edge_t[jj] - edge_t[jj0]
        counted = (jj - jj0) * pitch / np.where(span > 0, span, np.inf)
        prev = np.maximum(jj - 1, 0)
        last_period = edge_t[jj] - edge_t[prev]
        held = np.where(last_period > 0, pitch / np.where(last_period > 0, last_period, 1), 0.0)
        since = times_s - edge_t[jj]
        bound = pitch / np.maximum(since, 1e-9)
        idle = np.minimum(held, bound)
        speed = np.where(jj > jj0, counted, idle)
        fresh = (since <= timeout) & (last_period <= timeout)
        speed = np.where(valid & (j >= 1) & fresh, speed, 0.0)
        sense = np.sign(np.interp(edge_t[jj], t, om))
        out[w] = speed * np.where(sense == 0, 1.0, sense)
    return out


def _mean_speeds(motion: Motion, times_s: np.ndarray) -> np.ndarray:
    """Each wheel's exact signed mean angular speed (rad/s) over the frame period to each time."""
    t = motion.t_s
    om = motion.omega_rad_s
    steps = np.cumsum(0.5 * (om[:, 1:] + om[:, :-1]), axis=1) * (t[1] - t[0])
    angle = np.concatenate([np.zeros((4, 1)), steps], axis=1)
    start = times_s - WHEEL_PERIOD_S
    return np.stack(
        [(np.interp(times_s, t, a) - np.interp(start, t, a)) / WHEEL_PERIOD_S for a in angle]
    )


def yaw_readings(
    motion: Motion, times_s: np.ndarray, p: SensorParams, lat_deg: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Yaw rate (rad/s, CCW positive) from the ESC's MEMS gyro, and its whole bias
    ``b + d(t) + Omega_E sin(lat)`` at each reading (rad/s: what a filter's bias should
    track).

    ``r_m = (1 + e_s) r + b + d(t) + Omega_E sin(lat) + n``: per-drive bias ``b``
    (``yaw_bias_deg_s``, a few tenths of a deg/s after power-up, typical of automotive MEMS
    rate sensors), scale error ``e_s`` (+-1 %), a slow Gauss-Markov drift ``d`` (0.02 deg/s,
    600 s: temperature of a warmed-up sensor), white noise (0.08 deg/s at 50 Hz, about
    0.016 deg/s/sqrt(Hz)), and the vertical component of the Earth's rotation (CCW in the
    northern hemisphere, +0.0033 deg/s in Coventry), which a gyro cannot help sensing.
    With ``yaw_lsb_deg_s`` the reading is rounded to that resolution, as an ECU with a
    coarse signal sends it (Toyota's 10-bit yaw rate: 0.244 deg/s, three times the noise, so
    the noise only partly dithers it); the bias returned is the sensor's, before rounding.
    """
    r = np.interp(times_s, motion.t_s, motion.yaw_rate_rad_s)
    earth = EARTH_RATE_RAD_S * np.sin(np.radians(lat_deg))
    out = (1 + p.yaw_scale_error) * r + np.radians(p.yaw_bias_deg_s) + earth
    bias = np.full(len(times_s), np.radians(p.yaw_bias_deg_s) + earth)
    if p.noise:
        dt = WHEEL_PERIOD_S
        drift = np.radians(
            gauss_markov(rng, (len(times_s),), p.yaw_drift_sd_deg_s, p.yaw_drift_tau_s, dt)
        )
        out = out + drift
        bias = bias + drift
        out = out + np.radians(rng.normal(0.0, p.yaw_noise_deg_s, len(times_s)))
    if p.yaw_lsb_deg_s > 0.0:
        lsb = np.radians(p.yaw_lsb_deg_s)
        out = np.round(out / lsb) * lsb
    return out, bias


def accel_readings(
    motion: Motion, times_s: np.ndarray, p: SensorParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Body accelerations (m/s^2): longitudinal ``dv/dt`` and lateral ``v r`` plus bias, noise."""
    ax = np.interp(times_s, motion.t_s, motion.a_x_mps2) + p.accel_bias_mps2[0]
    ay = np.interp(times_s, motion.t_s, motion.a_y_mps2) + p.accel_bias_mps2[1]
    if p.noise:
        ax = ax + rng.normal(0.0, p.accel_noise_mps2, len(times_s))
        ay = ay + rng.normal(0.0, p.accel_noise_mps2, len(times_s))
    return ax, ay


@dataclass(frozen=True)
class Receiver:
    """A GNSS receiver's error model, per axis (east, north), in metres and seconds.

    The error is the sum of independent parts: a slow absolute error of per-axis sigma drawn
    uniformly from ``slow_sigma_m`` for each drive, wandering with time constant
    ``slow_tau_s`` (``slow_order`` 2: white noise through two first-order lags, smooth from
    fix to fix as a carrier-smoothed receiver's is; 1: a first-order Gauss-Markov process);
    a short-term first-order Gauss-Markov part (``short_sigma_m``, ``short_tau_s``); white
    noise ``white_m``; and multipath jumps: at Poisson times (``multipath_rate_hz``) the
    multipath offset is drawn anew, zero with probability ``1 - multipath_share`` and
    otherwise Gaussian of sigma ``multipath_sigma_m``; and flicker: short reflections
    (non-line-of-sight signals between buildings) that come after an off time of mean
    ``flicker_off_s`` and last ``flicker_on_s`` on average (both exponential), each with a
    Gaussian offset of sigma ``flicker_sigma_m``. :func:`receiver_covariance` gives the
    covariance of exactly this process, for estimators that are told the truth.
    """

    period_s: float
    slow_sigma_m: tuple[float, float]
    slow_tau_s: float
    slow_order: int = 2
    short_sigma_m: float = 0.0
    short_tau_s: float = 1.0
    white_m: float = 0.0
    multipath_rate_hz: float = 0.0
    multipath_share: float = 0.0
    multipath_sigma_m: float = 0.0
    flicker_on_s: float = 1.0
    flicker_off_s: float = 10.0
    flicker_sigma_m: float = 0.0


CONSUMER: Final = Receiver(0.1, (0.7, 2.1), 120.0, 2, 0.155, 2.0, 0.06)

URBAN: Final = Receiver(
    0.2,
    (2.0, 3.0),
    60.0,
    1,
    white_m=0.3,
    multipath_rate_hz=1 / 15.0,
    multipath_share=0.5,
    multipath_sigma_m=4.0,
)

RECEIVERS: Final = {
    # A consumer (u-blox class) receiver as measured on a real car: 1-3 m absolute error
    # (horizontal, i.e. 0.7-2.1 m per axis) wandering over minutes, while position
    # differences are off by about 0.22 m over 1 s, 0.31 m over 5 s, 0.40 m over 20 s.
    "consumer": CONSUMER,
    "consumer_5hz": dataclasses.replace(CONSUMER, period_s=0.2),
    # ... at 1 Hz, as many receivers (and gpsd's default) report: the same error process,
    # a tenth of the fixes.
    "consumer_1hz": dataclasses.replace(CONSUMER, period_s=1.0),
    # A harsh urban receiver: first-order Gauss-Markov of 2-3 m, tau 60 s, 0.3 m white,
    # and multipath offsets of 4 m that come and go every 15 s on average, 5 Hz.
    "urban": URBAN,
    # ... and reflections of 5 m that flicker on for 1.5 s every 15 s on average (gaps
    # between buildings): fixes that flip between two tracks within seconds.
    "urban_flicker": dataclasses.replace(
        URBAN, flicker_on_s=1.5, flicker_off_s=15.0, flicker_sigma_m=5.0
    ),
    # ... the harsh one at 1 Hz
    "urban_1hz": dataclasses.replace(URBAN, period_s=1.0),
}


def receiver_covariance(rx: Receiver, slow_sigma_m: float, t_s: np.ndarray) -> np.ndarray:
    """Covariance (m^2) of one axis of the receiver's error at the times ``t_s`` (s).

    Slow part ``s^2 (1 + u) e^-u`` (second order, ``u = |dt| / tau``) or ``s^2 e^-u`` (first
    order); short part ``s_s^2 e^(-|dt| / tau_s)``; multipath ``share s_m^2 e^(-rate |dt|)``
    (the chance that no new offset was drawn in between); flicker ``p s_f^2 e^(-|dt| / on)``
    (on at the first time with the stationary chance ``p``, and the same reflection still
    there at the second); white on the diagonal.
    """
    dt = np.abs(np.subtract.outer(t_s, t_s))
    u = dt / rx.slow_tau_s
    slow = (1.0 + u) * np.exp(-u) if rx.slow_order == 2 else np.exp(-u)
    cov = slow_sigma_m**2 * slow
    if rx.short_sigma_m > 0.0:
        cov = cov + rx.short_sigma_m**2 * np.exp(-dt / rx.short_tau_s)
    if rx.multipath_share > 0.0:
        cov = cov + rx.multipath_share * rx.multipath_sigma_m**2 * np.exp(
            -rx.multipath_rate_hz * dt
        )
    if rx.flicker_sigma_m > 0.0:
        _start, stay, share = _flicker_chances(rx)
        k = dt / rx.period_s
        cov = cov + share * rx.flicker_sigma_m**2 * stay**k
    return cov + rx.white_m**2 * np.eye(len(t_s))


def _flicker_chances(rx: Receiver) -> tuple[float, float, float]:
    """The flicker's chances per fix period: that a reflection starts at a fix when none is
    on, that one on is still on at the next fix, and that one is on (stationary)."""
    start = 1.0 - float(np.exp(-rx.period_s / rx.flicker_off_s))
    stay = float(np.exp(-rx.period_s / rx.flicker_on_s))
    return start, stay, start / (start + 1.0 - stay)


@dataclass(frozen=True)
class GnssError:
    """A drive's receiver error at each fix epoch (m, shape ``(2, n)`` east/north).

    ``slow_m`` is the slow absolute part alone (what a filter cannot see in seconds and a
    dead-reckoning score takes out); ``total_m`` everything the fixes carry;
    ``slow_sigma_m`` the per-axis sigma drawn for this drive.
    """

    total_m: np.ndarray
    slow_m: np.ndarray
    slow_sigma_m: float


def _cascade(
    rng: np.random.Generator, n: int, sigma: float, tau_s: float, dt_s: float
) -> np.ndarray:
    """Two cascaded first-order lags of white noise, scaled to ``sigma``, shape ``(2, n)``."""
    a = float(np.exp(-dt_s / tau_s))
    warm = int(5 * tau_s / dt_s)
    w = rng.normal(0.0, 1.0, (2, n + warm))
    x = ar1(ar1(w, a), a)[:, warm:]
    var = (1 + a * a) / (1 - a * a) ** 3  # stationary variance of two cascaded AR(1) lags
    return x * sigma / np.sqrt(var)


def _multipath(rng: np.random.Generator, n: int, rx: Receiver) -> np.ndarray:
    """Piecewise-constant multipath offsets (m, ``(2, n)``), redrawn at Poisson times."""
    p_new = 1.0 - float(np.exp(-rx.multipath_rate_hz * rx.period_s))
    new = rng.random(n) < p_new
    new[0] = True
    on = rng.random(n) < rx.multipath_share
    value = np.where(on, rng.normal(0.0, rx.multipath_sigma_m, (2, n)), 0.0)
    last = np.maximum.accumulate(np.where(new, np.arange(n), 0))
    return value[:, last]


def _flicker(rng: np.random.Generator, n: int, rx: Receiver) -> np.ndarray:
    """Short reflections (m, ``(2, n)``): on and off in turn for exponential times (per fix:
    a reflection starts or ends with constant chances), each with its own offset; the
    first fix is on with the stationary chance."""
    start, stay, share = _flicker_chances(rx)
    draws = rng.random(n)
    values = rng.normal(0.0, rx.flicker_sigma_m, (2, n))
    out = np.zeros((2, n))
    on = bool(rng.random() < share)
    current = values[:, 0]
    for k in range(n):
        if k > 0:
            if on:
                on = bool(draws[k] < stay)
            elif draws[k] < start:
                on, current = True, values[:, k]
        if on:
            out[:, k] = current
    return out


def receiver_error(
    rng: np.random.Generator, n: int, rx: Receiver, slow_sigma_m: float | None = None
) -> GnssError:
    """The error of ``n`` fixes of receiver ``rx`` (one every ``rx.period_s``).

    ``slow_sigma_m`` fixes the slow part's per-axis sigma (default: drawn from the
    receiver's range).
    """
    if slow_sigma_m is None:
        lo, hi = rx.slow_sigma_m
        slow_sigma_m = float(rng.uniform(lo, hi))
    dt = rx.period_s
    if rx.slow_order == 2:
        slow = _cascade(rng, n, slow_sigma_m, rx.slow_tau_s, dt)
    else:
        slow = gauss_markov(rng, (2, n), slow_sigma_m, rx.slow_tau_s, dt)
    total = slow.copy()
    if rx.short_sigma_m > 0.0:
        total += gauss_markov(rng, (2, n), rx.short_sigma_m, rx.short_tau_s, dt)
    if rx.multipath_share > 0.0:
        total += _multipath(rng, n, rx)
    if rx.flicker_sigma_m > 0.0:
        total += _flicker(rng, n, rx)
    total += rng.normal(0.0, rx.white_m, (2, n))
    return GnssError(total, slow, slow_sigma_m)


def legacy_receiver(p: SensorParams) -> Receiver:
    """The simulator's original receiver, from the drive's ``gnss_sigma_m`` and ``gnss_tau_s``.

    A second-order Gauss-Markov process per axis scaled to ``gnss_sigma_m``: about 3 m
    horizontal RMS, the +-3 m the paper quotes for its receiver, wandering over tens of
    seconds yet smooth from fix to fix; plus ``gnss_white_m`` of white noise, 10 Hz.
    """
    sigma = (p.gnss_sigma_m, p.gnss_sigma_m)
    return Receiver(GNSS_PERIOD_S, sigma, p.gnss_tau_s, 2, white_m=p.gnss_white_m)


@dataclass
class GnssTrack:
    """Antenna positions in the local plane (m) and what the receiver reports at each fix.

    ``error`` is the receiver error the positions carry (with its slow part on its own).
    """

    t_s: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    speed_mps: np.ndarray
    course_deg: np.ndarray
    hdop: np.ndarray
    num_sats: np.ndarray
    error: GnssError | None = None


def gnss_track(
    motion: Motion,
    epochs_s: np.ndarray,
    p: SensorParams,
    rng: np.random.Generator,
    receiver: Receiver | None = None,
) -> GnssTrack:
    """GNSS fixes of the antenna, ``antenna_forward_m`` ahead of the rear axle on the body axis.

    ``receiver`` None is :func:`legacy_receiver`. Speed and course over ground are the
    antenna's own velocity (rear-axle velocity, sideslip included, plus ``r x d``) with
    0.05 m/s and 0.3 deg of noise; course is held below 0.5 m/s where receivers stop updating
    it. HDOP (0.7-1.6) and satellites (7-14) wander slowly.
    """
    t = motion.t_s
    h = np.interp(epochs_s, t, motion.heading_rad)
    travel = np.interp(epochs_s, t, motion.travel_rad())
    v = np.interp(epochs_s, t, motion.v_mps)
    r = np.interp(epochs_s, t, motion.yaw_rate_rad_s)
    d = p.antenna_forward_m
    if p.noise:
        rx = legacy_receiver(p) if receiver is None else receiver
        slow_sigma = p.gnss_sigma_m if receiver is None else None
        error = receiver_error(rng, len(epochs_s), rx, slow_sigma)
    else:
        zero = np.zeros((2, len(epochs_s)))
        error = GnssError(zero, zero, 0.0)
    err = error.total_m
    east = np.interp(epochs_s, t, motion.east_m) + d * np.cos(h) + err[0]
    north = np.interp(epochs_s, t, motion.north_m) + d * np.sin(h) + err[1]
    # antenna velocity in the plane: the rear axle's v along its travel (the body axis less
    # its sideslip), r d across the body axis (to the left)
    ve = v * np.cos(travel) - r * d * np.sin(h)
    vn = v * np.sin(travel) + r * d * np.cos(h)
    speed = np.hypot(ve, vn)
    course = np.degrees(np.arctan2(ve, vn)) % 360.0
    noisy = p.noise
    if noisy:
        speed = np.abs(speed + rng.normal(0.0, 0.05, len(speed)))
        course = (course + rng.normal(0.0, 0.3, len(course))) % 360.0
    moving = speed > 0.5
    if moving.any():
        last = np.maximum.accumulate(np.where(moving, np.arange(len(course)), 0))
        first = int(np.argmax(moving))
        course = course[np.where(last > 0, last, first)]
    slow = gauss_markov(rng, (2, len(epochs_s)), 1.0, 120.0, GNSS_PERIOD_S)
    hdop = np.clip(1.05 + 0.2 * slow[0], 0.7, 1.6)
    sats = np.clip(np.round(10.5 + 1.8 * slow[1]), 7, 14).astype(int)
    return GnssTrack(epochs_s, east, north, speed, course, hdop, sats, error)


def heading_to_track_deg(heading_rad: np.ndarray) -> np.ndarray:
    """Plane heading (CCW from east, rad) to grid track (deg clockwise from north)."""
    return (90.0 - np.degrees(heading_rad)) % 360.0
