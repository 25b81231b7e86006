"""The yaw-rate mapping check: the gyro's turn against the rear wheels' and the GNSS track's."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import REFERENCE_SIGNALS, reference_config

from whonetd.core.yawcheck import OK, REVERSED, SCALE, VERDICT_TURN_RAD, MappingCheck, YawCheck
from whonetd.core.yawcheck import finding as yaw_finding
from whonetd.run.cli import main
from whonetd.sim import simulate
from whonetd.sim.drive import write_drive


def _corners(check: YawCheck, gain: float, turn_rad: float, speed_mps: float = 8.0) -> None:
    """Steps of 0.02 s through left and right corners at 20 deg/s by the wheels, the gyro
    (with a bias of 0.3 deg/s) read ``gain`` times as large, until ``turn_rad`` is turned."""
    rate, dt, turned, step = math.radians(20.0), 0.02, 0.0, 0
    while turned < turn_rad:
        wheel = rate * dt * (1 if (step // 200) % 2 == 0 else -1)
        check.add(gain * (wheel + math.radians(0.3) * dt), wheel, dt, speed_mps)
        turned += abs(wheel)
        step += 1


@pytest.mark.parametrize(
    ("gain", "verdict"),
    [(1.03, OK), (0.9, OK), (-1.0, REVERSED), (math.degrees(1.0), SCALE), (0.01745, SCALE)],
)
def test_the_verdict_is_the_gyros_gain_on_the_wheels(gain: float, verdict: str) -> None:
    """A right mapping reads about the wheels' turn; a mirrored one -1; deg/s read as rad/s
    57 times it, and rad/s read as deg/s a 57th. No verdict before a full turn of corners."""
    check = YawCheck()
    _corners(check, gain, 0.9 * VERDICT_TURN_RAD)
    assert check.verdict is None
    _corners(check, gain, 0.2 * VERDICT_TURN_RAD)
    assert check.verdict == verdict
    assert check.gain == pytest.approx(gain, rel=0.05)


def test_straight_road_and_walking_pace_say_nothing() -> None:
    """Steps whose gyro and wheels barely turn, or that creep, are not counted: a gyro bias
    on a straight would otherwise look like a gain, and the wheels' noise at 1 m/s like a
    turn."""
    check = YawCheck()
    for _ in range(100_000):
        check.add(math.radians(0.5) * 0.02, math.radians(0.2) * 0.02, 0.02, 25.0)
        check.add(math.radians(30.0) * 0.02, -math.radians(30.0) * 0.02, 0.02, 1.0)
    assert check.steps == 0 and check.verdict is None


def _drive(
    check: MappingCheck,
    *,
    gyro: float = 1.0,
    wheels: float = 1.0,
    east: float = 1.0,
    distance: float = 1.0,
    seconds: float = 120.0,
    wheel_gap: tuple[float, float] = (0.0, 0.0),
) -> None:
    """An S-bend course at 10 m/s (30 deg/s for 6 s each way, 4 s straight between), wheel
    steps every 0.02 s and 10 Hz fixes 0.1 m off the truth: the gyro's reading, the wheels'
    turn, the fixes' east and the wheels' distance read ``gyro``, ``wheels``, ``east`` and
    ``distance`` times the truth; no steps (a wheel gap) within ``wheel_gap`` s."""
    rng = np.random.default_rng(3)
    dt, speed, heading, x, y = 0.02, 10.0, 0.0, 0.0, 0.0  # heading counter-clockwise from east
    for i in range(round(seconds / dt)):
        t = (i + 1) * dt
        phase = t % 20.0
        rate = math.radians(30.0) * (1 if phase < 6 else -1 if 10 <= phase < 16 else 0)
        heading += rate * dt
        x, y = x + speed * dt * math.cos(heading), y + speed * dt * math.sin(heading)
        if not wheel_gap[0] <= t < wheel_gap[1]:
            check.step(gyro * rate * dt, wheels * rate * dt, dt, speed, distance * speed * dt)
        if i % 5 == 4:
            noise = rng.normal(0.0, 0.1, 2)
            check.fix(t, east * x + noise[0], y + noise[1])


@pytest.mark.parametrize(
    ("change", "found"),
    [
        ({}, None),
        ({"gyro": -1.0}, "sign"),
        ({"wheels": -1.0}, "wheels_swapped"),
        ({"east": -1.0}, "track_mirrored"),
        ({"gyro": math.degrees(1.0)}, "scale"),
        ({"distance": 3.6}, "distance"),
        ({"distance": 0.5}, "distance"),
        ({"distance": 1.15}, None),
    ],
)
def test_the_two_references_tell_which_mapping_is_wrong(
    change: dict[str, float], found: str | None
) -> None:
    """The gyro against both the wheels and the track: reversed against both is its sign;
    against the wheels alone the wheels are swapped left for right; against the track alone
    the fixes are mirrored; 57 times the turn is its unit. The wheels' distance 3.6 times the
    track's is km/h read as m/s, half of it a diameter given as the radius; 15 % is a radius
    the filter calibrates."""
    check = MappingCheck()
    _drive(check, **change)
    assert None not in (check.wheels.verdict, check.track.verdict, check.distance.verdict)
    result = yaw_finding(check)
    assert (None if result is None else result[0]) == found
    if found is None:
        assert check.track.gain == pytest.approx(1.0, abs=0.1)
        assert check.distance.gain == pytest.approx(1.0 / change.get("distance", 1.0), rel=0.02)


def test_a_wheel_gap_makes_no_track_pairs_from_a_gyro_that_was_not_summed() -> None:
    """Fixes through a wheel gap (no odometry steps, so no gyro sums) pair no turns: the
    track check sees the gyro only where its steps cover the chords."""
    whole, gapped = MappingCheck(), MappingCheck()
    _drive(whole)
    _drive(gapped, wheel_gap=(30.0, 90.0))
    assert gapped.track.steps < 0.6 * whole.track.steps
    assert gapped.track.gain == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize(
    ("mapping", "says"),
    [
        ({}, None),
        ({"yaw_rate_sign": -1}, "against the wheels and the GNSS track"),
        ({"swap": True}, "the left and right wheels look swapped in [signals]"),
    ],
)
def test_a_replay_says_what_in_the_mapping_looks_wrong(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, mapping: dict[str, object], says: str | None
) -> None:
    """A simulated town drive replayed with the reference mapping draws no advice; with
    ``yaw_rate_sign = -1`` (the wrong one for this car) the replay ends by saying the sign
    is reversed, and with the left and right wheels swapped in ``[signals]`` by saying so."""
    log, _ = write_drive(simulate("town", 240.0, seed=5), tmp_path / "town.asc")
    signals = REFERENCE_SIGNALS
    if mapping.get("swap"):
        for a, b in (("FL", "FR"), ("RL", "RR")):
            signals = signals.replace(f"SPEED_{a}", "@").replace(f"SPEED_{b}", f"SPEED_{a}")
            signals = signals.replace("@", f"SPEED_{b}")
    units = {"yaw_rate_sign": mapping["yaw_rate_sign"]} if "yaw_rate_sign" in mapping else {}
    config = reference_config(tmp_path / "c.toml", units=units)
    config.write_text(config.read_text().replace(REFERENCE_SIGNALS, signals))
    with caplog.at_level(logging.WARNING, logger="whonetd.run.app"):
        argv = ["--config", str(config), "--replay", str(log), "--fast"]
        assert main([*argv, "--output-jsonl", str(tmp_path / "fixes.jsonl")]) == 0
    advised = [r.getMessage() for r in caplog.records if "yaw rate" in r.getMessage()]
    if says is None:
        assert advised == []
    else:
        assert advised and advised[-1].startswith(f"{config}: ") and says in advised[-1]


@pytest.mark.parametrize("car", ["hatchback", "van", "suv"])
def test_every_simulated_car_turns_with_its_wheels_and_its_track(tmp_path: Path, car: str) -> None:
    """Through the pipeline, a roundabout drive of each preset (a slipping driven axle, the
    van's and the SUV's own tyres, sideslip), with its nominal radius and track, passes every
    check:
    the gyro's gain on its rear wheels and on its track, and the track's length on the
    wheels', are within a tenth of 1, as on every scenario, car and receiver simulated."""
    from whonetd.config import load_config
    from whonetd.run.app import build_pipeline
    from whonetd.shell.replay import LogFrames
    from whonetd.sim.vehicle import CARS

    log, _ = write_drive(simulate("roundabout", 180.0, seed=2, vehicle=car), tmp_path / "r.asc")
    preset = CARS[car]
    geometry = {"wheel_radius_m": preset.nominal_radius_m, "track_width_m": preset.track_m}
    pipeline = build_pipeline(load_config(reference_config(tmp_path / "c.toml", vehicle=geometry)))
    for msg in LogFrames(log):
        pipeline.feed(msg)
    status = pipeline.yaw_check.status()
    for reference in ("wheels", "track", "distance"):
        assert status[reference]["verdict"] == OK  # type: ignore[index]
        assert status[reference]["gain"] == pytest.approx(1.0, abs=0.1)  # type: ignore[index]
    assert status["advice"] is None


def test_the_trainer_says_which_logs_turn_against_their_mapping(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """whonet-train and whonet-eval cut every log into seconds through the same pipeline: a
    log whose gyro turns against its wheels and track is named with the advice, since a model
    trained on it would learn the mirror."""
    from whonetd.config import load_config
    from whonetd.learn.dataset import log_seconds

    log, _ = write_drive(simulate("town", 240.0, seed=5), tmp_path / "town.asc")
    for sign in (1, -1):
        config = load_config(reference_config(tmp_path / "c.toml", units={"yaw_rate_sign": sign}))
        with caplog.at_level(logging.WARNING, logger="whonetd.learn.dataset"):
            log_seconds(log, config)
    advised = [r.getMessage() for r in caplog.records if "yaw_rate_sign" in r.getMessage()]
    assert len(advised) == 1 and advised[0].startswith(f"{log}: the yaw rate turns against")
