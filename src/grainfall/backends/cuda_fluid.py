"""The fluid update on the device: :class:`CudaFluidModel` (docs/gpu.md, "The fluid on the device").

The same update as :class:`grainfall.fluid.coupling.FluidModel` (Niebling et al. 2010, Sec. III
A-C): deposit the grains on the grid (cloud-in-cell, Sec. III A), the Carman-Kozeny permeability
(Eq. 9), the pressure (Eq. 21 for the liquid, one backward-Euler step of Eq. 14 per sub-step for the
gas), the face and cell pressure gradients and the Darcy fluid velocity (Eq. 12), and the per-grain
fluid terms of Eq. (25). Every field stays on the device; the per-grain, per-cell and per-face
arithmetic is the CPU's own law bodies compiled for the device
(:mod:`grainfall.backends.cuda_fluid_kernels`), and the pressure is solved by
:class:`grainfall.backends.cuda_multigrid.CudaMultigridSolver`.

Agreement with the CPU (under the simulator; on hardware with NVVM's FMA contraction off, which
this model turns on like the grain engine's ``exact_fp``): the deposit (same buckets, same stable
order, every grid value's additions in the order of the CPU's three passes, gathered one thread
per grid point), kappa, the face fluxes, the transmissibilities, the right-hand sides (the
zero-mean projection sums serially in the CPU's order), the gas system, the substep count and the
positivity check are bitwise the CPU's for the same input. The pressure itself is the device
solver's: equal to the CPU's within the solver tolerance, not bitwise (a different iteration).
Given the same pressure, gradients, Darcy velocity and grain forces are bitwise the CPU's.

Host traffic inside :meth:`CudaFluidModel.update`: the solver's status, for the gas one float (the
advection limit, for the substep count) and one float (the pressure minimum) per update; nothing
in :meth:`CudaFluidModel.grain_forces`. Importing this module does not import ``numba.cuda``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from grainfall.backends.cuda_kernels import _disable_fma_contraction, import_cuda
from grainfall.fluid.coupling import _FIELD_NAMES, _STATE_NAMES, FluidModel
from grainfall.fluid.multigrid import FluidSolverError, SolveInfo
from grainfall.fluid.permeability import RHO_S_3D_PER_2D

if TYPE_CHECKING:  # pragma: no cover
    from grainfall.fluid.grid import Grid
    from grainfall.fluid.params import FluidParams

__all__ = ["CudaFluidModel", "DEPOSIT_CHUNK"]

#: grains per thread of the device counting sort (the bucket order does not depend on it)
DEPOSIT_CHUNK = 64

# the device fields, (ny, nx) unless listed in _SHAPES (all float64)
_CELL_NAMES = ("P", "delta", "rho_s2d", "ux", "uy", "kappa", "phi", "k_over_mu", "dpdx", "dpdy")
_CELL_NAMES += ("vfx", "vfy", "m", "b", "gx", "gy")
_XFACE_NAMES = ("ux_face", "gpx", "fx", "tx")  # (ny, nx + 1)
_YFACE_NAMES = ("uy_face", "gpy", "fy", "ty")  # (ny + 1, nx)


class CudaFluidModel:
    """Darcy fluid on a CUDA device, the interface of :class:`~grainfall.fluid.coupling.FluidModel`
    with device arrays (Sec. III A-C, Eqs. 9, 12, 14, 17, 21, 25).

    Parameters
    ----------
    params : the fluid parameters
    threads_per_block : CUDA block size, a power of two (the device solver's; default 128, 32
        under the simulator); the grid kernels' blocks are ``(32, threads_per_block // 32)``
        threads along ``(i, j)`` (``(8, threads_per_block // 8)`` under the simulator).
    scatter : deposit with the CPU's three scatter passes, one thread per bucket (the former
        device deposit, kept for comparison), instead of the gather (one thread per grid point);
        both are bitwise the CPU's.

    Attributes
    ----------
    host : a :class:`FluidModel` of the same parameters (grid, coupling interval; its fields are
        not kept up to date)
    params, grid, model : as :class:`FluidModel`
    n_updates, last_solve, last_substeps : as :class:`FluidModel`
    solver : the device pressure solver (made on first use; may be replaced before the first
        :meth:`update` by any object with ``set_operator(tx, ty, m)`` and ``solve(b, x, tol,
        maxiter)`` on device arrays)

    Device arrays (float64): ``P delta rho_s2d ux uy kappa phi k_over_mu dpdx dpdy vfx vfy m b gx
    gy`` (ny, nx); ``ux_face gpx fx tx`` (ny, nx + 1); ``uy_face gpy fy ty`` (ny + 1, nx);
    ``stack`` (ny, nx, 3) = (rho_s2d, vfx, vfy); deposit scratch ``cell`` (ny, nx, 3), ``facex``
    (ny, nx + 1, 2), ``facey`` (ny + 1, nx, 2), ``start`` (ny + 2,) int64 and per grain ``row``,
    ``order`` (n,) int64, ``area`` (n,), and in bucket order the tents ``tint`` (n, 8) int64 and
    ``tflt`` (n, 7) (the gather's).
    """

    def __init__(
        self, params: FluidParams, *, threads_per_block: int | None = None, scatter: bool = False
    ) -> None:
        import numba

        from grainfall.backends.cuda_fluid_kernels import fluid_kernels

        cuda = import_cuda()
        self._cuda = cuda
        self.simulator = bool(numba.config.ENABLE_CUDASIM)
        if not self.simulator:
            _disable_fma_contraction()  # round like the CPU (as the grain engine's exact_fp)
        self.host = FluidModel(params)
        self.params: FluidParams = self.host.params
        self.model: str = self.host.model
        self.grid: Grid = self.host.grid
        self.tpb = int(threads_per_block or (32 if self.simulator else 128))
        self.scatter = bool(scatter)
        bx = 8 if self.simulator else 32  # i along x: a warp reads consecutive words of a row
        self._block2 = (bx, max(1, self.tpb // bx))
        self._k = fluid_kernels()
        g = self.grid
        ny, nx = g.ny, g.nx
        h = self.host
        for name in _CELL_NAMES + _XFACE_NAMES + _YFACE_NAMES:
            src = {"m": h._m, "b": h._b, "gx": h._gx, "gy": h._gy, "fx": h._fx, "fy": h._fy}
            src.update({"tx": h._tx, "ty": h._ty, "gpx": h._gpx, "gpy": h._gpy})
            setattr(self, name, cuda.to_device(src.get(name, getattr(h, name, None))))
        self.stack = cuda.to_device(h._stack)
        self.cell = cuda.device_array((ny, nx, 3))
        self.facex = cuda.device_array((ny, nx + 1, 2))
        self.facey = cuda.device_array((ny + 1, nx, 2))
        self.start = cuda.device_array(ny + 2, np.int64)
        self._total = cuda.device_array(ny + 1, np.int64)
        self._rows = cuda.device_array(ny)
        self._scalars = cuda.device_array(4)  # 0: rhs mean, 1: advection limit, 2: P min
        self._n = -1
        bx, by = self._block2
        self._grid2 = ((nx + 1 + bx - 1) // bx, (ny + 1 + by - 1) // by)
        self.solver: Any = None
        self.n_updates = 0
        self.last_solve: SolveInfo | None = None
        self.last_substeps = 0

    # -----------------------------------------------------------------------------------------
    def coupling_interval(self, dt: float, grain_density: float | None = None) -> int:
        """Grain steps per fluid update (:meth:`FluidModel.coupling_interval`)."""
        return self.host.coupling_interval(dt, grain_density)

    def _g1(self, count: int) -> int:
        return max(1, (count + self.tpb - 1) // self.tpb)

    def _on_grid(self, kernel: Any) -> Any:
        """``kernel`` configured for the ``(ny + 1, nx + 1)`` grid-point launch."""
        return kernel[self._grid2, self._block2]

    def _one(self, kernel: Any) -> Any:
        return kernel[1, 1]

    def _solver(self) -> Any:
        if self.solver is None:
            from grainfall.backends.cuda_multigrid import CudaMultigridSolver

            self.solver = CudaMultigridSolver(
                self.grid.nx, self.grid.ny, threads_per_block=self.tpb
            )
        return self.solver

    def _ensure(self, n: int) -> None:
        if n != self._n:
            cuda = self._cuda
            self.row = cuda.device_array(n, np.int64)
            self.order = cuda.device_array(n, np.int64)
            self.area = cuda.device_array(n)
            self.tint = cuda.device_array((n, 8), np.int64)
            self.tflt = cuda.device_array((n, 7))
            nchunk = max(1, (n + DEPOSIT_CHUNK - 1) // DEPOSIT_CHUNK)
            self._counts = cuda.device_array((nchunk, self.grid.ny + 1), np.int64)
            self._n = n

    # -----------------------------------------------------------------------------------------
    def deposit(self, pos: Any, vel: Any, radius: Any) -> None:
        """CIC deposit of the grains on the grid (:func:`grainfall.fluid.cic.deposit`, Sec. III
        A): ``rho_s2d``, ``ux``, ``uy``, ``ux_face``, ``uy_face``, bitwise the CPU's.

        The CPU's stable counting sort by cell-tent row is done in chunks of
        :data:`DEPOSIT_CHUNK` grains (count per chunk and bucket, prefix over the chunks per
        bucket, prefix over the buckets, place). Then each grain's tents in bucket order (one
        thread per grain) and the gather: one thread per grid point ``(j, i)`` sums its cell's,
        x-face's and y-face's contributions from the buckets ``j - 1, j, j + 1`` in the order
        of the CPU's three passes (``b % 3 = 0, 1, 2``), each bucket's grains in their order,
        from 0.0 -- the CPU's additions in the CPU's order. With ``scatter``: the CPU's three
        passes themselves (one thread per bucket ``b = phase + 3 q``).
        """
        k = self._k
        g = self.grid
        n = int(radius.shape[0])
        self._ensure(n)
        nb = g.ny + 1
        counts = self._counts
        nchunk = counts.shape[0]
        k.bucket_count[self._g1(nchunk), self.tpb](
            pos, radius, g.dy, self.row, self.area, counts, DEPOSIT_CHUNK
        )
        k.bucket_scan[self._g1(nb), self.tpb](counts, self._total)
        self._one(k.bucket_start)(self._total, self.start)
        k.bucket_place[self._g1(nchunk), self.tpb](
            self.row, counts, self.start, self.order, DEPOSIT_CHUNK
        )
        if self.scatter:
            for a in (self.cell, self.facex, self.facey):
                flat = a.reshape(a.size)
                k.zero[self._g1(a.size), self.tpb](flat)
            for phase in range(3):
                nq = (nb - phase + 2) // 3
                k.scatter[self._g1(nq), self.tpb](
                    phase, pos, vel, self.area, g.dx, g.dy, self.order, self.start, self.cell,
                    self.facex, self.facey,
                )  # fmt: skip
        else:
            k.tents[self._g1(n), self.tpb](
                pos, vel, self.area, g.dx, g.dy, g.nx, g.ny, self.order, self.tint, self.tflt
            )
            self._on_grid(k.gather)(
                self.start, self.tint, self.tflt, self.cell, self.facex, self.facey
            )
        self._on_grid(k.finish)(
            g.cell_area, self.cell, self.facex, self.facey, self.rho_s2d, self.ux, self.uy,
            self.ux_face, self.uy_face,
        )  # fmt: skip

    def _kappa(self) -> None:
        fp = self.params
        self._on_grid(self._k.kappa)(
            self.rho_s2d, fp.mean_radius, fp.carman_kozeny_K, fp.rho_s_cutoff, fp.viscosity,
            self.kappa, self.phi, self.k_over_mu,
        )  # fmt: skip

    def _darcy(self) -> None:
        self._on_grid(self._k.darcy)(
            self.ux, self.uy, self.k_over_mu, self.phi, self.dpdx, self.dpdy, self.vfx, self.vfy,
            self.stack, self.rho_s2d,
        )  # fmt: skip

    def _device_min(self, slot: int, advection: bool) -> float:
        """One scalar read: the advection limit (:func:`~grainfall.fluid.compressible.
        advection_dt_limit`) [s] or the smallest pressure [Pa], a min over rows then rows."""
        k = self._k
        ny = self.grid.ny
        if advection:
            k.advection_rows[self._g1(ny), self.tpb](
                self.P, self.phi, self.k_over_mu, self.ux, self.uy, self._rows
            )
        else:
            k.min_rows[self._g1(ny), self.tpb](self.P, self._rows)
        self._one(k.min_final)(self._rows, self._scalars, slot)
        return float(self._scalars[slot : slot + 1].copy_to_host()[0])

    # -----------------------------------------------------------------------------------------
    def update(self, pos: Any, vel: Any, radius: Any, dt_fluid: float) -> None:
        """Deposit the grains, solve for P, and compute grad P and v_f on the grid
        (:meth:`FluidModel.update`).

        Parameters
        ----------
        pos, vel : (n, 2) device arrays, grain positions [m] and velocities [m/s] (views such as
            ``S[k]`` of the grain engine's packed array are fine)
        radius : (n,) device array, grain radii [m]
        dt_fluid : time since the previous update [s] (the gas step; unused by the liquid)
        """
        k = self._k
        g = self.grid
        self.deposit(pos, vel, radius)
        self._kappa()
        self._on_grid(k.flux)(self.ux_face, self.uy_face, g.dx, g.dy, self.fx, self.fy)
        if self.model == "liquid":
            self._on_grid(k.trans)(self.k_over_mu, g.dy / g.dx, g.dx / g.dy, self.tx, self.ty)
            self._on_grid(k.rhs)(self.fx, self.fy, self.b)
            self._one(k.rhs_mean)(self.b, self._scalars)
            self._on_grid(k.sub)(self.b, self._scalars)
            solver = self._solver()
            solver.set_operator(self.tx, self.ty, None)
            self.last_solve = solver.solve(
                self.b, self.P, self.params.tolerance, self.params.max_iterations
            )
        elif self.model == "gas":
            self._gas_step(float(dt_fluid))
        self._on_grid(k.face_grad)(self.P, g.dx, g.dy, self.gpx, self.gpy)
        self._on_grid(k.cell_grad)(self.P, g.dx, g.dy, self.dpdx, self.dpdy)
        self._darcy()
        self.n_updates += 1

    def _gas_step(self, dt: float) -> None:
        """Backward-Euler sub-steps of Eq. (14) (:meth:`FluidModel._gas_step`)."""
        if not dt > 0.0:
            raise ValueError(f"dt_fluid must be positive for the gas, got {dt}")
        k = self._k
        g = self.grid
        lim = self._device_min(1, advection=True)
        nsub = 1 if dt <= 0.9 * lim else int(math.ceil(dt / (0.9 * lim)))
        h = dt / nsub
        solver = self._solver()
        for _ in range(nsub):
            self._on_grid(k.gas_faces)(
                self.P, self.k_over_mu, g.dy / g.dx, g.dx / g.dy, self.tx, self.ty
            )
            self._on_grid(k.cell_grad)(self.P, g.dx, g.dy, self.gx, self.gy)
            self._on_grid(k.gas_cells)(
                self.P, self.phi, self.ux, self.uy, self.fx, self.fy, g.dx * g.dy, h, self.tx,
                self.ty, self.m, self.b, self.gx, self.gy,
            )  # fmt: skip
            solver.set_operator(self.tx, self.ty, self.m)
            self.last_solve = solver.solve(
                self.b, self.delta, self.params.tolerance, self.params.max_iterations
            )
            self._on_grid(k.add)(self.P, self.delta)
        self.last_substeps = nsub
        pmin = self._device_min(2, advection=False)
        if not pmin > 0.0:
            raise FluidSolverError(f"gas pressure became non-positive (min {pmin:.3g} Pa)")

    # -----------------------------------------------------------------------------------------
    def grain_forces(
        self, pos: Any, radius: Any, out_force: Any, out_added_mass: Any, out_gradp: Any
    ) -> None:
        """Fluid terms of Eq. (25) for every grain, from the last :meth:`update`, into device
        arrays (:meth:`FluidModel.grain_forces`): ``out_force`` (n, 2) [N], ``out_added_mass``
        (n,) [kg], ``out_gradp`` (n, 2) [Pa/m]; ``pos`` (n, 2) [m], ``radius`` (n,) [m]."""
        n = int(radius.shape[0])
        if self.model == "none":
            self._k.zero_grains[self._g1(n), self.tpb](out_force, out_added_mass, out_gradp)
            return
        fp = self.params
        g = self.grid
        self._k.grain_forces[self._g1(n), self.tpb](
            self.stack, self.gpx, self.gpy, pos, radius, g.dx, g.dy, fp.gap, fp.viscosity,
            fp.density, bool(fp.pressure_force), bool(fp.plate_stress), bool(fp.added_mass),
            fp.plate_stress_share == "paper", out_force, out_added_mass, out_gradp,
        )  # fmt: skip

    # -----------------------------------------------------------------------------------------
    def fields(self) -> dict[str, np.ndarray]:
        """Host copies of the grid fields (:meth:`FluidModel.fields`), each ``(ny, nx)``."""
        out = {name: getattr(self, name).copy_to_host() for name in _FIELD_NAMES if name != "rho_s"}
        out["rho_s"] = RHO_S_3D_PER_2D * out["rho_s2d"]
        return {name: out[name] for name in _FIELD_NAMES}

    def state_dict(self) -> dict[str, np.ndarray]:
        """Host copies of everything a bitwise-identical resume needs (as
        :meth:`FluidModel.state_dict`, interchangeable with it)."""
        d = {name: getattr(self, name).copy_to_host() for name in _STATE_NAMES}
        d["n_updates"] = np.array(self.n_updates, dtype=np.int64)
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict` (or :meth:`FluidModel.state_dict`) output (same grid):
        upload, then recompute on the device what :meth:`FluidModel.load_state_dict` does (face
        gradient, permeability, Darcy velocity)."""
        arrays = {}
        for name in _STATE_NAMES:
            a = np.ascontiguousarray(d[name], dtype=np.float64)
            if a.shape != self.grid.shape:
                raise ValueError(
                    f"fluid state {name!r} has shape {a.shape}, expected {self.grid.shape}"
                )
            arrays[name] = a
        for name, a in arrays.items():
            getattr(self, name).copy_to_device(a)
        self.n_updates = int(d.get("n_updates", 0))
        g = self.grid
        self._on_grid(self._k.face_grad)(self.P, g.dx, g.dy, self.gpx, self.gpy)
        self._kappa()
        self._darcy()
