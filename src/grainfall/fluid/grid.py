"""The fluid grid (Niebling et al. 2010, Sec. III A).

The grid covers the whole cell [0, W] x [0, H] with ``nx * ny`` cell-centred control volumes of
size ``dx * dy`` (nearly square, about ``fluid.cell_diameters`` mean grain diameters, tiling the
cell exactly). Grid fields are stored as ``(ny, nx)`` arrays indexed ``[j, i]`` (row = y).

The grain <-> grid transfer (cloud-in-cell deposition and interpolation, on the cells and on the
staggered faces) is :mod:`grainfall.fluid.cic`, shared with the analysis; its public functions are
re-exported here, as are the serial/parallel switch and its thresholds (:mod:`.twins`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from grainfall.fluid.cic import cic_weight_sums, deposit, interpolate, interpolate_faces
from grainfall.fluid.twins import PARALLEL_MIN_GRAINS, PARALLEL_MIN_THREADS, use_parallel

if TYPE_CHECKING:
    from grainfall.config import Config
    from grainfall.fluid.params import FluidParams

__all__ = [
    "Grid",
    "deposit",
    "interpolate",
    "cic_weight_sums",
    "interpolate_faces",
    "PARALLEL_MIN_GRAINS",
    "PARALLEL_MIN_THREADS",
    "use_parallel",
]


@dataclass(frozen=True)
class Grid:
    """A uniform cell-centred grid over the cell [0, width] x [0, height].

    Attributes
    ----------
    nx, ny : number of cells in x (horizontal) and y (up) [-]
    dx, dy : cell size [m]
    x : (nx,) cell-centre abscissae [m]
    y : (ny,) cell-centre ordinates [m]
    """

    nx: int
    ny: int
    dx: float
    dy: float
    x: np.ndarray
    y: np.ndarray

    @classmethod
    def from_size(cls, width: float, height: float, spacing: float) -> Grid:
        """A grid of cells close to ``spacing`` [m] that tiles ``width x height`` [m] exactly."""
        if width <= 0 or height <= 0 or spacing <= 0:
            raise ValueError("width, height and spacing must be positive")
        nx = max(1, int(round(width / spacing)))
        ny = max(1, int(round(height / spacing)))
        dx = width / nx
        dy = height / ny
        x = (np.arange(nx) + 0.5) * dx
        y = (np.arange(ny) + 0.5) * dy
        return cls(nx=nx, ny=ny, dx=dx, dy=dy, x=x, y=y)

    @classmethod
    def from_params(cls, params: FluidParams) -> Grid:
        """The grid of the fluid parameters: the cell, spacing ``cell_diameters`` x d [m]."""
        return cls.from_size(params.width, params.height, params.grid_spacing)

    @classmethod
    def from_config(cls, cfg: Config) -> Grid:
        """The grid of a :class:`grainfall.config.Config` (convenience: via
        :meth:`FluidParams.from_config <grainfall.fluid.params.FluidParams.from_config>`)."""
        from grainfall.fluid.params import FluidParams

        return cls.from_params(FluidParams.from_config(cfg))

    @property
    def width(self) -> float:
        """Width of the covered box [m]."""
        return self.nx * self.dx

    @property
    def height(self) -> float:
        """Height of the covered box [m]."""
        return self.ny * self.dy

    @property
    def shape(self) -> tuple[int, int]:
        """Shape ``(ny, nx)`` of a grid field."""
        return (self.ny, self.nx)

    @property
    def cell_area(self) -> float:
        """Area of one cell, dx * dy [m^2]."""
        return self.dx * self.dy
