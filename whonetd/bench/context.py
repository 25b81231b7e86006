"""What every phase of the bench shares: the config, the model, the log and its frames."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Final

import can

from whonetd.config import Config, load_config, packaged_config_path
from whonetd.errors import ConfigError, WhonetError
from whonetd.shell.replay import LogFrames

SIM_SCENARIO: Final = "mixed"
#: The whole bus of the simulated log (frames/s), the mapped frames among them.
BUS_FRAMES_PER_S: Final = 2000.0


class BenchError(WhonetError):
    """The benchmark cannot run (bad option, broken daemon side)."""


def resolve_config(config_path: Path | None, model: str | None) -> tuple[Config, dict[str, Any]]:
    """The config (packaged default unless given) with the model to use, and a note on it.

    Without ``--model`` the config's model is used when its file exists, else physics only.
    """
    config = load_config(config_path or packaged_config_path())
    if model == "none":
        return config.with_changes(model=None), {"corrector": "physics", "reason": "--model none"}
    path = Path(model).resolve() if model else config.model
    if path is None:
        return config, {"corrector": "physics", "reason": f"{config.label} names no model"}
    if not path.is_file():
        if model:
            raise ConfigError(f"command line: --model {model}: no such file")
        return config.with_changes(model=None), {
            "corrector": "physics",
            "reason": f"shipped model absent: no file {path}",
        }
    return config.with_changes(model=path), {"corrector": "whonet", "path": str(path)}


def simulate_log(
    directory: Path, duration_s: float, seed: int, bus_frames_per_s: float | None
) -> tuple[Path, str]:
    """Write one ``whonet-sim --scenario mixed`` drive (with other bus traffic unless
    ``bus_frames_per_s`` is None) into ``directory``; its path and the command that makes it."""
    from dataclasses import replace

    from whonetd.sim.drive import simulate, write_drive
    from whonetd.sim.traffic import with_bus_traffic

    path = directory / f"{SIM_SCENARIO}-{int(duration_s)}s-seed{seed}.asc"
    drive = simulate(SIM_SCENARIO, duration_s, seed)
    command = f"whonet-sim --scenario {SIM_SCENARIO} --duration {duration_s:g} --seed {seed}"
    if bus_frames_per_s:
        drive = replace(drive, frames=with_bus_traffic(drive.frames, bus_frames_per_s, seed))
        command += f" --bus-traffic {bus_frames_per_s:g}"
    write_drive(drive, path)
    return path, command + f" -o {path.name}"


def read_frames(path: Path, max_log_s: float = math.inf) -> list[can.Message]:
    """The log's frames of its first ``max_log_s`` seconds, in memory (a full parse: no
    frame dropped; a whole bus takes about 0.5 kB of memory a frame)."""
    frames: list[can.Message] = []
    for msg in LogFrames(path):
        if frames and float(msg.timestamp) - float(frames[0].timestamp) > max_log_s:
            break
        frames.append(msg)
    if not frames:
        raise BenchError(f"{path}: no readable frame in the log")
    return frames


def peer_database(config: Config) -> Any:
    """One cantools database holding every DBC of the config, as a naive consumer loads it."""
    import cantools

    database = cantools.database.Database()
    for path in config.can.dbc:
        database.add_dbc_file(str(path))
    return database
