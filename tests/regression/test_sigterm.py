"""A run sent SIGTERM (a batch scheduler's stop) stops at a step boundary: a checkpoint, meta.json
says ``"interrupted"`` with the signal, one line with the ``--resume`` command, exit 143; a second
SIGTERM during that checkpoint does not cut it short, and the resumed run ends bitwise equal to an
uninterrupted one (issue 24)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import grainfall
from tests.regression.test_kill_resume import ARGS, _cli


@pytest.mark.timeout(600)
def test_sigterm_checkpoints_and_resume_equals_uninterrupted(tmp_path: Path):
    full = tmp_path / "full"
    ref = subprocess.Popen(_cli("run", *ARGS, "--out", str(full)), stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE)  # fmt: skip
    run = tmp_path / "term"
    proc = subprocess.Popen(_cli("run", *ARGS, "--out", str(run)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        t0 = time.monotonic()
        while not (run / "checkpoint" / "state.npz").exists() and proc.poll() is None \
                and time.monotonic() - t0 < 300:  # fmt: skip
            time.sleep(0.05)
        time.sleep(0.5)  # somewhere in the middle of the run
        if proc.poll() is not None:
            pytest.skip("the run finished before the signal (machine too fast)")
        os.kill(proc.pid, signal.SIGTERM)
        time.sleep(0.01)
        os.kill(proc.pid, signal.SIGTERM)  # a second one, while it stops
        out, err = proc.communicate(timeout=300)
        _, ref_err = ref.communicate(timeout=300)
    finally:
        for p in (proc, ref):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert ref.returncode == 0, ref_err.decode()
    assert proc.returncode == 143, out + err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "stopped by SIGTERM" in lines[0], err
    assert f"grainfall run --resume {run}" in lines[0], err
    meta = grainfall.open_run(run).meta
    assert meta["status"] == "interrupted" and meta["interrupted_by"] == signal.SIGTERM
    t_stop = float(lines[0].split("t = ")[1].split(" s")[0])
    assert 0 < t_stop < 0.03
    res = subprocess.run(_cli("run", "--resume", str(run), "--quiet"), capture_output=True,
                         text=True)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    a = grainfall.open_run(full).particles
    b = grainfall.open_run(run).particles
    assert grainfall.open_run(run).meta["status"] == "finished"
    np.testing.assert_array_equal(a.time.values, b.time.values)
    np.testing.assert_array_equal(a.x.values, b.x.values)
    np.testing.assert_array_equal(a.vy.values, b.vy.values)
