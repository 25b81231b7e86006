"""The loops a user writes by hand with python-can and cantools: the bench's baselines.

``python -m whonetd.bench.bare replay LOG DBC...``: python-can's ``LogReader`` over the
log, cantools ``decode_message`` of every frame the DBCs know; prints the frame count.

``python -m whonetd.bench.bare receive SPEC``: python-can's ``slcan`` bus on a pseudo-
terminal with the same ``can_filters`` as whonetd (software filtering), a bare ``recv()``
loop stamping each frame; writes the stamps and its CPU time to the spec's ``out``.

Nothing of whonetd runs in either loop: they import only python-can, cantools and numpy.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np


def replay(log: str, dbcs: list[str]) -> int:
    """Read and decode every known frame of ``log``; the number of frames."""
    database = cantools.database.Database()
    for path in dbcs:
        database.add_dbc_file(path)
    decode = database.decode_message
    frames = 0
    for msg in can.LogReader(log):
        frames += 1
        try:  # noqa: SIM105 - the loop as a user writes it, and cheaper than suppress()
            decode(msg.arbitration_id, msg.data)  # type: ignore[arg-type]  # bytearray works
        except KeyError:
            pass
    return frames


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def receive(spec: dict[str, Any]) -> dict[str, Any]:
    """Receive the mapped frames until ``spec["frames"]`` came or the line stays quiet."""
    bus = can.Bus(
        interface="slcan",
        channel=spec["channel"],
        can_filters=spec["can_filters"],
        sleep_after_open=0.0,
    )
    expected = int(spec["frames"])
    received = np.zeros(max(1, expected))
    count = 0
    print("READY", flush=True)
    cpu: list[tuple[float, float]] = []
    quiet_s = float(spec.get("quiet_s", 2.0))
    warm = int(spec["warm_frames"])
    last = time.time()
    last_cpu = _cpu_s()
    try:
        while count < expected:
            msg = bus.recv(timeout=0.2)
            now = time.time()
            if msg is None:
                if count and now - last > quiet_s:
                    break
                continue
            received[count] = now
            count += 1
            last = now
            last_cpu = _cpu_s()  # a getrusage per mapped frame: next to nothing
            if count == warm:
                cpu.append((now, last_cpu))
    finally:
        bus.shutdown()
    if count:
        cpu.append((last, last_cpu))
    return {"received": received[:count].tolist(), "frames": count, "cpu": cpu}


def main(argv: list[str]) -> int:
    """Entry point: ``replay LOG DBC...`` or ``receive SPEC``."""
    if argv[:1] == ["replay"] and len(argv) >= 3:
        print(replay(argv[1], argv[2:]))
        return 0
    if argv[:1] == ["receive"] and len(argv) == 2:
        spec = json.loads(Path(argv[1]).read_text(encoding="utf-8"))
        result = receive(spec)
        Path(spec["out"]).write_text(json.dumps(result), encoding="utf-8")
        return 0
    print("usage: python -m whonetd.bench.bare replay LOG DBC... | receive SPEC", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
