"""A model and a state file belong to a car: calibration reset, car identity, fingerprints.

The reset runs end to end: a paced replay serving its socket, whonetctl on the Unix socket,
a raw client on the loopback TCP port (where the request is refused).
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
from helpers import free_port

from whonetd.config import load_config, packaged_config_path
from whonetd.core.fusion import Filter, FilterConfig, States
from whonetd.run import ctl
from whonetd.run.app import RunOptions, replay

REPO = Path(__file__).resolve().parents[1]
DRIVE = REPO / "examples" / "drive.asc"
RESET = b'?CALIBRATION={"reset":true};\n'


def test_filter_reset_calibration_restores_the_priors() -> None:
    cfg = FilterConfig()
    flt = Filter(cfg)
    snap = flt.snapshot()
    snap["x"][States.WHEEL_SCALE] = 1.031
    snap["x"][States.YAW_BIAS_RAD_S] = 0.004
    cov = np.array(snap["P"])
    cov[States.WHEEL_SCALE, States.EAST_M] = cov[States.EAST_M, States.WHEEL_SCALE] = 1e-4
    cov[States.WHEEL_SCALE, States.WHEEL_SCALE] = 1e-6
    cov[States.EAST_M, States.EAST_M] = cov[States.NORTH_M, States.NORTH_M] = 1.0  # PD
    snap["P"] = cov.tolist()
    snap["initialised"] = True
    flt.restore(snap, 0.0)
    assert flt.wheel_scale == 1.031
    flt.reset_calibration()
    assert (flt.wheel_scale, flt.yaw_bias_rad_s) == (1.0, 0.0)
    P = flt.P
    assert P[States.WHEEL_SCALE, States.WHEEL_SCALE] == cfg.wheel_scale_sigma0**2
    assert math.isclose(P[States.YAW_BIAS_RAD_S, States.YAW_BIAS_RAD_S], math.radians(1.0) ** 2)
    assert P[States.WHEEL_SCALE, States.EAST_M] == 0.0 and flt.initialised
    frozen = Filter(FilterConfig(calibrate=False))
    frozen.reset_calibration()
    assert np.all(frozen.P[States.CALIBRATION, :] == 0.0)


async def _request(where: int | Path, line: bytes) -> dict:
    """One request on the TCP port or the Unix socket; its first reply after VERSION."""
    if isinstance(where, int):
        reader, writer = await asyncio.open_connection("127.0.0.1", where)
    else:
        reader, writer = await asyncio.open_unix_connection(str(where))
    try:
        await reader.readline()  # VERSION
        writer.write(line)
        return json.loads(await reader.readline())
    finally:
        writer.close()


def test_reset_calibration_over_the_unix_socket_refused_on_tcp(tmp_path: Path) -> None:
    config = load_config(packaged_config_path()).with_changes(model=None)
    sock = tmp_path / "w.sock"
    port = free_port()
    options = RunOptions(replay=DRIVE, speed=25.0, socket=sock, tcp=f"127.0.0.1:{port}")

    async def main() -> tuple[dict, dict, dict, dict]:
        task = asyncio.create_task(replay(config, options))
        async with asyncio.timeout(60):
            while True:
                await asyncio.sleep(0.05)
                if not sock.exists():
                    continue
                code, out = await asyncio.to_thread(_ctl, str(sock), "status")
                before = json.loads(out)
                if abs(before["calibration"]["wheel_scale"] - 1.0) > 1e-3:
                    break
        code, out = await asyncio.to_thread(_ctl, str(sock), "reset-calibration")
        assert code == 0
        after = json.loads(out)
        refused = await _request(port, RESET)
        bad = await _request(sock, b'?CALIBRATION={"reset":1};\n')
        await task
        return before, after, refused, bad

    before, after, refused, bad = asyncio.run(main())
    assert before["class"] == after["class"] == "STATUS"
    # The tyre's and the gyro bias's states are back at their priors, sigmas included; the
    # gyro's sensitivity (the sensor's, not the tyre's) keeps what it had learnt.
    reset = after["calibration"]
    assert (reset["wheel_scale"], reset["wheel_scale_sigma"]) == (1.0, 0.03)
    assert (reset["yaw_bias_deg_s"], reset["yaw_bias_sigma_deg_s"]) == (0.0, 1.0)
    assert before["calibration"]["wheel_scale_sigma"] < 0.03
    assert reset["yaw_scale_error_sigma"] <= before["calibration"]["yaw_scale_error_sigma"]
    assert refused == {
        "class": "ERROR",
        "message": "Invalid CALIBRATION: refused on TCP: use the Unix socket",
    }
    assert bad == {"class": "ERROR", "message": 'Invalid CALIBRATION: expected {"reset":true}'}


def _ctl(path: str, command: str) -> tuple[int, str]:
    out = io.StringIO()
    return ctl.main(["--socket", path, command], out=out), out.getvalue()


# --- a model belongs to a car ---------------------------------------------------------------


def car_config(tmp_path: Path, vehicle: str = "", model: str = '"none"', name: str = "c.toml"):
    """The reference layout with a [vehicle] table and a model path."""
    from helpers import REFERENCE_CONFIG, write_config

    text = REFERENCE_CONFIG.replace('path = "none"', f"path = {model}")
    return load_config(write_config(tmp_path / name, text + f"\n[vehicle]\n{vehicle}\n"))


def test_mismatches_name_what_differs_from_the_training_car(tmp_path: Path) -> None:
    from whonetd.core import car

    config = car_config(tmp_path, "wheel_radius_m = 0.3\ntrack_width_m = 1.47")
    trained = car.identity(config, [1.02, 1.01, 1.04])
    assert trained["wheel_scale"] == 1.02 and trained["wheel_scale_range"] == [1.01, 1.04]
    assert trained["signals"]["wheel_fl"] == "WHEEL_SPEEDS.WHEEL_SPEED_FL"
    assert car.mismatches(trained, config) == []
    slightly = car_config(tmp_path, "wheel_radius_m = 0.305\ntrack_width_m = 1.47", name="s.toml")
    assert car.mismatches(trained, slightly) == []  # a re-measured radius, same car
    gnss = config.with_changes(units=dataclasses.replace(config.units, gnss_quality_good=(0.0,)))
    assert car.mismatches(trained, gnss) == []  # the GNSS's mapping is not the car's motion
    assert car.fingerprint(gnss, None) == car.fingerprint(config, None)
    other = car_config(tmp_path, "wheel_radius_m = 0.34\ntrack_width_m = 1.62", name="o.toml")
    other = other.with_changes(signals={**other.signals, "yaw_rate": ("YAW_RATE", "ACCEL_Y")})
    assert car.mismatches(trained, other) == [
        'yaw_rate "YAW_RATE.ACCEL_Y" (trained with "YAW_RATE.YAW_RATE")',
        "wheel_radius_m 0.34 (trained with 0.3)",
        "track_width_m 1.62 (trained with 1.47)",
    ]


def shipped_model_for(tmp_path: Path, car_entry: dict) -> Path:
    """The shipped model pair copied, its sidecar naming the car it was trained for."""
    import shutil

    models = REPO / "whonetd" / "data" / "models"
    model = tmp_path / "car.onnx"
    shutil.copy(models / "whonet.onnx", model)
    side = json.loads((models / "whonet.json").read_text())
    side["car"] = car_entry
    model.with_suffix(".json").write_text(json.dumps(side))
    return model


def test_the_daemon_warns_once_at_start_when_the_model_is_another_cars(
    tmp_path: Path, caplog
) -> None:
    from whonetd.core import car
    from whonetd.run.daemon import Daemon, DaemonOptions

    trained = car.identity(car_config(tmp_path, "track_width_m = 1.47"))
    shipped_model_for(tmp_path, trained)
    same = car_config(tmp_path, "track_width_m = 1.47", model='"car.onnx"')
    caplog.set_level("WARNING")
    Daemon(same, DaemonOptions(), env={})
    assert "trained for another car" not in caplog.text
    other = car_config(tmp_path, "track_width_m = 1.70", model='"car.onnx"', name="o.toml")
    Daemon(other, DaemonOptions(), env={})
    lines = [r.getMessage() for r in caplog.records if "trained for another car" in r.getMessage()]
    assert lines == [
        f"car.onnx: model was trained for another car than {other.label} describes: "
        "track_width_m 1.7 (trained with 1.47)"
    ]


def calibrated_snapshot(config) -> dict:
    """The pipeline's snapshot after the example drive: wheel scale moved off 1."""
    from whonetd.run.app import build_pipeline
    from whonetd.shell.replay import LogFrames

    pipeline = build_pipeline(config)
    for msg in LogFrames(DRIVE):
        pipeline.feed(msg)
    snap = pipeline.snapshot()
    assert snap is not None and abs(pipeline.filter.wheel_scale - 1.0) > 1e-3
    return snap


def test_state_calibration_dropped_position_kept_when_the_car_changed(tmp_path: Path) -> None:
    from whonetd.run.daemon import STATE_KEY, Daemon, DaemonOptions
    from whonetd.shell import state

    config = car_config(tmp_path, "antenna_forward_m = 1.2")
    path = tmp_path / "state.json"
    options = DaemonOptions(state_path=path)
    saver = Daemon(config, options, env={})
    snap = calibrated_snapshot(config)
    scale = snap["filter"]["x"][States.WHEEL_SCALE]
    state.save_state(path, {STATE_KEY: snap, "car": saver.fingerprint}, now_unix=1e9)

    yaw_scale = snap["filter"]["x"][States.YAW_SCALE_ERROR]
    assert yaw_scale != 0.0

    def restored(cfg) -> tuple[bool, float, float, float]:
        daemon = Daemon(cfg, options, env={})
        ok = daemon.restore_state(path)
        flt = daemon.pipeline.filter
        return ok, flt.wheel_scale, flt.east_m, flt.yaw_scale_error

    ok, kept_scale, east, kept_yaw_scale = restored(config)
    assert ok and kept_scale == scale and kept_yaw_scale == yaw_scale
    retyred = car_config(tmp_path, "antenna_forward_m = 1.2\nwheel_radius_m = 0.33", name="r.toml")
    ok, dropped_scale, east_after, _ = restored(retyred)
    assert ok and dropped_scale == 1.0 and east_after == east  # position kept
    flipped = config.with_changes(units=dataclasses.replace(config.units, yaw_rate_sign=-1))
    _, flipped_scale, _, flipped_yaw_scale = restored(flipped)
    assert flipped_scale == 1.0
    assert flipped_yaw_scale == 0.0  # another yaw-rate mapping: its sensitivity goes too
    shipped_model_for(tmp_path, {})
    with_model = car_config(tmp_path, "antenna_forward_m = 1.2", model='"car.onnx"', name="m.toml")
    assert restored(with_model)[1] == 1.0
