"""Fault corpus: socket abuse. Garbage, 1 MiB lines, deep JSON, non-UTF-8, 200 and 2,000
clients, rapid connects, and accept() failing for want of file descriptors. The server
answers what can be answered, closes only the offender, and keeps serving the others."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_server import TIMEOUT_S, Conn, connect, make_server, run, settle, tpv

from whonetd.shell.server import DEFAULT_MAX_CLIENTS, FixServer, RequestError, ServerThread


async def still_serves(server: FixServer) -> None:
    """A fresh client is greeted and answered."""
    probe = await connect(server)
    await probe.send(b"?VERSION;\n")
    assert (await probe.obj())["class"] == "VERSION"
    probe.close()


GARBAGE = {
    "deep WATCH": b"?WATCH=" + b"[" * 2000 + b";\n",
    "deep object": b"?WATCH=" + b'{"":' * 1010 + b";\n",
    "non-utf8": b"?\xff\xfe\xfd;\n",
    "binary": bytes(range(256)).replace(b"\n", b"") + b"\n",
    "no question mark": b"WATCH;\n",
    "unknown": b"?FOO;\n",
    "bad json": b'?WATCH={"enable":tru};\n',
    "json not an object": b"?WATCH=[1,2];\n",
    "watch wrong types": b'?WATCH={"enable":"yes"};\n',
    "poll with argument": b"?POLL={};\n",
    "nul bytes": b"?\x00\x00;\n",
}


@pytest.mark.parametrize("request_bytes", list(GARBAGE.values()), ids=list(GARBAGE))
def test_every_bad_request_is_answered_error_and_the_connection_stays(
    tmp_path: Path, request_bytes: bytes
) -> None:
    """Finding 8: 2,000 ``[`` raised RecursionError; the client got nothing and was dropped."""

    async def test(server: FixServer) -> None:
        conn = await connect(server)
        await conn.send(request_bytes)
        reply = await conn.obj()
        assert reply["class"] == "ERROR" and reply["message"]
        await conn.send(b"?VERSION;\n")
        while (reply := await conn.obj())["class"] == "ERROR":  # several requests in one
            pass
        assert reply["class"] == "VERSION"
        assert server.bad_requests >= 1 and server.internal_errors == 0
        conn.close()

    run(test, make_server(tmp_path))


def test_a_1_mib_line_closes_only_that_client(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        good = await connect(server)
        await good.send(b'?WATCH={"enable":true,"json":true};\n')
        assert (await good.obj())["class"] == "WATCH"
        big = await connect(server)
        big.writer.write(b"?" + b"A" * (1 << 20) + b"\n")
        with pytest.raises((ConnectionError, asyncio.IncompleteReadError)):
            await big.writer.drain()
            assert await asyncio.wait_for(big.reader.read(), TIMEOUT_S) == b""
            raise ConnectionResetError  # EOF without a reset is the same outcome
        assert server.oversized_requests == 1
        server.publish(tpv(1))
        assert await good.obj() == tpv(1)
        big.close()
        good.close()

    run(test, make_server(tmp_path))


def test_200_clients_are_served_up_to_the_cap_and_the_rest_refused(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        conns = [await Conn.unix(server) for _ in range(200)]
        greetings = [await conn.obj() for conn in conns]
        served = [g for g in greetings if g["class"] == "VERSION"]
        refused = [g for g in greetings if g["class"] == "ERROR"]
        assert len(served) == 50 and len(refused) == 150
        assert refused[0]["message"] == "too many clients"
        assert server.refused_clients == 150 and server.clients == 50
        for conn in conns:
            conn.close()
        await settle(lambda: server.clients == 0)
        await still_serves(server)

    run(test, make_server(tmp_path, max_clients=50))


def test_2000_clients_at_the_default_cap(tmp_path: Path) -> None:
    """Blocking connects from this thread to a server on its own loop, as real clients."""
    served = ServerThread(make_server(tmp_path))
    served.start()
    socks: list[socket.socket] = []
    try:
        path = served.server.unix_path
        assert path is not None
        for _ in range(2000):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            socks.append(sock)
            sock.connect(path)  # blocking: waits while the backlog is full
            sock.settimeout(TIMEOUT_S)
        greetings = [json.loads(sock.makefile("rb").readline())["class"] for sock in socks]
        assert greetings.count("VERSION") == DEFAULT_MAX_CLIENTS
        assert greetings.count("ERROR") == 2000 - DEFAULT_MAX_CLIENTS
        assert served.call(lambda: served.server.refused_clients) == 2000 - DEFAULT_MAX_CLIENTS
        for sock in socks:
            sock.close()
        socks.clear()
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
            probe.settimeout(TIMEOUT_S)
            probe.connect(path)
            assert json.loads(probe.makefile("rb").readline())["class"] == "VERSION"
    finally:
        for sock in socks:
            sock.close()
        served.stop()


def test_rapid_connects_and_disconnects_leave_nothing_behind(tmp_path: Path) -> None:
    async def test(server: FixServer) -> None:
        for _ in range(300):
            conn = await Conn.unix(server)
            conn.close()
        await settle(lambda: server.connections + server.refused_clients >= 300)
        await settle(lambda: server.clients == 0)
        await still_serves(server)

    run(test, make_server(tmp_path))


def test_an_added_command_is_served_and_its_errors_answered(tmp_path: Path) -> None:
    """The parser is extended by name (the way ?CALIBRATION is added)."""

    def echo(arg: object, kind: str) -> dict[str, object]:
        if arg == "boom":
            raise RequestError("boom is not allowed")
        if arg == "crash":
            raise ZeroDivisionError("crash")
        return {"class": "ECHO", "arg": arg, "kind": kind}

    async def test(server: FixServer) -> None:
        server.add_command("ECHO", echo)
        conn = await connect(server)
        await conn.send(b'?ECHO={"x":1};?ECHO;?ECHO="boom";?ECHO="crash";\n')
        assert await conn.obj() == {"class": "ECHO", "arg": {"x": 1}, "kind": "unix"}
        assert await conn.obj() == {"class": "ECHO", "kind": "unix"}
        refused = {"class": "ERROR", "message": "Invalid ECHO: boom is not allowed"}
        assert await conn.obj() == refused
        assert (await conn.obj())["class"] == "ERROR"
        assert server.internal_errors == 1
        conn.close()

    run(test, make_server(tmp_path))


EMFILE_CHILD = textwrap.dedent(
    """
    import asyncio, logging, resource, sys
    from whonetd.shell.server import FixServer

    logging.basicConfig(level=logging.WARNING, format="%(message)s")

    async def main() -> None:
        server = FixServer(unix_path=sys.argv[1], tcp=None, status=lambda: {}, release="t",
                           max_clients=4000)
        await server.start()
        resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))
        print("listening", flush=True)
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, sys.stdin.readline)  # the test: "report"
        print(server.accept_errors, server.clients, flush=True)
        await loop.run_in_executor(None, sys.stdin.readline)  # the test: "stop"
        await server.close()

    asyncio.run(main())
    """
)


def test_accept_out_of_file_descriptors_backs_off_with_one_log_line(tmp_path: Path) -> None:
    """Finding 3: idle connections used up the descriptors; accept() failures logged a
    traceback each (67,790 in 25 s). Now: one rate-limited line, and service resumes."""
    path = str(tmp_path / "s.sock")
    if len(path) > 100:
        pytest.skip("temporary path too long for a Unix socket")
    script = tmp_path / "child.py"
    script.write_text(EMFILE_CHILD, encoding="utf-8")
    proc = subprocess.Popen(
        [sys.executable, str(script), path],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    socks: list[socket.socket] = []
    try:
        assert proc.stdout is not None and proc.stdin is not None
        assert proc.stdout.readline().strip() == "listening"
        for _ in range(200):  # well over the child's 64 descriptors
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.connect(path)  # the backlog takes it even when accept() cannot
            socks.append(sock)
            if len(socks) >= 120:
                break
        proc.stdin.write("report\n")
        proc.stdin.flush()
        accept_errors, clients = (int(v) for v in proc.stdout.readline().split())
        assert accept_errors >= 1 and clients < 64
        for sock in socks:
            sock.close()
        socks.clear()
        # Once descriptors are free again a new client is served (the backoff is bounded).
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
            probe.settimeout(TIMEOUT_S)
            probe.connect(path)
            greeting = probe.makefile("rb").readline()
            assert json.loads(greeting)["class"] == "VERSION"
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        assert proc.wait(TIMEOUT_S) == 0
    finally:
        for sock in socks:
            sock.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(TIMEOUT_S)
    assert proc.stderr is not None
    err = proc.stderr.read()
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "cannot accept" in line]
    assert 1 <= len(lines) <= 3, err[:2000]
