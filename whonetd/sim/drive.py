"""One synthetic drive: parameters drawn from a seed, physics, sensors, frames and truth.

``simulate(scenario, duration_s, seed, **overrides)`` is pure (no I/O); ``write_drive``
writes the .asc log and the ground-truth .csv beside it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from pyproj import Geod, Transformer

from whonetd.sim import asc, routes, sensors, vehicle
from whonetd.sim.routes import DT_S, SURFACES

TRUTH_COLUMNS: Final = ("t", "lat", "lon", "track_deg", "speed_mps", "distance_m")
TRUTH_PERIOD_S: Final = 0.1
YAW_OFFSET_S: Final = 0.0011  # YAW_RATE follows WHEEL_SPEEDS from the same module
GNSS_OFFSET_S: Final = 0.0065  # GNSS_STATUS goes out 6.5 ms after its fix epoch
POSITION_AFTER_S: Final = 0.0003  # GNSS_POSITION right after GNSS_STATUS

FRICTION_RANGE: Final = {0: (0.85, 1.0), 1: (0.45, 0.7), 2: (0.45, 0.6), 3: (0.35, 0.55)}
"""Peak friction coefficient per surface (dry, wet, gravel, dirt): Wong, *Theory of Ground
Vehicles*, table 1.3 (asphalt dry 0.8-0.9+, wet 0.5-0.7; gravel 0.6; earth road 0.55-0.68
dry, lower loose or damp)."""

_GEOD: Final = Geod(ellps="WGS84")
_EPOCH_2024: Final = 1704067200  # 2024-01-01T00:00:00Z


@dataclass(frozen=True)
class DriveParams:
    """Everything that varies from drive to drive; each is an override of ``simulate``.

    ``pressure_class`` A-E (see :data:`vehicle.PRESSURE_CLASSES`); ``tread_mm`` front and
    rear tread depth; ``ideal_tyres`` makes every rolling radius exactly nominal (0.300 m)
    with no speed or load effect; ``radius_effects`` switches speed growth and load transfer;
    ``slip`` switches all longitudinal slip (traction, braking, ABS, surface texture),
    ``texture`` the surface texture's random slip alone; ``sideslip`` the rear axle's
    lateral slip in corners (:func:`vehicle.rear_slip_angle_rad`); ``ideal_wheel_sensors`` replaces
    the tone-ring sensors by each wheel's exact mean angular speed per frame;
    ``surface`` forces one surface for the whole drive (else the weather decides: ``wet``
    is the base surface of a wet drive, loose patches appear on country roads);
    ``gnss_receiver`` names a receiver of :data:`sensors.RECEIVERS` (``legacy``: the
    original 10 Hz one of ``gnss_sigma_m``); ``sensor_noise`` switches the random sensor
    errors (pitch error, gyro drift and noise, accelerometer and GNSS noise; biases stay as
    set); ``start_epoch_s`` the UTC time of the first frame, ``lat0``/``lon0`` the start,
    ``heading0_deg`` the initial track; ``vehicle`` the car (a name in
    :data:`vehicle.CARS`), ``payload_kg`` its load; ``yaw_lsb_deg_s`` the gyro's resolution
    on the bus (0: the reference layout's 0.0001 rad/s alone; Toyota's 10-bit
    ``KINEMATICS.YAW_RATE`` is 0.244 deg/s).
    """

    pressure_class: str = "C"
    pressure_spread_bar: float = 0.03
    tread_mm: tuple[float, float] = (6.0, 6.0)
    ideal_tyres: bool = False
    radius_effects: bool = True
    slip: bool = True
    texture: bool = True
    sideslip: bool = True
    surface: str | None = None
    wet: bool = False
    friction: dict[str, float] = field(default_factory=dict)
    sensor_noise: bool = True
    ideal_wheel_sensors: bool = False
    yaw_bias_deg_s: float = 0.0
    yaw_scale_error: float = 0.0
    dropout_speed_mps: float = 0.7
    antenna_forward_m: float = 1.2
    gnss_sigma_m: float = 2.0
    gnss_receiver: str = "legacy"
    start_epoch_s: int = _EPOCH_2024
    lat0: float = 52.4068
    lon0: float = -1.5197
    heading0_deg: float = 0.0
    vehicle: str = "hatchback"
    payload_kg: float = 0.0
    yaw_lsb_deg_s: float = 0.0


def draw_params(
    rng: np.random.Generator, scenario: str, car: vehicle.Car = vehicle.HATCHBACK
) -> DriveParams:
    """Draw a drive's parameters: tyres, weather, sensor errors, start time and place, load.

    The load is drawn last, and only for a car with a payload range, so the hatchback's
    draws are those of a corpus made before there were other cars.
    """
    pclass = str(rng.choice(list(vehicle.PRESSURE_CLASSES)))
    rear = float(rng.uniform(4.5, 7.5))
    front = float(max(rear - rng.uniform(0.0, 1.5), 2.0))  # driven fronts wear faster
    wet = scenario == "wet_road" or bool(rng.random() < 0.25)
    friction = {s: float(rng.uniform(*FRICTION_RANGE[i])) for i, s in enumerate(SURFACES)}
    day = int(rng.integers(0, 3 * 365))
    second = int(rng.integers(6 * 3600, 21 * 3600))
    return DriveParams(
        pressure_class=pclass,
        tread_mm=(front, rear),
        wet=wet,
        friction=friction,
        yaw_bias_deg_s=float(np.clip(rng.normal(0.0, 0.25), -0.6, 0.6)),
        yaw_scale_error=float(rng.uniform(-0.01, 0.01)),
        dropout_speed_mps=float(rng.uniform(*car.dropout_speed_mps)),
        start_epoch_s=_EPOCH_2024 + day * 86400 + second,
        lat0=float(rng.uniform(52.35, 52.47)),  # Coventry and around
        lon0=float(rng.uniform(-1.62, -1.40)),
        heading0_deg=float(rng.uniform(0.0, 360.0)),
        vehicle=car.name,
        payload_kg=float(rng.uniform(*car.payload_kg)) if car.payload_kg[1] > 0 else 0.0,
    )


@dataclass
class Drive:
    """A simulated drive: its frames, its ground truth and what made them.

    ``truth`` holds :data:`TRUTH_COLUMNS` at 10 Hz (t from the first frame, rear-axle centre);
    ``motion`` the true state at 100 Hz; ``params`` the drive's parameters; ``info`` the
    derived numbers a manifest records (radii, friction, biases, distance); ``gnss`` the
    fixes with their receiver error (epochs in s from the first frame), so a score can
    take the receiver's slow error out; ``yaw_bias`` the gyro's bias as it drifts.
    """

    scenario: str
    seed: int
    duration_s: float
    params: DriveParams
    frames: asc.Frames
    truth: dict[str, np.ndarray]
    motion: vehicle.Motion
    info: dict[str, Any]
    gnss: sensors.GnssTrack | None = None
    #: (times s, rad/s): the gyro's whole bias at each yaw-rate reading, the set bias, its
    #: slow drift and the Earth's rate: what a filter's yaw-rate bias should track
    yaw_bias: tuple[np.ndarray, np.ndarray] | None = None

    def predicted_physics_distance_m(self) -> float:
        """Signed distance the physics model would get from the true (unquantised) rear wheels.

        ``integral of R_nom (w_rl + w_rr)/2 dt`` over ``[0, duration]``: what the paper's
        equation 10 measures from this drive's wheels before sensor errors.
        """
        m = self.motion
        sel = (m.t_s >= 0.0) & (m.t_s <= self.duration_s)
        w = 0.5 * (m.omega_rad_s[2] + m.omega_rad_s[3])[sel]
        radius = vehicle.CARS[self.params.vehicle].nominal_radius_m
        return float(np.sum(0.5 * (w[1:] + w[:-1])) * DT_S * radius)


def _tyres(p: DriveParams, rng: np.random.Generator, car: vehicle.Car) -> vehicle.Tyres:
    """Per-wheel pressures (class pressure with a small spread) and treads.

    The classes are the hatchback's pressures; another car's scale with its placard.
    """
    if p.pressure_class not in vehicle.PRESSURE_CLASSES:
        raise ValueError(f"pressure_class must be one of A-E, got {p.pressure_class!r}")
    base = vehicle.PRESSURE_CLASSES[p.pressure_class]
    if car is not vehicle.HATCHBACK:
        base = base * car.placard_bar / vehicle.PLACARD_BAR
    spread = rng.normal(0.0, p.pressure_spread_bar, 4)
    press = tuple(float(x) for x in base + spread)
    front, rear = p.tread_mm
    return vehicle.Tyres(press, (front, front, rear, rear), ideal=p.ideal_tyres)  # type: ignore[arg-type]


def _to_lonlat(p: DriveParams, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, ...]:
    """Local tangent-plane metres (azimuthal equidistant at the start) to WGS84 lon, lat."""
    proj = f"+proj=aeqd +lat_0={p.lat0} +lon_0={p.lon0} +ellps=WGS84 +units=m"
    tr = Transformer.from_crs(proj, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(east, north)
    return np.asarray(lon), np.asarray(lat)


def _true_track_deg(
    p: DriveParams,
    east: np.ndarray,
    north: np.ndarray,
    h: np.ndarray,
    lon: np.ndarray,
    lat: np.ndarray,
) -> np.ndarray:
    """Heading (deg clockwise from true north) on the ellipsoid, via a 1 m step ahead."""
    lon2, lat2 = _to_lonlat(p, east + np.cos(h), north + np.sin(h))
    az, _, _ = _GEOD.inv(lon, lat, lon2, lat2)
    return np.asarray(az) % 360.0


def simulate(scenario: str, duration_s: float, seed: int, **overrides: Any) -> Drive:
    """Simulate one drive of ``scenario`` lasting ``duration_s`` seconds, fixed by ``seed``.

    Parameters are drawn from the seed (:func:`draw_params`), then ``overrides`` (any
    :class:`DriveParams` field) replace them; unknown names raise TypeError. Each part
    (parameters, route, tyres and slip, wheel sensors, gyro, GNSS, frame timing) has its own
    random stream, so switching one effect off leaves the others, and the route, unchanged.
    """
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    streams = np.random.SeedSequence(
        [int(seed), routes.SCENARIOS.index(scenario) if scenario in routes.SCENARIOS else 99]
    ).spawn(8)
    rng = [np.random.default_rng(s) for s in streams]
    unknown = set(overrides) - {f.name for f in dataclasses.fields(DriveParams)}
    if unknown:
        raise TypeError(f"unknown simulate() overrides: {', '.join(sorted(unknown))}")
    name = str(overrides.get("vehicle", "hatchback"))
    if name not in vehicle.CARS:
        raise ValueError(f"vehicle must be one of {', '.join(vehicle.CARS)}, got {name!r}")
    car = vehicle.CARS[name]
    params = draw_params(rng[0], scenario, car)
    params = dataclasses.replace(params, **overrides)
    friction = {
        i: params.friction.get(s, float(np.mean(FRICTION_RANGE[i]))) for i, s in enumerate(SURFACES)
    }
    if params.surface is not None and params.surface not in SURFACES:
        raise ValueError(f"surface must be one of {', '.join(SURFACES)}, got {params.surface!r}")
    forced = None if params.surface is None else SURFACES.index(params.surface)
    base = 1 if params.wet else 0
    prof, style = routes.build_profile(scenario, duration_s, rng[1], base, friction, forced)
    tyres = _tyres(params, rng[2], car)
    motion = vehicle.simulate_motion(
        prof,
        tyres,
        friction,
        rng[3],
        np.radians(90.0 - params.heading0_deg),
        slip=params.slip,
        radius_effects=params.radius_effects,
        car=car,
        payload_kg=params.payload_kg,
        texture=params.texture,
        sideslip=params.sideslip,
    )
    sp = sensors.SensorParams(
        dropout_speed_mps=params.dropout_speed_mps,
        yaw_bias_deg_s=params.yaw_bias_deg_s,
        yaw_scale_error=params.yaw_scale_error,
        yaw_lsb_deg_s=params.yaw_lsb_deg_s,
        antenna_forward_m=params.antenna_forward_m,
        gnss_sigma_m=params.gnss_sigma_m,
        noise=params.sensor_noise,
        ideal_wheels=params.ideal_wheel_sensors,
        teeth=car.teeth,
        radius_m=car.nominal_radius_m,
    )
    if params.gnss_receiver != "legacy" and params.gnss_receiver not in sensors.RECEIVERS:
        names = ", ".join(["legacy", *sensors.RECEIVERS])
        raise ValueError(f"gnss_receiver must be one of {names}, got {params.gnss_receiver!r}")
    frames, gnss, yaw_bias = _frames(motion, duration_s, sp, params, rng)
    truth = _truth(motion, duration_s, params)
    info = _info(scenario, seed, duration_s, params, tyres, motion, style, friction, truth)
    if car is not vehicle.HATCHBACK:
        info.update(vehicle=car.name, drive=car.drive, payload_kg=round(params.payload_kg, 1))
    if params.yaw_lsb_deg_s > 0.0:
        info["yaw_lsb_deg_s"] = params.yaw_lsb_deg_s
    assert gnss.error is not None
    info["gnss_error_rms_m"] = float(np.sqrt(np.mean(np.sum(gnss.error.total_m**2, axis=0))))
    info["gnss_receiver"] = params.gnss_receiver
    info["gnss_slow_sigma_m"] = round(gnss.error.slow_sigma_m, 4)
    return Drive(
        scenario, int(seed), float(duration_s), params, frames, truth, motion, info, gnss, yaw_bias
    )


def _frames(
    motion: vehicle.Motion,
    duration_s: float,
    sp: sensors.SensorParams,
    params: DriveParams,
    rng: list[np.random.Generator],
) -> tuple[asc.Frames, sensors.GnssTrack, tuple[np.ndarray, np.ndarray]]:
    """Encode all frames of the drive; also returns the GNSS fixes with their error and the
    gyro's whole bias at each yaw-rate reading (times s, rad/s)."""
    db = asc.load_reference_dbc()
    # The ABS module's 50 Hz schedule has its own phase and its own clock (+-50 ppm against
    # the logger's), so wheel frames drift slowly across any grid the logger defines.
    phase = float(rng[4].uniform(0.002, 0.018))
    ppm = float(rng[4].uniform(-50e-6, 50e-6))
    tw = sensors.frame_times(rng[4], duration_s, sensors.WHEEL_PERIOD_S, phase, sp.jitter_s)
    tw = np.maximum.accumulate(phase + (tw - phase) * (1.0 + ppm))
    tw = tw[tw <= duration_s]
    wheels = sensors.wheel_readings(motion, tw, sp, rng[5])
    ws = asc.encode(
        db,
        "WHEEL_SPEEDS",
        {f"WHEEL_SPEED_{k}": wheels[i] for i, k in enumerate(("FL", "FR", "RL", "RR"))},
    )
    ty = tw + YAW_OFFSET_S + np.abs(rng[4].normal(0.0, sp.jitter_s / 3, len(tw)))
    yaw, yaw_bias = sensors.yaw_readings(motion, ty, sp, params.lat0, rng[6])
    ax, ay = sensors.accel_readings(motion, ty, sp, rng[6])
    yr = asc.encode(db, "YAW_RATE", {"YAW_RATE": yaw, "ACCEL_X": ax, "ACCEL_Y": ay})
    # The log starts with a GNSS_STATUS frame: a fix epoch every period, each fix's status
    # sent GNSS_OFFSET_S after its epoch (the first at t = 0) and its position right after,
    # so even the first position has a 3D fix status before it.
    rx = sensors.RECEIVERS.get(params.gnss_receiver)
    period = sensors.GNSS_PERIOD_S if rx is None else rx.period_s
    tg = np.arange(0, int(np.floor(duration_s / period + 1e-9)) + 1) * period
    tg[1:] += np.abs(rng[4].normal(0.0, 0.001, len(tg) - 1))
    tg = tg[tg + POSITION_AFTER_S <= duration_s]
    epochs = tg - GNSS_OFFSET_S
    g = sensors.gnss_track(motion, epochs, sp, rng[7], rx)
    lon, lat = _to_lonlat(params, g.east_m, g.north_m)
    pos = asc.encode(db, "GNSS_POSITION", {"LATITUDE": lat, "LONGITUDE": lon})
    status = asc.encode(
        db,
        "GNSS_STATUS",
        {
            "FIX_TYPE": np.full(len(epochs), 3),
            "NUM_SATS": g.num_sats,
            "HDOP": g.hdop,
            "SPEED": g.speed_mps,
            "COURSE": np.where(np.round(g.course_deg, 2) >= 360.0, 0.0, g.course_deg),
        },
    )
    frames = asc.merge(
        [
            (tw, db.get_message_by_name("WHEEL_SPEEDS").frame_id, ws),
            (ty, db.get_message_by_name("YAW_RATE").frame_id, yr),
            (tg, db.get_message_by_name("GNSS_STATUS").frame_id, status),
            (tg + POSITION_AFTER_S, db.get_message_by_name("GNSS_POSITION").frame_id, pos),
        ]
    )
    return frames, g, (ty, yaw_bias)


def _truth(motion: vehicle.Motion, duration_s: float, params: DriveParams) -> dict[str, np.ndarray]:
    """Ground truth of the rear-axle centre at 10 Hz from the first frame."""
    t = np.round(np.arange(0.0, duration_s + 1e-9, TRUTH_PERIOD_S), 1)
    east = np.interp(t, motion.t_s, motion.east_m)
    north = np.interp(t, motion.t_s, motion.north_m)
    h = np.interp(t, motion.t_s, motion.travel_rad())
    lon, lat = _to_lonlat(params, east, north)
    return {
        "t": t,
        "lat": lat,
        "lon": lon,
        "track_deg": _true_track_deg(params, east, north, h, lon, lat),
        "speed_mps": np.interp(t, motion.t_s, motion.v_mps),
        "distance_m": np.interp(t, motion.t_s, motion.distance_m),
    }


def _info(
    scenario: str,
    seed: int,
    duration_s: float,
    p: DriveParams,
    tyres: vehicle.Tyres,
    motion: vehicle.Motion,
    style: routes.DriverStyle,
    friction: dict[int, float],
    truth: dict[str, np.ndarray],
) -> dict[str, Any]:
    """The numbers a manifest records about a drive."""
    sel = (motion.t_s >= 0) & (motion.t_s <= duration_s)
    car = vehicle.CARS[p.vehicle]
    loads = vehicle.static_loads_n(car, p.payload_kg)[:, None]
    static = vehicle.rolling_radius(tyres, loads, np.zeros(1), car=car, payload_kg=p.payload_kg)
    static = static[:, 0]
    surf = motion.surface[sel]
    shares = {s: round(float(np.mean(surf == i)), 4) for i, s in enumerate(SURFACES)}
    return {
        "scenario": scenario,
        "seed": int(seed),
        "duration_s": float(duration_s),
        "start_utc": asc.start_datetime(p.start_epoch_s).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "distance_m": round(float(truth["distance_m"][-1]), 3),
        "path_length_m": round(float(np.sum(np.abs(np.diff(truth["distance_m"])))), 3),
        "max_speed_mps": round(float(np.max(np.abs(motion.v_mps[sel]))), 3),
        "min_accel_g": round(float(np.min(motion.a_x_mps2[sel]) / routes.G), 3),
        "max_accel_g": round(float(np.max(motion.a_x_mps2[sel]) / routes.G), 3),
        "reversing_s": round(float(np.sum(motion.v_mps[sel] < -0.05) * DT_S), 2),
        "abs_active_s": round(float(np.sum(motion.abs_active[sel]) * DT_S), 2),
        "tyre_pressure_class": p.pressure_class,
        "tyre_pressure_bar": [round(x, 3) for x in tyres.pressure_bar],
        "tread_mm": [round(x, 2) for x in tyres.tread_mm],
        "ideal_tyres": p.ideal_tyres,
        "radius_effects": p.radius_effects,
        "slip": p.slip,
        "texture": p.texture,
        "sideslip": p.sideslip,
        "ideal_wheel_sensors": p.ideal_wheel_sensors,
        "static_radius_m": [round(float(x), 6) for x in static],
        "rear_radius_m": round(float(np.mean(static[2:])), 6),
        "nominal_radius_m": car.nominal_radius_m,
        "wet": p.wet,
        "surface_share": shares,
        "friction": {s: round(friction[i], 3) for i, s in enumerate(SURFACES)},
        "yaw_bias_deg_s": round(p.yaw_bias_deg_s, 4),
        "yaw_earth_rate_deg_s": round(
            float(np.degrees(sensors.EARTH_RATE_RAD_S * np.sin(np.radians(p.lat0)))), 5
        ),
        "yaw_scale_error": round(p.yaw_scale_error, 5),
        "wheel_dropout_speed_mps": round(p.dropout_speed_mps, 3),
        "antenna_forward_m": p.antenna_forward_m,
        "gnss_sigma_m": p.gnss_sigma_m,
        "sensor_noise": p.sensor_noise,
        "driver": {k: round(v, 3) for k, v in dataclasses.asdict(style).items()},
        "start_lat": round(p.lat0, 6),
        "start_lon": round(p.lon0, 6),
    }


def truth_csv(truth: dict[str, np.ndarray]) -> str:
    """The ground-truth CSV text: header then one row per 0.1 s."""
    rows = [",".join(TRUTH_COLUMNS)]
    cols = [truth[c].tolist() for c in TRUTH_COLUMNS]
    for t, la, lo, tr, v, d in zip(*cols, strict=True):
        rows.append(f"{t:.1f},{la:.8f},{lo:.8f},{tr:.3f},{v:.4f},{d:.4f}")
    return "\n".join(rows) + "\n"


def write_drive(drive: Drive, asc_path: str | Path) -> tuple[Path, Path]:
    """Write ``drive`` as ``asc_path`` (.asc log) and the truth CSV beside it; returns both."""
    log = Path(asc_path)
    csv = log.with_suffix(".csv")
    start = asc.start_datetime(drive.params.start_epoch_s)
    log.write_text(asc.asc_text(drive.frames, start), encoding="ascii", newline="\n")
    csv.write_text(truth_csv(drive.truth), encoding="ascii", newline="\n")
    return log, csv


def info_json(drive: Drive) -> str:
    """The drive's info as pretty JSON."""
    return json.dumps(drive.info, indent=2, sort_keys=True)
