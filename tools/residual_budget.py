"""What the calibrated odometry's per-second error is made of, effect by effect (simulator).

    python tools/residual_budget.py [--seeds 6] [--minutes 20] [--json budget.json]

The learned correction is to predict, each second, the true distance minus the calibrated
physics distance (issue 9: "learn what the filter cannot"). This tool takes that residual
apart. Each drive (town, country and mixed, the scenarios of whonet-eval's 180 s sequences)
is simulated again with one effect switched off; every part of the simulator has its own
random stream, so the route, the tyres and every other effect stay the same:

- ``texture``: the surface texture's fast random slip (a 0.15 s Gauss-Markov process);
- ``sensors``: the tone-ring wheel sensors (edge timing, pitch error, drop-out at walking
  pace) replaced by each wheel's exact mean angular speed; ``dropout`` and ``pitch``: the
  drop-out speed moved to 0.05 m/s, and the random sensor errors (pitch) off, alone;
- ``texture+sensors``: both. What is left is the tyres' deterministic effects (tyre-curve
  slip under traction and braking, ABS, the radius's speed growth and load transfer),
  functions of the car's motion;
- ``slip`` and ``radius``: all slip, and the radius effects, off.

Each run goes through the trainer's own path (:func:`log_seconds`, the ``truth`` labels);
its residual is the true distance minus the physics distance times the drive's own
least-squares wheel scale, on the seconds every run can label. Per run the table gives the
residual's mean absolute per second and its mean CRSE (sum of absolute errors) over 180 s
sequences, as whonet-eval counts it, over the all-effects run's. An effect's *part* is the
all-effects residual minus the residual without it.

Bounds. A correction exact on the tyres' deterministic effects and blind to the texture and
the sensors leaves the ``texture+sensors`` part; removing a share f of the deterministic
part instead gives the f-curve. What is visible in the wheel samples is measured by the
best linear predictor from the model's whole window (the 5 s of 40 samples up to the
second, each wheel's less its window mean, with speed, acceleration, turn, axle-difference,
zero-sample and jitter terms), a ridge fit made on the other drives and applied to each
drive in turn, with the truth as its label.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import sys
import tempfile
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from whonetd.config import load_config, packaged_config_path
from whonetd.core.features import DROPOUT, dropout_terms
from whonetd.learn.dataset import log_seconds
from whonetd.learn.labels import drive_scales
from whonetd.learn.linear import ridge_through_origin
from whonetd.learn.train import labelled_drive
from whonetd.sim import simulate
from whonetd.sim.drive import write_drive

SCENARIOS = ("town", "country", "mixed")
RUNS: dict[str, dict[str, Any]] = {
    "all": {},
    "texture": {"texture": False},
    "sensors": {"ideal_wheel_sensors": True},
    "dropout": {"dropout_speed_mps": 0.05},
    "pitch": {"sensor_noise": False},
    "texture+sensors": {"texture": False, "ideal_wheel_sensors": True},
    "slip": {"slip": False},
    "radius": {"radius_effects": False},
}
RIDGE = 1e-3  # ridge penalty per second of training data, on standardised regressors
FAST_MPS = 2.0  # m/s: fewer than one edge per 20 ms frame below it (48 teeth, 0.3 m)
SHARES = (0.5, 0.75, 0.9)  # shares of the deterministic part removed, for the f-curve
SEQUENCE_S = 180
WINDOW_S = 5  # the shipped model's seq_len: the seconds a correction may look at
# The regressors' layout (:func:`windows`): the high-passed samples, then the 10 terms, 4 zero
# shares, 4 jitters, 4 + 4 jitter products, accel x speed, braking x speed, pulling x speed,
# braking, braking squared.
_TERMS = 40 * WINDOW_S
_BRAKING = [_TERMS + 27, _TERMS + 29, _TERMS + 30]
COLUMNS = {  # subsets of the regressors the table also fits on alone
    "the 10 speed, acceleration, turn and axle terms": np.arange(_TERMS, _TERMS + 10),
    "those and the 3 braking terms": np.r_[_TERMS : _TERMS + 10, _BRAKING],
}
BEST = "those and the 3 braking terms"
DROPOUT_COLUMNS = np.arange(-len(DROPOUT), 0)  # the product's drop-out terms, last
PARTS = ("all", "texture", "dropout", "without dropout", "deterministic")  # fitted on themselves
GNSS_ROW = f"fit all, fast windows, {BEST}, GNSS labels"
DROPOUT_ROW = f"{GNSS_ROW}, then the drop-out terms on every window"


@functools.cache
def _label_error() -> ModuleType:
    """The sibling tool ``label_error.py`` (tools/ is not a package), loaded once."""
    spec = importlib.util.spec_from_file_location(
        "label_error", Path(__file__).with_name("label_error.py")
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _terms(features: np.ndarray, radius_m: float) -> np.ndarray:
    """label_error's simple functions of one second's 40 wheel samples."""
    return _label_error().wheel_terms(features, radius_m)


def residuals(scenario: str, seed: int, minutes: float, run: str) -> dict[str, Any]:
    """One drive simulated with ``run``'s effects off: per-second key, residual, samples."""
    config = load_config(packaged_config_path())
    radius = config.vehicle.wheel_radius_m
    drive = simulate(scenario, minutes * 60.0, seed, **RUNS[run])
    with tempfile.TemporaryDirectory() as tmp:
        asc, _ = write_drive(drive, Path(tmp) / f"{scenario}_{seed}.asc")
        seconds = log_seconds(asc, config)
        truth = labelled_drive(asc, seconds, config, "truth")
        gnss = labelled_drive(asc, seconds, config, "gnss")
    scale = float(drive_scales([truth], radius)[0])
    keep = truth.usable  # within the GNSS label's usable seconds (labelled_drive)
    residual = truth.gnss_m - radius * scale * truth.rear_rad
    gnss_scale = float(drive_scales([gnss], radius)[0])
    return {
        "key": np.round(np.asarray(seconds.t_end, dtype=np.float64)[keep] * 10).astype(np.int64),
        "residual": residual[keep],
        "gnss_residual": (gnss.gnss_m - radius * gnss_scale * gnss.rear_rad)[keep],
        "features": truth.features[keep].astype(np.float64),
        "scale": scale,
    }


def _job(args: tuple[str, int, float, str]) -> tuple[tuple[str, int, str], dict[str, Any]]:
    scenario, seed, minutes, run = args
    return (scenario, seed, run), residuals(scenario, seed, minutes, run)


def _align(
    runs: dict[str, dict[str, Any]],
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The seconds every run labelled: keys, each run's residual, the all-effects samples
    and the all-effects residual as GNSS labels tell it."""
    common = runs["all"]["key"]
    for r in runs.values():
        common = np.intersect1d(common, r["key"])
    out = {}
    for name, r in runs.items():
        idx = np.searchsorted(r["key"], common)
        out[name] = r["residual"][idx]
    idx = np.searchsorted(runs["all"]["key"], common)
    return common, out, runs["all"]["features"][idx], runs["all"]["gnss_residual"][idx]


def crse(key: np.ndarray, residual: np.ndarray, length_s: int = SEQUENCE_S) -> np.ndarray:
    """CRSE of each whole run of ``length_s`` consecutive seconds (non-overlapping)."""
    out = []
    start = 0
    while start + length_s <= len(key):
        chunk = key[start : start + length_s]
        if chunk[-1] - chunk[0] == 10 * (length_s - 1):
            out.append(float(np.sum(np.abs(residual[start : start + length_s]))))
            start += length_s
        else:
            start += int(np.argmax(np.diff(chunk) != 10)) + 1
    return np.array(out)


def windows(
    key: np.ndarray, features: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regressors of each second with ``WINDOW_S`` consecutive seconds of samples, its mask,
    and each such window's slowest wheel sample (m/s)."""
    n = len(key)
    ok = np.zeros(n, dtype=bool)
    ok[WINDOW_S - 1 :] = key[WINDOW_S - 1 :] - key[: n - WINDOW_S + 1] == 10 * (WINDOW_S - 1)
    rows = np.flatnonzero(ok)
    win = np.stack([features[rows - lag] for lag in range(WINDOW_S)], axis=1)
    win = win.reshape(len(rows), WINDOW_S, 4, 10).transpose(0, 2, 1, 3)
    win = win.reshape(len(rows), 4, WINDOW_S * 10) * radius_m  # wheel, time (newest first)
    high = (win - win.mean(axis=2, keepdims=True)).reshape(len(rows), -1)
    now = features[rows]
    terms = _terms(now, radius_m)
    speed, accel = terms[:, 1:2], terms[:, 3:4]
    zeros = (now.reshape(-1, 4, 10) == 0).mean(axis=2)
    jitter = np.abs(np.diff(win, axis=2)).mean(axis=2)
    braking, pulling = np.minimum(accel, 0.0), np.maximum(accel, 0.0)
    extra = [zeros, jitter, jitter * accel, jitter * np.abs(accel), accel * speed]
    extra += [braking * speed, pulling * speed, braking, braking**2]
    extra += [dropout_terms(now, DROPOUT)]  # last: DROPOUT_COLUMNS
    return np.hstack([high, terms, *extra]), ok, np.abs(win).min(axis=(1, 2))


def linear_fit(
    drives: list[dict[str, Any]],
    part: str,
    min_speed_mps: float = 0.0,
    columns: np.ndarray | None = None,
    label: str | None = None,
) -> list[np.ndarray]:
    """Each drive's ``part`` less the ridge fit made on the other drives, on the seconds
    with a window whose every wheel sample is at least ``min_speed_mps`` (the rest kept),
    on ``columns`` of the regressors (all by default), fitted to ``label`` (another part,
    as a trainer would see it) instead of ``part`` itself where given."""

    def rows(d: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        fast = d["slowest"] >= min_speed_mps
        x = d["x"][fast] if columns is None else d["x"][fast][:, columns]
        return x, np.flatnonzero(d["ok"])[fast]

    out = []
    for i, d in enumerate(drives):
        fit_to = label or part
        others = [(*rows(o), o["parts"][fit_to]) for j, o in enumerate(drives) if j != i]
        x = np.vstack([xo for xo, _, _ in others])
        y = np.concatenate([po[io] for _, io, po in others])
        mu, sd = x.mean(axis=0), x.std(axis=0)
        sd[sd == 0] = 1.0
        z = (x - mu) / sd
        gram = z.T @ z + RIDGE * len(z) * np.eye(z.shape[1])
        coef = np.linalg.solve(gram, z.T @ (y - y.mean()))
        xi, idx = rows(d)
        left = d["parts"][part].copy()
        left[idx] -= (xi - mu) / sd @ coef + y.mean()
        out.append(left)
    return out


def second_stage(
    drives: list[dict[str, Any]], left: list[np.ndarray], label_left: list[np.ndarray]
) -> list[np.ndarray]:
    """``left`` less a fit of the drop-out terms on every window, made on the other drives'
    ``label_left`` (what the first fit left of the labels) through 0, as whonet-train's
    linear part does (:func:`whonetd.learn.linear.fit_linear`, ``everywhere``)."""
    out = []
    for i, d in enumerate(drives):
        others = [j for j in range(len(drives)) if j != i]
        x = np.vstack([drives[j]["x"][:, DROPOUT_COLUMNS] for j in others])
        y = np.concatenate([label_left[j][np.flatnonzero(drives[j]["ok"])] for j in others])
        coef = ridge_through_origin(x, y, RIDGE)
        rest = left[i].copy()
        rest[np.flatnonzero(d["ok"])] -= d["x"][:, DROPOUT_COLUMNS] @ coef
        out.append(rest)
    return out


def _row(drives: list[dict[str, Any]], parts: list[np.ndarray]) -> dict[str, float]:
    per_second = np.concatenate([np.abs(p) for p in parts])
    seq = np.concatenate([crse(d["key"], p) for d, p in zip(drives, parts, strict=True)])
    return {"mean_abs_m": float(per_second.mean()), "crse_180_m": float(seq.mean())}


def simulate_runs(seeds: Sequence[int], minutes: float, jobs: int) -> dict[tuple, dict[str, Any]]:
    """Every run of every drive: (scenario, seed, run) -> :func:`residuals`."""
    tasks = [(sc, sd, minutes, run) for sc in SCENARIOS for sd in seeds for run in RUNS]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return dict(pool.map(_job, tasks))


def budget(
    done: dict[tuple, dict[str, Any]], seeds: Sequence[int], minutes: float
) -> dict[str, Any]:
    """Every drive's runs aligned, with the parts, the bounds and the linear fits."""
    radius = load_config(packaged_config_path()).vehicle.wheel_radius_m
    drives: list[dict[str, Any]] = []
    for sc in SCENARIOS:
        for sd in seeds:
            key, res, feats, gnss = _align({run: done[(sc, sd, run)] for run in RUNS})
            x, ok, slowest = windows(key, feats, radius)
            drive: dict[str, Any] = {
                "name": f"{sc}_{sd}",
                "scenario": sc,
                "key": key,
                "res": res,
                "gnss": gnss,
            }
            drives.append({**drive, "x": x, "ok": ok, "slowest": slowest})
    rows: dict[str, dict[str, float]] = {}
    for run in RUNS:
        rows[f"run {run}"] = _row(drives, [d["res"][run] for d in drives])
    for run in RUNS:
        if run != "all":
            rows[f"part {run}"] = _row(drives, [d["res"]["all"] - d["res"][run] for d in drives])
    for f in SHARES:
        parts = [d["res"]["all"] - f * d["res"]["texture+sensors"] for d in drives]
        rows[f"remove {f:g} of deterministic"] = _row(drives, parts)
    for d in drives:
        d["parts"] = {
            "all": d["res"]["all"],
            "texture": d["res"]["all"] - d["res"]["texture"],
            "dropout": d["res"]["all"] - d["res"]["dropout"],
            "without dropout": d["res"]["dropout"],
            "deterministic": d["res"]["texture+sensors"],
            "gnss": d["gnss"],
        }
    for part in PARTS:
        rows[f"fit {part}"] = _row(drives, linear_fit(drives, part))
        rows[f"fit {part} before"] = _row(drives, [d["parts"][part] for d in drives])
    rows["fit all, fast windows"] = _row(drives, linear_fit(drives, "all", FAST_MPS))
    fits = {name: linear_fit(drives, "all", FAST_MPS, cols) for name, cols in COLUMNS.items()}
    for name, fit in fits.items():
        rows[f"fit all, fast windows, {name}"] = _row(drives, fit)
    gnss_fit = linear_fit(drives, "all", FAST_MPS, COLUMNS[BEST], label="gnss")
    rows[GNSS_ROW] = _row(drives, gnss_fit)
    # the same fit's residual of the GNSS labels themselves: label - (truth - what it left)
    gnss_left = [d["gnss"] - d["res"]["all"] + f for d, f in zip(drives, gnss_fit, strict=True)]
    dropout_fit = second_stage(drives, gnss_fit, gnss_left)
    rows[DROPOUT_ROW] = _row(drives, dropout_fit)
    slow = np.concatenate([d["slowest"] < FAST_MPS for d in drives])
    base = rows["run all"]["crse_180_m"]
    for row in rows.values():
        row["crse_ratio"] = row["crse_180_m"] / base
    by_scenario = {}
    for sc in SCENARIOS:
        sel = [d for d in drives if d["scenario"] == sc]
        full = _row(sel, [d["res"]["all"] for d in sel])["crse_180_m"]
        blind = _row(sel, [d["res"]["all"] - d["res"]["texture+sensors"] for d in sel])
        best = _row(
            sel, [f for d, f in zip(drives, fits[BEST], strict=True) if d["scenario"] == sc]
        )
        with_gnss = _row(
            sel, [f for d, f in zip(drives, gnss_fit, strict=True) if d["scenario"] == sc]
        )
        with_dropout = _row(
            sel, [f for d, f in zip(drives, dropout_fit, strict=True) if d["scenario"] == sc]
        )
        by_scenario[sc] = {
            "crse_180_m": full,
            "bound_ratio": blind["crse_180_m"] / full,
            "linear_ratio": best["crse_180_m"] / full,
            "linear_gnss_ratio": with_gnss["crse_180_m"] / full,
            "dropout_gnss_ratio": with_dropout["crse_180_m"] / full,
        }
    return {
        "seeds": list(seeds),
        "minutes": minutes,
        "drives": [d["name"] for d in drives],
        "seconds": int(sum(len(d["key"]) for d in drives)),
        "sequences": sum(len(crse(d["key"], d["res"]["all"])) for d in drives),
        "rows": rows,
        "by_scenario": by_scenario,
        "slow_share": float(slow.mean()),
    }


def markdown(result: dict[str, Any]) -> str:
    """The tables the docs quote."""
    rows = result["rows"]

    def line(label: str, name: str) -> str:
        r = rows[name]
        cells = f"{100 * r['mean_abs_m']:.2f} cm | {r['crse_180_m']:.2f} m | {r['crse_ratio']:.2f}"
        return f"| {label} | {cells} |"

    head = [
        "| residual per second | mean abs | mean CRSE at 180 s | over all effects |",
        "|---|---|---|---|",
    ]
    out = [
        f"{len(result['drives'])} drives ({', '.join(SCENARIOS)}; seeds "
        f"{', '.join(map(str, result['seeds']))}; {result['minutes']:g} min each), "
        f"{result['seconds']} seconds, {result['sequences']} sequences of {SEQUENCE_S} s",
        "",
        *head,
        line("all effects (the residual to learn)", "run all"),
    ]
    out += [line(f"{run} off", f"run {run}") for run in RUNS if run != "all"]
    out += ["", *head]
    out += [line(f"{run}'s part", f"part {run}") for run in RUNS if run != "all"]
    out += ["", *head]
    out += [
        line(
            f"a correction removing {f:.0%} of the deterministic part",
            f"remove {f:g} of deterministic",
        )
        for f in SHARES
    ]
    out.append(line("... all of it, blind to texture and sensors", "part texture+sensors"))
    out += ["", "| best linear fit (truth labels) of | before | after |", "|---|---|---|"]
    for part in PARTS:
        b, a = rows[f"fit {part} before"], rows[f"fit {part}"]
        out.append(f"| {part} | {b['crse_ratio']:.2f} | {a['crse_ratio']:.2f} |")
    share = 1.0 - result["slow_share"]
    label = f"all, fitted and applied only where every sample >= {FAST_MPS:g} m/s ({share:.0%})"
    out.append(f"| {label} | 1.00 | {rows['fit all, fast windows']['crse_ratio']:.2f} |")
    for name in COLUMNS:
        ratio = rows[f"fit all, fast windows, {name}"]["crse_ratio"]
        out.append(f"| ... on {name} alone | 1.00 | {ratio:.2f} |")
    out.append(f"| ... that, fitted to GNSS labels | 1.00 | {rows[GNSS_ROW]['crse_ratio']:.2f} |")
    ratio = rows[DROPOUT_ROW]["crse_ratio"]
    label = "... then the drop-out terms on every window, as whonet-train"
    out.append(f"| {label} | 1.00 | {ratio:.2f} |")
    out += [
        "",
        "| scenario | mean CRSE at 180 s | exact on the deterministic part, blind to the rest "
        "| best linear fit, 2 m/s and up, terms and braking | the same fitted to GNSS labels "
        "| then the drop-out terms |",
        "|---|---|---|---|---|---|",
    ]
    for sc, r in result["by_scenario"].items():
        cells = f"{r['crse_180_m']:.2f} m | {r['bound_ratio']:.2f} | {r['linear_ratio']:.2f}"
        cells += f" | {r['linear_gnss_ratio']:.2f} | {r['dropout_gnss_ratio']:.2f}"
        out.append(f"| {sc} | {cells} |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the budget and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6, help="seeds 1..N per scenario")
    parser.add_argument("--minutes", type=float, default=20.0, help="each drive's length")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", type=Path, help="write every figure here")
    args = parser.parse_args(argv)
    seeds = range(1, args.seeds + 1)
    result = budget(simulate_runs(seeds, args.minutes, args.jobs), seeds, args.minutes)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
