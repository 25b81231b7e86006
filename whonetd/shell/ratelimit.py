"""Rate-limited logging: the first occurrence of a kind of message, then at most one per interval.

A daemon that survives bad input (damaged frames, hostile clients, a flapping bus) must
say so without flooding the journal. Each message *key* is logged the first time it is
seen; later ones within ``interval_s`` are counted and suppressed, and the next one
logged after the interval carries ``(N similar suppressed)``. The clock is injectable
so tests do not sleep.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

DEFAULT_INTERVAL_S: Final = 10.0


@dataclass
class _KeyState:
    """When a key was last logged (clock seconds) and how many were suppressed since."""

    last_s: float
    suppressed: int = 0


class RateLimitedLogger:
    """Wraps a :class:`logging.Logger`; logs each key at most once per ``interval_s`` seconds."""

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = DEFAULT_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Log through ``logger``; ``clock`` returns seconds (monotonic by default)."""
        if interval_s < 0:
            raise ValueError(f"interval_s must be >= 0, got {interval_s}")
        self.logger = logger
        self.interval_s = interval_s
        self._clock = clock
        self._keys: dict[str, _KeyState] = {}

    def log(self, key: str, level: int, msg: str, *args: object) -> bool:
        """Log ``msg % args`` at ``level`` unless ``key`` was logged less than ``interval_s`` ago.

        :return: True if the message was emitted, False if it was counted and suppressed.
        """
        now = self._clock()
        state = self._keys.get(key)
        if state is not None and now - state.last_s < self.interval_s:
            state.suppressed += 1
            return False
        suppressed = 0 if state is None else state.suppressed
        self._keys[key] = _KeyState(last_s=now)
        if not self.logger.isEnabledFor(level):
            return True
        if suppressed:
            self.logger.log(level, msg + " (%d similar suppressed)", *args, suppressed)
        else:
            self.logger.log(level, msg, *args)
        return True

    def debug(self, key: str, msg: str, *args: object) -> bool:
        """:meth:`log` at DEBUG."""
        return self.log(key, logging.DEBUG, msg, *args)

    def info(self, key: str, msg: str, *args: object) -> bool:
        """:meth:`log` at INFO."""
        return self.log(key, logging.INFO, msg, *args)

    def warning(self, key: str, msg: str, *args: object) -> bool:
        """:meth:`log` at WARNING."""
        return self.log(key, logging.WARNING, msg, *args)

    def error(self, key: str, msg: str, *args: object) -> bool:
        """:meth:`log` at ERROR."""
        return self.log(key, logging.ERROR, msg, *args)

    def suppressed(self, key: str) -> int:
        """How many messages of ``key`` were suppressed since it was last logged."""
        state = self._keys.get(key)
        return 0 if state is None else state.suppressed


class OncePerMessage(logging.Filter):
    """Passes each distinct message once: a batch tool that loads the same DBC for every
    log (whonet-train, whonet-eval) says what it found in it once, not once a log."""

    def __init__(self) -> None:
        super().__init__()
        self._seen: set[tuple[str, int, str]] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        """True the first time this logger, level and message are seen."""
        key = (record.name, record.levelno, record.getMessage())
        if key in self._seen:
            return False
        self._seen.add(key)
        return True


def log_each_message_once() -> None:
    """Install :class:`OncePerMessage` on the root logger's handlers (after basicConfig)."""
    for handler in logging.getLogger().handlers:
        handler.addFilter(OncePerMessage())
