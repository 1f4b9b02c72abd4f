"""Optional compute backends. Nothing here is imported by ``import grainfall``; each backend
imports its accelerator package (e.g. ``numba.cuda``) lazily, so the CPU path never needs one.

- :mod:`grainfall.backends.cuda_grains`: the grain half of the CUDA backend
  (:class:`~grainfall.backends.cuda_grains.CudaGrainEngine`), see ``docs/gpu.md``.
"""

from __future__ import annotations

__all__ = ["cuda_grains"]
