"""The CUDA engine's side of the fluid coupling: the external force on the device (Eq. 25).

With ``run.device_fluid`` (default) the CUDA engine keeps the fluid on the device
(:class:`grainfall.backends.cuda_fluid.CudaFluidModel`): every coupling interval the fluid reads
the engine's device positions, velocities and radii and writes the held fluid force, grad P and
added mass into the engine's packed arrays (``S[S_FFLUID]``, ``S[S_GRADP]``, ``G[G_MADD]``, so a
re-sort of the grains by cell carries them along). This module then

* :func:`external_kernel`: ``m_inertial = m + m_added``, ``1 / m_inertial`` and
  ``f_ext = f_fluid + (rho_m - rho_f) V_a g e`` per grain, the arithmetic of
  :func:`grainfall.physics.integrate.external_forces` in its order (so bitwise the host's);
* :func:`speed_kernel`: the largest squared grain speed (the driver's travel bound of the next
  interval), a per-block maximum read back as one small array.

Nothing but that small array and the solver's scalars crosses the bus between snapshots.
Importing this module does not import ``numba.cuda``.
"""

from __future__ import annotations

import functools
import types
from typing import Any

import numpy as np

from grainfall.backends.cuda_kernels import (
    G_INVM,
    G_MADD,
    G_MASS,
    G_MI,
    S_FEXT,
    S_FFLUID,
    S_VEL,
    _rebound,
    import_cuda,
)
from grainfall.physics.integrate import ExternalParams

__all__ = ["SPEED_BLOCKS", "coupling_kernels", "external_array"]

#: blocks of the speed reduction (each thread strides over the grains)
SPEED_BLOCKS = 64

# re-bound when the kernels are compiled (coupling_kernels)
cuda: Any = None  # numba.cuda
_T = 128  # block size of the speed reduction (a compile-time constant)
_F64: Any = None  # numba.float64

# ext array: rho_m, g, g_x, g_x (rho_m - rho_f), g_y (rho_m - rho_f)
E_RHO, E_G, E_GX, E_CX, E_CY = range(5)


def external_array(ext: ExternalParams) -> np.ndarray:
    """The device parameters of :func:`external_kernel`; the products ``g_x (rho_m - rho_f)``
    and ``g_y (rho_m - rho_f)`` are formed here as the host's NumPy expression forms them."""
    d = ext.grain_density - ext.rho_f
    return np.array([ext.grain_density, ext.gravity, ext.g_x, ext.g_x * d, ext.g_y * d])


def _k_external(S, G, e):
    """Eq. (25)'s external force and inertial mass of grain i (``external_forces``' order)."""
    i = cuda.grid(1)
    if i >= G.shape[1]:
        return
    mass = G[G_MASS, i]
    mi = mass + G[G_MADD, i]
    G[G_MI, i] = mi
    G[G_INVM, i] = 1.0 / mi
    vol = mass / e[E_RHO]
    fx = S[S_FFLUID, i, 0]
    if e[E_GX] != 0.0:  # only while the cell turns
        fx += e[E_CX] * vol * e[E_G]
    S[S_FEXT, i, 0] = fx
    S[S_FEXT, i, 1] = S[S_FFLUID, i, 1] + e[E_CY] * vol * e[E_G]


def _k_speed(S, out):
    """out[block] = max over this block's grains of v_x^2 + v_y^2 (grid-stride loop)."""
    sh = cuda.shared.array(_T, _F64)
    t = cuda.threadIdx.x
    k = cuda.grid(1)
    n = S.shape[1]
    v = 0.0
    while k < n:
        vx = S[S_VEL, k, 0]
        vy = S[S_VEL, k, 1]
        w = vx * vx + vy * vy
        if w > v:
            v = w
        k += cuda.gridsize(1)
    sh[t] = v
    cuda.syncthreads()
    s = _T // 2
    while s > 0:
        if t < s and sh[t + s] > sh[t]:
            sh[t] = sh[t + s]
        cuda.syncthreads()
        s //= 2
    if t == 0:
        out[cuda.blockIdx.x] = sh[0]


_KERNELS = (_k_external, _k_speed)


@functools.cache
def coupling_kernels(threads: int) -> types.SimpleNamespace:
    """``external`` and ``speed`` compiled for this process's CUDA target; ``threads`` (a power
    of two) is the block size of ``speed``."""
    cu = import_cuda()
    import numba

    if threads & (threads - 1):
        raise ValueError(f"threads must be a power of two, got {threads}")
    bind = {"cuda": cu, "_T": int(threads), "_F64": numba.float64}
    return types.SimpleNamespace(
        **{fn.__name__[3:]: cu.jit(_rebound(fn, _globals_only=True, **bind)) for fn in _KERNELS}
    )
