"""Setup errors: one small tree, each with a message a user can act on.

Only setup (arguments, config, DBC, model, log files, state) raises; bad data while
running is a counted result, never an exception. The command line catches
:class:`WhonetError` once and prints its message as one line, exit status 2.
"""

from __future__ import annotations


class WhonetError(Exception):
    """Base of every setup error; ``str(err)`` is the whole line shown to the user."""


class ConfigError(WhonetError):
    """The config file or a command-line option is wrong (missing key, bad value, unknown role)."""


class DbcError(WhonetError):
    """A DBC file is missing, unreadable or lacks a mapped message or signal."""


class ModelError(WhonetError):
    """A model file or its sidecar is missing, unreadable, or does not fit the pipeline."""


class LogError(WhonetError):
    """A CAN log cannot be opened, has an unsupported format, or holds no readable frame."""


class StateError(WhonetError):
    """The state file location cannot be used."""


class SnapshotError(StateError, ValueError):
    """A saved filter or pipeline snapshot cannot be restored (wrong version, a field
    missing, non-finite or out of range, a covariance not symmetric positive definite).

    A ValueError too, so the state file's owner sets the file aside like any other
    snapshot it cannot restore.
    """
