"""Cell lists and per-grain Verlet neighbour lists with a skin.

The list is *full* (each pair stored in both rows) so the force loop writes only its own grain:
no write conflicts between threads, and the sum over contacts of each grain runs in a fixed
order, which makes results bitwise independent of the thread count.

Cells are at least ``2 a_max + skin`` wide; a grain's candidates are the grains in the 3 x 3 cells
around it within ``a + b + skin``. The list stays valid until some grain has moved more than
``skin / 2`` since the build. Sorting grains by cell (``cell_order``) keeps neighbours close in
memory.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["CellGrid", "bin_cells", "build_neighbours", "max_displacement", "NeighbourList"]


class CellGrid:
    """Geometry of the contact cell list covering the cell [0, W] x [0, H] (sizes in m)."""

    def __init__(self, width: float, height: float, cell_size: float) -> None:
        self.ncx = max(1, int(width // cell_size))
        self.ncy = max(1, int(height // cell_size))
        self.sx = width / self.ncx
        self.sy = height / self.ncy


def _cell_index_py(x: float, y: float, sx: float, sy: float, ncx: int, ncy: int) -> int:
    """Row-major index of the contact cell of the point (x, y) [m]; points outside the cell are
    clamped into the border cells. One body for the CPU and the device."""
    cx = int(x / sx)
    cy = int(y / sy)
    cx = min(max(cx, 0), ncx - 1)
    cy = min(max(cy, 0), ncy - 1)
    return cy * ncx + cx


def _csr_len_py(cc: int, cell_start: np.ndarray, cell_items: np.ndarray) -> int:
    """Grains in cell ``cc`` of the CPU's compressed cell list."""
    return cell_start[cc + 1] - cell_start[cc]


def _csr_item_py(cc: int, q: int, cell_start: np.ndarray, cell_items: np.ndarray) -> int:
    """The ``q``-th grain (by index) of cell ``cc`` of the CPU's compressed cell list."""
    return cell_items[cell_start[cc] + q]


def _neighbour_row_py(
    i: int,
    pos: np.ndarray,
    radius: np.ndarray,
    skin: float,
    c: int,
    ncx: int,
    ncy: int,
    cells_a: np.ndarray,
    cells_b: np.ndarray,
    nbr: np.ndarray,
) -> int:
    """Fill grain ``i``'s neighbour row (grains of the 3 x 3 cells around its cell ``c`` within
    ``a_i + a_j + skin``, cells row-major, grains by index); returns the row length needed.

    The cell list is read through ``cell_len(cc, cells_a, cells_b)`` and
    ``cell_item(cc, q, cells_a, cells_b)``: the CPU's compressed list here, the device's
    fixed-capacity bins in :mod:`grainfall.backends.cuda` (which re-binds the two names). One
    body for both, so the rows are built in the same order.
    """
    width = nbr.shape[1]
    cx = c % ncx
    cy = c // ncx
    xi = pos[i, 0]
    yi = pos[i, 1]
    ri = radius[i]
    cnt = 0
    for oy in range(-1, 2):
        y = cy + oy
        if y < 0 or y >= ncy:
            continue
        for ox in range(-1, 2):
            x = cx + ox
            if x < 0 or x >= ncx:
                continue
            cc = y * ncx + x
            for q in range(cell_len(cc, cells_a, cells_b)):
                j = cell_item(cc, q, cells_a, cells_b)
                if j == i:
                    continue
                dx = pos[j, 0] - xi
                dy = pos[j, 1] - yi
                rc = ri + radius[j] + skin
                if dx * dx + dy * dy < rc * rc:
                    if cnt < width:
                        nbr[i, cnt] = j
                    cnt += 1
    return cnt


_inline = njit(inline="always", cache=True)
cell_index = _inline(_cell_index_py)
cell_len = _inline(_csr_len_py)
cell_item = _inline(_csr_item_py)
_neighbour_row = _inline(_neighbour_row_py)


@njit(cache=True)
def bin_cells(
    pos: np.ndarray, sx: float, sy: float, ncx: int, ncy: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counting sort of grains into cells (stable, so deterministic).

    Returns ``cell_of`` (n,), ``cell_start`` (ncx*ncy + 1,) and ``cell_items`` (n,): the grains of
    cell c are ``cell_items[cell_start[c]:cell_start[c+1]]`` in increasing index. Grains outside
    the cell are clamped into the border cells.
    """
    n = pos.shape[0]
    nc = ncx * ncy
    cell_of = np.empty(n, np.int64)
    counts = np.zeros(nc + 1, np.int64)
    for i in range(n):
        c = cell_index(pos[i, 0], pos[i, 1], sx, sy, ncx, ncy)
        cell_of[i] = c
        counts[c + 1] += 1
    for c in range(nc):
        counts[c + 1] += counts[c]
    cell_start = counts.copy()
    fill = counts[:nc].copy()
    cell_items = np.empty(n, np.int64)
    for i in range(n):
        c = cell_of[i]
        cell_items[fill[c]] = i
        fill[c] += 1
    return cell_of, cell_start, cell_items


@njit(parallel=True, cache=True)
def build_neighbours(
    pos: np.ndarray,
    radius: np.ndarray,
    skin: float,
    cell_of: np.ndarray,
    cell_start: np.ndarray,
    cell_items: np.ndarray,
    ncx: int,
    ncy: int,
    nbr: np.ndarray,
    nnb: np.ndarray,
) -> int:
    """Fill the full neighbour list; returns the largest row length needed.

    A row longer than ``nbr.shape[1]`` is truncated and the caller must rebuild with wider rows.
    """
    n = pos.shape[0]
    width = nbr.shape[1]
    need = 0
    for i in prange(n):
        cnt = _neighbour_row(
            i, pos, radius, skin, cell_of[i], ncx, ncy, cell_start, cell_items, nbr
        )
        nnb[i] = min(cnt, width)
        need = max(need, cnt)
    return need


@njit(parallel=True, cache=True)
def max_displacement(pos: np.ndarray, ref: np.ndarray) -> float:
    """Largest distance of a grain from its position at the last neighbour build [m]."""
    m = 0.0
    for i in prange(pos.shape[0]):
        dx = pos[i, 0] - ref[i, 0]
        dy = pos[i, 1] - ref[i, 1]
        m = max(m, dx * dx + dy * dy)
    return math.sqrt(m)


class NeighbourList:
    """A Verlet list with skin, rebuilt by the driver when a grain moved more than skin/2.

    ``skin`` [m]; ``a_max`` the largest radius [m]. ``ref`` holds the positions at the last build.
    """

    def __init__(self, n: int, width: float, height: float, a_max: float, skin: float) -> None:
        self.skin = float(skin)
        self.grid = CellGrid(width, height, 2.0 * a_max + skin)
        self.nbr = np.zeros((n, 16), np.int32)
        self.nnb = np.zeros(n, np.int32)
        self.ref = np.zeros((n, 2))
        self.counter = np.zeros(1, np.int64)  # number of builds (an array for compiled loops)
        self.cell_of = np.zeros(n, np.int64)
        self.cell_items = np.arange(n, dtype=np.int64)

    @property
    def builds(self) -> int:
        """Number of neighbour builds so far."""
        return int(self.counter[0])

    @builds.setter
    def builds(self, value: int) -> None:
        self.counter[0] = value

    def build(self, pos: np.ndarray, radius: np.ndarray, count: bool = True) -> None:
        """Rebuild from the current positions (m) and radii (m); ``count`` adds to ``builds``."""
        g = self.grid
        self.cell_of, cell_start, self.cell_items = bin_cells(pos, g.sx, g.sy, g.ncx, g.ncy)
        while True:
            need = build_neighbours(
                pos, radius, self.skin, self.cell_of, cell_start, self.cell_items,
                g.ncx, g.ncy, self.nbr, self.nnb,
            )  # fmt: skip
            if need <= self.nbr.shape[1]:
                break
            self.nbr = np.zeros((pos.shape[0], need + 4), np.int32)
        self.ref[:] = pos
        if count:
            self.counter[0] += 1

    def needs_rebuild(self, pos: np.ndarray) -> bool:
        """True when some grain moved more than skin/2 since the last build."""
        return max_displacement(pos, self.ref) > 0.5 * self.skin

    def cell_order(self) -> np.ndarray:
        """Permutation that sorts grains by cell (row-major), for memory locality."""
        return self.cell_items.copy()
