"""The same end-to-end flow on a real SocketCAN ``vcan0``, three processes as in a car bench.

The daemon (``whonetd --interface socketcan --channel vcan0``) and the replayer (can-utils'
``canplayer``, else python-can's ``can.player``) are separate processes; this test is the
client on the daemon's socket. The kernel stamps the frames, so the drive is played at its
recorded pace (a short one). Skipped, with the reason, where the machine has no SocketCAN
or no vcan0 (``ip link add dev vcan0 type vcan && ip link set up vcan0``).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from helpers import reference_config

from whonetd.sim import Drive, simulate

pytestmark = pytest.mark.vcan

TIMEOUT_S = 60.0
DRIVE_S = 12.0


def vcan_unavailable(name: str = "vcan0") -> str | None:
    """Why this machine cannot run the vcan test, or None when it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN (no SocketCAN support)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        return f"no SocketCAN in this kernel: cannot create a CAN socket: {err.strerror}"
    try:
        sock.bind((name,))
    except OSError as err:
        return f"no {name} here ({err.strerror}): ip link add dev {name} type vcan"
    finally:
        sock.close()
    return None


def player_command(log: Path) -> list[str]:
    """canplayer from can-utils, else python-can's player, replaying ``log`` on vcan0."""
    if shutil.which("canplayer"):
        return ["canplayer", "-I", str(log)]
    return [sys.executable, "-m", "can.player", "-i", "socketcan", "-c", "vcan0", str(log)]


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short temporary directory (Unix socket paths are limited to 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="wd-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def write_candump(drive: Drive, path: Path) -> Path:
    """The drive as a candump .log on interface vcan0 (what canplayer replays)."""
    start = float(drive.params.start_epoch_s)
    f = drive.frames
    with can.Logger(path, channel="vcan0") as writer:
        for t, frame_id, data in zip(f.t_s, f.ids, f.data, strict=True):
            writer.on_message_received(
                can.Message(
                    timestamp=start + float(t),
                    arbitration_id=int(frame_id),
                    data=bytes(data),
                    is_extended_id=False,
                    channel="vcan0",
                )
            )
    return path


def cross_track_m(drive: Drive, lat: float, lon: float) -> float:
    """Distance (m) from (lat, lon) to the nearest 10 Hz point of the true track."""
    truth = drive.truth
    north = (truth["lat"] - lat) * 111_132.0
    east = (truth["lon"] - lon) * 111_320.0 * math.cos(math.radians(lat))
    return float(np.min(np.hypot(east, north)))


def collect_tpvs(path: Path, done: threading.Event, out: list[dict[str, Any]]) -> None:
    """Watch the daemon's socket and append every TPV to ``out`` until ``done`` is set."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(1.0)
        sock.connect(str(path))
        sock.sendall(b'?WATCH={"enable":true,"json":true};\n')
        buffer = b""
        while not done.is_set():
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                obj = json.loads(line)
                if obj["class"] == "TPV":
                    out.append(obj)


def test_vcan0_end_to_end_with_canplayer(short_dir: Path) -> None:
    reason = vcan_unavailable()
    if reason:
        pytest.skip(reason)
    drive = simulate("country", DRIVE_S, seed=21)
    log = write_candump(drive, short_dir / "drive.log")
    config = short_dir / "whonetd.toml"
    reference_config(config, vehicle={"antenna_forward_m": 1.2})
    sock = short_dir / "whonetd.sock"
    command = ["--config", str(config), "--interface", "socketcan", "--channel", "vcan0"]
    tpvs: list[dict[str, Any]] = []
    done = threading.Event()
    with (
        socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as notify,
        (short_dir / "whonetd.err").open("w") as stderr,
    ):
        notify.bind(str(short_dir / "notify"))
        notify.settimeout(TIMEOUT_S)
        daemon = subprocess.Popen(
            [sys.executable, "-m", "whonetd.run.cli", *command, "--socket", str(sock)],
            stderr=stderr,
            env={**os.environ, "NOTIFY_SOCKET": str(short_dir / "notify")},
        )
        try:
            assert b"READY=1" in notify.recv(4096)  # listening, bus open
            client = threading.Thread(target=collect_tpvs, args=(sock, done, tpvs), daemon=True)
            client.start()
            player = subprocess.run(player_command(log), timeout=TIMEOUT_S, check=False)
            assert player.returncode == 0
            threading.Event().wait(1.0)  # the last fixes of the drive
            done.set()
            client.join(TIMEOUT_S)
            daemon.send_signal(signal.SIGTERM)
            assert daemon.wait(TIMEOUT_S) == 0
        finally:
            done.set()
            if daemon.poll() is None:
                os.kill(daemon.pid, signal.SIGKILL)
                daemon.wait(TIMEOUT_S)
    assert len(tpvs) >= 10 * DRIVE_S * 0.8
    assert tpvs[0]["mode"] == 1
    fused = [tpv for tpv in tpvs if tpv["mode"] == 2 and tpv.get("status") == 6]
    assert len(fused) >= 10 * (DRIVE_S - 2)
    errors = [cross_track_m(drive, tpv["lat"], tpv["lon"]) for tpv in fused[20:]]
    assert float(np.median(errors)) < 6.0 and max(errors) < 12.0


def test_vcan0_delivers_can_fd_frames_only_to_a_bus_opened_for_them() -> None:
    """What the daemon's ``fd`` flag is for: on SocketCAN a 24-byte CAN FD frame (Hyundai's
    wheel speeds) reaches a socket opened with ``fd=True`` and never one without it."""
    reason = vcan_unavailable()
    if reason:
        pytest.skip(reason)
    from whonetd.config import CanConfig
    from whonetd.shell.live import bus_factory

    config = CanConfig(interface="socketcan", channel="vcan0")
    wanted = [(0xA0, False)]
    with (
        bus_factory(config, wanted, fd=True)() as fd_bus,
        bus_factory(config, wanted)() as classic_bus,
        can.Bus(interface="socketcan", channel="vcan0", fd=True) as sender,
    ):
        frame = can.Message(arbitration_id=0xA0, is_extended_id=False, is_fd=True, data=bytes(24))
        try:
            sender.send(frame)
        except can.CanError as err:
            pytest.skip(f"vcan0 carries no CAN FD ({err}): ip link set vcan0 mtu 72")
        got = fd_bus.recv(timeout=2.0)
        assert got is not None and got.is_fd and len(got.data) == 24
        assert classic_bus.recv(timeout=0.2) is None
