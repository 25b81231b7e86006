"""Shared test helpers: paths, a reference-layout frame encoder and a tiny ASC writer."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import can
import cantools
from pyproj import Geod

REPO = Path(__file__).resolve().parents[1]
PACKAGED_CONFIG = REPO / "whonetd" / "data" / "whonetd.toml"
REFERENCE_DBC = REPO / "whonetd" / "data" / "dbc" / "whonet.dbc"
SHARED = REPO.parent / "shared"
FORD_DBC = SHARED / "dbc" / "ford_lincoln_base_pt.dbc"
T0 = 1765533600.0  # 2025-12-12 10:00:00 UTC
#: The calibration object of ?STATUS and the state file: each learnt state with its 1-sigma.
CALIBRATION_KEYS = {
    "receiver_order",
    "wheel_scale",
    "wheel_scale_sigma",
    "yaw_bias_deg_s",
    "yaw_bias_sigma_deg_s",
    "yaw_scale_error",
    "yaw_scale_error_sigma",
}
#: gpsd lives in /usr/sbin, which a non-root PATH may lack.
SBIN_PATH = os.environ.get("PATH", "") + ":/usr/sbin:/sbin"

_DB = cantools.database.load_file(REFERENCE_DBC)


def tool(name: str) -> ModuleType:
    """``tools/NAME.py`` as a module (tools/ is not a package), registered in sys.modules so
    that its dataclasses resolve their own annotations."""
    import sys

    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def encode(name: str, t: float, **signals: float) -> can.Message:
    """A reference-layout frame encoded by cantools from the shipped DBC."""
    message = _DB.get_message_by_name(name)
    full = {s.name: 0 for s in message.signals}
    full.update(signals)
    return can.Message(
        timestamp=t,
        arbitration_id=message.frame_id,
        is_extended_id=False,
        data=message.encode(full),
        dlc=8,
    )


def straight_drive(
    seconds: float,
    speed_mps: float = 20.0,
    radius_m: float = 0.30,
    course_deg: float = 90.0,
    lat0: float = 52.40,
    lon0: float = -1.50,
    gnss: bool = True,
) -> list[can.Message]:
    """A straight constant-speed drive: wheels and yaw at 50 Hz, GNSS at 10 Hz."""
    geod = Geod(ellps="WGS84")
    w = speed_mps / radius_m
    frames: list[can.Message] = []
    for i in range(round(seconds * 50)):
        t = T0 + i * 0.02
        frames.append(
            encode(
                "WHEEL_SPEEDS",
                t,
                WHEEL_SPEED_FL=w,
                WHEEL_SPEED_FR=w,
                WHEEL_SPEED_RL=w,
                WHEEL_SPEED_RR=w,
            )
        )
        frames.append(encode("YAW_RATE", t + 0.001, YAW_RATE=0.0))
        if gnss and i % 5 == 0:
            lon, lat, _ = geod.fwd(lon0, lat0, course_deg, speed_mps * i * 0.02)
            frames.append(
                encode(
                    "GNSS_STATUS",
                    t + 0.002,
                    FIX_TYPE=3,
                    NUM_SATS=10,
                    HDOP=0.9,
                    SPEED=speed_mps,
                    COURSE=course_deg,
                )
            )
            frames.append(encode("GNSS_POSITION", t + 0.003, LATITUDE=lat, LONGITUDE=lon))
    return frames


def asc_line(msg: can.Message, t0: float = T0) -> str:
    """One ASC frame line, timestamps relative to the header date ``t0``."""
    data = " ".join(f"{b:02X}" for b in msg.data)
    return f"{msg.timestamp - t0:.6f} 1  {msg.arbitration_id:X} Rx d {len(msg.data)} {data}"


def write_asc(path: Path, frames: Iterable[can.Message | str], t0: float = T0) -> Path:
    """An ASC log whose header date is ``t0`` (UTC); strings are written as raw lines."""
    stamp = _asc_date(t0)
    lines = [
        f"date {stamp}",
        "base hex  timestamps absolute",
        "internal events logged",
        f"Begin Triggerblock {stamp}",
    ]
    lines += [item if isinstance(item, str) else asc_line(item, t0) for item in frames]
    lines.append("End TriggerBlock")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _asc_date(t0: float) -> str:
    from datetime import UTC, datetime

    d = datetime.fromtimestamp(t0, tz=UTC)
    hour = d.hour % 12 or 12
    ampm = "am" if d.hour < 12 else "pm"
    ms = round((t0 - math.floor(t0)) * 1000)
    return f"{d:%a %b %d} {hour:02d}:{d:%M:%S}.{ms:03d} {ampm} {d.year}"


def write_config(path: Path, text: str) -> Path:
    """A config file next to a copy-free reference to the shipped DBC (absolute path)."""
    path.write_text(text.replace("@DBC@", str(REFERENCE_DBC)), encoding="utf-8")
    return path


REFERENCE_SIGNALS = """
[signals]
wheel_fl = "WHEEL_SPEEDS.WHEEL_SPEED_FL"
wheel_fr = "WHEEL_SPEEDS.WHEEL_SPEED_FR"
wheel_rl = "WHEEL_SPEEDS.WHEEL_SPEED_RL"
wheel_rr = "WHEEL_SPEEDS.WHEEL_SPEED_RR"
yaw_rate = "YAW_RATE.YAW_RATE"
gnss_lat = "GNSS_POSITION.LATITUDE"
gnss_lon = "GNSS_POSITION.LONGITUDE"
gnss_fix = "GNSS_STATUS.FIX_TYPE"
gnss_hdop = "GNSS_STATUS.HDOP"
gnss_speed = "GNSS_STATUS.SPEED"
gnss_course = "GNSS_STATUS.COURSE"
"""

REFERENCE_CONFIG = (
    """
[can]
dbc = ["@DBC@"]
"""
    + REFERENCE_SIGNALS
    + """
[model]
path = "none"
"""
)


def _toml_value(value: Any) -> str:
    """One TOML value: strings and lists of strings as JSON (a subset of TOML), numbers, bools."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, Path):
        value = str(value)
    return json.dumps(value)


def reference_config(path: Path, extra: str = "", **tables: dict[str, Any]) -> Path:
    """Write a config for the reference layout to ``path``: the shipped DBC, its signals and
    no model, plus ``tables`` (``can={"interface": "virtual"}``, ``output={...}``) merged
    key by key over that, and ``extra`` TOML text at the end. Relative paths in it are
    relative to ``path``, as in any config."""
    merged: dict[str, dict[str, Any]] = {"can": {"dbc": [str(REFERENCE_DBC)]}, "model": {}}
    merged["model"]["path"] = "none"
    for name, keys in tables.items():
        merged.setdefault(name, {}).update(keys)
    lines = []
    for name, keys in merged.items():
        lines.append(f"[{name}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in keys.items()]
        lines.append("")
    text = "\n".join(lines) + REFERENCE_SIGNALS + "\n" + extra
    path.write_text(text, encoding="utf-8")
    return path


def free_port() -> int:
    """A loopback TCP port nobody listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def gpsfake_available() -> str | None:
    """Why the gpsfake tests cannot run here, or None when they can."""
    if shutil.which("gpsfake") is None:
        return "gpsfake not installed (apt: gpsd-clients)"
    if shutil.which("gpsd", path=SBIN_PATH) is None:
        return "gpsd not installed (apt: gpsd)"
    return None


@contextlib.contextmanager
def gpsfake(
    log: Path | list[Path], port: int, pace_s: float = 0.02
) -> Iterator[subprocess.Popen[bytes]]:
    """Debian's gpsd on 127.0.0.1:``port`` replaying ``log`` once, ``pace_s`` between sentences
    (several logs: one fake receiver each, as gpsd with two devices); the calling test skips
    where gpsd or gpsfake is not installed.

    ``-n`` makes gpsd read the fake device without waiting for a client, so the test's
    client joins a running stream (as in a car) and may miss the first epochs.
    """
    import pytest

    reason = gpsfake_available()
    if reason:
        pytest.skip(reason)
    proc = _start_gpsfake(log, port, pace_s)
    if not _gpsd_listens(proc, port):  # gpsfake exits at times on a loaded machine: once more
        _stop(proc)
        proc = _start_gpsfake(log, port, pace_s)
    try:
        yield proc
    finally:
        _stop(proc)


def _start_gpsfake(log: Path | list[Path], port: int, pace_s: float) -> subprocess.Popen[bytes]:
    """gpsfake in a session of its own, so that :func:`_stop` ends its gpsd with it."""
    logs = [str(path) for path in (log if isinstance(log, list) else [log])]
    return subprocess.Popen(
        ["gpsfake", "-1", "-q", "-n", "-c", str(pace_s), "-P", str(port), *logs],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PATH": SBIN_PATH},
        start_new_session=True,
    )


def _gpsd_listens(proc: subprocess.Popen[bytes], port: int, within_s: float = 10.0) -> bool:
    """Whether gpsfake's gpsd accepts connections on ``port`` before gpsfake exits; polled
    with a 0.05 s connect timeout, at most ``within_s`` of attempts."""
    for _ in range(round(within_s / 0.05)):
        if proc.poll() is not None:
            return False
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.05):
            return True
        time.sleep(0.05)
    return False


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """End gpsfake's session: TERM, then KILL after 10 s."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
