"""GNSS sources outside CAN for the live daemon: a gpsd client and an NMEA 0183 serial reader.

Both are thin asyncio shells: ``await source.run(on_fix, stop)`` connects (or opens), turns what
arrives into :class:`~whonetd.core.samples.GnssFix` records stamped with the receive time from an
injectable clock (default :func:`time.time`, the host realtime clock that also stamps live CAN
frames), calls ``on_fix`` for each one in the event loop's thread, and returns once ``stop``
is set. A source that is absent or goes away is retried with capped exponential backoff; its
``state`` ("up"/"down") and ``counters`` can be read at any time. Bad input is counted, never
raised. The parsing itself lives in pure code (:mod:`whonetd.core.nmea`, :func:`fix_from_tpv`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import stat
import termios
import time
from collections.abc import Callable
from datetime import datetime
from typing import Any, Final

from whonetd.config import GnssConfig
from whonetd.core.nmea import NmeaParser
from whonetd.core.samples import GnssFix
from whonetd.errors import ConfigError
from whonetd.shell.address import gpsd_address
from whonetd.shell.backoff import BACKOFF_INITIAL_S, BACKOFF_MAX_S, Backoff
from whonetd.shell.ratelimit import RateLimitedLogger

LOG = logging.getLogger(__name__)

GPSD_DEFAULT_ADDRESS: Final = "127.0.0.1:2947"
GPSD_WATCH: Final = b'?WATCH={"enable":true,"json":true};\n'
GPSD_MAX_LINE_BYTES: Final = 65536
"""Longest gpsd report accepted, bytes (gpsd promises at most 10240 characters)."""

NMEA_MAX_LINE_BYTES: Final = 256
"""Longest serial line kept before it is dropped as runaway input, bytes."""

CONNECT_TIMEOUT_S: Final = 5.0
DEVICE_SILENCE_S: Final = 5.0
"""A followed gpsd device without a fix this long gives way to another that has one (s)."""
_READ_CHUNK_BYTES: Final = 4096

OnFix = Callable[[GnssFix], None]
Clock = Callable[[], float]

_BAUD_RATES: Final = {
    rate: getattr(termios, f"B{rate}")
    for rate in (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
    if hasattr(termios, f"B{rate}")
}

GPSD_COUNTERS: Final = (
    "connects",  # TCP connections made to gpsd
    "connect_failures",  # connection attempts refused or timed out
    "disconnects",  # connections lost after being made
    "lines",  # report lines received
    "too_long",  # lines over GPSD_MAX_LINE_BYTES, dropped
    "malformed",  # not a JSON object with a "class" (truncated, garbage)
    "tpv",  # TPV reports
    "sky",  # SKY reports (their hdop is kept for the next fixes)
    "fixes",  # GnssFix records delivered
    "other_device",  # fixes of a second receiver on the same gpsd, not the one followed
    "no_fix",  # TPV with mode < 2 or without lat/lon
    "bad_tpv",  # TPV with non-numeric or out-of-range lat/lon/speed/track
    "gpsd_error",  # ERROR reports from gpsd
    "ignored",  # other classes (VERSION, DEVICES, WATCH, DEVICE, PPS, ...)
)
"""Every counter name of :attr:`GpsdClient.counters`, with its meaning."""

SERIAL_COUNTERS: Final = (
    "opens",  # successful opens of the device
    "open_failures",  # open or configuration attempts that failed (absent device, no access)
    "disconnects",  # device lost (read error, hangup, end of a FIFO) after being opened
    "bytes",  # bytes read
    "line_overflow",  # runs of more than NMEA_MAX_LINE_BYTES without a newline, dropped
)
"""Counter names of :class:`NmeaSerialReader` itself; its ``counters`` adds the parser's."""


class LineSplitter:
    """Splits a byte stream into lines at LF; a line over ``max_line_bytes`` is dropped whole."""

    def __init__(self, max_line_bytes: int) -> None:
        """Keep at most ``max_line_bytes`` of an unfinished line; count the lines dropped."""
        self.max_line_bytes = max_line_bytes
        self.overflows = 0
        self._buffer = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes]:
        """The lines completed by ``data``, without their LF (a CR is left to the parser)."""
        self._buffer += data
        lines = []
        while (end := self._buffer.find(b"\n")) >= 0:
            line = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if self._discarding:
                self._discarding = False
            elif len(line) > self.max_line_bytes:
                self.overflows += 1
            else:
                lines.append(line)
        if len(self._buffer) > self.max_line_bytes:
            if not self._discarding:
                self.overflows += 1
            self._buffer.clear()
            self._discarding = True
        return lines

    def end(self) -> bytes:
        """The unfinished line at the end of the stream (b"" if none), and start afresh."""
        rest = b"" if self._discarding else bytes(self._buffer)
        self._buffer.clear()
        self._discarding = False
        return rest


def parse_address(text: str) -> tuple[str, int]:
    """``host:port``, ``host`` or ``[v6]:port`` as (host, port); ConfigError when malformed."""
    try:
        return gpsd_address(text)
    except ValueError as err:
        raise ConfigError(f"gpsd address {text!r}: {err}") from None


def _finite(value: object) -> float | None:
    """A JSON number as a finite float, else None (bools, strings and NaN are not numbers)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def fix_from_tpv(report: dict[str, Any], t: float, hdop: float | None) -> GnssFix | str:
    """A gpsd TPV report as a GnssFix stamped ``t``, or the counter name saying why not.

    ``fix_type`` is the TPV ``mode`` (2 or 3); ``speed`` (m/s) and ``track`` (degrees from
    true north) become ``speed_mps`` and ``course_deg``; TPV has no HDOP, so ``hdop`` is the
    latest SKY report's (kept across reconnections), passed in by the caller.
    """
    mode = report.get("mode")
    if not isinstance(mode, int) or isinstance(mode, bool) or mode < 2:
        return "no_fix"
    if "lat" not in report or "lon" not in report:
        return "no_fix"
    lat, lon = _finite(report["lat"]), _finite(report["lon"])
    if lat is None or lon is None or abs(lat) > 90.0 or abs(lon) > 180.0:
        return "bad_tpv"
    speed = _finite(report["speed"]) if "speed" in report else None
    track = _finite(report["track"]) if "track" in report else None
    if ("speed" in report and speed is None) or ("track" in report and track is None):
        return "bad_tpv"
    return GnssFix(
        t=t,
        lat=lat,
        lon=lon,
        fix_type=min(mode, 3),
        hdop=hdop,
        speed_mps=speed,
        course_deg=None if track is None else track % 360.0,
        utc_s=_tpv_time(report.get("time")),
    )


def _tpv_time(value: object) -> float | None:
    """A TPV ``time`` (ISO 8601 UTC, ``2026-12-12T10:00:00.100Z``) in POSIX s, None if absent
    or malformed (the fix is then fused at its arrival)."""
    if not isinstance(value, str):
        return None
    try:
        stamp = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        return None
    return stamp.timestamp() if stamp.tzinfo is not None else None


def _count(
    counters: dict[str, int], log: RateLimitedLogger, name: str, msg: str, *args: object, n: int = 1
) -> None:
    """Add ``n`` to ``counters[name]`` and log it as a warning, rate-limited per counter name."""
    counters[name] += n
    log.warning(name, msg + " (%d so far)", *args, counters[name])


async def _wait_stop(stop: asyncio.Event, delay_s: float) -> None:
    """Sleep ``delay_s`` seconds or until ``stop`` is set, whichever comes first."""
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), delay_s)


class DeviceChoice:
    """Which of a gpsd's receivers to take fixes from: ``device`` when configured, else
    the first that gives a fix, until it has given none for ``DEVICE_SILENCE_S`` while
    another does (gpsd's hotplug adds every receiver it finds, an LTE modem's own GNSS
    port among them, and interleaves their reports: two receivers' fixes metres apart
    taken by turns would be a jump at every fix)."""

    def __init__(self, device: str | None = None) -> None:
        self.device = device
        self.following: str | None = device
        self._last_t = -math.inf  # when the followed receiver last gave a fix (s)
        self.told: set[str] = set()  # other receivers warned about

    def takes(self, device: str | None, t: float) -> bool:
        """Whether a fix from ``device`` at ``t`` (s) is used; a report without a device
        (a gpsd too old to name it) cannot be told apart and is."""
        if device is None or device == self.following:
            if device is not None:
                self._last_t = t
            return True
        if self.device is None and t - self._last_t > DEVICE_SILENCE_S:
            if self.following is not None:
                LOG.warning(
                    "gpsd: %s has given no fix for %.0f s: following %s",
                    self.following,
                    t - self._last_t,
                    device,
                )
            self.following, self._last_t = device, t
            return True
        if device not in self.told:
            self.told.add(device)
            LOG.warning(
                "gpsd: fixes from %s as well as %s: following %s only (%s)",
                device,
                self.following,
                self.following,
                "[gnss] device names it" if self.device else "[gnss] device picks one",
            )
        return False


class GpsdClient:
    """Client side of gpsd's JSON protocol over TCP: TPV reports in, GnssFix records out.

    Sends ``?WATCH={"enable":true,"json":true};`` on every connection, reads newline
    JSON, ignores classes it does not use, and reconnects with capped exponential backoff
    when gpsd is absent or goes away.
    """

    def __init__(
        self,
        address: str = GPSD_DEFAULT_ADDRESS,
        *,
        clock: Clock = time.time,
        backoff_initial_s: float = BACKOFF_INITIAL_S,
        backoff_max_s: float = BACKOFF_MAX_S,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
        device: str | None = None,
    ) -> None:
        """``address`` is ``host:port``; ConfigError when malformed. ``clock`` stamps fixes (s);
        ``device`` the receiver to follow among gpsd's (None: the first with a fix)."""
        self.address = address
        self.host, self.port = parse_address(address)
        self.clock = clock
        self.backoff = Backoff(backoff_initial_s, backoff_max_s)
        self.connect_timeout_s = connect_timeout_s
        self.state = "down"
        self.counters: dict[str, int] = dict.fromkeys(GPSD_COUNTERS, 0)
        self.hdop: float | None = None
        self.last_fix: GnssFix | None = None
        self.devices = DeviceChoice(device)
        self._hdops: dict[str, float] = {}  # each receiver's latest SKY hdop
        self._log = RateLimitedLogger(LOG)

    def _count(self, name: str, msg: str, *args: object, n: int = 1) -> None:
        """Add ``n`` to a counter and log it, rate-limited per counter name."""
        _count(self.counters, self._log, name, msg, *args, n=n)

    async def run(self, on_fix: OnFix, stop: asyncio.Event) -> None:
        """Deliver fixes to ``on_fix`` until ``stop`` is set; never raises on gpsd's faults.

        ``on_fix`` runs in the event loop's thread and must not block; an exception from it
        is a bug of the caller and ends ``run``.
        """
        try:
            while not stop.is_set():
                try:
                    reader, writer = await asyncio.wait_for(
                        asyncio.open_connection(self.host, self.port),
                        self.connect_timeout_s,
                    )
                except (OSError, TimeoutError) as err:
                    self._count("connect_failures", "gpsd %s: %s", self.address, err)
                    await _wait_stop(stop, self.backoff.next())
                    continue
                self.counters["connects"] += 1
                self.state = "up"
                LOG.info("gpsd %s: connected", self.address)
                try:
                    await self._session(reader, writer, on_fix, stop)
                finally:
                    self.state = "down"
                    writer.close()
                    with contextlib.suppress(OSError):
                        await writer.wait_closed()
                if not stop.is_set():
                    self._count("disconnects", "gpsd %s: lost", self.address)
                    await _wait_stop(stop, self.backoff.next())
        finally:
            self.state = "down"

    async def _session(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        on_fix: OnFix,
        stop: asyncio.Event,
    ) -> None:
        """One connection: watch, then read reports until EOF, an error or ``stop``."""
        stopped = asyncio.ensure_future(stop.wait())
        try:
            writer.write(GPSD_WATCH)
            await writer.drain()
            lines = LineSplitter(GPSD_MAX_LINE_BYTES)
            while True:
                read = asyncio.ensure_future(reader.read(_READ_CHUNK_BYTES))
                done, _ = await asyncio.wait({read, stopped}, return_when=asyncio.FIRST_COMPLETED)
                if read not in done:
                    read.cancel()
                    with contextlib.suppress(asyncio.CancelledError, OSError):
                        await read
                    return
                data = read.result()
                t = self.clock()
                overflows = lines.overflows
                complete = lines.feed(data) if data else [lines.end()]
                if lines.overflows > overflows:
                    n = lines.overflows - overflows
                    self._count("too_long", "gpsd %s: report too long", self.address, n=n)
                for line in complete:
                    self.backoff.reset()
                    fix = self.handle_line(line, t) if line.strip() else None
                    if fix is not None:
                        on_fix(fix)
                if not data:
                    return
        except OSError as err:
            LOG.info("gpsd %s: %s", self.address, err)
        finally:
            stopped.cancel()

    def handle_line(self, line: bytes, t: float) -> GnssFix | None:
        """One report line received at ``t`` (s): a fix from a usable TPV, else None (counted)."""
        self.counters["lines"] += 1
        try:
            report = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            report = None
        if not isinstance(report, dict) or not isinstance(report.get("class"), str):
            self._count("malformed", "gpsd %s: malformed report", self.address)
            return None
        kind = report["class"]
        if kind == "SKY":
            self.counters["sky"] += 1
            hdop = _finite(report.get("hdop"))
            if hdop is not None and hdop >= 0.0:
                device = report.get("device")
                if isinstance(device, str):
                    self._hdops[device] = hdop
                if not isinstance(device, str) or device == self.devices.following:
                    self.hdop = hdop
            return None
        if kind == "ERROR":
            message = report.get("message")
            self._count("gpsd_error", "gpsd %s: %r", self.address, message)
            return None
        if kind != "TPV":
            self.counters["ignored"] += 1
            return None
        self.counters["tpv"] += 1
        device = report.get("device") if isinstance(report.get("device"), str) else None
        hdop = self._hdops.get(device, self.hdop) if device is not None else self.hdop
        result = fix_from_tpv(report, t, hdop)
        if isinstance(result, str):
            self.counters[result] += 1
            return None
        if not self.devices.takes(device, t):
            self.counters["other_device"] += 1
            return None
        self.counters["fixes"] += 1
        self.last_fix = result
        return result


class NmeaSerialReader:
    """NMEA 0183 from a serial device (or a pty, FIFO or plain file) into GnssFix records.

    The device is opened non-blocking; a tty is put in raw 8N1 mode at ``baud``. Reading is
    driven by the event loop (``loop.add_reader`` on the descriptor, no thread), so the parser
    and ``on_fix`` run in the loop's thread. Bytes are split into lines (a runaway line
    beyond ``max_line_bytes`` is dropped and counted), stamped with ``clock()`` when read and
    fed to an :class:`~whonetd.core.nmea.NmeaParser`. A device that disappears (read error, hangup)
    is reopened with capped exponential backoff. A plain file is read once to its end.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        baud: int = 9600,
        *,
        clock: Clock = time.time,
        parser: NmeaParser | None = None,
        max_line_bytes: int = NMEA_MAX_LINE_BYTES,
        backoff_initial_s: float = BACKOFF_INITIAL_S,
        backoff_max_s: float = BACKOFF_MAX_S,
    ) -> None:
        """``baud`` must be a standard rate (4800 ... 921600); ConfigError otherwise."""
        if baud not in _BAUD_RATES:
            rates = ", ".join(str(rate) for rate in _BAUD_RATES)
            raise ConfigError(f"NMEA device {os.fspath(path)}: baud {baud} is not one of {rates}")
        self.path = os.fspath(path)
        self.baud = baud
        self.clock = clock
        self.parser = parser if parser is not None else NmeaParser()
        self.max_line_bytes = max_line_bytes
        self.backoff = Backoff(backoff_initial_s, backoff_max_s)
        self.state = "down"
        self.own_counters: dict[str, int] = dict.fromkeys(SERIAL_COUNTERS, 0)
        self.last_fix: GnssFix | None = None
        self._lines = LineSplitter(max_line_bytes)
        self._log = RateLimitedLogger(LOG)

    def _count(self, name: str, msg: str, *args: object, n: int = 1) -> None:
        """Add ``n`` to one of the reader's own counters and log it, rate-limited per name."""
        _count(self.own_counters, self._log, name, msg, *args, n=n)

    @property
    def counters(self) -> dict[str, int]:
        """The reader's counters and the parser's (:data:`~whonetd.core.nmea.COUNTERS`)."""
        return {**self.own_counters, **self.parser.counters}

    async def run(self, on_fix: OnFix, stop: asyncio.Event) -> None:
        """Deliver fixes to ``on_fix`` until ``stop`` is set; never raises on device faults."""
        try:
            while not stop.is_set():
                fd = self._open()
                if fd is None:
                    await _wait_stop(stop, self.backoff.next())
                    continue
                try:
                    if stat.S_ISREG(os.fstat(fd).st_mode):
                        await self._read_file(fd, on_fix, stop)
                        await stop.wait()
                        return
                    await self._read_device(fd, on_fix, stop)
                finally:
                    self.state = "down"
                    os.close(fd)
                if not stop.is_set():
                    self._count("disconnects", "NMEA %s: lost", self.path)
                    await _wait_stop(stop, self.backoff.next())
        finally:
            self.state = "down"

    def _open(self) -> int | None:
        """Open and configure the device; None (counted) when absent or unusable."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as err:
            self._count("open_failures", "NMEA %s: %s", self.path, err)
            return None
        try:
            if os.isatty(fd):
                self._configure_tty(fd)
        except (OSError, termios.error) as err:
            os.close(fd)
            self._count("open_failures", "NMEA %s: %s", self.path, err)
            return None
        self.own_counters["opens"] += 1
        self.state = "up"
        self._lines = LineSplitter(self.max_line_bytes)
        LOG.info("NMEA %s: opened", self.path)
        return fd

    def _configure_tty(self, fd: int) -> None:
        """Raw 8N1 input at the configured baud, no echo, no line editing, no flow control."""
        iflag, oflag, cflag, lflag, _, _, cc = termios.tcgetattr(fd)
        iflag &= ~(
            termios.IGNBRK
            | termios.BRKINT
            | termios.PARMRK
            | termios.ISTRIP
            | termios.INLCR
            | termios.IGNCR
            | termios.ICRNL
            | termios.IXON
            | termios.IXOFF
        )
        oflag &= ~termios.OPOST
        lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
        cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
        cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
        cc[termios.VMIN] = 1
        cc[termios.VTIME] = 0
        speed = _BAUD_RATES[self.baud]
        termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])

    async def _read_device(self, fd: int, on_fix: OnFix, stop: asyncio.Event) -> None:
        """Read a tty or FIFO through the event loop until it is lost or ``stop`` is set."""
        loop = asyncio.get_running_loop()
        lost = asyncio.Event()

        def readable() -> None:
            """Drain what the descriptor has; flag the device lost on error or hangup."""
            try:
                data = os.read(fd, _READ_CHUNK_BYTES)
            except BlockingIOError:
                return
            except OSError as err:
                LOG.info("NMEA %s: %s", self.path, err)
                lost.set()
                return
            if data == b"":
                lost.set()
                return
            self.backoff.reset()
            self._feed(data, on_fix)

        loop.add_reader(fd, readable)
        try:
            stopped = asyncio.ensure_future(stop.wait())
            gone = asyncio.ensure_future(lost.wait())
            try:
                await asyncio.wait({stopped, gone}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                stopped.cancel()
                gone.cancel()
        finally:
            loop.remove_reader(fd)

    async def _read_file(self, fd: int, on_fix: OnFix, stop: asyncio.Event) -> None:
        """Read a plain file to its end (files cannot be polled), yielding between chunks."""
        while not stop.is_set():
            data = os.read(fd, _READ_CHUNK_BYTES)
            if data == b"":
                rest = self._lines.end()
                if rest:
                    self._parse(rest, self.clock(), on_fix)
                self._deliver(self.parser.flush(), on_fix)
                return
            self._feed(data, on_fix)
            await asyncio.sleep(0)

    def _feed(self, data: bytes, on_fix: OnFix) -> None:
        """Split bytes into lines, stamp them with one clock reading and parse them."""
        self.own_counters["bytes"] += len(data)
        t = self.clock()
        overflows = self._lines.overflows
        lines = self._lines.feed(data)
        if self._lines.overflows > overflows:
            n = self._lines.overflows - overflows
            self._count("line_overflow", "NMEA %s: runaway line dropped", self.path, n=n)
        for line in lines:
            self._parse(line, t, on_fix)

    def _parse(self, line: bytes, t: float, on_fix: OnFix) -> None:
        """Parse one line received at ``t`` (non-ASCII bytes become U+FFFD: counted garbage)."""
        self._deliver(self.parser.feed(line.decode("ascii", "replace"), t), on_fix)

    def _deliver(self, fix: GnssFix | None, on_fix: OnFix) -> None:
        """Hand a completed fix on."""
        if fix is not None:
            self.last_fix = fix
            on_fix(fix)


def source_from_config(
    config: GnssConfig, clock: Clock = time.time
) -> GpsdClient | NmeaSerialReader | None:
    """The live GNSS source that ``[gnss].source`` names; None for "can" and "none".

    :raises ConfigError: for a malformed gpsd address or an unsupported baud rate.
    """
    if config.source == "gpsd":
        return GpsdClient(config.gpsd, clock=clock, device=config.device)
    if config.source == "nmea":
        if not config.nmea:
            raise ConfigError('[gnss] source = "nmea" needs nmea = the serial device path')
        return NmeaSerialReader(config.nmea, config.nmea_baud, clock=clock)
    return None
