"""whonet-sim: the command line of the drive simulator."""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import sys
from functools import partial
from pathlib import Path

from tqdm import tqdm

from whonetd.sim import corpus
from whonetd.sim.drive import simulate, write_drive
from whonetd.sim.manifest import write_manifest
from whonetd.sim.routes import SCENARIOS, SURFACES
from whonetd.sim.sensors import RECEIVERS
from whonetd.sim.traffic import with_bus_traffic
from whonetd.sim.vehicle import CARS, PRESSURE_CLASSES


def _parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="whonet-sim",
        description="Synthetic drives of a car (a front-wheel-drive hatchback, a "
        "rear-wheel-drive van or an all-wheel-drive SUV) as .asc CAN logs in the reference "
        "layout, with a ground-truth CSV beside each log.",
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--list", action="store_true", help="print the scenario names, one a line")
    mode.add_argument("--scenario", choices=SCENARIOS, help="simulate one drive of this scenario")
    mode.add_argument(
        "--corpus", metavar="DIR", type=Path, help="write DIR/train, DIR/test and DIR/manifest.json"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=180.0,
        metavar="SECONDS",
        help="drive length (default 180)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--vehicle",
        choices=sorted(CARS),
        default="hatchback",
        help="the car, for one drive or a whole corpus (a corpus is one car): hatchback "
        "(front-wheel drive, default), van (rear-wheel drive, loaded) or suv (all-wheel "
        "drive)",
    )
    p.add_argument(
        "--receiver",
        choices=["legacy", *RECEIVERS],
        default="legacy",
        help="the GNSS receiver, for one drive or a whole corpus: legacy (2 m second-order "
        "Gauss-Markov, 10 Hz, default), consumer (a u-blox-like 10 Hz receiver, 1-3 m wandering "
        "over minutes), consumer_5hz (the same at 5 Hz) or urban (2-3 m, tau 60 s, multipath "
        "jumps and flickering reflections, 5 Hz); sim/sensors.py documents each",
    )
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        metavar="OUT.asc",
        help="log to write; the truth goes to OUT.csv",
    )
    p.add_argument(
        "--hours",
        type=float,
        default=corpus.DEFAULT_TRAIN_HOURS,
        help=f"training-set hours (default {corpus.DEFAULT_TRAIN_HOURS:g})",
    )
    p.add_argument(
        "--test-hours",
        type=float,
        default=corpus.DEFAULT_TEST_HOURS,
        help=f"test-set hours (default {corpus.DEFAULT_TEST_HOURS:g})",
    )
    p.add_argument("--workers", type=int, default=2, help="corpus worker processes (default 2)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="simulate the corpus files on this Dask cluster, which must see DIR (fleet extra)",
    )
    p.add_argument(
        "--short-per-scenario",
        type=int,
        default=corpus.SHORT_PER_SCENARIO,
        metavar="N",
        help="short test drives per challenging scenario (default 5)",
    )
    p.add_argument(
        "--short-seconds",
        type=float,
        nargs=2,
        default=(60.0, 180.0),
        metavar=("MIN", "MAX"),
        help="length of short drives (default 60 180)",
    )
    p.add_argument(
        "--long-seconds",
        type=float,
        nargs=2,
        default=(900.0, 1800.0),
        metavar=("MIN", "MAX"),
        help="length of long test drives (default 900 1800)",
    )
    tune = p.add_argument_group("one drive's knobs (default: drawn from the seed)")
    tune.add_argument("--pressure-class", choices=sorted(PRESSURE_CLASSES))
    tune.add_argument("--surface", choices=SURFACES, help="one surface for the whole drive")
    tune.add_argument(
        "--ideal-tyres", action="store_true", help="every rolling radius exactly nominal (0.300 m)"
    )
    tune.add_argument("--no-slip", action="store_true", help="no longitudinal slip at all")
    tune.add_argument("--no-sensor-noise", action="store_true", help="no random sensor errors")
    tune.add_argument("--yaw-bias", type=float, metavar="DEG_S", help="gyro bias, deg/s")
    tune.add_argument(
        "--antenna-forward",
        type=float,
        metavar="M",
        help="GNSS antenna ahead of the rear axle, m (default 1.2)",
    )
    tune.add_argument("--info", action="store_true", help="print the drive's parameters as JSON")
    tune.add_argument(
        "--bus-traffic",
        type=float,
        metavar="FPS",
        help="merge in other powertrain traffic so the bus carries about FPS frames/s in all "
        "(e.g. 2000; the drive's own frames are unchanged)",
    )
    return p


def _one(args: argparse.Namespace) -> int:
    """Simulate and write one drive."""
    if args.output is None:
        print("whonet-sim: --scenario needs -o OUT.asc", file=sys.stderr)
        return 2
    if args.duration <= 0:
        print("whonet-sim: --duration must be positive", file=sys.stderr)
        return 2
    over: dict[str, object] = {}
    if args.pressure_class:
        over["pressure_class"] = args.pressure_class
    if args.surface:
        over["surface"] = args.surface
    if args.ideal_tyres:
        over["ideal_tyres"] = True
    if args.no_slip:
        over["slip"] = False
    if args.no_sensor_noise:
        over["sensor_noise"] = False
    if args.yaw_bias is not None:
        over["yaw_bias_deg_s"] = args.yaw_bias
    if args.antenna_forward is not None:
        over["antenna_forward_m"] = args.antenna_forward
    out: Path = args.output
    if out.suffix.lower() != ".asc":
        print(f"whonet-sim: {out}: the log must end in .asc", file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"whonet-sim: {out.parent}: no such directory", file=sys.stderr)
        return 2
    if args.bus_traffic is not None and args.bus_traffic <= 0:
        print("whonet-sim: --bus-traffic must be positive", file=sys.stderr)
        return 2
    drive = simulate(
        args.scenario,
        args.duration,
        args.seed,
        vehicle=args.vehicle,
        gnss_receiver=args.receiver,
        **over,
    )
    if args.bus_traffic:
        frames = with_bus_traffic(drive.frames, args.bus_traffic, args.seed)
        drive = dataclasses.replace(drive, frames=frames)
    write_drive(drive, out)
    if args.info:
        print(json.dumps(drive.info, indent=2, sort_keys=True))
    return 0


def _corpus(args: argparse.Namespace) -> int:
    """Write a whole corpus with a progress bar."""
    root: Path = args.corpus
    if args.hours < 0 or args.test_hours < 0 or args.workers < 1:
        print("whonet-sim: --hours, --test-hours must be >= 0, --workers >= 1", file=sys.stderr)
        return 2
    if min(*args.short_seconds, *args.long_seconds) <= 0 or args.short_per_scenario < 0:
        print("whonet-sim: drive lengths must be positive", file=sys.stderr)
        return 2
    jobs = corpus.plan_corpus(
        args.seed,
        args.hours,
        args.test_hours,
        args.short_per_scenario,
        tuple(args.short_seconds),
        tuple(args.long_seconds),
    )
    jobs = [dataclasses.replace(j, vehicle=args.vehicle, receiver=args.receiver) for j in jobs]
    corpus.prepare_dirs(root)
    entries = []
    total = int(sum(j.duration_s for j in jobs))
    bar = tqdm(
        total=total,
        unit="s",
        unit_scale=True,
        desc="whonet-sim corpus (s of driving)",
        file=sys.stderr,
    )
    work = partial(corpus.run_job, root=root)
    # biggest first, so the two workers finish together
    ordered = sorted(jobs, key=lambda j: -j.duration_s)
    if args.scheduler is not None:
        from whonetd.errors import ConfigError
        from whonetd.learn.cluster import cluster_map

        try:
            for e in cluster_map(work, ordered, args.scheduler, desc="", progress=False):
                entries.append(e)
                bar.update(int(e["duration_s"]))
        except ConfigError as err:
            print(f"whonet-sim: {err}", file=sys.stderr)
            return 2
    elif args.workers == 1:
        results = map(work, ordered)
        for e in results:
            entries.append(e)
            bar.update(int(e["duration_s"]))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(args.workers) as pool:
            for e in pool.imap_unordered(work, ordered):
                entries.append(e)
                bar.update(int(e["duration_s"]))
    bar.close()
    manifest = corpus.manifest_doc(entries, args.seed, jobs, args.vehicle)
    write_manifest(root, manifest)
    doc = manifest["summary"]
    size = sum(e["bytes"] for e in entries) / 1e6
    print(
        f"whonet-sim: wrote {root}: train {doc['train']['files']} files "
        f"{doc['train']['hours']:.2f} h {doc['train']['km']:.1f} km, test "
        f"{doc['test']['files']} files {doc['test']['hours']:.2f} h {doc['test']['km']:.1f} km, "
        f"{size:.0f} MB",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``whonet-sim``; returns the exit status."""
    args = _parser().parse_args(argv)
    if args.list:
        print("\n".join(SCENARIOS))
        return 0
    try:
        if args.corpus is not None:
            return _corpus(args)
        return _one(args)
    except (OSError, ValueError) as err:
        print(f"whonet-sim: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
