"""Flat memory (issue 24): the resident size of a process writing snapshots stops growing with
their number, and a sweep's workers do not keep a profile of every member.

The snapshot test writes, in a fresh Python process, 100 particle snapshots of 2,300 grains (the
water cell at scale 0.12 of the issue) to a run directory with :class:`RunWriter`, the stores'
metadata consolidated every 5 snapshots as a run does with its checkpoints, then 200 more, and
measures the resident size (RSS) before and after those 200. The data change their
compressibility from snapshot to snapshot, as a falling packing's do.

The bound, :data:`BOUND`: on the 2-core development machine under load, 200 snapshots grew the
RSS by 1.21-1.24 MB when zarr's I/O thread and its six worker threads did the writes (each
thread's malloc arena growing; the code before issue 24), and by 0.21-0.22 MB with the writes in
the writer's thread (after the first 100 snapshots the growth is ~0.05 KB a snapshot: over
1,000 more snapshots, 57 KB). 0.5 MB lies between the two by a factor of about 2.4 either way
(2.5 KB a snapshot, against the issue's 30 KB).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: Largest growth of the RSS over the 200 measured snapshots [bytes] (see the module's text).
BOUND = 500_000

SNAPSHOTS = r"""
import gc, json, sys
import numpy as np
import psutil
import grainfall
from grainfall.io.rundir import RunWriter

n, warm, measured = 2300, 100, 200
w = RunWriter(sys.argv[1], grainfall.preset("water"))
rng = np.random.default_rng(24)
static = {"radius": np.full(n, 7e-5), "layer": np.zeros(n, np.int16),
          "tracer": np.zeros(n, bool)}

def snapshot(k):
    q = 2.0 ** int(rng.integers(4, 24))  # from 4 to 23 bits: the compressed size varies
    data = {name: np.round(rng.standard_normal(n) * q) / q for name in ("x", "y", "vx", "vy")}
    w.write_particles(k * 1e-3, data, static)
    if k % 5 == 0:
        w.consolidate()

for k in range(warm):
    snapshot(k)
gc.collect()
before = psutil.Process().memory_info().rss
for k in range(warm, warm + measured):
    snapshot(k)
gc.collect()
after = psutil.Process().memory_info().rss
w.release()
print(json.dumps({"growth": after - before, "snapshots": int(w.meta["snapshots"])}))
"""


@pytest.mark.timeout(300)
def test_200_snapshots_grow_the_resident_size_by_less_than_the_bound(tmp_path):
    pytest.importorskip("psutil")
    r = subprocess.run([sys.executable, "-c", SNAPSHOTS, str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=240)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["snapshots"] == 300
    assert res["growth"] < BOUND, (
        f"200 snapshots grew the resident size by {res['growth'] / 1e6:.2f} MB "
        f"({res['growth'] / 200 / 1e3:.1f} KB a snapshot; bound {BOUND / 1e6:.2f} MB)"
    )


@pytest.mark.timeout(300)
def test_a_sweeps_local_cluster_runs_its_workers_without_the_profiler():
    """Dask's worker profiler kept a call tree for every second of the members' stacks over the
    last 1,000 s: 1.3 MB a member of a tiny sweep (benchmarks/soak_memory.py)."""
    pytest.importorskip("distributed")
    import dask

    from grainfall.sweep.cluster import local_cluster

    def profiler_on() -> bool:
        import dask

        return bool(dask.config.get("distributed.worker.profile.enabled"))

    with local_cluster(None, None, 1, 1) as client:
        assert list(client.run(profiler_on).values()) == [False]
    assert dask.config.get("distributed.worker.profile.enabled")  # this process: unchanged
