"""Checks of the paths a user gives to a command, so that failures are one-line errors.

The library raises ``FileNotFoundError``, ``KeyError`` (a zarr store without an array),
``json.JSONDecodeError`` and the like for a directory that is not a run or is damaged; the
commands check the directory first and convert what is left at this boundary, where the path is
known, into :class:`~grainfall.errors.RunDirectoryError` (``grainfall.cli`` prints it on one
line). Not a command module (the leading underscore keeps it out of the CLI's discovery).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from grainfall.errors import GrainfallError, RunDirectoryError

#: Per-grain variables every run's particles.zarr has (what analysis, render and export read).
PARTICLE_VARIABLES = ("x", "y", "vx", "vy", "radius")

_HINT_RUN = "give a directory written by `grainfall run`"

#: Environment variable that, set to 1 (or true/yes/on), shows tracebacks like ``--debug``.
DEBUG_ENV = "GRAINFALL_DEBUG"


_debug_flag: ContextVar[bool] = ContextVar("grainfall_debug", default=False)


def set_debug(flag: bool) -> None:
    """Record the ``--debug`` option of this invocation (called by the ``grainfall`` group)."""
    _debug_flag.set(bool(flag))


def debug_requested() -> bool:
    """True when ``--debug`` was given to ``grainfall`` or ``GRAINFALL_DEBUG`` is set (1, true,
    yes or on): show the traceback of an error instead of one line."""
    if os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes", "on"):
        return True
    return _debug_flag.get()


def positive(value: float | None) -> float | None:
    """Typer callback: a float option must be a finite number > 0 (None: not given)."""
    import math

    import typer

    if value is not None and not (math.isfinite(value) and value > 0):
        raise typer.BadParameter(f"{value!r}: must be a finite number > 0")
    return value


def non_negative(value: float | None) -> float | None:
    """Typer callback: a float option must be a finite number >= 0 (None: not given)."""
    import math

    import typer

    if value is not None and not (math.isfinite(value) and value >= 0):
        raise typer.BadParameter(f"{value!r}: must be a finite number >= 0")
    return value


def brief(err: BaseException) -> str:
    """``"Type: message"`` of an exception, on one line."""
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def check_run_dir(path: Path) -> Path:
    """``path`` if it looks like a run directory (config.toml and meta.json), else raise.

    Raises
    ------
    RunDirectoryError
        Missing, not a directory, or without config.toml / meta.json; the message names the
        path and what to do.
    """
    path = Path(path)
    try:
        exists, is_dir = path.exists(), path.is_dir()
        missing = [n for n in ("config.toml", "meta.json") if is_dir and not (path / n).is_file()]
    except OSError as err:
        raise RunDirectoryError(f"{path}: cannot access it ({brief(err)})") from err
    if not exists:
        raise RunDirectoryError(f"{path}: no such directory; {_HINT_RUN}")
    if not is_dir:
        raise RunDirectoryError(f"{path}: is a file, not a run directory; {_HINT_RUN}")
    if missing:
        raise RunDirectoryError(
            f"{path}: not a grainfall run directory (no {' and no '.join(missing)}); {_HINT_RUN}"
        )
    return path


def open_run_checked(path: Path, min_snapshots: int = 1) -> Any:
    """:func:`grainfall.io.rundir.open_run` of a checked directory, with its particles opened.

    Checks that the run has ``min_snapshots`` complete snapshots and the per-grain variables of
    :data:`PARTICLE_VARIABLES`; every failure is a :class:`RunDirectoryError` naming the path.
    """
    from grainfall.config import ConfigError
    from grainfall.io.rundir import open_run

    path = check_run_dir(path)
    try:
        run = open_run(path)
    except ConfigError as err:
        msg = " ".join(str(err).split())
        raise RunDirectoryError(
            f"{path}: its config.toml is not a valid configuration ({msg}); the run directory is "
            "damaged or from another version"
        ) from err
    except GrainfallError:
        raise
    except Exception as err:  # noqa: BLE001 - reading two small files: every failure is the run's
        raise RunDirectoryError(
            f"{path}: cannot read the run ({brief(err)}); the run directory is damaged"
        ) from err
    store = path / "particles.zarr"
    if min_snapshots > 0:
        try:
            parts = run.particles
        except GrainfallError:
            raise
        except Exception as err:  # noqa: BLE001 - opening the store
            from grainfall.io.checkpoint import has_checkpoint

            status = run.meta.get("status", "?") if isinstance(run.meta, dict) else "?"
            todo = (
                f"continue it with `grainfall run --resume {path}` or run it again"
                if has_checkpoint(path)  # else stopped before its first snapshot and checkpoint
                else f"it has no checkpoint either: run it again (`grainfall run ... --out {path}`)"
            )
            raise RunDirectoryError(
                f"{store}: cannot be read ({brief(err)}; run status: {status}); the run has no "
                f"snapshot yet or the store is damaged: {todo}"
            ) from err
        lacking = [v for v in PARTICLE_VARIABLES if v not in parts.variables]
        if lacking:
            raise RunDirectoryError(
                f"{store}: lacks {', '.join(lacking)}; the store is damaged: run it again"
            )
        n = int(parts.sizes.get("time", 0))
        if n < min_snapshots:
            raise RunDirectoryError(
                f"{path}: {n} complete snapshot(s), this needs at least {min_snapshots}; continue "
                f"the run with `grainfall run --resume {path}` (or a longer --until)"
            )
    if (path / "fluid.zarr").exists():
        try:
            _ = run.fluid
        except GrainfallError:
            raise
        except Exception as err:  # noqa: BLE001 - opening the store
            raise RunDirectoryError(
                f"{path / 'fluid.zarr'}: cannot be read ({brief(err)}); the store is damaged"
            ) from err
    return run


def _is_store_error(err: BaseException) -> bool:
    mod = type(err).__module__ or ""
    return mod.startswith(("zarr", "numcodecs"))


@contextmanager
def run_data(path: Path, doing: str = "reading") -> Iterator[None]:
    """Convert data errors of a run (``OSError``, ``KeyError``, zarr errors) raised inside the
    block into a :class:`RunDirectoryError` naming ``path``; everything else passes through."""
    try:
        yield
    except GrainfallError:
        raise
    except (OSError, KeyError) as err:
        where = getattr(err, "filename", None) or path
        raise RunDirectoryError(
            f"{where}: failed {doing} the run in {path} ({brief(err)}); check that the directory "
            "is complete and writable (--debug shows the traceback)"
        ) from err
    except Exception as err:
        if not _is_store_error(err):
            raise
        raise RunDirectoryError(
            f"{path}: failed {doing} the run's data ({brief(err)}); the run directory is damaged"
        ) from err


def check_input_file(path: Path, what: str) -> Path:
    """``path`` if it is an existing, readable file; else a :class:`ConfigError` naming it.

    ``what`` says what the file is for the message (``"config file"``, ``"sweep file"``).
    """
    from grainfall.config import ConfigError

    path = Path(path)
    try:
        if path.is_file():
            with path.open("rb"):
                pass
            return path
        is_dir = path.is_dir()
    except OSError as err:
        raise ConfigError(f"{what} {path}: cannot be read ({brief(err)})") from err
    if is_dir:
        raise ConfigError(f"{what} {path}: is a directory; give a TOML file")
    raise ConfigError(f"{what} {path} does not exist")


def read_error(path: Path, what: str, err: BaseException) -> GrainfallError:
    """The :class:`ConfigError` for a file that exists but cannot be read or decoded."""
    from grainfall.config import ConfigError

    if isinstance(err, UnicodeDecodeError):
        return ConfigError(f"{what} {path}: is not UTF-8 text ({err.reason}); give a TOML file")
    return ConfigError(f"{what} {path}: cannot be read ({brief(err)})")
