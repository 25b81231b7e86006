"""Atomic persistence of the daemon's state (calibration, last position) as one JSON file.

The file is replaced atomically (temp file in the same directory, fsync, rename, fsync
of the directory), so a power cut leaves either the old or the new state, never half.
A file that cannot be trusted is renamed aside to ``<name>.corrupt-<UTC>`` with one
warning, and the daemon starts as if there were no state.

On disk::

    {"class": "WHONETD_STATE", "format": 1, "saved_unix": 1797076800.0,
     "saved": "2026-12-12T10:00:00.000Z", "data": {...the caller's dict...}}
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

from whonetd.core.fix import iso_time
from whonetd.errors import StateError

LOG = logging.getLogger(__name__)

STATE_CLASS: Final = "WHONETD_STATE"
STATE_FORMAT: Final = 1
STATE_FILE_NAME: Final = "state.json"


def default_state_path(
    config_value: str | os.PathLike[str] | None, env: Mapping[str, str] = os.environ
) -> Path | None:
    """Where the state lives: the config's ``[state].path``, else $STATE_DIRECTORY/state.json.

    $STATE_DIRECTORY is set by systemd's StateDirectory= (it may list several
    colon-separated directories; the first is used). None means state is disabled.
    """
    if config_value is not None and str(config_value) != "":
        return Path(config_value)
    state_dir = env.get("STATE_DIRECTORY", "").split(":")[0]
    if state_dir:
        return Path(state_dir) / STATE_FILE_NAME
    return None


def prepare_state_dir(path: str | os.PathLike[str]) -> Path:
    """Create the state file's directory (0750) if needed and check it is writable.

    Call at start so a bad location is a setup error (exit 2), not a runtime surprise.

    :raises StateError: naming the directory, when it cannot be created or written.
    """
    if Path(path).is_dir():
        raise StateError(f"state file {path}: is a directory; name the state file in it")
    directory = Path(path).parent
    try:
        directory.mkdir(mode=0o750, parents=True, exist_ok=True)
    except OSError as err:
        raise StateError(f"state directory {directory}: cannot create: {err.strerror}") from err
    if not directory.is_dir():
        raise StateError(f"state directory {directory}: not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise StateError(f"state directory {directory}: not writable by this user")
    return directory


def _fsync_dir(directory: Path) -> None:
    """fsync a directory so a rename inside it is durable."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_state(
    path: str | os.PathLike[str], data: Mapping[str, Any], *, now_unix: float | None = None
) -> None:
    """Atomically replace the state file with ``data`` (JSON-able, finite numbers only).

    ``now_unix`` (default: the wall clock) is stored so :func:`load_state` can tell how
    long the car was off.

    :raises StateError: naming the file, when data is not JSON-able or the write fails;
        the previous file is then left untouched.
    """
    target = Path(path)
    saved_unix = time.time() if now_unix is None else now_unix
    envelope = {
        "class": STATE_CLASS,
        "format": STATE_FORMAT,
        "saved_unix": saved_unix,
        "saved": iso_time(saved_unix),
        "data": dict(data),
    }
    try:
        text = json.dumps(envelope, allow_nan=False, separators=(",", ":")) + "\n"
    except (TypeError, ValueError) as err:
        raise StateError(f"state file {target}: cannot encode state: {err}") from err
    directory = target.parent
    tmp_name: str | None = None
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
        tmp_name = None
        _fsync_dir(directory)
    except OSError as err:
        raise StateError(f"state file {target}: cannot write: {err.strerror or err}") from err
    finally:
        if tmp_name is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp_name)


def _reject_constant(name: str) -> float:
    """json parse_constant hook: NaN and Infinity make a state file corrupt."""
    raise ValueError(f"non-finite number {name}")


def _check(envelope: object, required: Iterable[str]) -> str | None:
    """Why a parsed state file cannot be used, or None if it can."""
    if not isinstance(envelope, dict):
        return "not a JSON object"
    if envelope.get("class") != STATE_CLASS:
        return f"class is {envelope.get('class')!r}, expected {STATE_CLASS!r}"
    if envelope.get("format") != STATE_FORMAT:
        return f"format is {envelope.get('format')!r}, expected {STATE_FORMAT}"
    saved = envelope.get("saved_unix")
    if isinstance(saved, bool) or not isinstance(saved, int | float) or not math.isfinite(saved):
        return "saved_unix missing or not a number"
    data = envelope.get("data")
    if not isinstance(data, dict):
        return "data missing or not an object"
    missing = [key for key in required if key not in data]
    if missing:
        return "missing key(s) " + ", ".join(missing)
    return None


def set_aside(target: Path, reason: str, now_unix: float) -> None:
    """Rename a corrupt state file to ``<name>.corrupt-<UTC>`` and warn once (kept for a
    post-mortem; the next save starts afresh)."""
    stamp = datetime.fromtimestamp(now_unix, UTC).strftime("%Y%m%dT%H%M%SZ")
    aside = target.with_name(f"{target.name}.corrupt-{stamp}")
    try:
        os.replace(target, aside)
    except OSError as err:
        LOG.warning(
            "state file %s is corrupt (%s) and could not be set aside: %s; ignoring it",
            target,
            reason,
            err.strerror,
        )
        return
    LOG.warning(
        "state file %s is corrupt (%s): moved to %s; starting without state",
        target,
        reason,
        aside.name,
    )


def load_state(
    path: str | os.PathLike[str], now_unix: float, *, required: Iterable[str] = ()
) -> dict[str, Any] | None:
    """The saved ``data`` dict, with ``saved_unix`` and ``age_s`` (now_unix - saved, >= 0) added.

    Missing file: None. Corrupt file (not UTF-8 JSON, NaN/Infinity, wrong ``class`` or
    ``format``, ``data`` lacking one of ``required``): renamed aside with one warning,
    None. An unreadable file (permissions) is a warning and None, left in place.
    """
    target = Path(path)
    try:
        raw = target.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as err:
        LOG.warning(
            "state file %s cannot be read (%s); starting without state", target, err.strerror
        )
        return None
    try:
        envelope = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as err:
        set_aside(target, f"not JSON: {err}", now_unix)
        return None
    reason = _check(envelope, tuple(required))
    if reason is not None:
        set_aside(target, reason, now_unix)
        return None
    data: dict[str, Any] = dict(envelope["data"])
    data["saved_unix"] = float(envelope["saved_unix"])
    data["age_s"] = max(0.0, now_unix - float(envelope["saved_unix"]))
    return data
