"""Callbacks on a schedule (grainfall.callbacks, Simulation.attach): when they fire, that they
never change a trajectory, and that bad schedules are refused with the field named."""

from __future__ import annotations

import numpy as np
import pytest

import grainfall
from grainfall.callbacks import Callback, Recorder, Trigger
from grainfall.simulation import Simulation


def tiny(**over):
    base = {"cell.scale": 0.04, "fluid.model": "none", "output.progress": False}
    base.update(over)
    return grainfall.preset("air", **base)


def test_step_and_time_triggers_fire_on_schedule():
    sim = Simulation(tiny())
    steps: list[int] = []
    sim.attach(lambda s: steps.append(s.state.step), steps=250)
    rec = sim.attach(Recorder(lambda s: float(np.abs(s.state.vel).max())), time=1e-3)
    at = sim.attach(Recorder(lambda s: s.state.step), times=[0.0015, 0.0042])
    sim.run(until=0.005)
    end = sim.state.step
    assert steps == list(range(0, end + 1, 250))
    t = np.array(rec.times)
    assert len(t) == 6  # 0, 1, ..., 5 ms
    np.testing.assert_allclose(t, np.arange(6) * 1e-3, atol=0.5 * sim.dt)
    assert rec.values[0] == 0.0 and rec.values[-1] > 0.0  # the packing starts at rest, falls
    np.testing.assert_allclose(at.times, [0.0015, 0.0042], atol=0.5 * sim.dt)


def test_callbacks_do_not_change_the_trajectory():
    plain = Simulation(tiny())
    plain.run(until=0.004)
    watched = Simulation(tiny())
    seen = []
    watched.attach(lambda s: seen.append(s.state.t), steps=7)
    watched.attach(lambda s: None, wall=0.0)
    watched.run(until=0.004)
    assert len(seen) > 10
    a, b = plain.state, watched.state
    assert np.array_equal(a.permanent(a.pos), b.permanent(b.pos))
    assert np.array_equal(a.permanent(a.vel), b.permanent(b.vel))


def test_hooks_and_detach():
    calls: list[str] = []

    class Hooks(Callback):
        def start(self, sim, until):
            super().start(sim, until)
            calls.append(f"start {until}")

        def __call__(self, sim):
            calls.append("fire")

        def finish(self, sim):
            calls.append("finish")

        def close(self, sim):
            calls.append("close")

    sim = Simulation(tiny())
    cb = sim.attach(Hooks(), steps=10_000_000)
    sim.run(until=0.001)
    assert calls == ["start 0.001", "fire", "finish", "close"]  # fires at step 0 only
    sim.detach(cb)
    sim.run(until=0.002)
    assert len(calls) == 4


def test_second_run_does_not_repeat_past_times():
    sim = Simulation(tiny())
    rec = sim.attach(Recorder(lambda s: s.state.step), time=1e-3)
    sim.run(until=0.002)
    sim.run(until=0.003)
    np.testing.assert_allclose(rec.times, [0.0, 1e-3, 2e-3, 3e-3], atol=0.5 * sim.dt)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({}, "exactly one"),
        ({"steps": 10, "time": 1.0}, "exactly one"),
        ({"steps": 0}, "steps = 0"),
        ({"time": -1.0}, "time = -1.0"),
        ({"wall": -2.0}, "wall = -2.0"),
    ],
)
def test_bad_triggers_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        Trigger(**kw)


def test_attach_needs_a_schedule():
    sim = Simulation(tiny())
    with pytest.raises(ValueError, match="steps, time, times or wall"):
        sim.attach(lambda s: None)
