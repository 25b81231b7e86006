"""Fault corpus: bad logs in every supported format and bad data inside good ones.

Truncated, garbled, binary, empty, a directory, huge lines; wrong DLC, out-of-range and
invalid-marker values, wheel spikes; GNSS jumps of 100 m and 1 km and a flapping fix.
Each replay ends with its summary and exit 0 (or one line and exit 2 when nothing is
readable), never a traceback, and the counters say what happened. (Resuming after runs
of bad lines is perf's, in tests/test_replay_fastpath.py; these are the end-to-end cases.)
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import can
import pytest
from helpers import PACKAGED_CONFIG, T0, encode, straight_drive

from whonetd.config import load_config
from whonetd.run.app import ReplaySummary, RunOptions, replay
from whonetd.run.cli import main

CONFIG = load_config(PACKAGED_CONFIG).with_changes(model=None)
FORMATS = (".asc", ".log", ".trc", ".csv", ".blf")
TEXT_FORMATS = (".asc", ".log", ".trc", ".csv")


def write_log(path: Path, frames: list[can.Message]) -> Path:
    """``frames`` in the format of ``path``'s suffix, written by python-can."""
    with can.Logger(str(path)) as logger:
        for msg in frames:
            logger.on_message_received(msg)
    return path


def run(path: Path) -> ReplaySummary:
    """Replay ``path`` as fast as possible."""
    return asyncio.run(replay(CONFIG, RunOptions(replay=path, fast=True)))


def cli_replay(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Exit status and stderr of the command line replaying ``path``."""
    code = main(["--model", "none", "--replay", str(path), "--fast"])
    return code, capsys.readouterr().err


DRIVE = straight_drive(6.0)


@pytest.mark.parametrize("suffix", FORMATS)
def test_a_log_cut_in_half_replays_what_it_has(
    tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_log(tmp_path / f"cut{suffix}", DRIVE)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    code, err = cli_replay(path, capsys)
    assert code == 0 and "Traceback" not in err
    assert err.splitlines()[-1].startswith(f"whonetd: replayed cut{suffix}: ")


@pytest.mark.parametrize("suffix", TEXT_FORMATS)
def test_garbled_binary_and_huge_lines_are_counted_and_skipped(tmp_path: Path, suffix: str) -> None:
    path = write_log(tmp_path / f"g{suffix}", DRIVE)
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    middle = len(lines) // 2
    junk = [
        "\x00\x01\x02 binary \xff\xfe\n",
        "x" * 200_000 + "\n",
        "(((( zz garbage )))\n",
        "9" * 50 + "\n",
    ]
    path.write_text("".join(lines[:middle] + junk + lines[middle:]), encoding="utf-8")
    summary = run(path)
    clean = run(write_log(tmp_path / f"clean{suffix}", DRIVE))
    assert summary.fixes == clean.fixes
    assert summary.frames == clean.frames


@pytest.mark.parametrize("suffix", FORMATS)
def test_an_empty_log_is_one_line_exit_2(
    tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(b"")
    code, err = cli_replay(path, capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("suffix", FORMATS)
def test_random_bytes_as_a_log_is_one_line_exit_2(
    tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / f"noise{suffix}"
    path.write_bytes(bytes((i * 131 + 7) % 256 for i in range(20_000)))
    code, err = cli_replay(path, capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err


def test_a_directory_named_like_a_log_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "dir.asc"
    path.mkdir()
    code, err = cli_replay(path, capsys)
    assert code == 2 and err == f"whonetd: {path}: no such log file\n"


def wheels(t: float, raw: int) -> can.Message:
    """A wheel frame whose four raw int16 values are ``raw`` (0.01 rad/s a count)."""
    data = raw.to_bytes(2, "little", signed=True) * 4
    return can.Message(timestamp=t, arbitration_id=0xB0, data=data, is_extended_id=False)


def test_wrong_dlc_out_of_range_and_invalid_marker_frames_are_counted(tmp_path: Path) -> None:
    bad = [
        can.Message(
            timestamp=T0 + 2.001,
            arbitration_id=0xB0,
            data=b"\x01\x02\x03\x04",
            is_extended_id=False,
        ),
        can.Message(timestamp=T0 + 2.002, arbitration_id=0xB1, data=b"", is_extended_id=False),
        wheels(T0 + 2.003, 32767),  # 327.67 rad/s: outside [-300, 300]
        wheels(T0 + 2.004, -32768),  # the usual "invalid" marker
    ]
    frames = sorted([*DRIVE, *bad], key=lambda m: m.timestamp)
    summary = run(write_log(tmp_path / "bad.asc", frames))
    clean = run(write_log(tmp_path / "clean.asc", DRIVE))
    assert summary.undecodable == 2
    assert summary.fixes == clean.fixes


def final_fix(path: Path) -> dict[str, float]:
    """The last TPV of a replay of ``path``."""
    out = path.with_suffix(".jsonl")
    asyncio.run(replay(CONFIG, RunOptions(replay=path, fast=True, output_jsonl=str(out))))
    import json

    return json.loads(out.read_text().splitlines()[-1])


def metres(a: dict[str, float], b: dict[str, float]) -> float:
    """Distance between two TPVs' positions (small-angle, m)."""
    north = (a["lat"] - b["lat"]) * 111_320.0
    east = (a["lon"] - b["lon"]) * 111_320.0 * math.cos(math.radians(a["lat"]))
    return math.hypot(north, east)


def test_a_one_frame_wheel_spike_moves_the_position_by_at_most_its_own_length(
    tmp_path: Path,
) -> None:
    spike = [wheels(T0 + 3.0005, 25000)]  # 250 rad/s for one 20 ms frame: 1.5 m at most
    frames = sorted([*DRIVE, *spike], key=lambda m: m.timestamp)
    clean = final_fix(write_log(tmp_path / "clean.asc", DRIVE))
    spiked = final_fix(write_log(tmp_path / "spike.asc", frames))
    assert metres(clean, spiked) < 2.0


@pytest.mark.parametrize("jump_m", [100.0, 1000.0])
def test_a_gnss_jump_is_rejected_and_the_track_holds(tmp_path: Path, jump_m: float) -> None:
    frames = [
        encode("GNSS_POSITION", m.timestamp, LATITUDE=52.40 + jump_m / 111_320.0, LONGITUDE=-1.5)
        if m.arbitration_id == 0x3C0 and abs(m.timestamp - (T0 + 4.0)) < 0.01
        else m
        for m in DRIVE
    ]
    clean = final_fix(write_log(tmp_path / "clean.asc", DRIVE))
    jumped = final_fix(write_log(tmp_path / "jump.asc", frames))
    assert metres(clean, jumped) < 5.0


def test_a_flapping_fix_type_is_survived(tmp_path: Path) -> None:
    flapping = []
    for m in DRIVE:
        if m.arbitration_id == 0x3C1:
            fix_type = 3 if round((m.timestamp - T0) * 10) % 2 else 0
            m = encode("GNSS_STATUS", m.timestamp, FIX_TYPE=fix_type, NUM_SATS=8, HDOP=1.0)
        flapping.append(m)
    last = final_fix(write_log(tmp_path / "flap.asc", flapping))
    clean = final_fix(write_log(tmp_path / "clean.asc", DRIVE))
    assert last["mode"] == 2 and metres(clean, last) < 5.0
