"""The command lines' argparse: a bad argument is one line and exit status 2, like setup errors."""

from __future__ import annotations

import argparse

from whonetd.errors import ConfigError


class Parser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` (``command line: ...``) instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ConfigError(f"command line: {message}")
