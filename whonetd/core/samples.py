"""Decoded samples: small immutable records in SI units, free of DBC names and vehicle units.

Everything after the decoder speaks only these. Times ``t`` are seconds on the frames'
own clock (the CAN timestamp, absolute POSIX seconds in replay). Sign conventions follow
ISO 8855: a wheel speed is negative while that wheel rolls backwards, yaw rate is
counter-clockwise positive seen from above (a left turn is positive).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class WheelSpeeds:
    """The four wheel speeds of one frame, angular, in rad/s (linear speeds already divided by
    the nominal wheel radius)."""

    t: float
    fl: float
    fr: float
    rl: float
    rr: float


@dataclass(frozen=True, slots=True)
class YawRate:
    """Yaw rate in rad/s, counter-clockwise positive, as the sensor reports it (bias included)."""

    t: float
    rad_s: float


@dataclass(frozen=True, slots=True)
class GnssFix:
    """One GNSS position of the antenna on WGS84, with what the receiver said about it.

    ``fix_type`` is 2 (2D) or 3 (3D); ``hdop`` is dimensionless; ``speed_mps`` is the
    speed over ground (m/s, unsigned) and ``course_deg`` the course over ground, degrees
    clockwise from true north; ``utc_s`` the receiver's UTC of the fix's epoch (POSIX s),
    where the source says it (gpsd's TPV ``time``, an NMEA sentence's time of day), while
    ``t`` is when the fix arrived. Optional fields are ``None`` where the source lacks them.
    """

    t: float
    lat: float
    lon: float
    fix_type: int = 3
    hdop: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None
    utc_s: float | None = None


Sample = WheelSpeeds | YawRate | GnssFix
