"""grainfall.analysis.snapshots.Snapshots: batched reads of a lazy run dataset give the values of
``ds.isel(time=i).load()`` bit for bit, in any order the analysis asks, within the budget."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from grainfall.analysis.snapshots import Snapshots


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A zarr store like particles.zarr: one chunk per snapshot, a static variable."""
    rng = np.random.default_rng(3)
    nt, n = 23, 50
    ds = xr.Dataset(
        {
            "x": (("time", "grain"), rng.random((nt, n))),
            "vy": (("time", "grain"), rng.standard_normal((nt, n)).astype(np.float32)),
            "radius": (("grain",), rng.random(n)),
        },
        coords={"time": np.arange(nt) * 1e-3},
    )
    path = tmp_path_factory.mktemp("snap") / "particles.zarr"
    ds.chunk({"time": 1}).to_zarr(path, consolidated=False)
    return xr.open_zarr(path, consolidated=False)


def _same(a: xr.Dataset, b: xr.Dataset) -> None:
    xr.testing.assert_identical(a, b)
    for v in a.data_vars:
        assert a[v].dtype == b[v].dtype


@pytest.mark.parametrize("budget", [1, 3 * 50 * 12, 10**9])  # one snapshot, three, all
@pytest.mark.parametrize(
    "order",
    [None, [5, 2, 2, 9, 22, 0, 7], list(range(0, 23, 4)), [(i, i + 1) for i in range(0, 20, 3)]],
)
def test_every_snapshot_is_the_stores_own(store, budget, order):
    flat = None
    if order is not None and isinstance(order[0], tuple):  # pairs (i, j), as relative_motion
        flat = [k for ij in order for k in ij]
    ask = list(range(store.sizes["time"])) if order is None else (flat or order)
    snaps = Snapshots(store, ("x", "vy", "radius", "absent"), order=flat or order, budget=budget)
    assert snaps.batch == max(1, budget // (50 * 12))  # the time-dependent bytes per snapshot
    for i in ask:
        _same(snaps[i], store[["x", "vy", "radius"]].isel(time=i).load())
    _same(snaps[11], store[["x", "vy", "radius"]].isel(time=11).load())  # outside order too


def test_a_small_run_is_read_once(store, monkeypatch):
    reads = []
    orig = xr.Dataset.load

    def counting(self, **kw):
        reads.append(self.sizes.get("time"))
        return orig(self, **kw)

    monkeypatch.setattr(xr.Dataset, "load", counting)
    snaps = Snapshots(store, ("x",))
    for i in range(store.sizes["time"]):
        snaps[i]
    assert reads == [store.sizes["time"]]
    snaps = Snapshots(store, ("x",), budget=8 * 50 * 5)  # five snapshots a read
    for i in range(store.sizes["time"]):
        snaps[i]
    assert reads[1:] == [5, 5, 5, 5, 3]
