"""Write tests/data/trajectory_reference.npz: short CPU runs of both presets, to check that a
refactoring leaves the trajectories bitwise as they were (tests/regression/test_bitwise.py).

Run it only to record a new reference when the physics changes on purpose:
``python tests/data/make_trajectory_reference.py`` (and say so in the commit message).

Bitwise equality holds on one floating-point platform: numpy's float64 exp, log and power take
other code paths with other SIMD (AVX-512 or not), and the runs differ in the last bits (1e-12 of
the positions after 0.02 s). ``trajectory_reference.npz`` was recorded on the CI's platform; a
platform whose results differ gets its own file, ``trajectory_reference.<platform>.npz``
(:func:`platform_key`), recorded from the same code with ``--platform``; the test reads the
file of its platform if there is one.
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path

import numpy as np

import grainfall
from grainfall.simulation import Simulation
from grainfall.state import State

HERE = Path(__file__).resolve().parent


def platform_key() -> str:
    """The floating-point platform: the highest x86-64 level numpy dispatches to (``x86_v3``:
    AVX2 and FMA; ``x86_v4``: AVX-512), else the machine name."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as feats
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__ as feats
    levels = [k for k in ("X86_V4", "X86_V3", "X86_V2") if feats.get(k)]
    return levels[0].lower() if levels else platform.machine().lower()


def reference_path(key: str | None = None) -> Path:
    """The reference for platform ``key`` (default: this one's) if it was recorded, else the
    default reference (the CI's platform)."""
    own = HERE / f"trajectory_reference.{key or platform_key()}.npz"
    return own if own.exists() else HERE / "trajectory_reference.npz"


#: (name, preset, overrides, until [s]); reorder_interval 3 exercises the re-sort
CASES = [
    ("water", "water", {"cell.scale": 0.04, "run.reorder_interval": 3}, 0.02),
    ("air", "air", {"cell.scale": 0.04, "run.reorder_interval": 3}, 0.01),
    ("air_turn", "air", {"cell.scale": 0.04, "flip.duration": 0.002}, 0.004),
]


def run_case(preset: str, over: dict, until: float) -> dict[str, np.ndarray]:
    """Positions, velocities and fluid pressure at ``until`` (permanent grain order)."""
    cfg = grainfall.preset(preset, **{"output.progress": False, **over})
    sim = Simulation(cfg)
    st = sim.state
    out = {"pos0": st.permanent(st.pos), "radius": st.permanent(st.radius)}
    sim.run(until=until)
    out.update(pos=st.permanent(sim.state.pos), vel=st.permanent(sim.state.vel),
               step=np.array(sim.state.step), n_couple=np.array(sim.n_couple))  # fmt: skip
    if sim.fluid is not None:
        out["P"] = sim.fluid.fields()["P"]
    return out


def small_state(cfg: grainfall.Config) -> State:
    """Three rows of 17 grains in a 1.2 x 2.4 mm cell (few enough for the CUDA simulator)."""
    rng = np.random.default_rng(1)
    a = 70e-6
    xs = np.arange(a, cfg.width - a, 2.05 * a)
    pos = np.array([[x + rng.uniform(-5e-6, 5e-6), y] for y in (1.4e-3, 1.55e-3, 1.7e-3)
                    for x in xs])  # fmt: skip
    rad = a * rng.uniform(0.9, 1.0, len(pos))
    n = len(pos)
    return State(pos=pos, vel=np.zeros((n, 2)), radius=rad,
                 mass=cfg.grains.density * np.pi * rad**2 * cfg.cell.gap,
                 ids=np.arange(n, dtype=np.int64), layer=np.zeros(n, np.int16),
                 tracer=np.zeros(n, bool))  # fmt: skip


def small_config(preset: str, backend: str = "cpu") -> grainfall.Config:
    """The configuration of the small-state cases; ``backend``: ``"cpu"``, ``"cuda"`` (the
    fluid on the host: bitwise the CPU's) or ``"cuda_fluid"`` (the fluid on the device too)."""
    over = {"cell.scale": 1.0, "cell.width": 1.2e-3, "cell.height": 2.4e-3,
            "output.progress": False, "run.reorder_interval": 2,
            "run.backend": "cpu" if backend == "cpu" else "cuda",
            "run.device_fluid": backend == "cuda_fluid"}  # fmt: skip
    return grainfall.preset(preset, **over)


#: small-state cases: (name, preset, steps); run on the CPU here and under the CUDA simulator in
#: the test
SMALL_CASES = [("small_water", "water", 100), ("small_air", "air", 100)]


#: grain steps of the small cases with the fluid on the device (the CUDA simulator takes ~1 s per
#: device fluid update, and the small water case updates its fluid every step)
DEVICE_FLUID_STEPS = {"small_water": 10, "small_air": 100}


def small_simulation(preset: str, steps: int, backend: str = "cpu") -> Simulation:
    """The driver after ``steps`` grain steps from :func:`small_state` (in calls of 25)."""
    cfg = small_config(preset, backend)
    sim = Simulation(cfg, state=small_state(cfg))
    done = 0
    while done < steps:
        m = min(25, steps - done)
        sim.step(m)
        done += m
    return sim


def run_small(preset: str, steps: int, backend: str = "cpu") -> dict[str, np.ndarray]:
    """Positions and velocities after ``steps`` grain steps from :func:`small_state`."""
    st = small_simulation(preset, steps, backend).state
    return {"pos": st.permanent(st.pos), "vel": st.permanent(st.vel)}


def main() -> None:
    if "--print-platform" in sys.argv[1:]:
        ref = reference_path().name
        print(f"floating-point platform {platform_key()}; bitwise reference {ref}")
        return
    data = {}
    for name, preset, over, until in CASES:
        for k, v in run_case(preset, over, until).items():
            data[f"{name}/{k}"] = v
        print(name, "grains", data[f"{name}/pos"].shape[0], "steps", data[f"{name}/step"])
    for name, preset, steps in SMALL_CASES:
        for k, v in run_small(preset, steps).items():
            data[f"{name}/{k}"] = v
    if "--platform" in sys.argv[1:]:
        out = HERE / f"trajectory_reference.{platform_key()}.npz"
    else:
        out = HERE / "trajectory_reference.npz"
    np.savez_compressed(out, **data)
    print("wrote", out)


if __name__ == "__main__":
    main()
