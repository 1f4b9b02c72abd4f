"""One writer at a time: a run directory is locked (fcntl.flock on RUN/.lock) while a process
writes it; a second writer is refused at once with the holder's pid and host, readers are not;
the lock goes when the run stops, when the writer is collected, or with a killed process."""

from __future__ import annotations

import gc
import json
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import grainfall
from grainfall.errors import RunDirectoryError, RunLockedError
from grainfall.io.rundir import TEST_HOOK_ENV, RunDirectoryWarning, lock_holder
from grainfall.simulation import Simulation

SCRIPT = (
    "import sys; from grainfall.config import load_config; "
    "from grainfall.simulation import Simulation; "
    "Simulation(load_config(sys.argv[1]), out=sys.argv[2], progress=False).run()"
)


def tiny(**over):
    base = {
        "cell.scale": 0.05,
        "fluid.model": "none",
        "output.progress": False,
        "output.snapshot_interval": 0.002,
        "output.pair_interval": None,
        "run.threads": 1,
        "time.until": 0.006,
    }
    base.update(over)
    return grainfall.preset("air", **base)


def holder() -> str:
    return f"pid {os.getpid()} on host {socket.gethostname()}"


def lock_free(path: Path) -> bool:
    return lock_holder(path) is None


def test_second_writer_is_refused_at_once(tmp_path):
    path = tmp_path / "r"
    sim = Simulation(tiny(), out=path)  # holds the lock from here on (the deposition)
    t0 = time.monotonic()
    with pytest.raises(RunLockedError, match=holder()):
        Simulation.resume(path)
    with pytest.raises(RunLockedError, match=holder()):
        Simulation(tiny(), out=path)
    assert time.monotonic() - t0 < 5.0
    assert json.loads((path / "meta.json").read_text())["status"] == "running"
    sim.run()
    # finished: the lock is free, the file says who held it and that it was released
    info = json.loads((path / ".lock").read_text())
    assert info["pid"] == os.getpid() and info["released"] is True
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no stale-lock warning
        more = Simulation.resume(path)
    more.run(until=0.008)
    assert grainfall.open_run(path).particles.sizes["time"] == 5
    # the first Simulation let the directory go and another writer continued it since
    with pytest.raises(RunDirectoryError, match="written by another process"):
        sim.run(until=0.01)


def test_lock_released_on_failure_interrupt_and_garbage_collection(tmp_path, monkeypatch):
    path = tmp_path / "r"
    sim = Simulation(tiny(), out=path)
    assert lock_holder(path)["pid"] == os.getpid()

    def boom(n=1):
        raise RuntimeError("boom")

    monkeypatch.setattr(sim, "step", boom)
    with pytest.raises(RuntimeError):
        sim.run()
    assert lock_free(path)
    assert json.loads((path / "meta.json").read_text())["status"] == "failed: boom"

    def interrupt(n=1):
        raise KeyboardInterrupt

    monkeypatch.setattr(sim, "step", interrupt)
    with pytest.raises(KeyboardInterrupt):
        sim.run()  # takes the lock again (nobody else wrote meanwhile)
    assert lock_free(path)
    assert json.loads((path / "meta.json").read_text())["status"] == "interrupted"
    monkeypatch.undo()
    resumed = Simulation.resume(path)
    assert not lock_free(path)
    del resumed
    gc.collect()
    assert lock_free(path)


def test_killed_writer_readers_and_stale_lock(tmp_path):
    """A real second process: refused while it runs (paused in an append by the test hook),
    readers see its complete snapshots, and its lock file is reported stale after SIGKILL."""
    path = tmp_path / "r"
    cfg_file = tmp_path / "config.toml"
    cfg_file.write_text(tiny().to_toml())
    env = {**os.environ, TEST_HOOK_ENV: "20:append-particles:2"}
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(cfg_file), str(path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        marker = path / ".test-pause"
        t0 = time.monotonic()
        while not marker.exists() and proc.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.02)
        assert marker.exists(), proc.stderr.read().decode() if proc.poll() is not None else ""
        who = f"pid {proc.pid} on host {socket.gethostname()}"
        with pytest.raises(RunLockedError, match=who):
            Simulation.resume(path)
        with pytest.raises(RunLockedError, match=who):
            Simulation(tiny(), out=path)
        run = grainfall.open_run(path)  # readers take no lock
        assert run.writer["pid"] == proc.pid
        assert run.meta["snapshots"] == 2  # t = 0, 0.002; the third is being appended
        assert run.particles.sizes["time"] == 2
        assert np.isfinite(run.particles.x.values).all()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with pytest.warns(RunDirectoryWarning, match=rf"stale lock left by pid {proc.pid}.*no longer"):
        sim = Simulation.resume(path)
    sim.run()
    run = grainfall.open_run(path)
    assert run.meta["status"] == "finished" and run.writer is None
