"""Time the dataset build of a whonet-sim corpus: every training log cut into seconds.

    PYTHONPATH=. nice python tools/dataset_build_time.py CORPUS_DIR [--workers 2] [--limit N]

This is the part of whonet-train that reads logs (``whonetd.learn.dataset.log_seconds``
over the manifest's train split, in worker processes as the trainer runs it); labels and
the torch loop are not included. Prints one JSON line: logs, hours of log, seconds cut, wall
seconds and the workers' CPU seconds (which a busy machine inflates far less than the wall).
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from whonetd.config import load_config, packaged_config_path
from whonetd.learn.dataset import log_seconds


def _one(path: Path) -> tuple[float, int]:
    """Seconds of log and whole seconds cut from one log."""
    seconds = log_seconds(path, load_config(packaged_config_path()))
    return float(seconds.t_end[-1]) if len(seconds) else 0.0, len(seconds)


def main() -> None:
    """Read the corpus's train logs, timed."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("corpus", type=Path)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--limit", type=int, help="only the first N training logs")
    args = p.parse_args()
    manifest = json.loads((args.corpus / "manifest.json").read_text(encoding="utf-8"))
    logs = [args.corpus / f["log"] for f in manifest["files"] if f["split"] == "train"]
    logs = logs[: args.limit] if args.limit else logs
    started = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        done = list(pool.map(_one, logs))
    wall = time.perf_counter() - started
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(
        json.dumps(
            {
                "logs": len(logs),
                "log_hours": round(sum(s for s, _n in done) / 3600.0, 2),
                "seconds_cut": sum(n for _s, n in done),
                "workers": args.workers,
                "wall_s": round(wall, 1),
                "cpu_s": round(children.ru_utime + children.ru_stime, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
