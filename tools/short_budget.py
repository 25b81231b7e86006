"""What limits the learned correction in the six challenging scenarios (simulator).

    python tools/short_budget.py [--seeds 8] [--seconds 180] [--json short.json]

Issue 9 asks the learned correction for at most 0.7x the calibrated odometry's max CRSE
over 10 s sequences in each challenging scenario. This is :mod:`residual_budget`'s
experiment on those scenarios: each drive is simulated again with one effect off (the
route, tyres and every other effect unchanged), and the residual after the drive's own
least-squares wheel scale (calibration at its best) is scored as whonet-eval scores it, in
non-overlapping 10 s sequences from the drive's first second.

Per scenario the table gives the max and the mean CRSE over the sequences of all drives,
with every effect, and with what a correction could at best leave:

- ``blind to texture``: the all-effects residual minus the residual without the surface
  texture's slip, i.e. a correction exact on everything but the texture. The budget on the
  long scenarios shows the texture is not predictable from the wheel samples (a 0.15 s
  Gauss-Markov slip), so this is a floor for any correction of the wheel samples;
- ``blind to texture and sensors``: minus the residual with the texture off and ideal wheel
  sensors, a correction exact on the tyres' deterministic effects alone.

Each figure over the all-effects one is the ratio such a correction would reach.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from whonetd.sim.routes import CHALLENGING

SEQUENCE_S = 10
RUNS = ("all", "texture", "texture+sensors")
FLOORS = {"blind to texture": "texture", "blind to texture and sensors": "texture+sensors"}


@functools.cache
def _budget() -> ModuleType:
    """The sibling tool ``residual_budget.py`` (tools/ is not a package), loaded once."""
    spec = importlib.util.spec_from_file_location(
        "residual_budget", Path(__file__).with_name("residual_budget.py")
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _job(args: tuple[str, int, float, str]) -> tuple[tuple[str, int, str], dict[str, Any]]:
    scenario, seed, seconds, run = args
    return (scenario, seed, run), _budget().residuals(scenario, seed, seconds / 60.0, run)


def simulate_runs(
    scenarios: Sequence[str], seeds: Sequence[int], seconds: float, jobs: int
) -> dict[tuple[str, int, str], dict[str, Any]]:
    """Every drive under every run, as residual_budget's per-second residuals."""
    tasks = [(sc, sd, seconds, run) for sc in scenarios for sd in seeds for run in RUNS]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return dict(pool.map(_job, tasks))


def summarise(
    done: dict[tuple[str, int, str], dict[str, Any]], scenarios: Sequence[str], seeds: Sequence[int]
) -> dict[str, Any]:
    """Per scenario: the sequences' max and mean CRSE with all effects and at each floor,
    and each floor's ratios to the all-effects figures."""
    tool = _budget()
    out: dict[str, Any] = {}
    for sc in scenarios:
        seqs: dict[str, list[np.ndarray]] = {"all": [], **{f: [] for f in FLOORS}}
        for sd in seeds:
            key, res, _, _ = tool._align({run: done[(sc, sd, run)] for run in RUNS})
            seqs["all"].append(tool.crse(key, res["all"], SEQUENCE_S))
            for floor, run in FLOORS.items():
                seqs[floor].append(tool.crse(key, res["all"] - res[run], SEQUENCE_S))
        cat = {name: np.concatenate(v) for name, v in seqs.items()}
        row: dict[str, Any] = {"sequences": len(cat["all"])}
        for name, values in cat.items():
            row[name] = {"max": float(values.max()), "mean": float(values.mean())}
        for floor in FLOORS:
            row[floor]["max_ratio"] = row[floor]["max"] / row["all"]["max"]
            row[floor]["mean_ratio"] = row[floor]["mean"] / row["all"]["mean"]
        out[sc] = row
    return {"seeds": list(seeds), "scenarios": out}


def markdown(result: dict[str, Any]) -> str:
    """The table: CRSE (m) with all effects and each floor, and the ratio each reaches."""
    head = "| scenario | sequences | all effects: max (mean) |"
    rule = "|---|---|---|"
    for floor in FLOORS:
        head += f" {floor}: max (mean) | ratio of the max (mean) |"
        rule += "---|---|"
    lines = [head, rule]
    for sc, row in result["scenarios"].items():
        a = row["all"]
        line = f"| {sc} | {row['sequences']} | {a['max']:.2f} ({a['mean']:.2f}) |"
        for floor in FLOORS:
            f = row[floor]
            line += f" {f['max']:.2f} ({f['mean']:.2f}) |"
            line += f" {f['max_ratio']:.2f} ({f['mean_ratio']:.2f}) |"
        lines.append(line)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the budget and print its table; exit 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="drives per scenario (seeds 1..N)")
    parser.add_argument("--seconds", type=float, default=180.0, help="length of each drive")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", type=Path, help="write the figures here too")
    args = parser.parse_args(argv)
    seeds = range(1, args.seeds + 1)
    done = simulate_runs(CHALLENGING, seeds, args.seconds, args.jobs)
    result = summarise(done, CHALLENGING, seeds)
    result["seconds"] = args.seconds
    print(markdown(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
