"""The Numba-CUDA kernels of :class:`grainfall.backends.cuda_multigrid.CudaMultigridSolver`.

Plain functions compiled by :func:`kernels` (docs/gpu.md, "Device pressure solver"): one thread
per cell doing the CPU's (:mod:`grainfall.fluid.multigrid`) arithmetic in the CPU's order. The
cell-wise steps of the V-cycle (half sweep, residual + restriction, injection) are device
functions shared by the per-level kernels of the fine levels and by ``bottom``, the one-block
kernel that runs the small levels of the V-cycle with ``cuda.syncthreads()`` between the phases
that separate launches separate on the fine levels: the same per-cell arithmetic in the same
order, so the V-cycle stays bitwise the CPU's. Importing this module does not import
``numba.cuda``.
"""

from __future__ import annotations

import functools
import math
import types
from typing import Any

from grainfall.backends.cuda_kernels import import_cuda
from grainfall.fluid.multigrid import _COARSEST_CELLS

__all__ = ["kernels"]

# control array (float64, written by the one-block check kernel) and the rows of the partial-sum
# array (one column per block of the finest level)
C_DONE, C_STATUS, C_ITS, C_REL, C_REL0, C_BNORM, C_RZ0, C_RZ1 = range(NCTL := 8)
P_PQ, P_RR, P_RZ, P_AUX, P_AUX2, P_BB = range(NPART := 6)

# ---------------------------------------------------------------------------------------------
# kernel bodies: plain functions, compiled by kernels() with these globals bound
cuda: Any = None  # numba.cuda
_T = 32  # threads per block, a power of two (compile-time size of the shared arrays)
_F64: Any = None  # numba.float64
_NCO = _COARSEST_CELLS  # largest coarsest level
_d_ax = _d_bsum = _d_store = _d_psum = _d_pval = _d_diag = None  # the device functions
_d_gs = _d_restrict = _d_inject = None


def _p_value(x, po, beta, first, k):
    """x[k] (``first``) or the new search direction ``x[k] + beta po[k]`` (x = z)."""
    return x[k] if first else x[k] + beta * po[k]


def _ax_cell(x, po, beta, first, m, tx, ty, nx, i, j, oc, ox, oy):
    """(A v)_(i, j) on the level at (oc, ox, oy) as ``_ax_row``; v = x or x + beta po."""
    c = oc + j * nx + i
    rtx = ox + j * (nx + 1)
    xc = _d_pval(x, po, beta, first, c)
    s = m[c] * xc
    t = tx[rtx + i]
    if t != 0.0:
        s += t * (xc - _d_pval(x, po, beta, first, c - 1))
    t = tx[rtx + i + 1]
    if t != 0.0:
        s += t * (xc - _d_pval(x, po, beta, first, c + 1))
    t = ty[oy + j * nx + i]
    if t != 0.0:
        s += t * (xc - _d_pval(x, po, beta, first, c - nx))
    t = ty[oy + (j + 1) * nx + i]
    if t != 0.0:
        s += t * (xc - _d_pval(x, po, beta, first, c + nx))
    return s


def _inv_diag(M, TX, TY, D, nx, i, j, oc, ox, oy):
    """D = 1 / diagonal of cell (i, j) (0 for a decoupled cell), as ``_build_levels``."""
    c = oc + j * nx + i
    rx = ox + j * (nx + 1) + i
    d = M[c] + TX[rx] + TX[rx + 1] + TY[oy + j * nx + i] + TY[oy + (j + 1) * nx + i]
    D[c] = 1.0 / d if d > 0.0 else 0.0


def _block_sum(sh, v):
    """Sum of ``v`` over the block (every thread): a fixed-order radix-8 tree in shared ``sh``."""
    t = cuda.threadIdx.x
    sh[t] = v
    cuda.syncthreads()
    size = _T
    while size > 1:
        h = (size + 7) // 8
        if t < h:
            v = sh[t]
            for k in range(t + h, size, h):
                v += sh[k]
            sh[t] = v
        cuda.syncthreads()
        size = h
    v = sh[0]
    cuda.syncthreads()
    return v


def _store(sh, part, row, v):
    """part[row, block] = the block's sum of ``v`` (every thread calls)."""
    v = _d_bsum(sh, v)
    if cuda.threadIdx.x == 0:
        part[row, cuda.blockIdx.x] = v


def _part_sum(sh, part, row):
    """Sum of the block partial sums ``part[row]`` (the same order in every block)."""
    v = 0.0
    for k in range(cuda.threadIdx.x, part.shape[1], _T):
        v += part[row, k]
    return _d_bsum(sh, v)


def _k_load(tx, ty, m, has_m, TX, TY, M, flag, epoch):
    """Finest level from the caller's fields, wall faces 0; ``flag[0] = epoch`` if an m != 0."""
    k = cuda.grid(1)
    ny, nx = tx.shape[0], tx.shape[1] - 1
    if k < ny * (nx + 1):
        i = k % (nx + 1)
        TX[k] = 0.0 if (i == 0 or i == nx) else tx[k // (nx + 1), i]
    if k < (ny + 1) * nx:
        j = k // nx
        TY[k] = 0.0 if (j == 0 or j == ny) else ty[j, k % nx]
    if k < nx * ny:
        v = m[k // nx, k % nx] if has_m else 0.0
        M[k] = v
        if v != 0.0:
            flag[0] = epoch  # every writer writes the same value


def _k_coarsen(TX, TY, M, D, scale, nxc, nyc, occ, oxc, oyc, nx, ny, oc, ox, oy):
    """Coarse cell C (level l + 1) from level l as ``_build_levels``; D of its children."""
    C = cuda.grid(1)
    if C >= nxc * nyc:
        return
    J, I = C // nxc, C % nxc
    j1, i1 = (ny if ny < 2 * J + 2 else 2 * J + 2), (nx if nx < 2 * I + 2 else 2 * I + 2)
    s = 0.0
    for j in range(2 * J, j1):
        for i in range(2 * I, i1):
            s += M[oc + j * nx + i]
            _d_diag(M, TX, TY, D, nx, i, j, oc, ox, oy)
    M[occ + C] = s
    base = oxc + J * (nxc + 1)
    s = 0.0
    for j in range(2 * J, j1):
        s += TX[ox + j * (nx + 1) + 2 * I]
    TX[base + I] = 0.0 if I == 0 else scale * s
    if I == nxc - 1:
        TX[base + nxc] = 0.0
    s = 0.0
    for i in range(2 * I, i1):
        s += TY[oy + (2 * J) * nx + i]
    TY[oyc + J * nxc + I] = 0.0 if J == 0 else scale * s
    if J == nyc - 1:
        TY[oyc + nyc * nxc + I] = 0.0


def _k_coarse_inverse(TX, TY, M, D, flag, epoch, Ainv, nx, ny, oc, ox, oy):
    """One block: D and the dense symmetric inverse of the coarsest level, as
    ``_coarse_inverse`` (inverse by in-place Gauss-Jordan, pivots on the diagonal)."""
    t = cuda.threadIdx.x
    n = nx * ny
    A = cuda.shared.array((_NCO, _NCO), _F64)
    f = cuda.shared.array(_NCO, _F64)
    for a in range(t, n, _T):
        j, i = a // nx, a % nx
        rx = ox + j * (nx + 1) + i
        ry = oy + j * nx + i
        _d_diag(M, TX, TY, D, nx, i, j, oc, ox, oy)
        for k in range(n):  # row a of the operator applied to the unit vector e_k
            xc = 1.0 if a == k else 0.0
            s = M[oc + a] * xc
            if i > 0:
                s += TX[rx] * (xc - (1.0 if a - 1 == k else 0.0))
            if i < nx - 1:
                s += TX[rx + 1] * (xc - (1.0 if a + 1 == k else 0.0))
            if j > 0:
                s += TY[ry] * (xc - (1.0 if a - nx == k else 0.0))
            if j < ny - 1:
                s += TY[ry + nx] * (xc - (1.0 if a + nx == k else 0.0))
            A[a, k] = s
    cuda.syncthreads()
    if flag[0] != epoch:  # singular: + mean(diag) 1 1^T / n (each thread sums the same way)
        s = 0.0
        for k in range(n):
            s += A[k, k]
        s /= n
        s = s if s > 0.0 else 1.0
        cuda.syncthreads()
        for a in range(t, n, _T):
            for b in range(n):
                A[a, b] += s / n
    for a in range(t, n, _T):
        if A[a, a] == 0.0:
            A[a, a] = 1.0
    cuda.syncthreads()
    for k in range(n):
        for a in range(t, n, _T):
            f[a] = A[a, k]
        cuda.syncthreads()
        for b in range(t, n, _T):
            A[k, b] = 1.0 / f[k] if b == k else A[k, b] / f[k]
        cuda.syncthreads()
        for a in range(t, n, _T):
            if a != k:
                for b in range(n):
                    A[a, b] = -f[a] * A[k, k] if b == k else A[a, b] - f[a] * A[k, b]
        cuda.syncthreads()
    for a in range(t, n, _T):
        for b in range(n):
            Ainv[a, b] = 0.5 * (A[a, b] + A[b, a])


def _gs_cell(x, b, TX, TY, D, colour, zero, nx, c, oc, ox, oy):
    """Cell c of a half sweep of the cells (i + j) % 2 == colour as ``_gs_row`` (``zero``: from
    x = 0, the other colour set to 0)."""
    j, i = c // nx, c % nx
    k = oc + c
    if (i + j) % 2 == colour:
        rtx = ox + j * (nx + 1)
        s = b[k]
        t = TX[rtx + i]
        if t != 0.0:
            s += t * (0.0 if zero else x[k - 1])
        t = TX[rtx + i + 1]
        if t != 0.0:
            s += t * (0.0 if zero else x[k + 1])
        t = TY[oy + j * nx + i]
        if t != 0.0:
            s += t * (0.0 if zero else x[k - nx])
        t = TY[oy + (j + 1) * nx + i]
        if t != 0.0:
            s += t * (0.0 if zero else x[k + nx])
        x[k] = s * D[k]  # D holds 1 / diagonal (0 for a decoupled cell)
    elif zero:
        x[k] = 0.0


def _restrict_cell(x, b, M, TX, TY, B, nxc, occ, C, nx, ny, oc, ox, oy):
    """Coarse cell C: B = sum of its children's residuals ``b - A x`` (from 0.0, row j then
    j + 1, i then i + 1: the order in which the CPU's loop reaches it)."""
    J, I = C // nxc, C % nxc
    s = 0.0  # (no builtin min/max in device code: Numba 0.68 cannot compile them for CUDA)
    for j in range(2 * J, ny if ny < 2 * J + 2 else 2 * J + 2):
        for i in range(2 * I, nx if nx < 2 * I + 2 else 2 * I + 2):
            s += b[oc + j * nx + i] - _d_ax(x, x, 0.0, True, M, TX, TY, nx, i, j, oc, ox, oy)
    B[occ + C] = s


def _inject_cell(x, X, occ, nxc, Ainv, mode, c, nx, oc):
    """Cell c: x += injection of X (mode 2) or of the coarsest ``Ainv X`` (1); x = ``Ainv X``
    (0, c a coarsest cell)."""
    a = (c // nx // 2) * nxc + (c % nx) // 2 if mode != 0 else c
    s = X[occ + a]
    if mode != 2:
        s = 0.0
        for k in range(Ainv.shape[0]):
            s += Ainv[a, k] * X[occ + k]
    x[oc + c] = s if mode == 0 else x[oc + c] + s


def _k_gs(x, b, TX, TY, D, colour, zero, pmode, r, part, row, ctl, nx, ny, oc, ox, oy):
    """Half sweep of the cells (i + j) % 2 == colour (``_gs_cell``); finest level: partial sums
    of x (pmode 1) or r.x (2) into ``part[row]``."""
    if ctl[C_DONE] != 0.0:
        return
    c = cuda.grid(1)
    v = 0.0
    if c < nx * ny:
        _d_gs(x, b, TX, TY, D, colour, zero, nx, c, oc, ox, oy)
        v = x[c] if pmode == 1 else r[c] * x[c] if pmode == 2 else 0.0
    if pmode != 0:
        sh = cuda.shared.array(_T, _F64)
        _d_store(sh, part, row, v)


def _k_restrict(x, b, M, TX, TY, B, nxc, nyc, occ, ctl, nx, ny, oc, ox, oy):
    """Coarse right-hand side B = sum of the children's residuals ``b - A x``."""
    C = cuda.grid(1)
    if ctl[C_DONE] != 0.0 or C >= nxc * nyc:
        return
    _d_restrict(x, b, M, TX, TY, B, nxc, occ, C, nx, ny, oc, ox, oy)


def _k_inject(x, X, occ, nxc, Ainv, mode, ctl, nx, ny, oc):
    """x += injection of X (mode 2) or of the coarsest ``Ainv X`` (1); x = ``Ainv X`` (0)."""
    c = cuda.grid(1)
    if ctl[C_DONE] != 0.0 or c >= nx * ny:
        return
    _d_inject(x, X, occ, nxc, Ainv, mode, c, nx, oc)


def _k_bottom(X, B, M, TX, TY, D, Ainv, lv, s0, nu, ctl):
    """One block: the V-cycle from level ``s0`` (B given, the fine levels' restriction) down to
    the coarsest and back (X of level s0 out), with the per-cell steps of the fine levels' launches
    in their order (descent: nu sweeps red->black, the first from x = 0, then residual +
    restriction; coarsest X = Ainv B; ascent: injection, nu sweeps black->red) and a
    ``syncthreads`` wherever those launches end. ``lv`` (L, 5): nx, ny, oc, ox, oy per level."""
    if ctl[C_DONE] != 0.0:  # the same for every thread (no syncthreads skipped by some)
        return
    t, nt, L = cuda.threadIdx.x, cuda.blockDim.x, lv.shape[0]
    for lev in range(s0, L - 1):
        nx, ny, oc, ox, oy = lv[lev, 0], lv[lev, 1], lv[lev, 2], lv[lev, 3], lv[lev, 4]
        if nu == 0:  # the zero start alone (colour 2: no cell of that colour)
            for c in range(t, nx * ny, nt):
                _d_gs(X, B, TX, TY, D, 2, True, nx, c, oc, ox, oy)
            cuda.syncthreads()
        for h in range(2 * nu):  # half sweeps: colour 0, 1, 0, 1, ...
            for c in range(t, nx * ny, nt):
                _d_gs(X, B, TX, TY, D, h % 2, h == 0, nx, c, oc, ox, oy)
            cuda.syncthreads()
        nxc, nyc, occ = lv[lev + 1, 0], lv[lev + 1, 1], lv[lev + 1, 2]
        for C in range(t, nxc * nyc, nt):
            _d_restrict(X, B, M, TX, TY, B, nxc, occ, C, nx, ny, oc, ox, oy)
        cuda.syncthreads()
    nx, oc = lv[L - 1, 0], lv[L - 1, 2]
    for c in range(t, nx * lv[L - 1, 1], nt):
        _d_inject(X, B, oc, nx, Ainv, 0, c, nx, oc)  # coarsest: X = Ainv B
    cuda.syncthreads()
    for lev in range(L - 2, s0 - 1, -1):
        nx, ny, oc, ox, oy = lv[lev, 0], lv[lev, 1], lv[lev, 2], lv[lev, 3], lv[lev, 4]
        for c in range(t, nx * ny, nt):
            _d_inject(X, X, lv[lev + 1, 2], lv[lev + 1, 0], Ainv, 2, c, nx, oc)
        cuda.syncthreads()
        for h in range(2 * nu):  # half sweeps: colour 1, 0, 1, 0, ...
            for c in range(t, nx * ny, nt):
                _d_gs(X, B, TX, TY, D, 1 - h % 2, False, nx, c, oc, ox, oy)
            cuda.syncthreads()


def _k_sums(a, w, part, row_in, row_out, mode, gate, ctl):
    """a -= mean(a) (``row_in`` >= 0: from its partial sums) or a = 0 (mode 0); partial sums of
    a (mode 1) or a.w (mode 2) into ``part[row_out]`` (if >= 0)."""
    if gate and ctl[C_DONE] != 0.0:
        return
    sh = cuda.shared.array(_T, _F64)
    mean = _d_psum(sh, part, row_in) / a.shape[0] if row_in >= 0 else 0.0
    c = cuda.grid(1)
    v = 0.0
    if c < a.shape[0]:
        a[c] = 0.0 if mode == 0 else a[c] - mean if row_in >= 0 else a[c]
        v = a[c] if mode == 1 else a[c] * w[c]
    if row_out >= 0:
        _d_store(sh, part, row_out, v)


def _k_resid(x, b, M, TX, TY, nx, ny, r, part, mode):
    """r = b - A x on the finest level; partial sums of r (mode 1, into P_AUX), r.r (mode 2,
    P_RR) or r.r and b.b (mode 3, P_AUX and P_AUX2)."""
    c = cuda.grid(1)
    v = w = 0.0
    if c < nx * ny:
        w = b[c]
        v = w - _d_ax(x, x, 0.0, True, M, TX, TY, nx, c % nx, c // nx, 0, 0, 0)
        r[c] = v
    sh = cuda.shared.array(_T, _F64)
    _d_store(sh, part, P_RR if mode == 2 else P_AUX, v if mode == 1 else v * v)
    if mode == 3:
        _d_store(sh, part, P_AUX2, w * w)


def _k_ap(z, po, pn, q, M, TX, TY, nx, ny, part, ctl, first, par):
    """p = z (first) or z + beta p (beta = rz / rz_prev, rz = r.z), q = A p, sums of p.q."""
    if ctl[C_DONE] != 0.0:
        return
    sh = cuda.shared.array(_T, _F64)
    rz = _d_psum(sh, part, P_RZ)
    beta = 0.0 if first else rz / ctl[C_RZ0 + 1 - par]
    c = cuda.grid(1)
    if c == 0:
        ctl[C_RZ0 + par] = rz
    v = 0.0
    if c < nx * ny:
        v = _d_pval(z, po, beta, first, c)
        pn[c] = v
        s = _d_ax(z, po, beta, first, M, TX, TY, nx, c % nx, c // nx, 0, 0, 0)
        q[c] = s
        v *= s
    _d_store(sh, part, P_PQ, v)


def _k_update(x, p, q, r, part, ctl, par):
    """alpha = rz / p.q, x += alpha p, r -= alpha q, partial sums of r.r (if p.q > 0 finite)."""
    if ctl[C_DONE] != 0.0:
        return
    sh = cuda.shared.array(_T, _F64)
    pq = _d_psum(sh, part, P_PQ)
    c = cuda.grid(1)
    v = 0.0
    if pq > 0.0 and not math.isinf(pq) and c < x.shape[0]:
        alpha = ctl[C_RZ0 + par] / pq
        x[c] += alpha * p[c]
        r[c] -= alpha * q[c]
        v = r[c] * r[c]
    _d_store(sh, part, P_RR, v)


def _k_check(part, ctl, tol, it):
    """One block: the tests of ``_pcg`` before the iterations (it = 0: ||b|| and the initial
    residual; clears the status of the previous solve) or after the update of iteration ``it``."""
    if it > 0 and ctl[C_DONE] != 0.0:
        return
    sh = cuda.shared.array(_T, _F64)
    pq = _d_psum(sh, part, P_PQ) if it > 0 else 1.0
    rr = _d_psum(sh, part, P_RR)
    bb = _d_psum(sh, part, P_BB) if it == 0 else 1.0
    if cuda.threadIdx.x != 0:
        return
    ok = pq > 0.0 and not math.isinf(pq)  # else diverged, with the previous residual
    if it == 0:
        ctl[C_BNORM] = math.sqrt(bb)
        ctl[C_REL0] = 0.0 if bb == 0.0 else math.sqrt(rr) / ctl[C_BNORM]
    if ok:
        ctl[C_REL] = ctl[C_REL0] if it == 0 else math.sqrt(rr) / ctl[C_BNORM]
    rel = ctl[C_REL]
    big = 1e8 * (1.0 if 1.0 > ctl[C_REL0] else ctl[C_REL0]) if it > 0 else math.inf  # max()
    bad = not ok or math.isnan(rel) or math.isinf(rel) or rel > big
    done = bad or rel <= tol or bb == 0.0
    ctl[C_DONE] = 1.0 if done else 0.0
    if done:
        ctl[C_STATUS] = 2.0 if bad else 0.0
        ctl[C_ITS] = it


_DEVICE = (
    ("_d_pval", _p_value), ("_d_ax", _ax_cell), ("_d_diag", _inv_diag), ("_d_bsum", _block_sum),
    ("_d_store", _store), ("_d_psum", _part_sum), ("_d_gs", _gs_cell),
    ("_d_restrict", _restrict_cell), ("_d_inject", _inject_cell),
)  # fmt: skip
_KERNELS = (
    _k_load, _k_coarsen, _k_coarse_inverse, _k_gs, _k_restrict, _k_inject,
    _k_sums, _k_resid, _k_ap, _k_update, _k_check, _k_bottom,
)  # fmt: skip


@functools.cache
def kernels(threads_per_block: int) -> types.SimpleNamespace:
    """The kernels for this process's CUDA target and block size (compiled at first launch). All
    bodies share one globals namespace: the simulator swaps ``cuda`` in a kernel's globals for
    the launch, so device functions need not swap theirs per call (racing between threads)."""
    cu = import_cuda()
    import numba

    glb = dict(globals(), cuda=cu, _T=int(threads_per_block), _F64=numba.float64)

    def bind(fn):
        return types.FunctionType(fn.__code__, glb, fn.__name__, fn.__defaults__)

    for name, fn in _DEVICE:
        glb[name] = cu.jit(device=True)(bind(fn))
    return types.SimpleNamespace(**{fn.__name__[3:]: cu.jit(bind(fn)) for fn in _KERNELS})
