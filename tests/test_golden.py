"""Golden replay: ``examples/drive.asc`` gives the checked-in fixes, field by field.

The reference is ``tests/data/golden/CASE.jsonl``, written by ``tools/regen_golden.py``
(gpsd's ``.chk`` files and openpilot's process_replay refs in spirit). When a change is
meant to move the fixes, run ``python tools/regen_golden.py`` and commit the new files
alone, saying why they moved and by how much at most (the script prints it).

Tolerance: a number matches when ``|got - want| <= abs + rel * |want|`` with the field's
``(abs, rel)`` in ``TOLERANCE``; fields not in it (``mode``, ``status``, ``corrector``,
``time``, ``t``) must be equal, and fields in ``IGNORE`` are not compared. The tolerance
absorbs float differences between machines and onnxruntime builds, not changes of
behaviour: 1e-7 deg is about 1 cm.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Final

import pytest
from helpers import tool

REPO: Final = Path(__file__).resolve().parents[1]
TOLERANCE: Final = {  # field: (abs, rel)
    "lat": (1e-7, 0.0),  # deg
    "lon": (1e-7, 0.0),  # deg
    "track": (1e-3, 0.0),  # deg
    "speed": (1e-3, 1e-6),  # m/s
    "eph": (1e-3, 1e-6),  # m
    "outage_s": (1e-3, 0.0),  # s
}
#: Fields not compared; none so far: every field of a replay is a function of the log.
IGNORE: Final = frozenset[str]()


def _regen() -> Any:
    """The regeneration script as a module (its cases and its replay)."""
    return tool("regen_golden")


REGEN: Final = _regen()


def differences(want: list[dict[str, Any]], got: list[dict[str, Any]]) -> list[str]:
    """Every mismatch, as ``fix N (t=...): field want -> got``; a length mismatch first."""
    out = [] if len(want) == len(got) else [f"{len(want)} fixes expected, {len(got)} published"]
    for n, (a, b) in enumerate(zip(want, got, strict=False)):
        for key in sorted((a.keys() | b.keys()) - IGNORE):
            x, y = a.get(key), b.get(key)
            if key in TOLERANCE and isinstance(x, int | float) and isinstance(y, int | float):
                tol_abs, tol_rel = TOLERANCE[key]
                ok = abs(y - x) <= tol_abs + tol_rel * abs(x)
            else:
                ok = x == y
            if not ok:
                out.append(f"fix {n} (t={a.get('t')}): {key} {x!r} -> {y!r}")
    return out


@pytest.mark.parametrize("case", sorted(REGEN.CASES))
def test_replay_matches_the_golden_fixes(case: str) -> None:
    path = REGEN.GOLDEN / f"{case}.jsonl"
    want = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
    got = REGEN.replay(REGEN.CASES[case])
    diffs = differences(want, got)
    assert not diffs, (
        f"{len(diffs)} differences from {path.name} (first 10 below); if the change is meant, "
        "run python tools/regen_golden.py and commit the new file alone:\n" + "\n".join(diffs[:10])
    )


def test_the_comparison_sees_a_moved_fix_and_forgives_float_noise() -> None:
    want = [{"t": 1.0, "mode": 2, "lat": 52.0, "eph": 2.0, "corrector": "whonet"}]
    assert differences(want, [dict(want[0], lat=52.0 + 5e-8, eph=2.0 + 1e-4)]) == []
    moved = differences(want, [dict(want[0], lat=52.000001, corrector="physics")])
    assert moved == [
        "fix 0 (t=1.0): corrector 'whonet' -> 'physics'",
        "fix 0 (t=1.0): lat 52.0 -> 52.000001",
    ]
    assert differences(want, []) == ["1 fixes expected, 0 published"]
