"""The CUDA engine's kernels and the device versions of the CPU's per-grain bodies.

Layout of the packed device arrays, :func:`cuda_status` / :func:`import_cuda`, the re-binding of
the plain law bodies (:func:`device_laws`), and the kernels of one grain step, the neighbour
build and the re-sort (plain functions, compiled by :func:`kernels` for this process's CUDA
target). Used by :class:`grainfall.backends.cuda.CudaGrainEngine`; see its module docstring and
docs/gpu.md. Importing this module does not import ``numba.cuda``.
"""

from __future__ import annotations

import functools
import math
import types
from typing import Any

import numpy as np

# ---------------------------------------------------------------------------------------------
# layout of the packed device arrays (few kernel arguments keep the launch overhead low)
# S: (NS, n, 2) float64, per-grain vectors; positions and predicted velocities double-buffered;
# the fluid force and grad P held between fluid updates (written by the device fluid)
S_POS0, S_POS1, S_VP0, S_VP1, S_VEL, S_FORCE, S_FPREV, S_FEXT, S_REF, S_FFLUID, S_GRADP = range(11)
NS = 11
# G: (NG, n) float64, per-grain scalars; mass and added mass for the external force (Eq. 25)
G_RADIUS, G_INVM, G_MI, G_PIN, G_MOV, G_MASS, G_MADD = range(7)
NG = 7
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
    """Return ``numba.cuda``, or raise a ``RuntimeError`` naming ``run.backend``; under the
    simulator, with its shared arrays made thread-safe (:func:`_lock_simulator_shared`)."""
    ok, simulated, msg = cuda_status()
    if not ok:
        raise RuntimeError(
            f"run.backend = 'cuda' is not usable here: {msg}. Use a machine with an NVIDIA GPU "
            f"and driver, or set NUMBA_ENABLE_CUDASIM=1 before numba is imported to run the slow "
            f"CUDA simulator; otherwise {_BACKEND_HINT}"
        )
    from numba import cuda

    if simulated:
        _lock_simulator_shared()
    return cuda


def _lock_simulator_shared() -> None:
    """Make the CUDA simulator's ``cuda.shared.array`` thread-safe (idempotent).

    Numba's simulator (``numba.cuda.simulator.kernelapi.FakeCUDAShared.array``) gives the threads
    of a block one array per calling source line, made on first use by a look-up followed by an
    unlocked store: two threads that both look it up before either stores get two arrays, and a
    block reduction then sums half the block (seen once in ~10 runs of the solver's test as a
    diverged PCG). This is the same method with the look-up and the store under one lock; the
    caller is still found two frames up, so allocations stay keyed by the kernel's line."""
    import sys
    import threading
    import traceback

    from numba.core import types as nbtypes
    from numba.cuda.simulator import kernelapi
    from numba.np import numpy_support

    cls = kernelapi.FakeCUDAShared
    if getattr(cls, "_grainfall_locked", False):
        return
    lock = threading.Lock()

    def array(self, shape, dtype):
        if isinstance(dtype, nbtypes.Type):
            dtype = numpy_support.as_dtype(dtype)
        if shape == 0:  # dynamic shared memory: one buffer for all
            count = self._dynshared_size // dtype.itemsize
            return np.frombuffer(self._dynshared.data, dtype=dtype, count=count)
        caller = traceback.extract_stack(sys._getframe())[-2][0:2]
        with lock:
            res = self._allocations.get(caller)
            if res is None:
                res = np.empty(shape, dtype)
                self._allocations[caller] = res
        return res

    cls.array = array
    cls._grainfall_locked = True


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


def _min2_py(a, b):
    """``min(a, b)`` of two numbers, as the builtin (``a`` when equal)."""
    return b if b < a else a


def _max2_py(a, b):
    """``max(a, b)`` of two numbers, as the builtin (``a`` when equal)."""
    return b if b > a else a


@functools.cache
def _minmax() -> dict[str, Any]:
    """Device ``min``/``max`` of two numbers, re-bound in the device bodies and kernels (grain
    engine and fluid): the builtins' generic overload (``ol_min(*x)``) does not compile for the
    device in Numba 0.68's CUDA target (``Signature mismatch`` at ``compile_ptx``, even for
    ``min(i, n)`` of ints). Same results as the builtins (hence the simulator's bits)."""
    dev = import_cuda().jit(device=True)
    return {"min": dev(_rebound(_min2_py)), "max": dev(_rebound(_max2_py))}


def _device(fn: types.FunctionType, **names: Any):
    """The plain law body ``fn`` as a CUDA device function, with the given global ``names``
    re-bound (:func:`_rebound`) and the builtin ``min``/``max`` re-bound wherever ``fn`` calls
    them (:func:`_minmax`): the grain engine's and the fluid's law bodies."""
    names.update({k: v for k, v in _minmax().items() if k in fn.__code__.co_names})
    return import_cuda().jit(device=True)(_rebound(fn, **names))


def _bin_len_py(cc: int, counts: np.ndarray, items: np.ndarray) -> int:
    """Grains in device bin ``cc`` (at most its capacity)."""
    return min(counts[cc], items.shape[1])


def _bin_item_py(cc: int, q: int, counts: np.ndarray, items: np.ndarray) -> int:
    """The ``q``-th grain of device bin ``cc`` (sorted by index by ``_k_sort``)."""
    return items[cc, q]


@functools.cache
def device_laws() -> types.SimpleNamespace:
    """The per-grain bodies of the CPU path as CUDA device functions: ``normal_force``,
    ``friction_bound``, ``apply_plate_friction``, ``grain_contacts``, ``kick_one``,
    ``forces_one``, ``drift_one``, ``cell_index`` and ``neighbour_row``."""
    from grainfall.physics import contacts, friction, integrate, neighbours, stepper

    dev = _device
    nf = dev(contacts._normal_force_py)
    fb = dev(friction._friction_bound_py)
    pf = dev(friction._apply_plate_friction_py)
    gc = dev(contacts._grain_contacts_py, normal_force=nf)
    ko = dev(integrate._kick_one_py, friction_bound=fb, apply_plate_friction=pf)
    fo = dev(stepper._forces_one_py, grain_contacts=gc, kick_one=ko)
    do = dev(stepper._drift_one_py, kick_one=ko)
    ci = dev(neighbours._cell_index_py)
    bl = dev(_bin_len_py)
    bi = dev(_bin_item_py)
    nr = dev(neighbours._neighbour_row_py, cell_len=bl, cell_item=bi)
    return types.SimpleNamespace(
        normal_force=nf, friction_bound=fb, apply_plate_friction=pf, grain_contacts=gc,
        kick_one=ko, forces_one=fo, drift_one=do, cell_index=ci, neighbour_row=nr,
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
_d_forces_one: Any = None  # device version of physics.stepper._forces_one_py
_d_drift_one: Any = None  # device version of physics.stepper._drift_one_py
_d_cell_index: Any = None  # device version of physics.neighbours._cell_index_py
_d_neighbour_row: Any = None  # device version of physics.neighbours._neighbour_row_py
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
    vel = S[S_VEL]
    force = S[S_FORCE]
    f_ext = S[S_FEXT]
    radius = G[G_RADIUS]
    inv_m = G[G_INVM]
    p_inplane = G[G_PIN]
    dt = prm[P_DT]
    gamma_lambda = prm[P_GL]
    damp = prm[P_DAMP]
    if mode != MODE_DRIFT:  # physics.stepper.forces_kick, one grain
        _d_forces_one(
            i, pos, vel, S[S_VP0 + cur], force, f_ext, inv_m, G[G_MI], radius, p_inplane,
            G[G_MOV], nbr, nnb, prm[P_K], prm[P_ZETA], prm[P_W], prm[P_H], prm[P_GAP], walls,
            gamma_lambda, dt, damp,
        )  # fmt: skip
        if i == 0:
            status[ST_DONE] += 1
    if mode != MODE_FORCES:  # physics.stepper.kick_drift_displacement, one grain
        d2 = _d_drift_one(
            i, pos, S[S_POS0 + 1 - cur], vel, S[S_VP0 + 1 - cur], S[S_FPREV], force, f_ext,
            inv_m, radius, p_inplane, S[S_REF], gamma_lambda, dt, damp,
        )  # fmt: skip
        # sqrt is monotonic and correctly rounded: same decision as sqrt(max d^2) > skin/2
        if math.sqrt(d2) > prm[P_HSKIN]:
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
    c = _d_cell_index(pos[i, 0], pos[i, 1], prm[P_SX], prm[P_SY], iprm[I_NCX], iprm[I_NCY])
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
    cnt = _d_neighbour_row(
        i, pos, radius, prm[P_SKIN], cell_of[i], iprm[I_NCX], iprm[I_NCY], counts, items, nbr
    )
    width = nbr.shape[1]
    nnb[i] = min(cnt, width)
    ref[i, 0] = pos[i, 0]
    ref[i, 1] = pos[i, 1]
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
def kernels(scan_threads: int) -> types.SimpleNamespace:
    """The kernels compiled for this process's CUDA target (compiled on first launch)."""
    cu = import_cuda()
    import numba

    laws = device_laws()
    bind = {
        "cuda": cu,
        "_d_forces_one": laws.forces_one,
        "_d_drift_one": laws.drift_one,
        "_d_cell_index": laws.cell_index,
        "_d_neighbour_row": laws.neighbour_row,
        "_SCAN_T": int(scan_threads),
        "_INT64": numba.int64,
        **_minmax(),
    }
    out = {}
    for fn in _KERNELS:
        out[fn.__name__[3:]] = cu.jit(_rebound(fn, _globals_only=True, **bind))
    return types.SimpleNamespace(**out)
