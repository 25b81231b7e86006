"""Recorded CAN logs as a frame source: every python-can log format, damage counted.

python-can's readers do the parsing. What they lack for a daemon is accounting: a text
reader either skips a bad line silently or stops at it with an exception. Here a text
log's lines pass through :class:`_Lines`, which counts the lines that look like frames;
every such line that yields no message is a damaged line, and so is any other line a
reader stops at. When a reader stops, a fresh reader resumes at the next line with the
header replayed, so a run of bad lines loses only those lines, each counted. A damaged
binary log (.blf, .mf4) stops at the damage, counted; a .blf shorter than its header says
counts the objects it promised and did not deliver.

The fast path: given the frame IDs to keep, :class:`_Lines` drops a line before any
reader sees it when the line is a well-formed frame of another ID (a strict pattern per
format that only matches lines python-can reads without fault). So no ``can.Message`` is
built for the traffic the decoder would drop, python-can still parses every kept line, and
the damaged count is the one of a full parse: a doubtful line always goes to python-can.

Timestamps come out as absolute UTC: python-can's ASC reader otherwise makes them
relative, or reads the header date as local time.
"""

from __future__ import annotations

import logging
import re
from collections import deque
from collections.abc import Callable, Collection, Iterator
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

#: Text read at once in the fast path, then stripped of the dropped lines in one pass.
BLOCK_CHARS: Final = 1 << 20
_HEX2: Final = r"[0-9A-Fa-f]{1,2}"


def _not_kept(keep: Collection[tuple[int, bool]], std: str, ext: str) -> str:
    """Negative lookaheads that refuse the IDs in ``keep`` (``std``/``ext`` format an ID as
    it is written in the log, followed by what must come after it)."""
    out = ""
    for extended, spell in ((False, std), (True, ext)):
        ids = sorted(i for i, e in keep if e is extended)
        if ids:
            out += "(?!(?i:" + "|".join(spell.format(i) for i in ids) + "))"
    return out


def _drop_pattern(
    suffix: str, keep: Collection[tuple[int, bool]], header: list[str]
) -> re.Pattern[str] | None:
    """A pattern matching (with the newline before it) exactly the well-formed classic data
    frames of IDs outside ``keep`` that python-can reads without fault; None where no line
    may be dropped.

    Only lines that python-can would turn into a message are matched, so a line with any
    fault still reaches the reader and is counted as in a full parse. The lookaheads refuse
    the kept IDs (in any case, with leading zeros); refusing more than needed only keeps a
    line, never miscounts. Fields are taken as separated by spaces (as python-can, Vector
    and candump write them): a line with tabs is kept, and python-can reads it.
    """
    if suffix == ".asc":
        text = "".join(header)
        if re.search(r"^\s*base\s+dec\b", text, re.IGNORECASE | re.MULTILINE):
            return None  # decimal IDs and bytes: keep every line
        not_kept = _not_kept(keep, r"0*{:X}[ ]", r"0*{:X}x[ ]")
        body = (
            r"[ ]*\d+\.\d+[ ]+\d+[ ]+" + not_kept + r"[0-9A-Fa-f]{1,8}x?[ ]+[RT]x"
            r"[ ]+d[ ]+(?:0|"
            + "|".join(f"{n}(?:[ ]+{_HEX2}){{{n}}}" for n in range(1, 9))
            + r")(?:[ ][^\n]*)?"
        )
    elif suffix == ".log":
        # python-can tells extended IDs by their length and finds the direction only after
        # exactly one space
        not_kept = _not_kept(keep, "{:03X}#", "{:08X}#")
        body = (
            r"[ ]*\(\d+\.\d+\)[ ]+\S+[ ]+" + not_kept + r"(?:[0-9A-Fa-f]{3}|[01][0-9A-Fa-f]"
            r"{7})#(?:[0-9A-Fa-f]{2}){0,8}(?: [RTrt])?[ ]*"
        )
    elif suffix == ".csv":
        not_kept = _not_kept(keep, "0*{:X},0,", "0*{:X},1,")
        body = (
            r"\d+(?:\.\d+)?,0x" + not_kept + r"[0-9A-Fa-f]{1,8},[01],0,0,\d,"
            r"(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?"
        )
    elif suffix == ".trc":
        columns = _trc_columns(header)
        if columns is None:
            return None
        not_kept = _not_kept(keep, r"0*{:X}[ ]", r"0*{:X}[ ]")
        token = {
            "N": r"\d+",
            "O": r"\d+\.\d+",
            "T": r"DT",
            "B": r"\d+",
            "I": not_kept + r"[0-9A-Fa-f]{1,8}",
            "d": r"(?:Rx|Tx)",
        }
        # python-can reads the data column (bytearray.fromhex) only for a DLC above 0, and
        # then it must be there
        pairs = r"(?:[0-9A-Fa-f]{2}[ ]*)"
        body = (
            r"[ ]*"
            + r"[ ]+".join(token.get(name, r"\S+") for name in columns[:-2])
            + rf"[ ]+(?:0(?:[ ]+{pairs}{{0,8}})?|[1-8][ ]+{pairs}{{1,8}})[ ]*"
        )
    else:
        return None
    # "\n" first: the search skips to line starts at C speed; a match takes the newline
    # before the line and leaves the line's own, so the text stays whole
    return re.compile(r"\n" + body + r"(?=\n|\Z)")


def _trc_columns(header: list[str]) -> list[str] | None:
    """The ``$COLUMNS`` of a TRC 2.x header that the fast path handles (DLC then data last)."""
    text = "".join(header)
    if not re.search(r"^;\$FILEVERSION=2\.[01]\s*$", text, re.MULTILINE):
        return None
    if not re.search(r"^;\$STARTTIME=\d+(\.\d+)?\s*$", text, re.MULTILINE):
        return None
    found = re.search(r"^;\$COLUMNS=([A-Za-z,]+)\s*$", text, re.MULTILINE)
    if found is None:
        return None
    names = found.group(1).split(",")
    if not {"O", "T", "I", "d"} <= set(names) or names[-2:] != ["L", "D"] or "l" in names:
        return None
    return names


class _UtcAscReader(can.ASCReader):
    """ASC reader with absolute timestamps and the header date read as UTC."""

    def __init__(self, file: Any) -> None:
        super().__init__(file, relative_timestamp=False)

    @staticmethod
    def _datetime_to_timestamp(datetime_string: str) -> float:
        local = can.ASCReader._datetime_to_timestamp(datetime_string)
        return datetime.fromtimestamp(local).replace(tzinfo=UTC).timestamp()


class _Lines:
    """The text a reader iterates: counts frame-like lines, remembers the header, and drops
    well-formed frames of IDs outside ``keep`` (``None`` keeps every line).

    The header is read line by line; from the first frame line on, the text is read in
    blocks and the dropped lines are cut out of a block by one pattern (in C, so a dropped
    frame costs far less than python-can's parse of it would).
    """

    def __init__(
        self,
        file: TextIO,
        suffix: str,
        keep: Collection[tuple[int, bool]] | None,
    ) -> None:
        self._file = file
        self._suffix = suffix
        self._frame_line = _FRAME_LINE[suffix]
        self._keep = None if keep is None else frozenset(keep)
        self._drop: re.Pattern[str] | None = None
        self.header: list[str] = []
        self._in_header = True
        self._replay: deque[str] = deque()
        self._pending: deque[str] = deque()
        self.handed = 0  # file lines handed to readers
        self.frame_lines = 0  # lines that stand for a frame (dropped ones included)
        self.dropped = 0  # well-formed frames of another ID, never handed to a reader
        self.last_was_frame = False  # the last line handed out was a counted frame line

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._replay:
            self.last_was_frame = False
            return self._replay.popleft()
        pending = self._pending
        if not pending:
            if self._in_header:
                line = self._file.readline()
                if not line:
                    raise StopIteration
                pending.append(line)
            elif not self._read_block():
                raise StopIteration
        line = pending.popleft()
        self.handed += 1
        if self._frame_line.match(line):
            self.frame_lines += 1
            self.last_was_frame = True
            if self._in_header:
                self._end_header()
        else:
            self.last_was_frame = False
            if self._in_header:
                self._header_line(line)
        return line

    def _read_block(self) -> bool:
        """Read the next block of lines into the pending queue, dropped lines cut out."""
        block = self._file.readlines(BLOCK_CHARS)
        if not block:
            return False
        if self._drop is None:
            self._pending.extend(block)
            return True
        kept, dropped = self._drop.subn("", "\n" + "".join(block))
        kept = kept[1:]
        self.dropped += dropped
        self.frame_lines += dropped
        # split at newlines only, as the file's readline does (str.splitlines would also
        # split at form feeds, separators and the like inside a damaged line)
        lines = kept.split("\n")
        last = lines.pop()
        self._pending.extend(line + "\n" for line in lines)
        if last:
            self._pending.append(last)
        return True

    def _header_line(self, line: str) -> None:
        """Keep what a resumed reader needs to see again (per format)."""
        if self._suffix == ".log":
            return  # candump logs have no header
        if self._suffix == ".csv" and self.header:
            return  # the reader skips exactly one header line
        self.header.append(line)

    def _end_header(self) -> None:
        self._in_header = False
        if self._keep is not None:
            self._drop = _drop_pattern(self._suffix, self._keep, self.header)

    def replay_header(self, extra: list[str]) -> None:
        """Make the next lines the header again (for a resumed reader), then the rest."""
        self._replay = deque([*self.header, *extra])

    def drain(self) -> None:
        """Read (and count) the rest of the file without a reader."""
        self._replay.clear()
        for _line in self:
            pass

    def close(self) -> None:
        """Readers call this when they finish; the owner closes the real file."""


class LogFrames:
    """Iterate the frames of a CAN log; ``damaged`` counts what could not be read.

    With ``keep`` (the decoder's mapped ``(ID, extended)`` pairs), text logs skip the frames
    of other IDs before a message is built: ``dropped`` counts them. ``frames`` counts every
    frame read, dropped ones included, so it is the same number as without ``keep``.
    With ``channel`` (named as the log writes it, see :meth:`channel_name`) only that
    channel's frames come out: ``off_channel`` counts the others, ``channels`` names theirs.
    """

    def __init__(
        self,
        path: Path,
        keep: Collection[tuple[int, bool]] | None = None,
        *,
        channel: str | None = None,
    ) -> None:
        self.path = path
        self.keep = keep
        self.channel = channel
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
        self.dropped = 0
        self.off_channel = 0
        self.channels: set[str] = set()

    def channel_name(self, channel: object) -> str:
        """A frame's channel as the log itself writes it ("" for none): python-can numbers
        an ASC or BLF file's channels from 0, where the file (and CANalyzer) counts from 1."""
        if channel is None:
            return ""
        if self.suffix in (".asc", ".blf") and isinstance(channel, int):
            return str(channel + 1)
        return str(channel)

    def __iter__(self) -> Iterator[Message]:
        frames = self._text() if self.suffix in TEXT_FORMATS else self._binary()
        if self.channel is None:
            yield from frames
            return
        for msg in frames:
            name = self.channel_name(msg.channel)
            if name == self.channel:
                yield msg
            else:
                self.channels.add(name)
                self.off_channel += 1

    def _text(self) -> Iterator[Message]:
        make: Callable[[Any], Any] = {
            ".asc": _UtcAscReader,
            ".log": can.CanutilsLogReader,
            ".trc": can.TRCReader,
            ".csv": can.CSVReader,
        }[self.suffix]
        with self.path.open("r", encoding="utf-8", errors="replace", newline=None) as file:
            lines = _Lines(file, self.suffix, self.keep)
            yielded = 0
            stopped_by = 0  # lines that made a reader stop and stand for no frame
            stuck_at = -1
            try:
                while True:
                    try:
                        for msg in make(lines):
                            yielded += 1
                            self.dropped = lines.dropped
                            self.frames = yielded + lines.dropped
                            yield msg
                        break
                    except Exception as err:  # noqa: BLE001 - readers raise anything on bad lines
                        LOG.debug("%s: damaged line after %d: %s", self.path, lines.handed, err)
                        if stuck_at == lines.handed:
                            # the header itself cannot be read: count the rest, read none
                            lines.drain()
                            break
                        stuck_at = lines.handed
                        if not lines.last_was_frame:
                            stopped_by += 1
                        extra = [_ASC_HEADER_END] if self.suffix == ".asc" else []
                        lines.replay_header(extra)
            finally:
                self.frames = yielded + lines.dropped
                self.dropped = lines.dropped
                self.damaged += max(0, lines.frame_lines - yielded - lines.dropped) + stopped_by

    def _binary(self) -> Iterator[Message]:
        try:
            reader = can.LogReader(self.path)
        except Exception as err:  # noqa: BLE001 - a reader that cannot start: a bad file
            raise LogError(f"{self.path}: cannot read log: {err}") from None
        try:
            for msg in reader:
                self.frames += 1
                yield msg
            self.damaged += _blf_shortfall(self.path, reader, self.frames)
        except Exception as err:  # noqa: BLE001 - damage in a binary log ends it
            self.damaged += 1
            LOG.warning("%s: log damaged after %d frames: %s", self.path, self.frames, err)
        finally:
            reader.stop()


def channel_conflict(
    message: str, kept: object, other: object, name: Callable[[object], str], advice: str
) -> str:
    """What to tell of a mapped message whose ID comes on two channels (``name`` spells a
    channel as the user knows it, ``advice`` says how to choose one)."""
    return (
        f"{message} frames come on channel {name(kept)} and on channel {name(other)}: only "
        f"channel {name(kept)}'s are read ({advice})"
    )


def _blf_shortfall(path: Path, reader: Any, frames: int) -> int:
    """Objects a .blf header promises beyond the ones read, when the file is cut short.

    python-can's BLF reader ends quietly at a truncated container; the header's file size
    tells that the file was cut, and its object count how many objects were lost.
    """
    if not isinstance(reader, can.BLFReader):
        return 0
    promised_size = int(getattr(reader, "file_size", 0) or 0)
    actual_size = path.stat().st_size
    if promised_size <= actual_size:
        return 0
    promised = int(getattr(reader, "object_count", 0) or 0)
    lost = max(1, promised - frames)
    LOG.warning(
        "%s: log cut short: %d of %d bytes, %d objects not read",
        path,
        actual_size,
        promised_size,
        lost,
    )
    return lost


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
