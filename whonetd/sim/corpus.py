"""A training set and a held-out test set of simulated drives, with one manifest.

The plan (which scenario, how long, which seed) is a pure function of the corpus seed;
each file is then simulated and written on its own, so files can be made in parallel and a
seed always gives the same corpus. The test set holds every scenario: the six challenging
ones as several short drives (1-3 min, as the paper's Table A5 subsets are) and the long
town, country and mixed drives (>= 15 min, so that 180 s sequences exist, Table A6).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.sim.drive import simulate, write_drive
from whonetd.sim.routes import CHALLENGING, LONG

DEFAULT_TRAIN_HOURS: Final = 20.0
DEFAULT_TEST_HOURS: Final = 5.0
SHORT_PER_SCENARIO: Final = 5  # challenging test drives per scenario
_SPLIT_CODE: Final = {"train": 1, "test": 2}
TRAIN_SHARE: Final = {"long": 0.7, "motorway": 0.1, "challenging": 0.2}
"""Share of the training time by kind of drive."""


@dataclass(frozen=True)
class Job:
    """One file of the corpus: where it goes and how to simulate it."""

    split: str
    index: int
    scenario: str
    duration_s: float
    seed: int
    vehicle: str = "hatchback"
    receiver: str = "legacy"  # a name of sensors.RECEIVERS, or legacy

    @property
    def stem(self) -> str:
        """File name without extension, e.g. ``0007_town``."""
        return f"{self.index:04d}_{self.scenario}"


def _file_seed(seed: int, split: str, index: int) -> int:
    """A file's seed, derived from the corpus seed, split and index."""
    ss = np.random.SeedSequence([int(seed), _SPLIT_CODE[split], index])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def plan_corpus(
    seed: int,
    train_hours: float,
    test_hours: float,
    short_per_scenario: int = SHORT_PER_SCENARIO,
    short_s: tuple[float, float] = (60.0, 180.0),
    long_s: tuple[float, float] = (900.0, 1800.0),
) -> list[Job]:
    """The corpus plan: train drives filling ``train_hours``, test drives ``test_hours``.

    Train: 70 % of the time in long drives (town, country, mixed: 10-40 min), 10 % motorway
    (5-20 min), 20 % challenging scenarios (``short_s``, 1-3 min). Test:
    ``short_per_scenario`` short drives of each challenging scenario, then long drives in
    turn (``long_s``, 15-30 min), at least one of each, until ``test_hours`` is filled.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))
    jobs: list[Job] = []
    total, budget = 0.0, train_hours * 3600.0
    spent = dict.fromkeys(TRAIN_SHARE, 0.0)
    while total < budget:
        # the kind furthest below its share of the time so far goes next
        kind = min(TRAIN_SHARE, key=lambda k: (spent[k] / TRAIN_SHARE[k], k))
        if kind == "long":
            sc, dur = str(rng.choice(LONG)), rng.uniform(600.0, 2400.0)
        elif kind == "motorway":
            sc, dur = "motorway", rng.uniform(300.0, 1200.0)
        else:
            sc, dur = str(rng.choice(CHALLENGING)), rng.uniform(*short_s)
        dur = float(round(min(dur, max(budget - total, short_s[0]))))
        jobs.append(Job("train", len(jobs), sc, dur, _file_seed(seed, "train", len(jobs))))
        total += dur
        spent[kind] += dur
    test: list[tuple[str, float]] = []
    for sc in CHALLENGING:
        test += [(sc, float(round(rng.uniform(*short_s)))) for _ in range(short_per_scenario)]
    total, budget = sum(d for _, d in test), test_hours * 3600.0
    k = 0
    while k < len(LONG) or total < budget:
        dur = float(round(rng.uniform(*long_s)))
        test.append((LONG[k % len(LONG)], dur))
        total += dur
        k += 1
    jobs += [Job("test", i, sc, d, _file_seed(seed, "test", i)) for i, (sc, d) in enumerate(test)]
    return jobs


def run_job(job: Job, root: Path) -> dict[str, Any]:
    """Simulate and write one file; returns its manifest entry (paths relative to ``root``)."""
    drive = simulate(
        job.scenario, job.duration_s, job.seed, vehicle=job.vehicle, gnss_receiver=job.receiver
    )
    rel = Path(job.split) / f"{job.stem}.asc"
    log, csv = write_drive(drive, root / rel)
    entry: dict[str, Any] = {
        "log": rel.as_posix(),
        "truth": rel.with_suffix(".csv").as_posix(),
        "split": job.split,
        "scenario": job.scenario,
    }
    entry.update({k: v for k, v in drive.info.items() if k not in entry})
    entry["frames"] = len(drive.frames)
    entry["bytes"] = log.stat().st_size + csv.stat().st_size
    return entry


def manifest_doc(
    entries: list[dict[str, Any]], seed: int, jobs: list[Job], vehicle: str = "hatchback"
) -> dict[str, Any]:
    """The manifest: files in plan order plus a summary per split."""
    order = {(j.split, j.index): n for n, j in enumerate(jobs)}
    files = sorted(entries, key=lambda e: order[(e["split"], int(Path(e["log"]).name[:4]))])
    summary = {}
    for split in ("train", "test"):
        sel = [e for e in files if e["split"] == split]
        summary[split] = {
            "files": len(sel),
            "hours": round(sum(e["duration_s"] for e in sel) / 3600.0, 3),
            "km": round(sum(e["path_length_m"] for e in sel) / 1000.0, 3),
            "scenarios": sorted({e["scenario"] for e in sel}),
        }
    doc = {
        "format": 1,
        "generator": "whonet-sim",
        "seed": int(seed),
        "vehicle": vehicle,
        "summary": summary,
        "files": files,
    }
    return doc


def prepare_dirs(root: Path) -> None:
    """Create ``root/train`` and ``root/test``."""
    for split in ("train", "test"):
        (root / split).mkdir(parents=True, exist_ok=True)
