"""Snapshots of a lazy (zarr/dask) run dataset, read in batches.

The analysis walks a run snapshot by snapshot. One read of the store per snapshot costs a dask
graph, its optimisation and one zarr request per variable (about 40 ms for a few variables,
whatever their size), which dominated the analysis of small runs: 300-500 such reads for a run
of 40 snapshots. :class:`Snapshots` reads consecutive snapshots of the wanted variables together,
up to a memory budget (a small run: all of them in one read; the full cell, 180,000 grains: about
20 snapshots of five float64 variables per 32 MB), and hands out one snapshot at a time. The
values are those of ``ds.isel(time=i).load()``, bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import xarray as xr

__all__ = ["Snapshots", "DEFAULT_BUDGET"]

#: bytes of snapshot data a :class:`Snapshots` holds at once
DEFAULT_BUDGET = 32 * 2**20


class Snapshots:
    """Snapshot ``i`` of the variables ``names`` (those present) of ``ds`` as ``reader[i]``, an
    in-memory Dataset (the variables without a time dimension whole).

    ds : a dataset with a ``time`` dimension (lazy or in memory).
    names : the variables wanted.
    order : the snapshot indices the caller will ask for, in the order it will ask (default all,
        increasing). They are read in batches of consecutive entries of ``order`` that fit
        ``budget`` [bytes]; an index outside ``order`` is read on its own.
    budget : bytes of snapshot data held at once (at least one snapshot).
    """

    def __init__(
        self,
        ds: xr.Dataset,
        names: Iterable[str],
        order: Iterable[int] | None = None,
        budget: int = DEFAULT_BUDGET,
    ) -> None:
        self._ds = ds[[n for n in names if n in ds]]
        nt = int(ds.sizes["time"])
        per = sum(
            v.dtype.itemsize * (v.size // max(nt, 1))
            for v in self._ds.data_vars.values()
            if "time" in v.dims
        )
        self.batch = max(1, int(budget // max(per, 1)))
        self._order = np.arange(nt) if order is None else np.asarray(list(order), np.int64)
        self._where: dict[int, int] = {}  # snapshot index -> its first position in order
        for p, i in enumerate(self._order.tolist()):
            self._where.setdefault(int(i), p)
        self._held: dict[int, int] = {}  # snapshot index -> position in the held batch
        self._block: xr.Dataset | None = None

    def __getitem__(self, i: int) -> xr.Dataset:
        i = int(i)
        if i not in self._held:
            self._read(i)
        assert self._block is not None
        return self._block.isel(time=self._held[i])

    def _read(self, i: int) -> None:
        p = self._where.get(i)
        if p is None:
            want = [i]
        else:  # the next entries of order, distinct, up to the batch size
            want = list(dict.fromkeys(self._order[p:].tolist()))[: self.batch]
        lo, hi = min(want), max(want)
        if hi - lo + 1 <= self.batch:  # one contiguous slice (cheaper than a fancy index)
            rows = list(range(lo, hi + 1))
            block = self._ds.isel(time=slice(lo, hi + 1))
        else:
            rows = sorted(set(want))
            block = self._ds.isel(time=np.asarray(rows, np.int64))
        self._block = block.load()
        self._held = {r: q for q, r in enumerate(rows)}
