"""SIGTERM as a request to stop a run at the next step boundary (batch schedulers).

Slurm, PBS and Kubernetes stop a job with SIGTERM and kill it a grace period later. While a run
steps (:meth:`grainfall.simulation.Simulation.run`, in the main thread), :class:`StopSignal`
turns SIGTERM into a flag; the driver checks it between chunks of steps and raises
:class:`RunTerminated`, after writing a checkpoint and recording ``"interrupted"`` in meta.json,
as it does for SIGINT. A second SIGTERM while that checkpoint is written only sets the flag
again, so the write is never cut short. The command line prints one line with the ``--resume``
command and exits 128 + 15 = 143.
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from grainfall.errors import GrainfallError

__all__ = ["StopSignal", "RunTerminated"]


class RunTerminated(GrainfallError):
    """The run was stopped by a signal at a step boundary, its checkpoint written."""

    def __init__(self, signum: int, path: Path | None, t: float) -> None:
        self.signum = int(signum)
        self.path = path
        self.t = float(t)
        name = signal.Signals(self.signum).name
        where = (f", checkpoint written; continue with: grainfall run --resume {path}"
                 if path is not None else " (no run directory: nothing written)")  # fmt: skip
        super().__init__(f"stopped by {name} at t = {self.t:.6g} s{where}")

    @property
    def exit_code(self) -> int:
        """128 + the signal number (143 for SIGTERM), the shell's convention."""
        return 128 + self.signum


class StopSignal:
    """While installed, SIGTERM sets :attr:`signum` instead of ending the process.

    Installed only from the main thread (Python delivers signals there; a run stepping in a
    worker thread keeps the process's handlers). :meth:`restore` puts the former handler back
    when no signal came.
    """

    def __init__(self, signals: tuple[int, ...] = (signal.SIGTERM,)) -> None:
        self.signum: int | None = None
        self._signals = signals
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:
            self.signum = signum

    def install(self) -> StopSignal:
        """Take over the signals (main thread only); returns self."""
        if threading.current_thread() is threading.main_thread():
            for s in self._signals:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        """Put the former handlers back, unless a signal came: then this handler stays, so that
        a second SIGTERM while the stopped run unwinds (its checkpoint and meta.json written,
        the process about to exit 143) is recorded, not fatal."""
        if self.signum is None:
            for s, h in self._previous.items():
                signal.signal(s, h)
        self._previous.clear()

    def check(self, path: Path | None, t: float) -> None:
        """Raise :class:`RunTerminated` if a signal came (``path``: the run directory, ``t``:
        the simulated time [s] the run stops at)."""
        if self.signum is not None:
            raise RunTerminated(self.signum, path, t)
