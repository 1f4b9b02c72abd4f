"""The fluid coupling seen from an engine, on the host: one fluid update and the external force.

Every coupling interval the driver (:class:`grainfall.simulation.Simulation`) asks its engine for
one fluid update (``Engine.couple_fluid``): deposit the grains, solve for the pressure, the fluid
terms of Eq. (25) at every grain, and the external force ``f_ext`` with the inertial mass
(:func:`grainfall.physics.integrate.external_forces`), held for the next interval. The CPU engine
and the CUDA engine with ``run.device_fluid = false`` do it on the host arrays with the functions
here; the CUDA engine's device path is :mod:`grainfall.backends.cuda_coupling`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from grainfall.physics.integrate import ExternalParams, external_forces

if TYPE_CHECKING:  # pragma: no cover
    from grainfall.fluid import FluidModel
    from grainfall.state import State

__all__ = ["host_couple", "host_external", "max_speed2"]


def max_speed2(vel: np.ndarray) -> float:
    """The largest squared grain speed ``max_i (v_x^2 + v_y^2)`` [m^2/s^2] (0 for no grains)."""
    return float(_max_speed2(vel))


@njit(cache=True)
def _max_speed2(vel: np.ndarray) -> float:
    """:func:`max_speed2` in one compiled pass (the maximum is exact: any order gives it; a NaN
    speed is returned as NaN, as NumPy's maximum returned it)."""
    v = 0.0
    for i in range(vel.shape[0]):
        w = vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1]
        if w != w:
            return w
        if w > v:
            v = w
    return v


def host_external(state: State, ext: ExternalParams) -> None:
    """``state.f_ext``, ``inv_m`` and ``m_inertial`` from the held fluid terms ``state.f_fluid``,
    ``m_added`` and gravity with buoyancy (Eq. 25; :func:`external_forces`), in place."""
    st = state
    external_forces(
        st.mass, st.m_added, st.f_fluid, ext.grain_density, ext.rho_f, ext.gravity, ext.g_x,
        ext.g_y, st.f_ext, st.inv_m, st.m_inertial,
    )  # fmt: skip


def host_couple(state: State, fluid: FluidModel, dt_fluid: float, ext: ExternalParams) -> float:
    """One fluid update on the host arrays of ``state`` (``FluidModel.update`` with ``dt_fluid``
    [s] since the last one, ``grain_forces``), then :func:`host_external`. Returns
    :func:`max_speed2` of the grains [m^2/s^2] (the driver's travel bound of the interval)."""
    st = state
    fluid.update(st.pos, st.vel, st.radius, dt_fluid)
    fluid.grain_forces(st.pos, st.radius, st.f_fluid, st.m_added, st.gradp)
    host_external(st, ext)
    return max_speed2(st.vel)
