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


def test_fused_steps_same_bits_as_separate(monkeypatch):
    """The compiled loop's fused step (the forces of one step with the drift of the next, into
    a second buffer; physics.stepper.forces_kick_drift) ends in the same bits as the two kernels
    in place, through re-sorts (every 3 builds) and a neighbour row that overflows (rows cut to
    2 slots before the run), whatever number of steps each call is asked for."""
    from grainfall.backends import cpu

    results = []
    for fused_from in (0, 10**9):  # every cell fused / none
        monkeypatch.setattr(cpu, "FUSED_MIN_GRAINS", fused_from)
        sim = Simulation(tiny(**{"run.reorder_interval": 3}))
        nl = sim.engine.nl
        nl.nbr = np.ascontiguousarray(nl.nbr[:, :2])
        np.minimum(nl.nnb, 2, out=nl.nnb)
        # grains thrown at up to 0.3 m/s (the same in both runs): rebuilds every few steps
        sim.state.vel[:] += np.random.default_rng(5).uniform(-0.3, 0.3, sim.state.vel.shape)
        builds0 = nl.builds
        for n in (1, 2, 7, 190):
            sim.engine.advance(n)
        assert nl.nbr.shape[1] > 2  # the overflow widened the rows
        assert nl.builds - builds0 >= 6  # and there were re-sorts (every 3 builds)
        results.append((final(sim), sim.state.vel_pred.copy(), sim.state.force.copy()))
    (pos0, vel0), vp0, f0 = results[0]
    (pos1, vel1), vp1, f1 = results[1]
    assert np.array_equal(pos0, pos1) and np.array_equal(vel0, vel1)
    assert np.array_equal(vp0, vp1) and np.array_equal(f0, f1)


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
