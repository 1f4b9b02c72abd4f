"""The files of a CIV run under its output directory ``OUT`` (:func:`~grainfall.civ.run_pairs`).

* ``OUT/pairs/pair_KKKKK_KKKKK.nc``: the velocity-field dataset of one frame pair (Eqs. 1-7 of
  Niebling et al. 2010), written through a temporary file and a rename as soon as the pair is
  done; attributes ``frames`` (JSON ``[k, k']``) and ``options`` (the
  :meth:`~grainfall.civ.options.CivOptions.fingerprint` it was made with). A pair file whose
  ``options`` equal the fingerprint of a new run is reused by it.
* ``OUT/civ.nc`` (or ``OUT/civ.zarr``): the finished pairs combined along ``time``, with
  ``frame_pair`` (time, pair) and ``attrs["failed"]`` (JSON records of the failed pairs).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = ["pair_path", "combined_path", "reusable", "write_pair", "combine", "write_combined"]


def pair_path(out: str | os.PathLike, k: int, k2: int) -> Path:
    """The pair file of frames ``(k, k2)`` under the output directory ``out``."""
    return Path(out) / "pairs" / f"pair_{k:05d}_{k2:05d}.nc"


def combined_path(out: str | os.PathLike, fmt: str = "nc") -> Path:
    """The combined dataset under ``out``: ``civ.nc`` or, with ``fmt="zarr"``, ``civ.zarr``."""
    return Path(out) / ("civ.zarr" if fmt == "zarr" else "civ.nc")


def reusable(path: Path, fingerprint: str) -> bool:
    """True for a pair file made with the same options and camera (a broken one is not)."""
    if not path.exists():
        return False
    try:
        with xr.open_dataset(path, engine="h5netcdf") as d:
            return d.attrs.get("options") == fingerprint
    except Exception:  # noqa: BLE001 - a broken partial file is simply recomputed
        return False


def write_pair(ds: xr.Dataset, out: str | os.PathLike, pair: tuple[int, int],
               fingerprint: str) -> Path:  # fmt: skip
    """Write the dataset of ``pair`` to its pair file (temporary file + rename); its path."""
    path = pair_path(out, *pair)
    ds.attrs["frames"] = json.dumps(list(pair))
    ds.attrs["options"] = fingerprint
    tmp = path.with_suffix(".tmp")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)
    return path


def combine(
    results: list[tuple[int, tuple[int, int], Any]], failed: list[dict[str, Any]]
) -> xr.Dataset:
    """The finished pairs ``(index, pair, dataset or pair file)`` as one dataset, in the order of
    ``index``; ``attrs["failed"]`` lists ``failed``. No time dimension when nothing was done."""
    results.sort(key=lambda r: r[0])
    parts = []
    for _i, _pair, r in results:
        if isinstance(r, str | Path):
            with xr.open_dataset(r, engine="h5netcdf") as d:
                r = d.load()
        parts.append(r)
    if not parts:
        return xr.Dataset(attrs={"failed": json.dumps(failed)})
    ds = xr.concat(parts, dim="time", combine_attrs="override")
    ds.attrs.pop("frames", None)
    ds.attrs.pop("options", None)
    ds["frame_pair"] = (("time", "pair"), np.array([p for _, p, _ in results]))
    ds.attrs["failed"] = json.dumps(failed)
    return ds


def write_combined(ds: xr.Dataset, target: Path) -> None:
    """Write the combined dataset to ``target`` (``.zarr``: a zarr store; else netCDF through a
    temporary file and a rename)."""
    if target.suffix == ".zarr":
        ds.to_zarr(target, mode="w")
        return
    tmp = target.with_name(f".{target.name}.tmp")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, target)
