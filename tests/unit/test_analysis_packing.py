"""Packing metrics of a hanging initial packing: psi6, bulk area fraction, free surface."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from grainfall.analysis.packing import (
    delaunay_neighbours,
    disk_rectangle_area,
    packing_metrics,
    psi6,
    surface_columns,
)

A = 70e-6  # grain radius [m] (d = 140 um, the paper's size)
D = 2 * A
HEX = math.pi / (2 * math.sqrt(3))  # area fraction of the touching triangular lattice, 0.9069


def _triangular(nx=40, ny=40, gap_below=20):
    """Touching equal disks on a triangular lattice hanging from the top wall.

    Rows are horizontal, odd rows shifted by a; the top row touches y = height, the outer grains
    of the widest rows touch the side walls. ``gap_below`` diameters of empty cell under it.
    """
    dy = math.sqrt(3) * A
    width = D * nx + A
    thick = 2 * A + (ny - 1) * dy
    height = thick + gap_below * D
    j, i = np.divmod(np.arange(nx * ny), nx)
    x = A + D * i + (j % 2) * A
    y = height - A - j * dy
    return x, y, width, height, height - thick


def _square(nx=40, ny=30, depth=None, gap_below=10):
    """Touching equal disks on a square lattice (spacing d) hanging from the top wall.

    Column k (one per surface column, ``width = nx d``) keeps its top ``ny - depth[k]`` grains.
    Returns x, y, width, height and the per-column surface heights.
    """
    depth = np.zeros(nx, int) if depth is None else np.asarray(depth, int)
    width = nx * D
    height = (ny + gap_below) * D
    j, i = np.divmod(np.arange(nx * ny), nx)
    keep = j < ny - depth[i]
    x = (i[keep] + 0.5) * D
    y = height - A - j[keep] * D
    surf = height - (ny - depth) * D
    return x, y, width, height, surf


# ---------------------------------------------------------------------------------- psi6


def test_triangular_lattice_is_hexatic_and_has_hex_area_fraction():
    x, y, width, height, surf = _triangular()
    m = packing_metrics(x, y, A, width, height)
    assert m.n_grains == x.size
    assert m.n_psi6 > 0.6 * x.size  # the bulk is most of the packing
    assert m.psi6_mean > 0.99
    assert m.psi6_frac_above_0p9 == 1.0
    # exact clipping of disks at the window edges: only the non-commensurate window edges
    # (36 x 30 d window, rows sqrt(3) a apart) leave a boundary term, measured 0.07-0.1 %
    assert m.rho_s2d_bulk == pytest.approx(HEX, rel=5e-3)
    assert m.surface_height == pytest.approx(surf, abs=1e-12)
    assert m.surface_roughness == pytest.approx(0.0, abs=1e-12)
    assert m.empty_columns == 0


def test_bond_counts_6_for_triangular_4_for_square():
    # the 1.2 (a_j + a_k) cut keeps the 6 lattice bonds and drops the square's diagonals
    for (x, y, width, height, _), z in ((_triangular(20, 20), 6), (_square(20, 20), 4)):
        e = delaunay_neighbours(x, y, A)
        cnt = np.bincount(e.ravel(), minlength=x.size)
        inner = (x > 3 * D) & (x < width - 3 * D) & (y < height - 3 * D) & (y > y.min() + 3 * D)
        assert np.all(cnt[inner] == z)
        assert np.max(cnt) <= z


def test_square_lattice_has_zero_psi6():
    x, y, width, height, _ = _square()
    m = packing_metrics(x, y, A, width, height)
    assert m.n_psi6 > 0.5 * x.size
    assert m.psi6_mean < 0.1
    assert m.psi6_frac_above_0p9 == 0.0
    assert m.rho_s2d_bulk == pytest.approx(math.pi / 4, rel=1e-6)  # window on lattice periods


def test_random_points_have_low_psi6():
    # Poisson points, radius = mean spacing 1/sqrt(n): the cut then keeps (nearly) every
    # Delaunay edge, and <|psi6|> over full Delaunay shells of random points is measured 0.36-0.37
    # (n = 20000, several seeds); smaller radii truncate shells and raise it (0.48 at half this).
    rng = np.random.default_rng(3)
    n, size = 6000, 0.05
    x, y = rng.uniform(0, size, n), rng.uniform(0, size, n)
    a = size / math.sqrt(n)
    p = np.abs(psi6(x, y, a))
    assert np.isfinite(p).all()
    assert 0.30 < p.mean() < 0.43
    m = packing_metrics(x, y, a, size, size)
    assert 0.30 < m.psi6_mean < 0.43
    assert m.psi6_frac_above_0p9 < 0.05


def test_psi6_nan_below_two_neighbours_and_collinear_fallback():
    p = psi6([0.0, 1.0, 5.0], [0.0, 0.0, 5.0], 0.5)  # third grain isolated: no bonds
    assert np.isnan(p).all()  # grains 0, 1 have one bond each
    # a straight touching row (no Delaunay triangulation): inner grains have 2 bonds at 0, pi
    p = psi6(np.arange(5.0), np.zeros(5), 0.5)
    assert np.isnan(p[[0, 4]]).all()
    assert np.allclose(p[1:4], 1.0)


# ------------------------------------------------------------------------- area clipping


def test_disk_rectangle_area_matches_grid_count():
    rng = np.random.default_rng(5)
    g = np.linspace(-1, 1, 801)
    for _ in range(6):
        xc, yc = rng.uniform(-1, 1, 2)
        r = rng.uniform(0.3, 1.0)
        x0, x1 = np.sort(rng.uniform(-1.2, 1.2, 2))
        y0, y1 = np.sort(rng.uniform(-1.2, 1.2, 2))
        X, Y = np.meshgrid(xc + r * g, yc + r * g)
        inside = (np.hypot(X - xc, Y - yc) <= r) & (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        ref = inside.sum() * (2 * r / 800) ** 2
        got = disk_rectangle_area(xc, yc, r, x0, x1, y0, y1)[0]
        assert got == pytest.approx(ref, abs=0.01 * r * r)
    # a disk fully inside, one cut through its centre by one and by two edges
    assert disk_rectangle_area(0, 0, 1, -2, 2, -2, 2)[0] == pytest.approx(math.pi)
    assert disk_rectangle_area(0, 0, 1, 0, 2, -2, 2)[0] == pytest.approx(math.pi / 2)
    assert disk_rectangle_area(0, 0, 1, 0, 2, 0, 2)[0] == pytest.approx(math.pi / 4)


# ---------------------------------------------------------------------------- free surface


def test_flat_surface_and_fill_fraction():
    x, y, width, height, surf = _square(nx=30, ny=20, gap_below=15)
    m = packing_metrics(x, y, A, width, height, fill_target=0.5)
    assert m.n_columns == 30
    assert m.surface_height == pytest.approx(15 * D, rel=1e-9)
    assert m.surface_roughness == pytest.approx(0.0, abs=1e-12)
    assert m.fill_fraction == pytest.approx(20 / 35, rel=1e-9)
    assert m.fill_error == pytest.approx(20 / 35 - 0.5, rel=1e-9)
    assert packing_metrics(x, y, A, width, height).fill_error is None


def test_sawtooth_and_step_surface_roughness():
    nx, P = 40, 4
    depth = np.arange(nx) % P  # sawtooth: column heights 0, d, 2d, 3d above the lowest
    x, y, width, height, surf = _square(nx=nx, depth=depth)
    m = packing_metrics(x, y, A, width, height)
    expected = D * math.sqrt((P * P - 1) / 12)  # rms of P equally spaced levels
    assert m.surface_roughness == pytest.approx(expected, rel=1e-9)
    assert m.surface_roughness_d == pytest.approx(math.sqrt((P * P - 1) / 12), rel=1e-9)
    assert m.surface_height == pytest.approx(surf.mean(), rel=1e-12)
    assert m.fill_fraction == pytest.approx((height - surf.mean()) / height, rel=1e-12)
    # a step of 2 d between the halves: rms 1 d
    step = np.where(np.arange(nx) < nx // 2, 0, 2)
    x, y, width, height, surf = _square(nx=nx, depth=step)
    m = packing_metrics(x, y, A, width, height)
    assert m.surface_roughness_d == pytest.approx(1.0, rel=1e-9)
    assert m.surface_height == pytest.approx(surf.mean(), rel=1e-12)


def test_empty_columns_are_ignored_and_counted():
    x, y, width, height, surf = _square(nx=20, ny=10)
    keep = (x < 5 * D) | (x > 7 * D)  # columns 5 and 6 emptied
    low, _ = surface_columns(x[keep], y[keep], A, width)
    assert np.isnan(low[[5, 6]]).all()
    m = packing_metrics(x[keep], y[keep], A, width, height)
    assert m.empty_columns == 2
    assert m.surface_roughness == pytest.approx(0.0, abs=1e-12)
    assert m.surface_height == pytest.approx(surf[0], rel=1e-12)


def test_to_dict_is_json_plain():
    x, y, width, height, _ = _square(nx=8, ny=4)
    d = packing_metrics(x, y, A, width, height).to_dict()  # too small for a bulk: NaN -> None
    assert d["psi6_mean"] is None and d["fill_error"] is None
    assert isinstance(d["n_grains"], int) and isinstance(d["surface_height"], float)
    assert json.loads(json.dumps(d, allow_nan=False)) == d


# ------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(x=[], y=[], radius=[]), "x"),
        (dict(y=[0.5, 0.5]), "y"),
        (dict(radius=[0.1, 0.1]), "radius"),
        (dict(radius=[0.1, 0.0, 0.1]), "radius"),
        (dict(radius=-0.1), "radius"),
        (dict(width=0.0), "width"),
        (dict(height=-1.0), "height"),
        (dict(x=[0.2, 0.5, 1.5]), "x"),
        (dict(y=[0.2, 0.5, -0.1]), "y"),
        (dict(y=[0.2, np.nan, 0.5]), "y"),
        (dict(bulk_margin=-1.0), "bulk_margin"),
        (dict(fill_target=1.5), "fill_target"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(kwargs, name):
    args = dict(x=[0.2, 0.5, 0.8], y=[0.9, 0.8, 0.9], radius=0.1, width=1.0, height=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=rf"^{name}:"):
        packing_metrics(**args)
