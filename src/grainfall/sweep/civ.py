"""CIV of long image sequences on a Dask cluster (docs/sweep.md, docs/civ.md).

:func:`civ_on_cluster` is :func:`grainfall.civ.run_pairs` (Sec. II of Niebling et al. 2010,
Eqs. 1-7, for every frame pair) with the cluster as its executor: tasks of consecutive pairs,
Numba threads per worker (:func:`~grainfall.sweep.cluster.task_threads`), each task under
:func:`~grainfall.sweep.cluster.in_task`.

SI units: pixel size [m], frame rate [1/s], times [s].
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from grainfall.sweep.cluster import in_task, task_threads, worker_threads

if TYPE_CHECKING:  # pragma: no cover
    import xarray as xr
    from distributed import Client

    from grainfall.civ.options import CivOptions

__all__ = ["civ_on_cluster"]


class _InTaskExecutor:
    """``client.get_executor(pure=False)`` whose tasks run under :func:`in_task`."""

    def __init__(self, client: Client) -> None:
        self._executor = client.get_executor(pure=False)

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any:
        return self._executor.submit(in_task(fn), *args, **kwargs)


class _Scattered:
    """Frames in memory, each sent to the cluster once: ``frames[k]`` is the future of frame k
    (resolved to the array on the worker that runs the task)."""

    def __init__(self, n_frames: int, futures: dict[int, Any]) -> None:
        self._n = n_frames
        self._futures = futures

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, k: int) -> Any:
        return self._futures[k]


def civ_on_cluster(
    frames: Any,
    client: Client,
    pixel_size: float,
    fps: float,
    *,
    pairs: Sequence[tuple[int, int]] | None = None,
    stride: int = 1,
    gap: int = 1,
    t0: float = 0.0,
    out: str | Path | None = None,
    pairs_per_task: int = 1,
    threads: int | None = None,
    on_error: str = "skip",
    progress: bool = False,
    options: CivOptions | None = None,
    **kwargs: Any,
) -> xr.Dataset:
    """CIV (:func:`grainfall.civ.civ_pair`, Eqs. 1-7) of frame pairs spread over a Dask cluster.

    frames : a :class:`grainfall.io.images.FrameSequence` (workers read their own frames from
        the files, which must be reachable from every worker), or frames in memory (a list of 2-D
        arrays or an array ``(n, rows, cols)``; each frame is sent to the cluster once).
    client : the :class:`distributed.Client` (e.g. the sweep's cluster).
    pixel_size [m], fps [1/s] : the camera.
    pairs : frame index pairs; default ``(k, k + gap)`` for ``k = 0, stride, ...``.
    t0 : time of frame 0 [s]; pair ``(k, k')`` is at ``t0 + k / fps``.
    out : if given, each pair is written as ``out/pairs/pair_KKKKK_KKKKK.nc`` as soon as it is
        done (the layout of :func:`~grainfall.civ.civ_batch`; pairs already there with the same
        options are not recomputed) and the result is also written to ``out/civ.nc``.
    pairs_per_task : consecutive pairs per task (larger for videos, which decode sequentially).
    threads : Numba threads per task (default: the host's cores / its Dask threads).
    on_error : ``"skip"`` (failed pairs are listed in ``attrs["failed"]``, JSON) or ``"raise"``
        (``RuntimeError`` after all tasks ended and the finished pairs were combined).
    options, kwargs : the CIV settings, a :class:`~grainfall.civ.CivOptions` or its fields as
        keywords (``grid_stride`` is the ``stride`` of ``civ_pair``); also ``origin`` [m].

    Returns the velocity-field dataset (dims time, y, x; docs/architecture.md), pairs in time
    order, with a ``frame_pair`` variable (time, pair). ``RuntimeError`` if every pair failed.
    """
    from grainfall.civ.batch import run_pairs
    from grainfall.civ.options import CivOptions
    from grainfall.io.images import frame_pairs

    if on_error not in ("skip", "raise"):
        raise ValueError("on_error must be 'skip' or 'raise'")
    origin = kwargs.pop("origin", None)
    opts = CivOptions.from_kwargs(kwargs, "civ_on_cluster", options)
    n_frames = len(frames)
    plist = sorted(
        (int(a), int(b)) for a, b in (pairs or frame_pairs(n_frames, stride=stride, gap=gap))
    )
    if not plist:
        raise ValueError("no frame pairs to process")
    if not hasattr(frames, "ref"):  # in memory: scatter each frame once
        needed = sorted({k for p in plist for k in p if 0 <= k < n_frames})
        futures = client.scatter([np.asarray(frames[k]) for k in needed])
        frames = _Scattered(n_frames, dict(zip(needed, futures, strict=True)))
    per_task = functools.partial(task_threads, threads if threads else worker_threads(client, None))
    result = run_pairs(
        frames, plist, opts, _InTaskExecutor(client), pixel_size=pixel_size, fps=fps, t0=t0,
        origin=origin, out=out, on_error=on_error, progress=progress,
        pairs_per_task=pairs_per_task, threads=per_task,
    )  # fmt: skip
    if "time" not in result.dims:
        first = json.loads(result.attrs["failed"])[0]["error"]
        raise RuntimeError(f"CIV failed for every pair; first error: {first}")
    return result
