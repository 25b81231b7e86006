"""What the kernel says about a process and the machine: RSS, CPU time, load, versions."""

from __future__ import annotations

import contextlib
import os
import platform
import resource
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

_TICK_S = 1.0 / (os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100)


def stamps(n: int) -> np.ndarray:
    """Zeroed float64 array with its pages touched now (np.zeros maps them in lazily), so
    that filling it during a run does not show as growth of the resident set."""
    out = np.empty(n)
    out.fill(0.0)
    return out


def rss_mb(pid: int | str = "self") -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MB from /proc/PID/status; (0, 0) once it is gone."""
    values: dict[str, float] = {}
    with contextlib.suppress(OSError), open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            key, _sep, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = float(rest.split()[0]) / 1024.0
    if pid == "self" and "VmRSS" not in values:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return peak, peak
    return values.get("VmRSS", 0.0), values.get("VmHWM", 0.0)


def process_cpu_s(pid: int | str = "self") -> float:
    """User + system CPU time of a whole process, all threads (s)."""
    if pid == "self":
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as stat_file:
            fields = stat_file.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) * _TICK_S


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


def machine_info() -> dict[str, Any]:
    """CPU, cores, load, Python and library versions, date and the git commit."""
    import can
    import cantools
    import onnxruntime

    from whonetd import __version__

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
    try:
        import asammdf  # noqa: F401 - python-can imports it eagerly when present: RSS
    except ImportError:
        mf4 = False
    else:
        mf4 = True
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
        "asammdf_installed": mf4,
        "whonetd": __version__,
        "date_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        **git_commit(),
    }


def git_commit() -> dict[str, Any]:
    """The commit of the source tree whonetd runs from, if it is a git checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "whonetd"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None}
    return {"git_commit": head, "git_dirty": bool(dirty)}
