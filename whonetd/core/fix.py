"""The published fix: gpsd's TPV report with whonetd's own fields (contract section 4).

Attributes with no value are omitted, never null, as gpsd's protocol asks; numbers are
rounded to fixed precision per field (like gpsd's golden files) so output is stable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Final

from whonetd.core.layout import MODE_2D, STATUS_DR, STATUS_GNSS, STATUS_GNSS_ONLY

DEVICE: Final = "whonetd"
STATUS_WORDS: Final = {
    STATUS_GNSS: "GNSS",
    STATUS_DR: "dead reckoning",
    STATUS_GNSS_ONLY: "GNSS only, no wheel data",
}


@dataclass(frozen=True, slots=True)
class Fix:
    """One published estimate; ``t`` s since the origin, ``time_unix`` its UTC in POSIX s."""

    t: float
    time_unix: float
    mode: int
    status: int | None  # None (omitted) before any position is known
    lat: float | None
    lon: float | None
    track_deg: float | None
    speed_mps: float
    eph_m: float | None
    outage_s: float
    corrector: str

    def tpv(self) -> dict[str, Any]:
        """The TPV object as a dict, ready for ``json.dumps``."""
        out: dict[str, Any] = {
            "class": "TPV",
            "device": DEVICE,
            "time": iso_time(self.time_unix),
            "t": round(self.t, 3),
            "mode": self.mode,
        }
        if self.status is not None:
            out["status"] = self.status
        if self.mode >= MODE_2D and self.lat is not None and self.lon is not None:
            out["lat"] = round(self.lat, 9)
            out["lon"] = round(self.lon, 9)
            if self.track_deg is not None:
                out["track"] = round(self.track_deg % 360.0, 3)
        out["speed"] = round(self.speed_mps, 3)
        if self.eph_m is not None and math.isfinite(self.eph_m):
            out["eph"] = round(self.eph_m, 3)
        out["outage_s"] = round(self.outage_s, 3)
        out["corrector"] = self.corrector
        return out

    def summary(self) -> str:
        """A few words for a status line, e.g. ``mode 2 dead reckoning, eph 4.2 m``."""
        if self.status is None or self.mode < MODE_2D:
            return "no position yet" if self.status is None else f"mode {self.mode}, no position"
        out = f"mode {self.mode} {STATUS_WORDS.get(self.status, f'status {self.status}')}"
        if self.eph_m is not None and math.isfinite(self.eph_m):
            out += f", eph {self.eph_m:.1f} m"
        return out


def iso_time(unix_s: float) -> str:
    """ISO 8601 UTC with milliseconds and a Z, as gpsd writes ``time``."""
    ms = round(unix_s * 1000.0)
    stamp = datetime.fromtimestamp(ms // 1000, tz=UTC)
    return f"{stamp:%Y-%m-%dT%H:%M:%S}.{ms % 1000:03d}Z"
