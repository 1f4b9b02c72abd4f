"""The device multigrid-PCG (grainfall.backends.cuda_multigrid) against the CPU solver.

All cases run in ONE subprocess under Numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1`` must be
set before numba is first imported), which prints one JSON line; the test functions below read
it. The simulator runs every CUDA thread as a Python thread, so the grids are tiny: 19 x 13 (three
levels, 247 -> 70 -> 20 cells) and a 260 x 1 strip (four) for the bitwise checks and 9 x 8 (two
levels) for the full solves.
Set ``GRAINFALL_SKIP_CUDA_TESTS=1`` to skip them.
"""

from __future__ import annotations

import pytest

from tests.cuda_subprocess import run_json

_SCRIPT = r"""
import json, re, sys, time
sys.setswitchinterval(1e-4)  # the simulator's threads pass the GIL on sooner (speed only)
import numpy as np
t_start = time.perf_counter()
try:
    import grainfall.backends.cuda_multigrid as cm
    from grainfall.backends.cuda_kernels import cuda_status
except ImportError as err:
    print(json.dumps({"skip": f"cannot import the CUDA multigrid: {err}"})); raise SystemExit
lazy = "numba.cuda" not in sys.modules
ok, simulated, msg = cuda_status()
if not ok:
    print(json.dumps({"skip": msg})); raise SystemExit
if not simulated:
    print(json.dumps({"skip": "a real GPU: these checks are for the simulator"})); raise SystemExit
from numba import cuda
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver, _vcycle
from grainfall.fluid.operator import apply_operator

dev = cuda.to_device
out = {"lazy_import": lazy, "times": {}}


def problem(nx, ny, seed):
    rng = np.random.default_rng(seed)
    tx = np.exp(3.0 * rng.random((ny, nx + 1)))  # walls too: they must be ignored
    ty = np.exp(3.0 * rng.random((ny + 1, nx)))
    tx[rng.random(tx.shape) < 0.1] = 0.0  # some closed faces
    ty[rng.random(ty.shape) < 0.1] = 0.0
    m = 0.05 * rng.random((ny, nx)) + 0.01
    return tx, ty, m, rng.normal(size=(ny, nx)), rng.normal(size=(ny, nx))


def mask(text):  # the error message without its numbers (round-off in the last digit)
    return re.sub(r"[-+]?\d\.\d{3}e[-+]\d+", "#", text)


def bitwise(nx, ny, tx, ty, mm, v, nlev, **kw):
    n = nx * ny
    cpu = MultigridSolver(nx, ny)
    cpu.set_operator(tx, ty, mm)
    s = cm.CudaMultigridSolver(nx, ny, **kw)  # default block size
    s.set_operator(dev(tx), dev(ty), None if mm is None else dev(mm))
    r = {"levels": s.levels == cpu.levels and len(s.levels) == nlev,
         "singular": [s.singular, cpu.singular], "bottom_from": s._s0}
    for f in ("TX", "TY", "M", "D"):
        r[f] = bool(np.array_equal(getattr(s, f).copy_to_host(), getattr(cpu, f)))
    A = s.Ainv.copy_to_host()
    r["ainv_rel"] = float(np.abs(A - cpu.Ainv).max() / np.abs(cpu.Ainv).max())
    r["ainv_symmetric"] = bool(np.array_equal(A, A.T))
    z = cuda.device_array((ny, nx))
    s.vcycle(dev(v), z)
    cpu.Ainv[:] = A  # the CPU's V-cycle with the device's coarse inverse
    cpu.B[:n] = v.ravel()
    _vcycle(cpu.nxs, cpu.nys, cpu.oc, cpu.ox, cpu.oy, cpu.TX, cpu.TY, cpu.M, cpu.D, cpu.X,
            cpu.B, cpu.R, cpu.Ainv, cpu.nu)
    r["vcycle"] = bool(np.array_equal(z.copy_to_host().ravel(), cpu.X[:n]))
    r["vcycle_nonzero"] = bool(np.abs(cpu.X[:n]).max() > 0)
    r["coarse_b"] = bool(np.array_equal(s.B.copy_to_host()[n:], cpu.B[n:]))
    mid = slice(n, int(cpu.oc[-1]))  # levels between finest and coarsest
    r["coarse_x"] = bool(np.array_equal(s.X.copy_to_host()[mid], cpu.X[mid]))
    return r, s, cpu


# (1) 3 levels: coefficients, inverse diagonals, b - A x and one V-cycle bitwise
t0 = time.perf_counter()
nx, ny = 19, 13
tx, ty, m, b, v = problem(nx, ny, 1)
bit = {}
for name, mm in (("liquid", None), ("gas", m)):
    r, s, cpu = bitwise(nx, ny, tx, ty, mm, v, 3)
    rel = s.residual(dev(b), dev(v))
    bax = (b - apply_operator(tx, ty, mm, v)).ravel()  # s.residual leaves b - A x in s._q
    r["bax"] = bool(np.array_equal(s._q.copy_to_host(), bax))
    r["residual_rel"] = abs(rel / cpu.residual(b, v) - 1.0)
    bit[name] = r
out["bitwise"] = bit
out["times"]["bitwise"] = time.perf_counter() - t0
# (1b) a 260 x 1 strip: 4 levels 260, 130, 65, 33 cells, the last two (<= 100) in the bottom
# kernel (a 2-D grid with four levels would need ~1000 cells: too slow in the simulator)
t0 = time.perf_counter()
tx, ty, m, b, v = problem(260, 1, 3)
out["bottom"] = bitwise(260, 1, tx, ty, m, v, 4, bottom_cells=100)[0]
out["times"]["bottom"] = time.perf_counter() - t0

# (2) full solves on 9 x 8 (two levels), block size 16 (several blocks in every reduction)
t0 = time.perf_counter()
nx, ny = 9, 8
tx, ty, m, b, v = problem(nx, ny, 2)
tol = 1e-8
solves = {}
gas = None
for name, mm in (("liquid", None), ("gas", m)):
    bb = b - b.mean() if mm is None else b
    cpu = MultigridSolver(nx, ny)
    cpu.set_operator(tx, ty, mm)
    xc = v.copy()  # both from the same warm start, a random field
    ic = cpu.solve(bb, xc, tol)
    s = cm.CudaMultigridSolver(nx, ny, threads_per_block=16)
    s.set_operator(dev(tx), dev(ty), None if mm is None else dev(mm))
    bd, xd = dev(bb), dev(v)
    idv = s.solve(bd, xd, tol)
    x = xd.copy_to_host()
    solves[name] = {
        "its": [idv.iterations, ic.iterations],
        "res": [idv.residual, ic.residual],
        "res0": [idv.initial_residual, ic.initial_residual],
        "true_res": [s.residual(bd, xd), cpu.residual(bb, x)],
        "dx": float(np.abs(x - xc).max() / np.abs(xc).max()),
        "mean": float(abs(x.mean()) / np.abs(x).max()),
        "b_kept": bool(np.array_equal(bd.copy_to_host(), bb)),
    }
    if mm is not None:
        gas = (s, cpu, bb)
out["solves"] = solves
out["times"]["solves"] = time.perf_counter() - t0

# (3) too few iterations: stalled, names fluid.tolerance; raise_on_fail=False gives the info
t0 = time.perf_counter()
s, cpu, bb = gas
fails = {}
try:
    s.solve(dev(bb), dev(np.zeros((ny, nx))), 1e-14, maxiter=2)
    fails["stall_msg"] = None
except FluidSolverError as err:
    fails["stall_msg"] = str(err)
try:
    cpu.solve(bb, np.zeros((ny, nx)), 1e-14, maxiter=2)
except FluidSolverError as err:
    fails["stall_cpu"] = str(err)
i = s.solve(dev(bb), dev(np.zeros((ny, nx))), 1e-14, maxiter=2, raise_on_fail=False)
ic = cpu.solve(bb, np.zeros((ny, nx)), 1e-14, maxiter=2, raise_on_fail=False)
fails["stall_info"] = [[i.iterations, i.residual, i.initial_residual],
                       [ic.iterations, ic.residual, ic.initial_residual]]
# (4) a NaN in b: diverged (few no-op launches: the first batch is one iteration)
bn = bb.copy()
bn[3, 4] = np.nan
s._last_iterations = 1
try:
    s.solve(dev(bn), dev(np.zeros((ny, nx))), 1e-8)
    fails["nan_msg"] = None
except FluidSolverError as err:
    fails["nan_msg"] = str(err)
try:
    cpu.solve(bn, np.zeros((ny, nx)), 1e-8)
except FluidSolverError as err:
    fails["nan_cpu"] = str(err)
fails["masked_equal"] = [mask(fails["stall_msg"] or "") == mask(fails.get("stall_cpu", "-")),
                         mask(fails["nan_msg"] or "") == mask(fails.get("nan_cpu", "-"))]
out["fails"] = fails
out["times"]["fails"] = time.perf_counter() - t0
out["times"]["total"] = time.perf_counter() - t_start
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def sim():
    return run_json(_SCRIPT)


def test_import_is_lazy(sim):
    """Importing the module does not import numba.cuda (constructing a solver does)."""
    assert sim["lazy_import"]


@pytest.mark.parametrize("case", ["liquid", "gas"])
def test_levels_and_vcycle_bitwise(sim, case):
    """Eq. 21 (m = None, singular) and Eq. 14 (m > 0) on a 3-level hierarchy with closed faces:
    coarse coefficients, inverse diagonals, b - A x and one V-cycle (given the device's coarse
    inverse) bitwise the CPU's; the device's coarse inverse within round-off of LAPACK's."""
    r = sim["bitwise"][case]
    assert r["levels"]
    assert r["singular"] == [case == "liquid"] * 2
    for f in ("TX", "TY", "M", "D", "bax", "vcycle", "coarse_b", "coarse_x"):
        assert r[f], f
    assert r["vcycle_nonzero"]
    assert r["ainv_symmetric"]
    assert r["ainv_rel"] < 1e-11
    assert r["residual_rel"] < 1e-12


def test_bottom_kernel_bitwise(sim):
    """The levels of at most ``bottom_cells`` cells in ONE one-block launch: a 260 x 1 strip
    with four levels (260, 130, 65, 33 cells), the last two in it, the first two launched per
    level (the restriction into it from level 1, the injection out of it to level 1): the
    V-cycle, the coarse right-hand sides and the intermediate levels bitwise the CPU's. The
    19 x 13 cases above run levels 1 and 2 (10 x 7, 5 x 4) in it (default threshold)."""
    r = sim["bottom"]
    assert r["levels"] and r["bottom_from"] == 2
    assert all(sim["bitwise"][c]["bottom_from"] == 1 for c in ("liquid", "gas"))
    for f in ("TX", "TY", "M", "D", "vcycle", "coarse_b", "coarse_x"):
        assert r[f], f
    assert r["vcycle_nonzero"]


@pytest.mark.parametrize("case", ["liquid", "gas"])
def test_solve_matches_cpu(sim, case):
    """Full solves from a warm start: same iteration counts (or one off), both below the
    tolerance, the same solution to within the tolerance; the singular solve has zero mean and
    the caller's b is left as it was."""
    r = sim["solves"][case]
    tol = 1e-8
    assert abs(r["its"][0] - r["its"][1]) <= 1 and r["its"][0] >= 3, r["its"]
    assert max(r["res"]) <= tol
    assert r["res"][0] == pytest.approx(r["res"][1], rel=1e-3)
    assert r["res0"][0] == pytest.approx(r["res0"][1], rel=1e-12)
    assert max(r["true_res"]) <= 1.01 * tol
    assert r["dx"] <= 10 * tol
    assert r["b_kept"]
    if case == "liquid":
        assert r["mean"] < 1e-12


def test_stall_and_divergence_raise_like_the_cpu(sim):
    """maxiter too small: FluidSolverError 'stalled' naming fluid.tolerance (raise_on_fail=False
    returns the SolveInfo instead); a NaN in b: 'diverged'. Messages as the CPU's."""
    f = sim["fails"]
    assert f["stall_msg"] and "stalled" in f["stall_msg"]
    assert "fluid.tolerance" in f["stall_msg"] and "2 multigrid-PCG" in f["stall_msg"]
    (its, res, res0), (its_c, res_c, res0_c) = f["stall_info"]
    assert its == its_c == 2
    assert res == pytest.approx(res_c, rel=1e-6) and res > 1e-14
    assert res0 == pytest.approx(res0_c, rel=1e-12)
    assert f["nan_msg"] and "diverged" in f["nan_msg"]
    assert all(f["masked_equal"]), f
