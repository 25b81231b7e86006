"""The figures of whonet-eval (matplotlib, the ``plots`` extra): error curves and trajectories."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.evaluation import metrics
from whonetd.evaluation.report import METHOD_TITLES
from whonetd.evaluation.scoring import SequenceResult, group_order

_COLOURS: Final = {
    "physics": "tab:red",
    "calibrated": "tab:orange",
    "whonet": "tab:blue",
    "whonet_calibrated": "tab:green",
}
_STYLES: Final = {"physics": "--", "calibrated": "-.", "whonet": "-", "whonet_calibrated": ":"}


#: The one line whonet-eval says when it writes the report without figures.
FIGURES_SKIPPED: Final = (
    "figures skipped: matplotlib is not installed (pip install 'whonetd[plots]')"
)


def plots_available() -> bool:
    """Whether matplotlib (the ``plots`` extra) can be imported."""
    try:
        import matplotlib  # noqa: F401 - only probing that the extra is installed
    except ImportError:
        return False
    return True


def write_figures(
    out: Path, results: Sequence[SequenceResult], methods: Sequence[str]
) -> list[str]:
    """PNG figures like the paper's: growth of CRSE/CTE, bar summaries, sample trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []
    by_key: dict[tuple[str, int], list[SequenceResult]] = {}
    for r in results:
        by_key.setdefault((r.group, r.outage_s), []).append(r)
    groups = group_order(g for g, _ in by_key)

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)

    # Figures 5-13: mean CRSE and CTE growing over the outage
    for group in groups:
        for outage in sorted(o for g, o in by_key if g == group):
            seqs = by_key[(group, outage)]
            fig, axes = plt.subplots(1, 2, figsize=(10, 4))
            t = np.arange(1, outage + 1)
            for method in methods:
                crse = np.mean([metrics.crse_curve(r.errors(method)) for r in seqs], axis=0)
                cte = np.mean([metrics.cte_curve(r.errors(method)) for r in seqs], axis=0)
                colour = _COLOURS[method]
                axes[0].plot(t, crse, color=colour, label=METHOD_TITLES[method])
                axes[1].plot(t, cte, color=colour, label=METHOD_TITLES[method])
            for ax, what in zip(axes, ("mean CRSE (m)", "mean CTE (m)"), strict=True):
                ax.set_xlabel("time into the outage (s)")
                ax.set_ylabel(what)
                ax.grid(alpha=0.3)
                ax.legend()
            fig.suptitle(f"{group}: {outage} s outages ({len(seqs)} sequences)")
            save(fig, f"growth_{group}_{outage}s.png")
    # Figures 4-12: per outage length, the mean (and for 10 s the max) CRSE and CTE per group
    for outage in sorted({o for _, o in by_key}):
        gs = [g for g in groups if (g, outage) in by_key]
        stat = "max" if outage == 10 else "mean"
        fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(gs) + 4), 4))
        width = 0.8 / len(methods)
        x = np.arange(len(gs))
        for i, method in enumerate(methods):
            for ax, metric in zip(axes, ("crse", "cte"), strict=True):
                values = []
                for g in gs:
                    per_seq = [getattr(r, metric)[method] for r in by_key[(g, outage)]]
                    values.append(metrics.stats(per_seq)[stat])
                ax.bar(
                    x + (i - (len(methods) - 1) / 2) * width,
                    values,
                    width,
                    color=_COLOURS[method],
                    label=METHOD_TITLES[method],
                )
        for ax, metric in zip(axes, ("CRSE", "CTE"), strict=True):
            ax.set_xticks(x, gs, rotation=30, ha="right")
            ax.set_ylabel(f"{stat} {metric} (m)")
            ax.grid(axis="y", alpha=0.3)
            ax.legend()
        fig.suptitle(f"{stat} CRSE and CTE per group, {outage} s outages")
        save(fig, f"{stat}_crse_cte_{outage}s.png")
    # Figure 14: a sample trajectory per group (its longest sequence, longest outage)
    for group in groups:
        outage = max(o for g, o in by_key if g == group)
        sample = max(by_key[(group, outage)], key=lambda r: r.distance_m)
        fig, ax = plt.subplots(figsize=(6, 6))
        ref = sample.ref_path
        ax.plot(ref[:, 0], ref[:, 1], color="black", lw=2, label="reference")
        for method in methods:
            p = sample.path(method)
            ax.plot(
                p[:, 0],
                p[:, 1],
                _STYLES[method],
                color=_COLOURS[method],
                label=METHOD_TITLES[method],
            )
        ax.plot(ref[0, 0], ref[0, 1], "ko")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_title(
            f"{group}: {Path(sample.log).name} from {sample.start_s:.0f} s, {outage} s outage, "
            f"{sample.distance_m:.0f} m",
            fontsize=9,
        )
        save(fig, f"trajectory_{group}.png")
    return names
