"""Initial state: a loose random packing against the top wall, ready for the flip.

SPEC §2 (decisions revised after the first build): the packing is random and loose, as in the
experiment ("flipping the cell a couple of times created a loose packing with an initially flat
surface", Sec. II), never grown from a lattice. The protocol (docs/model.md, "Initial state"):

1. :func:`initial_state`: grain diameters drawn from the configured distribution, then placed one
   by one at uniformly random positions in a band against the top wall, rejecting overlaps (random
   sequential addition), with the radii shrunk where needed so the placement's area fraction is at
   most ``deposition.initial_fraction``, below RSA's jamming limit 0.547. The band is the whole
   cell (or 1.4 x the packing's height where that is less), and ``deposition.overfill`` extra
   grains are placed for the levelling.
2. :func:`deposit`, a procedure on the driver's grain engine: the radii grow to size over
   ``deposition.growth_time`` contact times with gravity pointing up (towards the top wall) and a
   viscous damping, then the packing settles until the rms speed is below
   ``deposition.settle_velocity``.
3. :func:`level`: grains whose centre lies below the target surface ``H (1 - fill_fraction)`` are
   removed, and the packing is settled again; the flip follows.

Everything here is reproducible from ``cfg.run.seed``.
"""

from __future__ import annotations

import math
import time as _time
from typing import Any, Protocol

import numpy as np
from numba import njit

from grainfall.config import Config, ConfigError
from grainfall.state import GrainParams, State

__all__ = [
    "grain_count",
    "initial_state",
    "assign_colours",
    "level",
    "draw_diameters",
    "random_sequential_addition",
    "deposit",
    "turn",
    "default_stiffness",
    "DepositionHost",
    "PACKING_FRACTION",
]

#: Expected 2D area fraction of the settled random packing [-]; used only to choose the grain
#: count that fills ``cell.fill_fraction`` of the height (the levelling trims the excess).
PACKING_FRACTION = 0.83


def grain_count(cfg: Config) -> int:
    """Number of grains: ``grains.count`` or enough to fill ``cell.fill_fraction`` of the height."""
    if cfg.grains.count is not None:
        return int(cfg.grains.count)
    mean_area = math.pi / 4.0 * cfg.grains.mean_square_diameter()
    return max(1, int(round(cfg.cell.fill_fraction * cfg.width * cfg.height * PACKING_FRACTION
                            / mean_area)))  # fmt: skip


def draw_diameters(cfg: Config, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` grain diameters [m]: uniform in ``d (1 +- p)``, or normal with relative standard
    deviation ``p`` truncated at 2 sigma (``grains.size_distribution``)."""
    d0 = cfg.grains.diameter
    p = cfg.grains.polydispersity
    if cfg.grains.size_distribution == "uniform":
        return rng.uniform(d0 * (1.0 - p), d0 * (1.0 + p), n)
    z = rng.standard_normal(n)
    bad = np.abs(z) > 2.0
    while bad.any():  # redraw beyond 2 sigma (truncated normal)
        z[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(z) > 2.0
    return d0 * (1.0 + p * z)


@njit(cache=True)
def _rsa(radius, x0, x1, y0, y1, seed, max_tries, pos):
    """Random sequential addition of disks ``radius`` in the box [x0, x1] x [y0, y1].

    Fills ``pos`` in the given order; returns the number placed (< n if ``max_tries`` random
    trials of one disk all overlapped). Uses numba's generator seeded with ``seed``.
    """
    np.random.seed(seed)
    n = radius.shape[0]
    rmax = radius.max()
    s = 2.0 * rmax
    ncx = max(1, int((x1 - x0) / s))
    ncy = max(1, int((y1 - y0) / s))
    sx = (x1 - x0) / ncx
    sy = (y1 - y0) / ncy
    cap = int(math.ceil(sx * sy / (math.pi * radius.min() ** 2))) + 2
    bins = np.full((ncy, ncx, cap), -1, np.int64)
    count = np.zeros((ncy, ncx), np.int64)
    for p in range(n):
        r = radius[p]
        placed = False
        for _ in range(max_tries):
            x = x0 + r + np.random.random() * (x1 - x0 - 2.0 * r)
            y = y0 + r + np.random.random() * (y1 - y0 - 2.0 * r)
            ci = min(int((x - x0) / sx), ncx - 1)
            cj = min(int((y - y0) / sy), ncy - 1)
            ok = True
            for jj in range(max(cj - 1, 0), min(cj + 2, ncy)):
                for ii in range(max(ci - 1, 0), min(ci + 2, ncx)):
                    for k in range(count[jj, ii]):
                        q = bins[jj, ii, k]
                        dx = x - pos[q, 0]
                        dy = y - pos[q, 1]
                        rr = r + radius[q]
                        if dx * dx + dy * dy < rr * rr:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                pos[p, 0] = x
                pos[p, 1] = y
                if count[cj, ci] < cap:
                    bins[cj, ci, count[cj, ci]] = p
                    count[cj, ci] += 1
                placed = True
                break
        if not placed:
            return p
    return n


def random_sequential_addition(
    radius: np.ndarray, box: tuple[float, float, float, float], seed: int, max_tries: int = 20000
) -> np.ndarray:
    """Place disks of ``radius`` [m] one by one at uniformly random non-overlapping positions in
    ``box = (x0, x1, y0, y1)`` [m] (random sequential addition). Returns ``(n, 2)`` positions [m].

    Raises ConfigError if a disk finds no free place in ``max_tries`` trials (the box is too
    full: RSA jams at an area fraction of 0.547).
    """
    radius = np.ascontiguousarray(radius, dtype=np.float64)
    pos = np.zeros((radius.shape[0], 2))
    x0, x1, y0, y1 = box
    placed = _rsa(radius, x0, x1, y0, y1, int(seed) % (2**32), int(max_tries), pos)
    if placed < radius.shape[0]:
        frac = float(np.sum(np.pi * radius**2) / ((x1 - x0) * (y1 - y0)))
        raise ConfigError(
            f"deposition.initial_fraction: random placement jammed after {placed} of "
            f"{radius.shape[0]} grains at area fraction {frac:.3f} (allowed: <= 0.54; lower "
            "deposition.initial_fraction or cell.fill_fraction)"
        )
    return pos


def initial_state(cfg: Config) -> State:
    """Grains at random positions (RSA) in a band against the top wall, radii shrunk for growth.

    The band is the whole cell, or 1.4 x the packing's expected height where that is less;
    ``grain_count(cfg) * (1 + deposition.overfill)`` grains are placed (just ``grains.count`` when
    that is set), with the radii shrunk where needed so the band's area fraction is at most
    ``deposition.initial_fraction``.

    Returns a State whose ``extra["final_radius"]`` holds the radii to grow to [m]. Raises
    ConfigError if the grains cannot fit the cell.
    """
    rng = np.random.default_rng(cfg.run.seed)
    dep = cfg.deposition
    n = grain_count(cfg)
    if cfg.grains.count is None and dep.level:
        n = int(math.ceil(n * (1.0 + dep.overfill)))
    radius = 0.5 * draw_diameters(cfg, n, rng)
    w, h = cfg.width, cfg.height
    area = float(np.sum(np.pi * radius**2))
    # the band: the whole cell, or 1.4 x the packing's expected height if that is less
    band = min(h, 1.4 * area / (PACKING_FRACTION * w))
    if area / (w * h) > 0.9:
        raise ConfigError(
            f"grains.count = {n} grains (area {area:.3g} m^2) do not fit the {w:.3g} x {h:.3g} m "
            "cell; lower grains.count or cell.fill_fraction"
        )
    shrink = min(1.0, math.sqrt(dep.initial_fraction * w * band / area))
    r0 = shrink * radius
    seed = int(rng.integers(0, 2**31 - 1))
    pos = random_sequential_addition(r0, (0.0, w, h - band, h), seed)
    mass = cfg.grains.density * math.pi * radius**2 * cfg.cell.gap
    tracer = np.zeros(n, bool)
    nt = int(round(cfg.grains.tracer_fraction * n))
    tracer[rng.choice(n, size=nt, replace=False)] = True
    st = State(
        pos=pos,
        vel=np.zeros((n, 2)),
        radius=r0.copy(),
        mass=mass,
        ids=np.arange(n, dtype=np.int64),
        layer=np.zeros(n, np.int16),
        tracer=tracer,
    )
    st.extra["final_radius"] = radius.copy()
    return st


def level(state: State, cfg: Config) -> State:
    """The packing levelled to ``cell.fill_fraction``: grains whose centre lies below the target
    surface ``y = H (1 - fill_fraction)`` are removed (the packing hangs from the top wall).

    Returns a new State in permanent order with ids ``0..n-1`` (velocities kept), or ``state``
    itself if nothing is to be removed.
    """
    y_cut = cfg.height * (1.0 - cfg.cell.fill_fraction)
    keep_w = state.pos[:, 1] >= y_cut  # working order
    if keep_w.all():
        return state
    if not keep_w.any():
        raise ConfigError(
            f"cell.fill_fraction = {cfg.cell.fill_fraction}: the levelling would remove every grain"
        )
    keep = state.permanent(keep_w)
    perm = {k: state.permanent(getattr(state, k)) for k in ("pos", "vel", "radius", "mass")}
    n = int(keep.sum())
    out = State(
        pos=np.ascontiguousarray(perm["pos"][keep]),
        vel=np.ascontiguousarray(perm["vel"][keep]),
        radius=np.ascontiguousarray(perm["radius"][keep]),
        mass=np.ascontiguousarray(perm["mass"][keep]),
        ids=np.arange(n, dtype=np.int64),
        layer=np.ascontiguousarray(state.layer[keep]),
        tracer=np.ascontiguousarray(state.tracer[keep]),
    )
    out.t, out.step = state.t, state.step
    return out


def assign_colours(state: State, layers: int) -> None:
    """Horizontal colour layers of equal grain count by height; layer 0 is the lowest after the
    flip (the bottom of the packing hanging from the top wall). Sets ``state.layer``."""
    y = state.permanent(state.pos[:, 1])
    order = np.argsort(y, kind="stable")
    lay = np.empty(state.n, np.int16)
    lay[order] = (np.arange(state.n) * layers // max(state.n, 1)).astype(np.int16)
    state.layer = lay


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


class DepositionHost(Protocol):
    """What :func:`deposit` needs of the driver (:class:`grainfall.simulation.Simulation`): its
    configuration, grains, engine and the few operations that change them."""

    cfg: Config
    state: State
    engine: Any  # a CPU engine (grainfall.backends.cpu.CpuEngine)
    params: GrainParams
    t_contact: float
    progress: bool

    def set_params(self, **changes: Any) -> None:
        """Change grain-step parameters (``gamma_lambda``, ``damp``)."""

    def set_gravity(self, g_x: float, g_y: float) -> None:
        """Point gravity along the unit vector (g_x, g_y) and update the external forces."""

    def setup(self, state: State) -> None:
        """Take a new state (after the levelling): stiffness, time step, engine."""

    def check(self, where: str = "run") -> None:
        """The blow-up check."""

    def step(self, n: int = 1) -> None:
        """``n`` grain steps with the fluid coupling."""


def deposit(host: DepositionHost) -> dict[str, Any]:
    """Dry deposition against the top wall (gravity up), ready for the flip; returns the
    deposition's facts for meta.json (``deposition_*``, ``packing_bottom``, ``fill_fraction``).

    SPEC §2 and docs/model.md ("Initial state"): from the random placement of
    :func:`initial_state`, the radii grow to size over ``deposition.growth_time`` contact times
    with no plate friction while the grains fall towards the top wall with a light damping
    (``deposition.rain_damping``); the rain goes on with plate friction ``deposition.gamma_lambda``
    until the rms speed is below 20 x ``deposition.settle_velocity``; the packing settles with
    ``deposition.damping`` until the rms speed is below ``deposition.settle_velocity``, is
    levelled to ``cell.fill_fraction`` (:func:`level`) and settles again (then, with
    ``deposition.compaction``, once more without friction). Raises ConfigError naming
    ``deposition.max_time`` if it does not settle in time. Ends with the instantaneous flip:
    velocities zero, t = 0, the colour layers assigned, the run's own friction and gravity (down).
    """
    cfg = host.cfg
    dep = cfg.deposition
    st = host.state
    wall0 = _time.monotonic()
    # radii in permanent grain order: the working order changes when grains are re-sorted
    final_r = st.permanent(st.extra.pop("final_radius"))
    r0 = st.permanent(st.radius)
    saved_gl = host.params.gamma_lambda
    dt = host.params.dt
    n_grow = max(1, int(dep.growth_time * host.t_contact / dt))
    n_max = max(n_grow + 1, int(dep.max_time / dt))
    bar = None
    if host.progress:
        from tqdm import tqdm

        bar = tqdm(desc="deposition", unit=" steps", dynamic_ncols=True,
                   bar_format="{desc}: {n} steps [{elapsed}, {rate_fmt}{postfix}]")  # fmt: skip

    saved_mu = (host.params.mu, host.params.mu_wall)

    def deposition_mode(damping: float, friction: bool = True) -> None:
        # no friction while the radii grow: it would lock the growing overlaps in (the
        # tangential friction between grains, an option, follows the plates': off, then on)
        mu, mu_wall = saved_mu if friction else (0.0, 0.0)
        host.set_params(gamma_lambda=dep.gamma_lambda if friction else 0.0,
                        damp=damping / host.t_contact, mu=mu, mu_wall=mu_wall)  # fmt: skip
        host.set_gravity(0.0, +1.0)

    def settle(step: int, phase: str, speed: float, strict: bool = True) -> int:
        """Step until the rms speed is below ``speed``; past ``n_max`` steps raise (strict) or
        return."""
        st = host.state
        vrms = float(np.sqrt((st.vel**2).sum(axis=1).mean()))
        while step < n_max:
            host.engine.advance(200)
            step += 200
            vrms = float(np.sqrt((st.vel**2).sum(axis=1).mean()))
            host.check(where="deposition")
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
        host.engine.build_neighbours()
        host.engine.advance(10)
        step += 10
        if bar is not None and step % 2000 == 0:
            bar.set_postfix_str("growth", refresh=False)
            bar.update(step - bar.n)
    st.radius[:] = final_r[st.ids]
    host.engine.build_neighbours()
    # the rain: until the grains have reached the packing (rms speed below 20x the settled one)
    deposition_mode(dep.rain_damping)
    step = settle(step, "rain", 20.0 * dep.settle_velocity, strict=False)
    deposition_mode(dep.damping)
    step = settle(step, "settling", dep.settle_velocity)
    n_before = st.n
    if dep.level:
        levelled = level(st, cfg)
        if levelled is not st:
            host.setup(levelled)
            st = host.state
            host.engine.sort_by_cell()  # the levelled state is in (random) permanent order
            deposition_mode(dep.damping)
            step = settle(step, "settling after levelling", dep.settle_velocity)
    if dep.compaction:
        # frictionless settling: the contacts take the whole weight (the compacted packing)
        deposition_mode(dep.damping, friction=False)
        step = settle(step, "compaction", dep.settle_velocity)
    if bar is not None:
        bar.update(step - bar.n)
        bar.close()
    host.engine.compute_forces(initial=True)
    med = float(np.median(st.max_overlap))
    if med > 5.0 * cfg.contacts.target_overlap:
        raise ConfigError(
            f"the deposition left an over-compressed packing (median overlap {med:.3g} a); "
            f"lower cell.fill_fraction (now {cfg.cell.fill_fraction}) or grains.count"
        )
    info: dict[str, Any] = {
        "deposition_steps": step,
        "deposition_time": step * host.params.dt,
        "deposition_settled": True,
        "deposition_wall_seconds": _time.monotonic() - wall0,
        "deposition_removed_grains": n_before - st.n,
    }
    # the flip
    host.set_params(gamma_lambda=saved_gl, damp=0.0, mu=saved_mu[0], mu_wall=saved_mu[1])
    st.vel[:] = 0.0
    if st.frictional:
        st.omega[:] = 0.0
    st.t = 0.0
    st.step = 0
    assign_colours(st, cfg.grains.layers)
    ys = st.pos[:, 1] - st.radius
    info["packing_bottom"] = float(np.quantile(ys, 0.001))
    info["fill_fraction"] = 1.0 - info["packing_bottom"] / cfg.height
    host.set_gravity(0.0, -1.0)
    host.engine.build_neighbours()
    host.engine.compute_forces(initial=True)
    return info


def turn(host: DepositionHost) -> int:
    """The flip as a rotation of the cell over ``flip.duration`` seconds (an option; the default
    is the instant flip, SPEC §2); returns the grain steps it took.

    The gravity direction turns from the deposition's (towards the top wall, +y) through
    ``flip.through`` (+x or -x) to -y in ``flip.gravity_updates`` steps, with plate friction and
    the fluid acting; the caller then counts time from the end of the turn (t = 0 when the cell
    is upside down, as the paper's times are "after the cell has been flipped"), and the grains
    keep the velocities they have. Centrifugal and Coriolis forces are left out
    (|omega| = pi / 0.2 s: omega^2 r < 0.2 g over the cell).
    """
    fl = host.cfg.flip
    side = 1.0 if fl.through == "+x" else -1.0
    k = fl.gravity_updates
    n_total = max(k, int(round(fl.duration / host.params.dt)))
    bar = None
    if host.progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, desc="turning the cell", unit=" steps", dynamic_ncols=True)
    done = 0
    for i in range(1, k + 1):
        theta = math.pi * (i - 0.5) / k  # gravity's angle from +y over this part of the turn
        host.set_gravity(side * math.sin(theta), math.cos(theta))
        n = n_total * i // k - done
        host.step(n)
        host.check(where="turn")
        done += n
        if bar is not None:
            bar.update(n)
    if bar is not None:
        bar.close()
    host.set_gravity(0.0, -1.0)
    return n_total
