"""whonet-bench: whonetd's speed, latency, CPU, memory and model cost, measured in one run.

Everything is measured side by side in the same run on the same frames, because the
machines this runs on are shared and noisy: throughput repetitions are interleaved
(pipeline, peer, decoder, ... then again) and medians are taken, so a noisy spell hits
every contender alike. Nothing here asserts a time; the numbers are reported.

Phases, on one simulated drive (``whonet-sim --scenario mixed``) or a given log:

1. throughput over the frames held in memory (file parsing excluded): the whole pipeline
   (decode, window, odometry, WhONet, filter, fixes, TPV dicts) against a peer baseline,
   cantools ``Database.decode_message`` of every frame, the least any DBC consumer does;
2. replay from the file, as ``whonetd --replay LOG --fast`` does it (parsing included);
3. the cost of one WhONet step (onnxruntime, and its numpy twin when ``onnx`` is there);
4. the live path: whonetd's own :class:`~whonetd.run.daemon.Daemon` in a separate "daemon
   side" process, reading python-can's virtual bus on which a load thread puts the frames
   at recorded pace (1x, then 10x), serving its real Unix socket to this process as the
   ``?WATCH`` client. It gives latency, CPU per core and resident memory.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import platform
import resource
import selectors
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import can
import numpy as np
from can.interfaces.virtual import VirtualBus
from tqdm import tqdm

from whonetd import __version__
from whonetd.config import Config, load_config, packaged_config_path
from whonetd.core.model import (
    FEATURES,
    Corrector,
    NumpyCorrector,
    OnnxCorrector,
    PhysicsOnly,
    Sidecar,
    load_model,
)
from whonetd.core.pipeline import Pipeline
from whonetd.core.signals import Decoder, load_databases
from whonetd.core.window import ClosedSecond
from whonetd.errors import ConfigError, WhonetError
from whonetd.shell.replay import LogFrames

EXIT_SETUP: Final = 2
SIM_SCENARIO: Final = "mixed"
#: Cross-process clock of the latency probes (system-wide on Linux, never stepped).
CLOCK: Final = time.CLOCK_MONOTONIC
#: Model step calls timed before the timed ones (caches, lazy allocations).
MODEL_WARMUP_CALLS: Final = 50
#: The daemon side waits this long for its client, and the bench for the daemon side (s).
HANDSHAKE_TIMEOUT_S: Final = 60.0
#: Extra wall time a live run may take beyond its nominal length before it is killed (s).
LIVE_GRACE_S: Final = 60.0
#: RSS samples taken over one live run (plus one at the start and one at the end).
RSS_SAMPLES: Final = 20
#: Quiet time after the last frame for the server to write the last fixes (s).
FLUSH_S: Final = 0.2
#: Fixes of the run's first seconds are the cold start (first GNSS fix builds the tangent
#: plane's pyproj transformer): reported apart from the steady-state latency (s).
WARMUP_S: Final = 1.0
#: Slowest fixes listed with each latency (fix time and ms), to tell one-offs from a tail.
SLOWEST_SHOWN: Final = 5
#: Before the load starts, the daemon runs this long without frames: its idle CPU (s).
IDLE_S: Final = 2.0
#: Stand-in network when no model is shipped: the shipped recipe's architecture.
STANDIN_ARCH: Final = ("rnn", 72, 2)
#: ONNX gate blocks back to torch order (inverse of whonetd.learn.export's torch -> ONNX order).
_ONNX_TO_TORCH: Final = {"rnn": (0,), "gru": (1, 0, 2), "lstm": (0, 2, 3, 1)}


def now() -> float:
    """The probes' clock (s): CLOCK_MONOTONIC, comparable between processes on Linux."""
    return time.clock_gettime(CLOCK)


@dataclass(frozen=True)
class Profile:
    """How much of each phase a run does."""

    name: str
    log_s: float  # length of the simulated drive (s)
    rounds: int  # interleaved throughput rounds
    replay_reps: int  # replay-from-file repetitions
    model_calls: int  # timed WhONet steps
    live_1x_s: float  # wall seconds of the live run at recorded pace
    live_10x_s: float  # wall seconds of the live run at 10x (0 = skipped)


PROFILES: Final = {
    "default": Profile("default", 600.0, 5, 2, 3000, 60.0, 60.0),
    "quick": Profile("quick", 120.0, 3, 1, 1000, 10.0, 6.0),
    "tiny": Profile("tiny", 12.0, 2, 1, 100, 2.5, 1.0),
}


class BenchError(WhonetError):
    """The benchmark cannot run (bad option, broken daemon side)."""


# ---- setup ----------------------------------------------------------------------------------


def resolve_config(config_path: Path | None, model: str | None) -> tuple[Config, dict[str, Any]]:
    """The config (packaged default unless given) with the model to use, and a note on it.

    Without ``--model`` the config's model is used when its file exists, else physics only.
    """
    config = load_config(config_path or packaged_config_path())
    if model == "none":
        return config.with_changes(model=None), {"corrector": "physics", "reason": "--model none"}
    path = Path(model).resolve() if model else config.model
    if path is None:
        return config, {"corrector": "physics", "reason": f"{config.label} names no model"}
    if not path.is_file():
        if model:
            raise ConfigError(f"command line: --model {model}: no such file")
        return config.with_changes(model=None), {
            "corrector": "physics",
            "reason": f"shipped model absent: no file {path}",
        }
    return config.with_changes(model=path), {"corrector": "whonet", "path": str(path)}


def build_corrector(config: Config) -> Corrector:
    """The config's WhONet corrector, or physics only."""
    if config.model is None:
        return PhysicsOnly()
    return load_model(config.model, wheel_radius_m=config.vehicle.wheel_radius_m)


def make_pipeline(
    config: Config, databases: list[tuple[Path, Any]], corrector: Corrector
) -> Pipeline:
    """A fresh pipeline on already-parsed DBCs and an already-loaded model (setup not timed)."""
    from whonetd.run.app import build_pipeline

    return build_pipeline(config, decoder=Decoder(config, databases), corrector=corrector)


def simulate_log(directory: Path, duration_s: float, seed: int) -> Path:
    """Write one ``whonet-sim --scenario mixed`` drive (and its truth CSV) into ``directory``."""
    from whonetd.sim.drive import simulate, write_drive

    path = directory / f"{SIM_SCENARIO}-{int(duration_s)}s-seed{seed}.asc"
    write_drive(simulate(SIM_SCENARIO, duration_s, seed), path)
    return path


def read_frames(path: Path) -> list[can.Message]:
    """Every frame of the log, in memory."""
    frames = list(LogFrames(path))
    if not frames:
        raise BenchError(f"{path}: no readable frame in the log")
    return frames


# ---- throughput -----------------------------------------------------------------------------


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


def peer_database(config: Config) -> Any:
    """One cantools database holding every DBC of the config, as a naive consumer loads it."""
    import cantools

    database = cantools.database.Database()
    for path in config.can.dbc:
        database.add_dbc_file(str(path), encoding="cp1252")
    return database


def throughput(
    frames: Sequence[can.Message],
    config: Config,
    corrector: Corrector,
    rounds: int,
    progress: bool,
) -> dict[str, Any]:
    """Interleaved rounds of pipeline, peer, our decoder (and physics-only pipeline)."""
    databases = load_databases(config.can.dbc)
    peer_db = peer_database(config)
    # name -> (set-up, not timed: a fresh consumer; the timed run over every frame)
    contenders: dict[str, tuple[Callable[[], Any], Callable[[Any], Any]]] = {
        "pipeline": (
            lambda: make_pipeline(config, databases, corrector),
            lambda pipeline: run_pipeline(pipeline, frames),
        ),
        "peer": (lambda: peer_db, lambda database: run_peer(database, frames)),
        "decoder": (
            lambda: Decoder(config, databases),
            lambda decoder: run_decoder(decoder, frames),
        ),
    }
    if not isinstance(corrector, PhysicsOnly):
        contenders["pipeline_physics"] = (
            lambda: make_pipeline(config, databases, PhysicsOnly()),
            lambda pipeline: run_pipeline(pipeline, frames),
        )
    wall: dict[str, list[float]] = {name: [] for name in contenders}
    cpu: dict[str, list[float]] = {name: [] for name in contenders}
    results: dict[str, Any] = {}
    bar = tqdm(
        total=rounds * len(contenders),
        desc="throughput (interleaved)",
        unit="run",
        disable=None if progress else True,
        file=sys.stderr,
    )
    for _ in range(rounds):
        for name, (prepare, work) in contenders.items():
            w, c, results[name] = timed(work, prepare())
            wall[name].append(w)
            cpu[name].append(c)
            bar.update()
    bar.close()
    n = len(frames)
    out: dict[str, Any] = {"frames": n, "rounds": rounds, "order": list(contenders)}
    for name in contenders:
        out[name] = {
            "frames_per_s": n / statistics.median(wall[name]),
            "frames_per_cpu_s": n / statistics.median(cpu[name]),
            "wall_s": wall[name],
            "cpu_s": cpu[name],
        }
    out["pipeline"]["fixes"] = results["pipeline"]
    out["peer"]["unknown_ids"] = results["peer"]
    out["decoder"]["samples"] = results["decoder"]
    pairs = [p / q for p, q in zip(wall["peer"], wall["pipeline"], strict=True)]
    out["ratio_pipeline_to_peer"] = out["pipeline"]["frames_per_s"] / out["peer"]["frames_per_s"]
    out["ratio_pairs_median"] = statistics.median(pairs)
    return out


def replay_file(path: Path, config: Config, reps: int, progress: bool) -> dict[str, Any]:
    """``whonetd --replay LOG --fast`` (app.replay: parsing, setup, pipeline) against parsing."""
    from whonetd.run.app import RunOptions, replay

    options = RunOptions(replay=path, fast=True)
    walls: list[float] = []
    parse_walls: list[float] = []
    frames = 0
    bar = tqdm(
        total=2 * reps,
        desc="replay from file",
        unit="run",
        disable=None if progress else True,
        file=sys.stderr,
    )
    for _ in range(reps):
        w, _c, summary = timed(lambda _: asyncio.run(replay(config, options)))
        walls.append(w)
        frames = summary.frames
        bar.update()
        w, _c, _n = timed(lambda _: sum(1 for _msg in LogFrames(path)))
        parse_walls.append(w)
        bar.update()
    bar.close()
    return {
        "frames": frames,
        "replay_frames_per_s": frames / statistics.median(walls),
        "parse_frames_per_s": frames / statistics.median(parse_walls),
        "replay_wall_s": walls,
        "parse_wall_s": parse_walls,
        "method": "asyncio.run(whonetd.run.app.replay(config, --fast)) per repetition, setup "
        "(DBC, model) included; parse = LogFrames alone",
    }


# ---- model step -----------------------------------------------------------------------------


class _SecondsSeen:
    """Pipeline observer keeping the model inputs of the drive's closed seconds."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.steps: list[np.ndarray] = []

    def on_step(self, step: Any) -> None:
        """Not needed."""

    def on_gnss(self, fix: Any, fused: bool) -> None:
        """Not needed."""

    def on_second(self, second: ClosedSecond) -> None:
        """Keep a copy of a valid second's ``[seq_len, 40]`` input."""
        if second.valid and second.steps is not None and len(self.steps) < self.limit:
            self.steps.append(np.array(second.steps, dtype=np.float32))


def drive_windows(
    frames: Sequence[can.Message], config: Config, seq_len: int, limit: int
) -> list[np.ndarray]:
    """Real ``[seq_len, 40]`` model inputs taken from the drive (raw rad/s)."""
    seen = _SecondsSeen(limit)
    standin = PhysicsOnly()
    standin.seq_len = seq_len
    pipeline = Pipeline(
        Decoder.from_config(config),
        corrector=standin,
        wheel_radius_m=config.vehicle.wheel_radius_m,
        track_width_m=config.vehicle.track_width_m,
        observer=seen,
    )
    for msg in frames:
        pipeline.feed(msg)
        if len(seen.steps) >= limit:
            break
    return seen.steps


def standin_corrector(
    wheel_radius_m: float,
) -> tuple[OnnxCorrector, NumpyCorrector, dict[str, Any]]:
    """A random-weight network of the shipped recipe's shape and its numpy twin (step cost)."""
    from whonetd.core.model import NUMPY_NETS
    from whonetd.learn.export import onnx_model_bytes  # needs the onnx package

    arch, hidden, seq_len = STANDIN_ARCH
    rng = np.random.default_rng(0)
    weights = {
        "rnn.weight_ih_l0": rng.normal(0, 0.1, (hidden, FEATURES)),
        "rnn.weight_hh_l0": rng.normal(0, 0.1, (hidden, hidden)),
        "rnn.bias_ih_l0": np.zeros(hidden),
        "rnn.bias_hh_l0": np.zeros(hidden),
        "head.weight": rng.normal(0, 0.1, (1, hidden)),
        "head.bias": np.zeros(1),
    }
    sidecar = Sidecar(
        seq_len=seq_len,
        radius_m=wheel_radius_m,
        feature_min=np.zeros(FEATURES, np.float32),
        feature_max=np.full(FEATURES, 150.0, np.float32),
        architecture=arch,
        hidden_units=hidden,
    )
    onnx_bytes = onnx_model_bytes(weights, arch, seq_len)
    note = {"source": "stand-in", "architecture": arch, "hidden_units": hidden, "seq_len": seq_len}
    twin = NumpyCorrector(NUMPY_NETS[arch](weights), sidecar)
    return OnnxCorrector(onnx_bytes, sidecar, "stand-in"), twin, note


def numpy_twin(model_path: Path, sidecar: Sidecar) -> NumpyCorrector:
    """The numpy twin of an ONNX model, weights read back from its initializers (needs onnx)."""
    import onnx
    from onnx import numpy_helper

    from whonetd.core.model import NUMPY_NETS

    graph = onnx.load_from_string(model_path.read_bytes()).graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    arch = sidecar.architecture
    weights = {"head.weight": init["head_W"], "head.bias": init["head_B"]}
    if arch == "idnn":
        weights["hidden.weight"] = init["hidden_W"]
        weights["hidden.bias"] = init["hidden_B"]
    else:
        order = _ONNX_TO_TORCH[arch]

        def torch_order(w: np.ndarray) -> np.ndarray:
            blocks = np.split(w, len(order), axis=0)
            return np.concatenate([blocks[i] for i in order], axis=0)

        bias = init["B"][0]
        half = len(bias) // 2
        weights["rnn.weight_ih_l0"] = torch_order(init["W"][0])
        weights["rnn.weight_hh_l0"] = torch_order(init["R"][0])
        weights["rnn.bias_ih_l0"] = torch_order(bias[:half])
        weights["rnn.bias_hh_l0"] = torch_order(bias[half:])
    return NumpyCorrector(NUMPY_NETS[arch](weights), sidecar)


def step_times_us(corrector: Corrector, windows: Sequence[np.ndarray], calls: int) -> np.ndarray:
    """Wall time of each ``correct()`` call (µs), cycling through the drive's windows."""
    for i in range(MODEL_WARMUP_CALLS):
        corrector.correct(windows[i % len(windows)])
    out = np.empty(calls)
    clock = time.perf_counter_ns
    for i in range(calls):
        steps = windows[i % len(windows)]
        t0 = clock()
        corrector.correct(steps)
        out[i] = (clock() - t0) / 1000.0
    return out


def model_step(
    frames: Sequence[can.Message], config: Config, corrector: Corrector, calls: int
) -> dict[str, Any]:
    """Median µs of one WhONet step through onnxruntime, and of its numpy twin."""
    note: dict[str, Any]
    twin: NumpyCorrector | None = None
    twin_reason: str | None = None
    if isinstance(corrector, OnnxCorrector):
        onnx_corrector = corrector
        note = {"source": "model", "path": str(config.model)}
        try:
            twin = numpy_twin(Path(str(config.model)), corrector.sidecar)
        except (ImportError, KeyError, ValueError) as err:
            twin_reason = f"numpy twin unavailable: {err}"
    else:
        try:
            onnx_corrector, twin, note = standin_corrector(config.vehicle.wheel_radius_m)
        except ImportError as err:
            return {"onnx_us": None, "reason": f"no model, and no onnx for a stand-in: {err}"}
        note["reason"] = (
            "no shipped model: the step cost of a random-weight network of the shipped "
            "recipe's shape (tools/train_shipped_model.sh)"
        )
    sidecar = onnx_corrector.sidecar
    windows = drive_windows(frames, config, sidecar.seq_len, 200)
    if not windows:
        windows = [np.full((sidecar.seq_len, FEATURES), 50.0, np.float32)]
    onnx_us = step_times_us(onnx_corrector, windows, calls)
    out: dict[str, Any] = {
        **note,
        "architecture": sidecar.architecture,
        "hidden_units": sidecar.hidden_units,
        "seq_len": sidecar.seq_len,
        "calls": calls,
        "windows_from_drive": len(windows),
        "onnx_us": float(np.median(onnx_us)),
        "onnx_p99_us": float(np.percentile(onnx_us, 99)),
        "numpy_us": None,
    }
    if twin is None:
        out["numpy_reason"] = twin_reason
    else:
        numpy_us = step_times_us(twin, windows, calls)
        out["numpy_us"] = float(np.median(numpy_us))
        out["numpy_p99_us"] = float(np.percentile(numpy_us, 99))
        out["numpy_max_abs_diff_m"] = max(
            abs(onnx_corrector.correct(w) - twin.correct(w)) for w in windows
        )
    return out


# ---- the daemon side (a separate process) ---------------------------------------------------


def stamps(n: int) -> np.ndarray:
    """Zeroed float64 array with its pages touched now (np.zeros maps them in lazily), so
    that filling it during a run does not show as growth of the resident set."""
    out = np.empty(n)
    out.fill(0.0)
    return out


def rss_mb() -> tuple[float, float]:
    """(VmRSS, VmHWM) of this process in MB, from /proc/self/status (resource as fallback)."""
    values: dict[str, float] = {}
    with contextlib.suppress(OSError), open("/proc/self/status", encoding="ascii") as status:
        for line in status:
            key, _sep, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = float(rest.split()[0]) / 1024.0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return values.get("VmRSS", peak), values.get("VmHWM", peak)


def machine_ticks() -> list[int]:
    """The machine's aggregate CPU ticks from /proc/stat (user nice system idle iowait irq
    softirq steal); empty where there is no /proc."""
    try:
        with open("/proc/stat", encoding="ascii") as stat_file:
            fields = stat_file.readline().split()
    except OSError:
        return []
    return [int(v) for v in fields[1:9]]


def machine_load(before: list[int], after: list[int]) -> dict[str, float] | None:
    """How busy the whole machine was between two readings: busy and steal, % of all cores."""
    if len(before) < 8 or len(after) < 8:
        return None
    delta = [b - a for a, b in zip(before, after, strict=True)]
    total = sum(delta)
    if total <= 0:
        return None
    idle = delta[3] + delta[4]
    return {
        "busy_percent": 100.0 * (total - idle - delta[7]) / total,
        "steal_percent": 100.0 * delta[7] / total,
    }


def process_cpu_s() -> float:
    """User + system CPU time of this whole process, all threads (s)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


class _ProbeBus(VirtualBus):
    """python-can's virtual bus, noting when recv() hands each frame to the daemon's reader."""

    def __init__(self, channel: str, capacity: int, can_filters: list[dict[str, Any]]) -> None:
        super().__init__(channel=channel, can_filters=can_filters)  # type: ignore[arg-type]
        self.received_at = stamps(capacity)
        self.received = 0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The bus's recv (software filters applied), stamped on return."""
        msg = super().recv(timeout)
        if msg is not None:
            if self.received < len(self.received_at):
                self.received_at[self.received] = now()
            self.received += 1
        return msg


class _Generator(threading.Thread):
    """The load: the log's frames sent on the virtual bus at ``speed`` times recorded pace.

    Only the frames the daemon maps are sent (on socketcan the kernel filters the rest).
    They are loaded into compact lists before the run (no parsing while measuring, so the
    load holds the GIL as little as possible) and stamped with the wall clock rebased to
    the first frame, as a live bus stamps them. Its CPU time is its own thread's, so that
    the daemon side's CPU can exclude it (building each message, pacing, the bus's delivery).
    """

    def __init__(
        self, log: Path, speed: float, max_log_s: float, keep: set[tuple[int, bool]]
    ) -> None:
        super().__init__(name="whonet-bench-load", daemon=True)
        self.bus: VirtualBus | None = None
        self.speed = speed
        rel: list[float] = []
        self.frames: list[tuple[int, bool, bool, bytes]] = []
        t_log0: float | None = None
        for msg in LogFrames(log):
            t_log0 = float(msg.timestamp) if t_log0 is None else t_log0
            if float(msg.timestamp) - t_log0 > max_log_s:
                break
            if msg.is_error_frame or (msg.arbitration_id, msg.is_extended_id) not in keep:
                continue
            rel.append(float(msg.timestamp) - t_log0)
            self.frames.append((msg.arbitration_id, msg.is_extended_id, msg.is_fd, bytes(msg.data)))
        self.rel_s = rel
        self.sent_at = stamps(len(rel))
        self.sent = 0
        self.cpu_s = 0.0
        self.late_s_max = 0.0
        self.error: str | None = None
        self.on_done: Callable[[], Any] = lambda: None

    def run(self) -> None:
        """Send until the frames end, then call ``on_done``."""
        try:
            self._send_all()
        except Exception as err:  # noqa: BLE001 - reported to the bench, which fails the run
            self.error = repr(err)
        self.cpu_s = time.thread_time()  # this thread's whole CPU time
        self.on_done()

    def _send_all(self) -> None:
        assert self.bus is not None
        start, wall0 = now(), time.time()
        send, speed = self.bus.send, self.speed
        for k, rel in enumerate(self.rel_s):
            delay = start + rel / speed - now()
            if delay > 0:
                time.sleep(delay)
            else:
                self.late_s_max = max(self.late_s_max, -delay)
            frame_id, extended, fd, data = self.frames[k]
            msg = can.Message(
                timestamp=wall0 + rel,
                arbitration_id=frame_id,
                is_extended_id=extended,
                is_fd=fd,
                data=data,
                check=False,
            )
            self.sent_at[k] = now()
            send(msg)
            self.sent = k + 1


class _FixProbe:
    """Numbers the daemon's fixes in publishing order; notes each one's closing frame.

    It wraps the daemon's ``pipeline.feed`` (the frame that returns a fix closed its
    interval), ``advance`` and ``feed_gnss`` (fixes without a closing frame: the daemon's
    tick during a silence) and ``publisher.publish`` (the fix is on the server's queues).
    """

    def __init__(
        self, daemon: Any, bus: Callable[[], _ProbeBus | None], generator: _Generator, capacity: int
    ) -> None:
        self.arrival = stamps(capacity)
        self.bus_sent = stamps(capacity)
        self.published = stamps(capacity)
        self.fed = stamps(capacity)
        self.feed_cpu = stamps(capacity)
        self.frames = 0
        self.fixes = 0
        self.by_tick = 0
        self.publishes = 0
        self.cpu_s = 0.0
        pipeline, publisher = daemon.pipeline, daemon.publisher
        feed, advance, feed_gnss = pipeline.feed, pipeline.advance, pipeline.feed_gnss
        publish = publisher.publish

        def probed_feed(msg: can.Message) -> list[Any]:
            c0, entered = time.thread_time(), now()
            k = self.frames
            self.frames += 1
            fixes = feed(msg)
            feed_cpu = time.thread_time() - c0
            probe_bus = bus()
            if fixes and probe_bus is not None and k < len(generator.sent_at):
                n0, n1 = self.fixes, min(self.fixes + len(fixes), capacity)
                self.arrival[n0:n1] = probe_bus.received_at[k]
                self.bus_sent[n0:n1] = generator.sent_at[k]
                self.fed[n0:n1] = entered
                self.feed_cpu[n0:n1] = feed_cpu
            self.fixes += len(fixes)
            self.cpu_s += time.thread_time() - c0
            return fixes

        def unclosed(step: Callable[[Any], list[Any]]) -> Callable[[Any], list[Any]]:
            def probed(arg: Any) -> list[Any]:
                fixes = step(arg)
                self.fixes += len(fixes)
                self.by_tick += len(fixes)
                return fixes

            return probed

        def probed_publish(fixes: list[Any]) -> None:
            c0 = time.thread_time()
            publish(fixes)
            if fixes:
                n0, n1 = self.publishes, min(self.publishes + len(fixes), capacity)
                self.published[n0:n1] = now()
                self.publishes += len(fixes)
            self.cpu_s += time.thread_time() - c0

        pipeline.feed = probed_feed
        pipeline.advance = unclosed(advance)
        pipeline.feed_gnss = unclosed(feed_gnss)
        publisher.publish = probed_publish


class _WriteProbe:
    """Notes when each TPV line is handed to a client's socket (as the transport write starts).

    It wraps the write of the server's connected clients' stream writers; asyncio's Unix
    transport sends at once when its buffer is empty, so this is when the bytes go to the
    kernel (stamped before the call: a daemon preempted right after its send would otherwise
    stamp the write after the client has read it). When the server's internals change and
    no writer is found, ``ok`` is False and the bench falls back to the client's receive time.
    """

    def __init__(self, server: Any, capacity: int) -> None:
        self.written_at = stamps(capacity)
        self.written = 0
        self.ok = False
        for client in list(getattr(server, "_clients", ())):
            writer = getattr(client, "writer", None)
            if writer is not None and callable(getattr(writer, "write", None)):
                writer.write = self._wrap(writer.write)
                self.ok = True

    def _wrap(self, write: Callable[[bytes], None]) -> Callable[[bytes], None]:
        def probed(data: bytes) -> None:
            stamp = now()
            write(data)
            lines = data.count(b'"class":"TPV"')
            if lines:
                n0 = min(self.written, len(self.written_at))
                n1 = min(self.written + lines, len(self.written_at))
                self.written_at[n0:n1] = stamp
                self.written += lines

        return probed


class _GcPauses:
    """Garbage-collector pauses during a run (gc.callbacks): count and longest per generation."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.max_ms = [0.0, 0.0, 0.0]
        self._start = 0.0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        """gc.callbacks hook."""
        if phase == "start":
            self._start = now()
            return
        generation = info.get("generation", 0)
        self.count[generation] += 1
        self.max_ms[generation] = max(self.max_ms[generation], 1000.0 * (now() - self._start))

    def report(self) -> dict[str, Any]:
        """What the JSON keeps."""
        return {"count": self.count, "max_ms": self.max_ms}


@dataclass(frozen=True)
class _Sample:
    """One reading on the daemon side during a live run."""

    t_s: float  # since the load started
    frames: int  # processed so far
    rss_mb: float
    hwm_mb: float  # peak RSS so far
    process_cpu_s: float  # whole process, all threads
    load_cpu_s: float  # the load thread alone
    corrections: int = 0  # WhONet steps applied so far


def _cpu_percent(a: _Sample, b: _Sample) -> float:
    """Daemon-side CPU (process minus load thread) between two readings, % of one core."""
    wall = b.t_s - a.t_s
    cpu = (b.process_cpu_s - a.process_cpu_s) - (b.load_cpu_s - a.load_cpu_s)
    return 100.0 * cpu / wall if wall > 0 else 0.0


async def _daemon_async(spec: dict[str, Any]) -> dict[str, Any]:
    """Run whonetd's live Daemon on a virtual bus fed by the load thread, measured."""
    from whonetd.run.daemon import Daemon, DaemonOptions
    from whonetd.shell.live import bus_filters

    config, _note = resolve_config(Path(spec["config"]) if spec["config"] else None, spec["model"])
    config = config.with_changes(state=None)  # never touch a state file
    speed, max_log_s = float(spec["speed"]), float(spec["max_log_s"])
    channel = f"whonet-bench-{os.getpid()}"
    opened: list[_ProbeBus] = []
    daemon: Any = None

    def open_bus() -> can.BusABC:
        bus = _ProbeBus(
            channel, len(generator.sent_at), bus_filters(daemon.pipeline.decoder.frame_ids)
        )
        opened.append(bus)
        return bus

    daemon = Daemon(config, DaemonOptions(socket=Path(spec["socket"])), bus=open_bus, env={})
    generator = _Generator(
        Path(spec["log"]), speed, max_log_s, set(daemon.pipeline.decoder.frame_ids)
    )
    fix_slots = math.ceil(max_log_s * config.output.rate_hz) + 100
    fixes = _FixProbe(daemon, lambda: opened[-1] if opened else None, generator, fix_slots)
    stop = asyncio.Event()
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
    tx = VirtualBus(channel=channel, preserve_timestamps=True)
    generator.bus = tx
    print("READY", flush=True)
    deadline = time.monotonic() + HANDSHAKE_TIMEOUT_S
    while daemon.server.watchers < 1:
        if time.monotonic() > deadline or task.done():
            raise BenchError("daemon side: no ?WATCH client came")
        await asyncio.sleep(0.01)
    writes = _WriteProbe(daemon.server, fix_slots)
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    generator.on_done = lambda: loop.call_soon_threadsafe(done.set)
    idle_s = min(IDLE_S, spec["seconds"] / 10)
    idle_cpu0, idle_wall0 = process_cpu_s(), now()
    await asyncio.sleep(idle_s)
    idle_percent = 100.0 * (process_cpu_s() - idle_cpu0) / (now() - idle_wall0)
    gc.collect()
    pauses = _GcPauses()
    gc.callbacks.append(pauses)
    wall0, ticks0 = now(), machine_ticks()
    samples = [_Sample(0.0, 0, *rss_mb(), process_cpu_s(), 0.0)]
    generator.start()
    load_clock = time.pthread_getcpuclockid(generator.ident or threading.get_ident())

    def sample() -> _Sample:
        try:
            load_cpu = time.clock_gettime(load_clock)
        except OSError:  # the load thread has ended: its own last reading
            load_cpu = generator.cpu_s
        return _Sample(
            now() - wall0,
            fixes.frames,
            *rss_mb(),
            process_cpu_s(),
            load_cpu,
            daemon.pipeline.counters.corrections,
        )

    interval = max(0.1, spec["seconds"] / RSS_SAMPLES)
    next_sample = wall0 + interval
    while not done.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(done.wait(), max(0.0, next_sample - now()))
        if now() >= next_sample:
            samples.append(sample())
            next_sample += interval
    tail_deadline = now() + LIVE_GRACE_S
    while fixes.frames < generator.sent and now() < tail_deadline and not task.done():
        await asyncio.sleep(0.005)
    samples.append(sample())
    samples[-1] = replace(samples[-1], load_cpu_s=generator.cpu_s)
    machine_during = machine_load(ticks0, machine_ticks())
    gc.callbacks.remove(pauses)
    await asyncio.sleep(FLUSH_S)
    server_stats = daemon.server.stats()
    bus_counters = asdict(daemon.bus.counters)
    stop.set()
    await task
    tx.shutdown()
    if generator.error:
        raise BenchError(f"daemon side: load generator failed: {generator.error}")
    first, last = samples[0], samples[-1]
    warm = next((x for x in samples[1:-1] if x.t_s >= WARMUP_S / speed), first)
    return {
        "speed": speed,
        "path": "whonetd.run.daemon.Daemon (LiveBus reader thread, ticker, FixServer) on "
        "python-can's "
        "virtual bus",
        "wall_s": last.t_s,
        "frames_sent": generator.sent,
        "frames_processed": fixes.frames,
        "frames_per_s": fixes.frames / last.t_s if last.t_s > 0 else 0.0,
        "cpu_percent_of_core": _cpu_percent(warm, last),
        "cpu_percent_of_core_with_start": _cpu_percent(first, last),
        "cpu_idle_percent_of_core": idle_percent,
        "cpu_idle_s": idle_s,
        "cpu_window_s": [warm.t_s, last.t_s],
        "cpu_process_s": last.process_cpu_s - first.process_cpu_s,
        "cpu_load_thread_s": last.load_cpu_s,
        "cpu_in_feed_percent_of_core": 100.0 * fixes.cpu_s / last.t_s if last.t_s > 0 else 0.0,
        "fixes": fixes.fixes,
        "fixes_by_tick": fixes.by_tick,
        "corrections": daemon.pipeline.counters.corrections,
        "corrector": daemon.pipeline.corrector.name,
        "generator_late_max_ms": 1000.0 * generator.late_s_max,
        "machine_during_run": machine_during,
        "gc_pauses": pauses.report(),
        "rss_samples": [
            {
                "t_s": x.t_s,
                "frames": x.frames,
                "corrections": x.corrections,
                "rss_mb": x.rss_mb,
                "hwm_mb": x.hwm_mb,
            }
            for x in samples
        ],
        "server": server_stats,
        "bus": bus_counters,
        "write_probe": writes.ok,
        "arrival": fixes.arrival[: fixes.fixes].tolist(),
        "bus_sent": fixes.bus_sent[: fixes.fixes].tolist(),
        "published": fixes.published[: fixes.fixes].tolist(),
        "fed": fixes.fed[: fixes.fixes].tolist(),
        "feed_cpu": fixes.feed_cpu[: fixes.fixes].tolist(),
        "written": writes.written_at[: fixes.fixes].tolist(),
    }


def daemon_side(spec_path: Path) -> int:
    """Entry of the daemon-side process: run, write the measurements to ``spec["out"]``."""
    spec = json.loads(spec_path.read_text(encoding="utf-8"))
    try:
        result = asyncio.run(_daemon_async(spec))
    except WhonetError as err:
        print(f"whonet-bench: daemon side: {err}", file=sys.stderr)
        return EXIT_SETUP
    Path(spec["out"]).write_text(json.dumps(result), encoding="utf-8")
    return 0


# ---- the client side of a live run ----------------------------------------------------------


def _wait_ready(proc: subprocess.Popen[str], timeout_s: float) -> None:
    """Wait for the daemon side's READY line (its socket listens)."""
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout_s):
            raise BenchError("daemon side did not start in time")
    line = proc.stdout.readline()
    if line.strip() != "READY":
        proc.wait(5)
        raise BenchError(f"daemon side failed to start (exit {proc.returncode}): {line!r}")


def _watch(path: str) -> socket.socket:
    """Connect to the fix socket, read VERSION, enable ?WATCH and read its answer."""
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


def live_run(
    log: Path,
    config_path: Path | None,
    model: str | None,
    speed: float,
    seconds: float,
    progress: bool,
) -> dict[str, Any]:
    """One live run: spawn the daemon side, watch its socket, join the timestamps."""
    workdir = Path(tempfile.mkdtemp(prefix="whonet-bench-"))
    try:
        spec = {
            "log": str(log),
            "config": str(config_path) if config_path else None,
            "model": model,
            "speed": speed,
            "seconds": seconds,
            "max_log_s": seconds * speed,
            "socket": str(workdir / "fix.sock"),
            "out": str(workdir / "result.json"),
        }
        spec_path = workdir / "spec.json"
        spec_path.write_text(json.dumps(spec), encoding="utf-8")
        proc = subprocess.Popen(
            [sys.executable, "-m", "whonetd.bench.bench", "--daemon-side", str(spec_path)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            _wait_ready(proc, HANDSHAKE_TIMEOUT_S)
            chunks = _receive(_watch(spec["socket"]), seconds, speed, progress)
            proc.wait(LIVE_GRACE_S)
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
        shutil.rmtree(workdir, ignore_errors=True)
    return _join(result, chunks)


def _receive(
    sock: socket.socket, seconds: float, speed: float, progress: bool
) -> list[tuple[float, bytes]]:
    """Read the TPV stream until the daemon side closes it; (receive time, bytes) chunks."""
    chunks: list[tuple[float, bytes]] = []
    bar = tqdm(
        total=round(seconds),
        desc=f"live {speed:g}x",
        unit="s",
        disable=None if progress else True,
        file=sys.stderr,
    )
    shown, t0 = 0, now()
    sock.settimeout(seconds + LIVE_GRACE_S)
    with sock:
        while True:
            try:
                chunk = sock.recv(65536)
            except (TimeoutError, ConnectionError):
                break
            stamp = now()
            if not chunk:
                break
            chunks.append((stamp, chunk))
            elapsed = min(round(seconds), int(stamp - t0))
            if elapsed > shown:
                bar.update(elapsed - shown)
                shown = elapsed
    bar.close()
    return chunks


def _quantiles_ms(values: np.ndarray, mask: np.ndarray, t_fix: np.ndarray) -> dict[str, Any]:
    """p50, p99 and max in ms of the masked per-fix latencies (s), and the slowest fixes."""
    ms = values[mask] * 1000.0
    if len(ms) == 0:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "slowest": []}
    t = t_fix[mask]
    worst = np.argsort(ms)[::-1][:SLOWEST_SHOWN]
    return {
        "n": len(ms),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "slowest": [{"t": round(float(t[i]), 3), "ms": round(float(ms[i]), 3)} for i in worst],
    }


def _join(result: dict[str, Any], chunks: list[tuple[float, bytes]]) -> dict[str, Any]:
    """Latencies per fix from the daemon side's stamps and the client's receive times.

    Fixes are matched by their order: the daemon numbers them as it publishes, the client
    as it reads them (one client, never dropped: checked through the server's counters).
    """
    arrival = np.asarray(result.pop("arrival"))
    bus_sent = np.asarray(result.pop("bus_sent"))
    published = np.asarray(result.pop("published"))
    written = np.asarray(result.pop("written"))
    fed = np.asarray(result.pop("fed"))
    feed_cpu = np.asarray(result.pop("feed_cpu"))
    received = np.zeros_like(arrival)
    t_fix = np.zeros_like(arrival)
    tpvs = 0
    pending = b""
    for stamp, chunk in chunks:
        pending += chunk
        *lines, pending = pending.split(b"\n")
        for line in lines:
            if b'"class":"TPV"' not in line:
                continue
            if tpvs < len(received):
                received[tpvs] = stamp
                t_fix[tpvs] = float(json.loads(line)["t"])
            tpvs += 1
    result["tpv_received"] = tpvs
    have = arrival > 0
    warm = t_fix >= (t_fix[0] if len(t_fix) else 0.0) + WARMUP_S
    measures = {
        "latency_write": (written - arrival, have & (written > 0)),
        "latency_client": (received - arrival, have & (received > 0)),
        "latency_bus_to_write": (written - bus_sent, have & (written > 0) & (bus_sent > 0)),
        "latency_pipeline": (published - arrival, have & (published > 0)),
        "latency_handover": (fed - arrival, have & (fed > 0)),
        "latency_feed_publish": (published - fed, have & (fed > 0) & (published > 0)),
        "feed_cpu": (feed_cpu, have & (fed > 0)),
    }
    for name, (values, mask) in measures.items():
        result[name] = _quantiles_ms(values, mask & warm, t_fix)
        result[name]["all_fixes"] = _quantiles_ms(values, mask, t_fix)
        cold = values[mask & ~warm]
        result[name]["cold_start_max_ms"] = float(cold.max() * 1000.0) if len(cold) else None
    samples = result["rss_samples"]
    # start: past the cold start and, with a model, once it has run (its first step sizes
    # onnxruntime's buffers)
    model_ran = result["corrector"] != "whonet" or result["corrections"] == 0
    start = next(
        (
            x
            for x in samples
            if x["t_s"] >= result["cpu_window_s"][0] and (model_ran or x["corrections"] > 0)
        ),
        samples[-1],
    )
    middle = min(samples, key=lambda x: abs(x["t_s"] - (start["t_s"] + samples[-1]["t_s"]) / 2))
    result["rss_mb"] = {
        "start": start["rss_mb"],
        "middle": middle["rss_mb"],
        "end": samples[-1]["rss_mb"],
        "before_frames": samples[0]["rss_mb"],
        # VmHWM from the kernel's lazily synced counters can trail a VmRSS read by a page
        "peak": max(max(x["hwm_mb"], x["rss_mb"]) for x in samples),
        "frames": [start["frames"], middle["frames"], samples[-1]["frames"]],
    }
    return result


# ---- machine, summary, command line ---------------------------------------------------------


def machine_info() -> dict[str, Any]:
    """CPU, cores, load, Python and library versions, date and the git commit."""
    import cantools
    import onnxruntime

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as info:
        for line in info:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count() or 0
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": affinity,
        "memory_gib": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "load_avg_start": list(os.getloadavg()),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "onnxruntime": onnxruntime.__version__,
        "cantools": cantools.__version__,
        "python_can": can.__version__,
        "whonetd": __version__,
        "date_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **git_commit(),
    }


def git_commit() -> dict[str, Any]:
    """The commit of the source tree whonetd runs from, if it is a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            [
                "git",
                "-C",
                str(root),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                "whonetd",
            ],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None}
    return {"git_commit": head, "git_dirty": bool(dirty)}


LATENCY_METHOD: Final = (
    "whonetd's live Daemon (whonetd.run.daemon: LiveBus reader thread handing frames to the "
    "asyncio loop, Pipeline.feed, Publisher, FixServer, its 10 Hz tick) in a separate "
    "daemon-side process, its bus factory opening python-can's virtual bus; a load thread "
    "there sends the log's mapped frames at recorded pace (1x; 10x for the second run); the "
    "bench process is a ?WATCH client on the daemon's real Unix socket. Arrival = "
    "CLOCK_MONOTONIC when the bus's recv() returns, in the daemon's reader thread, the frame "
    "that closes the fix's interval (the first frame stamped after the fix time: feed() emits "
    "the fix before decoding that frame). Write = CLOCK_MONOTONIC as the server's transport "
    "write of the TPV line starts (asyncio's Unix transport sends at once when its buffer is "
    "empty), noted by a probe wrapping the client's stream writer. latency_p50_ms and "
    "latency_p99_ms = write - arrival. Also reported per run: client receive - arrival (an "
    "upper bound: adds the kernel and the client's wake-up), write - bus send, arrival -> "
    "publish (latency_pipeline), split into the reader thread's hand-over to the loop "
    "(latency_handover: python-can and asyncio) and feed() of the closing frame plus publish "
    "(latency_feed_publish: our work; feed_cpu is the thread CPU time of that feed() call). "
    "Fixes the tick emits during a silence have no closing frame (fixes_by_tick) and no "
    "latency. gc_pauses, generator_late_max_ms (how late the load thread sent) and "
    "machine_during_run (/proc/stat: how busy all cores were, this run included, and the "
    "hypervisor's steal) tell a tail of ours from the machine's. Percentiles cover the steady "
    "state, the fixes from 1 s of log on; the first second's fixes (the first GNSS fix builds "
    "the tangent plane's pyproj transformer) give cold_start_max_ms, and all_fixes has every "
    "fix."
)
CPU_METHOD: Final = (
    "getrusage(RUSAGE_SELF) user+system time of the daemon-side process, minus the load "
    "thread's own CPU (its pthread CPU clock: building and pacing the frames, the virtual "
    "bus's delivery copy), divided by wall time, from the first reading after 1 s of log "
    "(past the cold start) to the last frame processed. It includes the daemon's reader "
    "thread, the pipeline, its tick, the server's socket writes and the probes. "
    "cpu_percent_of_core_with_start counts from the first frame; cpu_in_feed_percent_of_core "
    "is the part spent in Pipeline.feed and FixServer.publish (the rest is python-can's and "
    "asyncio's plumbing); cpu_idle_percent_of_core is the daemon with no frames (its tick, "
    "the reader's recv timeouts), measured just before the load starts."
)
RSS_METHOD: Final = (
    "VmRSS of the daemon-side process (/proc/self/status) during the live run with the most "
    "frames: start = the first reading past the cold start (1 s of log: the pyproj "
    "transformer, first numpy allocations) and, with a model, after its first step (which "
    "sizes onnxruntime's buffers); before_frames is the reading before the first frame; "
    "middle = the reading nearest the middle between start and end; end = after the last "
    "frame; peak = VmHWM. The load's frames and the probes' arrays are allocated and "
    "touched before the run, so they add nothing to growth."
)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """All phases; the result dict of the JSON file."""
    profile = PROFILES["tiny" if args.tiny else "quick" if args.quick else "default"]
    progress = not args.no_progress
    config, model_note = resolve_config(args.config, args.model)
    machine = machine_info()
    started = time.monotonic()
    workdir = Path(tempfile.mkdtemp(prefix="whonet-bench-log-"))
    try:
        if args.log is not None:
            log = args.log.resolve()
            source = {"log": str(log)}
        else:
            log = simulate_log(workdir, profile.log_s, args.seed)
            source = {
                "simulated": f"whonet-sim --scenario {SIM_SCENARIO} --duration "
                f"{profile.log_s:g} --seed {args.seed}"
            }
        frames = read_frames(log)
        log_s = float(frames[-1].timestamp) - float(frames[0].timestamp)
        corrector = build_corrector(config)
        tp = throughput(frames, config, corrector, profile.rounds, progress)
        rp = replay_file(log, config, profile.replay_reps, progress)
        step = model_step(frames, config, corrector, profile.model_calls)
        model_arg = "none" if config.model is None else str(config.model)
        live: dict[str, Any] = {}
        for speed, seconds in ((1.0, profile.live_1x_s), (10.0, profile.live_10x_s)):
            if seconds <= 0:
                continue
            seconds = min(seconds, log_s / speed)
            live[f"{speed:g}x"] = live_run(
                log,
                args.config,
                model_arg,
                speed,
                seconds,
                progress,
            )
        del frames
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    machine["load_avg_end"] = list(os.getloadavg())
    real = live["1x"]
    longest = max(live.values(), key=lambda r: r["frames_processed"])
    latency = real["latency_write"] if real["write_probe"] else real["latency_client"]
    return {
        "pipeline_frames_per_s": tp["pipeline"]["frames_per_s"],
        "peer_frames_per_s": tp["peer"]["frames_per_s"],
        "ratio_pipeline_to_peer": tp["ratio_pipeline_to_peer"],
        "replay_file_frames_per_s": rp["replay_frames_per_s"],
        "latency_p50_ms": latency["p50_ms"],
        "latency_p99_ms": latency["p99_ms"],
        "latency_measured_to": "server write" if real["write_probe"] else "client receive",
        "latency_cold_start_ms": latency["cold_start_max_ms"],
        "cpu_percent_of_core": real["cpu_percent_of_core"],
        "cpu_percent_of_core_10x": live["10x"]["cpu_percent_of_core"] if "10x" in live else None,
        "cpu_idle_percent_of_core": real["cpu_idle_percent_of_core"],
        "rss_mb": longest["rss_mb"],
        "rss_run": f"live {longest['speed']:g}x, {longest['frames_processed']} frames, "
        f"{longest['wall_s']:.0f} s",
        "model_step_us": step["onnx_us"],
        "model_step_numpy_us": step.get("numpy_us"),
        "corrector": model_note["corrector"],
        "model": {**model_note, "step": step},
        "profile": asdict(profile),
        "source": {**source, "frames": tp["frames"], "log_s": log_s},
        "throughput": tp,
        "replay": rp,
        "live": live,
        "latency_method": LATENCY_METHOD,
        "cpu_method": CPU_METHOD,
        "rss_method": RSS_METHOD,
        "throughput_method": (
            "frames pre-read into memory; each round runs every contender once over all "
            "frames (order as listed), after gc.collect(), timed with perf_counter (wall) and "
            "thread_time (CPU); medians over the rounds. pipeline = a fresh Pipeline.feed of "
            "every frame plus Fix.tpv() of every fix (setup not timed); peer = cantools "
            "Database.decode_message(arbitration_id, data) of every frame with the config's "
            "DBCs; decoder = whonetd's Decoder.decode alone."
        ),
        "machine": machine,
        "bench_wall_s": time.monotonic() - started,
    }


def _fmt(value: float | None, spec: str = ",.0f") -> str:
    return "-" if value is None else format(value, spec)


def _ms(lat: dict[str, Any]) -> str:
    """``p50 / p99 ms`` of one latency entry."""
    return f"{_fmt(lat['p50_ms'], '.2f')} / {_fmt(lat['p99_ms'], '.2f')} ms"


def summary_table(r: dict[str, Any]) -> str:
    """The human summary printed at the end."""
    tp, live, step = r["throughput"], r["live"], r["model"]["step"]
    ratio = r["ratio_pipeline_to_peer"]
    rows = [
        ("pipeline, frames in memory", f"{_fmt(r['pipeline_frames_per_s'])} frames/s"),
        ("peer: cantools decode_message", f"{_fmt(r['peer_frames_per_s'])} frames/s"),
        ("ratio pipeline / peer", f"{ratio:.4f} (the peer is {1 / ratio:.1f}x faster)"),
        ("whonetd decoder alone", f"{_fmt(tp['decoder']['frames_per_s'])} frames/s"),
    ]
    if "pipeline_physics" in tp:
        physics = tp["pipeline_physics"]["frames_per_s"]
        rows.append(("pipeline, physics only", f"{_fmt(physics)} frames/s"))
    rows.append(("replay from file (--fast)", f"{_fmt(r['replay_file_frames_per_s'])} frames/s"))
    for name, run_ in live.items():
        busy = run_.get("machine_during_run") or {}
        rows += [
            (f"live {name}: frames/s, fixes", f"{_fmt(run_['frames_per_s'])}, {run_['fixes']}"),
            ("  latency p50 / p99 to write", _ms(run_["latency_write"])),
            ("  latency p50 / p99 to client", _ms(run_["latency_client"])),
            ("  feed+publish p50 / p99", _ms(run_["latency_feed_publish"])),
            (
                "  cold start (first second)",
                f"{_fmt(run_['latency_write']['cold_start_max_ms'], '.1f')} ms",
            ),
            (
                "  CPU, % of one core",
                f"{run_['cpu_percent_of_core']:.1f} (feed+publish "
                f"{run_['cpu_in_feed_percent_of_core']:.1f}, idle daemon "
                f"{run_['cpu_idle_percent_of_core']:.1f})",
            ),
            (
                "  machine during the run",
                f"{_fmt(busy.get('busy_percent'), '.0f')} % busy, "
                f"{_fmt(busy.get('steal_percent'), '.1f')} % steal",
            ),
        ]
    rss = r["rss_mb"]
    rows += [
        (
            "RSS start / middle / end",
            f"{rss['start']:.1f} / {rss['middle']:.1f} / {rss['end']:.1f} MiB ({r['rss_run']})",
        ),
        (
            "model step (onnxruntime)",
            f"{_fmt(step.get('onnx_us'), '.1f')} µs ({step.get('source', '-')})",
        ),
        ("model step (numpy twin)", f"{_fmt(step.get('numpy_us'), '.1f')} µs"),
    ]
    width = max(len(k) for k, _v in rows)
    m = r["machine"]
    head = (
        f"whonet-bench {r['profile']['name']}: {r['source']['frames']} frames, "
        f"{r['source']['log_s']:.0f} s of log, corrector {r['corrector']}"
        + ("" if r["corrector"] == "whonet" else f" ({r['model'].get('reason')})")
    )
    foot = (
        f"{m['cpu']}, {m['cores_usable']} cores, load {m['load_avg_start'][0]:.1f} -> "
        f"{m['load_avg_end'][0]:.1f}; python {m['python']}, numpy {m['numpy']}, "
        f"onnxruntime {m['onnxruntime']}; git {str(m.get('git_commit'))[:10]}; "
        f"{r['bench_wall_s']:.0f} s"
    )
    return "\n".join([head, *(f"  {k:<{width}}  {v}" for k, v in rows), foot])


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(
        prog="whonet-bench",
        description="Measure whonetd's throughput (against a bare cantools decode), latency, "
        "CPU, memory and model step, side by side in one run.",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON")
    p.add_argument("--quick", action="store_true", help="a short run (under a minute)")
    p.add_argument("--config", type=Path, help="whonetd config (default: the packaged one)")
    p.add_argument("--model", help="ONNX model, or 'none' (default: the config's, if present)")
    p.add_argument("--log", type=Path, help="a CAN log to use instead of a simulated drive")
    p.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    p.add_argument(
        "--no-progress", action="store_true", help="no progress bars (off anyway without a tty)"
    )
    p.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--daemon-side", type=Path, help=argparse.SUPPRESS)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``whonet-bench`` console script."""
    args = build_parser().parse_args(argv)
    if args.daemon_side is not None:
        return daemon_side(args.daemon_side)
    try:
        result = run(args)
    except WhonetError as err:
        print(f"whonet-bench: {err}", file=sys.stderr)
        return EXIT_SETUP
    except KeyboardInterrupt:
        return 130
    print(summary_table(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
