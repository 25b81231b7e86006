"""Replay of recorded logs: every format, damage counted, UTC timestamps, summary, exit codes."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import can
import numpy as np
import pytest
from helpers import T0, asc_line, encode, straight_drive, write_asc

from whonetd.run.cli import main
from whonetd.shell.replay import LogFrames, Pacer


def _frames(seconds: float = 3.0) -> list[can.Message]:
    return straight_drive(seconds)


def test_asc_header_date_is_read_as_utc_absolute(tmp_path: Path) -> None:
    frames = _frames(1.0)
    log = write_asc(tmp_path / "d.asc", frames)
    read = list(LogFrames(log))
    assert len(read) == len(frames)
    assert read[0].timestamp == pytest.approx(T0, abs=1e-6)
    assert read[-1].timestamp == pytest.approx(frames[-1].timestamp, abs=1e-6)


@pytest.mark.parametrize("suffix", [".log", ".csv", ".trc", ".blf"])
def test_python_can_formats_round_trip(tmp_path: Path, suffix: str) -> None:
    frames = _frames(1.0)
    path = tmp_path / f"d{suffix}"
    with can.Logger(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    reader = LogFrames(path)
    read = list(reader)
    assert len(read) == len(frames) and reader.damaged == 0
    assert read[10].arbitration_id == frames[10].arbitration_id
    assert bytes(read[10].data) == bytes(frames[10].data)
    assert read[10].timestamp == pytest.approx(frames[10].timestamp, abs=1e-3)


def test_damaged_asc_lines_are_counted_and_reading_resumes(tmp_path: Path) -> None:
    frames = _frames(1.0)
    lines: list[can.Message | str] = list(frames)
    lines.insert(10, "0.200000 1  B0 Rx d 8 ZZ 1A 0B 1A 0B 1A 0B 1A")  # bad hex: reader raises
    lines.insert(20, "0.300000 1  garbage")  # frame-like, skipped silently by python-can
    log = write_asc(tmp_path / "d.asc", lines)
    reader = LogFrames(log)
    read = list(reader)
    assert len(read) == len(frames)
    assert reader.damaged == 2
    assert [m.timestamp for m in read] == pytest.approx([m.timestamp for m in frames])


def test_damaged_candump_line_is_counted(tmp_path: Path) -> None:
    frames = _frames(0.5)
    path = tmp_path / "d.log"
    with can.Logger(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    text = path.read_text().splitlines()
    text.insert(5, "(1765533600.1) vcan0 0B0#ZZ")
    path.write_text("\n".join(text) + "\n")
    reader = LogFrames(path)
    assert len(list(reader)) == len(frames) and reader.damaged == 1


def test_truncated_blf_stops_at_the_damage(tmp_path: Path) -> None:
    path = tmp_path / "d.blf"
    with can.Logger(path) as writer:
        for msg in _frames(2.0):
            writer.on_message_received(msg)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3] + b"\x00garbage" * 20)
    reader = LogFrames(path)
    read = list(reader)
    assert 0 < len(read) < len(_frames(2.0))


def test_replay_summary_line_and_exit_0(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines: list[can.Message | str] = list(_frames(3.0))
    lines.insert(7, "0.100000 1  B0 Rx d 8 ZZ")
    bad_dlc = encode("WHEEL_SPEEDS", T0 + 1.5)
    lines.insert(30, asc_line(bad_dlc).replace("d 8 ", "d 4 ").rsplit(" ", 4)[0])
    lines.insert(
        40,
        asc_line(
            can.Message(
                timestamp=T0 + 1.6, arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)
            )
        ),
    )
    log = write_asc(tmp_path / "drive.asc", lines)
    out = tmp_path / "fixes.jsonl"
    assert (
        main(["--replay", str(log), "--fast", "--model", "none", "--output-jsonl", str(out)]) == 0
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(
        "whonetd: replayed drive.asc: 362 frames (1 damaged, 1 undecodable), "
        "30 fixes, 3.0 s of log in "
    )
    fixes = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(fixes) == 30 and fixes[0]["t"] == 0.0 and fixes[-1]["t"] == 2.9


def test_missing_log_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--replay", str(tmp_path / "none.asc"), "--model", "none"]) == 2
    assert capsys.readouterr().err == f"whonetd: {tmp_path / 'none.asc'}: no such log file\n"


def test_log_without_readable_frame_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = write_asc(tmp_path / "empty.asc", ["0.1 1  B0 Rx d 8 QQ"])
    assert main(["--replay", str(log), "--fast", "--model", "none"]) == 2
    assert capsys.readouterr().err == f"whonetd: {log}: no readable frame in the log\n"


def test_unsupported_format_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "drive.txt"
    log.write_text("x")
    assert main(["--replay", str(log), "--model", "none"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"whonetd: {log}: unsupported log format '.txt'") and err.count("\n") == 1


def test_bad_arguments_are_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--outage", "10"]) == 2
    assert capsys.readouterr().err == (
        "whonetd: command line: --outage '10': expected START:DURATION in seconds\n"
    )
    assert main(["--frobnicate"]) == 2
    assert "unrecognized arguments: --frobnicate" in capsys.readouterr().err


def _on_channel(msg: can.Message, channel: int) -> str:
    """An ASC frame line on the log's ``channel`` (counted from 1, as the file writes it)."""
    return asc_line(msg).replace(" 1  ", f" {channel}  ", 1)


def _other_bus(start_s: float, seconds: float) -> list[str]:
    """Another bus's traffic on channel 2 under the wheel frame's ID: a different message."""
    return [
        _on_channel(
            can.Message(
                timestamp=T0 + start_s + i * 0.02,
                arbitration_id=0xB0,
                is_extended_id=False,
                data=bytes([0x40, 0x1F, 0x00, 0x10, 0xFF, 0x0F, 0x80, 0x3E]),
            ),
            2,
        )
        for i in range(round(seconds / 0.02))
    ]


def _stamp(line: str) -> float:
    return float(line.split()[0])


def _replay(log: Path, out: Path, *extra: str) -> list[dict]:
    args = ["--replay", str(log), "--fast", "--model", "none", "--output-jsonl", str(out)]
    assert main([*args, *extra]) == 0
    return [json.loads(line) for line in out.read_text().splitlines()]


def test_a_second_channel_under_a_mapped_id_is_not_mixed_in(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    drive = [asc_line(msg) for msg in _frames(3.0)]
    alone = _replay(write_asc(tmp_path / "one.asc", drive), tmp_path / "one.jsonl")
    both = sorted(drive + _other_bus(0.5, 2.0), key=_stamp)
    log = write_asc(tmp_path / "two.asc", both)
    with caplog.at_level(logging.WARNING, logger="whonetd.run.app"):
        mixed = _replay(log, tmp_path / "two.jsonl")
    assert mixed == alone
    told = [r.getMessage() for r in caplog.records if "channel" in r.getMessage()]
    assert told == [
        "WHEEL_SPEEDS frames come on channel 1 and on channel 2: only channel 1's are read "
        "(--channel picks the one to replay)"
    ]


def test_channel_picks_the_logs_channel_to_replay(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    drive = [asc_line(msg) for msg in _frames(3.0)]
    alone = _replay(write_asc(tmp_path / "one.asc", drive), tmp_path / "one.jsonl")
    # the other bus speaks first: read by the first channel, its frames would be the wheels
    log = write_asc(tmp_path / "two.asc", sorted(_other_bus(0.0, 3.0) + drive, key=_stamp))
    with caplog.at_level(logging.WARNING, logger="whonetd.run.app"):
        first = _replay(log, tmp_path / "first.jsonl")
    assert first != alone
    assert any("only channel 2's are read" in r.getMessage() for r in caplog.records)
    assert _replay(log, tmp_path / "picked.jsonl", "--channel", "1") == alone


def test_a_channel_the_log_lacks_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    drive = [asc_line(msg) for msg in _frames(1.0)]
    log = write_asc(tmp_path / "two.asc", sorted(drive + _other_bus(0.0, 1.0), key=_stamp))
    assert main(["--replay", str(log), "--fast", "--model", "none", "--channel", "3"]) == 2
    assert capsys.readouterr().err == (
        f"whonetd: {log}: no frame on channel 3 (the log's channels: 1, 2)\n"
    )


@pytest.mark.parametrize(("suffix", "named"), [(".asc", "2"), (".blf", "2"), (".log", "can1")])
def test_channels_are_named_as_the_log_writes_them(tmp_path: Path, suffix: str, named: str) -> None:
    frames = _frames(0.2)
    path = tmp_path / f"d{suffix}"
    with can.Logger(path) as writer:
        for i, msg in enumerate(frames):
            msg.channel = (1 if i % 2 else 0) if suffix != ".log" else f"can{i % 2}"
            writer.on_message_received(msg)
    reader = LogFrames(path, channel=named)
    read = list(reader)
    assert len(read) == len(frames) // 2 and reader.off_channel == len(frames) - len(read)
    assert {reader.channel_name(msg.channel) for msg in read} == {named}


def test_pacer_holds_frames_to_recorded_pace() -> None:
    now = [100.0]
    pacer = Pacer(speed=10.0, clock=lambda: now[0])
    assert pacer.delay(T0) == 0.0
    assert pacer.delay(T0 + 5.0) == pytest.approx(0.5)
    now[0] = 101.0
    assert pacer.delay(T0 + 5.0) == 0.0


def test_bad_frames_are_logged_rate_limited_not_per_frame(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    lines: list[can.Message | str] = list(_frames(3.0))
    short = asc_line(encode("WHEEL_SPEEDS", T0)).replace("d 8 ", "d 4 ").rsplit(" ", 4)[0]
    for i in range(200):
        lines.insert(10 + i, short.replace("0.000000", f"{0.01 + i * 0.01:.6f}", 1))
    log = write_asc(
        tmp_path / "drive.asc",
        sorted(
            lines, key=lambda x: float(x.split()[0]) if isinstance(x, str) else x.timestamp - T0
        ),
    )
    with caplog.at_level(logging.WARNING, logger="whonetd.run.app"):
        assert main(["--replay", str(log), "--fast", "--model", "none"]) == 0
    warnings = [r.getMessage() for r in caplog.records if "did not decode" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].startswith("200 new frames that did not decode")


def test_the_trainer_names_a_two_channel_log_and_how_to_split_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """whonet-train reads a log as replay does, by each ID's first channel; it says so, and
    the advice (replay one channel into a recording) gives the log of that channel alone."""
    from helpers import REFERENCE_CONFIG, write_config

    from whonetd.config import load_config
    from whonetd.learn.dataset import log_seconds

    config = load_config(write_config(tmp_path / "c.toml", REFERENCE_CONFIG))
    drive = [asc_line(msg) for msg in _frames(4.0)]
    alone = log_seconds(write_asc(tmp_path / "one.asc", drive), config)
    log = write_asc(tmp_path / "two.asc", sorted(_other_bus(0.0, 4.0) + drive, key=_stamp))
    with caplog.at_level(logging.WARNING, logger="whonetd.learn.dataset"):
        log_seconds(log, config)
    told = [r.getMessage() for r in caplog.records if "channel" in r.getMessage()]
    assert told == [
        f"{log}: WHEEL_SPEEDS frames come on channel 2 and on channel 1: only channel 2's are "
        "read (whonetd --replay LOG --channel N --record DIR writes one channel's log)"
    ]
    record = tmp_path / "rec"
    args = ["--replay", str(log), "--fast", "--model", "none", "--channel", "1"]
    assert main([*args, "--record", str(record)]) == 0
    (split,) = sorted(record.glob("*.blf"))
    got = log_seconds(split, config)
    assert len(got) == len(alone) >= 3
    assert np.array_equal(got.features, alone.features)
    assert np.array_equal(got.rear_rad, alone.rear_rad)


def test_a_channel_in_a_log_that_names_none_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """python-can's CSV has no channel column: no frame is on any named channel."""
    path = tmp_path / "d.csv"
    with can.Logger(path) as writer:
        for msg in _frames(0.2):
            writer.on_message_received(msg)
    assert main(["--replay", str(path), "--fast", "--model", "none", "--channel", "1"]) == 2
    assert capsys.readouterr().err == (
        f"whonetd: {path}: no frame on channel 1 (the log's channels: none)\n"
    )
