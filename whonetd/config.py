"""The config file (TOML) as typed, validated records.

Every path in the file is relative to the file itself. Validation errors raise
:class:`~whonetd.errors.ConfigError` with a message that names the file and the key,
e.g. ``whonetd.toml: [signals] wheel_fl: expected "MESSAGE.SIGNAL", got "speed"``.
Whether a mapped signal exists in the DBC is checked where the DBC is loaded
(:mod:`whonetd.core.signals`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any, Final

from whonetd.errors import ConfigError
from whonetd.shell.address import gpsd_address, loopback_address

SYSTEM_CONFIG: Final = Path("/etc/whonetd/whonetd.toml")

WHEEL_ROLES: Final = ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
DIR_ROLES: Final = ("wheel_dir_fl", "wheel_dir_fr", "wheel_dir_rl", "wheel_dir_rr")
#: Latitude and longitude: each one signal, or the parts of one message that add up to it
#: (degrees, then minutes and decimal minutes: Ford's ``APIMGPS_Data_Nav_1_FD1``).
COORDINATE_ROLES: Final = ("gnss_lat", "gnss_lon")
#: Their hemispheres, for a coordinate whose degrees cannot carry the sign of a position
#: within a degree of the equator or of Greenwich (Ford's ``GpsHsphLattSth_D_Actl``).
HEMISPHERE_ROLES: Final = ("gnss_lat_dir", "gnss_lon_dir")
#: Whether a position is the receiver's own, for a sender that also sends inferred ones
#: (Ford's ``GPS_Actual_vs_Infer_pos``: the head unit's dead reckoning, not GNSS).
GNSS_QUALITY_ROLE: Final = "gnss_quality"
#: ``[gnss] sigma_m`` bounds (m): finer than any receiver, coarser than any use.
GNSS_SIGMA_RANGE_M: Final = (0.1, 100.0)
#: Most parts a coordinate may be given in.
MAX_COORDINATE_PARTS: Final = 4
GNSS_ROLES: Final = (
    *COORDINATE_ROLES,
    "gnss_fix",
    "gnss_hdop",
    "gnss_speed",
    "gnss_course",
    *HEMISPHERE_ROLES,
    GNSS_QUALITY_ROLE,
)
#: The yaw rate's sign, for DBCs that send its magnitude and a sign bit apart (Volkswagen's
#: ``ESP_02``: ``ESP_Gierrate`` and ``ESP_VZ_Gierrate``, "Vorzeichen", 1 = negative).
YAW_DIR_ROLE: Final = "yaw_rate_dir"
#: Whether the yaw rate may be used, for DBCs that qualify it (Ford's ``VehYawWActl_D_Qf``,
#: 3 = "OK"; Volkswagen's ``ESP_QBit_Gierrate``, 1 = a substitute value).
YAW_QUALITY_ROLE: Final = "yaw_rate_quality"
ROLES: Final = (
    *WHEEL_ROLES,
    "yaw_rate",
    *GNSS_ROLES,
    *DIR_ROLES,
    YAW_DIR_ROLE,
    YAW_QUALITY_ROLE,
)

#: Unit spellings (lower case, spaces removed) -> canonical unit.
WHEEL_UNITS: Final = {
    **dict.fromkeys(
        ("rad/s", "rad/sec", "radians/second", "radians/s", "radian/s", "radians/sec", "rads"),
        "rad/s",
    ),
    # Volkswagen's matrices spell units as truncated words: "Unit_MinutInver" is 1/min
    **dict.fromkeys(("rpm", "1/min", "rev/min", "u/min", "revs/min", "unit_minutinver"), "rpm"),
    **dict.fromkeys(
        (
            "km/h",
            "kph",
            "km/hr",
            "kmh",
            "kmph",
            "km/hour",
            "kilometers/hour",
            "unit_kilometerperhour",
        ),
        "km/h",
    ),
    **dict.fromkeys(
        ("m/s", "mps", "m/sec", "meters/second", "metres/second", "m/s1", "unit_meterpersecon"),
        "m/s",
    ),
    **dict.fromkeys(("mph", "mi/h", "miles/hour", "mi/hr"), "mph"),
}
YAW_UNITS: Final = {
    **dict.fromkeys(("rad/s", "rad/sec", "radians/second", "radians/s", "radian/s"), "rad/s"),
    **dict.fromkeys(
        (
            "deg/s",
            "deg/sec",
            "degrees/second",
            "degrees/s",
            "degree/s",
            "°/s",
            "dps",
            "degs/s",
            "unit_degreofarcpersecon",
        ),
        "deg/s",
    ),
}
GNSS_SOURCES: Final = ("can", "gpsd", "nmea", "none")
#: Ranges of the numeric keys: what a road car can have, not what a typo gives.
WHEEL_RADIUS_RANGE_M: Final = (0.05, 2.0)
TRACK_WIDTH_RANGE_M: Final = (0.3, 5.0)
WHEELBASE_RANGE_M: Final = (0.5, 10.0)
ODOMETRY_AXLES: Final = ("rear", "front")
ANTENNA_RANGE_M: Final = (-20.0, 20.0)
#: The contract's publishing rates: below 1 Hz the tick would starve the watchdog.
RATE_RANGE_HZ: Final = (1.0, 50.0)
MAX_BITRATE: Final = 10_000_000
MAX_BAUD: Final = 4_000_000
#: Socket clients served at once; more are refused, so idle connections cannot use up
#: the daemon's file descriptors (the unit's LimitNOFILE leaves room above this).
DEFAULT_MAX_CLIENTS: Final = 128
MAX_CLIENTS: Final = 4096


def normalise_unit(text: str) -> str:
    """Fold a unit string for lookup: lower case, no white space."""
    return "".join(text.split()).lower()


@dataclass(frozen=True)
class CanConfig:
    """Where frames come from and how to decode them."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None
    dbc: tuple[Path, ...] = ()
    #: Receive CAN FD frames (SocketCAN delivers only classic ones otherwise); None: on
    #: exactly when a mapped frame is longer than 8 bytes.
    fd: bool | None = None


@dataclass(frozen=True)
class UnitsConfig:
    """Unit overrides; ``None`` means the DBC signal's own unit string."""

    wheel: str | None = None
    yaw_rate: str | None = None
    yaw_rate_sign: int = 1
    wheel_dir_backward: float | None = None
    yaw_rate_dir_negative: float | None = None  # raw value of yaw_rate_dir meaning negative
    yaw_rate_quality_good: tuple[float, ...] | None = None  # yaw_rate_quality values: usable
    gnss_lat_dir_negative: float | None = None  # raw value of gnss_lat_dir meaning south
    gnss_lon_dir_negative: float | None = None  # raw value of gnss_lon_dir meaning west
    gnss_quality_good: tuple[float, ...] | None = None  # gnss_quality values: a receiver's fix


@dataclass(frozen=True)
class VehicleConfig:
    """Geometry of the car: nominal rolling radius and track in metres."""

    wheel_radius_m: float = 0.30
    track_width_m: float = 1.47
    antenna_forward_m: float = 0.0
    odometry_axle: str = "rear"  # rear | front: the free-rolling axle of a rear-driven car
    wheelbase_m: float | None = None  # needed with odometry_axle = "front"


@dataclass(frozen=True)
class GnssConfig:
    """Where GNSS comes from: the CAN bus, a gpsd, an NMEA serial device, or nowhere."""

    source: str = "can"
    gpsd: str = "127.0.0.1:2947"
    nmea: str | None = None
    nmea_baud: int = 9600
    #: m, 1-sigma per axis of the receiver's position error, for one whose HDOP claims more
    #: than it gives (a head unit's map-matched position); None: from each fix's HDOP
    sigma_m: float | None = None
    #: the receiver to follow among gpsd's (its device path); None: the first with a fix
    device: str | None = None


@dataclass(frozen=True)
class OutputConfig:
    """Where fixes go: Unix socket, optional loopback TCP, publishing rate."""

    socket: Path | None = None
    rate_hz: float = 10.0
    tcp: str | None = None
    max_clients: int = DEFAULT_MAX_CLIENTS


@dataclass(frozen=True)
class RecordConfig:
    """Recording the drive as training logs: on when ``dir`` is set (``--record`` or the file).

    Files rotate at ``file_mb`` megabytes or ``file_s`` seconds of frame time; the oldest are
    deleted once the directory holds more than ``budget_mb``.
    """

    dir: Path | None = None
    all_frames: bool = False
    file_mb: float = 64.0
    file_s: float = 3600.0
    budget_mb: float = 4096.0


@dataclass(frozen=True)
class Config:
    """The whole validated config. ``path`` is the file it came from (for messages)."""

    path: Path | None = None
    can: CanConfig = field(default_factory=CanConfig)
    signals: dict[str, tuple[str, str]] = field(default_factory=dict)
    #: gnss_lat/gnss_lon -> the signals added to the one in ``signals`` (minutes, ...)
    coordinate_parts: dict[str, tuple[str, ...]] = field(default_factory=dict)
    units: UnitsConfig = field(default_factory=UnitsConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    calibrate: bool = True
    gnss: GnssConfig = field(default_factory=GnssConfig)
    model: Path | None = None
    output: OutputConfig = field(default_factory=OutputConfig)
    state: Path | None = None
    record: RecordConfig = field(default_factory=RecordConfig)

    @property
    def label(self) -> str:
        """How messages name this config: its path, or "config" when built in code."""
        return str(self.path) if self.path else "config"

    def with_changes(self, **changes: Any) -> Config:
        """A copy with some top-level fields replaced (command-line overrides)."""
        return replace(self, **changes)

    def without_can_gnss(self) -> Config:
        """A copy mapping no GNSS on the bus (its GNSS comes from gpsd, NMEA or nowhere)."""
        signals = {role: sig for role, sig in self.signals.items() if role not in GNSS_ROLES}
        return replace(self, signals=signals, coordinate_parts={})


def packaged_config_path() -> Path:
    """The default config shipped inside the package (reference layout, shipped model)."""
    return Path(str(resources.files("whonetd") / "data" / "whonetd.toml"))


def default_config_path() -> Path:
    """``/etc/whonetd/whonetd.toml`` when it exists, else the packaged default."""
    return SYSTEM_CONFIG if SYSTEM_CONFIG.is_file() else packaged_config_path()


def load_config(path: Path) -> Config:
    """Read and validate a config file; every fault is a :class:`ConfigError`."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read config: {err}") from None
    return parse_config(text, path)


class _Table:
    """One TOML table being validated: typed getters that name file, table and key on error."""

    def __init__(self, path: Path, name: str, data: Any, known: tuple[str, ...]) -> None:
        self.path, self.name = path, name
        if not isinstance(data, dict):
            self.fail("", "expected a table")
        self.data: dict[str, Any] = data
        kind = "key" if name else "table"
        for key in data:
            if key not in known:
                self.fail(key, f"unknown {kind} (expected one of: {', '.join(known)})")

    def fail(self, key: str, message: str) -> None:
        where = f"[{self.name}] {key}".rstrip() if self.name else f"[{key}]"
        raise ConfigError(f"{self.path}: {where}: {message}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any) -> Any:
        if key not in self.data:
            return default
        value = self.data[key]
        if isinstance(value, bool) and kind is not bool:
            self.fail(key, f"expected {_kind_name(kind)}, got {value!r}")
        if kind is float and isinstance(value, int):
            value = float(value)
        if not isinstance(value, kind):
            self.fail(key, f"expected {_kind_name(kind)}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            self.fail(key, f"must be a finite number, got {value!r}")
        return value

    def positive(self, key: str, default: float) -> float:
        """A finite number > 0."""
        value = self.get(key, float, default)
        if not value > 0:
            self.fail(key, f"must be > 0, got {value!r}")
        return value

    def number(self, key: str, default: float, low: float, high: float) -> float:
        """A finite number in ``[low, high]``."""
        value = self.get(key, float, default)
        if not low <= value <= high:
            self.fail(key, f"must be from {low:g} to {high:g}, got {value!r}")
        return value

    def integer(self, key: str, default: int, low: int, high: int) -> int:
        """An integer in ``[low, high]``."""
        value = self.get(key, int, default)
        if not low <= value <= high:
            self.fail(key, f"must be from {low} to {high}, got {value!r}")
        return value

    def file(self, key: str, value: str, must_exist: bool = True) -> Path:
        resolved = (self.path.parent / value).resolve()
        if must_exist and not resolved.is_file():
            self.fail(key, f"no such file: {resolved}")
        return resolved


def _kind_name(kind: type | tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(names.get(k, k.__name__) for k in kinds)


_SECTIONS: Final = (
    "can",
    "signals",
    "units",
    "vehicle",
    "fusion",
    "gnss",
    "model",
    "output",
    "state",
    "record",
)


def parse_config(text: str, path: Path) -> Config:
    """Validate the TOML text of the config at ``path`` (used to resolve relative paths)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    _Table(path, "", data, _SECTIONS)  # the top level: only known tables

    can_t = _Table(
        path, "can", data.get("can", {}), ("interface", "channel", "bitrate", "dbc", "fd")
    )
    dbc_value = can_t.get("dbc", (list, str), [])
    dbc_list = [dbc_value] if isinstance(dbc_value, str) else dbc_value
    if not all(isinstance(item, str) for item in dbc_list):
        can_t.fail("dbc", "expected a list of file names")
    bitrate = can_t.integer("bitrate", 0, 1, MAX_BITRATE) if "bitrate" in can_t.data else None
    can = CanConfig(
        interface=can_t.get("interface", str, "socketcan"),
        channel=str(can_t.get("channel", (str, int), "can0")),
        bitrate=bitrate,
        dbc=tuple(can_t.file("dbc", item) for item in dbc_list),
        fd=can_t.get("fd", bool, None),
    )

    signals, parts = _parse_signals(_Table(path, "signals", data.get("signals", {}), ROLES))
    unit_keys = tuple(f.name for f in fields(UnitsConfig))  # every key is a field
    units = _parse_units(_Table(path, "units", data.get("units", {}), unit_keys))

    veh_t = _Table(
        path,
        "vehicle",
        data.get("vehicle", {}),
        ("wheel_radius_m", "track_width_m", "antenna_forward_m", "odometry_axle", "wheelbase_m"),
    )
    axle = veh_t.get("odometry_axle", str, "rear")
    if axle not in ODOMETRY_AXLES:
        veh_t.fail("odometry_axle", f"must be one of {', '.join(ODOMETRY_AXLES)}, got {axle!r}")
    wheelbase = (
        veh_t.number("wheelbase_m", 2.5, *WHEELBASE_RANGE_M)
        if "wheelbase_m" in veh_t.data
        else None
    )
    if axle == "front" and wheelbase is None:
        veh_t.fail("odometry_axle", 'odometry_axle = "front" needs wheelbase_m')
    vehicle = VehicleConfig(
        wheel_radius_m=veh_t.number("wheel_radius_m", 0.30, *WHEEL_RADIUS_RANGE_M),
        track_width_m=veh_t.number("track_width_m", 1.47, *TRACK_WIDTH_RANGE_M),
        antenna_forward_m=veh_t.number("antenna_forward_m", 0.0, *ANTENNA_RANGE_M),
        odometry_axle=axle,
        wheelbase_m=wheelbase,
    )

    fusion_t = _Table(path, "fusion", data.get("fusion", {}), ("calibrate",))
    calibrate = fusion_t.get("calibrate", bool, True)

    gnss_keys = ("source", "gpsd", "nmea", "nmea_baud", "sigma_m", "device")
    gnss_t = _Table(path, "gnss", data.get("gnss", {}), gnss_keys)
    source = gnss_t.get("source", str, "can")
    if source not in GNSS_SOURCES:
        gnss_t.fail("source", f"expected one of {', '.join(GNSS_SOURCES)}, got {source!r}")
    nmea = gnss_t.get("nmea", str, None)
    if source == "nmea" and not nmea:
        gnss_t.fail("nmea", 'source = "nmea" needs the serial device, e.g. "/dev/ttyACM0"')
    gpsd = gnss_t.get("gpsd", str, "127.0.0.1:2947")
    try:
        gpsd_address(gpsd)
    except ValueError as err:
        gnss_t.fail("gpsd", f"{gpsd!r}: {err}")
    device = gnss_t.get("device", str, None)
    if device is not None and source != "gpsd":
        gnss_t.fail("device", 'names one of gpsd\'s receivers: only with source = "gpsd"')
    gnss = GnssConfig(
        source=source,
        device=device,
        gpsd=gpsd,
        nmea=nmea,
        nmea_baud=gnss_t.integer("nmea_baud", 9600, 1, MAX_BAUD),
        sigma_m=(
            gnss_t.number("sigma_m", 1.0, *GNSS_SIGMA_RANGE_M) if "sigma_m" in gnss_t.data else None
        ),
    )
    if source == "can" and signals and not {"gnss_lat", "gnss_lon"} <= signals.keys():
        gnss = replace(gnss, source="none")

    model_t = _Table(path, "model", data.get("model", {}), ("path",))
    model_value = model_t.get("path", str, "none")
    model = None if model_value == "none" else model_t.file("path", model_value, must_exist=False)

    out_t = _Table(
        path, "output", data.get("output", {}), ("socket", "rate_hz", "tcp", "max_clients")
    )
    socket_value = out_t.get("socket", str, None)
    output = OutputConfig(
        socket=out_t.file("socket", socket_value, must_exist=False) if socket_value else None,
        rate_hz=out_t.number("rate_hz", 10.0, *RATE_RANGE_HZ),
        tcp=out_t.get("tcp", str, None),
        max_clients=out_t.integer("max_clients", DEFAULT_MAX_CLIENTS, 1, MAX_CLIENTS),
    )
    if output.tcp is not None:
        try:
            loopback_address(output.tcp)
        except ValueError as err:
            out_t.fail("tcp", f"{output.tcp!r}: {err}")

    state_t = _Table(path, "state", data.get("state", {}), ("path",))
    state_value = state_t.get("path", str, None)
    state = state_t.file("path", state_value, must_exist=False) if state_value else None
    if state is not None and state.is_dir():
        state_t.fail("path", f"{state} is a directory; name the state file in it")

    record = _parse_record(
        _Table(
            path,
            "record",
            data.get("record", {}),
            ("dir", "all_frames", "file_mb", "file_s", "budget_mb"),
        )
    )

    return Config(
        path=path,
        can=can,
        signals=signals,
        coordinate_parts=parts,
        units=units,
        vehicle=vehicle,
        calibrate=calibrate,
        gnss=gnss,
        model=model,
        output=output,
        state=state,
        record=record,
    )


def _parse_record(table: _Table) -> RecordConfig:
    """``[record]``: directory (relative to the file), frame choice, rotation and budget."""
    dir_value = table.get("dir", str, None)
    record = RecordConfig(
        dir=(table.path.parent / dir_value).resolve() if dir_value else None,
        all_frames=table.get("all_frames", bool, False),
        file_mb=table.positive("file_mb", 64.0),
        file_s=table.positive("file_s", 3600.0),
        budget_mb=table.positive("budget_mb", 4096.0),
    )
    if record.file_mb > record.budget_mb:
        table.fail(
            "file_mb", f"must be at most budget_mb ({record.budget_mb:g}), got {record.file_mb:g}"
        )
    return record


def _parse_signals(
    table: _Table,
) -> tuple[dict[str, tuple[str, str]], dict[str, tuple[str, ...]]]:
    """Role -> (message, signal), and the further signals of a coordinate given in parts;
    the four wheels are required, lat/lon go together."""
    signals: dict[str, tuple[str, str]] = {}
    parts: dict[str, tuple[str, ...]] = {}
    for role in ROLES:
        kinds = (str, list) if role in COORDINATE_ROLES else str
        value = table.get(role, kinds, None)
        if value is None:
            continue
        names = [_signal_name(table, role, item) for item in _as_list(table, role, value)]
        signals[role] = names[0]
        if len(names) > 1:
            if any(message != names[0][0] for message, _ in names):
                table.fail(role, "the parts of a coordinate must be signals of one message")
            parts[role] = tuple(signal for _, signal in names[1:])
    for role in WHEEL_ROLES:
        if role not in signals:
            table.fail(role, "missing: the four wheel speeds are required")
    if ("gnss_lat" in signals) != ("gnss_lon" in signals):
        missing = "gnss_lon" if "gnss_lat" in signals else "gnss_lat"
        table.fail(missing, "missing: gnss_lat and gnss_lon go together")
    dirs = [role for role in DIR_ROLES if role in signals]
    if dirs and len(dirs) != len(DIR_ROLES):
        absent = next(role for role in DIR_ROLES if role not in signals)
        table.fail(absent, "missing: give a direction signal for all four wheels or none")
    if YAW_DIR_ROLE in signals and "yaw_rate" not in signals:
        table.fail(YAW_DIR_ROLE, "a sign for no yaw rate: map yaw_rate (its magnitude) too")
    if YAW_QUALITY_ROLE in signals and "yaw_rate" not in signals:
        table.fail(YAW_QUALITY_ROLE, "a quality for no yaw rate: map yaw_rate too")
    for role in (*HEMISPHERE_ROLES, GNSS_QUALITY_ROLE):
        if role in signals and "gnss_lat" not in signals:
            table.fail(role, "no position to go with: map gnss_lat and gnss_lon too")
    return signals, parts


def _as_list(table: _Table, role: str, value: str | list[Any]) -> list[Any]:
    """A role's one signal, or a coordinate's parts (1 to MAX_COORDINATE_PARTS of them)."""
    if isinstance(value, str):
        return [value]
    if not 1 <= len(value) <= MAX_COORDINATE_PARTS:
        table.fail(
            role,
            f'expected 1 to {MAX_COORDINATE_PARTS} "MESSAGE.SIGNAL" parts, got {len(value)}',
        )
    return value


def _signal_name(table: _Table, role: str, value: object) -> tuple[str, str]:
    """``"MESSAGE.SIGNAL"`` split in two, or the role's error."""
    text = value if isinstance(value, str) else ""
    message, dot, signal = text.partition(".")
    if not dot or not message or not signal or "." in signal:
        table.fail(role, f'expected "MESSAGE.SIGNAL", got {value!r}')
    return message, signal


def _parse_units(table: _Table) -> UnitsConfig:
    """Unit overrides, checked against the spellings we can convert."""
    wheel = table.get("wheel", str, None)
    if wheel is not None and normalise_unit(wheel) not in WHEEL_UNITS:
        table.fail("wheel", f"unknown unit {wheel!r} (expected rad/s, rpm, km/h, m/s or mph)")
    yaw = table.get("yaw_rate", str, None)
    if yaw is not None and normalise_unit(yaw) not in YAW_UNITS:
        table.fail("yaw_rate", f"unknown unit {yaw!r} (expected rad/s or deg/s)")
    sign = table.get("yaw_rate_sign", int, 1)
    if sign not in (1, -1):
        table.fail("yaw_rate_sign", f"expected 1 or -1, got {sign}")
    backward = table.get("wheel_dir_backward", float, None)  # finite (checked by get)
    negative = table.get("yaw_rate_dir_negative", float, None)
    return UnitsConfig(
        wheel=wheel,
        yaw_rate=yaw,
        yaw_rate_sign=sign,
        wheel_dir_backward=backward,
        yaw_rate_dir_negative=negative,
        yaw_rate_quality_good=_numbers(table, "yaw_rate_quality_good"),
        gnss_lat_dir_negative=table.get("gnss_lat_dir_negative", float, None),
        gnss_lon_dir_negative=table.get("gnss_lon_dir_negative", float, None),
        gnss_quality_good=_numbers(table, "gnss_quality_good"),
    )


def _numbers(table: _Table, key: str) -> tuple[float, ...] | None:
    """A non-empty list of finite numbers (raw values of a signal), or None."""
    values = table.get(key, list, None)
    if values is None:
        return None
    if not values or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        table.fail(key, f"expected a list of numbers, got {values!r}")
    return tuple(float(v) for v in values)
