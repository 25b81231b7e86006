"""Extended Kalman filter: position, heading, wheel scale and yaw-rate bias and sensitivity from
odometry and GNSS.

A pure model (no I/O, no clock, no globals): time only enters through ``dt_s`` of
:meth:`Filter.predict`, which the filter sums into its own elapsed-time counter. Positions
are east/north metres in a local tangent plane (the caller converts to/from lat/lon); the
track is radians clockwise from true north, the direction the nose points.

Receiver error as states: a receiver's position error is mostly slow (atmosphere, orbits,
multipath that changes with the geometry: 1-3 m wandering over minutes), with a small fast
part. The filter carries the slow part as Gauss-Markov states (east and north, sigma = the
fix's claimed sigma times ``gnss_sigma_factor``, ``gnss_tau_s``), of first order
(``gnss_order`` 1: it wanders from fix to fix, as an urban receiver's multipath does) or of
second order (2: with its rate as two more states, smooth from fix to fix, as a consumer
receiver's own smoothing makes it; the same sigma and time constant, yet over 20 s its
differences are a third of the first order's). :mod:`whonetd.core.bank` lets the fixes
choose. The filter treats the rest as white (``gnss_white_m``, at least
``gnss_white_density_m2s`` over the interval since the last fix, so 10 Hz fixes are not
counted as ten times the information of 1 Hz ones). Absolute
position then stays as uncertain as the receiver is, while the differences between fixes
(the track) reach the heading, yaw-rate bias and wheel scale at nearly full weight: they
calibrate within seconds, not minutes. Course and speed over ground (Doppler, nearly white)
are fused beside them with a 1 s correlation time.

What observes what: the wheel scale comes from the distance between fixes and, much faster,
from the GNSS speed; the yaw-rate bias from the track's curvature against the gyro (or the
GNSS course), and directly at every standstill (zero angular-rate update); the yaw-rate
sensor's sensitivity error from the heading change of every turn against the track's. The heading
starts unknown and is set by the first course above ``course_min_speed_mps`` or by two fixes
``heading_init_distance_m`` apart (rotated by the odometry's own turn between them); until
then fixes only move the position, and with ``heading_rewind`` the filter then goes back to
the first of the two with the heading and takes the odometry and fixes since again.

Uncertainty grows with time as well as distance (``position_var_m2_per_s`` while moving).
Without wheel data the filter coasts (:meth:`Filter.coast`): it moves with a velocity
learnt from the fixes (or the GNSS course and speed), its position uncertainty growing at
``coast_var_m2_per_s``, so it neither freezes nor gates out the fixes that come.
"""

from __future__ import annotations

import copy
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from whonetd.errors import SnapshotError

# Sanity bounds on inputs (beyond them the input is ignored and counted).
MAX_SPEED_MPS: Final = 100.0  # m/s, |ds_m| / dt_s
MAX_TURN_RATE_RAD_S: Final = 3.0  # rad/s, |dpsi_rad| / dt_s (the DBC's yaw-rate range)
MAX_PREDICT_DT_S: Final = 60.0  # s, longer gaps are a restart, not a prediction
MIN_GNSS_SIGMA_M: Final = 0.1  # m, floor on a fix's claimed 1-sigma
MAX_GNSS_SIGMA_M: Final = 1000.0  # m, a fix claiming worse is useless
MIN_FUSE_INTERVAL_S: Final = 0.01  # s, floor on the interval used for the correlation weight
MAX_CORRECTION_M: Final = 10.0  # m, largest displacement correction accepted by displace()
STILL_SPEED_MPS: Final = 0.05  # m/s, slower wheels count as standing still
MAX_REWIND_CALLS: Final = 3000  # inputs kept while the heading is unknown, for the rewind
MOTION_EPS_M: Final = 1e-3  # m, smaller displacements do not change the remembered direction

CHI2_2DOF_999: Final = 13.816  # 99.9 % quantile of chi-square with 2 degrees of freedom
CHI2_2DOF_99: Final = 9.210  # 99 % quantile of chi-square with 2 degrees of freedom
CHI2_1DOF_999: Final = 10.828  # 99.9 % quantile of chi-square with 1 degree of freedom
EPH_95_FACTOR: Final = 2.4477  # sqrt(-2 ln 0.05): 95 % radius of a circular 2-D Gaussian / sigma

SNAPSHOT_VERSION: Final = 4
N_STATES: Final = 10
N_STATES_V1: Final = 5  # snapshot version 1: position, track, scale, bias (no receiver error)
N_STATES_V2: Final = 7  # snapshot version 2: ... and the receiver error (no yaw-rate scale)
N_STATES_V3: Final = 8  # snapshot version 3: ... and the yaw-rate scale (no receiver rate)
# Ranges a restored state must lie in (beyond them the snapshot is not this filter's).
MAX_POSITION_M: Final = 1e7
WHEEL_SCALE_RANGE: Final = (0.5, 1.5)
MAX_YAW_BIAS_RAD_S: Final = math.radians(10.0)
MAX_RECEIVER_ERROR_M: Final = 1000.0
MAX_RECEIVER_RATE_MPS: Final = 10.0
MAX_YAW_SCALE_ERROR: Final = 0.2


class States:
    """Indices and slices of the state vector x, with units."""

    EAST_M = 0  # m, rear-axle centre, east of the tangent plane's origin
    NORTH_M = 1  # m, rear-axle centre, north of the origin
    TRACK_RAD = 2  # rad, heading clockwise from true north, in [0, 2 pi)
    WHEEL_SCALE = 3  # 1, multiplier on the odometry displacement (~1)
    YAW_BIAS_RAD_S = 4  # rad/s, gyro bias, counter-clockwise positive like the yaw rate
    RECEIVER_EAST_M = 5  # m, the receiver's slow (Gauss-Markov) error, east
    RECEIVER_NORTH_M = 6  # m, ... north: a fix = antenna position + this + white noise
    YAW_SCALE_ERROR = 7  # 1, the yaw-rate sensor's sensitivity error: it reads (1 + this) x
    RECEIVER_RATE_EAST_MPS = 8  # m/s, the receiver's slow error's rate, east (second order;
    RECEIVER_RATE_NORTH_MPS = 9  # ... north; both held at zero with the first-order receiver)
    POSITION_M = slice(0, 2)  # m, east and north
    CALIBRATION = slice(3, 5)  # wheel scale and yaw-rate bias
    LEARNT = (WHEEL_SCALE, YAW_BIAS_RAD_S, YAW_SCALE_ERROR)  # frozen at priors uncalibrated
    RECEIVER_M = slice(5, 7)  # m, the receiver's slow error, east and north
    RECEIVER_RATE_MPS = slice(8, 10)  # m/s, its rate, east and north
    RECEIVER_ALL = (5, 6, 8, 9)  # the receiver's error east and north, and their rates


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
    # rad^2 per rad turned: the wheels' heading's scale error (track width, tyre radii) of
    # ~1 % errs 0.9 deg over a 90 deg corner; 1.6e-4 rad^2/rad gives that variance per corner.
    turn_var_rad2_per_rad: float = 1.6e-4
    # ... and what the gyro's turns have beside its sensitivity, which is a state of its own
    # (nonlinearity, mounting tilt): 0.3 % of a corner, a tenth of the variance above
    gyro_turn_var_rad2_per_rad: float = 1.6e-5
    wheel_heading_var_rad2_per_m: float = 1e-5  # rad^2/m: heading from the wheel speed difference
    # deg per m/s^2 of lateral acceleration: in a corner the rear axle slides to the outside
    # at its tyres' slip angle, so it travels less into the turn than it points (a cornering
    # coefficient of 0.2/deg, a passenger car's: Gillespie, ch. 6); 0 moves it along the nose
    rear_slip_deg_per_mps2: float = 0.5
    position_var_m2_per_s: float = 0.01  # m^2/s while moving: unmodelled error grows with time
    wheel_scale_rw_per_sqrt_s: float = 1e-5  # 1/sqrt(s): tyre radius drift (warm-up, pressure)
    yaw_bias_rw_rad_s_per_sqrt_s: float = 3e-5  # rad/s/sqrt(s): bias drift, 0.03 deg/s in 5 min
    yaw_scale_rw_per_sqrt_s: float = 1e-5  # 1/sqrt(s): drift of the gyro's sensitivity
    zaru_after_s: float = 1.0  # s standing still before the gyro reading is taken as its bias
    zaru_max_rate_deg_s: float = 1.0  # deg/s, larger readings at a standstill are a real turn
    zaru_gate_chi2: float = CHI2_1DOF_999  # ... and so are readings outside this bias gate
    # s of standing readings fused as one mean: after an outage the position is correlated
    # with the bias, and it moves once a batch instead of with every gyro sample
    zaru_batch_s: float = 1.0
    # Initial uncertainty.
    wheel_scale_sigma0: float = 0.03  # 1: tyres within 3 % of the nominal radius
    yaw_bias_sigma0_rad_s: float = math.radians(1.0)  # rad/s
    yaw_scale_sigma0: float = 0.02  # 1: automotive MEMS yaw-rate sensors within 2 % sensitivity
    # GNSS.
    gnss_sigma_m: float = 2.0  # m, 1-sigma per axis of the slow error when the source gives none
    gnss_tau_s: float = 60.0  # s, correlation time of the receiver's slow error
    gnss_sigma_factor: float = 1.0  # the slow error's sigma is the claimed one times this
    gnss_order: int = 1  # 1: first-order Gauss-Markov; 2: second order, smooth from fix to fix
    gnss_white_m: float = 0.25  # m, 1-sigma per axis of a fix's white (fast) error, at least ...
    gnss_white_density_m2s: float = 0.05  # ... this m^2 s over the interval since the last fix
    heading_init_sigma_m: float = 0.5  # m, error of a fix difference for the two-fix heading
    # Consecutive rejected fixes that agree on one offset from the prediction, over at least
    # this long, are a step in the fixes (a multipath reflection coming or going, or the
    # filter's own position off): :meth:`Filter._absorb_step` splits it. Steps beyond so
    # many of the receiver's claimed sigmas are glitches or a lost filter: the rejections
    # and the re-initialisation below deal with those. Each split in the last
    # ``step_memory_s`` doubles the run needed for the next: fixes that flip between two
    # tracks (reflections that come and go within seconds) are rejected, not split by turns
    # (each split leaves the position a random share of the step, and by turns it wanders).
    step_rejections: int = 3  # 0: never (every run of rejections ends as below)
    step_after_s: float = 2.0
    step_max_sigmas: float = 8.0
    step_memory_s: float = 60.0
    # A fix inside the gate but beyond this jumped further than the receiver model lets it
    # (a reflection smaller than the gate): the first-order filter splits it at once, as a
    # step, unless another split came within ``step_memory_s`` (inf: never). A smooth
    # (second-order) receiver model has no room for a jump: there it is the bank's scores
    # that answer it, by handing the lead to the first order.
    jump_chi2: float = CHI2_2DOF_99
    reinit_rejections: int = 5  # consecutive rejected fixes ...
    reinit_after_s: float = 5.0  # ... spanning at least this long re-initialise the position
    reinit_repeat_s: float = 30.0  # s, a second re-initialisation this soon drops the heading too
    # Until two fixes give the heading, fixes only move the position; True: then go back to
    # the first of them with that heading and take the inputs since again, so that they
    # calibrate too (a smooth receiver's: the bank's second-order filter does, the first-order
    # one not, as a rough receiver's first fixes may be a reflection nothing yet weighs)
    heading_rewind: bool = False
    heading_init_distance_m: float = 30.0  # m, fix separation for a heading from two fixes
    # GNSS course over ground.
    course_min_speed_mps: float = 3.0  # m/s, slower courses are ignored
    course_sigma_deg: float = 1.0  # deg, floor (the car's own slip coefficient, smoothing)
    course_speed_sigma_mps: float = 0.2  # m/s, velocity noise: course sigma = atan(this / speed)
    course_corr_time_s: float = 1.0  # s, correlation time of the course error
    course_reinit_after_s: float = 10.0  # s of consecutive rejected courses that reset the heading
    # GNSS speed over ground (Doppler): observes the wheel scale directly.
    fuse_speed: bool = True  # update_course() also fuses its speed through update_speed()
    speed_sigma_mps: float = 0.2  # m/s: receiver noise plus wheel/fix timing in accelerations
    speed_corr_time_s: float = 1.0  # s, correlation time of the speed error
    # Coasting without wheel data: position follows the fixes with a learnt velocity.
    coast_var_m2_per_s: float = 2.0  # m^2/s: random walk of the coasting position, plus ...
    coast_velocity_sigma_mps: float = 1.0  # ... the velocity's error since the last fix ...
    coast_accel_psd_m2_s3: float = 0.5  # ... and the car's unknown accelerations since then
    coast_track_var_rad2_per_s: float = 0.01  # rad^2/s: heading random walk while coasting
    coast_velocity_gain: float = 0.3  # share of each fix-difference velocity taken in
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
    return all(map(math.isfinite, values))


def calibration_priors(cfg: FilterConfig) -> dict[int, tuple[float, float]]:
    """Each learnt state's prior (value, variance): where the filter starts, where a reset
    returns, and, with calibration off (variance 0), where the state is held."""
    on = cfg.calibrate
    return {
        States.WHEEL_SCALE: (1.0, cfg.wheel_scale_sigma0**2 if on else 0.0),
        States.YAW_BIAS_RAD_S: (0.0, cfg.yaw_bias_sigma0_rad_s**2 if on else 0.0),
        States.YAW_SCALE_ERROR: (0.0, cfg.yaw_scale_sigma0**2 if on else 0.0),
    }


_EYE: Final = np.eye(N_STATES)  # read only: the Kalman update's identity, copied for F
#: one input kept for the rewind: the public method called, its arguments and keywords
_Call = tuple[Callable[..., object], tuple[Any, ...], dict[str, Any]]
_SUM: Final = np.add.reduce  # ndarray.sum without its Python wrapper
_MIN: Final = np.minimum.reduce  # ndarray.min likewise
# read only: d(fix)/d(state) without the lever arm (rear axle plus the receiver's slow error)
_FIX_JACOBIAN: Final = np.zeros((2, N_STATES))
_FIX_JACOBIAN[0, States.EAST_M] = _FIX_JACOBIAN[1, States.NORTH_M] = 1.0
_FIX_JACOBIAN[0, States.RECEIVER_EAST_M] = _FIX_JACOBIAN[1, States.RECEIVER_NORTH_M] = 1.0


def receiver_transition(
    order: int, tau_s: float, sigma_m: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Transition and process noise (2x2, on one axis's error and rate) of the receiver's slow
    error over ``dt_s`` with stationary sigma ``sigma_m``; both axes alike.

    Second order: (error, rate) follows ``e'' = -2 e' / tau - e / tau^2 + w``, whose
    covariance is ``s^2 (1 + u) e^-u`` at lag ``u tau``, and ``Q = P_inf - phi P_inf phi^T``.
    First order: the error decays by ``e^-u`` and the rate is held at zero.
    """
    a, b, c, d, qee, qer, qrr = _receiver_step(order, tau_s, sigma_m, dt_s)
    return np.array([[a, b], [c, d]]), np.array([[qee, qer], [qer, qrr]])


def _receiver_step(
    order: int, tau_s: float, sigma_m: float, dt_s: float
) -> tuple[float, float, float, float, float, float, float]:
    """:func:`receiver_transition` as plain numbers: phi's a, b, c, d (row by row), then Q's
    error, cross and rate terms."""
    lam = 1.0 / tau_s
    u = dt_s * lam
    decay = math.exp(-u)
    s2 = sigma_m * sigma_m
    if order != 2:
        return decay, 0.0, 0.0, 0.0, s2 * (1.0 - decay * decay), 0.0, 0.0
    a, b, c, d = decay * (1.0 + u), decay * dt_s, -decay * lam * u, decay * (1.0 - u)
    r2 = lam * lam * s2  # the rate's stationary variance
    qee = s2 - a * a * s2 - b * b * r2
    qer = -(a * c * s2 + b * d * r2)
    qrr = r2 - c * c * s2 - d * d * r2
    return a, b, c, d, qee, qer, qrr


def _inverse_2x2(S: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse and determinant of a 2x2 (innovation) covariance, written out: a fix is
    fused several times a second in each of a bank's filters, and ``np.linalg`` costs more
    in its checks than in the arithmetic. The inverse is non-finite for a singular S."""
    (a, b), (c, d) = S.tolist()
    det = a * d - b * c
    if det == 0.0:  # numpy divides by zero to inf and nan where Python's floats would raise
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.array([[d, -b], [-c, a]]) / det, det
    # the same correctly rounded quotients as the array's, without np.errstate's overhead
    return np.array([[d / det, -b / det], [-c / det, a / det]]), det


def _receiver_variances(cfg: FilterConfig, sigma_m: float) -> tuple[float, float, float, float]:
    """Stationary variances of the receiver's states (``States.RECEIVER_ALL`` order)."""
    rate = (sigma_m / cfg.gnss_tau_s) ** 2 if cfg.gnss_order == 2 else 0.0
    return sigma_m**2, sigma_m**2, rate, rate


class Filter:
    """The EKF: state x (see :class:`States`), covariance P, plus initialisation bookkeeping."""

    def __init__(self, config: FilterConfig) -> None:
        """Start uninitialised at the origin, track 0, scale 1, bias 0."""
        self.config = config
        self._priors = calibration_priors(config)
        self._x = np.zeros(N_STATES)
        self._P = np.zeros((N_STATES, N_STATES))
        for i, (value, var) in self._priors.items():
            self._x[i], self._P[i, i] = value, var
        self._P[States.TRACK_RAD, States.TRACK_RAD] = math.pi**2
        self._set_receiver_prior(config.gnss_sigma_m * config.gnss_sigma_factor)
        self._initialised = False
        self._heading_known = False
        self._t_s = 0.0  # s, sum of predict() dt_s: the filter's own clock
        self._last_fused_fix_t_s: float | None = None
        self._last_fused_course_t_s: float | None = None
        self._motion_sign = 1.0  # sign of the last non-negligible displacement
        self._speed_mps = 0.0  # signed rear-axle speed of the last prediction
        self._raw_speed_mps = 0.0  # the same before the wheel scale
        self._still_s = 0.0  # s the wheels have been standing still
        self._zaru_dpsi_rad = 0.0  # standing gyro increment held for the next zero-rate ...
        self._zaru_dt_s = 0.0  # ... update, over this long (the heading is held meanwhile)
        self._last_fused_speed_t_s: float | None = None
        self._track_rate_rad_s = 0.0  # clockwise track rate of the last prediction
        self._slip_rad = 0.0  # the rear axle's sideslip in the last prediction (clockwise)
        self._dist_since_fix_m = 0.0  # m travelled since the last fix, while heading is unknown
        self._anchor_m: np.ndarray | None = None  # antenna fix where the two-fix heading starts
        self._anchor_odo_m = np.zeros(2)  # odometry displacement since the anchor (state frame)
        self._reject_count = 0
        self._reject_since_t_s = 0.0
        self._rejected_run: list[tuple[np.ndarray, np.ndarray]] = []  # (innovation, R) each
        self._course_reject_since_t_s: float | None = None
        self._last_reinit_t_s: float | None = None
        # the slow error's sigma taken for the last fix (claimed times gnss_sigma_factor)
        self._gnss_sigma_m = config.gnss_sigma_m * config.gnss_sigma_factor
        self._coasting = False  # no wheel data: coast() moves the state, not predict()
        self._coast_v = np.zeros(2)  # m/s east, north: the coasting velocity
        self._last_fix: tuple[float, np.ndarray] | None = None  # (t, antenna fix) while coasting
        self._coast_gap_s = 0.0  # s coasted since the last fused fix
        self._good_x = self._x.copy()
        self._good_P = self._P.copy()
        self.ignored_inputs = 0  # count of invalid predict/update inputs
        self.finite_resets = 0  # count of non-finite states replaced by the last good one
        self.steps_absorbed = 0  # count of steps in the fixes split by _absorb_step
        self.jumps_absorbed = 0  # count of fixes inside the gate split as jumps
        self._step_times_s: list[float] = []  # the filter's clock at each recent split
        #: Log-likelihood of the last position fix under this filter's prediction (2-D
        #: Gaussian); None when the fix initialised the position or was ignored. A bank
        #: weighs its filters by it.
        self.fix_log_likelihood: float | None = None
        # The state at the anchor fix and the inputs since, while the heading is unknown:
        # once two fixes give it, the filter goes back to the anchor with it and takes those
        # inputs again, so that the fixes before the heading count in full.
        self._rewind: tuple[dict[str, Any], list[_Call]] | None = None
        self._replaying = False
        self._anchor_pending = False

    # --- read-only views -----------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Seconds of prediction and coasting the filter has taken: its own clock."""
        return self._t_s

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
    def yaw_scale_error(self) -> float:
        """The gyro's sensitivity error: it reads (1 + this) times the turn (0 uncalibrated)."""
        return float(self._x[States.YAW_SCALE_ERROR])

    def calibration(self) -> dict[str, float]:
        """The learnt sensor states with their 1-sigma, in a user's units: how far the
        calibration has come (a sigma near its prior's has learnt nothing yet)."""
        sigma = np.sqrt(np.maximum(np.diag(self._P), 0.0))
        deg = math.degrees(1.0)
        return {
            "wheel_scale": round(self.wheel_scale, 5),
            "wheel_scale_sigma": round(float(sigma[States.WHEEL_SCALE]), 5),
            "yaw_bias_deg_s": round(self.yaw_bias_rad_s * deg, 4),
            "yaw_bias_sigma_deg_s": round(float(sigma[States.YAW_BIAS_RAD_S]) * deg, 4),
            "yaw_scale_error": round(self.yaw_scale_error, 5),
            "yaw_scale_error_sigma": round(float(sigma[States.YAW_SCALE_ERROR]), 5),
        }

    @property
    def speed_mps(self) -> float:
        """Signed rear-axle speed of the last prediction (or the coasting speed), m/s."""
        if self._coasting:
            return float(np.hypot(*self._coast_v))
        return self._speed_mps

    @property
    def coasting(self) -> bool:
        """True while the state moves without wheel data (:meth:`coast`), from GNSS alone."""
        return self._coasting

    @property
    def receiver_error_m(self) -> tuple[float, float]:
        """The receiver's slow error as estimated, m east and north."""
        return float(self._x[States.RECEIVER_EAST_M]), float(self._x[States.RECEIVER_NORTH_M])

    def eph_m(self) -> float:
        """95 % horizontal position error, m: 2.4477 sqrt(largest eigenvalue of P's position block).

        Exact for a circular error, conservative for an elongated one; inf before initialisation.
        """
        if not self._initialised:
            return math.inf
        # The larger eigenvalue of the symmetric [[a, b], [b, d]] in closed form, mean plus
        # the half-difference's hypotenuse with b: no cancellation (both terms are >= 0 for
        # a covariance), within rounding of np.linalg.eigvalsh at a fraction of its cost.
        P = self._P
        a, b, d = float(P[0, 0]), float(P[0, 1]), float(P[1, 1])
        largest = 0.5 * (a + d) + math.hypot(0.5 * (a - d), b)
        return EPH_95_FACTOR * math.sqrt(max(largest, 0.0))

    # --- prediction ----------------------------------------------------------------------

    def predict(self, ds_m: float, dpsi_rad: float, dt_s: float, *, gyro: bool) -> None:
        """Dead-reckon one odometry step; invalid input is counted in ``ignored_inputs``.

        ``ds_m`` is the rear-axle displacement before the wheel scale (negative reversing),
        ``dpsi_rad`` the heading source's counter-clockwise increment over ``dt_s``: the
        integral of the measured yaw rate (``gyro=True``, the bias is subtracted) or the rear
        wheels' distance difference over the track width (``gyro=False``, scaled by the wheel
        scale like ``ds_m``; the bias is held). The position moves along the midpoint heading
        turned outward by the rear axle's slip angle (``rear_slip_deg_per_mps2`` times the
        step's lateral acceleration).

        Standing still (``zaru_after_s`` of wheels below ``STILL_SPEED_MPS``) with the gyro
        reading within ``zaru_max_rate_deg_s`` of the bias and inside the bias's innovation
        gate (``zaru_gate_chi2``: a creeping turn the wheels cannot see stays out), the car is
        not turning: the heading is held and the reading is fused as a measurement of the
        bias (a zero angular-rate update), unless uncalibrated.
        """
        self._record(self.predict, ds_m, dpsi_rad, dt_s, gyro=gyro)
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
        if self._coasting:
            self._end_coast()
        still = abs(ds_m) <= STILL_SPEED_MPS * dt_s
        self._still_s = self._still_s + dt_s if still else 0.0
        if (
            gyro
            and cfg.calibrate
            and dt_s > 0.0
            and self._still_s >= cfg.zaru_after_s
            and abs(dpsi_rad / dt_s - self._x[States.YAW_BIAS_RAD_S])
            < math.radians(cfg.zaru_max_rate_deg_s)
            and self._zero_rate_gate(dpsi_rad / dt_s, dt_s)
        ):
            self._zaru_dpsi_rad += dpsi_rad
            self._zaru_dt_s += dt_s
            self._track_rate_rad_s = self._slip_rad = 0.0
            if self._zaru_dt_s >= cfg.zaru_batch_s - 1e-9:
                self._flush_zero_rate()
        else:
            self._flush_zero_rate()
            self._propagate(ds_m, dpsi_rad, dt_s, gyro=gyro)
        self._time_update(dt_s, 0.0 if still else cfg.position_var_m2_per_s)
        self._t_s += dt_s
        if abs(ds_m) > MOTION_EPS_M:
            self._motion_sign = math.copysign(1.0, ds_m)
        if dt_s > 0.0:
            self._raw_speed_mps = ds_m / dt_s
            self._speed_mps = self.wheel_scale * self._raw_speed_mps
        self._finish()

    def coast(self, dt_s: float) -> None:
        """Move ``dt_s`` seconds on without wheel data: at the coasting velocity, learnt from
        the fixes since (:meth:`update_position`, :meth:`update_course`) and started from the
        last odometry speed and heading. Uncertainty grows at ``coast_var_m2_per_s``."""
        self._rewind = None  # the inputs to go back over would not be the wheels' alone
        if not _finite(dt_s) or dt_s < 0.0 or dt_s > MAX_PREDICT_DT_S:
            self.ignored_inputs += 1
            return
        cfg = self.config
        if not self._coasting:
            self._flush_zero_rate()
            self._coasting = True
            track = self._x[States.TRACK_RAD]
            speed = self._speed_mps if self._heading_known else 0.0
            self._coast_v = speed * np.array([math.sin(track), math.cos(track)])
            self._last_fix = None
            self._track_rate_rad_s = self._slip_rad = 0.0
        pos = States.POSITION_M
        if self._initialised:
            # Velocity error v0 and white acceleration q since the last fix T ago: the
            # position variance is v0^2 T^2 + q T^3 / 3; add its growth over this step.
            t0, t1 = self._coast_gap_s, self._coast_gap_s + dt_s
            grow = cfg.coast_velocity_sigma_mps**2 * (t1 * t1 - t0 * t0)
            grow += cfg.coast_accel_psd_m2_s3 * (t1**3 - t0**3) / 3.0
            self._coast_gap_s = t1
            self._x[pos] += self._coast_v * dt_s
            self._P[pos, pos] += (cfg.coast_var_m2_per_s * dt_s + grow) * np.eye(2)
            self._P[States.TRACK_RAD, States.TRACK_RAD] += cfg.coast_track_var_rad2_per_s * dt_s
        self._time_update(dt_s, 0.0)
        self._t_s += dt_s
        self._finish()

    def _end_coast(self) -> None:
        """Wheel data is back: dead reckoning takes over from the coasting state."""
        self._coasting = False
        self._last_fix = None
        self._still_s = 0.0

    def _coast_fix(self, z: np.ndarray) -> None:
        """While coasting, learn the velocity from successive fused fixes (antenna ``z``) and
        point the heading along it once fast enough."""
        cfg = self.config
        if self._last_fix is not None:
            t0, z0 = self._last_fix
            dt = self._t_s - t0
            if dt >= MIN_FUSE_INTERVAL_S:
                v = (z - z0) / dt
                if self._coast_v.any() or self._heading_known:
                    self._coast_v += cfg.coast_velocity_gain * (v - self._coast_v)
                else:
                    self._coast_v = v
        self._last_fix = (self._t_s, z.copy())
        speed = float(np.hypot(*self._coast_v))
        if speed >= cfg.course_min_speed_mps:
            track = math.atan2(self._coast_v[0], self._coast_v[1]) % (2.0 * math.pi)
            if not self._heading_known:
                self._set_heading(track, cfg.coast_track_var_rad2_per_s)
            else:
                self._x[States.TRACK_RAD] = track

    def _time_update(self, dt_s: float, position_var_m2_per_s: float) -> None:
        """What time does whatever the wheels say: the receiver's slow error decays towards
        zero and is driven afresh (Gauss-Markov of ``gnss_order``), the position loosens."""
        if dt_s <= 0.0:
            return
        a, b, c, d, qee, qer, qrr = _receiver_step(
            self.config.gnss_order, self.config.gnss_tau_s, self._gnss_sigma_m, dt_s
        )
        F = _EYE.copy()  # phi on each axis's (error, rate), identity elsewhere
        for i in (0, 1):  # east, north
            ie, ir = States.RECEIVER_EAST_M + i, States.RECEIVER_RATE_EAST_MPS + i
            F[ie, ie], F[ie, ir], F[ir, ie], F[ir, ir] = a, b, c, d
        self._x = F.dot(self._x)
        P = self._P = F.dot(self._P).dot(F.T)
        for i in (0, 1):
            ie, ir = States.RECEIVER_EAST_M + i, States.RECEIVER_RATE_EAST_MPS + i
            P[ie, ie] += qee
            P[ie, ir] += qer
            P[ir, ie] += qer
            P[ir, ir] += qrr
        if self._initialised and position_var_m2_per_s > 0.0:
            var = position_var_m2_per_s * dt_s
            P[States.EAST_M, States.EAST_M] += var
            P[States.NORTH_M, States.NORTH_M] += var

    def displace(self, ds_m: float) -> None:
        """Add a displacement along the current heading, before the wheel scale (WhONet's
        correction of the last second's physics distance, m, signed); invalid input counted."""
        self._record(self.displace, ds_m)
        if not _finite(ds_m) or abs(ds_m) > MAX_CORRECTION_M:
            self.ignored_inputs += 1
            return
        self._propagate(ds_m, 0.0, 0.0, gyro=True)
        self._finish()

    def _zero_rate_innovation(self, rate_rad_s: float, dt_s: float) -> tuple[float, float, float]:
        """A standing gyro reading (its mean over ``dt_s``) as a bias measurement: the
        innovation, its noise variance R and the bias drift q over ``dt_s``."""
        cfg = self.config
        q_bias = cfg.yaw_bias_rw_rad_s_per_sqrt_s**2 * dt_s
        R = cfg.gyro_arw_rad_sqrt_s**2 / dt_s
        return rate_rad_s - self._x[States.YAW_BIAS_RAD_S], R, q_bias

    def _zero_rate_gate(self, rate_rad_s: float, dt_s: float) -> bool:
        """Whether a standing gyro reading is the bias plus noise; outside the gate it is a
        turn the still wheels cannot see."""
        y, R, q_bias = self._zero_rate_innovation(rate_rad_s, dt_s)
        S = self._P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] + q_bias + R
        return y * y / S <= self.config.zaru_gate_chi2

    def _flush_zero_rate(self) -> None:
        """Fuse the standing readings held since the last zero-rate update as their mean
        (each passed the gate on its own): the same information as one by one, but the
        position, correlated with the bias after an outage, moves once a batch."""
        dpsi, dt = self._zaru_dpsi_rad, self._zaru_dt_s
        if dt <= 0.0:
            return
        self._zaru_dpsi_rad = self._zaru_dt_s = 0.0
        self._zero_rate_update(dpsi / dt, dt)

    def _zero_rate_update(self, rate_rad_s: float, dt_s: float) -> None:
        """Standing still: fuse the gyro's mean reading over ``dt_s`` as the bias plus white
        noise (a zero angular-rate update)."""
        cfg = self.config
        y, R, q_bias = self._zero_rate_innovation(rate_rad_s, dt_s)
        self._P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] += q_bias
        self._P[States.WHEEL_SCALE, States.WHEEL_SCALE] += cfg.wheel_scale_rw_per_sqrt_s**2 * dt_s
        self._kalman_scalar(States.YAW_BIAS_RAD_S, 1.0, y, R)
        self._track_rate_rad_s = self._slip_rad = 0.0

    def _propagate(self, ds_m: float, dpsi_rad: float, dt_s: float, *, gyro: bool) -> None:
        """EKF time update for one odometry step (inputs already checked)."""
        cfg = self.config
        x = self._x
        # Python floats: the same IEEE arithmetic as numpy scalars', at a fraction of the cost
        values = x.tolist()
        scale = values[States.WHEEL_SCALE]
        bias = values[States.YAW_BIAS_RAD_S]
        yaw_scale = values[States.YAW_SCALE_ERROR]
        if gyro:
            # the gyro reads (1 + e) times the turn plus the bias: turn = (reading - bias)(1 - e)
            turn = dpsi_rad - bias * dt_s
            dtrack = -turn * (1.0 - yaw_scale)
            dtrack_dscale, dtrack_dbias = 0.0, dt_s * (1.0 - yaw_scale)
            dtrack_dyaw_scale = turn
            heading_var = cfg.gyro_arw_rad_sqrt_s**2 * dt_s
        else:
            dtrack = -scale * dpsi_rad
            dtrack_dscale, dtrack_dbias, dtrack_dyaw_scale = -dpsi_rad, 0.0, 0.0
            heading_var = cfg.wheel_heading_var_rad2_per_m * abs(scale * ds_m)
        turn_var = cfg.gyro_turn_var_rad2_per_rad if gyro else cfg.turn_var_rad2_per_rad
        heading_var += turn_var * abs(dpsi_rad)
        step = scale * ds_m
        # The rear axle travels at its slip angle (clockwise, from its track) to the outside
        # of the turn: k times the lateral acceleration step * dtrack / dt^2. The states that
        # make step and dtrack move it, so its derivatives join the half step's in F.
        slip = slip_dscale = slip_dbias = slip_dyaw_scale = 0.0
        if dt_s > 0.0 and cfg.rear_slip_deg_per_mps2 > 0.0:
            k = -math.radians(cfg.rear_slip_deg_per_mps2) / (dt_s * dt_s)
            slip = k * step * dtrack
            slip_dscale = k * (ds_m * dtrack + step * dtrack_dscale)
            slip_dbias = k * step * dtrack_dbias
            slip_dyaw_scale = k * step * dtrack_dyaw_scale
        self._slip_rad = slip
        mid = values[States.TRACK_RAD] + 0.5 * dtrack + slip
        sin_m, cos_m = math.sin(mid), math.cos(mid)

        # F and Q written entry by entry: each np.array, np.outer and slice assignment costs
        # more in numpy's call overhead than in arithmetic on these few numbers; the
        # entries are the same products as the vector forms (along = (sin, cos), right =
        # (cos, -sin)), so F and Q are bit for bit what those gave.
        F = _EYE.copy()
        Q = np.zeros((N_STATES, N_STATES))
        if self._heading_known:
            e, n = States.EAST_M, States.NORTH_M
            F[e, States.TRACK_RAD] = step * cos_m
            F[n, States.TRACK_RAD] = -step * sin_m
            half_scale = (0.5 * dtrack_dscale + slip_dscale) * step
            F[e, States.WHEEL_SCALE] = ds_m * sin_m + half_scale * cos_m
            F[n, States.WHEEL_SCALE] = ds_m * cos_m + half_scale * -sin_m
            half_bias = (0.5 * dtrack_dbias + slip_dbias) * step
            F[e, States.YAW_BIAS_RAD_S] = half_bias * cos_m
            F[n, States.YAW_BIAS_RAD_S] = half_bias * -sin_m
            half_yaw_scale = (0.5 * dtrack_dyaw_scale + slip_dyaw_scale) * step
            F[e, States.YAW_SCALE_ERROR] = half_yaw_scale * cos_m
            F[n, States.YAW_SCALE_ERROR] = half_yaw_scale * -sin_m
            # along-track variance on (sin, cos)^2, cross-track on (cos, -sin)^2
            q_along = cfg.along_track_var_m2_per_m * abs(step)
            q_cross = cfg.cross_track_var_m2_per_m * abs(step)
            ss, sc, cc = sin_m * sin_m, sin_m * cos_m, cos_m * cos_m
            Q[e, e] = q_along * ss + q_cross * cc
            Q[e, n] = Q[n, e] = q_along * sc + q_cross * -sc
            Q[n, n] = q_along * cc + q_cross * ss
        else:
            # Direction unknown: the displacement since the last fix may point anywhere.
            d0 = self._dist_since_fix_m
            self._dist_since_fix_m = d0 + abs(step)
            Q[States.EAST_M, States.EAST_M] = Q[States.NORTH_M, States.NORTH_M] = (
                d0 + abs(step)
            ) ** 2 - d0**2
            self._anchor_odo_m += step * np.array([sin_m, cos_m])
        F[States.TRACK_RAD, States.WHEEL_SCALE] = dtrack_dscale
        F[States.TRACK_RAD, States.YAW_BIAS_RAD_S] = dtrack_dbias
        F[States.TRACK_RAD, States.YAW_SCALE_ERROR] = dtrack_dyaw_scale
        Q[States.TRACK_RAD, States.TRACK_RAD] = heading_var
        if cfg.calibrate:
            Q[States.WHEEL_SCALE, States.WHEEL_SCALE] = cfg.wheel_scale_rw_per_sqrt_s**2 * dt_s
            Q[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S] = (
                cfg.yaw_bias_rw_rad_s_per_sqrt_s**2 * dt_s
            )
            Q[States.YAW_SCALE_ERROR, States.YAW_SCALE_ERROR] = (
                cfg.yaw_scale_rw_per_sqrt_s**2 * dt_s
            )
        else:
            F[:, States.LEARNT] = 0.0

        x[States.EAST_M] += step * sin_m
        x[States.NORTH_M] += step * cos_m
        x[States.TRACK_RAD] = (values[States.TRACK_RAD] + dtrack) % (2.0 * math.pi)
        # ndarray.dot is the same BLAS product as @ without the ufunc machinery's overhead
        self._P = F.dot(self._P).dot(F.T) + Q
        if dt_s > 0.0:
            self._track_rate_rad_s = dtrack / dt_s

    # --- GNSS position -------------------------------------------------------------------

    def update_position(
        self, east_m: float, north_m: float, sigma_m: float | None = None, lag_s: float = 0.0
    ) -> UpdateResult:
        """Fuse one GNSS antenna position (m, tangent plane) with the receiver's claimed
        1-sigma per axis (m; None: ``gnss_sigma_m``), taken times ``gnss_sigma_factor`` as
        its slow error's sigma.

        The fix is the antenna position plus the receiver's slow error (a state) plus white
        noise (:meth:`_white_var`). The first fix initialises the position and the slow
        error together: only their sum is known. A fix outside the innovation gate is
        REJECTED, unless ``reinit_rejections`` of them in a row span ``reinit_after_s``, in
        which case the position is re-initialised there (INITIALISED), or they are a step
        (:meth:`_absorb_step`); one inside it but beyond ``jump_chi2`` is split as it is
        fused (:meth:`_split`). Non-finite input and sigmas outside [0, 1000] m are IGNORED
        (a sigma below 0.1 m is raised to 0.1 m). ``lag_s`` > 0: the fix is where the antenna
        was that long before the filter's time (a receiver's epoch, late); once the heading
        is known it is moved on with the filter's velocity, and so it is again when the
        filter goes back over the fixes before the heading (``heading_rewind``).
        """
        self.fix_log_likelihood = None
        self._record(self.update_position, east_m, north_m, sigma_m, lag_s)
        if self._heading_known and _finite(lag_s) and lag_s > 0.0:
            # the fix is where the antenna was lag_s ago: move it on with the velocity
            track = self._x[States.TRACK_RAD]
            ahead = self.speed_mps * lag_s
            east_m += ahead * math.sin(track)
            north_m += ahead * math.cos(track)
        result = self._update_position(east_m, north_m, sigma_m)
        if self._anchor_pending:
            self._anchor_pending = False
            if not self._replaying and self.config.heading_rewind:
                self._rewind = (self._state_copy(), [])
        return result

    def _update_position(
        self, east_m: float, north_m: float, sigma_m: float | None
    ) -> UpdateResult:
        """:meth:`update_position` but for the rewind's bookkeeping."""
        if sigma_m is None:
            sigma_m = self.config.gnss_sigma_m
        if not _finite(east_m, north_m, sigma_m) or not 0.0 <= sigma_m <= MAX_GNSS_SIGMA_M:
            self.ignored_inputs += 1
            return UpdateResult.IGNORED
        sigma = max(sigma_m * self.config.gnss_sigma_factor, MIN_GNSS_SIGMA_M)
        self._gnss_sigma_m = sigma
        z = np.array([east_m, north_m])
        if not self._initialised:
            self._init_position(z, sigma)
            self._initialised = True
            self._after_fused_fix(z)
            self._finish()
            return UpdateResult.INITIALISED
        if not self._heading_known:
            return self._update_position_headingless(z, sigma)

        cfg = self.config
        a = cfg.antenna_forward_m
        x = self._x
        track = x[States.TRACK_RAD]
        sin_t, cos_t = math.sin(track), math.cos(track)
        # the predicted fix: rear axle + lever arm + the receiver's slow error, per axis
        h_east = x[States.EAST_M] + a * sin_t + x[States.RECEIVER_EAST_M]
        h_north = x[States.NORTH_M] + a * cos_t + x[States.RECEIVER_NORTH_M]
        H = self._fix_jacobian()
        H[0, States.TRACK_RAD] = a * cos_t
        H[1, States.TRACK_RAD] = -a * sin_t
        y = np.array([east_m - h_east, north_m - h_north])
        white = self._white_var()
        R = np.array([[white, 0.0], [0.0, white]])
        d2 = self._fix_distance(y, H.dot(self._P).dot(H.T) + R)
        if d2 > cfg.gate_chi2:
            return self._rejected_fix(z, sigma, (y, H, R))
        if d2 > cfg.jump_chi2 and cfg.gnss_order == 1 and not self._recent_splits():
            self._split(y)  # both readings are now within the uncertainty, as for a step
            self.jumps_absorbed += 1
        self._kalman(y, H, R)
        self._after_fused_fix(z)
        return UpdateResult.ACCEPTED

    def _fix_distance(self, y: np.ndarray, S: np.ndarray) -> float:
        """The squared Mahalanobis distance of a fix's innovation ``y`` (covariance ``S``);
        sets :attr:`fix_log_likelihood`."""
        inverse, det = _inverse_2x2(S)
        d2 = float(y.dot(inverse).dot(y))
        if not math.isfinite(d2) or det <= 0.0:
            return math.inf  # a singular S: nothing to weigh the fix by, so it is gated out
        self.fix_log_likelihood = -0.5 * (d2 + math.log(det)) - math.log(2.0 * math.pi)
        return d2

    @staticmethod
    def _fix_jacobian() -> np.ndarray:
        """d(fix)/d(state) without the lever arm: rear axle plus the receiver's slow error."""
        return _FIX_JACOBIAN.copy()

    def _white_var(self) -> float:
        """Variance (m^2) of a fix's white error: ``gnss_white_m`` squared, or the white
        density over the interval since the last fused fix when that is more (fast fixes
        are correlated over a fraction of a second; they do not add up as independent)."""
        cfg = self.config
        last = self._last_fused_fix_t_s
        interval = 1.0 if last is None else max(self._t_s - last, MIN_FUSE_INTERVAL_S)
        return max(cfg.gnss_white_m**2, cfg.gnss_white_density_m2s / interval)

    def _update_position_headingless(self, z: np.ndarray, sigma: float) -> UpdateResult:
        """Position-only fusion while the heading is unknown; may derive the heading."""
        cfg = self.config
        var = self._white_var() + cfg.antenna_forward_m**2  # the antenna may be anywhere
        y = z - self._x[States.POSITION_M] - self._x[States.RECEIVER_M]
        H = self._fix_jacobian()
        R = np.array([[var, 0.0], [0.0, var]])
        d2 = self._fix_distance(y, H.dot(self._P).dot(H.T) + R)
        if d2 > cfg.gate_chi2:
            return self._rejected_fix(z, sigma)
        self._kalman(y, H, R)
        self._after_fused_fix(z)
        if not self._coasting:
            self._try_heading_from_fixes(z)
        return UpdateResult.ACCEPTED

    def _try_heading_from_fixes(self, z: np.ndarray) -> None:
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
        sigma_track = math.hypot(2.0 * cfg.heading_init_sigma_m, 2.0 * cfg.antenna_forward_m)
        if self._rewind_to_anchor(rotation, (sigma_track / dist) ** 2):
            return
        self._set_heading(track, (sigma_track / dist) ** 2)
        self._put_axle_under(z)
        self._finish()

    def _is_step(self, sigma: float) -> bool:
        """Whether the run of rejected fixes is a step: ``step_rejections`` or more of them
        over ``step_after_s`` (doubled for each split in the last ``step_memory_s``), the
        last ``step_rejections`` within the gate of their mean innovation by their white
        noise alone (scattered outliers are not, nor the growing innovations of a filter
        whose heading is off), which is within ``step_max_sigmas`` of the receiver's
        ``sigma`` (m)."""
        cfg = self.config
        run = self._rejected_run
        if len(run) < cfg.step_rejections:
            return False
        recent = self._recent_splits()
        if self._t_s - self._reject_since_t_s < cfg.step_after_s * 2.0 ** len(recent):
            return False
        mean: np.ndarray = np.sum([y for y, _ in run], axis=0) / len(run)
        if float(mean @ mean) > (cfg.step_max_sigmas * sigma) ** 2:
            return False
        for y, R in run:
            d = y - mean
            if not float(d @ _inverse_2x2(R)[0] @ d) <= cfg.gate_chi2:
                return False
        return True

    def _recent_splits(self) -> list[float]:
        """Times (s) of the steps and jumps split in the last ``step_memory_s``: each
        doubles the run the next step needs, and any stops a jump from being split."""
        recent = self._step_times_s
        while recent and self._t_s - recent[0] > self.config.step_memory_s:
            recent.pop(0)
        return recent

    def _absorb_step(self, z: np.ndarray, y: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """Fuse a fix that stepped by ``y`` from the prediction, as the fixes before it did.

        The fixes do not say whether the receiver's error stepped (a reflection came or
        went) or the filter's position was off by the step. The step's size goes in as
        variance, twice ``|y|^2 / 2`` per axis, shared between position and receiver error
        as their variances are (about half each while fixes pin their sum, more for the
        position when it is the less certain), and the fix splits the step accordingly.
        Position and ``eph`` move part of the way instead of all of it (a re-initialisation)
        or none (rejecting until the gate has grown wide enough to let one fix pull the
        state, calibration and all).
        """
        self._split(y)
        self.steps_absorbed += 1
        self._kalman(y, H, R)
        self._after_fused_fix(z)

    def _split(self, y: np.ndarray) -> None:
        """Add the innovation ``y``'s size as variance, ``|y|^2`` per axis, shared between
        position and receiver error as their variances are: the fix fused next splits it.
        The split's time is kept for :meth:`_recent_splits`."""
        var = float(y @ y)  # m^2 per axis, both hypotheses together
        P = self._P
        for pos, rx in (
            (States.EAST_M, States.RECEIVER_EAST_M),
            (States.NORTH_M, States.RECEIVER_NORTH_M),
        ):
            share = P[pos, pos] / max(P[pos, pos] + P[rx, rx], 1e-12)
            P[pos, pos] += var * share
            P[rx, rx] += var * (1.0 - share)
        self._step_times_s.append(self._t_s)

    def _rejected_fix(
        self,
        z: np.ndarray,
        sigma: float,
        update: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> UpdateResult:
        """Count a gated-out fix; split a step in a run of them (``update`` is the fix's
        innovation, H and R, when there is a heading to weigh it by), and
        re-initialise the position after a long run that is not one."""
        cfg = self.config
        if self._reject_count == 0:
            self._reject_since_t_s = self._t_s
        self._reject_count += 1
        if update is not None and cfg.step_rejections > 0:
            y, H, R = update
            self._rejected_run.append((y, R))
            del self._rejected_run[: -cfg.step_rejections]
            if self._is_step(sigma):
                self._absorb_step(z, y, H, R)
                return UpdateResult.INITIALISED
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
        self._after_fused_fix(z)
        self._finish()
        return UpdateResult.INITIALISED

    def _set_receiver_prior(self, sigma: float) -> None:
        """The receiver's slow error at zero with its stationary covariance for ``sigma`` (m),
        uncorrelated with the rest: the rate's is ``(sigma / tau)^2`` at second order, zero
        (the rate held) at first."""
        cfg = self.config
        for i, var in zip(States.RECEIVER_ALL, _receiver_variances(cfg, sigma), strict=True):
            self._x[i] = 0.0
            self._P[i, :] = 0.0
            self._P[:, i] = 0.0
            self._P[i, i] = var

    def _init_position(self, z: np.ndarray, sigma: float) -> None:
        """Put the rear axle under the antenna fix ``z``, the receiver's slow error at zero
        with its prior sigma: the position is ``z`` minus that error, so the two are exactly
        anticorrelated. Clears the correlations with heading and calibration."""
        a = self.config.antenna_forward_m
        pos = States.POSITION_M
        self._P[pos, :] = 0.0
        self._P[:, pos] = 0.0
        var = sigma**2 + self._white_var()
        if self._heading_known:
            track = self._x[States.TRACK_RAD]
            self._x[pos] = z - a * np.array([math.sin(track), math.cos(track)])
        else:
            self._x[pos] = z
            var += a**2
            self._set_anchor(z)
        self._set_receiver_prior(sigma)  # clears the receiver's rows too
        rx = States.RECEIVER_M
        self._P[pos, pos] = var * np.eye(2)
        self._P[pos, rx] = self._P[rx, pos] = -(sigma**2) * np.eye(2)
        self._dist_since_fix_m = 0.0
        self._reject_count = 0
        self._last_fused_fix_t_s = self._t_s

    def _record(self, method: Callable[..., object], *args: Any, **kwargs: Any) -> None:
        """Keep an input (the public ``method`` called, and its arguments) for the rewind
        while the heading is unknown."""
        if self._rewind is None or self._replaying:
            return
        calls = self._rewind[1]
        calls.append((method, args, kwargs))
        if len(calls) > MAX_REWIND_CALLS:
            self._rewind = None

    def _state_copy(self) -> dict[str, Any]:
        """Everything the filter holds but its tuning and the rewind itself."""
        skip = ("config", "_priors", "_rewind")
        keep = {k: v for k, v in self.__dict__.items() if k not in skip}
        return copy.deepcopy(keep)

    def _rewind_to_anchor(self, rotation: float, var_rad2: float) -> bool:
        """Go back to the anchor fix with the heading the chord gave (the guessed frame
        turned by ``rotation``) and take the inputs since again; False without a rewind."""
        if self._rewind is None or self._replaying:
            return False
        saved, calls = self._rewind
        self._rewind = None
        self.__dict__.update(saved)  # a copy already, and not needed again
        anchor = self._anchor_m
        self._set_heading(self._x[States.TRACK_RAD] + rotation, var_rad2)
        if anchor is not None:
            self._put_axle_under(anchor)
        self._finish()
        self._replaying = True
        try:
            for method, args, kwargs in calls:
                method(*args, **kwargs)
        finally:
            self._replaying = False
        return True

    def _put_axle_under(self, z: np.ndarray) -> None:
        """Place the rear axle where the antenna fix ``z``, less the receiver's slow error,
        puts it along the current heading."""
        track = self._x[States.TRACK_RAD]
        self._x[States.POSITION_M] = (
            z
            - self._x[States.RECEIVER_M]
            - self.config.antenna_forward_m * np.array([math.sin(track), math.cos(track)])
        )

    def _set_anchor(self, z: np.ndarray) -> None:
        """Start a two-fix heading estimate at fix ``z``."""
        self._anchor_m = z.copy()
        self._anchor_odo_m = np.zeros(2)
        self._rewind = None
        self._anchor_pending = True  # the rewind's state is taken once this fix is in

    def _after_fused_fix(self, z: np.ndarray) -> None:
        """Bookkeeping after a fused (or initialising) antenna fix ``z``."""
        self._reject_count = 0
        self._rejected_run.clear()
        self._dist_since_fix_m = 0.0
        self._last_fused_fix_t_s = self._t_s
        self._coast_gap_s = 0.0
        if self._coasting:
            self._coast_fix(z)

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
        if self._coasting:  # the receiver's velocity is the best the coasting state has
            c = math.radians(course_deg)
            self._coast_v = speed_mps * np.array([math.sin(c), math.cos(c)])
            backwards = False
        v = -speed_mps if backwards else speed_mps
        # Antenna velocity = v * travel + a * track_rate * right, relative to the nose: the
        # rear axle travels at its sideslip from the nose.
        lever = self._slip_rad + math.atan2(cfg.antenna_forward_m * self._track_rate_rad_s, v)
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
        R = var * self._correlation_weight(cfg.course_corr_time_s, self._last_fused_course_t_s)
        self._kalman_scalar(States.TRACK_RAD, 1.0, y, R)
        self._last_fused_course_t_s = self._t_s
        return UpdateResult.ACCEPTED

    def update_speed(self, speed_mps: float) -> UpdateResult:
        """Fuse a GNSS speed over ground (m/s, unsigned) as a wheel-scale measurement.

        The prediction is the antenna's speed from the last odometry step: the scaled axle
        speed and the lever arm's sideways speed in a turn. IGNORED below
        ``course_min_speed_mps`` (either speed), uncalibrated, coasting (no wheel speed to
        compare with), or on invalid input;
        REJECTED outside ``course_gate_chi2``.
        """
        self._record(self.update_speed, speed_mps)
        if not _finite(speed_mps) or speed_mps < 0.0 or speed_mps > MAX_SPEED_MPS:
            self.ignored_inputs += 1
            return UpdateResult.IGNORED
        cfg = self.config
        raw = abs(self._raw_speed_mps)
        if (
            not cfg.calibrate
            or self._coasting
            or speed_mps < cfg.course_min_speed_mps
            or raw < cfg.course_min_speed_mps
        ):
            return UpdateResult.IGNORED
        scale = self._x[States.WHEEL_SCALE]
        h = math.hypot(scale * raw, cfg.antenna_forward_m * self._track_rate_rad_s)
        dh_dscale = scale * raw * raw / h  # H's one non-zero, on the wheel scale
        y = speed_mps - h
        var = cfg.speed_sigma_mps**2
        p_scale = self._P[States.WHEEL_SCALE, States.WHEEL_SCALE]
        if y * y / (float(dh_dscale * (dh_dscale * p_scale)) + var) > cfg.course_gate_chi2:
            return UpdateResult.REJECTED
        R = var * self._correlation_weight(cfg.speed_corr_time_s, self._last_fused_speed_t_s)
        self._kalman_scalar(States.WHEEL_SCALE, dh_dscale, y, R)
        self._last_fused_speed_t_s = self._t_s
        return UpdateResult.ACCEPTED

    def _set_heading(self, track_rad: float, var_rad2: float) -> None:
        """Set the heading with variance ``var_rad2``, uncorrelated with the rest."""
        if not self._replaying:
            self._rewind = None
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
        """Joseph-form EKF update with innovation y (2), Jacobian H (2x10) and measurement
        noise R (2x2); ndarray.dot is the same BLAS product as @ with less overhead."""
        P = self._P
        PHt = P.dot(H.T)
        K = PHt.dot(_inverse_2x2(H.dot(PHt) + R)[0])
        if not self.config.calibrate:
            K[States.LEARNT, :] = 0.0
        self._x = self._x + K.dot(y)
        self._x[States.TRACK_RAD] %= 2.0 * math.pi
        A = _EYE - K.dot(H)
        self._P = A.dot(P).dot(A.T) + K.dot(R).dot(K.T)
        self._finish()

    def _kalman_scalar(self, i: int, h: float, y: float, R: float) -> None:
        """:meth:`_kalman` for a 1-D measurement of state ``i`` alone, ``H = h e_i``:
        innovation ``y``, noise variance ``R``.

        With one non-zero in H every product of the 2-D form but the Joseph form's A P A^T
        has a single term (P H^T is column i times h, K H and K R K^T outer products), so
        they are written as such, bit for bit the same numbers without building H, 1x1
        arrays or calling BLAS for them; A P A^T keeps its BLAS product.
        """
        P = self._P
        PHt = P[:, i] * h
        K = PHt / (h * PHt[i] + R)
        if not self.config.calibrate:
            K[list(States.LEARNT)] = 0.0
        self._x = self._x + K * y
        self._x[States.TRACK_RAD] %= 2.0 * math.pi
        A = _EYE.copy()
        A[:, i] -= K * h
        self._P = A.dot(P).dot(A.T) + np.multiply.outer(K * R, K)
        self._finish()

    def _finish(self) -> None:
        """Keep P symmetric, calibration frozen if asked; fall back to the last good state.

        Called after every prediction and update: the reductions are the ufuncs' own
        (``ndarray.sum`` and ``.min`` are wrappers around them), the copies slice
        assignments, which cost less in call overhead for these few numbers.
        """
        P = self._P = (self._P + self._P.T) * 0.5
        x = self._x
        if not self.config.calibrate:
            for i, (value, _) in self._priors.items():
                x[i] = value
            P[States.LEARNT, :] = 0.0
            P[:, States.LEARNT] = 0.0
        # a sum is finite only if every term is (or one overflows, which is as bad)
        if math.isfinite(float(_SUM(x)) + float(_SUM(P, None))) and _MIN(P.diagonal()) >= 0.0:
            self._good_x[:] = x
            self._good_P[:] = P
        else:
            self.finite_resets += 1
            self._x = self._good_x.copy()
            self._P = self._good_P.copy()

    # --- persistence ---------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """JSON-able state for the state file (version :data:`SNAPSHOT_VERSION`): x, P,
        initialised, heading_known; the state order is that of :class:`States`."""
        return {
            "version": SNAPSHOT_VERSION,
            "states": N_STATES,
            "x": [float(v) for v in self._x],
            "P": [[float(v) for v in row] for row in self._P],
            "initialised": self._initialised,
            "heading_known": self._heading_known,
        }

    def restore(self, snap: dict[str, Any], off_s: float) -> None:
        """Resume from :meth:`snapshot` after the car was off ``off_s`` seconds.

        Older snapshots are migrated (version 1: five states, no receiver error; version 2:
        seven, no yaw-rate scale error; version 3: eight, no receiver error rate): position,
        heading and calibration are kept, the missing states start at zero with their prior
        sigmas. A rate this filter's order does not carry is dropped, one it lacks gets its
        prior (a bank's filters restore from one snapshot).
        Every field is checked (:func:`validate_snapshot`); a bad one raises
        :class:`~whonetd.errors.SnapshotError` naming the fault, and the filter is left as
        it was. Position and heading uncertainty grow with ``off_s`` (a parked car stays
        put, a towed one does not: the growth is capped; the re-initialisation after
        rejected fixes handles the rest).
        """
        self._rewind = None
        x, P, initialised, heading_known = validate_snapshot(snap, self.config)
        if not _finite(off_s) or off_s < 0.0:
            off_s = 0.0
        cfg = self.config
        self._x = x
        self._P = P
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
        self._fit_receiver_rate()
        self._last_fused_fix_t_s = None
        self._last_fused_course_t_s = None
        self._last_fused_speed_t_s = None
        self._reject_count = 0
        self._rejected_run.clear()
        self._step_times_s.clear()
        self._anchor_m = None
        self._dist_since_fix_m = 0.0
        self._coasting = False
        self._last_fix = None
        self._good_x = self._x.copy()
        self._good_P = self._P.copy()
        self._finish()

    def _fit_receiver_rate(self) -> None:
        """A restored receiver rate as this filter's order has it: held at zero at first
        order, its prior where a first-order filter saved none at second."""
        rate = States.RECEIVER_RATE_MPS
        if self.config.gnss_order != 2:
            self._x[rate] = 0.0
            self._P[rate, :] = 0.0
            self._P[:, rate] = 0.0
        elif not np.any(np.diag(self._P)[rate] > 0.0):
            var = _receiver_variances(self.config, self._gnss_sigma_m)[2]
            self._P[rate, rate] = var * np.eye(2)

    def reset_calibration(self, *, yaw_scale: bool = False) -> None:
        """Wheel scale back to 1 and yaw-rate bias to 0 with their initial uncertainty (after a
        tyre change), and with ``yaw_scale`` the gyro's sensitivity error to 0 too (another
        sensor or car); their correlations with position and heading are dropped."""
        self._rewind = None
        reset = [States.WHEEL_SCALE, States.YAW_BIAS_RAD_S]
        if yaw_scale:
            reset.append(States.YAW_SCALE_ERROR)
        for i in reset:
            value, var = self._priors[i]
            self._x[i] = value
            self._P[i, :] = 0.0
            self._P[:, i] = 0.0
            self._P[i, i] = var
        self._good_x = self._x.copy()
        self._good_P = self._P.copy()


def _migrate(
    x: np.ndarray, P: np.ndarray, version: int, cfg: FilterConfig
) -> tuple[np.ndarray, np.ndarray]:
    """An older version's state in this version's order (each version appended states):
    the states it lacks start at their priors, uncorrelated: the receiver error at zero
    (version 1), the yaw-rate scale error at zero (versions 1 and 2), the receiver error's
    rate at zero (versions 1 to 3)."""
    n = len(x)
    x2 = np.zeros(N_STATES)
    x2[:n] = x
    P2 = np.zeros((N_STATES, N_STATES))
    P2[:n, :n] = P
    variances = _receiver_variances(cfg, cfg.gnss_sigma_m)
    if version == 1:
        P2[States.RECEIVER_M, States.RECEIVER_M] = variances[0] * np.eye(2)
    if version <= 2:
        x2[States.YAW_SCALE_ERROR], P2[States.YAW_SCALE_ERROR, States.YAW_SCALE_ERROR] = (
            calibration_priors(cfg)[States.YAW_SCALE_ERROR]
        )
    P2[States.RECEIVER_RATE_MPS, States.RECEIVER_RATE_MPS] = variances[2] * np.eye(2)
    return x2, P2


def validate_snapshot(snap: object, cfg: FilterConfig) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    """The checked (x, P, initialised, heading_known) of a filter snapshot, migrated to this
    version; :class:`~whonetd.errors.SnapshotError` naming the first bad field otherwise.

    x: finite, position within 10,000 km, track in [0, 2 pi], wheel scale in [0.5, 1.5],
    bias within 10 deg/s, receiver error within 1 km, yaw-rate scale error within 20 %,
    receiver error rate within 10 m/s.
    P: finite, symmetric, and positive definite on the states it does not hold exactly (zero
    row and column: an uncalibrated filter's calibration) - those must be zero.
    """
    if not isinstance(snap, dict):
        raise SnapshotError("filter snapshot: not an object")
    version = snap.get("version", 1)
    sizes = {1: N_STATES_V1, 2: N_STATES_V2, 3: N_STATES_V3, SNAPSHOT_VERSION: N_STATES}
    if isinstance(version, bool) or version not in sizes:
        raise SnapshotError(
            f"filter snapshot: version {version!r} unknown (this filter reads 1 to "
            f"{SNAPSHOT_VERSION})"
        )
    n = sizes[version]
    try:
        x = np.array(snap["x"], dtype=float)
        P = np.array(snap["P"], dtype=float)
        initialised = snap["initialised"]
        heading_known = snap.get("heading_known", initialised)
    except (KeyError, TypeError, ValueError) as err:
        raise SnapshotError(f"filter snapshot: missing or malformed field: {err}") from err
    if x.shape != (n,) or P.shape != (n, n):
        raise SnapshotError(
            f"filter snapshot: version {version} expects x of {n} and P of {n}x{n}, "
            f"got {x.shape} and {P.shape}"
        )
    if not isinstance(initialised, bool) or not isinstance(heading_known, bool):
        raise SnapshotError("filter snapshot: initialised and heading_known must be booleans")
    if not np.all(np.isfinite(x)):
        raise SnapshotError("filter snapshot: x holds a non-finite value")
    if not np.all(np.isfinite(P)):
        raise SnapshotError("filter snapshot: P holds a non-finite value")
    if version != SNAPSHOT_VERSION:
        x, P = _migrate(x, P, version, cfg)
    checks = (
        ("position", bool(np.all(np.abs(x[States.POSITION_M]) <= MAX_POSITION_M))),
        ("track", 0.0 <= x[States.TRACK_RAD] <= 2.0 * math.pi),
        ("wheel scale", WHEEL_SCALE_RANGE[0] <= x[States.WHEEL_SCALE] <= WHEEL_SCALE_RANGE[1]),
        ("yaw-rate bias", abs(x[States.YAW_BIAS_RAD_S]) <= MAX_YAW_BIAS_RAD_S),
        ("receiver error", bool(np.all(np.abs(x[States.RECEIVER_M]) <= MAX_RECEIVER_ERROR_M))),
        ("yaw-rate scale error", abs(x[States.YAW_SCALE_ERROR]) <= MAX_YAW_SCALE_ERROR),
        (
            "receiver error rate",
            bool(np.all(np.abs(x[States.RECEIVER_RATE_MPS]) <= MAX_RECEIVER_RATE_MPS)),
        ),
    )
    for name, ok in checks:
        if not ok:
            raise SnapshotError(f"filter snapshot: {name} out of range in x = {x.tolist()}")
    scale = max(float(np.max(np.abs(P))), 1e-12)
    if not np.allclose(P, P.T, rtol=0.0, atol=1e-9 * scale):
        raise SnapshotError("filter snapshot: P is not symmetric")
    P = 0.5 * (P + P.T)
    if np.any(np.diag(P) < 0.0):
        raise SnapshotError("filter snapshot: P is not positive definite (a negative variance)")
    held = np.diag(P) > 0.0
    if np.any(P[~held, :]) or np.any(P[:, ~held]):
        raise SnapshotError("filter snapshot: P has a zero variance with non-zero covariances")
    try:
        np.linalg.cholesky(P[np.ix_(held, held)])
    except np.linalg.LinAlgError as err:
        raise SnapshotError("filter snapshot: P is not positive definite") from err
    return x, P, initialised, heading_known
