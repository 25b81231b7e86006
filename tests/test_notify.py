"""sd_notify datagrams received on real AF_UNIX SOCK_DGRAM sockets (path and abstract)."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from whonetd.shell import notify


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, dict[str, str]]]:
    """A datagram socket bound to a path, and the environment systemd would set for it."""
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(5)
    yield sock, {"NOTIFY_SOCKET": str(path)}
    sock.close()


@pytest.fixture
def abstract_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, dict[str, str]]]:
    """A datagram socket in the abstract namespace, NOTIFY_SOCKET='@name'."""
    name = f"whonetd-test-{os.getpid()}-{tmp_path.name}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(5)
    yield sock, {"NOTIFY_SOCKET": "@" + name}
    sock.close()


def test_ready_watchdog_stopping_status_to_a_path_socket(
    path_socket: tuple[socket.socket, dict[str, str]],
) -> None:
    sock, env = path_socket
    assert notify.ready(env)
    assert notify.watchdog(env)
    assert notify.status("fixes 10 Hz\nbus up", env)
    assert notify.stopping(env)
    received = [sock.recv(4096) for _ in range(4)]
    assert received == [b"READY=1", b"WATCHDOG=1", b"STATUS=fixes 10 Hz bus up", b"STOPPING=1"]


def test_notify_to_an_abstract_socket(
    abstract_socket: tuple[socket.socket, dict[str, str]],
) -> None:
    sock, env = abstract_socket
    assert notify.notify("READY=1\nSTATUS=listening", env)
    assert sock.recv(4096) == b"READY=1\nSTATUS=listening"


def test_without_notify_socket_is_a_noop() -> None:
    assert notify.ready({}) is False
    assert notify.notify("READY=1", {"NOTIFY_SOCKET": ""}) is False
    assert notify.notify("READY=1", {"NOTIFY_SOCKET": "relative/path"}) is False


def test_unreachable_socket_returns_false(tmp_path: Path) -> None:
    assert notify.watchdog({"NOTIFY_SOCKET": str(tmp_path / "gone")}) is False


def test_watchdog_interval() -> None:
    assert notify.watchdog_interval_s({}) is None
    assert notify.watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == 10.0
    assert notify.watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert notify.watchdog_interval_s({"WATCHDOG_USEC": "ten"}) is None
    mine = {"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}
    assert notify.watchdog_interval_s(mine) == 5.0
    assert notify.watchdog_interval_s({**mine, "WATCHDOG_PID": "1"}, pid=1) == 5.0
    assert notify.watchdog_interval_s({**mine, "WATCHDOG_PID": "1"}, pid=2) is None
    assert notify.watchdog_interval_s({**mine, "WATCHDOG_PID": "x"}) is None


def test_watchdog_ticks_at_half_the_timeout(
    path_socket: tuple[socket.socket, dict[str, str]],
) -> None:
    sock, env = path_socket
    dog = notify.Watchdog({**env, "WATCHDOG_USEC": "10000000"})
    assert dog.enabled
    sent = [dog.tick(t) for t in (100.0, 101.0, 104.9, 105.0, 109.0, 110.0)]
    assert sent == [True, False, False, True, False, True]
    assert [sock.recv(64) for _ in range(3)] == [b"WATCHDOG=1"] * 3
    assert not notify.Watchdog(env).enabled
    assert notify.Watchdog(env).tick(0.0) is False
