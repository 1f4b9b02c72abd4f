"""The fluid update on the device (grainfall.backends.cuda_fluid) against the CPU's FluidModel.

All cases run in ONE subprocess under Numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1`` must be
set before numba is first imported; the simulator runs every thread as a Python thread, so the
grid is 6 x 10 cells and there are ~100 grains); the test functions read its JSON result through a
module-scoped fixture. Set ``GRAINFALL_SKIP_CUDA_TESTS=1`` to skip them.

Cases: (1) the deposit (in the updates; alone for ~600 crowded grains, with the gather and the old
scatter), (2) kappa, the face fluxes, the transmissibilities, the liquid's right-hand side and the
gas system, bitwise; (3) whole liquid and gas updates (two each, so the gas pressure evolves) with
the device pressure solver: pressure within the solver tolerance, grain forces within 1e-9, and
with a host copy of the CPU solver in its place bitwise; (4) the grain forces from the same
pressure field, bitwise; (5) the state_dict round trip; (6) the non-positive gas pressure error.
"""

from __future__ import annotations

import pytest

from tests.cuda_subprocess import run_json

_SCRIPT = r"""
import json
import numpy as np
try:
    from grainfall.backends.cuda_kernels import cuda_status
    ok, simulated, msg = cuda_status()
except ImportError as err:
    ok, msg = False, f"cannot import the CUDA backend: {err}"
if not ok:
    print(json.dumps({"skip": msg})); raise SystemExit
from numba import cuda
from grainfall.backends.cuda_fluid import CudaFluidModel
from grainfall.fluid.compressible import advection_dt_limit, gas_system
from grainfall.fluid.coupling import FluidModel
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver
from grainfall.fluid.params import FluidParams

TOL = 1e-12
try:  # the device pressure solver (until it exists: the host copy below in its place)
    from grainfall.backends.cuda_multigrid import CudaMultigridSolver  # noqa: F401
    DEVICE_SOLVER = True
except ImportError:
    DEVICE_SOLVER = False


class HostSolver:
    # the CPU solver behind the device interface (copies to the host): bitwise the CPU's P
    def __init__(self, nx, ny):
        self.s = MultigridSolver(nx, ny)

    def set_operator(self, tx, ty, m):
        self.s.set_operator(tx.copy_to_host(), ty.copy_to_host(),
                            None if m is None else m.copy_to_host())

    def solve(self, b, x, tol, maxiter=100, raise_on_fail=True):
        xh = x.copy_to_host()
        info = self.s.solve(b.copy_to_host(), xh, tol, maxiter, raise_on_fail)
        x.copy_to_device(xh)
        return info


def params(model, share="paper"):
    gas = model == "gas"
    # 6 x 10 cells of 0.5 x 0.52 mm (not square: dy/dx != dx/dy)
    return FluidParams(
        model=model, width=3e-3, height=5.2e-3, gap=1e-3, grain_diameter=2e-4,
        grain_diameter_min=1.6e-4, grain_density=2500.0, cell_diameters=2.5,
        density=1.2 if gas else 1000.0, viscosity=1.8e-5 if gas else 1e-3, pressure0=1e5,
        carman_kozeny_K=5.0, rho_s_cutoff=0.15, pressure_force=True, plate_stress=True,
        added_mass=True, plate_stress_share=share, tolerance=TOL, coupling_safety=0.25)


def grains(seed=4):
    rng = np.random.default_rng(seed)
    W, H, a = 3e-3, 5.2e-3, 1e-4
    pos = [[rng.uniform(a, W - a), rng.uniform(a, 0.6 * H)] for _ in range(90)]
    # on the walls, in the corners, on cell faces and centres
    pos += [[a, 0.3 * H], [W - a, 0.2 * H], [0.4 * W, a], [a, a], [W - a, a], [0.0, 0.5 * H],
            [W, 0.1 * H], [1e-3, 1.04e-3], [1.25e-3, 1.3e-3], [0.5e-3, 3 * 0.52e-3]]
    n = len(pos)
    pos = np.array(pos)
    vel = rng.normal(0.0, 0.02, (n, 2))
    rad = rng.uniform(0.8 * a, a, n)
    return pos, vel, rad


def eq(a, b):
    return bool(np.array_equal(a, b))


def rel(a, b):
    s = float(np.abs(a).max())
    return float(np.abs(a - b).max()) / (s if s > 0 else 1.0)


class Pair:
    # a CPU model and a device model fed the same grains (device arrays as S[k] / G[k] views)
    def __init__(self, model, share="paper", host_solver=False):
        self.cpu = FluidModel(params(model, share))
        self.dev = CudaFluidModel(params(model, share))
        g = self.dev.grid
        if host_solver or not DEVICE_SOLVER:
            self.dev.solver = HostSolver(g.nx, g.ny)
        self.pos, self.vel, self.rad = grains()
        n = self.rad.size
        self.S = cuda.to_device(np.stack([self.pos, self.vel, np.zeros((n, 2))]))
        self.G = cuda.to_device(np.stack([self.rad, np.zeros(n)]))
        self.out = [np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2))]
        self.dout = [cuda.device_array((n, 2)), cuda.device_array(n), cuda.device_array((n, 2))]

    def update(self, dt=2e-3):
        self.cpu.update(self.pos, self.vel, self.rad, dt)
        self.dev.update(self.S[0], self.S[1], self.G[0], dt)

    def move(self, dt=2e-3):
        self.pos = self.pos + dt * self.vel
        self.S[0].copy_to_device(self.pos)

    def forces(self):
        self.cpu.grain_forces(self.pos, self.rad, *self.out)
        self.dev.grain_forces(self.S[0], self.G[0], *self.dout)
        return [o.copy() for o in self.out], [d.copy_to_host() for d in self.dout]


def host(dev, name):
    return getattr(dev, name).copy_to_host()


DEPOSIT = ("rho_s2d", "ux", "uy", "ux_face", "uy_face")
PERM = ("kappa", "phi", "k_over_mu", "fx", "fy")
CPU_NAME = {"fx": "_fx", "fy": "_fy", "tx": "_tx", "ty": "_ty", "m": "_m", "b": "_b"}


def compare(pair, names):
    return {k: eq(getattr(pair.cpu, CPU_NAME.get(k, k)), host(pair.dev, k)) for k in names}


def full(pair):
    # (3): pressure within the solver tolerance, forces within 1e-9
    P, Pd = pair.cpu.P, host(pair.dev, "P")
    atol = 10 * TOL * float(np.ptp(P)) + 8 * float(np.spacing(np.abs(P).max()))
    (f, am, gp), (fd, amd, gpd) = pair.forces()
    return {"dP": float(np.abs(P - Pd).max()), "atol": atol, "Pptp": float(np.ptp(P)),
            "force": rel(f, fd), "added_mass": rel(am, amd), "gradp": rel(gp, gpd),
            "fmax": float(np.abs(f).max()),
            "substeps": [pair.cpu.last_substeps, pair.dev.last_substeps],
            "iters": [pair.cpu.last_solve.iterations, pair.dev.last_solve.iterations]}


out = {"simulated": simulated, "device_solver": DEVICE_SOLVER}

# (1b) the deposit alone, crowded: 78 to 170 grains in each of the four lowest buckets (a few in
# the others), grains on every cell corner (faces, walls, corners), beyond the box, with zero and
# -0.0 velocities; the gather and the old scatter against the CPU: the fields and the raw sums
# (cell, facex, facey) bitwise, signs of zeros included
from grainfall.fluid import cic
cpu = FluidModel(params("liquid"))
g = cpu.grid
rng = np.random.default_rng(1)
W, H = 3e-3, 5.2e-3
pos = np.c_[rng.uniform(0, W, 500), rng.uniform(0, 0.35 * H, 500)]
pos = np.r_[pos, [[-1e-5, 0.5 * H], [W + 1e-5, 0.2 * H], [0.3 * W, -1e-5], [0.3 * W, H + 1e-5],
                  [0.25 * g.dx, 9.75 * g.dy], [5.75 * g.dx, 0.25 * g.dy]],
            [[g.dx * i, g.dy * j] for i in range(g.nx + 1) for j in range(g.ny + 1)]]
n = len(pos)
vel = rng.normal(0.0, 0.02, (n, 2))
vel[::7] = 0.0
vel[1::7, 0] = -0.0
rad = rng.uniform(0.8e-4, 1e-4, n)
ws = cic._DepositWorkspace()
fields = [np.zeros((g.ny, g.nx)) for _ in range(3)]
fields += [np.zeros((g.ny, g.nx + 1)), np.zeros((g.ny + 1, g.nx))]
cic.deposit(g, pos, vel, rad, *fields, workspace=ws)
out["crowded_buckets"] = np.diff(ws.start).tolist()
for tag, scatter in (("gather", False), ("scatter", True)):
    dev = CudaFluidModel(params("liquid"), scatter=scatter)
    dev.deposit(cuda.to_device(pos), cuda.to_device(vel), cuda.to_device(rad))
    r = {k: eq(f, host(dev, k)) for k, f in zip(("rho_s2d", "ux", "uy", "ux_face", "uy_face"),
                                                 fields)}
    for k in ("cell", "facex", "facey"):
        c, d = getattr(ws, k), host(dev, k)
        r[k] = eq(c, d) and eq(np.signbit(c), np.signbit(d))
    out[f"crowded_deposit_{tag}"] = r

# (1) (2) (3) the liquid, with the device pressure solver
lq = Pair("liquid")
lq.update()
out["liquid_deposit"] = compare(lq, DEPOSIT)
out["liquid_system"] = compare(lq, PERM + ("tx", "ty", "b"))
out["liquid_full"] = [full(lq)]
lq.move(); lq.update()
out["liquid_deposit2"] = compare(lq, DEPOSIT)
out["liquid_full"].append(full(lq))

# the gas, with the device pressure solver; P^n of the second update is the device's own
gs = Pair("gas")
gs.update()
out["gas_deposit"] = compare(gs, DEPOSIT)
out["gas_system"] = compare(gs, PERM + ("tx", "ty", "m", "b"))
out["gas_full"] = [full(gs)]
P_n = host(gs.dev, "P")
gs.move(); gs.update()
d = {k: host(gs.dev, k) for k in ("phi", "k_over_mu", "ux", "uy", "fx", "fy")}
g = gs.dev.grid
tx, ty = np.zeros((g.ny, g.nx + 1)), np.zeros((g.ny + 1, g.nx))
m, b, s1, s2 = (np.zeros((g.ny, g.nx)) for _ in range(4))
gas_system(P_n, d["phi"], d["k_over_mu"], d["ux"], d["uy"], d["fx"], d["fy"], g.dx, g.dy,
           2e-3, tx, ty, m, b, s1, s2)
out["gas_system2"] = {"tx": eq(tx, host(gs.dev, "tx")), "ty": eq(ty, host(gs.dev, "ty")),
                      "m": eq(m, host(gs.dev, "m")), "b": eq(b, host(gs.dev, "b"))}
out["gas_full"].append(full(gs))
# the advection limit (substep count) from the device min-reduction, on the device's fields
lim_cpu = advection_dt_limit(host(gs.dev, "P"), d["phi"], d["k_over_mu"], d["ux"], d["uy"])
out["advection_limit"] = [float(lim_cpu), gs.dev._device_min(1, advection=True)]

# (3) with the CPU solver behind the device interface: the whole update bitwise
for model in ("liquid", "gas"):
    hp = Pair(model, host_solver=True)
    same = True
    for step in range(2):
        hp.update()
        a, b = hp.cpu.state_dict(), hp.dev.state_dict()
        same = same and all(eq(a[k], b[k]) for k in a)
        (f, am, gp), (fd, amd, gpd) = hp.forces()
        same = same and eq(f, fd) and eq(am, amd) and eq(gp, gpd)
        hp.move()
    out[f"{model}_host_solver_bitwise"] = same

# (4) the grain forces from the same pressure field: the CPU's state loaded into the device
same = {}
for pair, tag in ((lq, "liquid"), (gs, "gas")):
    pair.dev.load_state_dict(pair.cpu.state_dict())
    (f, am, gp), (fd, amd, gpd) = pair.forces()
    same[tag] = [eq(f, fd), eq(am, amd), eq(gp, gpd), rel(f, fd)]
mo = Pair("liquid", share="momentum")
mo.cpu.update(mo.pos, mo.vel, mo.rad, 2e-3)
mo.dev.load_state_dict(mo.cpu.state_dict())
(f, am, gp), (fd, amd, gpd) = mo.forces()
same["momentum"] = [eq(f, fd), eq(am, amd), eq(gp, gpd), rel(f, fd)]
out["same_pressure"] = same

# (5) state_dict round trip: device -> device, device -> CPU
sd = gs.dev.state_dict()
dev2 = CudaFluidModel(params("gas"))  # no update: needs no solver
dev2.load_state_dict(sd)
sd2 = dev2.state_dict()
cpu2 = FluidModel(params("gas"))
cpu2.load_state_dict(sd)
n = gs.rad.size
fd2 = [cuda.device_array((n, 2)), cuda.device_array(n), cuda.device_array((n, 2))]
dev2.grain_forces(gs.S[0], gs.G[0], *fd2)
gs.dev.grain_forces(gs.S[0], gs.G[0], *gs.dout)
f2 = [np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2))]
cpu2.grain_forces(gs.pos, gs.rad, *f2)
fields = gs.dev.fields()
cf = cpu2.fields()
out["roundtrip"] = {
    "keys": sorted(sd) == sorted(sd2) == sorted(cpu2.state_dict()),
    "state": all(eq(sd[k], sd2[k]) for k in sd),
    "n_updates": [int(sd["n_updates"]), dev2.n_updates],
    "forces": all(eq(a.copy_to_host(), b.copy_to_host()) for a, b in zip(fd2, gs.dout)),
    "cpu_forces": all(eq(a, b.copy_to_host()) for a, b in zip(f2, gs.dout)),
    "fields": sorted(fields) == sorted(cf) and all(eq(fields[k], cf[k]) for k in cf),
    "shape_error": False,
}
try:
    dev2.load_state_dict({**sd, "P": np.zeros((3, 3))})
except ValueError as err:
    out["roundtrip"]["shape_error"] = "'P'" in str(err)

# (6) a non-positive gas pressure: both raise FluidSolverError
errs = []
for mk in (FluidModel, CudaFluidModel):
    fm = mk(params("gas"))
    st = fm.state_dict()
    st["P"][4, 2] = -5e4  # faces stay positive (P_face > 0), the short step cannot heal it
    fm.load_state_dict(st)
    try:
        if mk is FluidModel:
            fm.update(gs.pos, 0 * gs.vel, gs.rad, 1e-10)
        else:
            fm.solver = HostSolver(fm.grid.nx, fm.grid.ny)
            fm.update(gs.S[0], gs.S[2], gs.G[0], 1e-10)
        errs.append("no error")
    except FluidSolverError as err:
        errs.append(str(err))
out["nonpositive"] = errs
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def res() -> dict:
    return run_json(_SCRIPT)


def test_deposit_bitwise(res):
    """(1) rho_s2d, the cell and the face grain velocities: the CPU's bits (same buckets, same
    stable order, every value's additions in the order of the CPU's three passes), for two grain
    configurations in updates, and (1b) a crowded one (up to 170 grains per bucket, grains on all
    cell corners and beyond the box) with the gather and the old scatter, raw sums included."""
    for key in ("liquid_deposit", "liquid_deposit2", "gas_deposit"):
        assert all(res[key].values()), (key, res[key])
    assert max(res["crowded_buckets"]) >= 150, res["crowded_buckets"]
    for key in ("crowded_deposit_gather", "crowded_deposit_scatter"):
        assert all(res[key].values()), (key, res[key])


def test_permeability_and_systems_bitwise(res):
    """(2) kappa, phi, kappa/mu, the face fluxes, the liquid's tx, ty, b (zero-mean projected)
    and the gas's tx, ty, m, b (at P0, and around the device's own evolved P^n)."""
    for key in ("liquid_system", "gas_system", "gas_system2"):
        assert all(res[key].values()), (key, res[key])
    lim_cpu, lim_dev = res["advection_limit"]
    assert lim_cpu == lim_dev and 0.0 < lim_cpu < float("inf")


def test_full_update(res):
    """(3) whole updates with the device pressure solver: P within 10 tol of its range (plus a
    few ulps), grain forces, added masses and grad P within 1e-9; with the CPU solver behind the
    device interface, everything bitwise."""
    for key in ("liquid_full", "gas_full"):
        for r in res[key]:
            assert r["Pptp"] > 0.0 and r["fmax"] > 0.0, r
            assert r["dP"] <= r["atol"], (key, r)
            for q in ("force", "added_mass", "gradp"):
                assert r[q] <= 1e-9, (key, q, r)
            assert r["substeps"][0] == r["substeps"][1]
    assert [r["substeps"][0] for r in res["gas_full"]] == [1, 1]
    assert res["liquid_host_solver_bitwise"] and res["gas_host_solver_bitwise"]
    if not res["device_solver"]:
        pytest.skip("backends.cuda_multigrid not importable: checked with the host solver only")


def test_forces_from_the_same_pressure(res):
    """(4) the CPU's state loaded into the device model: Eq. (25) terms bitwise (both plate-stress
    shares)."""
    for tag, r in res["same_pressure"].items():
        assert r[:3] == [True, True, True], (tag, r)


def test_state_dict_round_trip(res):
    """(5) device -> device and device -> CPU: same state, same forces, same fields."""
    r = res["roundtrip"]
    assert r["n_updates"] == [2, 2]
    assert all(r.values()), r


def test_nonpositive_gas_pressure(res):
    """(6) a negative cell pressure that survives the step: FluidSolverError on both."""
    cpu, dev = res["nonpositive"]
    assert "non-positive" in cpu and "non-positive" in dev, (cpu, dev)
    assert cpu == dev
