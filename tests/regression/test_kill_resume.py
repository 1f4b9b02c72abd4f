"""A run killed with SIGKILL at an arbitrary moment keeps every complete snapshot, and
`grainfall run --resume` then finishes it bitwise equal to an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


@pytest.mark.timeout(600)
def test_sigkill_then_resume_equals_uninterrupted(tmp_path: Path):
    full = tmp_path / "full"
    # the uninterrupted run goes on beside the one killed (each on one thread; the results do not
    # depend on what else runs) and is waited for after the kill
    ref = subprocess.Popen(_cli("run", *ARGS, "--out", str(full)), stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE)  # fmt: skip
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_cli("run", *ARGS, "--out", str(killed)), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        ck = killed / "checkpoint" / "state.npz"
        t0 = time.monotonic()
        while not ck.exists() and proc.poll() is None and time.monotonic() - t0 < 300:
            time.sleep(0.05)
        time.sleep(0.7)  # somewhere in the middle of the run
        if proc.poll() is not None:
            pytest.skip("the run finished before it could be killed (machine too fast)")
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
    res = subprocess.run(_cli("run", "--resume", str(killed), "--quiet"), capture_output=True,
                         text=True)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    a = grainfall.open_run(full).particles
    b = grainfall.open_run(killed).particles
    assert grainfall.open_run(killed).meta["status"] == "finished"
    assert a.sizes == b.sizes
    np.testing.assert_array_equal(a.time.values, b.time.values)
    np.testing.assert_array_equal(a.x.values, b.x.values)
    np.testing.assert_array_equal(a.vy.values, b.vy.values)
