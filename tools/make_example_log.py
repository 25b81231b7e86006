#!/usr/bin/env python3
"""Regenerate the shipped example drive: examples/drive.asc and examples/drive.csv.

A three-minute ``mixed`` drive (town streets, stops, a reversing manoeuvre) from a fixed
seed, so the bytes are the same on every machine; run from anywhere:

    python tools/make_example_log.py
"""

from __future__ import annotations

import sys
from pathlib import Path

from whonetd.sim.cli import main

SEED = 2
DURATION_S = 180
OUT = Path(__file__).resolve().parents[1] / "examples" / "drive.asc"

if __name__ == "__main__":
    OUT.parent.mkdir(parents=True, exist_ok=True)
    status = main(
        ["--scenario", "mixed", "--duration", str(DURATION_S), "--seed", str(SEED), "-o", str(OUT)]
    )
    if status == 0:
        print(f"wrote {OUT} and {OUT.with_suffix('.csv')}")
    sys.exit(status)
