"""The CUDA engine: grain steps entirely on the device (docs/gpu.md).

:class:`CudaGrainEngine` implements :class:`grainfall.backends.base.Engine`: it uploads a
:class:`~grainfall.state.State` with its :class:`~grainfall.state.GrainParams` and neighbour list
and runs the same step as the CPU engine (:mod:`grainfall.backends.cpu`):

1. half-kick with plate friction, drift, velocity predictor, displacement check;
2. when a grain moved more than skin/2: neighbour rebuild on the device (cell lists by counting
   sort, every ``run.reorder_interval`` builds a re-sort of all grains by cell);
3. contact forces (Eqs. 26, 27, 31) and the second half-kick.

The force step, the drift and the neighbour rows are the *same function bodies* as on the CPU:
the plain Python functions ``_forces_one_py``, ``_drift_one_py`` (physics/stepper.py),
``_neighbour_row_py``, ``_cell_index_py`` (physics/neighbours.py), ``_normal_force_py``,
``_grain_contacts_py`` (physics/contacts.py), ``_friction_bound_py``, ``_apply_plate_friction_py``
(physics/friction.py) and ``_kick_one_py`` (physics/integrate.py) are compiled here with
``numba.cuda.jit(device=True)``; only their references to each other are re-bound to the device
versions (and the neighbour row's cell-list accessors to the device's fixed-capacity bins).

Kernels per grain step: one. The step kernel of step s evaluates the forces and the second kick
of step s *and* the first kick and drift of step s+1 (positions and predicted velocities, the only
per-grain data read by neighbours, are double-buffered), so n steps take n + 1 launches. The host
never waits inside a batch of ``check_interval`` launches: the drift raises a device flag when a
grain moved more than skin/2, and every later kernel of the batch then returns at once. At the end
of the batch the host reads one small status array (the only synchronisation of the step loop),
rebuilds the neighbour list on the device if the flag is up, finishes the pending step and goes on.
The rebuild itself costs 4 launches and one more status read (to check for cell or row overflow).

Results are bitwise those of the CPU backend under the CUDA simulator and, with ``exact_fp``
(default), on hardware too: neighbour rows are built in the CPU's order (cells visited in the same
order, grains within a cell sorted by index after the atomic binning), each grain sums its own
contacts in row order, the GPU's IEEE division and square root are correctly rounded like the
CPU's, and ``exact_fp`` turns off NVVM's contraction of a*b+c into fused multiply-adds (which the
CPU build does not do either). ``exact_fp=False`` allows the contraction: a little faster, and
the trajectories then differ from the CPU's in the last bits and diverge slowly (granular flow is
chaotic).

Importing this module does not import ``numba.cuda``; constructing an engine does, and raises a
``RuntimeError`` naming ``run.backend`` when there is neither a GPU nor the simulator
(``NUMBA_ENABLE_CUDASIM=1``, set before numba is first imported).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from grainfall.backends.coupling import host_couple, host_external
from grainfall.backends.cuda_kernels import (
    G_INVM,
    G_MADD,
    G_MASS,
    G_MI,
    G_MOV,
    G_PIN,
    G_RADIUS,
    MODE_DRIFT,
    MODE_FORCES,
    MODE_FULL,
    NG,
    NP,
    NS,
    NST,
    P_DAMP,
    P_DT,
    P_GAP,
    P_GL,
    P_H,
    P_HSKIN,
    P_K,
    P_SKIN,
    P_SX,
    P_SY,
    P_W,
    P_ZETA,
    S_FEXT,
    S_FFLUID,
    S_FORCE,
    S_FPREV,
    S_GRADP,
    S_POS0,
    S_POS1,
    S_REF,
    S_VEL,
    S_VP0,
    S_VP1,
    ST_CELL_NEED,
    ST_DONE,
    ST_NBR_NEED,
    ST_STOP,
    ST_TRIG0,
    ST_TRIG1,
    _disable_fma_contraction,
    cuda_status,
    import_cuda,
    kernels,
)

if TYPE_CHECKING:  # pragma: no cover
    from grainfall.fluid import FluidModel
    from grainfall.physics.integrate import ExternalParams
    from grainfall.physics.neighbours import NeighbourList
    from grainfall.state import GrainParams, State

__all__ = ["CudaGrainEngine", "cuda_status", "import_cuda", "require_cuda"]


def require_cuda() -> None:
    """Raise :class:`~grainfall.errors.ConfigError` naming ``run.backend`` when no CUDA device
    (or the simulator) is usable here."""
    from grainfall.errors import ConfigError

    ok, _, msg = cuda_status()
    if not ok:
        raise ConfigError(f"run.backend = 'cuda' is not usable here: {msg} (allowed here: 'cpu')")


# ---------------------------------------------------------------------------------------------
class CudaGrainEngine:
    """Grain steps on a CUDA device (the :class:`~grainfall.backends.base.Engine` interface).

    Parameters
    ----------
    state : the grains (at a step boundary), uploaded here; written back only by
        :meth:`sync_to_host`.
    params : the step's scalars.
    nl : the host neighbour list, current for ``state`` (uploaded; written back by a full sync).
    threads_per_block : CUDA block size (default 128; 32 under the simulator).
    check_interval : step kernels launched between two reads of the device status (the only host
        synchronisation of the step loop; default 16). A rebuild found at the end of a batch
        wastes the no-op launches after it, so the best value is about a quarter of the steps
        between rebuilds; the results do not depend on it.
    exact_fp : compile without fused multiply-add contraction so that results are bitwise those
        of the CPU backend (default True); False is a little faster.
    cell_capacity, row_width : initial grains per cell and neighbour row width (both grow on
        overflow; defaults 8 and the host list's row width). Small values test the regrowth.

    The device copy is the master between :meth:`sync_to_host` calls. After a fluid update on
    the host (which needs ``sync_to_host(full=False)`` first, for pos and vel in the device's
    working order), call :meth:`set_external`; parameter changes go through :meth:`set_params`.
    """

    name = "cuda"

    def __init__(
        self,
        state: State,
        params: GrainParams,
        nl: NeighbourList,
        *,
        threads_per_block: int | None = None,
        check_interval: int = 16,
        exact_fp: bool = True,
        cell_capacity: int = 8,
        row_width: int | None = None,
    ) -> None:
        import numba

        cuda = import_cuda()
        self._cuda = cuda
        self.state = state
        self.nl = nl
        self.params = params
        self.simulator = bool(numba.config.ENABLE_CUDASIM)
        self.tpb = int(threads_per_block or (32 if self.simulator else 128))
        self.check_interval = max(1, int(check_interval))
        self.exact_fp = bool(exact_fp)
        if self.exact_fp and not self.simulator and not _disable_fma_contraction():
            self.exact_fp = False  # cannot patch this numba: results within rounding only
        self._scan_t = 32 if self.simulator else 256
        self._k = kernels(self._scan_t)
        st = state
        self.n = n = st.n
        g = nl.grid
        self.ncx, self.ncy = int(g.ncx), int(g.ncy)
        self.nc = self.ncx * self.ncy
        self.builds = int(nl.builds)
        self.cur = 0  # which position / predicted-velocity buffer is current
        self._done = 0  # host mirror of status[ST_DONE]
        self._perm_dirty = False  # device working order differs from the host's
        self._fluid_dev = False  # the fluid runs on the device (attach_fluid)
        self._speed_out = None  # per-block maxima of the speed reduction
        self._ext = None  # (ExternalParams, its device array) of the last external-force launch
        self.fluid_seconds = 0.0  # wall time in couple_fluid (device finished: a scalar read)
        self.fluid_calls = 0
        self.steps = 0  # grain steps run on the device by this engine
        self.rebuilds = 0  # neighbour builds done on the device
        self.reorders = 0

        S = np.zeros((NS, n, 2))
        S[S_POS0] = st.pos
        S[S_POS1] = st.pos
        S[S_VP0] = st.vel_pred
        S[S_VP1] = st.vel_pred
        S[S_VEL] = st.vel
        S[S_FORCE] = st.force
        S[S_FPREV] = st.f_prev
        S[S_FEXT] = st.f_ext
        S[S_REF] = nl.ref
        S[S_FFLUID] = st.f_fluid
        S[S_GRADP] = st.gradp
        G = np.zeros((NG, n))
        G[G_RADIUS] = st.radius
        G[G_INVM] = st.inv_m
        G[G_MI] = st.m_inertial
        G[G_PIN] = st.p_inplane
        G[G_MOV] = st.max_overlap
        G[G_MASS] = st.mass
        G[G_MADD] = st.m_added
        self.S = cuda.to_device(S)
        self.G = cuda.to_device(G)
        self.ids = cuda.to_device(np.ascontiguousarray(st.ids, np.int64))
        width = int(row_width) if row_width else int(nl.nbr.shape[1])
        width = max(1, width, int(nl.nnb.max(initial=0)))  # the current rows must fit
        nbr = np.zeros((n, width), np.int32, order="F")  # column-major: coalesced row reads
        w0 = min(width, nl.nbr.shape[1])
        nbr[:, :w0] = nl.nbr[:, :w0]
        self.nbr = cuda.to_device(nbr)
        self.nnb = cuda.to_device(np.ascontiguousarray(nl.nnb, np.int32))
        self.status = cuda.to_device(np.zeros(NST, np.int64))
        self.iprm = cuda.to_device(np.array([self.ncx, self.ncy], np.int64))
        self.prm = cuda.to_device(np.zeros(NP))
        self.walls = None
        self.set_params(params)
        self.cap = max(1, int(cell_capacity))
        self.counts = cuda.to_device(np.zeros(self.nc, np.int32))
        self.items = cuda.device_array((self.nc, self.cap), np.int32)
        self.cell_of = cuda.device_array(n, np.int32)
        self._resort: tuple | None = None  # (start, order, S2, G2, ids2), made at first re-sort
        self._step_cfg = self._k.step[self._grid(n), self.tpb]  # launch configuration, reused

    # -----------------------------------------------------------------------------------------
    def _grid(self, count: int) -> int:
        return max(1, (count + self.tpb - 1) // self.tpb)

    def set_params(self, params: GrainParams) -> None:
        """Copy the scalar parameters (k, zeta, dt, friction, damping, cell and neighbour
        geometry, walls) to the device; used from the next step."""
        self.params = params
        self.reorder_interval = int(params.reorder_interval)
        nl = self.nl
        p = np.zeros(NP)
        p[P_K] = params.k
        p[P_ZETA] = params.zeta
        p[P_W] = params.width
        p[P_H] = params.height
        p[P_GAP] = params.gap
        p[P_GL] = params.gamma_lambda
        p[P_DT] = params.dt
        p[P_DAMP] = params.damp
        p[P_HSKIN] = 0.5 * nl.skin
        p[P_SKIN] = nl.skin
        p[P_SX] = nl.grid.sx
        p[P_SY] = nl.grid.sy
        self.prm.copy_to_device(p)
        self.walls = self._cuda.to_device(params.walls_array())

    def set_external(self) -> None:
        """Upload the host's external force ``state.f_ext`` (n, 2) [N], inverse inertial mass
        ``state.inv_m`` [1/kg] and inertial mass ``state.m_inertial`` [kg] (32 bytes per grain),
        after a fluid update or a change of gravity on the host.

        The host arrays must be in the device's working order: call :meth:`sync_to_host` (e.g.
        ``full=False``) before the update."""
        if self._perm_dirty:
            raise RuntimeError(
                "CudaGrainEngine.set_external: the device re-sorted the grains since the last "
                "sync_to_host(); sync first so the host arrays are in the device's order"
            )
        st = self.state
        self.S[S_FEXT].copy_to_device(np.ascontiguousarray(st.f_ext, np.float64))
        self.G[G_INVM].copy_to_device(np.ascontiguousarray(st.inv_m, np.float64))
        self.G[G_MI].copy_to_device(np.ascontiguousarray(st.m_inertial, np.float64))

    # -----------------------------------------------------------------------------------------
    # the fluid coupling (backends/cuda_coupling.py, backends/cuda_fluid.py)
    def attach_fluid(self, fluid: FluidModel, on_device: bool = True) -> Any:
        """With ``on_device`` (``run.device_fluid``): a device copy of the host ``fluid`` (a
        :class:`~grainfall.backends.cuda_fluid.CudaFluidModel` loaded from its ``state_dict``),
        which :meth:`couple_fluid` then updates from the device grains, writing the held fluid
        terms straight into the packed arrays. Else ``fluid`` itself, updated on the host."""
        if not on_device:
            self._fluid_dev = False
            return fluid
        from grainfall.backends.cuda_fluid import CudaFluidModel

        dev = CudaFluidModel(fluid.params)
        dev.load_state_dict(fluid.state_dict())
        self._fluid_dev = True
        return dev

    def couple_fluid(self, fluid: Any, dt_fluid: float, ext: ExternalParams) -> float:
        """One fluid update (the :class:`~grainfall.backends.base.Engine` interface): on the
        device from the device grains with a device fluid (only the solver's scalars and the
        speed maxima are read back), else on the host after ``sync_to_host(full=False)`` and
        uploaded with :meth:`set_external`. Returns the largest squared grain speed
        [m^2/s^2]."""
        t0 = time.perf_counter()
        if not self._fluid_dev:
            self.sync_to_host(full=False)
            v2 = host_couple(self.state, fluid, dt_fluid, ext)
            self.set_external()
        else:
            pos = self.S[S_POS0 + self.cur]
            rad = self.G[G_RADIUS]
            fluid.update(pos, self.S[S_VEL], rad, dt_fluid)
            fluid.grain_forces(pos, rad, self.S[S_FFLUID], self.G[G_MADD], self.S[S_GRADP])
            self._external_device(ext)
            v2 = self._max_speed2()
        self.fluid_seconds += time.perf_counter() - t0
        self.fluid_calls += 1
        return v2

    def update_external(self, ext: ExternalParams) -> None:
        """``f_ext``, ``inv_m``, ``m_inertial`` from the held fluid terms and ``ext`` (Eq. 25),
        on the device with a device fluid, else on the host and uploaded."""
        if self._fluid_dev:
            self._external_device(ext)
            return
        if self._perm_dirty:
            self.sync_to_host(full=False)
        host_external(self.state, ext)
        self.set_external()

    def _external_device(self, ext: ExternalParams) -> None:
        from grainfall.backends.cuda_coupling import coupling_kernels, external_array

        if self._ext is None or self._ext[0] != ext:  # uploaded once per change of gravity
            self._ext = (ext, self._cuda.to_device(external_array(ext)))
        k = coupling_kernels(self.tpb)
        k.external[self._grid(self.n), self.tpb](self.S, self.G, self._ext[1])

    def _max_speed2(self) -> float:
        from grainfall.backends.cuda_coupling import SPEED_BLOCKS, coupling_kernels

        if self.n == 0:
            return 0.0
        k = coupling_kernels(self.tpb)
        nb = min(SPEED_BLOCKS, self._grid(self.n))
        if self._speed_out is None or self._speed_out.shape[0] != nb:
            self._speed_out = self._cuda.device_array(nb, np.float64)
        k.speed[nb, self.tpb](self.S, self._speed_out)
        return float(self._speed_out.copy_to_host().max())

    # -----------------------------------------------------------------------------------------
    def _launch(self, cur: int, mode: int) -> None:
        self._step_cfg(
            self.S, self.G, self.nbr, self.nnb, self.walls, self.prm, self.status, cur, mode
        )

    def advance(self, n_steps: int) -> None:
        """Run ``n_steps`` grain steps on the device, from a step boundary to a step boundary
        (no fluid coupling). Equivalent to :meth:`grainfall.backends.cpu.CpuEngine.advance`."""
        n_steps = int(n_steps)
        j = 0  # steps completed
        drifted = False  # the first kick and drift of step j are done
        while j < n_steps:
            cur0 = self.cur
            if not drifted:
                self._launch(cur0, MODE_DRIFT)
                cur0 ^= 1
            planned = min(self.check_interval, n_steps - j)
            c = cur0
            for q in range(planned):
                if j + q == n_steps - 1:
                    self._launch(c, MODE_FORCES)
                else:
                    self._launch(c, MODE_FULL)
                    c ^= 1
            stat = self.status.copy_to_host()  # the one synchronisation of the batch
            completed = int(stat[ST_DONE]) - self._done
            self._done += completed
            j += completed
            drifted = True
            if stat[ST_TRIG0] or stat[ST_TRIG1] or stat[ST_STOP]:
                # the drift of step j is done and moved a grain more than skin/2
                self.cur = cur0 ^ (completed & 1)
                self._rebuild()
            else:
                self.cur = c
        self.steps += n_steps

    # -----------------------------------------------------------------------------------------
    def _bin(self) -> None:
        k = self._k
        pos = self.S[S_POS0 + self.cur]
        k.clear[self._grid(self.nc), self.tpb](self.counts, self.status)
        k.bin[self._grid(self.n), self.tpb](
            pos, self.prm, self.iprm, self.counts, self.items, self.cell_of, self.status
        )
        k.sort[self._grid(self.nc), self.tpb](self.counts, self.items)

    def _grow_cells(self, need: int) -> None:
        self.cap = need + 2
        self.items = self._cuda.device_array((self.nc, self.cap), np.int32)

    def _build(self) -> None:
        """Bin, sort and build the rows from the current positions, growing cells or rows on
        overflow (one status read per attempt)."""
        k = self._k
        while True:
            self._bin()
            k.rows[self._grid(self.n), self.tpb](
                self.S[S_POS0 + self.cur], self.G[G_RADIUS], self.prm, self.iprm, self.counts,
                self.items, self.cell_of, self.nbr, self.nnb, self.S[S_REF], self.status,
            )  # fmt: skip
            stat = self.status.copy_to_host()
            if stat[ST_CELL_NEED] > self.cap:
                self._grow_cells(int(stat[ST_CELL_NEED]))
                continue
            if stat[ST_NBR_NEED] > self.nbr.shape[1]:
                width = int(stat[ST_NBR_NEED]) + 4
                self.nbr = self._cuda.to_device(np.zeros((self.n, width), np.int32, order="F"))
                continue
            break

    def _reorder(self) -> None:
        """Re-sort all grains by cell (row-major, by index within a cell) from the current bins:
        exactly the permutation of :meth:`grainfall.backends.cpu.CpuEngine.rebuild`."""
        cuda = self._cuda
        k = self._k
        while True:  # the bins must be complete
            self._bin()
            stat = self.status.copy_to_host()
            if stat[ST_CELL_NEED] <= self.cap:
                break
            self._grow_cells(int(stat[ST_CELL_NEED]))
        if self._resort is None:
            self._resort = (
                cuda.device_array(self.nc + 1, np.int64),
                cuda.device_array(self.n, np.int64),
                cuda.device_array((NS, self.n, 2), np.float64),
                cuda.device_array((NG, self.n), np.float64),
                cuda.device_array(self.n, np.int64),
            )
        start, order, S2, G2, ids2 = self._resort
        k.scan[1, self._scan_t](self.counts, start)
        k.order[self._grid(self.nc), self.tpb](self.counts, self.items, start, order)
        k.gather[self._grid(self.n), self.tpb](self.S, self.G, self.ids, order, S2, G2, ids2)
        # swap the buffers (no copy); the old arrays are the scratch of the next re-sort
        self._resort = (start, order, self.S, self.G, self.ids)
        self.S, self.G, self.ids = S2, G2, ids2
        self._perm_dirty = True
        self.reorders += 1

    def _rebuild(self) -> None:
        """Neighbour rebuild on the device, as :meth:`~grainfall.backends.cpu.CpuEngine.rebuild`:
        every
        ``run.reorder_interval`` builds, re-sort the grains by cell first."""
        self.builds += 1
        self.rebuilds += 1
        ri = self.reorder_interval
        if ri > 0 and self.builds % ri == 0:
            self._reorder()
        self._build()

    # -----------------------------------------------------------------------------------------
    def sync_to_host(self, full: bool = True, fluid: bool = False) -> None:
        """Copy the device state into the host state.

        ``full=False``: positions, velocities and largest overlaps (40 bytes per grain; what the
        fluid update, the blow-up checks and the snapshots read). ``full=True`` adds everything
        a bitwise CPU continuation or a checkpoint needs: force, predicted velocity, previous
        force, in-plane pressure, the neighbour list (rows, reference positions, build count).
        After a device re-sort every per-grain host array is first permuted to the device's
        working order (:meth:`grainfall.state.State.permute`). With a device fluid, ``fluid``
        (or ``full``) adds the held fluid force, grad P and added mass (40 bytes per grain).
        """
        st = self.state
        nl = self.nl
        if self._perm_dirty:
            ids = self.ids.copy_to_host()
            inv = np.empty(self.n, np.int64)
            inv[st.ids] = np.arange(self.n)
            st.permute(inv[ids])
            self._perm_dirty = False
        if full:
            S = self.S.copy_to_host()
            G = self.G.copy_to_host()
            pos, vel, mov = S[S_POS0 + self.cur], S[S_VEL], G[G_MOV]
            st.vel_pred[:] = S[S_VP0 + self.cur]
            st.force[:] = S[S_FORCE]
            st.f_prev[:] = S[S_FPREV]
            st.p_inplane[:] = G[G_PIN]
            nl.ref[:] = S[S_REF]
            nl.nbr = np.ascontiguousarray(self.nbr.copy_to_host())
            nl.nnb[:] = self.nnb.copy_to_host()
            nl.builds = self.builds
            if self._fluid_dev:
                st.f_fluid[:] = S[S_FFLUID]
                st.gradp[:] = S[S_GRADP]
                st.m_added[:] = G[G_MADD]
        else:
            pos = self.S[S_POS0 + self.cur].copy_to_host()
            vel = self.S[S_VEL].copy_to_host()
            mov = self.G[G_MOV].copy_to_host()
            if fluid and self._fluid_dev:
                st.f_fluid[:] = self.S[S_FFLUID].copy_to_host()
                st.gradp[:] = self.S[S_GRADP].copy_to_host()
                st.m_added[:] = self.G[G_MADD].copy_to_host()
        st.pos[:] = pos
        st.vel[:] = vel
        st.max_overlap[:] = mov

    def describe(self) -> dict[str, Any]:
        """Backend facts for meta.json."""
        cuda = self._cuda
        if self.simulator:
            dev = "CUDA simulator"
        else:
            d = cuda.get_current_device()
            name = d.name.decode() if isinstance(d.name, bytes) else str(d.name)
            dev = f"{name} (cc {d.compute_capability[0]}.{d.compute_capability[1]})"
        return {
            "device": dev,
            "threads_per_block": self.tpb,
            "check_interval": self.check_interval,
            "exact_fp": self.exact_fp,
            "device_rebuilds": self.rebuilds,
            "device_reorders": self.reorders,
            "device_fluid": self._fluid_dev,
        }
