"""Invariance under an overall change of spatial scale (Vinningland et al., PRL 99, 048001, 2007;
issue 22, docs/validation.md), from the members of ``examples/sweep_scale_invariance.toml``.

Usage: python examples/scale_invariance.py SWEEP_DIR [--out DIR] [--reference 140e-6]

The members differ by one factor f on the grain diameter and the cell (``grains.diameter`` and
``cell.scale`` together; f = d / ``--reference``). Each member's analysis (``RUN/analysis``,
made here if missing) gives its summary; per f, the mean and standard error over the seeds of
the dimensionless measures that an invariant flow keeps:

- ``kW_ux``, ``kW_uy``, ``kW_rho``: the mean wave numbers of Eq. (33) over the late window
  times the cell width W;
- ``xi_x`` = horizontal correlation length / W (Fig. 12's 1/e length);
- ``v_i/u_D`` = the interface speed over the Darcy settling speed of the packing,
  u_D = kappa(rho_s) rho_s2D (rho_m - rho_f) g / mu at rho_s2D = 0.81 (docs/fluid.md): the
  speed unit of a flow driven by the permeability, which goes as d^2;
- ``T u_D/H`` = the duration of the fall (flip to the end of the fall) in Darcy times H / u_D.

and the exponent a of each measure against f (a least-squares fit of ln m = a ln f + b with
the seeds' scatter; invariance is a = 0). Writes ``scale_invariance.md`` and ``.csv`` to
``--out`` (default SWEEP_DIR/study), and the exponents scored as the scorecard's claims of
overall scale invariance (:data:`grainfall.analysis.scorecard.OVERALL_SCALE_CLAIMS`, window
|a| <= 0.1) in ``scale_invariance_claims.csv`` and the last table of the ``.md``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

RHO_S2D = 0.81  # the packing's bulk area fraction (docs/model.md)
MEASURES = ("kW_ux", "kW_uy", "kW_rho", "xi_x", "v_i/u_D", "T u_D/H")


def darcy_speed(cfg) -> float:
    """u_D [m/s] of a uniform packing at RHO_S2D (docs/fluid.md)."""
    from grainfall.fluid.permeability import RHO_S_3D_PER_2D, carman_kozeny

    drho = cfg.grains.density - cfg.fluid.density
    kappa = carman_kozeny(RHO_S_3D_PER_2D * RHO_S2D, cfg.mean_radius)
    return kappa * RHO_S2D * drho * cfg.time.gravity / cfg.fluid.viscosity


def measures(run_dir: Path) -> tuple[float, dict[str, float]]:
    """(grain diameter [m], the dimensionless measures) of one member."""
    import grainfall
    from grainfall.analysis.ensemble import (
        analysis_current,
        analyze_run,
        load_results,
        save_results,
    )

    run = grainfall.open_run(run_dir)
    if analysis_current(run):
        res = load_results(run.analysis_dir)
    else:
        res = analyze_run(run)
        save_results(res, run.analysis_dir)
    s = res["summary"]
    cfg = run.config
    w, h, u_d = cfg.width, cfg.height, darcy_speed(cfg)

    def g(name: str) -> float:
        return float(s[name]) if name in s else math.nan

    return cfg.grains.diameter, {
        "kW_ux": g("kmean_ux") * w,
        "kW_uy": g("kmean_uy") * w,
        "kW_rho": g("kmean_rho_d") * w,
        "xi_x": g("corr_length_x") / w,
        "v_i/u_D": abs(g("interface_speed")) / u_d,
        "T u_D/H": g("t_dynamic_end") * u_d / h,
    }


def exponent(f: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    """Slope a of ln m against ln f and its standard error (NaN if under 3 finite points or
    fewer than 2 factors)."""
    ok = np.isfinite(m) & (m > 0)
    if ok.sum() < 3 or np.unique(f[ok]).size < 2:
        return math.nan, math.nan
    x, y = np.log(f[ok]), np.log(m[ok])
    a, b = np.polyfit(x, y, 1)
    r = y - (a * x + b)
    dof = max(int(ok.sum()) - 2, 1)
    se = math.sqrt(float(r @ r) / dof / float(((x - x.mean()) ** 2).sum()))
    return float(a), se


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--reference", type=float, default=140e-6, help="d of f = 1 [m]")
    args = ap.parse_args()
    out = args.out or args.sweep / "study"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for meta in sorted(args.sweep.glob("*/seed=*/meta.json")):
        if json.loads(meta.read_text()).get("status") == "finished":
            d, m = measures(meta.parent)
            rows.append((d / args.reference, m))
    if not rows:
        raise SystemExit(f"error: {args.sweep}: no finished members")
    f = np.array([r[0] for r in rows])
    factors = sorted(set(f.round(6)))
    head = "| measure | " + " | ".join(f"f = {x:g}" for x in factors) + " | exponent a |"
    lines = [head, "|---|" + "---|" * (len(factors) + 1)]
    csv = ["measure,f,mean,sem,n"]
    exps: dict[str, tuple[float, float]] = {}
    for name in MEASURES:
        v = np.array([r[1][name] for r in rows])
        cells = []
        for x in factors:
            sel = v[(f.round(6) == x) & np.isfinite(v)]
            mean = float(sel.mean()) if sel.size else math.nan
            sem = float(sel.std(ddof=1) / math.sqrt(sel.size)) if sel.size > 1 else math.nan
            cells.append(f"{mean:.3g} ± {sem:.2g} ({sel.size})")
            csv.append(f"{name},{x:g},{mean},{sem},{sel.size}")
        a, se = exponent(f, v)
        exps[name] = (a, se)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {a:+.2f} ± {se:.2f} |")
    from grainfall.analysis.scorecard import score_overall_scale

    claims = score_overall_scale(exps)
    lines += ["", "| claim | paper | rule | exponent a | verdict |", "|---|---|---|---|---|"]
    lines += [f"| {c['text']} | {c['paper']} | {c['rule']} | {c['exponent']:+.2f} ± "
              f"{c['sem']:.2f} | {c['verdict']} |" for c in claims]  # fmt: skip
    rows_c = ["claim,text,paper,rule,exponent,sem,verdict"]
    rows_c += [f"{c['claim']},\"{c['text']}\",\"{c['paper']}\",{c['rule']},{c['exponent']},"
               f"{c['sem']},{c['verdict']}" for c in claims]  # fmt: skip
    (out / "scale_invariance_claims.csv").write_text("\n".join(rows_c) + "\n")
    text = "\n".join(lines) + "\n"
    (out / "scale_invariance.md").write_text(text)
    (out / "scale_invariance.csv").write_text("\n".join(csv) + "\n")
    print(f"{len(rows)} members, factors {', '.join(f'{x:g}' for x in factors)}")
    print(text)


if __name__ == "__main__":
    main()
