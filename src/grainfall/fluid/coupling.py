"""The fluid model seen by the driver: deposit, solve, and the fluid terms of Eq. (25).

Niebling et al. 2010, Eq. (25), per grain of radius a (``V_a = pi a^2 h``, ``S_a = pi a^2``)::

    (m + rho_f phi / rho_n) dv/dt = (rho_m - rho_f) V_a g + F_I - grad P / rho_n
                                    + sigma_t S_a / rho_s + F_gamma

This module supplies the fluid terms (buoyancy, ``(rho_m - rho_f) V_a g``, is applied by the grain
core):

* pressure force ``-grad P / rho_n`` with ``1/rho_n = V_a / rho_s2d``: the volume element ``dV`` of
  the fluid is shared among the grains in it in proportion to their volume, so the force density
  ``-grad P`` is fully given to the grains (2D number density ``rho_n = rho_s2d / V_a``);
* fluid-plate stress ``sigma_t S_a / rho_s`` with ``sigma_t = -12 mu phi^-2.5 v_f / h`` (Eq. 17)
  and ``v_f = u - kappa/(phi mu) grad P`` (Eq. 12), with the 3D-equivalent ``rho_s = (2/3)
  rho_s2d`` exactly as Eq. (25) prints it (``fluid.plate_stress_share = "paper"``, the default;
  the paper's check, Sec. III C: 18 % of g at 1 cm/s and rho_s = 0.6 in water). The option
  ``"momentum"`` divides by ``rho_s2d`` instead, the same volume share ``dV = V_a / rho_s2d`` as
  the pressure force (plate area ``dV / h = S_a / rho_s2d``), which makes the plate term the exact
  per-grain share of the stress ``sigma_t / h`` per unit volume; it is 2/3 of the printed term
  (docs/model.md);
* added mass ``rho_f phi / rho_n = rho_f phi V_a / rho_s2d`` (Eqs. 23-25). For the gas ``rho_f`` is
  the configured density (its change with P, below 1e-3 relative, is neglected).

``rho_s2d``, ``grad P`` and ``v_f`` are interpolated to the grain with the deposition kernel
(:mod:`.grid`): ``rho_s2d`` and ``v_f`` with the cell tents, the components of ``grad P`` with the
face tents on which the grain velocity was deposited (so the pressure force is the transpose of the
velocity deposit, which is what makes the drag act on every resolved velocity mode).

*Dilute limit (decision).* ``rho_s2d`` at a grain is bounded below by ``pi a^2 / (dx dy)``, the
solid fraction of the grain spread over one fluid cell: a grain is never given the fluid of more
than one cell (``1/rho_n <= dx dy h``). Interpolated with the cell tents, a lone grain sees its own
deposit only as ``pi a^2/(dx dy) * sum w^2``, which ranges over a factor 4 with the grain's place in
its cell (1/4 at a cell corner, 1 at a centre); the bound replaces that by the same value
everywhere, so the added mass and the pressure and plate forces of a dilute grain do not depend on
where it sits (its terminal velocity is the same to 1 % across a cell, docs/model.md). In packings
(``rho_s2d`` above ~0.13 at 2.5 diameters per cell) the bound is inactive.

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
default 0.25 for the gas, 1.0 for the liquid: :meth:`grainfall.config.FluidConfig.safety`). The
driver also bounds the interval by grain travel (``fluid.travel_fraction``,
``Simulation._next_interval``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange  # noqa: F401 (prange in _grain_force_par)

from grainfall.config import Config, ConfigError
from grainfall.fluid.compressible import advection_dt_limit, gas_system
from grainfall.fluid.grid import (
    Grid,
    _DepositWorkspace,
    _interp_xface,
    _interp_yface,
    _stencil_1d,
    deposit,
    use_parallel,
)
from grainfall.fluid.incompressible import (
    cell_gradient,
    face_gradient,
    face_transmissibility,
    grain_face_flux,
    poisson_rhs,
)
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver, SolveInfo
from grainfall.fluid.permeability import RHO_S_3D_PER_2D, RHO_S_MAX, carman_kozeny, kappa_field

__all__ = ["FluidModel", "make_fluid", "response_time", "RHO_S2D_DENSEST"]

#: densest 2D packing of disks (hexagonal), pi / (2 sqrt 3); rho_s = 0.605
RHO_S2D_DENSEST = math.pi / (2.0 * math.sqrt(3.0))

_FIELD_NAMES = ("P", "rho_s", "rho_s2d", "ux", "uy", "vfx", "vfy", "dpdx", "dpdy")
_STATE_NAMES = ("P", "delta", "rho_s2d", "ux", "uy", "kappa", "phi", "dpdx", "dpdy", "vfx", "vfy")


def response_time(cfg: Config, grain_density: float, grid: Grid | None = None) -> float:
    """Fastest response time of the grains to the fluid, ``tau_min`` [s] (see module docstring).

    Parameters
    ----------
    cfg : configuration (fluid, grains, cell gap, force switches)
    grain_density : rho_m [kg/m^3]
    grid : the fluid grid (built from cfg if not given)

    Returns ``inf`` for ``fluid.model = "none"`` or when every coupling force is switched off.
    """
    fl = cfg.fluid
    if fl.model == "none" or not (fl.forces.pressure or fl.forces.plate_stress):
        return math.inf
    grid = grid if grid is not None else Grid.from_config(cfg)
    a = cfg.mean_radius
    a_min = 0.5 * cfg.grains.diameter_range()[0]
    h = cfg.cell.gap
    mu = fl.viscosity
    rate = 0.0
    lone = math.pi * a_min**2 / grid.cell_area  # the dilute bound of rho_s2d at a grain
    share = RHO_S_3D_PER_2D if fl.plate_stress_share == "paper" else 1.0  # rho_share / rho_s2d
    for rs2 in (RHO_S2D_DENSEST, min(lone, RHO_S2D_DENSEST)):
        rs = RHO_S_3D_PER_2D * rs2
        phi = 1.0 - rs
        drag = 0.0
        if fl.forces.pressure:
            drag += mu / carman_kozeny(rs, a, fl.carman_kozeny_K, fl.rho_s_cutoff)
        if fl.forces.plate_stress:
            drag += 12.0 * mu * phi**-2.5 * (1.0 + rs / phi) / h**2 / share
        inertia = grain_density * rs2 + (fl.density * phi if fl.forces.added_mass else 0.0)
        rate = max(rate, drag / inertia)
    return 1.0 / rate


@njit(cache=True, inline="always", error_model="numpy")
def _grain_force_one(
    p,
    stack,
    gpx,
    gpy,
    pos,
    radius,
    dx,
    dy,
    h,
    mu,
    rho_f,
    sw_pressure,
    sw_plate,
    sw_added,
    plate_paper,
    out_force,
    out_added_mass,
    out_gradp,
):
    """Eq. (25) fluid terms of grain p.

    ``stack`` (ny, nx, 3) = (rho_s2d, vfx, vfy) on the cells (cell tents); ``gpx`` (ny, nx+1) and
    ``gpy`` (ny+1, nx) the face pressure gradient (face tents, the transpose of the velocity
    deposit).
    """
    ny, nx, nf = stack.shape
    cell_area = dx * dy
    x = pos[p, 0]
    y = pos[p, 1]
    i0, fx = _stencil_1d(x, dx, nx)
    j0, fy = _stencil_1d(y, dy, ny)
    rs2 = 0.0
    vx = 0.0
    vy = 0.0
    for jj in range(2):
        j = min(max(j0 + jj, 0), ny - 1)
        wy = (1.0 - fy) if jj == 0 else fy
        for ii in range(2):
            i = min(max(i0 + ii, 0), nx - 1)
            w = wy * ((1.0 - fx) if ii == 0 else fx)
            rs2 += w * stack[j, i, 0]
            vx += w * stack[j, i, 1]
            vy += w * stack[j, i, 2]
    gx = _interp_xface(gpx, x, y, dx, dy)
    gy = _interp_yface(gpy, x, y, dx, dy)
    a = radius[p]
    s_a = math.pi * a * a
    floor = s_a / cell_area  # dilute bound: at most one cell of fluid per grain
    if rs2 < floor:
        rs2 = floor
    rs = RHO_S_3D_PER_2D * rs2
    if rs > RHO_S_MAX:
        rs = RHO_S_MAX
    phi = 1.0 - rs
    dV = s_a * h / rs2  # 1 / rho_n [m^3]
    fxp = 0.0
    fyp = 0.0
    if sw_pressure:
        fxp -= dV * gx
        fyp -= dV * gy
    if sw_plate:
        # sigma_t S_a / rho_s (Eq. 25 as printed, rho_s = (2/3) rho_s2d) or S_a / rho_s2d
        rho_share = rs if plate_paper else rs2
        c = -12.0 * mu / (phi * phi * math.sqrt(phi)) / h * (s_a / rho_share)
        fxp += c * vx
        fyp += c * vy
    out_force[p, 0] = fxp
    out_force[p, 1] = fyp
    out_added_mass[p] = rho_f * phi * dV if sw_added else 0.0
    out_gradp[p, 0] = gx
    out_gradp[p, 1] = gy


@njit(cache=True, parallel=True, error_model="numpy")
def _grain_force_par(
    stack,
    gpx,
    gpy,
    pos,
    radius,
    dx,
    dy,
    h,
    mu,
    rho_f,
    sw_pressure,
    sw_plate,
    sw_added,
    plate_paper,
    out_force,
    out_added_mass,
    out_gradp,
):
    for p in prange(pos.shape[0]):
        _grain_force_one(
            p,
            stack,
            gpx,
            gpy,
            pos,
            radius,
            dx,
            dy,
            h,
            mu,
            rho_f,
            sw_pressure,
            sw_plate,
            sw_added,
            plate_paper,
            out_force,
            out_added_mass,
            out_gradp,
        )


@njit(cache=True, error_model="numpy")
def _grain_force_ser(
    stack,
    gpx,
    gpy,
    pos,
    radius,
    dx,
    dy,
    h,
    mu,
    rho_f,
    sw_pressure,
    sw_plate,
    sw_added,
    plate_paper,
    out_force,
    out_added_mass,
    out_gradp,
):
    for p in range(pos.shape[0]):
        _grain_force_one(
            p,
            stack,
            gpx,
            gpy,
            pos,
            radius,
            dx,
            dy,
            h,
            mu,
            rho_f,
            sw_pressure,
            sw_plate,
            sw_added,
            plate_paper,
            out_force,
            out_added_mass,
            out_gradp,
        )


@njit(cache=True, error_model="numpy")
def _darcy_velocity(ux, uy, k_over_mu, phi, dpdx, dpdy, vfx, vfy, stack, rho_s2d):
    """v_f = u - kappa/(phi mu) grad P (Eq. 12) and the interpolation stack."""
    ny, nx = ux.shape
    for j in range(ny):
        for i in range(nx):
            c = k_over_mu[j, i] / phi[j, i]
            vfx[j, i] = ux[j, i] - c * dpdx[j, i]
            vfy[j, i] = uy[j, i] - c * dpdy[j, i]
            stack[j, i, 0] = rho_s2d[j, i]
            stack[j, i, 1] = vfx[j, i]
            stack[j, i, 2] = vfy[j, i]


class FluidModel:
    """Darcy fluid on the grid, coupled to the grains (Sec. III A-C, Eqs. 9, 12, 14, 17, 21, 25).

    ``fluid.model``: ``"liquid"`` solves Eq. (21) for the head P (starting at 0), ``"gas"`` one
    backward-Euler step of Eq. (14) per update for the full pressure P (starting at
    ``fluid.pressure0``), ``"none"`` only deposits (fields for output) and gives zero forces
    (:func:`make_fluid` returns ``None`` for it instead, which lets a driver skip the fluid).

    Call sequence of the driver, every ``n = coupling_interval(dt, rho_m)`` grain steps::

        fluid.update(pos, vel, radius, n * dt)
        fluid.grain_forces(pos, radius, out_force, out_added_mass, out_gradp)

    and hold ``out_force`` / ``out_added_mass`` for the next n steps.
    """

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        fl = cfg.fluid
        self.model: str = fl.model
        self.grid: Grid = Grid.from_config(cfg)
        g = self.grid
        shape = g.shape
        self._a = cfg.mean_radius
        self._h = cfg.cell.gap
        self._mu = fl.viscosity
        self._tol = fl.tolerance
        self.maxiter = 200
        p0 = fl.pressure0 if self.model == "gas" else 0.0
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
    def coupling_interval(self, dt: float, grain_density: float) -> int:
        """Grain steps per fluid update (module docstring: ``n dt <= tau_min``).

        Parameters
        ----------
        dt : grain time step [s]
        grain_density : rho_m [kg/m^3]

        Returns ``fluid.coupling_interval`` when it is set (> 0) and stable, else the default
        ``max(1, floor(fluid.safety() * tau_min / dt))``. Raises
        :class:`grainfall.config.ConfigError` for an unstable ``fluid.coupling_interval`` (naming
        the largest stable value) or a ``time.dt`` above ``tau_min``.
        """
        fl = self.cfg.fluid
        tau = response_time(self.cfg, grain_density, self.grid)
        if math.isinf(tau):
            return fl.coupling_interval if fl.coupling_interval > 0 else 1000
        if dt > tau:
            raise ConfigError(
                f"time.dt = {dt:.3g} s exceeds the grains' response time to the fluid "
                f"tau = {tau:.3g} s (fluid.model = {fl.model!r}); lower time.dt below {tau:.3g} s"
            )
        n_max = max(1, int(math.floor(tau / dt)))
        if fl.coupling_interval > 0:
            if fl.coupling_interval > n_max:
                raise ConfigError(
                    f"fluid.coupling_interval = {fl.coupling_interval} is unstable: the fluid "
                    "force "
                    f"would be held for {fl.coupling_interval * dt:.3g} s, longer than the grains' "
                    f"response time to the fluid tau = {tau:.3g} s (dt = {dt:.3g} s); the largest "
                    f"stable value is {n_max} (allowed: 0 = automatic, or 1..{n_max})"
                )
            return int(fl.coupling_interval)
        return max(1, int(math.floor(fl.safety() * tau / dt)))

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
        fl = self.cfg.fluid
        kappa_field(
            self.rho_s2d,
            self._a,
            fl.carman_kozeny_K,
            fl.rho_s_cutoff,
            self._mu,
            self.kappa,
            self.phi,
            self.k_over_mu,
        )
        grain_face_flux(self.ux_face, self.uy_face, g.dx, g.dy, self._fx, self._fy)
        if self.model == "liquid":
            face_transmissibility(self.k_over_mu, g.dx, g.dy, self._tx, self._ty)
            poisson_rhs(self._fx, self._fy, self._b)
            self.solver.set_operator(self._tx, self._ty, None)
            self.last_solve = self.solver.solve(self._b, self.P, self._tol, self.maxiter)
        elif self.model == "gas":
            self._gas_step(float(dt_fluid))
        face_gradient(self.P, g.dx, g.dy, self._gpx, self._gpy)
        cell_gradient(self.P, g.dx, g.dy, self.dpdx, self.dpdy)
        _darcy_velocity(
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
        out_force : (n, 2) out, ``-grad P V_a/rho_s2d + sigma_t S_a/rho_s`` [N] (switches in
            ``fluid.forces``; ``rho_s2d`` in the plate term with ``plate_stress_share =
            "momentum"``)
        out_added_mass : (n,) out, ``rho_f phi V_a / rho_s2d`` [kg] (0 if switched off)
        out_gradp : (n, 2) out, grad P interpolated to the grain [Pa/m] (always filled)
        """
        if self.model == "none":
            out_force[:] = 0.0
            out_added_mass[:] = 0.0
            out_gradp[:] = 0.0
            return
        fl = self.cfg.fluid
        kernel = _grain_force_par if use_parallel(pos.shape[0]) else _grain_force_ser
        kernel(
            self._stack,
            self._gpx,
            self._gpy,
            pos,
            radius,
            self.grid.dx,
            self.grid.dy,
            self._h,
            self._mu,
            fl.density,
            bool(fl.forces.pressure),
            bool(fl.forces.plate_stress),
            bool(fl.forces.added_mass),
            fl.plate_stress_share == "paper",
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
        fl = self.cfg.fluid
        kappa_field(
            self.rho_s2d,
            self._a,
            fl.carman_kozeny_K,
            fl.rho_s_cutoff,
            self._mu,
            self.kappa,
            self.phi,
            self.k_over_mu,
        )
        _darcy_velocity(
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


def make_fluid(cfg: Config) -> FluidModel | None:
    """The fluid of a configuration: ``None`` for ``fluid.model = "none"``, else a FluidModel."""
    if cfg.fluid.model == "none":
        return None
    return FluidModel(cfg)


# re-exported for callers that catch solver failures
__all__ += ["FluidSolverError"]
