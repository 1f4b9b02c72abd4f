"""Reproducibility: same seed same result, independent of threads; resume equals uninterrupted."""

from __future__ import annotations

import numba
import numpy as np
import pytest

import grainfall
from grainfall.simulation import Simulation


def tiny(**over):
    base = {
        "cell.scale": 0.05,
        "fluid.model": "none",
        "output.progress": False,
        "output.snapshot_interval": 0.002,
        "output.pair_interval": 0.0005,
    }
    base.update(over)
    return grainfall.preset("air", **base)


def final(sim):
    st = sim.state
    return st.permanent(st.pos), st.permanent(st.vel)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_same_seed_same_result_on_1_and_2_threads():
    cfg = tiny()
    results = []
    for threads in (1, 2):
        sim = Simulation(cfg.with_overrides({"run.threads": threads}))
        assert sim.threads == threads
        sim.run(until=0.006)
        results.append(final(sim))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    assert np.array_equal(results[0][0], results[1][0])
    assert np.array_equal(results[0][1], results[1][1])
    other = Simulation(cfg.with_overrides({"run.seed": 2}))
    assert not np.array_equal(other.state.permanent(other.state.pos)[:10], results[0][0][:10])


def test_resume_equals_uninterrupted(tmp_path):
    cfg = tiny(**{"run.reorder_interval": 3})
    full = Simulation(cfg, out=tmp_path / "full")
    full.run(until=0.008)
    part = Simulation(cfg, out=tmp_path / "part")
    part.run(until=0.0035)  # stops between snapshots: checkpoint at the end
    del part
    resumed = Simulation.resume(tmp_path / "part")
    resumed.run(until=0.008)
    a, b = final(full), final(resumed)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    ra = grainfall.open_run(tmp_path / "full").particles
    rb = grainfall.open_run(tmp_path / "part").particles
    assert ra.sizes == rb.sizes
    np.testing.assert_array_equal(ra.time.values, rb.time.values)
    np.testing.assert_array_equal(ra.x.values, rb.x.values)


def test_killed_run_keeps_complete_snapshots(tmp_path):
    """Snapshots beyond meta.json's count (a write interrupted by a kill) are ignored and
    rewritten on resume."""
    import json

    cfg = tiny()
    sim = Simulation(cfg, out=tmp_path / "r")
    sim.run(until=0.004)
    meta_f = tmp_path / "r" / "meta.json"
    meta = json.loads(meta_f.read_text())
    n = meta["snapshots"]
    # simulate a kill in the middle of writing the last snapshot: the count lags the store
    meta["snapshots"] = n - 1
    meta["status"] = "running"
    meta_f.write_text(json.dumps(meta))
    run = grainfall.open_run(tmp_path / "r")
    assert run.particles.sizes["time"] == n - 1
    assert np.isfinite(run.particles.x.values).all()
