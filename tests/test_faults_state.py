"""Fault corpus: state files that are valid JSON but cannot be trusted, and state
directories that fail while running. None may crash the daemon; each bad file is set aside.

The restore path is the daemon's own (:meth:`Daemon.restore_state`); one case runs the real
command line in a child process to show that a bad file ends in neither a traceback nor exit 1.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
from helpers import (
    PACKAGED_CONFIG,
    T0,
    reference_config,
    straight_drive,
)

from whonetd.config import load_config
from whonetd.errors import StateError
from whonetd.run.app import build_pipeline
from whonetd.run.daemon import STATE_KEY, Daemon, DaemonOptions
from whonetd.shell import state


def good_snapshot() -> dict[str, Any]:
    """A real snapshot: the reference pipeline after three seconds of a straight drive."""
    pipeline = build_pipeline(load_config(PACKAGED_CONFIG).with_changes(model=None))
    for msg in straight_drive(3.0):
        pipeline.feed(msg)
    snap = pipeline.snapshot()
    assert snap is not None
    return snap


GOOD_SNAPSHOT: dict[str, Any] = good_snapshot()


def config_file(directory: Path) -> Path:
    """Reference layout on a virtual bus, physics only, state in ``directory``."""
    return reference_config(
        directory / "whonetd.toml",
        can={"interface": "virtual", "channel": "faults-state"},
        state={"path": "state.json"},
    )


def daemon_for(directory: Path) -> Daemon:
    """A daemon (not started) whose state file is ``directory/state.json``."""
    config = load_config(config_file(directory))
    return Daemon(config, DaemonOptions(state_path=config.state), clock=lambda: T0, env={})


def with_change(path: tuple[str | int, ...], value: Any) -> dict[str, Any]:
    """The good snapshot with the field at ``path`` replaced (or removed when value is ...)."""
    snap = copy.deepcopy(GOOD_SNAPSHOT)
    node: Any = snap
    for key in path[:-1]:
        node = node[key]
    if value is Ellipsis:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return snap


def test_the_good_snapshot_restores(tmp_path: Path) -> None:
    daemon = daemon_for(tmp_path)
    state.save_state(tmp_path / "state.json", {STATE_KEY: GOOD_SNAPSHOT}, now_unix=T0 - 60)
    assert daemon.restore_state(tmp_path / "state.json") is True
    assert daemon.pipeline.frame is not None and daemon.pipeline.filter.initialised


BAD_SNAPSHOTS = {
    "origin out of range": with_change(("origin",), [200, 500]),
    "origin lat 91": with_change(("origin",), [91.0, 0.0]),
    "origin overflow 1e400": with_change(("origin", 0), 1e400),
    "origin strings": with_change(("origin",), ["52", "-1"]),
    "origin booleans": with_change(("origin",), [True, False]),
    "origin three numbers": with_change(("origin",), [52.0, -1.0, 3.0]),
    "origin null": with_change(("origin",), None),
    "origin missing": with_change(("origin",), ...),
    "filter missing": with_change(("filter",), ...),
    "filter a list": with_change(("filter",), [1, 2]),
    "filter x missing": with_change(("filter", "x"), ...),
    "filter x short": with_change(("filter", "x"), [0.0, 0.0]),
    "filter x strings": with_change(("filter", "x"), ["a"] * len(GOOD_SNAPSHOT["filter"]["x"])),
    "filter P ragged": with_change(("filter", "P"), [[1.0], [1.0, 2.0]]),
    "filter P overflow": with_change(("filter", "P", 0, 0), 1e400),
    "filter initialised a string": with_change(("filter", "initialised"), "yes"),
    "snapshot a list": [1, 2, 3],
    "snapshot null": None,
}


@pytest.mark.parametrize("snapshot", list(BAD_SNAPSHOTS.values()), ids=list(BAD_SNAPSHOTS))
def test_a_valid_json_state_that_cannot_be_trusted_is_set_aside(
    tmp_path: Path, snapshot: Any
) -> None:
    path = tmp_path / "state.json"
    text = json.dumps(
        {"class": "WHONETD_STATE", "format": 1, "saved_unix": T0, "data": {STATE_KEY: snapshot}}
    )
    path.write_text(text, encoding="utf-8")
    daemon = daemon_for(tmp_path)
    assert daemon.restore_state(path) is False
    assert not path.exists()
    assert [p.name.split("-")[0] for p in tmp_path.glob("state.json.corrupt-*")] == [
        "state.json.corrupt"
    ]
    assert daemon.pipeline.frame is None and not daemon.pipeline.filter.initialised


def test_an_overflowing_number_in_the_text_is_set_aside(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    good = json.dumps({STATE_KEY: with_change(("origin", 0), 123456.0)})
    path.write_text(
        '{"class":"WHONETD_STATE","format":1,"saved_unix":'
        + repr(T0)
        + ',"data":'
        + good.replace("123456.0", "1e400")
        + "}",
        encoding="utf-8",
    )
    daemon = daemon_for(tmp_path)
    assert daemon.restore_state(path) is False
    assert list(tmp_path.glob("state.json.corrupt-*"))


def test_a_negative_covariance_diagonal_is_set_aside(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    state.save_state(path, {STATE_KEY: with_change(("filter", "P", 0, 0), -4.0)}, now_unix=T0)
    assert daemon_for(tmp_path).restore_state(path) is False


CHILD = textwrap.dedent(
    """
    import sys
    from whonetd.run.cli import main
    sys.exit(main(sys.argv[1:]))
    """
)


def test_the_command_line_with_a_bad_state_file_does_not_exit_1(tmp_path: Path) -> None:
    """Finding 1: an origin of [200, 500] crashed every start with exit 1 (a crash loop)."""
    config = config_file(tmp_path)
    sock = tmp_path / "w.sock"
    if len(str(sock)) > 100:
        pytest.skip("temporary path too long for a Unix socket")
    path = tmp_path / "state.json"
    state.save_state(path, {STATE_KEY: with_change(("origin",), [200, 500])}, now_unix=T0)
    script = tmp_path / "child.py"
    script.write_text(CHILD, encoding="utf-8")
    proc = subprocess.Popen(
        [sys.executable, str(script), "--config", str(config), "--socket", str(sock)],
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        for _ in range(600):
            if sock.exists() or proc.poll() is not None:
                break
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(0.05)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert proc.stderr is not None
    err = proc.stderr.read()
    assert "Traceback" not in err and "is corrupt" in err
    assert list(tmp_path.glob("state.json.corrupt-*"))


def test_prepare_state_dir_refuses_a_directory(tmp_path: Path) -> None:
    with pytest.raises(StateError, match="is a directory"):
        state.prepare_state_dir(tmp_path)


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_a_full_or_read_only_state_directory_keeps_the_last_good_state(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, err: int
) -> None:
    """The disk is the edge here (this suite may run as root, which ignores modes)."""
    daemon = daemon_for(tmp_path)
    frames = straight_drive(4.0)
    for msg in frames[: len(frames) // 2]:
        daemon._on_frame(msg)
    path = tmp_path / "state.json"
    assert asyncio.run(daemon.save_state(path)) is True
    good = path.read_bytes()

    def refuse(*args: object, **kwargs: object) -> tuple[int, str]:
        raise OSError(err, os.strerror(err))

    monkeypatch.setattr(state.tempfile, "mkstemp", refuse)
    for msg in frames[len(frames) // 2 :]:
        daemon._on_frame(msg)
    assert asyncio.run(daemon.save_state(path)) is False
    assert path.read_bytes() == good
    status = daemon.status()
    assert status["state"]["save_errors"] == 1 and status["state"]["saves"] == 1
    assert daemon.pipeline.latest is not None  # still publishing
