"""Figs. 11-17 with an experiment and a simulation together, as in Niebling et al. (2010).

:func:`compare_figures` takes the results of both sides (:func:`grainfall.analysis.experiment.
analyze_experiment` of a recording, :func:`grainfall.analysis.ensemble.analyze_run` of a run, or
an ensemble of either from :func:`grainfall.analysis.ensemble.combine`, whose ``<var>_std`` are
drawn as bands of ± one standard deviation over the recordings / runs) and writes, as PNG and
PDF: the maps of Fig. 11 (air) or 12 (water) in two blocks of rows (the experiment's u_x, u_y,
rho_d, then the simulation's), the histograms of Fig. 13/14 overlaid per sample, C_x and C_y of
Fig. 15 (rows per side), <k> and sigma_k of Figs. 16-17 overlaid, and the front height against
time. The experiment is drawn in blue (C0), the simulation in orange (C1); axes in mm and s.

matplotlib comes through :func:`grainfall.plotting._plt` (``grainfall.plotting`` is the only
module that imports it).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from grainfall.plotting import (
    MM,
    _band,
    _extent,
    _f,
    _kind,
    _lab,
    _n_samples,
    _note,
    _plt,
    _sample_title,
    _save,
)
from grainfall.plotting_panels import series_gap

__all__ = ["compare_figure_names", "compare_figures", "fig_maps_compare",
           "fig_histograms_compare", "fig_autocorrelation_compare", "fig_wavenumber_compare",
           "fig_front_compare"]  # fmt: skip

Results = Mapping[str, Any]
#: colours of the two sides
EXP_COLOR, SIM_COLOR = "C0", "C1"


def _nums(kind: str) -> tuple[str, int, int]:
    return ("water", 12, 14) if kind == "liquid" else ("air", 11, 13)


def compare_figure_names(kind: str) -> list[str]:
    """Stems of the figures :func:`compare_figures` writes for an experiment of this ``kind``
    ("gas" or "liquid", :func:`grainfall.analysis.ensemble.case_kind`)."""
    tag, nm, nh = _nums(kind)
    return [f"fig{nm}_maps_{tag}", f"fig{nh}_histograms_{tag}", "fig15_autocorrelation",
            "fig16_mean_wavenumber", "fig17_sigma_k", "front_height"]  # fmt: skip


def _runs(res: Results) -> int:
    return int(_f(res["summary"].attrs.get("n_runs", 1)) or 1)


def compare_figures(
    exp_results: Results,
    sim_results: Results,
    out: str | Path,
    exp_label: str = "experiment",
    sim_label: str = "simulation",
) -> list[Path]:
    """Write the comparison figures (:func:`compare_figure_names`) into ``out``; returns the
    files (PNG and PDF). The figure numbers follow the experiment's kind (air: 11 and 13)."""
    out = Path(out)
    tag, nm, nh = _nums(_kind(exp_results))
    sides = ((exp_label, exp_results, EXP_COLOR), (sim_label, sim_results, SIM_COLOR))
    paths = fig_maps_compare(sides, out, f"fig{nm}_maps_{tag}")
    paths += fig_histograms_compare(sides, out, f"fig{nh}_histograms_{tag}")
    paths += fig_autocorrelation_compare(sides, out)
    paths += fig_wavenumber_compare(sides, out, "kmean", "fig16_mean_wavenumber")
    paths += fig_wavenumber_compare(sides, out, "sigmak", "fig17_sigma_k")
    paths += fig_front_compare(sides, out)
    return paths


def _missing(ax: Any, ds: Any, j: int) -> None:
    """Say in an empty slot of a grid of maps why sample j is not there."""
    import textwrap

    ax.set_xticks([])
    ax.set_yticks([])
    text = (f"no sample {j + 1}: only {_n_samples(ds)} distinct snapshot(s) with enough moving "
            "points in the dynamic region")  # fmt: skip
    ax.text(0.5, 0.5, textwrap.fill(text, 20), ha="center", va="center", transform=ax.transAxes,
            fontsize=7)  # fmt: skip


def _first_run(res: Results, experiment: bool) -> str:
    """ " (first recording)" / " (first run)": the maps of an ensemble are its first member's."""
    return (" (first recording)" if experiment else " (first run)") if _runs(res) > 1 else ""


def _panels(nrows: int, ncols: int, w: float, h: float, title: str, top: float = 1.3) -> tuple:
    """A figure of ``nrows`` x ``ncols`` panels of ``w`` x ``h`` inches placed by hand (a layout
    engine takes seconds for a grid of maps), with a colour-bar slot right of each row and
    ``title`` above; returns (figure, axes (nrows, ncols), colour-bar axes (nrows,))."""
    plt = _plt()
    left, bottom, wgap, hgap, cbgap, cbw, right = 0.75, 0.45, 0.45, 0.8, 0.2, 0.12, 0.95
    W = left + ncols * w + (ncols - 1) * wgap + cbgap + cbw + right
    H = top + nrows * h + (nrows - 1) * hgap + bottom
    fig = plt.figure(figsize=(W, H))
    axs = np.empty((nrows, ncols), dtype=object)
    cax = []
    for r in range(nrows):
        y0 = H - top - (r + 1) * h - r * hgap
        for c in range(ncols):
            axs[r, c] = fig.add_axes(((left + c * (w + wgap)) / W, y0 / H, w / W, h / H))
        x0 = left + ncols * w + (ncols - 1) * wgap + cbgap
        cax.append(fig.add_axes((x0 / W, (y0 + 0.05 * h) / H, cbw / W, 0.9 * h / H)))
    fig.suptitle(title, y=1 - 0.12 / H, va="top", fontsize=9)
    return fig, axs, cax


def _settle(fig: Any) -> Any:
    """Run the figure's constrained layout once and fix it: saving as PNG and PDF then does not
    lay the figure out twice more (seconds for a figure of many panels)."""
    eng = fig.get_layout_engine()
    if eng is not None:
        eng.execute(fig)
        fig.set_layout_engine("none")
    return fig


def _colorbar(fig: Any, cax: Any, im: Any, label: str) -> None:
    if im is None:
        cax.set_axis_off()  # a row without any map: no scale to show
        return
    fig.colorbar(im, cax=cax, label=label)
    cax.tick_params(labelsize=6)
    cax.yaxis.label.set_size(7)


def fig_maps_compare(sides: Any, out: Path, stem: str) -> list[Path]:
    """Figs. 11-12 side by side: rows u_x/max|u_x|, u_y/max|u_y| (RdBu_r) and rho_d/max rho_d
    (viridis) of the experiment, then the same of the simulation; columns at the map samples
    (fractions of each side's dynamic region). Each map is normalised by its own maximum, as in
    :func:`grainfall.plotting.fig_maps`; every panel shows the whole cell (grey: outside the
    velocity-field grid, e.g. the CIV's margin of i + l pixels)."""
    nt = max(max(_n_samples(res["fields"]) for _, res, _ in sides), 1)
    f0 = sides[0][1]["fields"]
    width, height = (_f(f0.attrs.get(k, np.nan)) for k in ("width", "height"))
    if not (width > 0 and height > 0):
        ext = _extent(f0)
        width, height = ext[1] / MM, ext[3] / MM
    w = 2.1
    h = float(np.clip(w * height / width, 1.2, 4.5))
    title = ("Velocity and density fields: experiment (top three rows) and simulation (bottom "
             "three); each map over its maximum\n(ρ_d: the experiment's packing is 1, the "
             "simulation's ≈ 0.8; grey: outside the velocity-field grid)")  # fmt: skip
    fig, axs, cax = _panels(6, nt, w, h, title)
    rows = (("ux", "RdBu_r", True, "u_x / max|u_x|"), ("uy", "RdBu_r", True, "u_y / max|u_y|"),
            ("rho_d", "viridis", False, "ρ_d / max ρ_d"))  # fmt: skip
    for b, (label, res, _) in enumerate(sides):
        f = res["fields"]
        ext = _extent(f)
        for r, (var, cmap, signed, name) in enumerate(rows):
            im = None
            for j in range(nt):
                ax = axs[3 * b + r, j]
                ax.tick_params(labelsize=6)
                if j == 0:
                    ax.set_ylabel(f"{label}\ny [mm]", fontsize=7)
                if j >= _n_samples(f):
                    _missing(ax, f, j)
                    continue
                ax.set_xlabel("x [mm]", fontsize=7, labelpad=1)
                v = np.asarray(f[var].values[j], np.float64)
                top = float(np.nanmax(np.abs(v))) if v.size else 0.0
                v = v / top if top > 0 else v
                ax.set_facecolor("0.8")
                im = ax.imshow(v, origin="lower", extent=ext, cmap=cmap, vmin=-1 if signed else 0,
                               vmax=1, aspect="equal", interpolation="nearest")  # fmt: skip
                ax.set_xlim(0, width * MM)
                ax.set_ylim(0, height * MM)
                if r == 0:
                    ax.set_title(
                        f"{label}{_first_run(res, b == 0)}\n{_sample_title(f, j)}", fontsize=7
                    )
            _colorbar(fig, cax[3 * b + r], im, f"{label}: {name}")
    return _save(fig, out, stem)


def _hist_line(ax: Any, h: Any, comp: str, r: int, label: str, color: str,
               var: str | None = None) -> str:  # fmt: skip
    """Draw one side's histogram ``var`` (default ``p_<comp>``; ``p_<comp>_fine``: its fine
    bins) of sample row r with its band; returns "" or why nothing was drawn."""
    var = var or f"p_{comp}"
    if "sample" not in h.dims or r >= _n_samples(h) or var not in h:
        return "no histogram sample"
    x = np.asarray(h["bin_fine" if var.endswith("_fine") else "bin"].values, np.float64)
    p = np.asarray(h[var].values[r], np.float64)
    ok = np.isfinite(p) & (p > 0)
    if np.count_nonzero(ok) < 2:
        return "nothing moving at this time (degenerate)"
    ax.semilogy(x[ok], p[ok], "o-", ms=2.5, lw=1, color=color, label=label)
    if f"{var}_std" in h:
        s = np.nan_to_num(np.asarray(h[f"{var}_std"].values[r], np.float64)[ok])
        if np.any(s > 0):
            lo = np.maximum(p[ok] - s, 0.05 * p[ok])
            ax.fill_between(
                x[ok],
                lo,
                p[ok] + s,
                color=color,
                alpha=0.25,
                lw=0,
                label=f"{label}: ± std over {_f(h.attrs.get('n_runs', 1)):.0f}",
            )
    return ""


def fig_histograms_compare(sides: Any, out: Path, stem: str) -> list[Path]:
    """Figs. 13-14 side by side: semi-log histograms of u_x/u_a and u_y/u_a of the moving points
    below the surface, both sides overlaid in each sample row (bands: ± std over the recordings
    or runs); the rows are the histogram samples (1/3, 1/2, 5/6 of each dynamic region). Where a
    sample of either side fills only a few bins, both are drawn on the fine bins
    (:func:`grainfall.analysis.statistics.resolving_bins`), said in the title."""
    from grainfall.analysis.statistics import resolving_bins

    plt = _plt()
    ns = max(max(_n_samples(res["histograms"]) if "sample" in res["histograms"].dims else 0
                 for _, res, _ in sides), 1)  # fmt: skip
    fig, axs = plt.subplots(ns, 2, figsize=(10, 3.0 * ns + 0.8), constrained_layout=True,
                            squeeze=False)  # fmt: skip
    for r in range(ns):
        titles = []
        for label, res, _ in sides:
            h = res["histograms"]
            ok = "sample" in h.dims and r < _n_samples(h)
            titles.append(f"{label}: {_sample_title(h, r) if ok else 'no sample'}")
        for c, comp in enumerate(("ux", "uy")):
            ax = axs[r, c]
            _lab(ax, f"u_{comp[1]} / u_a", "probability density")
            # common bins: the fine ones where a sample of either side is a few bins wide
            hs = [res["histograms"] for _, res, _ in sides]
            var = resolving_bins(hs, comp, r)
            fine = ""
            if var.endswith("_fine"):
                xf = hs[0]["bin_fine"].values
                fine = f"\nboth on bins {abs(xf[1] - xf[0]):.2g} u_a (narrow)"
            ax.set_title("\n".join(titles) + fine, fontsize=7)
            why = [(label, _hist_line(ax, res["histograms"], comp, r, label, col, var))
                   for label, res, col in sides]  # fmt: skip
            if all(w for _, w in why):
                _note(ax, "\n".join(f"{lab}: {w}" for lab, w in why))
                continue
            for k, (lab, w) in enumerate(why):
                if w:
                    ax.text(0.02, 0.97 - 0.07 * k, f"{lab}: {w}", transform=ax.transAxes,
                            fontsize=7, va="top")  # fmt: skip
            lim = max(float(np.nanmax(np.abs(ax.dataLim.intervalx))), 1.0)
            ax.set_xlim(-lim, lim)
            ax.legend(fontsize=6, loc="upper right")
    region = sides[0][1]["histograms"].attrs.get("region", "moving points")
    fig.suptitle(f"Velocity-field histograms, experiment and simulation: {region}", fontsize=10)
    return _save(_settle(fig), out, stem)


def fig_autocorrelation_compare(sides: Any, out: Path,
                                stem: str = "fig15_autocorrelation") -> list[Path]:  # fmt: skip
    """Fig. 15 side by side: C_x(d) and C_y(d) (Eq. 32) at the map samples, the experiment's two
    rows above the simulation's; lags in mm, the same lag range for both."""
    rows = [(label, res, var) for label, res, _ in sides for var in ("C_x", "C_y")]
    nt = max(max(_n_samples(res["autocorrelation"]) for _, res, _ in sides), 1)
    exts = np.asarray([_extent(res["autocorrelation"], "lag_x", "lag_y") for _, res, _ in sides])
    lx, ly = float(np.max(np.abs(exts[:, :2]))), float(np.max(np.abs(exts[:, 2:])))
    w = 2.1
    h = float(np.clip(w * ly / lx, 1.2, 4.0)) if lx > 0 else w
    title = ("2D autocorrelation of the velocity field (Eq. 32): experiment (top two rows) and "
             "simulation (bottom two)")  # fmt: skip
    fig, axs, cax = _panels(len(rows), nt, w, h, title)
    for r, (label, res, var) in enumerate(rows):
        ac = res["autocorrelation"]
        ext = _extent(ac, "lag_x", "lag_y")
        im = None
        for j in range(nt):
            ax = axs[r, j]
            ax.tick_params(labelsize=6)
            if j == 0:
                ax.set_ylabel(f"{label}\nd_y [mm]", fontsize=7)
            if j >= _n_samples(ac):
                _missing(ax, ac, j)
                continue
            ax.set_title(f"{label} {var}\n{_sample_title(ac, j)}", fontsize=7)
            ax.set_xlabel("d_x [mm]", fontsize=7, labelpad=1)
            c = np.asarray(ac[var].values[j], np.float64)
            if not np.any(np.isfinite(c)):
                _note(ax, "nothing moving (degenerate)")
                continue
            ax.set_facecolor("0.8")
            im = ax.imshow(c, origin="lower", extent=ext, cmap="RdBu_r", vmin=-1, vmax=1,
                           aspect="equal", interpolation="nearest")  # fmt: skip
            ax.set_xlim(-lx, lx)
            ax.set_ylim(-ly, ly)
        _colorbar(fig, cax[r], im, f"{label}: {var}(d)")
    return _save(fig, out, stem)


def _event_lines(ax: Any, ds: Any, label: str, color: str) -> None:
    ti = _f(ds.attrs.get("t_first_impact"))
    if np.isfinite(ti):
        ax.axvline(ti, color=color, ls="--", lw=1, label=f"{label}: first impact")
    te = _f(ds.attrs.get("t_end_of_fall"))
    if np.isfinite(te) and te <= _f(ds.attrs.get("t_last", np.inf)) + 1e-9:
        ax.axvline(te, color=color, ls="-.", lw=1, label=f"{label}: end of the fall")


def fig_wavenumber_compare(sides: Any, out: Path, which: str, stem: str) -> list[Path]:
    """Figs. 16-17 side by side: <k> (Eq. 33) or sigma_k (Eq. 34) against time for u_x, u_y and
    rho_d, both sides overlaid (bands: ± std over the recordings / runs); each side's late
    window (after the first quarter of its fall) shaded in its colour, its mean as a line."""
    plt = _plt()
    fig, axs = plt.subplots(1, 3, figsize=(14, 4.2), constrained_layout=True, squeeze=False)
    sym = "⟨k⟩" if which == "kmean" else "σ_k"
    for c, (v, name) in enumerate((("ux", "u_x"), ("uy", "u_y"), ("rho_d", "ρ_d"))):
        ax = axs[0, c]
        var = f"{which}_{v}"
        why = []
        for label, res, col in sides:
            sp = res["spectra"]
            a = sp.attrs
            lo, hi = _f(a.get("window_late_start")), _f(a.get("window_late_end"))
            if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
                ax.axvspan(lo, hi, color=col, alpha=0.08, lw=0)
            _event_lines(ax, sp, label, col)
            if var not in sp or not _band(ax, sp["time"].values, sp, var, label, 1e-3,
                                          marker="o", ms=2, color=col):  # fmt: skip
                none = f"no finite {sym} of {name}"  # or one time only: no curve
                t = sp["time"].values
                why.append(f"{label}: {series_gap(t, sp[var] * 1e-3, none) if var in sp else none}")
                continue
            s = res.get("summary")
            if s is not None and var in s and np.isfinite(float(s[var])):
                m = float(s[var]) * 1e-3
                ax.hlines(m, lo, hi, colors=col, lw=2, label=f"{label}: late mean {m:.3g}")
        if len(why) == len(sides):
            _note(ax, "\n".join(why))
        elif why:
            ax.text(0.02, 0.97, "\n".join(why), transform=ax.transAxes, fontsize=7, va="top")
        _lab(ax, "t [s]", f"{sym} of {name} [rad/mm]", name)
        ax.legend(fontsize=6)
    fig.suptitle(f"{sym} of the row power spectra below the upper surface, experiment and "
                 "simulation (bands: ± std; shaded: each late window)", fontsize=10)  # fmt: skip
    return _save(_settle(fig), out, stem)


def _fit_line(ax: Any, m: Any, s: Any, label: str, color: str, common: bool) -> None:
    """The least-squares line of the density front from the flip to the first impact (the
    table's ``front_descent_speed``, dotted) or down to the common height (``common``: its
    ``front_speed_common``, dash-dotted)."""
    key = "front_speed_common" if common else "front_descent_speed"
    if key not in s or not np.isfinite(_f(s[key])):
        return
    v = _f(s[key])
    t = np.asarray(m["time"].values, np.float64)
    y = np.asarray(m["front_y"].values, np.float64)
    ok = (t >= _f(s.attrs.get("t_flip", 0.0))) & np.isfinite(y)
    if common:
        below = np.nonzero(ok & (y <= _f(s[key].attrs.get("y_stop"))))[0]
        end = t[below[0]] if below.size else np.inf
    else:
        ti = _f(s.attrs.get("t_first_impact"))
        end = ti if np.isfinite(ti) else np.inf
    ok &= t <= end
    if np.count_nonzero(ok) < 3:
        return
    b, a = np.polyfit(t[ok], y[ok], 1)
    tt = np.array([t[ok][0], t[ok][-1]])
    what = "to the common height" if common else "to its impact"
    ax.plot(tt, (a + b * tt) * MM, ls="-." if common else ":", lw=2.4 if common else 1.6,
            alpha=0.6 if common else 1.0, color=color,
            label=f"{label}: fit {what}, {v * 1e3:.3g} mm/s")  # fmt: skip


def fig_front_compare(sides: Any, out: Path, stem: str = "front_height") -> list[Path]:
    """The fall of both sides: (a) the density front (``motion.front_y``, the lower edge of the
    lowest dense row of rho_d on the velocity-field grid) against time, its least-squares
    descent from the flip to the side's first impact (the table's ``front_descent_speed``) and
    down to the common height of both (``front_speed_common``,
    :func:`grainfall.analysis.compare.common_front_speed`), and for a recording its front from
    the images (``front.y_low``, every frame until the impact); (b) the upper surface
    (``motion.interface_y``). Bands: ± std over the recordings / runs."""
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.4), constrained_layout=True, squeeze=False)
    a, b = axs[0]
    drawn = {"a": [], "b": []}
    for label, res, col in sides:
        m, s = res["motion"], res["summary"]
        t = m["time"].values
        _event_lines(a, m, label, col)
        _event_lines(b, m, label, col)
        if "front_y" in m and _band(a, t, m, "front_y", f"{label}: density front", MM,
                                    marker="o", ms=2.5, color=col):  # fmt: skip
            drawn["a"].append(label)
            _fit_line(a, m, s, label, col, common=False)
            _fit_line(a, m, s, label, col, common=True)
        fr = res.get("front")
        if fr is not None and fr.attrs.get("front_source", "").startswith("images"):
            if _band(a, fr["time"].values, fr, "y_low", f"{label}: front from the images", MM,
                     ls="-", lw=0.8, color=col, alpha=0.7):  # fmt: skip
                drawn["a"].append(label)
        if "interface_y" in m and _band(b, t, m, "interface_y", label, MM, marker="o", ms=2.5,
                                        color=col):  # fmt: skip
            drawn["b"].append(label)
    ys = [_f(res["summary"]["front_speed_common"].attrs.get("y_stop"))
          for _, res, _ in sides if "front_speed_common" in res["summary"]]  # fmt: skip
    if ys and np.isfinite(ys[0]):
        a.axhline(ys[0] * MM, color="0.5", lw=0.8, ls=(0, (4, 2)), label="the common height")
    for ax, key, what in ((a, "a", "front"), (b, "b", "upper surface")):
        if not drawn[key]:
            _note(ax, f"no {what} height in the data")
        ax.legend(fontsize=6, loc="upper right" if key == "a" else "best")
    _lab(a, "t [s]", "front height [mm]", "(a) the front: lowest dense row of ρ_d", loc="left")
    _lab(
        b,
        "t [s]",
        "upper surface [mm]",
        "(b) the upper surface: lower edge of the compact top layer",
        loc="left",
    )
    fig.suptitle("The fall, experiment and simulation (times from the flip)", fontsize=10)
    return _save(_settle(fig), out, stem)
