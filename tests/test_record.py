"""Recording: rotating BLF training logs that replay to the fixes the daemon published.

Round trips run the real pieces: the command line's --replay with --record, the live daemon
on python-can's virtual bus with GNSS from gpsd (gpsfake), python-can's BLF reader. The only
stand-in is /dev/full for a full disk.
"""

from __future__ import annotations

import asyncio
import json
import stat
import time
from pathlib import Path

import can
import numpy as np
import pytest
from helpers import (
    T0,
    free_port,
    gpsfake,
    reference_config,
    straight_drive,
)
from test_live import Sender, make_daemon, parked_nmea, running, watching

from whonetd.config import RecordConfig, load_config
from whonetd.core.samples import GnssFix
from whonetd.errors import ConfigError
from whonetd.run import cli
from whonetd.run.app import build_pipeline
from whonetd.shell.backoff import Backoff
from whonetd.shell.loaders import load_decoder
from whonetd.shell.record import RETRY_S, GnssEncoder, Recorder, open_private, replay_config
from whonetd.shell.replay import LogFrames

REPO = Path(__file__).resolve().parents[1]
DRIVE = REPO / "examples" / "drive.asc"
MAPPED = [(0xB0, False), (0xB1, False), (0x3C0, False), (0x3C1, False)]


def gpsd_config(directory: Path, extra: str = "") -> Path:
    """Reference wheels and yaw, GNSS from gpsd (so CAN GNSS roles are not used live)."""
    return reference_config(directory / "car.toml", extra, gnss={"source": "gpsd"})


def recordings(directory: Path) -> list[Path]:
    return sorted(directory.glob("whonetd-*.blf"))


def test_replay_with_record_then_replaying_the_recording_gives_the_same_fixes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    record = tmp_path / "rec"
    first, second = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    argv = ["--replay", str(DRIVE), "--fast", "--record", str(record)]
    assert cli.main([*argv, "--output-jsonl", str(first)]) == 0
    (blf,) = recordings(record)
    assert stat.S_IMODE(blf.stat().st_mode) == 0o640
    assert cli.main(["--replay", str(blf), "--fast", "--output-jsonl", str(second)]) == 0
    lines = first.read_text().splitlines()
    assert len(lines) == 1800 and lines == second.read_text().splitlines()
    assert "1800 fixes" in capsys.readouterr().err


def test_rotation_by_size_each_file_self_contained_and_budget_kept(
    tmp_path: Path,
) -> None:
    frames = straight_drive(120.0)
    settings = RecordConfig(dir=tmp_path, file_mb=0.012, file_s=1000.0, budget_mb=0.03)
    rec = Recorder(settings, MAPPED, gnss=False)
    unmapped = can.Message(timestamp=T0, arbitration_id=0x123, data=bytes(8))
    rec.frame(unmapped)  # not mapped, not recorded
    for msg in frames:
        rec.frame(msg)
    rec.close()
    files = recordings(tmp_path)
    sizes = [path.stat().st_size for path in files]
    assert rec.files > 5 and rec.deleted == rec.files - len(files) > 0
    assert sum(sizes) <= 30_000 and max(sizes) <= 12_000 + 12_000
    assert rec.status()["state"] == "recording" and rec.frames == len(frames)
    # The newest files hold the latest frames, in order and unchanged.
    kept = [msg for path in files for msg in LogFrames(path)]
    tail = frames[-len(kept) :]
    assert [(m.arbitration_id, bytes(m.data)) for m in kept] == [
        (m.arbitration_id, bytes(m.data)) for m in tail
    ]
    assert all(abs(a.timestamp - b.timestamp) < 1e-6 for a, b in zip(kept, tail, strict=True))
    # Every file replays on its own to fused GNSS.
    config = load_config(gpsd_config(tmp_path))
    for path in files:
        pipeline = build_pipeline(replay_config(config))
        for msg in LogFrames(path):
            pipeline.feed(msg)
        assert pipeline.counters.gnss_fused > 0


def test_age_rotation_follows_frame_time(tmp_path: Path) -> None:
    rec = Recorder(RecordConfig(dir=tmp_path, file_s=10.0), MAPPED, gnss=False)
    for msg in straight_drive(35.0, gnss=False):
        rec.frame(msg)
    rec.close()
    files = recordings(tmp_path)
    assert [p.name for p in files] == [
        "whonetd-20251212T100000Z.blf",
        "whonetd-20251212T100010Z.blf",
        "whonetd-20251212T100020Z.blf",
        "whonetd-20251212T100030Z.blf",
    ]


def test_gnss_encoded_as_reference_frames_decodes_back(tmp_path: Path) -> None:
    encoder = GnssEncoder()
    config = replay_config(load_config(gpsd_config(tmp_path)))
    decoder = load_decoder(config)
    moving = GnssFix(
        T0, 52.4068123, -1.5197456, fix_type=2, hdop=0.9, speed_mps=13.9, course_deg=87.5
    )
    parked = GnssFix(T0 + 5, 52.4068123, -1.5197456, fix_type=3, hdop=None)
    out = []
    for fix in (moving, parked):
        for msg in encoder.frames(fix):
            out += decoder.decode(msg)
    a, b = out
    assert a.t == T0 and a.fix_type == 2 and a.hdop == pytest.approx(0.9)
    assert abs(a.lat - moving.lat) < 1e-7 and abs(a.lon - moving.lon) < 1e-7
    assert a.speed_mps == pytest.approx(13.9) and a.course_deg == pytest.approx(87.5)
    assert b.fix_type == 3 and b.course_deg is None and b.hdop == 0.0
    # the missing course is out of COURSE's range (invalid), and its reason says "absent"
    assert decoder.counters.invalid == 1
    assert decoder.counters.by_reason == {"not_available:gnss_course": 1}


def test_unwritable_dir_stops_recording_not_the_caller(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rec = Recorder(RecordConfig(dir=blocker / "record"), MAPPED, gnss=False)
    for msg in straight_drive(2.0):
        rec.frame(msg)
    rec.close()
    status = rec.status()
    assert status["state"] == "stopped" and status["frames"] == 0
    assert status["error"].startswith(str(blocker)) and "Not a directory" in status["error"]


def test_full_disk_stops_recording_and_a_new_file_is_tried_later(tmp_path: Path) -> None:
    calls: list[Path] = []

    def opener(path: Path):  # the first file lands on a full disk
        calls.append(path)
        return open("/dev/full", "wb+") if len(calls) == 1 else open_private(path)

    rec = Recorder(RecordConfig(dir=tmp_path), MAPPED, gnss=False, opener=opener)
    frames = straight_drive(RETRY_S + 40.0)
    for msg in frames:
        rec.frame(msg)
        if rec.error is not None and len(calls) == 1:
            status = rec.status()
            assert status["state"] == "stopped" and "No space left on device" in status["error"]
    rec.close()
    assert rec.errors == 1 and len(calls) == 2 and rec.status()["state"] == "recording"
    (path,) = recordings(tmp_path)
    kept = list(LogFrames(path))
    assert kept[0].timestamp >= frames[0].timestamp + RETRY_S
    assert kept[-1].timestamp == pytest.approx(frames[-1].timestamp, abs=1e-6)


def test_record_config_and_command_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = load_config(gpsd_config(tmp_path, '[record]\ndir = "rec"\nfile_mb = 8\n'))
    assert config.record == RecordConfig(dir=tmp_path / "rec", file_mb=8.0)
    with pytest.raises(ConfigError, match=r"\[record\] file_mb: must be at most budget_mb"):
        load_config(gpsd_config(tmp_path, "[record]\nfile_mb = 10\nbudget_mb = 5\n"))
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    path = str(gpsd_config(tmp_path))
    args = cli.build_parser().parse_args(["--config", path, "--record"])
    with pytest.raises(ConfigError, match="--record: give a DIR"):
        cli.resolve_config(args)
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    args = cli.build_parser().parse_args(["--config", path, "--record", "--record-all"])
    record = cli.resolve_config(args).record
    assert record.dir == tmp_path / "state" / "record" and record.all_frames


def test_live_gpsd_recording_replays_to_the_published_fixes(tmp_path: Path) -> None:
    """Wheels on the virtual bus, GNSS from gpsfake: the recording replays to the same fixes."""
    import tempfile

    from test_live import live_config

    short = Path(tempfile.mkdtemp(prefix="wr-"))
    channel = f"record-{time.monotonic_ns()}"
    lat, lon = 52.40680, -1.51970
    port = free_port()
    # 400 epochs stream for 36 s, longer than the wait: a late connect still sees fixes.
    log = parked_nmea(short / "parked.nmea", lat, lon, epochs=400)
    extra = f'\n[gnss]\nsource = "gpsd"\ngpsd = "127.0.0.1:{port}"\n[record]\ndir = "rec"\n'
    daemon = make_daemon(live_config(short, channel, extra=extra), time.time)
    assert daemon.gnss is not None
    daemon.gnss.backoff = Backoff(0.05, 0.2)
    sender = Sender(channel)

    async def main() -> tuple[list[dict], dict]:
        async with running(daemon), watching(daemon) as client:
            sender.start()
            with gpsfake(log, port, pace_s=0.03):
                async with asyncio.timeout(30):
                    while sum(tpv.get("status") == 6 for tpv in client.tpvs) < 10:
                        await asyncio.sleep(0.01)
                status = await client.status()
            return list(client.tpvs), status

    try:
        tpvs, status = asyncio.run(main())
    finally:
        sender.halt.set()
        sender.join(30)
    assert status["record"]["state"] == "recording" and status["record"]["gnss_fixes"] > 0
    (blf,) = recordings(short / "rec")
    assert stat.S_IMODE(blf.stat().st_mode) == 0o640
    pipeline = build_pipeline(replay_config(daemon.config))
    frames = list(LogFrames(blf))
    assert {m.arbitration_id for m in frames} == {0xB0, 0x3C0, 0x3C1}
    replayed = {}
    for msg in frames:
        for fix in pipeline.feed(msg):
            replayed[fix.tpv()["time"]] = fix.tpv()
    last = frames[-1].timestamp
    compared = 0
    for tpv in tpvs:
        got = replayed.get(tpv["time"])
        if got is None:
            assert _unix(tpv["time"]) > last - 0.2  # only the tail after the last frame
            continue
        compared += 1
        assert (got["mode"], got.get("status")) == (tpv["mode"], tpv.get("status"))
        if tpv["mode"] == 2:
            assert abs(got["lat"] - tpv["lat"]) < 3e-7 and abs(got["lon"] - tpv["lon"]) < 3e-7
    assert compared > 20 and sum(tpv.get("status") == 6 for tpv in tpvs) >= 10
    print(json.dumps(status["record"]))


def _unix(text: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


# --- training on recordings ----------------------------------------------------------------


def record_like_the_daemon(
    drive_frames: list[can.Message], directory: Path, config, file_s: float = 3600.0
) -> None:
    """What the daemon with gpsd records: wheel and yaw frames, GNSS fixes as reference frames.

    The drive's CAN GNSS stands in for the receiver: decoded to fixes, never recorded as is.
    """
    from whonetd.run.daemon import live_config

    live = load_decoder(live_config(config))  # gpsd: wheels and yaw only
    gnss = load_decoder(replay_config(config))
    rec = Recorder(RecordConfig(dir=directory, file_s=file_s), live.frame_ids, gnss=True)
    for msg in drive_frames:
        if msg.arbitration_id in (0x3C0, 0x3C1):
            for sample in gnss.decode(msg):
                if isinstance(sample, GnssFix):
                    rec.gnss(sample)
        else:
            rec.frame(msg)
    rec.close()


def sim_messages(scenario: str, seconds: float, seed: int) -> list[can.Message]:
    from whonetd.sim import simulate

    f = simulate(scenario, seconds, seed=seed).frames
    return [
        can.Message(
            timestamp=T0 + float(t), arbitration_id=int(i), data=bytes(d), is_extended_id=False
        )
        for t, i, d in zip(f.t_s, f.ids, f.data, strict=True)
    ]


def test_training_data_from_a_recording_equals_the_logs_own(tmp_path: Path) -> None:
    from helpers import REFERENCE_CONFIG, write_config

    from whonetd.learn.dataset import log_seconds

    frames = sim_messages("town", 60.0, seed=4)
    original = tmp_path / "drive.blf"
    with can.BLFWriter(original) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    config = load_config(gpsd_config(tmp_path))
    record_like_the_daemon(frames, tmp_path / "rec", config)
    (blf,) = recordings(tmp_path / "rec")
    can_config = load_config(write_config(tmp_path / "can.toml", REFERENCE_CONFIG))
    want = log_seconds(original, can_config)
    got = log_seconds(blf, config)
    assert len(got) == len(want) > 50
    assert np.array_equal(got.features, want.features)
    assert np.array_equal(got.rear_rad, want.rear_rad)
    # The log starts with a GNSS_STATUS frame, which the recording holds at its position's
    # time (0.3 ms later): the grid starts there, so only the first boundary differs.
    assert got.start_unix - want.start_unix == pytest.approx(0.0003, abs=1e-6)
    assert np.allclose(got.gnss_lat[1:], want.gnss_lat[1:], atol=2e-7, equal_nan=True)
    assert np.allclose(got.gnss_lon[1:], want.gnss_lon[1:], atol=2e-7, equal_nan=True)
    assert np.isfinite(got.gnss_lat).sum() > 50


def test_whonet_train_on_recordings_alone(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from whonetd.learn.train import main

    config_path = gpsd_config(tmp_path)
    config = load_config(config_path)
    for seed in (1, 2):
        record_like_the_daemon(sim_messages("country", 50.0, seed), tmp_path / "rec", config, 30.0)
    blfs = recordings(tmp_path / "rec")
    assert len(blfs) == 4
    out = tmp_path / "car.onnx"
    argv = ["--config", str(config_path), "-o", str(out), *map(str, blfs)]
    assert main([*argv, "--epochs", "2", "--no-progress", "--force"]) == 0
    side = json.loads(out.with_suffix(".json").read_text())
    car = side["car"]  # the car it was trained for, as the config describes it
    assert car["signals"]["wheel_rl"] == "WHEEL_SPEEDS.WHEEL_SPEED_RL"
    assert car["vehicle"]["track_width_m"] == config.vehicle.track_width_m
    assert 0.9 < car["wheel_scale"] < 1.1 and len(car["wheel_scale_range"]) == 2
    assert side["trained_on"]["drives"] + side["trained_on"]["validation"]["drives"] == len(blfs)
    assert side["metrics"]["seconds"] > 0
    assert "whonet-train: wrote" in capsys.readouterr().err


def test_a_file_cut_by_a_power_loss_replays_up_to_its_last_container(tmp_path: Path) -> None:
    import shutil

    rec = Recorder(RecordConfig(dir=tmp_path / "rec"), MAPPED, gnss=False)
    frames = straight_drive(120.0)
    for msg in frames:
        rec.frame(msg)
    (path,) = recordings(tmp_path / "rec")
    cut = shutil.copy(path, tmp_path / "cut.blf")  # the disk's bytes before close()
    got = list(LogFrames(Path(cut)))
    assert got[0].timestamp == pytest.approx(frames[0].timestamp, abs=1e-6)  # header kept
    lost = frames[len(got) :]
    assert len(got) > 0.9 * len(frames) and len(lost) * 48 < 64 * 1024 + 8192
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in frames[: len(got)]]
