"""The snapshot stores of a run directory, ``particles.zarr`` and ``fluid.zarr``
(docs/architecture.md): their variables' units, appending a snapshot with zarr directly,
trimming snapshots beyond the complete ones, consolidating the metadata and opening a store
whose arrays differ in length (a kill during an append).

``meta.json`` (written by :class:`grainfall.io.rundir.RunWriter` after each append) counts the
complete snapshots; everything here cuts the stores to that count.

The writes (append, trim, consolidate) run zarr's asynchronous API in the calling thread
(:func:`run_here`), not through zarr's synchronous wrappers: those hand every metadata read,
chunk encoding and file write to zarr's I/O thread and its pool of worker threads (six on two
cores), each of which allocates from its own glibc malloc arena, and the arenas grew with the
snapshots until each had reached its high-water mark, never given back (not even by
``malloc_trim``): after 2,000 snapshots of 2,300 grains the process was 6.7 MB larger than it is
now, and a run on a busier machine grew ~9 KB a snapshot for hundreds of snapshots
(benchmarks/soak_memory.py). In the writer's thread the same allocations reuse that thread's
memory (0.01 KB a snapshot once warm), and the bytes written are the same.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import warnings
from collections.abc import Callable, Coroutine, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

__all__ = [
    "run_here",
    "PARTICLE_ATTRS",
    "FLUID_ATTRS",
    "STORE_NAMES",
    "append_snapshot",
    "trim_store",
    "consolidate_stores",
    "array_dims",
    "open_store_trimmed",
]

#: The snapshot stores of a run directory.
STORE_NAMES = ("particles.zarr", "fluid.zarr")

PARTICLE_ATTRS: dict[str, tuple[str, str]] = {
    "x": ("m", "grain centre, horizontal"),
    "y": ("m", "grain centre, vertical (up)"),
    "vx": ("m/s", "grain velocity, horizontal"),
    "vy": ("m/s", "grain velocity, vertical"),
    "fx_fluid": ("N", "fluid force on the grain (Eq. 25), horizontal"),
    "fy_fluid": ("N", "fluid force on the grain (Eq. 25), vertical"),
    "dpdx": ("Pa/m", "pressure gradient at the grain, horizontal"),
    "dpdy": ("Pa/m", "pressure gradient at the grain, vertical"),
    "radius": ("m", "grain radius a"),
    "layer": ("1", "colour layer, 0 = lowest after the flip"),
    "tracer": ("1", "dark tracer grain"),
}

FLUID_ATTRS: dict[str, tuple[str, str]] = {
    "P": ("Pa", "pressure (gas) or hydraulic head (liquid)"),
    "rho_s": ("1", "3D-equivalent solid fraction (2/3) rho_s2d"),
    "rho_s2d": ("1", "2D solid area fraction"),
    "ux": ("m/s", "solid-weighted grain velocity, horizontal"),
    "uy": ("m/s", "solid-weighted grain velocity, vertical"),
    "vfx": ("m/s", "fluid velocity (Eq. 12), horizontal"),
    "vfy": ("m/s", "fluid velocity (Eq. 12), vertical"),
    "dpdx": ("Pa/m", "pressure gradient, horizontal"),
    "dpdy": ("Pa/m", "pressure gradient, vertical"),
}


def _no_pause(point: str) -> None:
    return None


T = TypeVar("T")


class _HereLoop(asyncio.SelectorEventLoop):
    """An event loop whose executor calls (``asyncio.to_thread``, how zarr does file I/O and
    encodes chunks) run at once in the loop's own thread instead of a pool of threads."""

    def run_in_executor(self, executor: Any, func: Callable[..., Any], *args: Any) -> Any:
        """``func(*args)`` now, as a finished future (``executor`` is not used)."""
        fut = self.create_future()
        try:
            fut.set_result(func(*args))
        except Exception as err:  # noqa: BLE001 - handed to the awaiting coroutine
            fut.set_exception(err)
        return fut


def _run_on_here_loop(coro: Coroutine[Any, Any, T]) -> T:
    with asyncio.Runner(loop_factory=_HereLoop) as runner:
        return runner.run(coro)


_helper: list[concurrent.futures.ThreadPoolExecutor] = []
_helper_lock = threading.Lock()


def run_here(coro: Coroutine[Any, Any, T]) -> T:
    """Run a zarr coroutine to its end in the calling thread, its file I/O and chunk encoding
    included, on an event loop of its own (one per call); returns its result.

    A thread that already runs an event loop (a Jupyter kernel's) cannot run another: the
    coroutine then runs the same way in one helper thread, the same one every time.
    """
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return _run_on_here_loop(coro)
    with _helper_lock:
        if not _helper:
            _helper.append(concurrent.futures.ThreadPoolExecutor(1, "grainfall-zarr"))
    return _helper[0].submit(_run_on_here_loop, coro).result()


def append_snapshot(
    store: Path,
    k: int,
    t: float,
    arrays: Mapping[str, np.ndarray],
    pause: Callable[[str], None] = _no_pause,
) -> None:
    """Append snapshot ``k`` at time ``t`` [s] to a store that xarray created.

    Written with zarr directly (xarray's append costs ~70 ms a call): each data variable is
    set to length ``k + 1`` along ``time`` (cutting anything a killed run left beyond) and
    filled, the ``time`` coordinate last; meta.json, updated after this, is what marks the
    snapshot complete. The consolidated metadata is not read (it lags behind the appends).
    ``pause("append-<store stem>")`` is called half way through (the test hook). Runs in the
    calling thread (:func:`run_here`).
    """
    run_here(_append(store, k, t, arrays, pause))


async def _append(store: Path, k: int, t: float, arrays: Mapping[str, np.ndarray],
                  pause: Callable[[str], None]) -> None:  # fmt: skip
    from zarr.api.asynchronous import open_group

    g = await open_group(str(store), mode="r+", use_consolidated=False)
    for i, (name, a) in enumerate(arrays.items()):
        if i == len(arrays) // 2:
            pause(f"append-{store.stem}")
        z = await g.getitem(name)
        await z.resize((k + 1, *z.shape[1:]))
        await z.setitem(k, np.asarray(a, dtype=z.dtype))
    tz = await g.getitem("time")
    await tz.resize((k + 1,))
    await tz.setitem(k, t)


def array_dims(arr: Any) -> tuple[str, ...]:
    """The dimension names of a zarr array (Zarr v3 ``dimension_names`` or xarray's
    ``_ARRAY_DIMENSIONS`` attribute)."""
    md = arr.metadata
    names = getattr(md, "dimension_names", None)
    if names:
        return tuple(names)
    return tuple(arr.attrs.get("_ARRAY_DIMENSIONS", ()))


def trim_store(store: Path, k: int) -> None:
    """Drop snapshots beyond the first ``k`` (left by a killed or resumed run) from every
    time-dependent array of ``store`` (in the calling thread, :func:`run_here`)."""
    run_here(_trim(store, k))


async def _trim(store: Path, k: int) -> None:
    from zarr.api.asynchronous import open_group

    g = await open_group(str(store), mode="r+", use_consolidated=False)
    async for _name, arr in g.arrays():
        if arr.ndim >= 1 and array_dims(arr)[:1] == ("time",) and arr.shape[0] > k:
            await arr.resize((k, *arr.shape[1:]))


def consolidate_stores(run: Path) -> None:
    """Write the consolidated metadata of the run directory's snapshot stores (those that
    exist), so that ``xarray.open_zarr(RUN/"particles.zarr")`` opens them directly (in the
    calling thread, :func:`run_here`)."""
    from zarr.api.asynchronous import consolidate_metadata

    for name in STORE_NAMES:
        store = run / name
        if not (store / "zarr.json").exists() and not (store / ".zgroup").exists():
            continue
        with warnings.catch_warnings():
            # zarr-python: consolidated metadata is not (yet) part of the Zarr v3 spec
            warnings.filterwarnings("ignore", message="Consolidated metadata is currently")
            run_here(consolidate_metadata(str(store)))


def open_store_trimmed(store: Path, k: int) -> Any:
    """Lazy Dataset of a Zarr store whose arrays may differ in length along ``time``; every
    time-dependent array is cut to its first ``k`` entries."""
    import dask.array as da
    import xarray as xr
    import zarr

    g = zarr.open_group(str(store), mode="r", use_consolidated=False)
    variables = {}
    for name, arr in g.arrays():
        dims = array_dims(arr)
        a = da.from_zarr(arr)
        if dims and dims[0] == "time":
            a = a[:k]
        attrs = {key: v for key, v in arr.attrs.items() if not key.startswith("_")}
        variables[name] = xr.Variable(dims, a, attrs)
    coords = {n: v for n, v in variables.items() if v.dims == (n,)}
    data = {n: v for n, v in variables.items() if n not in coords}
    return xr.Dataset(data, coords=coords)
