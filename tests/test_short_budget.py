"""tools/short_budget.py: its floors' arithmetic, and one short drive's runs end to end.

The budget itself (48 drives, three runs each) is a study, not a test.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest
from helpers import tool


@pytest.fixture(scope="module")
def budget() -> ModuleType:
    """tools/short_budget.py as a module."""
    return tool("short_budget")


def _run(key: np.ndarray, residual: np.ndarray) -> dict:
    zeros = np.zeros((len(key), 40))
    return {"key": key, "residual": residual, "features": zeros, "gnss_residual": residual}


def test_a_floor_is_what_the_other_effects_leave(budget: ModuleType) -> None:
    """With all effects the residual is texture plus a learnable part; a correction exact on
    all but the texture leaves the texture, and its ratios say so."""
    n = 3 * budget.SEQUENCE_S
    key = np.arange(n) * 10
    texture = np.where(np.arange(n) % 2 == 0, 0.01, -0.01)
    learnable = np.where(np.arange(n) < budget.SEQUENCE_S, 0.09, 0.03)
    done = {
        ("motorway", 1, "all"): _run(key, texture + learnable),
        ("motorway", 1, "texture"): _run(key, learnable),
        ("motorway", 1, "texture+sensors"): _run(key, 0.5 * learnable),
    }
    row = budget.summarise(done, ["motorway"], [1])["scenarios"]["motorway"]
    s = budget.SEQUENCE_S
    assert row["sequences"] == 3
    assert row["all"]["max"] == pytest.approx(s * 0.09 + s * 0.0)  # 0.10 and 0.08 alternate
    assert row["blind to texture"]["max"] == pytest.approx(s * 0.01)
    assert row["blind to texture"]["max_ratio"] == pytest.approx(0.01 / 0.09)
    left = np.abs(texture + 0.5 * learnable)[:s].sum()
    assert row["blind to texture and sensors"]["max"] == pytest.approx(left)
    assert "| motorway | 3 |" in budget.markdown({"scenarios": {"motorway": row}})


def test_one_short_drive_end_to_end(budget: ModuleType) -> None:
    """The simulator's runs differ only in the effect switched off: hard braking's 10 s
    residual is its slip, which a correction blind to the texture alone could remove."""
    done = budget.simulate_runs(["hard_brake"], [1], 40.0, 1)
    row = budget.summarise(done, ["hard_brake"], [1])["scenarios"]["hard_brake"]
    assert row["sequences"] == 3
    assert row["all"]["max"] > 1.0  # metres of slip in 10 s of braking
    assert 0.0 < row["blind to texture"]["max_ratio"] < 0.2
