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
pairs as tasks (:func:`grainfall.civ.civ_pair`).

SI units everywhere: ``until`` [s], lengths [m], speeds [m/s].

Modules: :mod:`~grainfall.sweep.spec` (the SWEEP.toml model and its checks),
:mod:`~grainfall.sweep.cluster` (layout, cluster, threads, task wrapper, progress),
:mod:`~grainfall.sweep.member` (members, their state, running one),
:mod:`~grainfall.sweep.summary` (measures and the summary tables),
:mod:`~grainfall.sweep.runner` (:class:`Sweep`, :class:`SweepResult`),
:mod:`~grainfall.sweep.civ` (CIV on a cluster).
"""

from grainfall.sweep.civ import civ_on_cluster  # noqa: E402, I001 - last: it uses the above
from grainfall.sweep.cluster import choose_layout
from grainfall.sweep.member import (
    VOLATILE_KEYS,
    Member,
    MemberResult,
    member_point_name,
    member_state,
)
from grainfall.sweep.runner import Sweep, SweepResult
from grainfall.sweep.spec import SweepError, SweepSpec
from grainfall.sweep.summary import MEASURE_UNITS, default_measures

__all__ = [
    "Sweep",
    "SweepError",
    "SweepSpec",
    "Member",
    "MemberResult",
    "SweepResult",
    "member_point_name",
    "member_state",
    "choose_layout",
    "default_measures",
    "civ_on_cluster",
    "MEASURE_UNITS",
    "VOLATILE_KEYS",
]
