"""Trajectories bitwise as recorded before the architecture step (issue 14), for both presets,
on the CPU and, for the small cases, under the CUDA simulator.

The reference is ``tests/data/trajectory_reference.npz``, written by
``tests/data/make_trajectory_reference.py`` from the code before the step, or the one recorded for
this machine's floating-point platform (``trajectory_reference.<platform>.npz``, from the same
code: bitwise equality holds within a platform, see the maker's docstring). A change that alters
the physics on purpose records new references and says so in its commit message.
"""

from __future__ import annotations

import importlib.util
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
REF_PATH = MAKER.reference_path()
REF = dict(np.load(REF_PATH))
WHY = (
    f"differs from the recorded reference {REF_PATH.name} (this platform: "
    f"{MAKER.platform_key()}; a platform without its own reference is compared with the CI's)"
)


@pytest.mark.parametrize("case", MAKER.CASES, ids=[c[0] for c in MAKER.CASES])
def test_run_bitwise_as_recorded(case):
    name, preset, over, until = case
    got = MAKER.run_case(preset, over, until)
    for key in ("pos0", "radius", "step", "n_couple", "pos", "vel", "P"):
        ref = REF.get(f"{name}/{key}")
        if ref is None:
            continue
        assert np.array_equal(got[key], ref), f"{name}: {key} {WHY}"


@pytest.mark.parametrize("case", MAKER.SMALL_CASES, ids=[c[0] for c in MAKER.SMALL_CASES])
def test_small_state_bitwise_as_recorded(case):
    name, preset, steps = case
    got = MAKER.run_small(preset, steps)
    assert np.array_equal(got["pos"], REF[f"{name}/pos"]), f"{name}: pos {WHY}"
    assert np.array_equal(got["vel"], REF[f"{name}/vel"]), f"{name}: vel {WHY}"


def test_cuda_simulator_bitwise_as_recorded(cuda_small_runs):
    """The small cases with ``run.backend = "cuda"`` under the CUDA simulator (run once for the
    session by the ``cuda_small_runs`` fixture of tests/conftest.py) equal the CPU reference."""
    r = cuda_small_runs
    assert r.returncode == 0, r.output[-3000:]
    if r.skip is not None:
        pytest.skip(r.skip)
    res = {
        name: bool(
            np.array_equal(r.data[f"cuda/{name}/pos"], REF[f"{name}/pos"])
            and np.array_equal(r.data[f"cuda/{name}/vel"], REF[f"{name}/vel"])
        )
        for name, _, _ in MAKER.SMALL_CASES
    }
    assert res == {name: True for name, _, _ in MAKER.SMALL_CASES}, WHY
