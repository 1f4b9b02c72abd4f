"""Thread settings, in one place.

Every compiled kernel of grainfall runs on Numba's thread pool. The number of threads is set here
and nowhere else: by the driver (``run.threads``), by a sweep member on a Dask worker, by the CIV
batch and by the CLI's ``--threads``. The pool size is fixed when Numba starts
(``NUMBA_NUM_THREADS``, default: all cores); a request above it is capped, never an error.
"""

from __future__ import annotations

import os

__all__ = ["available_cores", "max_threads", "set_threads", "get_threads"]


def available_cores() -> int:
    """Cores this process may use (CPU affinity and cgroup limits respected)."""
    try:
        import dask.system

        return int(dask.system.CPU_COUNT)
    except Exception:  # noqa: BLE001 - fall back without dask
        if hasattr(os, "sched_getaffinity"):
            return len(os.sched_getaffinity(0))
        return os.cpu_count() or 1


def max_threads() -> int:
    """Size of Numba's thread pool (``NUMBA_NUM_THREADS``): the most threads a kernel can use."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def set_threads(n: int | None) -> int:
    """Use ``n`` Numba threads from now on (None or 0: the whole pool); returns the number set.

    ``n`` is capped at :func:`max_threads`; a negative ``n`` raises ``ValueError``.
    """
    import numba

    if n is not None and n < 0:
        raise ValueError(f"threads = {n}: allowed is None, 0 (all) or a positive integer")
    want = int(n) if n else max_threads()
    numba.set_num_threads(max(1, min(want, max_threads())))
    return int(numba.get_num_threads())


def get_threads() -> int:
    """Numba threads in use now."""
    import numba

    return int(numba.get_num_threads())
