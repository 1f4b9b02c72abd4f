"""The run directory: a self-describing record of one simulation (docs/architecture.md).

Snapshots are appended to Zarr stores; ``meta.json`` counts the complete ones and is replaced
atomically after each append, so a run killed at any moment loses at most the snapshot being
written: :func:`open_run` trims anything beyond the count.

One writer at a time: a :class:`RunWriter` holds an OS-level lock (``fcntl.flock`` on
``RUN/.lock``, released by the OS when the process dies) from its creation until the run stops;
a second writer gets :class:`~grainfall.errors.RunLockedError` naming the holder. Readers never
take the lock. The last two checkpoints are kept (``checkpoint/state.npz`` and
``checkpoint/state.prev.npz``), each with a sha256 file written after it; resuming verifies the
newest and falls back to the older one.

Test hook: the environment variable ``GRAINFALL_TEST_SLOW_WRITE`` makes the writers pause inside
a snapshot append or a checkpoint write, so that a test can kill the process there (see
:func:`_test_pause`). It is meant for tests only.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from grainfall._version import __version__
from grainfall.config import Config, ConfigError, load_config
from grainfall.errors import CheckpointError, RunDirectoryError
from grainfall.io.runlock import RunDirectoryWarning, RunLock, _now, lock_holder

__all__ = [
    "RunWriter",
    "RunLock",
    "lock_holder",
    "has_checkpoint",
    "Run",
    "open_run",
    "write_json_atomic",
    "git_revision",
    "RunDirectoryWarning",
    "OutputDirectoryError",
    "CHECKPOINT_FILES",
]

#: The checkpoints a run directory keeps, newest first (each with a ``.sha256`` file beside it).
CHECKPOINT_FILES = ("state.npz", "state.prev.npz")

#: Arrays every checkpoint has (a file without them is damaged).
_CHECKPOINT_KEYS = ("pos", "vel", "radius", "mass", "ids", "step", "dt", "k", "snap_idx")

#: Seconds [wall] between consolidations of the stores' metadata at checkpoints (each costs a
#: few ms per store); a run also consolidates when it finishes and on resume.
CONSOLIDATE_INTERVAL = 1.0

#: Test hook, see :func:`_test_pause`.
TEST_HOOK_ENV = "GRAINFALL_TEST_SLOW_WRITE"


class OutputDirectoryError(RunDirectoryError, ConfigError):
    """An output directory (``--out``) that cannot take a new run: a file, a directory with other
    content, a finished run, or an unfinished run with a checkpoint (continue it with
    ``--resume``). Both a :class:`~grainfall.errors.RunDirectoryError` and a
    :class:`~grainfall.config.ConfigError` (it is a bad setting of the run)."""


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


def _write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and an atomic rename (no fsync: a small
    file a crash of the machine could leave empty, which readers treat as absent)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


_pause_counts: dict[str, int] = {}


def _test_pause(run: Path, point: str) -> None:
    """Test hook: pause inside a writer so that a test can kill the process right there.

    Off unless the environment variable ``GRAINFALL_TEST_SLOW_WRITE`` is set, to ``SECONDS``
    (pause at every point), ``SECONDS:POINT`` (only at ``POINT``) or ``SECONDS:POINT:N`` (only
    the ``N``-th time this process reaches ``POINT``, counting from 1). While it pauses, the file
    ``RUN/.test-pause`` holds ``"POINT N"``. Points: ``append-particles``, ``append-fluid``
    (half way through a snapshot append), ``checkpoint-temp`` (the new checkpoint written to its
    temporary file), ``checkpoint-rotate`` (the older checkpoint's checksum replaced, the file
    not yet), ``checkpoint-sha`` (the new checkpoint in place, its checksum not yet written).
    """
    spec = os.environ.get(TEST_HOOK_ENV)
    if not spec:
        return
    parts = spec.split(":")
    n = _pause_counts[point] = _pause_counts.get(point, 0) + 1
    if len(parts) > 1 and parts[1] and parts[1] != point:
        return
    if len(parts) > 2 and parts[2] and int(parts[2]) != n:
        return
    marker = Path(run) / ".test-pause"
    write_json_atomic(marker, {"point": point, "n": n, "pid": os.getpid()})
    time.sleep(float(parts[0]))
    marker.unlink(missing_ok=True)


def _read_meta(path: Path) -> dict[str, Any] | None:
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return meta if isinstance(meta, dict) else None


def has_checkpoint(path: str | Path) -> bool:
    """Whether the run directory ``path`` has a checkpoint file (intact or not)."""
    d = Path(path) / "checkpoint"
    return any((d / name).exists() for name in CHECKPOINT_FILES)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_sha(path: Path) -> str | None:
    """The digest in a ``sha256sum``-style file, or None if it is missing, empty or garbled."""
    try:
        words = path.read_text().split()
    except (OSError, UnicodeDecodeError):
        return None
    if not words or len(words[0]) != 64:
        return None
    try:
        int(words[0], 16)
    except ValueError:
        return None
    return words[0].lower()


def _load_npz(data: bytes) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (zip CRCs checked as they are read); raises ValueError."""
    import zipfile

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        raise ValueError(f"cannot be read ({type(err).__name__}: {err})") from err
    missing = [k for k in _CHECKPOINT_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"lacks {', '.join(missing)}")
    return arrays


class RunWriter:
    """Writes config, meta, snapshots and checkpoints of one run directory.

    It takes the directory's writer lock (:class:`RunLock`) when it is created and holds it until
    :meth:`release` (the simulation releases it when a run finishes, fails or is interrupted), or
    until it is garbage collected or the process exits; any write takes it again if needed.

    A new run (``resume=False``) may go into a new or empty directory, or into one holding an
    unfinished run without checkpoint (a run killed during its set-up), which is removed first
    (with a :class:`RunDirectoryWarning`). A directory holding a finished run, or an unfinished one
    with a checkpoint, is refused with :class:`~grainfall.errors.RunDirectoryError`: continue it
    with ``grainfall run --resume`` or remove it.
    """

    def __init__(self, path: str | Path, cfg: Config, resume: bool = False) -> None:
        self.path = Path(path)
        self.cfg = cfg
        self.meta_path = self.path / "meta.json"
        self.lock = RunLock(self.path)
        self.checkpoint_file: Path | None = None  # the checkpoint read by read_checkpoint
        self._newest_hash: str | None = None  # sha256 of checkpoint/state.npz, if known good
        self._consolidated_at: float | None = None  # time.monotonic() of the last consolidation
        if resume:
            if not self.meta_path.exists():
                raise RunDirectoryError(
                    f"--resume {self.path}: not a run directory (no meta.json); give a "
                    "directory written by `grainfall run`"
                )
            self.lock.acquire()
            meta = _read_meta(self.path)
            if meta is None:
                self.lock.release()
                raise RunDirectoryError(
                    f"--resume {self.path}: meta.json cannot be read; the run directory is damaged"
                )
            self.meta = meta
        else:
            self._prepare_new()
            try:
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
            except BaseException:
                self.lock.release()
                raise

    def _prepare_new(self) -> None:
        """Lock a new run's directory; refuse or clear one that holds a run already."""
        p = self.path
        if p.exists() and not p.is_dir():
            raise OutputDirectoryError(f"output directory {p} is a file; choose another --out")
        names = {e.name for e in p.iterdir()} if p.exists() else set()
        if names and not names & {"config.toml", "meta.json", ".lock"}:
            raise OutputDirectoryError(
                f"output directory {p} exists, is not empty and is not a grainfall run "
                "directory; choose another --out"
            )
        p.mkdir(parents=True, exist_ok=True)
        self.lock.acquire()
        try:
            names = {e.name for e in p.iterdir()}  # again, now that no other writer can change it
            if not names - {".lock", ".test-pause"}:
                return
            meta = _read_meta(p) or {}
            status = meta.get("status", "unknown")
            if status == "finished":
                raise OutputDirectoryError(
                    f"output directory {p} holds a finished run; choose another --out, remove "
                    "it, or continue it to a later time with `grainfall run --resume "
                    f"{p} --until T`"
                )
            if has_checkpoint(p):
                raise OutputDirectoryError(
                    f"output directory {p} holds an unfinished run with a checkpoint (status "
                    f"{status!r}); continue it with `grainfall run --resume {p}`, or remove the "
                    "directory to start again"
                )
            warnings.warn(
                f"{p}: removing an unfinished run without checkpoint (status {status!r}, it "
                "stopped before its first checkpoint) to start it again",
                RunDirectoryWarning,
                stacklevel=4,
            )
            for e in p.iterdir():
                if e.name == ".lock":
                    continue
                if e.is_dir() and not e.is_symlink():
                    shutil.rmtree(e)
                else:
                    e.unlink()
        except BaseException:
            self.lock.release()
            raise

    # lock -------------------------------------------------------------------------------------
    def acquire(self) -> None:
        """Take the writer lock again (a no-op if held); see :meth:`RunLock.acquire`."""
        self.lock.acquire()

    def release(self) -> None:
        """Let the writer lock go (a no-op if not held); any later write takes it again."""
        self.lock.release()

    # meta -------------------------------------------------------------------------------------
    def _flush_meta(self) -> None:
        self.lock.acquire()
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

        self.lock.acquire()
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
            self._append(store, k, t, data)
        self.update_meta(snapshots=k + 1, last_snapshot_time=t)

    def write_fluid(self, t: float, fields: dict[str, np.ndarray], x: np.ndarray,
                    y: np.ndarray) -> None:  # fmt: skip
        """Append one fluid snapshot: fields (ny, nx) at cell centres x (nx,), y (ny,) [m]."""
        import xarray as xr

        self.lock.acquire()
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
            self._append(store, k, t, fields)
        self.update_meta(fluid_snapshots=k + 1)

    @staticmethod
    def _append(store: Path, k: int, t: float, arrays: dict[str, np.ndarray]) -> None:
        """Append snapshot ``k`` at time ``t`` [s] to a store that xarray created.

        Written with zarr directly (xarray's append costs ~70 ms a call): each data variable is
        set to length ``k + 1`` along ``time`` (cutting anything a killed run left beyond) and
        filled, the ``time`` coordinate last; meta.json, updated after this, is what marks the
        snapshot complete. The consolidated metadata is not read (it lags behind the appends).
        """
        import zarr

        g = zarr.open_group(str(store), mode="r+", use_consolidated=False)
        for i, (name, a) in enumerate(arrays.items()):
            if i == len(arrays) // 2:
                _test_pause(store.parent, f"append-{store.stem}")
            z = g[name]
            z.resize((k + 1, *z.shape[1:]))
            z[k] = np.asarray(a, dtype=z.dtype)
        tz = g["time"]
        tz.resize((k + 1,))
        tz[k] = t

    @staticmethod
    def _trim_store(store: Path, k: int) -> None:
        """Drop snapshots beyond the first ``k`` (left by a killed or resumed run) from every
        time-dependent array of ``store``."""
        import zarr

        g = zarr.open_group(str(store), mode="r+", use_consolidated=False)
        for _name, arr in g.arrays():
            if arr.ndim >= 1 and _dims(arr)[:1] == ("time",) and arr.shape[0] > k:
                arr.resize((k, *arr.shape[1:]))

    def consolidate(self) -> None:
        """Write the consolidated metadata of the snapshot stores, so that
        ``xarray.open_zarr(RUN/"particles.zarr")`` opens them directly (cheap: a few ms).

        Called with checkpoints (at most every :data:`CONSOLIDATE_INTERVAL` s), when a run
        finishes and on resume after trimming; appends after it are not in it until the next one
        (the writer and :func:`open_run` read the arrays' own metadata).
        """
        import zarr

        self._consolidated_at = time.monotonic()

        for name in ("particles.zarr", "fluid.zarr"):
            store = self.path / name
            if not (store / "zarr.json").exists() and not (store / ".zgroup").exists():
                continue
            with warnings.catch_warnings():
                # zarr-python: consolidated metadata is not (yet) part of the Zarr v3 spec
                warnings.filterwarnings("ignore", message="Consolidated metadata is currently")
                zarr.consolidate_metadata(str(store))

    def trim(self, snapshots: int, fluid_snapshots: int) -> None:
        """Cut the run back to its first ``snapshots`` particle and ``fluid_snapshots`` fluid
        snapshots (a resume from a checkpoint taken then): meta.json first, then the stores, then
        their consolidated metadata. Snapshots after it are written again, identically."""
        self.lock.acquire()
        snapshots = min(int(self.meta.get("snapshots", 0)), int(snapshots))
        fluid_snapshots = min(int(self.meta.get("fluid_snapshots", 0)), int(fluid_snapshots))
        self.update_meta(snapshots=snapshots, fluid_snapshots=fluid_snapshots)
        for name, k in (("particles.zarr", snapshots), ("fluid.zarr", fluid_snapshots)):
            store = self.path / name
            if k > 0 and store.exists():
                self._trim_store(store, k)
        self.consolidate()

    # checkpoints ------------------------------------------------------------------------------
    def write_checkpoint(self, arrays: dict[str, np.ndarray]) -> None:
        """Write a new ``checkpoint/state.npz``, keeping the one before as ``state.prev.npz``.

        Each file gets a ``.sha256`` file (``sha256sum`` format) written after it. The order
        leaves at least one verifiable checkpoint, and ``state.npz`` in place, whenever the
        process is killed: the new state goes to a temporary file (fsync); the older checksum is
        replaced and ``state.npz`` hard-linked to ``state.prev.npz`` (both now the previous
        checkpoint); the temporary file is renamed to ``state.npz``; its checksum is written.
        Checkpoints also consolidate the snapshot stores' metadata (:meth:`consolidate`), at
        most every :data:`CONSOLIDATE_INTERVAL` seconds.
        """
        self.lock.acquire()
        last = self._consolidated_at
        if last is None or time.monotonic() - last >= CONSOLIDATE_INTERVAL:
            self.consolidate()
        d = self.path / "checkpoint"
        d.mkdir(exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        data = buf.getvalue()
        digest = _sha256(data)
        tmp = d / "state.tmp.npz"
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        _test_pause(self.path, "checkpoint-temp")
        newest, prev = d / CHECKPOINT_FILES[0], d / CHECKPOINT_FILES[1]
        if self._newest_hash is not None and newest.exists():
            # keep the newest as the older one: its checksum first, then the file (a hard link,
            # so state.npz never goes missing)
            _write_text_atomic(d / (prev.name + ".sha256"), f"{self._newest_hash}  {prev.name}\n")
            _test_pause(self.path, "checkpoint-rotate")
            link = d / "state.prev.tmp.npz"
            link.unlink(missing_ok=True)
            try:
                os.link(newest, link)
            except OSError:  # a filesystem without hard links
                shutil.copyfile(newest, link)
            os.replace(link, prev)
        # else: state.npz is missing or damaged (a resume fell back to state.prev.npz, which
        # stays the older checkpoint)
        os.replace(tmp, newest)
        _test_pause(self.path, "checkpoint-sha")
        _write_text_atomic(d / (newest.name + ".sha256"), f"{digest}  {newest.name}\n")
        self._newest_hash = digest

    def read_checkpoint(self) -> dict[str, np.ndarray]:
        """The newest intact checkpoint: ``state.npz`` if it passes its checksum and reads,
        else (with a :class:`RunDirectoryWarning` naming what is wrong) ``state.prev.npz``.

        A checkpoint without ``.sha256`` file (a run directory written before checksums, or a
        kill between a checkpoint and its checksum) is used if every array reads (zip CRCs).
        Raises :class:`~grainfall.errors.CheckpointError` if there is no checkpoint yet or none
        is intact. Sets :attr:`checkpoint_file`.
        """
        d = self.path / "checkpoint"
        files = [d / name for name in CHECKPOINT_FILES]
        if not any(f.exists() for f in files):
            status = self.meta.get("status", "unknown")
            raise CheckpointError(
                f"--resume {self.path}: no checkpoint yet (status {status!r}: the run stopped "
                "before its first checkpoint, e.g. during the deposition); start the run again: "
                f"`grainfall run ... --out {self.path}` starts it afresh in this directory"
            )
        problems: list[str] = []
        for i, f in enumerate(files):
            problem, arrays, digest = self._check_checkpoint(f)
            if problem is None:
                if problems:
                    warnings.warn(
                        f"{problems[0]}; resuming from the older checkpoint {f} (t = "
                        f"{float(arrays['step']) * float(arrays['dt']):.6g} s): snapshots after "
                        "it are written again",
                        RunDirectoryWarning,
                        stacklevel=3,
                    )
                self.checkpoint_file = f
                self._newest_hash = digest if i == 0 else None
                return arrays
            problems.append(problem)
        raise CheckpointError(
            f"--resume {self.path}: no intact checkpoint ({'; '.join(problems)}); the run "
            f"cannot be continued: remove {self.path} (or choose another --out) and run it "
            "again; its complete snapshots can still be read with grainfall.open_run"
        )

    @staticmethod
    def _check_checkpoint(f: Path) -> tuple[str | None, dict[str, np.ndarray], str]:
        """``(problem or None, arrays, sha256)`` of one checkpoint file."""
        if not f.exists():
            return f"checkpoint {f} is missing", {}, ""
        try:
            data = f.read_bytes()
        except OSError as err:
            return f"checkpoint {f} cannot be read ({err.strerror or err})", {}, ""
        digest = _sha256(data)
        sha = f.with_name(f.name + ".sha256")
        expected = _read_sha(sha)
        if expected is not None:  # without a (readable) checksum: the zip CRCs below decide
            if expected != digest:
                return (
                    f"checkpoint {f} fails its checksum {sha.name} (truncated or damaged, "
                    f"{len(data)} bytes)",
                    {},
                    "",
                )
        try:
            arrays = _load_npz(data)
        except ValueError as err:
            return f"checkpoint {f} is damaged: {err}", {}, ""
        return None, arrays, digest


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

    g = zarr.open_group(str(store), mode="r", use_consolidated=False)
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

    @property
    def writer(self) -> dict[str, Any] | None:
        """The process writing this run now (pid, host, start time, command), or None; see
        :func:`lock_holder`. Reading never takes the lock."""
        return lock_holder(self.path)

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r}, status={self.meta.get('status')!r})"


def open_run(path: str | Path) -> Run:
    """Open a run directory written by :class:`grainfall.Simulation` for reading."""
    return Run(path)
