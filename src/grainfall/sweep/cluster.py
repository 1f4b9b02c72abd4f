"""The Dask side of a sweep (docs/sweep.md): the layout of a local cluster, the cluster itself,
Numba threads per task, the task wrapper and the progress output.

Threads are set through :mod:`grainfall.parallel` only.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

from grainfall.parallel import available_cores

if TYPE_CHECKING:  # pragma: no cover
    from distributed import Client

__all__ = [
    "choose_layout",
    "local_cluster",
    "worker_threads",
    "task_threads",
    "in_task",
    "progress_bar",
    "dashboard",
    "count_status",
    "echo",
    "quiet",
]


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
    c = max(1, cores or available_cores())
    n = max(1, n_members)
    if workers and threads_per_worker:
        return int(workers), int(threads_per_worker)
    if threads_per_worker:
        return max(1, min(n, c // int(threads_per_worker))), int(threads_per_worker)
    if workers:
        return int(workers), max(1, c // int(workers))
    w = max(1, min(n, c))
    return w, max(1, c // w)


def worker_threads(client: Client, threads: int | None) -> dict[str, int]:
    """Numba threads for a task on each worker of an existing cluster: ``threads`` if given,
    else the host's cores divided by all Dask threads on that host (no oversubscription).

    Returns ``{worker address: threads}``.
    """
    try:
        info = client.scheduler_info(n_workers=-1)["workers"]
    except TypeError:  # older distributed
        info = client.scheduler_info()["workers"]
    if threads:
        return {addr: int(threads) for addr in info}
    cores = client.run(available_cores)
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


def task_threads(threads: int | Mapping[str, int] | None) -> int | None:
    """Numba threads for the task running now: ``threads`` itself if an int or None, else looked
    up by the worker's address in the map of :func:`worker_threads` (a worker not in it gets its
    host's cores / its Dask threads). None when not on a worker."""
    if threads is None or isinstance(threads, int):
        return threads
    try:
        from distributed import get_worker

        w = get_worker()
        if w.address in threads:
            return int(threads[w.address])
        return max(1, available_cores() // max(1, int(w.state.nthreads)))
    except Exception:  # noqa: BLE001 - not on a worker
        return None


@contextlib.contextmanager
def local_cluster(
    client: Client | None,
    scheduler: str | None,
    workers: int,
    threads: int,
    cluster_kwargs: Mapping[str, Any] | None = None,
    echo: Callable[[str], None] | None = None,
) -> Iterator[Client]:
    """The client to use: the one given (left open), one connected to ``scheduler``
    (``"tcp://HOST:8786"``), or a new :class:`distributed.LocalCluster` of ``workers`` processes
    with ``threads`` Numba threads each (closed at the end). ``echo`` reports the layout.

    The workers of a new local cluster run without Dask's statistical profiler
    (``distributed.worker.profile.enabled``): it samples the running member's stack every 10 ms
    and keeps a call tree for every second of the last 1,000 s, and a worker's memory grew by
    1.3 MB a member of a tiny sweep (members of 11 s; benchmarks/soak_memory.py), up to some
    120 MB a worker at that rate. The dashboard's profile page stays empty; a cluster of one's
    own (``client``, ``scheduler``) keeps its settings."""
    if client is not None:
        yield client
        return
    import dask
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
    with dask.config.set({"distributed.worker.profile.enabled": False}):  # the workers' config
        cluster = LocalCluster(**kw)
    c = Client(cluster)
    (echo or quiet)(f"local Dask cluster: {workers} workers x {threads} Numba threads")
    try:
        yield c
    finally:
        c.close()
        cluster.close()


def dashboard(client: Client) -> str:
    """The address of the cluster's dashboard (or why there is none)."""
    link = getattr(client, "dashboard_link", None)
    if importlib.util.find_spec("bokeh") is None:
        return f"{link} (needs `pip install bokeh` to serve)" if link else "unavailable"
    return str(link) if link else "unavailable"


def in_task(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run a task body with dask's synchronous scheduler: the run directories open as lazy
    (dask-backed) xarray datasets, and on a worker these would otherwise be computed as many tiny
    tasks of the distributed cluster itself (slow)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        import dask

        with dask.config.set(scheduler="synchronous"):
            return fn(*args, **kwargs)

    return wrapper


def progress_bar(total: int, show: bool, unit: str) -> Any:
    """A tqdm bar on stderr over ``total`` items of ``unit``; None when not ``show``."""
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, dynamic_ncols=True, file=sys.stderr)


def count_status(results: Iterable[Any]) -> dict[str, int]:
    """Number of results per ``.status``."""
    out: dict[str, int] = {}
    for r in results:
        out[r.status] = out.get(r.status, 0) + 1
    return out


def echo(msg: str) -> None:
    """Print a progress message on stderr."""
    print(msg, file=sys.stderr, flush=True)


def quiet(msg: str) -> None:
    """Print nothing (the ``echo`` of a silent sweep)."""
    return None
