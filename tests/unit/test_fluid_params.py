"""FluidParams: the fluid's parameter object, its conversion from a Config, and the fluid layer's
independence of the configuration (only FluidParams.from_config reads one)."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

import grainfall
import grainfall.fluid
from grainfall.config import ConfigError
from grainfall.fluid import FluidModel, FluidParams, make_fluid, response_time

FLUID_DIR = Path(grainfall.fluid.__file__).parent


def small(preset="water", **over):
    return grainfall.preset(preset, **{"cell.width": 3.5e-3, "cell.height": 5.25e-3, **over})


def test_from_config_takes_what_the_fluid_needs_in_si_units():
    cfg = small("air", **{"fluid.coupling_interval": 7, "fluid.forces.added_mass": False})
    p = FluidParams.from_config(cfg)
    assert (p.model, p.width, p.height, p.gap) == ("gas", cfg.width, cfg.height, cfg.cell.gap)
    assert p.grain_diameter == cfg.grains.diameter
    assert p.grain_diameter_min == cfg.grains.diameter_range()[0]
    assert p.mean_radius == cfg.mean_radius
    assert p.grid_spacing == cfg.fluid.cell_diameters * cfg.grains.diameter
    assert (p.density, p.viscosity, p.pressure0) == (1.2, 1.8e-5, cfg.fluid.pressure0)
    assert (p.pressure_force, p.plate_stress, p.added_mass) == (True, True, False)
    assert p.coupling_safety == cfg.fluid.safety() == 0.25
    assert p.coupling_interval == 7 and p.grain_density == cfg.grains.density
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.viscosity = 1.0  # type: ignore[misc]
    assert dataclasses.replace(p, viscosity=2e-5).viscosity == 2e-5


def test_invalid_parameters_are_refused():
    p = FluidParams.from_config(small())
    for bad in ({"model": "oil"}, {"gap": 0.0}, {"rho_s_cutoff": 1.0}, {"density": -1.0},
                {"plate_stress_share": "half"}, {"coupling_interval": -1}):  # fmt: skip
        with pytest.raises(ValueError):
            dataclasses.replace(p, **bad)


def test_fluid_from_params_is_bitwise_the_fluid_from_config():
    cfg = small("air")
    rng = np.random.default_rng(1)
    a, b = FluidModel(cfg), FluidModel(FluidParams.from_config(cfg))
    assert a.params == b.params and a.grid.shape == b.grid.shape
    g = a.grid
    n = 500
    pos = np.ascontiguousarray(rng.uniform(0, 1, (n, 2)) * [g.width, g.height])
    vel = rng.normal(0, 0.05, (n, 2))
    radius = np.full(n, 70e-6)
    out = []
    for f in (a, b):
        f.update(pos, vel, radius, 1e-4)
        F, am, gp = np.zeros((n, 2)), np.zeros(n), np.zeros((n, 2))
        f.grain_forces(pos, radius, F, am, gp)
        out.append((F, am, gp, *f.fields().values()))
    for x, y in zip(*out, strict=True):
        assert np.array_equal(x, y)
    assert a.coupling_interval(1e-6) == b.coupling_interval(1e-6, cfg.grains.density)
    assert response_time(cfg) == response_time(b.params, cfg.grains.density, g)
    assert make_fluid(FluidParams.from_config(small(**{"fluid.model": "none"}))) is None


def test_an_unrunnable_coupling_raises_config_error_naming_the_key():
    p = FluidParams.from_config(small())
    tau = response_time(p)
    assert math.isfinite(tau)
    for fluid in (FluidModel(p), FluidModel(small())):
        with pytest.raises(ConfigError, match="time.dt"):
            fluid.coupling_interval(10 * tau)


def _imports(tree: ast.AST):
    """(module, enclosing function names, under TYPE_CHECKING) of every import in a module."""

    def walk(node, funcs, typing):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                for a in child.names:
                    yield a.name, funcs, typing
            elif isinstance(child, ast.ImportFrom):
                yield child.module or "", funcs, typing
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                yield from walk(child, (*funcs, child.name), typing)
            elif isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                yield from walk(child, funcs, True)
            else:
                yield from walk(child, funcs, typing)

    yield from walk(tree, (), False)


def test_the_fluid_layer_reads_no_config_and_no_analysis():
    files = sorted(FLUID_DIR.glob("*.py"))
    assert {"params.py", "cic.py", "coupling.py"} <= {f.name for f in files}
    for f in files:
        for mod, funcs, typing in _imports(ast.parse(f.read_text())):
            assert not mod.startswith("grainfall.analysis"), f"{f.name} imports {mod}"
            if mod.startswith("grainfall.config") and not typing:
                assert (f.name, funcs) == ("params.py", ("from_config",)), (
                    f"{f.name} imports {mod} in {funcs or 'the module'}"
                )
