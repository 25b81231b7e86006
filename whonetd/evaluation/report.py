"""The report of whonet-eval: ``report.md``'s tables and the method's words."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final

from whonetd.evaluation import metrics
from whonetd.evaluation.metrics import STAT_KEYS
from whonetd.evaluation.scoring import CALIBRATED_TARGET_RATIO, METHODS, group_order

METHOD_TITLES: Final = {
    "physics": "Physics",
    "calibrated": "Calibrated",
    "whonet": "WhONet",
    "whonet_calibrated": "WhONet+cal",
}


def _f(value: float | None, digits: int = 2) -> str:
    """A number for a table cell; a dash for None."""
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def markdown(
    rows: Sequence[dict[str, Any]],
    meta: dict[str, Any],
    accept: dict[str, Any],
    figures: Sequence[str],
) -> str:
    """The report in the layout of the paper's Tables 4-9 and A8-A15."""
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    methods = methods or list(METHODS[:2])
    table = {(r["group"], r["outage_s"], r["method"]): r for r in rows}
    keys = sorted({(r["group"], r["outage_s"]) for r in rows}, key=lambda k: (0, k))
    order = {g: i for i, g in enumerate(group_order(g for g, _ in keys))}
    keys.sort(key=lambda k: (order[k[0]], k[1]))
    lines = [
        "# whonet-eval report",
        "",
        f"Command: `{_short_command(meta['command'], [g['log'] for g in meta['logs']])}`",
        "",
        f"- config: `{meta['config']}`; model: `{meta['model']}`"
        f" (physics radius {meta['physics_radius_m']:.4f} m, from {meta['physics_radius_from']})",
        f"- logs: {len(meta['logs'])} ({meta['references']}); sequences scored: "
        f"{meta['sequences_scored']}, skipped: {meta['sequences_skipped']}",
        f"- dead-reckoning heading for the end error: {meta['heading']}",
        "",
        "Position estimation error (m) per test sequence: CTE = |sum of e|, CRSE = sum of |e|,",
        "e = predicted minus reference displacement of each second; total distance travelled =",
        "sum of |reference displacement| per sequence; sigma is the population std (eq. 19).",
        "",
    ]
    head_cte = " | ".join(f"CTE {METHOD_TITLES[m]}" for m in methods)
    head_crse = " | ".join(f"CRSE {METHOD_TITLES[m]}" for m in methods)
    for group, outage in keys:
        lines += [
            f"## {group}: {outage} s outages",
            "",
            f"| Metric | {head_cte} | {head_crse} | Total distance travelled (m) | Sequences |",
            "|---" * (3 + 2 * len(methods)) + "|",
        ]
        first = table[(group, outage, methods[0])]
        for stat, label in zip(STAT_KEYS, ("Max", "Min", "μ", "σ"), strict=True):
            ctes = " | ".join(_f(table[(group, outage, m)]["cte"][stat]) for m in methods)
            crses = " | ".join(_f(table[(group, outage, m)]["crse"][stat]) for m in methods)
            seqs = str(first["sequences"]) if stat == "max" else ""
            lines.append(
                f"| {label} | {ctes} | {crses} | {_f(first['distance_m'][stat], 0)} | {seqs} |"
            )
        lines.append("")
    lines += [
        "## 2-D horizontal position error at the end of the outage (m)",
        "",
        "| Group | Outage (s) | Sequences | "
        + " | ".join(f"μ {METHOD_TITLES[m]}" for m in methods)
        + " | "
        + " | ".join(f"Max {METHOD_TITLES[m]}" for m in methods)
        + " |",
        "|---" * (3 + 2 * len(methods)) + "|",
    ]
    for group, outage in keys:
        means = " | ".join(_f(table[(group, outage, m)]["end_error_2d_m"]["mean"]) for m in methods)
        maxes = " | ".join(_f(table[(group, outage, m)]["end_error_2d_m"]["max"]) for m in methods)
        n = table[(group, outage, methods[0])]["sequences"]
        lines.append(f"| {group} | {outage} | {n} | {means} | {maxes} |")
    lines.append("")
    if "whonet" in methods:
        lines += [
            "## WhONet's error reduction against the physics model (%)",
            "",
            "| Group | Outage (s) | μ CRSE | Max CRSE | μ CTE | Max CTE | μ end error "
            "| WhONet+cal: μ CRSE | Max CRSE |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for group, outage in keys:
            w, p = table[(group, outage, "whonet")], table[(group, outage, "physics")]
            cells = [
                metrics.reduction_percent(w[k][s], p[k][s])
                for k, s in (
                    ("crse", "mean"),
                    ("crse", "max"),
                    ("cte", "mean"),
                    ("cte", "max"),
                    ("end_error_2d_m", "mean"),
                )
            ]
            cal = table.get((group, outage, "whonet_calibrated"))
            cells += [
                metrics.reduction_percent(cal["crse"][s], p["crse"][s]) if cal else None
                for s in ("mean", "max")
            ]
            lines.append(f"| {group} | {outage} | " + " | ".join(_f(c, 0) for c in cells) + " |")
        lines += ["", "## Does the model help? Ratios against the odometry alone", ""]
        lines += _acceptance_lines(accept)
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{name}]({name})" for name in figures]
        lines.append("")
    return "\n".join(lines) + "\n"


def _short_command(command: str, logs: Sequence[str], keep: int = 4) -> str:
    """The command line with a long list of logs cut down (report.json keeps it whole)."""
    if len(logs) <= keep + 1:
        return command
    names, seen, words = set(logs), 0, []
    for word in command.split(" "):
        if word in names:
            seen += 1
            if seen > keep:
                continue
        words.append(word)
    return " ".join([*words, f"... ({len(logs)} logs)"])


def _acceptance_lines(accept: dict[str, Any]) -> list[str]:
    """The acceptance checks as small tables."""
    lines = [
        "WhONet on the calibrated odometry over the calibration alone, as the daemon runs "
        "(mean CRSE at 180 s, max CRSE at 10 s; pass when the ratio is at most "
        f"{CALIBRATED_TARGET_RATIO:g}, the model removing at least "
        f"{100 * (1 - CALIBRATED_TARGET_RATIO):.0f} % of what calibration leaves). A log's "
        "first sequence has no calibration window (both methods run on the physics radius); "
        "the last columns leave those sequences out:",
        "",
        "| Group | Outage (s) | Statistic | Sequences | CRSE WhONet+cal | CRSE Calibrated "
        "| Ratio | Pass | Sequences with a window | CRSE WhONet+cal | CRSE Calibrated | Ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for group, a in accept.get("whonet_calibrated_vs_calibrated", {}).items():
        w = a.get("after_calibration")
        later = (
            f"{w['sequences']} | {_f(w['whonet_calibrated_crse'])} "
            f"| {_f(w['calibrated_crse'])} | {_f(w['ratio'])}"
            if w
            else "0 | | |"
        )
        lines.append(
            f"| {group} | {a['outage_s']} | {a['stat']} | {a['sequences']} "
            f"| {_f(a['whonet_calibrated_crse'])} | {_f(a['calibrated_crse'])} "
            f"| {_f(a['ratio'])} | {'yes' if a['pass'] else 'no'} | {later} |"
        )
    lines += [
        "",
        "WhONet's mean CRSE at 180 s over the physics model's (pass when at most 0.30, a "
        "reduction of 70 % or more; the paper reports up to 93 % after 180 s):",
        "",
        "| Group | Sequences | μ CRSE WhONet | μ CRSE Physics | Ratio | Pass | Ratio WhONet+cal |",
        "|---|---|---|---|---|---|---|",
    ]
    for group, a in accept["mean_crse_180s_ratio"].items():
        lines.append(
            f"| {group} | {a['sequences']} | {_f(a['whonet_mean_crse'])} | "
            f"{_f(a['physics_mean_crse'])} | {_f(a['ratio'])} | {'yes' if a['pass'] else 'no'} "
            f"| {_f(a.get('whonet_calibrated_ratio'))} |"
        )
    lines += [
        "",
        "WhONet's max CRSE in each challenging scenario against the physics model's "
        "(target: lower):",
        "",
        "| Group | Outage (s) | Sequences | Max CRSE WhONet | Max CRSE Physics | Pass "
        "| Max CRSE WhONet+cal |",
        "|---|---|---|---|---|---|---|",
    ]
    for group, a in accept["challenging_max_crse"].items():
        lines.append(
            f"| {group} | {a['outage_s']} | {a['sequences']} | {_f(a['whonet_max_crse'])} | "
            f"{_f(a['physics_max_crse'])} | {'yes' if a['pass'] else 'no'} "
            f"| {_f(a.get('whonet_calibrated_max_crse'))} |"
        )
    lines.append("")
    return lines
