"""Ensembles and parameter sweeps on a Dask cluster (docs/sweep.md).

A sweep is a base configuration, a list of seeds and a set of parameter points (a cartesian
``grid`` of dotted config keys and/or explicit ``points``). Every (point, seed) pair is a
*member*: a normal run directory ``OUT/<point>/seed=<seed>`` written by
:class:`grainfall.Simulation`. Members run as tasks on a :class:`dask.distributed.LocalCluster`
(default) or on an existing cluster (``scheduler="tcp://HOST:8786"``).

Robustness:

- each member task catches its own exception and returns a failure record (the others go on);
- a member whose ``meta.json`` says ``finished`` at the sweep's ``until`` is skipped; an
  unfinished one (killed, interrupted, failed, or finished at an earlier ``until``) continues
  from its checkpoint with :meth:`grainfall.Simulation.resume` (bitwise identical to an
  uninterrupted run); a member directory holding a *different* configuration is an error for that
  member, never overwritten;
- each member writes its own run directory, so killing the sweep loses no finished member.

After the runs, :meth:`Sweep.summary` analyses every finished member (on the cluster, with
:func:`grainfall.analysis.ensemble.analyze_run`, cached in RUN/analysis), averages over the
seeds of each parameter point (mean, sample standard deviation ``_std`` with ddof = 1, standard
error ``_sem`` = std / sqrt(n)), and writes ``OUT/summary.nc`` (netCDF4 via h5netcdf),
``OUT/summary.csv``, ``OUT/members.csv`` and, per point, the full ensemble of the analysis
results (:func:`grainfall.analysis.ensemble.combine`) in ``OUT/ensembles/<point>/``.

:func:`civ_on_cluster` spreads the CIV of long image sequences over the same cluster, frame
pairs as tasks (:func:`grainfall.analysis.civ.civ_pair`).

SI units everywhere: ``until`` [s], lengths [m], speeds [m/s].
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import sys
import time as _time
import tomllib
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from grainfall.config import Config, ConfigError, load_config, preset

if TYPE_CHECKING:  # pragma: no cover
    import xarray as xr
    from distributed import Client

__all__ = [
    "Sweep",
    "SweepError",
    "Member",
    "MemberResult",
    "SweepResult",
    "member_point_name",
    "choose_layout",
    "default_measures",
    "civ_on_cluster",
]

#: keys of the config that do not change the physics of a member (ignored when an existing run
#: directory is compared with the sweep's member configuration)
VOLATILE_KEYS = ("run.threads", "output.progress", "time.until")

#: units of the summary measures (the analysis' scalars, docs/analysis.md, and the sweep's own)
MEASURE_UNITS: dict[str, str] = {
    "t_end": "s",
    "wall_seconds": "s",
    "grain_steps_per_second": "1/s",
    "n_grains": "1",
    "front_drop": "m",
    "front_speed": "m/s",
    "max_speed": "m/s",
    "p99_speed": "m/s",
    "interface_speed": "m/s",
    "first_impact_time": "s",
    "corr_length_x": "m",
    "corr_length_y": "m",
}
for _v in ("ux", "uy", "rho_d"):
    MEASURE_UNITS[f"kmean_{_v}"] = "rad/m"
    MEASURE_UNITS[f"sigmak_{_v}"] = "rad/m"

_TOP_KEYS = {"name", "base", "seeds", "grid", "points", "until", "out"}
_BASE_KEYS = {"preset", "config", "set"}


class SweepError(ConfigError):
    """A sweep definition that cannot be run; the message names the key."""


# =============================================================================================
# Members and their names
# =============================================================================================
def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"friction": {"gamma_lambda": 1}}`` -> ``{"friction.gamma_lambda": 1}`` (TOML's bare
    dotted keys make nested tables; quoted dotted keys are kept as they are)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ",".join(_fmt_value(x) for x in v) + "]"
    return str(v)


_UNSAFE = re.compile(r"[^A-Za-z0-9._=+,\-\[\]]")


def member_point_name(overrides: Mapping[str, Any]) -> str:
    """Directory name of a parameter point: ``key=value`` pairs joined by commas.

    Deterministic and filesystem-safe: characters other than letters, digits and ``._=+,-[]``
    become ``_``; names longer than 120 characters are cut and get a hash of the overrides.
    No overrides: ``"base"``. Example: ``friction.gamma_lambda=0.042``.
    """
    if not overrides:
        return "base"
    name = _UNSAFE.sub("_", ",".join(f"{k}={_fmt_value(v)}" for k, v in overrides.items()))
    if name.startswith("."):
        name = "_" + name[1:]
    if len(name) > 120:
        h = hashlib.sha1(json.dumps(dict(overrides), sort_keys=True, default=str).encode())
        name = name[:100] + "~" + h.hexdigest()[:10]
    return name


@dataclass(frozen=True)
class Member:
    """One (parameter point, seed) of a sweep.

    point : directory name of the parameter point (:func:`member_point_name`).
    overrides : dotted-key overrides of the point (without the seed).
    seed : ``run.seed`` of the member.
    path : the member's run directory, ``OUT/<point>/seed=<seed>``.
    """

    point: str
    overrides: dict[str, Any]
    seed: int
    path: Path

    @property
    def name(self) -> str:
        """``<point>/seed=<seed>``, the path below the sweep's output root."""
        return f"{self.point}/seed={self.seed}"

    def all_overrides(self) -> dict[str, Any]:
        """The point's overrides plus ``run.seed``."""
        return {**self.overrides, "run.seed": self.seed}


@dataclass
class MemberResult:
    """What happened to one member in :meth:`Sweep.run`.

    status : ``"finished"`` (run now from the start), ``"resumed"`` (continued from its
        checkpoint), ``"skipped"`` (finished earlier at this ``until``) or ``"failed"``.
    error : the error message of a failed member (else None); ``traceback`` its traceback.
    t : simulated time reached [s] (NaN if unknown); ``wall_seconds`` [s] spent in this sweep.
    """

    name: str
    point: str
    seed: int
    path: str
    status: str
    error: str | None = None
    traceback: str | None = None
    t: float = float("nan")
    wall_seconds: float = 0.0
    worker: str | None = None

    @property
    def ok(self) -> bool:
        """True unless the member failed."""
        return self.status != "failed"


@dataclass
class SweepResult:
    """The outcome of :meth:`Sweep.run`: one :class:`MemberResult` per member, the summary
    table (None if not made) and where things were written."""

    members: list[MemberResult]
    out: Path
    summary: Any = None  # xr.Dataset | None
    summary_error: str | None = None
    files: list[Path] = field(default_factory=list)
    wall_seconds: float = 0.0

    @property
    def failed(self) -> list[MemberResult]:
        """The members that failed."""
        return [m for m in self.members if not m.ok]

    @property
    def ok(self) -> bool:
        """True when no member failed."""
        return not self.failed

    def counts(self) -> dict[str, int]:
        """Number of members per status."""
        out: dict[str, int] = {}
        for m in self.members:
            out[m.status] = out.get(m.status, 0) + 1
        return out

    def status(self) -> dict[str, str]:
        """``{member name: status}``."""
        return {m.name: m.status for m in self.members}

    def __str__(self) -> str:
        w = max((len(m.name) for m in self.members), default=4)
        lines = [f"{'member':<{w}}  status    t [s]     wall [s]"]
        for m in self.members:
            lines.append(f"{m.name:<{w}}  {m.status:<8}  {m.t:<8.4g}  {m.wall_seconds:8.1f}")
            if m.error:
                lines.append(f"{'':<{w}}  error: {m.error}")
        c = ", ".join(f"{n} {k}" for k, n in sorted(self.counts().items()))
        lines.append(f"{len(self.members)} members: {c}; {self.wall_seconds:.1f} s")
        return "\n".join(lines)


# =============================================================================================
# Cluster layout
# =============================================================================================
def _cpu_count() -> int:
    """Cores available to this process (affinity and cgroup limits respected)."""
    try:
        import dask.system

        return int(dask.system.CPU_COUNT)
    except Exception:  # noqa: BLE001 - fallback without dask
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def choose_layout(
    n_members: int,
    workers: int | None = None,
    threads_per_worker: int | None = None,
    cores: int | None = None,
) -> tuple[int, int]:
    """``(workers, threads_per_worker)`` of a local cluster for ``n_members`` members.

    Each worker runs one member at a time with ``threads_per_worker`` Numba threads, so that
    workers x threads <= cores: one single-threaded member per core when there are enough
    members, fewer workers with more threads each otherwise. Given values are kept.
    """
    c = max(1, cores or _cpu_count())
    n = max(1, n_members)
    if workers and threads_per_worker:
        return int(workers), int(threads_per_worker)
    if threads_per_worker:
        return max(1, min(n, c // int(threads_per_worker))), int(threads_per_worker)
    if workers:
        return int(workers), max(1, c // int(workers))
    w = max(1, min(n, c))
    return w, max(1, c // w)


def _worker_threads(client: Client, threads: int | None) -> dict[str, int]:
    """Numba threads for a member on each worker of an existing cluster: ``threads`` if given,
    else the host's cores divided by all Dask threads on that host (no oversubscription)."""
    try:
        info = client.scheduler_info(n_workers=-1)["workers"]
    except TypeError:  # older distributed
        info = client.scheduler_info()["workers"]
    if threads:
        return {addr: int(threads) for addr in info}
    cores = client.run(_cpu_count)
    per_host: dict[str, int] = {}
    host_cores: dict[str, int] = {}
    for addr, w in info.items():
        host = w.get("host", addr)
        per_host[host] = per_host.get(host, 0) + int(w.get("nthreads", 1))
        host_cores[host] = max(host_cores.get(host, 1), int(cores.get(addr, 1)))
    return {
        addr: max(1, host_cores[w.get("host", addr)] // per_host[w.get("host", addr)])
        for addr, w in info.items()
    }


def _task_threads(threads: int | Mapping[str, int] | None) -> int | None:
    """Numba threads for the task running now (looked up by the worker's address)."""
    if threads is None or isinstance(threads, int):
        return threads
    try:
        from distributed import get_worker

        w = get_worker()
        if w.address in threads:
            return int(threads[w.address])
        return max(1, _cpu_count() // max(1, int(w.state.nthreads)))
    except Exception:  # noqa: BLE001 - not on a worker
        return None


def _set_numba_threads(n: int | None) -> int:
    import numba

    if n:
        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    return numba.get_num_threads()


@contextlib.contextmanager
def _cluster(
    client: Client | None,
    scheduler: str | None,
    workers: int,
    threads: int,
    cluster_kwargs: Mapping[str, Any] | None,
    echo: Callable[[str], None],
) -> Iterator[Client]:
    """The client to use: the one given, one connected to ``scheduler``, or a new LocalCluster
    (closed at the end)."""
    if client is not None:
        yield client
        return
    from distributed import Client, LocalCluster

    if scheduler:
        c = Client(scheduler)
        try:
            yield c
        finally:
            c.close()
        return
    kw: dict[str, Any] = {
        "n_workers": workers,
        "threads_per_worker": 1,
        "processes": True,
        "dashboard_address": ":0",
        "env": {"NUMBA_NUM_THREADS": str(threads), "OMP_NUM_THREADS": str(threads)},
    }
    kw.update(cluster_kwargs or {})
    cluster = LocalCluster(**kw)
    c = Client(cluster)
    echo(f"local Dask cluster: {workers} workers x {threads} Numba threads")
    try:
        yield c
    finally:
        c.close()
        cluster.close()


def _dashboard(client: Client) -> str:
    import importlib.util

    link = getattr(client, "dashboard_link", None)
    if importlib.util.find_spec("bokeh") is None:
        return f"{link} (needs `pip install bokeh` to serve)" if link else "unavailable"
    return str(link) if link else "unavailable"


# =============================================================================================
# The member task (runs on a worker)
# =============================================================================================
def _flat_config(cfg: Config) -> dict[str, Any]:
    flat = _flatten(cfg.to_dict())
    for k in VOLATILE_KEYS:
        flat.pop(k, None)
    return flat


def _config_diff(a: Config, b: Config) -> list[str]:
    fa, fb = _flat_config(a), _flat_config(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


def _read_meta(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads((path / "meta.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _reached(meta: Mapping[str, Any], until: float) -> bool:
    t = meta.get("t")
    if t is None:
        return False
    dt = float(meta.get("dt") or 0.0)
    return float(t) >= until - 0.5 * dt - 1e-12


def member_state(path: str | Path, until: float) -> tuple[str, str]:
    """``(state, detail)`` of a member directory: ``"new"``, ``"finished"`` (at ``until``),
    ``"resume"`` (has a checkpoint) or ``"restart"`` (a directory without checkpoint)."""
    p = Path(path)
    meta = _read_meta(p)
    if meta is None:
        if p.exists() and any(p.iterdir()):
            return "restart", "directory without meta.json"
        return "new", ""
    status = str(meta.get("status", "?"))
    if status == "finished" and _reached(meta, until):
        return "finished", f"t = {float(meta['t']):.6g} s"
    if (p / "checkpoint" / "state.npz").exists():
        t = meta.get("t", meta.get("last_snapshot_time"))
        where = f"last snapshot t = {float(t):.6g} s" if t is not None else "from its checkpoint"
        return "resume", f"{status}, {where}"
    return "restart", status


def _in_task(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run a task body with dask's synchronous scheduler: the run directories open as lazy
    (dask-backed) xarray datasets, and on a worker these would otherwise be computed as many tiny
    tasks of the distributed cluster itself (slow)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        import dask

        with dask.config.set(scheduler="synchronous"):
            return fn(*args, **kwargs)

    return wrapper


@dataclass
class _MemberTask:
    name: str
    point: str
    seed: int
    path: str
    base: Config
    overrides: dict[str, Any]
    until: float
    threads: Any  # int | dict[str, int] | None


def _member_config(base: Config, overrides: Mapping[str, Any], until: float,
                   threads: int | None) -> Config:  # fmt: skip
    over = dict(overrides)
    over["time.until"] = float(until)
    over["output.progress"] = False
    if threads:
        over["run.threads"] = int(threads)
    return base.with_overrides(over)


def _check_existing(path: Path, cfg: Config) -> None:
    """An existing member directory must hold a run of the same configuration (else it is
    somebody else's: never touched)."""
    if not (path / "config.toml").exists():
        raise SweepError(
            f"{path} exists and is not a grainfall run directory (no config.toml); move it away "
            "or choose another sweep `out`"
        )
    diff = _config_diff(load_config(path / "config.toml"), cfg)
    if diff:
        raise SweepError(
            f"{path} holds a run with a different configuration (differs in "
            f"{', '.join(diff[:6])}{' ...' if len(diff) > 6 else ''}); move it away or "
            "choose another sweep `out`"
        )


@_in_task
def _run_member(task: _MemberTask) -> MemberResult:
    """Run (or skip, or resume) one member; never raises: a failure is returned as a record."""
    t0 = _time.monotonic()
    res = MemberResult(task.name, task.point, task.seed, task.path, "failed")
    with contextlib.suppress(Exception):
        from distributed import get_worker

        res.worker = get_worker().address
    try:
        from grainfall.simulation import Simulation

        threads = _task_threads(task.threads)
        cfg = _member_config(task.base, task.overrides, task.until, threads)
        path = Path(task.path)
        state, _ = member_state(path, task.until)
        if state != "new":
            _check_existing(path, cfg)
        if state == "finished":
            res.status = "skipped"
            res.t = float(_read_meta(path)["t"])
            return res
        if state == "resume":
            sim = Simulation.resume(path, progress=False)
            _set_numba_threads(threads)
            res.status = "resumed"
        else:
            if state == "restart":  # killed before its first checkpoint: nothing to keep
                shutil.rmtree(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            sim = Simulation(cfg, out=path, progress=False)
            res.status = "finished"
        sim.run(until=task.until)
        res.t = float(sim.state.t)
    except Exception as err:  # noqa: BLE001 - reported per member, the others go on
        res.status = "failed"
        res.error = f"{type(err).__name__}: {err}"
        res.traceback = traceback.format_exc()
    finally:
        res.wall_seconds = _time.monotonic() - t0
    return res


# =============================================================================================
# Measures of one member (runs on a worker)
# =============================================================================================
def _basic_measures(run: Any) -> dict[str, float]:
    """Measures every run provides: t_end [s], wall_seconds [s], grain_steps_per_second,
    n_grains, and the descent of the front (mean bottom y - a of the 10 lowest grains) from the
    first to the last snapshot, front_drop [m], over the time, front_speed [m/s]."""
    m = run.meta
    out = {
        "t_end": float(m.get("t", np.nan)),
        "wall_seconds": float(m.get("wall_seconds", np.nan)),
        "grain_steps_per_second": float(m.get("grain_steps_per_second", np.nan)),
        "n_grains": float(m.get("n_grains", np.nan)),
    }
    p = run.particles
    nt = int(p.sizes.get("time", 0))
    out["front_drop"] = out["front_speed"] = float("nan")
    out["max_speed"] = float("nan")
    if nt >= 1:
        r = np.asarray(p["radius"].values, np.float64)
        k = min(10, r.size)

        def front(i: int) -> float:
            b = np.asarray(p["y"].isel(time=i).values, np.float64) - r
            return float(np.mean(np.partition(b, k - 1)[:k]))

        t = np.asarray(p["time"].values, np.float64)
        if nt >= 2:
            drop = front(0) - front(nt - 1)
            out["front_drop"] = drop
            out["front_speed"] = drop / (t[-1] - t[0]) if t[-1] > t[0] else float("nan")
        vx = np.asarray(p["vx"].values, np.float64)
        vy = np.asarray(p["vy"].values, np.float64)
        out["max_speed"] = float(np.sqrt(vx**2 + vy**2).max())
    return out


def _analysis_up_to_date(run: Any) -> bool:
    cached = run.path / "analysis" / "summary.nc"
    if not cached.exists():
        return False
    files = (run.path / "meta.json", run.path / "particles.zarr")
    newest = max((f.stat().st_mtime for f in files if f.exists()), default=0.0)
    return cached.stat().st_mtime >= newest


def default_measures(run: Any, analyze: bool = True) -> dict[str, float]:
    """The summary measures of one finished run (an object from ``grainfall.open_run``).

    The basic measures (:func:`_basic_measures`) plus, with ``analyze``, every scalar of
    :func:`grainfall.analysis.ensemble.summarize` (e.g. ``interface_speed`` [m/s],
    ``max_speed`` [m/s], ``kmean_*`` [rad/m], mixing indices), from RUN/analysis when up to date,
    else computed by :func:`~grainfall.analysis.ensemble.analyze_run` and saved there. A failed
    analysis leaves the basic measures and puts its message under the key ``"_analysis_error"``
    (keys starting with ``_`` are not measures; it goes to members.csv as ``analysis_error``).

    This is the hook for other measures: pass ``measures=f`` to :meth:`Sweep.run` or
    :meth:`Sweep.summary`, with ``f(run) -> {name: float}`` a module-level function.
    """
    out: dict[str, Any] = _basic_measures(run)
    if not analyze:
        return out
    try:
        from grainfall.analysis.ensemble import analyze_run, load_results, save_results

        if _analysis_up_to_date(run):
            res = load_results(run.path / "analysis")
        else:
            res = analyze_run(run)
            save_results(res, run.analysis_dir)
        s = res["summary"]
        for v in s.data_vars:
            val = s[v].values
            if np.ndim(val) == 0 and np.issubdtype(np.asarray(val).dtype, np.number):
                out[str(v)] = float(val)
    except Exception as err:  # noqa: BLE001 - the basic measures remain
        out["_analysis_error"] = f"{type(err).__name__}: {err}"
    return out


@_in_task
def _measure_member(path: str, measures: Callable[[Any], dict[str, Any]] | None,
                    threads: Any) -> dict[str, Any]:  # fmt: skip
    """Status and measures of one member directory (never raises)."""
    from grainfall.io.rundir import open_run

    _set_numba_threads(_task_threads(threads))
    p = Path(path)
    meta = _read_meta(p)
    if meta is None:
        return {"_status": "missing"}
    status = str(meta.get("status", "?"))
    out: dict[str, Any] = {"_status": status}
    if status != "finished":
        return out
    try:
        out.update((measures or default_measures)(open_run(p)))
    except Exception as err:  # noqa: BLE001
        out["_analysis_error"] = f"{type(err).__name__}: {err}"
    return out


@_in_task
def _ensemble_point(paths: list[str], directory: str) -> str | None:
    """Full ensemble of the analysis results of one point's members into ``directory``."""
    from grainfall.analysis.ensemble import combine, load_results, save_results

    results = []
    for p in paths:
        d = Path(p) / "analysis"
        if (d / "summary.nc").exists():
            results.append(load_results(d))
    if not results:
        return None
    save_results(combine(results), directory)
    return directory


# =============================================================================================
# The sweep
# =============================================================================================
def _check_key(base: Config, key: str, where: str) -> None:
    """``key`` must name a field of the configuration."""
    if not isinstance(key, str) or not key:
        raise SweepError(f"{where}: keys must be dotted config keys, got {key!r}")
    node: Any = base
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = type(node).model_fields if hasattr(type(node), "model_fields") else None
        if fields is None or part not in fields:
            known = ", ".join(sorted(fields)) if fields else "(not a section)"
            raise SweepError(
                f"{where}.{key}: unknown config key {'.'.join(parts[: i + 1])!r} "
                f"(allowed here: {known})"
            )
        node = getattr(node, part)
    if hasattr(type(node), "model_fields"):
        raise SweepError(f"{where}.{key}: is a section, not a value; name one of its keys")
    if key == "run.seed":
        raise SweepError(f"{where}.{key}: set the seeds with the top-level `seeds` list")


class Sweep:
    """Seeds x parameter points of one base configuration, run on a Dask cluster.

    Parameters
    ----------
    base_cfg : the base configuration (e.g. ``grainfall.preset("air", **{"cell.scale": 0.1})``).
    seeds : ``run.seed`` of the members of each point (the paper averages three runs).
    grid : dotted config keys -> lists of values; the points are their cartesian product.
    points : explicit override tables ``{"dotted.key": value}``; with a ``grid`` too, every
        point is combined with every grid combination.
    until : simulated time of every member [s] (default ``base_cfg.time.until``).
    out : output root; member ``m`` is the run directory ``out / m.point / f"seed={m.seed}"``.
    name : a label of the sweep (default ``base_cfg.name``).

    Example
    -------
    >>> sw = Sweep(grainfall.preset("air", **{"cell.scale": 0.1}), seeds=[1, 2, 3],
    ...            grid={"friction.gamma_lambda": [0.03, 0.042, 0.07]}, until=0.3,
    ...            out="runs/gl")
    >>> result = sw.run()            # a LocalCluster sized to this machine
    >>> result.summary["interface_speed"]
    """

    def __init__(
        self,
        base_cfg: Config,
        seeds: Sequence[int] | int = (1,),
        grid: Mapping[str, Sequence[Any]] | None = None,
        points: Sequence[Mapping[str, Any]] | None = None,
        until: float | None = None,
        out: str | Path = "runs/sweep",
        name: str | None = None,
    ) -> None:
        if not isinstance(base_cfg, Config):
            raise SweepError(f"base: expected a grainfall Config, got {type(base_cfg).__name__}")
        self.base = base_cfg
        self.name = name or base_cfg.name
        self.seeds = self._check_seeds(seeds)
        self.grid = self._check_grid(grid or {})
        self.points = self._check_points(points or [])
        if until is None:
            until = base_cfg.time.until
        if isinstance(until, bool) or not isinstance(until, int | float) or not until > 0:
            raise SweepError(f"until: must be a positive time in s, got {until!r}")
        if not math.isfinite(float(until)):
            raise SweepError(f"until: must be finite, got {until!r}")
        self.until = float(until)
        self.out = Path(out)
        self._members = self._make_members()

    # validation --------------------------------------------------------------------------------
    @staticmethod
    def _check_seeds(seeds: Sequence[int] | int) -> list[int]:
        if isinstance(seeds, int) and not isinstance(seeds, bool):
            if seeds < 1:
                raise SweepError(f"seeds: a count must be >= 1, got {seeds}")
            return list(range(1, seeds + 1))
        if isinstance(seeds, str | bytes) or not isinstance(seeds, Sequence) or not seeds:
            raise SweepError(f"seeds: expected a non-empty list of integers, got {seeds!r}")
        out = []
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0:
                raise SweepError(f"seeds: each seed must be an integer >= 0, got {s!r}")
            out.append(int(s))
        if len(set(out)) != len(out):
            raise SweepError(f"seeds: duplicate seeds in {out}")
        return out

    def _check_grid(self, grid: Mapping[str, Sequence[Any]]) -> dict[str, list[Any]]:
        if not isinstance(grid, Mapping):
            raise SweepError(f"grid: expected a table of key = [values], got {grid!r}")
        out = {}
        for key, values in _flatten(grid).items():
            _check_key(self.base, key, "grid")
            if isinstance(values, str | bytes) or not isinstance(values, Sequence) or not values:
                raise SweepError(f"grid.{key}: expected a non-empty list of values, got {values!r}")
            vals = list(values)
            if len({json.dumps(v, default=str) for v in vals}) != len(vals):
                raise SweepError(f"grid.{key}: duplicate values in {vals}")
            out[key] = vals
        return out

    def _check_points(self, points: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
        if isinstance(points, Mapping) or not isinstance(points, Sequence):
            raise SweepError("points: expected a list of tables ([[points]] in TOML)")
        out = []
        for i, p in enumerate(points):
            if not isinstance(p, Mapping):
                raise SweepError(f"points[{i}]: expected a table of overrides, got {p!r}")
            flat = _flatten(p)
            for key in flat:
                _check_key(self.base, key, f"points[{i}]")
                if key in self.grid:
                    raise SweepError(f"points[{i}].{key}: also swept in [grid]; keep one")
            out.append(flat)
        return out

    def _make_members(self) -> list[Member]:
        keys = list(self.grid)
        combos = [dict(zip(keys, c, strict=True)) for c in itertools.product(*self.grid.values())]
        bases = self.points or [{}]
        members: list[Member] = []
        seen: dict[str, dict[str, Any]] = {}
        for p in bases:
            for c in combos:
                over = {**p, **c}
                point = member_point_name(over)
                if point in seen:
                    raise SweepError(
                        f"points: {over} and {seen[point]} give the same member directory "
                        f"{point!r}; make them differ"
                    )
                seen[point] = over
                for s in self.seeds:
                    members.append(Member(point, over, s, self.out / point / f"seed={s}"))
        return members

    # construction from TOML --------------------------------------------------------------------
    @classmethod
    def from_toml(cls, path: str | Path, out: str | Path | None = None) -> Sweep:
        """Read a SWEEP.toml (docs/sweep.md). Relative ``config`` and ``out`` paths are relative
        to the file's directory (so a re-run from anywhere finds the same members); ``out``
        overrides the file's ``out``."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise SweepError(f"sweep file {p} does not exist") from None
        except tomllib.TOMLDecodeError as err:
            raise SweepError(f"sweep file {p} is not valid TOML: {err}") from None
        return cls.from_dict(data, root=p.parent, out=out, source=str(p))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], root: str | Path = ".",
                  out: str | Path | None = None, source: str = "sweep") -> Sweep:  # fmt: skip
        """A sweep from the parsed TOML table (see :meth:`from_toml`)."""
        root = Path(root)
        unknown = set(data) - _TOP_KEYS
        if unknown:
            raise SweepError(
                f"{source}: unknown key(s) {', '.join(sorted(unknown))} "
                f"(allowed: {', '.join(sorted(_TOP_KEYS))})"
            )
        base = data.get("base")
        if not isinstance(base, Mapping):
            raise SweepError(f'{source}: [base] is missing; give preset = "air" or config = "..."')
        unknown = set(base) - _BASE_KEYS
        if unknown:
            raise SweepError(
                f"base: unknown key(s) {', '.join(sorted(unknown))} "
                f"(allowed: {', '.join(sorted(_BASE_KEYS))})"
            )
        if ("preset" in base) == ("config" in base):
            raise SweepError('base: give exactly one of preset = "air" and config = "path.toml"')
        if "preset" in base:
            if not isinstance(base["preset"], str):
                raise SweepError(f"base.preset: expected a preset name, got {base['preset']!r}")
            cfg = preset(base["preset"])
        else:
            if not isinstance(base["config"], str):
                raise SweepError(f"base.config: expected a path, got {base['config']!r}")
            cpath = Path(base["config"])
            cfg = load_config(cpath if cpath.is_absolute() else root / cpath)
        sets = base.get("set", {})
        if not isinstance(sets, Mapping):
            raise SweepError("base.set: expected a table of dotted-key overrides")
        if sets:
            flat = _flatten(sets)
            for key in flat:
                _check_key(cfg, key, "base.set")
            try:
                cfg = cfg.with_overrides(flat)
            except ConfigError as err:
                raise SweepError(f"base.set: {err}") from None
        o = out if out is not None else data.get("out")
        if o is None:
            raise SweepError(f'{source}: out is missing; give the output root, e.g. out = "runs/s"')
        if not isinstance(o, str | Path):
            raise SweepError(f"out: expected a path, got {o!r}")
        o = Path(o)
        if not o.is_absolute() and out is None:
            o = Path(os.path.normpath(root / o))
        name = data.get("name")
        if name is not None and not isinstance(name, str):
            raise SweepError(f"name: expected a string, got {name!r}")
        grid = data.get("grid", {})
        if not isinstance(grid, Mapping):
            raise SweepError("grid: expected a table ([grid] in TOML)")
        points = data.get("points", [])
        return cls(cfg, seeds=data.get("seeds", [1]), grid=grid, points=points,
                   until=data.get("until"), out=o, name=name)  # fmt: skip

    # members -----------------------------------------------------------------------------------
    def members(self) -> list[Member]:
        """Every member, points in order (points x grid), seeds innermost."""
        return list(self._members)

    def point_names(self) -> list[str]:
        """The parameter points' directory names, in order."""
        return list(dict.fromkeys(m.point for m in self._members))

    def varied_keys(self) -> list[str]:
        """The config keys that vary between points (points' keys, then the grid's)."""
        keys: dict[str, None] = {}
        for m in self._members:
            keys.update(dict.fromkeys(m.overrides))
        return list(keys)

    def member_config(self, member: Member, threads: int | None = None) -> Config:
        """The resolved configuration of ``member`` (raises :class:`ConfigError` for a bad
        override value)."""
        return _member_config(self.base, member.all_overrides(), self.until, threads)

    def plan(self) -> list[dict[str, Any]]:
        """What a run would do per member: ``name``, ``path``, ``state`` (new, finished, resume,
        restart, invalid) and ``detail`` (why). Reads the member directories; runs nothing."""
        rows = []
        for m in self._members:
            try:
                cfg = self.member_config(m)
                state, detail = member_state(m.path, self.until)
                if state != "new":
                    _check_existing(m.path, cfg)
            except ConfigError as err:
                state, detail = "invalid", str(err).replace("\n", " ")
            rows.append({"name": m.name, "path": str(m.path), "state": state, "detail": detail})
        return rows

    # running -----------------------------------------------------------------------------------
    def run(
        self,
        client: Client | None = None,
        scheduler: str | None = None,
        workers: int | None = None,
        threads_per_worker: int | None = None,
        *,
        summarize: bool = True,
        progress: bool = True,
        cluster_kwargs: Mapping[str, Any] | None = None,
        measures: Callable[[Any], dict[str, Any]] | None = None,
    ) -> SweepResult:
        """Run every member (skipping finished ones, resuming unfinished ones) on Dask.

        client : an existing :class:`distributed.Client` to use (not closed here).
        scheduler : address of a running scheduler, ``"tcp://HOST:8786"``.
        workers, threads_per_worker : local cluster size: worker processes, each running one
            member at a time with this many Numba threads (default from the machine,
            :func:`choose_layout`). On an existing cluster ``threads_per_worker`` sets the Numba
            threads per member (default: the host's cores / the Dask threads on the host).
        summarize : make the summary table afterwards (:meth:`summary`).
        progress : print the dashboard address and a bar over members (stderr).
        cluster_kwargs : extra arguments of :class:`distributed.LocalCluster`.
        measures : measures of one run for the summary (default :func:`default_measures`).
        """
        from distributed import as_completed

        t0 = _time.monotonic()
        echo = _echo if progress else _quiet
        members = self.members()
        local = client is None and not scheduler
        w, t = choose_layout(len(members), workers, threads_per_worker)
        self.out.mkdir(parents=True, exist_ok=True)
        results: dict[str, MemberResult] = {}
        with _cluster(client, scheduler, w, t, cluster_kwargs, echo) as c:
            echo(f"Dask dashboard: {_dashboard(c)}")
            threads: Any = t if local else _worker_threads(c, threads_per_worker)
            futures = {}
            for m in members:
                task = _MemberTask(m.name, m.point, m.seed, str(m.path), self.base,
                                   m.all_overrides(), self.until, threads)  # fmt: skip
                key = f"member-{m.name}-{uuid.uuid4().hex[:8]}"
                futures[c.submit(_run_member, task, key=key, pure=False)] = m
            bar = _bar(len(members), progress, "members")
            try:
                for fut in as_completed(list(futures)):
                    m = futures[fut]
                    try:
                        r = fut.result()
                    except Exception as err:  # noqa: BLE001 - e.g. KilledWorker
                        r = MemberResult(m.name, m.point, m.seed, str(m.path), "failed",
                                         error=f"{type(err).__name__}: {err}")  # fmt: skip
                    results[m.name] = r
                    if bar is not None:
                        if not r.ok:
                            bar.write(f"member {r.name} failed: {r.error}")
                        cnt = _counts(results.values())
                        bar.set_postfix_str(", ".join(f"{n} {k}" for k, n in cnt.items()))
                        bar.update(1)
                    fut.release()
            except KeyboardInterrupt:
                for f in futures:
                    f.cancel()
                self._write_record(results, members, interrupted=True)
                _echo("interrupted: finished members are kept; run the sweep again to resume")
                raise
            finally:
                if bar is not None:
                    bar.close()
            ordered = [results[m.name] for m in members]
            res = SweepResult(ordered, self.out)
            res.files.append(self._write_record(results, members))
            if summarize:
                try:
                    res.summary = self.summary(client=c, measures=measures, threads=threads,
                                               progress=progress)  # fmt: skip
                    res.files.extend(self._summary_files())
                except Exception as err:  # noqa: BLE001 - the runs are done; report
                    res.summary_error = f"{type(err).__name__}: {err}"
                    echo(f"summary failed: {res.summary_error}")
        res.wall_seconds = _time.monotonic() - t0
        return res

    def _write_record(self, results: Mapping[str, MemberResult], members: Sequence[Member],
                      interrupted: bool = False) -> Path:  # fmt: skip
        """OUT/sweep.json: the sweep's definition and each member's last outcome."""
        rec = {
            "name": self.name,
            "until": self.until,
            "seeds": self.seeds,
            "grid": self.grid,
            "points": self.points,
            "interrupted": interrupted,
            "members": [
                asdict(results[m.name]) if m.name in results
                else {"name": m.name, "path": str(m.path), "status": "not run"}
                for m in members
            ],
        }  # fmt: skip
        path = self.out / "sweep.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(rec, indent=2, default=str))
        os.replace(tmp, path)
        return path

    def _summary_files(self) -> list[Path]:
        names = ("summary.nc", "summary.csv", "members.csv")
        return [self.out / n for n in names if (self.out / n).exists()]

    # summary -----------------------------------------------------------------------------------
    def summary(
        self,
        client: Client | None = None,
        measures: Callable[[Any], dict[str, Any]] | None = None,
        *,
        ensembles: bool = True,
        write: bool = True,
        threads: Any = None,
        progress: bool = False,
    ) -> xr.Dataset:
        """The summary table: per parameter point, the mean over its finished members of every
        measure, with ``<m>_std`` (sample std over seeds, ddof = 1: the error bars) and
        ``<m>_sem`` (std / sqrt(n)), ``n_members``, and the varied keys as coordinates.

        client : analyse the members on this cluster (default: here, one after the other).
        measures : ``f(run) -> {name: float}`` (default :func:`default_measures`; must be a
            module-level function to be sent to a cluster).
        ensembles : also write each point's full analysis ensemble to OUT/ensembles/<point>/.
        write : write OUT/summary.nc, OUT/summary.csv and OUT/members.csv.
        threads : Numba threads of the analysis tasks (as in :meth:`run`; default unchanged).
        progress : a bar over the analysed members (with a client).

        Members that did not finish are listed in members.csv with their status and left out of
        the means.
        """
        members = self.members()
        ens_error = ""
        if client is not None:
            from distributed import as_completed

            futs = [
                client.submit(_measure_member, str(m.path), measures, threads, pure=False)
                for m in members
            ]
            bar = _bar(len(futs), progress, "analysed")
            for _ in as_completed(futs):
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.close()
            rows = client.gather(futs)
        else:
            rows = [_measure_member(str(m.path), measures, None) for m in members]
        if ensembles and measures is None:
            by_point: dict[str, list[str]] = {}
            for m, r in zip(members, rows, strict=True):
                if r.get("_status") == "finished":
                    by_point.setdefault(m.point, []).append(str(m.path))
            jobs = [(paths, str(self.out / "ensembles" / point))
                    for point, paths in by_point.items()]  # fmt: skip
            try:
                if client is not None:
                    client.gather([client.submit(_ensemble_point, p, d, pure=False)
                                   for p, d in jobs])  # fmt: skip
                else:
                    for p, d in jobs:
                        _ensemble_point(p, d)
            except Exception as err:  # noqa: BLE001 - the table is still made; say why not
                ens_error = f"{type(err).__name__}: {err}"
        ds, table = self._tables(members, rows)
        if ens_error:
            ds.attrs["ensembles_error"] = ens_error
        if write:
            self.out.mkdir(parents=True, exist_ok=True)
            _write_netcdf(ds, self.out / "summary.nc")
            ds_csv = ds.to_dataframe()
            ds_csv.to_csv(self.out / "summary.csv")
            table.to_csv(self.out / "members.csv", index=False)
        return ds

    def _tables(self, members: Sequence[Member], rows: Sequence[Mapping[str, Any]]) -> Any:
        import pandas as pd
        import xarray as xr

        keys = self.varied_keys()
        names = sorted({k for r in rows for k, v in r.items()
                        if not k.startswith("_") and isinstance(v, int | float)})  # fmt: skip
        recs = []
        for m, r in zip(members, rows, strict=True):
            rec: dict[str, Any] = {"member": m.name, "point": m.point, "seed": m.seed}
            rec.update({k: m.overrides.get(k) for k in keys})
            rec["status"] = r.get("_status", "?")
            rec["analysis_error"] = r.get("_analysis_error", "")
            rec.update({n: float(r.get(n, np.nan)) for n in names})
            recs.append(rec)
        table = pd.DataFrame.from_records(recs)
        points = self.point_names()
        data: dict[str, Any] = {}
        n_members = np.zeros(len(points), np.int64)
        for n in names:
            mean = np.full(len(points), np.nan)
            std = np.full(len(points), np.nan)
            sem = np.full(len(points), np.nan)
            for i, pt in enumerate(points):
                sel = table[(table["point"] == pt) & (table["status"] == "finished")]
                n_members[i] = len(sel)
                v = sel[n].to_numpy(np.float64)
                v = v[np.isfinite(v)]
                if v.size:
                    mean[i] = v.mean()
                    if v.size > 1:
                        std[i] = v.std(ddof=1)
                        sem[i] = std[i] / math.sqrt(v.size)
            u = MEASURE_UNITS.get(n, "")
            data[n] = ("point", mean, {"units": u, "long_name": f"{n}, mean over seeds"})
            data[f"{n}_std"] = ("point", std, {"units": u, "long_name": f"{n}, std over seeds"})
            data[f"{n}_sem"] = ("point", sem, {"units": u, "long_name": f"{n}, std / sqrt(n)"})
        data["n_members"] = (
            "point",
            n_members,
            {"units": "1", "long_name": "finished members (seeds)"},
        )
        coords: dict[str, Any] = {"point": ("point", np.array(points, dtype=object))}
        first = {m.point: m for m in members}
        for k in keys:
            vals = [first[pt].overrides.get(k) for pt in points]
            coords[k] = ("point", _column(vals), {"long_name": f"config key {k}"})
        ds = xr.Dataset(data, coords=coords)
        ds.attrs.update(
            sweep=self.name,
            seeds=json.dumps(self.seeds),
            until=self.until,
            out=str(self.out),
            error="_std: sample std over seeds (ddof=1), the error bars; _sem = std/sqrt(n)",
            source="grainfall sweep (Niebling et al., PRE 82, 011301, 2010)",
        )
        return ds, table


def _column(vals: Sequence[Any]) -> np.ndarray:
    """A coordinate column: numeric if every value is a number (None -> NaN), else strings."""
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        return np.asarray(vals, np.float64 if any(isinstance(v, float) for v in vals) else np.int64)
    return np.array(["" if v is None else _fmt_value(v) for v in vals], dtype=object)


def _write_netcdf(ds: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)


def _counts(results: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        out[r.status] = out.get(r.status, 0) + 1
    return out


def _echo(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _quiet(msg: str) -> None:
    return None


def _bar(total: int, show: bool, unit: str) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, dynamic_ncols=True, file=sys.stderr)


# =============================================================================================
# CIV over a cluster
# =============================================================================================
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


@_in_task
def _civ_task(pairs: list[tuple[int, int]], frames: dict[int, Any], pixel_size: float,
              fps: float, t0: float, grid_stride: int, options: dict[str, Any],
              pair_dir: str | None, signature: str, threads: Any) -> list[tuple]:  # fmt: skip
    """CIV of some frame pairs on a worker: ``[(pair, dataset | path | None, error | None)]``.

    ``frames`` maps a frame index to its array or to ``(path, index, gray)`` to read here."""
    import xarray as xr

    from grainfall.analysis.civ import civ_pair

    _set_numba_threads(_task_threads(threads))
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
    thr: Any = threads if threads else _worker_threads(client, None)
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
    bar = _bar(len(plist), progress, "pairs")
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
        _write_netcdf(result, Path(out) / "civ.nc")
    return result
