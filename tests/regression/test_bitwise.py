"""Trajectories bitwise as recorded before the architecture step (issue 14), for both presets,
on the CPU and, for the small cases, under the CUDA simulator.

The reference is ``tests/data/trajectory_reference.npz``, written by
``tests/data/make_trajectory_reference.py`` from the code before the step. A change that alters
the physics on purpose records a new reference and says so in its commit message.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"


def _maker():
    spec = importlib.util.spec_from_file_location("make_ref", DATA / "make_trajectory_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MAKER = _maker()
REF = dict(np.load(DATA / "trajectory_reference.npz"))


@pytest.mark.parametrize("case", MAKER.CASES, ids=[c[0] for c in MAKER.CASES])
def test_run_bitwise_as_recorded(case):
    name, preset, over, until = case
    got = MAKER.run_case(preset, over, until)
    for key in ("pos0", "radius", "step", "n_couple", "pos", "vel", "P"):
        ref = REF.get(f"{name}/{key}")
        if ref is None:
            continue
        assert np.array_equal(got[key], ref), f"{name}: {key} differs from the recorded reference"


@pytest.mark.parametrize("case", MAKER.SMALL_CASES, ids=[c[0] for c in MAKER.SMALL_CASES])
def test_small_state_bitwise_as_recorded(case):
    name, preset, steps = case
    got = MAKER.run_small(preset, steps)
    assert np.array_equal(got["pos"], REF[f"{name}/pos"])
    assert np.array_equal(got["vel"], REF[f"{name}/vel"])


_SCRIPT = r"""
import importlib.util, json, sys
import numpy as np
from grainfall.backends.cuda import cuda_status
ok, simulated, msg = cuda_status()
if not ok:
    print(json.dumps({"skip": msg})); raise SystemExit
spec = importlib.util.spec_from_file_location("make_ref", sys.argv[1])
mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
ref = np.load(sys.argv[2])
out = {}
for name, preset, steps in mod.SMALL_CASES:
    got = mod.run_small(preset, steps, backend="cuda")
    out[name] = bool(np.array_equal(got["pos"], ref[name + "/pos"])
                     and np.array_equal(got["vel"], ref[name + "/vel"]))
print(json.dumps(out))
"""


def test_cuda_simulator_bitwise_as_recorded():
    if os.environ.get("GRAINFALL_SKIP_CUDA_TESTS"):
        pytest.skip("GRAINFALL_SKIP_CUDA_TESTS is set")
    env = dict(os.environ)
    env["NUMBA_ENABLE_CUDASIM"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(DATA / "make_trajectory_reference.py"),
         str(DATA / "trajectory_reference.npz")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in res:
        pytest.skip(res["skip"])
    assert res == {name: True for name, _, _ in MAKER.SMALL_CASES}
