"""whonetctl against a real server on a Unix socket (in-process main() and the console script)."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from whonetd.run.ctl import main
from whonetd.shell.server import FixServer, ServerThread

TPV = {"class": "TPV", "device": "whonetd", "mode": 2, "status": 5, "lat": 52.4, "lon": -1.5}


@pytest.fixture
def served(tmp_path: Path) -> Iterator[ServerThread]:
    """A FixServer on tmp_path/s.sock running in its own thread."""
    status = {"uptime_s": 1.5, "frames": 10, "bus": "up", "model": None}
    thread = ServerThread(
        FixServer(
            unix_path=str(tmp_path / "s.sock"), tcp=None, status=lambda: status, release="0.1.0"
        )
    )
    thread.start()
    yield thread
    thread.stop()


def ctl(*argv: str) -> tuple[int, str]:
    """Run whonetctl's main() in-process; (exit status, stdout)."""
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def test_poll_prints_the_latest_tpv(served: ServerThread) -> None:
    path = served.server.unix_path
    assert path is not None
    code, _ = ctl("--socket", path, "poll")
    assert code == 1  # no fix yet
    served.publish(TPV)
    served.publish({**TPV, "lat": 52.5})
    served.call(lambda: None)  # the published fixes have been handled
    code, out = ctl("--socket", path, "poll")
    assert code == 0
    assert json.loads(out) == {**TPV, "lat": 52.5}
    assert out.count("\n") == 1


def test_status_is_pretty_json_with_clients(served: ServerThread) -> None:
    path = served.server.unix_path
    assert path is not None
    code, out = ctl("--socket", path, "status")
    assert code == 0
    status = json.loads(out)
    assert status.pop("server")["clients"] == 1
    assert status == {
        "class": "STATUS",
        "uptime_s": 1.5,
        "frames": 10,
        "bus": "up",
        "clients": 1,
    }
    assert out.startswith("{\n  ")


def test_watch_prints_count_tpvs_one_per_line(served: ServerThread) -> None:
    if shutil.which("whonetctl") is None:
        pytest.skip("whonetctl console script not installed (pip install -e .)")
    path = served.server.unix_path
    assert path is not None
    watcher = subprocess.Popen(
        ["whonetctl", "--socket", path, "watch", "--count", "3"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30.0
        while served.call(lambda: served.server.watchers) == 0:
            assert watcher.poll() is None, watcher.stderr.read() if watcher.stderr else ""
            assert time.monotonic() < deadline, "whonetctl watch never subscribed"
            time.sleep(0.01)
        for i in range(3):
            served.publish({**TPV, "t": i / 10})
        out, err = watcher.communicate(timeout=30)
    finally:
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait()
    assert watcher.returncode == 0, err
    lines = out.decode().splitlines()
    assert [json.loads(line) for line in lines] == [{**TPV, "t": i / 10} for i in range(3)]


def test_watch_keeps_the_fixes_that_arrive_with_the_watch_reply(tmp_path: Path) -> None:
    """A busy daemon's first fixes can share one read with the WATCH reply; none is lost."""
    import threading

    path = tmp_path / "one-write.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    version = {"class": "VERSION", "release": "0.1.0", "proto_major": 3, "proto_minor": 14}
    watch = {"class": "WATCH", "enable": True, "json": True}

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            conn.sendall(json.dumps(version).encode() + b"\r\n")
            conn.recv(4096)  # the ?WATCH request
            lines = [watch, *({**TPV, "t": i / 10} for i in range(3))]
            conn.sendall(b"".join(json.dumps(obj).encode() + b"\r\n" for obj in lines))
            conn.settimeout(10.0)
            with contextlib.suppress(TimeoutError):
                conn.recv(4096)  # until whonetctl hangs up (or 10 s: then it lost fixes)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    try:
        code, out = ctl("--socket", str(path), "--timeout", "10", "watch", "--count", "3")
    finally:
        listener.close()
        server.join(10)
    assert code == 0
    assert [json.loads(line)["t"] for line in out.splitlines()] == [0.0, 0.1, 0.2]


def test_missing_socket_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "absent.sock"
    code, out = ctl("--socket", str(path), "poll")
    assert code == 2
    assert out == ""
    assert capsys.readouterr().err == (
        f"whonetctl: cannot connect to {path}: no such socket (is whonetd running?)\n"
    )


def test_refused_socket_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "dead.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))  # a socket file with no listener: connect is refused
    dead.close()
    code, _ = ctl("--socket", str(path), "status")
    assert code == 2
    assert capsys.readouterr().err == (
        f"whonetctl: cannot connect to {path}: connection refused (whonetd not running?)\n"
    )


def test_console_script_status_exit_codes(served: ServerThread, tmp_path: Path) -> None:
    if shutil.which("whonetctl") is None:
        pytest.skip("whonetctl console script not installed (pip install -e .)")
    path = served.server.unix_path
    assert path is not None
    done = subprocess.run(
        ["whonetctl", "--socket", path, "status"], capture_output=True, timeout=30
    )
    assert done.returncode == 0
    status: dict[str, Any] = json.loads(done.stdout)
    assert status["class"] == "STATUS"
    done = subprocess.run(
        ["whonetctl", "--socket", str(tmp_path / "x.sock"), "poll"], capture_output=True, timeout=30
    )
    assert done.returncode == 2
    assert done.stderr.decode().count("\n") == 1
