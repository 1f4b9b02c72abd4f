"""Metrics of an initial packing of disks hanging from the top wall (SPEC §2, "Initial state").

The initial packing is deposited against the top wall ``y = height`` of the cell
``[0, width] x [0, height]`` (y up; gravity pointed up during deposition), so its free surface is
the *lower* edge of the packing. The SPEC asks that the packing be random and loose, and that its
bond-orientational order and bulk area fraction be measured and recorded for every run; this module
measures them. All lengths are in metres; ``d`` below is the mean grain diameter ``mean(2 a)``.

**Bond-orientational order** (Nelson & Halperin 1979; Steinhardt, Nelson & Ronchetti 1983). For
grain j with neighbours k at bond angles theta_jk,

    psi6_j = (1 / N_j) sum_k exp(6 i theta_jk),

|psi6_j| = 1 for a perfect hexagonal (triangular-lattice) environment, exactly 0 for a square
lattice (4 bonds at 90 degrees), and about 0.3-0.4 for random points.

*Neighbours* (our choice, for polydisperse packings): the edges of the Delaunay triangulation of
the centres (:class:`scipy.spatial.Delaunay`) whose length is below ``1.2 (a_j + a_k)``. Delaunay
gives every grain a geometric neighbour shell without a global cutoff that would be wrong for one
size or another; the size-scaled length cut drops the long edges that Delaunay draws across voids,
along the free surface and around the convex hull, while keeping near-contacts (gaps up to 20 % of
the pair's diameter, i.e. what a loose, not exactly touching packing has). With touching equal
disks it keeps the 6 bonds of a triangular lattice and the 4 sides of a square lattice (the
square's Delaunay diagonals, sqrt(2) d long, are dropped). Grains left with fewer than 2
neighbours get psi6 = NaN. If Delaunay is impossible (fewer than 3 points, or all collinear) the
neighbours are all pairs within the same length cut (k-d tree).

**Free surface**, per column: the width is split into ``floor(width / d)`` equal columns, each
one diameter wide or a little wider (never narrower: a row of touching disks, one every d, then
puts a grain in every column, so a flat lattice surface reads exactly flat); grains belong to
the column of their centre; the column's surface height is the lowest grain bottom
``min(y - a)``. ``surface_height`` is the mean over non-empty columns, ``surface_roughness`` the
rms of the column heights about that mean; empty columns are ignored and counted.
``fill_fraction = (height - surface_height) / height``.

**Bulk.** Boundary grains bias both metrics, so:

* ``psi6_mean`` averages |psi6| over grains with >= 2 neighbours whose centre is more than
  ``bulk_margin`` diameters from each side wall, from the top wall and above its own column's
  surface height (the local free surface);
* ``rho_s2d_bulk`` is the 2D solid area fraction (disk area per cell area, the quantity the fluid
  grid's rho_s2D estimates) of the rectangular *bulk window*: ``bulk_margin`` diameters in from the
  side walls, from ``bulk_margin`` diameters below the top wall down to ``bulk_margin`` diameters
  above the mean surface height. Disk areas are clipped to the window **exactly** (closed-form
  area of a disk intersected with a rectangle), not estimated by counting centres, so a perfect
  triangular lattice reads pi / (2 sqrt 3) = 0.9069 up to the small boundary term that comes from
  the window edges not falling on lattice periods.

Metrics that cannot be formed (no bulk grains, empty window) are NaN (``None`` in ``to_dict``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

__all__ = [
    "NEIGHBOUR_CUT",
    "PackingMetrics",
    "delaunay_neighbours",
    "psi6",
    "disk_rectangle_area",
    "surface_columns",
    "packing_metrics",
]

NEIGHBOUR_CUT = 1.2
"""Delaunay edges are bonds when shorter than ``NEIGHBOUR_CUT * (a_j + a_k)``."""


@dataclass(frozen=True)
class PackingMetrics:
    """Measured properties of a hanging packing (see the module docstring for definitions).

    Lengths in m; ``psi6_*``, ``rho_s2d_bulk``, ``fill_*`` and ``surface_roughness_d`` are
    dimensionless. ``n_psi6`` is the number of bulk grains averaged in ``psi6_mean``;
    ``n_columns`` and ``empty_columns`` count the surface columns.
    """

    n_grains: int
    mean_diameter: float
    psi6_mean: float
    psi6_frac_above_0p9: float
    n_psi6: int
    rho_s2d_bulk: float
    surface_height: float
    surface_roughness: float
    surface_roughness_d: float
    n_columns: int
    empty_columns: int
    fill_fraction: float
    fill_error: float | None

    def to_dict(self) -> dict[str, Any]:
        """Plain Python ints/floats (NaN -> None), ready for ``json.dumps``."""
        out: dict[str, Any] = {}
        for key, val in asdict(self).items():
            if val is None or isinstance(val, bool):
                out[key] = val
            elif isinstance(val, int | np.integer):
                out[key] = int(val)
            else:
                f = float(val)
                out[key] = f if math.isfinite(f) else None
        return out


# --------------------------------------------------------------------------------------------
# validation


def _grains(x: Any, y: Any, radius: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated float arrays x, y, radius (a scalar radius is broadcast)."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.size == 0:
        raise ValueError("x: need at least 1 grain (got an empty array)")
    if y.size != x.size:
        raise ValueError(f"y: length must equal len(x) = {x.size} (got {y.size})")
    r = np.asarray(radius, dtype=float)
    if r.ndim == 0:
        r = np.full(x.size, float(r))
    r = r.ravel()
    if r.size != x.size:
        raise ValueError(
            f"radius: length must equal len(x) = {x.size} or be a scalar (got {r.size})"
        )
    for name, arr in (("x", x), ("y", y), ("radius", r)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: values must be finite")
    if np.any(r <= 0):
        raise ValueError(f"radius: must be > 0 m (min is {r.min():g})")
    return x, y, r


def _positive(name: str, val: Any) -> float:
    v = float(val)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}: must be finite and > 0 m (got {val!r})")
    return v


# --------------------------------------------------------------------------------------------
# neighbours and psi6


def delaunay_neighbours(x: np.ndarray, y: np.ndarray, radius: np.ndarray | float) -> np.ndarray:
    """Bonds (m, 2) of int indices i < j: Delaunay edges shorter than 1.2 (a_i + a_j).

    ``x``, ``y`` centres [m], ``radius`` (n,) or scalar [m]. Falls back to all pairs within the
    same length cut (k-d tree) when no triangulation exists (n < 3 or collinear centres).
    """
    x, y, r = _grains(x, y, radius)
    n = x.size
    pts = np.column_stack((x, y))
    edges: np.ndarray | None = None
    if n >= 3:
        try:
            s = Delaunay(pts).simplices.astype(np.int64)
            e = np.concatenate((s[:, [0, 1]], s[:, [1, 2]], s[:, [2, 0]]))
            e.sort(axis=1)
            key = np.unique(e[:, 0] * n + e[:, 1])
            edges = np.column_stack((key // n, key % n))
        except QhullError:
            edges = None
    if edges is None:
        if n < 2:
            return np.zeros((0, 2), np.int64)
        pairs = cKDTree(pts).query_pairs(NEIGHBOUR_CUT * 2.0 * r.max(), output_type="ndarray")
        edges = np.asarray(pairs, np.int64).reshape(-1, 2)
    i, j = edges[:, 0], edges[:, 1]
    length = np.hypot(x[j] - x[i], y[j] - y[i])
    return edges[length < NEIGHBOUR_CUT * (r[i] + r[j])]


def psi6(x: np.ndarray, y: np.ndarray, radius: np.ndarray | float) -> np.ndarray:
    """Per-grain bond-orientational order psi6_j (complex, (n,)); NaN for < 2 neighbours.

    psi6_j = (1/N_j) sum_k exp(6 i theta_jk) over the neighbours k of j (Nelson & Halperin;
    Steinhardt et al.), theta_jk the angle of the bond j -> k. Neighbours: Delaunay edges of the
    centres shorter than 1.2 (a_j + a_k) (:func:`delaunay_neighbours`). ``x``, ``y`` centres [m],
    ``radius`` (n,) or scalar [m]; |psi6| is dimensionless, 1 for a triangular lattice.
    """
    x, y, r = _grains(x, y, radius)
    n = x.size
    e = delaunay_neighbours(x, y, r)
    i, j = e[:, 0], e[:, 1]
    # exp(6i(theta + pi)) = exp(6i theta): one phase serves both ends of a bond
    z = np.exp(6j * np.arctan2(y[j] - y[i], x[j] - x[i]))
    idx = np.concatenate((i, j))
    zz = np.concatenate((z, z))
    cnt = np.bincount(idx, minlength=n)
    re = np.bincount(idx, weights=zz.real, minlength=n)
    im = np.bincount(idx, weights=zz.imag, minlength=n)
    out = np.full(n, np.nan + 1j * np.nan, dtype=complex)
    ok = cnt >= 2
    out[ok] = (re[ok] + 1j * im[ok]) / cnt[ok]
    return out


# --------------------------------------------------------------------------------------------
# area fraction


def _int_h(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Integral of sqrt(r^2 - s^2) ds from -r to t, t in [-r, r]."""
    u = np.clip(t / r, -1.0, 1.0)
    return 0.5 * r * r * (u * np.sqrt(1.0 - u * u) + np.arcsin(u)) + 0.25 * math.pi * r * r


def _quadrant(X: np.ndarray, Y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Area of the disk of radius r centred at 0 with x <= X and y <= Y (exact)."""
    X = np.clip(X, -r, r)
    Yl = -np.minimum(np.abs(Y), r)  # y <= Yl <= 0: the region below a chord in the lower half
    c = np.sqrt(np.maximum(r * r - Yl * Yl, 0.0))
    m = np.clip(X, -c, c)
    q = _int_h(m, r) - _int_h(-c, r) + Yl * (m + c)
    # for Y > 0: {x<=X, y<=Y} = {x<=X} minus the mirror image of {x<=X, y<=-Y}
    return np.where(Y > 0, 2.0 * _int_h(X, r) - q, q)


def disk_rectangle_area(
    x: np.ndarray,
    y: np.ndarray,
    radius: np.ndarray | float,
    x0: float,
    x1: float,
    y0: float,
    y1: float,
) -> np.ndarray:
    """Exact area [m^2] of each disk (centre x, y, radius [m]) inside [x0, x1] x [y0, y1] [m].

    Inclusion-exclusion over the four corners of closed-form quadrant areas; 0 for an empty
    rectangle.
    """
    x, y, r = _grains(x, y, radius)
    if not (x1 > x0 and y1 > y0):
        return np.zeros_like(x)
    a = (
        _quadrant(x1 - x, y1 - y, r)
        - _quadrant(x0 - x, y1 - y, r)
        - _quadrant(x1 - x, y0 - y, r)
        + _quadrant(x0 - x, y0 - y, r)
    )
    return np.clip(a, 0.0, math.pi * r * r)


# --------------------------------------------------------------------------------------------
# free surface


def surface_columns(
    x: np.ndarray, y: np.ndarray, radius: np.ndarray | float, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Free-surface height per column [m] (NaN if empty) and each grain's column index.

    The width [m] is split into ``max(1, floor(width / d))`` equal columns (d the mean diameter;
    columns at least d wide, a 1e-9 relative tolerance absorbing round-off in ``width / d``);
    a grain belongs to the column of its centre; a column's height is its lowest grain bottom
    ``min(y - a)`` (the surface of a packing hanging from the top wall).
    """
    x, y, r = _grains(x, y, radius)
    width = _positive("width", width)
    d = 2.0 * float(r.mean())
    ncol = max(1, int(math.floor(width / d * (1.0 + 1e-9))))
    col = np.clip((x * (ncol / width)).astype(np.int64), 0, ncol - 1)
    low = np.full(ncol, np.inf)
    np.minimum.at(low, col, y - r)
    low[~np.isfinite(low)] = np.nan
    return low, col


# --------------------------------------------------------------------------------------------
# all metrics


def packing_metrics(
    x: np.ndarray,
    y: np.ndarray,
    radius: np.ndarray | float,
    width: float,
    height: float,
    *,
    fill_target: float | None = None,
    bulk_margin: float = 2.0,
) -> PackingMetrics:
    """Measure a packing hanging from the top wall of the cell [0, width] x [0, height].

    ``x``, ``y`` grain centres [m] (inside the closed cell), ``radius`` (n,) or scalar [m],
    ``width``, ``height`` [m]; ``fill_target`` the intended fill fraction in [0, 1] (gives
    ``fill_error``); ``bulk_margin`` >= 0, in mean diameters, the boundary layer left out of the
    bulk metrics. Returns :class:`PackingMetrics`: mean |psi6| (Delaunay neighbours within
    1.2 (a_j + a_k); Nelson & Halperin / Steinhardt bond-orientational order) and the fraction
    above 0.9 over bulk grains, the exactly clipped 2D solid area fraction of the bulk window,
    the per-column free surface (mean height, rms roughness in m and in d, empty columns) and the
    fill fraction (height - surface_height) / height. Definitions: module docstring.
    """
    x, y, r = _grains(x, y, radius)
    width = _positive("width", width)
    height = _positive("height", height)
    margin = float(bulk_margin)
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"bulk_margin: must be finite and >= 0 diameters (got {bulk_margin!r})")
    if fill_target is not None:
        ft = float(fill_target)
        if not (math.isfinite(ft) and 0.0 <= ft <= 1.0):
            raise ValueError(f"fill_target: must be in [0, 1] or None (got {fill_target!r})")
    if x.min() < 0 or x.max() > width:
        raise ValueError(f"x: grain centres must lie in [0, width] = [0, {width:g}] m")
    if y.min() < 0 or y.max() > height:
        raise ValueError(f"y: grain centres must lie in [0, height] = [0, {height:g}] m")

    n = x.size
    d = 2.0 * float(r.mean())
    m = margin * d

    # free surface
    low, col = surface_columns(x, y, r, width)
    filled = np.isfinite(low)
    s_mean = float(np.mean(low[filled]))
    rough = float(np.sqrt(np.mean((low[filled] - s_mean) ** 2)))

    # psi6 over bulk grains (local surface of the grain's own column)
    p = np.abs(psi6(x, y, r))
    bulk = np.isfinite(p) & (x > m) & (x < width - m) & (y < height - m) & (y > low[col] + m)
    pb = p[bulk]
    psi_mean = float(pb.mean()) if pb.size else float("nan")
    psi_frac = float(np.mean(pb > 0.9)) if pb.size else float("nan")

    # area fraction of the bulk window, disks clipped exactly
    wx0, wx1, wy0, wy1 = m, width - m, s_mean + m, height - m
    if wx1 > wx0 and wy1 > wy0:
        near = (x + r > wx0) & (x - r < wx1) & (y + r > wy0) & (y - r < wy1)
        area = 0.0
        if near.any():
            area = disk_rectangle_area(x[near], y[near], r[near], wx0, wx1, wy0, wy1).sum()
        rho = float(area / ((wx1 - wx0) * (wy1 - wy0)))
    else:
        rho = float("nan")

    fill = (height - s_mean) / height
    return PackingMetrics(
        n_grains=int(n),
        mean_diameter=d,
        psi6_mean=psi_mean,
        psi6_frac_above_0p9=psi_frac,
        n_psi6=int(pb.size),
        rho_s2d_bulk=rho,
        surface_height=s_mean,
        surface_roughness=rough,
        surface_roughness_d=rough / d,
        n_columns=int(low.size),
        empty_columns=int(np.count_nonzero(~filled)),
        fill_fraction=float(fill),
        fill_error=None if fill_target is None else float(fill - float(fill_target)),
    )
