"""Neighbour lists against brute force; packing generation."""

from __future__ import annotations

import math

import numpy as np
import pytest

import grainfall
from grainfall.packing import grain_count, initial_state
from grainfall.physics.neighbours import NeighbourList


def test_neighbour_list_matches_brute_force():
    rng = np.random.default_rng(0)
    n, w, h = 800, 3e-3, 4e-3
    pos = np.column_stack([rng.uniform(0, w, n), rng.uniform(0, h, n)])
    radius = rng.uniform(60e-6, 80e-6, n)
    skin = 40e-6
    nl = NeighbourList(n, w, h, radius.max(), skin)
    nl.nbr = np.zeros((n, 2), np.int32)  # too narrow: must grow
    nl.build(pos, radius)
    d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
    cut = radius[:, None] + radius[None, :] + skin
    for i in range(n):
        expect = set(np.flatnonzero((d[i] < cut[i]) & (np.arange(n) != i)))
        assert set(nl.nbr[i, : nl.nnb[i]]) == expect


def test_initial_state_reproducible_and_polydisperse():
    cfg = grainfall.preset("air", **{"cell.scale": 0.05})
    a, b = initial_state(cfg), initial_state(cfg)
    assert np.array_equal(a.pos, b.pos)
    r = a.extra["final_radius"]
    # deposition.overfill extra grains, removed by the levelling
    assert a.n == math.ceil(grain_count(cfg) * (1 + cfg.deposition.overfill))
    dmin, dmax = cfg.grains.diameter_range()  # normal, sigma = 10 %, truncated at 2 sigma
    assert r.min() >= dmin / 2 - 1e-12 and r.max() <= dmax / 2 + 1e-12
    assert np.std(2 * r) / np.mean(2 * r) == pytest.approx(0.1 * 0.88, rel=0.15)
    assert abs(a.tracer.mean() - 0.1) < 0.01
    c = initial_state(cfg.with_overrides({"run.seed": 5}))
    assert not np.array_equal(a.pos, c.pos)
