"""The car: planar rigid-body kinematics, tyre rolling radius and longitudinal slip.

The body follows the kinematic bicycle model at the rear-axle centre (Rajamani, *Vehicle
Dynamics and Control*, sect. 2.2): heading rate ``r = v k``, so the rear axle has no side
slip. Each wheel's ground speed comes from rigid-body kinematics at its own position
``(x_i, y_i)`` (x forward from the rear axle, y left): ``u_i = (v - r y_i, r x_i)``. Rear
wheels roll along the body axis, ``v_rl = v - r T/2`` and ``v_rr = v + r T/2``; front wheels
are steered to Ackermann angles and roll along their velocity, ``|v_f| = hypot(v - r y, r L)``
with the sign of ``v`` (inner and outer wheels differ in a turn, fronts faster than rears).

Wheel angular speed is ``w_i = v_i (1 + s_i) / R_i``: ``R_i`` the effective rolling radius
(:func:`rolling_radius`) and ``s_i`` the longitudinal slip ratio, positive when driving
(SAE J670), from :func:`slip_ratio`.

Cars (:data:`CARS`, one per corpus: a model is per car): the default ``hatchback``, a
Ford-Fiesta-like front-wheel-drive hatchback (mk7: 1.0 EcoBoost, 195/50 R16): mass with
driver 1250 kg, wheelbase 2.49 m, track 1.47 m, 60 % of the weight on the front axle,
centre of gravity 0.53 m high, drag area Cd A = 0.70 m^2, rolling resistance 0.011; and
``van``, a Ford-Transit-like rear-wheel-drive panel van (2.0 EcoBlue, 215/65 R16C, see
:data:`VAN`); and ``suv``, a Subaru-Forester-like all-wheel-drive SUV (225/60 R17, see
:data:`SUV`). The driven axle (:attr:`Car.drive`: front, rear or all) carries the traction
force, so its wheels slip under traction and read fast (:func:`longitudinal_forces_n`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from whonetd.sim.routes import DT_S, G, Profile

MASS_KG: Final = 1250.0
WHEELBASE_M: Final = 2.49
TRACK_M: Final = 1.47
FRONT_WEIGHT: Final = 0.60
CG_HEIGHT_M: Final = 0.53
FRONT_ROLL_SHARE: Final = 0.55  # share of lateral load transfer taken by the front axle
DRAG_AREA_M2: Final = 0.70
AIR_KG_M3: Final = 1.2
ROLL_RESIST: Final = 0.011
BRAKE_FRONT: Final = 0.68  # front share of friction-brake force
ENGINE_BRAKE_MPS2: Final = 0.5  # deceleration the engine gives on the front axle off-throttle
ABS_MIN_SPEED_MPS: Final = 2.0  # ABS stops cycling below this wheel speed

NOMINAL_RADIUS_M: Final = 0.30  # the config's wheel_radius_m
PLACARD_BAR: Final = 2.2
REFERENCE_TREAD_MM: Final = 6.0
SPEED_GROWTH_S2_M2: Final = 2.0e-6  # centrifugal growth of the radius, per (m/s)^2
NOMINAL_LOAD_N: Final = 3500.0  # the tyre's nominal load F_z0 (195/50 R16, load index 82)
VERTICAL_STIFFNESS_N_M: Final = 216e3  # at the placard pressure
STIFFNESS_PRESSURE_GAIN: Final = 0.7  # MF-Tyre 6.1 p_Fz1: dC_z/C_z per dp/p
REFF_B: Final = 8.4  # MF-Tyre effective-rolling-radius parameters (B_reff, D_reff, F_reff)
REFF_D: Final = 0.27
REFF_F: Final = 0.07

DRIVES: Final = ("front", "rear", "all")


@dataclass(frozen=True)
class Car:
    """One vehicle's constants (SI units); the hatchback's are the module constants above.

    ``payload_kg`` is the per-drive extra load range (uniform draw), carried on the rear
    axle's centre: it lowers the rear tyres' rolling radius (:func:`rolling_radius`) and
    moves the weight split. ``drive`` is the driven axle. ``teeth`` and
    ``dropout_speed_mps`` are the wheel-speed sensors' (:mod:`whonetd.sim.sensors`).
    """

    name: str = "hatchback"
    mass_kg: float = MASS_KG
    wheelbase_m: float = WHEELBASE_M
    track_m: float = TRACK_M
    front_weight: float = FRONT_WEIGHT
    cg_height_m: float = CG_HEIGHT_M
    drag_area_m2: float = DRAG_AREA_M2
    roll_resist: float = ROLL_RESIST
    brake_front: float = BRAKE_FRONT
    engine_brake_mps2: float = ENGINE_BRAKE_MPS2
    drive: str = "front"
    nominal_radius_m: float = NOMINAL_RADIUS_M
    placard_bar: float = PLACARD_BAR
    nominal_load_n: float = NOMINAL_LOAD_N
    vertical_stiffness_n_m: float = VERTICAL_STIFFNESS_N_M
    payload_kg: tuple[float, float] = (0.0, 0.0)
    teeth: int = 48
    dropout_speed_mps: tuple[float, float] = (0.5, 1.0)
    rear_slip_deg_per_mps2: float = 0.5  # rear axle's slip angle per m/s^2 of lateral accel


HATCHBACK: Final = Car()

VAN: Final = Car(
    name="van",
    mass_kg=2150.0,
    wheelbase_m=3.30,
    track_m=1.74,
    front_weight=0.55,
    cg_height_m=0.80,
    drag_area_m2=1.30,
    roll_resist=0.010,
    brake_front=0.65,
    engine_brake_mps2=0.4,
    drive="rear",
    nominal_radius_m=0.345,
    placard_bar=3.8,
    nominal_load_n=6500.0,
    vertical_stiffness_n_m=330e3,
    payload_kg=(0.0, 1000.0),
    teeth=48,
    dropout_speed_mps=(0.8, 1.0),
    rear_slip_deg_per_mps2=0.6,
)
"""A Ford-Transit-like rear-wheel-drive panel van (mk8 2.0 EcoBlue, 350 L3, 215/65 R16C).

Kerb weight with driver 2150 kg, payload 0-1000 kg per drive (Ford's brochure: 1.0-1.4 t
gross payload), wheelbase 3.30 m, track 1.74 m, 55 % on the front axle empty, centre of
gravity 0.80 m high, Cd 0.37 x 3.5 m^2 = 1.30 m^2, 215/65 R16C tyres (load index 109:
1030 kg; nominal load 6.5 kN, vertical stiffness 330 kN/m, radius 0.345 m) at 3.8 bar,
rear-wheel drive; 48-tooth ABS tone rings read 0 below about 0.9 m/s. Slip on the driven
rear axle under traction follows from the same magic-formula tyre as the hatchback's
(:func:`slip_ratio`): about 0.5-1 % at 0.1-0.2 g of traction. Its light-truck tyres corner
more softly than a car's, so its rear axle slides out a little further (0.6 deg per m/s^2,
:func:`rear_slip_angle_rad`).
"""

SUV: Final = Car(
    name="suv",
    mass_kg=1650.0,
    wheelbase_m=2.67,
    track_m=1.57,
    front_weight=0.58,
    cg_height_m=0.65,
    drag_area_m2=0.86,
    roll_resist=0.011,
    brake_front=0.65,
    engine_brake_mps2=0.5,
    drive="all",
    nominal_radius_m=0.345,
    placard_bar=2.4,
    nominal_load_n=5500.0,
    vertical_stiffness_n_m=260e3,
    payload_kg=(0.0, 400.0),
    teeth=48,
    dropout_speed_mps=(0.5, 1.0),
    rear_slip_deg_per_mps2=0.55,
)
"""A Subaru-Forester-like all-wheel-drive SUV (SK, 2.0i, 225/60 R17).

Kerb weight with driver 1650 kg, payload 0-400 kg per drive (passengers and luggage),
wheelbase 2.67 m, track 1.57 m, 58 % on the front axle, centre of gravity 0.65 m high,
Cd 0.33 x 2.6 m^2 = 0.86 m^2, 225/60 R17 tyres (load index 99: 775 kg; nominal load 5.5 kN,
vertical stiffness 260 kN/m, effective radius 0.345 m of a free 0.351 m) at 2.4 bar. All
four wheels are driven, traction split like the static weight (:func:`longitudinal_forces_n`),
so no axle rolls free: every wheel reads fast under traction, each by about half what a
two-wheel-drive car's driven wheels do, and the odometry cannot take a free axle as its
reference. Its taller, softer tyres slide out a little more than the hatchback's in corners
(0.55 deg per m/s^2, between the car's and the van's). The car for generalisation checks
of what a two-wheel-drive corpus never shows.
"""

CARS: Final = {car.name: car for car in (HATCHBACK, VAN, SUV)}

PRESSURE_CLASSES: Final = {"A": 2.6, "B": 2.4, "C": 2.2, "D": 2.0, "E": 1.8}
"""Cold inflation pressure (bar) of each of the paper's tyre-pressure classes.

The paper (and IO-VNBD's description) names classes A-E without publishing pressures; this
assignment spans a plausible range around the Fiesta's 2.2 bar placard (C). Through
:func:`vertical_stiffness` and :func:`rolling_radius` it moves the rear effective rolling
radius by +0.26 % (A), +0.14 % (B), 0 (C), -0.16 % (D) and -0.34 % (E): a radial tyre
rolls on its stiff steel belt, so inflation changes the rolling radius only by tenths of a
percent (which is why indirect TPMS needs careful wheel-speed statistics to see a 25 %
pressure loss).
"""

SURFACE_SLIP_STIFFNESS: Final = {0: 1.0, 1: 0.85, 2: 0.45, 3: 0.35}
"""Slip stiffness relative to dry asphalt (dry, wet, gravel, dirt): loose surfaces shear.

Loose gravel and dirt give peak force only at large slip (20-30 %), wet asphalt slightly
lower stiffness than dry (Wong, *Theory of Ground Vehicles*, ch. 1; Pacejka ch. 4).
"""

SURFACE_SLIP_NOISE: Final = {0: 0.0015, 1: 0.002, 2: 0.008, 3: 0.010}
"""RMS of the fast random slip (texture, bumps, suspension fore-aft motion) per surface."""

SLIP_STIFFNESS_PER_LOAD: Final = 18.0  # C_x / F_z on dry asphalt, per unit slip
MF_SHAPE_C: Final = 1.65  # Pacejka magic-formula shape factor, longitudinal


@dataclass(frozen=True)
class Tyres:
    """Per-drive tyre state, order fl, fr, rl, rr: pressure (bar), tread (mm)."""

    pressure_bar: tuple[float, float, float, float]
    tread_mm: tuple[float, float, float, float]
    ideal: bool = False


def static_loads_n(car: Car = HATCHBACK, payload_kg: float = 0.0) -> np.ndarray:
    """Static vertical load on each wheel (N), order fl, fr, rl, rr; payload on the rear axle."""
    front = car.mass_kg * G * car.front_weight / 2
    rear = (car.mass_kg * G * (1 - car.front_weight) + payload_kg * G) / 2
    return np.array([front, front, rear, rear])


def vertical_stiffness(pressure_bar: np.ndarray | float, car: Car = HATCHBACK) -> np.ndarray:
    """Tyre vertical stiffness C_z (N/m) at inflation ``pressure_bar``.

    ``C_z = C_z0 (1 + p_Fz1 (p/p0 - 1))`` with ``C_z0 = 216 kN/m`` at ``p0 = 2.2 bar``
    and ``p_Fz1 = 0.7``: MF-Tyre 6.1's inflation dependence (Pacejka, *Tire and Vehicle
    Dynamics*, 3rd ed., sect. 4.3.2), with a stiffness typical of a 195/50 R16.
    """
    p = np.asarray(pressure_bar, dtype=float)
    gain = STIFFNESS_PRESSURE_GAIN * (p / car.placard_bar - 1.0)
    return car.vertical_stiffness_n_m * (1.0 + gain)


def _deflection_term_m(
    load_n: np.ndarray, pressure_bar: np.ndarray | float, car: Car = HATCHBACK
) -> np.ndarray:
    """How far the effective rolling radius lies below the free radius (m).

    MF-Tyre's effective rolling radius (Pacejka sect. 4.3.2, eq. 4.E23):
    ``R_e = R_free - rho0 (D_reff atan(B_reff rho) + F_reff rho)`` with the nominal
    deflection ``rho0 = F_z0 / C_z(p)`` and the deflection ratio ``rho = F_z / F_z0``.
    Around the nominal load the slope is only about a tenth of the deflection (a radial
    tyre's belt hardly changes length as it flattens); inflation acts through ``C_z``.
    """
    rho0 = car.nominal_load_n / vertical_stiffness(pressure_bar, car)
    rho = np.asarray(load_n, dtype=float) / car.nominal_load_n
    return rho0 * (REFF_D * np.arctan(REFF_B * rho) + REFF_F * rho)


def unloaded_radius_m(tread_mm: np.ndarray, car: Car = HATCHBACK) -> np.ndarray:
    """Free radius (m) at rest for a tread depth: 1 mm of radius per mm of tread worn.

    Calibrated so that a rear tyre at the placard, with 6 mm of tread and its static load,
    rolls on exactly the nominal 0.300 m (a new tyre has 8 mm, the UK legal minimum is 1.6).
    """
    rear_static = static_loads_n(car)[2]
    r_ref = car.nominal_radius_m + _deflection_term_m(rear_static, car.placard_bar, car)
    return r_ref + (np.asarray(tread_mm, dtype=float) - REFERENCE_TREAD_MM) * 1e-3


def rolling_radius(
    tyres: Tyres,
    loads_n: np.ndarray,
    speed_mps: np.ndarray,
    effects: bool = True,
    car: Car = HATCHBACK,
    payload_kg: float = 0.0,
) -> np.ndarray:
    """Effective rolling radius (m) of each wheel, shape ``(4, n)``.

    ``R_e = R_free(tread) (1 + c_v v^2) - rho0(p) (D atan(B F_z/F_z0) + F F_z/F_z0)``,
    see :func:`_deflection_term_m`. Load transfer moves ``F_z`` (about 0.6 um per N):
    rear radii -0.08 % at 0.3 g of acceleration, +0.2 % at 0.6 g of braking, +0.14 % and
    -0.11 % inner and outer in a 0.3 g corner. Inflation moves ``C_z``, wear the free
    radius. ``c_v = 2.0e-6 s^2/m^2`` is the belt's centrifugal growth (MF-Tyre's ``q_V1``
    term): +0.1 % at 80 km/h, +0.18 % at 108 km/h, +0.26 % at 130 km/h, within the
    0.1-0.3 % that measured dynamic rolling circumferences grow by at motorway speed.
    With ``tyres.ideal`` every radius is the nominal 0.300 m; with ``effects`` off, speed
    and load transfer are frozen at rest and static load.
    """
    n = len(speed_mps)
    if tyres.ideal:
        return np.full((4, n), car.nominal_radius_m)
    r_u = unloaded_radius_m(np.array(tyres.tread_mm), car)[:, None]
    press = np.array(tyres.pressure_bar)[:, None]
    if not effects:
        static = static_loads_n(car, payload_kg)[:, None]
        return np.repeat(r_u - _deflection_term_m(static, press, car), n, axis=1)
    growth = 1.0 + SPEED_GROWTH_S2_M2 * np.asarray(speed_mps)[None, :] ** 2
    return r_u * growth - _deflection_term_m(loads_n, press, car)


def wheel_loads_n(
    a_x: np.ndarray, a_y: np.ndarray, car: Car = HATCHBACK, payload_kg: float = 0.0
) -> np.ndarray:
    """Vertical load (N) on each wheel under body accelerations (m/s^2), shape ``(4, n)``.

    Steady-state load transfer (Gillespie ch. 2 and 8): longitudinal ``dF = m a_x h / L``
    from the front axle to the rear (accelerating), lateral ``dF = m a_y h / T`` from the
    inner to the outer side, shared 55/45 front/rear by roll stiffness. Loads are kept above
    5 % of static (a wheel about to lift).
    """
    fz0 = static_loads_n(car, payload_kg)[:, None]
    mass = car.mass_kg + payload_kg
    dx = mass * a_x * car.cg_height_m / car.wheelbase_m / 2  # per wheel
    dy = mass * a_y * car.cg_height_m / car.track_m
    dyf, dyr = FRONT_ROLL_SHARE * dy, (1 - FRONT_ROLL_SHARE) * dy
    loads = fz0 + np.stack([-dx - dyf, -dx + dyf, dx - dyr, dx + dyr])
    return np.maximum(loads, 0.05 * fz0)


def longitudinal_forces_n(
    speed_mps: np.ndarray,
    accel_along_mps2: np.ndarray,
    car: Car = HATCHBACK,
    payload_kg: float = 0.0,
) -> np.ndarray:
    """Longitudinal tyre force (N, positive along the motion) of each wheel, ``(4, n)``.

    Newton along the path: ``F = m du/dt + 1/2 rho CdA u^2 + f_r m g`` (u = |v|). Positive
    (traction) goes to the driven axle, half each wheel (open differential); with all-wheel
    drive it is split like the static weight (a centre coupling's nominal split). Negative
    (braking): the first ``m * engine_brake_mps2`` is engine braking on the driven axle;
    the rest is friction braking shared ``brake_front`` front (68/32 for the hatchback, a
    typical fixed proportioning of a small front-heavy car). At rest there is no force.
    """
    mass = car.mass_kg + payload_kg
    u = np.abs(speed_mps)
    f = mass * accel_along_mps2 + 0.5 * AIR_KG_M3 * car.drag_area_m2 * u**2
    f = f + car.roll_resist * mass * G * (u > 0.05)
    traction = np.maximum(f, 0.0)
    brake = np.maximum(-f, 0.0)
    engine = np.minimum(brake, mass * car.engine_brake_mps2)
    friction = brake - engine
    front_share = {"front": 1.0, "rear": 0.0, "all": car.front_weight}[car.drive]
    driven = traction - engine
    front = front_share * driven - car.brake_front * friction
    rear = (1 - front_share) * driven - (1 - car.brake_front) * friction
    moving = u > 0.05
    front, rear = front * moving, rear * moving
    return np.stack([front / 2, front / 2, rear / 2, rear / 2])


def slip_ratio(
    force_n: np.ndarray, load_n: np.ndarray, mu: np.ndarray, stiffness_factor: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slip ratio that produces ``force_n``, and the friction utilisation ``|F| / (mu F_z)``.

    Inverse of Pacejka's magic formula ``F = D sin(C atan(B s))`` with ``D = mu F_z``,
    ``C = 1.65`` and ``B C D = C_x``, the slip stiffness ``C_x = 18 F_z`` on dry asphalt
    (about 1 % slip per 0.18 g a wheel carries), scaled by the surface:
    ``s = tan(asin(F/D) / C) / B``. Utilisation is capped at 0.97 (the stable branch below
    the peak; beyond it ABS or traction control take over).
    """
    d = mu * load_n
    util = np.abs(force_n) / np.maximum(d, 1e-9)
    b = SLIP_STIFFNESS_PER_LOAD * stiffness_factor / (MF_SHAPE_C * mu)
    s = np.tan(np.arcsin(np.minimum(util, 0.97)) / MF_SHAPE_C) / b
    return np.sign(force_n) * s, util


def peak_slip(mu: np.ndarray, stiffness_factor: np.ndarray) -> np.ndarray:
    """Slip ratio at the magic formula's force peak, ``tan(pi / 2C) / B``."""
    b = SLIP_STIFFNESS_PER_LOAD * stiffness_factor / (MF_SHAPE_C * mu)
    return np.tan(np.pi / (2 * MF_SHAPE_C)) / b


def _triangle(phase: np.ndarray) -> np.ndarray:
    """Triangle wave in [0, 1] of a phase in cycles."""
    return 1.0 - np.abs(2.0 * (phase % 1.0) - 1.0)


def ar1(white: np.ndarray, a: float) -> np.ndarray:
    """First-order autoregression ``x_k = a x_{k-1} + w_k`` along the last axis, vectorised.

    Solved in blocks as ``x = a^k (x_0 + cumsum(w_j a^-j))`` with blocks short enough that
    ``a^-j`` stays far from overflow.
    """
    w = np.atleast_2d(np.asarray(white, dtype=float))
    out = np.empty_like(w)
    if a <= 0.0:
        return w.reshape(np.shape(white)).copy()
    block = max(1, min(w.shape[-1], int(30.0 / max(-np.log(a), 1e-12))))
    prev = np.zeros(w.shape[0])
    for start in range(0, w.shape[-1], block):
        seg = w[:, start : start + block]
        k = np.arange(1, seg.shape[-1] + 1)
        pw = a**k
        out[:, start : start + block] = pw * (prev[:, None] + np.cumsum(seg / pw, axis=-1))
        prev = out[:, start + seg.shape[-1] - 1]
    return out.reshape(np.shape(white))


def gauss_markov(
    rng: np.random.Generator, shape: tuple[int, ...], sigma: float, tau_s: float, dt_s: float
) -> np.ndarray:
    """Stationary first-order Gauss-Markov process of std ``sigma`` and time constant ``tau_s``."""
    a = float(np.exp(-dt_s / tau_s))
    w = rng.normal(0.0, sigma * np.sqrt(1 - a * a), size=shape)
    w[..., 0] = rng.normal(0.0, sigma, size=shape[:-1])
    return ar1(w, a)


@dataclass
class Motion:
    """The car's true state on the physics grid (all arrays over time, wheels fl, fr, rl, rr).

    ``heading_rad`` is the rear axle's heading in the local plane, counter-clockwise from
    east; ``east_m``/``north_m`` its position, which moves at ``sideslip_rad`` from the heading
    (:func:`rear_slip_angle_rad`); ``omega`` the wheels' true angular speeds
    (rad/s, signed), ``radius_m`` and ``slip`` what made them, ``abs_active`` where ABS cycles.
    """

    t_s: np.ndarray
    v_mps: np.ndarray
    a_x_mps2: np.ndarray
    a_y_mps2: np.ndarray
    yaw_rate_rad_s: np.ndarray
    heading_rad: np.ndarray
    east_m: np.ndarray
    north_m: np.ndarray
    distance_m: np.ndarray
    wheel_ground_mps: np.ndarray
    radius_m: np.ndarray
    slip: np.ndarray
    omega_rad_s: np.ndarray
    abs_active: np.ndarray
    surface: np.ndarray
    sideslip_rad: np.ndarray | None = None  # direction of travel less heading; None: none

    def travel_rad(self) -> np.ndarray:
        """The rear axle's direction of travel (rad, as ``heading_rad``)."""
        if self.sideslip_rad is None:
            return self.heading_rad
        return self.heading_rad + self.sideslip_rad


def rear_slip_angle_rad(a_y_mps2: np.ndarray, car: Car) -> np.ndarray:
    """The rear axle's sideslip (rad, direction of travel less heading) at lateral ``a_y``.

    A cornering tyre carries its lateral force at a slip angle, force over cornering
    stiffness. The rear axle carries its share of ``m a_y``, and its stiffness is its load
    times the cornering coefficient, about 0.2 per degree for passenger-car tyres (Gillespie,
    *Fundamentals of Vehicle Dynamics*, ch. 6, "Cornering properties of tyres"), so the slip
    angle is ``a_y / (g 0.2/deg)``: 0.5 deg per m/s^2, whatever the load. The axle slides to
    the outside of the turn: its travel points less into the turn than the body does, so a
    gyro-integrated heading and the GNSS course over ground disagree by this in corners.
    """
    return -np.radians(car.rear_slip_deg_per_mps2) * a_y_mps2


def simulate_motion(
    prof: Profile,
    tyres: Tyres,
    friction: dict[int, float],
    rng: np.random.Generator,
    heading0_rad: float,
    slip: bool = True,
    radius_effects: bool = True,
    car: Car = HATCHBACK,
    payload_kg: float = 0.0,
    texture: bool = True,
    sideslip: bool = True,
) -> Motion:
    """Integrate the body and derive every wheel's true angular speed from ``prof``.

    Body: ``r = v k``, heading and position integrated by the trapezoid and midpoint rules
    at 100 Hz; ``a_x = dv/dt``, ``a_y = v r``. Wheels: :func:`wheel_loads_n` ->
    :func:`rolling_radius`; :func:`longitudinal_forces_n` -> :func:`slip_ratio` on the
    surface's friction and slip stiffness. Three slip regimes beyond the tyre curve:

    - ABS, where the driver brakes harder than ``0.85 mu g`` (``prof.abs_demand``) above
      2 m/s: each braked wheel's slip cycles as a triangle wave between 0.3 and 2 times
      the slip of peak friction at 4-8 Hz (one frequency per drive, a phase per wheel), the
      pressure build/hold/release cycle of a production ABS (Bosch *Automotive Handbook*,
      "Antilock braking system": 4-10 cycles/s, slip held around the friction peak);
    - traction control, where a front wheel's demand exceeds 95 % of its grip: slip cycles
      between 1 and 1.8 times the peak slip at 3 Hz;
    - surface texture: a fast Gauss-Markov slip (tau 0.15 s) of 0.15 % RMS on dry asphalt,
      0.2 % wet, 0.8 % gravel, 1 % dirt (:data:`SURFACE_SLIP_NOISE`), not learnable (its best
      linear fit from the wheel samples leaves 0.27 of its 0.28 share: tools/residual_budget.py).

    ``slip=False`` removes all three and the tyre-curve slip; ``texture=False`` only the
    texture (its random draw is still made, so the rest of the drive is unchanged);
    ``radius_effects=False`` freezes the rolling radius at rest and static load.
    ``sideslip`` moves the rear axle at its slip angle from the heading
    (:func:`rear_slip_angle_rad`); the wheels' ground speeds are the body's, as the slip
    angle's cosine differs from 1 by less than 1e-4.
    """
    t, v, k = prof.t_s, prof.v_mps, prof.kappa_1pm
    r = v * k
    a_x = np.gradient(v, DT_S)
    a_y = v * r
    heading = heading0_rad + np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * DT_S)])
    beta = rear_slip_angle_rad(a_y, car) if sideslip else None
    travel = heading if beta is None else heading + beta
    hm = 0.5 * (travel[1:] + travel[:-1])
    vm = 0.5 * (v[1:] + v[:-1])
    east = np.concatenate([[0.0], np.cumsum(vm * np.cos(hm) * DT_S)])
    north = np.concatenate([[0.0], np.cumsum(vm * np.sin(hm) * DT_S)])
    dist = np.concatenate([[0.0], np.cumsum(vm * DT_S)])
    i0 = int(np.searchsorted(t, 0.0 - 1e-9))
    east, north, dist = east - east[i0], north - north[i0], dist - dist[i0]

    half = car.track_m / 2
    y = np.array([half, -half, half, -half])[:, None]
    lon = v[None, :] - r[None, :] * y
    sgn = np.where(v >= 0, 1.0, -1.0)[None, :]
    front = sgn * np.hypot(lon[:2], (r * car.wheelbase_m)[None, :])
    ground = np.vstack([front, lon[2:]])

    loads = wheel_loads_n(a_x, a_y, car, payload_kg)
    radius = rolling_radius(tyres, loads, np.abs(v), radius_effects, car, payload_kg)
    codes = np.asarray(prof.surface, dtype=int)
    mu = np.array([friction[i] for i in range(len(SURFACE_SLIP_NOISE))])[codes]
    stiff = np.array([SURFACE_SLIP_STIFFNESS[i] for i in range(len(SURFACE_SLIP_NOISE))])[codes]
    noise_sd = np.array([SURFACE_SLIP_NOISE[i] for i in range(len(SURFACE_SLIP_NOISE))])[codes]
    abs_on = np.zeros(len(t), dtype=bool)
    if slip:
        accel_along = a_x * sgn[0]
        forces = longitudinal_forces_n(v, accel_along, car, payload_kg)
        s, util = slip_ratio(forces, loads, mu[None, :], stiff[None, :])
        s_peak = peak_slip(mu, stiff)[None, :]
        # ABS: the driver asks for more than the road gives; wheels cycle around the peak
        braking = a_x * sgn[0] < -0.3 * mu * G
        abs_on = prof.abs_demand & braking & (np.abs(v) > ABS_MIN_SPEED_MPS)
        freq = rng.uniform(4.0, 8.0)
        phase = freq * t[None, :] + rng.uniform(0, 1, size=(4, 1))
        cyc = -s_peak * (0.3 + 1.7 * _triangle(phase))
        s = np.where(abs_on[None, :] & (forces < 0), cyc, s)
        # traction control: a front wheel at its limit spins up and is cut back, ~3 Hz
        spin = (util > 0.95) & (forces > 0)
        tcs = s_peak * (1.0 + 0.8 * _triangle(3.0 * t[None, :] + rng.uniform(0, 1, (4, 1))))
        s = np.where(spin, tcs, s)
        fast = gauss_markov(rng, (4, len(t)), 1.0, 0.15, DT_S)
        if texture:
            s = s + noise_sd[None, :] * fast
        s = np.where(np.abs(v)[None, :] > 0.05, s, 0.0)
    else:
        s = np.zeros((4, len(t)))
    omega = ground * (1.0 + s) / radius
    return Motion(
        t_s=t,
        v_mps=v,
        a_x_mps2=a_x,
        a_y_mps2=a_y,
        yaw_rate_rad_s=r,
        heading_rad=heading,
        east_m=east,
        north_m=north,
        distance_m=dist,
        wheel_ground_mps=ground,
        radius_m=radius,
        slip=s,
        omega_rad_s=omega,
        abs_active=abs_on,
        sideslip_rad=beta,
        surface=prof.surface,
    )
