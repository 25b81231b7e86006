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
import pytest
from helpers import REFERENCE_DBC, REFERENCE_SIGNALS, T0, free_port, gpsfake, straight_drive
from test_live import Sender, make_daemon, parked_nmea, running, watching

from whonetd.config import RecordConfig, load_config
from whonetd.core.samples import GnssFix
from whonetd.core.signals import Decoder
from whonetd.errors import ConfigError
from whonetd.run import cli
from whonetd.run.app import build_pipeline
from whonetd.shell.gnss import Backoff
from whonetd.shell.record import RETRY_S, GnssEncoder, Recorder, open_private, replay_config
from whonetd.shell.replay import LogFrames

REPO = Path(__file__).resolve().parents[1]
DRIVE = REPO / "examples" / "drive.asc"
MAPPED = [(0xB0, False), (0xB1, False), (0x3C0, False), (0x3C1, False)]


def gpsd_config(directory: Path, extra: str = "") -> Path:
    """Reference wheels and yaw, GNSS from gpsd (so CAN GNSS roles are not used live)."""
    path = directory / "car.toml"
    path.write_text(
        f'[can]\ndbc = ["{REFERENCE_DBC}"]\n{REFERENCE_SIGNALS}\n'
        f'[model]\npath = "none"\n[gnss]\nsource = "gpsd"\n{extra}',
        encoding="utf-8",
    )
    return path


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
    decoder = Decoder.from_config(config)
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
    log = parked_nmea(short / "parked.nmea", lat, lon, epochs=60)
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
                    while sum(tpv["status"] == 6 for tpv in client.tpvs) < 10:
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
    assert compared > 20 and sum(tpv["status"] == 6 for tpv in tpvs) >= 10
    print(json.dumps(status["record"]))


def _unix(text: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
