"""From CAN frames to samples: DBC parsing, the role mapping and unit conversion.

The mapping is compiled once (cantools ``refresh()`` style): a dict from frame ID to the
cantools message and the roles it carries, so a frame with any other ID is dropped by one
dict lookup before any decoding. Bad frames are counted, never raised.
The DBC files themselves are read by :mod:`whonetd.shell.loaders`; this module parses text.
"""

from __future__ import annotations

import copy
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import cantools
import cantools.database
from can import Message

from whonetd.config import (
    COORDINATE_ROLES,
    DIR_ROLES,
    GNSS_QUALITY_ROLE,
    HEMISPHERE_ROLES,
    WHEEL_ROLES,
    WHEEL_UNITS,
    YAW_DIR_ROLE,
    YAW_QUALITY_ROLE,
    YAW_UNITS,
    Config,
    normalise_unit,
)
from whonetd.core.samples import GnssFix, Sample, WheelSpeeds, YawRate
from whonetd.errors import ConfigError, DbcError

LOG = logging.getLogger(__name__)

#: What a decoded raw value must be to count as a number.
_NUMBER: Final = (int, float)
#: Two halves of one GNSS position from different frames must be this close (s).
GNSS_PAIR_WINDOW_S: Final = 0.1
#: A status sample (a fix type, HDOP, speed, course, hemisphere or quality) older than this
#: no longer describes the readings after it (s).
STATUS_AGE_S: Final = 1.0
#: Fix types that make a lat/lon pair a fix (2 = 2D, 3 = 3D and better).
MIN_FIX_TYPE: Final = 2
MPH_TO_MPS: Final = 0.44704
KNOT_TO_MPS: Final = 0.514444
#: A classic CAN frame's payload (bytes); a mapped frame longer than this is CAN FD.
CLASSIC_MAX_BYTES: Final = 8

#: A coordinate's (or its part's) unit -> degrees; any other unit is taken as degrees.
_COORDINATE_UNITS: Final = {
    **dict.fromkeys(("min", "mins", "minute", "minutes", "arcmin", "'"), 1 / 60),
    **dict.fromkeys(("sec", "arcsec", "seconds", '"'), 1 / 3600),
    **dict.fromkeys(("rad", "rads", "radian", "radians"), 180 / math.pi),
}
#: Words that begin a hemisphere's name in a value table (German: Sued, Ost), for the
#: coordinate's negative (south, west) and positive side; single letters match whole.
_HEMISPHERE_WORDS: Final = {
    "gnss_lat_dir": (("south", "sued", "süd", "s"), ("north", "nord", "n")),
    "gnss_lon_dir": (("west", "w"), ("east", "ost", "e", "o")),
}

_GNSS_SPEED_UNITS: Final = {
    "m/s": 1.0,
    "mps": 1.0,
    "km/h": 1 / 3.6,
    "kph": 1 / 3.6,
    "km/hr": 1 / 3.6,
    "kn": KNOT_TO_MPS,
    "knots": KNOT_TO_MPS,
    "kt": KNOT_TO_MPS,
    "mph": MPH_TO_MPS,
}


def decode_dbc(raw: bytes) -> str:
    """DBC bytes as text: UTF-8 when they are (newer tools write it), else cp1252, Vector's
    own encoding, with the few bytes cp1252 leaves undefined replaced."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("cp1252", errors="replace")


def parse_dbc(text: str, path: Path) -> cantools.database.can.Database:
    """Parse DBC text: strictly first, then leniently (real DBCs often overlap signals)."""
    try:
        db = cantools.database.load_string(text, database_format="dbc", strict=True)
    except Exception as strict_err:  # noqa: BLE001 - cantools raises many kinds; we retry
        try:
            db = cantools.database.load_string(text, database_format="dbc", strict=False)
        except Exception as err:  # noqa: BLE001 - any parse failure is a bad DBC
            raise DbcError(f"{path}: not a valid DBC file: {_one_line(err)}") from None
        LOG.warning("%s: loaded without strict checks (%s)", path, _one_line(strict_err))
    return can_database(db, path)


def can_database(db: object, path: Path) -> cantools.database.can.Database:
    """``db`` as the CAN database cantools' loaders return for a DBC (their type also
    admits a diagnostics database, which a DBC never is)."""
    if not isinstance(db, cantools.database.can.Database):
        raise DbcError(f"{path}: not a CAN database ({type(db).__name__})")
    return db


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())[:300] or type(err).__name__


@dataclass(slots=True)
class DecodeCounters:
    """What the decoder saw: frames in, dropped by ID or for a second channel, undecodable,
    out of range, no-fix GNSS."""

    frames: int = 0
    unmapped: int = 0
    other_channel: int = 0  # mapped frames on another channel than the ID's first one
    undecodable: int = 0
    invalid: int = 0
    gnss_no_fix: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)

    def count(self, reason: str) -> None:
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1


@dataclass(frozen=True, slots=True)
class _RoleSignal:
    """One mapped signal inside a message: role, signal name, factor to SI, valid range
    (``low``/``high`` are the range with infinities for an open end, for one comparison)."""

    role: str
    signal: str
    factor: float
    minimum: float | None
    maximum: float | None
    low: float = -math.inf
    high: float = math.inf
    #: The value of an unsigned signal with every raw bit set when that lies outside its
    #: range: the sender's "signal not available" (SNA, as J1939 and most OEM DBCs use it).
    #: It is invalid like any value outside the range, but its reason says it was absent
    #: rather than wrong. NaN when the signal has no such value.
    not_available: float = math.nan
    half_step: float = 0.0  # half a raw step, the tolerance of comparing decoded values
    multiplexed: bool = False  # in a frame only when its multiplexer selects it


def _raw_bounds(signal: Any) -> tuple[int, int] | None:
    """The lowest and highest raw counts of ``signal``'s bits (None for an unusual length)."""
    if not isinstance(signal.length, int) or not 0 < signal.length <= 64:
        return None
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def _physical(signal: Any, raw: int) -> float:
    """The physical value of a raw count of ``signal``."""
    return float(raw) * float(signal.scale) + float(signal.offset)


def _physical_range(signal: Any) -> tuple[float, float, bool]:
    """``(low, high, placeholder)``: the signal's DBC range with infinities for an open end.

    A range ``[0|N]`` whose N is at least the signal's largest raw count, beyond what its
    bits can hold as a physical value, on a signal whose physical values go below 0, is a
    raw-count placeholder, not a physical range: opendbc writes ``[0|65535]`` on Toyota's
    ``KINEMATICS.YAW_RATE`` (-125..124.7 deg/s), which would lose every negative reading to
    it. Such a range is taken as no range (``placeholder`` True); any other is kept."""
    low = -math.inf if signal.minimum is None else float(signal.minimum)
    high = math.inf if signal.maximum is None else float(signal.maximum)
    raws = None if getattr(signal, "is_float", False) else _raw_bounds(signal)
    if raws is None or low != 0.0 or not math.isfinite(high):
        return low, high, False
    ends = (_physical(signal, raws[0]), _physical(signal, raws[1]))
    bottom, top = min(ends), max(ends)
    if bottom >= 0.0:
        return low, high, False
    tolerance = max(abs(float(signal.scale)), 1e-9 * abs(top))
    if high >= raws[1] and high > top + tolerance:
        return -math.inf, math.inf, True
    return low, high, False


def _can_be_negative(signal: Any) -> bool:
    """Whether ``signal``'s values may go below 0: its DBC range says, else (no range, or a
    raw-count placeholder) its raw counts do (signed, or an offset below 0)."""
    low = _physical_range(signal)[0]
    if math.isfinite(low):
        return low < 0.0
    return bool(signal.is_signed) or float(signal.offset) < 0.0


def _not_available(signal: Any, low: float, high: float) -> float:
    """The physical value of ``signal``'s all-ones raw if unsigned and out of range, else NaN."""
    raws = _raw_bounds(signal)
    if signal.is_signed or raws is None:
        return math.nan
    value = _physical(signal, raws[1])
    return value if not low <= value <= high else math.nan


#: The channel of a mapped ID that has not come yet (no frame's channel is this object).
_NO_CHANNEL_YET: Final = object()

#: Status roles, kept with their time for the readings after them: the yaw rate's quality
#: and the GNSS fix's type, HDOP, speed, course, hemispheres and quality.
_STATUS_ROLES: Final = (
    YAW_QUALITY_ROLE,
    "gnss_fix",
    "gnss_hdop",
    "gnss_speed",
    "gnss_course",
    *HEMISPHERE_ROLES,
    GNSS_QUALITY_ROLE,
)


@dataclass(frozen=True, slots=True)
class _FrameCodec:
    """A mapped frame ID: the cantools message, its mapped signals, and which kinds of
    roles they are (worked out once, so that decoding a frame looks only at its own)."""

    message: Any
    roles: tuple[_RoleSignal, ...]
    length: int = 8
    wheels: tuple[str, ...] = ()
    dirs: tuple[str, ...] = ()
    status: tuple[str, ...] = ()
    yaw: bool = False
    yaw_dir: bool = False
    position: bool = False
    #: For a multiplexed frame: a message reading its multiplexer alone, and the values
    #: the DBC defines for it (a frame whose multiplexer selects no mapped signal is
    #: another part of the frame, not a fault).
    multiplexer: Any = None
    multiplexer_ids: frozenset[int] = frozenset()

    @classmethod
    def of(cls, message: Any, roles: list[_RoleSignal], full: Any) -> _FrameCodec:
        """The codec of ``message`` carrying ``roles`` (``full``: the DBC's whole message,
        whose multiplexer ``message`` may have trimmed pages of)."""
        names = {rs.role for rs in roles}
        multiplexer, ids = _multiplexer(full)
        return cls(
            message,
            tuple(roles),
            multiplexer=multiplexer,
            multiplexer_ids=ids,
            length=message.length,
            wheels=tuple(rs.role for rs in roles if rs.role in WHEEL_ROLES),
            dirs=tuple(role for role in DIR_ROLES if role in names),
            status=tuple(role for role in _STATUS_ROLES if role in names),
            yaw="yaw_rate" in names,
            yaw_dir=YAW_DIR_ROLE in names,
            position=bool(names & {"gnss_lat", "gnss_lon"}),
        )


class Decoder:
    """Turns python-can messages into samples through the config's role mapping.

    :meth:`decode` never raises on bad data: it returns the samples it could make and
    bumps :attr:`counters`.
    """

    def __init__(self, config: Config, databases: list[tuple[Path, Any]]) -> None:
        self._codecs: dict[tuple[int, bool], _FrameCodec] = {}
        #: the raw yaw_rate_dir value meaning negative (None: no yaw_rate_dir mapped), and
        #: the yaw_rate_quality values meaning usable (empty: no yaw_rate_quality mapped)
        self._yaw_negative: float | None = None
        self._yaw_good: frozenset[float] = frozenset()
        #: a coordinate's further parts, as the roles they are decoded under
        self._parts: dict[str, tuple[str, ...]] = {}
        #: a mapped hemisphere's raw values for south/west and for north/east (None: every
        #: value that is not south or west), and the receiver's-own values of gnss_quality
        self._hemispheres: dict[str, tuple[frozenset[float], frozenset[float] | None]] = {}
        self._gnss_good: frozenset[float] = frozenset()
        #: the coordinates whose (first) signal can be negative, so carries a sign of its own
        self._signed_roles: set[str] = set()
        self._backward = self._compile(config, databases)
        self.counters = DecodeCounters()
        self._has_fix_role = "gnss_fix" in config.signals
        self._wheels: dict[str, float] = {}
        self._dirs: dict[str, float] = {}
        self._yaw_sign: float | None = None  # the latest yaw_rate_dir, as -1 or 1
        #: (time, value, whether the value carries its sign) of the latest half of a position
        self._lat: tuple[float, float, bool] | None = None
        self._lon: tuple[float, float, bool] | None = None
        self._status: dict[str, tuple[float, float]] = {}
        #: each mapped ID's codec and the channel it first came on (one lookup a frame); a
        #: second channel's frames are not read
        self._read = {key: (codec, _NO_CHANNEL_YET) for key, codec in self._codecs.items()}
        #: message name -> (the channel read, the first other channel its ID came on)
        self.channel_conflicts: dict[str, tuple[object, object]] = {}

    @property
    def frame_ids(self) -> list[tuple[int, bool]]:
        """(arbitration ID, extended) of every mapped frame, for bus filters."""
        return sorted(self._codecs)

    @property
    def needs_fd(self) -> bool:
        """Whether a mapped frame is longer than a classic frame's 8 bytes (CAN FD)."""
        return any(codec.length > CLASSIC_MAX_BYTES for codec in self._codecs.values())

    def _compile(self, config: Config, databases: list[tuple[Path, Any]]) -> float | None:
        """Resolve each role to its message and signal and precompute the unit factor."""
        grouped: dict[tuple[int, bool], tuple[Any, list[_RoleSignal]]] = {}
        backward: float | None = config.units.wheel_dir_backward
        mapped = list(config.signals.items())
        for role, names in config.coordinate_parts.items():
            self._parts[role] = tuple(f"{role}+{i}" for i in range(1, len(names) + 1))
            message_name = config.signals[role][0]
            mapped += [
                (part, (message_name, n)) for part, n in zip(self._parts[role], names, strict=True)
            ]
        for role, (message_name, signal_name) in mapped:
            path, message = _find_message(config, databases, role, message_name)
            try:
                signal = message.get_signal_by_name(signal_name)
            except KeyError:
                raise ConfigError(
                    f"{config.label}: [signals] {role.partition('+')[0]}: message "
                    f"{message_name!r} in {path} has no signal {signal_name!r}"
                ) from None
            factor = _factor(config, role, signal, path, message_name)
            if role in COORDINATE_ROLES and _can_be_negative(signal):
                self._signed_roles.add(role)
            if role in HEMISPHERE_ROLES:
                self._hemispheres[role] = _hemisphere_values(config, role, signal)
            if role == GNSS_QUALITY_ROLE:
                self._gnss_good = _good_values(
                    config, signal, GNSS_QUALITY_ROLE, config.units.gnss_quality_good
                )
            if role in DIR_ROLES and backward is None:
                backward = _backward_value(config, role, signal)
            if role == YAW_DIR_ROLE:
                self._yaw_negative = _negative_value(config, signal)
            if role == YAW_QUALITY_ROLE:
                self._yaw_good = _good_values(
                    config, signal, YAW_QUALITY_ROLE, config.units.yaw_rate_quality_good
                )
            key = (message.frame_id, bool(message.is_extended_frame))
            low, high, placeholder = _physical_range(signal)
            if placeholder:
                LOG.warning(
                    "%s: %s.%s: range [%g|%g] lies beyond what its %d bits can hold; "
                    "taken as no range (a raw-count placeholder)",
                    path,
                    message_name,
                    signal_name,
                    signal.minimum,
                    signal.maximum,
                    signal.length,
                )
            sna = _not_available(signal, low, high)
            half = 0.5 * abs(float(signal.scale))
            grouped.setdefault(key, (message, []))[1].append(
                _RoleSignal(
                    role,
                    signal_name,
                    factor,
                    signal.minimum,
                    signal.maximum,
                    low,
                    high,
                    sna,
                    half,
                    signal.multiplexer_signal is not None,
                )
            )
        for key, (message, roles) in grouped.items():
            self._codecs[key] = _FrameCodec.of(_mapped_only(message, roles), roles, message)
        return backward

    def count_unmapped(self, n: int) -> None:
        """Count ``n`` frames that a reader dropped by ID before decoding (replay's fast path)."""
        self.counters.frames += n
        self.counters.unmapped += n

    def decode(self, msg: Message) -> list[Sample]:
        """Samples made by one frame (usually zero or one); bad frames are counted."""
        counters = self.counters
        counters.frames += 1
        key = (msg.arbitration_id, msg.is_extended_id)
        read = self._read.get(key)
        if read is None or msg.is_error_frame or msg.is_remote_frame:
            counters.unmapped += 1
            return []
        codec, channel = read
        if channel != msg.channel:
            if channel is not _NO_CHANNEL_YET:
                return self._other_channel(codec, channel, msg.channel)
            self._read[key] = (codec, msg.channel)
        data = msg.data
        if len(data) != codec.length:
            counters.undecodable += 1
            counters.count("wrong_dlc")
            return []
        try:
            values = codec.message.decode(data, decode_choices=False, allow_truncated=False)
        except Exception:  # noqa: BLE001 - cantools raises various errors for bad payloads
            if codec.multiplexer is not None and _selects_other(codec, data):
                return []
            counters.undecodable += 1
            counters.count("decode_error")
            return []
        t = float(msg.timestamp)
        physical: dict[str, float] = {}
        elsewhere: list[str] = []  # roles whose multiplexer selects other signals here
        for rs in codec.roles:
            raw = values.get(rs.signal)
            if raw is None and rs.multiplexed:
                elsewhere.append(rs.role)
                continue
            if not isinstance(raw, _NUMBER) or not math.isfinite(raw):
                counters.invalid += 1
                counters.count("not_a_number")
            elif rs.low <= raw <= rs.high:
                physical[rs.role] = float(raw) * rs.factor
            else:  # outside the range: invalid (contract section 3), with why in by_reason
                counters.invalid += 1
                sna = abs(raw - rs.not_available) <= rs.half_step
                counters.count(f"{'not_available' if sna else 'out_of_range'}:{rs.role}")
        return self._assemble(t, physical, codec, elsewhere)

    def _other_channel(self, codec: _FrameCodec, kept: object, other: object) -> list[Sample]:
        """Count a mapped ID's frame from a second channel of a multi-channel log or bus: a
        gateway's copy, or another bus's message under the same ID, never mixed in."""
        self.counters.other_channel += 1
        self.counters.count("other_channel")
        self.channel_conflicts.setdefault(codec.message.name, (kept, other))
        return []

    def _assemble(
        self, t: float, physical: dict[str, float], codec: _FrameCodec, elsewhere: list[str]
    ) -> list[Sample]:
        """Combine the physical values of one frame with the latest of others into samples
        (``elsewhere``: the mapped roles a multiplexer left out of this frame)."""
        out: list[Sample] = []
        for role in codec.dirs:
            if role in physical:
                self._dirs[role[-2:]] = physical[role]
        if codec.wheels:
            wheels = self._wheels
            if any(role not in physical and role not in elsewhere for role in codec.wheels):
                wheels.clear()
            else:
                carried = [role for role in codec.wheels if role in physical]
                for role in carried:
                    wheels[role[-2:]] = physical[role]
                if carried and len(wheels) == 4:
                    out.append(self._wheel_sample(t))
        if codec.yaw_dir and YAW_DIR_ROLE in physical:
            self._yaw_sign = -1.0 if physical[YAW_DIR_ROLE] == self._yaw_negative else 1.0
        for role in codec.status:  # before the readings: a quality qualifies its own frame
            if role in physical:
                self._status[role] = (t, physical[role])
        if codec.yaw and "yaw_rate" in physical:
            yaw = self._yaw_reading(t, physical["yaw_rate"])
            if yaw is not None:
                out.append(yaw)
        if codec.position:
            # a frame without a position leaves the pairing as it is: nothing to do
            fix = self._gnss(t, physical)
            if fix is not None:
                out.append(fix)
        return out

    def _yaw_reading(self, t: float, rate: float) -> YawRate | None:
        """The yaw-rate sample of a decoded ``rate``, signed by the latest ``yaw_rate_dir``;
        None, counted, while the latest ``yaw_rate_quality`` (from the second before) says
        it is not to be used, or before any sign has come."""
        if self._yaw_good and not self._usable(YAW_QUALITY_ROLE, self._yaw_good, t):
            self.counters.invalid += 1
            self.counters.count("bad_quality:yaw_rate")
            return None
        if self._yaw_negative is None:
            return YawRate(t, rate)
        if self._yaw_sign is None:
            self.counters.invalid += 1
            self.counters.count("no_sign:yaw_rate")
            return None
        return YawRate(t, self._yaw_sign * rate)

    def _wheel_sample(self, t: float) -> WheelSpeeds:
        w = self._wheels
        if self._dirs and self._backward is not None:
            sign = {k: -1.0 if self._dirs.get(k) == self._backward else 1.0 for k in w}
            return WheelSpeeds(
                t,
                w["fl"] * sign["fl"],
                w["fr"] * sign["fr"],
                w["rl"] * sign["rl"],
                w["rr"] * sign["rr"],
            )
        return WheelSpeeds(t, w["fl"], w["fr"], w["rl"], w["rr"])

    def _gnss(self, t: float, physical: dict[str, float]) -> GnssFix | None:
        """Pair latitude and longitude (same frame or within 0.1 s) and check the fix type,
        the hemispheres and the quality."""
        half = self._coordinate("gnss_lat", physical)
        if half is not None:
            self._lat = (t, *half)
        half = self._coordinate("gnss_lon", physical)
        if half is not None:
            self._lon = (t, *half)
        if self._lat is None or self._lon is None:
            return None
        (t_lat, lat, lat_signed), (t_lon, lon, lon_signed) = self._lat, self._lon
        if abs(t_lat - t_lon) > GNSS_PAIR_WINDOW_S:
            if t_lat < t_lon:
                self._lat = None
            else:
                self._lon = None
            return None
        self._lat = self._lon = None
        t_fix = max(t_lat, t_lon)
        fix_type = 3
        if self._has_fix_role:
            status = self._fresh("gnss_fix", t_fix)
            if status is None or status < MIN_FIX_TYPE:
                self.counters.gnss_no_fix += 1
                return None
            fix_type = int(status)
        if self._gnss_good and not self._usable(GNSS_QUALITY_ROLE, self._gnss_good, t_fix):
            self.counters.gnss_no_fix += 1
            self.counters.count("bad_quality:gnss")
            return None
        if self._hemispheres:
            signed_lat = self._signed("gnss_lat", lat, lat_signed, t_fix)
            signed_lon = self._signed("gnss_lon", lon, lon_signed, t_fix)
            if signed_lat is None or signed_lon is None:
                return None
            lat, lon = signed_lat, signed_lon
        return GnssFix(
            t_fix,
            lat,
            lon,
            fix_type=fix_type,
            hdop=self._fresh("gnss_hdop", t_fix),
            speed_mps=self._fresh("gnss_speed", t_fix),
            course_deg=self._fresh("gnss_course", t_fix),
        )

    def _coordinate(self, role: str, physical: dict[str, float]) -> tuple[float, bool] | None:
        """The coordinate of ``role`` in this frame and whether it carries its own sign: its
        one signal, or its parts added away from zero on the first part's side (degrees,
        then minutes); None if a part is missing (invalid, counted). A signal that cannot be
        negative (a magnitude beside its hemisphere) carries no sign, nor do whole degrees
        of 0."""
        first = physical.get(role)
        if first is None:
            return None
        signed = role in self._signed_roles and first != 0.0
        parts = self._parts.get(role)
        if not parts:
            return first, signed
        rest = 0.0
        for part in parts:
            value = physical.get(part)
            if value is None:
                return None
            rest += abs(value)
        return math.copysign(abs(first) + rest, first), signed

    def _signed(self, role: str, value: float, signed: bool, t: float) -> float | None:
        """``value`` on the side its mapped hemisphere (from the second before) says; None,
        counted, for a hemisphere missing or unnamed, or one that a ``signed`` value's own
        sign contradicts (whole degrees a degree or more from the equator or from Greenwich
        carry the sign too)."""
        sides = self._hemispheres.get(f"{role}_dir")
        if sides is None:
            return value
        negative, positive = sides
        raw = self._fresh(f"{role}_dir", t)
        if raw is None or not (raw in negative or positive is None or raw in positive):
            self.counters.invalid += 1
            self.counters.count(f"no_hemisphere:{role}")
            return None
        sign = -1.0 if raw in negative else 1.0
        if signed and value != 0.0 and math.copysign(1.0, value) != sign:
            self.counters.invalid += 1
            self.counters.count(f"hemisphere_disagrees:{role}")
            return None
        return math.copysign(value, sign)

    def _usable(self, role: str, good: frozenset[float], t: float) -> bool:
        """Whether the latest value of the quality ``role`` from the second before ``t`` is
        one of the ``good`` ones."""
        quality = self._fresh(role, t)
        return quality is not None and quality in good

    def _fresh(self, role: str, t: float) -> float | None:
        """The latest value of a status role from the second before ``t``."""
        entry = self._status.get(role)
        if entry is None or t - entry[0] > STATUS_AGE_S:
            return None
        return entry[1]


def _mapped_only(message: Any, roles: list[_RoleSignal]) -> Any:
    """A copy of ``message`` with only the mapped signals and the multiplexers that select
    them: faster to decode, and immune to the overlapping unmapped signals of real DBCs that
    cantools cannot unpack together."""
    names = {rs.signal for rs in roles}
    pending = list(names)
    while pending:  # a multiplexed signal needs its multiplexer, which may be one too
        mux = message.get_signal_by_name(pending.pop()).multiplexer_signal
        if mux is not None and mux not in names:
            names.add(mux)
            pending.append(mux)
    return cantools.database.can.Message(
        frame_id=message.frame_id,
        name=message.name,
        length=message.length,
        signals=[sig for sig in message.signals if sig.name in names],
        is_extended_frame=message.is_extended_frame,
        strict=False,
    )


def _multiplexer(message: Any) -> tuple[Any, frozenset[int]]:
    """A message reading ``message``'s (top-level) multiplexer alone, as a plain signal, and
    the multiplexer values its DBC defines; (None, empty) for a frame without one."""
    tree = message.signal_tree
    top = next((node for node in tree if isinstance(node, dict)), None)
    if top is None:
        return None, frozenset()
    [(name, branches)] = top.items()
    plain = copy.copy(message.get_signal_by_name(name))
    plain.is_multiplexer = False
    reader = cantools.database.can.Message(
        frame_id=message.frame_id,
        name=message.name,
        length=message.length,
        signals=[plain],
        is_extended_frame=message.is_extended_frame,
        strict=False,
    )
    return reader, frozenset(int(i) for i in branches)


def _selects_other(codec: _FrameCodec, data: bytes | bytearray) -> bool:
    """Whether a frame the mapped copy could not decode has a multiplexer value its DBC
    defines: then it carries other signals than the mapped ones, and nothing is wrong."""
    try:
        values = codec.multiplexer.decode(data, decode_choices=False)
    except Exception:  # noqa: BLE001 - as in decode(): a payload cantools cannot read
        return False
    return next(iter(values.values()), None) in codec.multiplexer_ids


def _find_message(
    config: Config, databases: list[tuple[Path, Any]], role: str, name: str
) -> tuple[Path, Any]:
    for path, db in databases:
        try:
            return path, db.get_message_by_name(name)
        except KeyError:
            continue
    searched = ", ".join(str(path) for path, _ in databases)
    raise ConfigError(
        f"{config.label}: [signals] {role}: no DBC has a message {name!r} (searched {searched})"
    )


def _factor(config: Config, role: str, signal: Any, path: Path, message: str) -> float:
    """Multiplier from the signal's physical value to SI (rad/s for wheels and yaw)."""
    if role in WHEEL_ROLES:
        unit = config.units.wheel or signal.unit or ""
        canonical = WHEEL_UNITS.get(normalise_unit(unit))
        if canonical is None:
            raise _unit_error(config, path, message, signal, unit, "wheel")
        radius = config.vehicle.wheel_radius_m
        return {
            "rad/s": 1.0,
            "rpm": 2 * math.pi / 60,
            "km/h": 1 / 3.6 / radius,
            "m/s": 1 / radius,
            "mph": MPH_TO_MPS / radius,
        }[canonical]
    if role == "yaw_rate":
        unit = config.units.yaw_rate or signal.unit or ""
        canonical = YAW_UNITS.get(normalise_unit(unit))
        if canonical is None:
            raise _unit_error(config, path, message, signal, unit, "yaw_rate")
        base = 1.0 if canonical == "rad/s" else math.pi / 180
        return base * config.units.yaw_rate_sign
    if role.partition("+")[0] in COORDINATE_ROLES:
        return _COORDINATE_UNITS.get(normalise_unit(signal.unit or ""), 1.0)
    if role == "gnss_speed":
        unit = normalise_unit(signal.unit or "m/s")
        if unit not in _GNSS_SPEED_UNITS:
            raise _unit_error(config, path, message, signal, signal.unit, "gnss speed")
        return _GNSS_SPEED_UNITS[unit]
    return 1.0


def _unit_error(
    config: Config, path: Path, message: str, signal: Any, unit: str, key: str
) -> ConfigError:
    shown = f"unit {unit!r}" if unit else "no unit"
    return ConfigError(
        f"{config.label}: {message}.{signal.name} in {path} has {shown}; "
        f"set [units] {key} to one this decoder knows"
    )


#: Words of a value table's names that mean a wheel rolls backwards (German: Volkswagen's).
_BACKWARD_WORDS: Final = ("backward", "reverse", "rueckwaert", "rückwärt")
#: ... and that a sign signal says negative.
_NEGATIVE_WORDS: Final = ("neg", "minus")
#: Words of a quality signal's value names that say usable (German: gueltig), and words that
#: deny it ("Not_Valid", "No_Data_Exists", "ungueltig").
_GOOD_WORDS: Final = frozenset({"ok", "good", "valid", "gueltig", "normal", "actual"})
_DENYING_WORDS: Final = frozenset({"not", "no", "un", "in", "invalid", "ungueltig"})


def _named_value(signal: Any, words: tuple[str, ...]) -> float | None:
    """The first value of ``signal``'s DBC value table whose name holds one of ``words``."""
    for value, name in (signal.choices or {}).items():
        if any(word in str(name).lower() for word in words):
            return float(value)
    return None


def _backward_value(config: Config, role: str, signal: Any) -> float:
    """The raw value meaning 'backwards', from the DBC's value table when not configured."""
    value = _named_value(signal, _BACKWARD_WORDS)
    if value is not None:
        return value
    raise ConfigError(
        f"{config.label}: [units] wheel_dir_backward: needed for {role} "
        f"({signal.name} has no 'Backward' value in its DBC value table)"
    )


def _negative_value(config: Config, signal: Any) -> float:
    """The raw ``yaw_rate_dir`` value meaning a negative yaw rate: configured, else the DBC's
    value table's negative name, else 1 for a one-bit sign (as every sign bit means it)."""
    if config.units.yaw_rate_dir_negative is not None:
        return config.units.yaw_rate_dir_negative
    value = _named_value(signal, _NEGATIVE_WORDS)
    if value is not None:
        return value
    if signal.length == 1:
        return 1.0
    raise ConfigError(
        f"{config.label}: [units] yaw_rate_dir_negative: needed for {YAW_DIR_ROLE} "
        f"({signal.name} is {signal.length} bits, with no negative value in its DBC value table)"
    )


def _good_values(
    config: Config, signal: Any, role: str, configured: tuple[float, ...] | None
) -> frozenset[float]:
    """The values of a quality ``role`` meaning usable: ``configured`` (``[units]
    {role}_good``), else the DBC value table's names that say so (Ford's ``3 "OK"``,
    ``0 "Actual_Postition"``)."""
    if configured is not None:
        return frozenset(configured)
    good = set()
    for value, name in (signal.choices or {}).items():
        words = set(re.split(r"[^a-z]+", str(name).lower()))
        if words & _GOOD_WORDS and not words & _DENYING_WORDS:
            good.add(float(value))
    if not good:
        raise ConfigError(
            f"{config.label}: [units] {role}_good: needed for {role} "
            f"({signal.name} has no value named OK or valid in its DBC value table)"
        )
    return frozenset(good)


def _hemisphere_values(
    config: Config, role: str, signal: Any
) -> tuple[frozenset[float], frozenset[float] | None]:
    """A hemisphere signal's raw values for south (west) and for north (east): the value
    configured as negative (every other one then positive), else the value table's names
    (its other values, Ford's "Invalid" and "Fault", are no hemisphere)."""
    configured = (
        config.units.gnss_lat_dir_negative
        if role == "gnss_lat_dir"
        else config.units.gnss_lon_dir_negative
    )
    if configured is not None:
        return frozenset({configured}), None
    negative_words, positive_words = _HEMISPHERE_WORDS[role]
    sides: tuple[set[float], set[float]] = (set(), set())
    for value, name in (signal.choices or {}).items():
        if re.fullmatch(r"[\W_]*n[\W_]*a[\W_]*", str(name).lower()):
            continue  # "N/A" is no north
        words = [w for w in re.split(r"[^a-zäöü]+", str(name).lower()) if w]
        for side, prefixes in zip(sides, (negative_words, positive_words), strict=True):
            if any(w == p or (len(p) > 1 and w.startswith(p)) for w in words for p in prefixes):
                side.add(float(value))
    negative, positive = sides
    if not negative or not positive or negative & positive:
        sides_named = {"gnss_lat_dir": "south and north", "gnss_lon_dir": "west and east"}
        raise ConfigError(
            f"{config.label}: [units] {role}_negative: needed for {role} ({signal.name} "
            f"has no value table naming both {sides_named[role]})"
        )
    return frozenset(negative), frozenset(positive)
