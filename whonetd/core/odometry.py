"""The physics model of the paper's section 2.3: dead reckoning from the wheel speeds.

The vehicle's speed is the mean angular speed of the rear wheels times the rolling radius
(equations 6-9, ``v = w r``); its integral over each step is the displacement (equation
10). The heading increment comes from the yaw-rate sensor when there is one, else from
the difference of the rear wheels over the track width. Rotating steps into the
navigation frame (equation 1) is the filter's job, which also owns the heading.
"""

from __future__ import annotations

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
    increment (rad, counter-clockwise), its source, and the rear-axle speed (m/s, signed)."""

    t: float
    dt_s: float
    ds_m: float
    dpsi_rad: float
    gyro: bool
    speed_mps: float


class Odometry:
    """Turns successive wheel samples (and the latest yaw rate) into odometry steps."""

    def __init__(self, radius_m: float, track_width_m: float) -> None:
        self.radius_m = radius_m
        self.track_width_m = track_width_m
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
        if dt > NORMAL_STEP_S:
            if dt > MAX_GAP_S:
                self.gaps += 1
                return None
            rear = 0.5 * (rear + 0.5 * (prev.rl + prev.rr))
            diff = 0.5 * (diff + prev.rr - prev.rl)
        yaw = self._yaw
        if yaw is not None and s.t - yaw.t <= YAW_STALE_S:
            dpsi, gyro = yaw.rad_s * dt, True
        else:
            dpsi, gyro = r * diff / self.track_width_m * dt, False
        return OdometryStep(s.t, dt, r * rear * dt, dpsi, gyro, r * 0.5 * (s.rl + s.rr))
