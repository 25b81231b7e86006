"""Recorded CAN logs as a frame source: every python-can log format, damage counted.

python-can's readers do the parsing. What they lack for a daemon is accounting: a text
reader either skips a bad line silently or stops at it with an exception. Here a text
log's lines pass through :class:`_Lines`, which counts the lines that look like frames;
every such line that yields no message is a damaged line. When a reader stops at an
exception, a fresh reader resumes at the next line with the header replayed, so one bad
line loses one frame. A damaged binary log (.blf, .mf4) stops at the damage, counted.

Timestamps come out as absolute UTC: python-can's ASC reader otherwise makes them
relative, or reads the header date as local time.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, TextIO

import can
from can import Message

from whonetd.errors import LogError

LOG = logging.getLogger(__name__)

TEXT_FORMATS: Final = (".asc", ".log", ".trc", ".csv")
BINARY_FORMATS: Final = (".blf", ".mf4")
FORMATS: Final = TEXT_FORMATS + BINARY_FORMATS

#: Lines that stand for a frame in each text format (others are headers, comments, events).
_FRAME_LINE: Final = {
    ".asc": re.compile(r"^\s*\d+\.\d+\s+(\d+|CANFD)\s"),
    ".log": re.compile(r"^\s*\(\s*\d"),
    ".trc": re.compile(r"^\s*\d+\)?\s+\d"),
    ".csv": re.compile(r"^\s*\d"),
}
#: The ASC reader stops its header scan at this line; replayed on resume so no frame is lost.
_ASC_HEADER_END: Final = "no internal events logged\n"


class _UtcAscReader(can.ASCReader):
    """ASC reader with absolute timestamps and the header date read as UTC."""

    def __init__(self, file: Any) -> None:
        super().__init__(file, relative_timestamp=False)

    @staticmethod
    def _datetime_to_timestamp(datetime_string: str) -> float:
        local = can.ASCReader._datetime_to_timestamp(datetime_string)
        return datetime.fromtimestamp(local).replace(tzinfo=UTC).timestamp()


class _Lines:
    """The text a reader iterates: counts frame-like lines, remembers the header."""

    def __init__(self, file: TextIO, frame_line: re.Pattern[str]) -> None:
        self._file = file
        self._frame_line = frame_line
        self.header: list[str] = []
        self._in_header = True
        self._replay: list[str] = []
        self.frame_lines = 0

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._replay:
            return self._replay.pop(0)
        line = self._file.readline()
        if not line:
            raise StopIteration
        if self._frame_line.match(line):
            self._in_header = False
            self.frame_lines += 1
        elif self._in_header:
            self.header.append(line)
        return line

    def replay_header(self, extra: list[str]) -> None:
        """Make the next lines the header again (for a resumed reader), then the rest."""
        self._replay = [*self.header, *extra]

    def close(self) -> None:
        """Readers call this when they finish; the owner closes the real file."""


class LogFrames:
    """Iterate the frames of a CAN log; ``damaged`` counts what could not be read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.suffix = path.suffix.lower()
        if self.suffix not in FORMATS:
            raise LogError(
                f"{path}: unsupported log format {path.suffix!r} "
                f"(expected one of {', '.join(FORMATS)})"
            )
        if not path.is_file():
            raise LogError(f"{path}: no such log file")
        if self.suffix == ".mf4":
            try:
                import asammdf  # noqa: F401 - only probing that the extra is installed
            except ImportError:
                raise LogError(
                    f"{path}: reading .mf4 needs the mf4 extra: pip install 'whonetd[mf4]'"
                ) from None
        try:
            with path.open("rb") as probe:
                probe.read(1)
        except OSError as err:
            raise LogError(f"{path}: cannot open log: {err.strerror or err}") from None
        self.damaged = 0
        self.frames = 0

    def __iter__(self) -> Iterator[Message]:
        if self.suffix in TEXT_FORMATS:
            yield from self._text()
        else:
            yield from self._binary()

    def _text(self) -> Iterator[Message]:
        make: Callable[[Any], Any] = {
            ".asc": _UtcAscReader,
            ".log": can.CanutilsLogReader,
            ".trc": can.TRCReader,
            ".csv": can.CSVReader,
        }[self.suffix]
        with self.path.open("r", encoding="utf-8", errors="replace", newline=None) as file:
            lines = _Lines(file, _FRAME_LINE[self.suffix])
            yielded = 0
            stuck_at: tuple[int, int] | None = None
            while True:
                try:
                    for msg in make(lines):
                        yielded += 1
                        self.frames += 1
                        yield msg
                    break
                except Exception as err:  # noqa: BLE001 - readers raise anything on bad lines
                    LOG.debug("%s: damaged line: %s", self.path, err)
                    if stuck_at == (lines.frame_lines, yielded):
                        break  # the header itself is unreadable: nothing more to gain
                    stuck_at = (lines.frame_lines, yielded)
                    extra = [_ASC_HEADER_END] if self.suffix == ".asc" else []
                    lines.replay_header(extra)
            self.damaged += max(0, lines.frame_lines - yielded)

    def _binary(self) -> Iterator[Message]:
        try:
            reader = can.LogReader(self.path)
        except Exception as err:  # noqa: BLE001 - a reader that cannot start: a bad file
            raise LogError(f"{self.path}: cannot read log: {err}") from None
        try:
            for msg in reader:
                self.frames += 1
                yield msg
        except Exception as err:  # noqa: BLE001 - damage in a binary log ends it
            self.damaged += 1
            LOG.warning("%s: log damaged after %d frames: %s", self.path, self.frames, err)
        finally:
            reader.stop()


class Pacer:
    """Holds frames back to their recorded pace (``speed`` times faster), with an injected
    clock; the replay equivalent of python-can's MessageSync, with a speed factor."""

    def __init__(self, speed: float, clock: Callable[[], float]) -> None:
        self.speed = speed
        self._clock = clock
        self._start_wall: float | None = None
        self._start_log = 0.0

    def delay(self, t_log: float) -> float:
        """Seconds to wait before the frame stamped ``t_log`` is due (0 when late)."""
        now = self._clock()
        if self._start_wall is None:
            self._start_wall, self._start_log = now, t_log
            return 0.0
        due = self._start_wall + (t_log - self._start_log) / self.speed
        return max(0.0, due - now)
