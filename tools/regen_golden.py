#!/usr/bin/env python3
"""Regenerate the golden replay: the fixes ``whonetd --replay`` publishes on the example drive.

Each case replays ``examples/drive.asc`` with the packaged config (reference layout, shipped
model) and the case's flags, and writes every TPV, one JSON object a line, to
``tests/data/golden/CASE.jsonl``; ``tests/test_golden.py`` replays the same and compares.
Run it, from anywhere, only in a commit of its own whose message says why the fixes moved
and by how much at most (this script prints that):

    python tools/regen_golden.py
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any, Final

REPO: Final = Path(__file__).resolve().parents[1]
DRIVE: Final = REPO / "examples" / "drive.asc"
GOLDEN: Final = REPO / "tests" / "data" / "golden"
#: case name -> whonetd flags beside ``--replay examples/drive.asc --fast``: GNSS fused
#: for a minute, one minute of outage (dead reckoning with the model's corrections), GNSS again.
CASES: Final = {"drive_outage_60_60": ["--outage", "60:60"]}


def replay(flags: list[str]) -> list[dict[str, Any]]:
    """The TPVs of one replay of the example drive, as parsed JSON objects."""
    from whonetd.run.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fixes.jsonl"
        status = main(["--replay", str(DRIVE), "--fast", *flags, "--output-jsonl", str(out)])
        if status != 0:
            raise RuntimeError(f"whonetd exited {status}")
        return [json.loads(line) for line in out.read_text(encoding="utf-8").splitlines()]


def largest_moves(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> dict[str, float]:
    """Per numeric field, the largest absolute change between two runs of equal length."""
    moves: dict[str, float] = {}
    for a, b in zip(old, new, strict=False):
        for key, value in b.items():
            if isinstance(value, int | float) and isinstance(a.get(key), int | float):
                change = abs(float(value) - float(a[key]))
                if math.isfinite(change):
                    moves[key] = max(moves.get(key, 0.0), change)
    return moves


def main() -> int:
    """Write every case; print how far each moved from the file it replaces."""
    GOLDEN.mkdir(parents=True, exist_ok=True)
    for name, flags in CASES.items():
        path = GOLDEN / f"{name}.jsonl"
        old = (
            [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
            if path.is_file()
            else []
        )
        new = replay(flags)
        text = "".join(json.dumps(tpv, separators=(",", ":")) + "\n" for tpv in new)
        path.write_text(text, encoding="utf-8")
        moved = ", ".join(f"{k} {v:.3g}" for k, v in sorted(largest_moves(old, new).items()) if v)
        print(
            f"{path.relative_to(REPO)}: {len(new)} fixes (was {len(old)}); largest moves: "
            f"{moved or 'none'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
