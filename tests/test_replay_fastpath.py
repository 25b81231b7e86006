"""The replay fast path: dropping unmapped frames before python-can builds them changes no
count. A fault corpus per text format (truncated, garbled, binary, huge lines, wrong DLC,
runs of garbage) is read with and without the pre-filter, and must give the same damaged,
frame and undecodable counts and the same mapped frames; plus the resume after bad runs."""

from __future__ import annotations

import random
from pathlib import Path

import can
import pytest
from helpers import PACKAGED_CONFIG, T0, straight_drive

from whonetd.config import load_config
from whonetd.core.signals import Decoder
from whonetd.shell.loaders import load_decoder
from whonetd.shell.replay import _FRAME_LINE, LogFrames

TEXT = (".asc", ".log", ".trc", ".csv")


def decoder() -> Decoder:
    return load_decoder(load_config(PACKAGED_CONFIG))


KEEP = frozenset(decoder().frame_ids)


def bus_frames(seconds: float = 1.0) -> list[can.Message]:
    """The reference drive with other traffic between its frames: standard and extended
    IDs, DLC 0 to 8, about three other frames to each mapped one."""
    rng = random.Random(7)
    out: list[can.Message] = []
    for msg in straight_drive(seconds):
        out.append(msg)
        for k in range(3):
            extended = rng.random() < 0.2
            frame_id = rng.randrange(0x1FFFFFFF if extended else 0x7FF)
            if (frame_id, extended) in KEEP:
                continue
            out.append(
                can.Message(
                    timestamp=float(msg.timestamp) + 0.0001 * (k + 1),
                    arbitration_id=frame_id,
                    is_extended_id=extended,
                    data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                )
            )
    return out


def write_log(path: Path, frames: list[can.Message]) -> Path:
    with can.Logger(path) as writer:
        for msg in frames:
            writer.on_message_received(msg)
    return path


def _garble(line: str, rng: random.Random) -> str:
    i = rng.randrange(max(1, len(line) - 1))
    return line[:i] + rng.choice("Zz#x.,;-( \t") + line[i + 1 :]


def _wrong_dlc(line: str, rng: random.Random) -> str:
    """Another DLC digit, or a byte too few, wherever the format keeps them."""
    if rng.random() < 0.5:
        return line.rsplit(" ", 1)[0] if " " in line.strip() else line[:-2]
    for old in (" d 8 ", ",8,", "  8    "):
        if old in line:
            return line.replace(old, old.replace("8", str(rng.randrange(10))), 1)
    return line[:-2]


FAULTS = ("garbled", "binary", "huge", "wrong_dlc", "garbage_run", "truncated")


def damage(path: Path, fault: str, seed: int = 1) -> None:
    """Apply one kind of fault to a text log in place, to frame lines all through it."""
    rng = random.Random(seed)
    frame_line = _FRAME_LINE[path.suffix]
    lines = path.read_bytes().decode().splitlines(keepends=True)
    body = [i for i, line in enumerate(lines) if frame_line.match(line)]
    out: list[bytes] = []
    hit = set(rng.sample(body, max(3, len(body) // 25)))
    for i, line in enumerate(lines):
        if i not in hit or fault == "truncated":
            out.append(line.encode())
            continue
        if fault == "garbled":
            out.append(_garble(line, rng).encode())
        elif fault == "binary":
            out.append(line.encode())
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))) + b"\n")
        elif fault == "huge":
            out.append(line.rstrip("\n").encode() + b" " + b"A" * 200_000 + b"\n")
            out.append(line[:12].encode() + b"9" * 100_000 + b"\n")
        elif fault == "wrong_dlc":
            out.append(_wrong_dlc(line.rstrip("\n"), rng).encode() + b"\n")
        elif fault == "garbage_run":
            out.append(_garble(line, rng).encode())
            out.extend(b"(zz" + b"z" * rng.randrange(40) + b"\n" for _ in range(30))
    data = b"".join(out)
    if fault == "truncated":
        data = data[: len(data) * 3 // 5 + 7]  # mid-line
    path.write_bytes(data)


def read(path: Path, keep: frozenset[tuple[int, bool]] | None) -> dict:
    frames = LogFrames(path, keep)
    dec = decoder()
    mapped = []
    for msg in frames:
        dec.decode(msg)
        if (msg.arbitration_id, msg.is_extended_id) in KEEP:
            mapped.append((msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.dlc))
    return {
        "frames": frames.frames,
        "damaged": frames.damaged,
        "undecodable": dec.counters.undecodable,
        "mapped": mapped,
        "dropped": frames.dropped,
    }


@pytest.mark.parametrize("suffix", TEXT)
def test_clean_log_drops_every_unmapped_frame(tmp_path, suffix):
    frames = bus_frames()
    path = write_log(tmp_path / f"bus{suffix}", frames)
    full, fast = read(path, None), read(path, KEEP)
    unmapped = sum((m.arbitration_id, m.is_extended_id) not in KEEP for m in frames)
    assert full["frames"] == fast["frames"] == len(frames)
    assert full["damaged"] == fast["damaged"] == 0
    assert fast["dropped"] == unmapped and full["dropped"] == 0
    assert fast["mapped"] == full["mapped"] and len(fast["mapped"]) == len(frames) - unmapped


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("suffix", TEXT)
def test_fault_corpus_counts_as_a_full_parse(tmp_path, suffix, fault):
    path = write_log(tmp_path / f"bus{suffix}", bus_frames())
    damage(path, fault)
    full, fast = read(path, None), read(path, KEEP)
    for key in ("frames", "damaged", "undecodable", "mapped"):
        assert fast[key] == full[key], key
    if fault in ("garbled", "garbage_run") or (fault == "binary" and suffix in (".log", ".csv")):
        assert full["damaged"] > 0  # (ASC and TRC readers pass over lines unlike a frame)
    assert fast["dropped"] > 0


def test_dropped_lines_are_exactly_the_well_formed_unmapped_ones(tmp_path):
    """A bad line of an unmapped ID is never dropped: python-can's verdict counts it."""
    lines = [
        "date Fri Dec 12 10:00:00.000 2025",
        "base hex  timestamps absolute",
        "internal events logged",
        "Begin Triggerblock Fri Dec 12 10:00:00.000 2025",
        " 0.005000 1  1A0             Rx   d 8 00 01 02 03 04 05 06 07",  # ends the header: read
        " 0.010000 1  1A0             Rx   d 8 00 01 02 03 04 05 06 07",  # dropped
        " 0.020000 1  1A0             Rx   d 8 00 01 0G 03 04 05 06 07",  # damaged
        " 0.030000 1  1A0             Rx   d 2 00 01  Length = 0 BitCount = 64",  # dropped
        " 0.040000 1  1A0             Rx   d 4 00 01",  # short: read by python-can
        " 0.050000 1  1A0x            Rx   d 1 FF",  # extended, dropped
        " 0.060000 1  1A0             Rx   d 8 00 01 02 03 04 05 06 07 08 09",  # dropped
        " 0.070000 1  1A0             Rx   d 3 100 01 02",  # damaged (3 hex digits)
        "End TriggerBlock",
    ]
    path = tmp_path / "d.asc"
    path.write_text("\n".join(lines) + "\n")
    full, fast = LogFrames(path), LogFrames(path, KEEP)
    assert len(list(full)) == 6 and full.damaged == 2
    assert len(list(fast)) == 2 and fast.dropped == 4 and fast.damaged == 2
    assert fast.frames == full.frames == 6


def test_candump_resumes_after_a_damaged_line_and_a_run_of_garbage(tmp_path):
    """Issue 11 finding 6: one damaged line, then 720 '(zz' lines, then the rest."""
    frames = straight_drive(4.0)
    path = write_log(tmp_path / "d.log", frames)
    text = path.read_text().splitlines()
    bad = [text[100].replace("#", "#ZZ")] + ["(zz" + "z" * (k % 7) for k in range(720)]
    path.write_text("\n".join([*text[:100], *bad, *text[100:]]) + "\n")
    for keep in (None, KEEP):
        reader = LogFrames(path, keep)
        assert len(list(reader)) == len(frames)
        assert reader.damaged == 721 and reader.frames == len(frames)


#: A broken line that looks like a frame in each format (python-can skips or stops at it).
BROKEN = {
    ".asc": " 1.000000 1  ZZZ             Rx   d 8 QQ",
    ".log": "(1.0) vcan0 ZZZ#QQ",
    ".trc": "     99         1.000 DT  1     ZZZZ Rx -  8    QQ",
    ".csv": "1.0,0xZZ,0,0,0,8,@@",
}


@pytest.mark.parametrize("suffix", TEXT)
def test_every_format_resumes_after_runs_of_bad_lines(tmp_path, suffix):
    frames = straight_drive(2.0)
    path = write_log(tmp_path / f"d{suffix}", frames)
    frame_line = _FRAME_LINE[suffix]
    text = path.read_text().splitlines()
    body = [i for i, line in enumerate(text) if frame_line.match(line)]
    out = []
    runs = 0
    for i, line in enumerate(text):
        out.append(line)
        if i in body[10::40]:
            out.extend([BROKEN[suffix], "(zz", "\x00\x01garbage", "ZZZZ,,,,", BROKEN[suffix]])
            runs += 1
    path.write_text("\n".join(out) + "\n")
    reader = LogFrames(path, KEEP)
    assert len(list(reader)) == len(frames)
    assert runs > 3 and reader.damaged >= 2 * runs  # every run counted, nothing after it lost


def test_unreadable_header_counts_every_frame_line(tmp_path):
    path = write_log(tmp_path / "d.trc", straight_drive(0.5))
    text = "".join(
        line for line in path.read_text().splitlines(keepends=True) if "$COLUMNS" not in line
    )
    path.write_text(text)
    reader = LogFrames(path, KEEP)
    assert list(reader) == []
    assert reader.damaged == sum(1 for line in text.splitlines() if line[:1] == " ")


def test_half_truncated_blf_counts_what_its_header_promised(tmp_path):
    frames = straight_drive(8.0)
    path = write_log(tmp_path / "d.blf", frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    reader = LogFrames(path)
    read_back = list(reader)
    assert 0 < len(read_back) < len(frames)
    assert reader.damaged == len(frames) - len(read_back)


def test_dropped_frames_still_count_in_the_replay_summary(tmp_path, capsys):
    from whonetd.run.cli import main

    frames = bus_frames(3.0)
    path = write_log(tmp_path / "bus.log", frames)
    assert main(["--replay", str(path), "--fast", "--model", "none"]) == 0
    err = capsys.readouterr().err
    assert f"{len(frames)} frames (0 damaged, 0 undecodable)" in err
    assert T0 > 0
