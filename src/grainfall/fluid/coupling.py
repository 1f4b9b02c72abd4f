"""The fluid model seen by the driver: deposit, solve, and the fluid terms of Eq. (25).

:class:`FluidModel` (Niebling et al. 2010, Sec. III A-C) is built from a :class:`FluidParams`
(:mod:`.params`; a :class:`grainfall.config.Config` is converted with
:meth:`FluidParams.from_config`). Every update deposits the grains on the grid (:mod:`.cic`),
computes the permeability (Eq. 9, :mod:`.permeability`), solves for the pressure (Eq. 21 for the
liquid, :mod:`.incompressible`; Eq. 14 for the gas, :mod:`.compressible`; both with
:mod:`.multigrid`) and the fluid velocity (Eq. 12); the per-grain fluid terms of Eq. (25) --
pressure force, plate stress, added mass, with the dilute bound of rho_s2d at a grain -- are
:mod:`.forces`.

Coupling interval
-----------------
Held fixed for ``n`` grain steps, the fluid force relaxes the grains' velocity towards the fluid's
like a forward-Euler step of length ``n dt`` on ``dv/dt = -(v - v_f) / tau``; it is stable for
``n dt < 2 tau`` and free of overshoot for ``n dt <= tau``. The criterion used here is the latter,
``n dt <= tau_min``, with the fastest response of the discrete coupled problem:

* for a longitudinal mode of the incompressible problem ``grad P = (mu/kappa) u``, so per unit
  volume ``tau = (rho_m rho_s2d + rho_f phi) kappa / mu`` (with added mass), the plate stress
  adding at most ``12 mu phi^-2.5 (1 + rho_s/phi) / h^2`` (times ``rho_s2d / rho_s = 3/2`` for
  the printed share ``S_a / rho_s``) to the rate ``1/tau`` (SPEC's
  ``rho_m rho_s kappa / (phi mu)`` is the same time scale for the 3D-equivalent fraction);
* the rate grows with rho_s above the Carman-Kozeny cutoff and falls with it below, so the extremes
  are the densest packing (hexagonal, ``rho_s2d = 0.9069``) and a lone grain (``rho_s2d =
  pi a_min^2 / (dx dy)``, the dilute bound, kappa at the cutoff); ``tau_min`` is the smaller of
  the two.

The gas is softer than the liquid (its pressure responds by diffusion), so the same bound holds.
The default is ``n = max(1, floor(s * tau_min / dt))`` with ``s = fluid.coupling_safety`` (by
default 0.25 for the gas, 1.0 for the liquid: :meth:`grainfall.config.FluidConfig.safety`,
``FluidParams.coupling_safety``). The
driver also bounds the interval by grain travel (``fluid.travel_fraction``,
``Simulation._next_interval``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from grainfall.errors import ConfigError
from grainfall.fluid.cic import _DepositWorkspace, deposit
from grainfall.fluid.compressible import advection_dt_limit, gas_system
from grainfall.fluid.forces import darcy_velocity, grain_fluid_forces
from grainfall.fluid.grid import Grid
from grainfall.fluid.incompressible import (
    cell_gradient,
    face_gradient,
    face_transmissibility,
    grain_face_flux,
    poisson_rhs,
)
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver, SolveInfo
from grainfall.fluid.params import FluidParams
from grainfall.fluid.permeability import RHO_S_3D_PER_2D, carman_kozeny, kappa_field

if TYPE_CHECKING:
    from grainfall.config import Config

__all__ = ["FluidModel", "make_fluid", "response_time", "RHO_S2D_DENSEST"]

#: densest 2D packing of disks (hexagonal), pi / (2 sqrt 3); rho_s = 0.605
RHO_S2D_DENSEST = math.pi / (2.0 * math.sqrt(3.0))

_FIELD_NAMES = ("P", "rho_s", "rho_s2d", "ux", "uy", "vfx", "vfy", "dpdx", "dpdy")
_STATE_NAMES = ("P", "delta", "rho_s2d", "ux", "uy", "kappa", "phi", "dpdx", "dpdy", "vfx", "vfy")


def _params(params: FluidParams | Config) -> FluidParams:
    """``params`` itself, or the :class:`FluidParams` of a configuration (convenience)."""
    return params if isinstance(params, FluidParams) else FluidParams.from_config(params)


def response_time(
    params: FluidParams | Config, grain_density: float | None = None, grid: Grid | None = None
) -> float:
    """Fastest response time of the grains to the fluid, ``tau_min`` [s] (see module docstring).

    Parameters
    ----------
    params : the fluid parameters (or a configuration, converted with
        :meth:`FluidParams.from_config`)
    grain_density : rho_m [kg/m^3] (default ``params.grain_density``)
    grid : the fluid grid (built from the parameters if not given)

    Returns ``inf`` for the model ``"none"`` or when every coupling force is switched off.
    """
    fp = _params(params)
    if fp.model == "none" or not (fp.pressure_force or fp.plate_stress):
        return math.inf
    rho_m = fp.grain_density if grain_density is None else grain_density
    grid = grid if grid is not None else Grid.from_params(fp)
    a = fp.mean_radius
    a_min = fp.min_radius
    h = fp.gap
    mu = fp.viscosity
    rate = 0.0
    lone = math.pi * a_min**2 / grid.cell_area  # the dilute bound of rho_s2d at a grain
    share = RHO_S_3D_PER_2D if fp.plate_stress_share == "paper" else 1.0  # rho_share / rho_s2d
    for rs2 in (RHO_S2D_DENSEST, min(lone, RHO_S2D_DENSEST)):
        rs = RHO_S_3D_PER_2D * rs2
        phi = 1.0 - rs
        drag = 0.0
        if fp.pressure_force:
            drag += mu / carman_kozeny(rs, a, fp.carman_kozeny_K, fp.rho_s_cutoff)
        if fp.plate_stress:
            drag += 12.0 * mu * phi**-2.5 * (1.0 + rs / phi) / h**2 / share
        inertia = rho_m * rs2 + (fp.density * phi if fp.added_mass else 0.0)
        rate = max(rate, drag / inertia)
    return 1.0 / rate


@njit(cache=True, error_model="numpy")
def _fields_before_solve(
    rho_s2d, a, K, cutoff, mu, kappa, phi, k_over_mu, ux_face, uy_face, dx, dy, fx, fy, liquid,
    tx, ty, b,
):  # fmt: skip
    """The grid fields a solve needs, in one compiled call (the kernels the update called one
    by one from Python): Eq. (9)'s kappa, phi and kappa/mu, the grains' face fluxes, and for the
    liquid the face transmissibilities and the right-hand side of Eq. (21)."""
    kappa_field(rho_s2d, a, K, cutoff, mu, kappa, phi, k_over_mu)
    grain_face_flux(ux_face, uy_face, dx, dy, fx, fy)
    if liquid:
        face_transmissibility(k_over_mu, dx, dy, tx, ty)
        poisson_rhs(fx, fy, b)


@njit(cache=True, error_model="numpy")
def _fields_after_solve(
    P, dx, dy, gpx, gpy, dpdx, dpdy, ux, uy, k_over_mu, phi, vfx, vfy, stack, rho_s2d
):  # fmt: skip
    """grad P on the faces and the cells, and v_f of Eq. (12) with the interpolation stack, in
    one compiled call."""
    face_gradient(P, dx, dy, gpx, gpy)
    cell_gradient(P, dx, dy, dpdx, dpdy)
    darcy_velocity(ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d)


class FluidModel:
    """Darcy fluid on the grid, coupled to the grains (Sec. III A-C, Eqs. 9, 12, 14, 17, 21, 25).

    ``params.model``: ``"liquid"`` solves Eq. (21) for the head P (starting at 0), ``"gas"`` one
    backward-Euler step of Eq. (14) per update for the full pressure P (starting at
    ``params.pressure0``), ``"none"`` only deposits (fields for output) and gives zero forces
    (:func:`make_fluid` returns ``None`` for it instead, which lets a driver skip the fluid).

    Parameters
    ----------
    params : a :class:`FluidParams`; as a convenience a :class:`grainfall.config.Config`, which is
        converted with :meth:`FluidParams.from_config`

    Call sequence of the driver, every ``n = coupling_interval(dt, rho_m)`` grain steps::

        fluid.update(pos, vel, radius, n * dt)
        fluid.grain_forces(pos, radius, out_force, out_added_mass, out_gradp)

    and hold ``out_force`` / ``out_added_mass`` for the next n steps.
    """

    def __init__(self, params: FluidParams | Config) -> None:
        fp = _params(params)
        self.params: FluidParams = fp
        self.model: str = fp.model
        self.grid: Grid = Grid.from_params(fp)
        g = self.grid
        shape = g.shape
        self._a = fp.mean_radius
        self._h = fp.gap
        self._mu = fp.viscosity
        self._tol = fp.tolerance
        self.maxiter = fp.max_iterations
        p0 = fp.pressure0 if self.model == "gas" else 0.0
        self.P = np.full(shape, p0)
        self.delta = np.zeros(shape)
        self.rho_s2d = np.zeros(shape)
        self.ux = np.zeros(shape)
        self.uy = np.zeros(shape)
        self.kappa = np.zeros(shape)
        self.phi = np.ones(shape)
        self.k_over_mu = np.zeros(shape)
        self.dpdx = np.zeros(shape)
        self.dpdy = np.zeros(shape)
        self.vfx = np.zeros(shape)
        self.vfy = np.zeros(shape)
        self._stack = np.zeros((g.ny, g.nx, 3))
        self.ux_face = np.zeros((g.ny, g.nx + 1))
        self.uy_face = np.zeros((g.ny + 1, g.nx))
        self._gpx = np.zeros((g.ny, g.nx + 1))
        self._gpy = np.zeros((g.ny + 1, g.nx))
        self._fx = np.zeros((g.ny, g.nx + 1))
        self._fy = np.zeros((g.ny + 1, g.nx))
        self._tx = np.zeros((g.ny, g.nx + 1))
        self._ty = np.zeros((g.ny + 1, g.nx))
        self._m = np.zeros(shape)
        self._b = np.zeros(shape)
        self._gx = np.zeros(shape)
        self._gy = np.zeros(shape)
        self._ws = _DepositWorkspace()
        self.solver = MultigridSolver(g.nx, g.ny)
        self.n_updates = 0
        self.last_solve: SolveInfo | None = None
        self.last_substeps = 0

    # ------------------------------------------------------------------------------------------
    def coupling_interval(self, dt: float, grain_density: float | None = None) -> int:
        """Grain steps per fluid update (module docstring: ``n dt <= tau_min``).

        Parameters
        ----------
        dt : grain time step [s]
        grain_density : rho_m [kg/m^3] (default ``params.grain_density``)

        Returns ``params.coupling_interval`` when it is set (> 0) and stable, else the default
        ``max(1, floor(params.coupling_safety * tau_min / dt))``. Raises
        :class:`~grainfall.errors.ConfigError` (naming the configuration keys) for an
        unstable ``fluid.coupling_interval`` (naming the largest stable value) or a ``time.dt``
        above ``tau_min``.
        """
        fp = self.params
        tau = response_time(fp, grain_density, self.grid)
        n_set = fp.coupling_interval
        if math.isinf(tau):
            return n_set if n_set > 0 else 1000
        if dt > tau:
            raise ConfigError(
                f"time.dt = {dt:.3g} s exceeds the grains' response time to the fluid "
                f"tau = {tau:.3g} s (fluid.model = {fp.model!r}); lower time.dt below {tau:.3g} s"
            )
        n_max = max(1, int(math.floor(tau / dt)))
        if n_set > 0:
            if n_set > n_max:
                raise ConfigError(
                    f"fluid.coupling_interval = {n_set} is unstable: the fluid force "
                    f"would be held for {n_set * dt:.3g} s, longer than the grains' "
                    f"response time to the fluid tau = {tau:.3g} s (dt = {dt:.3g} s); the largest "
                    f"stable value is {n_max} (allowed: 0 = automatic, or 1..{n_max})"
                )
            return int(n_set)
        return max(1, int(math.floor(fp.coupling_safety * tau / dt)))

    # ------------------------------------------------------------------------------------------
    def update(self, pos: np.ndarray, vel: np.ndarray, radius: np.ndarray, dt_fluid: float) -> None:
        """Deposit the grains, solve for P, and compute grad P and v_f on the grid.

        Parameters
        ----------
        pos, vel : (n, 2) grain positions [m] and velocities [m/s]
        radius : (n,) grain radii [m]
        dt_fluid : time since the previous update [s] (the gas step; unused by the liquid)
        """
        g = self.grid
        deposit(
            g,
            pos,
            vel,
            radius,
            self.rho_s2d,
            self.ux,
            self.uy,
            self.ux_face,
            self.uy_face,
            workspace=self._ws,
        )
        fp = self.params
        liquid = self.model == "liquid"
        _fields_before_solve(
            self.rho_s2d, self._a, fp.carman_kozeny_K, fp.rho_s_cutoff, self._mu, self.kappa,
            self.phi, self.k_over_mu, self.ux_face, self.uy_face, g.dx, g.dy, self._fx, self._fy,
            liquid, self._tx, self._ty, self._b,
        )  # fmt: skip
        if liquid:
            self.solver.set_operator(self._tx, self._ty, None)
            self.last_solve = self.solver.solve(self._b, self.P, self._tol, self.maxiter)
        elif self.model == "gas":
            self._gas_step(float(dt_fluid))
        _fields_after_solve(
            self.P, g.dx, g.dy, self._gpx, self._gpy, self.dpdx, self.dpdy, self.ux, self.uy,
            self.k_over_mu, self.phi, self.vfx, self.vfy, self._stack, self.rho_s2d,
        )  # fmt: skip
        self.n_updates += 1

    def _gas_step(self, dt: float) -> None:
        if not dt > 0.0:
            raise ValueError(f"dt_fluid must be positive for the gas, got {dt}")
        g = self.grid
        lim = advection_dt_limit(self.P, self.phi, self.k_over_mu, self.ux, self.uy)
        nsub = 1 if dt <= 0.9 * lim else int(math.ceil(dt / (0.9 * lim)))
        h = dt / nsub
        for _ in range(nsub):
            gas_system(
                self.P,
                self.phi,
                self.k_over_mu,
                self.ux,
                self.uy,
                self._fx,
                self._fy,
                g.dx,
                g.dy,
                h,
                self._tx,
                self._ty,
                self._m,
                self._b,
                self._gx,
                self._gy,
            )
            self.solver.set_operator(self._tx, self._ty, self._m)
            self.last_solve = self.solver.solve(self._b, self.delta, self._tol, self.maxiter)
            self.P += self.delta
        self.last_substeps = nsub
        pmin = float(self.P.min())
        if not pmin > 0.0:
            raise FluidSolverError(f"gas pressure became non-positive (min {pmin:.3g} Pa)")

    # ------------------------------------------------------------------------------------------
    def grain_forces(
        self,
        pos: np.ndarray,
        radius: np.ndarray,
        out_force: np.ndarray,
        out_added_mass: np.ndarray,
        out_gradp: np.ndarray,
    ) -> None:
        """Fluid terms of Eq. (25) for every grain, from the last :meth:`update`.

        Parameters
        ----------
        pos : (n, 2) grain positions [m]
        radius : (n,) grain radii [m]
        out_force : (n, 2) out, ``-grad P V_a/rho_s2d + sigma_t S_a/rho_s`` [N] (switches
            ``params.pressure_force``, ``plate_stress``; ``rho_s2d`` in the plate term with
            ``plate_stress_share = "momentum"``; :mod:`.forces`)
        out_added_mass : (n,) out, ``rho_f phi V_a / rho_s2d`` [kg] (0 if switched off)
        out_gradp : (n, 2) out, grad P interpolated to the grain [Pa/m] (always filled)
        """
        if self.model == "none":
            out_force[:] = 0.0
            out_added_mass[:] = 0.0
            out_gradp[:] = 0.0
            return
        fp = self.params
        grain_fluid_forces(
            self._stack,
            self._gpx,
            self._gpy,
            pos,
            radius,
            self.grid.dx,
            self.grid.dy,
            self._h,
            self._mu,
            fp.density,
            (fp.pressure_force, fp.plate_stress, fp.added_mass),
            fp.plate_stress_share == "paper",
            out_force,
            out_added_mass,
            out_gradp,
        )

    # ------------------------------------------------------------------------------------------
    def fields(self) -> dict[str, np.ndarray]:
        """Copies of the grid fields, each ``(ny, nx)`` at the cell centres.

        ``P`` [Pa] (head for the liquid, full pressure for the gas), ``rho_s`` (3D-equivalent,
        (2/3) rho_s2d) and ``rho_s2d`` [-], ``ux uy`` grain velocity [m/s], ``vfx vfy`` fluid
        velocity (Eq. 12) [m/s], ``dpdx dpdy`` [Pa/m].
        """
        return {
            "P": self.P.copy(),
            "rho_s": RHO_S_3D_PER_2D * self.rho_s2d,
            "rho_s2d": self.rho_s2d.copy(),
            "ux": self.ux.copy(),
            "uy": self.uy.copy(),
            "vfx": self.vfx.copy(),
            "vfy": self.vfy.copy(),
            "dpdx": self.dpdx.copy(),
            "dpdy": self.dpdy.copy(),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything a bitwise-identical resume needs (arrays; ``n_updates`` as a 0-d array)."""
        d = {k: getattr(self, k).copy() for k in _STATE_NAMES}
        d["n_updates"] = np.array(self.n_updates, dtype=np.int64)
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict` output (same grid)."""
        for k in _STATE_NAMES:
            a = np.asarray(d[k], dtype=np.float64)
            if a.shape != self.grid.shape:
                raise ValueError(
                    f"fluid state {k!r} has shape {a.shape}, expected {self.grid.shape}"
                )
            getattr(self, k)[...] = a
        self.n_updates = int(d.get("n_updates", 0))
        g = self.grid
        face_gradient(self.P, g.dx, g.dy, self._gpx, self._gpy)
        fp = self.params
        kappa_field(
            self.rho_s2d,
            self._a,
            fp.carman_kozeny_K,
            fp.rho_s_cutoff,
            self._mu,
            self.kappa,
            self.phi,
            self.k_over_mu,
        )
        darcy_velocity(
            self.ux,
            self.uy,
            self.k_over_mu,
            self.phi,
            self.dpdx,
            self.dpdy,
            self.vfx,
            self.vfy,
            self._stack,
            self.rho_s2d,
        )


def make_fluid(params: FluidParams | Config) -> FluidModel | None:
    """The fluid of the parameters (or of a configuration): ``None`` for the model ``"none"``,
    else a :class:`FluidModel`."""
    fp = _params(params)
    if fp.model == "none":
        return None
    return FluidModel(fp)


# re-exported for callers that catch solver failures
__all__ += ["FluidSolverError"]
