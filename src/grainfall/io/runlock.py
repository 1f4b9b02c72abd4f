"""The writer lock of a run directory: one writer at a time (``fcntl.flock`` on ``RUN/.lock``).

The OS releases an flock when the holding process dies, so a lock can never be left stale; the
lock file records the holder (pid, host, start time, command) so that a second writer's
:class:`~grainfall.errors.RunLockedError` names it. Readers never take the lock;
:func:`lock_holder` only looks. Used by :class:`grainfall.io.rundir.RunWriter`.
"""

from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import json
import os
import socket
import sys
import time
import uuid
import warnings
import weakref
from pathlib import Path
from typing import Any

from grainfall.errors import RunDirectoryError, RunLockedError

__all__ = ["RunLock", "lock_holder", "RunDirectoryWarning"]


class RunDirectoryWarning(UserWarning):
    """Something about a run directory was repaired or taken over (a stale lock, a damaged
    checkpoint that was skipped, an unfinished run without checkpoint that is started again)."""


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


# lock ----------------------------------------------------------------------------------------
def _read_lock_info(path: Path) -> dict[str, Any]:
    """The holder recorded in a lock file ({} if empty or unreadable)."""
    for _ in range(5):  # the holder writes it right after taking the lock
        try:
            text = path.read_text()
        except OSError:
            return {}
        if text.strip():
            try:
                return json.loads(text)
            except json.JSONDecodeError:
                pass
        time.sleep(0.01)
    return {}


def _describe_holder(info: dict[str, Any]) -> str:
    if not info:
        return "an unknown process (the lock file names none)"
    text = f"pid {info.get('pid', '?')} on host {info.get('host', '?')}"
    if info.get("started"):
        text += f", since {info['started']}"
    if info.get("command"):
        text += f", command {info['command']!r}"
    return text


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, but not ours
        return True
    return True


def _write_lock_info(fd: int, info: dict[str, Any]) -> None:
    data = json.dumps(info).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)


def _release_lock_fd(fd: int, info: dict[str, Any]) -> None:
    """Mark the lock file released and close it (closing releases the flock)."""
    try:
        _write_lock_info(fd, {**info, "released": True, "released_at": _now()})
    except OSError:
        pass
    finally:
        os.close(fd)


def _flock_exclusive(fd: int, tries: int = 8) -> None:
    """``flock(LOCK_EX | LOCK_NB)``, tried a few times over ~0.1 s: a reader's
    :func:`lock_holder` holds a shared lock for a moment."""
    for i in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN) or i == tries - 1:
                raise
            time.sleep(0.015)


class RunLock:
    """The writer lock of a run directory: ``fcntl.flock`` on ``RUN/.lock``.

    The OS releases the lock when the holding process dies, so a lock can never be left stale; the
    file itself stays and records the holder (pid, host, start time, command, and whether it was
    released), so that a second writer's error can name the holder and a lock file left by a
    process that died without releasing it is reported (:class:`RunDirectoryWarning`) as it is
    taken over. Not re-entrant across objects: a second ``RunLock`` on the same directory, even in
    the same process, is refused.
    """

    def __init__(self, run: str | Path) -> None:
        self.run = Path(run)
        self.path = self.run / ".lock"
        self.token: str | None = None
        self._fd: int | None = None
        self._finalizer: weakref.finalize | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock now."""
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock, or raise :class:`~grainfall.errors.RunLockedError` at once.

        A no-op if this object holds it already. Taking it again after :meth:`release` raises
        :class:`~grainfall.errors.RunDirectoryError` if another writer held it in between (the
        directory changed under this writer's feet).
        """
        if self._fd is not None:
            return
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise RunDirectoryError(
                f"{self.run}: cannot create its lock file {self.path} ({err.strerror or err}); "
                "check that the directory is writable"
            ) from err
        try:
            _flock_exclusive(fd)
        except OSError as err:
            if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                warnings.warn(
                    f"{self.path}: this filesystem does not support locks "
                    f"({err.strerror or err}); a second writer of {self.run} will not be "
                    "detected",
                    RunDirectoryWarning,
                    stacklevel=3,
                )
            else:
                os.close(fd)
                if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise RunDirectoryError(
                        f"{self.run}: cannot lock {self.path} ({err.strerror or err})"
                    ) from err
                self._refuse()
        try:
            prev = _read_fd_info(fd)
            if self.token is not None and prev.get("token") not in (None, self.token):
                raise RunDirectoryError(
                    f"{self.run} was written by another process ({_describe_holder(prev)}) "
                    "after this writer let it go; open it again (Simulation.resume / "
                    "`grainfall run --resume`) to continue from what is there now"
                )
            if prev and not prev.get("released", False) and prev.get("token") != self.token:
                msg = (
                    f"{self.path}: taking over a stale lock left by {_describe_holder(prev)}, "
                    "which stopped without releasing it"
                )
                if prev.get("host") == socket.gethostname() and isinstance(prev.get("pid"), int):
                    if not _pid_alive(prev["pid"]):
                        msg += " (that process no longer exists)"
                warnings.warn(msg, RunDirectoryWarning, stacklevel=3)
            self.token = self.token or uuid.uuid4().hex
            info = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "started": _now(),
                "command": " ".join(sys.argv)[:300],
                "token": self.token,
                "released": False,
            }
            _write_lock_info(fd, info)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._finalizer = weakref.finalize(self, _release_lock_fd, fd, info)

    def _refuse(self) -> None:
        holder = _describe_holder(_read_lock_info(self.path))
        raise RunLockedError(
            f"{self.run} is being written by another process ({holder}); wait until it stops, "
            "or stop it (its lock goes with it), before writing to this run directory; readers "
            "such as open_run and `grainfall analyze` may use it meanwhile"
        )

    def release(self) -> None:
        """Let the lock go (marks the lock file released). A no-op if not held."""
        if self._finalizer is not None:
            self._finalizer()
        self._finalizer = None
        self._fd = None


def lock_holder(run: str | Path) -> dict[str, Any] | None:
    """The writer holding the lock of the run directory ``run`` (its pid, host, start time and
    command), or None if no process is writing it. Only looks: takes nothing over, writes
    nothing."""
    path = Path(run) / ".lock"
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        return _read_lock_info(path) or {"pid": "?", "host": "?"}
    finally:
        os.close(fd)  # also lets a shared lock taken above go
    return None


def _read_fd_info(fd: int) -> dict[str, Any]:
    data = os.pread(fd, 1 << 16, 0)
    if not data.strip():
        return {}
    try:
        info = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {"pid": "?", "host": "?"}  # torn by a kill while it was written
    return info if isinstance(info, dict) else {}
