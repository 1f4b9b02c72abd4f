"""Grain fields on a grid (grainfall.analysis.fields) and surface detection."""

from __future__ import annotations

import numpy as np
import pytest

from grainfall.analysis.fields import (
    FieldOptions,
    deposit_cic,
    detect_surface,
    grain_fields,
    interpolate_bilinear,
    primary_times,
)


def _packing(rng, width, height, d, y_lo, y_hi):
    xs, ys = np.meshgrid(np.arange(d / 2, width, d), np.arange(y_lo + d / 2, y_hi, d))
    pos = np.c_[xs.ravel(), ys.ravel()] + rng.normal(0, 0.05 * d, (xs.size, 2))
    r = np.full(xs.size, 0.49 * d) * (1 + 0.1 * rng.uniform(-1, 1, xs.size))
    return pos, r


def test_rigid_translation_gives_exactly_that_velocity():
    rng = np.random.default_rng(0)
    W, H, d = 5e-3, 8e-3, 140e-6
    pos, r = _packing(rng, W, H, d, 2e-3, 8e-3)
    v = np.array([0.0123, -0.0456])
    f = grain_fields(pos[:, 0], pos[:, 1], np.full(len(r), v[0]), np.full(len(r), v[1]), r, W, H)
    m = f["mask"]
    assert m.sum() > 0.5 * m.size
    np.testing.assert_allclose(f["ux"][m], v[0], rtol=1e-12)
    np.testing.assert_allclose(f["uy"][m], v[1], rtol=1e-12)
    # no grains -> zero velocity, masked
    assert np.all(f["ux"][~m & (f["rho_d"] == 0)] == 0)


def test_density_is_solid_area_fraction():
    rng = np.random.default_rng(1)
    W, H, d = 4e-3, 4e-3, 140e-6
    pos, r = _packing(rng, W, H, d, 0.0, H)
    f = grain_fields(pos[:, 0], pos[:, 1], 0 * r, 0 * r, r, W, H, FieldOptions(100e-6, 3, 3))
    expected = np.sum(np.pi * r**2) / (W * H)
    # mean of the smoothed area fraction equals the true fraction (to the edge effects)
    assert abs(f["rho_d"].mean() - expected) < 0.05 * expected


def test_cic_conserves_and_interpolates_linearly():
    rng = np.random.default_rng(2)
    x, y = rng.uniform(0, 1e-3, 500), rng.uniform(0, 2e-3, 500)
    w = rng.uniform(0.5, 1.5, 500)
    g = deposit_cic(x, y, w, 10, 20, 1e-4)
    assert np.isclose(g.sum(), w.sum())
    xc, yc = (np.arange(10) + 0.5) * 1e-4, (np.arange(20) + 0.5) * 1e-4
    lin = 3.0 + 2e3 * xc[None, :] - 5e3 * yc[:, None]
    xp, yp = rng.uniform(xc[0], xc[-1], 50), rng.uniform(yc[0], yc[-1], 50)
    np.testing.assert_allclose(interpolate_bilinear(lin, xc, yc, xp, yp), 3 + 2e3 * xp - 5e3 * yp)


def test_surface_detection_on_synthetic_density():
    y = (np.arange(80) + 0.5) * 1e-4
    x = np.arange(50)
    rho = np.zeros((80, 50))
    rho[y > 5.0e-3] = 0.8  # compact top layer down to 5 mm
    rho[(y > 2.0e-3) & (y < 5.0e-3)] = 0.2 * (1 + np.sin(x / 3.0))[None, :] / 2  # falling zone
    rho[y < 1.0e-3] = 0.8  # sediment
    assert abs(detect_surface(rho, y) - 5.0e-3) <= 1e-4
    # the top layer has fallen: the surface is the top of the grains
    rho2 = rho.copy()
    rho2[y > 3.0e-3] = 0.0
    assert abs(detect_surface(rho2, y) - 3.0e-3) <= 1e-4
    assert np.isnan(detect_surface(np.zeros((80, 50)), y))
    # the packing came off the top wall: empty rows above it are skipped
    rho3 = rho.copy()
    rho3[y > 7.5e-3] = 0.0
    assert abs(detect_surface(rho3, y) - 5.0e-3) <= 1e-4
    # everything settled into one sediment reaching the bottom: the top of the grains
    rho4 = np.where(y[:, None] < 4.0e-3, 0.8, 0.0) * np.ones((1, 50))
    assert abs(detect_surface(rho4, y) - 4.0e-3) <= 1e-4
    # the packing slid down from the top wall: a loose, smeared top edge above the compact layer
    rho5 = rho3.copy()
    rho5[(y > 6.8e-3) & (y <= 7.5e-3)] = 0.4
    assert abs(detect_surface(rho5, y) - 5.0e-3) <= 1e-4
    # a loose cloud thicker than the edge above a sediment: the top of the grains
    rho6 = rho2.copy()
    rho6[(y > 1.0e-3) & (y < 3.0e-3)] = 0.3
    assert abs(detect_surface(rho6, y) - 3.0e-3) <= 1e-4


def test_primary_times_drop_pair_companions():
    t = np.array([0.0, 0.001, 0.01, 0.011, 0.02, 0.021])
    assert primary_times(t, 0.01).tolist() == [0, 2, 4]
    # a companion at exactly half the interval (snapshots every two camera frames), and
    # scheduled snapshots a time step early
    t = np.array([0.0, 0.001, 0.002 - 1e-7, 0.003, 0.004, 0.005 - 1e-7])
    assert primary_times(t, 0.002).tolist() == [0, 2, 4]


def _curved_block(drop: float, seed: int = 3):
    """A 5 cm wide density map (100 um pixels, the fields' two 7-pixel windows) of a top block
    that has fallen ``drop`` [m]: its lower edge curved by 4 mm, tilted by 2 mm and ragged (0.6
    mm rms), its upper edge curved by 3 mm, four fingers 1.6 mm wide hanging 5 mm below it, a
    falling zone of 6 mm structures and a sediment. Returns rho_d, y and the lower edge (nx,)."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    nx, ny, dx = 500, 300, 1e-4
    x = (np.arange(nx) + 0.5) * dx
    y = (np.arange(ny) + 0.5) * dx
    s = 2 * x / (nx * dx) - 1
    rag = ndimage.uniform_filter1d(rng.normal(0, 0.6e-3, nx), 9)
    low = 20e-3 - drop - 4e-3 * (1 - s**2) + 1e-3 * s + rag
    upper = 29e-3 - drop - 3e-3 * (1 - s**2)
    yy = y[:, None]
    rho = np.where((yy > low) & (yy < upper), 0.8, 0.0)
    for xc in (0.1, 0.35, 0.6, 0.85):
        finger = np.abs(x - xc * nx * dx) < 0.8e-3
        rho[(yy > low - 5e-3) & (yy <= low) & finger] = 0.8
    zone = (yy > 4e-3) & (yy < low - 6e-3)
    rho = np.where(zone, 0.25 * (1 + np.sin(2 * np.pi * x / 6e-3)) * np.ones((ny, 1)), rho)
    rho[y < 3e-3] = 0.8
    for _ in range(2):
        rho = ndimage.uniform_filter(rho, 7, mode="constant")
    return rho, y, low


def test_surface_per_column_keeps_a_curved_ragged_falling_block_out():
    for drop, seed in ((0.0, 3), (2e-3, 4), (4e-3, 5)):
        rho, y, low = _curved_block(drop, seed)
        ys = detect_surface(rho, y)
        # at or below the block's lowest edge (to the averaging's smear of its edge), and not
        # at the fingers' tips 5 mm lower: the falling zone's rows stay in
        assert low.min() - 0.3e-3 <= ys <= low.min() + 0.3e-3, (drop, ys, low.min())
        below = y < ys
        # no row below the surface crosses the block (every dense pixel there is a finger's,
        # the falling zone's or the sediment's): the block's pixels lie above it
        block = (y[:, None] > low[None, :] + 0.3e-3) & (rho >= 0.7 * 0.8)
        assert not np.any(block & below[:, None])
        # the row-mean rule reads the curved upper edge as no compact layer: the whole block in
        assert detect_surface(rho, y, method="rows") > low.max() + 5e-3


def test_surface_method_is_checked():
    with pytest.raises(ValueError, match="method: must be one of columns, rows"):
        detect_surface(np.ones((4, 4)), np.arange(4.0), method="median")
