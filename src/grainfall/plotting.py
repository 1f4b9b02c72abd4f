"""Every figure of grainfall (Niebling et al. 2010, Figs. 7 and 10-19, plus a summary figure).

This is the only module that imports matplotlib, lazily inside the functions and with the Agg
backend, so ``import grainfall`` never needs a display. Each figure function takes ``cases``, a
mapping of a label ("air", "water", a run name) to that case's analysis results (the dict of
datasets of :func:`grainfall.analysis.ensemble.analyze_run`, or an ensemble from ``combine``, whose
``<var>_std`` variables are drawn as error bars: one standard deviation over the runs), and writes
``<out>/<stem>.png`` and ``.pdf``. Axes are in mm and s; signed maps use the diverging RdBu_r map
centred on zero, positive maps viridis, each with a colour bar; histograms are semi-log.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "figure_names",
    "make_figures",
    "fig_relative_motion",
    "fig_mixing",
    "fig_maps",
    "fig_histograms",
    "fig_autocorrelation",
    "fig_wavenumber",
    "fig_front_velocity",
    "fig_fluid_acceleration",
    "fig_summary",
]

Results = Mapping[str, Any]
Cases = Mapping[str, Results]
MM = 1e3


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: Path, stem: str) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.png", out / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=110)
    fig.savefig(paths[1])
    _plt().close(fig)
    return paths


def _kind(res: Results) -> str:
    for ds in res.values():
        k = ds.attrs.get("kind")
        if k:
            return str(k)
    return "gas"


def _errorline(ax: Any, x: np.ndarray, ds: Any, var: str, label: str, **kw: Any) -> None:
    y = np.asarray(ds[var].values, np.float64)
    ax.plot(x, y, label=label, **kw)
    if f"{var}_std" in ds:
        s = np.asarray(ds[f"{var}_std"].values, np.float64)
        ok = np.isfinite(s) & np.isfinite(y)
        if np.any(ok):
            ax.errorbar(x[ok], y[ok], yerr=s[ok], fmt="none", capsize=2, alpha=0.6,
                        color=ax.lines[-1].get_color())  # fmt: skip


def _note(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9)


def _extent(ds: Any, xname: str = "x", yname: str = "y") -> list[float]:
    x = ds[xname].values * MM
    y = ds[yname].values * MM
    dx = (x[1] - x[0]) if x.size > 1 else 1.0
    dy = (y[1] - y[0]) if y.size > 1 else 1.0
    return [x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2]


def figure_names(kinds: list[str]) -> list[str]:
    """Stems of the figures :func:`make_figures` writes for cases of these kinds."""
    names = ["fig07_relative_motion", "fig10_mixing"]
    if "gas" in kinds:
        names += ["fig11_maps_air", "fig13_histograms_air"]
    if "liquid" in kinds:
        names += ["fig12_maps_water", "fig14_histograms_water"]
    names += [
        "fig15_autocorrelation",
        "fig16_mean_wavenumber",
        "fig17_sigma_k",
        "fig18_front_velocity",
        "fig19_fluid_acceleration",
        "fig20_summary",
    ]
    return names


def make_figures(cases: Cases, out: str | Path) -> list[Path]:
    """Write every figure for ``cases`` into ``out``; returns the files (PNG and PDF)."""
    out = Path(out)
    paths: list[Path] = []
    paths += fig_relative_motion(cases, out)
    paths += fig_mixing(cases, out)
    done: set[str] = set()
    for label, res in cases.items():
        kind = _kind(res)
        if kind in done:
            continue
        done.add(kind)
        tag = "water" if kind == "liquid" else "air"
        num_map, num_hist = (12, 14) if kind == "liquid" else (11, 13)
        paths += fig_maps(res, out, f"fig{num_map}_maps_{tag}", label)
        paths += fig_histograms(res, out, f"fig{num_hist}_histograms_{tag}", label)
    paths += fig_autocorrelation(cases, out)
    paths += fig_wavenumber(cases, out, "kmean", "fig16_mean_wavenumber")
    paths += fig_wavenumber(cases, out, "sigmak", "fig17_sigma_k")
    paths += fig_front_velocity(cases, out)
    paths += fig_fluid_acceleration(cases, out)
    paths += fig_summary(cases, out)
    return paths


def fig_relative_motion(cases: Cases, out: Path, stem: str = "fig07_relative_motion") -> list[Path]:
    """Fig. 7: fluid velocity/acceleration relative to the grains against the grains' own."""
    plt = _plt()
    fig, axs = plt.subplots(2, 2, figsize=(9, 7), constrained_layout=True)
    (a, b), (c, d) = axs
    any_data = False
    for label, res in cases.items():
        r = res.get("relative")
        if r is None:
            continue
        any_data = True
        ub = r["u_bin"].values
        ok = np.isfinite(r["vrel_of_u"].values)
        a.loglog(ub[ok] * 100, r["vrel_of_u"].values[ok] * 100, "o-", ms=3, label=label)
        ab = r["a_bin"].values
        ok = np.isfinite(r["arel_of_a"].values)
        b.loglog(ab[ok] * 100, r["arel_of_a"].values[ok] * 100, "o-", ms=3, label=label)
        _errorline(c, r["time"].values, r, "ratio_v", label, marker="o", ms=3)
        if r.sizes.get("time_a", 0):
            _errorline(d, r["time_a"].values, r, "ratio_a", label, marker="s", ms=3)
    for ax, (xl, yl) in zip(
        (a, b, c, d),
        [("|u| [cm/s]", "|v_f - u| [cm/s]"), ("|du/dt| [cm/s²]", "relative fluid accel. [cm/s²]"),
         ("t [s]", "|v_f - u| / |u|"), ("t [s]", "a_rel / a")],
        strict=True,
    ):  # fmt: skip
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
    for ax, tag in zip((a, b, c, d), "abcd", strict=True):
        ax.set_title(f"({tag})", loc="left")
    if any_data:
        for ax in (a, b):
            lo, hi = ax.get_xlim()
            ax.plot([lo, hi], [lo, hi], "k:", lw=0.8, label="equal")
        a.legend(fontsize=8)
    else:
        for ax in (a, b, c, d):
            _note(ax, "no fluid data in this run")
    fig.suptitle("Relative fluid motion against the grains (Fig. 7)")
    return _save(fig, out, stem)


def fig_mixing(cases: Cases, out: Path, stem: str = "fig10_mixing") -> list[Path]:
    """Fig. 10: layer colours at the start and at the end, and the Lacey index over time."""
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(n, 3, figsize=(11, 3.8 * n), constrained_layout=True, squeeze=False)
    for row, (label, res) in enumerate(cases.items()):
        lay = res.get("layers")
        if lay is not None:
            vmax = float(np.nanmax(lay["layer_map"].values)) if lay.sizes["snap"] else 1.0
            for col in range(min(2, lay.sizes["snap"])):
                ax = axs[row, col]
                im = ax.imshow(lay["layer_map"].values[col], origin="lower", cmap="viridis",
                               extent=_extent(lay), vmin=0, vmax=max(vmax, 1), aspect="equal",
                               interpolation="nearest")  # fmt: skip
                t = float(lay["snap"].values[col])
                ax.set_title(f"{label}: t = {t:.3g} s")
                ax.set_xlabel("x [mm]")
                ax.set_ylabel("y [mm]")
                fig.colorbar(im, ax=ax, label="colour layer", shrink=0.8)
        ax = axs[row, 2]
        mx = res["mixing"]
        t = mx["time"].values
        _errorline(ax, t, mx, "lacey", "Lacey", marker="o", ms=3)
        _errorline(ax, t, mx, "entropy", "entropy", marker="s", ms=3)
        ax.axhline(float(mx["sediment_lacey"].values), color="k", ls=":", lw=1,
                   label="final sediment (Lacey)")  # fmt: skip
        ax.set_ylim(-0.05, 1.1)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("mixing index (0 segregated, 1 mixed)")
        ax.set_title(f"{label}: mixing of the layers")
        ax.legend(fontsize=8)
    return _save(fig, out, stem)


def fig_maps(res: Results, out: Path, stem: str, label: str = "") -> list[Path]:
    """Figs. 11-12: u_x/max|u_x|, u_y/max|u_y| (RdBu_r) and rho_d/max rho_d (viridis) over time."""
    plt = _plt()
    f = res["fields"]
    nt = f.sizes["time"]
    fig, axs = plt.subplots(3, nt, figsize=(2.6 * nt + 1.2, 9), constrained_layout=True,
                            squeeze=False)  # fmt: skip
    ext = _extent(f)
    for j in range(nt):
        for row, (var, cmap, signed) in enumerate(
            (("ux", "RdBu_r", True), ("uy", "RdBu_r", True), ("rho_d", "viridis", False))
        ):
            v = np.asarray(f[var].values[j], np.float64)
            top = float(np.nanmax(np.abs(v))) if v.size else 0.0
            v = v / top if top > 0 else v
            ax = axs[row, j]
            ax.imshow(v, origin="lower", extent=ext, cmap=cmap, vmin=-1 if signed else 0,
                           vmax=1, aspect="equal", interpolation="nearest")  # fmt: skip
            if row == 0:
                ax.set_title(f"t = {float(f['time'].values[j]):.3g} s")
            ax.set_xlabel("x [mm]")
            if j == 0:
                ax.set_ylabel("y [mm]")
    for row, name in enumerate(("u_x / max|u_x|", "u_y / max|u_y|", "ρ_d / max ρ_d")):
        fig.colorbar(axs[row, -1].images[0], ax=axs[row, :].tolist(), label=name, shrink=0.9)
    fig.suptitle(f"Velocity and density fields, {label}")
    return _save(fig, out, stem)


def fig_histograms(res: Results, out: Path, stem: str, label: str = "") -> list[Path]:
    """Figs. 13-14: semi-log histograms of u_x/u_a and u_y/u_a at the histogram times."""
    plt = _plt()
    h = res["histograms"]
    sel = np.nonzero(np.asarray(h["is_hist_time"].values) > 0.5)[0] if "is_hist_time" in h else []
    if len(sel) == 0:
        sel = np.arange(h.sizes["time"])[-3:]
    fig, axs = plt.subplots(len(sel), 2, figsize=(9, 2.8 * len(sel) + 0.6),
                            constrained_layout=True, squeeze=False)  # fmt: skip
    x = h["bin"].values
    for r, i in enumerate(sel):
        for c, comp in enumerate(("ux", "uy")):
            ax = axs[r, c]
            p = np.asarray(h[f"p_{comp}"].values[i], np.float64)
            ok = p > 0
            ax.semilogy(x[ok], p[ok], "o-", ms=3, label=label)
            if f"p_{comp}_std" in h:
                s = np.asarray(h[f"p_{comp}_std"].values[i], np.float64)
                ax.errorbar(x[ok], p[ok], yerr=np.minimum(s[ok], 0.999 * p[ok]), fmt="none",
                            capsize=2, alpha=0.6)  # fmt: skip
            ax.set_xlabel(f"u_{comp[1]} / u_a")
            ax.set_ylabel("probability density")
            ax.set_title(f"t = {float(h['time'].values[i]):.3g} s")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle(f"Velocity-field histograms, {label} (error bars: std over runs)")
    return _save(fig, out, stem)


def fig_autocorrelation(cases: Cases, out: Path, stem: str = "fig15_autocorrelation") -> list[Path]:
    """Fig. 15: C_x(d) and C_y(d) (Eq. 32) at the map times, lags in mm."""
    plt = _plt()
    rows = []
    for label, res in cases.items():
        ac = res["autocorrelation"]
        rows += [(label, ac, "C_x"), (label, ac, "C_y")]
    nt = max(r[1].sizes["time"] for r in rows)
    fig, axs = plt.subplots(len(rows), nt, figsize=(2.5 * nt + 1.2, 2.6 * len(rows)),
                            constrained_layout=True, squeeze=False)  # fmt: skip
    for r, (label, ac, var) in enumerate(rows):
        ext = _extent(ac, "lag_x", "lag_y")
        for j in range(nt):
            ax = axs[r, j]
            if j >= ac.sizes["time"]:
                ax.axis("off")
                continue
            im = ax.imshow(ac[var].values[j], origin="lower", extent=ext, cmap="RdBu_r",
                           vmin=-1, vmax=1, aspect="equal", interpolation="nearest")  # fmt: skip
            ax.set_title(f"{label} {var}, t = {float(ac['time'].values[j]):.3g} s", fontsize=8)
            ax.set_xlabel("d_x [mm]")
            if j == 0:
                ax.set_ylabel("d_y [mm]")
        fig.colorbar(im, ax=axs[r, :].tolist(), label=var + "(d)", shrink=0.9)
    fig.suptitle("2D autocorrelation of the velocity field (Eq. 32)")
    return _save(fig, out, stem)


def fig_wavenumber(cases: Cases, out: Path, which: str, stem: str) -> list[Path]:
    """Figs. 16-17: <k> (Eq. 33) or sigma_k (Eq. 34) against time for u_x, u_y and rho_d."""
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(n, 3, figsize=(11, 3.2 * n), constrained_layout=True, squeeze=False)
    sym = "⟨k⟩" if which == "kmean" else "σ_k"
    for r, (label, res) in enumerate(cases.items()):
        sp = res["spectra"]
        t = sp["time"].values
        for c, (v, name) in enumerate((("ux", "u_x"), ("uy", "u_y"), ("rho_d", "ρ_d"))):
            ax = axs[r, c]
            var = f"{which}_{v}"
            if var in sp:
                sp2 = sp.copy()
                sp2[var] = sp[var] * 1e-3
                if f"{var}_std" in sp:
                    sp2[f"{var}_std"] = sp[f"{var}_std"] * 1e-3
                _errorline(ax, t, sp2, var, label, marker="o", ms=3)
            else:
                _note(ax, f"no {name}")
            t_end = float(t[-1]) if t.size else 0.0
            ax.axvline(0.25 * t_end, color="0.6", ls=":", lw=1)
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"{sym} of {name} [rad/mm]")
            ax.set_title(f"{label}: {name}")
    fig.suptitle(f"{sym} of the row power spectra below the upper surface "
                 "(dotted: first quarter)")  # fmt: skip
    return _save(fig, out, stem)


def fig_front_velocity(cases: Cases, out: Path, stem: str = "fig18_front_velocity") -> list[Path]:
    """Fig. 18: u_y mu of the ten lowest grains until the first impact."""
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(1, n, figsize=(4.6 * n, 3.6), constrained_layout=True, squeeze=False)
    for c, (label, res) in enumerate(cases.items()):
        fr = res["front"]
        ax = axs[0, c]
        if fr.sizes.get("time", 0):
            _errorline(ax, fr["time"].values, fr, "uy_mu", label, marker="o", ms=3)
        else:
            _note(ax, "no snapshot before impact")
        ti = float(fr.attrs.get("first_impact_time", np.nan))
        ax.set_title(f"{label}: first impact at {ti:.3g} s" if np.isfinite(ti) else label)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("u_y µ [Pa m]")
    fig.suptitle("Vertical velocity x viscosity of the ten lowest grains (Fig. 18)")
    return _save(fig, out, stem)


def fig_fluid_acceleration(
    cases: Cases, out: Path, stem: str = "fig19_fluid_acceleration"
) -> list[Path]:
    """Fig. 19: a_f = -dP/dy / (rho rho_m) of the ten lowest grains against g and g'."""
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(1, n, figsize=(4.6 * n, 3.6), constrained_layout=True, squeeze=False)
    for c, (label, res) in enumerate(cases.items()):
        fr = res["front"]
        ax = axs[0, c]
        if fr.sizes.get("time", 0) and np.any(np.isfinite(fr["af_y"].values)):
            _errorline(ax, fr["time"].values, fr, "af_y", "a_f", marker="o", ms=3)
        else:
            _note(ax, "no pressure gradient in this run")
        g = float(fr.attrs.get("gravity", 9.81))
        ge = float(fr.attrs.get("reduced_gravity", g))
        ax.axhline(g, color="k", ls="--", lw=1, label="g")
        ax.axhline(ge, color="0.5", ls=":", lw=1, label="g' = g(1 - ρ_f/ρ_m)")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("a_f [m/s²] (upward)")
        ax.set_title(label)
        ax.legend(fontsize=8)
    fig.suptitle("Fluid acceleration of the ten lowest grains (Fig. 19)")
    return _save(fig, out, stem)


def fig_summary(cases: Cases, out: Path, stem: str = "fig20_summary") -> list[Path]:
    """Extra: Re_h, interface height, max grain speed, upward fraction, u_a and Lacey index."""
    plt = _plt()
    fig, axs = plt.subplots(2, 3, figsize=(12, 6.5), constrained_layout=True)
    axs = axs.ravel()
    for label, res in cases.items():
        m = res["motion"]
        t = m["time"].values
        t_end = float(t[-1]) if t.size and t[-1] > 0 else 1.0
        if "reynolds" in res:
            re = res["reynolds"]
            _errorline(axs[0], re["time"].values / t_end, re, "Re_h_p99", label, marker=".")
        m2 = m.copy()
        m2["interface_y"] = m["interface_y"] * MM
        if "interface_y_std" in m:
            m2["interface_y_std"] = m["interface_y_std"] * MM
        _errorline(axs[1], t / t_end, m2, "interface_y", label, marker=".")
        _errorline(axs[2], t / t_end, m, "max_speed", label, marker=".")
        _errorline(axs[3], t / t_end, m, "up_fraction_grains", label, marker=".")
        _errorline(axs[4], t / t_end, m, "u_a", label, marker=".")
        mx = res["mixing"]
        _errorline(axs[5], mx["time"].values / t_end, mx, "lacey", label, marker=".")
    labels = ["Re_h (99th pct)", "upper surface [mm]", "max grain speed [m/s]",
              "upward fraction of moving grains", "u_a [m/s] (Eq. 8)", "Lacey index"]  # fmt: skip
    for ax, yl in zip(axs, labels, strict=True):
        ax.set_xlabel("t / t_end")
        ax.set_ylabel(yl)
        ax.legend(fontsize=8)
    axs[2].set_yscale("log")
    fig.suptitle("Summary over time (time in units of each run's last snapshot)")
    return _save(fig, out, stem)


# =============================================================================================
# CIV figures (Figs. 3-4 of the paper and CIV quiver maps)
# =============================================================================================
def _save_civ(fig, path: str | Path) -> list[Path]:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for suffix in (".png", ".pdf"):
        q = p.with_suffix(suffix)
        fig.savefig(q, dpi=150, bbox_inches="tight")
        out.append(q)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return out


def plot_velocity_field(
    ds: Any,
    path: str | Path,
    time_index: int = 0,
    step: int | None = None,
    title: str | None = None,
) -> list[Path]:
    """Speed colour map with a quiver of a velocity-field dataset; writes PNG and PDF."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    f = ds.isel(time=time_index)
    ux, uy = f.ux.values, f.uy.values
    x, y = f.x.values * 1e3, f.y.values * 1e3
    speed = np.hypot(ux, uy)
    step = step or max(1, min(ux.shape) // 40)
    fig, ax = plt.subplots(figsize=(5, 5 * len(y) / max(len(x), 1) + 0.5))
    im = ax.pcolormesh(x, y, speed, shading="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label="|u| [m/s]")
    sl = (slice(None, None, step), slice(None, None, step))
    ax.quiver(x[::step], y[::step], ux[sl], uy[sl], color="w", angles="xy")
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    if title:
        ax.set_title(title)
    return _save_civ(fig, path)


def plot_civ_test_fields(result: Any, path: str | Path, step: int | None = None) -> list[Path]:
    """Fig. 3: the simulation's averaged field (left) and the CIV field (right), same arrows."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    f = result.fields
    x, y = f.x.values * 1e3, f.y.values * 1e3
    step = step or max(1, min(len(x), len(y)) // 30)
    sl = (slice(None, None, step), slice(None, None, step))
    umax = float(np.nanmax(np.hypot(f.ux_sim.values, f.uy_sim.values)[sl]))
    spacing = step * (x[1] - x[0]) if len(x) > 1 else 1.0  # arrow spacing [mm]
    scale = umax / (0.9 * spacing) if umax > 0 else 1.0  # (m/s) per mm: longest arrow 0.9 spacing
    fig, axes = plt.subplots(1, 2, figsize=(10, 5 * len(y) / max(len(x), 1) + 0.8), sharey=True)
    for ax, (name, u, v) in zip(
        axes,
        (("simulation", f.ux_sim, f.uy_sim), ("CIV", f.ux_civ, f.uy_civ)),
        strict=True,
    ):
        ax.quiver(
            x[::step], y[::step], u.values[sl], v.values[sl], angles="xy", scale_units="xy",
            scale=scale, width=0.003,
        )  # fmt: skip
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("x [mm]")
    axes[0].set_ylabel("y [mm]")
    fig.suptitle(
        f"CIV test: sigma_u = {result.sigma_u:.3f}, alpha = {result.alpha_deg:.2f} deg "
        f"(paper 0.19, 6.07 deg)"
    )
    return _save_civ(fig, path)


def plot_civ_test_histograms(result: Any, path: str | Path) -> list[Path]:
    """Fig. 4: histograms of u_x/u_a (a) and u_y/u_a (b), CIV and simulation, semi-log."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    h = result.histograms
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, comp, label in zip(axes, ("x", "y"), ("(a)", "(b)"), strict=True):
        centres = h[f"bin_{comp}"].values
        for src, style in (("civ", "o-"), ("sim", "s--")):
            p = h[f"p_{comp}_{src}"].values
            ax.semilogy(centres[p > 0], p[p > 0], style, ms=3, label=src)
        ax.set_xlabel(f"u_{comp} / u_a")
        ax.set_ylabel("P")
        ax.set_title(label)
        ax.legend()
    return _save_civ(fig, path)
