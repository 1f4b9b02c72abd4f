"""A small parameter sweep on a local Dask cluster: two plate-friction values, one seed each.

The paper tunes the plate friction coefficient gamma*lambda (Eq. 30: the friction of the grains
on the glass plates, proportional to the in-plane stress) by comparing the simulated interface
speed with the experiments, averaging three runs per value (Niebling et al., PRE 82, 011301,
2010, Sec. III). :class:`grainfall.sweep.Sweep` does such a study: every (parameter point, seed)
pair is a *member*, a normal run directory ``OUT/<point>/seed=<seed>``, run as a task on a
:class:`dask.distributed.LocalCluster`; afterwards every member is analysed and the measures are
averaged over the seeds of each point (mean, ``_std`` = sample standard deviation over the seeds,
the error bars; NaN here with one seed).

Here: a tiny air cell (``cell.scale`` 0.04: 2 mm x 3.2 mm, about 260 grains), gamma*lambda in
{0.03, 0.07}, seed 1, 10 ms of simulated time, two worker processes with one Numba thread each.
At this size and after 10 ms the two points hardly differ (the friction matters once the packing
is held by the plates, over tenths of a second): this shows the mechanics, not the physics.
The same sweep as a file is ``examples/sweep_gamma_lambda.toml`` (``grainfall sweep FILE``).
Running the script again skips the finished members (and resumes unfinished ones).

    python examples/small_sweep.py [--out DIR]

Members and the tables (summary.nc, summary.csv, members.csv, sweep.json) go to DIR/sweep
(default: a new temporary directory, or the environment variable ``GRAINFALL_EXAMPLES_OUT``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from grainfall.sweep import MEASURE_UNITS, Sweep

# The sweep as the parsed TOML table of docs/sweep.md (Sweep.from_toml reads the same from a file).
SPEC = {
    "name": "gamma_lambda_tiny",
    "seeds": [1],
    "until": 0.01,  # simulated time of every member [s]
    "base": {
        "preset": "air",
        "set": {  # dotted overrides of the preset
            "cell.scale": 0.04,
            "output.snapshot_interval": 2e-3,  # [s]
            "deposition.settle_velocity": 1e-3,  # [m/s]: a quicker, slightly looser packing
        },
    },
    "grid": {"friction.gamma_lambda": [0.03, 0.07]},  # [-], Eq. (30)
}
#: the measures printed (all are in the table; see grainfall.sweep.summary.default_measures)
SHOWN = ("front_drop", "front_speed", "max_speed", "p99_speed", "kmean_uy")


def out_dir(description: str) -> Path:
    """The output directory: --out, else $GRAINFALL_EXAMPLES_OUT, else a new temporary one."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", type=Path, default=os.environ.get("GRAINFALL_EXAMPLES_OUT"))
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="grainfall-example-"))
    out.mkdir(parents=True, exist_ok=True)
    return out


def main() -> None:
    out = out_dir(__doc__.splitlines()[0])
    sweep = Sweep.from_dict(SPEC, out=out / "sweep")
    for row in sweep.plan():  # what a run would do, member by member (reads, runs nothing)
        print(f"member {row['name']}: {row['state']}")
    # Two worker processes, one member at a time each, one Numba thread per member.
    result = sweep.run(workers=2, threads_per_worker=1, progress=False)
    print(result)  # member, status, simulated time, wall time
    if not result.ok or result.summary is None:
        raise SystemExit(f"the sweep did not finish: {result.summary_error or result.failed}")

    s = result.summary  # xarray Dataset, one row per point; the varied key is a coordinate
    key = "friction.gamma_lambda"
    print("summary (mean over the seeds of each point):")
    print(f"  {'gamma*lambda':>12s}" + "".join(f"  {m:>14s}" for m in SHOWN))
    print(f"  {'[-]':>12s}" + "".join(f"  {'[' + MEASURE_UNITS.get(m, '-') + ']':>14s}"
                                      for m in SHOWN))  # fmt: skip
    for i in range(s.sizes["point"]):
        row = s.isel(point=i)
        vals = "".join(f"  {float(row[m]):14.4g}" if m in row else f"  {'-':>14s}" for m in SHOWN)
        print(f"  {float(row[key]):12.3g}{vals}")
    print(f"n_members per point: {np.asarray(s['n_members'].values).tolist()}")
    print(f"tables: {', '.join(p.name for p in result.files)} in {sweep.out}")


if __name__ == "__main__":
    main()
