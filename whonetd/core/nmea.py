"""NMEA 0183 parsing: sentences of one receiver epoch into one :class:`GnssFix` (pure, no I/O).

The caller reads lines (serial device, file, socket) and stamps each with its receive time on
the daemon clock; :class:`NmeaParser` verifies checksums, decodes GGA, RMC, GNS, VTG and GSA
from any talker (GP, GN, GL, GA, BD, GB, GQ, ...) and merges the sentences that share one UTC
time of day into a single fix. Bad input never raises: every rejected sentence bumps one
counter named after the reason (see :data:`COUNTERS`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Final

from whonetd.core.samples import GnssFix

KNOT_MPS: Final = 1852.0 / 3600.0
"""One knot in m/s."""

KMH_MPS: Final = 1000.0 / 3600.0
"""One km/h in m/s."""

MAX_SENTENCE_CHARS: Final = 120
"""Longest accepted sentence, characters (the standard says 82; some receivers exceed it)."""

MAX_SPEED_MPS: Final = 600.0
"""Sanity bound on speed over ground, m/s (above it the field is treated as bad)."""

COUNTERS: Final = (
    "lines",  # every line fed
    "sentences",  # lines with a valid frame and checksum
    "fixes",  # GnssFix records returned
    "empty",  # blank lines (not an error, counted so that line counts add up)
    "garbage",  # no '$' frame start, non-ASCII or control characters
    "too_long",  # longer than MAX_SENTENCE_CHARS
    "missing_checksum",  # no '*hh' (refused when the parser requires checksums)
    "bad_checksum",  # '*hh' present but wrong or not hex
    "truncated",  # fewer fields than the sentence type needs
    "bad_field",  # a non-numeric or malformed field (time, coordinate, number)
    "out_of_range",  # latitude beyond 90 degrees or longitude beyond 180
    "unsupported",  # valid sentence of a type not used here (GSV, GLL, TXT, ...)
    "no_fix",  # GGA quality 0, RMC status V, GNS/RMC mode N
    "estimated",  # dead-reckoned by the receiver (GGA quality 6, mode E): not a GNSS fix
    "superseded",  # an unfinished epoch dropped for the next one, completed by the same line
    "resync",  # garbage before a '$' on the same line, dropped and the sentence kept
)
"""Every counter name of :attr:`NmeaParser.counters`, with its meaning."""

_LEARN_EPOCHS: Final = 3  # epochs whose position sentences make up the expected set
_GGA_QUALITY_ESTIMATED: Final = 6
_FIX_MODES_OK: Final = frozenset("ADPRFS")  # autonomous, differential, precise, RTK, float, sim
_FIX_MODES_ESTIMATED: Final = frozenset("E")


class _Reject(Exception):
    """Internal: one sentence refused, ``reason`` is the counter to bump."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def checksum(body: str) -> int:
    """XOR of the characters between '$' and '*', the NMEA 0183 checksum."""
    value = 0
    for char in body.encode("ascii", "replace"):
        value ^= char
    return value


def utc_near(tod_s: float, t: float) -> float:
    """The POSIX time with UTC time of day ``tod_s`` nearest to ``t`` (the receive time on
    the same clock): an NMEA epoch's own time, from a sentence without a date."""
    day = 86400.0
    return t + ((tod_s - t) + day / 2.0) % day - day / 2.0


def _time_of_day_s(text: str) -> float:
    """UTC time of day ``hhmmss[.sss]`` in seconds since midnight."""
    if len(text) < 6 or not text[:6].isdigit():
        raise _Reject("bad_field")
    hours, minutes = int(text[0:2]), int(text[2:4])
    try:
        seconds = float(text[4:])
    except ValueError:
        raise _Reject("bad_field") from None
    if hours > 23 or minutes > 59 or not 0.0 <= seconds < 61.0:
        raise _Reject("bad_field")
    return round(hours * 3600.0 + minutes * 60.0 + seconds, 3)


def _number(text: str) -> float:
    """A finite decimal number field."""
    try:
        value = float(text)
    except ValueError:
        raise _Reject("bad_field") from None
    if not math.isfinite(value) or any(c not in "0123456789.-+" for c in text):
        raise _Reject("bad_field")
    return value


def _optional(text: str) -> float | None:
    """A decimal number field that may be empty."""
    return None if text == "" else _number(text)


def _coordinate(value: str, hemisphere: str, degree_digits: int, limit: float) -> float:
    """Signed degrees from NMEA ``(d)ddmm.mmmm`` and its hemisphere letter (N/S or E/W)."""
    if value == "" or hemisphere == "":
        raise _Reject("bad_field")
    head = value.split(".", 1)[0]
    if len(head) != degree_digits + 2 or not head.isdigit():
        raise _Reject("bad_field")
    minutes = _number(value[degree_digits:])
    degrees = int(value[:degree_digits]) + minutes / 60.0
    if minutes >= 60.0:
        raise _Reject("bad_field")
    if degrees > limit:
        raise _Reject("out_of_range")
    if hemisphere in ("S", "W"):
        return -degrees
    if hemisphere in ("N", "E"):
        return degrees
    raise _Reject("bad_field")


def _speed_mps(text: str, unit_mps: float) -> float | None:
    """Speed over ground in m/s from a field in the given unit, or None when empty."""
    value = _optional(text)
    if value is None:
        return None
    mps = value * unit_mps
    if not 0.0 <= mps <= MAX_SPEED_MPS:
        raise _Reject("bad_field")
    return mps


def _course_deg(text: str) -> float | None:
    """Course over ground in degrees clockwise from true north [0, 360), or None when empty."""
    value = _optional(text)
    if value is None:
        return None
    if not 0.0 <= value <= 360.0:
        raise _Reject("bad_field")
    return value % 360.0


def _fields(line: str, require_checksum: bool) -> tuple[list[str], bool]:
    """Split one framed line into its fields (first one the address); flag a resync."""
    start = line.rfind("$")
    if start < 0:
        raise _Reject("garbage")
    resync = start > 0
    sentence = line[start:].rstrip("\r\n")
    if len(sentence) > MAX_SENTENCE_CHARS:
        raise _Reject("too_long")
    if any(not " " <= c <= "~" for c in sentence):
        raise _Reject("garbage")
    star = sentence.rfind("*")
    if star < 0:
        if require_checksum:
            raise _Reject("missing_checksum")
        body = sentence[1:]
    else:
        body = sentence[1:star]
        given = sentence[star + 1 :].strip()
        if len(given) != 2 or any(c not in "0123456789abcdefABCDEF" for c in given):
            raise _Reject("bad_checksum")
        if int(given, 16) != checksum(body):
            raise _Reject("bad_checksum")
    fields = body.split(",")
    address = fields[0]
    if not 2 <= len(address) <= 8 or not address.isalnum() or not address.isupper():
        raise _Reject("garbage")
    return fields, resync


@dataclass(slots=True)
class _Epoch:
    """What the sentences of one UTC time of day have said so far."""

    tod_s: float
    t: float
    kinds: set[str] = field(default_factory=set)
    lat: float | None = None
    lon: float | None = None
    valid: bool = True
    reject_reason: str = ""
    hdop: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None
    emitted: bool = False


class NmeaParser:
    """Stateful NMEA 0183 decoder: ``feed(line, t)`` returns a fix once an epoch is complete.

    An epoch is the set of position sentences (GGA, RMC, GNS) with one UTC time of day. GGA
    and GNS give position, quality and HDOP; RMC gives status, speed and course; VTG (no time
    field) adds speed and course to the epoch in progress. GSA gives 2D/3D (``fix_type``, 3
    without it) and HDOP; it has no time field, so its mode applies to the fixes completed
    after it, and its mode 1 does not veto a fix that GGA or RMC call valid.

    The parser learns which position sentences the receiver sends per epoch (those seen in
    the last three epochs) and returns the fix as soon as all of them have arrived: a GGA+RMC
    receiver gets its fix on the later of the two, a GGA-only one on every GGA. The first
    epoch, and one cut short (a lost sentence), is returned when the next epoch starts. Any
    'not a fix' verdict (GGA quality 0 or 6, RMC status V, mode N or E) vetoes the epoch. The
    fix's ``t`` is the receive time of the epoch's first sentence, the one closest to the
    measurement.
    """

    def __init__(self, require_checksum: bool = True) -> None:
        """``require_checksum``: refuse sentences without ``*hh`` (counted ``missing_checksum``)."""
        self.require_checksum = require_checksum
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._epoch: _Epoch | None = None
        self._recent: deque[frozenset[str]] = deque(maxlen=_LEARN_EPOCHS)
        self._gsa_mode: int | None = None
        self._gsa_hdop: float | None = None

    def feed(self, line: str, t: float) -> GnssFix | None:
        """Take one line received at ``t`` (daemon clock, s); return a fix when one completes.

        Never raises on bad input: a refused line bumps its reason's counter and returns None.
        """
        self.counters["lines"] += 1
        if line.strip() == "":
            self.counters["empty"] += 1
            return None
        try:
            fields, resync = _fields(line, self.require_checksum)
            if resync:
                self.counters["resync"] += 1
            self.counters["sentences"] += 1
            fix = self._dispatch(fields, t)
        except _Reject as reject:
            self.counters[reject.reason] += 1
            return None
        if fix is not None:
            self.counters["fixes"] += 1
        return fix

    def flush(self) -> GnssFix | None:
        """Return the epoch in progress as a fix if it has not been returned (end of input)."""
        epoch, self._epoch = self._epoch, None
        fix = self._finish(epoch)
        if fix is not None:
            self.counters["fixes"] += 1
        return fix

    def _dispatch(self, fields: list[str], t: float) -> GnssFix | None:
        """Route one checked sentence by its type (address without the talker)."""
        address = fields[0]
        kind = address[2:] if len(address) == 5 and not address.startswith("P") else ""
        if kind in ("GGA", "RMC", "GNS"):
            return self._position(kind, fields, t)
        if kind == "VTG":
            self._vtg(fields)
            return None
        if kind == "GSA":
            self._gsa(fields)
            return None
        raise _Reject("unsupported")

    def _position(self, kind: str, fields: list[str], t: float) -> GnssFix | None:
        """Merge a GGA, RMC or GNS sentence into its epoch; return what that completes."""
        needed = {"GGA": 10, "RMC": 10, "GNS": 9}[kind]
        if len(fields) < needed:
            raise _Reject("truncated")
        parsed = _parse_position(kind, fields)
        if fields[1] == "" and parsed.reject == "no_fix":
            raise _Reject("no_fix")  # receivers without a fix often send no time either
        tod_s = _time_of_day_s(fields[1])
        done: GnssFix | None = None
        epoch = self._epoch
        if epoch is None or epoch.tod_s != tod_s:
            if epoch is not None:
                done = self._finish(epoch)
                self._recent.append(frozenset(epoch.kinds))
            epoch = self._epoch = _Epoch(tod_s=tod_s, t=t)
        if kind in epoch.kinds:
            return done
        epoch.kinds.add(kind)
        _merge(epoch, parsed)
        expected = frozenset[str]().union(*self._recent)
        if epoch.emitted or not self._recent or not expected <= epoch.kinds:
            return done
        fix = self._finish(epoch)
        if fix is not None and done is not None:
            self.counters["superseded"] += 1  # one fix per call: the newer one wins
            done = None
        return fix if fix is not None else done

    def _finish(self, epoch: _Epoch | None) -> GnssFix | None:
        """Turn an epoch into a fix once (None if it is not one, with the reason counted)."""
        if epoch is None or epoch.emitted:
            return None
        epoch.emitted = True
        if not epoch.valid:
            self.counters[epoch.reject_reason] += 1
            return None
        if epoch.lat is None or epoch.lon is None:
            return None
        return GnssFix(
            t=epoch.t,
            lat=epoch.lat,
            lon=epoch.lon,
            fix_type=2 if self._gsa_mode == 2 else 3,
            hdop=epoch.hdop if epoch.hdop is not None else self._gsa_hdop,
            speed_mps=epoch.speed_mps,
            course_deg=epoch.course_deg,
            utc_s=utc_near(epoch.tod_s, epoch.t),
        )

    def _vtg(self, fields: list[str]) -> None:
        """Course and speed without a time: they belong to the epoch in progress."""
        if len(fields) < 8:
            raise _Reject("truncated")
        course = _course_deg(fields[1])
        knots = _speed_mps(fields[5], KNOT_MPS)
        kmh = _speed_mps(fields[7], KMH_MPS)
        epoch = self._epoch
        if epoch is None or epoch.emitted:
            return
        if epoch.course_deg is None:
            epoch.course_deg = course
        if epoch.speed_mps is None:
            epoch.speed_mps = knots if knots is not None else kmh

    def _gsa(self, fields: list[str]) -> None:
        """2D/3D mode and HDOP; GSA carries no time, so it applies to the epochs that follow."""
        if len(fields) < 18:
            raise _Reject("truncated")
        mode = fields[2]
        if mode not in ("1", "2", "3"):
            raise _Reject("bad_field")
        self._gsa_mode = int(mode)
        self._gsa_hdop = _optional(fields[16])


@dataclass(slots=True)
class _Parsed:
    """What one position sentence says."""

    lat: float | None
    lon: float | None
    reject: str = ""
    hdop: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None


def _parse_position(kind: str, fields: list[str]) -> _Parsed:
    """Decode the position part of a GGA, RMC or GNS sentence (fields already counted)."""
    if kind == "GGA":
        quality = fields[6]
        if not quality.isdigit():
            raise _Reject("bad_field")
        if int(quality) == 0:
            return _Parsed(None, None, reject="no_fix")
        reject = "estimated" if int(quality) == _GGA_QUALITY_ESTIMATED else ""
        lat, lon = _lat_lon(fields[2:6])
        return _Parsed(lat, lon, reject=reject, hdop=_hdop(fields[8]))
    if kind == "RMC":
        status = fields[2]
        if status == "V":
            return _Parsed(None, None, reject="no_fix")
        if status != "A":
            raise _Reject("bad_field")
        mode = fields[12][:1] if len(fields) > 12 else ""
        reject = _mode_reject(mode) if mode else ""
        lat, lon = _lat_lon(fields[3:7])
        return _Parsed(
            lat,
            lon,
            reject=reject,
            speed_mps=_speed_mps(fields[7], KNOT_MPS),
            course_deg=_course_deg(fields[8]),
        )
    modes = fields[6]
    if modes == "" or any(c not in "ADEFMNPRS" for c in modes):
        raise _Reject("bad_field")
    rejects = [_mode_reject(c) for c in modes]
    if all(r == "no_fix" for r in rejects):
        return _Parsed(None, None, reject="no_fix")
    usable = [r for r in rejects if r != "no_fix"]
    reject = "" if "" in usable else usable[0]
    lat, lon = _lat_lon(fields[2:6])
    return _Parsed(lat, lon, reject=reject, hdop=_hdop(fields[8]))


def _mode_reject(mode: str) -> str:
    """Counter name for an NMEA 2.3+ mode indicator that is not a GNSS fix, else ''."""
    if mode in _FIX_MODES_OK:
        return ""
    if mode in _FIX_MODES_ESTIMATED:
        return "estimated"
    if mode in ("N", "M"):
        return "no_fix"
    raise _Reject("bad_field")


def _lat_lon(fields: list[str]) -> tuple[float, float]:
    """Latitude and longitude from the four fields ``lat, N/S, lon, E/W``."""
    return (
        _coordinate(fields[0], fields[1], 2, 90.0),
        _coordinate(fields[2], fields[3], 3, 180.0),
    )


def _hdop(text: str) -> float | None:
    """Horizontal dilution of precision, or None when empty; negative is a bad field."""
    value = _optional(text)
    if value is not None and value < 0.0:
        raise _Reject("bad_field")
    return value


def _merge(epoch: _Epoch, parsed: _Parsed) -> None:
    """Fold one sentence's content into its epoch; any 'not a fix' verdict wins."""
    if parsed.reject:
        if epoch.valid:
            epoch.reject_reason = parsed.reject
        epoch.valid = False
    if epoch.lat is None and parsed.lat is not None:
        epoch.lat, epoch.lon = parsed.lat, parsed.lon
    if epoch.hdop is None:
        epoch.hdop = parsed.hdop
    if epoch.speed_mps is None:
        epoch.speed_mps = parsed.speed_mps
    if epoch.course_deg is None:
        epoch.course_deg = parsed.course_deg
