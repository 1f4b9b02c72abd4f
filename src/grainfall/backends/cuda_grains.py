"""The grain half of the CUDA backend: grain steps entirely on the device (docs/gpu.md).

:class:`CudaGrainEngine` takes a :class:`~grainfall.simulation.Simulation`, uploads its grain
state and runs the same step as the CPU loop (:func:`grainfall.physics.stepper.advance`):

1. half-kick with plate friction, drift, velocity predictor, displacement check;
2. when a grain moved more than skin/2: neighbour rebuild on the device (cell lists by counting
   sort, every ``run.reorder_interval`` builds a re-sort of all grains by cell);
3. contact forces (Eqs. 26, 27, 31) and the second half-kick.

The force law, the plate friction and the kick are the *same function bodies* as on the CPU: the
plain Python functions ``_normal_force_py``, ``_grain_contacts_py`` (physics/contacts.py),
``_friction_bound_py``, ``_apply_plate_friction_py`` (physics/friction.py) and ``_kick_one_py``
(physics/integrate.py) are compiled here with ``numba.cuda.jit(device=True)``; only their
references to each other are re-bound to the device versions.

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

import functools
import math
import types
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from grainfall.simulation import Simulation

__all__ = ["CudaGrainEngine", "cuda_status", "import_cuda"]

# ---------------------------------------------------------------------------------------------
# layout of the packed device arrays (few kernel arguments keep the launch overhead low)
# S: (NS, n, 2) float64, per-grain vectors; positions and predicted velocities double-buffered
S_POS0, S_POS1, S_VP0, S_VP1, S_VEL, S_FORCE, S_FPREV, S_FEXT, S_REF = range(9)
NS = 9
# G: (NG, n) float64, per-grain scalars
G_RADIUS, G_INVM, G_MI, G_PIN, G_MOV = range(5)
NG = 5
# prm: float64 parameters
P_K, P_ZETA, P_W, P_H, P_GAP, P_GL, P_DT, P_DAMP, P_HSKIN, P_SKIN, P_SX, P_SY = range(12)
NP = 12
# iprm: int64 parameters
I_NCX, I_NCY = range(2)
# status: int64 flags and counters written by the kernels, read by the host once per batch
ST_TRIG0, ST_TRIG1, ST_STOP, ST_DONE, ST_NBR_NEED, ST_CELL_NEED = range(6)
NST = 6
# kernel modes
MODE_DRIFT, MODE_FULL, MODE_FORCES = 0, 1, 2

_BACKEND_HINT = "set run.backend = 'cpu' (or --backend cpu)"


def cuda_status() -> tuple[bool, bool, str]:
    """(usable, simulator, message) for ``numba.cuda`` in this process, without raising."""
    try:
        import numba
        from numba import cuda
    except Exception as err:  # noqa: BLE001 - any import failure means "no CUDA"
        return False, False, f"numba.cuda cannot be imported ({err})"
    sim = bool(numba.config.ENABLE_CUDASIM)
    try:
        ok = bool(cuda.is_available())
    except Exception as err:  # noqa: BLE001
        return False, sim, f"the CUDA driver failed to initialise ({err})"
    if not ok:
        return False, sim, "no CUDA GPU or driver was found"
    return True, sim, "CUDA simulator" if sim else "CUDA GPU"


def import_cuda():
    """Return ``numba.cuda``, or raise a ``RuntimeError`` naming ``run.backend``."""
    ok, _, msg = cuda_status()
    if not ok:
        raise RuntimeError(
            f"run.backend = 'cuda' is not usable here: {msg}. Use a machine with an NVIDIA GPU "
            f"and driver, or set NUMBA_ENABLE_CUDASIM=1 before numba is imported to run the slow "
            f"CUDA simulator; otherwise {_BACKEND_HINT}"
        )
    from numba import cuda

    return cuda


# ---------------------------------------------------------------------------------------------
# the shared law bodies, compiled for the device
def _rebound(fn: types.FunctionType, _globals_only: bool = False, **names: Any):
    """A copy of the plain function ``fn`` whose global ``names`` refer to other objects (the
    device versions of the laws it calls); the code object, hence the arithmetic, is the same."""
    missing = set(names) - set(fn.__code__.co_names)
    if missing and not _globals_only:  # the CPU body no longer calls what we re-bind: fail
        raise RuntimeError(f"{fn.__qualname__} does not reference {sorted(missing)}")
    glb = dict(fn.__globals__)
    glb.update(names)
    new = types.FunctionType(fn.__code__, glb, fn.__name__, fn.__defaults__, fn.__closure__)
    new.__qualname__ = fn.__qualname__
    new.__doc__ = fn.__doc__
    return new


@functools.cache
def device_laws() -> types.SimpleNamespace:
    """``normal_force``, ``friction_bound``, ``apply_plate_friction``, ``grain_contacts`` and
    ``kick_one`` as CUDA device functions, from the CPU path's plain bodies."""
    cuda = import_cuda()
    from grainfall.physics import contacts, friction, integrate

    dev = cuda.jit(device=True)
    nf = dev(_rebound(contacts._normal_force_py))
    fb = dev(_rebound(friction._friction_bound_py))
    pf = dev(_rebound(friction._apply_plate_friction_py))
    gc = dev(_rebound(contacts._grain_contacts_py, normal_force=nf))
    ko = dev(_rebound(integrate._kick_one_py, friction_bound=fb, apply_plate_friction=pf))
    return types.SimpleNamespace(
        normal_force=nf, friction_bound=fb, apply_plate_friction=pf, grain_contacts=gc,
        kick_one=ko,
    )  # fmt: skip


_NO_FMA_INSTALLED = [False]


def _disable_fma_contraction() -> bool:
    """Make NVVM compile non-fastmath kernels with ``-fma=0`` (no a*b+c contraction), as the CPU
    build does, so device arithmetic rounds like the CPU's. Process-wide; returns success."""
    if _NO_FMA_INSTALLED[0]:
        return True
    try:
        from numba.cuda.cudadrv import nvvm
    except Exception:  # noqa: BLE001 - simulator or another numba layout
        return False
    orig = getattr(nvvm, "compile_ir", None)
    if orig is None:
        return False

    def compile_ir(llvmir, **opts):
        if not opts.get("fastmath", False):
            opts.setdefault("fma", False)
        return orig(llvmir, **opts)

    nvvm.compile_ir = compile_ir
    _NO_FMA_INSTALLED[0] = True
    return True


# ---------------------------------------------------------------------------------------------
# kernels: plain functions here, compiled by _kernels() with these globals bound (the simulator
# swaps ``cuda`` in a function's globals, so they must be globals, not closure variables)
cuda: Any = None  # numba.cuda
_d_grain_contacts: Any = None  # device version of physics.contacts._grain_contacts_py
_d_kick_one: Any = None  # device version of physics.integrate._kick_one_py
_SCAN_T = 256  # block size of the one-block prefix sum (a compile-time constant)
_INT64: Any = None  # numba.int64


def _k_step(S, G, nbr, nnb, walls, prm, status, cur, mode):
    """Forces + second kick of the step whose positions are in buffer ``cur`` (mode 1, 2),
    then first kick + drift of the next step into buffer ``1 - cur`` (mode 0, 1)."""
    i = cuda.grid(1)
    if i >= S.shape[1]:
        return
    # a rebuild is pending (raised by the previous drift) or the batch was stopped
    if status[ST_STOP] != 0 or status[ST_TRIG0 + cur] != 0:
        if i == 0:
            status[ST_STOP] = 1
        return
    pos = S[S_POS0 + cur]
    vel_pred = S[S_VP0 + cur]
    vel = S[S_VEL]
    force = S[S_FORCE]
    f_prev = S[S_FPREV]
    f_ext = S[S_FEXT]
    radius = G[G_RADIUS]
    inv_m = G[G_INVM]
    m_inertial = G[G_MI]
    p_inplane = G[G_PIN]
    dt = prm[P_DT]
    gamma_lambda = prm[P_GL]
    damp = prm[P_DAMP]
    half = 0.5 * dt
    if mode != MODE_DRIFT:
        # == physics.stepper.forces_kick, one grain
        fx, fy, s, ov = _d_grain_contacts(
            i, pos, vel_pred, radius, m_inertial, nbr, nnb, prm[P_K], prm[P_ZETA],
            prm[P_W], prm[P_H], dt, walls,
        )  # fmt: skip
        ri = radius[i]
        force[i, 0] = fx
        force[i, 1] = fy
        p_inplane[i] = s / (2.0 * math.pi * ri * ri * prm[P_GAP])
        G[G_MOV, i] = ov / ri
        vx, vy = _d_kick_one(
            i, vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, half, damp
        )
        vel[i, 0] = vx
        vel[i, 1] = vy
        if i == 0:
            status[ST_DONE] += 1
    if mode != MODE_FORCES:
        # == physics.stepper.kick_drift_displacement, one grain
        pos_n = S[S_POS0 + 1 - cur]
        vp_n = S[S_VP0 + 1 - cur]
        ref = S[S_REF]
        vx, vy = _d_kick_one(
            i, vel, force, f_ext, inv_m, radius, p_inplane, gamma_lambda, half, damp
        )
        vel[i, 0] = vx
        vel[i, 1] = vy
        x = pos[i, 0] + vx * dt
        y = pos[i, 1] + vy * dt
        pos_n[i, 0] = x
        pos_n[i, 1] = y
        im = inv_m[i] * half
        fx = force[i, 0] + f_ext[i, 0]
        fy = force[i, 1] + f_ext[i, 1]
        vp_n[i, 0] = vx + (2.0 * fx - f_prev[i, 0]) * im
        vp_n[i, 1] = vy + (2.0 * fy - f_prev[i, 1]) * im
        f_prev[i, 0] = fx
        f_prev[i, 1] = fy
        dx = x - ref[i, 0]
        dy = y - ref[i, 1]
        # sqrt is monotonic and correctly rounded: same decision as sqrt(max d^2) > skin/2
        if math.sqrt(dx * dx + dy * dy) > prm[P_HSKIN]:
            status[ST_TRIG0 + 1 - cur] = 1


def _k_clear(counts, status):
    """Empty the cells and clear the flags before a build."""
    c = cuda.grid(1)
    if c < counts.shape[0]:
        counts[c] = 0
    if c == 0:
        status[ST_TRIG0] = 0
        status[ST_TRIG1] = 0
        status[ST_STOP] = 0
        status[ST_NBR_NEED] = 0
        status[ST_CELL_NEED] = 0


def _k_bin(pos, prm, iprm, counts, items, cell_of, status):
    """Cell of each grain (as physics.neighbours.bin_cells) and an atomic slot in it."""
    i = cuda.grid(1)
    if i >= pos.shape[0]:
        return
    ncx = iprm[I_NCX]
    ncy = iprm[I_NCY]
    cx = int(pos[i, 0] / prm[P_SX])
    cy = int(pos[i, 1] / prm[P_SY])
    cx = min(max(cx, 0), ncx - 1)
    cy = min(max(cy, 0), ncy - 1)
    c = cy * ncx + cx
    cell_of[i] = c
    slot = cuda.atomic.add(counts, c, 1)
    if slot < items.shape[1]:
        items[c, slot] = i
    cuda.atomic.max(status, ST_CELL_NEED, slot + 1)


def _k_sort(counts, items):
    """Sort each cell's grains by index (insertion sort of a few entries): the CPU's stable
    counting sort order, whatever order the atomics gave."""
    c = cuda.grid(1)
    if c >= counts.shape[0]:
        return
    m = min(counts[c], items.shape[1])
    for a in range(1, m):
        v = items[c, a]
        b = a - 1
        while b >= 0 and items[c, b] > v:
            items[c, b + 1] = items[c, b]
            b -= 1
        items[c, b + 1] = v


def _k_rows(pos, radius, prm, iprm, counts, items, cell_of, nbr, nnb, ref, status):
    """Neighbour rows in the order of physics.neighbours.build_neighbours; ref = pos."""
    i = cuda.grid(1)
    if i >= pos.shape[0]:
        return
    ncx = iprm[I_NCX]
    ncy = iprm[I_NCY]
    skin = prm[P_SKIN]
    width = nbr.shape[1]
    cap = items.shape[1]
    c = cell_of[i]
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
            for q in range(min(counts[cc], cap)):
                j = items[cc, q]
                if j == i:
                    continue
                dx = pos[j, 0] - xi
                dy = pos[j, 1] - yi
                rc = ri + radius[j] + skin
                if dx * dx + dy * dy < rc * rc:
                    if cnt < width:
                        nbr[i, cnt] = j
                    cnt += 1
    nnb[i] = min(cnt, width)
    ref[i, 0] = xi
    ref[i, 1] = yi
    cuda.atomic.max(status, ST_NBR_NEED, cnt)


def _k_scan(counts, start):
    """Exclusive prefix sum of the cell counts into ``start`` (one block of _SCAN_T threads:
    each sums a contiguous chunk, thread 0 scans the chunk sums). Runs only at re-sorts."""
    t = cuda.threadIdx.x
    nc = counts.shape[0]
    chunk = (nc + _SCAN_T - 1) // _SCAN_T
    lo = t * chunk
    hi = min(lo + chunk, nc)
    acc = 0
    for c in range(lo, hi):
        acc += counts[c]
    sh = cuda.shared.array(_SCAN_T, _INT64)
    sh[t] = acc
    cuda.syncthreads()
    if t == 0:
        run = 0
        for u in range(_SCAN_T):
            v = sh[u]
            sh[u] = run
            run += v
        start[nc] = run
    cuda.syncthreads()
    run = sh[t]
    for c in range(lo, hi):
        start[c] = run
        run += counts[c]


def _k_order(counts, items, start, order):
    """The permutation that sorts grains by cell (== NeighbourList.cell_order())."""
    c = cuda.grid(1)
    if c >= counts.shape[0]:
        return
    b = start[c]
    for q in range(counts[c]):
        order[b + q] = items[c, q]


def _k_gather(S, G, ids, order, S2, G2, ids2):
    """new[k] = old[order[k]] for every per-grain array."""
    k = cuda.grid(1)
    if k >= S.shape[1]:
        return
    o = order[k]
    for f in range(S.shape[0]):
        S2[f, k, 0] = S[f, o, 0]
        S2[f, k, 1] = S[f, o, 1]
    for g in range(G.shape[0]):
        G2[g, k] = G[g, o]
    ids2[k] = ids[o]


_KERNELS = (_k_step, _k_clear, _k_bin, _k_sort, _k_rows, _k_scan, _k_order, _k_gather)


@functools.cache
def _kernels(scan_threads: int) -> types.SimpleNamespace:
    """The kernels compiled for this process's CUDA target (compiled on first launch)."""
    cu = import_cuda()
    import numba

    laws = device_laws()
    bind = {
        "cuda": cu,
        "_d_grain_contacts": laws.grain_contacts,
        "_d_kick_one": laws.kick_one,
        "_SCAN_T": int(scan_threads),
        "_INT64": numba.int64,
    }
    out = {}
    for fn in _KERNELS:
        out[fn.__name__[3:]] = cu.jit(_rebound(fn, _globals_only=True, **bind))
    return types.SimpleNamespace(**out)


# ---------------------------------------------------------------------------------------------
class CudaGrainEngine:
    """Grain steps of a :class:`~grainfall.simulation.Simulation` on a CUDA device.

    Parameters
    ----------
    sim : the simulation whose grain state (at a step boundary) is uploaded. Its arrays are read
        here and written back only by :meth:`sync_to_host`.
    threads_per_block : CUDA block size (default 128; 32 under the simulator).
    check_interval : step kernels launched between two reads of the device status (the only host
        synchronisation of the step loop; default 16). A rebuild found at the end of a batch
        wastes the no-op launches after it, so the best value is about a quarter of the steps
        between rebuilds; the results do not depend on it.
    exact_fp : compile without fused multiply-add contraction so that results are bitwise those
        of the CPU backend (default True); False is a little faster.
    cell_capacity, row_width : initial grains per cell and neighbour row width (both grow on
        overflow; defaults 8 and the simulation's row width). Small values test the regrowth.

    The device copy is the master between :meth:`sync_to_host` calls. After a fluid update on
    the host (which needs ``sync_to_host(full=False)`` first, for pos and vel in the device's
    working order), call :meth:`upload_external`. Parameter changes on the host (``dt``, ``k``,
    ``gamma_lambda``, ``damp``) need :meth:`upload_parameters`.
    """

    def __init__(
        self,
        sim: Simulation,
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
        self.sim = sim
        self.simulator = bool(numba.config.ENABLE_CUDASIM)
        self.tpb = int(threads_per_block or (32 if self.simulator else 128))
        self.check_interval = max(1, int(check_interval))
        self.exact_fp = bool(exact_fp)
        if self.exact_fp and not self.simulator and not _disable_fma_contraction():
            self.exact_fp = False  # cannot patch this numba: results within rounding only
        self._scan_t = 32 if self.simulator else 256
        self._k = _kernels(self._scan_t)
        st = sim.state
        self.n = n = st.n
        nl = sim.nl
        g = nl.grid
        self.ncx, self.ncy = int(g.ncx), int(g.ncy)
        self.nc = self.ncx * self.ncy
        self.reorder_interval = int(sim.cfg.run.reorder_interval)
        self.builds = int(nl.builds)
        self.cur = 0  # which position / predicted-velocity buffer is current
        self._done = 0  # host mirror of status[ST_DONE]
        self._perm_dirty = False  # device working order differs from the host's
        self.steps = 0  # grain steps run on the device by this engine
        self.rebuilds = 0  # neighbour builds done on the device
        self.reorders = 0

        S = np.zeros((NS, n, 2))
        S[S_POS0] = st.pos
        S[S_POS1] = st.pos
        S[S_VP0] = sim.vel_pred
        S[S_VP1] = sim.vel_pred
        S[S_VEL] = st.vel
        S[S_FORCE] = sim.force
        S[S_FPREV] = sim.f_prev
        S[S_FEXT] = sim.f_ext
        S[S_REF] = nl.ref
        G = np.zeros((NG, n))
        G[G_RADIUS] = st.radius
        G[G_INVM] = sim.inv_m
        G[G_MI] = sim.m_inertial
        G[G_PIN] = sim.p_inplane
        G[G_MOV] = sim.max_overlap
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
        self.walls = cuda.to_device(np.ascontiguousarray(sim.walls, np.bool_))
        self.status = cuda.to_device(np.zeros(NST, np.int64))
        self.iprm = cuda.to_device(np.array([self.ncx, self.ncy], np.int64))
        self.prm = cuda.to_device(np.zeros(NP))
        self.upload_parameters()
        self.cap = max(1, int(cell_capacity))
        self.counts = cuda.to_device(np.zeros(self.nc, np.int32))
        self.items = cuda.device_array((self.nc, self.cap), np.int32)
        self.cell_of = cuda.device_array(n, np.int32)
        self._resort: tuple | None = None  # (start, order, S2, G2, ids2), made at first re-sort
        self._step_cfg = self._k.step[self._grid(n), self.tpb]  # launch configuration, reused

    # -----------------------------------------------------------------------------------------
    def _grid(self, count: int) -> int:
        return max(1, (count + self.tpb - 1) // self.tpb)

    def upload_parameters(self) -> None:
        """Copy the simulation's scalar parameters (k, zeta, dt, friction, damping, cell and
        neighbour geometry) to the device."""
        sim = self.sim
        cfg = sim.cfg
        nl = sim.nl
        p = np.zeros(NP)
        p[P_K] = sim.k
        p[P_ZETA] = sim.zeta
        p[P_W] = cfg.width
        p[P_H] = cfg.height
        p[P_GAP] = cfg.cell.gap
        p[P_GL] = sim.gamma_lambda
        p[P_DT] = sim.dt
        p[P_DAMP] = sim.damp
        p[P_HSKIN] = 0.5 * nl.skin
        p[P_SKIN] = nl.skin
        p[P_SX] = nl.grid.sx
        p[P_SY] = nl.grid.sy
        self.prm.copy_to_device(p)

    def upload_external(self, f_ext: np.ndarray, inv_m: np.ndarray, m_inertial: np.ndarray) -> None:
        """Upload the held external force (n, 2) [N], inverse inertial mass (n,) [1/kg] and
        inertial mass (n,) [kg] after a fluid update on the host (32 bytes per grain).

        The arrays must be in the device's working order: call :meth:`sync_to_host` (e.g.
        ``full=False``) before the fluid update."""
        if self._perm_dirty:
            raise RuntimeError(
                "CudaGrainEngine.upload_external: the device re-sorted the grains since the last "
                "sync_to_host(); sync first so the host arrays are in the device's order"
            )
        self.S[S_FEXT].copy_to_device(np.ascontiguousarray(f_ext, np.float64))
        self.G[G_INVM].copy_to_device(np.ascontiguousarray(inv_m, np.float64))
        self.G[G_MI].copy_to_device(np.ascontiguousarray(m_inertial, np.float64))

    # -----------------------------------------------------------------------------------------
    def _launch(self, cur: int, mode: int) -> None:
        self._step_cfg(
            self.S, self.G, self.nbr, self.nnb, self.walls, self.prm, self.status, cur, mode
        )

    def advance(self, n_steps: int) -> None:
        """Run ``n_steps`` grain steps on the device, from a step boundary to a step boundary
        (no fluid coupling). Equivalent to ``Simulation._advance(n_steps)`` on the CPU."""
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
        exactly the permutation of ``Simulation._rebuild``."""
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
        """Neighbour rebuild on the device, as ``Simulation._rebuild``: every
        ``run.reorder_interval`` builds, re-sort the grains by cell first."""
        self.builds += 1
        self.rebuilds += 1
        ri = self.reorder_interval
        if ri > 0 and self.builds % ri == 0:
            self._reorder()
        self._build()

    # -----------------------------------------------------------------------------------------
    def sync_to_host(self, full: bool = True) -> None:
        """Copy the device state into the simulation's arrays.

        ``full=False``: positions, velocities and largest overlaps (40 bytes per grain; what the
        fluid update, the blow-up checks and the snapshots read). ``full=True`` adds everything
        a bitwise CPU continuation or a checkpoint needs: force, predicted velocity, previous
        force, in-plane pressure, the neighbour list (rows, reference positions, build count).
        After a device re-sort the host's per-grain arrays are first permuted to the device's
        working order (``state.ids`` and every per-grain array of the simulation).
        """
        from grainfall.simulation import _PER_GRAIN_1D, _PER_GRAIN_2D

        sim = self.sim
        st = sim.state
        nl = sim.nl
        if self._perm_dirty:
            ids = self.ids.copy_to_host()
            inv = np.empty(self.n, np.int64)
            inv[st.ids] = np.arange(self.n)
            order = inv[ids]
            st.permute(order)
            for name in (*_PER_GRAIN_2D, *_PER_GRAIN_1D, "f_ext", "inv_m", "m_inertial"):
                setattr(sim, name, np.ascontiguousarray(getattr(sim, name)[order]))
            sim.max_overlap = np.ascontiguousarray(sim.max_overlap[order])
            self._perm_dirty = False
        if full:
            S = self.S.copy_to_host()
            G = self.G.copy_to_host()
            pos, vel, mov = S[S_POS0 + self.cur], S[S_VEL], G[G_MOV]
            sim.vel_pred[:] = S[S_VP0 + self.cur]
            sim.force[:] = S[S_FORCE]
            sim.f_prev[:] = S[S_FPREV]
            sim.p_inplane[:] = G[G_PIN]
            nl.ref[:] = S[S_REF]
            nl.nbr = np.ascontiguousarray(self.nbr.copy_to_host())
            nl.nnb[:] = self.nnb.copy_to_host()
            nl.builds = self.builds
        else:
            pos = self.S[S_POS0 + self.cur].copy_to_host()
            vel = self.S[S_VEL].copy_to_host()
            mov = self.G[G_MOV].copy_to_host()
        st.pos[:] = pos
        st.vel[:] = vel
        sim.max_overlap[:] = mov

    def info(self) -> dict[str, Any]:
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
        }
