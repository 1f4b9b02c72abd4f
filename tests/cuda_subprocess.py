"""The CUDA tests' subprocess: a script run with ``python -c`` with Numba's CUDA simulator on or
off (``NUMBA_ENABLE_CUDASIM`` must be set, or unset, before numba is first imported, so the
device code cannot run in the test process itself)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the small-state cases (``SMALL_CASES``, ``small_config``, ``small_state``, ...)
MAKER = ROOT / "tests" / "data" / "make_trajectory_reference.py"

#: The opening of a script of the small-state cases, run with ``MAKER`` as its first argument:
#: prints ``{"skip": reason}`` and stops without CUDA, else loads ``MAKER`` as ``mod`` (imports
#: ``json``, ``sys`` and ``numpy as np``).
SMALL_PRELUDE = r"""
import importlib.util, json, sys
import numpy as np
from grainfall.backends.cuda import cuda_status
ok, simulated, msg = cuda_status()
if not ok:
    print(json.dumps({"skip": msg})); raise SystemExit
spec = importlib.util.spec_from_file_location("make_ref", sys.argv[1])
mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
"""


def run_json(
    script: str, *args: str, simulator: bool = True, timeout: float = 900, skip_prefix: str = ""
) -> dict:
    """Run ``script`` with ``args`` in a subprocess of the repository's ``src`` (the simulator on
    with ``simulator``, off otherwise) and return the JSON object of its last stdout line.

    Skips the calling test when ``GRAINFALL_SKIP_CUDA_TESTS`` is set or the script printed
    ``{"skip": reason}`` (``skip_prefix`` + reason); raises ``AssertionError`` with the script's
    output when it failed. ``timeout`` [s]."""
    if os.environ.get("GRAINFALL_SKIP_CUDA_TESTS"):
        pytest.skip("GRAINFALL_SKIP_CUDA_TESTS is set")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_ENABLE_CUDASIM"}
    if simulator:
        env["NUMBA_ENABLE_CUDASIM"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", script, *args], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip
    if proc.returncode != 0:
        mode = "simulator" if simulator else "device"
        raise AssertionError(f"CUDA {mode} subprocess failed:\n{proc.stdout}\n{proc.stderr}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in res:
        pytest.skip(skip_prefix + str(res["skip"]))
    return res
