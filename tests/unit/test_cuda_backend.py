"""The CUDA grain engine against the CPU path (grainfall.backends.cuda, docs/gpu.md).

The kernels run in a subprocess: under Numba's CUDA simulator (``NUMBA_ENABLE_CUDASIM=1`` must be
set before numba is first imported) on any machine, and on the real GPU where one is usable.
Set ``GRAINFALL_SKIP_CUDA_TESTS=1`` to skip them.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.cuda_subprocess import run_json

ROOT = Path(__file__).resolve().parents[2]

# Run in a fresh interpreter; prints one JSON line.
_SCRIPT = r"""
import copy, json, sys
import numpy as np

mode = sys.argv[1]
try:
    from grainfall.backends.cuda import CudaGrainEngine, cuda_status
except ImportError as err:
    print(json.dumps({"skip": f"cannot import the CUDA backend: {err}"})); raise SystemExit
ok, simulated, msg = cuda_status()
if not ok:
    print(json.dumps({"skip": msg})); raise SystemExit
if mode == "gpu" and simulated:
    print(json.dumps({"skip": "simulator, not a GPU"})); raise SystemExit

import grainfall
from grainfall.simulation import Simulation
from grainfall.state import State


def state(cfg, pos, rad, vel):
    pos = np.ascontiguousarray(pos, float); rad = np.ascontiguousarray(rad, float)
    n = rad.size
    return State(pos=pos, vel=np.ascontiguousarray(vel, float), radius=rad,
                 mass=cfg.grains.density * np.pi * rad**2 * cfg.cell.gap,
                 ids=np.arange(n, dtype=np.int64), layer=np.zeros(n, np.int16),
                 tracer=np.zeros(n, bool))


def pile_and_colliders(seed=3):
    # 1.5 mm x 2.4 mm cell, gravity and plate friction on, grains re-sorted every 2nd build
    cfg = grainfall.preset("air", **{"cell.scale": 0.03, "fluid.model": "none",
                                     "output.progress": False, "run.reorder_interval": 2})
    rng = np.random.default_rng(seed)
    W, H = cfg.width, cfg.height
    a = 70e-6
    pos, rad, vel = [], [], []
    x, y, row = a, a, 0
    while len(pos) < 30:  # a loose triangular pile on the bottom, jiggling
        pos.append([x, y]); rad.append(a * rng.uniform(0.9, 1.1)); vel.append(rng.normal(0, .01, 2))
        x += 2.0 * a
        if x > W - a:
            row += 1; x = a + (a if row % 2 else 0.0); y += 1.75 * a
    for k in range(8):  # grains falling onto it and colliding with each other
        pos.append([W * (0.12 + 0.11 * k), H * 0.45 + 3 * a * (k % 2)])
        rad.append(a * rng.uniform(0.9, 1.1)); vel.append([(-1) ** k * 0.08, -0.1])
    return cfg, state(cfg, pos, rad, vel)


out = {}
cfg, st0 = pile_and_colliders()
cpu = Simulation(cfg, state=copy.deepcopy(st0))
dev = Simulation(cfg, state=copy.deepcopy(st0))
# tiny initial cell capacity and row width: the device must regrow both
eng = CudaGrainEngine(dev.state, dev.params, dev.engine.nl, check_interval=5, cell_capacity=2,
                      row_width=3)
cpu.engine.advance(300)
for n in (1, 49, 250):
    eng.advance(n)
eng.sync_to_host()
P = lambda s, a: s.state.permanent(a)
out["n"] = int(st0.n)
out["W"] = float(cfg.width)
out["max_dpos"] = float(np.abs(P(cpu, cpu.state.pos) - P(dev, dev.state.pos)).max())
out["max_dvel"] = float(np.abs(P(cpu, cpu.state.vel) - P(dev, dev.state.vel)).max())
out["max_vel"] = float(np.abs(cpu.state.vel).max())
eq = {}
for name in ("pos", "vel"):
    eq[name] = bool(np.array_equal(P(cpu, getattr(cpu.state, name)),
                                   P(dev, getattr(dev.state, name))))
for name in ("force", "vel_pred", "f_prev", "p_inplane", "max_overlap"):
    eq[name] = bool(np.array_equal(P(cpu, getattr(cpu.state, name)),
                                   P(dev, getattr(dev.state, name))))
out["equal"] = eq
out["builds"] = [cpu.engine.nl.builds, dev.engine.nl.builds]
out["reorders"] = eng.reorders
out["grew"] = [eng.cap > 2, eng.nbr.shape[1] > 3]
out["pile_moving"] = float(np.abs(cpu.state.vel[:30]).max())
# the synced state continues bitwise on the CPU
cpu.engine.advance(100); dev.engine.advance(100)
out["resume_equal"] = bool(np.array_equal(P(cpu, cpu.state.pos), P(dev, dev.state.pos)))

# binary head-on collisions on the device (no gravity, no friction)
es = []
for r2 in (70e-6, 40e-6):
    ccfg = grainfall.preset("air", **{"cell.scale": 0.03, "fluid.model": "none",
                                      "friction.enabled": False, "time.gravity": 0.0,
                                      "contacts.stiffness": 100.0, "output.progress": False})
    r1, v = 70e-6, 0.05
    gap = 0.2 * (r1 + r2)
    x0, y0 = 0.5 * ccfg.width, 0.5 * ccfg.height
    st = state(ccfg, [[x0 - r1 - gap / 2, y0], [x0 + r2 + gap / 2, y0]], [r1, r2],
               [[v, 0.0], [-v, 0.0]])
    sim = Simulation(ccfg, state=st)
    e = CudaGrainEngine(sim.state, sim.params, sim.engine.nl)
    touched = False
    for _ in range(200):
        e.advance(10)
        e.sync_to_host(full=False)
        p = sim.state.permanent(sim.state.pos)
        d = (r1 + r2) - abs(p[1, 0] - p[0, 0])
        touched = touched or d > 0
        if touched and d <= 0:
            break
    vv = sim.state.permanent(sim.state.vel)
    es.append(float((vv[1, 0] - vv[0, 0]) / (2 * v)))
out["restitution"] = es
out["simulated"] = simulated
print(json.dumps(out))
"""


def _run(mode: str) -> dict:
    return run_json(_SCRIPT, mode, simulator=mode == "sim", timeout=600)


@pytest.fixture(scope="module", params=["sim", "gpu"])
def cuda_run(request):
    return request.param, _run(request.param)


def test_device_matches_cpu(cuda_run):
    """Same few hundred steps from the same state (contacts, walls, plate friction, neighbour
    rebuilds with re-sorts and regrown cells/rows): positions within 1e-12 of the cell size;
    bitwise equal under the simulator (and on hardware with exact_fp, the default)."""
    mode, r = cuda_run
    assert r["builds"][0] == r["builds"][1] and r["builds"][0] >= 4
    assert r["reorders"] >= 2 and all(r["grew"])
    assert r["pile_moving"] > 0.0
    assert r["max_dpos"] <= 1e-12 * r["W"]
    assert r["max_dvel"] <= 1e-9 * r["max_vel"]
    if mode == "sim":
        assert all(r["equal"].values()), r["equal"]
        assert r["resume_equal"]


def test_device_restitution(cuda_run):
    _, r = cuda_run
    for e in r["restitution"]:
        assert e == pytest.approx(0.55, abs=0.01)


def test_import_needs_no_cuda_and_error_names_backend():
    """Importing grainfall and the backend module does not import numba.cuda; without a GPU and
    without the simulator, constructing the engine raises a RuntimeError naming run.backend."""
    code = (
        "import sys, grainfall, grainfall.simulation, grainfall.backends.cuda as cg\n"
        "assert 'numba.cuda' not in sys.modules, 'numba.cuda imported eagerly'\n"
        "ok, sim, msg = cg.cuda_status()\n"
        "if ok:\n"
        "    print('GPU')\n"
        "else:\n"
        "    try:\n"
        "        cg.import_cuda()\n"
        "    except RuntimeError as err:\n"
        "        assert 'run.backend' in str(err), err\n"
        "        print('RAISED')\n"
    )
    env = dict(os.environ)
    env.pop("NUMBA_ENABLE_CUDASIM", None)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() in ("GPU", "RAISED")
