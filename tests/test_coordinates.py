"""A car's own GNSS on CAN, as head units send it: degrees and minutes in separate signals,
hemispheres that carry the sign near the equator and Greenwich, and positions the head unit
inferred by its own dead reckoning, which are no GNSS fix."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from helpers import FORD_DBC, REFERENCE_CONFIG, REFERENCE_DBC, T0, write_config

from whonetd.config import load_config
from whonetd.core.samples import GnssFix
from whonetd.core.signals import Decoder
from whonetd.errors import ConfigError
from whonetd.shell.loaders import load_decoder

#: A head unit's navigation frames in the shape Ford's APIMGPS_Data_Nav frames have (a
#: layout written for these tests): each coordinate as signed whole degrees (the offset
#: makes them signed), whole minutes and decimal minutes, with a hemisphere beside it; and
#: whether the position is the receiver's or the head unit's own inference.
HEAD_UNIT = """VERSION ""
NS_ :
BS_:
BU_: NAV
BO_ 768 NAV_POS: 8 NAV
 SG_ LAT_DEG : 0|8@1+ (1,-89) [-89|164] "Degrees" Vector__XXX
 SG_ LAT_MIN : 8|6@1+ (1,0) [0|61] "Minutes" Vector__XXX
 SG_ LAT_MIN_DEC : 14|14@1+ (0.0001,0) [0|1.6381] "Minutes" Vector__XXX
 SG_ LAT_HEMI : 28|2@1+ (1,0) [0|3] "" Vector__XXX
 SG_ LON_DEG : 30|9@1+ (1,-179) [-179|330] "Degrees" Vector__XXX
 SG_ LON_MIN : 39|6@1+ (1,0) [0|61] "Minutes" Vector__XXX
 SG_ LON_MIN_DEC : 45|14@1+ (0.0001,0) [0|1.6381] "Minutes" Vector__XXX
 SG_ LON_HEMI : 59|2@1+ (1,0) [0|3] "" Vector__XXX
BO_ 769 NAV_STATUS: 8 NAV
 SG_ DIMENSION : 0|3@1+ (1,0) [0|7] "" Vector__XXX
 SG_ INFERRED : 3|1@1+ (1,0) [0|1] "" Vector__XXX
 SG_ SPEED : 8|8@1+ (1,0) [0|253] "MPH" Vector__XXX
 SG_ HEADING : 16|16@1+ (0.01,0) [0|655.33] "Degrees" Vector__XXX
 SG_ HDOP : 32|5@1+ (0.1,0) [0|3.1] "" Vector__XXX
VAL_ 768 LAT_HEMI 3 "Fault" 2 "Northern" 1 "Southern" 0 "Invalid" ;
VAL_ 768 LON_HEMI 3 "Fault" 2 "Western" 1 "Eastern" 0 "Invalid" ;
VAL_ 769 INFERRED 1 "Inferred_Position" 0 "Actual_Position" ;
"""

SIGNALS = """
gnss_lat = ["NAV_POS.LAT_DEG", "NAV_POS.LAT_MIN", "NAV_POS.LAT_MIN_DEC"]
gnss_lon = ["NAV_POS.LON_DEG", "NAV_POS.LON_MIN", "NAV_POS.LON_MIN_DEC"]
gnss_lat_dir = "NAV_POS.LAT_HEMI"
gnss_lon_dir = "NAV_POS.LON_HEMI"
gnss_fix = "NAV_STATUS.DIMENSION"
gnss_quality = "NAV_STATUS.INFERRED"
gnss_speed = "NAV_STATUS.SPEED"
gnss_course = "NAV_STATUS.HEADING"
gnss_hdop = "NAV_STATUS.HDOP"
"""


def _config_text(dbc: Path, signals: str = SIGNALS, units: str = "") -> str:
    """The reference config with its GNSS roles replaced by ``signals`` on ``dbc``."""
    lines = [line for line in REFERENCE_CONFIG.splitlines() if not line.startswith("gnss_")]
    text = "\n".join(lines).replace("[signals]", "[signals]" + signals)
    text = text.replace('dbc = ["', f'dbc = ["{dbc}", "', 1)
    return text + (f"\n[units]\n{units}\n" if units else "\n")


def _decoder(tmp_path: Path, signals: str = SIGNALS, units: str = "") -> Decoder:
    dbc = tmp_path / "head_unit.dbc"
    dbc.write_text(HEAD_UNIT)
    config = load_config(write_config(tmp_path / "c.toml", _config_text(dbc, signals, units)))
    return load_decoder(config)


def _frame(message: Any, t: float, values: dict[str, float], *, strict: bool = True) -> can.Message:
    """A frame of the cantools ``message`` with ``values``, stamped ``t``."""
    data = message.encode(values, strict=strict)
    return can.Message(
        timestamp=t, arbitration_id=message.frame_id, is_extended_id=False, data=data
    )


def _parts(value: float) -> tuple[int, int, float]:
    """Signed whole degrees, whole minutes and decimal minutes of a coordinate."""
    degrees = math.trunc(value)
    minutes = (abs(value) - abs(degrees)) * 60.0
    whole = math.floor(minutes)
    return degrees, whole, round(minutes - whole, 4)


def _nav(
    db: cantools.database.Database,
    t: float,
    lat: float,
    lon: float,
    *,
    lat_hemi: int | None = None,
    lon_hemi: int | None = None,
    inferred: int = 0,
    speed_mph: float = 30.0,
    heading: float = 90.0,
    hdop: float = 0.8,
) -> list[can.Message]:
    """A head unit's status then position frame for ``lat``/``lon`` (hemispheres by sign
    unless given)."""
    lat_deg, lat_min, lat_dec = _parts(lat)
    lon_deg, lon_min, lon_dec = _parts(lon)
    status = db.get_message_by_name("NAV_STATUS")
    pos = db.get_message_by_name("NAV_POS")
    values = {
        "LAT_DEG": lat_deg,
        "LAT_MIN": lat_min,
        "LAT_MIN_DEC": lat_dec,
        "LAT_HEMI": lat_hemi if lat_hemi is not None else (1 if lat < 0 else 2),
        "LON_DEG": lon_deg,
        "LON_MIN": lon_min,
        "LON_MIN_DEC": lon_dec,
        "LON_HEMI": lon_hemi if lon_hemi is not None else (2 if lon < 0 else 1),
    }
    state = {"DIMENSION": 3, "INFERRED": inferred, "SPEED": speed_mph, "HEADING": heading}
    return [_frame(status, t, {**state, "HDOP": hdop}), _frame(pos, t + 0.001, values)]


def _fixes(decoder: Decoder, frames: list[can.Message]) -> list[GnssFix]:
    out = []
    for msg in frames:
        out += [s for s in decoder.decode(msg) if isinstance(s, GnssFix)]
    return out


DB = cantools.database.load_string(HEAD_UNIT)


@pytest.mark.parametrize(
    ("lat", "lon"),
    [
        (52.4081, -1.5106),  # Coventry, where the paper's car drove
        (51.5072, -0.1276),  # London: the longitude's degrees read 0, the hemisphere signs it
        (0.3476, 32.5825),  # Kampala: the latitude's degrees read 0
        (-33.8688, 151.2093),  # Sydney
        (-0.1807, -78.4678),  # Quito
    ],
)
def test_degrees_and_minutes_make_one_coordinate_signed_by_its_hemisphere(
    tmp_path: Path, lat: float, lon: float
) -> None:
    decoder = _decoder(tmp_path)
    [fix] = _fixes(decoder, _nav(DB, T0, lat, lon))
    # the decimal minutes' step is 1e-4 minutes: 0.19 m of latitude
    assert fix.lat == pytest.approx(lat, abs=1e-6) and fix.lon == pytest.approx(lon, abs=1e-6)
    assert fix.speed_mps == pytest.approx(30.0 * 0.44704)
    assert fix.course_deg == pytest.approx(90.0) and fix.hdop == pytest.approx(0.8)
    assert decoder.counters.invalid == 0 and decoder.counters.gnss_no_fix == 0


def test_without_the_hemisphere_the_degrees_sign_it(tmp_path: Path) -> None:
    """The degrees alone carry the sign a degree or more from the equator and Greenwich;
    nearer, only a hemisphere can (London's -0.13 degrees would read east)."""
    signals = "\n".join(line for line in SIGNALS.splitlines() if "_dir" not in line)
    decoder = _decoder(tmp_path, signals)
    [coventry] = _fixes(decoder, _nav(DB, T0, 52.4081, -1.5106))
    assert coventry.lon == pytest.approx(-1.5106, abs=1e-6)
    [london] = _fixes(decoder, _nav(DB, T0 + 1.0, 51.5072, -0.1276))
    assert london.lon == pytest.approx(+0.1276, abs=1e-6)


def test_a_position_without_a_hemisphere_or_against_it_is_no_fix(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path)
    assert _fixes(decoder, _nav(DB, T0, 51.5072, -0.1276, lon_hemi=0)) == []  # "Invalid"
    assert _fixes(decoder, _nav(DB, T0 + 1.0, 51.5072, -0.1276, lon_hemi=3)) == []  # "Fault"
    # whole degrees of -1 say west, the hemisphere east: one of them is wrong
    assert _fixes(decoder, _nav(DB, T0 + 2.0, 52.4081, -1.5106, lon_hemi=1)) == []
    assert decoder.counters.by_reason == {
        "no_hemisphere:gnss_lon": 2,
        "hemisphere_disagrees:gnss_lon": 1,
    }
    assert len(_fixes(decoder, _nav(DB, T0 + 3.0, 52.4081, -1.5106))) == 1


def test_a_position_the_head_unit_inferred_is_no_gnss_fix(tmp_path: Path) -> None:
    """Head units go on with their own dead reckoning in a tunnel and flag it (Ford's
    ``GPS_Actual_vs_Infer_pos``); fused as GNSS it would take the outage away from the
    filter's own dead reckoning and its honest uncertainty."""
    decoder = _decoder(tmp_path)
    assert _fixes(decoder, _nav(DB, T0, 52.4081, -1.5106, inferred=1)) == []
    assert decoder.counters.gnss_no_fix == 1
    assert decoder.counters.by_reason == {"bad_quality:gnss": 1}
    assert len(_fixes(decoder, _nav(DB, T0 + 1.0, 52.4081, -1.5106))) == 1
    decoder = _decoder(tmp_path, units="gnss_quality_good = [1]")
    assert len(_fixes(decoder, _nav(DB, T0, 52.4081, -1.5106, inferred=1))) == 1


def test_a_part_out_of_its_range_leaves_the_coordinate_out(tmp_path: Path) -> None:
    """Ford's minutes read 62 "Unknown" and 63 "Fault" (outside [0|61]): such a position
    is counted and never fused with a minute missing (up to a degree, 110 km)."""
    decoder = _decoder(tmp_path)
    status, pos = _nav(DB, T0, 52.4081, -1.5106)
    values = DB.decode_message("NAV_POS", pos.data, decode_choices=False)
    bad = _frame(DB.get_message_by_name("NAV_POS"), pos.timestamp, {**values, "LAT_MIN": 63},
                 strict=False)  # fmt: skip
    assert _fixes(decoder, [status, bad]) == []
    assert decoder.counters.by_reason == {"not_available:gnss_lat+1": 1}


def test_minutes_and_radians_convert_by_their_unit(tmp_path: Path) -> None:
    text = HEAD_UNIT + (
        'BO_ 770 RAD_POS: 8 NAV\n SG_ LAT : 0|32@1- (1e-9,0) [-1.58|1.58] "rad" Vector__XXX\n'
        ' SG_ LON : 32|32@1- (1e-9,0) [-3.15|3.15] "radians" Vector__XXX\n'
        'BO_ 771 MIN_POS: 8 NAV\n SG_ LAT : 0|32@1- (1e-5,0) [-5400|5400] "min" Vector__XXX\n'
        ' SG_ LON : 32|32@1- (1e-5,0) [-10800|10800] "arcmin" Vector__XXX\n'
    )
    db = cantools.database.load_string(text)
    for name, per_degree in (("RAD_POS", math.pi / 180), ("MIN_POS", 60.0)):
        dbc = tmp_path / f"{name}.dbc"
        dbc.write_text(text)
        signals = f'\ngnss_lat = "{name}.LAT"\ngnss_lon = "{name}.LON"\n'
        config = _config_text(dbc, signals)
        decoder = load_decoder(load_config(write_config(tmp_path / f"{name}.toml", config)))
        values = {"LAT": 52.4081 * per_degree, "LON": -1.5106 * per_degree}
        [fix] = decoder.decode(_frame(db.get_message_by_name(name), T0, values))
        assert fix.lat == pytest.approx(52.4081, abs=1e-6)
        assert fix.lon == pytest.approx(-1.5106, abs=1e-6)


@pytest.mark.parametrize(
    ("signals", "units", "fault"),
    [
        (
            SIGNALS.replace('"NAV_POS.LAT_MIN_DEC"]', '"NAV_STATUS.HDOP"]'),
            "",
            "[signals] gnss_lat: the parts of a coordinate must be signals of one message",
        ),
        (
            SIGNALS.replace('"NAV_POS.LAT_MIN_DEC"]', '"NAV_POS.LAT_MIN_DEC", "A.B", "C.D"]'),
            "",
            '[signals] gnss_lat: expected 1 to 4 "MESSAGE.SIGNAL" parts, got 5',
        ),
        (
            SIGNALS.replace('"NAV_POS.LAT_MIN",', "3,"),
            "",
            '[signals] gnss_lat: expected "MESSAGE.SIGNAL", got 3',
        ),
        (
            SIGNALS.replace('"NAV_POS.LON_HEMI"', '"NAV_STATUS.DIMENSION"'),
            "",
            "[units] gnss_lon_dir_negative: needed for gnss_lon_dir (DIMENSION has no value "
            "table naming both west and east)",
        ),
        (
            SIGNALS.replace('quality = "NAV_STATUS.INFERRED"', 'quality = "NAV_STATUS.DIMENSION"'),
            "",
            "[units] gnss_quality_good: needed for gnss_quality (DIMENSION has no value named "
            "OK or valid in its DBC value table)",
        ),
    ],
)  # fmt: skip
def test_a_coordinate_mapping_that_cannot_work_is_a_setup_error(
    tmp_path: Path, signals: str, units: str, fault: str
) -> None:
    with pytest.raises(ConfigError) as err:
        _decoder(tmp_path, signals, units)
    assert fault in str(err.value)


def test_a_hemisphere_without_a_value_table_takes_the_configured_value(tmp_path: Path) -> None:
    signals = SIGNALS.replace(
        'gnss_lon_dir = "NAV_POS.LON_HEMI"', 'gnss_lon_dir = "NAV_STATUS.INFERRED"'
    ).replace('gnss_quality = "NAV_STATUS.INFERRED"\n', "")
    decoder = _decoder(tmp_path, signals, "gnss_lon_dir_negative = 1")
    status, pos = _nav(DB, T0, 51.5072, -0.1276, inferred=1)  # 1: west
    [fix] = _fixes(decoder, [status, pos])
    assert fix.lon == pytest.approx(-0.1276, abs=1e-6)
    status, pos = _nav(DB, T0 + 1.0, 51.5072, 0.1276, inferred=0)
    [fix] = _fixes(decoder, [status, pos])
    assert fix.lon == pytest.approx(0.1276, abs=1e-6)


def test_a_replayed_drive_from_the_head_units_frames_ends_where_the_reference_layouts_does(
    tmp_path: Path,
) -> None:
    """A simulated drive across the Greenwich meridian, its fixes once in the reference
    layout and once as the head unit sends them (minutes, hemispheres, mph), each replayed
    through the command line: the fixes agree to the head unit's resolution."""
    from helpers import straight_drive

    from whonetd.run.cli import main

    reference = cantools.database.load_file(str(REFERENCE_DBC))
    drive = straight_drive(30.0, speed_mps=20.0, course_deg=90.0, lat0=51.48, lon0=-0.004)
    other: list[can.Message] = []
    pending: dict[str, float] = {}
    for msg in drive:
        if msg.arbitration_id == 0x3C1:
            pending = reference.decode_message(msg.arbitration_id, msg.data)
            continue
        if msg.arbitration_id == 0x3C0:
            pos = reference.decode_message(msg.arbitration_id, msg.data)
            other += _nav(DB, msg.timestamp - 0.001, pos["LATITUDE"], pos["LONGITUDE"],
                          speed_mph=round(pending["SPEED"] / 0.44704), heading=pending["COURSE"],
                          hdop=pending["HDOP"])  # fmt: skip
            continue
        other.append(msg)
    logs = {}
    for name, frames in (("reference", drive), ("head_unit", other)):
        path = tmp_path / f"{name}.blf"
        with can.Logger(str(path)) as writer:
            for msg in frames:
                writer.on_message_received(msg)
        logs[name] = path
    dbc = tmp_path / "head_unit.dbc"
    dbc.write_text(HEAD_UNIT)
    configs = {
        "reference": write_config(tmp_path / "ref.toml", REFERENCE_CONFIG),
        "head_unit": write_config(tmp_path / "hu.toml", _config_text(dbc)),
    }
    fixes = {}
    for name in logs:
        out = tmp_path / f"{name}.jsonl"
        args = ["--config", str(configs[name]), "--replay", str(logs[name]), "--fast"]
        assert main([*args, "--model", "none", "--output-jsonl", str(out)]) == 0
        fixes[name] = [json.loads(line) for line in out.read_text().splitlines()]
    ref, hu = fixes["reference"], fixes["head_unit"]
    assert len(ref) == len(hu) == 300
    lons = [f["lon"] for f in ref if "lon" in f]
    assert len(lons) > 250 and min(lons) < 0.0 < max(lons)  # it crossed the meridian
    far = max(
        math.hypot((a["lat"] - b["lat"]) * 111_200, (a["lon"] - b["lon"]) * 69_300)
        for a, b in zip(ref, hu, strict=True)
        if "lat" in a
    )
    assert far < 0.5  # the head unit's steps: 0.19 m of latitude, 0.5 mph of speed
    assert [f["mode"] for f in hu] == [f["mode"] for f in ref]
    assert abs(hu[-1]["eph"] - ref[-1]["eph"]) < 0.05


@pytest.mark.skipif(not FORD_DBC.is_file(), reason=f"real Ford DBC not found at {FORD_DBC}")
def test_fords_head_unit_position_maps_as_it_is(tmp_path: Path) -> None:
    """Ford's APIMGPS_Data_Nav frames (the shared real DBC): degrees, minutes and decimal
    minutes, hemispheres by the value tables' names, and inferred positions refused."""
    db = cantools.database.load_file(str(FORD_DBC), strict=False)
    signals = """
gnss_lat = ["APIMGPS_Data_Nav_1_FD1.GPS_Latitude_Degrees", "APIMGPS_Data_Nav_1_FD1.GPS_Latitude_Minutes", "APIMGPS_Data_Nav_1_FD1.GPS_Latitude_Min_dec"]
gnss_lon = ["APIMGPS_Data_Nav_1_FD1.GPS_Longitude_Degrees", "APIMGPS_Data_Nav_1_FD1.GPS_Longitude_Minutes", "APIMGPS_Data_Nav_1_FD1.GPS_Longitude_Min_dec"]
gnss_lat_dir = "APIMGPS_Data_Nav_1_FD1.GpsHsphLattSth_D_Actl"
gnss_lon_dir = "APIMGPS_Data_Nav_1_FD1.GpsHsphLongEast_D_Actl"
gnss_quality = "APIMGPS_Data_Nav_2_FD1.GPS_Actual_vs_Infer_pos"
gnss_speed = "APIMGPS_Data_Nav_3_FD1.GPS_Speed"
gnss_course = "APIMGPS_Data_Nav_3_FD1.GPS_Heading"
"""  # noqa: E501
    decoder = load_decoder(
        load_config(write_config(tmp_path / "ford.toml", _config_text(FORD_DBC, signals)))
    )
    nav2 = db.get_message_by_name("APIMGPS_Data_Nav_2_FD1")
    nav3 = db.get_message_by_name("APIMGPS_Data_Nav_3_FD1")
    nav1 = db.get_message_by_name("APIMGPS_Data_Nav_1_FD1")

    def frame(message: Any, t: float, **values: float) -> can.Message:
        full = {s.name: (s.minimum or 0) for s in message.signals} | values
        return _frame(message, t, full, strict=False)

    got = []
    for i, (lat, lon, inferred) in enumerate(
        ((47.629057, -122.342, 0), (51.5072, -0.1276, 0), (51.5072, -0.1276, 1))
    ):
        t = T0 + i
        lat_deg, lat_min, lat_dec = _parts(lat)
        lon_deg, lon_min, lon_dec = _parts(lon)
        got += decoder.decode(frame(nav2, t, GPS_Actual_vs_Infer_pos=inferred))
        got += decoder.decode(frame(nav3, t, GPS_Speed=40, GPS_Heading=267.76))
        got += decoder.decode(
            frame(nav1, t + 0.001, GPS_Latitude_Degrees=lat_deg, GPS_Latitude_Minutes=lat_min,
                  GPS_Latitude_Min_dec=lat_dec, GPS_Longitude_Degrees=lon_deg,
                  GPS_Longitude_Minutes=lon_min, GPS_Longitude_Min_dec=lon_dec,
                  GpsHsphLattSth_D_Actl=2, GpsHsphLongEast_D_Actl=2)
        )  # fmt: skip
    seattle, london = got
    assert (seattle.lat, seattle.lon) == pytest.approx((47.629057, -122.342), abs=2e-6)
    assert (london.lat, london.lon) == pytest.approx((51.5072, -0.1276), abs=2e-6)
    assert seattle.speed_mps == pytest.approx(40 * 0.44704)
    assert decoder.counters.by_reason == {"bad_quality:gnss": 1}


def test_sigma_m_says_how_far_off_a_receiver_is_where_its_hdop_claims_more(
    tmp_path: Path,
) -> None:
    """A head unit's HDOP of 0.8 claims 1.6 m; its positions are the navigation system's,
    coarser than that. ``[gnss] sigma_m`` sets the receiver's 1-sigma per axis instead, and
    ``eph`` says it."""
    from helpers import straight_drive

    from whonetd.run.app import build_pipeline

    frames = straight_drive(30.0)
    ephs = {}
    for sigma in (None, 5.0):
        gnss = "" if sigma is None else f"\n[gnss]\nsigma_m = {sigma}\n"
        config = load_config(write_config(tmp_path / "c.toml", REFERENCE_CONFIG + gnss))
        assert config.gnss.sigma_m == sigma
        pipeline = build_pipeline(config.with_changes(model=None))
        fixes = [fix for msg in frames for fix in pipeline.feed(msg)]
        ephs[sigma] = fixes[-1].eph_m
    assert ephs[5.0] > 2.0 * ephs[None]
    with pytest.raises(ConfigError, match=r"\[gnss\] sigma_m: must be from 0.1 to 100, got 0.0"):
        load_config(write_config(tmp_path / "c.toml", REFERENCE_CONFIG + "\n[gnss]\nsigma_m = 0\n"))


def test_hemisphere_names_are_read_from_the_value_table(tmp_path: Path) -> None:
    """Single letters and German names are hemispheres; "N/A" is not north."""
    text = HEAD_UNIT.replace(
        'VAL_ 768 LAT_HEMI 3 "Fault" 2 "Northern" 1 "Southern" 0 "Invalid" ;',
        'VAL_ 768 LAT_HEMI 3 "N/A" 2 "N" 1 "S" 0 "n_a" ;',
    ).replace(
        'VAL_ 768 LON_HEMI 3 "Fault" 2 "Western" 1 "Eastern" 0 "Invalid" ;',
        'VAL_ 768 LON_HEMI 3 "Fehler" 2 "West" 1 "Ost" 0 "Ungueltig" ;',
    )
    dbc = tmp_path / "head_unit.dbc"
    dbc.write_text(text)
    config = load_config(write_config(tmp_path / "c.toml", _config_text(dbc)))
    decoder = load_decoder(config)
    [fix] = _fixes(decoder, _nav(DB, T0, -0.1807, -0.1276))  # 1 south, 2 west
    assert (fix.lat, fix.lon) == pytest.approx((-0.1807, -0.1276), abs=1e-6)
    assert _fixes(decoder, _nav(DB, T0 + 1, 51.5, -0.1276, lat_hemi=3)) == []
    assert _fixes(decoder, _nav(DB, T0 + 2, 51.5, -0.1276, lon_hemi=3)) == []
    assert decoder.counters.by_reason == {"no_hemisphere:gnss_lat": 1, "no_hemisphere:gnss_lon": 1}


def test_a_magnitude_beside_its_hemisphere_takes_the_hemispheres_sign(tmp_path: Path) -> None:
    """A layout that sends each coordinate as an unsigned magnitude (its range from 0) with
    the hemisphere apart, as NMEA does: the hemisphere signs it, with nothing to disagree."""
    text = HEAD_UNIT + (
        "BO_ 772 ABS_POS: 8 NAV\n"
        ' SG_ LAT : 0|27@1+ (1e-06,0) [0|90] "deg" Vector__XXX\n'
        ' SG_ LAT_NS : 27|1@1+ (1,0) [0|1] "" Vector__XXX\n'
        ' SG_ LON : 28|28@1+ (1e-06,0) [0|180] "deg" Vector__XXX\n'
        ' SG_ LON_EW : 56|1@1+ (1,0) [0|1] "" Vector__XXX\n'
        'VAL_ 772 LAT_NS 1 "S" 0 "N" ;\nVAL_ 772 LON_EW 1 "W" 0 "E" ;\n'
    )
    dbc = tmp_path / "abs.dbc"
    dbc.write_text(text)
    signals = (
        '\ngnss_lat = "ABS_POS.LAT"\ngnss_lon = "ABS_POS.LON"\n'
        'gnss_lat_dir = "ABS_POS.LAT_NS"\ngnss_lon_dir = "ABS_POS.LON_EW"\n'
    )
    config = load_config(write_config(tmp_path / "abs.toml", _config_text(dbc, signals)))
    decoder = load_decoder(config)
    message = cantools.database.load_string(text).get_message_by_name("ABS_POS")
    values = {"LAT": 33.8688, "LAT_NS": 1, "LON": 1.5106, "LON_EW": 1}
    [fix] = decoder.decode(_frame(message, T0, values))
    assert (fix.lat, fix.lon) == pytest.approx((-33.8688, -1.5106), abs=2e-6)
    assert decoder.counters.invalid == 0


def test_with_gnss_from_gpsd_the_head_units_coordinates_are_not_mapped(tmp_path: Path) -> None:
    """With ``[gnss] source = "gpsd"`` the bus's GNSS roles go, their parts with them: the
    live decoder maps only the motion frames, replay the reference layout's GNSS frames."""
    from whonetd.run.daemon import live_config
    from whonetd.shell.record import replay_config

    dbc = tmp_path / "head_unit.dbc"
    dbc.write_text(HEAD_UNIT)
    text = _config_text(dbc) + '[gnss]\nsource = "gpsd"\n'
    config = load_config(write_config(tmp_path / "c.toml", text))
    assert config.coordinate_parts and config.gnss.source == "gpsd"
    live = live_config(config)
    assert live.coordinate_parts == {} and {i for i, _ in load_decoder(live).frame_ids} == {
        0xB0,
        0xB1,
    }
    replayed = replay_config(config)
    assert replayed.coordinate_parts == {}
    assert {i for i, _ in load_decoder(replayed).frame_ids} == {0xB0, 0xB1, 0x3C0, 0x3C1}
