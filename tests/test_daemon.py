"""``whonetd`` live as a user and systemd run it: exit codes, SIGTERM, sd_notify, state file.

The subprocess tests start the real command line (``whonetd.run.cli.main``) in a child Python
whose feeder thread puts a parked car's frames (wheels at rest, GNSS on CAN) on a python-can
virtual channel of that same process; systemd's side is a real AF_UNIX datagram socket passed
as NOTIFY_SOCKET. Every wait is bounded; nothing asserts on wall-clock time.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import CALIBRATION_KEYS, REFERENCE_DBC, reference_config

from whonetd.run.cli import main

TIMEOUT_S = 30.0
LAT, LON = 52.4068, -1.5197

FEEDER = textwrap.dedent(
    """
    import sys, threading
    import can, cantools
    from whonetd.run.cli import main

    dbc, channel, lat, lon = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
    db = cantools.database.load_file(dbc)

    def frame(name, **values):
        message = db.get_message_by_name(name)
        full = {signal.name: 0 for signal in message.signals}
        full.update(values)
        return can.Message(
            arbitration_id=message.frame_id, data=message.encode(full), is_extended_id=False
        )

    def feed(halt):
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            tick = 0
            while not halt.wait(0.02):
                bus.send(frame("WHEEL_SPEEDS"))
                bus.send(frame("YAW_RATE"))
                if tick % 5 == 0:
                    bus.send(frame("GNSS_STATUS", FIX_TYPE=3, NUM_SATS=9, HDOP=0.9))
                    bus.send(frame("GNSS_POSITION", LATITUDE=lat, LONGITUDE=lon))
                tick += 1
        finally:
            bus.shutdown()

    halt = threading.Event()
    thread = threading.Thread(target=feed, args=(halt,), daemon=True)
    thread.start()
    try:
        status = main(sys.argv[5:])
    finally:
        halt.set()
        thread.join(5)
    sys.exit(status)
    """
)


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short temporary directory (Unix socket paths are limited to 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="wd-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def write_config(directory: Path, interface: str = "virtual", channel: str = "wd-daemon") -> Path:
    """Reference layout, physics only, socket and state file in ``directory``."""
    return reference_config(
        directory / "whonetd.toml",
        can={"interface": interface, "channel": channel},
        output={"socket": "whonetd.sock"},
        state={"path": "state/state.json"},
    )


class NotifySocket:
    """systemd's end of sd_notify: a bound AF_UNIX datagram socket collecting messages."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(TIMEOUT_S)
        self.received: list[str] = []

    def wait_for(self, message: str) -> list[str]:
        """Receive until ``message`` arrives (or fail after TIMEOUT_S); all received so far."""
        while message not in self.received:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                pytest.fail(f"no {message} from the daemon; got {self.received}")
            self.received.extend(data.decode().splitlines())
        return self.received

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> NotifySocket:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def whonetd(
    directory: Path, *args: str, env: dict[str, str] | None = None
) -> Iterator[subprocess.Popen[str]]:
    """The real ``whonetd`` command line in a child process with the parked-car feeder."""
    script = directory / "feeder.py"
    script.write_text(FEEDER, encoding="utf-8")
    proc = subprocess.Popen(
        [sys.executable, str(script), str(REFERENCE_DBC), "wd-daemon", str(LAT), str(LON), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(TIMEOUT_S)
        if proc.stderr is not None:
            proc.stderr.close()


@contextlib.contextmanager
def ready_daemon(
    directory: Path, config: Path, notify: NotifySocket, **env: str
) -> Iterator[subprocess.Popen[str]]:
    """:func:`whonetd` reporting to ``notify`` (plus ``env``), once it has said READY=1."""
    environ = {"NOTIFY_SOCKET": str(notify.path), **env}
    with whonetd(directory, "--config", str(config), env=environ) as proc:
        notify.wait_for("READY=1")
        yield proc


def gpsd_request(path: Path, request: bytes, cls: str) -> dict[str, Any]:
    """Send one request on the daemon's socket and return the first reply of class ``cls``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(TIMEOUT_S)
        sock.connect(str(path))
        sock.sendall(request)
        with sock.makefile("rb") as lines:
            for line in lines:
                obj = json.loads(line)
                if obj["class"] == cls:
                    return obj
    pytest.fail(f"no {cls} reply to {request!r}")


def first_tpv(path: Path, status: int) -> dict[str, Any]:
    """Watch the daemon's socket until a TPV with ``status`` arrives."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(TIMEOUT_S)
        sock.connect(str(path))
        sock.sendall(b'?WATCH={"enable":true,"json":true};\n')
        with sock.makefile("rb") as lines:
            for line in lines:
                obj = json.loads(line)
                if obj["class"] == "TPV" and obj.get("status") == status:
                    return obj
    pytest.fail(f"the daemon published no TPV with status {status}")


# --- setup errors --------------------------------------------------------------------------


def test_unknown_interface_is_one_line_exit_2(
    short_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(short_dir)
    assert main(["--config", str(config), "--interface", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert (
        err == f"whonetd: {config}: [can] interface 'nosuch': Unknown interface type \"nosuch\"\n"
    )
    assert not (short_dir / "whonetd.sock").exists()


def test_missing_socket_directory_is_one_line_exit_2(
    short_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(short_dir)
    sock = short_dir / "no" / "such" / "dir" / "w.sock"
    assert main(["--config", str(config), "--socket", str(sock)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err == f"whonetd: socket {sock}: directory {sock.parent} does not exist\n"


def test_replay_pacing_without_replay_is_one_line_exit_2(
    short_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(short_dir)
    assert main(["--config", str(config), "--speed", "10"]) == 2
    err = capsys.readouterr().err
    assert err == "whonetd: command line: --fast and --speed pace a --replay, not the live bus\n"


# --- a run under systemd's protocol --------------------------------------------------------


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_stop_signal_saves_state_and_exits_0_with_ready_and_watchdog(
    short_dir: Path, signum: signal.Signals
) -> None:
    config = write_config(short_dir)
    sock = short_dir / "whonetd.sock"
    with (
        NotifySocket(short_dir / "notify") as notify,
        ready_daemon(short_dir, config, notify, WATCHDOG_USEC="400000") as proc,
    ):
        assert sock.exists() and (sock.stat().st_mode & 0o777) == 0o660
        fused = first_tpv(sock, status=6)
        assert fused["mode"] == 2
        assert fused["lat"] == pytest.approx(LAT, abs=1e-5)
        assert fused["lon"] == pytest.approx(LON, abs=1e-5)
        status = gpsd_request(sock, b"?STATUS;\n", "STATUS")
        assert status["bus"] == "up" and status["frames"] > 0
        notify.wait_for("WATCHDOG=1")
        proc.send_signal(signum)
        assert proc.wait(TIMEOUT_S) == 0
        assert proc.stderr is not None
        stderr = proc.stderr.read()
        received = notify.wait_for("STOPPING=1")
    assert "Traceback" not in stderr
    assert received.index("READY=1") < received.index("WATCHDOG=1") < received.index("STOPPING=1")
    assert any(line.startswith("STATUS=bus up") for line in received)
    saved = json.loads((short_dir / "state" / "state.json").read_text())
    assert saved["class"] == "WHONETD_STATE"
    assert saved["data"]["pipeline"]["filter"]["initialised"] is True
    assert set(saved["data"]["calibration"]) == CALIBRATION_KEYS
    assert not sock.exists()  # the server removed its socket


def test_missing_can0_is_not_fatal(short_dir: Path) -> None:
    config = write_config(short_dir, interface="socketcan", channel="wdnosuch0")
    sock = short_dir / "whonetd.sock"
    with (
        NotifySocket(short_dir / "notify") as notify,
        ready_daemon(short_dir, config, notify) as proc,
    ):
        status = gpsd_request(sock, b"?STATUS;\n", "STATUS")
        assert status["bus"] in ("down", "connecting")
        assert status["frames"] == 0 and status["interface"] == "socketcan"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(TIMEOUT_S) == 0
    assert not (short_dir / "state" / "state.json").exists()  # nothing learnt, nothing saved


def test_sigkill_then_restart_restores_the_saved_state(short_dir: Path) -> None:
    """SIGKILL gives no chance to save: the last periodic save (atomic) is restored."""
    config = write_config(short_dir)
    sock = short_dir / "whonetd.sock"
    saved = short_dir / "state" / "state.json"
    with NotifySocket(short_dir / "notify") as notify:
        with ready_daemon(short_dir, config, notify) as proc:
            first_tpv(sock, status=6)
            for _ in range(int(TIMEOUT_S / 0.1)):  # the first periodic save (every 5 s)
                if saved.exists():
                    break
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(0.1)
            assert saved.exists()
            proc.send_signal(signal.SIGKILL)
            assert proc.wait(TIMEOUT_S) == -signal.SIGKILL
        assert sock.exists()  # a stale socket file: the next start replaces it
        notify.received.clear()
        with ready_daemon(short_dir, config, notify) as proc:
            status = gpsd_request(sock, b"?STATUS;\n", "STATUS")
            assert status["restored"] is True and status["state"]["set_aside"] == 0
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(TIMEOUT_S) == 0
    assert not list((short_dir / "state").glob("*.corrupt-*"))
