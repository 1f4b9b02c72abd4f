"""The multigrid-preconditioned CG of :mod:`grainfall.fluid.multigrid` on a CUDA device.

:class:`CudaMultigridSolver` solves ``m_c x_c + sum_f T_f (x_c - x_nb) = b_c`` for the liquid
(Eq. 21: m = 0, the singular all-Neumann operator, x the pressure [Pa]) and the gas (Eq. 14:
``m = V (phi/dt + d+)`` [m^3/s], x the pressure increment [Pa]) on device arrays, with the CPU
solver's algorithm operation for operation (docs/gpu.md, "Device pressure solver"): one thread
per cell in the CPU's order of operations (on the fine levels a launch per colour half sweep,
the residual fused into the restriction, the coarsest ``Ainv B`` into the injection; the levels
of at most ``_BOTTOM_CELLS`` cells in one launch of one block, the kernels in
:mod:`.cuda_multigrid_kernels`), so that under the CUDA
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

import math
from typing import Any

import numpy as np

from grainfall.backends.cuda_kernels import _disable_fma_contraction, import_cuda
from grainfall.backends.cuda_multigrid_kernels import (
    _KERNELS,
    C_BNORM,
    C_DONE,
    C_ITS,
    C_REL,
    C_REL0,
    C_STATUS,
    NCTL,
    NPART,
    P_AUX,
    P_AUX2,
    P_BB,
    P_RR,
    P_RZ,
    kernels,
)
from grainfall.fluid.multigrid import _COARSEST_CELLS, SolveInfo, solve_error

__all__ = ["CudaMultigridSolver", "kernels", "_KERNELS"]

#: levels 1.. with at most this many cells run in the one-block ``bottom`` kernel (if two or more)
_BOTTOM_CELLS = 1024
_BOTTOM_THREADS = 512  # its block size on hardware (ptxas sm_90: 78 registers a thread, no smem)


# ---------------------------------------------------------------------------------------------
class CudaMultigridSolver:
    """The device twin of :class:`~grainfall.fluid.multigrid.MultigridSolver` (``nx, ny``, ``nu``,
    ``coarse_scale`` as there; ``threads_per_block`` a power of two, default 128, 32 under the
    simulator). ``check_interval``: iterations between status reads after the first batch.
    ``bottom_cells``: levels 1.. of at most this many cells (two or more of them) run in the
    one-block ``bottom`` kernel (512 threads; under the simulator ``threads_per_block``)."""

    def __init__(
        self, nx: int, ny: int, nu: int = 2, coarse_scale: float = 0.5, *,
        threads_per_block: int | None = None, bottom_cells: int = _BOTTOM_CELLS,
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
        small = [lev for lev in range(1, len(sizes)) if cnt[0][lev] <= int(bottom_cells)]
        #: the first level of the one-block bottom (L: none, all levels launched per level)
        self._s0 = small[0] if small and small[0] <= len(sizes) - 2 else len(sizes)
        self._lvd = cuda.to_device(np.array(self._lv, np.int64))
        self._bt = T if self.simulator else _BOTTOM_THREADS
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
        nu, s0 = self.nu, self._s0
        L, row = len(lv), P_AUX if pmode == 1 else P_RZ
        top = s0 if s0 < L else L - 1  # the levels launched per level
        arr = [(z, r)] + [(X, self.B)] * (L - 1)

        def sweep(lev, colour, zero, pm=0):
            k.gs[self._grid(lv[lev][0] * lv[lev][1]), T](
                *arr[lev], self.TX, self.TY, self.D, colour, zero, pm, r, part, row, ctl, *lv[lev]
            )

        for lev in range(top):
            if nu == 0:  # the zero start without a sweep to fuse it into (there is no colour 2)
                sweep(lev, 2, True)
            for s in range(nu):
                sweep(lev, 0, s == 0)
                sweep(lev, 1, False)
            g, co = self._grid(lv[lev + 1][0] * lv[lev + 1][1]), lv[lev + 1][:3]
            k.restrict[g, T](*arr[lev], self.M, self.TX, self.TY, self.B, *co, ctl, *lv[lev])
        if s0 < L:  # levels s0.. down and up, X of level s0 out
            ops = self.M, self.TX, self.TY, self.D, self.Ainv, self._lvd
            k.bottom[1, self._bt](X, self.B, *ops, s0, nu, ctl)
        elif L == 1:
            k.inject[self._nb, T](z, r, 0, 1, self.Ainv, 0, ctl, *lv[0][:3])
        for lev in range(top - 1, -1, -1):
            g, (nxc, _, occ), x = self._grid(lv[lev][0] * lv[lev][1]), lv[lev + 1][:3], arr[lev][0]
            md = 1 if lev == L - 2 else 2  # 1: the coarsest solve fused into its injection
            src = self.B if md == 1 else X
            k.inject[g, T](x, src, occ, nxc, self.Ainv, md, ctl, *lv[lev][:3])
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
