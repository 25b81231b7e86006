"""Capped exponential backoff between reconnection attempts: the bus, gpsd and NMEA share it."""

from __future__ import annotations

from typing import Final

BACKOFF_INITIAL_S: Final = 0.5  # s, first delay after a failure
BACKOFF_MAX_S: Final = 30.0  # s, longest delay


class Backoff:
    """Capped exponential delays between reconnection attempts, in seconds."""

    def __init__(self, initial_s: float = BACKOFF_INITIAL_S, max_s: float = BACKOFF_MAX_S) -> None:
        """Start at ``initial_s``, double on every failure, never exceed ``max_s``."""
        self.initial_s = initial_s
        self.max_s = max_s
        self._next_s = initial_s

    def next(self) -> float:
        """Delay before the next attempt (s); the one after it is twice as long, capped."""
        delay = self._next_s
        self._next_s = min(self._next_s * 2.0, self.max_s)
        return delay

    def reset(self) -> None:
        """Back to the initial delay after a success."""
        self._next_s = self.initial_s
