"""The one way through: frames in, fixes out, with no I/O and no clock.

``Pipeline.feed(msg)`` takes a python-can message and returns the fixes that became due.
Replay, the live bus and the tests all drive this same object; time comes only from
the frames' timestamps (and from ``advance(t)`` when the live bus is silent).

Order of work for each fix time ``T`` on the grid (every ``1/rate_hz`` s from the origin):
every frame stamped at or before ``T`` has been decoded and dead-reckoned; the 0.1 s bins
ending at or before ``T`` are closed, and when a whole second closes its WhONet
correction is applied; then the fix is read off the filter.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Final

from can import Message

from whonetd.core.bank import FilterBank
from whonetd.core.fix import Fix
from whonetd.core.fusion import Filter, FilterConfig, UpdateResult
from whonetd.core.geodesy import LocalFrame
from whonetd.core.layout import (
    CORRECTOR_GNSS,
    MODE_2D,
    MODE_NO_FIX,
    STATUS_DR,
    STATUS_GNSS,
    STATUS_GNSS_ONLY,
)
from whonetd.core.model import Corrector, PhysicsOnly
from whonetd.core.odometry import MAX_GAP_S, Odometry, OdometryStep
from whonetd.core.samples import GnssFix, WheelSpeeds, YawRate
from whonetd.core.signals import Decoder
from whonetd.core.window import GRID_EPS_S, ClosedSecond, Window
from whonetd.core.yawcheck import MappingCheck

#: A silence longer than this between frames is not filled with fixes: the log was paused
#: or the car was off; fixes resume on the grid after it (s).
MAX_FILL_S: Final = 10.0
#: GNSS 1-sigma per axis per unit of HDOP, and its floor (m).
GNSS_SIGMA_PER_HDOP_M: Final = 2.0
GNSS_SIGMA_FLOOR_M: Final = 1.5
#: A frame stamped this much after every frame (and clock time) before it is held back
#: until the next frame tells a time jump from a lone bad timestamp (s).
TIME_JUMP_S: Final = 10.0
#: A frame this little older than the last one is taken at the last one's time: two buses'
#: frames interleaved by their interfaces' latency (hardware timestamps of two adapters read
#: through one socket, or a logger's channels merged), a frame period at 50 Hz (s).
REORDER_TOLERANCE_S: Final = 0.02
#: Seconds before ``T`` in which a fused fix makes the fix at ``T`` a GNSS fix (status 6).
FUSED_WINDOW_S: Final = 1.0
#: No wheel frame for this long before a GNSS fix: the filter coasts on GNSS alone, and the
#: odometry does not bridge the gap when the wheels come back (s; wheels report at 50-100 Hz).
WHEEL_STALE_S: Final = 0.3
#: ... and before a published fix with no GNSS since: only a gap the odometry would not
#: bridge either, so frames that a busy live loop delivers late do not start a coast (s).
WHEEL_STALE_FIX_S: Final = MAX_GAP_S
#: A position the filter admits to be worse than this (eph, m) is no position: mode 1.
MAX_EPH_M: Final = 1000.0
#: A fix's epoch (its receiver UTC on the frames' clock) is used when it is at most this
#: much before the fix's arrival; otherwise the clocks disagree and the arrival is used (s).
MAX_GNSS_LAG_S: Final = 1.0
#: Bounds of a tangent-plane origin restored from the state file (deg).
MAX_LAT_DEG: Final = 90.0
MAX_LON_DEG: Final = 180.0


@dataclass(frozen=True)
class Outage:
    """An assumed GNSS outage: GNSS is ignored in ``[start_s, start_s + duration_s)``."""

    start_s: float
    duration_s: float

    def covers(self, t: float) -> bool:
        """Whether ``t`` (s from the origin) lies inside the window."""
        return self.start_s <= t < self.start_s + self.duration_s


class Observer:
    """Sees the pipeline's intermediate results (the trainer and evaluator record them).

    Every hook does nothing here: an observer overrides the ones it needs, and is handed
    what it needs as arguments, never the pipeline itself.
    """

    def on_step(self, step: OdometryStep) -> None:
        """An odometry step was dead-reckoned."""

    def on_second(self, second: ClosedSecond, heading_deg: float) -> None:
        """A whole second of wheel speeds closed (before its correction is applied);
        ``heading_deg`` is the filter's heading then (clockwise from north, NaN unknown)."""

    def on_gnss(self, fix: GnssFix, fused: bool) -> None:
        """A GNSS fix reached the filter; ``fused`` tells whether it was used."""


@dataclass
class PipelineCounters:
    """Run-time counts for ``?STATUS;`` and the replay summary."""

    fixes: int = 0
    out_of_order: int = 0
    reordered: int = 0  # frames a little older than the last, taken at its time
    gnss_fused: int = 0
    gnss_rejected: int = 0
    gnss_ignored_outage: int = 0
    gnss_ignored: int = 0
    gnss_epoch_compensated: int = 0
    corrections: int = 0
    corrections_skipped: int = 0
    skipped_gaps: int = 0
    time_outliers: int = 0
    time_jumps: int = 0


def _origin(value: Any) -> tuple[float, float]:
    """A snapshot's tangent-plane origin as (lat, lon) degrees; ValueError unless it is two
    finite numbers with lat in [-90, 90] and lon in [-180, 180]."""
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise ValueError(f"pipeline snapshot: origin must be [lat, lon], got {value!r:.60}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        raise ValueError(f"pipeline snapshot: origin must be two numbers, got {value!r:.60}")
    lat, lon = float(value[0]), float(value[1])
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise ValueError(f"pipeline snapshot: origin is not finite: {value!r:.60}")
    if not (-MAX_LAT_DEG <= lat <= MAX_LAT_DEG and -MAX_LON_DEG <= lon <= MAX_LON_DEG):
        raise ValueError(f"pipeline snapshot: origin out of range: {value!r:.60}")
    return lat, lon


class Pipeline:
    """Decoder -> window -> odometry -> WhONet -> filter -> fixes, driven by frame time."""

    def __init__(
        self,
        decoder: Decoder,
        *,
        corrector: Corrector | None = None,
        wheel_radius_m: float = 0.30,
        track_width_m: float = 1.47,
        antenna_forward_m: float = 0.0,
        odometry_axle: str = "rear",
        wheelbase_m: float | None = None,
        calibrate: bool = True,
        rate_hz: float = 10.0,
        outages: Sequence[Outage] = (),
        origin_unix: float | None = None,
        observer: Observer | None = None,
        gnss_sigma_m: float | None = None,
    ) -> None:
        self.decoder = decoder
        self.gnss_sigma_m = gnss_sigma_m  # the receiver's 1-sigma when not from HDOP (m)
        self.observer = observer if observer is not None else Observer()
        self.yaw_check = MappingCheck()  # does the mapping turn and run with the car?
        self.model_name = "none"  # the model file's name, for ?STATUS;
        self.corrector: Corrector = corrector or PhysicsOnly()
        radius = self.corrector.radius_m or wheel_radius_m
        self.odometry = Odometry(radius, track_width_m, odometry_axle, wheelbase_m)
        self.filter = FilterBank(
            FilterConfig(calibrate=calibrate, antenna_forward_m=antenna_forward_m)
        )
        self.step_s = 1.0 / rate_hz
        self.outages = tuple(outages)
        self.origin_unix = origin_unix
        self.counters = PipelineCounters()
        self.frame: LocalFrame | None = None
        self.window: Window | None = None
        self.grid_t0: float | None = None
        self._next_index = 0
        self.last_frame_t: float | None = None
        self._horizon_t: float | None = None  # the latest frame or clock time seen (s)
        self._held: Message | None = None  # a frame far ahead, until the next one confirms it
        self.last_wheel_t: float | None = None
        self.last_gnss_fix_t: float | None = None
        self._last_fused_rel: float | None = None
        #: The last fix fused before a restore (outage_s counts from it; never status 6).
        self._restored_fused_rel: float | None = None
        self._speed_mps = 0.0
        self._pending_ds = self._pending_dpsi = self._pending_dt = 0.0
        self._pending_gyro = True
        self._pending_end_t: float | None = None
        self._filter_t: float | None = None  # frame time the filter has been moved to
        self._corrected_last = False  # the last closed second got the model's correction
        self.latest: Fix | None = None

    # --- input -------------------------------------------------------------------------

    def feed(self, msg: Message) -> list[Fix]:
        """Decode one frame and return the fixes that are due before it.

        A frame stamped more than :data:`TIME_JUMP_S` after everything so far is held
        back: if the next frame is near it, time did jump (a paused log, a clock set
        forward) and both are used; if not, it was a lone bad timestamp, counted in
        ``time_outliers`` and dropped, so it neither moves the grid nor turns every later
        frame into an out-of-order one. The very first frame has nothing before it to be
        far from, so it waits for the second: the grid starts at a time two frames agree on.
        """
        t = float(msg.timestamp)
        fixes: list[Fix] = []
        held = self._held
        if held is not None:
            self._held = None
            if abs(t - float(held.timestamp)) <= TIME_JUMP_S:
                if self._horizon_t is not None:
                    self.counters.time_jumps += 1
                fixes = self._accept(held)
            else:
                self.decoder.counters.frames += 1
                self.counters.time_outliers += 1
        if self._horizon_t is None or t - self._horizon_t > TIME_JUMP_S:
            self._held = msg
            return fixes
        return fixes + self._accept(msg)

    def _accept(self, msg: Message) -> list[Fix]:
        """Feed one frame whose time is believed: out of order counted, else decoded."""
        t = float(msg.timestamp)
        if self.grid_t0 is None:
            self._start(t)
        elif self.last_frame_t is not None and t < self.last_frame_t:
            if self.last_frame_t - t > REORDER_TOLERANCE_S:
                self.decoder.counters.frames += 1
                self.counters.out_of_order += 1
                return []
            self.counters.reordered += 1
            msg = copy.copy(msg)  # the caller's frame keeps its own time
            msg.timestamp = t = self.last_frame_t
        fixes = self._emit_before(t)
        self.last_frame_t = t
        self._horizon_t = t if self._horizon_t is None else max(self._horizon_t, t)
        for sample in self.decoder.decode(msg):
            if isinstance(sample, WheelSpeeds):
                self._wheel(sample)
            elif isinstance(sample, YawRate):
                self.odometry.yaw(sample)
            else:
                self._gnss(sample)
        return fixes

    def feed_gnss(self, fix: GnssFix) -> list[Fix]:
        """A fix from a source beside the bus (gpsd, NMEA), stamped on the frames' clock."""
        if self.grid_t0 is None:
            return []
        fixes = self._emit_before(fix.t)
        self._gnss(fix)
        return fixes

    def advance(self, t: float) -> list[Fix]:
        """The clock reached ``t`` with no frame after it (silent live bus): emit due fixes.

        A frame held back (far ahead, or the very first) is used once the clock comes near
        its time.
        """
        fixes: list[Fix] = []
        held = self._held
        first = self._horizon_t is None  # nothing accepted yet: the clock must agree with it
        if held is not None and (
            abs(t - float(held.timestamp)) <= TIME_JUMP_S
            if first
            else t >= float(held.timestamp) - TIME_JUMP_S
        ):
            self._held = None
            fixes = self._accept(held)
        if self.grid_t0 is None:
            return fixes
        self._horizon_t = t if self._horizon_t is None else max(self._horizon_t, t)
        return fixes + self._emit_before(t)

    def finish(self) -> list[Fix]:
        """End of the log: emit the fix at the last grid time at or before the last frame.

        A frame still held back far ahead, with nothing after it, is a counted outlier; a
        log of one frame is that frame.
        """
        if self._held is not None:
            held, self._held = self._held, None
            if self._horizon_t is None:
                self._accept(held)
            else:
                self.decoder.counters.frames += 1
                self.counters.time_outliers += 1
        if self.grid_t0 is None or self.last_frame_t is None:
            return []
        return self._emit_through(self.last_frame_t)

    # --- state -------------------------------------------------------------------------

    def rel(self, t: float) -> float:
        """Seconds from the origin (first frame, or start for the live bus)."""
        origin = self.origin_unix if self.origin_unix is not None else self.grid_t0
        return t - (origin or 0.0)

    def counts(self) -> dict[str, int]:
        """Every run-time count of the pipeline and its parts, for ``?STATUS;``."""
        return {
            **asdict(self.counters),
            "wheel_gaps": self.odometry.gaps,
            "empty_bins": self.window.empty_bins if self.window is not None else 0,
            "window_jumps": self.window.jumps if self.window is not None else 0,
            "filter_ignored": self.filter.ignored_inputs,
            "filter_resets": self.filter.finite_resets,
            "gnss_steps": self.filter.steps_absorbed,
            "gnss_jumps": self.filter.jumps_absorbed,
        }

    def in_outage(self, t_rel: float) -> bool:
        """Whether ``t_rel`` falls in an assumed outage window."""
        return any(o.covers(t_rel) for o in self.outages)

    def snapshot(self) -> dict[str, Any] | None:
        """What the state file keeps: the tangent plane's origin and the filter.

        The odometry not yet handed to the filter is included, but in a copy: the daemon
        saves at wall-clock moments, and a flush here would split the filter's prediction
        there, so the fixes would depend on when it saved (offline replay never saves).
        """
        flt = self._filter_with_pending()
        if self.frame is None or not flt.initialised:
            return None
        snap: dict[str, Any] = {
            "origin": [self.frame.lat0, self.frame.lon0],
            "filter": flt.snapshot(),
        }
        since = (
            self._last_fused_rel if self._last_fused_rel is not None else self._restored_fused_rel
        )
        if since is not None and self.latest is not None:
            snap["gnss_age_s"] = max(0.0, self.latest.t - since)
        return snap

    def reset_calibration(self, *, yaw_scale: bool = False) -> None:
        """Wheel scale and yaw-rate bias back to their priors (``?CALIBRATION={"reset":true};``),
        with ``yaw_scale`` the gyro's sensitivity too (the state file was another car's)."""
        self._flush()
        self.filter.reset_calibration(yaw_scale=yaw_scale)

    def restore(self, snap: dict[str, Any], off_s: float, resume_t: float = 0.0) -> None:
        """Resume from :meth:`snapshot` after ``off_s`` seconds off, at ``t = resume_t``.

        Every field is checked before anything changes: ValueError names the first fault
        (origin not two finite numbers in range, filter missing or not an object). The last
        fused GNSS fix's age (``gnss_age_s``, optional) plus ``off_s`` puts that fix before
        the restart, so ``outage_s`` counts from it.
        """
        lat0, lon0 = _origin(snap.get("origin"))
        flt = snap.get("filter")
        if not isinstance(flt, dict):
            raise ValueError("pipeline snapshot: filter missing or not an object")
        age = snap.get("gnss_age_s")
        age_s = float(age) if isinstance(age, int | float) else math.nan
        frame = LocalFrame(lat0, lon0)
        self.filter.restore(flt, off_s)
        self.frame = frame
        if math.isfinite(age_s) and age_s >= 0:  # outage_s counts on from the last fused fix
            self._restored_fused_rel = resume_t - age_s - max(0.0, off_s)

    # --- internals ---------------------------------------------------------------------

    def _start(self, t: float) -> None:
        self.grid_t0 = t
        self.window = Window(t, self.corrector.seq_len)
        self._next_index = 0

    def _wheel(self, s: WheelSpeeds) -> None:
        assert self.window is not None
        self.last_wheel_t = s.t
        for second in self.window.add(s):
            self._correct(second)
        step = self.odometry.wheel(s)
        if step is None:
            return
        if self._pending_dt and step.gyro != self._pending_gyro:
            self._flush()
        self._pending_ds += step.ds_m
        self._pending_dpsi += step.dpsi_rad
        self._pending_dt += step.dt_s
        self._pending_gyro = step.gyro
        self._pending_end_t = step.t
        self._speed_mps = step.speed_mps
        gyro_dpsi = step.dpsi_rad if step.gyro else None
        self.yaw_check.step(gyro_dpsi, step.wheel_dpsi_rad, step.dt_s, step.speed_mps, step.ds_m)
        self.observer.on_step(step)

    def _flush(self) -> None:
        """Hand the odometry accumulated since the last flush to the filter as one step.

        The wheels report at 50-100 Hz; the filter predicts once per accumulated step
        (at most until the next fix, GNSS update or correction), which keeps its cost at
        the fix rate while the position still includes every frame.
        """
        if self._pending_dt > 0.0:
            self.filter.predict(
                self._pending_ds, self._pending_dpsi, self._pending_dt, gyro=self._pending_gyro
            )
        self._pending_ds = self._pending_dpsi = self._pending_dt = 0.0
        if self._pending_end_t is not None:
            self._filter_t = self._pending_end_t
            self._pending_end_t = None

    def _filter_with_pending(self) -> Filter:
        """The leading filter as a flush would leave it, without flushing (the pipeline's
        is untouched)."""
        if self._pending_dt <= 0.0:
            return self.filter.leader
        flt = copy.deepcopy(self.filter.leader)
        flt.predict(self._pending_ds, self._pending_dpsi, self._pending_dt, gyro=self._pending_gyro)
        return flt

    def gnss_lag_s(self, fix: GnssFix) -> float:
        """Seconds from the fix's epoch to the time the filter has reached: 0 without a
        receiver UTC, or when it does not map onto the frames' clock within
        ``MAX_GNSS_LAG_S`` (a host clock that is not synchronised)."""
        if fix.utc_s is None or not math.isfinite(fix.utc_s):
            return 0.0
        now = fix.t if self._filter_t is None else self._filter_t
        lag = now - fix.utc_s
        return lag if 0.0 < lag <= MAX_GNSS_LAG_S else 0.0

    def wheels_stale(self, t: float, stale_s: float = WHEEL_STALE_S) -> bool:
        """Whether no wheel frame came in the ``stale_s`` before ``t`` (or ever)."""
        return self.last_wheel_t is None or t - self.last_wheel_t > stale_s

    def _coast_to(self, t: float, stale_s: float = WHEEL_STALE_S) -> None:
        """Without wheel data, move the filter on to frame time ``t`` from GNSS alone."""
        if not (self.filter.coasting or self.wheels_stale(t, stale_s)):
            return
        if not self.wheels_stale(t):
            return
        self._flush()
        self.odometry.forget()
        if self._filter_t is None or not self.filter.initialised:
            self._filter_t = t
            return
        dt = t - self._filter_t
        while dt > 0.0:
            step = min(dt, 1.0)
            self.filter.coast(step)
            dt -= step
        self._filter_t = max(self._filter_t, t)

    def _correct(self, second: ClosedSecond) -> None:
        """Apply WhONet's correction of one closed second to the filter."""
        heading = self.filter.track_deg if self.filter.heading_known else math.nan
        self.observer.on_second(second, heading)
        self._corrected_last = False
        if isinstance(self.corrector, PhysicsOnly):
            return
        steps = second.steps
        if not second.valid or steps is None:
            self.counters.corrections_skipped += 1
            return
        metres = self.corrector.correct(steps)
        if not math.isfinite(metres):
            self.counters.corrections_skipped += 1
            return
        self._flush()
        if self.corrector.target == "calibrated":
            # the output adds to the calibrated distance; displace() applies the scale
            metres /= self.filter.wheel_scale
        self.filter.displace(metres)
        self.counters.corrections += 1
        self._corrected_last = True

    def _gnss(self, fix: GnssFix) -> None:
        t_rel = self.rel(fix.t)
        if self.in_outage(t_rel):
            self.counters.gnss_ignored_outage += 1
            return
        if not (math.isfinite(fix.lat) and math.isfinite(fix.lon)) or fix.fix_type < 2:
            self.counters.gnss_ignored += 1
            return
        if self.frame is None:
            self.frame = LocalFrame(fix.lat, fix.lon)
        east, north = self.frame.to_local(fix.lat, fix.lon)
        self.yaw_check.fix(fix.t, east, north)  # the receiver's own track, fused or not
        self._flush()
        self._coast_to(fix.t)
        # The fix is where the antenna was at its epoch, ``lag`` before the filter's time:
        # the filter moves it on with its velocity (innovation propagation), once it knows
        # its heading (and again when it goes back over the fixes before the heading).
        lag = self.gnss_lag_s(fix)
        if lag > 0.0 and self.filter.heading_known:
            self.counters.gnss_epoch_compensated += 1
        sigma = self.gnss_sigma_m
        if sigma is None:
            hdop = fix.hdop if fix.hdop is not None and fix.hdop > 0 else 1.2
            sigma = max(GNSS_SIGMA_FLOOR_M, GNSS_SIGMA_PER_HDOP_M * hdop)
        result = self.filter.update_position(east, north, sigma, lag)
        fused = result in (UpdateResult.ACCEPTED, UpdateResult.INITIALISED)
        self.observer.on_gnss(fix, fused)
        if fused:
            self.counters.gnss_fused += 1
            self._last_fused_rel = t_rel
            self.last_gnss_fix_t = fix.t
            if fix.course_deg is not None and fix.speed_mps is not None:
                self.filter.update_course(fix.course_deg, fix.speed_mps)
        elif result is UpdateResult.REJECTED:
            self.counters.gnss_rejected += 1
        else:
            self.counters.gnss_ignored += 1

    def _emit_before(self, t: float) -> list[Fix]:
        """Emit every grid fix strictly before ``t`` (a frame at ``t`` belongs after them)."""
        assert self.grid_t0 is not None
        last = math.ceil((t - self.grid_t0 - GRID_EPS_S) / self.step_s) - 1
        return self._emit_to_index(last, t)

    def _emit_through(self, t: float) -> list[Fix]:
        """Emit every grid fix at or before ``t``."""
        assert self.grid_t0 is not None
        last = math.floor((t - self.grid_t0 + GRID_EPS_S) / self.step_s)
        return self._emit_to_index(last, t)

    def _emit_to_index(self, last: int, t: float) -> list[Fix]:
        assert self.grid_t0 is not None and self.window is not None
        if last < self._next_index:
            return []
        if (last - self._next_index) * self.step_s > MAX_FILL_S:
            self.counters.skipped_gaps += 1
            skip_to = last - round(1.0 / self.step_s)
            self.window.close_through_time(self.grid_t0 + skip_to * self.step_s)
            self._next_index = skip_to
        fixes = []
        for index in range(self._next_index, last + 1):
            t_fix = self.grid_t0 + index * self.step_s
            for second in self.window.close_through_time(t_fix):
                self._correct(second)
            fixes.append(self._fix(t_fix))
        self._next_index = last + 1
        return fixes

    def _fix(self, t_fix: float) -> Fix:
        self._flush()
        self._coast_to(t_fix, WHEEL_STALE_FIX_S)
        t_rel = self.rel(t_fix)
        flt = self.filter
        fused = self._last_fused_rel
        gnss_now = (
            fused is not None
            and t_rel - FUSED_WINDOW_S < fused <= t_rel + GRID_EPS_S
            and not self.in_outage(t_rel)
        )
        lat = lon = track = eph = status = None
        mode = MODE_NO_FIX
        if flt.initialised and self.frame is not None and flt.eph_m() <= MAX_EPH_M:
            mode = MODE_2D
            lat, lon = self.frame.to_wgs84(flt.east_m, flt.north_m)
            track = flt.track_deg if flt.heading_known else None
            eph = flt.eph_m()
            status = STATUS_DR
            if gnss_now:
                status = STATUS_GNSS_ONLY if flt.coasting else STATUS_GNSS
        outage = 0.0
        since = fused if fused is not None else self._restored_fused_rel
        if not gnss_now and since is not None:
            outage = max(0.0, t_rel - since)
        if flt.coasting:
            corrector, speed = CORRECTOR_GNSS, flt.speed_mps
        else:
            corrector = self.corrector.name if self._corrected_last else PhysicsOnly.name
            speed = self._speed_mps * flt.wheel_scale
        fix = Fix(
            t=t_rel,
            time_unix=t_fix,
            mode=mode,
            status=status,
            lat=lat,
            lon=lon,
            track_deg=track,
            speed_mps=speed,
            eph_m=eph,
            outage_s=outage,
            corrector=corrector,
        )
        self.counters.fixes += 1
        self.latest = fix
        return fix
