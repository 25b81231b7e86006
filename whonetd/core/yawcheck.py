"""Does the yaw rate turn with the wheels? A check of the mapping, not a filter input.

The rear wheels' speed difference over the track width is a yaw rate of its own, a few per
cent off in a corner (slip, tyre radii) but never of the other sign and never 57 times too
large. A gyro mapped with the wrong sign (``[units] yaw_rate_sign``: makers differ, and the
DBC does not say) or the wrong unit (deg/s read as rad/s) turns the filter's heading the
wrong way or fifty-seven times too far, which no calibration absorbs. So the pipeline hands
every odometry step that has both to :class:`YawCheck`, which fits the gyro's turn to the
wheels' over real corners and, once the car has turned enough, says whether the mapping
looks right (``ok``), mirrored (``reversed``) or scaled (``scale``, with the gain).

Pure: steps in, a verdict out; the shell warns once when the verdict is not ``ok``.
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
#: Turning (by the wheels) summed over the counted steps before a verdict: several corners.
VERDICT_TURN_RAD: Final = math.radians(360.0)
#: The gyro's gain against the wheels that passes: the wheels' heading is a few per cent
#: off in corners, a unit error is a factor of 57, a sign error -1.
GAIN_RANGE: Final = (0.5, 2.0)

OK: Final = "ok"
REVERSED: Final = "reversed"
SCALE: Final = "scale"


@dataclass(slots=True)
class YawCheck:
    """The gyro's gain on the wheels over the corners driven so far, and the verdict once
    the wheels have turned ``VERDICT_TURN_RAD``.

    The gain is fitted as the wheels' increments on the gyro's and inverted
    (``sum g^2 / sum g w``): at speed the wheels' difference carries the road's texture
    slip, degrees a second of noise, which in the regressor would shrink the gain towards
    0 (to 0.6 on a wet road); in the regressand it averages out (0.87-1.05 on every
    simulated scenario and car).
    """

    gyro_sq: float = 0.0  # sum of squared gyro increments (rad^2)
    cross: float = 0.0  # sum of gyro x wheel increments (rad^2)
    turned_rad: float = 0.0  # sum of |wheel increments| counted (rad)
    steps: int = 0

    def add(self, gyro_rad: float, wheel_rad: float, dt_s: float, speed_mps: float) -> None:
        """One odometry step's heading increments (rad, counter-clockwise) by the gyro and by
        the wheels, over ``dt_s`` at ``speed_mps``; steps that say nothing are skipped."""
        speed = abs(speed_mps)
        if dt_s <= 0.0 or speed < MIN_SPEED_MPS:
            return
        if not (math.isfinite(gyro_rad) and math.isfinite(wheel_rad)):
            return
        turning = abs(gyro_rad) >= MIN_GYRO_TURN_RAD_S * dt_s
        if not turning and not (
            speed <= CLEAN_WHEELS_MPS and abs(wheel_rad) >= MIN_WHEEL_TURN_RAD_S * dt_s
        ):
            return
        self.gyro_sq += gyro_rad * gyro_rad
        self.cross += gyro_rad * wheel_rad
        self.turned_rad += abs(wheel_rad)
        self.steps += 1

    @property
    def gain(self) -> float | None:
        """The gyro's turn per unit of the wheels' (1 for a right mapping), None before any."""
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
        """For ``?STATUS;``: the verdict, the gain and how far the wheels have turned (deg)."""
        gain = self.gain
        return {
            "verdict": self.verdict,
            "gain": None if gain is None else round(gain, 4),
            "turned_deg": round(math.degrees(self.turned_rad), 1),
            "steps": self.steps,
        }


def advice(check: YawCheck) -> str | None:
    """What to change in the config when the verdict is not ``ok``; None when it is, or when
    there is no verdict yet."""
    verdict, gain = check.verdict, check.gain
    if verdict == REVERSED:
        return (
            f"the yaw rate turns against the wheels (gain {gain:.2f} over "
            f"{math.degrees(check.turned_rad):.0f} deg of corners): its sign looks reversed; "
            "flip [units] yaw_rate_sign"
        )
    if verdict == SCALE and gain is not None:
        return (
            f"the yaw rate turns {gain:.3g} times as far as the wheels (over "
            f"{math.degrees(check.turned_rad):.0f} deg of corners): check [units] yaw_rate "
            "(rad/s or deg/s) and the signal mapped"
        )
    return None
