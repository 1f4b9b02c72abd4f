"""The reproduction study: the paper's two cases at several scales and seeds on the sweep runner.

``run_study(out, scales, seeds)`` runs, for each case (``air``, ``water``), a :class:`Sweep` of the
case's preset over ``cell.scale`` and the seeds, all on one Dask cluster (a local one, or
``scheduler="tcp://HOST:8786"``), each member a run directory
``OUT/<case>/cell.scale=<s>/seed=<k>``. Durations follow the cell
(:func:`scaled_durations`): a member stops at the detected end of the fall (``stop.at_rest``,
:class:`grainfall.callbacks.FallEvents`) or at the preset's duration scaled with the cell, and
writes a fixed number of snapshots over that duration. After the runs every member is analysed
on the cluster (RUN/analysis, reused when current) and ``OUT/study.json`` lists the members, their
status, wall time, end and events. Killed, the study resumes like a sweep: finished members are
skipped, unfinished ones continue from their checkpoints.

SI units: durations [s], wall times [s].
"""

from __future__ import annotations

import json
import math
import threading
import time as _time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from grainfall.config import Config, ConfigError, preset
from grainfall.io.rundir import write_json_atomic
from grainfall.stopsignal import STOP_REQUEST, StopSignal
from grainfall.sweep.cluster import choose_layout, echo, local_cluster, progress_bar, quiet
from grainfall.sweep.member import read_meta
from grainfall.sweep.runner import Sweep
from grainfall.sweep.summary import measure_member

__all__ = [
    "CASES",
    "SNAPSHOTS_PER_RUN",
    "DURATION_MARGIN",
    "scaled_durations",
    "run_study",
    "plan_study",
    "write_study",
    "add_member",
]

#: the paper's two cases (presets)
CASES = ("air", "water")
#: snapshots over a member's longest duration (the analysis' maps, histograms and spectra need
#: a few dozen; the front dynamics before the first impact need ~10 of them)
SNAPSHOTS_PER_RUN = 60
#: the scaled duration is this much longer than the preset's scaled one (the fall may end later
#: in a small cell; it stops at the end of the fall anyway)
DURATION_MARGIN = 1.25
#: exponent of the duration with the cell size: a free fall in gas, t ~ sqrt(H / g); the
#: terminal-velocity fall in a liquid, t ~ H / u_t
DURATION_EXPONENT = {"gas": 0.5, "liquid": 1.0, "none": 0.5}
#: the paper's cell height H at scale 1 [m], the length the presets' durations belong to
PAPER_HEIGHT = 0.08


def length_ratio(cfg: Config) -> float:
    """The member's cell height over the paper's, ``cell.scale x cell.height / 0.08 m`` [-]: the
    factor the preset's duration is scaled by (``cell.scale`` itself when the height is the
    paper's; a reduced height at the paper's width, ``--set cell.height=0.02``, shortens the fall
    as a smaller cell would)."""
    return cfg.cell.scale * cfg.cell.height / PAPER_HEIGHT


def scaled_durations(cfg: Config) -> Config:
    """The member configuration of the study: ``time.until`` = the preset's duration x
    :func:`length_ratio` ** e x :data:`DURATION_MARGIN` (e = 1/2 in gas, 1 in a liquid), a
    snapshot every ``until`` / :data:`SNAPSHOTS_PER_RUN` (at least two camera-pair intervals),
    and the stop at the end of the fall (``stop.at_rest``)."""
    s = length_ratio(cfg)
    until = cfg.time.until * s ** DURATION_EXPONENT[cfg.fluid.model] * DURATION_MARGIN
    snap = until / SNAPSHOTS_PER_RUN
    pair = cfg.output.pair_interval
    if pair is not None:
        snap = max(snap, 2.0 * pair)
    return cfg.with_overrides(
        {"time.until": until, "output.snapshot_interval": snap, "stop.at_rest": True}
    )


def _case_config(case: str, overrides: Mapping[str, Any] | None = None) -> Config:
    """The case's preset with the study's overrides (``reproduce --set``)."""
    cfg = preset(case)
    return cfg.with_overrides(dict(overrides)) if overrides else cfg


def _case_sweep(case: str, scales: Sequence[float], seeds: Sequence[int], out: Path,
                until: float | None,
                overrides: Mapping[str, Any] | None = None) -> Sweep:  # fmt: skip
    base = _case_config(case, overrides)
    return Sweep(base, seeds=list(seeds), points=[{"cell.scale": float(s)} for s in scales],
                 until=until, out=out / case, name=case, adjust=scaled_durations,
                 record=_record_name(scales))  # fmt: skip


def _record_name(scales: Sequence[float]) -> str:
    """The sweep record of a case's scales: the scales of one case share its directory and run at
    once, so each writes its own file (``sweep_scale=0.25.json``)."""
    return "sweep_scale=" + "_".join(f"{float(s):g}" for s in scales) + ".json"


def _cost(case: str, scale: float, overrides: Mapping[str, Any] | None = None) -> float:
    """Relative cost of a member: grains (~ the cell's area) x duration (the preset's, scaled
    with the height as in :func:`scaled_durations`)."""
    cfg = _case_config(case, overrides).with_overrides({"cell.scale": float(scale)})
    area = cfg.cell.width * cfg.cell.height * cfg.cell.scale**2
    return area * cfg.time.until * length_ratio(cfg) ** DURATION_EXPONENT[cfg.fluid.model]


def _seed_list(n: int | Sequence[int]) -> list[int]:
    return list(range(1, int(n) + 1)) if isinstance(n, int) else [int(k) for k in n]


#: meta.json entries copied into a member's record of study.json
_META_KEYS = ("stop_reason", "event_first_impact", "event_end_of_fall", "n_grains",
              "wall_seconds", "wall_seconds_total", "deposition_wall_seconds")  # fmt: skip


def _record(case: str, scale: float, seed: int, path: str, until: float,
            meta: Mapping[str, Any], t_end: Any) -> dict[str, Any]:  # fmt: skip
    """A member's record of study.json."""
    rec = {"case": case, "scale": float(scale), "seed": int(seed), "path": path,
           "status": meta.get("status", "missing"), "until": until, "t_end": t_end}  # fmt: skip
    rec.update({k: meta.get(k) for k in _META_KEYS})
    return rec


def _member_record(out: Path, case: str, sweep: Sweep, m: Any) -> dict[str, Any]:
    meta = read_meta(m.path) or {}
    return _record(case, m.overrides["cell.scale"], m.seed, str(Path(m.path).relative_to(out)),
                   sweep.member_until(m), meta, meta.get("t"))  # fmt: skip


def run_study(
    out: str | Path,
    scales: Sequence[float],
    seeds: Sequence[int] | int = 3,
    cases: Sequence[str] = CASES,
    until: Mapping[str, float | None] | None = None,
    *,
    seeds_at: Mapping[float, int] | None = None,
    overrides: Mapping[str, Any] | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    threads_per_worker: int | None = None,
    analyse: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or resume) the study into ``out`` and analyse its members; returns study.json's
    content.

    scales : ``cell.scale`` values (1 = the paper's 5 x 8 cm cell).
    seeds : seeds per case and scale (an int n: seeds 1..n).
    seeds_at : other seed counts for some scales, e.g. ``{0.5: 1}`` (the large cells once).
    overrides : dotted config keys set in every member, e.g. ``{"cell.width": 0.05,
        "cell.height": 0.02}`` with scale 1 (the paper's width, a reduced height); recorded in
        study.json (``set``), and a study directory made with other overrides is refused.
    cases : presets (default both of the paper's).
    until : per case, a fixed simulated time [s] instead of the scaled duration.
    scheduler, workers, threads_per_worker : the cluster, as in :meth:`Sweep.run`.
    analyse : analyse every finished member (on the cluster).
    """
    out = Path(out)
    sweeps, head = plan_study(out, scales, seeds, cases, until, seeds_at, overrides)
    say = echo if progress else quiet
    out.mkdir(parents=True, exist_ok=True)
    wall0 = _time.monotonic()
    base_total = float(_read_study(out / "study.json").get("wall_seconds_total") or 0.0)

    lock = threading.Lock()

    def record() -> dict[str, Any]:
        """study.json now: after the plan, after each sweep and at the end (so a killed study
        leaves its record; the wall time of earlier sessions adds up). The sweeps' threads call
        it as each finishes: one at a time, so that a later record is never overwritten by an
        earlier one."""
        with lock:
            wall = _time.monotonic() - wall0
            return write_study(out, sweeps, {**head, "wall_seconds": wall,
                                             "wall_seconds_total": base_total + wall})  # fmt: skip

    record()
    n_members = sum(len(sw.members()) for _, sw in sweeps)
    w, t = choose_layout(n_members, workers, threads_per_worker)
    results: list[Any] = []
    with local_cluster(None, scheduler, w, t, None, say) as client:
        # every sweep's members go to the cluster at once, the cheapest first (Dask runs tasks in
        # the order they were submitted), so that no worker idles while a sweep finishes
        from concurrent.futures import ThreadPoolExecutor

        def one(item: tuple[str, Sweep]) -> Any:
            case, sw = item
            res = sw.run(client=client, summarize=False, progress=False, threads_per_worker=t)
            record()
            say(f"{case} at scale {', '.join(str(p['cell.scale']) for p in sw.points)}: done")
            return res

        # SIGTERM: a stop request to every sweep's members (they run in the pool's threads)
        stop = StopSignal(writes=tuple(sw.out / STOP_REQUEST for _, sw in sweeps)).install()
        with ThreadPoolExecutor(max_workers=len(sweeps)) as pool:
            futs = []
            for item in sweeps:
                say(f"{item[0]} at scale {item[1].points[0]['cell.scale']}: "
                    f"{len(item[1].members())} members")  # fmt: skip
                futs.append(pool.submit(one, item))
                _time.sleep(0.5)  # keep the submission order
            members = [m for _, sw in sweeps for m in sw.members()]
            bar = progress_bar(len(members), progress, "members")
            while not all(f.done() for f in futs):
                _time.sleep(2.0)
                if bar is not None:
                    done = sum((read_meta(m.path) or {}).get("status") == "finished"
                               for m in members)  # fmt: skip
                    bar.update(done - bar.n)
            if bar is not None:
                bar.close()
            stop.restore()
            results = [f.result() for f in futs]  # a stopped sweep raises RunTerminated
        if analyse:
            paths = [str(m.path) for _, sw in sweeps for m in sw.members()]
            futs = [client.submit(measure_member, p, None, t, pure=False) for p in paths]
            bar = progress_bar(len(futs), progress, "analysed")
            from distributed import as_completed

            for _ in as_completed(futs):
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.close()
            errors = [r.get("_analysis_error") for r in client.gather(futs)]
            for p, e in zip(paths, errors, strict=True):
                if e:
                    say(f"analysis of {p} failed: {e}")
    study = record()
    failed = [r.name for res in results for r in res.failed]
    say(f"study: {n_members} members, {len(failed)} failed, wall time "
        f"{_hms(study['wall_seconds'])} (all sessions {_hms(study['wall_seconds_total'])}) -> "
        f"{out / 'study.json'}")  # fmt: skip
    return study


def plan_study(
    out: Path,
    scales: Sequence[float],
    seeds: Sequence[int] | int,
    cases: Sequence[str],
    until: Mapping[str, float | None] | None,
    seeds_at: Mapping[float, int] | None,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[list[tuple[str, Sweep]], dict[str, Any]]:
    """The study's sweeps, one per case and scale, in running order (the cheapest first: grains x
    duration) with every member's configuration checked, and the head of study.json; runs
    nothing."""
    scales = [float(s) for s in scales]
    if not scales:
        raise ConfigError("--scales: give at least one cell.scale (allowed: 0 < scale <= 5)")
    seed_list = _seed_list(seeds)
    at = {float(k): _seed_list(v) for k, v in (seeds_at or {}).items()}
    for c in cases:
        if c not in CASES:
            raise ConfigError(f"cases: {c!r} is not a case of the study (allowed: {CASES})")
    until = dict(until or {})
    sets = {str(k): v for k, v in (overrides or {}).items()}
    if "cell.scale" in sets:
        raise ConfigError("--set cell.scale: give the scales with --scale/--scales instead")
    old = _read_study(out / "study.json")
    if old.get("members") and dict(old.get("set") or {}) != sets:
        raise ConfigError(
            f"--set: {out} is a study made with --set {_sets_text(old.get('set') or {})}, not "
            f"{_sets_text(sets)}; give those overrides again to resume it, or another --out"
        )
    # one sweep per case and scale, the cheapest first
    plan = sorted((_cost(c, s, sets), c, s) for s in scales for c in cases)
    sweeps = [(c, _case_sweep(c, [s], at.get(s, seed_list), out, until.get(c), sets))
              for _, c, s in plan]  # fmt: skip
    for _, sw in sweeps:  # every member's configuration is valid before anything runs
        for m in sw.members():
            sw.member_config(m)
    head = {"scales": scales, "seeds": seed_list, "seeds_at": {str(k): v for k, v in at.items()},
            "cases": list(cases), "set": sets}  # fmt: skip
    return sweeps, head


def write_study(out: Path, sweeps: Sequence[tuple[str, Sweep]],
                head: Mapping[str, Any]) -> dict[str, Any]:  # fmt: skip
    """Write ``out/study.json``: ``head`` and a record per member (status, duration, end,
    events, wall time, read from its meta.json now), keeping the members of
    :func:`add_member`; returns the content."""
    old = _read_study(out / "study.json")
    study = dict(head)
    study["members"] = [_member_record(out, c, sw, m) for c, sw in sweeps for m in sw.members()]
    study["members"] += [m for m in old.get("members", []) if m.get("external")]
    _write_study(out / "study.json", study)
    return study


def _read_study(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return {}


def _write_study(path: Path, study: Mapping[str, Any]) -> None:
    write_json_atomic(path, study, default=_json_default)


def add_member(out: str | Path, run: str | Path, case: str | None = None) -> dict[str, Any]:
    """Add a run made outside the study (e.g. the full-size air run, with its own schedule) to
    ``out/study.json`` as a member of its case (default: the run's config name), scale and seed;
    returns its record. It is analysed like the others by the scorecard; ``run_study`` keeps it.
    """
    from grainfall.config import load_config

    out, run = Path(out), Path(run).resolve()
    cfg = load_config(run / "config.toml")
    case = case or cfg.name
    if case not in CASES:
        raise ConfigError(f"case {case!r} of {run} is not a case of the study (allowed: {CASES})")
    meta = read_meta(run) or {}
    rec = _record(case, cfg.cell.scale, cfg.run.seed, str(run), cfg.time.until, meta,
                  meta.get("t", meta.get("last_snapshot_time")))  # fmt: skip
    rec["external"] = True
    study = _read_study(out / "study.json") or {"scales": [], "seeds": [], "cases": list(CASES),
                                                 "members": []}  # fmt: skip
    study["members"] = [m for m in study["members"] if m.get("path") != rec["path"]] + [rec]
    out.mkdir(parents=True, exist_ok=True)
    _write_study(out / "study.json", study)
    return rec


def _sets_text(sets: Mapping[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in sets.items()) or "(none)"


def _json_default(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
