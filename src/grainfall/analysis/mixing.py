"""Quantitative mixing of the coloured layers (Figs. 9-10; an index of our own, SPEC §3).

The paper shows pictures only: in air "the structure of the initial layers of colored particles
survives", in water/glycerol "we observe a complete mixing". We measure it on a coarse square grid
of cells of side ``cell`` [m] (default: 7 mean grain diameters, about 1 mm, but at most a quarter
of the initial thickness of one colour layer, so that few cells straddle two layers and a
segregated packing reads close to 0; exactly 0 when cell edges coincide with the layer
boundaries). With N grains, L layers of global fractions p_l, cell c holding n_c grains of which a
fraction p_lc is of layer l:

**Lacey index** (multi-component form, Lacey 1954)

    sigma^2_l = sum_c n_c (p_lc - p_l)^2 / N            (observed variance)
    sigma^2_0,l = p_l (1 - p_l)                          (fully segregated: every cell one colour)
    sigma^2_r,l = p_l (1 - p_l) N_cells / N              (random: binomial variance, mean 1/n_c)
    M = sum_l (sigma^2_0,l - sigma^2_l) / sum_l (sigma^2_0,l - sigma^2_r,l)

M = 0 exactly for a segregated state and M = 1 (in expectation) for a random one.

**Colour-entropy index** S = sum_c n_c H_c / (N H_0), H_c = -sum_l p_lc ln p_lc,
H_0 = -sum_l p_l ln p_l: 0 for segregated cells; for random cells it approaches 1 from below as
n_c grows (finite-sample bias about (L - 1) / (2 n_c H_0)).

Cells with fewer than ``min_count`` grains are left out of both.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import xarray as xr

from grainfall.analysis.snapshots import Snapshots

__all__ = [
    "default_cell",
    "cell_counts",
    "lacey_index",
    "entropy_index",
    "mixing_indices",
    "mixing_over_time",
    "layer_map",
]


def default_cell(diameter: float, y0: np.ndarray, layer: np.ndarray) -> float:
    """Default coarse cell side [m]: 7 mean diameters, at most a quarter of the thinnest layer.

    ``y0`` (n,) initial heights [m] and ``layer`` (n,) labels give the layer thicknesses (the
    height span of each layer's central 98 %), floored at 2 diameters.
    """
    cell = 7.0 * diameter
    lay = np.asarray(layer)
    for lab in np.unique(lay):
        yy = np.asarray(y0)[lay == lab]
        if yy.size >= 10:
            thick = float(np.percentile(yy, 99) - np.percentile(yy, 1))
            cell = min(cell, 0.25 * thick)
    return max(cell, 2.0 * diameter)


def cell_counts(
    x: np.ndarray,
    y: np.ndarray,
    layer: np.ndarray,
    cell: float,
    width: float,
    height: float,
    n_layers: int | None = None,
) -> np.ndarray:
    """Grain counts per coarse cell and layer, shape (n_cells, L); nearest-cell binning."""
    lay = np.asarray(layer, np.int64)
    L = int(n_layers) if n_layers is not None else int(lay.max()) + 1 if lay.size else 1
    nx = max(1, int(np.ceil(width / cell)))
    ny = max(1, int(np.ceil(height / cell)))
    i = np.clip((np.asarray(x) / cell).astype(np.int64), 0, nx - 1)
    j = np.clip((np.asarray(y) / cell).astype(np.int64), 0, ny - 1)
    flat = (j * nx + i) * L + np.clip(lay, 0, L - 1)
    return np.bincount(flat, minlength=nx * ny * L).reshape(nx * ny, L)


def lacey_index(counts: np.ndarray, min_count: int = 2) -> float:
    """Multi-component Lacey index of per-cell layer counts (n_cells, L) (module docstring)."""
    c = np.asarray(counts, np.float64)
    n = c.sum(axis=1)
    c = c[n >= min_count]
    n = n[n >= min_count]
    N = n.sum()
    if N <= 0 or c.shape[0] == 0:
        return float("nan")
    p = c.sum(axis=0) / N
    pc = c / n[:, None]
    s2 = (n[:, None] * (pc - p) ** 2).sum(axis=0) / N
    s0 = p * (1 - p)
    sr = s0 * c.shape[0] / N
    den = float(np.sum(s0 - sr))
    if den <= 0:
        return float("nan")
    return float(np.sum(s0 - s2) / den)


def entropy_index(counts: np.ndarray, min_count: int = 2) -> float:
    """Colour-entropy mixing index of per-cell layer counts (n_cells, L) (module docstring)."""
    c = np.asarray(counts, np.float64)
    n = c.sum(axis=1)
    c = c[n >= min_count]
    n = n[n >= min_count]
    N = n.sum()
    if N <= 0:
        return float("nan")
    p = c.sum(axis=0) / N
    h0 = -float(np.sum(p[p > 0] * np.log(p[p > 0])))
    if h0 <= 0:
        return float("nan")
    pc = c / n[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        hc = -np.nansum(np.where(pc > 0, pc * np.log(pc), 0.0), axis=1)
    return float(np.sum(n * hc) / (N * h0))


def mixing_indices(
    x: np.ndarray,
    y: np.ndarray,
    layer: np.ndarray,
    cell: float,
    width: float,
    height: float,
    n_layers: int | None = None,
    min_count: int = 2,
) -> dict[str, float]:
    """Lacey and entropy indices of one set of grains: {"lacey": M, "entropy": S}."""
    c = cell_counts(x, y, layer, cell, width, height, n_layers)
    return {"lacey": lacey_index(c, min_count), "entropy": entropy_index(c, min_count)}


def mixing_over_time(
    particles: xr.Dataset,
    cfg: Any,
    indices: Any = None,
    cell: float | None = None,
    v_settle: float = 1e-3,
    sediment_top: float | None = None,
) -> xr.Dataset:
    """Mixing indices of all grains versus time, and of the final sediment.

    The *final sediment* is the grains at the last snapshot that are at rest (|v| < ``v_settle``
    [m/s]) and lie below ``sediment_top`` [m] (the upper surface at the last time, so a top layer
    that has not fallen yet is excluded; default: all settled grains).
    """
    layer = np.asarray(particles["layer"].values, np.int64)
    L = int(getattr(cfg.grains, "layers", layer.max() + 1))
    L = max(L, int(layer.max()) + 1)
    t = np.asarray(particles["time"].values, np.float64)
    idx = np.arange(t.size) if indices is None else np.asarray(indices, np.int64)
    y0 = np.asarray(particles["y"].isel(time=0).values, np.float64)
    if cell is None:
        cell = default_cell(2 * cfg.mean_radius, y0, layer)
    lac, ent = [], []
    snaps = Snapshots(particles, ("x", "y"), order=idx)
    for i in idx:
        s = snaps[int(i)]
        m = mixing_indices(s["x"].values, s["y"].values, layer, cell, cfg.width, cfg.height, L)
        lac.append(m["lacey"])
        ent.append(m["entropy"])
    s = particles.isel(time=t.size - 1)
    sp = np.hypot(s["vx"].values, s["vy"].values)
    sel = sp < v_settle
    if sediment_top is not None and np.isfinite(sediment_top):
        sel &= np.asarray(s["y"].values) < sediment_top
    if np.count_nonzero(sel) >= 10:
        sed = mixing_indices(
            s["x"].values[sel], s["y"].values[sel], layer[sel], cell, cfg.width, cfg.height, L
        )
    else:
        sed = {"lacey": float("nan"), "entropy": float("nan")}
    return xr.Dataset(
        {
            "lacey": ("time", np.asarray(lac), {"units": "1", "long_name": "Lacey mixing index"}),
            "entropy": (
                "time",
                np.asarray(ent),
                {"units": "1", "long_name": "colour entropy index"},
            ),
            "sediment_lacey": ((), sed["lacey"], {"units": "1"}),
            "sediment_entropy": ((), sed["entropy"], {"units": "1"}),
            "sediment_grains": ((), int(np.count_nonzero(sel)), {"units": "1"}),
        },
        coords={"time": ("time", t[idx], {"units": "s"})},
        attrs={"cell": float(cell), "n_layers": L, "v_settle": v_settle},
    )


def layer_map(
    x: np.ndarray,
    y: np.ndarray,
    layer: np.ndarray,
    spacing: float,
    width: float,
    height: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean layer label per pixel (ny, nx) (NaN where empty) for Fig. 10-style pictures.

    Returns (map, x centres, y centres) [-, m, m].
    """
    nx = max(1, int(round(width / spacing)))
    ny = max(1, int(round(height / spacing)))
    i = np.clip((np.asarray(x) / spacing).astype(np.int64), 0, nx - 1)
    j = np.clip((np.asarray(y) / spacing).astype(np.int64), 0, ny - 1)
    flat = j * nx + i
    s = np.bincount(flat, weights=np.asarray(layer, np.float64), minlength=nx * ny)
    c = np.bincount(flat, minlength=nx * ny)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = np.where(c > 0, s / np.maximum(c, 1), np.nan).reshape(ny, nx)
    return m, (np.arange(nx) + 0.5) * spacing, (np.arange(ny) + 0.5) * spacing
