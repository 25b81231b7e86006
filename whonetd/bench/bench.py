"""whonet-bench: whonetd against the loops a user writes by hand, measured side by side.

Everything is measured in the same run on the same log, because the machines this runs on
are shared and noisy; nothing here asserts a time, the numbers are reported. The log is a
simulated drive on a realistic bus (``whonet-sim --bus-traffic 2000``: the mapped frames
are a small share of it) unless ``--log`` gives one. Phases:

1. replay throughput of whole processes, whonetd against the bare python-can + cantools
   loop (:mod:`whonetd.bench.throughput`), and the same contenders over frames in memory;
2. the cost of one WhONet step (:mod:`whonetd.bench.modelstep`) and of the filter per GNSS
   fix, the bank against one filter (:mod:`whonetd.bench.filtercost`);
3. live at recorded pace on an slcan line: CPU, latency and RSS of the daemon as its own
   process, beside the bare receive loop on the same feed (:mod:`whonetd.bench.live`);
4. with the default profile, RSS over a one-hour replay.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

from whonetd.bench import filtercost, live, methods, modelstep, throughput
from whonetd.bench.context import (
    BUS_FRAMES_PER_S,
    BenchError,
    peer_database,
    read_frames,
    resolve_config,
    simulate_log,
)
from whonetd.bench.procfs import machine_info
from whonetd.errors import WhonetError
from whonetd.shell.replay import LogFrames

EXIT_SETUP: Final = 2


@dataclass(frozen=True)
class Profile:
    """How much of each phase a run does."""

    name: str
    log_s: float  # length of the simulated drive (s)
    rounds: int  # interleaved in-memory rounds
    replay_reps: int  # whole-process replay repetitions (each: whonetd and bare)
    model_calls: int  # timed WhONet steps
    live_s: float  # wall seconds of the live runs at recorded pace
    soak_s: float  # length of the drive whose replay RSS is followed (0 = skipped)
    memory_s: float  # seconds of log held in memory for the in-memory contenders


PROFILES: Final = {
    "default": Profile("default", 600.0, 3, 3, 3000, 60.0, 3600.0, 120.0),
    "quick": Profile("quick", 60.0, 2, 1, 500, 8.0, 0.0, 30.0),
    "tiny": Profile("tiny", 8.0, 1, 1, 50, 2.5, 0.0, 8.0),
}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """All phases; the result dict of the JSON file."""
    from whonetd.run.app import build_corrector
    from whonetd.shell.loaders import load_decoder

    profile = PROFILES["tiny" if args.tiny else "quick" if args.quick else "default"]
    config, model_note = resolve_config(args.config, args.model)
    model_arg = "none" if config.model is None else str(config.model)
    machine = machine_info()
    started = time.monotonic()
    workdir = Path(tempfile.mkdtemp(prefix="whonet-bench-log-"))
    try:
        if args.log is not None:
            log = args.log.resolve()
            source: dict[str, Any] = {"log": str(log)}
        else:
            log, command = simulate_log(workdir, profile.log_s, args.seed, BUS_FRAMES_PER_S)
            source = {"simulated": command}
        keep = set(load_decoder(config).frame_ids)
        count = mapped = 0
        first = last = 0.0
        for msg in LogFrames(log):
            first = float(msg.timestamp) if count == 0 else first
            last = float(msg.timestamp)
            count += 1
            mapped += (msg.arbitration_id, msg.is_extended_id) in keep
        if count == 0:
            raise BenchError(f"{log}: no readable frame in the log")
        log_s = last - first
        source.update(frames=count, log_s=log_s, mapped_share=mapped / count)
        progress(args, f"{count} frames, {log_s:.0f} s; replay, whole processes")
        replay = throughput.processes(
            log, count, config, args.config, model_arg, profile.replay_reps, args.python
        )
        frames = read_frames(log, profile.memory_s)
        progress(args, f"in memory: the first {len(frames)} frames")
        corrector = build_corrector(config)
        memory = throughput.in_memory(
            frames, config, corrector, peer_database(config), profile.rounds
        )
        progress(args, "model step")
        step = modelstep.model_step(frames, config, corrector, profile.model_calls)
        progress(args, "filter cost per GNSS fix")
        cost = filtercost.filter_cost(frames, config, profile.rounds)
        del frames
        seconds = min(profile.live_s, log_s)
        feed = live.Feed(log, seconds, keep)
        progress(args, f"live: the daemon on slcan, {seconds:.0f} s")
        daemon = live.daemon_run(feed, args.config, model_arg, 1.0, seconds, args.python)
        progress(args, f"live: the bare receive loop, {seconds:.0f} s")
        bare = live.bare_run(feed, keep, 1.0, args.python)
        soak = None
        if profile.soak_s > 0:
            progress(args, f"RSS over a replay of {profile.soak_s:.0f} s of drive")
            soak_log, soak_command = simulate_log(workdir, profile.soak_s, args.seed, None)
            soak = soak_rss(soak_log, args.config, model_arg, args.python)
            soak["simulated"] = soak_command
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    machine["load_avg_end"] = list(os.getloadavg())
    latency = daemon["latency_write"]
    return {
        "pipeline_frames_per_s": replay["whonetd_frames_per_s"],
        "peer_frames_per_s": replay["bare_frames_per_s"],
        "ratio_pipeline_to_peer": replay["ratio_whonetd_to_bare"],
        "latency_p50_ms": latency["p50_ms"],
        "latency_p99_ms": latency["p99_ms"],
        "peer_latency_p50_ms": bare["receive_latency"]["p50_ms"],
        "peer_latency_p99_ms": bare["receive_latency"]["p99_ms"],
        "cpu_percent_of_core": daemon["cpu_percent_of_core"],
        "peer_cpu_percent_of_core": bare["cpu_percent_of_core"],
        "ratio_cpu_to_peer": _ratio(daemon["cpu_percent_of_core"], bare["cpu_percent_of_core"]),
        "cpu_percent_of_core_at_log_rate": daemon["cpu_percent_of_core_at_log_rate"],
        "peer_cpu_percent_of_core_at_log_rate": bare["cpu_percent_of_core_at_log_rate"],
        "ratio_cpu_per_frame_to_peer": _ratio(
            daemon["cpu_us_per_bus_frame"], bare["cpu_us_per_bus_frame"]
        ),
        "rss_mb": daemon["rss_mb"],
        "model_step_us": step["onnx_us"],
        "model_step_numpy_us": step.get("numpy_us"),
        "filter_bank_us_per_fix": cost["bank_us_per_fix"],
        "filter_single_us_per_fix": cost["single_us_per_fix"],
        "filter_cost": cost,
        "corrector": model_note["corrector"],
        "model": {**model_note, "step": step},
        "profile": asdict(profile),
        "source": source,
        "replay": replay,
        "in_memory": memory,
        "live": {"daemon": daemon, "bare": bare},
        "soak": soak,
        "methods": {
            "replay": methods.REPLAY,
            "live": methods.LIVE,
            "in_memory": methods.IN_MEMORY,
            "soak": methods.SOAK,
            "filter_cost": methods.FILTER_COST,
        },
        "machine": machine,
        "bench_wall_s": time.monotonic() - started,
    }


def soak_rss(log: Path, config_path: Path | None, model: str, python: str) -> dict[str, Any]:
    """RSS of one whole-process replay of ``log``, start, middle and end."""
    argv = throughput.replay_command(log, config_path, model, python)
    _wall, out, samples = throughput.watched(argv)
    return {**throughput.rss_profile(samples), "summary": out.strip().splitlines()[-1]}


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else a / b


def progress(args: argparse.Namespace, what: str) -> None:
    """One line on stderr per phase, unless --no-progress."""
    if not args.no_progress:
        print(f"whonet-bench: {what}", file=sys.stderr, flush=True)


def _fmt(value: float | None, spec: str = ",.0f") -> str:
    return "-" if value is None else format(value, spec)


def _ms(lat: dict[str, Any]) -> str:
    return f"{_fmt(lat['p50_ms'], '.2f')} / {_fmt(lat['p99_ms'], '.2f')} ms"


def summary_table(r: dict[str, Any]) -> str:
    """The human summary printed at the end."""
    d, b = r["live"]["daemon"], r["live"]["bare"]
    mem, step, rss = r["in_memory"], r["model"]["step"], r["rss_mb"]
    busy = d.get("machine_during_run") or {}
    rows = [
        ("replay, whole process: whonetd", f"{_fmt(r['pipeline_frames_per_s'])} frames/s"),
        ("replay, whole process: bare loop", f"{_fmt(r['peer_frames_per_s'])} frames/s"),
        ("  ratio whonetd / bare", f"{r['ratio_pipeline_to_peer']:.2f}"),
        (
            "in memory: pipeline / peer",
            f"{_fmt(mem['pipeline']['frames_per_s'])} / "
            f"{_fmt(mem['peer']['frames_per_s'])} frames/s",
        ),
        ("live CPU, % of one core: whonetd", _fmt(r["cpu_percent_of_core"], ".1f")),
        ("live CPU, % of one core: bare loop", _fmt(r["peer_cpu_percent_of_core"], ".1f")),
        ("  ratio whonetd / bare", _fmt(r["ratio_cpu_to_peer"], ".2f")),
        (
            "live CPU per frame x log rate: whonetd / bare",
            f"{_fmt(r['cpu_percent_of_core_at_log_rate'], '.1f')} / "
            f"{_fmt(r['peer_cpu_percent_of_core_at_log_rate'], '.1f')} % "
            f"(ratio {_fmt(r['ratio_cpu_per_frame_to_peer'], '.2f')})",
        ),
        ("latency p50 / p99 (to socket write)", _ms(d["latency_write"])),
        ("  bare loop's receive p50 / p99", _ms(b["receive_latency"])),
        ("  cold start (first second)", f"{d['cold_start_max_ms']:.1f} ms"),
        (
            "RSS start / middle / end",
            f"{_fmt(rss['start'], '.1f')} / "
            f"{_fmt(rss['middle'], '.1f')} / {_fmt(rss['end'], '.1f')} MB",
        ),
        ("model step (onnxruntime)", f"{_fmt(step.get('onnx_us'), '.1f')} µs"),
        (
            "filter per GNSS fix: bank / one filter",
            f"{_fmt(r['filter_bank_us_per_fix'], '.0f')} / "
            f"{_fmt(r['filter_single_us_per_fix'], '.0f')} µs",
        ),
        ("machine during the live run", f"{_fmt(busy.get('busy_percent'), '.0f')} % busy"),
    ]
    if r.get("soak"):
        s = r["soak"]
        rows.append(
            (
                "RSS over a 1 h replay",
                f"{_fmt(s['start'], '.1f')} / "
                f"{_fmt(s['middle'], '.1f')} / {_fmt(s['end'], '.1f')} MB",
            )
        )
    width = max(len(k) for k, _v in rows)
    src, m = r["source"], r["machine"]
    share = 100 * src["mapped_share"]
    head = (
        f"whonet-bench {r['profile']['name']}: {src['frames']} frames ({share:.0f} % mapped), "
        f"{src['log_s']:.0f} s of log, corrector {r['corrector']}"
    )
    foot = (
        f"{m['cpu']}, {m['cores_usable']} cores, load {m['load_avg_start'][0]:.1f} -> "
        f"{m['load_avg_end'][0]:.1f}; python {m['python']}; git {str(m.get('git_commit'))[:10]};"
        f" {r['bench_wall_s']:.0f} s"
    )
    return "\n".join([head, *(f"  {k:<{width}}  {v}" for k, v in rows), foot])


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(
        prog="whonet-bench",
        description="Measure whonetd against the bare python-can + cantools loops: replay "
        "throughput, live CPU, latency, memory and the model step, side by side in one run.",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON")
    p.add_argument("--quick", action="store_true", help="a short run (under a minute)")
    p.add_argument("--config", type=Path, help="whonetd config (default: the packaged one)")
    p.add_argument("--model", help="ONNX model, or 'none' (default: the config's, if present)")
    p.add_argument("--log", type=Path, help="a CAN log to use instead of a simulated drive")
    p.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    p.add_argument(
        "--python",
        default=sys.executable,
        metavar="PATH",
        help="interpreter of the measured processes, whonetd's and the bare loops' alike "
        "(e.g. a lean install's venv; default: this one)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``whonet-bench`` console script."""
    args = build_parser().parse_args(argv)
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


__all__ = ["BenchError", "main"]
