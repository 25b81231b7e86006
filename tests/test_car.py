"""A model and a state file belong to a car: calibration reset, car identity, fingerprints.

The reset runs end to end: a paced replay serving its socket, whonetctl on the Unix socket,
a raw client on the loopback TCP port (where the request is refused).
"""

from __future__ import annotations

import asyncio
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
    assert after["calibration"] == {"wheel_scale": 1.0, "yaw_bias_deg_s": 0.0}
    assert refused == {
        "class": "ERROR",
        "message": "Invalid CALIBRATION: refused on TCP: use the Unix socket",
    }
    assert bad == {"class": "ERROR", "message": 'Invalid CALIBRATION: expected {"reset":true}'}


def _ctl(path: str, command: str) -> tuple[int, str]:
    out = io.StringIO()
    return ctl.main(["--socket", path, command], out=out), out.getvalue()
