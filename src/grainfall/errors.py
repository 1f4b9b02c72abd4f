"""Exceptions for expected failures: the CLI prints their message on one line and exits non-zero.

Everything a user can cause (a bad configuration, a directory that is not a run, a run locked by
another writer, a damaged checkpoint, an unreadable image) raises a subclass of
:class:`GrainfallError` with a message that names the path or key and says what to do.
"""

from __future__ import annotations

__all__ = [
    "GrainfallError",
    "ConfigError",
    "RunDirectoryError",
    "RunLockedError",
    "CheckpointError",
]


class GrainfallError(Exception):
    """An expected failure; the message names the path or key and what to do."""


class ConfigError(GrainfallError, ValueError):
    """A configuration that cannot be run; the message names the key and the allowed range.

    Defined here, the lowest layer, so that every layer (the fluid's parameter object included)
    raises it without importing :mod:`grainfall.config`, which re-exports it."""


class RunDirectoryError(GrainfallError):
    """A path that is not a (complete) run directory, or one that cannot be written."""


class RunLockedError(RunDirectoryError):
    """Another process is writing this run directory (the message names its pid and host)."""


class CheckpointError(RunDirectoryError):
    """No usable checkpoint: missing, truncated or failing its checksum."""
