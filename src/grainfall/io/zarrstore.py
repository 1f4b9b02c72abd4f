"""The snapshot stores of a run directory, ``particles.zarr`` and ``fluid.zarr``
(docs/architecture.md): their variables' units, appending a snapshot with zarr directly,
trimming snapshots beyond the complete ones, consolidating the metadata and opening a store
whose arrays differ in length (a kill during an append).

``meta.json`` (written by :class:`grainfall.io.rundir.RunWriter` after each append) counts the
complete snapshots; everything here cuts the stores to that count.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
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
    ``pause("append-<store stem>")`` is called half way through (the test hook).
    """
    import zarr

    g = zarr.open_group(str(store), mode="r+", use_consolidated=False)
    for i, (name, a) in enumerate(arrays.items()):
        if i == len(arrays) // 2:
            pause(f"append-{store.stem}")
        z = g[name]
        z.resize((k + 1, *z.shape[1:]))
        z[k] = np.asarray(a, dtype=z.dtype)
    tz = g["time"]
    tz.resize((k + 1,))
    tz[k] = t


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
    time-dependent array of ``store``."""
    import zarr

    g = zarr.open_group(str(store), mode="r+", use_consolidated=False)
    for _name, arr in g.arrays():
        if arr.ndim >= 1 and array_dims(arr)[:1] == ("time",) and arr.shape[0] > k:
            arr.resize((k, *arr.shape[1:]))


def consolidate_stores(run: Path) -> None:
    """Write the consolidated metadata of the run directory's snapshot stores (those that
    exist), so that ``xarray.open_zarr(RUN/"particles.zarr")`` opens them directly."""
    import zarr

    for name in STORE_NAMES:
        store = run / name
        if not (store / "zarr.json").exists() and not (store / ".zgroup").exists():
            continue
        with warnings.catch_warnings():
            # zarr-python: consolidated metadata is not (yet) part of the Zarr v3 spec
            warnings.filterwarnings("ignore", message="Consolidated metadata is currently")
            zarr.consolidate_metadata(str(store))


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
