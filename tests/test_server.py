"""The gpsd-protocol fix server over real Unix and loopback TCP sockets."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import threading
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from whonetd.errors import ConfigError
from whonetd.shell.server import FixServer, ServerThread, encode, parse_tcp_address

STATUS = {
    "uptime_s": 812.4,
    "frames": 734120,
    "damaged": 0,
    "undecodable": 12,
    "invalid": 3,
    "last_wheel_age_s": 0.02,
    "last_gnss_fix_age_s": None,
    "bus": "up",
    "model": "whonet.onnx",
    "calibration": {"wheel_scale": 1.0091, "yaw_bias_deg_s": -0.395},
}
TIMEOUT_S = 10.0


def tpv(i: int, **extra: Any) -> dict[str, Any]:
    """A TPV like the pipeline's, numbered by ``t``."""
    return {
        "class": "TPV",
        "device": "whonetd",
        "time": "2026-12-12T10:00:00.100Z",
        "t": i / 10,
        "mode": 2,
        "status": 6,
        "lat": 52.4068 + i * 1e-6,
        "lon": -1.5197,
        "track": 87.5,
        "speed": 13.9,
        "eph": 2.1,
        "outage_s": 0.0,
        "corrector": "whonet",
        **extra,
    }


def make_server(tmp_path: Path, **kwargs: Any) -> FixServer:
    """A server on ``tmp_path/s.sock`` (and whatever kwargs add)."""
    args: dict[str, Any] = {
        "unix_path": str(tmp_path / "s.sock"),
        "tcp": None,
        "status": lambda: STATUS,
        "release": "0.1.0",
    }
    args.update(kwargs)
    return FixServer(**args)


def run(test: Callable[[FixServer], Awaitable[None]], server: FixServer) -> None:
    """Start ``server``, run the async ``test`` against it with a timeout, always close."""

    async def main() -> None:
        await server.start()
        try:
            await asyncio.wait_for(test(server), TIMEOUT_S)
        finally:
            await server.close()

    asyncio.run(main())


class Conn:
    """A test client: raw bytes out, parsed JSON objects in (checking CR-LF framing)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    @classmethod
    async def unix(cls, server: FixServer) -> Conn:
        assert server.unix_path is not None
        return cls(*await asyncio.open_unix_connection(server.unix_path))

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def obj(self) -> dict[str, Any]:
        line = await asyncio.wait_for(self.reader.readline(), TIMEOUT_S)
        assert line.endswith(b"\r\n"), line
        return json.loads(line)

    async def greeted(self) -> Conn:
        version = await self.obj()
        assert version["class"] == "VERSION"
        return self

    def close(self) -> None:
        self.writer.close()


async def connect(server: FixServer) -> Conn:
    """A client past the VERSION greeting."""
    return await (await Conn.unix(server)).greeted()


async def settle(condition: Callable[[], bool], timeout_s: float = 20.0) -> None:
    """Let the loop run until ``condition`` holds; fail the test after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.001)


def test_version_on_connect(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await Conn.unix(server)
        assert await conn.obj() == {
            "class": "VERSION",
            "release": "0.1.0",
            "rev": "0.1.0",
            "proto_major": 3,
            "proto_minor": 14,
        }
        await conn.send(b"?VERSION;\n")
        assert (await conn.obj())["class"] == "VERSION"
        conn.close()

    run(test, make_server(tmp_path))


def test_watch_streams_every_tpv_then_unwatch_stops(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await connect(server)
        server.publish(tpv(0))  # before WATCH: not sent
        await conn.send(b'?WATCH={"enable":true,"json":true};\n')
        assert await conn.obj() == {"class": "WATCH", "enable": True, "json": True}
        for i in range(1, 6):
            server.publish(tpv(i))
        for i in range(1, 6):
            assert await conn.obj() == tpv(i)
        await conn.send(b'?WATCH={"enable":false};\n')
        assert (await conn.obj())["enable"] is False
        server.publish(tpv(6))
        await conn.send(b"?VERSION;\n")
        assert (await conn.obj())["class"] == "VERSION"  # no TPV 6 before it
        conn.close()

    run(test, make_server(tmp_path))


def test_a_fix_is_written_within_publish_when_the_client_keeps_up(tmp_path: Path) -> None:
    """No task switch between a fix and its send: the write hook has run when publish
    returns, for a client whose socket took everything before."""

    async def test(server: FixServer) -> None:
        written: list[bytes] = []
        server.write_hooks.append(written.append)
        conn = await connect(server)
        await conn.send(b'?WATCH={"enable":true,"json":true};\n')
        assert (await conn.obj())["class"] == "WATCH"
        written.clear()
        server.publish(tpv(1))
        assert [json.loads(line) for line in written] == [tpv(1)]
        assert await conn.obj() == tpv(1)
        conn.close()

    run(test, make_server(tmp_path))


def test_watch_without_argument_reports_policy(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(b"?WATCH;\n")
        assert await conn.obj() == {"class": "WATCH", "enable": False, "json": False}
        await conn.send(b'?WATCH={"json":true};\n')  # enable defaults to true, as in gpsd
        assert await conn.obj() == {"class": "WATCH", "enable": True, "json": True}
        await conn.send(b"?WATCH;\n")
        assert await conn.obj() == {"class": "WATCH", "enable": True, "json": True}
        conn.close()

    run(test, make_server(tmp_path))


def test_poll_before_and_after_a_fix(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(b"?POLL;\n")
        assert await conn.obj() == {
            "class": "POLL",
            "time": "2026-12-12T10:00:00.250Z",
            "active": 0,
            "tpv": [],
        }
        server.publish(tpv(1))
        server.publish(tpv(2))
        await conn.send(b"?POLL;\n")
        assert await conn.obj() == {
            "class": "POLL",
            "time": "2026-12-12T10:00:00.250Z",
            "active": 1,
            "tpv": [tpv(2)],
        }
        conn.close()

    run(test, make_server(tmp_path, wall_clock=lambda: 1797069600.25))


def test_status_adds_clients_and_omits_none(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        first = await connect(server)
        second = await connect(server)
        await settle(lambda: server.clients == 2)
        await first.send(b"?STATUS;\n")
        expected = {k: v for k, v in STATUS.items() if v is not None}
        reply = await first.obj()
        assert reply.pop("server") == server.stats()
        assert reply == {"class": "STATUS", **expected, "clients": 2}
        first.close()
        second.close()

    run(test, make_server(tmp_path))


def test_status_callable_failure_is_an_error_reply(tmp_path: Path) -> None:
    def broken() -> dict[str, Any]:
        raise RuntimeError("pipeline not started")

    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(b"?STATUS;\n")
        assert await conn.obj() == {
            "class": "ERROR",
            "message": "STATUS unavailable: pipeline not started",
        }
        await conn.send(b"?VERSION;\n")
        assert (await conn.obj())["class"] == "VERSION"
        conn.close()

    run(test, make_server(tmp_path, status=broken))


def test_garbage_and_unknown_requests_answer_error_and_stay_usable(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(b"\x00\xffhello world\n")
        assert (await conn.obj())["class"] == "ERROR"
        await conn.send(b"?FOO;\n")
        assert await conn.obj() == {"class": "ERROR", "message": "Unrecognized request '?FOO'"}
        await conn.send(b"?WATCH={not json};\n")
        assert await conn.obj() == {
            "class": "ERROR",
            "message": "Invalid WATCH: '{not json}' is not a JSON object",
        }
        await conn.send(b'?WATCH={"enable":"yes"};\n')
        assert (await conn.obj())["class"] == "ERROR"
        await conn.send(b"?POLL;\n")
        assert (await conn.obj())["class"] == "POLL"
        assert server.bad_requests == 4
        assert server.clients == 1
        conn.close()

    run(test, make_server(tmp_path))


def test_several_requests_on_one_line_and_without_newline(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(b'?WATCH={"enable":true,"json":true};?POLL;?VERSION;\n')
        assert [(await conn.obj())["class"] for _ in range(3)] == ["WATCH", "POLL", "VERSION"]
        # libgps (gpspipe, cgps) sends "?WATCH={...};" with no newline at all.
        await conn.send(b"?STATUS;")
        assert (await conn.obj())["class"] == "STATUS"
        await conn.send(b'?WATCH={"enable":')  # a request split across reads
        await asyncio.sleep(0.01)
        await conn.send(b"false};")
        assert (await conn.obj())["enable"] is False
        conn.close()

    run(test, make_server(tmp_path))


def test_replies_are_flushed_when_the_client_half_closes(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(b"?POLL;?STATUS;\n")
        conn.writer.write_eof()
        assert [(await conn.obj())["class"] for _ in range(2)] == ["POLL", "STATUS"]
        assert await asyncio.wait_for(conn.reader.read(), TIMEOUT_S) == b""
        conn.close()

    run(test, make_server(tmp_path))


def test_request_line_over_4k_closes_only_that_client(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        hostile = await connect(server)
        good = await connect(server)
        await good.send(b'?WATCH={"enable":true,"json":true};\n')
        assert (await good.obj())["class"] == "WATCH"
        await hostile.send(b"?WATCH=" + b"x" * 5 * 1024 + b"\n")
        rest = await asyncio.wait_for(hostile.reader.read(), TIMEOUT_S)
        assert b"TPV" not in rest  # closed, nothing more
        await settle(lambda: server.clients == 1)
        assert server.oversized_requests == 1
        server.publish(tpv(1))
        assert await good.obj() == tpv(1)
        hostile.close()
        good.close()

    run(test, make_server(tmp_path))


def test_client_that_never_reads_is_dropped_and_others_get_every_tpv(tmp_path: Path) -> None:
    pad = "x" * 2000  # fills the stuck client's kernel buffer quickly

    async def test(server: FixServer) -> None:
        stuck = await connect(server)
        await stuck.send(b'?WATCH={"enable":true,"json":true};\n')
        good = await connect(server)
        await good.send(b'?WATCH={"enable":true,"json":true};\n')
        assert (await good.obj())["class"] == "WATCH"
        await settle(lambda: server.stats()["clients"] == 2)
        count = 2000
        for i in range(count):
            server.publish(tpv(i, pad=pad))  # synchronous: cannot wait on a client
            assert await good.obj() == tpv(i, pad=pad)
        assert server.dropped_clients == 1
        assert server.clients == 1
        # The dropped client's connection ends after whatever it had buffered.
        while await asyncio.wait_for(stuck.reader.read(1 << 20), TIMEOUT_S):
            pass
        stuck.close()
        good.close()

    run(test, make_server(tmp_path, queue_limit=8))


def test_flood_of_requests_without_reading_replies_drops_only_that_client(
    tmp_path: Path,
) -> None:
    async def test(server: FixServer) -> None:
        good = await connect(server)
        flood = await connect(server)
        flood.writer.write(b"?VERSION;" * 40000)  # 360 KB of requests, replies never read
        with contextlib.suppress(ConnectionError):
            await flood.writer.drain()
        await settle(lambda: server.dropped_clients == 1)
        await good.send(b"?POLL;\n")
        assert (await good.obj())["class"] == "POLL"
        assert server.clients == 1
        flood.close()
        good.close()

    run(test, make_server(tmp_path, queue_limit=8))


def test_publish_without_clients_keeps_latest_and_drops_none_and_nan(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        server.publish({"class": "TPV", "mode": 1, "lat": None, "eph": float("nan"), "t": 0.1})
        assert server.latest == {"class": "TPV", "mode": 1, "t": 0.1}
        assert server.published == 1

    run(test, make_server(tmp_path))


def test_encode_is_compact_crlf_without_null() -> None:
    assert encode({"class": "TPV", "mode": 1, "lat": None, "x": {"y": None}}) == (
        b'{"class":"TPV","mode":1,"x":{}}\r\n'
    )


def test_socket_mode_0660_stale_file_replaced_and_removed_on_close(tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))  # a socket file nobody listens on, as after a crash
    stale.close()
    assert path.exists()

    async def test(server: FixServer) -> None:
        assert stat.S_ISSOCK(path.stat().st_mode)
        assert stat.S_IMODE(path.stat().st_mode) == 0o660
        (await connect(server)).close()

    run(test, make_server(tmp_path))
    assert not path.exists()


def test_socket_in_use_by_a_live_server_is_refused(tmp_path: Path) -> None:
    async def test(first: FixServer) -> None:
        second = make_server(tmp_path)
        with pytest.raises(ConfigError) as err:
            await second.start()
        assert str(err.value) == f"socket {tmp_path / 's.sock'}: another process is serving it"
        (await connect(first)).close()  # the first one still serves

    run(test, make_server(tmp_path))


def test_socket_setup_errors_name_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "nodir" / "s.sock"
    server = make_server(tmp_path, unix_path=str(missing))
    with pytest.raises(ConfigError) as err:
        asyncio.run(server.start())
    assert str(err.value) == f"socket {missing}: directory {missing.parent} does not exist"

    regular = tmp_path / "file.sock"
    regular.write_text("not a socket")
    server = make_server(tmp_path, unix_path=str(regular))
    with pytest.raises(ConfigError) as err:
        asyncio.run(server.start())
    assert str(err.value) == f"socket {regular}: exists and is not a socket; not replacing it"
    assert regular.read_text() == "not a socket"


def test_tcp_addresses_must_be_loopback() -> None:
    assert parse_tcp_address("127.0.0.1:2948") == ("127.0.0.1", 2948)
    assert parse_tcp_address("[::1]:2948") == ("::1", 2948)
    assert parse_tcp_address("localhost:0") == ("127.0.0.1", 0)
    with pytest.raises(ConfigError) as err:
        parse_tcp_address("0.0.0.0:2948")
    assert "only loopback addresses are allowed" in str(err.value)
    with pytest.raises(ConfigError) as err:
        parse_tcp_address("127.0.0.1")
    assert str(err.value) == (
        "output.tcp '127.0.0.1': expected HOST:PORT or [IPV6]:PORT, e.g. 127.0.0.1:2948"
    )
    with pytest.raises(ConfigError):
        parse_tcp_address("127.0.0.1:http")


def test_tcp_port_in_use_is_a_config_error(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = make_server(tmp_path, tcp=f"127.0.0.1:{port}")
        with pytest.raises(ConfigError) as err:
            asyncio.run(server.start())
        assert str(err.value).startswith(f"output.tcp 127.0.0.1:{port}: cannot listen: ")
    assert not (tmp_path / "s.sock").exists()  # the half-started server cleaned up


def test_tcp_endpoint_speaks_the_same_protocol(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        assert server.tcp_address is not None
        conn = Conn(*await asyncio.open_connection(*server.tcp_address))
        await conn.greeted()
        await conn.send(b'?WATCH={"enable":true,"json":true};')
        assert (await conn.obj())["class"] == "WATCH"
        server.publish(tpv(3))
        assert await conn.obj() == tpv(3)
        conn.close()

    run(test, make_server(tmp_path, tcp="127.0.0.1:0"))


class Publisher:
    """A ServerThread fed with a TPV every few milliseconds until stopped."""

    def __init__(self, server: FixServer) -> None:
        self.thread = ServerThread(server)
        self._stop = threading.Event()
        self._feeder = threading.Thread(target=self._feed, daemon=True)

    def _feed(self) -> None:
        i = 0
        while not self._stop.wait(0.02):
            self.thread.publish(tpv(i))
            i += 1

    def __enter__(self) -> Publisher:
        self.thread.start()
        self._feeder.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._feeder.join()
        self.thread.stop()


def test_server_thread_start_raises_the_config_error(tmp_path: Path) -> None:
    thread = ServerThread(make_server(tmp_path, unix_path=str(tmp_path / "no" / "s.sock")))
    with pytest.raises(ConfigError):
        thread.start()


@pytest.mark.skipif(shutil.which("gpspipe") is None, reason="gpspipe (gpsd-clients) not installed")
def test_gpspipe_reads_the_tcp_endpoint(tmp_path: Path) -> None:
    server = make_server(tmp_path, tcp="127.0.0.1:0")
    with Publisher(server):
        assert server.tcp_address is not None
        host, port = server.tcp_address
        done = subprocess.run(
            ["gpspipe", "-w", "-n", "6", f"{host}:{port}"],
            capture_output=True,
            timeout=30,
            check=True,
        )
    objects = [json.loads(line) for line in done.stdout.decode().splitlines() if line]
    classes = [obj["class"] for obj in objects]
    assert classes[:2] == ["VERSION", "WATCH"]
    assert classes[2:] == ["TPV"] * 4
    assert all(obj["mode"] == 2 and obj["device"] == "whonetd" for obj in objects[2:])


GPS_CLIENT = """
import sys
sys.path.append("/usr/lib/python3/dist-packages")
try:
    import gps
except ImportError:
    sys.exit(77)
session = gps.gps(host=sys.argv[1], port=sys.argv[2], mode=gps.WATCH_ENABLE | gps.WATCH_JSON)
for _ in range(20):
    report = session.next()
    if report["class"] == "TPV":
        print(report["mode"], report["lat"], report["lon"], report.get("status"))
        break
session.close()
"""


def test_python_gps_client_reads_the_tcp_endpoint(tmp_path: Path) -> None:
    server = make_server(tmp_path, tcp="127.0.0.1:0")
    with Publisher(server):
        assert server.tcp_address is not None
        host, port = server.tcp_address
        done = subprocess.run(
            [sys.executable, "-c", GPS_CLIENT, host, str(port)],
            capture_output=True,
            timeout=30,
            env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
        )
    if done.returncode == 77:
        pytest.skip("python3-gps is not importable from this interpreter")
    assert done.returncode == 0, done.stderr.decode()
    mode, lat, lon, status = done.stdout.decode().split()
    assert (mode, lon, status) == ("2", "-1.5197", "6")
    assert abs(float(lat) - 52.4068) < 1e-3
