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

import pytest

import grainfall
from tests.regression.test_kill_resume import resume_equals, start_pair, wait_mid_run


@pytest.mark.timeout(600)
def test_sigterm_checkpoints_and_resume_equals_uninterrupted(tmp_path: Path):
    ref, full, proc, run = start_pair(tmp_path, "term", stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        wait_mid_run(proc, run, 0.5)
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
    resume_equals(run, full)
