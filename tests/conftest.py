"""Shared fixtures: tiny configurations and hand-made grain states."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

import grainfall
from grainfall.state import State
from tests.cuda_subprocess import MAKER, ROOT, SMALL_PRELUDE


def make_state(pos, radius, density=2500.0, gap=1e-3, vel=None) -> State:
    """A State from positions (n,2) [m] and radii (n,) [m]."""
    pos = np.ascontiguousarray(np.asarray(pos, float))
    radius = np.ascontiguousarray(np.asarray(radius, float))
    n = radius.size
    vel = np.zeros((n, 2)) if vel is None else np.ascontiguousarray(np.asarray(vel, float))
    return State(
        pos=pos,
        vel=vel,
        radius=radius,
        mass=density * math.pi * radius**2 * gap,
        ids=np.arange(n, dtype=np.int64),
        layer=np.zeros(n, np.int16),
        tracer=np.zeros(n, bool),
    )


def dry_config(**over):
    """A small dry configuration (no fluid, no friction, no gravity unless overridden)."""
    base = {
        "fluid.model": "none",
        "friction.enabled": False,
        "time.gravity": 0.0,
        "contacts.stiffness": 100.0,
        "output.progress": False,
        "cell.scale": 0.1,
    }
    base.update(over)
    return grainfall.preset("air", **base)


@pytest.fixture
def tiny_air():
    """A tiny dry air-preset cell (a few hundred grains)."""
    return grainfall.preset(
        "air",
        **{"cell.scale": 0.05, "fluid.model": "none", "output.progress": False},
    )


# ------------------------------------------------------------------------------------------------
# the small-state cases under Numba's CUDA simulator, run once for the whole session

_CUDA_SMALL_SCRIPT = (
    SMALL_PRELUDE
    + r"""
out = {}
for name, preset, steps in mod.SMALL_CASES:
    out[name + "/pos0"] = mod.small_state(mod.small_config(preset)).pos
    short = mod.DEVICE_FLUID_STEPS[name]
    for backend, n, tag in (("cpu", steps, "cpu"), ("cuda", steps, "cuda"),
                            ("cpu", short, "cpu_short"), ("cuda_fluid", short, "cuda_fluid")):
        sim = mod.small_simulation(preset, n, backend=backend)
        st = sim.state
        sim.engine.sync_to_host(full=True)
        key = tag + "/" + name
        out[key + "/pos"] = st.permanent(st.pos)
        out[key + "/vel"] = st.permanent(st.vel)
        out[key + "/n_couple"] = np.array(sim.n_couple)
        if sim.fluid is not None:
            out[key + "/P"] = sim.fluid.fields()["P"]
            out[key + "/f_fluid"] = st.permanent(st.f_fluid)
            out[key + "/m_added"] = st.permanent(st.m_added)
            out[key + "/updates"] = np.array(sim.fluid.n_updates)
            out[key + "/device_fluid"] = np.array(sim.info().get("device_fluid", False))
np.savez(sys.argv[2], **out)
print(json.dumps({"saved": sys.argv[2]}))
"""
)


@pytest.fixture(scope="session")
def cuda_small_runs(tmp_path_factory) -> SimpleNamespace:
    """The small-state cases of tests/data/make_trajectory_reference.py (``SMALL_CASES``), each
    through the Simulation driver on the CPU and with ``run.backend = "cuda"`` under Numba's CUDA
    simulator, in one subprocess (NUMBA_ENABLE_CUDASIM must be set before numba is imported).
    Shared by tests/regression/test_bitwise.py (the device against the recorded reference) and
    tests/unit/test_cuda_simulation.py (the device against the CPU, coupled to the liquid), which
    ran the same small water case each in a subprocess of its own.

    ``returncode`` and ``output`` of the subprocess; ``skip``: why there is no CUDA (or None);
    ``data``: ``{name}/pos0`` and ``{tag}/{name}/{pos,vel,n_couple,P,f_fluid,m_added,updates,
    device_fluid}`` arrays, for ``cpu`` and ``cuda`` (the fluid on the host) after the case's
    steps, and ``cpu_short`` and ``cuda_fluid`` (the fluid on the device too) after
    ``DEVICE_FLUID_STEPS`` of tests/data/make_trajectory_reference.py."""
    if os.environ.get("GRAINFALL_SKIP_CUDA_TESTS"):
        pytest.skip("GRAINFALL_SKIP_CUDA_TESTS is set")
    out = tmp_path_factory.mktemp("cuda_small") / "runs.npz"
    env = dict(os.environ)
    env["NUMBA_ENABLE_CUDASIM"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", _CUDA_SMALL_SCRIPT, str(MAKER), str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    res = SimpleNamespace(returncode=proc.returncode, output=proc.stdout + proc.stderr,
                          skip=None, data={})  # fmt: skip
    if proc.returncode == 0:
        msg = json.loads(proc.stdout.strip().splitlines()[-1])
        res.skip = msg.get("skip")
        if res.skip is None:
            with np.load(out) as z:
                res.data = {k: z[k] for k in z.files}
    return res


# ------------------------------------------------------------------------------------------------
# one Dask cluster for the session


@pytest.fixture(scope="session")
def dask_client():
    """A Dask ``LocalCluster`` of 2 worker processes with one thread (and one Numba thread) each,
    started once for the session: tests/regression/test_calibrate.py and test_sweep.py both use
    this layout (they started one each, and each paid for the workers' imports)."""
    pytest.importorskip("distributed")
    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",
        env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"},
    )
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


# ------------------------------------------------------------------------------------------------
# two workers (make test: pytest -n 2 --dist loadgroup, pytest-xdist)

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Each worker's Numba pool keeps all cores (the 1-vs-2-thread tests need 2 threads), so two
    # workers may ask for twice the cores; OpenMP threads that wait passively leave the core to
    # the other worker instead of spinning on it between parallel regions. Results are bitwise
    # independent of the threads. Must be set before the first parallel kernel starts the pool.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist, tests that share a module-, class- or session-scoped fixture of this
    suite go to ONE worker (an ``xdist_group`` per set of tests linked by such fixtures, directly
    or through another test), so that the fixture is built once and not once per worker
    (``--dist loadgroup``). Tests without such a fixture are spread freely, and so are two sets
    of tests of one module that share none. Nothing changes without xdist."""
    if not hasattr(config, "workerinput"):
        return
    parent: dict[str, str] = {}

    def find(k: str) -> str:
        while parent.setdefault(k, k) != k:
            k = parent[k]
        return k

    linked = {}
    for item in items:
        keys = []
        for defs in item._fixtureinfo.name2fixturedefs.values():
            d = defs[-1]
            if not d.baseid or d.scope == "function":
                continue  # pytest's own fixtures (tmp_path_factory, ...) and per-test ones
            keys.append(f"{d.baseid}::{d.argname}")
        if keys:
            linked[item] = keys
            for k in keys[1:]:
                parent[find(k)] = find(keys[0])
    for item, keys in linked.items():
        item.add_marker(pytest.mark.xdist_group(find(keys[0])))
