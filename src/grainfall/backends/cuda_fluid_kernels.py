"""The device kernels of the fluid update and the device versions of the fluid's law bodies.

Every per-grain, per-cell and per-face body of the CPU fluid (:mod:`grainfall.fluid.cic`,
``.permeability``, ``.incompressible``, ``.compressible``, ``.forces``) is a plain Python function
``*_py``; the CPU wraps it with ``njit(inline="always")`` under its old name, and
:func:`fluid_device_laws` compiles the same code object with ``cuda.jit(device=True)``, re-binding
only the names by which the bodies call each other and the builtin ``min``/``max`` (``_device``
of :mod:`grainfall.backends.cuda_kernels`, as for the grain engine's bodies). The kernels below
are loop skeletons around those bodies (one thread per grain, per bucket, per row, or per grid
point ``(j, i)`` of the ``(ny + 1, nx + 1)`` launch that covers the cells, the vertical and the
horizontal faces), compiled by :func:`fluid_kernels`. Used by
:class:`grainfall.backends.cuda_fluid.CudaFluidModel`; see docs/gpu.md, "The fluid on the
device". Importing this module does not import ``numba.cuda``.

Equation numbers: Niebling et al., PRE 82, 011301 (2010).
"""

from __future__ import annotations

import functools
import math
import types
from typing import Any

from grainfall.backends.cuda_kernels import _device, _minmax, _rebound, import_cuda

__all__ = ["fluid_device_laws", "fluid_kernels"]


@functools.cache
def fluid_device_laws() -> types.SimpleNamespace:
    """The fluid's law bodies as CUDA device functions (same code objects as the CPU's)."""
    from grainfall.fluid import cic, compressible, forces, incompressible, permeability

    dev = _device
    ct = dev(cic._cell_tent_py)
    tw = dev(cic._tent_weights_py)
    bc = dev(cic._box_coordinate_py)
    ft = dev(cic._face_tent_py)
    gcl = dev(cic._grain_cells_py, _cell_tent=ct, _box_coordinate=bc)
    ga = dev(cic._gather_py, _tent_weights=tw)
    tents = {"_face_tent": ft, "_cell_tent": ct, "_box_coordinate": bc}
    ixf = dev(cic._interp_xface_py, **tents)
    iyf = dev(cic._interp_yface_py, **tents)
    hm = dev(incompressible._harmonic_mean_py)
    of = dev(incompressible._outflow_py)
    ck = dev(permeability._ck_py)
    return types.SimpleNamespace(
        bucket_grain=dev(cic._bucket_grain_py, _box_coordinate=bc),
        grain_cells=gcl,
        face_tent=ft,
        tent_add=dev(_tent_add_py, _tent_weights=tw, _node_add=dev(_node_add_py)),
        scatter_bucket=dev(
            cic._scatter_bucket_py, _grain_cells=gcl, _face_tent=ft, _tent_weights=tw
        ),
        finish_cell=dev(cic._finish_cell_py),
        finish_face=dev(cic._finish_face_py),
        kappa_cell=dev(permeability._kappa_cell_py, _ck=ck),
        tx_face=dev(incompressible._tx_face_py, harmonic_mean=hm),
        ty_face=dev(incompressible._ty_face_py, harmonic_mean=hm),
        flux_xface=dev(incompressible._flux_xface_py),
        flux_yface=dev(incompressible._flux_yface_py),
        grad_xface=dev(incompressible._grad_xface_py),
        grad_yface=dev(incompressible._grad_yface_py),
        outflow=of,
        cell_gradient=dev(incompressible._cell_gradient_py),
        gas_tx=dev(compressible._gas_tx_py, harmonic_mean=hm),
        gas_ty=dev(compressible._gas_ty_py, harmonic_mean=hm),
        gas_cell=dev(compressible._gas_cell_py, _outflow=of),
        advection_limit=dev(compressible._advection_limit_py),
        darcy_cell=dev(forces._darcy_cell_py),
        grain_force_one=dev(
            forces._grain_force_one_py,
            _grain_cells=gcl,
            _gather=ga,
            _interp_xface=ixf,
            _interp_yface=iyf,
        ),
    )


# ---------------------------------------------------------------------------------------------
# kernels: plain functions, compiled by fluid_kernels() with these globals bound (the simulator
# swaps ``cuda`` in a function's globals, so they are globals, not closure variables)
cuda: Any = None
# the device laws (fluid_device_laws()), one global each: _d_<name> is the law <name>
_d_advection_limit: Any = None
_d_bucket_grain: Any = None
_d_cell_gradient: Any = None
_d_darcy_cell: Any = None
_d_finish_cell: Any = None
_d_face_tent: Any = None
_d_finish_face: Any = None
_d_flux_xface: Any = None
_d_flux_yface: Any = None
_d_gas_cell: Any = None
_d_gas_tx: Any = None
_d_gas_ty: Any = None
_d_grain_cells: Any = None
_d_grad_xface: Any = None
_d_grad_yface: Any = None
_d_grain_force_one: Any = None
_d_kappa_cell: Any = None
_d_outflow: Any = None
_d_scatter_bucket: Any = None
_d_tent_add: Any = None
_d_tx_face: Any = None
_d_ty_face: Any = None


# -- deposition (Sec. III A): the CPU's stable counting sort by row and its three passes -------
def _k_bucket_count(pos, radius, dy, row, area, counts, chunk):
    """Chunk ``c`` of ``chunk`` grains: each grain's bucket and disk area (the CPU's body) and
    the chunk's count per bucket, ``counts[c, b]``."""
    c = cuda.grid(1)
    if c >= counts.shape[0]:
        return
    nb = counts.shape[1]
    for b in range(nb):
        counts[c, b] = 0
    ny = nb - 1
    lo = c * chunk
    hi = min(lo + chunk, pos.shape[0])
    for p in range(lo, hi):
        b = _d_bucket_grain(p, pos, radius, dy, ny, row, area)
        counts[c, b] += 1


def _k_bucket_scan(counts, total):
    """Bucket ``b``: ``counts[:, b]`` becomes the exclusive prefix over the chunks (the place of
    each chunk's first grain inside the bucket), ``total[b]`` the bucket's size."""
    b = cuda.grid(1)
    if b >= counts.shape[1]:
        return
    run = 0
    for c in range(counts.shape[0]):
        v = counts[c, b]
        counts[c, b] = run
        run += v
    total[b] = run


def _k_bucket_start(total, start):
    """One thread: ``start`` = exclusive prefix of the bucket sizes (the CPU's ``start``)."""
    if cuda.grid(1) != 0:
        return
    run = 0
    for b in range(total.shape[0]):
        start[b] = run
        run += total[b]
    start[total.shape[0]] = run


def _k_bucket_place(row, counts, start, order, chunk):
    """Chunk ``c`` writes its grains, in index order, after those of the chunks before it:
    ``order`` is the CPU's stable counting sort by bucket."""
    c = cuda.grid(1)
    if c >= counts.shape[0]:
        return
    lo = c * chunk
    hi = min(lo + chunk, row.shape[0])
    for p in range(lo, hi):
        b = row[p]
        order[start[b] + counts[c, b]] = p
        counts[c, b] += 1


def _k_zero(a):
    """``a[:] = 0`` of a flat array."""
    k = cuda.grid(1)
    if k < a.shape[0]:
        a[k] = 0.0


def _k_scatter(phase, pos, vel, area, dx, dy, order, start, cell, facex, facey):
    """One thread per bucket ``phase + 3 q`` of one of the CPU's three passes (no races)."""
    b = phase + 3 * cuda.grid(1)
    if b < start.shape[0] - 1:
        _d_scatter_bucket(b, pos, vel, area, dx, dy, order, start, cell, facex, facey)


def _node_add_py(w_node, a, u, v, s0, s1, s2):
    """One tent node's contribution, with the arithmetic of the CPU's scatter (``w = w_node a``;
    ``s0 += w``, ``s1 += w u``, ``s2 += w v``): the new ``s0, s1, s2``."""
    w = w_node * a
    return s0 + w, s1 + w * u, s2 + w * v


def _tent_add_py(j, i, ra, rb, ca, cb, fx, fy, a, u, v, s0, s1, s2):
    """The contributions of one grain to the grid value ``(j, i)`` of one of the deposit's grids,
    in the order and with the arithmetic of :func:`grainfall.fluid.cic._scatter_bucket_py`: the
    tent nodes ``(ra, ca), (ra, cb), (rb, ca), (rb, cb)`` with the weights ``_tent_weights(fx,
    fy)``, each node that IS ``(j, i)`` adding ``w = w_node a`` to ``s0``, ``w u`` to ``s1`` and
    ``w v`` to ``s2`` (a folded node, ``ra == rb`` or ``ca == cb``, adds twice, as on the CPU;
    zero weights are added, as on the CPU). Returns the new ``s0, s1, s2``."""
    w00, w01, w10, w11 = _tent_weights(fx, fy)  # noqa: F821 - re-bound (fluid_device_laws)
    if ra == j:
        if ca == i:
            s0, s1, s2 = _node_add(w00, a, u, v, s0, s1, s2)  # noqa: F821 - re-bound
        if cb == i:
            s0, s1, s2 = _node_add(w01, a, u, v, s0, s1, s2)  # noqa: F821
    if rb == j:
        if ca == i:
            s0, s1, s2 = _node_add(w10, a, u, v, s0, s1, s2)  # noqa: F821
        if cb == i:
            s0, s1, s2 = _node_add(w11, a, u, v, s0, s1, s2)  # noqa: F821
    return s0, s1, s2


def _k_tents(pos, vel, area, dx, dy, nx, ny, order, tint, tflt):
    """Place ``k`` of the bucket order (grain ``p = order[k]``): the grain's tents from the CPU's
    bodies, ``tint[k] = ia, ib, ja, jb, k0, l0, lo, hi`` (``lo..hi``: every column it touches on
    the three grids) and ``tflt[k] = fx, fy, gx, gy, a, vx, vy``, for :func:`_k_gather`."""
    k = cuda.grid(1)
    if k >= order.shape[0]:
        return
    p = order[k]
    x = pos[p, 0]
    y = pos[p, 1]
    ia, ib, ja, jb, fx, fy = _d_grain_cells(x, y, dx, dy, nx, ny)
    k0, gx = _d_face_tent(x, dx, nx)
    l0, gy = _d_face_tent(y, dy, ny)
    tint[k, 0] = ia
    tint[k, 1] = ib
    tint[k, 2] = ja
    tint[k, 3] = jb
    tint[k, 4] = k0
    tint[k, 5] = l0
    tint[k, 6] = min(ia, k0)
    tint[k, 7] = max(ib, k0 + 1)
    tflt[k, 0] = fx
    tflt[k, 1] = fy
    tflt[k, 2] = gx
    tflt[k, 3] = gy
    tflt[k, 4] = area[p]
    tflt[k, 5] = vel[p, 0]
    tflt[k, 6] = vel[p, 1]


def _k_gather(start, tint, tflt, cell, facex, facey):
    """Grid point ``(j, i)``: the sums of the cell ``(j, i)`` (3 components), the x-face ``(j,
    i)`` and the y-face ``(j, i)`` (2 each), each from 0.0 in the order of the CPU's three scatter
    passes (cic._scatter_deposit): bucket ``b`` reaches cell and x-face rows ``b - 1, b`` and
    y-face rows ``b - 1 .. b + 1``, so row ``j`` is reached only by the buckets ``j - 1, j, j + 1``,
    one per pass (``b % 3 == phase``); within a bucket the grains in its order, each adding
    exactly the CPU's contributions to this point (:func:`_tent_add_py`)."""
    i, j = cuda.grid(2)
    ny, nx, _ = cell.shape
    if j > ny or i > nx:
        return
    c0 = c1 = c2 = 0.0
    x0 = x1 = 0.0
    y0 = y1 = 0.0
    r = (j + 2) % 3  # (j - 1) mod 3
    for phase in range(3):
        b = j - 1 + (phase - r + 3) % 3  # the one of j - 1, j, j + 1 in this pass
        if b < 0 or b > ny:
            continue
        for k in range(start[b], start[b + 1]):
            if i < tint[k, 6] or i > tint[k, 7]:
                continue  # no tent of this grain reaches column i
            ia = tint[k, 0]
            ib = tint[k, 1]
            ja = tint[k, 2]
            jb = tint[k, 3]
            fx = tflt[k, 0]
            fy = tflt[k, 1]
            a = tflt[k, 4]
            vx = tflt[k, 5]
            vy = tflt[k, 6]
            if j < ny and i < nx:
                c0, c1, c2 = _d_tent_add(j, i, ja, jb, ia, ib, fx, fy, a, vx, vy, c0, c1, c2)
            if j < ny:
                k0 = tint[k, 4]
                x0, x1, _ = _d_tent_add(
                    j, i, ja, jb, k0, k0 + 1, tflt[k, 2], fy, a, vx, vx, x0, x1, 0.0
                )
            if i < nx:
                l0 = tint[k, 5]
                y0, y1, _ = _d_tent_add(
                    j, i, l0, l0 + 1, ia, ib, fx, tflt[k, 3], a, vy, vy, y0, y1, 0.0
                )
    if j < ny and i < nx:
        cell[j, i, 0] = c0
        cell[j, i, 1] = c1
        cell[j, i, 2] = c2
    if j < ny:
        facex[j, i, 0] = x0
        facex[j, i, 1] = x1
    if i < nx:
        facey[j, i, 0] = y0
        facey[j, i, 1] = y1


def _k_finish(cell_area, cell, facex, facey, rho_s2d, ux, uy, uxf, uyf):
    """rho_s2d, the cell and the face grain velocities from the sums (cic._finish_deposit)."""
    i, j = cuda.grid(2)
    ny, nx = rho_s2d.shape
    if j < ny and i < nx:
        _d_finish_cell(j, i, cell_area, cell, rho_s2d, ux, uy)
    if j < ny and i <= nx:
        _d_finish_face(j, i, facex, uxf, 0 < i < nx)
    if j <= ny and i < nx:
        _d_finish_face(j, i, facey, uyf, 0 < j < ny)


# -- permeability (Eq. 9), face fluxes, Eq. (21) ---------------------------------------------
def _k_kappa(rho_s2d, a, K, cutoff, mu, kappa, phi, k_over_mu):
    i, j = cuda.grid(2)
    if j < rho_s2d.shape[0] and i < rho_s2d.shape[1]:
        _d_kappa_cell(j, i, rho_s2d, a, K, cutoff, mu, kappa, phi, k_over_mu)


def _k_flux(uxf, uyf, dx, dy, fx, fy):
    i, j = cuda.grid(2)
    ny = uxf.shape[0]
    nx = uyf.shape[1]
    if j < ny and i <= nx:
        fx[j, i] = _d_flux_xface(j, i, uxf, dy)
    if j <= ny and i < nx:
        fy[j, i] = _d_flux_yface(j, i, uyf, dx)


def _k_trans(k_over_mu, gx, gy, tx, ty):
    i, j = cuda.grid(2)
    ny, nx = k_over_mu.shape
    if j < ny and i <= nx:
        tx[j, i] = _d_tx_face(j, i, k_over_mu, gx)
    if j <= ny and i < nx:
        ty[j, i] = _d_ty_face(j, i, k_over_mu, gy)


def _k_rhs(fx, fy, b):
    """``b = -(net grain outflow)`` per cell (before the projection on zero mean)."""
    i, j = cuda.grid(2)
    if j < b.shape[0] and i < b.shape[1]:
        b[j, i] = -_d_outflow(j, i, fx, fy)


def _k_rhs_mean(b, out):
    """One thread: the mean of ``b`` summed in the CPU's (row-major, serial) order."""
    if cuda.grid(1) != 0:
        return
    ny, nx = b.shape
    s = 0.0
    for j in range(ny):
        for i in range(nx):
            s += b[j, i]
    s /= nx * ny
    out[0] = s


def _k_sub(b, s):
    i, j = cuda.grid(2)
    if j < b.shape[0] and i < b.shape[1]:
        b[j, i] -= s[0]


# -- gas, Eq. (14) --------------------------------------------------------------------------
def _k_gas_faces(P, k_over_mu, gx, gy, tx, ty):
    i, j = cuda.grid(2)
    ny, nx = P.shape
    if j < ny and i <= nx:
        tx[j, i] = _d_gas_tx(j, i, P, k_over_mu, gx)
    if j <= ny and i < nx:
        ty[j, i] = _d_gas_ty(j, i, P, k_over_mu, gy)


def _k_gas_cells(P, phi, ux, uy, fx, fy, V, dt, tx, ty, m, b, dpdx, dpdy):
    i, j = cuda.grid(2)
    if j < P.shape[0] and i < P.shape[1]:
        _d_gas_cell(j, i, P, phi, ux, uy, fx, fy, V, dt, tx, ty, m, b, dpdx, dpdy)


def _k_add(P, delta):
    i, j = cuda.grid(2)
    if j < P.shape[0] and i < P.shape[1]:
        P[j, i] += delta[j, i]


def _k_advection_rows(P, phi, k_over_mu, ux, uy, rows):
    """Row ``j``: the smallest ``2 D / |u|^2`` [s] of the row (inf if u = 0 everywhere)."""
    j = cuda.grid(1)
    if j >= P.shape[0]:
        return
    lim = math.inf
    for i in range(P.shape[1]):
        v = _d_advection_limit(j, i, P, phi, k_over_mu, ux, uy)
        if v < lim:
            lim = v
    rows[j] = lim


def _k_min_rows(P, rows):
    """Row ``j``: ``min P[j, :]``, NaN if the row has a NaN (as ``numpy.min``)."""
    j = cuda.grid(1)
    if j >= P.shape[0]:
        return
    m = P[j, 0]
    for i in range(1, P.shape[1]):
        v = P[j, i]
        if m == m and (v != v or v < m):
            m = v
    rows[j] = m


def _k_min_final(rows, out, k):
    """One thread: ``out[k] = min(rows)`` (NaN sticks). A min is exact in any order."""
    if cuda.grid(1) != 0:
        return
    m = rows[0]
    for j in range(1, rows.shape[0]):
        v = rows[j]
        if m == m and (v != v or v < m):
            m = v
    out[k] = m


# -- gradients, Darcy velocity (Eq. 12), grain forces (Eq. 25) --------------------------------
def _k_face_grad(P, dx, dy, gpx, gpy):
    i, j = cuda.grid(2)
    ny, nx = P.shape
    if j < ny and i <= nx:
        gpx[j, i] = _d_grad_xface(j, i, P, dx)
    if j <= ny and i < nx:
        gpy[j, i] = _d_grad_yface(j, i, P, dy)


def _k_cell_grad(P, dx, dy, dpdx, dpdy):
    i, j = cuda.grid(2)
    if j < P.shape[0] and i < P.shape[1]:
        _d_cell_gradient(j, i, P, dx, dy, dpdx, dpdy)


def _k_darcy(ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d):
    i, j = cuda.grid(2)
    if j < ux.shape[0] and i < ux.shape[1]:
        _d_darcy_cell(j, i, ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d)


def _k_grain_forces(
    stack, gpx, gpy, pos, radius, dx, dy, h, mu, rho_f, sw_p, sw_s, sw_a, paper, f, am, gp
):
    p = cuda.grid(1)
    if p < pos.shape[0]:
        _d_grain_force_one(
            p, stack, gpx, gpy, pos, radius, dx, dy, h, mu, rho_f, sw_p, sw_s, sw_a, paper,
            f, am, gp,
        )  # fmt: skip


def _k_zero_grains(f, am, gp):
    p = cuda.grid(1)
    if p < am.shape[0]:
        f[p, 0] = 0.0
        f[p, 1] = 0.0
        am[p] = 0.0
        gp[p, 0] = 0.0
        gp[p, 1] = 0.0


_KERNELS = (
    _k_bucket_count, _k_bucket_scan, _k_bucket_start, _k_bucket_place, _k_zero, _k_scatter,
    _k_tents, _k_gather, _k_finish, _k_kappa, _k_flux, _k_trans, _k_rhs, _k_rhs_mean, _k_sub,
    _k_gas_faces, _k_gas_cells, _k_add, _k_advection_rows, _k_min_rows, _k_min_final,
    _k_face_grad, _k_cell_grad, _k_darcy, _k_grain_forces, _k_zero_grains,
)  # fmt: skip


@functools.cache
def fluid_kernels() -> types.SimpleNamespace:
    """The fluid kernels compiled for this process's CUDA target (on first launch), by name
    without the ``_k_`` prefix."""
    cu = import_cuda()
    bind = {"cuda": cu, **_minmax()}
    bind.update({"_d_" + k: v for k, v in vars(fluid_device_laws()).items()})
    return types.SimpleNamespace(
        **{fn.__name__[3:]: cu.jit(_rebound(fn, _globals_only=True, **bind)) for fn in _KERNELS}
    )
