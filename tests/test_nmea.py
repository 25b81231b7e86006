"""NMEA 0183 parser: epochs merged into fixes, units, hemispheres, and bad input counted.

The fixtures in tests/data/*.nmea are written by the generators below (checksums computed
here, independently of whonetd.core.nmea); ``python tests/test_nmea.py`` rewrites them and
``test_fixtures_match_their_generators`` keeps them in step.
"""

from __future__ import annotations

import math
import random
from functools import reduce
from pathlib import Path

import pytest

from whonetd.core.nmea import COUNTERS, KNOT_MPS, NmeaParser
from whonetd.core.samples import GnssFix

DATA = Path(__file__).parent / "data"
DRIVE = DATA / "coventry_drive.nmea"
MIX = DATA / "receiver_mix.nmea"

# The drive: a straight line near Coventry at 50 km/h, 1 Hz, 20 s.
DRIVE_START = (52.40680, -1.51970)
DRIVE_SPEED_MPS = 13.9
DRIVE_COURSE_DEG = 60.0
DRIVE_EPOCHS = 20
DRIVE_START_TOD = (10, 15, 30)
EARTH_M_PER_DEG = 111_320.0


def sentence(body: str) -> str:
    """``$body*hh`` with the XOR checksum of ``body``."""
    value = reduce(lambda acc, ch: acc ^ ch, body.encode("ascii"), 0)
    return f"${body}*{value:02X}"


def ddmm(value: float, is_lat: bool) -> tuple[str, str]:
    """Degrees as NMEA ``ddmm.mmmmm``/``dddmm.mmmmm`` and hemisphere letter."""
    hemisphere = ("N" if value >= 0 else "S") if is_lat else ("E" if value >= 0 else "W")
    value = abs(value)
    degrees = int(value)
    minutes = (value - degrees) * 60.0
    width = 2 if is_lat else 3
    return f"{degrees:0{width}d}{minutes:08.5f}", hemisphere


def drive_truth(i: int) -> tuple[float, float]:
    """Latitude and longitude (deg) of the drive at epoch ``i``."""
    lat0, lon0 = DRIVE_START
    dist = DRIVE_SPEED_MPS * i
    north = dist * math.cos(math.radians(DRIVE_COURSE_DEG))
    east = dist * math.sin(math.radians(DRIVE_COURSE_DEG))
    return (
        lat0 + north / EARTH_M_PER_DEG,
        lon0 + east / (EARTH_M_PER_DEG * math.cos(math.radians(lat0))),
    )


def _tod(i: int) -> str:
    """UTC time of day of epoch ``i`` as ``hhmmss.ss``."""
    h, m, s = DRIVE_START_TOD
    total = h * 3600 + m * 60 + s + i
    return f"{total // 3600:02d}{total % 3600 // 60:02d}{total % 60:02d}.00"


GSV = (
    "GPGSV,3,1,10,02,45,120,42,05,30,200,40,07,61,301,45,09,15,050,35",
    "GPGSV,3,2,10,13,70,010,46,15,25,260,38,20,40,180,41,24,10,100,30",
    "GPGSV,3,3,10,29,05,330,,30,55,330,44",
)


def drive_lines() -> list[str]:
    """A u-blox-like GP receiver at 1 Hz: RMC, VTG, GGA, GSA, GSV x3 per epoch."""
    lines = []
    knots = DRIVE_SPEED_MPS / KNOT_MPS
    for i in range(DRIVE_EPOCHS):
        lat, lon = drive_truth(i)
        la, lh = ddmm(lat, True)
        lo, oh = ddmm(lon, False)
        tod = _tod(i)
        lines.append(
            sentence(
                f"GPRMC,{tod},A,{la},{lh},{lo},{oh},{knots:.3f},{DRIVE_COURSE_DEG:.2f},121226,,,A"
            )
        )
        lines.append(
            sentence(f"GPVTG,{DRIVE_COURSE_DEG:.2f},T,,M,{knots:.3f},N,{knots * 1.852:.3f},K,A")
        )
        lines.append(sentence(f"GPGGA,{tod},{la},{lh},{lo},{oh},1,09,0.92,95.4,M,48.1,M,,"))
        lines.append(sentence("GPGSA,A,3,02,05,07,09,13,15,20,24,30,,,,1.61,0.92,1.32"))
        lines.extend(sentence(body) for body in GSV)
    return lines


def mix_lines() -> list[bytes]:
    """A multi-GNSS (GN talker, NMEA 4.10) receiver's start-up, with damaged lines.

    Epoch 0 has no fix, epochs 1-2 are 3D fixes, epoch 3 a 2D fix (GNS instead of GGA),
    and between them: a bad checksum, a truncated line, a UBX binary burst, garbage before
    a '$', a non-numeric latitude, an out-of-range latitude and a proprietary sentence.
    """
    lat, lon = 52.40810, -1.51020

    def pos(i: int) -> str:
        la, lh = ddmm(lat + i * 1e-4, True)
        lo, oh = ddmm(lon + i * 1e-4, False)
        return f"{la},{lh},{lo},{oh}"

    def tod(i: int) -> str:
        return f"0930{i:02d}.00"

    out = [
        sentence("GNTXT,01,01,02,u-blox AG - www.u-blox.com"),
        sentence(f"GNRMC,{tod(0)},V,,,,,,,121226,,,N,V"),
        sentence("GNVTG,,,,,,,,,N"),
        sentence(f"GNGGA,{tod(0)},,,,,0,00,99.99,,,,,,"),
        sentence("GNGSA,A,1,,,,,,,,,,,,,99.99,99.99,99.99,1"),
        sentence(f"GNRMC,{tod(1)},A,{pos(1)},0.250,,121226,,,A,V"),
        sentence("GNVTG,,T,,M,0.250,N,0.463,K,A"),
        sentence(f"GNGGA,{tod(1)},{pos(1)},1,07,1.45,93.1,M,48.1,M,,"),
        sentence("GNGSA,A,3,02,05,13,20,,,,,,,,,2.40,1.45,1.91,1"),
        sentence("GNGSA,A,3,71,72,,,,,,,,,,,2.40,1.45,1.91,2"),
        sentence("GLGSV,1,1,02,71,40,100,38,72,25,200,33,1"),
        sentence("PUBX,00,093001.00,5224.48600,N,00130.60600,W,93.1,G3,5.1,7.2,0.46,0.0"),
        sentence(f"GNRMC,{tod(2)},A,{pos(2)},5.120,45.10,121226,,,A,V")[:-2] + "00",
        sentence(f"GNGGA,{tod(2)},{pos(2)},1,08,1.20,93.0,M,48.1,M,,"),
        "$GNGGA,093002.00,5224.4",
        "\xb5b\x01\x07\\\x00\x10\x27\xa3\x08\xea\x07\x0c\x0c\x09\x1e",
        "\x00\x00\xff" + sentence("GNGSA,A,3,02,05,13,20,09,,,,,,,,2.10,1.20,1.75,1"),
        sentence(f"GNRMC,{tod(3)},A,{pos(3)},5.000,45.00,121226,,,A,V"),
        sentence(f"GNGNS,{tod(3)},{pos(3)},AN,05,2.50,93.0,48.1,,,V"),
        sentence("GNGSA,A,2,02,05,13,20,09,,,,,,,,3.00,2.50,1.80,1"),
        sentence(f"GNRMC,{tod(4)},A,52x4.49000,N,{pos(4)[13:]},5.000,45.00,121226,,,A,V"),
        sentence(f"GNGGA,{tod(4)},9524.49000,N,{pos(4)[13:]},1,08,1.20,93.0,M,48.1,M,,"),
        "",
    ]
    return [line.encode("latin-1") for line in out]


def write_fixtures() -> None:
    """Rewrite tests/data/*.nmea from the generators (CR LF line ends, as receivers send)."""
    DATA.mkdir(exist_ok=True)
    DRIVE.write_bytes(b"".join(line.encode("ascii") + b"\r\n" for line in drive_lines()))
    MIX.write_bytes(b"".join(line + b"\r\n" for line in mix_lines()))


def feed_all(parser: NmeaParser, lines: list[str]) -> list[GnssFix]:
    """Feed lines stamped 0.1 s apart (receive time) and collect the fixes, flush included."""
    fixes = [fix for i, line in enumerate(lines) if (fix := parser.feed(line, 100.0 + 0.1 * i))]
    last = parser.flush()
    return fixes + ([last] if last else [])


def read_fixture(path: Path) -> list[str]:
    """A fixture's lines as a serial reader sees them (ASCII, undecodable bytes replaced)."""
    return [line.decode("ascii", "replace") for line in path.read_bytes().split(b"\n")]


def test_fixtures_match_their_generators() -> None:
    assert DRIVE.read_bytes() == b"".join(s.encode() + b"\r\n" for s in drive_lines())
    assert MIX.read_bytes() == b"".join(line + b"\r\n" for line in mix_lines())


def test_drive_gives_one_fix_per_epoch_with_position_speed_course() -> None:
    parser = NmeaParser()
    fixes = feed_all(parser, read_fixture(DRIVE))
    assert len(fixes) == DRIVE_EPOCHS
    for i, fix in enumerate(fixes):
        lat, lon = drive_truth(i)
        assert fix.lat == pytest.approx(lat, abs=2e-7)
        assert fix.lon == pytest.approx(lon, abs=2e-7)
        assert fix.fix_type == 3
        assert fix.hdop == pytest.approx(0.92)
        assert fix.speed_mps == pytest.approx(DRIVE_SPEED_MPS, abs=1e-3)
        assert fix.course_deg == pytest.approx(DRIVE_COURSE_DEG)
    assert parser.counters["fixes"] == DRIVE_EPOCHS
    assert parser.counters["unsupported"] == 3 * DRIVE_EPOCHS
    bad = [name for name in COUNTERS if name not in ("lines", "sentences", "fixes", "unsupported")]
    assert {name: parser.counters[name] for name in bad if parser.counters[name]} == {"empty": 1}


def test_fix_is_stamped_with_first_sentence_and_returned_when_epoch_complete() -> None:
    parser = NmeaParser()
    lines = drive_lines()
    per_epoch = 7
    results = [parser.feed(line, float(i)) for i, line in enumerate(lines)]
    returned_at = [i for i, fix in enumerate(results) if fix is not None]
    # Epoch 0 closes when epoch 1 starts (line 7); then each closes on its GGA (3rd line).
    assert returned_at[0] == per_epoch
    assert returned_at[1:] == [per_epoch * k + 2 for k in range(1, DRIVE_EPOCHS)]
    stamps = [fix.t for fix in results if fix is not None]
    assert stamps == [float(per_epoch * k) for k in range(DRIVE_EPOCHS)]


def test_gga_only_receiver_gets_a_fix_on_every_gga() -> None:
    parser = NmeaParser()
    gga = [line for line in drive_lines() if "GGA" in line]
    results = [parser.feed(line, float(i)) for i, line in enumerate(gga)]
    assert results[0] is None
    assert all(fix is not None for fix in results[1:])
    fix = results[5]
    assert fix is not None
    assert fix.t == 5.0
    assert fix.speed_mps is None and fix.course_deg is None
    assert fix.hdop == pytest.approx(0.92)
    # The first epoch, closed by the second's GGA, gives way to it: one fix per line.
    assert parser.counters["superseded"] == 1
    assert parser.counters["fixes"] == DRIVE_EPOCHS - 1


def test_lost_rmc_delays_that_epoch_to_the_next_and_loses_nothing() -> None:
    lines = drive_lines()
    lost = 7 * 5  # epoch 5's RMC
    assert "RMC" in lines[lost]
    parser = NmeaParser()
    results = [parser.feed(line, float(i)) for i, line in enumerate(lines) if i != lost]
    fixes = [fix for fix in results if fix is not None]
    assert len(fixes) == DRIVE_EPOCHS
    assert results.index(fixes[5]) == 7 * 6 - 1  # returned by epoch 6's RMC
    assert fixes[5].t == 7 * 5 + 2  # its GGA's receive time
    # Its VTG came before its first position sentence: it cannot be placed, so no speed.
    assert fixes[5].speed_mps is None
    assert fixes[5].lat == pytest.approx(drive_truth(5)[0], abs=2e-7)
    assert parser.counters["superseded"] == 0


def test_receiver_mix_counts_every_damage_and_keeps_the_fixes() -> None:
    parser = NmeaParser()
    fixes = feed_all(parser, read_fixture(MIX))
    assert [(round(f.lat, 6), round(f.lon, 6), f.fix_type) for f in fixes] == [
        (52.4082, -1.5101, 3),
        (52.4083, -1.51, 3),
        (52.4084, -1.5099, 2),
    ]
    first, second, third = fixes
    assert first.speed_mps == pytest.approx(0.25 * KNOT_MPS)
    assert first.course_deg is None
    assert first.hdop == pytest.approx(1.45)
    # Epoch 2's RMC had a bad checksum: the fix comes from GGA alone.
    assert second.speed_mps is None
    assert second.hdop == pytest.approx(1.20)
    # Epoch 3: RMC + GNS (no GGA, so it closes at the end); its GSA said 2D before that.
    assert third.speed_mps == pytest.approx(5.0 * KNOT_MPS)
    assert third.course_deg == pytest.approx(45.0)
    assert third.hdop == pytest.approx(2.5)
    counts = {name: n for name, n in parser.counters.items() if n}
    assert counts == {
        "lines": 24,
        "sentences": 19,
        "fixes": 3,
        "empty": 2,
        "garbage": 1,
        "bad_checksum": 1,
        "missing_checksum": 1,
        "bad_field": 1,
        "out_of_range": 1,
        "unsupported": 3,
        "no_fix": 1,
        "resync": 1,
    }


@pytest.mark.parametrize(
    ("lat", "lon"),
    [(-33.86882, 151.20929), (-34.60372, -58.38159), (40.71278, -74.00601), (0.5, 0.5)],
)
def test_hemispheres_give_signed_degrees(lat: float, lon: float) -> None:
    la, lh = ddmm(lat, True)
    lo, oh = ddmm(lon, False)
    parser = NmeaParser()
    parser.feed(sentence(f"GPGGA,120000.00,{la},{lh},{lo},{oh},1,10,0.8,20.0,M,30.0,M,,"), 1.0)
    fix = parser.flush()
    assert fix is not None
    assert (fix.lat, fix.lon) == (pytest.approx(lat, abs=1e-7), pytest.approx(lon, abs=1e-7))


def test_rmc_speed_in_knots_becomes_metres_per_second() -> None:
    parser = NmeaParser()
    parser.feed(sentence("GPRMC,120000.00,A,5224.40800,N,00131.18200,W,100.0,359.9,121226,,"), 0.0)
    fix = parser.flush()
    assert fix is not None
    assert fix.speed_mps == pytest.approx(51.4444, abs=1e-4)
    assert fix.course_deg == pytest.approx(359.9)
    assert fix.hdop is None and fix.fix_type == 3


def test_quality_zero_and_void_status_are_not_fixes() -> None:
    parser = NmeaParser()
    gga0 = sentence("GPGGA,120000.00,5224.40800,N,00131.18200,W,0,00,99.9,,,,,,")
    rmc_v = sentence("GPRMC,120001.00,V,5224.40800,N,00131.18200,W,0.0,,121226,,,N")
    estimated = sentence("GPGGA,120002.00,5224.40800,N,00131.18200,W,6,00,,95.0,M,48.0,M,,")
    assert [parser.feed(line, float(i)) for i, line in enumerate([gga0, rmc_v, estimated])] == [
        None,
        None,
        None,
    ]
    assert parser.flush() is None
    assert parser.counters["no_fix"] == 2
    assert parser.counters["estimated"] == 1
    assert parser.counters["fixes"] == 0


def test_no_fix_sentences_without_time_are_no_fix_not_bad_fields() -> None:
    parser = NmeaParser()
    parser.feed(sentence("GPRMC,,V,,,,,,,,,,N"), 0.0)
    parser.feed(sentence("GPGGA,,,,,,0,00,99.99,,,,,,"), 0.1)
    parser.feed(sentence("GPGGA,,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"), 0.2)
    assert parser.flush() is None
    assert parser.counters["no_fix"] == 2
    assert parser.counters["bad_field"] == 1  # a fix claimed without a time is damaged


def test_void_rmc_vetoes_the_gga_of_the_same_epoch() -> None:
    parser = NmeaParser()
    parser.feed(sentence("GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"), 0)
    parser.feed(sentence("GPRMC,120000.00,V,5224.40800,N,00131.18200,W,0.0,,121226,,,N"), 0.1)
    assert parser.flush() is None
    assert parser.counters["no_fix"] == 1


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (
            sentence("GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,")[:-2]
            + "5A",
            "bad_checksum",
        ),
        ("$GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,*G1", "bad_checksum"),
        (
            "$GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,",
            "missing_checksum",
        ),
        (sentence("GPGGA,120000.00,5224.40800,N"), "truncated"),
        (
            sentence("GPGGA,12a000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"),
            "bad_field",
        ),
        (
            sentence("GPGGA,120000.00,5224.40800,Q,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"),
            "bad_field",
        ),
        (
            sentence("GPGGA,120000.00,5264.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"),
            "bad_field",
        ),
        (
            sentence("GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,nan,95.0,M,48.0,M,,"),
            "bad_field",
        ),
        (
            sentence("GPGGA,120000.00,9100.00000,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"),
            "out_of_range",
        ),
        (
            sentence("GPGGA,120000.00,5224.40800,N,18100.00000,W,1,08,1.0,95.0,M,48.0,M,,"),
            "out_of_range",
        ),
        (sentence("GPRMC,120000.00,A,5224.40800,N,00131.18200,W,-3.0,10.0,121226,,"), "bad_field"),
        (sentence("GPRMC,120000.00,A,5224.40800,N,00131.18200,W,3.0,400.0,121226,,"), "bad_field"),
        (sentence("GPGGA," + "9" * 130), "too_long"),
        ("GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,*4B", "garbage"),
        ("$GPGGA,120000.00,52\x0124.40800,N*00", "garbage"),
        (sentence("gpgga,1"), "garbage"),
    ],
)
def test_bad_sentences_are_counted_by_reason(line: str, reason: str) -> None:
    parser = NmeaParser()
    assert parser.feed(line, 0.0) is None
    assert parser.flush() is None
    assert {name: n for name, n in parser.counters.items() if n and name != "sentences"} == {
        "lines": 1,
        reason: 1,
    }


def test_checksum_is_optional_when_not_required() -> None:
    parser = NmeaParser(require_checksum=False)
    parser.feed("$GPGGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,", 0.0)
    fix = parser.flush()
    assert fix is not None
    assert fix.lat == pytest.approx(52.4068)


def test_lowercase_hex_checksum_and_all_talkers_accepted() -> None:
    for talker in ("GP", "GN", "GL", "GA", "BD", "GB", "GQ"):
        parser = NmeaParser()
        line = sentence(
            f"{talker}GGA,120000.00,5224.40800,N,00131.18200,W,1,08,1.0,95.0,M,48.0,M,,"
        )
        parser.feed(line[:-2] + line[-2:].lower(), 0.0)
        assert parser.flush() is not None, talker


def test_random_garbage_never_raises_and_every_line_is_accounted_for() -> None:
    rng = random.Random(20261212)
    good = drive_lines()
    parser = NmeaParser()
    for i in range(3000):
        kind = rng.randrange(4)
        if kind == 0:
            line = "".join(chr(rng.randrange(256)) for _ in range(rng.randrange(100)))
        elif kind == 1:
            base = rng.choice(good)
            cut = rng.randrange(len(base))
            line = base[:cut] + chr(rng.randrange(32, 127)) + base[cut + 1 :]
        elif kind == 2:
            line = rng.choice(good)[: rng.randrange(1, 80)]
        else:
            line = rng.choice(good)
        parser.feed(line, float(i))
    parser.flush()
    counts = parser.counters
    assert counts["lines"] == 3000
    refused = sum(
        counts[name] for name in ("garbage", "too_long", "missing_checksum", "bad_checksum")
    )
    assert counts["lines"] == counts["empty"] + refused + counts["sentences"]
    assert counts["fixes"] > 0


if __name__ == "__main__":
    write_fixtures()
