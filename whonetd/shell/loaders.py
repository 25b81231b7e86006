"""The files the core needs, read here: DBCs and the model pair, path -> stream -> text/bytes.

The core only parses what these hand it (:func:`whonetd.core.signals.parse_dbc` takes the
DBC's text, :func:`whonetd.core.model.corrector_from_bytes` the model's bytes and the
sidecar's text), so it can be fed from anywhere and never opens a file itself. Each
failure raises the :mod:`whonetd.errors` class of its kind, naming the file and the fault.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

from whonetd.config import Config
from whonetd.core.model import OnnxCorrector, corrector_from_bytes, sidecar_path
from whonetd.core.signals import Decoder, decode_dbc, parse_dbc
from whonetd.errors import ConfigError, DbcError, ModelError


def load_dbc_file(path: Path) -> Any:
    """Parse one DBC file (a cantools database); DbcError naming the file if unreadable."""
    try:
        with path.open("rb") as stream:
            return load_dbc(stream, path)
    except OSError as err:
        raise DbcError(f"{path}: cannot read DBC: {err.strerror or err}") from None


def load_dbc(stream: IO[bytes], path: Path) -> Any:
    """Parse a DBC from an open binary stream (UTF-8, else cp1252); ``path`` names it."""
    return parse_dbc(decode_dbc(stream.read()), path)


def load_databases(paths: Iterable[Path]) -> list[tuple[Path, Any]]:
    """Each DBC file with its database, in the order given."""
    return [(path, load_dbc_file(path)) for path in paths]


def load_decoder(config: Config) -> Decoder:
    """The config's DBC files loaded and the signal mapping compiled against them."""
    if not config.can.dbc:
        raise ConfigError(f"{config.label}: [can] dbc: no DBC file given")
    return Decoder(config, load_databases(config.can.dbc))


def load_model(path: Path, *, wheel_radius_m: float) -> OnnxCorrector:
    """Load ``MODEL.onnx`` and its ``MODEL.json``; ModelError naming the file and the fault.

    Warns (logging) when the sidecar's ``radius_m`` is more than 5 % from ``wheel_radius_m``.
    """
    path = Path(path)
    side = sidecar_path(path)
    try:
        onnx_bytes = path.read_bytes()
    except FileNotFoundError as err:
        raise ModelError(f"{path}: model file not found") from err
    except OSError as err:
        raise ModelError(f"{path}: cannot read model: {err.strerror or err}") from err
    try:
        sidecar_text = side.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ModelError(
            f"{side}: model sidecar not found (every MODEL.onnx needs its MODEL.json)"
        ) from err
    except (OSError, UnicodeDecodeError) as err:
        raise ModelError(f"{side}: cannot read model sidecar: {err}") from err
    return corrector_from_bytes(
        onnx_bytes,
        sidecar_text,
        source=str(path),
        sidecar_source=str(side),
        wheel_radius_m=wheel_radius_m,
    )
