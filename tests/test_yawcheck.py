"""The yaw-rate mapping check: the gyro's turn against the rear wheels', and its advice."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest
from helpers import reference_config

from whonetd.core.yawcheck import OK, REVERSED, SCALE, VERDICT_TURN_RAD, YawCheck, advice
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
    assert check.verdict is None and advice(check) is None
    _corners(check, gain, 0.2 * VERDICT_TURN_RAD)
    assert check.verdict == verdict
    assert check.gain == pytest.approx(gain, rel=0.05)
    assert (advice(check) is None) == (verdict == OK)


def test_straight_road_and_walking_pace_say_nothing() -> None:
    """Steps whose wheels barely turn, or that creep, are not counted: a gyro bias on a
    straight would otherwise look like a gain, and the wheels' noise at 1 m/s like a turn."""
    check = YawCheck()
    for _ in range(100_000):
        check.add(math.radians(0.5) * 0.02, math.radians(0.2) * 0.02, 0.02, 25.0)
        check.add(math.radians(30.0) * 0.02, -math.radians(30.0) * 0.02, 0.02, 1.0)
    assert check.steps == 0 and check.verdict is None


@pytest.mark.parametrize(("sign", "warned"), [(1, False), (-1, True)])
def test_a_replay_with_the_yaw_rate_mirrored_says_to_flip_its_sign(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, sign: int, warned: bool
) -> None:
    """A simulated town drive replayed with the reference mapping turns with its wheels and
    draws no advice; with ``yaw_rate_sign = -1`` (the wrong one for this car) the replay
    warns once, naming the key to change."""
    log, _ = write_drive(simulate("town", 240.0, seed=5), tmp_path / "town.asc")
    config = reference_config(tmp_path / "c.toml", units={"yaw_rate_sign": sign})
    with caplog.at_level(logging.WARNING, logger="whonetd.run.app"):
        argv = ["--config", str(config), "--replay", str(log), "--fast"]
        assert main([*argv, "--output-jsonl", str(tmp_path / "fixes.jsonl")]) == 0
    advised = [r.getMessage() for r in caplog.records if "yaw_rate_sign" in r.getMessage()]
    assert len(advised) == int(warned)
    if warned:
        assert advised[0].startswith(f"{config}: the yaw rate turns against the wheels (gain -")


@pytest.mark.parametrize("car", ["hatchback", "van", "suv"])
def test_every_simulated_car_turns_with_its_wheels(tmp_path: Path, car: str) -> None:
    """Through the pipeline, a roundabout drive of each preset (a slipping driven axle, the
    van's and the SUV's own tyres, sideslip) passes: the gyro's gain on its rear wheels is
    within a few per cent of 1, as on every scenario simulated (0.87-1.05)."""
    from whonetd.config import load_config
    from whonetd.run.app import build_pipeline
    from whonetd.shell.replay import LogFrames

    log, _ = write_drive(simulate("roundabout", 180.0, seed=2, vehicle=car), tmp_path / "r.asc")
    pipeline = build_pipeline(load_config(reference_config(tmp_path / "c.toml")))
    for msg in LogFrames(log):
        pipeline.feed(msg)
    status = pipeline.yaw_check.status()
    assert status["verdict"] == OK
    assert status["gain"] == pytest.approx(1.0, abs=0.08)
