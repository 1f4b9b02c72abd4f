"""Every CUDA kernel of the package compiles to PTX for sm_90, without FMA contraction and with
correctly rounded float64 division and square root (no GPU needed; docs/gpu.md, "Checked without
a GPU: PTX for sm_90").

The CUDA simulator, which runs the other CUDA tests, executes the kernels as Python and never
types them for the device: a kernel can pass every simulator test and still fail to compile on a
GPU (Numba 0.68's CUDA target cannot compile the builtin two-argument ``min``/``max``, say). Here
ONE subprocess WITHOUT ``NUMBA_ENABLE_CUDASIM`` builds each kernel module's kernels through its
own factory (the production re-binding of the device laws and of ``min``/``max``), with the
grain engine's no-FMA wrapper installed, and compiles every kernel with
``numba.cuda.compile_ptx(..., cc=(9, 0))`` for the argument types of its launch sites (libNVVM
only: no driver; the device functions' compute-capability lookup is patched to (9, 0)). The
kernels are enumerated from the modules' own ``_KERNELS`` tuples, so a kernel added without an
entry in the script's ``SIGS`` fails :func:`test_every_kernel_has_a_signature`. The script prints
one JSON line; the test functions read it. Skipped when libNVVM or libdevice (a CUDA toolkit)
cannot be found or loaded, or with ``GRAINFALL_SKIP_CUDA_TESTS=1``. About 35 s.
"""

from __future__ import annotations

import pytest

from tests.cuda_subprocess import run_json

_SCRIPT = r"""
import json, re, sys, time, types
t_start = time.perf_counter()
try:
    from numba import cuda, types as T
    from numba.cuda.cudadrv import nvvm
    nvvm_version = nvvm.NVVM().get_version()
    nvvm.LibDevice()  # compile_ptx links libdevice (also part of the toolkit)
except Exception as err:  # noqa: BLE001 - no toolkit, no libNVVM, or another numba layout
    msg = f"{type(err).__name__}: {err}".replace("\n", " ")
    print(json.dumps({"skip": f"libNVVM / libdevice cannot be found or loaded ({msg})"}))
    raise SystemExit
import numba.cuda.dispatcher as nd
import grainfall.backends.cuda_kernels as ck

CC = (9, 0)
nd.get_current_device = lambda: types.SimpleNamespace(compute_capability=CC)  # no driver
ck.cuda_status = lambda: (True, False, "PTX check (no device)")  # import_cuda() succeeds
no_fma = ck._disable_fma_contraction()

f8, i8, b1 = T.float64, T.int64, T.boolean
A1, A2, A3 = T.float64[::1], T.float64[:, ::1], T.float64[:, :, ::1]
I1, I2 = T.int64[::1], T.int64[:, ::1]
J1, J2 = T.int32[::1], T.int32[:, ::1]
JF = T.int32[::1, :]  # the engine's neighbour rows: (n, width) int32, column-major
B1 = T.boolean[::1]
# the argument types at the launch sites (backends/cuda.py, cuda_fluid.py, cuda_multigrid.py):
# packed S (NS, n, 2) and G (NG, n) float64 C order; S[k] (n, 2), G[k] (n,); Python ints int64
SIGS = {
    "grain": {
        "step": (A3, A2, JF, J1, B1, A1, I1, i8, i8),
        "clear": (J1, I1),
        "bin": (A2, A1, I1, J1, J2, J1, I1),
        "sort": (J1, J2),
        "rows": (A2, A1, A1, I1, J1, J2, J1, JF, J1, A2, I1),
        "scan": (J1, I1),
        "order": (J1, J2, I1, I1),
        "gather": (A3, A2, I1, I1, A3, A2, I1),
    },
    "coupling": {"external": (A3, A2, A1), "speed": (A3, A1)},
    "fluid": {
        "bucket_count": (A2, A1, f8, I1, A1, I2, i8),
        "bucket_scan": (I2, I1),
        "bucket_start": (I1, I1),
        "bucket_place": (I1, I2, I1, I1, i8),
        "zero": (A1,),
        "scatter": (i8, A2, A2, A1, f8, f8, I1, I1, A3, A3, A3),
        "tents": (A2, A2, A1, f8, f8, i8, i8, I1, I2, A2),
        "gather": (I1, I2, A2, A3, A3, A3),
        "finish": (f8, A3, A3, A3, A2, A2, A2, A2, A2),
        "kappa": (A2, f8, f8, f8, f8, A2, A2, A2),
        "flux": (A2, A2, f8, f8, A2, A2),
        "trans": (A2, f8, f8, A2, A2),
        "rhs": (A2, A2, A2),
        "rhs_mean": (A2, A1),
        "sub": (A2, A1),
        "gas_faces": (A2, A2, f8, f8, A2, A2),
        "gas_cells": (A2,) * 6 + (f8, f8) + (A2,) * 6,
        "add": (A2, A2),
        "advection_rows": (A2, A2, A2, A2, A2, A1),
        "min_rows": (A2, A1),
        "min_final": (A1, A1, i8),
        "face_grad": (A2, f8, f8, A2, A2),
        "cell_grad": (A2, f8, f8, A2, A2),
        "darcy": (A2,) * 8 + (A3, A2),
        "grain_forces": (A3, A2, A2, A2, A1) + (f8,) * 5 + (b1,) * 4 + (A2, A1, A2),
        "zero_grains": (A2, A1, A2),
    },
    "multigrid": {
        "load": (A2, A2, A2, b1, A1, A1, A1, I1, i8),
        "coarsen": (A1,) * 4 + (f8,) + (i8,) * 10,
        "coarse_inverse": (A1,) * 4 + (I1, i8, A2) + (i8,) * 5,
        "gs": (A1,) * 5 + (i8, b1, i8, A1, A2, i8, A1) + (i8,) * 5,
        "restrict": (A1,) * 6 + (i8,) * 3 + (A1,) + (i8,) * 5,
        "inject": (A1, A1, i8, i8, A2, i8, A1, i8, i8, i8),
        "sums": (A1, A1, A2, i8, i8, i8, b1, A1),
        "resid": (A1,) * 5 + (i8, i8, A1, A2, i8),
        "ap": (A1,) * 7 + (i8, i8, A2, A1, b1, i8),
        "update": (A1,) * 4 + (A2, A1, i8),
        "check": (A2, A1, f8, i8),
        "bottom": (A1,) * 6 + (A2, I2, i8, i8, A1),
    },
}
# module, kernel factory and its arguments (the block sizes used on hardware)
MODULES = {
    "grain": ("grainfall.backends.cuda_kernels", "kernels", (256,)),
    "coupling": ("grainfall.backends.cuda_coupling", "coupling_kernels", (128,)),
    "fluid": ("grainfall.backends.cuda_fluid_kernels", "fluid_kernels", ()),
    "multigrid": ("grainfall.backends.cuda_multigrid", "kernels", (128,)),
}
F64_OPS = re.compile(r"\b((?:div|rcp|sqrt|rsqrt)(?:\.[a-z]+)*\.f64)\b")
out = {"nvvm": list(nvvm_version), "no_fma_wrapper": no_fma, "kernels": {}, "unlisted": [],
       "stale": []}
import importlib
for key, (modname, factory, args) in MODULES.items():
    mod = importlib.import_module(modname)
    names = [fn.__name__[3:] for fn in mod._KERNELS]
    out["stale"] += [f"{key}.{n}" for n in SIGS[key] if n not in names]
    try:
        ns = getattr(mod, factory)(*args)
    except Exception as err:  # noqa: BLE001
        for n in names:
            out["kernels"][f"{key}.{n}"] = {"ok": False, "error": f"{factory}(): {err!r}"[:800]}
        continue
    for n in names:
        name = f"{key}.{n}"
        if n not in SIGS[key]:
            out["unlisted"].append(name)
            continue
        t0 = time.perf_counter()
        r = {"ok": False}
        try:
            ptx, _ = cuda.compile_ptx(getattr(ns, n).py_func, T.void(*SIGS[key][n]), cc=CC)
            r.update(ok=True, fma=ptx.count("fma.rn"), f64_ops=sorted(set(F64_OPS.findall(ptx))),
                     entry=".entry" in ptx, target=f"sm_{CC[0]}{CC[1]}" in ptx)
        except Exception as err:  # noqa: BLE001
            r["error"] = f"{type(err).__name__}: {err}"[:800]
        r["seconds"] = round(time.perf_counter() - t0, 2)
        out["kernels"][name] = r
out["total_seconds"] = round(time.perf_counter() - t_start, 1)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def ptx():
    return run_json(
        _SCRIPT, simulator=False, timeout=600, skip_prefix="no PTX check, needs a CUDA toolkit: "
    )


def test_every_kernel_has_a_signature(ptx):
    """Every kernel of the modules' ``_KERNELS`` tuples has launch argument types in ``SIGS`` (add
    them there with a new kernel), and ``SIGS`` names no kernel that is gone."""
    assert not ptx["unlisted"], f"kernels without a signature in SIGS: {ptx['unlisted']}"
    assert not ptx["stale"], f"SIGS entries without a kernel: {ptx['stale']}"
    assert len(ptx["kernels"]) >= 45


def test_every_kernel_compiles_for_sm90(ptx):
    """compile_ptx succeeds for every kernel (the whole device call tree, min/max included)."""
    failed = {k: r["error"] for k, r in ptx["kernels"].items() if not r["ok"]}
    assert not failed, "\n".join(f"{k}: {e}" for k, e in failed.items())
    assert all(r["entry"] and r["target"] for r in ptx["kernels"].values())


def test_no_fma_contraction(ptx):
    """With the no-FMA wrapper (installed by the grain engine with ``exact_fp``, the device fluid
    and the device solver) no kernel has an ``fma.rn``: every kernel of these modules is compiled
    without fastmath and claims the CPU's rounding (bitwise, or via the same law bodies)."""
    assert ptx["no_fma_wrapper"]
    fused = {k: r["fma"] for k, r in ptx["kernels"].items() if r["ok"] and r["fma"]}
    assert not fused, f"fma.rn in the PTX of {fused}"


def test_float64_division_and_sqrt_correctly_rounded(ptx):
    """The float64 division, reciprocal and square root instructions are the IEEE correctly
    rounded ``.rn`` forms (no ``div.approx``/``div.full``/``sqrt.approx``/``rsqrt.approx``), and
    the kernels that divide and take roots do have them (the check sees something)."""
    allowed = {"div.rn.f64", "rcp.rn.f64", "sqrt.rn.f64"}
    k = ptx["kernels"]
    bad = {n: sorted(set(r["f64_ops"]) - allowed) for n, r in k.items() if r["ok"]}
    assert not {n: v for n, v in bad.items() if v}, bad
    assert "sqrt.rn.f64" in k["grain.step"]["f64_ops"]  # the skin test; contacts
    assert "sqrt.rn.f64" in k["multigrid.check"]["f64_ops"]
    assert {"div.rn.f64", "rcp.rn.f64"} & set(k["coupling.external"]["f64_ops"])  # 1 / m
    assert "div.rn.f64" in k["fluid.kappa"]["f64_ops"]


def test_compile_time(ptx):
    """The whole check stays cheap (one subprocess, every kernel compiled once)."""
    assert ptx["total_seconds"] < 120, ptx["total_seconds"]
