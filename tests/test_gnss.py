"""GNSS sources over real transports: gpsd (fed by gpsfake) on loopback TCP, NMEA over a pty.

The gpsd tests start Debian's gpsd through ``gpsfake`` on a free 127.0.0.1 port and are
skipped when gpsfake or gpsd is not installed (apt: gpsd gpsd-clients). Every wait is
bounded; nothing leaves loopback.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import os
import tty
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from helpers import free_port, gpsfake

from whonetd.config import GnssConfig
from whonetd.core.nmea import NmeaParser
from whonetd.core.samples import GnssFix
from whonetd.errors import ConfigError
from whonetd.shell.gnss import (
    GPSD_WATCH,
    DeviceChoice,
    GpsdClient,
    LineSplitter,
    NmeaSerialReader,
    fix_from_tpv,
    parse_address,
    source_from_config,
)

DATA = Path(__file__).parent / "data"
DRIVE = DATA / "coventry_drive.nmea"
DRIVE_SPEED_MPS = 13.9
DRIVE_COURSE_DEG = 60.0
DRIVE_HDOP = 0.92
TIMEOUT_S = 20.0


def drive_fixes() -> list[GnssFix]:
    """The drive fixture's epochs as whonetd's own parser reads them (see test_nmea)."""
    parser = NmeaParser()
    fixes = [fix for line in DRIVE.read_text().splitlines() if (fix := parser.feed(line, 0.0))]
    last = parser.flush()
    return fixes + ([last] if last else [])


def counting_clock() -> Callable[[], float]:
    """An injected clock: 1.0, 2.0, 3.0, ... one tick per reading."""
    ticks = itertools.count(1)
    return lambda: float(next(ticks))


async def until(condition: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> None:
    """Poll ``condition`` every 10 ms; fail the test after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.01)


async def with_source(
    source: GpsdClient | NmeaSerialReader,
    body: Callable[[list[GnssFix]], Awaitable[None]],
) -> list[GnssFix]:
    """Run ``source`` while ``body`` drives the test; stop it and check ``run`` returns."""
    fixes: list[GnssFix] = []
    stop = asyncio.Event()
    task = asyncio.create_task(source.run(fixes.append, stop))
    try:
        await body(fixes)
    finally:
        stop.set()
        async with asyncio.timeout(TIMEOUT_S):
            await task
    assert source.state == "down"
    return fixes


# --- gpsd ----------------------------------------------------------------------------------


def check_against_drive(fixes: list[GnssFix], expected: list[GnssFix]) -> list[int]:
    """Each fix lies within 1e-6 deg of one of the log's epochs; their indices, in order."""
    indices = []
    for fix in fixes:
        near = [
            i
            for i, ref in enumerate(expected)
            if abs(fix.lat - ref.lat) < 1e-6 and abs(fix.lon - ref.lon) < 1e-6
        ]
        assert near, f"{fix} matches no epoch of {DRIVE.name}"
        indices.append(near[0])
    assert indices == sorted(indices)
    return indices


def test_gpsd_from_gpsfake_gives_the_logs_fixes(tmp_path: Path) -> None:
    port = free_port()
    expected = drive_fixes()
    client = GpsdClient(
        f"127.0.0.1:{port}", clock=counting_clock(), backoff_initial_s=0.05, backoff_max_s=0.2
    )

    async def body(fixes: list[GnssFix]) -> None:
        def last_epoch_or_gone() -> bool:
            last = bool(fixes) and abs(fixes[-1].lat - expected[-1].lat) < 1e-6
            return last or client.counters["disconnects"] > 0  # gpsfake ends with its log

        with gpsfake(DRIVE, port):
            await until(last_epoch_or_gone)

    fixes = asyncio.run(with_source(client, body))
    indices = check_against_drive(fixes, expected)
    assert len(set(indices)) >= len(expected) // 2
    full = [fix for fix in fixes if fix.speed_mps is not None]
    assert len(full) >= len(expected) // 2
    for fix in full:
        assert fix.speed_mps == pytest.approx(DRIVE_SPEED_MPS, abs=0.01)
        assert fix.course_deg == pytest.approx(DRIVE_COURSE_DEG, abs=0.01)
        assert fix.fix_type in (2, 3)  # gpsd calls its first RMC-only epoch 2D
    assert fixes[-1].fix_type == 3
    assert fixes[-1].hdop == pytest.approx(DRIVE_HDOP)  # from gpsd's SKY
    stamps = [fix.t for fix in fixes]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # the injected clock
    assert client.counters["fixes"] == len(fixes)
    assert client.counters["malformed"] == 0
    assert client.counters["sky"] >= 1


def test_gpsd_killed_mid_stream_is_reconnected_when_it_returns() -> None:
    port = free_port()
    expected = drive_fixes()
    client = GpsdClient(
        f"127.0.0.1:{port}", clock=counting_clock(), backoff_initial_s=0.05, backoff_max_s=0.2
    )
    states: list[str] = []

    async def body(fixes: list[GnssFix]) -> None:
        with gpsfake(DRIVE, port):
            await until(lambda: len(fixes) >= 3)
            states.append(client.state)
        await until(lambda: client.state == "down")
        states.append(client.state)
        before = len(fixes)
        with gpsfake(DRIVE, port):
            await until(lambda: len(fixes) >= before + 3)
            states.append(client.state)

    fixes = asyncio.run(with_source(client, body))
    assert states == ["up", "down", "up"]
    assert client.counters["connects"] == 2
    assert client.counters["disconnects"] == 1
    for fix in fixes:
        assert any(abs(fix.lat - ref.lat) < 1e-6 for ref in expected)


def test_gpsd_absent_is_retried_with_backoff_without_raising() -> None:
    client = GpsdClient(f"127.0.0.1:{free_port()}", backoff_initial_s=0.01, backoff_max_s=0.04)

    async def body(fixes: list[GnssFix]) -> None:
        await until(lambda: client.counters["connect_failures"] >= 5)
        assert client.state == "down"

    assert asyncio.run(with_source(client, body)) == []
    assert client.counters["connects"] == 0
    assert client.backoff.next() == pytest.approx(0.04)  # doubled up to the cap


class FakeGpsd:
    """A loopback server speaking gpsd's protocol from a script, one script per connection."""

    def __init__(self, scripts: list[list[bytes]]) -> None:
        self.scripts = scripts
        self.requests: list[bytes] = []
        self.server: asyncio.Server | None = None
        self.port = 0

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        script = self.scripts.pop(0) if self.scripts else []
        writer.write(b'{"class":"VERSION","release":"3.22","proto_major":3,"proto_minor":14}\n')
        self.requests.append(await reader.readline())
        for chunk in script:
            writer.write(chunk)
            await writer.drain()
        if self.scripts:
            writer.close()  # gpsd goes away; the next connection gets the next script
        else:
            await reader.read()  # stay up until the client leaves

    def close(self) -> None:
        if self.server is not None:
            self.server.close()


def report(**fields: Any) -> bytes:
    """One gpsd report line."""
    return json.dumps(fields).encode() + b"\r\n"


def test_gpsd_reader_tolerates_bad_reports_and_reconnects() -> None:
    first = [
        b"this is not json\r\n",
        report(**{"class": "SKY", "hdop": 1.3, "satellites": []}),
        report(
            **{
                "class": "TPV",
                "mode": 3,
                "lat": -33.8688,
                "lon": 151.2093,
                "speed": 2.5,
                "track": 361.0,
            }
        ),
        report(**{"class": "TOFF", "real_sec": 1}),
        report(**{"class": "TPV", "mode": 1}),
        report(**{"class": "TPV", "mode": 2, "lat": "52.4", "lon": -1.5}),
        report(**{"class": "TPV", "mode": 2, "lat": 95.0, "lon": -1.5}),
        report(**{"class": "ERROR", "message": "Unrecognized request"}),
        b'{"class":"TPV","mode":3,"lat":52.4',  # cut by the disconnect
    ]
    second = [
        b"x" * 70_000 + b"\n",
        report(**{"class": "TPV", "mode": 2, "lat": 52.4068, "lon": -1.5197}),
    ]
    fake = FakeGpsd([first, second])

    async def main() -> list[GnssFix]:
        await fake.start()
        client = GpsdClient(
            f"127.0.0.1:{fake.port}", clock=counting_clock(), backoff_initial_s=0.01
        )

        async def body(fixes: list[GnssFix]) -> None:
            await until(lambda: len(fixes) >= 2)
            assert client.state == "up"

        try:
            fixes = await with_source(client, body)
        finally:
            fake.close()
        assert fake.requests == [GPSD_WATCH, GPSD_WATCH]
        assert {k: v for k, v in client.counters.items() if v} == {
            "connects": 2,
            "disconnects": 1,
            "lines": 12,
            "too_long": 1,
            "malformed": 2,
            "tpv": 5,
            "sky": 1,
            "fixes": 2,
            "no_fix": 1,
            "bad_tpv": 2,
            "gpsd_error": 1,
            "ignored": 3,
        }
        return fixes

    fixes = asyncio.run(main())
    south, coventry = fixes
    assert (south.lat, south.lon, south.fix_type, south.hdop) == (-33.8688, 151.2093, 3, 1.3)
    assert south.speed_mps == 2.5 and south.course_deg == pytest.approx(1.0)
    assert (coventry.fix_type, coventry.speed_mps, coventry.course_deg) == (2, None, None)
    assert coventry.hdop == 1.3  # SKY's hdop is kept across reconnections
    assert south.t < coventry.t


def _shifted_north(log: Path, out: Path) -> Path:
    """``log`` one minute of latitude (1.85 km) north, checksums redone: another receiver."""
    lines = []
    for line in log.read_text().splitlines():
        body = line[1 : line.index("*")].replace("5224.4", "5225.4")
        checksum = 0
        for char in body:
            checksum ^= ord(char)
        lines.append(f"${body}*{checksum:02X}")
    out.write_text("\n".join(lines) + "\n")
    return out


def test_gpsd_with_two_receivers_is_followed_on_one(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """gpsd interleaves its receivers' reports (two fake devices here, 1.85 km apart): the
    client takes one receiver's fixes, counts the other's and names it once."""
    port = free_port()
    north = _shifted_north(DRIVE, tmp_path / "north.nmea")
    client = GpsdClient(
        f"127.0.0.1:{port}", clock=counting_clock(), backoff_initial_s=0.05, backoff_max_s=0.2
    )

    async def body(fixes: list[GnssFix]) -> None:
        with gpsfake([DRIVE, north], port):
            await until(lambda: client.counters["disconnects"] > 0 or len(fixes) >= 20)

    with caplog.at_level(logging.WARNING, logger="whonetd.shell.gnss"):
        fixes = asyncio.run(with_source(client, body))
    assert len(fixes) >= 10 and client.counters["other_device"] >= 10
    latitudes = {round(fix.lat, 2) for fix in fixes}
    assert latitudes in ({52.41}, {52.42})  # one receiver's track only
    told = [r.getMessage() for r in caplog.records if "as well as" in r.getMessage()]
    assert len(told) == 1 and told[0].endswith("([gnss] device picks one)")


def test_device_choice_follows_one_receiver_and_gives_way_when_it_falls_silent() -> None:
    choice = DeviceChoice()
    assert choice.takes("/dev/ttyACM0", 0.0) and not choice.takes("/dev/ttyUSB2", 0.1)
    assert choice.takes("/dev/ttyACM0", 1.0) and not choice.takes("/dev/ttyUSB2", 5.9)
    assert choice.takes(None, 6.5)  # a gpsd that names no device: nothing to tell apart
    assert choice.takes("/dev/ttyUSB2", 6.1)  # the first has been silent for 5.1 s
    assert choice.following == "/dev/ttyUSB2" and not choice.takes("/dev/ttyACM0", 6.2)
    named = DeviceChoice("/dev/ttyUSB2")
    assert not named.takes("/dev/ttyACM0", 0.0) and not named.takes("/dev/ttyACM0", 60.0)
    assert named.takes("/dev/ttyUSB2", 61.0)


def test_each_receivers_hdop_goes_with_its_own_fixes() -> None:
    client = GpsdClient("127.0.0.1:2947", device="/dev/b")

    def line(**fields: Any) -> bytes:
        return json.dumps(fields).encode()

    for device, hdop in (("/dev/a", 0.7), ("/dev/b", 2.5)):
        assert (
            client.handle_line(line(**{"class": "SKY", "device": device, "hdop": hdop}), 0.0)
            is None
        )
    tpv = {"class": "TPV", "mode": 3, "lat": 52.4, "lon": -1.5}
    assert client.handle_line(line(**tpv, device="/dev/a"), 1.0) is None
    fix = client.handle_line(line(**tpv, device="/dev/b"), 1.1)
    assert fix is not None and fix.hdop == 2.5
    assert client.counters["other_device"] == 1


@pytest.mark.parametrize(
    ("tpv", "result"),
    [
        ({"mode": 0, "lat": 1.0, "lon": 2.0}, "no_fix"),
        ({"mode": 3, "lat": 1.0}, "no_fix"),
        ({"mode": True, "lat": 1.0, "lon": 2.0}, "no_fix"),
        ({"mode": 3, "lat": float("nan"), "lon": 2.0}, "bad_tpv"),
        ({"mode": 3, "lat": 1.0, "lon": -180.5}, "bad_tpv"),
        ({"mode": 3, "lat": 1.0, "lon": 2.0, "speed": "fast"}, "bad_tpv"),
        ({"mode": 3, "lat": 1.0, "lon": 2.0}, GnssFix(t=7.0, lat=1.0, lon=2.0, hdop=0.8)),
        ({"mode": 2, "lat": 1, "lon": 2, "track": 90}, GnssFix(7.0, 1.0, 2.0, 2, 0.8, None, 90.0)),
    ],
)
def test_fix_from_tpv(tpv: dict[str, Any], result: GnssFix | str) -> None:
    assert fix_from_tpv({"class": "TPV", **tpv}, 7.0, 0.8) == result


def test_parse_address() -> None:
    assert parse_address("127.0.0.1:2947") == ("127.0.0.1", 2947)
    assert parse_address("localhost") == ("localhost", 2947)
    assert parse_address("[::1]:3000") == ("::1", 3000)
    with pytest.raises(ConfigError) as err:
        GpsdClient("127.0.0.1:99999")
    assert str(err.value) == "gpsd address '127.0.0.1:99999': port must be 1..65535, got '99999'"
    with pytest.raises(ConfigError):
        parse_address(":2947")


# --- NMEA serial ---------------------------------------------------------------------------


class Pty:
    """A pseudo-terminal standing in for a USB GNSS receiver; the reader opens ``link``."""

    def __init__(self, link: Path) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_path = os.ttyname(slave)
        os.close(slave)
        tmp = link.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.slave_path)
        tmp.replace(link)  # like udev's /dev/serial/by-id link, swapped atomically

    def write(self, data: bytes, chunk: int = 37) -> None:
        """Send bytes in odd-sized pieces so that lines straddle reads."""
        for start in range(0, len(data), chunk):
            os.write(self.master, data[start : start + chunk])

    def unplug(self) -> None:
        os.close(self.master)


def test_serial_reader_on_a_pty_parses_and_survives_unplugging(tmp_path: Path) -> None:
    link = tmp_path / "gnss0"
    drive = DRIVE.read_bytes()
    lines = drive.splitlines(keepends=True)
    half = b"".join(lines[: 7 * 10])  # epochs 0-9 (7 sentences each)
    expected = drive_fixes()
    reader = NmeaSerialReader(
        link, baud=115200, clock=counting_clock(), backoff_initial_s=0.01, backoff_max_s=0.05
    )

    async def body(fixes: list[GnssFix]) -> None:
        device = Pty(link)
        await until(lambda: reader.state == "up")
        device.write(half)
        device.write(b"$GPGGA," + b"7" * 600)  # a runaway line, no newline
        device.write(b"\r\n")
        await until(lambda: len(fixes) >= 10)
        device.unplug()
        await until(lambda: reader.state == "down")
        link.unlink()
        await until(lambda: reader.counters["open_failures"] >= 2)
        device = Pty(link)
        await until(lambda: reader.state == "up")
        device.write(drive[len(half) :])
        await until(lambda: len(fixes) >= 20)
        device.unplug()

    fixes = asyncio.run(with_source(reader, body))
    assert check_against_drive(fixes, expected) == list(range(20))
    for fix in fixes:
        assert fix.speed_mps == pytest.approx(DRIVE_SPEED_MPS, abs=1e-3)
        assert fix.hdop == pytest.approx(DRIVE_HDOP)
    counters = reader.counters
    assert counters["opens"] == 2
    assert counters["disconnects"] >= 1
    assert counters["line_overflow"] == 1
    assert counters["bytes"] == len(drive) + 7 + 600 + 2
    assert counters["fixes"] == 20
    assert counters["bad_checksum"] == counters["garbage"] == counters["superseded"] == 0


def test_serial_reader_reads_a_plain_file_once(tmp_path: Path) -> None:
    reader = NmeaSerialReader(DRIVE, clock=counting_clock())

    async def body(fixes: list[GnssFix]) -> None:
        size = DRIVE.stat().st_size
        await until(lambda: len(fixes) == 20 and reader.counters["bytes"] == size)

    fixes = asyncio.run(with_source(reader, body))
    assert len(fixes) == 20
    assert reader.counters["opens"] == 1 and reader.counters["fixes"] == 20


def test_serial_reader_absent_device_is_retried() -> None:
    reader = NmeaSerialReader("/nonexistent/ttyACM9", backoff_initial_s=0.01, backoff_max_s=0.02)

    async def body(fixes: list[GnssFix]) -> None:
        await until(lambda: reader.counters["open_failures"] >= 3)

    assert asyncio.run(with_source(reader, body)) == []


def test_serial_reader_refuses_a_non_standard_baud() -> None:
    with pytest.raises(ConfigError) as err:
        NmeaSerialReader("/dev/ttyACM0", baud=12345)
    assert str(err.value).startswith("NMEA device /dev/ttyACM0: baud 12345 is not one of 4800,")


def test_serial_reader_on_a_fifo_waits_for_writers_and_outlives_them(tmp_path: Path) -> None:
    fifo = tmp_path / "nmea.fifo"
    os.mkfifo(fifo)
    lines = DRIVE.read_bytes().splitlines(keepends=True)
    reader = NmeaSerialReader(fifo, clock=counting_clock(), backoff_initial_s=0.01)

    def write(data: bytes) -> None:
        fd = os.open(fifo, os.O_WRONLY)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)

    async def body(fixes: list[GnssFix]) -> None:
        await until(lambda: reader.state == "up")
        write(b"".join(lines[:70]))
        await until(lambda: len(fixes) == 10)
        await until(lambda: reader.counters["disconnects"] == 1 and reader.state == "up")
        write(b"".join(lines[70:]))
        await until(lambda: len(fixes) == 20 and reader.counters["disconnects"] == 2)

    fixes = asyncio.run(with_source(reader, body))
    # One disconnect per writer that left: waiting for the first writer was not a hangup
    # (each would have been counted, with a reopen every 10 ms).
    assert reader.counters["disconnects"] == 2 and reader.counters["opens"] >= 2
    assert check_against_drive(fixes, drive_fixes()) == list(range(20))


def test_line_splitter_drops_overlong_lines_whole() -> None:
    lines = LineSplitter(8)
    assert lines.feed(b"ab\r\ncd") == [b"ab\r"]
    assert lines.feed(b"efghijkl") == []  # 10 bytes without LF: dropped, up to the next LF
    assert lines.feed(b"mn\nop\n") == [b"op"]
    assert lines.feed(b"0123456789\nxy") == []  # a whole line over the limit
    assert lines.overflows == 2
    assert lines.end() == b"xy"
    assert lines.end() == b""


def test_source_from_config() -> None:
    gpsd = source_from_config(GnssConfig(source="gpsd", gpsd="127.0.0.1:2948"))
    assert isinstance(gpsd, GpsdClient) and (gpsd.host, gpsd.port) == ("127.0.0.1", 2948)
    nmea = source_from_config(GnssConfig(source="nmea", nmea="/dev/ttyACM0", nmea_baud=115200))
    assert isinstance(nmea, NmeaSerialReader) and (nmea.path, nmea.baud) == ("/dev/ttyACM0", 115200)
    named = source_from_config(GnssConfig(source="gpsd", device="/dev/ttyACM0"))
    assert isinstance(named, GpsdClient) and named.devices.following == "/dev/ttyACM0"
    assert source_from_config(GnssConfig(source="can")) is None
    assert source_from_config(GnssConfig(source="none")) is None
    with pytest.raises(ConfigError):
        source_from_config(GnssConfig(source="nmea", nmea=None))
