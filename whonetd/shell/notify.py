"""sd_notify(3) without libsystemd: one datagram to $NOTIFY_SOCKET per state change.

systemd's Type=notify waits for ``READY=1``; WatchdogSec= expects ``WATCHDOG=1`` at
least every WATCHDOG_USEC microseconds. Outside systemd ($NOTIFY_SOCKET unset) every
call is a no-op returning False, so the daemon runs the same from a terminal.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

LOG = logging.getLogger(__name__)


def _address(value: str) -> str | bytes | None:
    """The sockaddr for a $NOTIFY_SOCKET value: a path, or '@name' for the abstract namespace."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def notify(state: str, env: Mapping[str, str] = os.environ) -> bool:
    """Send ``state`` (e.g. "READY=1", newline-separated assignments) to $NOTIFY_SOCKET.

    :return: True if the datagram was sent; False without $NOTIFY_SOCKET, with an address
        that is neither a path nor '@name', or when sending fails (logged at debug level:
        a notify failure must never stop the daemon).
    """
    value = env.get("NOTIFY_SOCKET", "")
    if not value:
        return False
    address = _address(value)
    if address is None:
        LOG.debug("NOTIFY_SOCKET %r is neither a path nor an abstract '@name'", value)
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.sendto(state.encode(), address)
    except OSError as err:
        LOG.debug("sd_notify %r to %s failed: %s", state, value, err)
        return False
    return True


def ready(env: Mapping[str, str] = os.environ) -> bool:
    """Tell systemd start-up is complete (READY=1): the socket is listening."""
    return notify("READY=1", env)


def watchdog(env: Mapping[str, str] = os.environ) -> bool:
    """Keep-alive ping for WatchdogSec= (WATCHDOG=1)."""
    return notify("WATCHDOG=1", env)


def stopping(env: Mapping[str, str] = os.environ) -> bool:
    """Tell systemd a clean shutdown has begun (STOPPING=1)."""
    return notify("STOPPING=1", env)


def status(text: str, env: Mapping[str, str] = os.environ) -> bool:
    """One-line free-form status shown by ``systemctl status`` (STATUS=...); newlines dropped."""
    return notify("STATUS=" + " ".join(text.splitlines()), env)


def watchdog_interval_s(
    env: Mapping[str, str] = os.environ, pid: int | None = None
) -> float | None:
    """The watchdog timeout in seconds from WATCHDOG_USEC, or None if no watchdog is asked for.

    As sd_watchdog_enabled(3): None when WATCHDOG_USEC is unset, not a positive integer,
    or when WATCHDOG_PID is set and is not ``pid`` (default: this process). Ping at
    half this interval.
    """
    usec = env.get("WATCHDOG_USEC", "")
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    wd_pid = env.get("WATCHDOG_PID", "")
    if wd_pid:
        try:
            if int(wd_pid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    return value / 1e6


class Watchdog:
    """Sends WATCHDOG=1 at half systemd's watchdog timeout; call :meth:`tick` from the main loop.

    Ticking only from the loop that does the work (not from a timer thread) is what makes
    the watchdog meaningful: a stalled pipeline stops the pings and systemd restarts it.
    """

    def __init__(self, env: Mapping[str, str] = os.environ, pid: int | None = None) -> None:
        """Read WATCHDOG_USEC/WATCHDOG_PID from ``env``; disabled when systemd asks for none."""
        self._env = env
        self.timeout_s = watchdog_interval_s(env, pid)
        self._last_s: float | None = None

    @property
    def enabled(self) -> bool:
        """True when systemd expects pings."""
        return self.timeout_s is not None

    def tick(self, now_s: float) -> bool:
        """Ping if half the timeout has passed since the last ping; ``now_s`` monotonic seconds.

        :return: True when a ping was sent.
        """
        if self.timeout_s is None:
            return False
        if self._last_s is not None and now_s - self._last_s < self.timeout_s / 2:
            return False
        self._last_s = now_s
        return watchdog(self._env)
