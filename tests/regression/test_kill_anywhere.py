"""Kill anywhere: small coupled runs (gas: preset "air", liquid: preset "water") killed with
SIGKILL at seeded random moments (during the deposition, inside a snapshot append, inside a
checkpoint write, anywhere) each resume to a result bitwise equal to the uninterrupted run.

The writers are hit reliably through the test hook ``GRAINFALL_TEST_SLOW_WRITE``
(grainfall.io.rundir._test_pause): the child pauses at the chosen point and the test kills it at
a random moment of the pause. A run killed before its first checkpoint is refused by resume
("no checkpoint yet") and starts again in the same directory.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import grainfall
from grainfall.config import load_config
from grainfall.errors import CheckpointError
from grainfall.io.rundir import TEST_HOOK_ENV, RunDirectoryWarning, has_checkpoint
from grainfall.simulation import Simulation

SCRIPT = (
    "import sys; from grainfall.config import load_config; "
    "from grainfall.simulation import Simulation; "
    "Simulation(load_config(sys.argv[1]), out=sys.argv[2], progress=False).run()"
)
PAUSE = 0.6  # [s] the hook's pause at the chosen point


def config(preset: str):
    return grainfall.preset(
        preset,
        **{
            "cell.scale": 0.05,
            "output.progress": False,
            "output.snapshot_interval": 0.002,  # air: with pairs every 0.001 s
            "output.checkpoint_wall": 0.05,  # wall-clock checkpoints between snapshots too
            "run.threads": 1,
            "time.until": 0.012,
        },
    )


def final(sim):
    st = sim.state
    return st.permanent(st.pos), st.permanent(st.vel)


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """Per preset: config file, uninterrupted run directory, final state, and the wall time [s]
    of the run with its kernels compiled (the life of a killed child after its run directory
    appears: "anywhere" kills at a uniformly random moment of it). The first run compiles (on a
    cold Numba cache most of its time, which a child loading the cache does not spend); the
    second, timed, is the reference."""
    out = {}
    base = tmp_path_factory.mktemp("kill_anywhere")
    for preset in ("air", "water"):
        cfg_file = base / f"{preset}.toml"
        cfg_file.write_text(config(preset).to_toml())
        Simulation(load_config(cfg_file), out=base / f"{preset}-compile").run()
        path = base / f"{preset}-full"
        t0 = time.monotonic()
        sim = Simulation(load_config(cfg_file), out=path)
        sim.run()
        out[preset] = (cfg_file, path, final(sim), time.monotonic() - t0)
    return out


def _wait(proc, cond, what: str, limit: float = 120.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before {what}: {proc.stderr.read().decode()}")
        if time.monotonic() - t0 > limit:
            raise AssertionError(f"no {what} within {limit} s")
        time.sleep(0.005)


def _pause_at(path: Path, point: str, n: int):
    def cond() -> bool:
        try:
            m = json.loads((path / ".test-pause").read_text())
        except (OSError, ValueError):
            return False
        return m["point"] == point and m["n"] == n

    return cond


def kill_run(cfg_file: Path, path: Path, how: str, rng, ref_wall: float) -> str:
    """Start the run in a child, SIGKILL it at a random moment of ``how``; where it was."""
    env = dict(os.environ)
    if how == "deposition":
        cond, delay = (lambda: (path / "meta.json").exists()), rng.uniform(0.0, 0.05)
        what = "the run directory"
    elif how == "anywhere":  # every writer slowed down a bit, a uniformly random moment
        env[TEST_HOOK_ENV] = "0.03"
        cond, delay = (lambda: (path / "meta.json").exists()), rng.uniform(0.2, ref_wall)
        what = "the run directory"
    else:
        point, n = how.split("#")
        env[TEST_HOOK_ENV] = f"{PAUSE}:{point}:{n}"
        cond, delay = _pause_at(path, point, int(n)), rng.uniform(0.05, 0.95) * PAUSE
        what = f"pause {how}"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(cfg_file), str(path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        _wait(proc, cond, what)
        time.sleep(delay)
        try:
            where = (path / ".test-pause").read_text()
        except OSError:
            where = "outside the writers"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return where


SCENARIOS = [
    ("air", "deposition"),
    ("air", "append-particles#3"),
    ("air", "checkpoint-temp#4"),
    ("air", "checkpoint-sha#6"),
    ("air", "anywhere"),
    ("water", "deposition"),
    ("water", "append-particles#2"),
    ("water", "checkpoint-rotate#3"),
    ("water", "checkpoint-sha#2"),
    ("water", "anywhere"),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("preset", "how"), SCENARIOS)
def test_sigkill_then_resume_is_bitwise_equal(tmp_path, references, preset, how):
    cfg_file, ref_path, ref_final, ref_wall = references[preset]
    rng = np.random.default_rng(zlib.crc32(f"{preset}/{how}".encode()))
    path = tmp_path / "killed"
    where = kill_run(cfg_file, path, how, rng, ref_wall)
    status = json.loads((path / "meta.json").read_text())["status"]
    assert status == "running" or (how == "anywhere" and status == "finished"), status
    if how == "deposition":
        assert not (path / "particles.zarr").exists() and not has_checkpoint(path), where
    if not has_checkpoint(path):
        with pytest.raises(CheckpointError, match="no checkpoint yet.*start the run again"):
            Simulation.resume(path)
        with pytest.warns(RunDirectoryWarning, match="removing an unfinished run"):
            sim = Simulation(load_config(cfg_file), out=path)
    elif how.startswith("checkpoint-sha"):  # the newest has no valid checksum yet
        with pytest.warns(RunDirectoryWarning, match=r"state\.npz fails its checksum.*older"):
            sim = Simulation.resume(path)
    elif how == "anywhere":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RunDirectoryWarning)
            sim = Simulation.resume(path)
    else:
        # complete snapshots survive, as many as meta.json counts
        part = grainfall.open_run(path)
        assert part.particles.sizes["time"] == part.meta["snapshots"] >= 1
        assert np.isfinite(part.particles.x.values).all()
        with pytest.warns(RunDirectoryWarning, match="stale lock"):
            sim = Simulation.resume(path)
    sim.run()
    a, b = final(sim), ref_final
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), where
    ra, rb = grainfall.open_run(ref_path), grainfall.open_run(path)
    assert rb.meta["status"] == "finished"
    for name in ("particles", "fluid"):
        da, db = getattr(ra, name), getattr(rb, name)
        assert da.sizes == db.sizes, (name, where)
        for v in da.variables:
            np.testing.assert_array_equal(da[v].values, db[v].values, err_msg=f"{name}.{v} {where}")
        # and as xarray reads the store by itself: consolidated metadata, up to date
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            direct = xr.open_zarr(path / f"{name}.zarr", consolidated=True)
        assert direct.sizes == da.sizes
        np.testing.assert_array_equal(direct.time.values, da.time.values)
