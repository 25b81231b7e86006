"""Soak: a long simulated drive replayed paced, socket served, clients coming and going.

Reproducible recipe (not a test): generates a ``whonet-sim`` drive (default one hour,
scenario ``mixed``), replays it with ``whonetd --replay LOG --speed 10 --socket PATH``
and, while it runs, keeps clients attaching and detaching (watchers for a few seconds
each, ``?STATUS``/``?POLL`` pollers, one client that never reads) and samples the
daemon's RSS from /proc. It reports the RSS after warm-up and its spread, which should
stay within 10 %, plus what the clients saw. Run it niced on a shared machine::

    nice -n 10 python tools/soak.py --json soak.json

Exit status 0 when the RSS stayed flat within ``--tolerance`` and the replay ended
with its summary line, else 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

WATCH = b'?WATCH={"enable":true,"json":true};\n'
SAMPLE_EVERY_S = 2.0
#: The RSS before this share of the run is warm-up (model buffers, first allocations).
WARMUP_SHARE = 0.1


@dataclass
class ClientCounts:
    """What the soak's clients did and saw."""

    connects: int = 0
    refused: int = 0
    tpvs: int = 0
    status_replies: int = 0
    poll_replies: int = 0
    errors: list[str] = field(default_factory=list)


def rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` in MB (None once it has gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def simulate(directory: Path, scenario: str, duration_s: float, seed: int) -> Path:
    """The drive as an ASC log (and its truth CSV) from ``whonet-sim``."""
    log = directory / f"soak-{scenario}-{int(duration_s)}s.asc"
    command = [sys.executable, "-m", "whonetd.sim.cli", "--scenario", scenario]
    command += ["--duration", str(duration_s), "--seed", str(seed), "-o", str(log)]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return log


def _lines(sock: socket.socket) -> Any:
    """Objects from a socket, one JSON line each, until EOF or timeout."""
    with sock.makefile("rb") as stream:
        for line in stream:
            yield json.loads(line)


def watcher(path: str, seconds: float, counts: ClientCounts, lock: threading.Lock) -> None:
    """Attach, watch TPVs for ``seconds``, detach."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(5.0)
            sock.connect(path)
            sock.sendall(WATCH)
            end = time.monotonic() + seconds
            got = 0
            for obj in _lines(sock):
                if obj.get("class") == "ERROR":
                    with lock:
                        counts.refused += 1
                    return
                if obj.get("class") == "TPV":
                    got += 1
                if time.monotonic() >= end:
                    break
            with lock:
                counts.connects += 1
                counts.tpvs += got
    except (OSError, ValueError) as err:
        with lock:
            counts.errors.append(f"watcher: {err}")


def poller(path: str, request: bytes, cls: str, counts: ClientCounts, lock: threading.Lock) -> None:
    """One request and its reply on a fresh connection."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(5.0)
            sock.connect(path)
            sock.sendall(request)
            for obj in _lines(sock):
                if obj.get("class") == cls:
                    with lock:
                        counts.connects += 1
                        if cls == "STATUS":
                            counts.status_replies += 1
                        else:
                            counts.poll_replies += 1
                    return
    except (OSError, ValueError) as err:
        with lock:
            counts.errors.append(f"{cls.lower()}: {err}")


def clients(path: str, stop: threading.Event, counts: ClientCounts, rng: random.Random) -> None:
    """Keep clients coming and going until ``stop``; one stuck client that never reads."""
    lock = threading.Lock()
    stuck = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        stuck.connect(path)
        stuck.sendall(WATCH)
    except OSError as err:
        counts.errors.append(f"stuck: {err}")
    threads: list[threading.Thread] = []
    target: Callable[..., None]
    args: tuple[Any, ...]
    while not stop.wait(rng.uniform(0.2, 1.0)):
        if not os.path.exists(path):
            break  # the replay ended and removed its socket
        kind = rng.random()
        if kind < 0.5:
            target, args = watcher, (path, rng.uniform(1.0, 8.0), counts, lock)
        elif kind < 0.8:
            target, args = poller, (path, b"?STATUS;\n", "STATUS", counts, lock)
        else:
            target, args = poller, (path, b"?POLL;\n", "POLL", counts, lock)
        thread = threading.Thread(target=target, args=args, daemon=True)
        thread.start()
        threads.append(thread)
        threads = [t for t in threads if t.is_alive()]
    for thread in threads:
        thread.join(10.0)
    stuck.close()


def soak(args: argparse.Namespace) -> dict[str, Any]:
    """Run one soak; the figures as a dict."""
    work = Path(args.out or tempfile.mkdtemp(prefix="soak-"))
    work.mkdir(parents=True, exist_ok=True)
    log = Path(args.log) if args.log else simulate(work, args.scenario, args.duration, args.seed)
    sock = str(work / "s.sock")
    command = [sys.executable, "-m", "whonetd.run.cli", "--replay", str(log)]
    command += ["--speed", str(args.speed), "--socket", sock]
    command += ["--output-jsonl", str(work / "fixes.jsonl")]
    if args.model:
        command += ["--model", args.model]
    started = time.monotonic()
    load_before = os.getloadavg()[0]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    samples: list[tuple[float, float]] = []
    counts = ClientCounts()
    stop = threading.Event()
    for _ in range(1200):
        if os.path.exists(sock) or proc.poll() is not None:
            break
        time.sleep(0.1)
    serving = time.monotonic()  # the replay has begun: RSS counts from here
    load = threading.Thread(
        target=clients, args=(sock, stop, counts, random.Random(args.seed)), daemon=True
    )
    load.start()
    while proc.poll() is None:
        rss = rss_mb(proc.pid)
        if rss is not None:
            samples.append((time.monotonic() - serving, rss))
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(SAMPLE_EVERY_S)
    stop.set()
    load.join(30.0)
    _, stderr = proc.communicate()
    wall = time.monotonic() - started
    replay_s = time.monotonic() - serving
    steady = [rss for t, rss in samples if t >= WARMUP_SHARE * replay_s]
    first = steady[0] if steady else float("nan")
    low, high = (min(steady), max(steady)) if steady else (float("nan"), float("nan"))
    summary = stderr.strip().splitlines()[-1] if stderr.strip() else ""
    return {
        "command": " ".join(command),
        "log": str(log),
        "log_s": args.duration if not args.log else None,
        "speed": args.speed,
        "wall_s": round(wall, 1),
        "replay_wall_s": round(replay_s, 1),
        "exit_status": proc.returncode,
        "loadavg_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
        "summary": summary,
        "rss_mb": {
            "samples": len(samples),
            "after_warmup_first": round(first, 1),
            "min": round(low, 1),
            "max": round(high, 1),
            "end": round(steady[-1], 1) if steady else None,
            "spread_percent": round(100.0 * (high - low) / low, 2) if steady else None,
        },
        "clients": asdict(counts) | {"errors": _tally(counts.errors)},
        "stderr": stderr.strip().splitlines()[-6:],
    }


def _tally(errors: list[str]) -> dict[str, int]:
    """Client errors by kind, e.g. ``{"watcher: timed out": 3}``."""
    tally: dict[str, int] = {}
    for error in errors:
        tally[error] = tally.get(error, 0) + 1
    return tally


def main(argv: list[str] | None = None) -> int:
    """Command line: run the soak, print and optionally save its figures."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="mixed")
    parser.add_argument("--duration", type=float, default=3600.0, help="log seconds")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--speed", type=float, default=10.0, help="replay pace (>= 10)")
    parser.add_argument("--log", help="replay this log instead of simulating one")
    parser.add_argument("--model", help="--model for whonetd (default: the config's)")
    parser.add_argument("--out", help="working directory (default: a new temporary one)")
    parser.add_argument("--json", help="write the figures here as JSON")
    parser.add_argument("--tolerance", type=float, default=10.0, help="max RSS spread, %%")
    args = parser.parse_args(argv)
    figures = soak(args)
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    spread = figures["rss_mb"]["spread_percent"]
    flat = spread is not None and spread <= args.tolerance
    ok = flat and figures["exit_status"] == 0 and "replayed" in figures["summary"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
