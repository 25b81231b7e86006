"""tools/calibration_study.py: the honesty of ``eph`` it reports, and one drive end to end.

The study itself (20 seeds per receiver) is a benchmark, not a test; this checks that its
arithmetic means what its tables say, on one drive.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from helpers import FORD_DBC, tool

from whonetd.sim import simulate


def calibration_study() -> ModuleType:
    """tools/calibration_study.py as a module."""
    return tool("calibration_study")


def test_honesty_compares_each_fix_with_its_own_eph() -> None:
    """Fixes 1 m east of the truth: an eph of 2 m is twice the error and never beaten; an
    eph of 0.5 m is beaten by every fix; the outage's fixes are scored on their own."""
    study = calibration_study()
    drive = simulate(study.SCENARIO, 80.0, 3, gnss_receiver="consumer")
    t = np.arange(20.0, 79.0, 0.5)
    m = drive.motion
    east = np.interp(t, m.t_s, m.east_m) + 1.0
    north = np.interp(t, m.t_s, m.north_m)
    plane = study.to_plane(drive)
    lon, lat = plane.transform(east, north, direction="INVERSE")
    outage = t >= study.GNSS_START_S + study.GNSS_S
    eph = np.where(outage, 8.0, 2.0)
    fixes = [
        {"t": float(a), "lon": float(b), "lat": float(c), "eph": float(e)}
        for a, b, c, e in zip(t, lon, lat, eph, strict=True)
    ]
    ratio, beyond, outage_ratio = study.honesty(drive, plane, fixes)
    assert ratio == pytest.approx(np.median(eph), rel=1e-3)
    assert beyond == 0.0
    assert outage_ratio == pytest.approx(8.0, rel=1e-3)
    for fix in fixes:
        fix["eph"] = 0.5
    assert study.honesty(drive, plane, fixes)[1] == 1.0


def test_the_floors_radius_is_its_covariance_carried_along_the_drive() -> None:
    """The floor's fit on a straight run east at 10 m/s: 2 m per axis of start position alone
    gives a radius of 2.4477 x 2 m everywhere; a heading sigma of 0.01 rad adds 0.01 rad times
    the distance driven across the track."""
    study = calibration_study()
    t = np.arange(0.0, 10.0, 0.1) + 0.1
    steps = np.stack([t, np.full(t.size, 1.0), np.zeros(t.size)], axis=1)
    theta = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
    position = study.FloorFit(theta, np.diag([4.0, 4.0, 0.0, 0.0, 0.0]), steps, None)
    at = np.array([1.0, 5.0, 10.0])
    pos, radius = position.rear_axle(at)
    np.testing.assert_allclose(pos[0], 10.0 * at, atol=1e-9)
    np.testing.assert_allclose(radius, study.EPH_95_FACTOR * 2.0, rtol=1e-6)
    heading = study.FloorFit(theta, np.diag([4.0, 4.0, 1e-4, 0.0, 0.0]), steps, None)
    _, radius = heading.rear_axle(at)
    across = np.sqrt(4.0 + (0.01 * 10.0 * at) ** 2)
    np.testing.assert_allclose(radius, study.EPH_95_FACTOR * across, rtol=1e-4)


def test_one_drive_reports_errors_and_honesty(tmp_path: Path) -> None:
    study = calibration_study()
    report = study.run([1], ["positions"], tmp_path)
    (run,) = report["runs"]
    assert 0.0 < run["dr_m"] < 20.0
    assert run["end_eph_m"] > 0.0
    # eph covers the error on this drive, and is not a bound of no use either
    assert run["beyond_eph"] <= 0.1
    assert 1.0 < run["eph_ratio"] < 50.0 and 1.0 < run["outage_eph_ratio"] < 50.0
    # ... and so does the floor's fit by its own covariance, which is tighter than the filter
    assert run["floor_beyond_eph"] <= 0.1
    assert 1.0 < run["floor_eph_ratio"] < run["eph_ratio"]
    s = report["summary"]["positions"]
    assert s["eph_ratio_median"] == pytest.approx(run["eph_ratio"], abs=0.01)
    assert "fixes beyond their eph" in study.markdown(report["summary"])


def _replay_fixes(study: ModuleType, log: Path, config: Path, orders: tuple[int, ...]) -> tuple:
    """The study's fixes with a position through the pipeline whose bank holds ``orders``,
    and the order leading at the outage's start."""
    from whonetd.config import load_config
    from whonetd.core.bank import FilterBank
    from whonetd.run.app import build_pipeline
    from whonetd.shell.replay import LogFrames

    pipeline = build_pipeline(load_config(config), outages=study.outages_of_study())
    pipeline.filter = FilterBank(pipeline.filter.members[0].config, orders)
    outage_start = study.GNSS_START_S + study.GNSS_S
    end_t = outage_start + study.OUTAGE_S
    fixes, lead, t0 = [], None, None
    for msg in LogFrames(log):
        t0 = msg.timestamp if t0 is None else t0
        if lead is None and msg.timestamp - t0 >= outage_start:
            lead = pipeline.filter.receiver_order
        fixes += pipeline.feed(msg)
    placed = [
        {"t": f.t, "lat": f.lat, "lon": f.lon, "eph": f.eph_m}
        for f in fixes
        if f.lat is not None and f.t < end_t - 1e-6  # fix times are from the first frame
    ]
    return placed, lead


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_consumer_receiver_gets_the_smooth_filter_and_a_narrower_eph_that_still_holds(
    tmp_path: Path, seed: int
) -> None:
    """The study's positions-only drive (20 s of GNSS, a 40 s outage): the bank leads with
    the second-order filter when the outage starts, and its eph, over every fix from the
    first position to the outage's end, is narrower against the error than the first-order
    filter's alone on the same drive, and still covers every fix."""
    from whonetd.sim import write_drive

    study = calibration_study()
    drive = simulate(study.SCENARIO, 81.0, seed, yaw_bias_deg_s=0.4, gnss_receiver="consumer")
    log, _ = write_drive(drive, tmp_path / "drive.asc")
    config = tmp_path / "drive.toml"
    config.write_text(study.config_text(study.packaged_dbc(), 0.3, course=False))
    plane = study.to_plane(drive)
    bank, lead = _replay_fixes(study, log, config, (1, 2))
    rough, _ = _replay_fixes(study, log, config, (1,))
    ratio, beyond, _ = study.honesty(drive, plane, bank)
    assert lead == 2
    assert ratio < study.honesty(drive, plane, rough)[0]
    assert beyond == 0.0


def test_a_rear_driven_van_runs_on_its_front_axle(tmp_path: Path) -> None:
    """``car="van"``: the simulator's van, its config with the van's track and the
    free-rolling front axle's odometry (as ``whonetd/data/van.toml``); the floor fits the
    same odometry, so both end within metres of the truth."""
    study = calibration_study()
    report = study.run([1], ["speed_course"], tmp_path, car="van")
    assert report["vehicle"] == "van"
    config = (tmp_path / "speed_course-1.toml").read_text()
    assert 'odometry_axle = "front"' in config and "track_width_m = 1.74" in config
    (run,) = report["runs"]
    assert 0.0 < run["dr_m"] < 10.0 and 0.0 < run["floor_dr_m"] < 10.0
    assert run["beyond_eph"] <= 0.1


def test_an_all_wheel_drive_suv_keeps_the_rear_axle_and_a_coarse_gyro_reaches_the_log(
    tmp_path: Path,
) -> None:
    """``car="suv"``: no axle rolls free, so the config keeps the rear axle's odometry (as
    ``whonetd/data/suv.toml``) with the SUV's track; ``yaw_lsb_deg_s`` rounds the gyro in the
    replayed log itself, and the study still ends within metres of the truth."""
    import can
    import cantools

    study = calibration_study()
    report = study.run([1], ["positions"], tmp_path, car="suv", yaw_lsb_deg_s=0.244)
    assert (report["vehicle"], report["yaw_lsb_deg_s"]) == ("suv", 0.244)
    config = (tmp_path / "positions-1.toml").read_text()
    assert "odometry_axle" not in config and "track_width_m = 1.57" in config
    db = cantools.database.load_file(str(study.packaged_dbc()))
    yaw = db.get_message_by_name("YAW_RATE")
    steps = np.array(
        [
            np.degrees(yaw.decode(m.data)["YAW_RATE"]) / 0.244
            for m in can.LogReader(str(tmp_path / "positions-1.asc"))
            if m.arbitration_id == yaw.frame_id
        ]
    )
    assert len(steps) > 1000 and np.max(np.abs(steps - np.round(steps))) < 0.03
    (run,) = report["runs"]
    assert 0.0 < run["dr_m"] < 10.0 and 0.0 < run["floor_dr_m"] < 10.0
    assert run["beyond_eph"] <= 0.1


def test_a_shorter_gnss_window_moves_the_outage_and_widens_eph(tmp_path: Path) -> None:
    """``gnss_s``: 5 s of GNSS instead of 20 on the same drive. The command line's fixes
    stop using GNSS 5 s after the first one (dead reckoning, status 5, from there to the
    outage's end), the floor fits those 5 s alone, and the outage ends with a wider eph that
    still covers the fixes."""
    import json

    study = calibration_study()
    short = study.run([1], ["positions"], tmp_path / "short", gnss_s=5.0)
    full = study.run([1], ["positions"], tmp_path / "full")
    assert short["gnss_s"] == 5.0 and full["gnss_s"] == study.GNSS_S
    (s,), (f,) = short["runs"], full["runs"]
    lines = (tmp_path / "short" / "positions-1.jsonl").read_text().splitlines()
    fixes = [json.loads(line) for line in lines]
    outage = [x for x in fixes if study.GNSS_START_S + 5.5 <= x["t"] < study.GNSS_START_S + 45]
    assert outage and all(x["status"] == 5 for x in outage)
    assert s["floor_dr_m"] != f["floor_dr_m"]
    assert s["end_eph_m"] > f["end_eph_m"]
    assert s["beyond_eph"] <= 0.1


def test_filter_experiments_reach_the_pipeline_and_end_with_the_run() -> None:
    """``--filter KEY=VALUE`` and ``--receiver-orders``: a pipeline built inside the
    experiment runs the changed filter, one built after it the shipped one; an unknown field
    or a value of the wrong type is refused with the field named."""
    from whonetd.config import load_config, packaged_config_path
    from whonetd.core.pipeline import Pipeline
    from whonetd.shell.loaders import load_decoder

    study = calibration_study()
    overrides = study.parse_filter_overrides(["heading_init_distance_m=10", "calibrate=false"])
    assert overrides == {"heading_init_distance_m": 10.0, "calibrate": False}
    decoder = load_decoder(load_config(packaged_config_path()))
    with study.filter_variant(overrides, [2]):
        inside = Pipeline(decoder, antenna_forward_m=1.2)
    after = Pipeline(decoder, antenna_forward_m=1.2)
    (member,) = inside.filter.members
    assert member.config.heading_init_distance_m == 10.0 and not member.config.calibrate
    assert member.config.gnss_order == 2 and member.config.antenna_forward_m == 1.2
    assert [f.config.gnss_order for f in after.filter.members] == [1, 2]
    assert after.filter.members[0].config.heading_init_distance_m == 30.0
    with pytest.raises(ValueError, match="heading_init"):
        study.parse_filter_overrides(["heading_init_distance_m=far"])
    with pytest.raises(ValueError, match="nope"):
        study.parse_filter_overrides(["nope=1"])


def test_the_default_run_is_issue_8s_four_receivers_and_1_hz_ones_are_named() -> None:
    """Without --variant the study runs issue 8's four variants; the 1 Hz ones exist, run
    on the simulator's 1 Hz receivers, and come after them (a variant's index seeds its
    drives, so adding them left the four's drives as they were)."""
    from whonetd.sim.sensors import RECEIVERS

    study = calibration_study()
    assert study.DEFAULT_VARIANTS == ("positions", "speed_course", "harsh", "harsh_flicker")
    assert list(study.VARIANTS)[:4] == list(study.DEFAULT_VARIANTS)
    for name in ("positions_1hz", "speed_course_1hz", "harsh_1hz"):
        assert RECEIVERS[study.VARIANTS[name].receiver].period_s == 1.0


#: The radius the re-encoded layouts below convert the reference layout's rad/s with.
TWIN_RADIUS_M = 0.30


def _replay_twins(
    tmp_path: Path,
    name: str,
    dbc_text: str,
    frames: Callable[[Any, Any, Any], list[tuple[int, bytes]]],
    roles: dict[str, str],
    units: str = "",
) -> tuple[int, float, float]:
    """One study drive (yaw bias -0.4 deg/s, 20 s of consumer GNSS, then the outage) in the
    reference layout and re-encoded by ``frames(db, reference, msg)`` into another DBC's
    frames (GNSS frames as they were), written by python-can's ASC writer; both replayed
    through the command line, the other with ``roles`` replacing the reference's wheel and
    yaw-rate ones and ``units`` added. Returns the other's invalid count, how far apart the
    two end, and how far it ends from the truth."""
    import can
    import cantools

    from whonetd.config import load_config
    from whonetd.shell.loaders import load_decoder
    from whonetd.shell.replay import LogFrames

    study = calibration_study()
    other_dbc = tmp_path / f"{name}.dbc"
    other_dbc.write_text(dbc_text)
    db = cantools.database.load_file(str(other_dbc), strict=False)
    reference = cantools.database.load_file(str(study.packaged_dbc()))
    drive = simulate(
        study.SCENARIO, 81.0, 3, yaw_bias_deg_s=-0.4, gnss_receiver="consumer", sideslip=True
    )
    ref_log, _ = study.write_drive(drive, tmp_path / "ref.asc")
    other_log = tmp_path / f"{name}.asc"
    with can.ASCWriter(str(other_log)) as writer:
        for msg in can.LogReader(str(ref_log)):
            for frame_id, data in frames(db, reference, msg):
                writer.on_message_received(
                    can.Message(
                        timestamp=msg.timestamp,
                        arbitration_id=frame_id,
                        is_extended_id=False,
                        is_fd=len(data) > 8,
                        data=data,
                    )
                )
    reference_text = study.config_text(study.packaged_dbc(), TWIN_RADIUS_M, False)
    config_ref = tmp_path / "ref.toml"
    config_ref.write_text(reference_text)
    lines = reference_text.splitlines()
    lines[1] = f'dbc = ["{other_dbc}", "{study.packaged_dbc()}"]'
    motion = ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr", "yaw_rate")
    lines = [line for line in lines if line.split(" = ")[0] not in motion]
    at = lines.index("[signals]") + 1
    lines[at:at] = [f'{role} = "{signal}"' for role, signal in roles.items()]
    text = "\n".join(lines) + "\n"
    if units:
        text = (
            text.replace("[units]", "[units]\n" + units)
            if "[units]" in text
            else (text + "[units]\n" + units)
        )
    config_other = tmp_path / f"{name}.toml"
    config_other.write_text(text)
    decoder = load_decoder(load_config(config_other))
    samples = [s for msg in LogFrames(other_log) for s in decoder.decode(msg)]
    assert len(samples) > 7000
    fixes_ref = study.end_to_end(ref_log, config_ref, tmp_path / "ref.jsonl")
    fixes_other = study.end_to_end(other_log, config_other, tmp_path / f"{name}.jsonl")
    plane = study.to_plane(drive)
    ends = [np.array(plane.transform(f[-1]["lon"], f[-1]["lat"])) for f in (fixes_ref, fixes_other)]
    truth = study.true_at(drive, fixes_ref[-1]["t"])
    assert fixes_other[-1]["t"] == pytest.approx(fixes_ref[-1]["t"])
    apart, off = np.hypot(*(ends[1] - ends[0])), np.hypot(*(ends[1] - truth))
    print(f"{name} vs reference {apart:.2f} m, vs truth {off:.2f} m")
    return decoder.counters.invalid, float(apart), float(off)


def _wheels_and_yaw(reference: Any, msg: Any) -> tuple[dict[str, float] | None, float | None]:
    """A reference-layout frame's wheel speeds (rad/s by wheel) or yaw rate (deg/s)."""
    if msg.arbitration_id == reference.get_message_by_name("WHEEL_SPEEDS").frame_id:
        v = reference.get_message_by_name("WHEEL_SPEEDS").decode(msg.data)
        return {w: float(v[f"WHEEL_SPEED_{w}"]) for w in ("FL", "FR", "RL", "RR")}, None
    if msg.arbitration_id == reference.get_message_by_name("YAW_RATE").frame_id:
        yaw = reference.get_message_by_name("YAW_RATE").decode(msg.data)["YAW_RATE"]
        return None, math.degrees(float(yaw))
    return None, None


def test_a_log_in_opendbcs_toyota_layout_replays_as_its_reference_twin(tmp_path: Path) -> None:
    """A study drive re-encoded as a RAV4 sends it (opendbc's ``WHEEL_SPEEDS`` in km/h with
    the -67.67 offset, ``KINEMATICS.YAW_RATE`` in 0.244 deg/s steps under its ``[0|65535]``
    placeholder range): nothing is invalid, and after the outage it ends within metres of
    the reference-layout replay of the same drive."""
    from test_signals import OPENDBC_KINEMATICS

    def frames(db: Any, reference: Any, msg: Any) -> list[tuple[int, bytes]]:
        wheels, deg_s = _wheels_and_yaw(reference, msg)
        if wheels is not None:
            message = db.get_message_by_name("WHEEL_SPEEDS")
            kmh = {f"WHEEL_SPEED_{w}": v * TWIN_RADIUS_M * 3.6 for w, v in wheels.items()}
            return [(message.frame_id, message.encode(kmh, strict=False))]
        if deg_s is not None:
            message = db.get_message_by_name("KINEMATICS")
            values = {"YAW_RATE": deg_s, "ACCEL_X": 0.0, "ACCEL_Y": 0.0}
            return [(message.frame_id, message.encode(values, strict=False))]
        return [(msg.arbitration_id, bytes(msg.data))]

    roles = {
        f"wheel_{w}": f"WHEEL_SPEEDS.WHEEL_SPEED_{w.upper()}" for w in ("fl", "fr", "rl", "rr")
    }
    invalid, apart, off = _replay_twins(
        tmp_path, "toyota", OPENDBC_KINEMATICS, frames, roles | {"yaw_rate": "KINEMATICS.YAW_RATE"}
    )
    assert invalid == 0
    assert apart < 5.0
    assert off < 15.0


def test_a_log_in_volkswagens_mqb_layout_replays_as_its_reference_twin(tmp_path: Path) -> None:
    """The same drive as a VW MQB car sends it: wheel speeds as 0.0075 km/h magnitudes in
    ``ESP_19`` with each wheel's direction bit in ``ESP_10``, the yaw rate as a magnitude and
    a sign bit in ``ESP_02``, VW's unit words: decoded through ``wheel_dir_*`` and
    ``yaw_rate_dir`` with nothing invalid, it ends where the reference-layout replay ends."""
    from test_signals import VW_MQB

    names = {"FL": "VL", "FR": "VR", "RL": "HL", "RR": "HR"}

    def frames(db: Any, reference: Any, msg: Any) -> list[tuple[int, bytes]]:
        wheels, deg_s = _wheels_and_yaw(reference, msg)
        if wheels is not None:
            speeds, dirs = db.get_message_by_name("ESP_19"), db.get_message_by_name("ESP_10")
            kmh = {
                f"ESP_{names[w]}_Radgeschw_02": abs(v) * TWIN_RADIUS_M * 3.6
                for w, v in wheels.items()
            }
            back = {f"ESP_{names[w]}_Fahrtrichtung": int(v < 0) for w, v in wheels.items()}
            return [
                (dirs.frame_id, dirs.encode(back)),
                (speeds.frame_id, speeds.encode(kmh, strict=False)),
            ]
        if deg_s is not None:
            message = db.get_message_by_name("ESP_02")
            values = {"ESP_Gierrate": abs(deg_s), "ESP_VZ_Gierrate": int(deg_s < 0)}
            return [(message.frame_id, message.encode(values | {"ESP_Laengsbeschl": 0.0}))]
        return [(msg.arbitration_id, bytes(msg.data))]

    roles = {f"wheel_{w.lower()}": f"ESP_19.ESP_{vw}_Radgeschw_02" for w, vw in names.items()}
    roles |= {f"wheel_dir_{w.lower()}": f"ESP_10.ESP_{vw}_Fahrtrichtung" for w, vw in names.items()}
    roles |= {"yaw_rate": "ESP_02.ESP_Gierrate", "yaw_rate_dir": "ESP_02.ESP_VZ_Gierrate"}
    invalid, apart, off = _replay_twins(
        tmp_path, "vw", VW_MQB, frames, roles, units="wheel_dir_backward = 1\n"
    )
    assert invalid == 0
    assert apart < 2.0
    assert off < 15.0


def test_a_log_of_can_fd_frames_replays_as_its_reference_twin(tmp_path: Path) -> None:
    """The same drive with its wheel speeds in Hyundai's 24-byte CAN FD frame (0.03125 km/h,
    the car's direction as one bit), written as CANFD lines by python-can's ASC writer:
    replayed through the command line it decodes without a fault and ends where the
    reference-layout replay ends."""
    from test_signals import HYUNDAI_CANFD, HYUNDAI_ROLES

    def frames(db: Any, reference: Any, msg: Any) -> list[tuple[int, bytes]]:
        wheels, _ = _wheels_and_yaw(reference, msg)
        if wheels is None:
            return [(msg.arbitration_id, bytes(msg.data))]
        message = db.get_message_by_name("WHEEL_SPEEDS")
        values = {s.name: 0 for s in message.signals}
        values |= {
            f"WHEEL_SPEED_{i}": abs(wheels[w]) * TWIN_RADIUS_M * 3.6
            for i, w in enumerate(("FL", "FR", "RL", "RR"), 1)
        }
        values["MOVING_BACKWARD"] = int(wheels["RL"] + wheels["RR"] < 0)
        return [(message.frame_id, message.encode(values))]

    roles = HYUNDAI_ROLES | {"yaw_rate": "YAW_RATE.YAW_RATE"}
    invalid, apart, off = _replay_twins(
        tmp_path, "hyundai", HYUNDAI_CANFD, frames, roles, units="wheel_dir_backward = 1\n"
    )
    assert "CANFD" in (tmp_path / "hyundai.asc").read_text()
    assert invalid == 0
    assert apart < 2.0
    assert off < 15.0


@pytest.mark.skipif(not FORD_DBC.is_file(), reason=f"real Ford DBC not found at {FORD_DBC}")
def test_a_log_in_fords_layout_replays_as_its_reference_twin(tmp_path: Path) -> None:
    """The same drive as the shared Ford DBC lays it out: unsigned big-endian wheel speeds in
    ``WheelSpeed`` with their directions in ``WheelData``, the yaw rate in ``Yaw_Data_FD1``
    with its quality factor (the drive starts with "No_Data_Exists" for its first second,
    as the sender does): it ends where the reference-layout replay ends, the first second's
    yaw readings counted as unusable and nothing else invalid."""
    names = {"FL": "Fl", "FR": "Fr", "RL": "Rl", "RR": "Rr"}
    start: list[float] = []

    def frames(db: Any, reference: Any, msg: Any) -> list[tuple[int, bytes]]:
        wheels, deg_s = _wheels_and_yaw(reference, msg)
        if wheels is not None:
            speeds, data = db.get_message_by_name("WheelSpeed"), db.get_message_by_name("WheelData")
            rad_s = {f"Whl{names[w]}_W_Meas": abs(v) for w, v in wheels.items()}
            dirs = {s.name: 0 for s in data.signals}
            dirs |= {f"WhlDir{names[w]}_D_Actl": int(v < 0) for w, v in wheels.items()}
            return [
                (data.frame_id, data.encode(dirs, strict=False)),
                (speeds.frame_id, speeds.encode(rad_s, strict=False)),
            ]
        if deg_s is not None:
            if not start:
                start.append(msg.timestamp)
            message = db.get_message_by_name("Yaw_Data_FD1")
            values = {s.name: 0 for s in message.signals} | {"VehYaw_W_Actl": math.radians(deg_s)}
            values["VehYawWActl_D_Qf"] = 3 if msg.timestamp - start[0] >= 1.0 else 1
            return [(message.frame_id, message.encode(values, strict=False))]
        return [(msg.arbitration_id, bytes(msg.data))]

    roles = {f"wheel_{w.lower()}": f"WheelSpeed.Whl{f}_W_Meas" for w, f in names.items()}
    roles |= {f"wheel_dir_{w.lower()}": f"WheelData.WhlDir{f}_D_Actl" for w, f in names.items()}
    roles |= {
        "yaw_rate": "Yaw_Data_FD1.VehYaw_W_Actl",
        "yaw_rate_quality": "Yaw_Data_FD1.VehYawWActl_D_Qf",
    }
    invalid, apart, off = _replay_twins(
        tmp_path, "ford", FORD_DBC.read_text(encoding="cp1252"), frames, roles
    )
    assert invalid == 50  # the first second's yaw readings at 50 Hz
    assert apart < 2.0
    assert off < 15.0
