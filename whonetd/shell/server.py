"""The gpsd-protocol fix server: a Unix stream socket and optionally a loopback TCP port.

A subset of gpsd's JSON protocol (gpsd_json(5)), enough for ``gpspipe -w``, ``cgps``
and python ``gps`` to read whonetd unchanged: VERSION on connect, ``?WATCH``,
``?POLL``, ``?VERSION``, ``?DEVICES`` and our ``?STATUS``. Replies are compact JSON,
one object a line ending in CR-LF; attributes without a value are omitted, never null.

Nothing a client does can delay the pipeline or another client: :meth:`FixServer.publish`
encodes each fix once and writes it to every watcher whose socket has taken everything
before it (one non-blocking send, no await); for a client that has fallen behind it appends
the bytes to that client's bounded queue, which a per-client writer task drains as the peer
reads. A client whose queue overflows is dropped, and a request line over 4 KiB closes that
client only.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import math
import os
import re
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Final

from whonetd.core.fix import iso_time
from whonetd.errors import ConfigError
from whonetd.shell.address import loopback_address
from whonetd.shell.ratelimit import RateLimitedLogger

LOG = logging.getLogger(__name__)

PROTO_MAJOR: Final = 3
PROTO_MINOR: Final = 14
MAX_REQUEST_BYTES: Final = 4096  # a longer request line closes the client
SOCKET_MODE: Final = 0o660
DEVICE: Final = "whonetd"
READ_CHUNK_BYTES: Final = 4096
LOG_INTERVAL_S: Final = 10.0
CLOSE_TIMEOUT_S: Final = 5.0  # a departing client that will not read its last replies
DEFAULT_MAX_CLIENTS: Final = 128  # more connections at once are refused (file descriptors)
LISTEN_BACKLOG: Final = 64
#: accept() failing for want of resources (out of file descriptors, memory): wait this
#: long before trying again, doubling up to the max, instead of spinning on it (s).
ACCEPT_BACKOFF_MIN_S: Final = 0.1
ACCEPT_BACKOFF_MAX_S: Final = 5.0
_RESOURCE_ERRNOS: Final = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM})
#: The service's socket (systemd's RuntimeDirectory=whonetd), and the name of a user's own.
SYSTEM_SOCKET: Final = Path("/run/whonetd/whonetd.sock")
SOCKET_NAME: Final = "whonetd.sock"
_NAME = re.compile(r"[A-Za-z]*")
_JSON_DECODER = json.JSONDecoder()


class RequestError(Exception):
    """Raised by a request handler: the client is answered ``{"class":"ERROR","message":…}``."""


#: A request added with :meth:`FixServer.add_command`: called with the JSON argument (None
#: for ``?NAME;``) and the client's transport (``"unix"`` or ``"tcp"``), it returns the
#: reply object, or raises :class:`RequestError`. Runs on the server's event loop.
Command = Callable[[Any, str], Mapping[str, Any]]


def _clean(value: Any) -> Any:
    """``value`` with None and non-finite floats removed from dicts (gpsd: absent, never null)."""
    if isinstance(value, dict):
        return {
            key: _clean(item)
            for key, item in value.items()
            if item is not None and not (isinstance(item, float) and not math.isfinite(item))
        }
    if isinstance(value, list | tuple):
        return [_clean(item) for item in value]
    return value


def encode(obj: Mapping[str, Any]) -> bytes:
    """One protocol line: compact JSON without None/NaN attributes, terminated by CR-LF."""
    return json.dumps(_clean(dict(obj)), separators=(",", ":")).encode() + b"\r\n"


def default_socket_path(
    configured: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] = os.environ,
    euid: int | None = None,
) -> Path:
    """The socket whonetd serves and whonetctl asks (contract section 1), after ``--socket``:
    the config's ``[output].socket``, else /run/whonetd/whonetd.sock under systemd
    (``INVOCATION_ID`` set) or as root, else ``$XDG_RUNTIME_DIR/whonetd.sock`` (the
    system path again when a user session has no runtime directory)."""
    if configured is not None and str(configured) != "":
        return Path(configured)
    uid = os.geteuid() if euid is None else euid
    runtime = env.get("XDG_RUNTIME_DIR", "")
    if env.get("INVOCATION_ID") or uid == 0 or not runtime:
        return SYSTEM_SOCKET
    return Path(runtime) / SOCKET_NAME


def serve_default_socket(configured: str | os.PathLike[str] | None = None) -> Path:
    """:func:`default_socket_path` for the daemon: when it is the built-in system path,
    its directory (what systemd's RuntimeDirectory= makes) is created 0750 if missing, so
    root outside systemd can serve it too; a failure shows when the socket is bound."""
    path = default_socket_path(configured)
    if configured is None and path == SYSTEM_SOCKET:
        with contextlib.suppress(OSError):
            path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
    return path


def parse_tcp_address(text: str) -> tuple[str, int]:
    """``"127.0.0.1:2948"`` or ``"[::1]:2948"`` -> (host, port); loopback only (no auth).

    :raises ConfigError: for a malformed, non-numeric-port or non-loopback address.
    """
    try:
        return loopback_address(text)
    except ValueError as err:
        raise ConfigError(f"output.tcp {text!r}: {err}") from None


class _Client:
    """One connection: its bounded queue of encoded lines and whether it watches TPVs."""

    __slots__ = (
        "dropped",
        "event",
        "kind",
        "name",
        "queue",
        "queue_limit",
        "watch_json",
        "watching",
        "write_hooks",
        "writer",
    )

    def __init__(
        self,
        writer: asyncio.StreamWriter,
        name: str,
        queue_limit: int,
        kind: str,
        write_hooks: list[Callable[[bytes], None]] | None = None,
    ) -> None:
        """Wrap ``writer``; at most ``queue_limit`` lines wait to be written."""
        self.writer = writer
        self.write_hooks = write_hooks if write_hooks is not None else []
        self.name = name
        self.kind = kind
        self.queue: deque[bytes] = deque()
        self.queue_limit = queue_limit
        self.event = asyncio.Event()
        self.watching = False
        self.watch_json = False
        self.dropped = False

    def push(self, line: bytes) -> bool:
        """Write ``line`` now when nothing waits before it and the socket took all before
        (one send, no task switch: a fix reaches the client as it is made); else queue it
        for the writer task. False (and nothing queued) when the queue is full."""
        transport = self.writer.transport
        if not self.queue and transport.get_write_buffer_size() == 0:
            if transport.is_closing():
                return True  # the connection is ending: _serve's cleanup follows
            self.writer.write(line)
            for hook in self.write_hooks:
                hook(line)
            return True
        if len(self.queue) >= self.queue_limit:
            return False
        self.queue.append(line)
        self.event.set()
        return True

    async def drain_forever(self) -> None:
        """Write queued lines as the peer reads them; transport backpressure bounds the rest."""
        writer = self.writer
        while True:
            await self.event.wait()
            self.event.clear()
            if not self.queue:
                continue
            data = b"".join(self.queue)
            self.queue.clear()
            writer.write(data)
            for hook in self.write_hooks:
                hook(data)
            await writer.drain()


class FixServer:
    """Serves published fixes over gpsd's JSON protocol to any number of clients.

    :param unix_path: Unix socket path (its directory must exist), or None.
    :param tcp: loopback ``HOST:PORT`` (port 0 = any free port, see :attr:`tcp_address`), or None.
    :param status: returns the daemon's status dict for ``?STATUS;`` (None values omitted).
    :param release: version string for the VERSION object (``rev`` defaults to it).
    :param queue_limit: lines a client may have waiting before it is dropped.
    :param max_clients: connections served at once; one more is answered ERROR and closed.
    :param wall_clock: UNIX seconds for POLL ``time`` (injectable for tests).
    """

    def __init__(
        self,
        *,
        unix_path: str | os.PathLike[str] | None,
        tcp: str | None,
        status: Callable[[], Mapping[str, Any]],
        release: str,
        rev: str | None = None,
        queue_limit: int = 512,
        max_clients: int = DEFAULT_MAX_CLIENTS,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        """Validate the addresses; nothing is bound until :meth:`start`."""
        if unix_path is None and tcp is None:
            raise ConfigError("output: neither a socket path nor a tcp address to serve on")
        if queue_limit < 1:
            raise ConfigError(f"output: queue_limit must be >= 1, got {queue_limit}")
        if max_clients < 1:
            raise ConfigError(f"output: max_clients must be >= 1, got {max_clients}")
        self.max_clients = max_clients
        self.unix_path = None if unix_path is None else os.fspath(unix_path)
        self._tcp_text = tcp
        self._tcp = None if tcp is None else parse_tcp_address(tcp)
        self._status = status
        self.release = release
        self.queue_limit = queue_limit
        self._wall_clock = wall_clock
        self._version = encode(
            {
                "class": "VERSION",
                "release": release,
                "rev": release if rev is None else rev,
                "proto_major": PROTO_MAJOR,
                "proto_minor": PROTO_MINOR,
            }
        )
        self._clients: set[_Client] = set()
        #: Called with the bytes of each write to a client's socket, just after it (probes).
        self.write_hooks: list[Callable[[bytes], None]] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._listeners: list[socket.socket] = []
        self._accepting: list[asyncio.Task[None]] = []
        self._commands: dict[str, Command] = {}
        self._connecting = 0  # accepted, not yet in _clients (counts against max_clients)
        self._unix_inode: tuple[int, int] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._latest: dict[str, Any] | None = None
        self._rlog = RateLimitedLogger(LOG, LOG_INTERVAL_S)
        self.tcp_address: tuple[str, int] | None = None
        self.published = 0
        self.bad_requests = 0
        self.oversized_requests = 0
        self.dropped_clients = 0
        self.refused_clients = 0
        self.accept_errors = 0
        self.internal_errors = 0
        self.connections = 0

    # ---- lifecycle -------------------------------------------------------------------

    async def start(self) -> None:
        """Bind and listen on every configured address.

        :raises ConfigError: naming the path or address when it cannot be served.
        """
        self._loop = asyncio.get_running_loop()
        try:
            if self.unix_path is not None:
                self._listen(self._bind_unix(self.unix_path), "unix")
            if self._tcp is not None:
                self._listen(self._bind_tcp(*self._tcp), "tcp")
        except BaseException:
            await self.close()
            raise

    def _listen(self, sock: socket.socket, kind: str) -> None:
        """Serve a bound, listening socket with our own accept loop."""
        self._listeners.append(sock)
        self._accepting.append(
            asyncio.create_task(self._accept_forever(sock, kind), name=f"accept-{kind}")
        )

    async def _accept_forever(self, sock: socket.socket, kind: str) -> None:
        """Accept connections; refuse those over ``max_clients``; back off when accept()
        fails for want of resources (one rate-limited line, not a traceback per try)."""
        loop = asyncio.get_running_loop()
        backoff = ACCEPT_BACKOFF_MIN_S
        while True:
            try:
                conn, _ = await loop.sock_accept(sock)
            except OSError as err:
                if err.errno not in _RESOURCE_ERRNOS:
                    continue  # ECONNABORTED and the like: that peer is gone, serve the next
                self.accept_errors += 1
                self._rlog.warning(
                    "accept",
                    "cannot accept connections: %s; retrying in %.1f s",
                    err.strerror or err,
                    backoff,
                )
                await asyncio.sleep(backoff)
                backoff = min(2.0 * backoff, ACCEPT_BACKOFF_MAX_S)
                continue
            backoff = ACCEPT_BACKOFF_MIN_S
            if len(self._clients) + self._connecting >= self.max_clients:
                self._refuse(conn)
                continue
            conn.setblocking(False)
            self._connecting += 1
            task = asyncio.create_task(self._connect(conn, kind))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    def _refuse(self, conn: socket.socket) -> None:
        """Answer one ERROR line (best effort, never blocking) and close a connection."""
        self.refused_clients += 1
        self._rlog.warning(
            "refused", "refused a client: %d clients already (max_clients)", self.max_clients
        )
        with contextlib.suppress(OSError):
            conn.setblocking(False)
            conn.send(encode({"class": "ERROR", "message": "too many clients"}))
        conn.close()

    async def _connect(self, conn: socket.socket, kind: str) -> None:
        """Wrap an accepted socket in asyncio streams and serve it."""
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=READ_CHUNK_BYTES * 2)
        protocol = asyncio.StreamReaderProtocol(reader)
        try:
            transport, _ = await loop.connect_accepted_socket(lambda: protocol, sock=conn)
        except OSError:
            conn.close()
            return
        finally:
            self._connecting -= 1
        writer = asyncio.StreamWriter(transport, protocol, reader, loop)
        await self._serve(reader, writer, kind)

    def _bind_unix(self, path: str) -> socket.socket:
        """Bind ``path`` with mode 0660 before listening, replacing a stale socket file."""
        directory = os.path.dirname(path) or "."
        if not os.path.isdir(directory):
            raise ConfigError(f"socket {path}: directory {directory} does not exist")
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            st = None
        if st is not None:
            if not stat.S_ISSOCK(st.st_mode):
                raise ConfigError(f"socket {path}: exists and is not a socket; not replacing it")
            if _socket_alive(path):
                raise ConfigError(f"socket {path}: another process is serving it")
            try:
                os.unlink(path)
            except OSError as err:
                raise ConfigError(
                    f"socket {path}: cannot remove stale socket: {err.strerror}"
                ) from err
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(path)
            # Before listen(): nobody can connect while the mode is still the umask's.
            os.chmod(path, SOCKET_MODE)
            sock.listen(LISTEN_BACKLOG)
            st = os.stat(path)
        except OSError as err:
            sock.close()
            raise ConfigError(f"socket {path}: cannot listen: {err.strerror or err}") from err
        sock.setblocking(False)
        self._unix_inode = (st.st_dev, st.st_ino)
        return sock

    def _bind_tcp(self, host: str, port: int) -> socket.socket:
        """Listen on the loopback TCP address and record the bound port."""
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            sock = socket.create_server((host, port), family=family, backlog=LISTEN_BACKLOG)
        except OSError as err:
            raise ConfigError(
                f"output.tcp {self._tcp_text}: cannot listen: {err.strerror or err}"
            ) from err
        sock.setblocking(False)
        bound = sock.getsockname()
        self.tcp_address = (bound[0], bound[1])
        return sock

    async def close(self) -> None:
        """Stop listening, disconnect every client and remove our socket file."""
        for accepting in self._accepting:
            accepting.cancel()
        if self._accepting:
            await asyncio.gather(*self._accepting, return_exceptions=True)
        self._accepting.clear()
        for sock in self._listeners:
            sock.close()
        self._listeners.clear()
        for client in list(self._clients):
            client.writer.transport.abort()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.unix_path is not None and self._unix_inode is not None:
            with contextlib.suppress(OSError):
                st = os.lstat(self.unix_path)
                if (st.st_dev, st.st_ino) == self._unix_inode:
                    os.unlink(self.unix_path)
            self._unix_inode = None

    # ---- publishing ------------------------------------------------------------------

    @property
    def clients(self) -> int:
        """Connected clients (watching or not)."""
        return len(self._clients)

    @property
    def watchers(self) -> int:
        """Connected clients that have TPV streaming enabled."""
        return sum(1 for client in self._clients if client.watching and client.watch_json)

    @property
    def latest(self) -> dict[str, Any] | None:
        """The last published TPV (None values removed), or None before the first."""
        return self._latest

    def stats(self) -> dict[str, int]:
        """Counters for ?STATUS: what clients did and what was refused, dropped or failed."""
        return {
            "clients": self.clients,
            "connections": self.connections,
            "published": self.published,
            "bad_requests": self.bad_requests,
            "oversized_requests": self.oversized_requests,
            "dropped_clients": self.dropped_clients,
            "refused_clients": self.refused_clients,
            "accept_errors": self.accept_errors,
            "internal_errors": self.internal_errors,
        }

    def add_command(self, name: str, command: Command) -> None:
        """Serve ``?NAME;`` / ``?NAME={...};`` with ``command`` (see :data:`Command`)."""
        if not _NAME.fullmatch(name) or not name:
            raise ValueError(f"request name {name!r}: letters only")
        self._commands[name] = command

    def publish(self, tpv: Mapping[str, Any]) -> None:
        """Send one TPV to every watcher and keep it for ?POLL; never blocks. Event-loop thread."""
        clean = _clean(dict(tpv))
        clean.setdefault("class", "TPV")
        self._latest = clean
        self.published += 1
        if not self._clients:
            return
        line = json.dumps(clean, separators=(",", ":")).encode() + b"\r\n"
        for client in tuple(self._clients):
            if client.watching and client.watch_json and not client.push(line):
                self._drop(client, "its queue overflowed (not reading?)")

    def publish_threadsafe(self, tpv: Mapping[str, Any]) -> None:
        """:meth:`publish` from another thread (a pipeline thread): scheduled on the loop."""
        if self._loop is None:
            raise RuntimeError("FixServer.publish_threadsafe before start()")
        self._loop.call_soon_threadsafe(self.publish, dict(tpv))

    def _drop(self, client: _Client, why: str) -> None:
        """Disconnect a client now, without flushing what it did not read."""
        if client.dropped:
            return
        client.dropped = True
        client.watching = False
        self.dropped_clients += 1
        self._rlog.warning("drop", "dropped client %s: %s", client.name, why)
        client.queue.clear()
        client.writer.transport.abort()

    # ---- one connection --------------------------------------------------------------

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, kind: str
    ) -> None:
        """Connection handler: greet, then read requests until EOF, error or drop."""
        peer = writer.get_extra_info("peername")
        self.connections += 1
        client = _Client(
            writer,
            f"#{self.connections}" + (f" {peer}" if peer else ""),
            self.queue_limit,
            kind,
            self.write_hooks,
        )
        self._clients.add(client)
        drain = asyncio.create_task(client.drain_forever())
        try:
            client.push(self._version)
            await self._read_requests(client, reader)
        except (ConnectionError, OSError, asyncio.IncompleteReadError):
            pass
        except asyncio.CancelledError:
            pass
        finally:
            self._clients.discard(client)
            drain.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await drain
            await self._finish(client)

    async def _finish(self, client: _Client) -> None:
        """Flush what a departing client is owed (replies before its EOF), then close it."""
        writer = client.writer
        if not client.dropped and client.queue and not writer.transport.is_closing():
            writer.write(b"".join(client.queue))
        client.queue.clear()
        writer.close()
        try:
            await asyncio.wait_for(writer.wait_closed(), CLOSE_TIMEOUT_S)
        except (asyncio.CancelledError, TimeoutError, OSError):
            writer.transport.abort()

    async def _read_requests(self, client: _Client, reader: asyncio.StreamReader) -> None:
        """Split the byte stream into request lines; a line over 4 KiB ends the client."""
        pending = b""
        while not client.dropped:
            chunk = await reader.read(READ_CHUNK_BYTES)
            if not chunk:
                if pending.strip():
                    self._handle_text(client, pending, final=True)
                return
            pending += chunk
            while True:
                newline = pending.find(b"\n")
                if newline < 0:
                    break
                line, pending = pending[:newline], pending[newline + 1 :]
                if len(line) > MAX_REQUEST_BYTES:
                    self._oversized(client)
                    return
                self._handle_text(client, line, final=True)
            if len(pending) > MAX_REQUEST_BYTES:
                self._oversized(client)
                return
            # gpsd's C clients send "?WATCH={...};" without a newline: serve complete ones now.
            pending = self._handle_text(client, pending, final=False)

    def _oversized(self, client: _Client) -> None:
        """Close a client that sent a request line over MAX_REQUEST_BYTES."""
        self.oversized_requests += 1
        self._rlog.warning(
            "oversized",
            "closed client %s: request line over %d bytes",
            client.name,
            MAX_REQUEST_BYTES,
        )
        client.dropped = True
        client.watching = False
        client.queue.clear()
        client.writer.transport.abort()

    # ---- request parsing -------------------------------------------------------------

    def _handle_text(self, client: _Client, raw: bytes, *, final: bool) -> bytes:
        """Serve every complete request in ``raw``; return the unconsumed tail (non-final).

        A request that fails in a way the parser did not foresee is answered ERROR and
        counted (``internal_errors``), its bytes discarded; the client stays connected.
        """
        try:
            return self._parse(client, raw, final=final)
        except Exception as err:  # noqa: BLE001 - no request may end the connection unanswered
            self.internal_errors += 1
            self._rlog.error("parse", "client %s: request failed: %r", client.name, err)
            self._reply(client, {"class": "ERROR", "message": "request could not be served"})
            return b""

    def _parse(self, client: _Client, raw: bytes, *, final: bool) -> bytes:
        """The request grammar: ``?NAME;``, ``?NAME={json};``, several to a line."""
        text = raw.decode("utf-8", errors="replace")
        pos, end = 0, len(text)
        while pos < end and not client.dropped:
            while pos < end and (text[pos].isspace() or text[pos] == ";"):
                pos += 1
            if pos >= end:
                break
            if text[pos] != "?":
                stop = text.find(";", pos)
                if stop < 0 and not final:
                    break
                stop = end if stop < 0 else stop
                self._error(client, f"Unrecognized request '{_shorten(text[pos:stop])}'")
                pos = stop + 1
                continue
            name_end = _NAME.match(text, pos + 1).end()  # type: ignore[union-attr]
            name = text[pos + 1 : name_end]
            if name_end >= end:
                if not final:
                    break
                self._command(client, name, None, text[pos:end])
                pos = end
            elif text[name_end] == ";" or text[name_end].isspace():
                self._command(client, name, None, text[pos:name_end])
                pos = name_end + 1
            elif text[name_end] == "=":
                start = name_end + 1
                try:
                    arg, stop = _JSON_DECODER.raw_decode(text, start)
                except (ValueError, RecursionError):  # deep nesting: "[[[[..." is an error too
                    semi = text.find(";", start)
                    if semi < 0 and not final:
                        break
                    stop = end if semi < 0 else semi
                    self._error(
                        client,
                        f"Invalid {name}: '{_shorten(text[start:stop])}' is not a JSON object",
                    )
                    pos = stop + 1
                    continue
                self._command(client, name, arg, text[pos:name_end])
                pos = stop
            else:
                stop = text.find(";", name_end)
                if stop < 0 and not final:
                    break
                stop = end if stop < 0 else stop
                self._error(client, f"Unrecognized request '{_shorten(text[pos:stop])}'")
                pos = stop + 1
        return b"" if pos >= end else text[pos:].encode()

    def _error(self, client: _Client, message: str) -> None:
        """Answer an ERROR object, count it; the connection stays open."""
        self.bad_requests += 1
        self._rlog.info("bad-request", "client %s: %s", client.name, message)
        self._reply(client, {"class": "ERROR", "message": message})

    def _reply(self, client: _Client, obj: Mapping[str, Any]) -> None:
        """Queue one reply; a client whose queue is full is dropped."""
        if not client.push(encode(obj)):
            self._drop(client, "its queue overflowed (requests without reading replies)")

    def _command(self, client: _Client, name: str, arg: Any, shown: str) -> None:
        """Dispatch one parsed request ``?NAME`` with its JSON argument (or None)."""
        if name == "WATCH":
            self._watch(client, arg)
        elif name == "POLL" and arg is None:
            self._poll(client)
        elif name == "VERSION" and arg is None:
            if not client.push(self._version):
                self._drop(client, "its queue overflowed")
        elif name == "STATUS" and arg is None:
            self._status_reply(client)
        elif name in self._commands:
            self._extra(client, name, arg)
        elif name == "DEVICES" and arg is None:
            self._reply(
                client,
                {
                    "class": "DEVICES",
                    "devices": [
                        {
                            "class": "DEVICE",
                            "path": DEVICE,
                            "driver": "whonetd",
                            "activated": iso_time(self._wall_clock()),
                        }
                    ],
                },
            )
        else:
            self._error(client, f"Unrecognized request '{_shorten(shown)}'")

    def _extra(self, client: _Client, name: str, arg: Any) -> None:
        """Run a command added with :meth:`add_command`; its failure is answered, not raised."""
        try:
            reply = self._commands[name](arg, client.kind)
        except RequestError as err:
            self._error(client, f"Invalid {name}: {err}")
            return
        except Exception as err:  # noqa: BLE001 - a failing handler must not kill the client
            self.internal_errors += 1
            self._rlog.error("command", "?%s failed: %r", name, err)
            self._reply(client, {"class": "ERROR", "message": f"{name} failed: {err}"})
            return
        self._reply(client, reply)

    def _watch_object(self, client: _Client) -> dict[str, Any]:
        """The WATCH reply: the client's current watch policy."""
        return {"class": "WATCH", "enable": client.watching, "json": client.watch_json}

    def _watch(self, client: _Client, arg: Any) -> None:
        """?WATCH; reports the policy, ?WATCH={...}; changes it (enable defaults to true)."""
        if arg is not None:
            if not isinstance(arg, dict):
                self._error(client, "Invalid WATCH: argument must be a JSON object")
                return
            enable = arg.get("enable", True)
            json_flag = arg.get("json", True if enable else client.watch_json)
            if not isinstance(enable, bool) or not isinstance(json_flag, bool):
                self._error(client, "Invalid WATCH: enable and json must be true or false")
                return
            client.watching = enable
            client.watch_json = json_flag
        self._reply(client, self._watch_object(client))

    def _poll(self, client: _Client) -> None:
        """?POLL; -> the latest TPV (``active`` 0 and an empty list before the first fix)."""
        latest = self._latest
        self._reply(
            client,
            {
                "class": "POLL",
                "time": iso_time(self._wall_clock()),
                "active": 0 if latest is None else 1,
                "tpv": [] if latest is None else [latest],
            },
        )

    def _status_reply(self, client: _Client) -> None:
        """?STATUS; -> the status callable's dict plus ``clients``."""
        try:
            body = dict(self._status())
        except Exception as err:  # noqa: BLE001 - a failing status callable must not kill the server
            self._rlog.error("status", "status callable failed: %r", err)
            self._reply(client, {"class": "ERROR", "message": f"STATUS unavailable: {err}"})
            return
        self._reply(client, self.status_object(body))

    def status_object(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """The STATUS reply around the daemon's status ``body``: plus ``clients`` and the
        server's own counts (``server``), the one shape every STATUS answer has."""
        fields = {key: value for key, value in body.items() if key != "class"}
        return {"class": "STATUS", **fields, "clients": self.clients, "server": self.stats()}


def _shorten(text: str, limit: int = 60) -> str:
    """Printable ASCII excerpt of a request for an ERROR message."""
    printable = "".join(ch if " " <= ch <= "~" and ch != "'" else "?" for ch in text)
    return printable if len(printable) <= limit else printable[:limit] + "..."


def _socket_alive(path: str) -> bool:
    """True if something accepts connections on the Unix socket ``path``."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except OSError:
        return False
    finally:
        probe.close()
    return True


class ServerThread:
    """A :class:`FixServer` on its own event loop in a daemon thread, for synchronous callers.

    For a main loop that is not asyncio (a python-can Notifier, a replay loop): start()
    returns once the sockets listen (or raises the server's ConfigError), publish() is
    thread-safe and never blocks, stop() closes everything and joins the thread.
    """

    def __init__(self, server: FixServer) -> None:
        """Serve ``server`` once :meth:`start` is called."""
        self.server = server
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: ConfigError | OSError | None = None
        self._listening = False
        self._stop: asyncio.Event | None = None

    def start(self, timeout_s: float = 10.0) -> None:
        """Start the thread and wait until the server listens.

        :raises ConfigError: when an address cannot be served (from :meth:`FixServer.start`).
        """
        self._thread = threading.Thread(target=self._run, name="whonetd-server", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError("fix server thread did not start")
        if self._error is not None:
            self._thread.join()
            raise self._error
        if not self._listening:
            raise RuntimeError("fix server thread failed to start (see the log)")

    def _run(self) -> None:
        """Thread body: run the loop until stop()."""
        asyncio.run(self._main())

    async def _main(self) -> None:
        """Start the server, report, wait for stop, close."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            await self.server.start()
            self._listening = True
        except (ConfigError, OSError) as err:
            self._error = err  # raised again in the thread that called start()
            return
        finally:
            self._started.set()
        try:
            await self._stop.wait()
        finally:
            await self.server.close()

    def publish(self, tpv: Mapping[str, Any]) -> None:
        """Hand one TPV to the server's loop; returns at once."""
        if self._loop is None or self._loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop is shutting down
            self._loop.call_soon_threadsafe(self.server.publish, dict(tpv))

    def call(self, func: Callable[[], Any], timeout_s: float = 10.0) -> Any:
        """Run ``func`` on the server's loop and return its result (reading counters safely)."""
        if self._loop is None:
            raise RuntimeError("ServerThread.call before start()")

        async def wrapper() -> Any:
            return func()

        return asyncio.run_coroutine_threadsafe(wrapper(), self._loop).result(timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Close the server and join the thread (idempotent)."""
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
