"""Frames and the .asc text: DBC-driven vectorised encoding and a deterministic ASC writer.

python-can's ASCWriter stamps the header with the wall-clock date, so a seed would not give
the same bytes; this writer produces the same layout (header, ``Begin Triggerblock``,
``Start of measurement``, one ``{t: 9.6f} 1  ID  Rx   d 8 XX ..`` line a frame) from a
given UTC start, which python-can's ASCReader reads back. Timestamps in the file are
seconds since the first frame ("timestamps absolute" in Vector's sense: not deltas); the
header and trigger-block dates carry the UTC wall time of that first frame, with English
month and day names whatever the locale.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Final

import cantools
import numpy as np

_DAYS: Final = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
_MONTHS: Final = (
    "Jan",
    "Feb",
    "Mar",
    "Apr",
    "May",
    "Jun",
    "Jul",
    "Aug",
    "Sep",
    "Oct",
    "Nov",
    "Dec",
)
_HEX: Final = np.frombuffer(b"0123456789ABCDEF", dtype=np.uint8)

DBC_PATH: Final = Path(__file__).resolve().parents[1] / "data" / "dbc" / "whonet.dbc"


@dataclass
class Frames:
    """CAN frames: times (s since the first frame), arbitration IDs, 8 data bytes each, and
    each frame's DLC (None: all 8; the first ``dlc`` bytes are the payload)."""

    t_s: np.ndarray
    ids: np.ndarray
    data: np.ndarray
    dlc: np.ndarray | None = None

    def __len__(self) -> int:
        """Number of frames."""
        return len(self.t_s)


def load_reference_dbc(path: Path = DBC_PATH) -> cantools.database.can.Database:
    """The shipped reference DBC, loaded with cantools."""
    db = cantools.database.load_file(str(path))
    if not isinstance(db, cantools.database.can.Database):  # a DBC always is one
        raise TypeError(f"{path}: not a CAN database")
    return db


def encode(
    db: cantools.database.can.Database, name: str, values: dict[str, np.ndarray]
) -> np.ndarray:
    """Encode many frames of message ``name`` at once: ``(n, 8)`` bytes.

    Uses each signal's start bit, length, scale, offset, sign and ``[min|max]`` from the
    DBC (little-endian signals only, as the reference layout has): a value is clipped to
    its DBC range, scaled, rounded to the nearest raw step and packed in two's complement;
    for one frame this is what ``db.encode_message`` gives (tested).
    """
    msg = db.get_message_by_name(name)
    n = len(next(iter(values.values())))
    word = np.zeros(n, dtype=np.uint64)
    for sig in msg.signals:
        if sig.byte_order != "little_endian":
            raise ValueError(f"signal {sig.name} of {name} is big-endian; only Intel supported")
        x = np.asarray(values[sig.name], dtype=float)
        if sig.minimum is not None and sig.maximum is not None:
            x = np.clip(x, sig.minimum, sig.maximum)
        raw = np.round((x - sig.offset) / sig.scale).astype(np.int64)
        lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        raw = np.clip(raw, lo, hi)
        mask = np.int64((1 << sig.length) - 1) if sig.length < 64 else np.int64(-1)
        word |= (raw & mask).astype(np.uint64) << np.uint64(sig.start)
    data = word.astype("<u8").view(np.uint8).reshape(n, 8)
    return data[:, : msg.length].copy() if msg.length < 8 else data


def merge(parts: list[tuple[np.ndarray, int, np.ndarray]]) -> Frames:
    """Merge (times, id, data) streams into one time-ordered frame list (stable on ties)."""
    t = np.concatenate([p[0] for p in parts])
    ids = np.concatenate([np.full(len(p[0]), p[1], dtype=np.int64) for p in parts])
    data = np.concatenate([p[2] for p in parts])
    order = np.argsort(t, kind="stable")
    return Frames(t[order], ids[order], data[order])


def _asc_date(start: datetime) -> str:
    """``Sat Dec 12 10:00:00.000 2026``: python-can's header date, locale-free."""
    ms = start.microsecond // 1000
    return (
        f"{_DAYS[start.weekday()]} {_MONTHS[start.month - 1]} {start.day:02d} "
        f"{start.hour:02d}:{start.minute:02d}:{start.second:02d}.{ms:03d} {start.year}"
    )


def asc_text(frames: Frames, start_utc: datetime, channel: int = 1) -> str:
    """The whole .asc file for ``frames`` whose first frame was sent at ``start_utc``."""
    start = start_utc.astimezone(UTC)
    date = _asc_date(start)
    n = len(frames)
    hexed = np.full((n, 23), ord(" "), dtype=np.uint8)
    hexed[:, 0::3] = _HEX[frames.data >> 4]
    hexed[:, 1::3] = _HEX[frames.data & 15]
    data_str = hexed.view("S23").ravel()
    t_round = np.round(frames.t_s, 6)
    if frames.dlc is None:
        prefix = {
            i: f"{channel}  {i:X}".ljust(3 + 15) + " Rx   d 8 " for i in np.unique(frames.ids)
        }
        lines = [
            f"{t: 9.6f} {prefix[i]}{d.decode()}\n"
            for t, i, d in zip(
                t_round.tolist(), frames.ids.tolist(), data_str.tolist(), strict=True
            )
        ]
    else:
        lines = [
            f"{t: 9.6f} {channel}  {f'{i:X}':<15} Rx   d {n} {d[: 3 * n - 1].decode()}\n"
            for t, i, n, d in zip(
                t_round.tolist(),
                frames.ids.tolist(),
                frames.dlc.tolist(),
                data_str.tolist(),
                strict=True,
            )
        ]
    head = (
        f"date {date}\nbase hex  timestamps absolute\ninternal events logged\n"
        f"Begin Triggerblock {date}\n{0.0: 9.6f} Start of measurement\n"
    )
    return head + "".join(lines) + "End TriggerBlock\n"


def start_datetime(epoch_s: float) -> datetime:
    """UTC datetime of a POSIX time (s)."""
    return datetime.fromtimestamp(epoch_s, tz=UTC)
