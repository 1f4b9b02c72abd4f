"""The fluid grid and the grain <-> grid transfer kernels (Niebling et al. 2010, Sec. III A).

The grid covers the whole cell [0, W] x [0, H] with ``nx * ny`` cell-centred control volumes of
size ``dx * dy`` (nearly square, about ``cfg.fluid.cell_diameters`` mean grain diameters, tiling the
cell exactly). Grid fields are stored as ``(ny, nx)`` arrays indexed ``[j, i]`` (row = y).

Kernel
------
Grains are spread on the grid with the cloud-in-cell (CIC, bilinear, "tent") kernel centred on the
grain: the weight of cell ``(i, j)`` for a grain at ``(x, y)`` is
``W(x/dx - i - 1/2) W(y/dy - j - 1/2)``
with ``W(s) = max(0, 1 - |s|)``. The same weights are used to interpolate grid fields back to the
grains, so deposition and interpolation are exact transposes of each other:
``sum_p V_p * interp(g)(x_p) = sum_ij g_ij * (sum_p w_pij V_p)`` for any grid field ``g``.

Walls
-----
Within half a cell of a wall the tent reaches a ghost cell outside the domain. The ghost cell is the
mirror image of the wall cell (no-flux, symmetric continuation), so its weight is folded back onto
the wall cell. Every grain therefore deposits exactly its whole area inside the domain,
``sum_ij rho_s2d_ij dx dy = sum_p pi a_p^2``, and the per-grain weights always sum to one. The
price: interpolation of a linear field is exact only at least half a cell away from the walls
(inside that band the interpolant is constant across the wall-normal direction, consistent with a
symmetric continuation). Grains outside the box (which the grain core should never produce) are
clamped onto it.

Staggered velocities
--------------------
Besides the cell-centred fields, each velocity component is deposited with the same tent on its
own face grid (``v_x`` on the vertical faces ``x = i dx``, ``v_y`` on the horizontal faces
``y = j dy``, MAC staggering), where the grain volume flux of Eq. (21) is needed. The pressure
gradient lives on the same faces and is interpolated back with the same face tents. Averaging
cell-centred velocities onto faces instead would make the coupling blind to the grid-scale
(2 dx) velocity mode -- its drag would vanish and the grains' velocity field would carry undamped
checkerboard oscillations (seen in the block-settling test before this choice). Wall faces carry
no grain flux.

Parallel deposition
-------------------
Grains are bucketed by the row of the lower-left cell of their cell tent (a stable counting
sort). A bucket writes at most three adjacent grid rows, so buckets three apart are scattered in
parallel, in three passes: no write races, and every grid value receives its contributions in an
order fixed by the pass, the bucket and, within a bucket, the working order -- the result is
bitwise independent of the number of threads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

#: per-grain kernels run their parallel (prange) twin from this many grains on; below, the
#: serial twin (same arithmetic, same order): a parallel region costs ~0.1-10 ms to launch on a
#: loaded machine, more than the whole serial loop for a few thousand grains
PARALLEL_MIN_GRAINS = 50_000


#: ... and only with at least this many Numba threads: on the 2-core development container,
#: shared with other processes, the 2-thread parallel deposit was 4x slower than the serial one
PARALLEL_MIN_THREADS = 2


def use_parallel(n: int) -> bool:
    """Whether a per-grain kernel over ``n`` grains should use its parallel twin."""
    return n >= PARALLEL_MIN_GRAINS and numba.get_num_threads() >= PARALLEL_MIN_THREADS


__all__ = [
    "Grid",
    "deposit",
    "interpolate",
    "cic_weight_sums",
    "interpolate_faces",
]


@dataclass(frozen=True)
class Grid:
    """A uniform cell-centred grid over the cell [0, width] x [0, height].

    Attributes
    ----------
    nx, ny : number of cells in x (horizontal) and y (up) [-]
    dx, dy : cell size [m]
    x : (nx,) cell-centre abscissae [m]
    y : (ny,) cell-centre ordinates [m]
    """

    nx: int
    ny: int
    dx: float
    dy: float
    x: np.ndarray
    y: np.ndarray

    @classmethod
    def from_size(cls, width: float, height: float, spacing: float) -> Grid:
        """A grid of cells close to ``spacing`` [m] that tiles ``width x height`` [m] exactly."""
        if width <= 0 or height <= 0 or spacing <= 0:
            raise ValueError("width, height and spacing must be positive")
        nx = max(1, int(round(width / spacing)))
        ny = max(1, int(round(height / spacing)))
        dx = width / nx
        dy = height / ny
        x = (np.arange(nx) + 0.5) * dx
        y = (np.arange(ny) + 0.5) * dy
        return cls(nx=nx, ny=ny, dx=dx, dy=dy, x=x, y=y)

    @classmethod
    def from_config(cls, cfg) -> Grid:
        """The grid of a :class:`grainfall.config.Config` (spacing ``fluid.cell_diameters`` x d)."""
        spacing = cfg.fluid.cell_diameters * cfg.grains.diameter
        return cls.from_size(cfg.width, cfg.height, spacing)

    @property
    def width(self) -> float:
        """Width of the covered box [m]."""
        return self.nx * self.dx

    @property
    def height(self) -> float:
        """Height of the covered box [m]."""
        return self.ny * self.dy

    @property
    def shape(self) -> tuple[int, int]:
        """Shape ``(ny, nx)`` of a grid field."""
        return (self.ny, self.nx)

    @property
    def cell_area(self) -> float:
        """Area of one cell, dx * dy [m^2]."""
        return self.dx * self.dy


# --------------------------------------------------------------------------------------------
# Stencil helpers
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _stencil_1d(x: float, h: float, n: int) -> tuple[int, float]:
    """Cell-centred tent: lower cell ``i0`` in [-1, n-1] and fraction ``f`` in [0, 1] to ``i0+1``.

    Index -1 and n are the ghost cells; callers clamp them onto the wall cells (mirror folding).
    """
    s = x / h - 0.5
    # clamp into the box [0, n*h] (s in [-0.5, n - 0.5])
    if s < -0.5:
        s = -0.5
    elif s > n - 0.5:
        s = n - 0.5
    i0 = int(math.floor(s))
    if i0 > n - 1:
        i0 = n - 1
    f = s - i0
    return i0, f


@njit(cache=True, inline="always", error_model="numpy")
def _stencil_face(x: float, h: float, n: int) -> tuple[int, float]:
    """Face-centred tent on the n + 1 faces ``i h``: lower face ``i0`` in [0, n-1], fraction f."""
    s = x / h
    if s < 0.0:
        s = 0.0
    elif s > n:
        s = float(n)
    i0 = int(math.floor(s))
    if i0 > n - 1:
        i0 = n - 1
    f = s - i0
    return i0, f


# --------------------------------------------------------------------------------------------
# Deposition
# --------------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _bucket(pos, radius, dx, dy, nx, ny, row, area, order, start):
    """Disk areas and a stable counting sort of the grains by cell-tent origin row.

    ``row[p] = j0 + 1`` (cell tent origin row ``j0`` in [-1, ny-1]); ``order`` lists the grains
    bucket by bucket, each in working order; bucket ``b`` is ``order[start[b]:start[b + 1]]``.
    """
    n = pos.shape[0]
    nb = ny + 1
    for b in range(nb + 1):
        start[b] = 0
    for p in range(n):
        j0, _ = _stencil_1d(pos[p, 1], dy, ny)
        row[p] = j0 + 1
        area[p] = math.pi * radius[p] * radius[p]
        start[j0 + 2] += 1
    for b in range(nb):
        start[b + 1] += start[b]
    cursor = start[:nb].copy()
    for p in range(n):
        b = row[p]
        order[cursor[b]] = p
        cursor[b] += 1


@njit(cache=True, inline="always", error_model="numpy")
def _scatter_bucket(b, pos, vel, area, dx, dy, order, start, cell, facex, facey):
    """Scatter the grains of bucket ``b`` to the cell grid and both face grids.

    ``cell`` (ny, nx, 3) accumulates w a, w a vx, w a vy on the cell tents (ghosts clamped onto the
    wall cells); ``facex`` (ny, nx+1, 2) w a, w a vx on the x-face tents (face in x, cell in y);
    ``facey`` (ny+1, nx, 2) w a, w a vy on the y-face tents.
    """
    ny, nx, _ = cell.shape
    for k in range(start[b], start[b + 1]):
        p = order[k]
        a = area[p]
        vx = vel[p, 0]
        vy = vel[p, 1]
        x = pos[p, 0]
        y = pos[p, 1]
        i0, fx = _stencil_1d(x, dx, nx)
        j0, fy = _stencil_1d(y, dy, ny)
        k0, gx = _stencil_face(x, dx, nx)
        l0, gy = _stencil_face(y, dy, ny)
        ia = max(i0, 0)
        ib = min(i0 + 1, nx - 1)
        ja = max(j0, 0)
        jb = min(j0 + 1, ny - 1)
        # cell grid
        w = (1.0 - fx) * (1.0 - fy) * a
        cell[ja, ia, 0] += w
        cell[ja, ia, 1] += w * vx
        cell[ja, ia, 2] += w * vy
        w = fx * (1.0 - fy) * a
        cell[ja, ib, 0] += w
        cell[ja, ib, 1] += w * vx
        cell[ja, ib, 2] += w * vy
        w = (1.0 - fx) * fy * a
        cell[jb, ia, 0] += w
        cell[jb, ia, 1] += w * vx
        cell[jb, ia, 2] += w * vy
        w = fx * fy * a
        cell[jb, ib, 0] += w
        cell[jb, ib, 1] += w * vx
        cell[jb, ib, 2] += w * vy
        # x faces: face tent in x, cell tent in y
        w = (1.0 - gx) * (1.0 - fy) * a
        facex[ja, k0, 0] += w
        facex[ja, k0, 1] += w * vx
        w = gx * (1.0 - fy) * a
        facex[ja, k0 + 1, 0] += w
        facex[ja, k0 + 1, 1] += w * vx
        w = (1.0 - gx) * fy * a
        facex[jb, k0, 0] += w
        facex[jb, k0, 1] += w * vx
        w = gx * fy * a
        facex[jb, k0 + 1, 0] += w
        facex[jb, k0 + 1, 1] += w * vx
        # y faces: cell tent in x, face tent in y
        w = (1.0 - fx) * (1.0 - gy) * a
        facey[l0, ia, 0] += w
        facey[l0, ia, 1] += w * vy
        w = fx * (1.0 - gy) * a
        facey[l0, ib, 0] += w
        facey[l0, ib, 1] += w * vy
        w = (1.0 - fx) * gy * a
        facey[l0 + 1, ia, 0] += w
        facey[l0 + 1, ia, 1] += w * vy
        w = fx * gy * a
        facey[l0 + 1, ib, 0] += w
        facey[l0 + 1, ib, 1] += w * vy


@njit(cache=True, parallel=True, error_model="numpy")
def _scatter_deposit_par(pos, vel, area, dx, dy, order, start, cell, facex, facey):
    """Race-free parallel scatter of all buckets.

    Bucket ``b`` (cell-tent origin row ``b - 1``) writes cell rows ``b-1, b`` and y-face rows
    ``b-1 .. b+1`` (the face tent of a grain starts at the row of its cell tent or the next), so
    buckets three apart never write the same memory: the buckets are done in three passes
    ``b = 0, 3, 6, ...``, ``b = 1, 4, ...``, ``b = 2, 5, ...``, each in parallel. The order in which
    any grid value receives its contributions is fixed (pass, bucket, working order), whatever the
    number of threads.
    """
    cell[:] = 0.0
    facex[:] = 0.0
    facey[:] = 0.0
    nb = start.shape[0] - 1
    for phase in range(3):
        nq = (nb - phase + 2) // 3
        for q in prange(nq):
            _scatter_bucket(phase + 3 * q, pos, vel, area, dx, dy, order, start, cell, facex, facey)


@njit(cache=True, error_model="numpy")
def _scatter_deposit_ser(pos, vel, area, dx, dy, order, start, cell, facex, facey):
    """Serial twin of :func:`_scatter_deposit_par` (same passes, same summation order)."""
    cell[:] = 0.0
    facex[:] = 0.0
    facey[:] = 0.0
    nb = start.shape[0] - 1
    for phase in range(3):
        nq = (nb - phase + 2) // 3
        for q in range(nq):
            _scatter_bucket(phase + 3 * q, pos, vel, area, dx, dy, order, start, cell, facex, facey)


def _scatter_deposit(pos, vel, area, dx, dy, order, start, cell, facex, facey):
    kernel = _scatter_deposit_par if use_parallel(area.shape[0]) else _scatter_deposit_ser
    kernel(pos, vel, area, dx, dy, order, start, cell, facex, facey)


@njit(cache=True, error_model="numpy")
def _finish_deposit(cell_area, cell, facex, facey, rho_s2d, ux, uy, uxf, uyf):
    ny, nx, _ = cell.shape
    for j in range(ny):
        for i in range(nx):
            a = cell[j, i, 0]
            rho_s2d[j, i] = a / cell_area
            if a > 0.0:
                ux[j, i] = cell[j, i, 1] / a
                uy[j, i] = cell[j, i, 2] / a
            else:
                ux[j, i] = 0.0
                uy[j, i] = 0.0
    for j in range(ny):
        for i in range(nx + 1):
            a = facex[j, i, 0]
            uxf[j, i] = facex[j, i, 1] / a if (a > 0.0 and 0 < i < nx) else 0.0
    for j in range(ny + 1):
        for i in range(nx):
            a = facey[j, i, 0]
            uyf[j, i] = facey[j, i, 1] / a if (a > 0.0 and 0 < j < ny) else 0.0


class _DepositWorkspace:
    """Reusable per-grain and per-bucket scratch arrays for :func:`deposit`."""

    def __init__(self) -> None:
        self.n = -1
        self.shape = (-1, -1)

    def ensure(self, n: int, nx: int, ny: int) -> None:
        if n != self.n:
            self.row = np.empty(n, np.int64)
            self.order = np.empty(n, np.int64)
            self.area = np.empty(n, np.float64)
            self.n = n
        if (ny, nx) != self.shape:
            self.start = np.empty(ny + 2, np.int64)
            self.cell = np.empty((ny, nx, 3))
            self.facex = np.empty((ny, nx + 1, 2))
            self.facey = np.empty((ny + 1, nx, 2))
            self.shape = (ny, nx)


def deposit(
    grid: Grid,
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    rho_s2d: np.ndarray,
    ux: np.ndarray,
    uy: np.ndarray,
    ux_face: np.ndarray | None = None,
    uy_face: np.ndarray | None = None,
    *,
    workspace: _DepositWorkspace | None = None,
) -> None:
    """Deposit grains on the grid with the CIC kernel (Sec. III A, last paragraphs).

    Parameters
    ----------
    grid : the fluid grid
    pos : (n, 2) grain centres [m]
    vel : (n, 2) grain velocities [m/s]
    radius : (n,) disk radii a [m]
    rho_s2d : (ny, nx) out, 2D solid area fraction ``sum_p w_p pi a_p^2 / (dx dy)`` [-]
    ux, uy : (ny, nx) out, solid-weighted mean grain velocity at the cell centres
        ``sum_p w_p pi a_p^2 v_p / sum_p w_p pi a_p^2`` [m/s]; 0 in cells no grain reaches
    ux_face : (ny, nx + 1) optional out, the same for v_x on the tents of the vertical faces
        (x = i dx); 0 on the walls and where no grain reaches [m/s]
    uy_face : (ny + 1, nx) optional out, v_y on the horizontal faces (y = j dy) [m/s]
    workspace : optional reusable scratch space (a ``_DepositWorkspace``)

    The total deposited area is ``sum_p pi a_p^2`` and the total solid momentum on the cell grid
    ``sum_ij rho_s2d u dx dy = sum_p pi a_p^2 v_p`` (both to rounding).
    """
    ws = workspace if workspace is not None else _DepositWorkspace()
    n = radius.shape[0]
    nx, ny = grid.nx, grid.ny
    ws.ensure(n, nx, ny)
    if ux_face is None:
        ux_face = np.empty((ny, nx + 1))
    if uy_face is None:
        uy_face = np.empty((ny + 1, nx))
    _bucket(pos, radius, grid.dx, grid.dy, nx, ny, ws.row, ws.area, ws.order, ws.start)
    _scatter_deposit(
        pos, vel, ws.area, grid.dx, grid.dy, ws.order, ws.start, ws.cell, ws.facex, ws.facey
    )
    _finish_deposit(grid.cell_area, ws.cell, ws.facex, ws.facey, rho_s2d, ux, uy, ux_face, uy_face)


# --------------------------------------------------------------------------------------------
# Interpolation
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always", error_model="numpy")
def _interpolate_one(p, stack, pos, dx, dy, out):
    ny, nx, nf = stack.shape
    i0, fx = _stencil_1d(pos[p, 0], dx, nx)
    j0, fy = _stencil_1d(pos[p, 1], dy, ny)
    for k in range(nf):
        out[p, k] = 0.0
    for jj in range(2):
        j = min(max(j0 + jj, 0), ny - 1)
        wy = (1.0 - fy) if jj == 0 else fy
        for ii in range(2):
            i = min(max(i0 + ii, 0), nx - 1)
            w = wy * ((1.0 - fx) if ii == 0 else fx)
            for k in range(nf):
                out[p, k] += w * stack[j, i, k]


@njit(cache=True, parallel=True, error_model="numpy")
def _interpolate_par(stack, pos, dx, dy, out):
    for p in prange(pos.shape[0]):
        _interpolate_one(p, stack, pos, dx, dy, out)


@njit(cache=True, error_model="numpy")
def _interpolate_ser(stack, pos, dx, dy, out):
    for p in range(pos.shape[0]):
        _interpolate_one(p, stack, pos, dx, dy, out)


@njit(cache=True, inline="always", error_model="numpy")
def _interp_xface(f, x, y, dx, dy):
    """Value at (x, y) of a field on the vertical faces, ``f`` (ny, nx + 1)."""
    ny = f.shape[0]
    nx = f.shape[1] - 1
    k0, gx = _stencil_face(x, dx, nx)
    j0, fy = _stencil_1d(y, dy, ny)
    ja = max(j0, 0)
    jb = min(j0 + 1, ny - 1)
    return (1.0 - fy) * ((1.0 - gx) * f[ja, k0] + gx * f[ja, k0 + 1]) + fy * (
        (1.0 - gx) * f[jb, k0] + gx * f[jb, k0 + 1]
    )


@njit(cache=True, inline="always", error_model="numpy")
def _interp_yface(f, x, y, dx, dy):
    """Value at (x, y) of a field on the horizontal faces, ``f`` (ny + 1, nx)."""
    ny = f.shape[0] - 1
    nx = f.shape[1]
    i0, fx = _stencil_1d(x, dx, nx)
    l0, gy = _stencil_face(y, dy, ny)
    ia = max(i0, 0)
    ib = min(i0 + 1, nx - 1)
    return (1.0 - gy) * ((1.0 - fx) * f[l0, ia] + fx * f[l0, ib]) + gy * (
        (1.0 - fx) * f[l0 + 1, ia] + fx * f[l0 + 1, ib]
    )


@njit(cache=True, error_model="numpy")
def _interpolate_faces_kernel(fxf, fyf, pos, dx, dy, out):
    for p in range(pos.shape[0]):
        out[p, 0] = _interp_xface(fxf, pos[p, 0], pos[p, 1], dx, dy)
        out[p, 1] = _interp_yface(fyf, pos[p, 0], pos[p, 1], dx, dy)


def interpolate(grid: Grid, stack: np.ndarray, pos: np.ndarray, out: np.ndarray) -> None:
    """Interpolate cell-centred grid fields to grain positions with the deposition (CIC) kernel.

    Parameters
    ----------
    grid : the fluid grid
    stack : (ny, nx, nf) grid fields stacked on the last axis (any units)
    pos : (n, 2) grain centres [m]
    out : (n, nf) out, the fields at the grains (same units)

    Ghost cells beyond the walls carry the wall cell's value (the mirror of :func:`deposit`).
    """
    if stack.ndim != 3 or stack.shape[0] != grid.ny or stack.shape[1] != grid.nx:
        raise ValueError(f"stack must have shape ({grid.ny}, {grid.nx}, nf), got {stack.shape}")
    if use_parallel(pos.shape[0]):
        _interpolate_par(stack, pos, grid.dx, grid.dy, out)
    else:
        _interpolate_ser(stack, pos, grid.dx, grid.dy, out)


def interpolate_faces(
    grid: Grid, fx: np.ndarray, fy: np.ndarray, pos: np.ndarray, out: np.ndarray
) -> None:
    """Interpolate a face vector field (``fx`` (ny, nx+1), ``fy`` (ny+1, nx)) to the grains with
    the face tents of :func:`deposit` (``out`` (n, 2))."""
    _interpolate_faces_kernel(fx, fy, pos, grid.dx, grid.dy, out)


def cic_weight_sums(grid: Grid, pos: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``sum_p w_pij values_p`` on the cell grid (``(ny, nx)``): the transpose of
    :func:`interpolate`."""
    n = pos.shape[0]
    ws = _DepositWorkspace()
    ws.ensure(n, grid.nx, grid.ny)
    _bucket(
        pos, np.zeros(n), grid.dx, grid.dy, grid.nx, grid.ny, ws.row, ws.area, ws.order, ws.start
    )
    ws.area[:] = np.ascontiguousarray(values, dtype=np.float64)
    _scatter_deposit(
        pos,
        np.zeros((n, 2)),
        ws.area,
        grid.dx,
        grid.dy,
        ws.order,
        ws.start,
        ws.cell,
        ws.facex,
        ws.facey,
    )
    return ws.cell[:, :, 0].copy()
