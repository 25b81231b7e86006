"""Does the mapping turn and run with the car? A check of the config, not a filter input.

The rear wheels' speed difference over the track width is a yaw rate of its own, a few per
cent off in a corner (slip, tyre radii) but never of the other sign and never 57 times too
large; so is the turn of the GNSS track. A gyro mapped with the wrong sign (``[units]
yaw_rate_sign``: makers differ, and the DBC does not say) or the wrong unit (deg/s read as
rad/s) turns the filter's heading the wrong way or fifty-seven times too far, which no
calibration absorbs. :class:`YawCheck` fits the gyro's turn to one such reference over real
corners; :class:`MappingCheck` keeps one against the wheels and one against the track of the
fixes, and once the car has turned enough says what looks wrong: the gyro's sign or unit,
the left and right wheels swapped in ``[signals]`` (the gyro turns with the track and
against the wheels), or the GNSS track mirrored (latitude and longitude swapped, or the
longitude's sign). It also sets the wheels' distance against the track's: a wheel unit
(km/h read as m/s) or radius (a diameter) far off is more than the calibration can learn.

Pure: steps and fixes in, a verdict out; the shell warns once when it is not ``ok``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

#: Only steps this fast count: at walking pace the wheels' difference is mostly noise (m/s).
MIN_SPEED_MPS: Final = 3.0
#: A step counts where the gyro turns at least this fast (so that straight road, where
#: both say little, does not dilute the fit) ...
MIN_GYRO_TURN_RAD_S: Final = math.radians(3.0)
#: ... or where the wheels turn this fast below ``CLEAN_WHEELS_MPS``, where their difference
#: is clean: so that a gyro reading a 57th of the turn (rad/s mapped as deg/s) is seen too.
MIN_WHEEL_TURN_RAD_S: Final = math.radians(10.0)
CLEAN_WHEELS_MPS: Final = 15.0
#: The track's turns are between chords of at least this length (m) ...
SEGMENT_M: Final = 10.0
#: ... no longer than this (s): a car slower than 10 m in 3 s gives no chords.
MAX_SEGMENT_S: Final = 3.0
#: Turning (by the reference) summed over the counted steps before a verdict: several
#: corners.
VERDICT_TURN_RAD: Final = math.radians(360.0)
#: The gyro's gain against the wheels that passes: the wheels' heading is a few per cent
#: off in corners, a unit error is a factor of 57, a sign error -1.
GAIN_RANGE: Final = (0.5, 2.0)
#: The GNSS track's length per metre of the wheels' that passes: a radius up to 15 % off
#: costs the calibrated filter nothing; km/h read as m/s is 3.6, a diameter as radius 0.5.
DISTANCE_GAIN_RANGE: Final = (0.7, 1.4)
#: The track's length over the counted chords before the distance verdict (m).
VERDICT_DISTANCE_M: Final = 1000.0

OK: Final = "ok"
REVERSED: Final = "reversed"
SCALE: Final = "scale"


@dataclass(slots=True)
class YawCheck:
    """The gyro's gain on a reference turn (the wheels', the track's) over the corners driven
    so far, and the verdict once the reference has turned ``VERDICT_TURN_RAD``.

    The gain is fitted as the reference's increments on the gyro's and inverted
    (``sum g^2 / sum g w``): at speed the wheels' difference carries the road's texture
    slip, degrees a second of noise, which in the regressor would shrink the gain towards
    0 (to 0.6 on a wet road); in the regressand it averages out (0.87-1.05 on every
    simulated scenario and car).

    ``sharp_reference`` also counts intervals where the reference alone turns sharply below
    ``CLEAN_WHEELS_MPS``, so that a gyro reading a 57th of the turn is seen: right for the
    wheels, clean there; not for the track, whose reflections turn it as sharply.
    """

    sharp_reference: bool = True
    gyro_sq: float = 0.0  # sum of squared gyro increments (rad^2)
    cross: float = 0.0  # sum of gyro x reference increments (rad^2)
    turned_rad: float = 0.0  # sum of |reference increments| counted (rad)
    steps: int = 0

    def add(self, gyro_rad: float, wheel_rad: float, dt_s: float, speed_mps: float) -> None:
        """One interval's heading increments (rad, counter-clockwise) by the gyro and by the
        reference, over ``dt_s`` at ``speed_mps``; intervals that say nothing are skipped."""
        speed = abs(speed_mps)
        if dt_s <= 0.0 or speed < MIN_SPEED_MPS:
            return
        if not (math.isfinite(gyro_rad) and math.isfinite(wheel_rad)):
            return
        turning = abs(gyro_rad) >= MIN_GYRO_TURN_RAD_S * dt_s
        if not turning and not (
            self.sharp_reference
            and speed <= CLEAN_WHEELS_MPS
            and abs(wheel_rad) >= MIN_WHEEL_TURN_RAD_S * dt_s
        ):
            return
        self.gyro_sq += gyro_rad * gyro_rad
        self.cross += gyro_rad * wheel_rad
        self.turned_rad += abs(wheel_rad)
        self.steps += 1

    @property
    def gain(self) -> float | None:
        """The gyro's turn per unit of the reference's (1 for a right mapping), None before
        any."""
        return self.gyro_sq / self.cross if self.cross != 0.0 else None

    @property
    def verdict(self) -> str | None:
        """``ok``, ``reversed`` or ``scale`` once the car has turned enough, else None."""
        gain = self.gain
        if gain is None or self.turned_rad < VERDICT_TURN_RAD:
            return None
        if GAIN_RANGE[0] <= gain <= GAIN_RANGE[1]:
            return OK
        if -GAIN_RANGE[1] <= gain <= -GAIN_RANGE[0]:
            return REVERSED
        return SCALE

    def status(self) -> dict[str, float | int | str | None]:
        """For ``?STATUS;``: the verdict, the gain and how far the reference turned (deg)."""
        gain = self.gain
        return {
            "verdict": self.verdict,
            "gain": None if gain is None else round(gain, 4),
            "turned_deg": round(math.degrees(self.turned_rad), 1),
            "steps": self.steps,
        }


@dataclass(slots=True)
class DistanceCheck:
    """The GNSS track's length on the wheels' distance over chords of it, and the verdict
    once the track has run ``VERDICT_DISTANCE_M``: a wheel unit or radius far off."""

    cross: float = 0.0  # sum of track x wheel lengths (m^2)
    wheel_sq: float = 0.0  # sum of squared wheel lengths (m^2)
    travelled_m: float = 0.0  # the track's length over the counted chords (m)

    def add(self, track_m: float, wheel_m: float) -> None:
        """One chord's length by the fixes and by the wheels (m)."""
        if math.isfinite(track_m) and math.isfinite(wheel_m) and wheel_m > 0.0:
            self.cross += track_m * wheel_m
            self.wheel_sq += wheel_m * wheel_m
            self.travelled_m += track_m

    @property
    def gain(self) -> float | None:
        """Metres of track per metre of the wheels' (about 1), None before any chord."""
        return self.cross / self.wheel_sq if self.wheel_sq > 0.0 else None

    @property
    def verdict(self) -> str | None:
        """``ok`` or ``scale`` once the track has run far enough, else None."""
        gain = self.gain
        if gain is None or self.travelled_m < VERDICT_DISTANCE_M:
            return None
        return OK if DISTANCE_GAIN_RANGE[0] <= gain <= DISTANCE_GAIN_RANGE[1] else SCALE

    def status(self) -> dict[str, float | str | None]:
        """For ``?STATUS;``: the verdict, the gain and the track's length counted (m)."""
        gain = self.gain
        return {
            "verdict": self.verdict,
            "gain": None if gain is None else round(gain, 4),
            "travelled_m": round(self.travelled_m, 1),
        }


def _wrap(a: float) -> float:
    """An angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(slots=True)
class _Chord:
    """A stretch of the GNSS track: its heading (rad, clockwise from north), start and end
    time, and the gyro's turn over it (rad, counter-clockwise; None if it went stale)."""

    heading: float
    t0: float
    t1: float
    gyro: float | None


class MappingCheck:
    """The gyro against the rear wheels and against the track of the fixes (every valid
    one, fused or not: a gyro of the wrong sign makes the filter reject fixes), and the
    wheels' distance against the track's."""

    def __init__(self) -> None:
        self.wheels = YawCheck()
        self.track = YawCheck(sharp_reference=False)
        self.distance = DistanceCheck()
        self._anchor: tuple[float, float, float] | None = None  # (t, east, north)
        self._gyro: float | None = 0.0  # the gyro's turn since the anchor; None: stale
        self._gyro_s = 0.0  # the time its steps cover since the anchor (s)
        self._ds = 0.0  # the wheels' distance since the anchor (m)
        self._ds_s = 0.0  # the time the odometry's steps cover since the anchor (s)
        self._chord: _Chord | None = None  # the chord before the anchor

    def step(
        self, gyro_rad: float | None, wheel_rad: float, dt_s: float, speed: float, ds_m: float
    ) -> None:
        """One odometry step: the gyro's increment (None when it had none), the wheels', and
        the distance driven (m)."""
        self._ds += abs(ds_m)
        self._ds_s += dt_s
        if gyro_rad is None:
            self._gyro = None
            return
        self.wheels.add(gyro_rad, wheel_rad, dt_s, speed)
        if self._gyro is not None:
            self._gyro += gyro_rad
            self._gyro_s += dt_s

    def fix(self, t: float, east: float, north: float) -> None:
        """A valid fix (m in the tangent plane): a chord of ``SEGMENT_M`` ends here, and the
        turn from the chord before it to this one is paired with the gyro's over them."""
        anchor = self._anchor
        if anchor is None or not 0.0 < t - anchor[0] <= MAX_SEGMENT_S:
            self._restart(t, east, north)
            return
        de, dn = east - anchor[1], north - anchor[2]
        length = math.hypot(de, dn)
        if length < SEGMENT_M:
            return
        duration = t - anchor[0]
        if abs(self._ds_s - duration) <= 0.25 and length / duration >= MIN_SPEED_MPS:
            self.distance.add(length, self._ds)  # the odometry covers the chord
        # the gyro's turn counts only if its steps cover the chord (no wheel gap, no stale yaw)
        covered = self._gyro is not None and abs(self._gyro_s - duration) <= 0.25
        chord = _Chord(math.atan2(de, dn), anchor[0], t, self._gyro if covered else None)
        before = self._chord
        if before is not None and before.gyro is not None and chord.gyro is not None:
            span = 0.5 * ((before.t1 - before.t0) + (chord.t1 - chord.t0))
            self.track.add(
                0.5 * (before.gyro + chord.gyro),  # the gyro between the chords' middles
                -_wrap(chord.heading - before.heading),  # clockwise track, counter-clockwise turn
                span,
                length / (chord.t1 - chord.t0),
            )
        self._chord = chord
        self._anchor_at(t, east, north)

    def _anchor_at(self, t: float, east: float, north: float) -> None:
        """The next chord starts here: the sums since the anchor start again."""
        self._anchor, self._gyro, self._gyro_s = (t, east, north), 0.0, 0.0
        self._ds = self._ds_s = 0.0

    def _restart(self, t: float, east: float, north: float) -> None:
        """A gap in the fixes: the chord before is forgotten too."""
        self._anchor_at(t, east, north)
        self._chord = None

    def status(self) -> dict[str, object]:
        """For ``?STATUS;``: each check's verdict and gain, and the advice if any."""
        found = finding(self)
        return {
            "wheels": self.wheels.status(),
            "track": self.track.status(),
            "distance": self.distance.status(),
            "advice": None if found is None else found[1],
        }


def finding(check: MappingCheck) -> tuple[str, str] | None:
    """What looks wrong, as ``(what, advice)``: ``what`` names the finding (it changes as
    the second check comes to its verdict), ``advice`` says what to change in the config.
    None while every verdict so far is ``ok``, or before any."""
    wheels, track = check.wheels.verdict, check.track.verdict
    gw, gt = check.wheels.gain, check.track.gain
    if wheels == REVERSED and track == OK:
        return "wheels_swapped", (
            f"the yaw rate turns with the GNSS track but against the rear wheels (gain "
            f"{gw:.2f}): the left and right wheels look swapped in [signals]"
        )
    if track == REVERSED and wheels == OK:
        return "track_mirrored", (
            f"the GNSS track turns against the yaw rate and the wheels (gain {gt:.2f}): "
            "check gnss_lat and gnss_lon (swapped, or the longitude's sign)"
        )
    if wheels == REVERSED and track == REVERSED:
        return "sign", (
            f"the yaw rate turns against the wheels and the GNSS track (gain {gw:.2f}): "
            "its sign looks reversed; flip [units] yaw_rate_sign"
        )
    if wheels == REVERSED:
        return "sign_or_wheels", (
            f"the yaw rate turns against the rear wheels (gain {gw:.2f}): its sign looks "
            "reversed (flip [units] yaw_rate_sign), unless the left and right wheels are "
            "swapped in [signals]"
        )
    if track == REVERSED:
        return "sign_or_track", (
            f"the yaw rate turns against the GNSS track (gain {gt:.2f}): its sign looks "
            "reversed (flip [units] yaw_rate_sign), unless gnss_lat and gnss_lon are"
            " mirrored"
        )
    scaled = check.wheels if wheels == SCALE else check.track if track == SCALE else None
    if scaled is not None and scaled.gain is not None:
        return "scale", (
            f"the yaw rate turns {scaled.gain:.3g} times as far as the car (over "
            f"{math.degrees(scaled.turned_rad):.0f} deg of corners): check [units] yaw_rate "
            "(rad/s or deg/s) and the signal mapped"
        )
    if check.distance.verdict == SCALE and check.distance.gain is not None:
        return "distance", (
            f"the GNSS track runs {check.distance.gain:.3g} times the wheels' distance (over "
            f"{check.distance.travelled_m / 1000.0:.1f} km): check [units] wheel and "
            "[vehicle] wheel_radius_m"
        )
    return None
