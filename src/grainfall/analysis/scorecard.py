"""The scorecard of the paper's claims (Niebling et al. 2010, Secs. IV-V; SPEC §5).

:data:`CLAIMS` is the one table of the claims: id, family, the paper's statement and value, the
quantity measured (from the summaries of :func:`grainfall.analysis.ensemble.summarize`) and the
tolerance window [lo, hi] (edges included). docs/analysis.md quotes it
(:func:`claims_markdown`). The verdict is a pure function of (value, sem) and the window
(:func:`verdict`):

- ``yes``: inside the window by at least ``K_SIGMA`` standard errors;
- ``no``: outside by more than ``K_SIGMA`` standard errors;
- ``marginal``: within ``K_SIGMA`` standard errors of an edge;
- ``n/a``: no value (NaN); ``info``: a measure with no window (the scale study's normalised
  values).

A NaN sem (one seed) counts as 0, and the row is flagged. Quantities: ``air:v`` / ``water:v``
(one case), ``ratio:v`` (water / air, errors propagated in quadrature of the relative errors),
``diff:v`` (water - air), ``exponent:<claim id>`` (the study only: d ln|value| / d ln(scale) of
that claim's values; -1 for a length that scales with the cell when the quantity is a wave
number). ``v1|v2`` falls back on v2 where v1 is NaN.

:func:`scorecard` scores one scale (air and water summaries, each one run or an ensemble with
``_sem``); :func:`grainfall.analysis.study.study_scorecard` scores a study (scales x seeds: the
study's scorecard, its files and table are :mod:`grainfall.analysis.study`'s, which imports this).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

__all__ = [
    "Claim",
    "CLAIMS",
    "FAMILIES",
    "K_SIGMA",
    "verdict",
    "claim_value",
    "scorecard",
    "write_scorecard",
    "format_scorecard",
    "claims_markdown",
    "OVERALL_SCALE_CLAIMS",
    "score_overall_scale",
]

INF = math.inf
NAN = float("nan")
#: the error bars of a verdict: this many standard errors of the mean over seeds
K_SIGMA = 1.0


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and its tolerance window (edges included; -inf/inf: one-sided)."""

    id: str
    family: str
    text: str
    paper: str
    paper_value: float
    quantity: str
    lo: float
    hi: float
    units: str = "1"
    norm: str = ""  # "k", "time", "speed": depends on the cell size (the study normalises it)
    source: str = ""  # the paper's section / figure

    @property
    def rule(self) -> str:
        """The window as text."""
        if self.lo == -INF and self.hi == INF:
            return "measure (no window)"
        if self.lo == -INF:
            return f"<= {self.hi:g}"
        if self.hi == INF:
            return f">= {self.lo:g}"
        return f"{self.lo:g} .. {self.hi:g}"

    @property
    def target(self) -> str:
        """ "value" (scored per scale) or "exponent" (scored over the scales of a study)."""
        return "exponent" if self.quantity.startswith("exponent:") else "value"


def _c(*a: Any, **k: Any) -> Claim:
    return Claim(*a, **k)


#: The claims (SPEC §5, Secs. IV-V). Windows are ours: the paper gives round numbers from three
#: full-size experiments and simulations.
CLAIMS: tuple[Claim, ...] = (
    _c("k_ratio_ux", "wavenumber", "⟨k⟩ water/air (u_x), late", "~2", 2.0, "ratio:kmean_ux",
       1.4, 2.8, source="Sec. IV, Fig. 16"),
    _c("k_ratio_uy", "wavenumber", "⟨k⟩ water/air (u_y), late", "~2", 2.0, "ratio:kmean_uy",
       1.4, 2.8, source="Sec. IV, Fig. 16"),
    _c("k_ratio_rho", "wavenumber", "⟨k⟩ water/air (rho_d), late", "~2", 2.0,
       "ratio:kmean_rho_d", 1.4, 2.8, source="Sec. IV, Fig. 16"),
    _c("k_air_ux", "wavenumber", "⟨k⟩ air (u_x), late", "Fig. 16", NAN, "air:kmean_ux",
       -INF, INF, "rad/m", "k", "Fig. 16"),
    _c("k_water_ux", "wavenumber", "⟨k⟩ water (u_x), late", "Fig. 16", NAN, "water:kmean_ux",
       -INF, INF, "rad/m", "k", "Fig. 16"),
    _c("k_air_rho", "wavenumber", "⟨k⟩ air (rho_d), late", "Fig. 16", NAN, "air:kmean_rho_d",
       -INF, INF, "rad/m", "k", "Fig. 16"),
    _c("k_water_rho", "wavenumber", "⟨k⟩ water (rho_d), late", "Fig. 16", NAN,
       "water:kmean_rho_d", -INF, INF, "rad/m", "k", "Fig. 16"),
    _c("sk_ratio_ux", "spectral_width", "sigma_k water/air (u_x), late", "~1.5", 1.5,
       "ratio:sigmak_ux", 1.1, 2.0, source="Sec. IV, Fig. 17"),
    _c("sk_ratio_uy", "spectral_width", "sigma_k water/air (u_y), late", "~1.5", 1.5,
       "ratio:sigmak_uy", 1.1, 2.0, source="Sec. IV, Fig. 17"),
    _c("sk_ratio_rho", "spectral_width", "sigma_k water/air (rho_d), late", "~1.5", 1.5,
       "ratio:sigmak_rho_d", 1.1, 2.0, source="Sec. IV, Fig. 17"),
    _c("sk_air_ux", "spectral_width", "sigma_k air (u_x), late", "Fig. 17", NAN,
       "air:sigmak_ux", -INF, INF, "rad/m", "k", "Fig. 17"),
    _c("sk_water_ux", "spectral_width", "sigma_k water (u_x), late", "Fig. 17", NAN,
       "water:sigmak_ux", -INF, INF, "rad/m", "k", "Fig. 17"),
    _c("accel_water", "dynamics", "front acceleration / g before impact, water",
       "~0 (terminal velocity)", 0.0, "water:accel_ratio", -INF, 0.1, source="Sec. V, Fig. 18"),
    _c("accel_air", "dynamics", "front acceleration / g before impact, air",
       "> 0 (accelerates until impact)", NAN, "air:accel_ratio", 0.1, INF,
       source="Sec. V, Fig. 18"),
    _c("speed_ratio_water", "dynamics", "front |u_y| end / half-time, water", "~1", 1.0,
       "water:speed_ratio", -INF, 1.25, source="Sec. V, Fig. 18"),
    _c("speed_ratio_air", "dynamics", "front |u_y| end / half-time, air", "> 1", NAN,
       "air:speed_ratio", 1.25, INF, source="Sec. V, Fig. 18"),
    _c("af_water", "dynamics", "a_f / g' of the front, water", "~1 (balances g)", 1.0,
       "water:af_over_geff", 0.7, 1.3, source="Sec. V, Fig. 19"),
    _c("af_air", "dynamics", "a_f / g' of the front, air", "< 1", NAN, "air:af_over_geff",
       -INF, 0.8, source="Sec. V, Fig. 19"),
    _c("impact_air", "dynamics", "time of the first impact, air", "Fig. 18", NAN,
       "air:first_impact_time", -INF, INF, "s", "time", "Fig. 18"),
    _c("impact_water", "dynamics", "time of the first impact, water", "Fig. 18", NAN,
       "water:first_impact_time", -INF, INF, "s", "time", "Fig. 18"),
    _c("front_air", "dynamics", "front speed at impact, air", "Fig. 18", NAN,
       "air:front_speed_impact", -INF, INF, "m/s", "speed", "Fig. 18"),
    _c("front_water", "dynamics", "front speed at impact, water", "Fig. 18", NAN,
       "water:front_speed_impact", -INF, INF, "m/s", "speed", "Fig. 18"),
    _c("skew_ux_air", "histograms", "u_x histogram symmetric (skewness), air", "~0", 0.0,
       "air:skew_ux", -0.5, 0.5, source="Sec. IV, Fig. 13"),
    _c("skew_ux_water", "histograms", "u_x histogram symmetric (skewness), water", "~0", 0.0,
       "water:skew_ux", -0.5, 0.5, source="Sec. IV, Fig. 14"),
    _c("slope_ux_air", "histograms", "u_x exponential branches, slope ratio +/-, air",
       "~1 (symmetric exponential)", 1.0, "air:slope_ratio_ux", 0.67, 1.5,
       source="Sec. IV, Fig. 13"),
    _c("slope_ux_water", "histograms", "u_x exponential branches, slope ratio +/-, water",
       "~1 (symmetric exponential)", 1.0, "water:slope_ratio_ux", 0.67, 1.5,
       source="Sec. IV, Fig. 14"),
    _c("down_uy_air", "histograms", "u_y asymmetric: fraction of moving points moving up, air",
       "< 1/2 (more down than up)", NAN, "air:up_fraction", -INF, 0.45,
       source="Sec. IV, Fig. 13"),
    _c("down_uy_water", "histograms",
       "u_y asymmetric: fraction of moving points moving up, water", "< 1/2 (more down than up)",
       NAN, "water:up_fraction", -INF, 0.45, source="Sec. IV, Fig. 14"),
    _c("skew_uy_air", "histograms", "u_y histogram skewness, air", "Fig. 13 (asymmetric)", NAN,
       "air:skew_uy", -INF, INF, source="Sec. IV, Fig. 13"),
    _c("skew_uy_water", "histograms", "u_y histogram skewness, water", "Fig. 14 (asymmetric)",
       NAN, "water:skew_uy", -INF, INF, source="Sec. IV, Fig. 14"),
    _c("width_ux", "histograms", "u_x/u_a width water/air (std)", "water wider (> 1)", NAN,
       "ratio:std_ux", 1.0, INF, source="Sec. IV, Figs. 13-14"),
    _c("width_uy", "histograms", "u_y/u_a width water/air (std)", "water wider (> 1)", NAN,
       "ratio:std_uy", 1.0, INF, source="Sec. IV, Figs. 13-14"),
    _c("up_field", "histograms", "upward-moving fraction water - air (field)", "water >> air",
       NAN, "diff:up_fraction", 0.0, INF, source="Sec. IV, Figs. 13-14"),
    _c("up_grains", "mixing", "upward-moving fraction water - air (grains)", "water >> air",
       NAN, "diff:up_fraction_grains", 0.0, INF, source="Sec. V"),
    _c("lacey", "mixing", "Lacey index of the final sediment, water - air",
       "air: layers survive; water: mixed", NAN, "diff:sediment_lacey|lacey_final", 0.0, INF,
       source="Sec. IV, Figs. 9-10"),
    _c("max_speed_water", "mixing", "max grain speed, water [m/s]", "~0.05", 0.05,
       "water:max_speed", 0.025, 0.1, "m/s", source="Sec. IV"),
    _c("re_water", "reynolds", "Re_h (99th pct of cells, max over time), water", "<= 5", 5.0,
       "water:Re_h_p99", -INF, 5.0, source="Sec. IV"),
    _c("re_air", "reynolds", "Re_h (99th pct of cells, max over time), air", "<= 10", 10.0,
       "air:Re_h_p99", -INF, 10.0, source="Sec. IV"),
    _c("re_typ_water", "reynolds", "Re_h typical (median where grains move), water",
       "typically <= 5", 5.0, "water:Re_h_typ", -INF, 5.0, source="Sec. IV"),
    _c("re_typ_air", "reynolds", "Re_h typical (median where grains move), air",
       "typically <= 10", 10.0, "air:Re_h_typ", -INF, 10.0, source="Sec. IV"),
    _c("inv_k_air", "scale", "scale invariance: ⟨k⟩ (u_x) ~ 1/W, air (exponent)",
       "-1 (Vinningland et al. 2007)", -1.0, "exponent:k_air_ux", -1.25, -0.75,
       source="PRL 99, 048001"),
    _c("inv_k_water", "scale", "scale invariance: ⟨k⟩ (u_x) ~ 1/W, water (exponent)",
       "-1 (Vinningland et al. 2007)", -1.0, "exponent:k_water_ux", -1.25, -0.75,
       source="PRL 99, 048001"),
    _c("inv_corr_air", "scale", "scale invariance: correlation length ~ W, air (exponent)",
       "1 (Vinningland et al. 2007)", 1.0, "exponent:corr_air", 0.75, 1.25,
       source="PRL 99, 048001"),
    _c("corr_air", "scale", "correlation length of u_x, air", "Fig. 15", NAN,
       "air:corr_length_x", -INF, INF, "m", "length", "Fig. 15"),
)  # fmt: skip

#: Vinningland et al. (PRL 99, 048001, 2007): the flow is invariant "under overall change of
#: spatial scale" (the grains and the cell scaled by one factor f). Each claim is on the exponent
#: a of a dimensionless measure against f (``examples/scale_invariance.py``): invariance is
#: a = 0, scored in |a| <= 0.1 (docs/validation.md: the seeds' scatter gives standard errors of
#: 0.05-0.10 on a over factors 0.5-2).
OVERALL_SCALE_CLAIMS: tuple[Claim, ...] = tuple(
    _c(f"overall_{key}", "overall_scale", f"overall scale invariance: {text} (exponent in f)",
       "0 (Vinningland et al. 2007)", 0.0, f"overall:{measure}", -0.1, 0.1,
       source="PRL 99, 048001")
    for key, measure, text in (
        ("kW_ux", "kW_ux", "⟨k⟩ W of u_x"),
        ("kW_uy", "kW_uy", "⟨k⟩ W of u_y"),
        ("kW_rho", "kW_rho", "⟨k⟩ W of rho_d"),
        ("xi", "xi_x", "correlation length / W"),
        ("speed", "v_i/u_D", "interface speed / Darcy speed u_D"),
        ("duration", "T u_D/H", "duration of the fall in Darcy times H/u_D"),
    )
)  # fmt: skip


def score_overall_scale(exponents: Mapping[str, tuple[float, float]]) -> list[dict[str, Any]]:
    """The claims of :data:`OVERALL_SCALE_CLAIMS` scored on ``exponents``: ``{measure: (a,
    standard error)}`` as fitted by ``examples/scale_invariance.py`` (a dimensionless, the
    measure's name after ``overall:``). One row per claim: ``claim``, ``text``, ``paper``,
    ``rule``, ``exponent``, ``sem``, ``verdict`` (:func:`verdict`; "n/a" where not measured)."""
    rows = []
    for c in OVERALL_SCALE_CLAIMS:
        a, se = exponents.get(c.quantity.split(":", 1)[1], (NAN, NAN))
        rows.append({"claim": c.id, "text": c.text, "paper": c.paper, "rule": c.rule,
                     "exponent": float(a), "sem": float(se),
                     "verdict": verdict(a, se, c)})  # fmt: skip
    return rows


#: the claim families, in the order of the figures
FAMILIES = ("wavenumber", "spectral_width", "dynamics", "histograms", "mixing", "reynolds",
            "scale")  # fmt: skip
BY_ID: dict[str, Claim] = {c.id: c for c in CLAIMS}


def verdict(value: float, sem: float, claim: Claim) -> str:
    """ "yes", "no", "marginal", "n/a" or "info" for ``value`` ± ``sem`` against the window of
    ``claim`` (see the module docstring; ``K_SIGMA`` standard errors; NaN sem counts as 0)."""
    lo, hi = claim.lo, claim.hi
    if lo == -INF and hi == INF:
        return "info"
    if value is None or not math.isfinite(float(value)):
        return "n/a"
    v = float(value)
    e = K_SIGMA * float(sem) if sem is not None and math.isfinite(float(sem)) else 0.0
    e = abs(e)
    if lo <= v <= hi:
        return "yes" if min(v - lo, hi - v) >= e else "marginal"
    return "no" if max(lo - v, v - hi) > e else "marginal"


def _get(s: Mapping[str, Any] | xr.Dataset | None, key: str) -> tuple[float, float]:
    """(value, sem) of ``key`` in a summary (``key_sem`` if present, else NaN); "a|b" falls
    back on b where a is NaN."""
    for k in key.split("|"):
        if s is None or k not in s:
            continue
        v = float(np.asarray(s[k]))
        if math.isfinite(v):
            e = float(np.asarray(s[f"{k}_sem"])) if f"{k}_sem" in s else NAN
            return v, e
    return NAN, NAN


def combine_cases(kind: str, a: tuple[float, float], w: tuple[float, float]) -> tuple[float, float]:
    """The value and sem of a two-case quantity: "ratio" (w / a) or "diff" (w - a)."""
    (va, ea), (vw, ew) = a, w
    if kind == "ratio":
        if not (math.isfinite(va) and math.isfinite(vw)) or va == 0:
            return NAN, NAN
        r = vw / va
        if vw == 0:
            return r, abs(ew / va)
        return r, abs(r) * math.sqrt((ea / va) ** 2 + (ew / vw) ** 2)
    return vw - va, math.sqrt(ea**2 + ew**2)


def claim_value(claim: Claim, air: Any, water: Any) -> tuple[float, float]:
    """(value, sem) of a per-scale claim from the air and water summaries (mappings or
    datasets of scalars, with optional ``<v>_sem``). NaN for ``exponent`` claims."""
    kind, _, var = claim.quantity.partition(":")
    if kind == "air":
        return _get(air, var)
    if kind == "water":
        return _get(water, var)
    if kind in ("ratio", "diff"):
        return combine_cases(kind, _get(air, var), _get(water, var))
    return NAN, NAN


def scorecard(air: xr.Dataset, water: xr.Dataset) -> list[dict[str, Any]]:
    """Rows comparing our air and water summaries with the paper's claims at one scale.

    Each row: ``id``, ``family``, ``claim`` (text), ``paper`` (text), ``ours`` (the claim's
    value), ``sem`` (its standard error: from ``<v>_sem`` of an ensemble's summary, NaN for one
    run), ``air``, ``water`` (the case values, or NaN), ``verdict`` (:func:`verdict`), ``rule``
    (the window), ``lo``, ``hi``, ``flag`` ("no error bar" where the sem is NaN). The study's
    exponent claims are left out (they need several scales).
    """
    rows = []
    for c in CLAIMS:
        if c.target != "value":
            continue
        v, e = claim_value(c, air, water)
        var = c.quantity.partition(":")[2]
        kind = c.quantity.partition(":")[0]
        a = _get(air, var)[0] if kind != "water" else NAN
        w = _get(water, var)[0] if kind != "air" else NAN
        vd = verdict(v, e, c)
        flag = "no error bar" if math.isfinite(v) and not math.isfinite(e) else ""
        rows.append({"id": c.id, "family": c.family, "claim": c.text, "paper": c.paper,
                     "ours": v, "sem": e, "air": a, "water": w, "verdict": vd, "rule": c.rule,
                     "lo": c.lo, "hi": c.hi, "flag": flag})  # fmt: skip
    return rows


ROW_KEYS = ("id", "family", "claim", "paper", "ours", "sem", "air", "water", "verdict", "rule",
            "lo", "hi", "flag")  # fmt: skip
_NUM = ("ours", "sem", "air", "water", "lo", "hi")


def write_scorecard(rows: list[dict[str, Any]], directory: str | Path) -> list[Path]:
    """Write the one-scale scorecard as ``scorecard.csv`` and ``scorecard.nc``; returns them."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "scorecard.csv", "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(ROW_KEYS))
        wr.writeheader()
        for r in rows:
            wr.writerow({k: r.get(k, "") for k in ROW_KEYS})
    ds = xr.Dataset(coords={"claim_index": np.arange(len(rows))})
    for k in ROW_KEYS:
        vals = [r.get(k, NAN if k in _NUM else "") for r in rows]
        ds[k] = ("claim_index", np.asarray(vals, np.float64 if k in _NUM else str))
    ds.to_netcdf(d / "scorecard.nc", engine="h5netcdf")
    return [d / "scorecard.csv", d / "scorecard.nc"]


def fmt(x: Any, e: Any = NAN) -> str:
    """``x`` (3 significant digits) and ``± e`` when e is finite; "-" for NaN."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(x):
        return "-"
    s = f"{x:.3g}"
    try:
        if math.isfinite(float(e)):
            s += f" ± {float(e):.2g}"
    except (TypeError, ValueError):
        pass
    return s


def format_scorecard(rows: list[dict[str, Any]]) -> str:
    """A plain-text table of the one-scale scorecard (value ± sem, verdict)."""
    lines = [f"{'claim':56s} {'paper':30s} {'air':>9s} {'water':>9s} {'ours':>16s}  verdict"]
    for r in rows:
        lines.append(
            f"{r['claim'][:56]:56s} {r['paper'][:30]:30s} {fmt(r['air']):>9s} "
            f"{fmt(r['water']):>9s} {fmt(r['ours'], r.get('sem', NAN)):>16s}  {r['verdict']}"
        )
    n = sum(r["verdict"] == "yes" for r in rows)
    scored = sum(r["verdict"] in ("yes", "no", "marginal") for r in rows)
    lines.append(f"{n} of {scored} scored claims hold (yes); windows: grainfall.analysis.scorecard")
    return "\n".join(lines)


def claims_markdown() -> str:
    """The claims table as markdown (quoted by docs/analysis.md)."""
    out = ["| id | family | claim | paper | quantity | window | source |",
           "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in CLAIMS:
        cells = [f"`{c.id}`", c.family, c.text, c.paper, f"`{c.quantity}`", c.rule, c.source]
        out.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    return "\n".join(out)
