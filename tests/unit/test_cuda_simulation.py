"""``run.backend = "cuda"`` through the Simulation driver, coupled to the liquid, under Numba's
CUDA simulator (subprocess: NUMBA_ENABLE_CUDASIM must be set before numba is imported)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_SCRIPT = r"""
import copy, json
import numpy as np
from grainfall.backends.cuda import cuda_status
ok, simulated, msg = cuda_status()
if not ok:
    print(json.dumps({"skip": msg})); raise SystemExit
import grainfall
from grainfall.simulation import Simulation
from grainfall.state import State

cfg = grainfall.preset("water", **{"cell.scale": 1.0, "cell.width": 1.2e-3,
                                   "cell.height": 2.4e-3, "output.progress": False,
                                   "run.reorder_interval": 2})
rng = np.random.default_rng(1)
a = 70e-6
xs = np.arange(a, cfg.width - a, 2.05 * a)
pos = np.array([[x + rng.uniform(-5e-6, 5e-6), y] for y in (1.4e-3, 1.55e-3, 1.7e-3) for x in xs])
rad = a * rng.uniform(0.9, 1.0, len(pos))
def mk():
    n = len(pos)
    return State(pos=pos.copy(), vel=np.zeros((n, 2)), radius=rad.copy(),
                 mass=cfg.grains.density * np.pi * rad**2 * cfg.cell.gap,
                 ids=np.arange(n, dtype=np.int64), layer=np.zeros(n, np.int16),
                 tracer=np.zeros(n, bool))
cpu = Simulation(cfg, state=mk())
dev = Simulation(cfg.with_overrides({"run.backend": "cuda"}), state=mk())
for _ in range(4):
    cpu.step(25); dev.step(25)
P = lambda s: s.state.permanent(s.state.pos)
out = {"n": len(pos), "n_couple": cpu.n_couple, "equal": bool(np.array_equal(P(cpu), P(dev))),
       "dmax": float(np.abs(P(cpu) - P(dev)).max()), "moved": float(np.abs(P(cpu) - pos).max()),
       "fluid_equal": bool(np.array_equal(cpu.fluid.fields()["P"], dev.fluid.fields()["P"]))}
print(json.dumps(out))
"""


def test_cuda_backend_through_the_driver_matches_cpu():
    if os.environ.get("GRAINFALL_SKIP_CUDA_TESTS"):
        pytest.skip("GRAINFALL_SKIP_CUDA_TESTS is set")
    env = dict(os.environ)
    env["NUMBA_ENABLE_CUDASIM"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in res:
        pytest.skip(res["skip"])
    assert res["moved"] > 0 and res["n_couple"] >= 1
    assert res["equal"], res
    assert res["fluid_equal"]
