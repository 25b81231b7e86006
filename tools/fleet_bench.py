"""Dataset build of a corpus on local processes against a Dask LocalCluster (docs/fleet.md).

    python tools/fleet_bench.py CORPUS_DIR [--workers 2] [--split train] [--json OUT.json]

CORPUS_DIR is a ``whonet-sim --corpus`` directory (the shipped model's: ``whonet-sim --corpus
DIR --seed 1``, 20 h of training drives). The same step whonet-train runs first, decoding and
labelling every log of the split with the packaged config, is timed twice: in ``--workers``
local processes (whonet-train --workers), and on a LocalCluster of as many single-threaded
worker processes reached through its scheduler's address (whonet-train --scheduler). It
checks that both give the same dataset, array for array, and prints one JSON report.
Wall-clock seconds on a shared machine: compare the two figures of one run, not runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from whonetd.config import load_config, packaged_config_path
from whonetd.learn import dataset
from whonetd.learn.train import _read_drives


def corpus_logs(root: Path, split: str) -> tuple[list[Path], float]:
    """The split's logs from the corpus manifest, and their hours of driving."""
    manifest = json.loads((root / "manifest.json").read_text(encoding="utf-8"))
    files = [f for f in manifest["files"] if f["split"] == split]
    hours = sum(float(f.get("duration_s", 0.0)) for f in files) / 3600.0
    return [root / f["log"] for f in files], hours


def same_drives(a: list, b: list) -> bool:
    """Whether two dataset builds are identical, field by field."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        for field in dataclasses.fields(x):
            u, v = getattr(x, field.name), getattr(y, field.name)
            same = np.array_equal(u, v, equal_nan=True) if isinstance(u, np.ndarray) else u == v
            if not same:
                return False
    return True


def main() -> int:
    """Time both builds and print the report."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("corpus", type=Path)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--split", default="train")
    p.add_argument("--labels", default="rts", help="whonet-train --labels (default rts)")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    from distributed import LocalCluster

    config = load_config(packaged_config_path())
    logs, hours = corpus_logs(args.corpus, args.split)
    t0 = time.perf_counter()
    local = _read_drives(
        logs, config, False, dataset.log_seconds, workers=args.workers, labels=args.labels
    )
    local_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with LocalCluster(
        n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        started_s = time.perf_counter() - t0
        remote = _read_drives(
            logs,
            config,
            False,
            dataset.log_seconds,
            labels=args.labels,
            scheduler=cluster.scheduler_address,
        )
    dask_s = time.perf_counter() - t0
    report = {
        "corpus": str(args.corpus),
        "split": args.split,
        "logs": len(logs),
        "hours": round(hours, 2),
        "labels": args.labels,
        "workers": args.workers,
        "local_processes_s": round(local_s, 1),
        "local_cluster_s": round(dask_s, 1),
        "local_cluster_startup_s": round(started_s, 1),
        "ratio_cluster_to_local": round(dask_s / local_s, 3),
        "identical": same_drives(local, remote),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n", encoding="utf-8")
    return 0 if report["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
