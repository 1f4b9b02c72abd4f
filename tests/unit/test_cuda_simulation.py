"""``run.backend = "cuda"`` through the Simulation driver, coupled to the liquid, under Numba's
CUDA simulator (subprocess: NUMBA_ENABLE_CUDASIM must be set before numba is imported).

The case is the small water case of tests/data/make_trajectory_reference.py (three rows of 17
grains in a 1.2 x 2.4 mm cell, re-sorted every 2nd build, 4 x 25 steps), run on the CPU and on the
device in one subprocess by the session fixture ``cuda_small_runs`` (tests/conftest.py), which
tests/regression/test_bitwise.py uses too; the small air case with the fluid on the device
(``run.device_fluid``) also through a checkpoint and ``Simulation.resume``."""

from __future__ import annotations

import numpy as np
import pytest

from tests.cuda_subprocess import MAKER, SMALL_PRELUDE, run_json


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


@pytest.mark.parametrize("name", ["small_water", "small_air"])
def test_device_fluid_coupled_run_matches_cpu_within_round_off(cuda_small_runs, name):
    """``run.device_fluid`` (default with the CUDA backend): the liquid (Eq. 21) and the gas
    (Eq. 14) update on the device from the device grains, coupled steps (``DEVICE_FLUID_STEPS``
    of make_trajectory_reference.py: water 10 steps = 11 fluid updates, air 100 steps in calls of
    25 = 8 updates, grains re-sorted every 2nd build) against the CPU run of the same steps.

    The device's pointwise fluid kernels and its V-cycle repeat the CPU's arithmetic; the PCG's
    dot products are tree reductions instead of serial sums, so the pressure differs from the
    CPU's by round-off of the solves (the same number of fluid updates and coupling intervals),
    and so do the grains a few fluid updates later. Measured under the simulator: positions
    bitwise equal, pressure within 1e-16 of its range, fluid force within 4e-16. The bounds, 1e-9
    relative (pressure, fluid force) and 1e-12 cell widths (positions), are round-off: the fluid
    force is 20-37 % of a grain's weight here and the grains move 3e-4 (water) and 1e-2 (air)
    cell widths, so a 1 % error in one fluid term or a stale held force would show as ~1e-6 cell
    widths or more."""
    r = cuda_small_runs
    assert r.returncode == 0, r.output[-3000:]
    if r.skip is not None:
        pytest.skip(r.skip)
    d = r.data
    cpu, dev = f"cpu_short/{name}/", f"cuda_fluid/{name}/"
    assert bool(d[dev + "device_fluid"]) and not bool(d[f"cuda/{name}/device_fluid"])
    assert int(d[dev + "updates"]) == int(d[cpu + "updates"]) >= 3
    assert int(d[dev + "n_couple"]) == int(d[cpu + "n_couple"])
    moved = float(np.abs(d[cpu + "pos"] - d[f"{name}/pos0"]).max())
    width = 1.2e-3  # m, the small cases' cell (tests/data/make_trajectory_reference.py)
    assert moved > 1e-9 * width
    dpos = float(np.abs(d[dev + "pos"] - d[cpu + "pos"]).max())
    assert dpos <= 1e-12 * width, (dpos, moved)
    P_cpu, P_dev = d[cpu + "P"], d[dev + "P"]
    dP = float(np.abs(P_dev - P_cpu).max()) / max(float(np.ptp(P_cpu)), 1e-300)
    assert dP <= 1e-9, dP
    f_cpu, f_dev = d[cpu + "f_fluid"], d[dev + "f_fluid"]
    df = float(np.abs(f_dev - f_cpu).max()) / float(np.abs(f_cpu).max())
    assert float(np.abs(f_cpu).max()) > 0 and df <= 1e-9, df
    m_cpu, m_dev = d[cpu + "m_added"], d[dev + "m_added"]
    assert np.allclose(m_dev, m_cpu, rtol=1e-12, atol=0), float(np.abs(m_dev - m_cpu).max())


_RESUME_SCRIPT = (
    SMALL_PRELUDE
    + r"""
from pathlib import Path
from grainfall.simulation import Simulation
tmp = Path(sys.argv[2])
cfg = mod.small_config("air", "cuda_fluid")
a = Simulation(cfg, state=mod.small_state(cfg), out=tmp / "a")
dt = a.dt
a.run(until=25 * dt)
del a
b = Simulation.resume(tmp / "a")
kind = type(b.fluid).__name__
b.run(until=50 * dt)
c = Simulation(cfg, state=mod.small_state(cfg), out=tmp / "c")
c.run(until=50 * dt)
out = {"kind": kind, "steps": [b.state.step, c.state.step],
       "updates": [b.fluid.n_updates, c.fluid.n_updates]}
for sim, tag in ((b, "b"), (c, "c")):
    sim.engine.sync_to_host(full=True)
    st = sim.state
    out[tag] = {"pos": st.permanent(st.pos).tolist(), "vel": st.permanent(st.vel).tolist(),
                "f_fluid": st.permanent(st.f_fluid).tolist(), "P": sim.fluid.fields()["P"].tolist()}
print(json.dumps(out))
"""
)


def test_device_fluid_run_resumes_bitwise(tmp_path):
    """The small air case with the gas (Eq. 14) on the device: 25 steps, a checkpoint, a new
    process-like start with ``Simulation.resume`` (the device fluid loaded from the checkpoint's
    fluid state, the held fluid terms from its per-grain arrays), 25 more steps: positions,
    velocities, held fluid force and pressure bitwise those of 50 uninterrupted steps."""
    r = run_json(_RESUME_SCRIPT, str(MAKER), str(tmp_path), timeout=600)
    assert r["kind"] == "CudaFluidModel"
    assert r["steps"] == [50, 50] and r["updates"][0] == r["updates"][1] >= 3
    for key in ("pos", "vel", "f_fluid", "P"):
        assert np.array_equal(np.array(r["b"][key]), np.array(r["c"][key])), key
