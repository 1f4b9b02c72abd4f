"""What the fluid needs to know: :class:`FluidParams`, a small frozen parameter object (SI units).

The fluid layer (:mod:`grainfall.fluid`) depends on this object only, not on the run's whole
configuration: :meth:`FluidParams.from_config` is the one place where a
:class:`grainfall.config.Config` is read (and the one place in ``fluid/`` that imports
:mod:`grainfall.config`, lazily). Equation numbers: Niebling et al., PRE 82, 011301 (2010).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from grainfall.config import Config

__all__ = ["FluidParams", "FLUID_MODELS", "PLATE_STRESS_SHARES"]

#: the fluid equations: none (deposit only), gas (Eq. 14), liquid (Eq. 21)
FLUID_MODELS = ("none", "gas", "liquid")
#: readings of the plate-stress term of Eq. (25) (see :mod:`grainfall.fluid.forces`)
PLATE_STRESS_SHARES = ("paper", "momentum")


@dataclass(frozen=True)
class FluidParams:
    """The parameters of the fluid model, in SI units.

    Attributes
    ----------
    model : ``"none"``, ``"gas"`` (Eq. 14, full pressure) or ``"liquid"`` (Eq. 21, head)
    width, height : the cell W, H [m] (after ``cell.scale``); the grid tiles it
    gap : plate spacing h [m] (Eq. 17, grain volume ``V_a = pi a^2 h``)
    grain_diameter : mean grain diameter 2a [m] (Carman-Kozeny radius, grid spacing)
    grain_diameter_min : smallest grain diameter [m] (the dilute bound of the response time)
    grain_density : rho_m [kg/m^3] (default of :meth:`FluidModel.coupling_interval`)
    cell_diameters : grid spacing in mean grain diameters [-]
    density : fluid density rho_f [kg/m^3] (added mass, Eq. 25)
    viscosity : mu [Pa s] (Eqs. 12, 17, 21)
    pressure0 : initial gas pressure P0 [Pa] (the gas is ideal and isothermal: its
        compressibility is 1/P, Eq. 14)
    carman_kozeny_K : K of Eq. (9) [-]
    rho_s_cutoff : lower bound of rho_s inside kappa, Eq. (9) [-]
    pressure_force, plate_stress, added_mass : switches of the fluid terms of Eq. (25)
    plate_stress_share : ``"paper"`` (sigma_t S_a / rho_s as printed) or ``"momentum"``
        (sigma_t S_a / rho_s2d)
    tolerance : relative residual of the pressure solve [-]
    max_iterations : multigrid-PCG iterations per solve before it fails [-]
    coupling_interval : grain steps per fluid update; 0 = from the response time [-]
    coupling_safety : coupling interval / response time of the automatic interval [-]
    """

    model: str
    width: float
    height: float
    gap: float
    grain_diameter: float
    grain_diameter_min: float
    grain_density: float
    cell_diameters: float
    density: float
    viscosity: float
    pressure0: float
    carman_kozeny_K: float
    rho_s_cutoff: float
    pressure_force: bool
    plate_stress: bool
    added_mass: bool
    plate_stress_share: str
    tolerance: float
    coupling_safety: float
    coupling_interval: int = 0
    max_iterations: int = 200

    def __post_init__(self) -> None:
        if self.model not in FLUID_MODELS:
            raise ValueError(f"model = {self.model!r}: allowed are {FLUID_MODELS}")
        if self.plate_stress_share not in PLATE_STRESS_SHARES:
            raise ValueError(
                f"plate_stress_share = {self.plate_stress_share!r}: allowed are "
                f"{PLATE_STRESS_SHARES}"
            )
        positive = (
            "width",
            "height",
            "gap",
            "grain_diameter",
            "grain_diameter_min",
            "grain_density",
            "cell_diameters",
            "viscosity",
            "pressure0",
            "carman_kozeny_K",
            "tolerance",
            "coupling_safety",
            "max_iterations",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be > 0")
        if not self.density >= 0:
            raise ValueError(f"density = {self.density!r} must be >= 0 kg/m^3")
        if not 0 < self.rho_s_cutoff < 1:
            raise ValueError(f"rho_s_cutoff = {self.rho_s_cutoff!r} must be in (0, 1)")
        if self.coupling_interval < 0:
            raise ValueError(f"coupling_interval = {self.coupling_interval} must be >= 0")

    @classmethod
    def from_config(cls, cfg: Config) -> FluidParams:
        """The fluid parameters of a :class:`grainfall.config.Config`."""
        fl = cfg.fluid
        return cls(
            model=fl.model,
            width=cfg.width,
            height=cfg.height,
            gap=cfg.cell.gap,
            grain_diameter=cfg.grains.diameter,
            grain_diameter_min=cfg.grains.diameter_range()[0],
            grain_density=cfg.grains.density,
            cell_diameters=fl.cell_diameters,
            density=fl.density,
            viscosity=fl.viscosity,
            pressure0=fl.pressure0,
            carman_kozeny_K=fl.carman_kozeny_K,
            rho_s_cutoff=fl.rho_s_cutoff,
            pressure_force=bool(fl.forces.pressure),
            plate_stress=bool(fl.forces.plate_stress),
            added_mass=bool(fl.forces.added_mass),
            plate_stress_share=fl.plate_stress_share,
            tolerance=fl.tolerance,
            coupling_safety=fl.safety(),
            coupling_interval=int(fl.coupling_interval),
        )

    @property
    def mean_radius(self) -> float:
        """Mean grain radius a [m]."""
        return 0.5 * self.grain_diameter

    @property
    def min_radius(self) -> float:
        """Smallest grain radius [m]."""
        return 0.5 * self.grain_diameter_min

    @property
    def grid_spacing(self) -> float:
        """Target fluid cell size, ``cell_diameters`` x mean diameter [m]."""
        return self.cell_diameters * self.grain_diameter
