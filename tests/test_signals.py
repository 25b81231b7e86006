"""Decoding through the config mapping, checked against independent encodings (contract §2-3)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import can
import cantools
import pytest
from cantools.database.can import Database, Message, Signal
from helpers import FORD_DBC, REFERENCE_CONFIG, REFERENCE_DBC, T0, encode, write_config

from whonetd.config import load_config
from whonetd.core.samples import GnssFix, WheelSpeeds, YawRate
from whonetd.core.signals import Decoder
from whonetd.shell.loaders import load_decoder

# The contract's table (section 3), typed in independently of dbc/whonet.dbc:
# (message, id, [(signal, start, length, signed, scale, unit, min, max)]).
CONTRACT_TABLE = [
    (
        "WHEEL_SPEEDS",
        0x0B0,
        [
            ("WHEEL_SPEED_FL", 0, 16, True, 0.01, "rad/s", -300, 300),
            ("WHEEL_SPEED_FR", 16, 16, True, 0.01, "rad/s", -300, 300),
            ("WHEEL_SPEED_RL", 32, 16, True, 0.01, "rad/s", -300, 300),
            ("WHEEL_SPEED_RR", 48, 16, True, 0.01, "rad/s", -300, 300),
        ],
    ),
    (
        "YAW_RATE",
        0x0B1,
        [
            ("YAW_RATE", 0, 16, True, 0.0001, "rad/s", -3, 3),
            ("ACCEL_X", 16, 16, True, 0.001, "m/s^2", -30, 30),
            ("ACCEL_Y", 32, 16, True, 0.001, "m/s^2", -30, 30),
        ],
    ),
    (
        "GNSS_POSITION",
        0x3C0,
        [
            ("LATITUDE", 0, 32, True, 1e-7, "deg", -90, 90),
            ("LONGITUDE", 32, 32, True, 1e-7, "deg", -180, 180),
        ],
    ),
    (
        "GNSS_STATUS",
        0x3C1,
        [
            ("FIX_TYPE", 0, 3, False, 1, "", 0, 7),
            ("NUM_SATS", 8, 6, False, 1, "", 0, 63),
            ("HDOP", 16, 8, False, 0.1, "", 0, 25.5),
            ("SPEED", 24, 16, False, 0.01, "m/s", 0, 655.35),
            ("COURSE", 40, 16, False, 0.01, "deg", 0, 360),
        ],
    ),
]


def _contract_db() -> Database:
    messages = []
    for name, frame_id, signals in CONTRACT_TABLE:
        sigs = [
            Signal(
                sig,
                start,
                length,
                byte_order="little_endian",
                is_signed=signed,
                conversion=cantools.database.conversion.BaseConversion.factory(scale, 0),
                minimum=lo,
                maximum=hi,
                unit=unit or None,
            )
            for sig, start, length, signed, scale, unit, lo, hi in signals
        ]
        messages.append(Message(frame_id, name, 8, sigs))
    return Database(messages)


def _decoder(tmp_path: Path, text: str = REFERENCE_CONFIG) -> Decoder:
    return load_decoder(load_config(write_config(tmp_path / "c.toml", text)))


def _frame(db: Database, name: str, t: float, **values: float) -> can.Message:
    message = db.get_message_by_name(name)
    full = {s.name: 0 for s in message.signals} | values
    return can.Message(
        timestamp=t,
        arbitration_id=message.frame_id,
        is_extended_id=False,
        data=message.encode(full),
    )


def test_shipped_dbc_is_exactly_the_contract_table() -> None:
    shipped = cantools.database.load_file(REFERENCE_DBC)
    for name, frame_id, signals in CONTRACT_TABLE:
        message = shipped.get_message_by_name(name)
        assert (message.frame_id, message.length) == (frame_id, 8)
        for sig, start, length, signed, scale, unit, lo, hi in signals:
            s = message.get_signal_by_name(sig)
            assert (s.start, s.length, s.is_signed, s.byte_order) == (
                start,
                length,
                signed,
                "little_endian",
            )
            assert s.scale == pytest.approx(scale) and s.offset == 0
            assert (s.unit or "") == unit and (s.minimum, s.maximum) == (lo, hi)


def test_reference_layout_decodes_independent_encodings(tmp_path: Path) -> None:
    db = _contract_db()
    decoder = _decoder(tmp_path)
    [wheels] = decoder.decode(
        _frame(
            db,
            "WHEEL_SPEEDS",
            T0,
            WHEEL_SPEED_FL=66.67,
            WHEEL_SPEED_FR=-12.34,
            WHEEL_SPEED_RL=0.01,
            WHEEL_SPEED_RR=299.99,
        )
    )
    assert isinstance(wheels, WheelSpeeds) and wheels.t == T0
    assert (wheels.fl, wheels.fr, wheels.rl, wheels.rr) == pytest.approx(
        (66.67, -12.34, 0.01, 299.99), abs=1e-9
    )
    [yaw] = decoder.decode(_frame(db, "YAW_RATE", T0, YAW_RATE=-0.1234))
    assert isinstance(yaw, YawRate) and yaw.rad_s == pytest.approx(-0.1234)
    assert (
        decoder.decode(_frame(db, "GNSS_STATUS", T0, FIX_TYPE=3, HDOP=1.2, SPEED=13.9, COURSE=87.5))
        == []
    )
    [fix] = decoder.decode(
        _frame(db, "GNSS_POSITION", T0 + 0.05, LATITUDE=52.4068123, LONGITUDE=-1.5197456)
    )
    assert isinstance(fix, GnssFix)
    assert (fix.lat, fix.lon) == pytest.approx((52.4068123, -1.5197456), abs=1e-9)
    assert (fix.fix_type, fix.hdop, fix.speed_mps, fix.course_deg) == pytest.approx(
        (3, 1.2, 13.9, 87.5)
    )


def test_unmapped_ids_are_dropped_before_decoding(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path)
    assert decoder.decode(can.Message(timestamp=T0, arbitration_id=0x123, data=b"\xff" * 8)) == []
    assert (
        decoder.decode(
            can.Message(timestamp=T0, arbitration_id=0x0B0, is_extended_id=True, data=bytes(8))
        )
        == []
    )
    assert (decoder.counters.frames, decoder.counters.unmapped) == (2, 2)
    assert decoder.counters.undecodable == 0


def test_a_mapped_id_is_read_from_the_first_channel_it_comes_on(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path)
    first = encode("WHEEL_SPEEDS", T0, WHEEL_SPEED_FL=10.0)
    first.channel = 0
    other = encode("WHEEL_SPEEDS", T0 + 0.002, WHEEL_SPEED_FL=55.0)
    other.channel = 1
    yaw = encode("YAW_RATE", T0 + 0.003, YAW_RATE=0.1)
    yaw.channel = 1  # another ID's first channel is its own
    assert decoder.decode(first)
    assert decoder.decode(other) == []
    assert decoder.decode(yaw)
    assert decoder.counters.other_channel == 1
    assert decoder.counters.by_reason == {"other_channel": 1}
    assert decoder.channel_conflicts == {"WHEEL_SPEEDS": (0, 1)}
    again = encode("WHEEL_SPEEDS", T0 + 0.02, WHEEL_SPEED_FL=10.0)
    again.channel = 0
    assert decoder.decode(again)


def test_wrong_dlc_is_counted_and_skipped(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path)
    good = encode("WHEEL_SPEEDS", T0, WHEEL_SPEED_FL=1)
    short = can.Message(
        timestamp=T0, arbitration_id=0x0B0, is_extended_id=False, data=good.data[:5], dlc=5
    )
    assert decoder.decode(short) == []
    assert decoder.counters.undecodable == 1
    assert decoder.counters.by_reason == {"wrong_dlc": 1}
    assert len(decoder.decode(good)) == 1


def test_values_outside_the_dbc_range_are_invalid(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path)
    raw = bytearray(encode("YAW_RATE", T0, YAW_RATE=0.0).data)
    raw[0:2] = (31000).to_bytes(2, "little", signed=True)  # 3.1 rad/s > max 3
    assert (
        decoder.decode(
            can.Message(timestamp=T0, arbitration_id=0x0B1, is_extended_id=False, data=raw)
        )
        == []
    )
    assert decoder.counters.invalid == 1


def test_an_all_ones_value_outside_the_range_is_invalid_as_not_available(tmp_path: Path) -> None:
    """COURSE is 16 unsigned bits of 0.01 deg in [0, 360]: raw 0xFFFF (655.35) and 400 deg
    are both outside the range, so invalid (contract section 3); the reasons tell the
    sender's "not available" from a wrong value."""
    decoder = _decoder(tmp_path)
    raw = bytearray(encode("GNSS_STATUS", T0, FIX_TYPE=3).data)
    for value, t in ((0xFFFF, T0), (40000, T0 + 0.1)):
        raw[5:7] = value.to_bytes(2, "little")
        msg = can.Message(timestamp=t, arbitration_id=961, is_extended_id=False, data=raw)
        assert decoder.decode(msg) == []
    assert decoder.counters.invalid == 2
    assert decoder.counters.by_reason == {
        "not_available:gnss_course": 1,
        "out_of_range:gnss_course": 1,
    }


def test_gnss_pairs_within_100_ms_and_needs_a_fix_type(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path)
    decoder.decode(encode("GNSS_STATUS", T0, FIX_TYPE=1))
    assert decoder.decode(encode("GNSS_POSITION", T0 + 0.01, LATITUDE=52.0, LONGITUDE=-1.0)) == []
    assert decoder.counters.gnss_no_fix == 1
    decoder.decode(encode("GNSS_STATUS", T0 + 0.1, FIX_TYPE=2))
    [fix] = decoder.decode(encode("GNSS_POSITION", T0 + 0.11, LATITUDE=52.0, LONGITUDE=-1.0))
    assert fix.fix_type == 2
    # The fix type is stale after a second without GNSS_STATUS.
    assert decoder.decode(encode("GNSS_POSITION", T0 + 1.2, LATITUDE=52.0, LONGITUDE=-1.0)) == []


def test_split_lat_lon_frames_pair_only_when_close(tmp_path: Path) -> None:
    dbc = tmp_path / "split.dbc"
    dbc.write_text(
        'VERSION ""\nNS_ :\nBS_:\nBU_: X\n'
        'BO_ 16 LAT: 8 X\n SG_ LAT : 0|32@1- (1e-07,0) [-90|90] "deg" X\n'
        'BO_ 17 LON: 8 X\n SG_ LON : 0|32@1- (1e-07,0) [-180|180] "deg" X\n'
        + REFERENCE_DBC.read_text().split("BU_: ABS GNSS WHONETD\n", 1)[1]
    )
    text = (
        REFERENCE_CONFIG.replace(str(REFERENCE_DBC), "@X@")
        .replace("@DBC@", str(dbc))
        .replace('"GNSS_POSITION.LATITUDE"', '"LAT.LAT"')
        .replace('"GNSS_POSITION.LONGITUDE"', '"LON.LON"')
        .replace('gnss_fix = "GNSS_STATUS.FIX_TYPE"\n', "")
    )
    decoder = _decoder(tmp_path, text)
    db = cantools.database.load_file(dbc)
    assert decoder.decode(_frame(db, "LAT", T0, LAT=52.1)) == []
    assert decoder.decode(_frame(db, "LON", T0 + 0.15, LON=-1.1)) == []  # too far apart
    [fix] = decoder.decode(_frame(db, "LAT", T0 + 0.2, LAT=52.2))
    assert (fix.lat, fix.lon, fix.t) == pytest.approx((52.2, -1.1, T0 + 0.2))


FORD_CONFIG = """
[can]
dbc = ["@FORD@"]
[signals]
wheel_fl = "WheelSpeed.WhlFl_W_Meas"
wheel_fr = "WheelSpeed.WhlFr_W_Meas"
wheel_rl = "WheelSpeed.WhlRl_W_Meas"
wheel_rr = "WheelSpeed.WhlRr_W_Meas"
wheel_dir_fl = "WheelData.WhlDirFl_D_Actl"
wheel_dir_fr = "WheelData.WhlDirFr_D_Actl"
wheel_dir_rl = "WheelData.WhlDirRl_D_Actl"
wheel_dir_rr = "WheelData.WhlDirRr_D_Actl"
[model]
path = "none"
"""


@pytest.mark.skipif(not FORD_DBC.is_file(), reason=f"real Ford DBC not found at {FORD_DBC}")
def test_ford_wheelspeed_big_endian_rad_s_with_direction(tmp_path: Path) -> None:
    decoder = _decoder(tmp_path, FORD_CONFIG.replace("@FORD@", str(FORD_DBC)))
    assert (0x217, False) in decoder.frame_ids and (0x216, False) in decoder.frame_ids
    ford = cantools.database.load_file(FORD_DBC, strict=False)
    [forward] = decoder.decode(
        _frame(
            ford,
            "WheelSpeed",
            T0,
            WhlFl_W_Meas=40.5,
            WhlFr_W_Meas=40.25,
            WhlRl_W_Meas=39.99,
            WhlRr_W_Meas=40.0,
        )
    )
    assert (forward.fl, forward.fr, forward.rl, forward.rr) == pytest.approx(
        (40.5, 40.25, 39.99, 40.0), abs=1e-9
    )
    # WheelData says backward (value table: 1 "Backward") for all four wheels.
    decoder.decode(
        _frame(
            ford,
            "WheelData",
            T0 + 0.01,
            WhlDirFl_D_Actl=1,
            WhlDirFr_D_Actl=1,
            WhlDirRl_D_Actl=1,
            WhlDirRr_D_Actl=1,
        )
    )
    [backward] = decoder.decode(
        _frame(
            ford,
            "WheelSpeed",
            T0 + 0.02,
            WhlFl_W_Meas=3.0,
            WhlFr_W_Meas=3.0,
            WhlRl_W_Meas=3.0,
            WhlRr_W_Meas=3.0,
        )
    )
    assert (backward.fl, backward.rl) == pytest.approx((-3.0, -3.0))


@pytest.mark.skipif(not FORD_DBC.is_file(), reason=f"real Ford DBC not found at {FORD_DBC}")
def test_ford_yaw_rate_is_used_only_while_its_quality_factor_says_ok(tmp_path: Path) -> None:
    """On the real Ford DBC the quality's good value comes from its own value table."""
    text = FORD_CONFIG.replace("@FORD@", str(FORD_DBC)).replace(
        "[model]",
        'yaw_rate = "Yaw_Data_FD1.VehYaw_W_Actl"\n'
        'yaw_rate_quality = "Yaw_Data_FD1.VehYawWActl_D_Qf"\n[model]',
    )
    decoder = _decoder(tmp_path, text)
    ford = cantools.database.load_file(FORD_DBC, strict=False)
    got = [
        decoder.decode(_frame(ford, "Yaw_Data_FD1", T0, VehYawWActl_D_Qf=qf, VehYaw_W_Actl=0.2))
        for qf in (1, 3)
    ]
    assert got[0] == [] and got[1][0].rad_s == pytest.approx(0.2, abs=1e-4)
    assert decoder.counters.by_reason == {"bad_quality:yaw_rate": 1}


TOYOTA_DBC = """VERSION ""
NS_ :
BS_:
BU_: ABS
BO_ 170 WHEEL_SPEEDS: 8 ABS
 SG_ WHEEL_SPEED_FR : 7|16@0+ (0.01,-67.67) [0|250] "kph" XXX
 SG_ WHEEL_SPEED_FL : 23|16@0+ (0.01,-67.67) [0|250] "kph" XXX
 SG_ WHEEL_SPEED_RR : 39|16@0+ (0.01,-67.67) [0|250] "kph" XXX
 SG_ WHEEL_SPEED_RL : 55|16@0+ (0.01,-67.67) [0|250] "kph" XXX
BO_ 36 KINEMATICS: 8 ABS
 SG_ YAW_RATE : 1|10@0+ (1,-512) [-500|500] "deg/sec" XXX
 SG_ ACCEL_Y : 33|10@0+ (1,-512) [-500|500] "" XXX
 SG_ STEERING_TORQUE : 29|10@0+ (1,-512) [-500|500] "" XXX
 SG_ OVERLAP : 30|4@0+ (1,0) [0|15] "" XXX
"""

TOYOTA_CONFIG = """
[can]
dbc = ["@TOYOTA@"]
[signals]
wheel_fl = "WHEEL_SPEEDS.WHEEL_SPEED_FL"
wheel_fr = "WHEEL_SPEEDS.WHEEL_SPEED_FR"
wheel_rl = "WHEEL_SPEEDS.WHEEL_SPEED_RL"
wheel_rr = "WHEEL_SPEEDS.WHEEL_SPEED_RR"
yaw_rate = "KINEMATICS.YAW_RATE"
[units]
yaw_rate_sign = -1
[vehicle]
wheel_radius_m = 0.35
[model]
path = "none"
"""


def test_toyota_style_kph_big_endian_deg_s_and_lenient_dbc(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    dbc = tmp_path / "toyota.dbc"
    dbc.write_text(TOYOTA_DBC)
    with pytest.raises(Exception):  # noqa: B017 - cantools' own error type for overlaps
        cantools.database.load_file(dbc, strict=True)
    with caplog.at_level(logging.WARNING):
        decoder = _decoder(tmp_path, TOYOTA_CONFIG.replace("@TOYOTA@", str(dbc)))
    warnings = [r for r in caplog.records if "without strict checks" in r.getMessage()]
    assert len(warnings) == 1 and str(dbc) in warnings[0].getMessage()
    # Encode with the same layout minus the overlapping signal (cantools cannot encode overlaps).
    db = cantools.database.load_string(
        TOYOTA_DBC.replace(' SG_ OVERLAP : 30|4@0+ (1,0) [0|15] "" XXX\n', "")
    )
    [w] = decoder.decode(
        _frame(
            db,
            "WHEEL_SPEEDS",
            T0,
            WHEEL_SPEED_FL=36.0,
            WHEEL_SPEED_FR=36.0,
            WHEEL_SPEED_RL=72.0,
            WHEEL_SPEED_RR=0.0,
        )
    )
    assert w.fl == pytest.approx(10.0 / 0.35) and w.rl == pytest.approx(20.0 / 0.35)
    [y] = decoder.decode(_frame(db, "KINEMATICS", T0, YAW_RATE=10))
    assert y.rad_s == pytest.approx(-math.radians(10))


OPENDBC_KINEMATICS = """VERSION ""
NS_ :
BS_:
BU_: XXX
BO_ 170 WHEEL_SPEEDS: 8 XXX
 SG_ WHEEL_SPEED_FR : 7|16@0+ (0.01,-67.67) [0|250] "km/h" XXX
 SG_ WHEEL_SPEED_FL : 23|16@0+ (0.01,-67.67) [0|250] "km/h" XXX
 SG_ WHEEL_SPEED_RR : 39|16@0+ (0.01,-67.67) [0|250] "km/h" XXX
 SG_ WHEEL_SPEED_RL : 55|16@0+ (0.01,-67.67) [0|250] "km/h" XXX
BO_ 36 KINEMATICS: 8 XXX
 SG_ ACCEL_Y : 33|10@0+ (0.03589,-18.375) [0|65535] "m/s^2" XXX
 SG_ YAW_RATE : 1|10@0+ (0.244,-125) [0|65535] "deg/s" XXX
 SG_ ACCEL_X : 17|10@0+ (0.03589,-18.375) [0|65535] "m/s^2" XXX
"""


def test_a_raw_count_placeholder_range_is_no_range_and_a_real_one_still_checks(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """opendbc's Toyota ``KINEMATICS.YAW_RATE`` (10 bits, 0.244 deg/s, offset -125) carries
    ``[0|65535]``, which no value of its bits reaches: taken as a physical range it would
    make every negative yaw rate invalid. It is taken as no range, said once at load; the
    wheel speeds' ``[0|250]`` km/h, which their bits can hold, still marks 260 km/h invalid."""
    dbc = tmp_path / "opendbc_toyota.dbc"
    dbc.write_text(OPENDBC_KINEMATICS)
    with caplog.at_level(logging.WARNING):
        decoder = _decoder(tmp_path, TOYOTA_CONFIG.replace("@TOYOTA@", str(dbc)))
    notes = [r.getMessage() for r in caplog.records if "placeholder" in r.getMessage()]
    assert len(notes) == 1
    assert str(dbc) in notes[0] and "KINEMATICS.YAW_RATE: range [0|65535]" in notes[0]
    kinematics = cantools.database.load_string(OPENDBC_KINEMATICS, strict=False)
    message = kinematics.get_message_by_name("KINEMATICS")
    for deg_s in (-0.488, -40.0, 0.488):
        data = message.encode({"YAW_RATE": deg_s, "ACCEL_X": 0, "ACCEL_Y": 0}, strict=False)
        frame = can.Message(timestamp=T0, arbitration_id=36, is_extended_id=False, data=data)
        [y] = decoder.decode(frame)
        assert y.rad_s == pytest.approx(-math.radians(deg_s), abs=math.radians(0.13))
    assert decoder.counters.invalid == 0
    wheels = kinematics.get_message_by_name("WHEEL_SPEEDS")
    speeds = {f"WHEEL_SPEED_{w}": 260.0 for w in ("FL", "FR", "RL", "RR")}
    data = wheels.encode(speeds, strict=False)
    assert not decoder.decode(
        can.Message(timestamp=T0, arbitration_id=170, is_extended_id=False, data=data)
    )
    assert decoder.counters.by_reason == {
        f"out_of_range:wheel_{w}": 1 for w in ("fl", "fr", "rl", "rr")
    }


@pytest.mark.parametrize(
    ("definition", "kept"),
    [
        ("1|10@0+ (0.244,-125) [0|65535]", False),  # opendbc's Toyota yaw rate
        ("7|8@0+ (1,-40) [0|255]", False),  # a temperature's raw-count range
        ("7|8@0- (0.1,0) [-10|15]", True),  # a real lower bound, an upper one beyond reach
        ("7|16@0+ (0.01,0) [0|65535]", True),  # no value below 0 to lose: kept, no warning
        ("7|16@0+ (0.01,-67.67) [0|250]", True),  # Toyota's wheel speed: a real range
    ],
)
def test_only_a_raw_count_range_that_would_cut_real_values_is_taken_as_none(
    definition: str, kept: bool
) -> None:
    """``[0|N]`` with N at least the raw maximum, on a signal whose values go below 0, is a
    placeholder; every other range is the DBC's physical range, as the contract says."""
    from whonetd.core.signals import _physical_range

    text = f'VERSION ""\nNS_ :\nBS_:\nBU_: XXX\nBO_ 1 M: 8 XXX\n SG_ S : {definition} "" XXX\n'
    signal = cantools.database.load_string(text, strict=False).get_message_by_name("M").signals[0]
    low, high, placeholder = _physical_range(signal)
    assert placeholder is not kept
    assert (low, high) == ((signal.minimum, signal.maximum) if kept else (-math.inf, math.inf))


def test_a_gear_signal_gives_every_wheel_its_direction(tmp_path: Path) -> None:
    """Wheel speeds sent as magnitudes take their direction from the gear: the four
    ``wheel_dir_*`` roles all map to opendbc's Toyota ``GEAR_PACKET.GEAR``, whose ``R`` (16)
    is set as ``wheel_dir_backward``; the latest gear frame signs every wheel speed after it."""
    dbc = tmp_path / "gear.dbc"
    dbc.write_text(
        OPENDBC_KINEMATICS.split("BO_ 36 KINEMATICS", 1)[0]
        + "BO_ 956 GEAR_PACKET: 8 XXX\n"
        + ' SG_ SPORT_ON : 2|1@0+ (1,0) [0|1] "" XXX\n'
        + ' SG_ GEAR : 13|6@0+ (1,0) [0|63] "" XXX\n'
        + 'VAL_ 956 GEAR 0 "D" 1 "S" 8 "N" 16 "R" 32 "P";\n'
    )
    roles = "\n".join(f'wheel_dir_{w} = "GEAR_PACKET.GEAR"' for w in ("fl", "fr", "rl", "rr"))
    text = TOYOTA_CONFIG.replace("@TOYOTA@", str(dbc)).replace(
        'yaw_rate = "KINEMATICS.YAW_RATE"', roles
    )
    decoder = _decoder(tmp_path, text.replace("[units]", "[units]\nwheel_dir_backward = 16"))
    db = cantools.database.load_file(dbc, strict=False)
    speeds = {f"WHEEL_SPEED_{w}": 18.0 for w in ("FL", "FR", "RL", "RR")}
    signs = []
    for t, gear in ((T0, 16), (T0 + 1.0, 0)):
        assert not decoder.decode(_frame(db, "GEAR_PACKET", t, GEAR=gear))
        [w] = decoder.decode(_frame(db, "WHEEL_SPEEDS", t + 0.01, **speeds))
        assert w.fl == w.fr == w.rl == w.rr
        signs.append(w.rl * 0.35 * 3.6)
    assert signs == pytest.approx([-18.0, 18.0])
    assert decoder.counters.invalid == 0


def test_units_override_the_dbc_unit_string(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG + '\n[units]\nwheel = "rpm"\n'
    decoder = _decoder(tmp_path, text)
    [w] = decoder.decode(
        encode(
            "WHEEL_SPEEDS",
            T0,
            WHEEL_SPEED_FL=60.0,
            WHEEL_SPEED_FR=60.0,
            WHEEL_SPEED_RL=60.0,
            WHEEL_SPEED_RR=60.0,
        )
    )
    assert w.fl == pytest.approx(2 * math.pi)


def test_several_dbc_files_at_once(tmp_path: Path) -> None:
    extra = tmp_path / "extra.dbc"
    extra.write_text(
        'VERSION ""\nNS_ :\nBS_:\nBU_: X\n'
        'BO_ 512 GYRO: 8 X\n SG_ Z : 0|16@1- (0.01,0) [-300|300] "deg/s" X\n'
    )
    text = REFERENCE_CONFIG.replace('dbc = ["@DBC@"]', f'dbc = ["@DBC@", "{extra}"]').replace(
        '"YAW_RATE.YAW_RATE"', '"GYRO.Z"'
    )
    decoder = _decoder(tmp_path, text)
    gyro = cantools.database.load_file(extra)
    [y] = decoder.decode(_frame(gyro, "GYRO", T0, Z=90.0))
    assert y.rad_s == pytest.approx(math.pi / 2)


#: Volkswagen's MQB layout (opendbc's ``vw_mqb.dbc``) for what whonetd reads: wheel speeds in
#: 0.0075 km/h steps, each wheel's direction in ``ESP_10`` (1 = backwards, as openpilot reads
#: it), and the yaw rate as a magnitude with a sign bit ("Vorzeichen"), in VW's unit words.
VW_MQB = """VERSION ""
NS_ :
BS_:
BU_: Gateway_MQB
BO_ 178 ESP_19: 8 Gateway_MQB
 SG_ ESP_HL_Radgeschw_02 : 0|16@1+ (0.0075,0) [0|491.49] "Unit_KiloMeterPerHour" Vector__XXX
 SG_ ESP_HR_Radgeschw_02 : 16|16@1+ (0.0075,0) [0|491.49] "Unit_KiloMeterPerHour" Vector__XXX
 SG_ ESP_VL_Radgeschw_02 : 32|16@1+ (0.0075,0) [0|491.49] "Unit_KiloMeterPerHour" Vector__XXX
 SG_ ESP_VR_Radgeschw_02 : 48|16@1+ (0.0075,0) [0|491.49] "Unit_KiloMeterPerHour" Vector__XXX
BO_ 278 ESP_10: 8 Gateway_MQB
 SG_ ESP_VL_Fahrtrichtung : 56|2@1+ (1,0) [0|3] "" Vector__XXX
 SG_ ESP_VR_Fahrtrichtung : 58|2@1+ (1,0) [0|3] "" Vector__XXX
 SG_ ESP_HL_Fahrtrichtung : 60|2@1+ (1,0) [0|3] "" Vector__XXX
 SG_ ESP_HR_Fahrtrichtung : 62|2@1+ (1,0) [0|3] "" Vector__XXX
BO_ 257 ESP_02: 8 Gateway_MQB
 SG_ ESP_Laengsbeschl : 24|10@1+ (0.03125,-16) [-16|15.90625] "Unit_MeterPerSeconSquar" Vector__XXX
 SG_ ESP_Gierrate : 40|14@1+ (0.01,0) [0|163.82] "Unit_DegreOfArcPerSecon" Vector__XXX
 SG_ ESP_VZ_Gierrate : 54|1@1+ (1,0) [0|1] "" Vector__XXX
"""

VW_CONFIG = """
[can]
dbc = ["@VW@"]
[signals]
wheel_fl = "ESP_19.ESP_VL_Radgeschw_02"
wheel_fr = "ESP_19.ESP_VR_Radgeschw_02"
wheel_rl = "ESP_19.ESP_HL_Radgeschw_02"
wheel_rr = "ESP_19.ESP_HR_Radgeschw_02"
wheel_dir_fl = "ESP_10.ESP_VL_Fahrtrichtung"
wheel_dir_fr = "ESP_10.ESP_VR_Fahrtrichtung"
wheel_dir_rl = "ESP_10.ESP_HL_Fahrtrichtung"
wheel_dir_rr = "ESP_10.ESP_HR_Fahrtrichtung"
yaw_rate = "ESP_02.ESP_Gierrate"
yaw_rate_dir = "ESP_02.ESP_VZ_Gierrate"
[units]
wheel_dir_backward = 1
[vehicle]
wheel_radius_m = 0.32
[model]
path = "none"
"""


def test_volkswagens_yaw_rate_magnitude_and_sign_bit_and_unit_words(tmp_path: Path) -> None:
    """VW sends the yaw rate as ``ESP_Gierrate`` (0-163.82 deg/s) and its sign apart, in
    ``ESP_VZ_Gierrate`` (1 = negative): the ``yaw_rate_dir`` role signs it, a one-bit sign
    needing no ``[units]`` value. VW's unit words (``Unit_KiloMeterPerHour``,
    ``Unit_DegreOfArcPerSecon``) convert without ``[units]``, and each wheel's direction bit
    signs its speed."""
    dbc = tmp_path / "vw_mqb.dbc"
    dbc.write_text(VW_MQB)
    decoder = _decoder(tmp_path, VW_CONFIG.replace("@VW@", str(dbc)))
    db = cantools.database.load_string(VW_MQB)
    for deg_s, sign_bit in ((12.5, 0), (12.5, 1), (0.0, 1), (163.82, 1)):
        [y] = decoder.decode(_frame(db, "ESP_02", T0, ESP_Gierrate=deg_s, ESP_VZ_Gierrate=sign_bit))
        assert y.rad_s == pytest.approx(math.radians(deg_s) * (-1 if sign_bit else 1))
    assert not decoder.decode(_frame(db, "ESP_10", T0, ESP_HL_Fahrtrichtung=1))
    kmh = {"ESP_VL_Radgeschw_02": 36.0, "ESP_VR_Radgeschw_02": 36.0}
    kmh |= {"ESP_HL_Radgeschw_02": 36.0, "ESP_HR_Radgeschw_02": 36.0}
    [w] = decoder.decode(_frame(db, "ESP_19", T0 + 0.01, **kmh))
    assert w.rl == pytest.approx(-10.0 / 0.32)
    assert w.fl == w.fr == w.rr == pytest.approx(10.0 / 0.32)
    assert decoder.counters.invalid == 0


def test_a_yaw_magnitude_before_its_first_sign_is_counted_not_guessed(tmp_path: Path) -> None:
    """With the sign in a frame of its own, a magnitude that comes before any sign is no
    reading (counted ``no_sign:yaw_rate``); after one, each takes the latest sign."""
    dbc = tmp_path / "split.dbc"
    dbc.write_text(
        VW_MQB.replace(
            ' SG_ ESP_VZ_Gierrate : 54|1@1+ (1,0) [0|1] "" Vector__XXX\n',
            'BO_ 300 SIGN: 8 Gateway_MQB\n SG_ YAW_SIGN : 0|1@1+ (1,0) [0|1] "" Vector__XXX\n',
        )
    )
    text = VW_CONFIG.replace("@VW@", str(dbc)).replace("ESP_02.ESP_VZ_Gierrate", "SIGN.YAW_SIGN")
    decoder = _decoder(tmp_path, text)
    db = cantools.database.load_file(dbc)
    assert not decoder.decode(_frame(db, "ESP_02", T0, ESP_Gierrate=5.0))
    assert decoder.counters.by_reason == {"no_sign:yaw_rate": 1}
    assert not decoder.decode(_frame(db, "SIGN", T0 + 0.01, YAW_SIGN=1))
    [y] = decoder.decode(_frame(db, "ESP_02", T0 + 0.02, ESP_Gierrate=5.0))
    assert y.rad_s == pytest.approx(-math.radians(5.0))


@pytest.mark.parametrize(
    ("definition", "table", "units", "negative"),
    [
        ("54|2@1+ (1,0) [0|3]", 'VAL_ 257 ESP_VZ_Gierrate 0 "positiv" 2 "negativ" ;\n', "", 2),
        ("54|2@1+ (1,0) [0|3]", "", "yaw_rate_dir_negative = 3\n", 3),
        ("54|1@1+ (1,0) [0|1]", "", "yaw_rate_dir_negative = 0\n", 0),
        ("54|2@1+ (1,0) [0|3]", "", "", None),
    ],
)
def test_the_negative_sign_value_comes_from_units_the_value_table_or_a_sign_bit(
    tmp_path: Path, definition: str, table: str, units: str, negative: int | None
) -> None:
    """``[units] yaw_rate_dir_negative`` first, else the value table's negative name, else 1
    for a single bit; a wider sign signal with neither is a setup error naming the key."""
    from whonetd.errors import ConfigError

    dbc = tmp_path / "sign.dbc"
    dbc.write_text(VW_MQB.replace("54|1@1+ (1,0) [0|1]", definition) + table)
    text = VW_CONFIG.replace("@VW@", str(dbc)).replace("[units]", "[units]\n" + units)
    if negative is None:
        with pytest.raises(ConfigError, match=r"\[units\] yaw_rate_dir_negative: needed"):
            _decoder(tmp_path, text)
        return
    decoder = _decoder(tmp_path, text)
    db = cantools.database.load_file(dbc)
    signs = []
    for raw in sorted({0, 1, negative}):
        [y] = decoder.decode(_frame(db, "ESP_02", T0, ESP_Gierrate=2.0, ESP_VZ_Gierrate=raw))
        signs.append((raw, y.rad_s < 0))
    assert signs == [(raw, raw == negative) for raw, _ in signs]


@pytest.mark.parametrize(
    ("role", "says"), [("yaw_rate_dir", "a sign"), ("yaw_rate_quality", "a quality")]
)
def test_a_yaw_sign_or_quality_without_a_yaw_rate_is_a_config_error(
    tmp_path: Path, role: str, says: str
) -> None:
    from whonetd.errors import ConfigError

    dbc = tmp_path / "vw_mqb.dbc"
    dbc.write_text(VW_MQB)
    text = VW_CONFIG.replace("@VW@", str(dbc)).replace('yaw_rate = "ESP_02.ESP_Gierrate"\n', "")
    text = text.replace("yaw_rate_dir =", f"{role} =")
    with pytest.raises(ConfigError, match=rf"\[signals\] {role}: {says} for no yaw rate"):
        _decoder(tmp_path, text)


#: Hyundai/Kia's CAN FD layout (opendbc's ``hyundai_canfd``): the four wheel speeds in a
#: 24-byte frame, 1-4 being FL, FR, RL, RR, with the car's direction as two bits.
HYUNDAI_CANFD = """VERSION ""
NS_ :
BS_:
BU_: XXX
BO_ 160 WHEEL_SPEEDS: 24 XXX
 SG_ CHECKSUM : 0|16@1+ (1,0) [0|65535] "" XXX
 SG_ COUNTER : 16|8@1+ (1,0) [0|255] "" XXX
 SG_ MOVING_FORWARD : 56|1@0+ (1,0) [0|1] "" XXX
 SG_ MOVING_BACKWARD : 57|1@0+ (1,0) [0|1] "" XXX
 SG_ WHEEL_SPEED_1 : 64|16@1+ (0.03125,0) [0|65535] "kph" XXX
 SG_ WHEEL_SPEED_2 : 80|16@1+ (0.03125,0) [0|65535] "kph" XXX
 SG_ WHEEL_SPEED_3 : 96|16@1+ (0.03125,0) [0|65535] "kph" XXX
 SG_ WHEEL_SPEED_4 : 112|16@1+ (0.03125,0) [0|65535] "kph" XXX
"""

WHEELS = ("fl", "fr", "rl", "rr")
HYUNDAI_ROLES = {
    **{f"wheel_{w}": f"WHEEL_SPEEDS.WHEEL_SPEED_{i}" for i, w in enumerate(WHEELS, 1)},
    **{f"wheel_dir_{w}": "WHEEL_SPEEDS.MOVING_BACKWARD" for w in WHEELS},
}


def test_can_fd_wheel_speeds_decode_and_the_decoder_asks_for_fd(tmp_path: Path) -> None:
    """A mapped 24-byte CAN FD frame decodes like a classic one and makes the decoder ask for
    a bus that delivers FD frames; a frame of its ID but 8 bytes is counted, and the reference
    layout (8-byte frames only) asks for none."""
    dbc = tmp_path / "hyundai_canfd.dbc"
    dbc.write_text(HYUNDAI_CANFD)
    roles = "\n".join(f'{role} = "{signal}"' for role, signal in HYUNDAI_ROLES.items())
    text = (
        f'[can]\ndbc = ["{dbc}"]\n[signals]\n{roles}\n[units]\nwheel_dir_backward = 1\n'
        '[vehicle]\nwheel_radius_m = 0.35\n[model]\npath = "none"\n'
    )
    decoder = _decoder(tmp_path, text)
    assert decoder.needs_fd and not _decoder(tmp_path).needs_fd
    message = cantools.database.load_string(HYUNDAI_CANFD).get_message_by_name("WHEEL_SPEEDS")
    values = {s.name: 0 for s in message.signals} | {f"WHEEL_SPEED_{i}": 36.0 for i in (1, 2, 3)}
    values |= {"WHEEL_SPEED_4": 72.0, "MOVING_BACKWARD": 1}
    data = message.encode(values)
    frame = can.Message(
        timestamp=T0, arbitration_id=160, is_fd=True, is_extended_id=False, data=data
    )
    [w] = decoder.decode(frame)
    assert len(data) == 24
    assert (w.fl, w.rr) == pytest.approx((-10.0 / 0.35, -20.0 / 0.35))
    assert not decoder.decode(
        can.Message(timestamp=T0, arbitration_id=160, is_extended_id=False, data=data[:8])
    )
    assert decoder.counters.by_reason == {"wrong_dlc": 1}


#: A multiplexed GNSS frame (latitude, longitude and altitude by turns, as a telematics unit
#: sends them) and wheel speeds by axle under one multiplexer.
MULTIPLEXED = """VERSION ""
NS_ :
BS_:
BU_: X
BO_ 1280 NAV: 8 X
 SG_ PAGE M : 0|8@1+ (1,0) [0|255] "" X
 SG_ LAT m1 : 8|32@1- (1e-07,0) [-90|90] "deg" X
 SG_ LON m2 : 8|32@1- (1e-07,0) [-180|180] "deg" X
 SG_ ALT m3 : 8|16@1- (0.1,0) [-500|9000] "m" X
BO_ 1281 WHEELS: 8 X
 SG_ AXLE M : 0|1@1+ (1,0) [0|1] "" X
 SG_ LEFT_FRONT m0 : 8|16@1- (0.01,0) [-300|300] "rad/s" X
 SG_ RIGHT_FRONT m0 : 24|16@1- (0.01,0) [-300|300] "rad/s" X
 SG_ LEFT_REAR m1 : 8|16@1- (0.01,0) [-300|300] "rad/s" X
 SG_ RIGHT_REAR m1 : 24|16@1- (0.01,0) [-300|300] "rad/s" X
"""


def test_multiplexed_signals_decode_when_their_multiplexer_selects_them(tmp_path: Path) -> None:
    """A mapped signal behind a multiplexer decodes from the frames that carry it: latitude
    and longitude pages pair into fixes, the wheel pages into one sample once both axles are
    known. A page the DBC defines but nothing maps (altitude) is no fault; a page it does
    not define is a frame that does not decode."""
    dbc = tmp_path / "mux.dbc"
    dbc.write_text(MULTIPLEXED)
    wheels = {"fl": "LEFT_FRONT", "fr": "RIGHT_FRONT", "rl": "LEFT_REAR", "rr": "RIGHT_REAR"}
    roles = "\n".join(f'wheel_{w} = "WHEELS.{name}"' for w, name in wheels.items())
    text = (
        f'[can]\ndbc = ["{dbc}"]\n[signals]\n{roles}\n'
        'gnss_lat = "NAV.LAT"\ngnss_lon = "NAV.LON"\n[model]\npath = "none"\n'
    )
    decoder = _decoder(tmp_path, text)
    db = cantools.database.load_string(MULTIPLEXED)

    def page(name: str, t: float, **values: float) -> list[object]:
        message = db.get_message_by_name(name)
        data = message.encode(values)
        frame = can.Message(
            timestamp=t, arbitration_id=message.frame_id, is_extended_id=False, data=data
        )
        return list(decoder.decode(frame))

    assert not page("NAV", T0, PAGE=1, LAT=52.4)
    assert not page("NAV", T0 + 0.01, PAGE=3, ALT=81.5)
    [fix] = page("NAV", T0 + 0.02, PAGE=2, LON=-1.5)
    assert isinstance(fix, GnssFix) and (fix.lat, fix.lon) == pytest.approx((52.4, -1.5))
    assert not page("WHEELS", T0, AXLE=0, LEFT_FRONT=10.0, RIGHT_FRONT=10.5)
    [w] = page("WHEELS", T0 + 0.01, AXLE=1, LEFT_REAR=11.0, RIGHT_REAR=11.5)
    assert isinstance(w, WheelSpeeds)
    assert (w.fl, w.fr, w.rl, w.rr) == pytest.approx((10.0, 10.5, 11.0, 11.5))
    [w] = page("WHEELS", T0 + 0.02, AXLE=0, LEFT_FRONT=12.0, RIGHT_FRONT=12.5)
    assert (w.fl, w.rl) == pytest.approx((12.0, 11.0))
    assert decoder.counters.invalid == 0 and decoder.counters.undecodable == 0
    undefined = bytes([9, 0, 0, 0, 0, 0, 0, 0])
    assert not decoder.decode(
        can.Message(timestamp=T0, arbitration_id=1280, is_extended_id=False, data=undefined)
    )
    assert decoder.counters.by_reason == {"decode_error": 1}


#: A yaw rate with a quality factor beside it, qualified as Ford qualifies its own (the
#: shared Ford DBC's ``Yaw_Data_FD1``, checked on that file above where it is): the sender starts
#: with "No_Data_Exists" and a raw 0 of the rate, which reads -6.5 rad/s.
QUALIFIED_YAW = """VERSION ""
NS_ :
BS_:
BU_: ESC
BO_ 400 YAW_DATA: 8 ESC
 SG_ YAW_RATE : 0|16@1+ (0.0002,-6.5) [-6.5|6.6066] "rad/s" Vector__XXX
 SG_ YAW_RATE_QF : 16|2@1+ (1,0) [0|3] "" Vector__XXX
VAL_ 400 YAW_RATE_QF 3 "OK" 2 "Not_Within_Specifications" 1 "No_Data_Exists" 0 "Faulty" ;
"""


def _yaw_quality_decoder(tmp_path: Path, dbc_text: str, roles: str, units: str = "") -> Decoder:
    dbc = tmp_path / "yaw.dbc"
    dbc.write_text(dbc_text)
    text = REFERENCE_CONFIG.replace('dbc = ["@DBC@"]', f'dbc = ["@DBC@", "{dbc}"]')
    text = text.replace('yaw_rate = "YAW_RATE.YAW_RATE"', roles)
    return _decoder(tmp_path, text + f"\n[units]\n{units}")


def test_a_yaw_rate_its_sender_marks_unusable_is_counted_not_used(tmp_path: Path) -> None:
    """A yaw rate qualified as Ford's (``VehYawWActl_D_Qf``): only "OK" (3, found by name in
    the value table) lets a reading through; "No_Data_Exists" with its -6.5 rad/s placeholder,
    "Faulty" or "Not_Within_Specifications" is counted ``bad_quality:yaw_rate``, so the
    odometry turns on the wheels' heading instead."""
    roles = 'yaw_rate = "YAW_DATA.YAW_RATE"\nyaw_rate_quality = "YAW_DATA.YAW_RATE_QF"'
    decoder = _yaw_quality_decoder(tmp_path, QUALIFIED_YAW, roles)
    db = cantools.database.load_string(QUALIFIED_YAW)
    readings = []
    for i, (qf, rate) in enumerate([(1, -6.5), (3, 0.25), (0, 0.25), (2, 0.3), (3, -0.1)]):
        frame = _frame(db, "YAW_DATA", T0 + 0.02 * i, YAW_RATE_QF=qf, YAW_RATE=rate)
        readings += [y.rad_s for y in decoder.decode(frame)]
    assert readings == pytest.approx([0.25, -0.1], abs=1e-4)
    assert decoder.counters.by_reason == {"bad_quality:yaw_rate": 3}


def test_a_quality_in_another_frame_holds_for_a_second_and_its_good_values_can_be_listed(
    tmp_path: Path,
) -> None:
    """Volkswagen's ``ESP_QBit_Gierrate`` (1 = a substitute value) has no value table, so its
    good value is listed (``yaw_rate_quality_good = [0]``); without the list that is a setup
    error naming the key. A quality from a frame of its own holds for the second after it."""
    from whonetd.errors import ConfigError

    split = VW_MQB.replace(
        ' SG_ ESP_VZ_Gierrate : 54|1@1+ (1,0) [0|1] "" Vector__XXX\n',
        ' SG_ ESP_VZ_Gierrate : 54|1@1+ (1,0) [0|1] "" Vector__XXX\n'
        'BO_ 300 QUALITY: 8 Gateway_MQB\n SG_ ESP_QBit_Gierrate : 12|1@1+ (1,0) [0|1] "" X\n',
    )
    roles = (
        'yaw_rate = "ESP_02.ESP_Gierrate"\nyaw_rate_dir = "ESP_02.ESP_VZ_Gierrate"\n'
        'yaw_rate_quality = "QUALITY.ESP_QBit_Gierrate"'
    )
    with pytest.raises(ConfigError, match=r"\[units\] yaw_rate_quality_good: needed"):
        _yaw_quality_decoder(tmp_path, split, roles)
    decoder = _yaw_quality_decoder(tmp_path, split, roles, "yaw_rate_quality_good = [0]")
    db = cantools.database.load_string(split, strict=False)
    got = []
    for t, qbit in ((T0, 1), (T0 + 0.5, 0), (T0 + 1.4, None), (T0 + 1.6, None)):
        if qbit is not None:
            decoder.decode(_frame(db, "QUALITY", t, ESP_QBit_Gierrate=qbit))
        got.append(len(decoder.decode(_frame(db, "ESP_02", t + 0.01, ESP_Gierrate=3.0))))
    assert got == [0, 1, 1, 0]
    assert decoder.counters.by_reason == {"bad_quality:yaw_rate": 2}
