"""What runs in a task of the pair loop (:func:`~grainfall.civ.run_pairs`), on a worker of an
executor or, pair by pair, in the calling process: CIV of one pair (Eqs. 1-7 of Niebling et al.
2010, :func:`~grainfall.civ.dataset.pair_field`) written to its pair file, and a task of
consecutive pairs that reads its own frames.

Everything here is picklable by reference (module-level functions, a frozen dataclass), so that
a task can be sent to a ``distributed`` worker.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np
import xarray as xr

from grainfall.civ.dataset import pair_field
from grainfall.civ.options import CivOptions
from grainfall.civ.pairfiles import write_pair
from grainfall.io.images import FrameSequence
from grainfall.parallel import set_threads

__all__ = ["FrameFile", "describe", "one_pair", "pairs_task"]

Pair = tuple[int, int]


@dataclass(frozen=True)
class FrameFile:
    """A frame that a task reads itself: file, page/frame index (None: single image), gray mode."""

    path: str
    index: int | None
    gray: str


def describe(err: BaseException) -> tuple[str, str]:
    """``(message, type name)`` of an error, for the failure records of ``attrs["failed"]``."""
    return "".join(traceback.format_exception_only(err)).strip(), type(err).__name__


def one_pair(
    img1: Any,
    img2: Any,
    pair: Pair,
    options: CivOptions,
    camera: tuple[float, float, float, tuple[float, float] | None],
    out: str | None,
    fingerprint: str,
) -> xr.Dataset | str:
    """CIV of frames ``pair = (k, k')``; with ``out``, written to its pair file (path returned).

    ``camera = (pixel_size [m], fps [1/s], t0 [s], origin [m] or None)``: the pair is at
    ``t0 + k / fps``, ``dt = (k' - k) / fps``."""
    k, k2 = pair
    pixel_size, fps, t0, origin = camera
    ds = pair_field(img1, img2, pixel_size, fps, options, k2 - k, t0 + k / fps, origin)
    if out is None:
        return ds
    return str(write_pair(ds, out, pair, fingerprint))


def pairs_task(
    pairs: list[Pair],
    frames: dict[int, Any],
    options: CivOptions,
    camera: tuple[float, float, float, tuple[float, float] | None],
    out: str | None,
    fingerprint: str,
    threads: Any,
) -> list[tuple[Pair, Any, str | None, str | None]]:
    """Some pairs in a task of an executor: ``[(pair, dataset | path | None, error, type)]``.

    ``frames`` maps a frame index to its array or to a :class:`FrameFile` read here (one open
    sequence per file, so that a video is decoded once per task); ``threads``: Numba threads, or
    a function returning them (called here), None: as is; ``camera`` as in :func:`one_pair`."""
    n = threads() if callable(threads) else threads
    if n:
        set_threads(n)
    cache: dict[int, np.ndarray] = {}
    readers: dict[tuple[str, str], FrameSequence] = {}

    def get(k: int) -> np.ndarray:
        if k not in cache:
            f = frames[k]
            if isinstance(f, FrameFile):
                seq = readers.get((f.path, f.gray))
                if seq is None:
                    seq = readers[f.path, f.gray] = FrameSequence([f.path], gray=f.gray)
                cache[k] = seq[0 if f.index is None else f.index]
            else:
                cache[k] = np.asarray(f)
        return cache[k]

    items: list[tuple] = []
    try:
        for pair in pairs:
            try:
                result = one_pair(
                    get(pair[0]), get(pair[1]), pair, options, camera, out, fingerprint
                )
                items.append((pair, result, None, None))
            except Exception as err:  # noqa: BLE001 - reported per pair
                items.append((pair, None, *describe(err)))
            for old in [j for j in cache if j < pair[1]]:  # pairs come in order; keep the newest
                del cache[old]
    finally:
        for seq in readers.values():
            seq.close()
    return items
