"""Mixing indices of coloured layers."""

from __future__ import annotations

import numpy as np

from grainfall.analysis.mixing import cell_counts, default_cell, lacey_index, mixing_indices


def _layers(rng, n=20000, L=6, W=0.05, H=0.06):
    x = rng.uniform(0, W, n)
    y = rng.uniform(0, H, n)
    layer = np.minimum((y / H * L).astype(int), L - 1)
    return x, y, layer, W, H


def test_segregated_layers_give_zero():
    rng = np.random.default_rng(7)
    x, y, layer, W, H = _layers(rng)
    m = mixing_indices(x, y, layer, cell=H / 6 / 4, width=W, height=H)  # edges on the boundaries
    assert abs(m["lacey"]) < 1e-12
    assert abs(m["entropy"]) < 1e-12


def test_shuffled_layers_give_one():
    rng = np.random.default_rng(8)
    x, y, layer, W, H = _layers(rng)
    shuffled = rng.permutation(layer)
    m = mixing_indices(x, y, shuffled, cell=2.5e-3, width=W, height=H)
    assert abs(m["lacey"] - 1) < 0.1
    assert m["entropy"] > 0.9


def test_partial_mixing_in_between_and_default_cell():
    rng = np.random.default_rng(9)
    x, y, layer, W, H = _layers(rng)
    half = layer.copy()
    sel = rng.random(layer.size) < 0.5
    half[sel] = rng.permutation(layer[sel])
    c = default_cell(140e-6, y, layer)
    assert 2 * 140e-6 <= c <= 7 * 140e-6
    li = lacey_index(cell_counts(x, y, half, 2.5e-3, W, H))
    assert 0.3 < li < 0.9
