"""CIV of long image sequences on a Dask cluster: frame pairs as tasks
(:func:`grainfall.analysis.civ.civ_pair`), docs/sweep.md.

SI units: pixel size [m], frame rate [1/s], times [s].
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from grainfall.parallel import set_threads
from grainfall.sweep.cluster import in_task, progress_bar, task_threads, worker_threads
from grainfall.sweep.summary import write_netcdf

if TYPE_CHECKING:  # pragma: no cover
    import xarray as xr
    from distributed import Client

__all__ = ["civ_on_cluster"]


def _civ_signature(pixel_size: float, fps: float, grid_stride: int, options: Mapping) -> str:
    # the same signature as grainfall.analysis.civ.civ_batch, so pair files are interchangeable
    return json.dumps(
        {"pixel_size": pixel_size, "fps": fps, "grid_stride": grid_stride, **options},
        sort_keys=True,
        default=str,
    )


def _read_ref(path: str, index: int | None, gray: str) -> np.ndarray:
    from grainfall.io.images import FrameSequence

    with FrameSequence([path], gray=gray) as seq:
        return seq[0 if index is None else index]


@in_task
def _civ_task(pairs: list[tuple[int, int]], frames: dict[int, Any], pixel_size: float,
              fps: float, t0: float, grid_stride: int, options: dict[str, Any],
              pair_dir: str | None, signature: str, threads: Any) -> list[tuple]:  # fmt: skip
    """CIV of some frame pairs on a worker: ``[(pair, dataset | path | None, error | None)]``.

    ``frames`` maps a frame index to its array or to ``(path, index, gray)`` to read here."""
    import xarray as xr

    from grainfall.analysis.civ import civ_pair

    n_threads = task_threads(threads)
    if n_threads:
        set_threads(n_threads)
    cache: dict[int, np.ndarray] = {}

    def get(k: int) -> np.ndarray:
        if k not in cache:
            f = frames[k]
            cache[k] = _read_ref(*f) if isinstance(f, tuple) else np.asarray(f)
        return cache[k]

    out: list[tuple] = []
    for k, k2 in pairs:
        target = Path(pair_dir) / f"pair_{k:05d}_{k2:05d}.nc" if pair_dir else None
        try:
            if target is not None and target.exists():
                with xr.open_dataset(target, engine="h5netcdf") as d:
                    if d.attrs.get("options") == signature:
                        out.append(((k, k2), str(target), None))
                        continue
            ds = civ_pair(get(k), get(k2), pixel_size, fps, frame_gap=k2 - k,
                          time=t0 + k / fps, stride=grid_stride, **options)  # fmt: skip
            if target is None:
                out.append(((k, k2), ds, None))
                continue
            ds.attrs["frames"] = json.dumps([k, k2])
            ds.attrs["options"] = signature
            tmp = target.with_suffix(".tmp")
            ds.to_netcdf(tmp, engine="h5netcdf")
            os.replace(tmp, target)
            out.append(((k, k2), str(target), None))
        except Exception as err:  # noqa: BLE001 - reported per pair
            out.append(((k, k2), None, f"{type(err).__name__}: {err}"))
        for old in [j for j in cache if j < k2]:  # pairs come in order; keep the newest
            del cache[old]
    return out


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
    **options: Any,
) -> xr.Dataset:
    """CIV (:func:`grainfall.analysis.civ.civ_pair`) of frame pairs spread over a Dask cluster.

    frames : a :class:`grainfall.io.images.FrameSequence` (workers read their own frames from
        the files, which must be reachable from every worker), or frames in memory (a list of 2-D
        arrays or an array ``(n, rows, cols)``; each frame is sent to the cluster once).
    client : the :class:`distributed.Client` (e.g. the sweep's cluster).
    pixel_size [m], fps [1/s] : the camera.
    pairs : frame index pairs; default ``(k, k + gap)`` for ``k = 0, stride, ...``.
    t0 : time of frame 0 [s]; pair ``(k, k')`` is at ``t0 + k / fps``.
    out : if given, each pair is written as ``out/pairs/pair_KKKKK_KKKKK.nc`` as soon as it is
        done (the layout of :func:`~grainfall.analysis.civ.civ_batch`; pairs already there with
        the same options are not recomputed) and the result is also written to ``out/civ.nc``.
    pairs_per_task : consecutive pairs per task (larger for videos, which decode sequentially).
    threads : Numba threads per task (default: the host's cores / its Dask threads).
    on_error : ``"skip"`` (failed pairs are listed in ``attrs["failed"]``, JSON) or ``"raise"``
        (after all tasks ended).
    options : passed to ``civ_pair`` (``grid_stride`` is its ``stride``).

    Returns the velocity-field dataset (dims time, y, x; docs/architecture.md), pairs in time
    order, with a ``frame_pair`` variable (time, pair).
    """
    import xarray as xr
    from distributed import as_completed

    from grainfall.io.images import frame_pairs

    if on_error not in ("skip", "raise"):
        raise ValueError("on_error must be 'skip' or 'raise'")
    n_frames = len(frames)
    plist = [(int(a), int(b)) for a, b in (pairs or frame_pairs(n_frames, stride=stride, gap=gap))]
    if not plist:
        raise ValueError("no frame pairs to process")
    for a, b in plist:
        if not (0 <= a < n_frames and 0 <= b < n_frames):
            raise ValueError(f"frame pair ({a}, {b}) is outside the sequence of {n_frames} frames")
    grid_stride = int(options.pop("grid_stride", 1))
    signature = _civ_signature(pixel_size, fps, grid_stride, options)
    pair_dir = None
    if out is not None:
        pair_dir = Path(out) / "pairs"
        pair_dir.mkdir(parents=True, exist_ok=True)
    thr: Any = threads if threads else worker_threads(client, None)
    refs = hasattr(frames, "ref")
    scattered: dict[int, Any] = {}
    if not refs:
        needed = sorted({k for p in plist for k in p})
        futs = client.scatter([np.asarray(frames[k]) for k in needed])
        scattered = dict(zip(needed, futs, strict=True))
    gray = getattr(frames, "gray", "error")
    chunk = max(1, int(pairs_per_task))
    futures: dict[Any, list[tuple[int, int]]] = {}
    for i in range(0, len(plist), chunk):
        part = plist[i : i + chunk]
        ks = sorted({k for p in part for k in p})
        if refs:
            fr = {k: (frames.ref(k).path, frames.ref(k).index, gray) for k in ks}
        else:
            fr = {k: scattered[k] for k in ks}
        fut = client.submit(
            _civ_task, part, fr, float(pixel_size), float(fps), float(t0), grid_stride,
            dict(options), str(pair_dir) if pair_dir else None, signature, thr, pure=False,
        )  # fmt: skip
        futures[fut] = part
    bar = progress_bar(len(plist), progress, "pairs")
    done: list[tuple[tuple[int, int], Any]] = []
    failed: list[dict[str, Any]] = []
    try:
        for fut in as_completed(list(futures)):
            try:
                items = fut.result()
            except Exception as err:  # noqa: BLE001 - a lost task: its pairs failed
                items = [(p, None, f"{type(err).__name__}: {err}") for p in futures[fut]]
            for pair, ds, err in items:
                if err is None:
                    done.append((pair, ds))
                else:
                    failed.append({"pair": list(pair), "error": err})
            if bar is not None:
                bar.update(len(items))
            fut.release()
    finally:
        if bar is not None:
            bar.close()
    if failed and on_error == "raise":
        raise RuntimeError(f"CIV failed for {len(failed)} pair(s), first: {failed[0]}")
    if not done:
        raise RuntimeError(f"CIV failed for every pair; first error: {failed[0]['error']}")
    done.sort(key=lambda d: d[0])
    parts = []
    for _pair, ds in done:
        if isinstance(ds, str):
            with xr.open_dataset(ds, engine="h5netcdf") as d:
                ds = d.load()
        parts.append(ds)
    result = xr.concat(parts, dim="time", combine_attrs="override")
    result.attrs.pop("frames", None)
    result.attrs.pop("options", None)
    result["frame_pair"] = (("time", "pair"), np.array([d[0] for d in done]))
    result.attrs["failed"] = json.dumps(failed)
    if out is not None:
        write_netcdf(result, Path(out) / "civ.nc")
    return result
