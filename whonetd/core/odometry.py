"""The physics model of the paper's section 2.3: dead reckoning from the wheel speeds.

The vehicle's speed is the mean angular speed of the rear wheels times the rolling radius
(equations 6-9, ``v = w r``); its integral over each step is the displacement (equation
10). The heading increment comes from the yaw-rate sensor when there is one, else from
the difference of the rear wheels over the track width. Rotating steps into the
navigation frame (equation 1) is the filter's job, which also owns the heading.

With ``axle="front"`` (a rear-driven car, whose driven rear wheels slip under traction)
the speed comes from the free-rolling front wheels instead, projected to the rear-axle
centre: in the kinematic bicycle model (Rajamani, *Vehicle Dynamics and Control*, sect.
2.2) the front axle's centre moves at ``hypot(v, r L)`` for the rear-axle speed ``v``,
yaw rate ``r`` and wheelbase ``L``, so ``v = sqrt(v_f^2 - (r L)^2)`` with the sign of
``v_f`` (``r`` from the gyro, else from the rear wheels' difference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from whonetd.core.samples import WheelSpeeds, YawRate

#: A yaw-rate sample older than this no longer stands for the current turn (s).
YAW_STALE_S: Final = 0.2
#: Frames further apart than this are a gap: integrated with the mean of both ends (s).
NORMAL_STEP_S: Final = 0.1
#: A gap longer than this is not bridged: the car may have stopped meanwhile (s).
MAX_GAP_S: Final = 2.0


@dataclass(frozen=True, slots=True)
class OdometryStep:
    """Motion over ``dt_s`` ending at ``t``: rear-axle displacement (m, signed), heading
    increment (rad, counter-clockwise), its source, the rear-axle speed (m/s, signed), and
    the heading increment by the rear wheels' difference whatever the source (rad)."""

    t: float
    dt_s: float
    ds_m: float
    dpsi_rad: float
    gyro: bool
    speed_mps: float
    wheel_dpsi_rad: float = 0.0


class Odometry:
    """Turns successive wheel samples (and the latest yaw rate) into odometry steps."""

    def __init__(
        self,
        radius_m: float,
        track_width_m: float,
        axle: str = "rear",
        wheelbase_m: float | None = None,
    ) -> None:
        if axle not in ("rear", "front") or (axle == "front" and not wheelbase_m):
            raise ValueError(f"odometry axle {axle!r} (wheelbase {wheelbase_m}) not servable")
        self.radius_m = radius_m
        self.track_width_m = track_width_m
        self.front = axle == "front"
        self.wheelbase_m = wheelbase_m or 0.0
        self._prev: WheelSpeeds | None = None
        self._yaw: YawRate | None = None
        self.gaps = 0

    def forget(self) -> None:
        """Drop the previous wheel sample: the next one starts afresh instead of bridging a gap
        (the filter has moved on without the wheels meanwhile)."""
        self._prev = None

    def yaw(self, sample: YawRate) -> None:
        """Remember the latest yaw rate (rad/s, counter-clockwise positive)."""
        self._yaw = sample

    def wheel(self, s: WheelSpeeds) -> OdometryStep | None:
        """The step from the previous wheel sample to this one; None for the first or a gap."""
        prev, self._prev = self._prev, s
        if prev is None:
            return None
        dt = s.t - prev.t
        if dt <= 0:
            return None
        r = self.radius_m
        rear = 0.5 * (s.rl + s.rr)
        diff = s.rr - s.rl
        now = 0.5 * (s.fl + s.fr) if self.front else rear
        axle = now
        if dt > NORMAL_STEP_S:
            if dt > MAX_GAP_S:
                self.gaps += 1
                return None
            before = 0.5 * (prev.fl + prev.fr) if self.front else 0.5 * (prev.rl + prev.rr)
            axle = 0.5 * (axle + before)
            diff = 0.5 * (diff + prev.rr - prev.rl)
        yaw = self._yaw
        wheel_dpsi = r * diff / self.track_width_m * dt
        if yaw is not None and s.t - yaw.t <= YAW_STALE_S:
            dpsi, gyro = yaw.rad_s * dt, True
        else:
            dpsi, gyro = wheel_dpsi, False
        speed, step_speed = r * now, r * axle
        if self.front:
            lateral = (dpsi / dt) * self.wheelbase_m
            speed = _project(speed, lateral)
            step_speed = _project(step_speed, lateral)
        return OdometryStep(s.t, dt, step_speed * dt, dpsi, gyro, speed, wheel_dpsi)


def _project(front_mps: float, lateral_mps: float) -> float:
    """The rear-axle speed from the front axle's: ``sign(v_f) sqrt(v_f^2 - (r L)^2)``."""
    return math.copysign(
        math.sqrt(max(front_mps * front_mps - lateral_mps * lateral_mps, 0.0)), front_mps
    )
