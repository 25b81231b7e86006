"""WGS84 <-> a local tangent plane (east, north in metres), through pyproj.

An azimuthal equidistant projection centred on the first GNSS fix: distances and
azimuths from the centre are exact, and the scale error at 100 km from it is 4e-5,
far below wheel odometry's own.
"""

from __future__ import annotations

from pyproj import Geod, Transformer

WGS84 = Geod(ellps="WGS84")


class LocalFrame:
    """East/north metres around an origin on WGS84."""

    def __init__(self, lat0: float, lon0: float) -> None:
        self.lat0, self.lon0 = lat0, lon0
        proj = f"+proj=aeqd +lat_0={lat0:.9f} +lon_0={lon0:.9f} +ellps=WGS84 +units=m +no_defs"
        self._fwd = Transformer.from_crs("EPSG:4326", proj, always_xy=True)

    def to_local(self, lat: float, lon: float) -> tuple[float, float]:
        """(east_m, north_m) of a WGS84 position."""
        east, north = self._fwd.transform(lon, lat)
        return float(east), float(north)

    def to_wgs84(self, east_m: float, north_m: float) -> tuple[float, float]:
        """(lat, lon) in degrees of a local position."""
        lon, lat = self._fwd.transform(east_m, north_m, direction="INVERSE")
        return float(lat), float(lon)


def geodesic(lat1: float, lon1: float, lat2: float, lon2: float) -> tuple[float, float]:
    """(distance_m, azimuth_deg) from point 1 to point 2 on the WGS84 ellipsoid."""
    az, _, dist = WGS84.inv(lon1, lat1, lon2, lat2)
    return float(dist), float(az) % 360.0
