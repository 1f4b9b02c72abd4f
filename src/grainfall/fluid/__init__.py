"""The interstitial fluid: grid transfer, permeability, pressure solvers, grain coupling.

Niebling et al. 2010, Sec. III A-C. ``FluidModel`` (in :mod:`.coupling`) is what the driver uses,
built from a ``FluidParams`` (:mod:`.params`); the other modules hold pure kernels, among them the
cloud-in-cell transfer :mod:`.cic` shared with the analysis. See ``docs/fluid.md``.
"""

from __future__ import annotations

from grainfall.fluid.coupling import FluidModel, make_fluid, response_time
from grainfall.fluid.grid import Grid
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver
from grainfall.fluid.params import FluidParams

__all__ = [
    "FluidModel",
    "FluidParams",
    "FluidSolverError",
    "Grid",
    "MultigridSolver",
    "make_fluid",
    "response_time",
]
