"""Throughput: whole processes replaying the log, and the contenders over frames in memory.

Whole processes (the target's measure): ``whonetd --replay LOG --fast`` against the bare
python-can + cantools loop (:mod:`whonetd.bench.bare`) on the same file, repetitions
interleaved so that a noisy spell on a shared machine hits both; each process's RSS is
sampled from /proc while it runs. In memory (parsing excluded): the whole pipeline against
cantools ``decode_message`` of every frame and whonetd's decoder alone.
"""

from __future__ import annotations

import gc
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final

import can

from whonetd.bench.procfs import rss_mb
from whonetd.config import Config
from whonetd.core.model import Corrector, PhysicsOnly
from whonetd.core.pipeline import Pipeline
from whonetd.core.signals import Decoder
from whonetd.shell.loaders import load_databases

#: How often a replaying process's RSS is read (s).
RSS_EVERY_S: Final = 0.25


def run_pipeline(pipeline: Pipeline, frames: Sequence[can.Message]) -> int:
    """Feed every frame, turn every fix into its TPV dict; return the number of fixes."""
    fixes = 0
    feed = pipeline.feed
    for msg in frames:
        for fix in feed(msg):
            fix.tpv()
            fixes += 1
    for fix in pipeline.finish():
        fix.tpv()
        fixes += 1
    return fixes


def run_peer(database: Any, frames: Sequence[can.Message]) -> int:
    """The naive consumer: cantools ``decode_message`` of every frame; return unknown IDs."""
    unknown = 0
    decode = database.decode_message
    for msg in frames:
        try:
            decode(msg.arbitration_id, msg.data)
        except KeyError:
            unknown += 1
    return unknown


def run_decoder(decoder: Decoder, frames: Sequence[can.Message]) -> int:
    """Our decoder alone (DBC mapping, range checks, samples); return the samples made."""
    samples = 0
    decode = decoder.decode
    for msg in frames:
        samples += len(decode(msg))
    return samples


def timed(work: Callable[[Any], Any], arg: Any = None) -> tuple[float, float, Any]:
    """(wall s, this thread's CPU s, result) of ``work(arg)``, after a full garbage collection."""
    gc.collect()
    c0, w0 = time.thread_time(), time.perf_counter()
    result = work(arg)
    w1, c1 = time.perf_counter(), time.thread_time()
    return w1 - w0, c1 - c0, result


def in_memory(
    frames: Sequence[can.Message],
    config: Config,
    corrector: Corrector,
    peer_db: Any,
    rounds: int,
) -> dict[str, Any]:
    """Interleaved rounds of pipeline, peer, our decoder (and physics-only pipeline)."""
    from whonetd.run.app import build_pipeline

    databases = load_databases(config.can.dbc)

    def pipeline_with(c: Corrector) -> Pipeline:
        return build_pipeline(config, decoder=Decoder(config, databases), corrector=c)

    contenders: dict[str, tuple[Callable[[], Any], Callable[[Any], Any]]] = {
        "pipeline": (lambda: pipeline_with(corrector), lambda p: run_pipeline(p, frames)),
        "peer": (lambda: peer_db, lambda database: run_peer(database, frames)),
        "decoder": (lambda: Decoder(config, databases), lambda d: run_decoder(d, frames)),
    }
    if not isinstance(corrector, PhysicsOnly):
        contenders["pipeline_physics"] = (
            lambda: pipeline_with(PhysicsOnly()),
            lambda p: run_pipeline(p, frames),
        )
    wall: dict[str, list[float]] = {name: [] for name in contenders}
    cpu: dict[str, list[float]] = {name: [] for name in contenders}
    results: dict[str, Any] = {}
    for _ in range(rounds):
        for name, (prepare, work) in contenders.items():
            w, c, results[name] = timed(work, prepare())
            wall[name].append(w)
            cpu[name].append(c)
    n = len(frames)
    out: dict[str, Any] = {"frames": n, "rounds": rounds, "order": list(contenders)}
    for name in contenders:
        out[name] = {
            "frames_per_s": n / statistics.median(wall[name]),
            "frames_per_cpu_s": n / statistics.median(cpu[name]),
            "wall_s": wall[name],
        }
    out["pipeline"]["fixes"] = results["pipeline"]
    out["peer"]["unknown_ids"] = results["peer"]
    out["decoder"]["samples"] = results["decoder"]
    out["ratio_pipeline_to_peer"] = out["pipeline"]["frames_per_s"] / out["peer"]["frames_per_s"]
    return out


def watched(argv: list[str]) -> tuple[float, str, list[tuple[float, float]]]:
    """Run a process to its end; its wall time, stdout+stderr and RSS samples (t, MB)."""
    started = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    samples: list[tuple[float, float]] = []
    while proc.poll() is None:
        rss, _hwm = rss_mb(proc.pid)
        if rss > 0:
            samples.append((time.perf_counter() - started, rss))
        time.sleep(RSS_EVERY_S)
    out = proc.stdout.read() if proc.stdout is not None else ""
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        from whonetd.bench.context import BenchError

        raise BenchError(f"{argv[2]} exited with {proc.returncode}: {out.strip()[-300:]}")
    return wall, out, samples


def replay_command(
    log: Path, config_path: Path | None, model: str, python: str = sys.executable
) -> list[str]:
    """The whonetd replay a user runs (fixes to /dev/null, so no disk in the timing)."""
    argv = [python, "-m", "whonetd.run.cli", "--replay", str(log), "--fast"]
    argv += ["--model", model, "--output-jsonl", "/dev/null"]
    if config_path is not None:
        argv += ["--config", str(config_path)]
    return argv


def bare_command(log: Path, dbcs: Sequence[Path], python: str = sys.executable) -> list[str]:
    """The bare python-can + cantools loop over the same log."""
    return [python, "-m", "whonetd.bench.bare", "replay", str(log), *map(str, dbcs)]


def processes(
    log: Path,
    frames: int,
    config: Config,
    config_path: Path | None,
    model: str,
    reps: int,
    python: str = sys.executable,
) -> dict[str, Any]:
    """Interleaved whole-process replays: whonetd against the bare loop, frames per wall s."""
    walls: dict[str, list[float]] = {"whonetd": [], "bare": []}
    rss: list[tuple[float, float]] = []
    summary = ""
    for _ in range(reps):
        wall, out, samples = watched(replay_command(log, config_path, model, python))
        walls["whonetd"].append(wall)
        summary, rss = out.strip().splitlines()[-1], samples
        wall, _out, _samples = watched(bare_command(log, config.can.dbc, python))
        walls["bare"].append(wall)
    whonetd = frames / statistics.median(walls["whonetd"])
    bare = frames / statistics.median(walls["bare"])
    return {
        "frames": frames,
        "whonetd_frames_per_s": whonetd,
        "bare_frames_per_s": bare,
        "ratio_whonetd_to_bare": whonetd / bare,
        "wall_s": walls,
        "whonetd_summary": summary,
        "whonetd_rss_mb": rss_profile(rss),
        "commands": {
            "python": python,
            "whonetd": " ".join(replay_command(log, config_path, model)[1:]),
            "bare": " ".join(bare_command(log, config.can.dbc)[1:]),
        },
    }


def rss_profile(samples: Sequence[tuple[float, float]]) -> dict[str, Any]:
    """Start (first reading past the first tenth), middle and end of a process's RSS (MB)."""
    if not samples:
        return {"start": None, "middle": None, "end": None, "peak": None, "samples": 0}
    end_t = samples[-1][0]
    start = next((s for s in samples if s[0] >= 0.1 * end_t), samples[0])
    middle = min(samples, key=lambda s: abs(s[0] - (start[0] + end_t) / 2))
    return {
        "start": start[1],
        "middle": middle[1],
        "end": samples[-1][1],
        "peak": max(s[1] for s in samples),
        "samples": len(samples),
        "wall_s": end_t,
    }
