"""The compiled multigrid-preconditioned CG against scipy on variable-coefficient problems."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from grainfall.fluid.incompressible import face_transmissibility
from grainfall.fluid.multigrid import FluidSolverError, MultigridSolver, assemble_csr


def random_problem(nx, ny, contrast=100.0, seed=0):
    rng = np.random.default_rng(seed)
    k = np.exp(np.log(contrast) * rng.random((ny, nx)))
    tx = np.empty((ny, nx + 1))
    ty = np.empty((ny + 1, nx))
    face_transmissibility(k, 1.0, 1.3, tx, ty)
    b = rng.normal(size=(ny, nx))
    return tx, ty, b


@pytest.mark.parametrize(("nx", "ny"), [(37, 53), (64, 33), (1, 7), (9, 1), (5, 3), (13, 130)])
def test_singular_neumann_problem_matches_spsolve(nx, ny):
    tx, ty, b = random_problem(nx, ny)
    b -= b.mean()
    s = MultigridSolver(nx, ny)
    s.set_operator(tx, ty, None)
    assert s.singular
    x = np.zeros((ny, nx))
    info = s.solve(b, x, 1e-10)
    assert info.residual <= 1e-10
    assert s.residual(b, x) <= 1e-9
    assert abs(x.mean()) < 1e-12 * np.abs(x).max()
    A = assemble_csr(tx, ty, None).tolil()
    A[0, :] = 0.0
    A[0, 0] = 1.0
    bb = b.ravel().copy()
    bb[0] = 0.0
    xs = spla.spsolve(A.tocsc(), bb)
    xs -= xs.mean()
    np.testing.assert_allclose(x.ravel(), xs, atol=1e-8 * np.abs(xs).max())


def test_problem_with_diagonal_matches_spsolve_and_warm_start_helps():
    nx, ny = 45, 71
    tx, ty, b = random_problem(nx, ny, seed=1)
    m = np.full((ny, nx), 1e-3)
    s = MultigridSolver(nx, ny)
    s.set_operator(tx, ty, m)
    assert not s.singular
    x = np.zeros((ny, nx))
    cold = s.solve(b, x, 1e-8)
    xs = spla.spsolve(assemble_csr(tx, ty, m).tocsc(), b.ravel())
    np.testing.assert_allclose(x.ravel(), xs, atol=1e-6 * np.abs(xs).max())
    x2 = x * (1 + 1e-4)
    warm = s.solve(b, x2, 1e-8)
    assert warm.iterations < cold.iterations
    assert cold.iterations <= 20  # multigrid-quality convergence at 100x contrast


def test_residual_reaches_tolerance_on_large_contrast_grid():
    nx, ny = 143, 229
    tx, ty, b = random_problem(nx, ny, contrast=300.0, seed=2)
    b -= b.mean()
    s = MultigridSolver(nx, ny)
    s.set_operator(tx, ty, None)
    x = np.zeros((ny, nx))
    info = s.solve(b, x, 1e-8)
    assert info.residual <= 1e-8
    assert s.residual(b, x) <= 2e-8
    assert info.iterations <= 25


def test_failures_raise_a_clear_error():
    tx, ty, b = random_problem(20, 30)
    b -= b.mean()
    s = MultigridSolver(20, 30)
    s.set_operator(tx, ty, None)
    with pytest.raises(FluidSolverError, match="stalled"):
        s.solve(b, np.zeros((30, 20)), 1e-14, maxiter=1)
    bad = b.copy()
    bad[3, 3] = np.nan
    with pytest.raises(FluidSolverError, match="diverged"):
        s.solve(bad, np.zeros((30, 20)), 1e-8)
