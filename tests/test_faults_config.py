"""Fault corpus: broken configs, DBCs and models. Each is one line naming the file and the
fault, exit status 2, no traceback (contract section 1)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import REFERENCE_CONFIG, REFERENCE_DBC, write_config

from whonetd.config import load_config
from whonetd.errors import ConfigError
from whonetd.run.cli import main
from whonetd.shell.loaders import load_decoder

EXAMPLE_LOG = Path(__file__).resolve().parents[1] / "examples" / "drive.asc"


def config_error(tmp_path: Path, extra: str) -> str:
    """The ConfigError message of the reference config with ``extra`` tables appended."""
    path = write_config(tmp_path / "bad.toml", REFERENCE_CONFIG + extra)
    with pytest.raises(ConfigError) as info:
        load_decoder(load_config(path))
    return str(info.value)


BAD_VALUES = {
    # finding 10: values the loader took
    "rate_hz below 1": ("[output]\nrate_hz = 0.05\n", "[output] rate_hz: must be from 1 to 50"),
    "rate_hz above 50": ("[output]\nrate_hz = 51\n", "[output] rate_hz: must be from 1 to 50"),
    "antenna nan": (
        "[vehicle]\nantenna_forward_m = nan\n",
        "[vehicle] antenna_forward_m: must be a finite number, got nan",
    ),
    "antenna -inf": (
        "[vehicle]\nantenna_forward_m = -inf\n",
        "[vehicle] antenna_forward_m: must be a finite number, got -inf",
    ),
    "radius inf": (
        "[vehicle]\nwheel_radius_m = inf\n",
        "[vehicle] wheel_radius_m: must be a finite number, got inf",
    ),
    "radius 30": (
        "[vehicle]\nwheel_radius_m = 30.0\n",
        "[vehicle] wheel_radius_m: must be from 0.05 to 2, got 30.0",
    ),
    "track zero": (
        "[vehicle]\ntrack_width_m = 0\n",
        "[vehicle] track_width_m: must be from 0.3 to 5, got 0.0",
    ),
    "antenna 1 km": (
        "[vehicle]\nantenna_forward_m = 1000\n",
        "[vehicle] antenna_forward_m: must be from -20 to 20, got 1000.0",
    ),
    "max_clients zero": (
        "[output]\nmax_clients = 0\n",
        "[output] max_clients: must be from 1 to 4096, got 0",
    ),
    "max_clients a string": (
        '[output]\nmax_clients = "many"\n',
        "[output] max_clients: expected an integer, got 'many'",
    ),
    "wheel_dir_backward nan": ("[units]\nwheel_dir_backward = nan\n", "must be a finite number"),
    "yaw_rate_quality_good a number": (
        "[units]\nyaw_rate_quality_good = 3\n",
        "[units] yaw_rate_quality_good: expected",
    ),
    "yaw_rate_quality_good empty": (
        "[units]\nyaw_rate_quality_good = []\n",
        "[units] yaw_rate_quality_good: expected a list of numbers, got []",
    ),
    "yaw_rate_quality_good booleans": (
        "[units]\nyaw_rate_quality_good = [true]\n",
        "[units] yaw_rate_quality_good: expected a list of numbers, got [True]",
    ),
    "not toml": ("[output\n", "not valid TOML"),
    "unknown table": ("[outptu]\nrate_hz = 1\n", "[outptu]: unknown table"),
}


@pytest.mark.parametrize("extra, expected", list(BAD_VALUES.values()), ids=list(BAD_VALUES))
def test_bad_value_is_one_config_error_naming_the_key(
    tmp_path: Path, extra: str, expected: str
) -> None:
    message = config_error(tmp_path, extra)
    assert message.startswith(str(tmp_path / "bad.toml"))
    assert expected in message


def test_a_negative_bitrate_is_refused(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace("[can]\n", "[can]\nbitrate = -5\n")
    path = write_config(tmp_path / "bad.toml", text)
    with pytest.raises(ConfigError, match=r"\[can\] bitrate: must be from 1 to 10000000, got -5"):
        load_config(path)


def test_can_fd_is_true_or_false(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace("[can]\n", '[can]\nfd = "auto"\n')
    path = write_config(tmp_path / "bad.toml", text)
    with pytest.raises(ConfigError, match=r"\[can\] fd: expected .*, got 'auto'"):
        load_config(path)


def test_a_state_path_that_is_a_directory_is_refused_at_start(tmp_path: Path) -> None:
    (tmp_path / "state").mkdir()
    message = config_error(tmp_path, '[state]\npath = "state"\n')
    assert message == (
        f"{tmp_path / 'bad.toml'}: [state] path: {tmp_path / 'state'} is a directory; "
        "name the state file in it"
    )


def test_the_command_line_shows_a_bad_config_as_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_config(tmp_path / "bad.toml", REFERENCE_CONFIG + "[output]\nrate_hz = 0.05\n")
    assert main(["--config", str(path), "--replay", str(EXAMPLE_LOG), "--fast"]) == 2
    err = capsys.readouterr().err
    assert err == f"whonetd: {path}: [output] rate_hz: must be from 1 to 50, got 0.05\n"


BAD_DBCS = {
    "empty": "",
    "binary": "\x00\xff\xfe garbage \x01",
    "truncated": REFERENCE_DBC.read_text(encoding="utf-8")[:900],
    "no wheel message": (
        'VERSION ""\n\nBO_ 100 OTHER: 8 Vector__XXX\n SG_ A : 0|8@1+ (1,0) [0|1] "" X\n'
    ),
}


@pytest.mark.parametrize("text", list(BAD_DBCS.values()), ids=list(BAD_DBCS))
def test_a_broken_dbc_is_one_line_exit_2(
    tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    dbc = tmp_path / "bad.dbc"
    dbc.write_text(text, encoding="latin-1")
    path = write_config(tmp_path / "c.toml", REFERENCE_CONFIG.replace("@DBC@", str(dbc)))
    assert main(["--config", str(path), "--replay", str(EXAMPLE_LOG), "--fast"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and str(dbc) in err


def test_a_dbc_with_a_utf8_comment_loads(tmp_path: Path) -> None:
    """Finding 7: a UTF-8 comment was read as cp1252 and ended in UnicodeDecodeError."""
    dbc = tmp_path / "utf8.dbc"
    dbc.write_text(
        REFERENCE_DBC.read_text(encoding="utf-8") + '\nCM_ SG_ 176 WHEEL_SPEED_FL "前左轮速";\n',
        encoding="utf-8",
    )
    path = write_config(tmp_path / "c.toml", REFERENCE_CONFIG.replace("@DBC@", str(dbc)))
    decoder = load_decoder(load_config(path))
    assert (0xB0, False) in decoder.frame_ids


def test_a_cp1252_dbc_still_loads(tmp_path: Path) -> None:
    dbc = tmp_path / "cp1252.dbc"
    dbc.write_bytes(
        REFERENCE_DBC.read_bytes()
        + '\nCM_ SG_ 176 WHEEL_SPEED_FL "Vorderrad °";\n'.encode("cp1252")
    )
    path = write_config(tmp_path / "c.toml", REFERENCE_CONFIG.replace("@DBC@", str(dbc)))
    assert (0xB0, False) in load_decoder(load_config(path)).frame_ids


BAD_MODELS = {
    "empty onnx": (b"", None),
    "garbage onnx": (b"\x08\x01garbage", '{"format": 1}'),
    "sidecar not json": (None, "{not json"),
    "sidecar missing": (None, ...),
}


@pytest.mark.parametrize("onnx, sidecar", list(BAD_MODELS.values()), ids=list(BAD_MODELS))
def test_a_broken_model_is_one_line_exit_2(
    tmp_path: Path, onnx: bytes | None, sidecar: object, capsys: pytest.CaptureFixture[str]
) -> None:
    shipped = Path(__file__).resolve().parents[1] / "whonetd" / "data" / "models"
    model = tmp_path / "m.onnx"
    model.write_bytes((shipped / "whonet.onnx").read_bytes() if onnx is None else onnx)
    side = tmp_path / "m.json"
    if sidecar is None:
        side.write_text((shipped / "whonet.json").read_text())
    elif isinstance(sidecar, str):
        side.write_text(sidecar)
    path = write_config(tmp_path / "c.toml", REFERENCE_CONFIG)
    code = main(
        ["--config", str(path), "--model", str(model), "--replay", str(EXAMPLE_LOG), "--fast"]
    )
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and "m." in err
