"""Atomic state persistence: round trip, replacement, corrupt files set aside, locations."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest

from whonetd.errors import StateError
from whonetd.shell.state import (
    STATE_CLASS,
    STATE_FORMAT,
    default_state_path,
    load_state,
    prepare_state_dir,
    save_state,
)

SAVED_UNIX = 1797069600.0  # 2026-12-12T10:00:00Z
DATA = {
    "lat": 52.4068,
    "lon": -1.5197,
    "track": 87.5,
    "wheel_scale": 1.0091,
    "yaw_bias_rad_s": -0.0069,
    "covariance": [[1.0, 0.0], [0.0, 1.0]],
}


def test_round_trip_adds_saved_time_and_age(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, DATA, now_unix=SAVED_UNIX)
    loaded = load_state(path, now_unix=SAVED_UNIX + 3600)
    assert loaded == {**DATA, "saved_unix": SAVED_UNIX, "age_s": 3600.0}
    on_disk = json.loads(path.read_text())
    assert on_disk["class"] == STATE_CLASS
    assert on_disk["format"] == STATE_FORMAT
    assert on_disk["saved"] == "2026-12-12T10:00:00.000Z"
    assert load_state(path, now_unix=SAVED_UNIX - 5)["age_s"] == 0.0  # type: ignore[index]


def test_save_replaces_atomically_and_leaves_no_temp_files(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, DATA, now_unix=SAVED_UNIX)
    inode = path.stat().st_ino
    save_state(path, {**DATA, "lat": 1.0}, now_unix=SAVED_UNIX + 5)
    assert path.stat().st_ino != inode  # a new file renamed over the old one
    assert os.listdir(tmp_path) == ["state.json"]
    assert load_state(path, now_unix=SAVED_UNIX + 5)["lat"] == 1.0  # type: ignore[index]


def test_unencodable_data_keeps_the_previous_file(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, DATA, now_unix=SAVED_UNIX)
    with pytest.raises(StateError) as err:
        save_state(path, {"lat": float("nan")}, now_unix=SAVED_UNIX + 1)
    assert str(err.value).startswith(f"state file {path}: cannot encode state: ")
    assert load_state(path, SAVED_UNIX + 1)["lat"] == DATA["lat"]  # type: ignore[index]
    assert os.listdir(tmp_path) == ["state.json"]


def test_write_failure_is_a_state_error(tmp_path: Path) -> None:
    with pytest.raises(StateError) as err:
        save_state(tmp_path / "missing" / "state.json", DATA)
    assert str(err.value).startswith(f"state file {tmp_path / 'missing' / 'state.json'}: ")


def test_missing_file_is_none(tmp_path: Path) -> None:
    assert load_state(tmp_path / "state.json", SAVED_UNIX) is None


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"{not json", "not JSON"),
        (b"\xff\xfe", "not JSON"),
        (b"[1, 2]", "not a JSON object"),
        (b'{"class": "TPV", "format": 1, "saved_unix": 1, "data": {}}', "class is 'TPV'"),
        (b'{"class": "WHONETD_STATE", "format": 99, "saved_unix": 1, "data": {}}', "format is 99"),
        (b'{"class": "WHONETD_STATE", "format": 1, "data": {}}', "saved_unix missing"),
        (b'{"class": "WHONETD_STATE", "format": 1, "saved_unix": 1, "data": []}', "data missing"),
        (b'{"class": "WHONETD_STATE", "format": 1, "saved_unix": NaN, "data": {}}', "not JSON"),
        (
            b'{"class": "WHONETD_STATE", "format": 1, "saved_unix": 1, "data": {"lat": 1}}',
            "missing key(s) lon",
        ),
        (b"", "not JSON"),
    ],
)
def test_corrupt_file_is_set_aside_with_one_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, content: bytes, reason: str
) -> None:
    path = tmp_path / "state.json"
    path.write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="whonetd.shell.state"):
        assert load_state(path, SAVED_UNIX + 0.5, required=("lat", "lon")) is None
    aside = tmp_path / "state.json.corrupt-20261212T100000Z"
    assert not path.exists()
    assert aside.read_bytes() == content
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert message.startswith(f"state file {path} is corrupt (")
    assert reason in message
    assert message.endswith("moved to state.json.corrupt-20261212T100000Z; starting without state")


def test_required_keys_present_loads(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    save_state(path, DATA, now_unix=SAVED_UNIX)
    assert load_state(path, SAVED_UNIX, required=("lat", "lon")) is not None


def test_default_state_path() -> None:
    assert default_state_path("/etc/x/state.json", {"STATE_DIRECTORY": "/var/lib/w"}) == Path(
        "/etc/x/state.json"
    )
    assert default_state_path(None, {"STATE_DIRECTORY": "/var/lib/whonetd"}) == Path(
        "/var/lib/whonetd/state.json"
    )
    assert default_state_path(None, {"STATE_DIRECTORY": "/var/lib/a:/var/lib/b"}) == Path(
        "/var/lib/a/state.json"
    )
    assert default_state_path(None, {}) is None
    assert default_state_path("", {}) is None


def test_prepare_state_dir(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "state.json"
    assert prepare_state_dir(target) == target.parent
    assert target.parent.is_dir()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StateError) as err:
        prepare_state_dir(blocker / "state.json")
    assert str(err.value).startswith(f"state directory {blocker}: cannot create: ")
