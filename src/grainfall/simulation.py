"""The one stateful driver: :class:`Simulation`.

It owns the :class:`~grainfall.state.State`, the neighbour list, the fluid model and the run
directory writer, and runs the step loop of docs/architecture.md:

- each grain step: velocity Verlet (kick + drift, contact forces at the new positions, kick),
  with plate friction inside each kick and the neighbour list rebuilt when a grain moved more than
  skin/2 (re-sorting grains by cell every ``run.reorder_interval`` builds);
- every ``n`` steps: the fluid solve and the fluid forces of Eq. (25), held for the next n steps;
  ``n`` is bounded by the grains' response time to the fluid and by grain travel (the fastest
  grain moves at most ``fluid.travel_fraction`` of a fluid cell between updates), and is chosen
  anew after every update;
- on schedule: snapshots (simulated time), checkpoints (every snapshot and every
  ``output.checkpoint_wall`` seconds), progress, blow-up checks.

Results are bitwise reproducible from the seed, independent of the number of threads (each grain
sums its own contacts in a fixed order), and a resumed run equals an uninterrupted one.
"""

from __future__ import annotations

import math
import time as _time
from pathlib import Path
from typing import Any

import numpy as np

from grainfall.config import Config, ConfigError
from grainfall.packing import assign_colours, initial_state, level
from grainfall.physics.contacts import contact_forces, contact_time, damping_ratio
from grainfall.physics.integrate import kick
from grainfall.physics.neighbours import NeighbourList
from grainfall.physics.stepper import STATUS_DONE, STATUS_OVERFLOW, advance
from grainfall.state import State

__all__ = ["Simulation", "BlowUpError", "default_stiffness"]

_PER_GRAIN_2D = ("force", "f_fluid", "gradp", "vel_pred", "f_prev")
_PER_GRAIN_1D = ("p_inplane", "m_added")


class BlowUpError(RuntimeError):
    """The simulation became unphysical; the message says which setting to change."""


def default_stiffness(cfg: Config, n_grains: int) -> float:
    """Spring constant k [N/m] so that the largest overlap under the full column's weight is
    ``contacts.target_overlap`` x a (Sec. III B: grains approximately hard).

    The load on the lowest contact of a one-grain-wide column is its weight in the fluid,
    ``(rho_m - rho_f) g h 2a H_p phi``, with the packing height H_p and area fraction phi.
    """
    if cfg.contacts.stiffness is not None:
        return float(cfg.contacts.stiffness)
    a = cfg.mean_radius
    rho_f = cfg.fluid.density if (cfg.fluid.model != "none" and cfg.fluid.forces.buoyancy) else 0.0
    drho = max(cfg.grains.density - rho_f, 0.05 * cfg.grains.density)
    d2 = cfg.grains.diameter**2 * (1.0 + cfg.grains.polydispersity**2 / 3.0)
    phi = 0.83
    h_pack = min(n_grains * math.pi / 4.0 * d2 / (cfg.width * phi), cfg.height)
    g = max(cfg.time.gravity, 1e-3)
    load = drho * g * cfg.cell.gap * 2.0 * a * h_pack * phi
    return load / (cfg.contacts.target_overlap * a)


class Simulation:
    """A granular Rayleigh-Taylor simulation (Niebling et al. 2010).

    Parameters
    ----------
    config : the validated configuration.
    out : run directory to write (snapshots, checkpoints); None runs in memory only.
    state : start from this state instead of making the deposited, flipped packing.
    progress : show a progress bar (default ``config.output.progress``).

    Example
    -------
    >>> sim = Simulation(grainfall.preset("water", **{"cell.scale": 0.1}), out="runs/w1")
    >>> sim.run(until=0.5)
    """

    def __init__(
        self,
        config: Config,
        out: str | Path | None = None,
        *,
        state: State | None = None,
        progress: bool | None = None,
        _resume: dict[str, np.ndarray] | None = None,
        _writer: Any = None,
    ) -> None:
        self.cfg = config
        self.progress = config.output.progress if progress is None else progress
        self._set_threads()
        # the run directory's writer (it holds the directory's lock; see grainfall.io.rundir)
        self.writer = _writer
        if out is not None and _writer is None:
            from grainfall.io.rundir import RunWriter

            self.writer = RunWriter(out, config, resume=_resume is not None)
        self.walls = np.ones(4, np.bool_)
        self.fluid = None
        self.n_couple = 0
        self.n_tau = 0
        self._fluid_step = 0
        self._couple_stats = np.zeros(3, np.int64)  # updates, sum of n, min n
        self._couple_max = 0
        self._snap_idx = 0
        self.engine = None
        if _resume is not None:
            try:
                self._load_checkpoint(_resume)
                self._start_engine()
            except BaseException:
                if self.writer is not None:
                    self.writer.release()
                raise
            return
        try:
            if state is None:
                state = initial_state(config)
                self._setup(state)
                self._deposit()
            else:
                self._setup(state)
            self._start_fluid()
            self._turn_cell()
            self._start_engine()
        except BaseException as err:
            if self.writer is not None:
                self.writer.set_status(f"failed: {err}")
                self.writer.release()
            raise
        if self.writer is not None:
            self.writer.update_meta(**self.info())

    # ---------------------------------------------------------------------------------------
    # set-up
    def _set_threads(self) -> None:
        import numba

        want = self.cfg.run.threads or numba.config.NUMBA_NUM_THREADS
        numba.set_num_threads(min(want, numba.config.NUMBA_NUM_THREADS))
        self.threads = numba.get_num_threads()
        if self.cfg.run.backend == "cuda":
            from grainfall.backends.cuda_grains import cuda_status

            ok, _, msg = cuda_status()
            if not ok:  # refuse before the (CPU) deposition, not after
                raise ConfigError(
                    f"run.backend = 'cuda' is not usable here: {msg} (allowed here: 'cpu')"
                )

    def _setup(self, state: State) -> None:
        cfg = self.cfg
        self.state = state
        n = state.n
        if n == 0:
            raise ConfigError("grains.count: the packing has no grains (allowed: >= 1)")
        final_r = state.extra.get("final_radius", state.radius)
        self.k = default_stiffness(cfg, n)
        self.zeta = damping_ratio(cfg.contacts.restitution)
        m_min = float(state.mass.min())
        self.t_contact = contact_time(self.k, 0.5 * m_min, self.zeta)
        self.dt = (
            float(cfg.time.dt) if cfg.time.dt is not None else cfg.time.safety * self.t_contact
        )
        if self.dt > 0.3 * self.t_contact:
            raise ConfigError(
                f"time.dt = {self.dt:.3g} s is too large for the contact time "
                f"{self.t_contact:.3g} s (allowed: <= {0.3 * self.t_contact:.3g} s)"
            )
        rho_f = cfg.fluid.density if cfg.fluid.model != "none" else 0.0
        self.rho_f_buoy = rho_f if cfg.fluid.forces.buoyancy else 0.0
        self.gravity = cfg.time.gravity
        a_max = float(np.max(final_r))
        skin = cfg.run.neighbour_skin * cfg.grains.diameter
        self.nl = NeighbourList(n, cfg.width, cfg.height, a_max, skin)
        for name in _PER_GRAIN_2D:
            setattr(self, name, np.zeros((n, 2)))
        for name in _PER_GRAIN_1D:
            setattr(self, name, np.zeros(n))
        self.max_overlap = np.zeros(n)
        self.f_ext = np.zeros((n, 2))
        self.inv_m = np.zeros(n)
        self.m_inertial = np.zeros(n)
        self.gamma_lambda = cfg.friction.gamma_lambda if cfg.friction.enabled else 0.0
        self.damp = 0.0
        self.g_sign = -1.0
        self.g_x = 0.0  # horizontal gravity component / g, while the cell turns
        self._update_masses()
        self.nl.build(state.pos, state.radius)
        self._compute_forces(initial=True)

    def _update_masses(self) -> None:
        st = self.state
        self.m_inertial[:] = st.mass + self.m_added
        self.inv_m[:] = 1.0 / self.m_inertial
        # gravity with buoyancy (rho_m - rho_f) V_a g (Eq. 25) plus the fluid force
        vol = st.mass / self.cfg.grains.density
        self.f_ext[:, 0] = self.f_fluid[:, 0]
        if self.g_x != 0.0:  # only while the cell turns (flip.duration > 0)
            self.f_ext[:, 0] += (
                self.g_x * (self.cfg.grains.density - self.rho_f_buoy) * vol * self.gravity
            )
        self.f_ext[:, 1] = (
            self.f_fluid[:, 1]
            + self.g_sign * (self.cfg.grains.density - self.rho_f_buoy) * vol * self.gravity
        )

    def _compute_forces(self, initial: bool = False) -> None:
        st = self.state
        if initial:
            self.vel_pred[:] = st.vel
            self.f_prev[:] = 0.0
        contact_forces(
            st.pos, self.vel_pred, st.radius, self.m_inertial, self.nl.nbr, self.nl.nnb, self.k,
            self.zeta, self.cfg.width, self.cfg.height, self.cfg.cell.gap, self.dt, self.walls,
            self.force, self.p_inplane, self.max_overlap,
        )  # fmt: skip

    def _deposit(self) -> None:
        """Dry deposition against the top wall (gravity up), then the instantaneous flip.

        SPEC §2 and docs/model.md ("Initial state"): from the random placement of
        :func:`grainfall.packing.initial_state`, the radii grow to size over
        ``deposition.growth_time`` contact times while the grains fall towards the top wall with a
        light damping (``deposition.rain_damping``), the packing settles with
        ``deposition.damping`` until the rms speed is below ``deposition.settle_velocity``, is
        levelled to ``cell.fill_fraction`` (:func:`grainfall.packing.level`) and settles again.
        Raises ConfigError naming ``deposition.max_time`` if it does not settle in time.
        """
        cfg = self.cfg
        dep = cfg.deposition
        st = self.state
        wall0 = _time.monotonic()
        # radii in permanent grain order: the working order changes when grains are re-sorted
        final_r = st.permanent(st.extra.pop("final_radius"))
        r0 = st.permanent(st.radius)
        saved_gl, saved_g = self.gamma_lambda, self.g_sign
        n_grow = max(1, int(dep.growth_time * self.t_contact / self.dt))
        n_max = max(n_grow + 1, int(dep.max_time / self.dt))
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(desc="deposition", unit=" steps", dynamic_ncols=True,
                       bar_format="{desc}: {n} steps [{elapsed}, {rate_fmt}{postfix}]")  # fmt: skip

        def deposition_mode(damping: float, friction: bool = True) -> None:
            # no friction while the radii grow: it would lock the growing overlaps in
            self.gamma_lambda = dep.gamma_lambda if friction else 0.0
            self.g_sign = +1.0
            self.damp = damping / self.t_contact
            self._update_masses()

        def settle(step: int, phase: str, speed: float, strict: bool = True) -> int:
            """Step until the rms speed is below ``speed``; past ``n_max`` steps raise (strict) or
            return."""
            vrms = float(np.sqrt((st.vel**2).sum(axis=1).mean()))
            while step < n_max:
                self._advance(200)
                step += 200
                vrms = float(np.sqrt((st.vel**2).sum(axis=1).mean()))
                self._check(where="deposition")
                if bar is not None:
                    bar.set_postfix_str(f"{phase}, rms speed {vrms:.2g} m/s", refresh=False)
                    bar.update(step - bar.n)
                if vrms < speed:
                    return step
            if not strict:
                return step
            raise ConfigError(
                f"the deposition did not settle within deposition.max_time = {dep.max_time} s "
                f"({phase}: rms speed {vrms:.3g} m/s > deposition.settle_velocity = "
                f"{dep.settle_velocity} m/s); raise deposition.max_time or deposition.damping"
            )

        deposition_mode(dep.rain_damping, friction=False)
        step = 0
        while step <= n_grow:
            # growing radii change contact distances without moving grains: rebuild the
            # neighbour list with every growth increment so no contact is missed
            st.radius[:] = (r0 + (final_r - r0) * min(1.0, step / n_grow))[st.ids]
            self.nl.build(st.pos, st.radius)
            self._advance(10)
            step += 10
            if bar is not None and step % 2000 == 0:
                bar.set_postfix_str("growth", refresh=False)
                bar.update(step - bar.n)
        st.radius[:] = final_r[st.ids]
        self.nl.build(st.pos, st.radius)
        # the rain: until the grains have reached the packing (rms speed below 20x the settled one)
        deposition_mode(dep.rain_damping)
        step = settle(step, "rain", 20.0 * dep.settle_velocity, strict=False)
        deposition_mode(dep.damping)
        step = settle(step, "settling", dep.settle_velocity)
        n_before = st.n
        if dep.level:
            levelled = level(st, cfg)
            if levelled is not st:
                self._setup(levelled)
                st = self.state
                self._sort_by_cell()  # the levelled state is in (random) permanent order
                deposition_mode(dep.damping)
                step = settle(step, "settling after levelling", dep.settle_velocity)
        if dep.compaction:
            # frictionless settling: the contacts take the whole weight (the compacted packing)
            deposition_mode(dep.damping, friction=False)
            step = settle(step, "compaction", dep.settle_velocity)
        if bar is not None:
            bar.update(step - bar.n)
            bar.close()
        self._compute_forces(initial=True)
        med = float(np.median(self.max_overlap))
        if med > 5.0 * cfg.contacts.target_overlap:
            raise ConfigError(
                f"the deposition left an over-compressed packing (median overlap {med:.3g} a); "
                f"lower cell.fill_fraction (now {cfg.cell.fill_fraction}) or grains.count"
            )
        self.deposition = {
            "deposition_steps": step,
            "deposition_time": step * self.dt,
            "deposition_settled": True,
            "deposition_wall_seconds": _time.monotonic() - wall0,
            "deposition_removed_grains": n_before - st.n,
        }
        # the flip
        self.damp = 0.0
        self.gamma_lambda, self.g_sign = saved_gl, saved_g
        st.vel[:] = 0.0
        st.t = 0.0
        st.step = 0
        assign_colours(st, cfg.grains.layers)
        ys = st.pos[:, 1] - st.radius
        self.deposition["packing_bottom"] = float(np.quantile(ys, 0.001))
        self.deposition["fill_fraction"] = 1.0 - self.deposition["packing_bottom"] / cfg.height
        from grainfall.analysis.packing import packing_metrics

        m = packing_metrics(
            st.pos[:, 0], st.pos[:, 1], st.radius, cfg.width, cfg.height,
            fill_target=cfg.cell.fill_fraction,
        )  # fmt: skip
        self.packing = m
        self.deposition.update({f"packing_{k}": v for k, v in m.to_dict().items()})
        self._update_masses()
        self.nl.build(st.pos, st.radius)
        self._compute_forces(initial=True)

    def _turn_cell(self) -> None:
        """The flip as a rotation of the cell over ``flip.duration`` seconds (an option; the
        default is the instant flip, SPEC §2).

        The gravity direction turns from the deposition's (towards the top wall, +y) through
        ``flip.through`` (+x or -x) to -y in ``flip.gravity_updates`` steps, with plate friction
        and the fluid acting; time is then counted from the end of the turn (t = 0 when the cell
        is upside down, as the paper's times are "after the cell has been flipped"), and the
        grains keep the velocities they have. Centrifugal and Coriolis forces are left out
        (|omega| = pi / 0.2 s: omega^2 r < 0.2 g over the cell).
        """
        fl = self.cfg.flip
        if fl.duration <= 0.0:
            return
        st = self.state
        side = 1.0 if fl.through == "+x" else -1.0
        k = fl.gravity_updates
        n_total = max(k, int(round(fl.duration / self.dt)))
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=n_total, desc="turning the cell", unit=" steps", dynamic_ncols=True)
        done = 0
        for i in range(1, k + 1):
            theta = math.pi * (i - 0.5) / k  # gravity's angle from +y over this part of the turn
            self.g_x = side * math.sin(theta)
            self.g_sign = math.cos(theta)
            self._update_masses()
            n = n_total * i // k - done
            self.step(n)
            done += n
            if bar is not None:
                bar.update(n)
        if bar is not None:
            bar.close()
        self.g_x, self.g_sign = 0.0, -1.0
        self._update_masses()
        self._fluid_step -= st.step  # the fluid schedule carries on across the new time origin
        st.step = 0
        st.t = 0.0
        self.deposition = {**getattr(self, "deposition", {}), "flip_duration": fl.duration,
                           "flip_steps": n_total}  # fmt: skip

    def _start_engine(self) -> None:
        """The device engine for ``run.backend = "cuda"`` (deposition stays on the CPU)."""
        if self.cfg.run.backend == "cuda":
            from grainfall.backends.cuda_grains import CudaGrainEngine

            self.engine = CudaGrainEngine(self)

    def _start_fluid(self) -> None:
        cfg = self.cfg
        if cfg.fluid.model == "none":
            return
        from grainfall.fluid.coupling import FluidModel

        self.fluid = FluidModel(cfg)
        self.n_tau = self.fluid.coupling_interval(self.dt, cfg.grains.density)
        self.n_couple = self.n_tau
        self._fluid_step = self.state.step
        self._fluid_update(self.n_tau)

    def _fluid_update(self, n_steps: int) -> None:
        """Fluid solve after ``n_steps`` grain steps, its forces, and the next interval."""
        st = self.state
        self.fluid.update(st.pos, st.vel, st.radius, n_steps * self.dt)
        self.fluid.grain_forces(st.pos, st.radius, self.f_fluid, self.m_added, self.gradp)
        self._update_masses()
        self._fluid_step = st.step
        self.n_couple = self._next_interval()
        cs = self._couple_stats
        cs[0] += 1
        cs[1] += self.n_couple
        cs[2] = self.n_couple if cs[0] == 1 else min(int(cs[2]), self.n_couple)
        self._couple_max = max(self._couple_max, self.n_couple)

    def _next_interval(self) -> int:
        """Grain steps to the next fluid update: ``min(n_tau, n_travel)``.

        ``n_tau`` is the response-time bound (``FluidModel.coupling_interval``); ``n_travel`` lets
        the fastest grain move at most ``fluid.travel_fraction`` of a fluid cell,
        ``floor(f min(dx, dy) / (v_max dt))``, from its speed at this update. The interval at most
        doubles from one update to the next, so grains that speed up within an interval are
        caught at the next one (``fluid.travel_fraction = 0`` switches the travel bound off).
        """
        frac = self.cfg.fluid.travel_fraction
        n = self.n_tau
        if frac > 0.0 and self.state.n:
            v2 = float(np.max(np.einsum("ij,ij->i", self.state.vel, self.state.vel)))
            if v2 > 0.0:
                g = self.fluid.grid
                n_travel = frac * min(g.dx, g.dy) / (math.sqrt(v2) * self.dt)
                n = min(n, max(1, int(n_travel)))
            if self.n_couple > 0:
                n = min(n, 2 * self.n_couple)
        return max(1, n)

    # ---------------------------------------------------------------------------------------
    # stepping
    def _rebuild(self) -> None:
        """Neighbour rebuild; every ``run.reorder_interval`` builds, re-sort grains by cell."""
        st = self.state
        nl = self.nl
        nl.build(st.pos, st.radius)
        ri = self.cfg.run.reorder_interval
        if ri > 0 and nl.builds % ri == 0:
            self._sort_by_cell()

    def _sort_by_cell(self) -> None:
        """Re-order the grains (and every per-grain array) by neighbour cell, for memory locality;
        the neighbour list must be current. Rebuilds it without counting a build."""
        st = self.state
        order = self.nl.cell_order()
        st.permute(order)
        for name in (*_PER_GRAIN_2D, *_PER_GRAIN_1D, "f_ext", "inv_m", "m_inertial", "max_overlap"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name)[order]))
        self.nl.build(st.pos, st.radius, count=False)

    def _advance(self, n: int) -> None:
        """``n`` grain steps in the compiled loop (no fluid coupling, no writers)."""
        if self.engine is not None:
            self.engine.advance(n)
            return
        st = self.state
        nl = self.nl
        g = nl.grid
        done = 0
        while done < n:
            s, status = advance(
                n - done, st.pos, st.vel, self.vel_pred, self.f_prev, self.force, self.f_ext,
                self.inv_m, self.m_inertial, st.radius, self.p_inplane, self.max_overlap,
                nl.nbr, nl.nnb, nl.ref, nl.counter, self.cfg.run.reorder_interval, nl.skin,
                g.sx, g.sy, g.ncx, g.ncy, self.k, self.zeta, self.cfg.width, self.cfg.height,
                self.cfg.cell.gap, self.walls, self.gamma_lambda, self.dt, self.damp,
            )  # fmt: skip
            done += s
            if status == STATUS_DONE:
                break
            # the step's drift is done; finish it after the rebuild the loop handed back
            if status == STATUS_OVERFLOW:
                nl.builds -= 1
            self._rebuild()
            self._compute_forces()
            kick(
                st.vel, self.force, self.f_ext, self.inv_m, st.radius, self.p_inplane,
                self.gamma_lambda, self.dt, self.damp,
            )  # fmt: skip
            done += 1

    def step(self, n: int = 1) -> None:
        """Advance ``n`` grain steps (with fluid coupling, without writers)."""
        st = self.state
        end = st.step + n
        while st.step < end:
            m = end - st.step
            if self.fluid is not None:
                m = min(m, self._fluid_step + self.n_couple - st.step)
            self._advance(m)
            st.step += m
            st.t = st.step * self.dt
            if self.fluid is not None and st.step == self._fluid_step + self.n_couple:
                if self.engine is not None:
                    self.engine.sync_to_host(full=False)
                self._fluid_update(self.n_couple)
                if self.engine is not None:
                    self.engine.upload_external(self.f_ext, self.inv_m, self.m_inertial)
        if self.engine is not None:
            self.engine.sync_to_host(full=False)
        self._check()

    def _check(self, where: str = "run") -> None:
        """Blow-up checks: NaN, grains leaving the cell, overlaps beyond the bound."""
        st = self.state
        cfg = self.cfg
        t = st.t
        if not np.isfinite(st.pos).all() or not np.isfinite(st.vel).all():
            raise BlowUpError(
                f"non-finite grain positions or velocities at t = {t:.6g} s ({where}); lower "
                f"time.safety (now {cfg.time.safety}) or time.dt, or check the fluid settings"
            )
        r = st.radius
        out = (
            (st.pos[:, 0] < -r) | (st.pos[:, 0] > cfg.width + r)
            | (st.pos[:, 1] < -r) | (st.pos[:, 1] > cfg.height + r)
        )  # fmt: skip
        if out.any():
            raise BlowUpError(
                f"{int(out.sum())} grains left the cell at t = {t:.6g} s ({where}); raise "
                f"contacts.stiffness or lower contacts.target_overlap (now "
                f"{cfg.contacts.target_overlap}) or time.safety (now {cfg.time.safety})"
            )
        mo = float(self.max_overlap.max()) if st.n else 0.0
        if mo > cfg.contacts.max_overlap:
            raise BlowUpError(
                f"overlap of {mo:.3g} radii at t = {t:.6g} s ({where}) exceeds "
                f"contacts.max_overlap = {cfg.contacts.max_overlap}; lower "
                f"contacts.target_overlap (now {cfg.contacts.target_overlap}) or set a larger "
                "contacts.stiffness"
            )

    # ---------------------------------------------------------------------------------------
    # schedule and writers
    def _snapshot_time(self, j: int) -> float:
        out = self.cfg.output
        pair = out.pair_interval
        if pair is not None and pair < out.snapshot_interval:
            base, second = divmod(j, 2)
            return base * out.snapshot_interval + (pair if second else 0.0)
        return j * out.snapshot_interval

    def _write_snapshot(self) -> None:
        st = self.state
        w = self.writer
        if w is None:
            return
        if self.engine is not None:
            self.engine.sync_to_host(full=False)
        perm = st.permanent
        data = {
            "x": perm(st.pos[:, 0]),
            "y": perm(st.pos[:, 1]),
            "vx": perm(st.vel[:, 0]),
            "vy": perm(st.vel[:, 1]),
        }
        if self.fluid is not None and self.cfg.output.fluid_force:
            data.update(
                fx_fluid=perm(self.f_fluid[:, 0]), fy_fluid=perm(self.f_fluid[:, 1]),
                dpdx=perm(self.gradp[:, 0]), dpdy=perm(self.gradp[:, 1]),
            )  # fmt: skip
        static = {"radius": perm(st.radius), "layer": st.layer, "tracer": st.tracer}
        w.write_particles(st.t, data, static)
        if self.fluid is not None and self.cfg.output.fluid:
            g = self.fluid.grid
            w.write_fluid(st.t, self.fluid.fields(), g.x, g.y)

    def checkpoint_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to continue bitwise identically."""
        if self.engine is not None:
            self.engine.sync_to_host()
        st = self.state
        d: dict[str, Any] = {
            "pos": st.pos, "vel": st.vel, "radius": st.radius, "mass": st.mass, "ids": st.ids,
            "layer": st.layer, "tracer": st.tracer, "nl_ref": self.nl.ref,
            "nl_builds": np.array(self.nl.builds), "step": np.array(st.step),
            "dt": np.array(self.dt), "k": np.array(self.k), "snap_idx": np.array(self._snap_idx),
            "n_couple": np.array(self.n_couple), "n_tau": np.array(self.n_tau),
            "fluid_step": np.array(self._fluid_step), "couple_stats": self._couple_stats.copy(),
            "couple_max": np.array(self._couple_max),
        }  # fmt: skip
        for name in (*_PER_GRAIN_2D, *_PER_GRAIN_1D):
            d[name] = getattr(self, name)
        if self.fluid is not None:
            for key, val in self.fluid.state_dict().items():
                d[f"fluid/{key}"] = val
        return d

    def _write_checkpoint(self) -> None:
        """Write a checkpoint, unless the newest one already holds this state (the run directory
        keeps the last two, so that they differ)."""
        if self.writer is not None:
            key = (self.state.step, self._snap_idx)
            if key != getattr(self, "_ckpt_key", None):
                self.writer.write_checkpoint(self.checkpoint_arrays())
                self._ckpt_key = key
            self._last_ckpt = _time.monotonic()

    def _load_checkpoint(self, d: dict[str, np.ndarray]) -> None:
        st = State(
            pos=d["pos"].copy(), vel=d["vel"].copy(), radius=d["radius"].copy(),
            mass=d["mass"].copy(), ids=d["ids"].copy(), layer=d["layer"].copy(),
            tracer=d["tracer"].copy(),
        )  # fmt: skip
        st.step = int(d["step"])
        self.cfg = self.cfg  # unchanged: the run's own resolved config
        # Rebuild derived quantities exactly, then restore the dynamic arrays.
        self.state = st
        self.k = float(d["k"])
        self.zeta = damping_ratio(self.cfg.contacts.restitution)
        self.t_contact = contact_time(self.k, 0.5 * float(st.mass.min()), self.zeta)
        self.dt = float(d["dt"])
        st.t = st.step * self.dt
        rho_f = self.cfg.fluid.density if self.cfg.fluid.model != "none" else 0.0
        self.rho_f_buoy = rho_f if self.cfg.fluid.forces.buoyancy else 0.0
        self.gravity = self.cfg.time.gravity
        skin = self.cfg.run.neighbour_skin * self.cfg.grains.diameter
        self.nl = NeighbourList(st.n, self.cfg.width, self.cfg.height, float(st.radius.max()), skin)
        for name in (*_PER_GRAIN_2D, *_PER_GRAIN_1D):
            setattr(self, name, d[name].copy())
        self.max_overlap = np.zeros(st.n)
        self.f_ext = np.zeros((st.n, 2))
        self.inv_m = np.zeros(st.n)
        self.m_inertial = np.zeros(st.n)
        self.gamma_lambda = self.cfg.friction.gamma_lambda if self.cfg.friction.enabled else 0.0
        self.damp = 0.0
        self.g_sign = -1.0
        self.g_x = 0.0  # horizontal gravity component / g, while the cell turns
        self._update_masses()
        # the neighbour list exactly as it was built, from the positions at its build
        self.nl.build(d["nl_ref"], st.radius)
        self.nl.builds = int(d["nl_builds"])
        self._snap_idx = int(d["snap_idx"])
        self.n_couple = int(d["n_couple"])
        self.n_tau = int(d.get("n_tau", self.n_couple))
        self._fluid_step = int(d.get("fluid_step", st.step - st.step % max(self.n_couple, 1)))
        self._couple_stats = np.array(d.get("couple_stats", np.zeros(3)), np.int64)
        self._couple_max = int(d.get("couple_max", self.n_couple))
        if self.cfg.fluid.model != "none":
            from grainfall.fluid.coupling import FluidModel

            self.fluid = FluidModel(self.cfg)
            self.fluid.load_state_dict({k[6:]: v for k, v in d.items() if k.startswith("fluid/")})
        self.deposition = {}

    @classmethod
    def resume(cls, path: str | Path, progress: bool | None = None) -> Simulation:
        """Continue the run in ``path`` from its last intact checkpoint (same config).

        Takes the directory's writer lock first (:class:`~grainfall.errors.RunLockedError` if
        another process is writing it), then reads ``checkpoint/state.npz``, or, if that one is
        missing, truncated or fails its checksum, ``checkpoint/state.prev.npz`` (with a
        warning); :class:`~grainfall.errors.CheckpointError` if neither is intact or the run has
        no checkpoint yet. The snapshot stores are cut back to the checkpoint, so the snapshots
        after it are written again and the run ends bitwise equal to an uninterrupted one.
        """
        from grainfall.config import load_config
        from grainfall.errors import RunDirectoryError
        from grainfall.io.rundir import RunWriter

        path = Path(path)
        if not (path / "config.toml").exists():
            raise RunDirectoryError(
                f"--resume {path}: not a run directory (no config.toml); give a directory "
                "written by `grainfall run`"
            )
        cfg = load_config(path / "config.toml")
        w = RunWriter(path, cfg, resume=True)  # takes the lock
        try:
            ck = w.read_checkpoint()
        except BaseException:
            w.release()
            raise
        sim = cls(cfg, out=path, progress=progress, _resume=ck, _writer=w)
        try:
            # snapshots written after the checkpoint will be written again, identically
            n_fluid = sim._snap_idx if sim.fluid is not None else 0
            w.trim(sim._snap_idx, n_fluid)
            w.set_status("running")
            if w.checkpoint_file is not None and w.checkpoint_file.name == "state.npz":
                sim._ckpt_key = (sim.state.step, sim._snap_idx)  # state.npz holds this state
        except BaseException:
            w.release()
            raise
        return sim

    def info(self) -> dict[str, Any]:
        """Derived run parameters (written to meta.json)."""
        d = {
            "backend": self.cfg.run.backend,
            "threads": self.threads,
            "n_grains": self.state.n,
            "dt": self.dt,
            "stiffness": self.k,
            "damping_ratio": self.zeta,
            "contact_time": self.t_contact,
            "coupling_interval": self.n_couple,
        }
        if self.fluid is not None:
            cs = self._couple_stats
            d.update(
                coupling_interval_bound=self.n_tau,
                coupling_interval_min=int(cs[2]),
                coupling_interval_mean=float(cs[1] / max(cs[0], 1)),
                coupling_interval_max=self._couple_max,
                fluid_updates=int(cs[0]),
                travel_fraction=self.cfg.fluid.travel_fraction,
            )
        d.update(getattr(self, "deposition", {}))
        if getattr(self, "engine", None) is not None:
            d.update(self.engine.info())
        return d

    # ---------------------------------------------------------------------------------------
    def run(self, until: float | None = None) -> Path | None:
        """Integrate to simulated time ``until`` [s] (default ``time.until``), writing snapshots
        and checkpoints on schedule. Returns the run directory (or None without one).

        The run directory's writer lock is held while it runs (taken again if an earlier
        ``run`` let it go) and let go when it finishes, fails or is interrupted; a finished run
        leaves the snapshot stores with consolidated metadata.
        """
        if self.writer is None:
            return self._run(until)
        self.writer.acquire()
        try:
            path = self._run(until)
            self.writer.consolidate()  # the stores' metadata as finished
            return path
        finally:
            self.writer.release()

    def _run(self, until: float | None) -> Path | None:
        cfg = self.cfg
        until = cfg.time.until if until is None else float(until)
        st = self.state
        end_step = int(round(until / self.dt))
        self._last_ckpt = _time.monotonic()
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=until, initial=min(st.t, until), unit="s sim", dynamic_ncols=True,
                       bar_format="{l_bar}{bar}| {n:.4f}/{total:.4f} s [{elapsed}<{remaining}"
                       "{postfix}]")  # fmt: skip
        wall0 = _time.monotonic()
        steps0 = st.step
        last_bar = wall0
        try:
            while True:
                t_snap = self._snapshot_time(self._snap_idx)
                if st.t >= t_snap - 0.5 * self.dt:
                    self._check()
                    self._write_snapshot()
                    self._snap_idx += 1
                    self._write_checkpoint()
                    continue
                if st.step >= end_step:
                    break
                n_to_snap = max(1, int(math.ceil((t_snap - 0.5 * self.dt) / self.dt)) - st.step)
                n = min(n_to_snap, end_step - st.step, 200)
                self.step(n)
                now = _time.monotonic()
                if now - self._last_ckpt > cfg.output.checkpoint_wall:
                    self._write_checkpoint()
                if bar is not None and now - last_bar > 0.5:
                    rate = (st.step - steps0) * st.n / max(now - wall0, 1e-9)
                    bar.set_postfix_str(f"{rate:.3g} grain-steps/s", refresh=False)
                    bar.update(min(st.t, until) - bar.n)
                    last_bar = now
            self._check()
            self._write_checkpoint()
        except KeyboardInterrupt:
            if self.writer is not None:
                self._write_checkpoint()
                self.writer.set_status("interrupted")
            raise
        except BaseException as err:
            if self.writer is not None:
                self.writer.set_status(f"failed: {err}")
            raise
        finally:
            if bar is not None:
                bar.update(min(st.t, until) - bar.n)
                bar.close()
        wall = _time.monotonic() - wall0
        self.last_rate = (st.step - steps0) * st.n / max(wall, 1e-9)
        if self.writer is not None:
            self.writer.update_meta(t=st.t, steps=st.step, wall_seconds=wall,
                                    grain_steps_per_second=self.last_rate)  # fmt: skip
            info = self.info()
            self.writer.update_meta(**{k: v for k, v in info.items() if k.startswith(
                ("coupling_", "fluid_updates"))})  # fmt: skip
            self.writer.set_status("finished")
            return self.writer.path
        return None
