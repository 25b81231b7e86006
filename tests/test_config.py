"""Config validation: every fault is one line naming the file and the key (contract §1-2)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import PACKAGED_CONFIG, REFERENCE_CONFIG, REFERENCE_DBC, write_config

from whonetd.config import default_config_path, load_config
from whonetd.errors import ConfigError
from whonetd.run.cli import main
from whonetd.shell.loaders import load_decoder


def _error(tmp_path: Path, text: str) -> str:
    path = write_config(tmp_path / "bad.toml", text)
    with pytest.raises(ConfigError) as info:
        load_decoder(load_config(path))
    return str(info.value)


def test_packaged_default_config_loads_and_maps_every_role() -> None:
    config = load_config(PACKAGED_CONFIG)
    assert config.can.dbc == (REFERENCE_DBC.resolve(),)
    assert config.model is not None and config.model.name == "whonet.onnx"
    assert config.output.socket is None, "replay must need no privileges"
    decoder = load_decoder(config)
    assert decoder.frame_ids == [(0xB0, False), (0xB1, False), (0x3C0, False), (0x3C1, False)]


def test_default_config_path_is_the_packaged_one_without_etc() -> None:
    assert default_config_path() == PACKAGED_CONFIG or Path("/etc/whonetd/whonetd.toml").is_file()


def test_paths_are_relative_to_the_config_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "car.dbc").write_text(REFERENCE_DBC.read_text())
    path = write_config(
        tmp_path / "c.toml",
        REFERENCE_CONFIG.replace("@DBC@", "sub/car.dbc") + '\n[state]\npath = "st/state.json"\n',
    )
    config = load_config(path)
    assert config.can.dbc == ((tmp_path / "sub" / "car.dbc").resolve(),)
    assert config.state == (tmp_path / "st" / "state.json").resolve()


def test_unknown_role_names_file_and_key(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace('yaw_rate = "YAW_RATE.YAW_RATE"', 'yaw = "YAW_RATE.YAW_RATE"')
    message = _error(tmp_path, text)
    assert message.startswith(f"{tmp_path / 'bad.toml'}: [signals] yaw: unknown key")


def test_missing_required_wheel(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace('wheel_rr = "WHEEL_SPEEDS.WHEEL_SPEED_RR"\n', "")
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [signals] wheel_rr: missing: the four wheel speeds are required"
    )


def test_signal_that_no_dbc_has(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace("YAW_RATE.YAW_RATE", "YAW_RATE.YAW_SPEED")
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [signals] yaw_rate: message 'YAW_RATE' in {REFERENCE_DBC} "
        "has no signal 'YAW_SPEED'"
    )


def test_message_that_no_dbc_has(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace("YAW_RATE.YAW_RATE", "ESP.YAW_RATE")
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [signals] yaw_rate: no DBC has a message 'ESP' "
        f"(searched {REFERENCE_DBC})"
    )


def test_malformed_signal_reference(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace('"YAW_RATE.YAW_RATE"', '"YAW_RATE"')
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [signals] yaw_rate: expected \"MESSAGE.SIGNAL\", got 'YAW_RATE'"
    )


def test_unknown_unit(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG + '\n[units]\nwheel = "furlongs/fortnight"\n'
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [units] wheel: unknown unit 'furlongs/fortnight' "
        "(expected rad/s, rpm, km/h, m/s or mph)"
    )


def test_missing_dbc_file(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG.replace("@DBC@", "nowhere.dbc")
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [can] dbc: no such file: {tmp_path / 'nowhere.dbc'}"
    )


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no such config file"):
        load_config(tmp_path / "absent.toml")


def test_not_toml(tmp_path: Path) -> None:
    assert _error(tmp_path, "[can\n").startswith(f"{tmp_path / 'bad.toml'}: not valid TOML:")


def test_wrong_type(tmp_path: Path) -> None:
    text = REFERENCE_CONFIG + '\n[vehicle]\nwheel_radius_m = "big"\n'
    assert _error(tmp_path, text) == (
        f"{tmp_path / 'bad.toml'}: [vehicle] wheel_radius_m: expected a number, got 'big'"
    )


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ('yaw_rate = "YAW_RATE"', "[signals] yaw_rate: expected"),
        ("[units]\nwheel = 'parsecs'", "[units] wheel: unknown unit"),
        ("[can]\ndbc = ['missing.dbc']", "[can] dbc: no such file"),
    ],
)
def test_cli_reports_config_errors_in_one_line_with_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, fragment: str
) -> None:
    base = REFERENCE_CONFIG
    if text.startswith("[can]"):
        base = base.replace('[can]\ndbc = ["@DBC@"]', text)
    elif text.startswith("[units]"):
        base = base + "\n" + text + "\n"
    else:
        base = base.replace('yaw_rate = "YAW_RATE.YAW_RATE"', text)
    path = write_config(tmp_path / "c.toml", base)
    log = tmp_path / "x.asc"
    log.write_text("date Fri Dec 12 10:00:00.000 am 2025\n")
    assert main(["--config", str(path), "--replay", str(log), "--fast"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err and str(path) in err
    assert "Traceback" not in err


def test_unknown_table(tmp_path: Path) -> None:
    assert _error(tmp_path, REFERENCE_CONFIG + "\n[fusoin]\ncalibrate = false\n") == (
        f"{tmp_path / 'bad.toml'}: [fusoin]: unknown table (expected one of: can, signals, units, "
        "vehicle, fusion, gnss, model, output, state, record)"
    )


def test_front_axle_odometry_needs_a_wheelbase(tmp_path: Path) -> None:
    base = REFERENCE_CONFIG + '\n[vehicle]\nodometry_axle = "front"\n'
    with pytest.raises(ConfigError, match=r"\[vehicle\] odometry_axle: .*needs wheelbase_m"):
        load_config(write_config(tmp_path / "a.toml", base))
    config = load_config(write_config(tmp_path / "b.toml", base + "wheelbase_m = 3.3\n"))
    assert (config.vehicle.odometry_axle, config.vehicle.wheelbase_m) == ("front", 3.3)
    with pytest.raises(ConfigError, match=r"\[vehicle\] odometry_axle: must be one of rear, front"):
        load_config(write_config(tmp_path / "c.toml", base.replace('"front"', '"middle"')))


@pytest.mark.parametrize(("name", "axle"), [("van", "front"), ("suv", "rear")])
def test_the_packaged_configs_of_the_simulators_cars_match_their_presets(name, axle) -> None:
    """``van.toml`` and ``suv.toml`` give the simulator's car its radius and track; the van's
    odometry is on its free-rolling front axle, the SUV (no free axle) keeps the rear."""
    from whonetd.config import packaged_config_path
    from whonetd.sim.vehicle import CARS

    config = load_config(packaged_config_path().with_name(f"{name}.toml"))
    car = CARS[name]
    assert config.vehicle.odometry_axle == axle
    assert config.vehicle.wheel_radius_m == car.nominal_radius_m
    assert config.vehicle.track_width_m == car.track_m
    assert config.model is None


@pytest.mark.parametrize(
    ("table", "text", "message"),
    [
        ("output", 'tcp = "0.0.0.0:2948"', "[output] tcp: '0.0.0.0:2948': only loopback addresses"),
        ("output", 'tcp = "127.0.0.1"', "[output] tcp: '127.0.0.1': expected HOST:PORT"),
        (
            "gnss",
            'gpsd = "127.0.0.1:99999"',
            "[gnss] gpsd: '127.0.0.1:99999': port must be 1..65535",
        ),
        ("gnss", 'gpsd = "[::1"', "[gnss] gpsd: '[::1': expected HOST:PORT or [IPV6]:PORT"),
        (
            "gnss",
            'device = "/dev/ttyACM0"',
            '[gnss] device: names one of gpsd\'s receivers: only with source = "gpsd"',
        ),
    ],
)
def test_addresses_are_checked_at_load_naming_the_file(
    tmp_path: Path, table: str, text: str, message: str
) -> None:
    error = _error(tmp_path, REFERENCE_CONFIG + f"\n[{table}]\n{text}\n")
    assert error.startswith(f"{tmp_path / 'bad.toml'}: {message}")
