"""Recording the drive as self-contained training logs: rotating BLF files with GNSS inside.

Each file holds the frames the pipeline decodes (every frame with ``all_frames``) and, when
GNSS comes from beside the bus (gpsd, NMEA), every fix the pipeline was fed, encoded as the
reference layout's ``GNSS_STATUS`` + ``GNSS_POSITION`` frames stamped with the fix's time on
the frames' clock. GNSS carried on CAN needs no encoding: its frames are mapped frames and are
recorded as they came. So ``whonetd --replay FILE`` (or ``whonet-train``) with the same config
sees the same frames and the same fixes in the same order (:func:`replay_config` maps the
reference GNSS frames when the config's GNSS is not on CAN).

Files are named after their first frame's UTC time (``whonetd-20261215T101500Z.blf``), rotate
at a size or an age of frame time (and when the clock is set back), are mode 0640 (they are a
location history), and the oldest are deleted once the directory passes the budget. Trouble
with the disk (full, unwritable, gone) stops recording, never the daemon: the error shows in
:meth:`Recorder.status` and a new file is tried a minute of frame time later.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import queue
import threading
from collections.abc import Callable, Iterable
from dataclasses import replace
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any, BinaryIO, Final

import can
import cantools
from can import Message

from whonetd.config import Config, RecordConfig
from whonetd.core.samples import GnssFix
from whonetd.core.signals import can_database
from whonetd.errors import ConfigError

LOG = logging.getLogger(__name__)

PREFIX: Final = "whonetd-"
SUFFIX: Final = ".blf"
MB: Final = 1_000_000
#: After a disk error, a new file is tried this long after, in frame time (s).
RETRY_S: Final = 60.0
#: A frame stamped this much before the previous one means the clock was set back (s);
#: BLF stores offsets from the file's start, so a new file begins.
CLOCK_STEP_S: Final = 1.0
#: BLF compresses frames in containers of this many bytes; a power cut loses at most one.
CONTAINER_BYTES: Final = 64 * 1024
#: The budget is checked this often while a file grows (s of frame time).
BUDGET_CHECK_S: Final = 60.0
#: The reference layout's GNSS roles, as the recorder writes them.
REFERENCE_GNSS: Final = {
    "gnss_lat": ("GNSS_POSITION", "LATITUDE"),
    "gnss_lon": ("GNSS_POSITION", "LONGITUDE"),
    "gnss_fix": ("GNSS_STATUS", "FIX_TYPE"),
    "gnss_hdop": ("GNSS_STATUS", "HDOP"),
    "gnss_speed": ("GNSS_STATUS", "SPEED"),
    "gnss_course": ("GNSS_STATUS", "COURSE"),
}
#: Written for a fix without a course: every raw bit set, outside COURSE's DBC range, so a
#: replay skips it (counted invalid, with the reason ``not_available:gnss_course``).
NO_COURSE: Final = 655.35
#: Thread queue length (frames) between the event loop and the writer thread.
QUEUE_FRAMES: Final = 20_000


def reference_dbc() -> Path:
    """The packaged reference DBC (dbc/whonet.dbc), whose GNSS frames the recorder writes."""
    return Path(str(resources.files("whonetd") / "data" / "dbc" / "whonet.dbc"))


def replay_config(config: Config) -> Config:
    """The config a replay reads a log with: only GNSS carried in the log is used.

    With ``[gnss] source = "can"`` that is the config's own mapping. Otherwise (gpsd, NMEA,
    none) the log's GNSS is what the recorder wrote: the reference layout's frames, mapped
    through the packaged DBC in place of any CAN GNSS roles.
    """
    if config.gnss.source == "can":
        return config
    config = config.without_can_gnss()
    dbc = config.can.dbc
    ref = reference_dbc().resolve()
    if ref not in {path.resolve() for path in dbc}:
        dbc = (*dbc, ref)
    return config.with_changes(
        signals={**config.signals, **REFERENCE_GNSS}, can=replace(config.can, dbc=dbc)
    )


def default_record_dir(config: RecordConfig, env: dict[str, str] | os._Environ[str]) -> Path:
    """Where ``--record`` without a DIR records: ``[record] dir``, else $STATE_DIRECTORY/record.

    :raises ConfigError: neither is set.
    """
    if config.dir is not None:
        return config.dir
    state_dir = env.get("STATE_DIRECTORY", "").split(":")[0]
    if state_dir:
        return Path(state_dir) / "record"
    raise ConfigError(
        "command line: --record: give a DIR (no [record] dir in the config and no "
        "$STATE_DIRECTORY from systemd)"
    )


class GnssEncoder:
    """GNSS fixes as the reference layout's GNSS_STATUS and GNSS_POSITION frames (cantools)."""

    def __init__(self) -> None:
        path = reference_dbc()
        db = can_database(cantools.database.load_file(str(path)), path)
        self._position = db.get_message_by_name("GNSS_POSITION")
        self._status = db.get_message_by_name("GNSS_STATUS")

    @property
    def frame_ids(self) -> tuple[int, int]:
        """The two arbitration IDs written (standard frames)."""
        return (self._status.frame_id, self._position.frame_id)

    def frames(self, fix: GnssFix) -> tuple[Message, Message]:
        """Status first, then position, both at ``fix.t``: the decoder pairs them back.

        HDOP and speed are clamped to their DBC ranges; a missing HDOP is written as 0
        (the filter's default applies, as for a missing one); a fix without course or
        speed gets its course as "not available", so a replay fuses its position only.
        """
        has_course = fix.course_deg is not None and fix.speed_mps is not None
        status = self._status.encode(
            {
                "FIX_TYPE": max(0, min(7, int(fix.fix_type))),
                "NUM_SATS": 0,
                "HDOP": _clamp(fix.hdop or 0.0, 0.0, 25.5),
                "SPEED": _clamp(fix.speed_mps or 0.0, 0.0, 655.35),
                "COURSE": (fix.course_deg or 0.0) % 360.0 if has_course else NO_COURSE,
            },
            strict=False,
        )
        position = self._position.encode({"LATITUDE": fix.lat, "LONGITUDE": fix.lon}, strict=False)
        return (
            Message(
                timestamp=fix.t,
                arbitration_id=self._status.frame_id,
                is_extended_id=False,
                data=status,
                dlc=len(status),
            ),
            Message(
                timestamp=fix.t,
                arbitration_id=self._position.frame_id,
                is_extended_id=False,
                data=position,
                dlc=len(position),
            ),
        )


def _blf_channel(msg: Message) -> Message:
    """The frame as BLF can hold it: a channel name without a small number (a virtual bus's
    "car-1765533600") is dropped, so the file's default channel 1 is written."""
    channel = can.util.channel2int(msg.channel)
    if msg.channel is None or (channel is not None and 0 <= channel < 0xFFFF):
        return msg
    frame = copy.copy(msg)
    frame.channel = None
    return frame


def _clamp(value: float, lo: float, hi: float) -> float:
    return max(lo, min(hi, float(value)))


def open_private(path: Path) -> BinaryIO:
    """A new file, mode 0640 whatever the umask (recordings are a location history)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o640)
    try:
        os.fchmod(fd, 0o640)
    except OSError:
        os.close(fd)
        raise
    return os.fdopen(fd, "wb+")


class _BlfFile(can.BLFWriter):
    """python-can's BLF writer that keeps the file header current after every container, so
    a file cut short by a power loss still carries its start time and object count."""

    def _flush(self) -> None:
        super()._flush()
        file = self.file
        if file is None or file.closed or not file.seekable() or self.start_timestamp is None:
            return
        end = file.tell()
        file.seek(0)
        self._write_header(end)
        file.seek(end)


class Recorder:
    """Writes frames and GNSS fixes into rotating BLF files in one directory.

    Never raises on I/O trouble: an error stops recording (``state`` "stopped", ``error``
    set) until a new file is tried :data:`RETRY_S` of frame time later.

    :param settings: ``[record]`` (dir, all_frames, file_mb, file_s, budget_mb).
    :param frame_ids: (arbitration ID, extended) of the mapped frames, recorded unless
        ``all_frames``.
    :param gnss: whether :meth:`gnss` writes fixes (True where GNSS comes from beside the bus).
    :param opener: opens a new file for writing (default: mode 0640, never overwriting).
    """

    def __init__(
        self,
        settings: RecordConfig,
        frame_ids: Iterable[tuple[int, bool]],
        *,
        gnss: bool,
        opener: Callable[[Path], BinaryIO] = open_private,
    ) -> None:
        assert settings.dir is not None
        self.directory = settings.dir
        self.all_frames = settings.all_frames
        self.file_bytes = int(settings.file_mb * MB)
        self.file_s = settings.file_s
        self.budget_bytes = int(settings.budget_mb * MB)
        self._mapped = set(frame_ids)
        self._encoder = GnssEncoder() if gnss else None
        if self._encoder is not None and not self.all_frames:
            clash = self._mapped & {(i, False) for i in self._encoder.frame_ids}
            if clash:
                ids = ", ".join(f"0x{i:X}" for i, _ in sorted(clash))
                raise ConfigError(
                    f"[record]: the mapped frames use {ids}, which recordings need for "
                    "the reference layout's GNSS_STATUS/GNSS_POSITION"
                )
        self._open = opener
        self._writer: _BlfFile | None = None
        self._path: Path | None = None
        self._file_t0 = 0.0
        self._last_t: float | None = None
        self._budget_t = 0.0
        self._retry_t: float | None = None
        self.error: str | None = None
        self.frames = 0
        self.gnss_fixes = 0
        self.files = 0
        self.deleted = 0
        self.errors = 0
        self.dropped = 0  # set by RecordingThread

    # --- input -------------------------------------------------------------------------

    def frame(self, msg: Message) -> None:
        """Record one frame from the bus or the log (unmapped ones only with ``all_frames``)."""
        if not self.all_frames and (msg.arbitration_id, msg.is_extended_id) not in self._mapped:
            return
        if self._write((_blf_channel(msg),)):
            self.frames += 1

    def gnss(self, fix: GnssFix) -> None:
        """Record a gpsd/NMEA fix as reference GNSS frames (nothing when GNSS is on CAN)."""
        if self._encoder is None:
            return
        if self._last_t is not None and fix.t < self._last_t:
            # stamped on receipt just before a frame already recorded: a replay would count
            # frames older than the last one out of order, so it is written at that frame's time
            fix = replace(fix, t=self._last_t)
        if self._write(self._encoder.frames(fix)):
            self.gnss_fixes += 1

    def close(self) -> None:
        """Finish the current file (header written); safe to call twice."""
        self._close_file()

    def status(self) -> dict[str, Any]:
        """The ``record`` object of ``?STATUS;``."""
        body: dict[str, Any] = {
            "state": "recording" if self.error is None else "stopped",
            "dir": str(self.directory),
            "file": self._path.name if self._path is not None else None,
            "files": self.files,
            "frames": self.frames,
            "gnss_fixes": self.gnss_fixes,
            "deleted": self.deleted,
            "errors": self.errors,
            "dropped": self.dropped,
        }
        if self.error is not None:
            body["error"] = self.error
        return body

    # --- files -------------------------------------------------------------------------

    def _write(self, msgs: tuple[Message, ...]) -> bool:
        """Write frames that belong together into one file; False if not recorded."""
        t = float(msgs[0].timestamp)
        if self._writer is not None and self._rotate_due(t):
            self._close_file()
        if self._writer is None and not self._start_file(t):
            return False
        assert self._writer is not None
        try:
            for msg in msgs:
                self._writer.on_message_received(msg)
            if t - self._budget_t >= BUDGET_CHECK_S:
                self._budget_t = t
                self._enforce_budget()
        except OSError as err:
            self._fail(err, t)
            return False
        self._last_t = t
        return True

    def _rotate_due(self, t: float) -> bool:
        assert self._writer is not None
        return (
            t - self._file_t0 >= self.file_s
            or _on_disk(self._writer) >= self.file_bytes
            or (self._last_t is not None and t < self._last_t - CLOCK_STEP_S)
        )

    def _start_file(self, t: float) -> bool:
        if self._retry_t is not None and t < self._retry_t:
            return False
        try:
            self.directory.mkdir(mode=0o750, parents=True, exist_ok=True)
            path = self._new_path(t)
            self._enforce_budget()
            self._writer = _BlfFile(self._open(path), max_container_size=CONTAINER_BYTES)
        except (OSError, ValueError) as err:
            self._fail(err, t)
            return False
        if self.error is not None:
            LOG.warning("recording resumed in %s", path)
        self._path, self._file_t0, self._budget_t = path, t, t
        self._last_t = None
        self.error = self._retry_t = None
        self.files += 1
        return True

    def _new_path(self, t: float) -> Path:
        stamp = datetime.fromtimestamp(t, UTC).strftime("%Y%m%dT%H%M%SZ")
        path = self.directory / f"{PREFIX}{stamp}{SUFFIX}"
        n = 1
        while path.exists():
            path = self.directory / f"{PREFIX}{stamp}-{n}{SUFFIX}"
            n += 1
        return path

    def _close_file(self) -> None:
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.stop()
        except OSError as err:
            self.errors += 1
            self.error = f"{self._path}: {err.strerror or err}"
            LOG.error("recording: %s", self.error)
            with contextlib.suppress(OSError):
                writer.file.close()
        self._path = None
        with contextlib.suppress(OSError):
            self._enforce_budget()

    def _fail(self, err: BaseException, t: float) -> None:
        """A disk error: stop this file, record why, try a new one later."""
        where = getattr(err, "filename", None) or self._path or self.directory
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        self.error = f"{where}: {reason}"
        self.errors += 1
        self._retry_t = t + RETRY_S
        LOG.error("recording stopped: %s (retrying in %.0f s)", self.error, RETRY_S)
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(OSError, ValueError):
                writer.file.close()
        self._path = None

    def _enforce_budget(self) -> None:
        """Delete the oldest closed recordings while the directory holds more than the budget."""
        entries = []
        for path in self.directory.glob(f"{PREFIX}*{SUFFIX}"):
            with contextlib.suppress(OSError):
                st = path.stat()
                entries.append((st.st_mtime, path.name, path, st.st_size))
        current = self._path
        total = sum(size for *_, size in entries)
        if self._writer is not None:
            total += max(0, _on_disk(self._writer) - _size_of(entries, current))
        for _, _, path, size in sorted(entries):
            if total <= self.budget_bytes:
                break
            if path == current:
                continue
            path.unlink(missing_ok=True)
            total -= size
            self.deleted += 1
            LOG.info("recording budget: deleted %s", path.name)


def _on_disk(writer: can.BLFWriter) -> int:
    """Compressed bytes written so far (the open container is not counted: at most 64 KiB)."""
    return int(writer.file.tell())


def _size_of(entries: list[tuple[float, str, Path, int]], path: Path | None) -> int:
    return next((size for _, _, p, size in entries if p == path), 0)


class RecordingThread:
    """A :class:`Recorder` run by its own thread, so the event loop never waits on the disk.

    Frames and fixes go through a bounded queue; when it is full they are dropped and
    counted (``dropped`` in the status), never waited for.
    """

    def __init__(self, recorder: Recorder, maxsize: int = QUEUE_FRAMES) -> None:
        self.recorder = recorder
        self._queue: queue.Queue[tuple[str, Any] | None] = queue.Queue(maxsize)
        self._thread = threading.Thread(target=self._run, name="record", daemon=True)
        self._thread.start()

    def frame(self, msg: Message) -> None:
        """Queue a frame for the recorder."""
        self._put(("frame", msg))

    def gnss(self, fix: GnssFix) -> None:
        """Queue a GNSS fix for the recorder."""
        self._put(("gnss", fix))

    def _put(self, item: tuple[str, Any]) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.recorder.dropped += 1

    def _run(self) -> None:
        rec = self.recorder
        while (item := self._queue.get()) is not None:
            kind, value = item
            try:
                if kind == "frame":
                    rec.frame(value)
                else:
                    rec.gnss(value)
            except Exception:  # a bug must not end recording unseen: counted and logged
                rec.errors += 1
                LOG.exception("recording: unexpected error")
        rec.close()

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file and end the thread."""
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout_s)
        self._thread.join(timeout_s)

    def status(self) -> dict[str, Any]:
        """The recorder's status (read from the event loop's thread)."""
        return self.recorder.status()
