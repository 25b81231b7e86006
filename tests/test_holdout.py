"""whonet-train's held-out replays (whonetd.learn.holdout): the filter alone is replayed once
per log, and every candidate model after the first reuses its fixes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from whonetd.config import load_config, packaged_config_path
from whonetd.core.model import PhysicsOnly
from whonetd.learn import holdout
from whonetd.sim import simulate, write_drive


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """A 4-minute simulated country drive with its truth beside it."""
    log, _ = write_drive(simulate("country", 240.0, 3), tmp_path_factory.mktemp("ho") / "d.asc")
    return log


def test_the_filter_fixes_of_one_replay_stand_in_for_the_next(drive):
    config = load_config(packaged_config_path())
    truth = holdout.truth_reference(drive.with_suffix(".csv"))
    outages = holdout.windows(240.0, 40.0, 60.0, 40.0)
    assert len(outages) == 2
    first, kind, fixes = holdout.replay_windows(drive, config, PhysicsOnly(), outages, truth)
    assert kind == "truth" and len(first) == 2 and set(fixes) == {0, 1}
    again, _, same = holdout.replay_windows(drive, config, PhysicsOnly(), outages, truth, fixes)
    assert again == first and same == fixes
    # the given fixes are what the filter alone is scored on: it is not replayed
    moved = {k: dataclasses.replace(f, lat=f.lat + 1e-4) for k, f in fixes.items()}
    shifted, _, _ = holdout.replay_windows(drive, config, PhysicsOnly(), outages, truth, moved)
    for a, b in zip(first, shifted, strict=True):
        assert b.end_error_2d_m["model"] == a.end_error_2d_m["model"]
        assert b.end_error_2d_m["filter"] != a.end_error_2d_m["filter"]
