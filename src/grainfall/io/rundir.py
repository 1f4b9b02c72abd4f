"""The run directory: a self-describing record of one simulation (docs/architecture.md).

Snapshots are appended to Zarr stores; ``meta.json`` counts the complete ones and is replaced
atomically after each append, so a run killed at any moment loses at most the snapshot being
written: :func:`open_run` trims anything beyond the count.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from grainfall import __version__
from grainfall.config import Config, ConfigError, load_config

__all__ = ["RunWriter", "Run", "open_run", "write_json_atomic", "git_revision"]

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


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write JSON to ``path`` via a temporary file and an atomic rename."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


def git_revision() -> str | None:
    """The git revision of the source tree, if it is a git checkout."""
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
            timeout=5,
        )  # fmt: skip
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


class RunWriter:
    """Writes config, meta, snapshots and checkpoints of one run directory."""

    def __init__(self, path: str | Path, cfg: Config, resume: bool = False) -> None:
        self.path = Path(path)
        self.cfg = cfg
        self.meta_path = self.path / "meta.json"
        if resume:
            self.meta = json.loads(self.meta_path.read_text())
        else:
            if self.path.exists() and any(self.path.iterdir()):
                raise ConfigError(
                    f"output directory {self.path} exists and is not empty; choose another "
                    "--out, or continue it with `grainfall run --resume`"
                )
            self.path.mkdir(parents=True, exist_ok=True)
            (self.path / "config.toml").write_text(cfg.to_toml())
            self.meta = {
                "package": "grainfall",
                "version": __version__,
                "git_revision": git_revision(),
                "created": _now(),
                "status": "running",
                "snapshots": 0,
                "fluid_snapshots": 0,
            }
            self._flush_meta()

    # meta -------------------------------------------------------------------------------------
    def _flush_meta(self) -> None:
        write_json_atomic(self.meta_path, self.meta)

    def update_meta(self, **kw: Any) -> None:
        """Merge ``kw`` into meta.json (atomically)."""
        self.meta.update(kw)
        self._flush_meta()

    def set_status(self, status: str) -> None:
        """``running``, ``finished``, ``interrupted`` or ``failed: message``."""
        self.meta["status"] = status
        self.meta["ended" if status != "running" else "resumed"] = _now()
        self._flush_meta()

    # snapshots --------------------------------------------------------------------------------
    def write_particles(self, t: float, data: dict[str, np.ndarray], static: dict) -> None:
        """Append one particle snapshot (arrays in permanent grain order, SI units)."""
        import xarray as xr

        store = self.path / "particles.zarr"
        k = int(self.meta["snapshots"])
        dvars = {}
        for name, arr in data.items():
            dvars[name] = (("time", "grain"), arr[None].astype(np.float32))
        if k == 0:
            for name, arr in static.items():
                dvars[name] = (("grain",), arr)
        ds = xr.Dataset(dvars, coords={"time": ("time", np.array([t], np.float64))})
        for name in ds.data_vars:
            u, ln = PARTICLE_ATTRS.get(name, ("1", name))
            ds[name].attrs.update(units=u, long_name=ln)
        ds["time"].attrs.update(units="s", long_name="time since the flip")
        if k == 0:
            if store.exists():
                shutil.rmtree(store)
            ds.grain.attrs.update(long_name="permanent grain index")
            ds = ds.assign_coords(grain=np.arange(next(iter(data.values())).shape[0]))
            ds.to_zarr(store, mode="w", consolidated=False)
        else:
            self._trim_store(store, k)
            self._append(store, k, t, data)
        self.update_meta(snapshots=k + 1, last_snapshot_time=t)

    def write_fluid(self, t: float, fields: dict[str, np.ndarray], x: np.ndarray,
                    y: np.ndarray) -> None:  # fmt: skip
        """Append one fluid snapshot: fields (ny, nx) at cell centres x (nx,), y (ny,) [m]."""
        import xarray as xr

        store = self.path / "fluid.zarr"
        k = int(self.meta["fluid_snapshots"])
        dvars = {n: (("time", "y", "x"), a[None].astype(np.float64)) for n, a in fields.items()}
        ds = xr.Dataset(dvars, coords={"time": ("time", np.array([t]))})
        for name in ds.data_vars:
            u, ln = FLUID_ATTRS.get(name, ("1", name))
            ds[name].attrs.update(units=u, long_name=ln)
        ds["time"].attrs.update(units="s", long_name="time since the flip")
        if k == 0:
            ds = ds.assign_coords(x=("x", x), y=("y", y))
            ds.x.attrs.update(units="m", long_name="cell centre, horizontal")
            ds.y.attrs.update(units="m", long_name="cell centre, vertical (up)")
            if store.exists():
                shutil.rmtree(store)
            ds.to_zarr(store, mode="w", consolidated=False)
        else:
            self._trim_store(store, k)
            self._append(store, k, t, fields)
        self.update_meta(fluid_snapshots=k + 1)

    @staticmethod
    def _append(store: Path, k: int, t: float, arrays: dict[str, np.ndarray]) -> None:
        """Append snapshot ``k`` at time ``t`` [s] to a store that xarray created.

        Written with zarr directly (xarray's append costs ~70 ms a call): each data variable is
        grown by one along ``time`` and filled, the ``time`` coordinate last; meta.json, updated
        after this, is what marks the snapshot complete.
        """
        import zarr

        g = zarr.open_group(str(store), mode="r+")
        for name, a in arrays.items():
            z = g[name]
            z.resize((k + 1, *z.shape[1:]))
            z[k] = np.asarray(a, dtype=z.dtype)
        tz = g["time"]
        tz.resize((k + 1,))
        tz[k] = t

    @staticmethod
    def _trim_store(store: Path, k: int) -> None:
        """Drop snapshots beyond the first ``k`` (left by a killed or resumed run)."""
        import zarr

        g = zarr.open_group(str(store), mode="r+")
        if g["time"].shape[0] == k:
            return
        for _name, arr in g.arrays():
            if arr.ndim >= 1 and "time" in _dims(arr) and arr.shape[0] > k:
                arr.resize((k, *arr.shape[1:]))

    # checkpoints ------------------------------------------------------------------------------
    def write_checkpoint(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace ``checkpoint/state.npz`` atomically (write new, then rename)."""
        d = self.path / "checkpoint"
        d.mkdir(exist_ok=True)
        tmp = d / "state.tmp.npz"
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, d / "state.npz")

    def read_checkpoint(self) -> dict[str, np.ndarray]:
        """The last complete checkpoint."""
        f = self.path / "checkpoint" / "state.npz"
        if not f.exists():
            raise ConfigError(f"--resume {self.path}: no checkpoint found at {f}")
        with np.load(f) as z:
            return {k: z[k] for k in z.files}


def _dims(arr: Any) -> tuple[str, ...]:
    md = arr.metadata
    names = getattr(md, "dimension_names", None)
    if names:
        return tuple(names)
    return tuple(arr.attrs.get("_ARRAY_DIMENSIONS", ()))


def _open_store_trimmed(store: Path, k: int):
    """Lazy Dataset of a Zarr store whose arrays may differ in length along ``time``; every
    time-dependent array is cut to its first ``k`` entries."""
    import dask.array as da
    import xarray as xr
    import zarr

    g = zarr.open_group(str(store), mode="r")
    variables = {}
    for name, arr in g.arrays():
        dims = _dims(arr)
        a = da.from_zarr(arr)
        if dims and dims[0] == "time":
            a = a[:k]
        attrs = {key: v for key, v in arr.attrs.items() if not key.startswith("_")}
        variables[name] = xr.Variable(dims, a, attrs)
    coords = {n: v for n, v in variables.items() if v.dims == (n,)}
    data = {n: v for n, v in variables.items() if n not in coords}
    return xr.Dataset(data, coords=coords)


class Run:
    """A run directory opened for reading (lazy xarray datasets)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not (self.path / "config.toml").exists():
            raise FileNotFoundError(
                f"{self.path} is not a grainfall run directory (no config.toml)"
            )
        self.config: Config = load_config(self.path / "config.toml")
        self.meta: dict[str, Any] = json.loads((self.path / "meta.json").read_text())
        self._particles = None
        self._fluid = None

    @property
    def particles(self):
        """Particle snapshots, dims (time, grain); only complete snapshots."""
        if self._particles is None:
            self._particles = self._open("particles.zarr", int(self.meta.get("snapshots", 0)))
        return self._particles

    @property
    def fluid(self):
        """Fluid snapshots, dims (time, y, x), or None for a run without fluid."""
        if self._fluid is None and (self.path / "fluid.zarr").exists():
            self._fluid = self._open("fluid.zarr", int(self.meta.get("fluid_snapshots", 0)))
        return self._fluid

    def _open(self, name: str, k: int):
        import xarray as xr

        store = self.path / name
        if not store.exists():
            raise FileNotFoundError(f"{store} does not exist (no snapshot written yet)")
        try:
            ds = xr.open_zarr(store, consolidated=False)
        except ValueError:
            # a kill in the middle of an append leaves some variables one snapshot longer
            # than others: read the arrays directly, each cut to the complete snapshots
            return _open_store_trimmed(store, k)
        return ds.isel(time=slice(0, k))

    @property
    def analysis_dir(self) -> Path:
        """RUN/analysis, created on demand."""
        p = self.path / "analysis"
        p.mkdir(exist_ok=True)
        return p

    @property
    def figures_dir(self) -> Path:
        """RUN/figures, created on demand."""
        p = self.path / "figures"
        p.mkdir(exist_ok=True)
        return p

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r}, status={self.meta.get('status')!r})"


def open_run(path: str | Path) -> Run:
    """Open a run directory written by :class:`grainfall.Simulation` for reading."""
    return Run(path)
