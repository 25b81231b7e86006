"""The filter's cost per GNSS fix: the bank the daemon runs against one filter alone.

The pipeline is run over the drive's frames once with its filter bank's calls recorded
(odometry steps, coasting, displacements, GNSS position, course and speed); then those very
calls are replayed into a fresh bank and into a fresh single first-order filter, timed, the
two interleaved and the best of several rounds kept. So both do the work the daemon's
filter does on this drive, and only the filters are timed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Final

import can

from whonetd.config import Config
from whonetd.core.bank import FilterBank
from whonetd.core.fusion import Filter
from whonetd.run.app import build_pipeline

#: The bank's methods the pipeline drives; each call is recorded with its arguments.
RECORDED: Final = (
    "predict",
    "coast",
    "displace",
    "update_position",
    "update_course",
    "update_speed",
)

Call = tuple[str, tuple[Any, ...], dict[str, Any]]


def record_calls(frames: Sequence[can.Message], config: Config) -> tuple[list[Call], Any]:
    """The filter calls the pipeline makes over ``frames``, and the config the pipeline's bank
    was built from."""
    pipeline = build_pipeline(config)
    bank = pipeline.filter
    calls: list[Call] = []

    def recorder(name: str, method: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            calls.append((name, args, kwargs))
            return method(*args, **kwargs)

        return call

    for name in RECORDED:
        setattr(bank, name, recorder(name, getattr(bank, name)))
    for msg in frames:
        pipeline.feed(msg)
    return calls, bank.base_config


def replay_s(calls: Sequence[Call], make: Callable[[], Any]) -> float:
    """Wall seconds for a fresh filter from ``make`` to take ``calls``."""
    flt = make()
    bound = [(getattr(flt, name), args, kwargs) for name, args, kwargs in calls]
    clock = time.perf_counter
    t0 = clock()
    for method, args, kwargs in bound:
        method(*args, **kwargs)
    return clock() - t0


def filter_cost(frames: Sequence[can.Message], config: Config, rounds: int) -> dict[str, Any]:
    """µs per GNSS fix (all of the filter's work divided by the fixes) of the bank and of
    one first-order filter on the drive's recorded calls, best of ``rounds``."""
    calls, cfg = record_calls(frames, config)
    fixes = sum(name == "update_position" for name, _, _ in calls)
    single_cfg = FilterBank(cfg).members[0].config  # the bank's rough model, alone
    makers: dict[str, Callable[[], Any]] = {
        "bank": lambda: FilterBank(cfg),
        "single": lambda: Filter(single_cfg),
    }
    best = dict.fromkeys(makers, float("inf"))
    for _ in range(max(rounds, 1)):
        for key, make in makers.items():
            best[key] = min(best[key], replay_s(calls, make))
    per_fix = {key: 1e6 * s / fixes if fixes else None for key, s in best.items()}
    bank_us, single_us = per_fix["bank"], per_fix["single"]
    return {
        "calls": len(calls),
        "gnss_fixes": fixes,
        "bank_us_per_fix": bank_us,
        "single_us_per_fix": single_us,
        "ratio_bank_to_single": bank_us / single_us if bank_us and single_us else None,
        "rounds": rounds,
    }
