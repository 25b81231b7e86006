"""Fault corpus: the run as a whole. Signals in replay, failing outputs (a closed pipe,
/dev/full), one STATUS shape in both modes, the default socket shared with whonetctl,
and logs without absolute timestamps. Child processes are the real command line."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import PACKAGED_CONFIG, T0, straight_drive, write_asc

from whonetd.config import load_config, parse_config
from whonetd.core.fix import Fix
from whonetd.run import cli, ctl
from whonetd.run.daemon import Daemon, DaemonOptions
from whonetd.shell.outputs import Publisher
from whonetd.shell.server import SYSTEM_SOCKET, default_socket_path

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "drive.asc"
TIMEOUT_S = 60.0
CHILD = "import sys\nfrom whonetd.run.cli import main\nsys.exit(main(sys.argv[1:]))\n"


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short temporary directory (Unix socket paths are limited to 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="wf-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def whonetd(directory: Path, *args: str, **popen: Any) -> subprocess.Popen[str]:
    """The real command line in a child process (physics only: quick to start)."""
    script = directory / "child.py"
    script.write_text(CHILD, encoding="utf-8")
    popen.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen(
        [sys.executable, str(script), "--model", "none", *args],
        text=True,
        env={**os.environ, **popen.pop("env", {})},
        **popen,
    )


def wait_for_path(path: Path, proc: subprocess.Popen[str]) -> None:
    """Until ``path`` exists (bounded), or fail if the child ended first."""
    for _ in range(int(TIMEOUT_S / 0.05)):
        if path.exists():
            return
        if proc.poll() is not None:
            pytest.fail(f"whonetd ended early: {proc.stderr.read() if proc.stderr else ''}")
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(0.05)
    pytest.fail(f"{path} never appeared")


# --- signals in replay (finding 9) ----------------------------------------------------


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_in_replay_flushes_prints_the_summary_and_removes_the_socket(
    short_dir: Path, signum: signal.Signals
) -> None:
    sock = short_dir / "r.sock"
    jsonl = short_dir / "fixes.jsonl"
    proc = whonetd(
        short_dir, "--replay", str(EXAMPLE), "--speed", "5", "--socket", str(sock),
        "--output-jsonl", str(jsonl),
    )  # fmt: skip
    try:
        wait_for_path(sock, proc)
        proc.send_signal(signum)
        assert proc.wait(TIMEOUT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(TIMEOUT_S)
    assert proc.stderr is not None
    err = proc.stderr.read()
    assert "Traceback" not in err
    assert err.startswith("whonetd: replayed drive.asc: "), err
    assert not sock.exists()
    fixes = [json.loads(line) for line in jsonl.read_text().splitlines()]
    assert all(fix["class"] == "TPV" for fix in fixes)  # whole lines only


# --- failing outputs (finding 5) ------------------------------------------------------


class Broken:
    """A sink whose reader went away."""

    label = "broken"

    def publish(self, tpv: dict[str, Any]) -> None:
        raise BrokenPipeError(32, "Broken pipe")


class Collect:
    """A sink that keeps every TPV."""

    def __init__(self) -> None:
        self.got: list[dict[str, Any]] = []

    def publish(self, tpv: dict[str, Any]) -> None:
        self.got.append(tpv)


def fix(i: int) -> Fix:
    return Fix(
        t=i / 10,
        time_unix=T0 + i / 10,
        mode=1,
        status=None,
        lat=None,
        lon=None,
        track_deg=None,
        speed_mps=0.0,
        eph_m=None,
        outage_s=0.0,
        corrector="physics",
    )


def test_a_failing_sink_is_closed_and_counted_and_the_others_get_every_fix() -> None:
    good = Collect()
    publisher = Publisher([Broken(), good])
    publisher.publish([fix(i) for i in range(5)])
    assert len(good.got) == 5
    assert publisher.failed == 1 and publisher.sinks == [good]
    assert publisher.status() == {"open": 1, "failed": 1, "failures": ["broken: Broken pipe"]}


def test_replay_into_a_closed_pipe_ends_cleanly(short_dir: Path) -> None:
    proc = whonetd(
        short_dir, "--replay", str(EXAMPLE), "--fast", "--output-jsonl", "-",
        stdout=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    assert json.loads(first)["class"] == "TPV"
    proc.stdout.close()  # as `| head -1` does
    assert proc.wait(TIMEOUT_S) == 0
    err = proc.stderr.read()
    assert "Traceback" not in err and "BrokenPipe" not in err
    assert err.startswith("whonetd: replayed drive.asc:"), err


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full")
def test_replay_to_dev_full_is_one_warning_not_a_traceback(short_dir: Path) -> None:
    proc = whonetd(short_dir, "--replay", str(EXAMPLE), "--fast", "--output-jsonl", "/dev/full")
    assert proc.wait(TIMEOUT_S) == 0
    assert proc.stderr is not None
    lines = proc.stderr.read().splitlines()
    assert not any("Traceback" in line for line in lines)
    assert [line for line in lines if "/dev/full failed" in line] == [
        "whonetd: WARNING: whonetd.shell.outputs: output /dev/full failed (No space left on "
        "device): closed; the other outputs go on"
    ]
    assert lines[-1].startswith("whonetd: replayed drive.asc:")


# --- the default socket, shared with whonetctl (new user) -------------------------------


def test_default_socket_path_follows_the_contract(tmp_path: Path) -> None:
    user = {"XDG_RUNTIME_DIR": str(tmp_path)}
    assert default_socket_path(None, user, euid=1000) == tmp_path / "whonetd.sock"
    assert default_socket_path(None, user, euid=0) == SYSTEM_SOCKET
    assert default_socket_path(None, {**user, "INVOCATION_ID": "x"}, euid=1000) == SYSTEM_SOCKET
    assert default_socket_path(tmp_path / "c.sock", user, euid=1000) == tmp_path / "c.sock"
    assert default_socket_path(None, {}, euid=1000) == SYSTEM_SOCKET


def test_the_installed_config_names_the_services_socket() -> None:
    """systemd/README.md's sed line turns the packaged config into the installed one."""
    text = PACKAGED_CONFIG.read_text(encoding="utf-8")
    installed = "\n".join(
        'socket = "/run/whonetd/whonetd.sock"'
        if line.startswith('# socket = "/run/whonetd/whonetd.sock"')
        else line
        for line in text.splitlines()
    )
    assert 'sed -i \'s|^# socket = "/run/whonetd/whonetd.sock"' in (
        REPO / "systemd" / "README.md"
    ).read_text(encoding="utf-8")
    assert parse_config(installed, PACKAGED_CONFIG).output.socket == SYSTEM_SOCKET


def test_socket_alone_in_replay_serves_the_default_that_whonetctl_asks(
    short_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A user's replay with ``--socket`` and a bare ``whonetctl status`` meet (new user);
    the reply has the live daemon's shape."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(short_dir))
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    monkeypatch.setattr(os, "geteuid", lambda: 1000)  # the edge: this test may run as root
    sock = short_dir / "whonetd.sock"
    log = write_asc(short_dir / "d.asc", straight_drive(60.0))
    codes: list[int] = []
    runner = threading.Thread(
        target=lambda: codes.append(
            cli.main(["--model", "none", "--replay", str(log), "--speed", "20", "--socket"])
        )
    )
    runner.start()
    try:
        for _ in range(int(TIMEOUT_S / 0.05)):
            if sock.exists():
                break
            runner.join(0.05)
        assert sock.exists()
        capsys.readouterr()
        # past the live daemon's 5 s of frames below, so both have the same checks begun
        for _ in range(int(TIMEOUT_S / 0.05)):
            assert ctl.main(["status"]) == 0
            replay_status = json.loads(capsys.readouterr().out)
            if replay_status["frames"] >= 1000:
                break
            runner.join(0.05)
    finally:
        runner.join(TIMEOUT_S * 2)
    assert codes == [0]
    live = live_status(short_dir)
    assert replay_status["mode"] == "replay" and live["mode"] == "live"
    assert key_shape(replay_status) == key_shape(live)


def live_status(directory: Path) -> dict[str, Any]:
    """A live daemon's STATUS as the server sends it, after some frames."""
    from whonetd.shell.server import FixServer, _clean

    config = load_config(PACKAGED_CONFIG).with_changes(model=None)
    daemon = Daemon(config, DaemonOptions(), clock=lambda: T0 + 10.0, env={})
    for msg in straight_drive(5.0):
        daemon._on_frame(msg)
    server = FixServer(unix_path=str(directory / "x.sock"), tcp=None, status=daemon.status,
                       release="t")  # fmt: skip
    return {"class": "STATUS", **_clean(daemon.status()), "clients": 0, "server": server.stats()}


def test_the_systemctl_status_line_says_how_sure_the_calibration_is() -> None:
    """``systemctl status`` shows each calibration with its 1-sigma: at the prior's before
    GNSS has taught anything, smaller once it has."""
    config = load_config(PACKAGED_CONFIG).with_changes(model=None)
    daemon = Daemon(config, DaemonOptions(), clock=lambda: T0 + 10.0, env={})
    assert daemon.status_line().endswith(
        "no fix yet, scale 1.0000 +- 0.0300, yaw bias 0.000 +- 1.000 deg/s"
    )
    for msg in straight_drive(60.0):
        daemon._on_frame(msg)
    cal = daemon.pipeline.filter.calibration()
    line = daemon.status_line()
    assert f"scale {cal['wheel_scale']:.4f} +- {cal['wheel_scale_sigma']:.4f}," in line
    assert cal["wheel_scale_sigma"] < 0.03 and "mode 2" in line


def key_shape(obj: Any, prefix: str = "") -> set[str]:
    """Every key path of a nested dict (lists of strings are leaves)."""
    if not isinstance(obj, dict):
        return set()
    keys = set()
    for key, value in obj.items():
        keys.add(prefix + key)
        keys |= key_shape(value, prefix + key + ".")
    return keys


# --- logs without absolute timestamps (new user) ----------------------------------------


def test_a_log_stamped_from_zero_warns_once_and_log_start_dates_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    log = tmp_path / "zero.log"
    lines = [
        f"({m.timestamp - T0:.6f}) can0 {m.arbitration_id:03X}#{m.data.hex().upper()}"
        for m in straight_drive(3.0)
    ]
    log.write_text("\n".join(lines) + "\n", encoding="ascii")
    out = tmp_path / "fixes.jsonl"
    base = ["--model", "none", "--replay", str(log), "--fast", "--output-jsonl", str(out)]
    assert cli.main(base) == 0
    warnings = [r.getMessage() for r in caplog.records if "not absolute" in r.getMessage()]
    assert len(warnings) == 1 and "--log-start" in warnings[0]
    caplog.clear()
    assert json.loads(out.read_text().splitlines()[0])["time"].startswith("1970-01-01")
    assert cli.main([*base, "--log-start", "2025-12-12T10:00:00Z"]) == 0
    assert not [r for r in caplog.records if "not absolute" in r.getMessage()]
    first = json.loads(out.read_text().splitlines()[0])
    assert first["time"] == "2025-12-12T10:00:00.000Z"


def test_a_bad_log_start_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--replay", str(EXAMPLE), "--log-start", "yesterday"]) == 2
    assert capsys.readouterr().err == (
        "whonetd: command line: --log-start 'yesterday': expected an ISO 8601 UTC time "
        "(2026-12-12T10:00:00Z) or UNIX seconds\n"
    )


# --- the evaluator's ground truth (new user) --------------------------------------------


def test_ground_truth_is_recognised_by_its_header_not_its_name(tmp_path: Path) -> None:
    """A python-can CSV log beside drive.blf was taken for the ground truth."""
    from whonetd.evaluation.evaluate import truth_path

    log = tmp_path / "drive.blf"
    log.write_bytes(b"")
    beside = tmp_path / "drive.csv"
    beside.write_text("timestamp,arbitration_id,extended,remote,error,dlc,data\n", "utf-8")
    assert truth_path(log) is None
    beside.write_text("t,lat,lon,track_deg,speed_mps,distance_m\n0,52,-1,0,0,0\n", "utf-8")
    assert truth_path(log) == beside
    assert truth_path(beside) is None  # a CSV log is never its own truth


def test_whonetctl_finds_the_socket_the_config_names(tmp_path: Path) -> None:
    config = tmp_path / "c.toml"
    text = PACKAGED_CONFIG.read_text(encoding="utf-8").replace(
        '# socket = "/run/whonetd/whonetd.sock"', 'socket = "here.sock"'
    )
    config.write_text(text.replace('"dbc/', f'"{PACKAGED_CONFIG.parent}/dbc/'), "utf-8")
    assert ctl.socket_path(None, str(config)) == str(tmp_path / "here.sock")
    assert ctl.socket_path("/x.sock", str(config)) == "/x.sock"
    with pytest.raises(ctl.CtlError) as info:
        ctl.socket_path(None, str(tmp_path / "missing.toml"))
    assert info.value.code == 2
