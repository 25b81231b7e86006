"""Routes: where the simulated car drives and how fast, as speed and curvature over time.

A route is built in the distance domain first (a grid every ``DS_M`` metres of path with a
steering curvature, a speed limit, a surface, a direction of travel and the driver's
acceleration and braking limits), then turned into a time history by the classic two-pass
speed-profile method of lap-time simulation: a backward pass caps the speed so the driver can
brake in time for every slower point ahead, ``v_i^2 <= v_j^2 + 2 sum_{i..j} b ds``, and a
forward pass caps what the engine can gain, ``v_i^2 <= v_j^2 + 2 sum_{j..i} a ds``. Both are
prefix minima (``np.minimum.accumulate``), so a whole drive is planned without a Python loop
over samples. Corner speeds come from a lateral-acceleration budget, ``v <= sqrt(a_y / |k|)``
(Gillespie, *Fundamentals of Vehicle Dynamics*, ch. 6). Time follows from the trapezoid rule
``dt = 2 ds / (v_i + v_{i+1})`` (exact under constant acceleration); stops add dwell time.
A short moving average in time then limits jerk the way a human foot does.

UK roads: traffic keeps left and roundabouts turn clockwise (right, negative curvature).
Curvature ``k`` is the steering curvature of the rear-axle path, positive to the left, so
heading rate is ``v k`` forwards and backwards alike (ISO 8855 signs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from whonetd.evaluation.metrics import CHALLENGING_GROUPS

DS_M: Final = 0.5  # distance grid step, m
DT_S: Final = 0.01  # physics time step, s (100 Hz)
G: Final = 9.80665  # standard gravity, m/s^2

SURFACES: Final = ("dry", "wet", "gravel", "dirt")
"""Surface codes used in the route arrays (index into this tuple)."""

CHALLENGING: Final = CHALLENGING_GROUPS
"""The paper's challenging scenarios (section 2.1), the groups whonet-eval scores on 10 s."""
LONG: Final = ("town", "country", "mixed")
"""The longer mixed drives, scored on 30-180 s outages."""
SCENARIOS: Final = (*CHALLENGING, *LONG)
"""Scenario names, challenging ones first."""


@dataclass(frozen=True)
class DriverStyle:
    """How the driver uses the pedals: accelerations in m/s^2, lateral budget in m/s^2."""

    accel_mps2: float
    brake_mps2: float
    lat_mps2: float
    hard_brake_mps2: float


@dataclass
class Profile:
    """A drive's kinematic truth on the physics grid (``DT_S``), rear-axle centre.

    ``v_mps`` is signed (negative backwards), ``kappa_1pm`` the steering curvature (1/m,
    left positive), ``surface`` an index into :data:`SURFACES`, ``abs_demand`` true where the
    driver brakes harder than the road can give (ABS will cycle there).
    """

    t_s: np.ndarray
    v_mps: np.ndarray
    kappa_1pm: np.ndarray
    surface: np.ndarray
    abs_demand: np.ndarray


class _Route:
    """Accumulates a route on the distance grid, one manoeuvre after another."""

    def __init__(self, rng: np.random.Generator, style: DriverStyle, surface: int) -> None:
        self.rng = rng
        self.style = style
        self.surface = surface
        self.forced_surface: int | None = None
        self.kappa: list[np.ndarray] = []
        self.vlim: list[np.ndarray] = []
        self.surf: list[np.ndarray] = []
        self.direction: list[np.ndarray] = []
        self.brake: list[np.ndarray] = []
        self.accel: list[np.ndarray] = []
        self.hard: list[np.ndarray] = []
        self.n = 0
        self.stops: list[tuple[int, float]] = []
        self.est_time_s = 0.0

    def _add(
        self,
        kappa: np.ndarray,
        vlim_mps: float,
        direction: int = 1,
        brake: float | None = None,
        surface: int | None = None,
    ) -> None:
        """Append grid points with a curvature array and one speed limit."""
        n = len(kappa)
        if n == 0:
            return
        surf = self.surface if surface is None else surface
        if self.forced_surface is not None:
            surf = self.forced_surface
        self.kappa.append(kappa)
        self.vlim.append(np.full(n, vlim_mps))
        self.surf.append(np.full(n, surf, dtype=np.int8))
        self.direction.append(np.full(n, direction, dtype=np.int8))
        self.brake.append(np.full(n, self.style.brake_mps2 if brake is None else brake))
        self.accel.append(np.full(n, self.style.accel_mps2))
        self.hard.append(np.zeros(n, dtype=bool))
        self.n += n
        self.est_time_s += n * DS_M / max(0.6 * vlim_mps, 1.0)

    def straight(self, length_m: float, vlim_mps: float, **kw: object) -> None:
        """Drive straight on for ``length_m``."""
        self._add(np.zeros(max(int(length_m / DS_M), 1)), vlim_mps, **kw)  # type: ignore[arg-type]

    def arc(self, angle_deg: float, radius_m: float, vlim_mps: float, **kw: object) -> None:
        """Turn ``angle_deg`` (left positive) on a circle of ``radius_m``."""
        length = abs(math.radians(angle_deg)) * radius_m
        k = math.copysign(1.0 / radius_m, angle_deg)
        self._add(np.full(max(int(length / DS_M), 1), k), vlim_mps, **kw)  # type: ignore[arg-type]

    def stop(self, dwell_s: float) -> None:
        """Come to rest at the current point and wait ``dwell_s``.

        The stop point keeps the direction of the leg that arrives at it, so that the
        direction looked up ahead of the car (``ceil``) flips only once it moves off.
        """
        if self.stops and self.stops[-1][0] == self.n - 1:
            self.stops[-1] = (self.n - 1, self.stops[-1][1] + dwell_s)
            self.est_time_s += dwell_s
            return
        last = int(self.direction[-1][-1]) if self.direction else 1
        self.straight(DS_M, 0.0, direction=last)
        self.stops.append((self.n - 1, dwell_s))
        self.est_time_s += dwell_s + 6.0

    def slow_to(self, vlim_mps: float, length_m: float) -> None:
        """A stretch with a lower limit (give way, speed hump, queue)."""
        self.straight(length_m, vlim_mps)

    def hard_brake(self, v_from_mps: float, v_to_mps: float) -> None:
        """A sudden brake from cruise: a zone where the driver may brake at the hard rate."""
        decel = self.style.hard_brake_mps2
        zone = (v_from_mps**2 - v_to_mps**2) / (2 * decel) + 8.0
        self.straight(zone, v_from_mps + 5.0, brake=decel)
        self.hard[-1][:] = True
        if v_to_mps < 0.5:
            self.stop(float(self.rng.uniform(1.0, 3.0)))
        else:
            self.straight(15.0, v_to_mps)

    def reverse(self, length_m: float, kappa_1pm: float) -> None:
        """Stop, reverse ``length_m`` with a fixed steering curvature, stop again."""
        self.stop(float(self.rng.uniform(1.0, 3.0)))
        n = max(int(length_m / DS_M), 2)
        self._add(np.full(n, kappa_1pm), float(self.rng.uniform(1.2, 2.2)), direction=-1)
        self.stop(float(self.rng.uniform(1.0, 3.0)))

    def arrays(self) -> dict[str, np.ndarray]:
        """The route's grid arrays, concatenated."""
        return {
            "kappa": np.concatenate(self.kappa),
            "vlim": np.concatenate(self.vlim),
            "surface": np.concatenate(self.surf),
            "direction": np.concatenate(self.direction),
            "brake": np.concatenate(self.brake),
            "accel": np.concatenate(self.accel),
            "hard": np.concatenate(self.hard),
        }


# ---------------------------------------------------------------- manoeuvres


def _junction_turn(r: _Route, left: bool) -> None:
    """A 90-degree junction turn of radius 7-14 m (left turns tighter, as in the UK)."""
    radius = r.rng.uniform(7.0, 10.0) if left else r.rng.uniform(9.0, 14.0)
    r.arc(90.0 if left else -90.0, radius, 9.0)


def _roundabout(r: _Route, approach_mps: float) -> None:
    """A UK roundabout: give way, left deflection in, clockwise round, left out.

    Net turn by exit: 1st +90 deg (left), 2nd 0 (straight), 3rd -90 (right), 4th -180 (back).
    """
    rng = r.rng
    r.slow_to(min(approach_mps, rng.uniform(5.0, 9.0)), rng.uniform(20.0, 40.0))
    if rng.random() < 0.35:
        r.stop(float(rng.uniform(0.8, 6.0)))
    radius = rng.choice([rng.uniform(6.0, 9.0), rng.uniform(12.0, 30.0)], p=[0.2, 0.8])
    exit_no = int(rng.choice([1, 2, 3, 4], p=[0.25, 0.35, 0.3, 0.1]))
    net = 90.0 * (2 - exit_no)
    defl = rng.uniform(20.0, 35.0)
    circ = max(2 * defl - net, 20.0)
    defl = (net + circ) / 2
    r.arc(defl, rng.uniform(15.0, 25.0), 14.0)
    r.arc(-circ, float(radius), 14.0)
    r.arc(defl, rng.uniform(15.0, 25.0), 14.0)


def _lane_change(r: _Route, vlim_mps: float) -> None:
    """An S of two shallow arcs that shifts the car one lane (h = 3.5 m) over 80-160 m.

    Each arc turns ``theta = 2 h / L`` over ``L/2``, radius ``L^2 / (4 h)`` (~700 m).
    """
    length = r.rng.uniform(80.0, 160.0)
    theta = 2 * 3.5 / length
    radius = (length / 2) / theta
    sign = 1.0 if r.rng.random() < 0.5 else -1.0
    r.arc(sign * math.degrees(theta), radius, vlim_mps)
    r.arc(-sign * math.degrees(theta), radius, vlim_mps)


def _town_block(r: _Route) -> None:
    """A town street to the next junction, then what happens there."""
    rng = r.rng
    vlim = rng.uniform(8.5, 14.0)  # 20-30 mph streets
    r.straight(rng.uniform(40.0, 250.0), vlim)
    if rng.random() < 0.3:
        r.arc(rng.uniform(-25.0, 25.0), rng.uniform(40.0, 120.0), vlim)
    u = rng.random()
    if u < 0.3:
        r.stop(float(rng.exponential(12.0) + 1.0))  # lights or give way
        _junction_turn(r, bool(rng.random() < 0.5))
    elif u < 0.5:
        _junction_turn(r, bool(rng.random() < 0.5))
    elif u < 0.65:
        _roundabout(r, vlim)
    elif u < 0.75:  # queue: stop-and-go crawl
        for _ in range(int(rng.integers(2, 6))):
            r.straight(rng.uniform(3.0, 15.0), rng.uniform(2.0, 5.0))
            r.stop(float(rng.uniform(1.0, 8.0)))
    elif u < 0.8:  # park and pull out again
        r.stop(float(rng.uniform(2.0, 20.0)))
        r.reverse(rng.uniform(5.0, 20.0), float(rng.choice([-1, 1]) * rng.uniform(0.0, 0.12)))
    elif u < 0.85:
        r.slow_to(rng.uniform(3.0, 6.0), rng.uniform(5.0, 15.0))  # speed hump
    elif u < 0.9:
        r.hard_brake(min(vlim, 13.0), float(rng.choice([0.0, rng.uniform(2.0, 6.0)])))


def _country_block(r: _Route) -> None:
    """A stretch of A/B road: straights and bends, now and then loose surface or a junction."""
    rng = r.rng
    vlim = rng.uniform(17.0, 27.0)
    r.straight(rng.uniform(80.0, 700.0), vlim)
    loose = rng.random() < 0.08 and r.forced_surface is None
    saved = r.surface
    if loose:
        r.surface = int(rng.choice([2, 3]))
        vlim = rng.uniform(7.0, 12.0)
    for _ in range(int(rng.integers(1, 4))):
        r.arc(float(rng.choice([-1, 1]) * rng.uniform(10.0, 90.0)), rng.uniform(40.0, 350.0), vlim)
        r.straight(rng.uniform(10.0, 120.0), vlim)
    r.surface = saved
    u = rng.random()
    if u < 0.1:
        r.stop(float(rng.uniform(1.0, 10.0)))
        _junction_turn(r, bool(rng.random() < 0.5))
    elif u < 0.22:
        _roundabout(r, vlim)
    elif u < 0.27:
        r.hard_brake(vlim, float(rng.uniform(3.0, 10.0)))
    elif u < 0.3:
        r.reverse(rng.uniform(6.0, 15.0), float(rng.uniform(-0.15, 0.15)))  # three-point turn


def _motorway_block(r: _Route, lo: float = 28.0, hi: float = 33.0, traffic: bool = True) -> None:
    """Motorway: long straights, gentle curves, lane changes, now and then slower traffic."""
    rng = r.rng
    vlim = rng.uniform(lo, hi)
    r.straight(rng.uniform(300.0, 2500.0), vlim)
    u = rng.random()
    if u < 0.4:
        r.arc(float(rng.choice([-1, 1]) * rng.uniform(3.0, 25.0)), rng.uniform(900.0, 3000.0), vlim)
    elif u < 0.75:
        _lane_change(r, vlim)
    elif u < 0.85 and traffic:
        r.straight(rng.uniform(300.0, 1200.0), rng.uniform(12.0, 22.0))  # traffic


# ---------------------------------------------------------------- scenarios


def _sharp_turn_block(r: _Route) -> None:
    """Successive left-right turns and tight S-bends at town speed."""
    rng = r.rng
    r.straight(rng.uniform(10.0, 60.0), rng.uniform(8.0, 12.0))
    if rng.random() < 0.6:
        sign = 1.0 if rng.random() < 0.5 else -1.0
        r.arc(sign * 90.0, rng.uniform(6.0, 12.0), 12.0)
        r.straight(rng.uniform(8.0, 40.0), rng.uniform(7.0, 11.0))
        r.arc(-sign * 90.0, rng.uniform(6.0, 12.0), 12.0)
    else:
        for _ in range(int(rng.integers(2, 5))):
            angle = float(rng.choice([-1, 1]) * rng.uniform(45.0, 100.0))
            r.arc(angle, rng.uniform(10.0, 30.0), 12.0)


def _scenario_block(name: str, r: _Route) -> None:
    """Append one block of the given scenario's route."""
    rng = r.rng
    if name == "motorway":
        _motorway_block(r, 23.0, 27.0, traffic=False)  # Table A4: 83-97 km/h
    elif name == "roundabout":
        r.straight(rng.uniform(60.0, 300.0), rng.uniform(11.0, 16.0))
        _roundabout(r, 14.0)
    elif name == "acceleration_changes":
        for _ in range(3):
            r.straight(rng.uniform(60.0, 180.0), rng.uniform(10.0, 21.0))
    elif name == "hard_brake":
        vc = rng.uniform(14.0, 24.0)
        r.straight(rng.uniform(100.0, 400.0), vc)
        r.hard_brake(vc, float(rng.choice([0.0, rng.uniform(2.0, 0.4 * vc)])))
    elif name == "sharp_turns":
        _sharp_turn_block(r)
    elif name == "wet_road":
        if rng.random() < 0.6:
            _country_block(r)
        else:
            _town_block(r)
        if rng.random() < 0.25:
            r.hard_brake(rng.uniform(12.0, 20.0), float(rng.uniform(0.0, 6.0)))
    elif name == "town":
        _town_block(r)
    elif name == "country":
        _country_block(r) if rng.random() < 0.9 else _town_block(r)
    else:
        raise ValueError(f"unknown scenario {name!r}")


def _mixed_blocks(r: _Route, until_s: float) -> None:
    """Town, country, motorway, country, town: phases of a few minutes each, repeated."""
    rng = r.rng
    phases = ("town", "country", "motorway", "country")
    k = 0
    while r.est_time_s < until_s:
        phase = phases[k % len(phases)]
        end = r.est_time_s + rng.uniform(60.0, 300.0)
        while r.est_time_s < min(end, until_s):
            if phase == "motorway":
                _motorway_block(r)
            elif phase == "town":
                _town_block(r)
            else:
                _country_block(r)
        k += 1


START_SPEED_MPS: Final = {
    "motorway": (23.0, 26.0),
    "roundabout": (10.0, 14.0),
    "acceleration_changes": (10.0, 20.0),
    "hard_brake": (14.0, 22.0),
    "sharp_turns": (3.0, 9.0),
    "wet_road": (12.0, 19.0),
}
"""Short challenging drives start at speed (cut from a longer drive, as the paper's are)."""


def driver_style(scenario: str, rng: np.random.Generator) -> DriverStyle:
    """Draw a driver for the scenario: pedal rates and lateral budget in m/s^2."""
    temper = rng.uniform(0.85, 1.2)
    accel, brake, lat = 1.6 * temper, 2.0 * temper, 2.8 * temper
    if scenario == "acceleration_changes":
        accel, brake = rng.uniform(2.2, 2.9), rng.uniform(2.2, 2.8)
    if scenario == "sharp_turns":
        lat = rng.uniform(3.4, 4.2)
    if scenario == "motorway":
        accel, brake = 0.5, 0.6
    return DriverStyle(accel, brake, lat, hard_brake_mps2=rng.uniform(5.8, 7.5))


def plan(
    scenario: str,
    duration_s: float,
    rng: np.random.Generator,
    base_surface: int,
    friction: dict[int, float],
    forced_surface: int | None = None,
) -> tuple[dict[str, np.ndarray], list[tuple[int, float]], float, DriverStyle]:
    """Build the distance-grid route of ``scenario`` long enough for ``duration_s``.

    Returns the grid arrays, the stops (grid index, dwell s), the start speed (m/s) and the
    driver. ``friction`` maps surface code to the peak friction coefficient, which caps the
    driver's accelerations (``a <= 0.85 mu g`` braking, ``0.9 mu g`` x front-load share
    for a front-wheel-drive car).
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIOS)}")
    style = driver_style(scenario, rng)
    r = _Route(rng, style, base_surface)
    r.forced_surface = forced_surface
    lo, hi = START_SPEED_MPS.get(scenario, (0.0, 0.0))
    v0 = float(rng.uniform(lo, hi)) if hi > 0 else 0.0
    target = 1.4 * duration_s + 60.0
    if v0 == 0.0:
        r.stop(float(rng.uniform(1.0, 3.0)))  # parked with the engine running
    if scenario in LONG and v0 == 0.0 and rng.random() < 0.4:
        r.straight(2.0, 1.0)
        r.reverse(rng.uniform(4.0, 10.0), float(rng.uniform(-0.15, 0.15)))  # out of a parking bay
    if v0 > 0:
        r.straight(30.0, v0)
    while r.est_time_s < target:
        if scenario == "mixed":
            _mixed_blocks(r, target)
        else:
            _scenario_block(scenario, r)
    g = r.arrays()
    g["mu"] = np.array([friction[i] for i in range(len(SURFACES))])[g["surface"].astype(int)]
    g["abs_demand"] = g["hard"] & (g["brake"] > 0.85 * g["mu"] * G)
    g["brake"] = np.minimum(g["brake"], 0.85 * g["mu"] * G)
    g["accel"] = np.minimum(g["accel"], 0.9 * g["mu"] * G * 0.55)
    lat = np.minimum(style.lat_mps2, 0.7 * g["mu"] * G)
    g["kappa"] = _smooth(g["kappa"], 9)  # clothoid-like transitions over ~4.5 m
    with np.errstate(divide="ignore"):
        vcurve = np.sqrt(lat / np.abs(g["kappa"]))
    g["vlim"] = np.minimum(g["vlim"], vcurve)
    return g, r.stops, v0, style


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples (edges padded with the end values)."""
    if n <= 1 or len(x) < 2:
        return x.astype(float)
    pad = np.pad(x.astype(float), (n // 2, n - 1 - n // 2), mode="edge")
    c = np.cumsum(np.insert(pad, 0, 0.0))
    return (c[n:] - c[:-n]) / n


def speed_profile(
    grid: dict[str, np.ndarray], stops: list[tuple[int, float]], v0_mps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Speed on the grid (m/s, unsigned) after the braking and acceleration passes."""
    vlim2 = grid["vlim"] ** 2
    stop_idx = np.array([i for i, _ in stops], dtype=int)
    if len(stop_idx):
        vlim2[stop_idx] = 0.0
    # backward pass: v_i^2 <= min_{j>=i} (vlim_j^2 + B_j - B_i), B = cumulative 2 b ds
    b = np.concatenate([[0.0], np.cumsum(2 * grid["brake"][:-1] * DS_M)])
    v2 = np.minimum.accumulate((vlim2 + b)[::-1])[::-1] - b
    # forward pass from the start speed: v_i^2 <= min_{j<=i} (v_j^2 - A_j) + A_i
    a = np.concatenate([[0.0], np.cumsum(2 * grid["accel"][1:] * DS_M)])
    v2[0] = min(v2[0], v0_mps**2)
    v2 = np.minimum.accumulate(v2 - a) + a
    return np.sqrt(np.maximum(v2, 0.0)), stop_idx


def to_time(
    grid: dict[str, np.ndarray],
    stops: list[tuple[int, float]],
    v0_mps: float,
    duration_s: float,
    preroll_s: float,
) -> Profile | None:
    """Turn the grid into a time history on ``DT_S`` from ``-preroll_s`` to ``duration_s``.

    Returns None when the route is too short for ``duration_s`` (the caller extends it).
    """
    v, _ = speed_profile(grid, stops, v0_mps)
    s = np.arange(len(v)) * DS_M
    vm = v[:-1] + v[1:]
    dt = np.where(vm > 1e-9, 2 * DS_M / np.maximum(vm, 1e-9), 0.0)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    dwell = np.zeros(len(v))
    for i, d in stops:
        dwell[i] = d
    # a stop point is visited twice: arrival at t, departure at t + dwell
    t_dep = t + np.cumsum(dwell)
    t_arr = t_dep - dwell
    tt = np.empty(2 * len(v))
    ss = np.empty(2 * len(v))
    tt[0::2], tt[1::2] = t_arr, t_dep
    ss[0::2], ss[1::2] = s, s
    keep = np.concatenate([[True], np.diff(tt) > 0])
    tt, ss = tt[keep], ss[keep]
    if tt[-1] < duration_s + 5.0:
        return None
    n = round((duration_s + preroll_s + 0.5) / DT_S) + 1
    tg = np.arange(n) * DT_S - preroll_s
    i0 = round(preroll_s / DT_S)
    # pre-roll: constant start speed before t = 0
    s_raw = np.interp(np.maximum(tg, 0.0), tt, ss) + np.minimum(tg, 0.0) * v0_mps
    # direction of the grid point the car is moving onto; it flips only while at rest
    ahead = np.clip(np.ceil(s_raw / DS_M - 1e-9).astype(int), 0, len(v) - 1)
    vel = np.gradient(s_raw, DT_S) * grid["direction"][ahead]
    vel = _smooth(_smooth(vel, 31), 31)  # ~0.6 s of pedal smoothing (finite jerk)
    vel[np.abs(vel) < 1e-6] = 0.0
    if v0_mps == 0.0:
        vel[:i0] = 0.0
    speed = np.abs(vel)
    s_t = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT_S)])
    s_t = np.maximum(s_t - s_t[i0], 0.0)
    idx = np.clip((s_t / DS_M).astype(int), 0, len(v) - 1)
    kappa = np.interp(s_t, s, grid["kappa"])
    return Profile(
        t_s=tg,
        v_mps=vel,
        kappa_1pm=np.where(tg < 0.0, 0.0, kappa),
        surface=grid["surface"][idx],
        abs_demand=grid["abs_demand"][idx],
    )


def build_profile(
    scenario: str,
    duration_s: float,
    rng: np.random.Generator,
    base_surface: int,
    friction: dict[int, float],
    forced_surface: int | None = None,
    preroll_s: float = 1.0,
) -> tuple[Profile, DriverStyle]:
    """Plan a route for ``scenario`` and return its time history of at least ``duration_s``."""
    factor = 1.0
    for _ in range(8):
        grid, stops, v0, style = plan(
            scenario, duration_s * factor, rng, base_surface, friction, forced_surface
        )
        prof = to_time(grid, stops, v0, duration_s, preroll_s)
        if prof is not None:
            return prof, style
        factor *= 1.6
    raise RuntimeError(f"could not plan a {duration_s} s {scenario} route")
