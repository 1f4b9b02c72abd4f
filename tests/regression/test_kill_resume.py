"""A run killed with SIGKILL at an arbitrary moment keeps every complete snapshot, and
`grainfall run --resume` then finishes it bitwise equal to an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import grainfall

ARGS = [
    "--preset", "air", "--scale", "0.05", "--until", "0.03", "--quiet",
    "--set", "output.snapshot_interval=0.002", "--set", "output.checkpoint_wall=0.2",
    "--set", "run.threads=1",
]  # fmt: skip


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from grainfall.cli import main; main()", *args]


def start_pair(tmp_path: Path, name: str, **popen: Any) -> tuple[Any, Path, Any, Path]:
    """The uninterrupted reference run (tmp_path/full) and the run to stop (tmp_path/name),
    started side by side (each on one thread; the results do not depend on what else runs):
    ``(ref, full, proc, path)``."""
    full = tmp_path / "full"
    ref = subprocess.Popen(_cli("run", *ARGS, "--out", str(full)), stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE)  # fmt: skip
    path = tmp_path / name
    proc = subprocess.Popen(_cli("run", *ARGS, "--out", str(path)), **popen)
    return ref, full, proc, path


def wait_mid_run(proc: Any, path: Path, after: float) -> None:
    """Wait for the run's first checkpoint, then ``after`` [s] more (somewhere in the middle of
    the run); skip the test if the run finished first (a machine too fast)."""
    t0 = time.monotonic()
    while not (path / "checkpoint" / "state.npz").exists() and proc.poll() is None \
            and time.monotonic() - t0 < 300:  # fmt: skip
        time.sleep(0.05)
    time.sleep(after)
    if proc.poll() is not None:
        pytest.skip("the run finished before it could be stopped (machine too fast)")


@pytest.mark.timeout(600)
def test_sigkill_then_resume_equals_uninterrupted(tmp_path: Path):
    # the reference is waited for after the kill
    ref, full, proc, killed = start_pair(tmp_path, "killed", stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        wait_mid_run(proc, killed, 0.7)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        _, err = ref.communicate(timeout=300)
    finally:
        if ref.poll() is None:
            ref.kill()
            ref.wait()
    assert ref.returncode == 0, err.decode()
    part = grainfall.open_run(killed)
    n_before = part.particles.sizes["time"]
    assert n_before >= 1 and np.isfinite(part.particles.x.values).all()
    assert part.meta["status"] == "running"  # it never got to say otherwise
    resume_equals(killed, full)


def resume_equals(path: Path, full: Path) -> None:
    """``grainfall run --resume path`` finishes it, its snapshots bitwise those of ``full``."""
    res = subprocess.run(_cli("run", "--resume", str(path), "--quiet"), capture_output=True,
                         text=True)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    a = grainfall.open_run(full).particles
    b = grainfall.open_run(path).particles
    assert grainfall.open_run(path).meta["status"] == "finished"
    assert a.sizes == b.sizes
    np.testing.assert_array_equal(a.time.values, b.time.values)
    np.testing.assert_array_equal(a.x.values, b.x.values)
    np.testing.assert_array_equal(a.vy.values, b.vy.values)
