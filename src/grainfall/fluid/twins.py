"""Serial and parallel twins of the per-grain kernels: one body, compiled twice.

A per-grain loop of the fluid (deposition, interpolation, the Eq. 25 forces) is written once, with
``numba.prange`` for its parallel loop, and compiled twice by :func:`twins`: with
``parallel=True`` (the ``prange`` loop runs on Numba's threads) and without (Numba runs ``prange``
as ``range``). The two compilations do the same arithmetic in the same order per output value (the
kernels are written so that no two iterations of the parallel loop write the same memory), so they
give bitwise the same results; :func:`use_parallel` picks one by problem size.

Each compilation gets its own copy of the Python function under its own name (``<body>_par``,
``<body>_ser``): Numba's on-disk cache names its files after the function, and two dispatchers of
one function object would share (and overwrite) one cache entry.
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

import numba
from numba import njit

__all__ = ["PARALLEL_MIN_GRAINS", "PARALLEL_MIN_THREADS", "Twins", "twins", "use_parallel"]

#: per-grain kernels run their parallel twin from this many grains on; below, the serial twin
#: (same arithmetic, same order): a parallel region costs ~0.1-10 ms to launch on a loaded
#: machine, more than the whole serial loop for a few thousand grains
PARALLEL_MIN_GRAINS = 50_000

#: ... and only with at least this many Numba threads (the first build asked for 4: on the loaded
#: 2-core development container a 2-thread parallel deposit had once been 4x slower than the
#: serial one; lowered to 2 with the fluid defaults of 45478e8)
PARALLEL_MIN_THREADS = 2


def use_parallel(n: int) -> bool:
    """Whether a per-grain kernel over ``n`` grains [-] should use its parallel twin."""
    return n >= PARALLEL_MIN_GRAINS and numba.get_num_threads() >= PARALLEL_MIN_THREADS


def _copy(func: Callable[..., Any], suffix: str) -> Callable[..., Any]:
    """A copy of ``func`` named ``func.__name__ + suffix`` (own Numba cache files)."""
    f = types.FunctionType(
        func.__code__, func.__globals__, func.__name__ + suffix, func.__defaults__, func.__closure__
    )
    f.__qualname__ = func.__qualname__ + suffix
    f.__doc__ = func.__doc__
    f.__module__ = func.__module__
    return f


class Twins:
    """A kernel compiled twice from one Python body.

    Attributes
    ----------
    body : the Python function (its ``prange`` loops are the parallel ones)
    parallel : the ``njit(parallel=True)`` compilation
    serial : the ``njit`` compilation (``prange`` runs as ``range``)
    """

    def __init__(self, body: Callable[..., Any], **options: Any) -> None:
        self.body = body
        self.__doc__ = body.__doc__
        self.__name__ = body.__name__
        self.parallel = njit(parallel=True, **options)(_copy(body, "_par"))
        self.serial = njit(**options)(_copy(body, "_ser"))

    def pick(self, n: int) -> Callable[..., Any]:
        """The twin for ``n`` grains (:func:`use_parallel`)."""
        return self.parallel if use_parallel(n) else self.serial

    def __call__(self, n: int, *args: Any) -> Any:
        """Run the twin for ``n`` grains on ``args``."""
        return self.pick(n)(*args)


def twins(**options: Any) -> Callable[[Callable[..., Any]], Twins]:
    """Decorator: compile a kernel body as :class:`Twins` (``options`` go to both ``njit``)."""

    def wrap(body: Callable[..., Any]) -> Twins:
        return Twins(body, **options)

    return wrap
