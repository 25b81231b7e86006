"""The live path at recorded pace: whonetd's daemon as its own process on an slcan line.

The bench opens a pseudo-terminal and writes the log's frames to it as an slcan adapter
would (``t1B08...\\r``), at recorded pace: the whole bus, every ID. On the other side runs
whonetd's own :class:`~whonetd.run.daemon.Daemon` in a separate "daemon side" process,
its ``[can]`` set to python-can's ``slcan`` interface on that terminal, so the filtering is
python-can's software filter, as with USB adapters. The bench is a ``?WATCH`` client on the
daemon's real Unix socket. Then the same feed goes to the bare python-can receive loop
(:mod:`whonetd.bench.bare`) on a fresh terminal.

Probes attach through hooks the daemon offers, never by replacing its methods: a probe
sink among the publisher's sinks (the fix and the closing frame's arrival, read from the
daemon's current pipeline, so a pipeline swapped in after a clock step is seen too), and
the server's ``write_hooks`` (each write to a client's socket). The clock of every stamp is
``time.time()``, as python-can's slcan stamps a frame when it reads it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Sequence
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.bench.context import BenchError, resolve_config
from whonetd.bench.procfs import machine_load, machine_ticks, process_cpu_s, rss_mb, stamps
from whonetd.errors import WhonetError
from whonetd.shell.replay import LogFrames

#: The daemon side waits this long for the bench, and the bench for the daemon side (s).
HANDSHAKE_TIMEOUT_S: Final = 60.0
#: Extra wall time a live run may take beyond its nominal length before it is killed (s).
LIVE_GRACE_S: Final = 60.0
#: Readings of RSS and CPU taken over one live run (plus one at each end).
SAMPLES: Final = 20
#: Quiet time after the last frame for the server to write the last fixes (s).
FLUSH_S: Final = 0.3
#: The first seconds of log are the cold start (the first GNSS fix builds the tangent
#: plane's transformer, the model's first step sizes its buffers): CPU, RSS and the latency
#: percentiles start after them (s).
WARMUP_S: Final = 1.0
#: Before the feed starts, the daemon runs this long without frames: its idle CPU (s).
IDLE_S: Final = 2.0
#: Slowest fixes listed with each latency (fix time and ms), to tell one-offs from a tail.
SLOWEST_SHOWN: Final = 5


# ---- the feed -------------------------------------------------------------------------------


class Feed:
    """The log's frames as slcan lines with their offsets in the log, at most ``max_log_s``."""

    def __init__(self, log: Path, max_log_s: float, keep: set[tuple[int, bool]]) -> None:
        rel: list[float] = []
        lines: list[bytes] = []
        mapped: list[bool] = []
        t0: float | None = None
        for msg in LogFrames(log):
            t = float(msg.timestamp)
            t0 = t if t0 is None else t0
            if t - t0 > max_log_s:
                break
            if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
                continue
            frame_id = msg.arbitration_id
            head = f"T{frame_id:08X}" if msg.is_extended_id else f"t{frame_id:03X}"
            lines.append(f"{head}{len(msg.data)}{bytes(msg.data).hex().upper()}\r".encode())
            rel.append(t - t0)
            mapped.append((msg.arbitration_id, msg.is_extended_id) in keep)
        self.rel_s = np.array(rel)
        self.lines = lines
        self.mapped = np.array(mapped, dtype=bool)

    def __len__(self) -> int:
        return len(self.lines)


def open_line() -> tuple[int, int, str]:
    """A raw pseudo-terminal: (master fd, slave fd, slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def send(master: int, feed: Feed, speed: float) -> dict[str, Any]:
    """Write the feed at ``speed`` times recorded pace; when each line was offered (time.time).

    Lines due together go in one write. What the adapter's user writes back (python-can's
    open and close commands) is read and dropped.
    """
    written = stamps(len(feed))
    rel, lines = feed.rel_s.tolist(), feed.lines
    start = time.time()
    late = 0.0
    k, n = 0, len(lines)
    while k < n:
        due = start + rel[k] / speed
        now = time.time()
        if due > now:
            time.sleep(due - now)
            now = time.time()
        else:
            late = max(late, now - due)
        j = k + 1
        while j < n and start + rel[j] / speed <= now:
            j += 1
        # stamped as offered: a write that blocks (the reader is behind) counts as latency
        written[k:j] = time.time()
        os.write(master, b"".join(lines[k:j]))
        k = j
        if select.select([master], [], [], 0)[0]:
            os.read(master, 4096)
    return {"written": written, "late_max_ms": 1000.0 * late, "wall_s": time.time() - start}


# ---- the daemon side (a separate process) ---------------------------------------------------


class FixProbe:
    """A sink among the daemon's publisher's sinks, and a hook on its server's writes.

    For each published fix it notes when it was handed to the sinks and the timestamp of
    the last frame the daemon's current pipeline took (the frame that closed the fix's
    interval, when it is later than the fix; else the tick emitted the fix in a silence).
    python-can's slcan stamps a frame with time.time() when it reads it off the line, so
    that timestamp is the frame's arrival in the daemon.
    """

    def __init__(self, daemon: Any, capacity: int) -> None:
        self._daemon = daemon
        self.fix_t = stamps(capacity)
        self.closing = stamps(capacity)
        self.published = stamps(capacity)
        self.written = stamps(capacity)
        self.fixes = 0
        self.writes = 0

    def publish(self, tpv: dict[str, Any]) -> None:
        """Publisher sink: note the fix (after the server's sink queued it)."""
        k = self.fixes
        if k < len(self.fix_t):
            self.published[k] = time.time()
            self.fix_t[k] = datetime.fromisoformat(str(tpv["time"])).timestamp()
            last = self._daemon.pipeline.last_frame_t
            self.closing[k] = last if last is not None else 0.0
        self.fixes += 1

    def close(self) -> None:
        """Sinks are closed at the end of the run: nothing to release."""

    def on_write(self, data: bytes) -> None:
        """Server write hook: stamp the TPV lines of one write to the watching client."""
        lines = data.count(b'"class":"TPV"')
        if lines:
            stamp = time.time()
            n0 = min(self.writes, len(self.written))
            n1 = min(self.writes + lines, len(self.written))
            self.written[n0:n1] = stamp
            self.writes += lines


async def _daemon_async(spec: dict[str, Any]) -> dict[str, Any]:
    """Run whonetd's live Daemon on the slcan line until the bench says DONE, measured."""
    from whonetd.run.daemon import Daemon, DaemonOptions

    config, _note = resolve_config(Path(spec["config"]) if spec["config"] else None, spec["model"])
    config = config.with_changes(
        state=None, can=replace(config.can, interface="slcan", channel=spec["channel"])
    )
    daemon = Daemon(config, DaemonOptions(socket=Path(spec["socket"])), env={})
    probe = FixProbe(daemon, math.ceil(spec["max_log_s"] * config.output.rate_hz) + 100)
    daemon.publisher.sinks.append(probe)
    stop = asyncio.Event()
    done = asyncio.Event()
    loop = asyncio.get_running_loop()
    task = asyncio.create_task(daemon.run(stop), name="daemon")
    ready = asyncio.create_task(daemon.ready.wait())
    await asyncio.wait(
        {task, ready}, timeout=HANDSHAKE_TIMEOUT_S, return_when=asyncio.FIRST_COMPLETED
    )
    if not daemon.ready.is_set():
        ready.cancel()
        stop.set()
        await task  # raises the daemon's setup error, if that was it
        raise BenchError("daemon side: the daemon did not become ready")
    daemon.server.write_hooks.append(probe.on_write)

    def wait_done() -> None:
        sys.stdin.readline()
        loop.call_soon_threadsafe(done.set)

    threading.Thread(target=wait_done, name="whonet-bench-done", daemon=True).start()
    print("READY", flush=True)
    samples: list[dict[str, Any]] = []
    ticks0 = machine_ticks()
    interval = max(0.1, spec["seconds"] / SAMPLES)

    def sample() -> None:
        rss, hwm = rss_mb()
        samples.append(
            {
                "t": time.time(),
                "frames": daemon.pipeline.decoder.counters.frames,
                "corrections": daemon.pipeline.counters.corrections,
                "cpu_s": process_cpu_s(),
                "rss_mb": rss,
                "hwm_mb": hwm,
            }
        )

    sample()
    await asyncio.sleep(IDLE_S)  # the bench feeds nothing yet: the daemon idle
    sample()
    while not done.is_set() and not task.done():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(done.wait(), interval)
        sample()
    deadline = time.monotonic() + LIVE_GRACE_S  # a daemon behind the feed catches up
    while daemon.pipeline.decoder.counters.frames < spec["mapped"] and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    await asyncio.sleep(FLUSH_S)
    sample()
    machine = machine_load(ticks0, machine_ticks())
    server_stats = daemon.server.stats()
    bus = daemon.bus.counters
    stop.set()
    await task
    n = min(probe.fixes, len(probe.fix_t))
    return {
        "samples": samples,
        "machine_during_run": machine,
        "server": server_stats,
        "bus": {k: v for k, v in vars(bus).items() if isinstance(v, int | float)},
        "fixes": probe.fixes,
        "tpv_writes": probe.writes,
        "corrector": daemon.pipeline.corrector.name,
        "fix_t": probe.fix_t[:n].tolist(),
        "closing": probe.closing[:n].tolist(),
        "published": probe.published[:n].tolist(),
        "written": probe.written[:n].tolist(),
    }


def daemon_side(spec_path: Path) -> int:
    """Entry of the daemon-side process: run, write the measurements to ``spec["out"]``."""
    spec = json.loads(spec_path.read_text(encoding="utf-8"))
    try:
        result = asyncio.run(_daemon_async(spec))
    except WhonetError as err:
        print(f"whonet-bench: daemon side: {err}", file=sys.stderr)
        return 2
    Path(spec["out"]).write_text(json.dumps(result), encoding="utf-8")
    return 0


# ---- the bench side -------------------------------------------------------------------------


def _ready(proc: subprocess.Popen[str], what: str) -> None:
    """Wait for a child's READY line."""
    assert proc.stdout is not None
    if not select.select([proc.stdout], [], [], HANDSHAKE_TIMEOUT_S)[0]:
        raise BenchError(f"{what} did not start in time")
    line = proc.stdout.readline()
    if line.strip() != "READY":
        proc.wait(10)
        raise BenchError(f"{what} failed to start (exit {proc.returncode}): {line!r}")


def _watch(path: str) -> socket.socket:
    """Connect to the fix socket, enable ?WATCH and read its answer."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(HANDSHAKE_TIMEOUT_S)
    sock.connect(path)
    sock.sendall(b'?WATCH={"enable":true,"json":true};\n')
    pending = b""
    while b'"class":"WATCH"' not in pending:
        chunk = sock.recv(65536)
        if not chunk:
            raise BenchError("fix socket closed before answering ?WATCH")
        pending += chunk
    return sock


class _Client(threading.Thread):
    """The ?WATCH client: receive time of every TPV line."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(name="whonet-bench-client", daemon=True)
        self.sock = sock
        self.received: list[float] = []

    def run(self) -> None:
        """Read until the daemon closes the socket."""
        pending = b""
        self.sock.settimeout(None)
        with contextlib.suppress(OSError), self.sock:
            while chunk := self.sock.recv(65536):
                stamp = time.time()
                pending += chunk
                *lines, pending = pending.split(b"\n")
                self.received += [stamp] * sum(b'"class":"TPV"' in line for line in lines)


def daemon_run(
    feed: Feed,
    config_path: Path | None,
    model: str,
    speed: float,
    seconds: float,
    python: str = sys.executable,
) -> dict[str, Any]:
    """The daemon on the feed: its latency, CPU and RSS."""
    workdir = Path(tempfile.mkdtemp(prefix="whonet-bench-"))
    master, slave, path = open_line()
    try:
        spec: dict[str, Any] = {
            "config": str(config_path) if config_path else None,
            "model": model,
            "channel": path,
            "seconds": seconds,
            "max_log_s": seconds * speed,
            "mapped": int(feed.mapped.sum()),
            "socket": str(workdir / "fix.sock"),
            "out": str(workdir / "result.json"),
        }
        spec_path = workdir / "spec.json"
        spec_path.write_text(json.dumps(spec), encoding="utf-8")
        proc = subprocess.Popen(
            [python, "-m", "whonetd.bench.live", str(spec_path)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            _ready(proc, "daemon side")
            client = _Client(_watch(spec["socket"]))
            client.start()
            time.sleep(IDLE_S + 0.5)
            sent = send(master, feed, speed)
            time.sleep(FLUSH_S)
            assert proc.stdin is not None
            proc.stdin.write("DONE\n")
            proc.stdin.flush()
            proc.wait(LIVE_GRACE_S)
            client.join(10)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise BenchError(f"live run at {speed:g}x failed: {err}") from err
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode != 0:
            raise BenchError(f"daemon side exited with status {proc.returncode}")
        result = json.loads(Path(spec["out"]).read_text(encoding="utf-8"))
    finally:
        os.close(master)
        os.close(slave)
        shutil.rmtree(workdir, ignore_errors=True)
    return _daemon_figures(result, sent, client.received, feed, speed)


def _quantiles_ms(values: np.ndarray, t_fix: np.ndarray) -> dict[str, Any]:
    """p50, p99 and max in ms of per-fix latencies (s), and the slowest fixes."""
    ms = values * 1000.0
    if len(ms) == 0:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "slowest": []}
    worst = np.argsort(ms)[::-1][:SLOWEST_SHOWN]
    return {
        "n": len(ms),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "slowest": [{"t": round(float(t_fix[i]), 3), "ms": round(float(ms[i]), 3)} for i in worst],
    }


def _window(samples: Sequence[dict[str, Any]], t_first: float) -> dict[str, Any]:
    """CPU % of one core and RSS start/middle/end between warm-up and the last frame taken."""
    warm = next((s for s in samples if s["t"] >= t_first + WARMUP_S), samples[-1])
    end = next((s for s in samples if s["frames"] >= samples[-1]["frames"]), samples[-1])
    wall = end["t"] - warm["t"]
    middle = min(samples, key=lambda s: abs(s["t"] - (warm["t"] + end["t"]) / 2))
    idle = samples[:2]  # the two readings around the idle spell before the feed
    idle_cpu = (
        100.0 * (idle[1]["cpu_s"] - idle[0]["cpu_s"]) / (idle[1]["t"] - idle[0]["t"])
        if len(idle) == 2 and idle[1]["t"] > idle[0]["t"] and idle[1]["frames"] == 0
        else None
    )
    return {
        "cpu_percent_of_core": 100.0 * (end["cpu_s"] - warm["cpu_s"]) / wall if wall > 0 else None,
        "cpu_window_s": wall,
        "cpu_window": [warm["frames"], end["cpu_s"] - warm["cpu_s"]],
        "cpu_idle_percent_of_core": idle_cpu,
        "rss_mb": {
            "start": warm["rss_mb"],
            "middle": middle["rss_mb"],
            "end": end["rss_mb"],
            "before_frames": samples[0]["rss_mb"],
            "peak": max(max(s["hwm_mb"], s["rss_mb"]) for s in samples),
        },
    }


def _daemon_figures(
    result: dict[str, Any],
    sent: dict[str, Any],
    received: list[float],
    feed: Feed,
    speed: float,
) -> dict[str, Any]:
    """Latencies per fix, CPU and RSS of one daemon run."""
    fix_t = np.asarray(result.pop("fix_t"))
    closing = np.asarray(result.pop("closing"))
    written = np.asarray(result.pop("written"))
    published = np.asarray(result.pop("published"))
    got = np.zeros_like(fix_t)
    got[: min(len(got), len(received))] = received[: len(got)]
    t_first = float(sent["written"][0])
    closed = (closing > fix_t) & (closing > 0)
    warm = closed & (closing >= t_first + WARMUP_S)
    out = {
        "speed": speed,
        "frames_fed": len(feed),
        "mapped_fed": int(feed.mapped.sum()),
        "feed_frames_per_s": len(feed) / sent["wall_s"] if sent["wall_s"] > 0 else None,
        "feed_late_max_ms": sent["late_max_ms"],
        "fixes": result["fixes"],
        "fixes_by_tick": int((~closed).sum()),
        "latency_write": _quantiles_ms((written - closing)[warm & (written > 0)], fix_t[warm]),
        "latency_client": _quantiles_ms((got - closing)[warm & (got > 0)], fix_t[warm]),
        "latency_publish": _quantiles_ms((published - closing)[warm], fix_t[warm]),
        "cold_start_max_ms": float(np.max((written - closing)[closed & ~warm], initial=0) * 1e3),
        **_window(result["samples"], t_first),
        **{k: v for k, v in result.items() if k != "samples"},
        "samples": result["samples"],
    }
    out.update(cpu_per_frame(feed, sent["written"], *out.pop("cpu_window")))
    return out


def cpu_per_frame(
    feed: Feed, written: np.ndarray, mapped_done: int, cpu_s: float
) -> dict[str, Any]:
    """CPU per bus frame after the first ``mapped_done`` mapped frames (all of them taken
    by the end of the span), and what it makes at the log's own rate.

    On a busy machine a process gets the share of a core the scheduler grants and falls
    behind the feed, so its CPU % is capped; its CPU time per frame is not, and times the
    log's frame rate it is the share of a core the recorded pace needs.
    """
    after = np.flatnonzero(feed.mapped)
    start = int(after[mapped_done]) + 1 if mapped_done < len(after) else len(feed)
    frames = len(feed) - start
    rate = len(feed) / float(feed.rel_s[-1]) if len(feed) > 1 and feed.rel_s[-1] > 0 else 0.0
    us = 1e6 * cpu_s / frames if frames else None
    return {
        "cpu_us_per_bus_frame": us,
        "cpu_percent_of_core_at_log_rate": None if us is None else us * rate / 1e4,
        "log_frames_per_s": rate,
    }


def bare_run(
    feed: Feed, keep: set[tuple[int, bool]], speed: float, python: str = sys.executable
) -> dict[str, Any]:
    """The bare python-can slcan receive loop on the same feed: CPU and receive latency."""
    from whonetd.shell.live import bus_filters

    workdir = Path(tempfile.mkdtemp(prefix="whonet-bench-bare-"))
    master, slave, path = open_line()
    mapped = int(feed.mapped.sum())
    warm_frames = max(1, int(np.searchsorted(feed.rel_s[feed.mapped], WARMUP_S)))
    try:
        spec: dict[str, Any] = {
            "channel": path,
            "can_filters": bus_filters(sorted(keep)),
            "frames": mapped,
            "warm_frames": warm_frames,
            "out": str(workdir / "bare.json"),
        }
        spec_path = workdir / "spec.json"
        spec_path.write_text(json.dumps(spec), encoding="utf-8")
        proc = subprocess.Popen(
            [python, "-m", "whonetd.bench.bare", "receive", str(spec_path)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            _ready(proc, "bare receive loop")
            time.sleep(0.5)
            sent = send(master, feed, speed)
            proc.wait(LIVE_GRACE_S)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise BenchError(f"bare receive loop failed: {err}") from err
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        result = json.loads(Path(spec["out"]).read_text(encoding="utf-8"))
    finally:
        os.close(master)
        os.close(slave)
        shutil.rmtree(workdir, ignore_errors=True)
    received = np.asarray(result["received"])
    sent_mapped = np.asarray(sent["written"])[feed.mapped][: len(received)]
    rel = feed.rel_s[feed.mapped][: len(received)]
    lat = (received - sent_mapped)[rel >= WARMUP_S]
    (t0, c0), (t1, c1) = result["cpu"][0], result["cpu"][-1]
    return {
        "frames_received": result["frames"],
        "mapped_fed": mapped,
        "cpu_percent_of_core": 100.0 * (c1 - c0) / (t1 - t0) if t1 > t0 else None,
        "cpu_window_s": t1 - t0,
        **cpu_per_frame(feed, np.asarray(sent["written"]), warm_frames, c1 - c0),
        "receive_latency": _quantiles_ms(lat, rel[rel >= WARMUP_S]),
        "feed_late_max_ms": sent["late_max_ms"],
    }


if __name__ == "__main__":
    sys.exit(daemon_side(Path(sys.argv[1])))
