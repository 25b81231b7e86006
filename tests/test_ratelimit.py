"""Rate-limited logging with an injected clock."""

from __future__ import annotations

import logging

import pytest

from whonetd.shell.ratelimit import OncePerMessage, RateLimitedLogger


class Clock:
    """A settable clock in seconds."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_first_then_once_per_interval_with_suppressed_count(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = Clock()
    rlog = RateLimitedLogger(logging.getLogger("test.rl"), interval_s=10.0, clock=clock)
    with caplog.at_level(logging.INFO, logger="test.rl"):
        assert rlog.warning("bad-frame", "bad frame %#x", 0x123)
        clock.now += 1
        assert not rlog.warning("bad-frame", "bad frame %#x", 0x124)
        assert not rlog.warning("bad-frame", "bad frame %#x", 0x125)
        assert rlog.suppressed("bad-frame") == 2
        assert rlog.info("other", "another kind")  # keys are independent
        clock.now += 9.5
        assert rlog.warning("bad-frame", "bad frame %#x", 0x126)
        assert rlog.suppressed("bad-frame") == 0
        clock.now += 10
        assert rlog.warning("bad-frame", "bad frame %#x", 0x127)
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        ("WARNING", "bad frame 0x123"),
        ("INFO", "another kind"),
        ("WARNING", "bad frame 0x126 (2 similar suppressed)"),
        ("WARNING", "bad frame 0x127"),
    ]


def test_negative_interval_is_refused() -> None:
    with pytest.raises(ValueError):
        RateLimitedLogger(logging.getLogger("test.rl"), interval_s=-1)


def test_once_per_message_passes_each_distinct_message_once() -> None:
    """The batch tools' filter: the same warning for every log is said once; another
    message, or the same text at another level, still passes."""
    seen: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(f"{record.levelname} {record.getMessage()}")

    logger = logging.getLogger("test.once")
    logger.propagate = False
    handler = Collect()
    handler.addFilter(OncePerMessage())
    logger.addHandler(handler)
    try:
        for _ in range(3):
            logger.warning("%s: loaded without strict checks", "car.dbc")
        logger.warning("%s: loaded without strict checks", "other.dbc")
        logger.error("%s: loaded without strict checks", "car.dbc")
    finally:
        logger.removeHandler(handler)
    assert seen == [
        "WARNING car.dbc: loaded without strict checks",
        "WARNING other.dbc: loaded without strict checks",
        "ERROR car.dbc: loaded without strict checks",
    ]
