"""Where published fixes go: the JSONL sink and the fan-out to every sink.

A sink that fails (stdout's reader went away, a full disk) is closed and counted; the
others go on. Nothing here raises past :meth:`Publisher.publish`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

from whonetd.core.fix import Fix
from whonetd.errors import LogError

LOG = logging.getLogger(__name__)


class Sink(Protocol):
    """Anything fixes are published to (JSONL file, socket server)."""

    def publish(self, tpv: dict[str, Any]) -> None:
        """Take one TPV; may raise OSError/ValueError when the output is broken."""


class JsonlSink:
    """Every published fix as one JSON object a line, to a file or stdout (``-``)."""

    def __init__(self, target: str) -> None:
        """Open ``target`` for writing (``-`` is stdout).

        :raises LogError: naming the file when it cannot be opened.
        """
        self.label = "stdout" if target == "-" else target
        self._own = target != "-"
        self._closed = False
        try:
            self._file: IO[str] = (
                Path(target).open("w", encoding="utf-8")  # noqa: SIM115 - lives as long as the sink
                if self._own
                else sys.stdout
            )
        except OSError as err:
            raise LogError(f"{target}: cannot write fixes: {err.strerror or err}") from None

    def publish(self, tpv: dict[str, Any]) -> None:
        """Write one TPV line (buffered: a failure may show at a later line or at close)."""
        self._file.write(json.dumps(tpv, separators=(",", ":")) + "\n")

    def close(self) -> None:
        """Flush, and close the file if we opened it (idempotent).

        :raises OSError: when the last lines cannot be written (the file is closed anyway).
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._file.flush()
        except (OSError, ValueError):
            self._abandon()
            raise
        finally:
            if self._own:
                with contextlib.suppress(OSError, ValueError):
                    self._file.close()

    def _abandon(self) -> None:
        """After a failed write: drop what is buffered so closing cannot fail again.

        For stdout, point its descriptor at /dev/null, so the interpreter's own flush at
        exit does not print a BrokenPipeError of its own.
        """
        if self._own:
            return
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._file.fileno())
            os.close(devnull)

    def fail(self) -> None:
        """The sink broke while writing: close it without raising."""
        self._abandon()
        with contextlib.suppress(OSError, ValueError):
            self.close()


@dataclass
class Publisher:
    """Fans each fix out to the sinks (JSONL, socket server) as a TPV dict.

    A sink whose ``publish`` raises OSError or ValueError is closed and removed, counted in
    ``failed`` with one warning naming it (a closed pipe only at info level: the reader
    chose to stop); the other sinks get every fix.
    """

    sinks: list[Any] = field(default_factory=list)
    failed: int = 0
    failures: list[str] = field(default_factory=list)

    def publish(self, fixes: list[Fix]) -> None:
        """Send fixes to every sink, oldest first."""
        for fix in fixes:
            tpv = fix.tpv()
            for sink in tuple(self.sinks):
                try:
                    sink.publish(tpv)
                except (OSError, ValueError) as err:
                    self.drop(sink, err)

    def drop(self, sink: Any, err: BaseException) -> None:
        """Close and remove a failed sink, counting it."""
        if sink in self.sinks:
            self.sinks.remove(sink)
        self.failed += 1
        label = getattr(sink, "label", type(sink).__name__)
        why = getattr(err, "strerror", None) or str(err)
        self.failures.append(f"{label}: {why}")
        fail = getattr(sink, "fail", None)
        if fail is not None:
            fail()
        level = logging.INFO if getattr(err, "errno", None) == errno.EPIPE else logging.WARNING
        LOG.log(level, "output %s failed (%s): closed; the other outputs go on", label, why)

    def close(self, sink: JsonlSink) -> None:
        """Close a JSONL sink at the end of a run; a failure to flush is counted, not raised."""
        try:
            sink.close()
        except (OSError, ValueError) as err:
            self.drop(sink, err)
        else:
            if sink in self.sinks:
                self.sinks.remove(sink)

    def status(self) -> dict[str, Any]:
        """For ?STATUS: sinks still open and sinks that failed (with why)."""
        return {"open": len(self.sinks), "failed": self.failed, "failures": self.failures[-5:]}
