"""``run.backend = "cuda"`` through the Simulation driver, coupled to the liquid, under Numba's
CUDA simulator (subprocess: NUMBA_ENABLE_CUDASIM must be set before numba is imported).

The case is the small water case of tests/data/make_trajectory_reference.py (three rows of 17
grains in a 1.2 x 2.4 mm cell, re-sorted every 2nd build, 4 x 25 steps), run on the CPU and on the
device in one subprocess by the session fixture ``cuda_small_runs`` (tests/conftest.py), which
tests/regression/test_bitwise.py uses too."""

from __future__ import annotations

import numpy as np
import pytest


def test_cuda_backend_through_the_driver_matches_cpu(cuda_small_runs):
    r = cuda_small_runs
    assert r.returncode == 0, r.output
    if r.skip is not None:
        pytest.skip(r.skip)
    d = r.data
    cpu, dev = d["cpu/small_water/pos"], d["cuda/small_water/pos"]
    res = {
        "n": len(cpu),
        "n_couple": int(d["cpu/small_water/n_couple"]),
        "equal": bool(np.array_equal(cpu, dev)),
        "dmax": float(np.abs(cpu - dev).max()),
        "moved": float(np.abs(cpu - d["small_water/pos0"]).max()),
        "fluid_equal": bool(np.array_equal(d["cpu/small_water/P"], d["cuda/small_water/P"])),
    }
    assert res["moved"] > 0 and res["n_couple"] >= 1
    assert res["equal"], res
    assert res["fluid_equal"]
