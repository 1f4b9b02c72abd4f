"""The interstitial fluid: grid transfer, permeability, pressure solvers, grain coupling.

Niebling et al. 2010, Sec. III A-C. ``FluidModel`` (in :mod:`.coupling`) is what the driver uses;
the other modules hold pure kernels. See ``docs/fluid.md``.
"""

from __future__ import annotations

from grainfall.fluid.coupling import FluidModel, make_fluid, response_time
from grainfall.fluid.grid import Grid
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver

__all__ = [
    "FluidModel",
    "FluidSolverError",
    "Grid",
    "MultigridSolver",
    "make_fluid",
    "response_time",
]
