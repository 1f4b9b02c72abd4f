"""The multigrid-preconditioned CG of :mod:`grainfall.fluid.multigrid` on a CUDA device.

:class:`CudaMultigridSolver` solves ``m_c x_c + sum_f T_f (x_c - x_nb) = b_c`` for the liquid
(Eq. 21: m = 0, the singular all-Neumann operator, x the pressure [Pa]) and the gas (Eq. 14:
``m = V (phi/dt + d+)`` [m^3/s], x the pressure increment [Pa]) on device arrays, with the CPU
solver's algorithm operation for operation (docs/gpu.md, "Device pressure solver"): one thread
per cell in the CPU's order of operations (a launch per colour half sweep, the residual fused
into the restriction, the coarsest ``Ainv B`` into the injection), so that under the CUDA
simulator coarse coefficients, inverse diagonals, ``b - A x`` and a V-cycle (given the same
coarse inverse) are bitwise the CPU's. The coarsest inverse is made on the device (Gauss-Jordan
by one block) and dot products are fixed-order tree reductions without atomics, reproducible run
to run: solves agree with the CPU's within the tolerance, not bitwise. CG scalars and the
convergence test stay on the device; the host reads a 64-byte status once per batch of
iterations (its only synchronisation), while kernels after convergence return at once.

Own Numba-CUDA kernels rather than CuPy: the CI has no GPU and runs the device code in Numba's
CUDA simulator, which CuPy cannot use, and the point is the CPU's floating-point operations in
the CPU's order, which library kernels do not promise. On hardware the kernels compile without
fused multiply-add contraction (as the grain engine's ``exact_fp``); not yet run on a GPU.
Importing this module does not import ``numba.cuda``.
"""

from __future__ import annotations

import functools
import math
import types
from typing import Any

import numpy as np

from grainfall.backends.cuda_kernels import _disable_fma_contraction, import_cuda
from grainfall.fluid.multigrid import _COARSEST_CELLS, SolveInfo, solve_error

__all__ = ["CudaMultigridSolver", "kernels"]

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


def _k_gs(x, b, TX, TY, D, colour, zero, pmode, r, part, row, ctl, nx, ny, oc, ox, oy):
    """Half sweep of the cells (i + j) % 2 == colour as ``_gs_row`` (``zero``: from x = 0);
    finest level: partial sums of x (pmode 1) or r.x (2) into ``part[row]``."""
    if ctl[C_DONE] != 0.0:
        return
    c = cuda.grid(1)
    v = 0.0
    if c < nx * ny:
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
        v = x[c] if pmode == 1 else r[c] * x[c] if pmode == 2 else 0.0
    if pmode != 0:
        sh = cuda.shared.array(_T, _F64)
        _d_store(sh, part, row, v)


def _k_restrict(x, b, M, TX, TY, B, nxc, nyc, occ, ctl, nx, ny, oc, ox, oy):
    """Coarse right-hand side B = sum of the children's residuals ``b - A x``."""
    C = cuda.grid(1)
    if ctl[C_DONE] != 0.0 or C >= nxc * nyc:
        return
    J, I = C // nxc, C % nxc
    s = 0.0  # (no builtin min/max in device code: Numba 0.68 cannot compile them for CUDA)
    for j in range(2 * J, ny if ny < 2 * J + 2 else 2 * J + 2):
        for i in range(2 * I, nx if nx < 2 * I + 2 else 2 * I + 2):
            s += b[oc + j * nx + i] - _d_ax(x, x, 0.0, True, M, TX, TY, nx, i, j, oc, ox, oy)
    B[occ + C] = s


def _k_inject(x, X, occ, nxc, Ainv, mode, ctl, nx, ny, oc):
    """x += injection of X (mode 2) or of the coarsest ``Ainv X`` (1); x = ``Ainv X`` (0)."""
    c = cuda.grid(1)
    if ctl[C_DONE] != 0.0 or c >= nx * ny:
        return
    a = (c // nx // 2) * nxc + (c % nx) // 2 if mode != 0 else c
    s = X[occ + a]
    if mode != 2:
        s = 0.0
        for k in range(Ainv.shape[0]):
            s += Ainv[a, k] * X[occ + k]
    x[oc + c] = s if mode == 0 else x[oc + c] + s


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
    ("_d_store", _store), ("_d_psum", _part_sum),
)  # fmt: skip
_KERNELS = (
    _k_load, _k_coarsen, _k_coarse_inverse, _k_gs, _k_restrict, _k_inject,
    _k_sums, _k_resid, _k_ap, _k_update, _k_check,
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


# ---------------------------------------------------------------------------------------------
class CudaMultigridSolver:
    """The device twin of :class:`~grainfall.fluid.multigrid.MultigridSolver` (``nx, ny``, ``nu``,
    ``coarse_scale`` as there; ``threads_per_block`` a power of two, default 128, 32 under the
    simulator). ``check_interval``: iterations between status reads after the first batch."""

    def __init__(
        self, nx: int, ny: int, nu: int = 2, coarse_scale: float = 0.5, *,
        threads_per_block: int | None = None,
    ) -> None:  # fmt: skip
        import numba

        self._cuda = cuda = import_cuda()
        self.simulator = bool(numba.config.ENABLE_CUDASIM)
        self.tpb = T = int(threads_per_block or (32 if self.simulator else 128))
        if not 1 <= T <= 1024 or T & (T - 1):
            raise ValueError(f"threads_per_block must be a power of two <= 1024, not {T}")
        if not self.simulator:
            _disable_fma_contraction()  # round like the CPU build: no a*b + c contraction
        self._k = kernels(T)
        sizes = [(int(nx), int(ny))]
        while sizes[-1][0] * sizes[-1][1] > _COARSEST_CELLS:
            sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
        self.nx, self.ny, self.nu = int(nx), int(ny), int(nu)
        self.coarse_scale = float(coarse_scale)
        self.check_interval, self._sizes = 1, sizes
        cnt = [[a * b, b * (a + 1), (b + 1) * a] for a, b in sizes]  # cells, x faces, y faces
        cnt = [list(v) for v in zip(*cnt, strict=True)]
        off = [np.concatenate([[0], np.cumsum(v)[:-1]]).astype(int).tolist() for v in cnt]
        #: per level (nx, ny, oc, ox, oy): size and offsets into the flat level arrays
        self._lv = [(*sz, c, x, y) for sz, c, x, y in zip(sizes, *off, strict=True)]
        n, f8, dev = self.nx * self.ny, np.float64, cuda.device_array
        self.TX, self.TY = dev(sum(cnt[1]), f8), dev(sum(cnt[2]), f8)
        self.M, self.D, self.X, self.B = (dev(sum(cnt[0]), f8) for _ in range(4))
        self.Ainv = dev((cnt[0][-1], cnt[0][-1]), f8)
        self._nb = self._grid(n)
        self._part = cuda.to_device(np.zeros((NPART, self._nb)))
        self._ctl = cuda.to_device(np.zeros(NCTL))
        self._flag = cuda.to_device(np.zeros(1, np.int64))
        self._b, self._r, self._z, self._q, *self._p = (dev(n, f8) for _ in range(6))
        self._epoch, self._singular, self._last_iterations = 0, None, 4

    @property
    def levels(self) -> list[tuple[int, int]]:
        """(nx, ny) of every level, finest first."""
        return list(self._sizes)

    def _grid(self, count: int) -> int:
        return max(1, (count + self.tpb - 1) // self.tpb)

    def _device(self, a, shape: tuple[int, ...], name: str):
        """``a`` as a numba device array of ``shape`` (float64, C-contiguous; not copied)."""
        if not hasattr(a, "copy_to_host"):
            if not hasattr(a, "__cuda_array_interface__"):
                raise TypeError(f"{name} must be a device array, not {type(a).__name__}")
            a = self._cuda.as_cuda_array(a)
        if tuple(a.shape) != shape or a.dtype != np.float64 or not a.is_c_contiguous():
            raise ValueError(f"{name} must be a C-contiguous float64 {shape} device array")
        return a

    def _flat(self, a, name: str):
        n = self.nx * self.ny
        return self._device(a, (n,) if len(a.shape) == 1 else (self.ny, self.nx), name).reshape(n)

    def set_operator(self, tx: Any, ty: Any, m: Any | None) -> None:
        """Load the fine operator from device arrays (``tx`` (ny, nx+1), ``ty`` (ny+1, nx) face
        transmissibilities, ``m`` (ny, nx) diagonal or None for Eq. 21; wall faces ignored,
        treated as 0); rebuild coarse levels, inverse diagonals and the coarsest inverse on the
        device (L + 1 launches, no host copy)."""
        nx, ny, k, T, lv = self.nx, self.ny, self._k, self.tpb, self._lv
        tx, ty = self._device(tx, (ny, nx + 1), "tx"), self._device(ty, (ny + 1, nx), "ty")
        m = None if m is None else self._device(m, (ny, nx), "m")
        self._epoch += 1
        k.load[self._grid((ny + 1) * (nx + 1)), T](
            tx, ty, tx if m is None else m, m is not None, self.TX, self.TY, self.M, self._flag,
            self._epoch,
        )  # fmt: skip
        ops = self.TX, self.TY, self.M, self.D
        for lev in range(len(lv) - 1):
            g = self._grid(lv[lev + 1][0] * lv[lev + 1][1])
            k.coarsen[g, T](*ops, self.coarse_scale, *lv[lev + 1], *lv[lev])
        k.coarse_inverse[1, T](*ops, self._flag, self._epoch, self.Ainv, *lv[-1])
        self._singular = None if m is not None else True

    @property
    def singular(self) -> bool:
        """True when the loaded operator has no diagonal term (all-Neumann); an 8-byte read."""
        if self._singular is None:
            self._singular = int(self._flag.copy_to_host()[0]) != self._epoch
        return self._singular

    def _vcycle(self, r, z, pmode: int) -> None:
        """z = V-cycle of r as ``_vcycle``; pmode 1, 2: (z projected if 1,) r.z sums in P_RZ."""
        k, T, lv, part, ctl, X = self._k, self.tpb, self._lv, self._part, self._ctl, self.X
        nu = self.nu
        L, row = len(lv), P_AUX if pmode == 1 else P_RZ
        arr = [(z, r)] + [(X, self.B)] * (L - 1)

        def sweep(lev, colour, zero, pm=0):
            k.gs[self._grid(lv[lev][0] * lv[lev][1]), T](
                *arr[lev], self.TX, self.TY, self.D, colour, zero, pm, r, part, row, ctl, *lv[lev]
            )

        for lev in range(L - 1):
            if nu == 0:  # the zero start without a sweep to fuse it into (there is no colour 2)
                sweep(lev, 2, True)
            for s in range(nu):
                sweep(lev, 0, s == 0)
                sweep(lev, 1, False)
            g, co = self._grid(lv[lev + 1][0] * lv[lev + 1][1]), lv[lev + 1][:3]
            k.restrict[g, T](*arr[lev], self.M, self.TX, self.TY, self.B, *co, ctl, *lv[lev])
        if L == 1:
            k.inject[self._nb, T](z, r, 0, 1, self.Ainv, 0, ctl, *lv[0][:3])
        for lev in range(L - 2, -1, -1):
            g, (nxc, _, occ), x = self._grid(lv[lev][0] * lv[lev][1]), lv[lev + 1][:3], arr[lev][0]
            src = self.B if lev == L - 2 else X  # the coarsest solve fused into its injection
            k.inject[g, T](x, src, occ, nxc, self.Ainv, 1 if lev == L - 2 else 2, ctl, *lv[lev][:3])
            for s in range(nu):
                sweep(lev, 1, False)
                sweep(lev, 0, False, pmode if lev == 0 and s == nu - 1 else 0)
        if pmode and (L == 1 or nu == 0):
            k.sums[self._nb, T](z, r, part, -1, row, pmode, True, ctl)
        if pmode == 1:
            k.sums[self._nb, T](z, r, part, P_AUX, P_RZ, 2, True, ctl)

    def solve(
        self, b: Any, x: Any, tol: float, maxiter: int = 100, raise_on_fail: bool = True
    ) -> SolveInfo:
        """Solve ``A x = b`` (device arrays (ny, nx)) in place in ``x`` (warm start) as
        :meth:`grainfall.fluid.multigrid.MultigridSolver.solve` (singular: ``b`` projected on
        zero mean in a copy, ``x`` returned with zero mean); raises :class:`FluidSolverError`
        when ``||b - A x|| <= tol ||b||`` is not reached in ``maxiter`` iterations or the
        iteration diverges (``raise_on_fail``)."""
        bf, xf = self._flat(b, "b"), self._flat(x, "x")
        sing, tol, maxiter = self.singular, float(tol), int(maxiter)
        k, T, nb, part, ctl, (p0, p1) = self._k, self.tpb, self._nb, self._part, self._ctl, self._p
        nx, ny, M, TX, TY = self.nx, self.ny, self.M, self.TX, self.TY
        r, z, q = self._r, self._z, self._q
        (bw := self._b).copy_to_device(bf)  # device to device; check(0) resets the status
        if sing:  # x -= mean(x) (the host's, before _pcg), b -= mean(b)
            k.sums[nb, T](xf, xf, part, -1, P_AUX, 1, False, ctl)
            k.sums[nb, T](bw, bw, part, -1, P_AUX2, 1, False, ctl)
            k.sums[nb, T](xf, xf, part, P_AUX, -1, 1, False, ctl)
        k.sums[nb, T](bw, bw, part, P_AUX2 if sing else -1, P_BB, 2, False, ctl)
        k.resid[nb, T](xf, bw, M, TX, TY, nx, ny, r, part, 1 if sing else 2)
        if sing:
            k.sums[nb, T](r, r, part, P_AUX, P_RR, 2, False, ctl)
        k.check[1, T](part, ctl, tol, 0)
        pmode = 1 if sing else 2
        self._vcycle(r, z, pmode)
        it, batch, c = 1, max(1, self._last_iterations - 1), None
        while it <= maxiter:
            last = min(maxiter, it + batch - 1)
            for j in range(it, last + 1):  # PCG iteration j (no-ops once the status is set)
                p, po = (p0, p1) if j % 2 == 0 else (p1, p0)
                k.ap[nb, T](z, po, p, q, M, TX, TY, nx, ny, part, ctl, j == 1, j % 2)
                k.update[nb, T](xf, p, q, r, part, ctl, j % 2)
                k.check[1, T](part, ctl, tol, j)
                self._vcycle(r, z, pmode)
            c = ctl.copy_to_host()  # the only synchronisation of the batch
            if c[C_DONE] != 0.0:
                break
            it, batch = last + 1, max(1, int(self.check_interval))
        c = ctl.copy_to_host() if c is None else c
        if c[C_DONE] != 0.0 and c[C_BNORM] == 0.0:
            k.sums[nb, T](xf, xf, part, -1, -1, 0, False, ctl)  # x = 0
        elif sing:  # x -= mean(x)
            k.sums[nb, T](xf, xf, part, -1, P_AUX, 1, False, ctl)
            k.sums[nb, T](xf, xf, part, P_AUX, -1, 1, False, ctl)
        status, its = (int(c[C_STATUS]), int(c[C_ITS])) if c[C_DONE] != 0.0 else (1, maxiter)
        rel, rel0 = float(c[C_REL]), float(c[C_REL0])
        self._last_iterations = max(its, 1)
        info = SolveInfo(its, rel, rel0)
        if status != 0 and raise_on_fail:
            raise solve_error(status, info, tol, self.nx, self.ny)
        return info

    def residual(self, b: Any, x: Any) -> float:
        """Relative residual ``||b - A x|| / ||b||`` of the loaded operator (b as given; device
        block sums, then a host sum of those). Leaves ``b - A x`` in ``_q`` (for tests)."""
        bf, xf = self._flat(b, "b"), self._flat(x, "x")
        k = self._k.resid[self._nb, self.tpb]
        k(xf, bf, self.M, self.TX, self.TY, self.nx, self.ny, self._q, self._part, 3)
        part = self._part.copy_to_host()
        rr, bb = math.fsum(part[P_AUX]), math.fsum(part[P_AUX2])
        return math.sqrt(rr) / math.sqrt(bb) if bb > 0 else math.sqrt(rr)

    def vcycle(self, r: Any, z: Any) -> None:
        """z = one V-cycle applied to r (device arrays (ny, nx)), as ``multigrid._vcycle``."""
        self._ctl.copy_to_device(np.zeros(NCTL))
        self._vcycle(self._flat(r, "r"), self._flat(z, "z"), 0)
