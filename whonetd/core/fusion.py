"""Extended Kalman filter: position, heading, wheel scale and yaw-rate bias from odometry and GNSS.

A pure model (no I/O, no clock, no globals): time only enters through ``dt_s`` of
:meth:`Filter.predict`, which the filter sums into its own elapsed-time counter. Positions
are east/north metres in a local tangent plane (the caller converts to/from lat/lon); the
track is radians clockwise from true north, the direction the nose points.

Time-correlated GNSS error: a receiver's position error is a slow random walk (Gauss-Markov,
metres, tau of tens of seconds), not white noise. Fusing 10 Hz fixes as independent 3 m
measurements would tell the filter it knows the position to centimetres within a minute and
drag scale and bias after the wander. Each fix is therefore weighted as the share of
independent information it carries: its variance is multiplied by ``2 tau / interval``
(``gnss_corr_time_s``, the interval since the last fused fix), so the information rate is
that of one independent sample per ``2 tau`` whatever the fix rate. The innovation gate
uses the receiver's own sigma, so a 100 m jump is still far outside it. Course and speed
over ground (Doppler, nearly white) get the same treatment with a 1 s correlation time.

What observes what: the wheel scale comes from the distance between fixes far apart and,
much faster, from the GNSS speed; the yaw-rate bias from the heading drifting against the
GNSS course (or the track of the fixes), and directly at every standstill (zero
angular-rate update). The heading starts unknown and is set by the first course above
``course_min_speed_mps`` or by two fixes ``heading_init_distance_m`` apart (rotated by the
odometry's own turn between them); until then fixes only move the position.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

# Sanity bounds on inputs (beyond them the input is ignored and counted).
MAX_SPEED_MPS: Final = 100.0  # m/s, |ds_m| / dt_s
MAX_TURN_RATE_RAD_S: Final = 3.0  # rad/s, |dpsi_rad| / dt_s (the DBC's yaw-rate range)
MAX_PREDICT_DT_S: Final = 60.0  # s, longer gaps are a restart, not a prediction
MIN_GNSS_SIGMA_M: Final = 0.1  # m, floor on a fix's claimed 1-sigma
MAX_GNSS_SIGMA_M: Final = 1000.0  # m, a fix claiming worse is useless
MIN_FUSE_INTERVAL_S: Final = 0.01  # s, floor on the interval used for the correlation weight
MAX_CORRECTION_M: Final = 10.0  # m, largest displacement correction accepted by displace()
STILL_SPEED_MPS: Final = 0.05  # m/s, slower wheels count as standing still
MOTION_EPS_M: Final = 1e-3  # m, smaller displacements do not change the remembered direction

CHI2_2DOF_999: Final = 13.816  # 99.9 % quantile of chi-square with 2 degrees of freedom
CHI2_1DOF_999: Final = 10.828  # 99.9 % quantile of chi-square with 1 degree of freedom
EPH_95_FACTOR: Final = 2.4477  # sqrt(-2 ln 0.05): 95 % radius of a circular 2-D Gaussian / sigma

SNAPSHOT_VERSION: Final = 1
N_STATES: Final = 5


class States:
    """Indices and slices of the state vector x, with units."""

    EAST_M = 0  # m, rear-axle centre, east of the tangent plane's origin
    NORTH_M = 1  # m, rear-axle centre, north of the origin
    TRACK_RAD = 2  # rad, heading clockwise from true north, in [0, 2 pi)
    WHEEL_SCALE = 3  # 1, multiplier on the odometry displacement (~1)
    YAW_BIAS_RAD_S = 4  # rad/s, gyro bias, counter-clockwise positive like the yaw rate
    POSITION_M = slice(0, 2)  # m, east and north
    CALIBRATION = slice(3, 5)  # wheel scale and yaw-rate bias


class UpdateResult(enum.Enum):
    """What a measurement did to the filter."""

    ACCEPTED = "accepted"  # fused
    REJECTED = "rejected"  # outside the innovation gate (or not yet usable), state unchanged
    INITIALISED = "initialised"  # (re)initialised position or heading instead of being fused
    IGNORED = "ignored"  # invalid input (non-finite, out of range) or below the speed threshold


@dataclass(frozen=True)
class FilterConfig:
    """Tuning of the filter; units in the names, densities per metre travelled or per second."""

    calibrate: bool = True  # False: wheel scale frozen at exactly 1, yaw bias at exactly 0
    antenna_forward_m: float = 0.0  # m, GNSS antenna ahead of the rear-axle centre
    gate_chi2: float = CHI2_2DOF_999  # position innovation gate, 2-dof Mahalanobis squared
    course_gate_chi2: float = CHI2_1DOF_999  # course innovation gate, 1-dof
    # Process noise of the odometry (white part; the scale error is a state).
    along_track_var_m2_per_m: float = 2e-4  # m^2/m: 1 km of driving adds 0.45 m (1-sigma)
    cross_track_var_m2_per_m: float = 1e-3  # m^2/m: lateral slip
    gyro_arw_rad_sqrt_s: float = 3e-4  # rad/sqrt(s): gyro angle random walk (0.017 deg/sqrt(s))
    # rad^2 per rad turned: a heading source's scale error (gyro sensitivity, track width) of
    # ~1 % errs 0.9 deg over a 90 deg corner; 1.6e-4 rad^2/rad gives that variance per corner.
    turn_var_rad2_per_rad: float = 1.6e-4
    wheel_heading_var_rad2_per_m: float = 1e-5  # rad^2/m: heading from the wheel speed difference
    wheel_scale_rw_per_sqrt_s: float = 1e-5  # 1/sqrt(s): tyre radius drift (warm-up, pressure)
    yaw_bias_rw_rad_s_per_sqrt_s: float = 3e-5  # rad/s/sqrt(s): bias drift, 0.03 deg/s in 5 min
    zaru_after_s: float = 1.0  # s standing still before the gyro reading is taken as its bias
    zaru_max_rate_deg_s: float = 1.0  # deg/s, larger readings at a standstill are a real turn
    zaru_gate_chi2: float = CHI2_1DOF_999  # ... and so are readings outside this bias gate
    # Initial uncertainty.
    wheel_scale_sigma0: float = 0.03  # 1: tyres within 3 % of the nominal radius
    yaw_bias_sigma0_rad_s: float = math.radians(1.0)  # rad/s
    # GNSS.
    gnss_sigma_m: float = 3.0  # m, 1-sigma per axis when the source gives none
    gnss_corr_time_s: float = 30.0  # s, correlation time of the GNSS position error
    reinit_rejections: int = 5  # consecutive rejected fixes ...
    reinit_after_s: float = 5.0  # ... spanning at least this long re-initialise the position
    reinit_repeat_s: float = 30.0  # s, a second re-initialisation this soon drops the heading too
    heading_init_distance_m: float = 30.0  # m, fix separation for a heading from two fixes
    # GNSS course over ground.
    course_min_speed_mps: float = 3.0  # m/s, slower courses are ignored
    course_sigma_deg: float = 1.0  # deg, floor (sideslip, receiver smoothing)
    course_speed_sigma_mps: float = 0.2  # m/s, velocity noise: course sigma = atan(this / speed)
    course_corr_time_s: float = 1.0  # s, correlation time of the course error
    course_reinit_after_s: float = 10.0  # s of consecutive rejected courses that reset the heading
    # GNSS speed over ground (Doppler): observes the wheel scale directly.
    fuse_speed: bool = True  # update_course() also fuses its speed through update_speed()
    speed_sigma_mps: float = 0.2  # m/s: receiver noise plus wheel/fix timing in accelerations
    speed_corr_time_s: float = 1.0  # s, correlation time of the speed error
    # Restore after the car was off.
    off_position_sigma_m: float = 1.0  # m, always added (parking manoeuvre not logged)
    off_position_rate_mps: float = 0.01  # m/s of being off, up to the cap (towing)
    off_position_cap_m: float = 100.0  # m
    off_track_sigma_deg: float = 2.0  # deg, always added
    off_track_rate_deg_s: float = 0.001  # deg/s of being off, up to the cap
    off_track_cap_deg: float = 30.0  # deg


def _wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi) rad."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _finite(*values: float) -> bool:
    """Whether every value is a finite number."""
    return all(math.isfinite(v) for v in values)


class Filter:
    """The EKF: state x (see :class:`States`), covariance P, plus initialisation bookkeeping."""

    def __init__(self, config: FilterConfig) -> None:
        """Start uninitialised at the origin, track 0, scale 1, bias 0."""
        self.config = config
        self._x = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
        self._P = np.zeros((N_STATES, N_STATES))
        self._P[States.TRACK_RAD, States.TRACK_RAD] = math.pi**2
        if config.calibrate:
            self._P[States.WHEEL_SCALE, States.WHEEL_SCALE] = config.wheel_scale_sigma0**2
            self._P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] = config.yaw_bias_sigma0_rad_s**2
        self._initialised = False
        self._heading_known = False
        self._t_s = 0.0  # s, sum of predict() dt_s: the filter's own clock
        self._last_fused_fix_t_s: float | None = None
        self._last_fused_course_t_s: float | None = None
        self._motion_sign = 1.0  # sign of the last non-negligible displacement
        self._speed_mps = 0.0  # signed rear-axle speed of the last prediction
        self._raw_speed_mps = 0.0  # the same before the wheel scale
        self._still_s = 0.0  # s the wheels have been standing still
        self._last_fused_speed_t_s: float | None = None
        self._track_rate_rad_s = 0.0  # clockwise track rate of the last prediction
        self._dist_since_fix_m = 0.0  # m travelled since the last fix, while heading is unknown
        self._anchor_m: np.ndarray | None = None  # antenna fix where the two-fix heading starts
        self._anchor_odo_m = np.zeros(2)  # odometry displacement since the anchor (state frame)
        self._reject_count = 0
        self._reject_since_t_s = 0.0
        self._course_reject_since_t_s: float | None = None
        self._last_reinit_t_s: float | None = None
        self._good_x = self._x.copy()
        self._good_P = self._P.copy()
        self.ignored_inputs = 0  # count of invalid predict/update inputs
        self.finite_resets = 0  # count of non-finite states replaced by the last good one

    # --- read-only views -----------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        """False until the first GNSS position (or a restore)."""
        return self._initialised

    @property
    def heading_known(self) -> bool:
        """False until a heading came from two fixes, a course or a restore."""
        return self._heading_known

    @property
    def x(self) -> np.ndarray:
        """Copy of the state vector (see :class:`States`)."""
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        """Copy of the state covariance."""
        return self._P.copy()

    @property
    def east_m(self) -> float:
        """Rear-axle centre, metres east of the tangent plane's origin."""
        return float(self._x[States.EAST_M])

    @property
    def north_m(self) -> float:
        """Rear-axle centre, metres north of the tangent plane's origin."""
        return float(self._x[States.NORTH_M])

    @property
    def track_deg(self) -> float:
        """Heading in degrees clockwise from true north, [0, 360)."""
        return math.degrees(self._x[States.TRACK_RAD]) % 360.0

    @property
    def wheel_scale(self) -> float:
        """Multiplier on the odometry displacement (1 when uncalibrated)."""
        return float(self._x[States.WHEEL_SCALE])

    @property
    def yaw_bias_rad_s(self) -> float:
        """Gyro bias in rad/s, counter-clockwise positive (0 when uncalibrated)."""
        return float(self._x[States.YAW_BIAS_RAD_S])

    @property
    def speed_mps(self) -> float:
        """Signed rear-axle speed of the last prediction, m/s (negative while reversing)."""
        return self._speed_mps

    def eph_m(self) -> float:
        """95 % horizontal position error, m: 2.4477 sqrt(largest eigenvalue of P's position block).

        Exact for a circular error, conservative for an elongated one; inf before initialisation.
        """
        if not self._initialised:
            return math.inf
        block = self._P[States.POSITION_M, States.POSITION_M]
        return EPH_95_FACTOR * math.sqrt(max(float(np.linalg.eigvalsh(block)[-1]), 0.0))

    # --- prediction ----------------------------------------------------------------------

    def predict(self, ds_m: float, dpsi_rad: float, dt_s: float, *, gyro: bool) -> None:
        """Dead-reckon one odometry step; invalid input is counted in ``ignored_inputs``.

        ``ds_m`` is the rear-axle displacement before the wheel scale (negative reversing),
        ``dpsi_rad`` the heading source's counter-clockwise increment over ``dt_s``: the
        integral of the measured yaw rate (``gyro=True``, the bias is subtracted) or the rear
        wheels' distance difference over the track width (``gyro=False``, scaled by the wheel
        scale like ``ds_m``; the bias is held). The position moves along the midpoint heading.

        Standing still (``zaru_after_s`` of wheels below ``STILL_SPEED_MPS``) with the gyro
        reading within ``zaru_max_rate_deg_s`` of the bias and inside the bias's innovation
        gate (``zaru_gate_chi2``: a creeping turn the wheels cannot see stays out), the car is
        not turning: the heading is held and the reading is fused as a measurement of the
        bias (a zero angular-rate update), unless uncalibrated.
        """
        if (
            not _finite(ds_m, dpsi_rad, dt_s)
            or dt_s < 0.0
            or dt_s > MAX_PREDICT_DT_S
            or abs(ds_m) > MAX_SPEED_MPS * dt_s
            or abs(dpsi_rad) > MAX_TURN_RATE_RAD_S * dt_s
        ):
            self.ignored_inputs += 1
            return
        cfg = self.config
        still = abs(ds_m) <= STILL_SPEED_MPS * dt_s
        self._still_s = self._still_s + dt_s if still else 0.0
        if (
            gyro
            and cfg.calibrate
            and dt_s > 0.0
            and self._still_s >= cfg.zaru_after_s
            and abs(dpsi_rad / dt_s - self._x[States.YAW_BIAS_RAD_S])
            < math.radians(cfg.zaru_max_rate_deg_s)
            and self._zero_rate_update(dpsi_rad / dt_s, dt_s)
        ):
            pass
        else:
            self._propagate(ds_m, dpsi_rad, dt_s, gyro=gyro)
        self._t_s += dt_s
        if abs(ds_m) > MOTION_EPS_M:
            self._motion_sign = math.copysign(1.0, ds_m)
        if dt_s > 0.0:
            self._raw_speed_mps = ds_m / dt_s
            self._speed_mps = self.wheel_scale * self._raw_speed_mps
        self._finish()

    def displace(self, ds_m: float) -> None:
        """Add a displacement along the current heading, before the wheel scale (WhONet's
        correction of the last second's physics distance, m, signed); invalid input counted."""
        if not _finite(ds_m) or abs(ds_m) > MAX_CORRECTION_M:
            self.ignored_inputs += 1
            return
        self._propagate(ds_m, 0.0, 0.0, gyro=True)
        self._finish()

    def _zero_rate_update(self, rate_rad_s: float, dt_s: float) -> bool:
        """Standing still: fuse the gyro's mean reading over ``dt_s`` as the bias plus white
        noise; False (nothing changed) when it is outside the gate, i.e. the car turns."""
        cfg = self.config
        q_bias = cfg.yaw_bias_rw_rad_s_per_sqrt_s**2 * dt_s
        R = cfg.gyro_arw_rad_sqrt_s**2 / dt_s
        y = rate_rad_s - self._x[States.YAW_BIAS_RAD_S]
        if y * y / (self._P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] + q_bias + R) > (
            cfg.zaru_gate_chi2
        ):
            return False
        self._P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] += q_bias
        self._P[States.WHEEL_SCALE, States.WHEEL_SCALE] += cfg.wheel_scale_rw_per_sqrt_s**2 * dt_s
        H = np.zeros((1, N_STATES))
        H[0, States.YAW_BIAS_RAD_S] = 1.0
        self._kalman(np.array([y]), H, np.array([[R]]))
        self._track_rate_rad_s = 0.0
        return True

    def _propagate(self, ds_m: float, dpsi_rad: float, dt_s: float, *, gyro: bool) -> None:
        """EKF time update for one odometry step (inputs already checked)."""
        cfg = self.config
        x = self._x
        scale = x[States.WHEEL_SCALE]
        bias = x[States.YAW_BIAS_RAD_S]
        if gyro:
            dtrack = -(dpsi_rad - bias * dt_s)
            dtrack_dscale, dtrack_dbias = 0.0, dt_s
            heading_var = cfg.gyro_arw_rad_sqrt_s**2 * dt_s
        else:
            dtrack = -scale * dpsi_rad
            dtrack_dscale, dtrack_dbias = -dpsi_rad, 0.0
            heading_var = cfg.wheel_heading_var_rad2_per_m * abs(scale * ds_m)
        heading_var += cfg.turn_var_rad2_per_rad * abs(dpsi_rad)
        mid = x[States.TRACK_RAD] + 0.5 * dtrack
        sin_m, cos_m = math.sin(mid), math.cos(mid)
        step = scale * ds_m

        F = np.eye(N_STATES)
        Q = np.zeros((N_STATES, N_STATES))
        pos = States.POSITION_M
        if self._heading_known:
            along = np.array([sin_m, cos_m])
            right = np.array([cos_m, -sin_m])
            F[States.EAST_M, States.TRACK_RAD] = step * cos_m
            F[States.NORTH_M, States.TRACK_RAD] = -step * sin_m
            F[pos, States.WHEEL_SCALE] = ds_m * along + 0.5 * dtrack_dscale * step * right
            F[pos, States.YAW_BIAS_RAD_S] = 0.5 * dtrack_dbias * step * right
            Q[pos, pos] = cfg.along_track_var_m2_per_m * abs(step) * np.outer(along, along)
            Q[pos, pos] += cfg.cross_track_var_m2_per_m * abs(step) * np.outer(right, right)
        else:
            # Direction unknown: the displacement since the last fix may point anywhere.
            d0 = self._dist_since_fix_m
            self._dist_since_fix_m = d0 + abs(step)
            Q[pos, pos] = ((d0 + abs(step)) ** 2 - d0**2) * np.eye(2)
            self._anchor_odo_m += step * np.array([sin_m, cos_m])
        F[States.TRACK_RAD, States.WHEEL_SCALE] = dtrack_dscale
        F[States.TRACK_RAD, States.YAW_BIAS_RAD_S] = dtrack_dbias
        Q[States.TRACK_RAD, States.TRACK_RAD] = heading_var
        if cfg.calibrate:
            Q[States.WHEEL_SCALE, States.WHEEL_SCALE] = cfg.wheel_scale_rw_per_sqrt_s**2 * dt_s
            Q[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] = (
                cfg.yaw_bias_rw_rad_s_per_sqrt_s**2 * dt_s
            )
        else:
            F[:, States.CALIBRATION] = 0.0

        x[States.EAST_M] += step * sin_m
        x[States.NORTH_M] += step * cos_m
        x[States.TRACK_RAD] = (x[States.TRACK_RAD] + dtrack) % (2.0 * math.pi)
        self._P = F @ self._P @ F.T + Q
        if dt_s > 0.0:
            self._track_rate_rad_s = dtrack / dt_s

    # --- GNSS position -------------------------------------------------------------------

    def update_position(
        self, east_m: float, north_m: float, sigma_m: float | None = None
    ) -> UpdateResult:
        """Fuse one GNSS antenna position (m, tangent plane) with its 1-sigma per axis (m;
        None: ``gnss_sigma_m``).

        The first fix initialises the position; a fix outside the innovation gate is
        REJECTED, unless ``reinit_rejections`` of them in a row span ``reinit_after_s``, in
        which case the position is re-initialised there (INITIALISED). Non-finite input and
        sigmas outside [0, 1000] m are IGNORED (a sigma below 0.1 m is raised to 0.1 m).
        """
        if sigma_m is None:
            sigma_m = self.config.gnss_sigma_m
        if not _finite(east_m, north_m, sigma_m) or not 0.0 <= sigma_m <= MAX_GNSS_SIGMA_M:
            self.ignored_inputs += 1
            return UpdateResult.IGNORED
        sigma = max(sigma_m, MIN_GNSS_SIGMA_M)
        z = np.array([east_m, north_m])
        if not self._initialised:
            self._init_position(z, sigma)
            self._initialised = True
            self._finish()
            return UpdateResult.INITIALISED
        if not self._heading_known:
            return self._update_position_headingless(z, sigma)

        cfg = self.config
        a = cfg.antenna_forward_m
        track = self._x[States.TRACK_RAD]
        sin_t, cos_t = math.sin(track), math.cos(track)
        h = self._x[States.POSITION_M] + a * np.array([sin_t, cos_t])
        H = np.zeros((2, N_STATES))
        H[0, States.EAST_M] = 1.0
        H[1, States.NORTH_M] = 1.0
        H[0, States.TRACK_RAD] = a * cos_t
        H[1, States.TRACK_RAD] = -a * sin_t
        y = z - h
        hph = H @ self._P @ H.T
        d2 = float(y @ np.linalg.solve(hph + sigma**2 * np.eye(2), y))
        if d2 > cfg.gate_chi2:
            return self._rejected_fix(z, sigma)
        R = sigma**2 * self._correlation_weight(cfg.gnss_corr_time_s, self._last_fused_fix_t_s)
        self._kalman(y, H, R * np.eye(2))
        self._after_fused_fix()
        return UpdateResult.ACCEPTED

    def _update_position_headingless(self, z: np.ndarray, sigma: float) -> UpdateResult:
        """Position-only fusion while the heading is unknown; may derive the heading."""
        cfg = self.config
        var = sigma**2 + cfg.antenna_forward_m**2  # the antenna may be anywhere around the axle
        y = z - self._x[States.POSITION_M]
        P_pos = self._P[States.POSITION_M, States.POSITION_M]
        d2 = float(y @ np.linalg.solve(P_pos + var * np.eye(2), y))
        if d2 > cfg.gate_chi2:
            return self._rejected_fix(z, sigma)
        H = np.zeros((2, N_STATES))
        H[0, States.EAST_M] = 1.0
        H[1, States.NORTH_M] = 1.0
        self._kalman(y, H, var * np.eye(2))
        self._after_fused_fix()
        self._try_heading_from_fixes(z, sigma)
        return UpdateResult.ACCEPTED

    def _try_heading_from_fixes(self, z: np.ndarray, sigma: float) -> None:
        """Heading from the chord between two fixes, corrected by the odometry's own turn."""
        cfg = self.config
        if self._anchor_m is None:
            self._set_anchor(z)
            return
        chord = z - self._anchor_m
        dist = float(np.hypot(*chord))
        if dist < cfg.heading_init_distance_m:
            return
        odo = self._anchor_odo_m
        odo_dist = float(np.hypot(*odo))
        if not 0.7 * dist <= odo_dist <= 1.4 * dist:
            self._set_anchor(z)  # odometry and GNSS disagree on the distance: start over
            return
        # The odometry displacement points at atan2(odo) in the state's (guessed) frame; the
        # fixes say it points at atan2(chord): rotate the heading by the difference.
        rotation = math.atan2(chord[0], chord[1]) - math.atan2(odo[0], odo[1])
        track = (self._x[States.TRACK_RAD] + rotation) % (2.0 * math.pi)
        sigma_track = math.hypot(2.0 * sigma, 2.0 * cfg.antenna_forward_m) / dist
        self._set_heading(track, sigma_track**2)
        self._x[States.POSITION_M] = z - cfg.antenna_forward_m * np.array(
            [math.sin(track), math.cos(track)]
        )
        self._finish()

    def _rejected_fix(self, z: np.ndarray, sigma: float) -> UpdateResult:
        """Count a gated-out fix; re-initialise the position after a long run of them."""
        cfg = self.config
        if self._reject_count == 0:
            self._reject_since_t_s = self._t_s
        self._reject_count += 1
        if (
            self._reject_count < cfg.reinit_rejections
            or self._t_s - self._reject_since_t_s < cfg.reinit_after_s
        ):
            return UpdateResult.REJECTED
        if (
            self._last_reinit_t_s is not None
            and self._t_s - self._last_reinit_t_s < cfg.reinit_repeat_s
        ):
            self._heading_known = False  # re-initialised twice in a row: the heading is off too
        self._last_reinit_t_s = self._t_s
        self._init_position(z, sigma)
        self._finish()
        return UpdateResult.INITIALISED

    def _init_position(self, z: np.ndarray, sigma: float) -> None:
        """Put the rear axle under the antenna fix ``z``; clear the position's correlations."""
        a = self.config.antenna_forward_m
        pos = States.POSITION_M
        self._P[pos, :] = 0.0
        self._P[:, pos] = 0.0
        if self._heading_known:
            track = self._x[States.TRACK_RAD]
            self._x[pos] = z - a * np.array([math.sin(track), math.cos(track)])
            self._P[pos, pos] = sigma**2 * np.eye(2)
        else:
            self._x[pos] = z
            self._P[pos, pos] = (sigma**2 + a**2) * np.eye(2)
            self._set_anchor(z)
        self._dist_since_fix_m = 0.0
        self._reject_count = 0
        self._last_fused_fix_t_s = self._t_s

    def _set_anchor(self, z: np.ndarray) -> None:
        """Start a two-fix heading estimate at fix ``z``."""
        self._anchor_m = z.copy()
        self._anchor_odo_m = np.zeros(2)

    def _after_fused_fix(self) -> None:
        """Bookkeeping after a fused fix."""
        self._reject_count = 0
        self._dist_since_fix_m = 0.0
        self._last_fused_fix_t_s = self._t_s

    # --- GNSS course ---------------------------------------------------------------------

    def update_course(
        self, course_deg: float, speed_mps: float, *, reversing: bool | None = None
    ) -> UpdateResult:
        """Fuse a GNSS course over ground (deg clockwise from north) at ``speed_mps`` (unsigned).

        Below ``course_min_speed_mps`` it is IGNORED. The course is the antenna's direction of
        travel: while reversing it is opposite the nose. ``reversing`` says so; None takes the
        sign of the last non-negligible odometry displacement. The antenna's sideways motion
        in a turn (lever arm times track rate) is part of the prediction. The first usable
        course sets an unknown heading (INITIALISED); a run of rejections lasting
        ``course_reinit_after_s`` resets it. With ``fuse_speed`` the speed is fused too
        (:meth:`update_speed`); the result returned is the course's.
        """
        if not _finite(course_deg, speed_mps) or speed_mps < 0.0 or speed_mps > MAX_SPEED_MPS:
            self.ignored_inputs += 1
            return UpdateResult.IGNORED
        cfg = self.config
        if cfg.fuse_speed:
            self.update_speed(speed_mps)
        if speed_mps < cfg.course_min_speed_mps:
            return UpdateResult.IGNORED
        backwards = (self._motion_sign < 0.0) if reversing is None else reversing
        v = -speed_mps if backwards else speed_mps
        # Antenna velocity = v * nose + a * track_rate * right, relative to the nose direction.
        lever = math.atan2(cfg.antenna_forward_m * self._track_rate_rad_s, v)
        z = math.radians(course_deg)
        var = (
            math.radians(cfg.course_sigma_deg) ** 2
            + math.atan2(cfg.course_speed_sigma_mps, speed_mps) ** 2
        )
        if not self._heading_known:
            self._set_heading(z - lever, var)
            if self._initialised:
                self._x[States.POSITION_M] -= cfg.antenna_forward_m * np.array(
                    [math.sin(z - lever), math.cos(z - lever)]
                )
            self._last_fused_course_t_s = self._t_s
            self._finish()
            return UpdateResult.INITIALISED
        y = _wrap_pi(z - (self._x[States.TRACK_RAD] + lever))
        p_track = self._P[States.TRACK_RAD, States.TRACK_RAD]
        if y * y / (p_track + var) > cfg.course_gate_chi2:
            if self._course_reject_since_t_s is None:
                self._course_reject_since_t_s = self._t_s
            elif self._t_s - self._course_reject_since_t_s >= cfg.course_reinit_after_s:
                self._course_reject_since_t_s = None
                self._set_heading(z - lever, var)
                self._last_fused_course_t_s = self._t_s
                self._finish()
                return UpdateResult.INITIALISED
            return UpdateResult.REJECTED
        self._course_reject_since_t_s = None
        H = np.zeros((1, N_STATES))
        H[0, States.TRACK_RAD] = 1.0
        R = var * self._correlation_weight(cfg.course_corr_time_s, self._last_fused_course_t_s)
        self._kalman(np.array([y]), H, np.array([[R]]))
        self._last_fused_course_t_s = self._t_s
        return UpdateResult.ACCEPTED

    def update_speed(self, speed_mps: float) -> UpdateResult:
        """Fuse a GNSS speed over ground (m/s, unsigned) as a wheel-scale measurement.

        The prediction is the antenna's speed from the last odometry step: the scaled axle
        speed and the lever arm's sideways speed in a turn. IGNORED below
        ``course_min_speed_mps`` (either speed), uncalibrated, or on invalid input;
        REJECTED outside ``course_gate_chi2``.
        """
        if not _finite(speed_mps) or speed_mps < 0.0 or speed_mps > MAX_SPEED_MPS:
            self.ignored_inputs += 1
            return UpdateResult.IGNORED
        cfg = self.config
        raw = abs(self._raw_speed_mps)
        if (
            not cfg.calibrate
            or speed_mps < cfg.course_min_speed_mps
            or raw < cfg.course_min_speed_mps
        ):
            return UpdateResult.IGNORED
        scale = self._x[States.WHEEL_SCALE]
        h = math.hypot(scale * raw, cfg.antenna_forward_m * self._track_rate_rad_s)
        H = np.zeros((1, N_STATES))
        H[0, States.WHEEL_SCALE] = scale * raw * raw / h
        y = speed_mps - h
        var = cfg.speed_sigma_mps**2
        if y * y / (float((H @ self._P @ H.T)[0, 0]) + var) > cfg.course_gate_chi2:
            return UpdateResult.REJECTED
        R = var * self._correlation_weight(cfg.speed_corr_time_s, self._last_fused_speed_t_s)
        self._kalman(np.array([y]), H, np.array([[R]]))
        self._last_fused_speed_t_s = self._t_s
        return UpdateResult.ACCEPTED

    def _set_heading(self, track_rad: float, var_rad2: float) -> None:
        """Set the heading with variance ``var_rad2``, uncorrelated with the rest."""
        self._x[States.TRACK_RAD] = track_rad % (2.0 * math.pi)
        self._P[States.TRACK_RAD, :] = 0.0
        self._P[:, States.TRACK_RAD] = 0.0
        self._P[States.TRACK_RAD, States.TRACK_RAD] = var_rad2
        self._heading_known = True
        self._anchor_m = None
        self._dist_since_fix_m = 0.0

    # --- shared machinery ----------------------------------------------------------------

    def _correlation_weight(self, tau_s: float, last_t_s: float | None) -> float:
        """Variance multiplier making a fix carry the information of its interval only."""
        if last_t_s is None:
            return 1.0
        interval = max(self._t_s - last_t_s, MIN_FUSE_INTERVAL_S)
        return max(1.0, 2.0 * tau_s / interval)

    def _kalman(self, y: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """Joseph-form EKF update with innovation y, Jacobian H and measurement noise R."""
        P = self._P
        S = H @ P @ H.T + R
        K = np.linalg.solve(S, H @ P).T
        if not self.config.calibrate:
            K[States.CALIBRATION, :] = 0.0
        self._x = self._x + K @ y
        self._x[States.TRACK_RAD] %= 2.0 * math.pi
        A = np.eye(N_STATES) - K @ H
        self._P = A @ P @ A.T + K @ R @ K.T
        self._finish()

    def _finish(self) -> None:
        """Keep P symmetric, calibration frozen if asked; fall back to the last good state."""
        self._P = 0.5 * (self._P + self._P.T)
        if not self.config.calibrate:
            self._x[States.WHEEL_SCALE] = 1.0
            self._x[States.YAW_BIAS_RAD_S] = 0.0
            self._P[States.CALIBRATION, :] = 0.0
            self._P[:, States.CALIBRATION] = 0.0
        if (
            np.all(np.isfinite(self._x))
            and np.all(np.isfinite(self._P))
            and np.all(np.diag(self._P) >= 0.0)
        ):
            self._good_x = self._x.copy()
            self._good_P = self._P.copy()
        else:
            self.finite_resets += 1
            self._x = self._good_x.copy()
            self._P = self._good_P.copy()

    # --- persistence ---------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """JSON-able state for the state file: x, P, initialised, heading_known."""
        return {
            "version": SNAPSHOT_VERSION,
            "x": [float(v) for v in self._x],
            "P": [[float(v) for v in row] for row in self._P],
            "initialised": self._initialised,
            "heading_known": self._heading_known,
        }

    def restore(self, snap: dict[str, Any], off_s: float) -> None:
        """Resume from :meth:`snapshot` after the car was off ``off_s`` seconds.

        Position and heading uncertainty grow with ``off_s`` (a parked car stays put, a
        towed one does not: the growth is capped; the re-initialisation after rejected
        fixes handles the rest). Raises ValueError naming the fault for a malformed
        snapshot (the state file's owner adds the file name).
        """
        try:
            x = np.array(snap["x"], dtype=float)
            P = np.array(snap["P"], dtype=float)
            initialised = snap["initialised"]
            heading_known = snap.get("heading_known", initialised)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"filter snapshot: missing or malformed field: {err}") from err
        if x.shape != (N_STATES,) or P.shape != (N_STATES, N_STATES):
            raise ValueError(
                f"filter snapshot: expected x of {N_STATES} and P of {N_STATES}x{N_STATES}, "
                f"got {x.shape} and {P.shape}"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise ValueError("filter snapshot: x or P holds a non-finite value")
        if not isinstance(initialised, bool) or not isinstance(heading_known, bool):
            raise ValueError("filter snapshot: initialised and heading_known must be booleans")
        if not _finite(off_s) or off_s < 0.0:
            off_s = 0.0
        cfg = self.config
        self._x = x
        self._P = 0.5 * (P + P.T)
        self._initialised = initialised
        self._heading_known = heading_known
        grow_pos = cfg.off_position_sigma_m + min(
            cfg.off_position_rate_mps * off_s, cfg.off_position_cap_m
        )
        grow_track = math.radians(
            cfg.off_track_sigma_deg + min(cfg.off_track_rate_deg_s * off_s, cfg.off_track_cap_deg)
        )
        self._P[States.POSITION_M, States.POSITION_M] += grow_pos**2 * np.eye(2)
        self._P[States.TRACK_RAD, States.TRACK_RAD] += grow_track**2
        self._last_fused_fix_t_s = None
        self._last_fused_course_t_s = None
        self._last_fused_speed_t_s = None
        self._reject_count = 0
        self._anchor_m = None
        self._dist_since_fix_m = 0.0
        self._good_x = self._x.copy()
        self._good_P = self._P.copy()
        self._finish()

    def reset_calibration(self) -> None:
        """Wheel scale back to 1 and yaw-rate bias to 0 with their initial uncertainty (after a
        tyre change); their correlations with position and heading are dropped."""
        cal = States.CALIBRATION
        self._x[cal] = (1.0, 0.0)
        self._P[cal, :] = 0.0
        self._P[:, cal] = 0.0
        if self.config.calibrate:
            cfg = self.config
            self._P[States.WHEEL_SCALE, States.WHEEL_SCALE] = cfg.wheel_scale_sigma0**2
            self._P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] = cfg.yaw_bias_sigma0_rad_s**2
        self._good_x = self._x.copy()
        self._good_P = self._P.copy()
