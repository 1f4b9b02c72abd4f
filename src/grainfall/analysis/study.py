"""The scale study: the paper's claims per scale over seeds, their trend with scale, and scale
invariance (Niebling et al. 2010, Secs. IV-V; Vinningland et al., PRL 99, 048001, 2007).

A study directory (written by ``grainfall reproduce --scales ...``) holds ``study.json``::

    {"scales": [...], "seeds": [...], "cases": ["air", "water"],
     "members": [{"case": "air", "scale": 0.12, "seed": 1, "path": "air/cell.scale=0.12/seed=1",
                  "status": "finished", ...}, ...]}

with member paths relative to the study directory, each a run directory whose analysis is in
RUN/analysis/*.nc (reused when :meth:`grainfall.io.rundir.Run.analysis_is_current`).

:func:`study_scorecard` returns a dataset with dims (claim, scale): per claim and scale the mean
over seeds, its standard error (``sem``; NaN for one seed, flagged), ``n`` and the
:func:`grainfall.analysis.scorecard.verdict`; for the claims that depend on the cell size
(``norm``) also ``norm_cell`` (k W, t / sqrt(H/g), v / sqrt(g H), L / W) and ``norm_grain``
(k d, t / sqrt(d/g), v / sqrt(g d), L / d); per claim the trend with scale: ``slope`` of the
value against ln(scale) with ``slope_err``, ``exponent`` d ln|value| / d ln(scale) with
``exponent_err``, and ``trend`` ("flat", "converging", "diverging", "holds", "rising",
"falling", "n/a"); and ``study_value`` / ``study_sem`` / ``study_verdict``: the value at the
largest scale with a value, or, for the scale-invariance claims, the exponent.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from grainfall.analysis.scorecard import BY_ID, CLAIMS, K_SIGMA, Claim, combine_cases, verdict

__all__ = [
    "read_study",
    "member_results",
    "case_statistics",
    "scorecard_dataset",
    "study_scorecard",
    "write_study_scorecard",
    "format_study_scorecard",
    "study_ensembles",
    "fit_trend",
]

NAN = float("nan")
#: a slope is "flat" when within this many of its standard errors of 0
TREND_SIGMA = 2.0
Stats = Mapping[str, tuple[float, float, int]]  # variable -> (mean, sem, n)


def read_study(study_dir: str | Path) -> dict[str, Any]:
    """``study.json`` of a study directory, with each member's ``path`` made absolute."""
    d = Path(study_dir)
    f = d / "study.json"
    if not f.exists():
        raise FileNotFoundError(f"{d}: not a study directory (no study.json)")
    st = json.loads(f.read_text())
    for m in st.get("members", []):
        m["abspath"] = str((d / m["path"]).resolve())
    st.setdefault("cases", sorted({m["case"] for m in st.get("members", [])}))
    st.setdefault("scales", sorted({float(m["scale"]) for m in st.get("members", [])}))
    return st


def member_results(
    study_dir: str | Path, analyze: bool = True, names: Sequence[str] | None = None
) -> list[tuple[dict[str, Any], dict[str, xr.Dataset]]]:
    """(member record, analysis results) of every finished member of a study.

    Results are read from RUN/analysis when current
    (:func:`grainfall.analysis.ensemble.analysis_current`); otherwise, with ``analyze``, computed
    and saved there (members that cannot be analysed are left out). ``names``: only these results
    (e.g. ``["summary"]``; default all).
    """
    from grainfall.analysis.ensemble import (
        analysis_current,
        analyze_run,
        load_results,
        save_results,
    )
    from grainfall.io.rundir import open_run

    out = []
    for m in read_study(study_dir)["members"]:
        if m.get("status", "finished") != "finished":
            continue
        run = open_run(m["abspath"])
        if analysis_current(run):
            res = load_results(run.analysis_dir)
        elif analyze:
            res = analyze_run(run)
            save_results(res, run.analysis_dir)
        else:
            continue
        if names is not None:
            res = {k: v for k, v in res.items() if k in names}
        out.append((m, res))
    return out


def case_statistics(summaries: Sequence[xr.Dataset]) -> dict[str, tuple[float, float, int]]:
    """Mean, standard error (std ddof = 1 / sqrt(n); NaN for n < 2) and n over the finite
    values of every scalar of several runs' summaries (one case, one scale)."""
    names = sorted({str(v) for s in summaries for v in s.data_vars})
    out = {}
    for k in names:
        vals = np.asarray([float(s[k]) for s in summaries if k in s], np.float64)
        vals = vals[np.isfinite(vals)]
        n = int(vals.size)
        mean = float(vals.mean()) if n else NAN
        sem = float(vals.std(ddof=1) / math.sqrt(n)) if n > 1 else NAN
        out[k] = (mean, sem, n)
    return out


def _norms(claim: Claim, stats: Stats) -> tuple[float, float]:
    """Factors f_cell, f_grain with value * f = the normalised value (NaN: no normalisation)."""
    W, H, d, g = (stats.get(k, (NAN, NAN, 0))[0] for k in ("width", "height", "diameter",
                                                          "gravity"))  # fmt: skip
    if claim.norm == "k":
        return W, d
    if claim.norm == "time":
        return 1 / math.sqrt(H / g), 1 / math.sqrt(d / g)
    if claim.norm == "speed":
        return 1 / math.sqrt(g * H), 1 / math.sqrt(g * d)
    if claim.norm == "length":
        return 1 / W, 1 / d
    return NAN, NAN


def _value(claim: Claim, air: Stats, water: Stats) -> tuple[float, float, int, Stats]:
    kind, _, var = claim.quantity.partition(":")
    empty: Stats = {}

    def get(s: Stats) -> tuple[float, float, int]:
        for k in var.split("|"):
            if k in s and math.isfinite(s[k][0]):
                return s[k]
        return NAN, NAN, 0

    if kind in ("air", "water"):
        s = air if kind == "air" else water
        return (*get(s), s or empty)
    if kind in ("ratio", "diff"):
        (va, ea, na), (vw, ew, nw) = get(air), get(water)
        v, e = combine_cases(kind, (va, ea), (vw, ew))
        return v, e, min(na, nw), air or water or empty
    return NAN, NAN, 0, empty


def fit_trend(x: Any, y: Any, s: Any) -> tuple[float, float]:
    """Slope and its standard error of y against x: weighted least squares (weights 1/s^2)
    where every s is finite and > 0, else unweighted with the residual error (NaN error for
    two points); NaN slope for fewer than two finite points."""
    x, y, s = (np.asarray(a, np.float64) for a in (x, y, s))
    ok = np.isfinite(x) & np.isfinite(y)
    x, y, s = x[ok], y[ok], s[ok]
    if x.size < 2 or np.ptp(x) == 0:
        return NAN, NAN
    if np.all(np.isfinite(s) & (s > 0)):
        w = 1 / s**2
        xm = np.sum(w * x) / np.sum(w)
        sxx = np.sum(w * (x - xm) ** 2)
        slope = float(np.sum(w * (x - xm) * y) / sxx)
        return slope, float(math.sqrt(1 / sxx))
    slope, icpt = np.polyfit(x, y, 1)
    if x.size < 3:
        return float(slope), NAN
    res = y - (slope * x + icpt)
    err = math.sqrt(float(np.sum(res**2)) / (x.size - 2) / float(np.sum((x - x.mean()) ** 2)))
    return float(slope), err


def _distance(c: Claim, v: float) -> float:
    return max(c.lo - v, 0.0, v - c.hi)


def _trend(c: Claim, means: np.ndarray, slope: float, err: float) -> str:
    ok = np.isfinite(means)
    if ok.sum() < 2 or not math.isfinite(slope):
        return "n/a"
    if math.isfinite(err) and abs(slope) <= TREND_SIGMA * err:
        return "flat"
    first, last = means[ok][0], means[ok][-1]
    if c.lo == -math.inf and c.hi == math.inf or c.target == "exponent":
        return "rising" if slope > 0 else "falling"
    d0, d1 = _distance(c, first), _distance(c, last)
    if d1 < d0:
        return "converging"
    if d1 > d0:
        return "diverging"
    return "holds" if d1 == 0 else "flat"


def scorecard_dataset(
    stats: Mapping[tuple[str, float], Stats], scales: Sequence[float] | None = None
) -> xr.Dataset:
    """The study's scorecard from per-(case, scale) statistics ({(case, scale): {variable:
    (mean, sem, n)}}, :func:`case_statistics`); a pure function of the numbers (see the module
    docstring for the variables)."""
    scales = sorted({float(k[1]) for k in stats} if scales is None else map(float, scales))
    nc, ns = len(CLAIMS), len(scales)
    num = {k: np.full((nc, ns), NAN) for k in ("mean", "sem", "norm_cell", "norm_cell_sem",
                                               "norm_grain", "norm_grain_sem")}  # fmt: skip
    n = np.zeros((nc, ns), np.int64)
    vd = np.full((nc, ns), "n/a", object)
    flag = np.full((nc, ns), "", object)
    for i, c in enumerate(CLAIMS):
        for j, s in enumerate(scales):
            air, water = stats.get(("air", s), {}), stats.get(("water", s), {})
            v, e, k, cell = _value(c, air, water)
            num["mean"][i, j], num["sem"][i, j], n[i, j] = v, e, k
            fc, fg = _norms(c, cell)
            for name, f in (("norm_cell", fc), ("norm_grain", fg)):
                num[name][i, j], num[f"{name}_sem"][i, j] = v * f, e * abs(f)
            vd[i, j] = verdict(v, e, c) if c.target == "value" else "info"
            if math.isfinite(v) and not math.isfinite(e):
                flag[i, j] = f"n={k}: no error bar"
    lx = np.log(np.asarray(scales, np.float64))
    per = {k: np.full(nc, NAN) for k in ("slope", "slope_err", "exponent", "exponent_err",
                                         "study_value", "study_sem", "study_scale")}  # fmt: skip
    trend = np.full(nc, "n/a", object)
    svd = np.full(nc, "n/a", object)
    idx = {c.id: i for i, c in enumerate(CLAIMS)}
    for i, c in enumerate(CLAIMS):
        src = idx[c.quantity.partition(":")[2]] if c.target == "exponent" else i
        m, e = num["mean"][src], num["sem"][src]
        sl, se = fit_trend(lx, m, e)
        pos = np.isfinite(m) & (m != 0)
        same_sign = pos.sum() >= 2 and abs(np.sign(m[pos]).sum()) == pos.sum()
        ex, ee = fit_trend(lx[pos], np.log(np.abs(m[pos])), e[pos] / np.abs(m[pos])) \
            if same_sign else (NAN, NAN)  # fmt: skip
        per["slope"][i], per["slope_err"][i] = sl, se
        per["exponent"][i], per["exponent_err"][i] = ex, ee
        if c.target == "exponent":
            per["study_value"][i], per["study_sem"][i] = ex, ee
            svd[i] = verdict(ex, ee, c)
            trend[i] = "n/a"
            continue
        trend[i] = _trend(c, m, sl, se)
        ok = np.nonzero(np.isfinite(m))[0]
        if ok.size:
            j = int(ok[-1])
            per["study_value"][i], per["study_sem"][i] = m[j], e[j]
            per["study_scale"][i] = scales[j]
            svd[i] = vd[i, j]
    meta = {
        "family": [c.family for c in CLAIMS], "text": [c.text for c in CLAIMS],
        "paper": [c.paper for c in CLAIMS], "quantity": [c.quantity for c in CLAIMS],
        "rule": [c.rule for c in CLAIMS], "units": [c.units for c in CLAIMS],
        "norm": [c.norm for c in CLAIMS], "target": [c.target for c in CLAIMS],
        "source": [c.source for c in CLAIMS],
    }  # fmt: skip
    ds = xr.Dataset(coords={"claim": [c.id for c in CLAIMS], "scale": np.asarray(scales)})
    for k, v in meta.items():
        ds[k] = ("claim", np.asarray(v, str))
    for k in ("lo", "hi", "paper_value"):
        ds[k] = ("claim", np.asarray([getattr(c, k) for c in CLAIMS], np.float64))
    for k, a in num.items():
        ds[k] = (("claim", "scale"), a)
    ds["n"] = (("claim", "scale"), n)
    ds["verdict"] = (("claim", "scale"), vd.astype(str))
    ds["flag"] = (("claim", "scale"), flag.astype(str))
    for k, a in per.items():
        ds[k] = ("claim", a)
    ds["trend"] = ("claim", trend.astype(str))
    ds["study_verdict"] = ("claim", svd.astype(str))
    ds.attrs.update(
        k_sigma=K_SIGMA, trend_sigma=TREND_SIGMA,
        sem="std over seeds (ddof=1) / sqrt(n); ratios and differences propagated",
        norm_cell="k W; t / sqrt(H/g); v / sqrt(g H); L / W",
        norm_grain="k d; t / sqrt(d/g); v / sqrt(g d); L / d",
        slope="d value / d ln(scale)", exponent="d ln|value| / d ln(scale)",
    )  # fmt: skip
    return ds


def study_scorecard(study_dir: str | Path, analyze: bool = True) -> xr.Dataset:
    """The scorecard of a study directory (dims claim x scale; see the module docstring).

    Every finished member's summary is read from RUN/analysis (analysed first when not current
    and ``analyze``); per case and scale the mean and sem over seeds; then
    :func:`scorecard_dataset`. The members used are attributes (``members``, ``n_members``).
    """
    st = read_study(study_dir)
    groups: dict[tuple[str, float], list[xr.Dataset]] = {}
    used = []
    for m, res in member_results(study_dir, analyze=analyze, names=["summary"]):
        if "summary" in res:
            groups.setdefault((m["case"], float(m["scale"])), []).append(res["summary"])
            used.append(m["path"])
    stats = {k: case_statistics(v) for k, v in groups.items()}
    # the study's scales and those of members added to it (the full-size run, add_member)
    scales = sorted({float(x) for x in st.get("scales") or []} | {k[1] for k in stats})
    ds = scorecard_dataset(stats, scales)
    ds.attrs.update(study=str(Path(study_dir)), n_members=len(used), members=";".join(used))
    return ds


def write_study_scorecard(ds: xr.Dataset, study_dir: str | Path) -> list[Path]:
    """``STUDY/scorecard_scales.nc`` (the dataset) and ``.csv`` (a row per claim and scale);
    returns the paths."""
    d = Path(study_dir)
    d.mkdir(parents=True, exist_ok=True)
    nc, cs = d / "scorecard_scales.nc", d / "scorecard_scales.csv"
    ds.to_netcdf(nc, engine="h5netcdf")
    cols = ["claim", "family", "text", "paper", "rule", "scale", "mean", "sem", "n", "verdict",
            "flag", "norm_cell", "norm_cell_sem", "norm_grain", "norm_grain_sem", "slope",
            "slope_err", "exponent", "exponent_err", "trend", "study_verdict"]  # fmt: skip
    with open(cs, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(cols)
        for c in ds["claim"].values:
            for s in ds["scale"].values:
                row = ds.sel(claim=c, scale=s)
                wr.writerow([row[k].item() if k not in ("claim", "scale") else
                             (c if k == "claim" else float(s)) for k in cols])  # fmt: skip
    return [nc, cs]


def format_study_scorecard(ds: xr.Dataset, markdown: bool = True) -> str:
    """The study's scorecard as a markdown (or plain-text) table: per claim the paper's value,
    ``mean ± sem (verdict)`` at each scale, the trend and the verdict at the largest scale."""
    from grainfall.analysis.scorecard import fmt

    scales = [float(s) for s in ds["scale"].values]
    head = ["claim", "paper", "window", *[f"scale {s:g}" for s in scales], "trend", "verdict"]
    rows = []
    for c in ds["claim"].values:
        r = ds.sel(claim=c)
        cells = [str(r["text"].item()), str(r["paper"].item()), str(r["rule"].item())]
        for s in scales:
            q = r.sel(scale=s)
            cell = fmt(q["mean"].item(), q["sem"].item())
            if q["verdict"].item() not in ("info", "n/a"):
                cell += f" ({q['verdict'].item()})"
            cells.append(cell)
        if r["target"].item() == "exponent":
            cells.append(f"exponent {fmt(r['study_value'].item(), r['study_sem'].item())}")
        else:
            ex = r["exponent"].item()
            cells.append(r["trend"].item() + (f", exp. {fmt(ex)}" if math.isfinite(ex) else ""))
        cells.append(r["study_verdict"].item())
        rows.append(cells)
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(x.replace("|", "\\|") for x in row) + " |" for row in rows]
    else:
        w = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
        lines = ["  ".join(x.ljust(k) for x, k in zip(row, w, strict=True))
                 for row in [head, *rows]]  # fmt: skip
    return "\n".join(lines)


def study_ensembles(study_dir: str | Path, analyze: bool = True) -> dict[float, dict[str, Any]]:
    """Per scale, the ensemble over seeds (:func:`grainfall.analysis.ensemble.combine`) of each
    case's results: {scale: {"air": results, "water": results}} for the per-scale figures."""
    from grainfall.analysis.ensemble import combine

    groups: dict[float, dict[str, list]] = {}
    for m, res in member_results(study_dir, analyze=analyze):
        groups.setdefault(float(m["scale"]), {}).setdefault(m["case"], []).append(res)
    return {s: {c: combine(v) for c, v in sorted(g.items())} for s, g in sorted(groups.items())}


def claim(cid: str) -> Claim:
    """The claim of this id (:data:`grainfall.analysis.scorecard.CLAIMS`)."""
    return BY_ID[cid]


VERDICT_COLOURS = {"yes": "C2", "no": "C3", "marginal": "C1", "info": "C0", "n/a": "0.5"}


def panels(sc: xr.Dataset, family: str) -> list[dict[str, Any]]:
    """What :func:`grainfall.plotting.fig_study_family` draws for one claim family: a list of
    panels, each a dict with ``x`` (the scales), ``series`` (dicts with ``y``, ``yerr``,
    ``label``, ``fmt``, ``color``, ``colors``: one per point), ``band`` (the paper's window, or
    None), ``hlines`` ((y, label, style) triples), ``ylabel``, ``title`` and ``logy`` (the
    scale-invariance claims: log-log, with the power laws of the two scalings drawn)."""
    x = np.asarray(sc["scale"].values, np.float64)
    out: list[dict[str, Any]] = []
    for cid in [str(c) for c in sc["claim"].values]:
        r = sc.sel(claim=cid)
        if str(r["family"].item()) != family:
            continue
        target = str(r["target"].item())
        src = str(r["quantity"].item()).partition(":")[2] if target == "exponent" else cid
        q = sc.sel(claim=src)
        lo, hi, pv = (float(r[k].item()) for k in ("lo", "hi", "paper_value"))
        ex, ee = float(r["exponent"].item()), float(r["exponent_err"].item())
        tail = f"trend: {r['trend'].item()}" + (f", exp. {ex:.2f}" if math.isfinite(ex) else "")
        pan = {"x": x, "ylabel": f"[{q['units'].item()}]", "band": None, "hlines": []}
        if target == "exponent":
            tail = (f"exponent {float(r['study_value'].item()):.2f} ± {ee:.2g} (paper {pv:g}): "
                    f"{r['study_verdict'].item()}")  # fmt: skip
        elif math.isfinite(lo) or math.isfinite(hi):
            pan["band"] = (lo, hi)
        if math.isfinite(pv) and target == "value":
            pan["hlines"].append((pv, f"paper {r['paper'].item()}", {"color": "C2"}))
        cols = [VERDICT_COLOURS.get(str(v), "C0") for v in r["verdict"].values]
        pan["series"] = [{"y": q["mean"].values, "yerr": q["sem"].values, "color": "0.4",
                          "colors": cols if target == "value" else ["C0"] * x.size}]  # fmt: skip
        y = np.asarray(q["mean"].values, np.float64)
        ok = np.isfinite(y) & (y > 0)
        if target == "exponent" and ok.sum() >= 2:  # log-log, with the two scalings drawn
            pan["logy"] = True
            y0, x0 = math.exp(np.mean(np.log(y[ok]))), math.exp(np.mean(np.log(x[ok])))
            for e, lab, fmt_ in ((pv, f"∝ scale^{pv:g} (with the cell)", "--"),
                                 (0.0, "∝ scale^0 (with the grains)", ":")):  # fmt: skip
                pan["series"].append({"y": y0 * (x / x0) ** e, "yerr": np.full(x.size, NAN),
                                      "label": lab, "fmt": fmt_, "color": "C7"})  # fmt: skip
        pan["title"] = f"{r['text'].item()}\n{tail}"
        out.append(pan)
        if not str(r["norm"].item()):
            continue
        ser = []
        for var, lab, fmt_ in (("norm_cell", "cell units", "o-"), ("norm_grain", "grain units",
                                                                  "s--")):  # fmt: skip
            y, e = q[var].values, q[f"{var}_sem"].values
            ok = np.isfinite(y)
            ref = float(np.mean(y[ok])) if ok.any() else NAN
            if math.isfinite(ref) and ref != 0:
                ser.append({"y": y / ref, "yerr": e / abs(ref), "label": lab, "fmt": fmt_})
        title = f"{r['text'].item()}, normalised\n(flat: that scaling holds)"
        hl = [(1.0, None, {"color": "k", "ls": ":"})]
        out.append({"x": x, "series": ser, "band": None, "ylabel": "normalised / its mean",
                    "hlines": hl, "title": title})  # fmt: skip
    return out
