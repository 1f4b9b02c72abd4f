"""The pair loop of CIV: many frame pairs, serial or on an executor, incremental, failure-tolerant.

:func:`run_pairs` is the only loop over frame pairs in grainfall: :func:`civ_sequence` (in
memory), :func:`civ_batch` (a directory, ``report.json``; the ``grainfall civ`` command) and
:func:`grainfall.sweep.civ_on_cluster` (a Dask cluster) are thin wrappers of it. Each pair is CIV
of Sec. II of Niebling et al., PRE 82, 011301 (2010), Eqs. (1)-(7)
(:func:`~grainfall.civ.dataset.civ_pair`).

With ``out``, every pair is written to ``out/pairs/pair_KKKKK_KKKKK.nc`` (temporary file and
rename) as soon as it is done, carrying the options' :meth:`~grainfall.civ.options.CivOptions.\
fingerprint`; a pair file with the same fingerprint is reused, not recomputed (a run can be
resumed). The finished pairs are combined into ``out/civ.nc`` (or ``out/civ.zarr``), also after
an error or Ctrl-C.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import time as _time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import xarray as xr

from grainfall.civ.options import CivOptions
from grainfall.civ.pairfiles import (
    combine,
    combined_path,
    pair_path,
    reusable,
    write_combined,
)
from grainfall.civ.tasks import FrameFile, describe, one_pair, pairs_task
from grainfall.io.images import FrameSequence, frame_pairs
from grainfall.parallel import get_threads, set_threads

__all__ = ["run_pairs", "civ_sequence", "civ_batch", "BatchReport"]

Pair = tuple[int, int]
#: Called in the calling process for every pair as it ends: (pair, failure record or None, reused).
OnPair = Callable[[Pair, dict[str, Any] | None, bool], None]


class Executor(Protocol):
    """What :func:`run_pairs` needs of an executor: ``submit`` returning a future (with
    ``result``, ``add_done_callback`` and ``cancel``), e.g. a ``concurrent.futures`` executor or
    ``distributed.Client.get_executor()``."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Any: ...


def _progress_bar(total: int, show: bool) -> Any:
    if not show:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=total, unit="pairs", dynamic_ncols=True, file=sys.stderr)


def run_pairs(
    frames: Sequence[np.ndarray] | FrameSequence,
    pairs: Iterable[Pair] | None,
    options: CivOptions | None = None,
    executor: Executor | None = None,
    *,
    pixel_size: float,
    fps: float,
    t0: float = 0.0,
    origin: tuple[float, float] | None = None,
    out: str | os.PathLike | None = None,
    fmt: str = "nc",
    on_error: str = "skip",
    progress: bool = False,
    pairs_per_task: int = 1,
    threads: int | Callable[[], int | None] | None = None,
    on_pair: OnPair | None = None,
) -> xr.Dataset:
    """CIV (Eqs. 1-7) of frame pairs: THE pair loop, serial or on an executor.

    Parameters
    ----------
    frames:
        A :class:`~grainfall.io.images.FrameSequence` (with an executor, the tasks read their own
        frames from the files, which must be reachable from the workers) or frames in memory (a
        list of 2-D arrays, an array ``(n, rows, cols)``; with an executor ``frames[k]`` goes to
        the task as it is, so a ``distributed`` future of a scattered frame resolves there).
    pairs:
        Frame index pairs ``(k, k')``; None: ``(k, k + 1)`` for every frame.
    options:
        The CIV settings (default: the paper's, ``CivOptions()``).
    executor:
        None: in this process, pair after pair. Otherwise any object with ``submit`` returning a
        future (``concurrent.futures.ThreadPoolExecutor``, ``distributed.Client.get_executor()``):
        tasks of ``pairs_per_task`` consecutive pairs (more for videos, decoded sequentially).
    pixel_size, fps, origin:
        The camera: pixel side in the cell plane [m], frame rate [1/s], cell coordinates of the
        frames' bottom-left corner [m] (None: (0, 0)).
    t0:
        Time of frame 0 [s]; pair ``(k, k')`` is at ``t0 + k / fps``, its ``dt = (k' - k) / fps``.
    out:
        If given: pair files ``out/pairs/pair_KKKKK_KKKKK.nc`` as the pairs finish (those already
        there with the same fingerprint are reused), and the result in ``out/civ.nc`` (``fmt``
        ``"nc"``) or ``out/civ.zarr`` (``"zarr"``), written also after an error or Ctrl-C.
    on_error:
        ``"skip"``: a failed pair (unreadable frame, any error) is listed in
        ``attrs["failed"]`` (JSON: pair, frames, error, type) and skipped. ``"raise"``: serial, the
        loop stops at the first failure and re-raises it; with an executor, after the submitted
        tasks ended, ``RuntimeError`` naming the failed pairs; in both cases after the finished
        pairs were combined (and written, with ``out``).
    progress:
        A progress bar on stderr.
    threads:
        Numba threads per task (or in this process, serial), or a function returning that number,
        called in each task (e.g. by worker); None: leave as is.
    on_pair:
        Called here for every pair as it ends: ``on_pair(pair, failure, reused)``, ``failure`` the
        record of ``attrs["failed"]`` or None.

    Returns
    -------
    The velocity-field dataset (dims time, y, x; docs/architecture.md), one time slice per pair
    done, in the order of ``pairs``, with ``frame_pair`` (time, pair) and ``attrs["failed"]``;
    without a time dimension when no pair was done.
    """
    if on_error not in ("skip", "raise"):
        raise ValueError("on_error must be 'skip' or 'raise'")
    if fmt not in ("nc", "zarr"):
        raise ValueError(f"fmt must be 'nc' or 'zarr', not {fmt!r}")
    options = CivOptions() if options is None else options
    if not isinstance(options, CivOptions):
        raise TypeError(f"options must be a CivOptions, not {type(options).__name__}")
    n_frames = len(frames)
    plist = [(int(a), int(b)) for a, b in (frame_pairs(n_frames) if pairs is None else pairs)]
    for a, b in plist:
        if not (0 <= a < n_frames and 0 <= b < n_frames):
            raise ValueError(f"frame pair ({a}, {b}) is outside the sequence of {n_frames} frames")
    if out is not None:
        (Path(out) / "pairs").mkdir(parents=True, exist_ok=True)
    run = _Run(frames, plist, options, (pixel_size, fps, t0, origin), out, on_pair)
    run.bar = bar = _progress_bar(len(plist), progress)
    error: BaseException | None = None
    try:
        if executor is None:
            run.serial(on_error, threads)
        else:
            run.submitted(executor, max(1, int(pairs_per_task)), threads)
    except BaseException as err:  # also Ctrl-C: combine what is done, then re-raise
        error = err
    finally:
        if bar is not None:
            bar.close()
    result = combine(run.results, run.failed)
    if out is not None and run.results:
        write_combined(result, combined_path(out, fmt))
    if error is not None:
        raise error
    if run.failed and on_error == "raise":
        raise RuntimeError(f"CIV failed for {len(run.failed)} pair(s), first: {run.failed[0]}")
    return result


class _Run:
    """The state of one :func:`run_pairs` call: the pairs, what is done, what failed."""

    def __init__(self, frames: Any, plist: list[Pair], options: CivOptions, camera: tuple,
                 out: str | os.PathLike | None, on_pair: OnPair | None) -> None:  # fmt: skip
        self.frames, self.plist, self.options, self.camera = frames, plist, options, camera
        self.out = None if out is None else str(out)
        self.fingerprint = options.fingerprint(camera[0], camera[1], camera[3])
        self.on_pair = on_pair
        self.bar: Any = None
        self.results: list[tuple[int, Pair, xr.Dataset | str]] = []  # (index in plist, ...)
        self.failed: list[dict[str, Any]] = []

    def finish(
        self, i: int, result: Any, error: tuple[str, str] | None, reused: bool = False
    ) -> None:
        """Pair ``plist[i]`` ended: its dataset or pair file, or its error (text, type)."""
        pair = self.plist[i]
        failure = None
        if error is None:
            self.results.append((i, pair, result))
        else:
            ref = getattr(self.frames, "ref", None)
            names = [str(ref(k)) for k in pair] if ref else None
            failure = {"pair": list(pair), "frames": names, "error": error[0], "type": error[1]}
            self.failed.append(failure)
        if self.bar is not None:
            self.bar.update(1)
        if self.on_pair is not None:
            self.on_pair(pair, failure, reused)

    def reused(self, i: int) -> bool:
        """Take pair ``plist[i]`` from its pair file if that has the same fingerprint."""
        if self.out is None:
            return False
        path = pair_path(self.out, *self.plist[i])
        if not reusable(path, self.fingerprint):
            return False
        self.finish(i, str(path), None, reused=True)
        return True

    def serial(self, on_error: str, threads: Any) -> None:
        """Pair after pair in this process; stops at the first error with ``"raise"``."""
        n = threads() if callable(threads) else threads
        before = get_threads() if n else None
        if n:
            set_threads(n)
        frames = self.frames
        try:
            for i, pair in enumerate(self.plist):
                try:
                    if self.reused(i):
                        continue
                    img1, img2 = frames[pair[0]], frames[pair[1]]
                    result = one_pair(img1, img2, pair, self.options, self.camera, self.out,
                                      self.fingerprint)  # fmt: skip
                except BaseException as err:
                    self.finish(i, None, describe(err))
                    if on_error == "raise" or not isinstance(err, Exception):
                        raise
                    continue
                self.finish(i, result, None)
        finally:
            if before is not None:
                set_threads(before)

    def submitted(self, executor: Executor, chunk: int, threads: Any) -> None:
        """Tasks of ``chunk`` consecutive pairs on ``executor``; waits for all of them."""
        ref = getattr(self.frames, "ref", None)
        gray = getattr(self.frames, "gray", "error")
        todo = [i for i in range(len(self.plist)) if not self.reused(i)]
        ended: queue.SimpleQueue[Any] = queue.SimpleQueue()
        futures: dict[Any, list[int]] = {}  # future -> indices of its pairs in plist
        try:
            for start in range(0, len(todo), chunk):
                part = todo[start : start + chunk]
                pairs = [self.plist[i] for i in part]
                fr: dict[int, Any] = {}
                for k in sorted({k for p in pairs for k in p}):
                    fr[k] = FrameFile(ref(k).path, ref(k).index, gray) if ref else self.frames[k]
                fut = executor.submit(pairs_task, pairs, fr, self.options, self.camera,
                                      self.out, self.fingerprint, threads)  # fmt: skip
                futures[fut] = part
                fut.add_done_callback(ended.put)
            while futures:
                try:
                    fut = ended.get(timeout=0.5)  # a timeout, so that Ctrl-C is seen
                except queue.Empty:
                    continue
                part = futures.pop(fut)
                try:
                    items = fut.result()
                except Exception as err:  # noqa: BLE001 - a lost task: its pairs failed
                    items = [(self.plist[i], None, *describe(err)) for i in part]
                for i, (_pair, result, text, kind) in zip(part, items, strict=True):
                    self.finish(i, result, None if text is None else (text, kind))
        finally:
            for fut in futures:  # after an interrupt: the tasks not ended
                fut.cancel()


def civ_sequence(
    frames: Sequence[np.ndarray] | FrameSequence,
    pixel_size: float,
    fps: float,
    *,
    pairs: Iterable[Pair] | None = None,
    stride: int = 1,
    gap: int = 1,
    t0: float = 0.0,
    options: CivOptions | None = None,
    **kwargs: Any,
) -> xr.Dataset:
    """CIV of frame pairs ``(k, k + gap)``, ``k = 0, stride, ...`` (or ``pairs``), in memory.

    ``frames`` is any indexable sequence of gray frames (a list, an array ``(n, rows, cols)``, or a
    :class:`~grainfall.io.images.FrameSequence`); ``pixel_size`` [m], ``fps`` [1/s]; the CIV
    settings are ``options`` or keywords of :class:`~grainfall.civ.options.CivOptions` (e.g.
    ``grid_stride``, the ``stride`` of :func:`~grainfall.civ.dataset.civ_pair`), and ``origin``
    [m]. Time of pair ``(k, k')`` is ``t0 + k / fps`` [s]. The first failing pair raises its
    error. The pairs come in the order given. :func:`run_pairs` serially, without files.
    """
    origin = kwargs.pop("origin", None)
    opts = CivOptions.from_kwargs(kwargs, "civ_sequence", options)
    plist = frame_pairs(len(frames), stride=stride, gap=gap) if pairs is None else list(pairs)
    plist = [(int(a), int(b)) for a, b in plist]
    if not plist:
        raise ValueError("no frame pairs to process")
    ds = run_pairs(frames, plist, opts, pixel_size=pixel_size, fps=fps, t0=t0, origin=origin,
                   on_error="raise")  # fmt: skip
    ds = ds.drop_vars("frame_pair")
    ds.attrs.pop("failed", None)
    return ds


@dataclass
class BatchReport:
    """What a batch did: pairs done, pairs failed (with the error), where results are.

    ``seconds`` is the wall time [s]."""

    done: list[Pair]
    failed: list[dict[str, Any]]
    out: Path
    dataset: Path | None
    seconds: float

    def to_json(self) -> str:
        """The report as JSON (``report.json``)."""
        d = {
            "done": [list(p) for p in self.done],
            "failed": self.failed,
            "out": str(self.out),
            "dataset": str(self.dataset) if self.dataset else None,
            "seconds": self.seconds,
        }
        return json.dumps(d, indent=2)


def civ_batch(
    frames: Sequence[np.ndarray] | FrameSequence,
    pixel_size: float,
    fps: float,
    out: str | os.PathLike,
    *,
    pairs: Iterable[Pair] | None = None,
    stride: int = 1,
    gap: int = 1,
    t0: float = 0.0,
    on_error: str = "skip",
    fmt: str = "nc",
    progress: bool = False,
    options: CivOptions | None = None,
    **kwargs: Any,
) -> BatchReport:
    """CIV of many pairs, writing every pair as soon as it is done; never loses finished work.

    Each pair is written to ``OUT/pairs/pair_KKKKK_KKKKK.nc`` (temp file + rename) as it finishes;
    at the end (also after an error or Ctrl-C) the finished pairs are combined into ``OUT/civ.nc``
    (or ``OUT/civ.zarr`` with ``fmt="zarr"``) and ``OUT/report.json`` lists done and failed pairs.
    Pairs already in ``OUT/pairs`` with the same options are not recomputed (a batch can be
    resumed). :func:`run_pairs` serially, with a report.

    Parameters
    ----------
    frames:
        A :class:`~grainfall.io.images.FrameSequence` (or any indexable of frames).
    pixel_size, fps, t0:
        Pixel size [m], frame rate [1/s], time of frame 0 [s].
    on_error:
        ``"skip"``: a pair whose frames cannot be read (:class:`ImageError`) or processed is
        reported in ``report.json`` and skipped; ``"raise"``: the results so far are combined and
        saved, then the error is re-raised.
    progress:
        A line on stdout for every pair computed.
    options, kwargs:
        The CIV settings: a :class:`~grainfall.civ.options.CivOptions`, or its fields as keywords
        (``grid_stride`` is the ``stride`` of :func:`~grainfall.civ.dataset.civ_pair`); also
        ``origin`` [m].
    """
    if on_error not in ("skip", "raise"):
        raise ValueError("on_error must be 'skip' or 'raise'")
    if fmt not in ("nc", "zarr"):
        raise ValueError(f"fmt must be 'nc' or 'zarr', not {fmt!r}")
    origin = kwargs.pop("origin", None)
    opts = CivOptions.from_kwargs(kwargs, "civ_batch", options)
    outdir = Path(out)
    (outdir / "pairs").mkdir(parents=True, exist_ok=True)
    plist = frame_pairs(len(frames), stride=stride, gap=gap) if pairs is None else list(pairs)
    plist = sorted((int(a), int(b)) for a, b in plist)  # in time order, like OUT/civ.nc
    done: list[Pair] = []
    failed: list[dict[str, Any]] = []
    seen = [0]

    def on_pair(pair: Pair, failure: dict[str, Any] | None, reused: bool) -> None:
        seen[0] += 1
        if failure is not None:
            failed.append(failure)
            return
        done.append(pair)
        if progress and not reused:
            print(f"pair {seen[0]}/{len(plist)} ({pair[0]}, {pair[1]}) done", flush=True)

    start = _time.perf_counter()
    error: BaseException | None = None
    try:
        run_pairs(frames, plist, opts, pixel_size=pixel_size, fps=fps, t0=t0, origin=origin,
                  out=outdir, fmt=fmt, on_error=on_error, on_pair=on_pair)  # fmt: skip
    except BaseException as err:  # also KeyboardInterrupt: report, re-raise
        error = err
    dataset = combined_path(outdir, fmt) if done else None
    report = BatchReport(done, failed, outdir, dataset, _time.perf_counter() - start)
    (outdir / "report.json").write_text(report.to_json())
    if error is not None:
        raise error
    return report
