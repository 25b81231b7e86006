"""whonetctl: ask a running whonetd for its latest fix, a stream of fixes, or its status.

``whonetctl [--socket PATH] poll|watch|status|reset-calibration [--count N]`` speaks the
same gpsd-style protocol as gpspipe over the daemon's Unix socket. Exit status: 0 success, 1 the
daemon answered but not as hoped (no fix yet, ERROR, connection closed mid-stream),
2 cannot connect (socket missing, refused, permission) or bad arguments.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Final, TextIO

from whonetd import __version__

DEFAULT_TIMEOUT_S: Final = 5.0
WATCH_REQUEST: Final = b'?WATCH={"enable":true,"json":true};\n'
MAX_LINE_BYTES: Final = 65536
RESET_REQUEST: Final = b'?CALIBRATION={"reset":true};\n'


class CtlError(Exception):
    """A failure shown as one line ``whonetctl: ...``; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 1) -> None:
        """Message for the user and the exit status to end with."""
        super().__init__(message)
        self.code = code


def connect(path: str, timeout_s: float | None) -> socket.socket:
    """Open the daemon's Unix socket, turning the usual failures into exit-2 CtlErrors."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(path)
    except OSError as err:
        sock.close()
        if isinstance(err, FileNotFoundError):
            why = "no such socket (is whonetd running?)"
        elif isinstance(err, ConnectionRefusedError):
            why = "connection refused (whonetd not running?)"
        elif isinstance(err, PermissionError):
            why = "permission denied (join the socket's group, e.g. whonetd)"
        else:
            why = err.strerror or str(err)
        raise CtlError(f"cannot connect to {path}: {why}", 2) from None
    return sock


def objects(sock: socket.socket) -> Iterator[dict[str, Any]]:
    """The JSON objects the daemon sends, one per line; ends at EOF."""
    buffer = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            raise CtlError("no answer from whonetd (timed out)") from None
        except OSError as err:
            raise CtlError(f"connection to whonetd failed: {err.strerror or err}") from err
        if not chunk:
            return
        buffer += chunk
        *lines, buffer = buffer.split(b"\n")
        if len(buffer) > MAX_LINE_BYTES:
            raise CtlError("whonetd sent a line too long to be a report")
        for line in lines:
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except ValueError:
                raise CtlError(f"whonetd sent something that is not JSON: {line[:80]!r}") from None
            if isinstance(obj, dict):
                yield obj


def request(
    sock: socket.socket, line: bytes, wanted: str, stream: Iterator[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Send one request and return the first reply of class ``wanted`` (ERROR -> CtlError).

    ``stream`` is the connection's :func:`objects` when the caller reads on after the reply:
    what arrived in the same chunk behind it stays in that stream instead of being lost.
    """
    sock.sendall(line)
    for obj in stream if stream is not None else objects(sock):
        cls = obj.get("class")
        if cls == wanted:
            return obj
        if cls == "ERROR":
            raise CtlError(f"whonetd: {obj.get('message', 'error')}")
    raise CtlError("whonetd closed the connection without answering")


def cmd_poll(sock: socket.socket, out: TextIO) -> int:
    """Print the latest TPV as one JSON line; exit 1 if there is no fix yet."""
    reply = request(sock, b"?POLL;\n", "POLL")
    tpvs = reply.get("tpv") or []
    if not reply.get("active") or not tpvs:
        raise CtlError("no fix yet")
    print(json.dumps(tpvs[-1], separators=(",", ":")), file=out)
    return 0


def cmd_status(sock: socket.socket, out: TextIO) -> int:
    """Print the daemon's STATUS object, indented for people."""
    reply = request(sock, b"?STATUS;\n", "STATUS")
    print(json.dumps(reply, indent=2), file=out)
    return 0


def cmd_reset_calibration(sock: socket.socket, out: TextIO) -> int:
    """Reset wheel scale and yaw-rate bias to their priors (after a tyre change); print STATUS."""
    reply = request(sock, RESET_REQUEST, "STATUS")
    print(json.dumps(reply, indent=2), file=out)
    return 0


def cmd_watch(sock: socket.socket, out: TextIO, count: int | None) -> int:
    """Print each TPV as it is published, one JSON line each, ``count`` of them or forever."""
    stream = objects(sock)
    request(sock, WATCH_REQUEST, "WATCH", stream)
    sock.settimeout(None)
    seen = 0
    if count is not None and count <= 0:
        return 0
    for obj in stream:
        if obj.get("class") != "TPV":
            continue
        print(json.dumps(obj, separators=(",", ":")), file=out, flush=True)
        seen += 1
        if count is not None and seen >= count:
            return 0
    raise CtlError("whonetd closed the connection")


def socket_path(flag: str | None, config: str | None) -> str:
    """The socket to ask, resolved as whonetd resolves the one it serves (contract section 1).

    :raises CtlError: (exit 2) when ``--config`` names a config that cannot be read.
    """
    if flag:
        return flag
    from whonetd.config import SYSTEM_CONFIG, load_config
    from whonetd.errors import ConfigError
    from whonetd.shell.server import default_socket_path

    path = Path(config) if config else SYSTEM_CONFIG
    configured = None
    if config or path.is_file():
        try:
            configured = load_config(path).output.socket
        except ConfigError as err:
            raise CtlError(str(err), 2) from None
    return str(default_socket_path(configured))


def build_parser() -> argparse.ArgumentParser:
    """The command-line grammar."""
    parser = argparse.ArgumentParser(
        prog="whonetctl", description="Query a running whonetd over its Unix socket."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--socket",
        help="daemon socket (default: the config's [output].socket, else "
        "/run/whonetd/whonetd.sock as root or under systemd, else $XDG_RUNTIME_DIR/whonetd.sock)",
    )
    parser.add_argument(
        "--config",
        help="the daemon's config, for its [output].socket "
        "(default /etc/whonetd/whonetd.toml if it exists)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help="seconds to wait for an answer (poll, status, the WATCH reply)",
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="poll|watch|status|reset-calibration"
    )
    sub.add_parser("poll", help="print the latest fix (TPV) as one JSON line")
    watch = sub.add_parser("watch", help="print every fix as it is published, one per line")
    watch.add_argument("--count", "-n", type=int, default=None, help="stop after N fixes")
    sub.add_parser("status", help="print the daemon's status")
    sub.add_parser(
        "reset-calibration",
        help="reset wheel scale and yaw-rate bias to their priors (after a tyre change)",
    )
    return parser


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    """Console entry point; returns the exit status (0, 1, or 2)."""
    args = build_parser().parse_args(argv)
    stream = sys.stdout if out is None else out
    try:
        with connect(socket_path(args.socket, args.config), args.timeout) as sock:
            if args.command == "poll":
                return cmd_poll(sock, stream)
            if args.command == "status":
                return cmd_status(sock, stream)
            if args.command == "reset-calibration":
                return cmd_reset_calibration(sock, stream)
            return cmd_watch(sock, stream, args.count)
    except CtlError as err:
        print(f"whonetctl: {err}", file=sys.stderr)
        return err.code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (``whonetctl watch | head``): not an error; keep the
        # interpreter from complaining while it flushes stdout at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
