"""Every figure of grainfall (Niebling et al. 2010, Figs. 7 and 10-19, the scale study, CIV).

The only module that imports matplotlib (lazily, Agg backend). Each paper figure takes
``cases``: a label ("air", "water", a run name) -> that case's results (the datasets of
:func:`grainfall.analysis.ensemble.analyze_run`, or an ensemble from ``combine``, whose
``<var>_std`` are drawn as bands: ± one standard deviation over the seeds), and writes
``<out>/<stem>.png`` and ``.pdf``. Axes in mm and s; signed maps RdBu_r centred on zero, positive
maps viridis; histograms semi-log. Time axes show the events (first impact red dashed, end of
the fall black dash-dotted) and shade the window of the figure's statistic
(:class:`grainfall.analysis.events.Windows`); NaN (degenerate) values are not drawn, and a panel
without data says why. The scale study's figures are in :mod:`grainfall.plotting_study`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from grainfall.analysis.events import late_window_label
from grainfall.plotting_panels import band as _band
from grainfall.plotting_panels import finite_float as _f
from grainfall.plotting_panels import flat_map, series_gap, too_few_note
from grainfall.plotting_panels import legend as _legend
from grainfall.plotting_panels import note as _note

__all__ = ["figure_names", "make_figures", "fig_relative_motion", "fig_mixing", "fig_maps",
           "fig_histograms", "fig_autocorrelation", "fig_wavenumber", "fig_front_velocity",
           "fig_fluid_acceleration", "fig_summary"]  # fmt: skip

Results = Mapping[str, Any]
Cases = Mapping[str, Results]
MM = 1e3
WINDOW_LABEL = {"late": "after the first quarter", "pre_impact": "before the impact",
                "dynamic": "flip to end of the fall"}  # fmt: skip


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


#: the file formats every figure is written in (``figure_formats`` changes them for a block)
FIGURE_FORMATS: tuple[str, ...] = ("png", "pdf")
#: the formats ``--formats`` accepts
ALLOWED_FORMATS = ("png", "pdf", "svg")


def check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """The figure formats ``formats`` normalised (``".PNG"`` -> ``"png"``, no repeats); ValueError
    naming ``--formats`` and the allowed values for an unknown or empty list."""
    fmts = tuple(dict.fromkeys(str(f).lower().lstrip(".") for f in formats))
    bad = [f for f in fmts if f not in ALLOWED_FORMATS]
    if not fmts or bad:
        raise ValueError(
            f"--formats: {', '.join(bad) or 'none given'} (allowed: {', '.join(ALLOWED_FORMATS)})"
        )
    return fmts


@contextlib.contextmanager
def figure_formats(formats: Sequence[str]) -> Iterator[None]:
    """Write the figures made inside the block in ``formats`` (e.g. ``("png",)``: no PDF, which
    takes as long to draw as the PNG) instead of PNG and PDF."""
    global FIGURE_FORMATS
    fmts = check_formats(formats)
    before = FIGURE_FORMATS
    FIGURE_FORMATS = fmts
    try:
        yield
    finally:
        FIGURE_FORMATS = before


def _save(fig: Any, out: Path, stem: str) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.{f}" for f in FIGURE_FORMATS]
    for p in paths:  # raster at 110 dpi, vector formats at the figure's own
        fig.savefig(p, dpi=110 if p.suffix == ".png" else "figure")
    _plt().close(fig)
    return paths


def _kind(res: Results) -> str:
    return next((str(ds.attrs["kind"]) for ds in res.values() if ds.attrs.get("kind")), "gas")


def _events(ax: Any, ds: Any, window: str | None = None, end: bool = True,
            color: str | None = None, prefix: str = "") -> None:  # fmt: skip
    """Draw the events of ``ds.attrs`` (first impact, end of the fall) and shade ``window``."""
    a = ds.attrs
    if window and f"window_{window}_start" in a:
        lo, hi = _f(a[f"window_{window}_start"]), _f(a[f"window_{window}_end"])
        what = late_window_label(a) if window == "late" else WINDOW_LABEL.get(window, window)
        if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
            ax.axvspan(lo, hi, color="0.88", zorder=0, label=f"window: {what}")
    ti, te = _f(a.get("t_first_impact")), _f(a.get("t_end_of_fall"))
    if np.isfinite(ti):
        ax.axvline(ti, color=color or "C3", ls="--", lw=1, label=f"{prefix}first impact")
    if end and np.isfinite(te) and te <= _f(a.get("t_last", np.inf)) + 1e-9:
        ax.axvline(te, color=color or "k", ls="-.", lw=1, label=f"{prefix}end of the fall")


def _lab(ax: Any, xl: str | None = None, yl: str | None = None, title: str | None = None,
         **kw: Any) -> None:  # fmt: skip
    if xl is not None:
        ax.set_xlabel(xl)
    if yl is not None:
        ax.set_ylabel(yl)
    if title is not None:
        ax.set_title(title, **kw)


def _extent(ds: Any, xname: str = "x", yname: str = "y") -> list[float]:
    x = ds[xname].values * MM
    y = ds[yname].values * MM
    dx = (x[1] - x[0]) if x.size > 1 else 1.0
    dy = (y[1] - y[0]) if y.size > 1 else 1.0
    return [x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2]


def _sample_title(ds: Any, j: int) -> str:
    """ "t = ... s (phase of the fall)" of sample j (± the spread over seeds when it matters)."""
    if "sample_time" not in ds:
        return f"t = {float(ds['time'].values[j]):.3g} s"
    t, sd = float(ds["sample_time"].values[j]), _f(ds.get("sample_time_std", [np.nan] * 99)[j])
    s = f"t = {t:.3g}" + (f" ± {sd:.2g}" if sd > 0.01 * abs(t) else "")
    what = "fall" if _f(ds.attrs.get("fall_ended", 1)) > 0 else "data; fall not ended"
    return s + f" s ({float(ds['sample_phase'].values[j]):.2f} of the {what})"


def _n_samples(ds: Any) -> int:
    return int(ds.sizes.get("sample", ds.sizes.get("time", 0)))


def figure_names(kinds: list[str], grains: bool = True) -> list[str]:
    """Stems of the figures :func:`make_figures` writes for cases of these kinds (``grains``:
    False for recordings only, which have no grain or fluid data for Figs. 7, 10 and 19)."""
    names = ["fig07_relative_motion", "fig10_mixing"] if grains else []
    if "gas" in kinds:
        names += ["fig11_maps_air", "fig13_histograms_air"]
    if "liquid" in kinds:
        names += ["fig12_maps_water", "fig14_histograms_water"]
    names += ["fig15_autocorrelation", "fig16_mean_wavenumber", "fig17_sigma_k",
              "fig18_front_velocity"]  # fmt: skip
    return names + (["fig19_fluid_acceleration"] if grains else []) + ["fig20_summary"]


def _has_grains(res: Results) -> bool:
    """A simulation's results (grain trajectories and colour layers), not a recording's."""
    return res.get("mixing") is not None


def make_figures(cases: Cases, out: str | Path) -> list[Path]:
    """Write every figure for ``cases`` into ``out``; returns the files (PNG and PDF)."""
    out = Path(out)
    paths: list[Path] = []
    grains = {k: r for k, r in cases.items() if _has_grains(r)}  # recordings have none
    if grains:
        paths += fig_relative_motion(grains, out)
        paths += fig_mixing(grains, out)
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
    if grains:
        paths += fig_fluid_acceleration(grains, out)
    paths += fig_summary(cases, out)
    return paths


def fig_relative_motion(cases: Cases, out: Path, stem: str = "fig07_relative_motion") -> list[Path]:
    """Fig. 7: fluid velocity/acceleration relative to the grains against the grains' own."""
    plt = _plt()
    fig, axs = plt.subplots(2, 2, figsize=(9, 7), constrained_layout=True)
    (a, b), (c, d) = axs
    rel = {k: r["relative"] for k, r in cases.items() if r.get("relative") is not None}
    gaps: dict[str, list[str]] = {"a": [], "b": [], "c": [], "d": []}
    for k, (label, r) in enumerate(rel.items()):
        who = f"{label}: " if len(rel) > 1 else ""
        for ax, tag, xb, yv in ((a, "a", "u_bin", "vrel_of_u"), (b, "b", "a_bin", "arel_of_a")):
            ok = np.isfinite(r[yv].values)
            if np.count_nonzero(ok) < 2:  # nothing moves: no speed (acceleration) to bin
                gaps[tag].append(f"{who}fewer than two bins of moving grains: nothing (or "
                                 "almost nothing) moves")  # fmt: skip
                continue
            ax.loglog(r[xb].values[ok] * 100, r[yv].values[ok] * 100, "o-", ms=3, label=label)
        for ax, tag, tv, yv, cut in (
            (c, "c", "time", "ratio_v", f"|u| >= {r.attrs.get('v_cut')} m/s"),
            (d, "d", "time_a", "ratio_a", f"|du/dt| >= {r.attrs.get('a_cut')} m/s²"),
        ):
            t = r[tv].values if r.sizes.get(tv, 0) else np.zeros(0)
            if t.size and _band(ax, t, r, yv, label, marker="o" if tag == "c" else "s", ms=3):
                _events(ax, r, color=f"C{k}", prefix=f"{label}: ")
            else:  # no grain as fast as the cut, or one snapshot (pair) only
                gaps[tag].append(who + (series_gap(t, r[yv].values, f"no grain at {cut}") or ""))
    for ax, (xl, yl) in zip(
        (a, b, c, d),
        [("|u| [cm/s]", "|v_f - u| [cm/s]"), ("|du/dt| [cm/s²]", "relative fluid accel. [cm/s²]"),
         ("t [s]", "|v_f - u| / |u|"), ("t [s]", "a_rel / a")],
        strict=True,
    ):  # fmt: skip
        _lab(ax, xl, yl)
    for ax, tag in zip((a, b, c, d), "abcd", strict=True):
        ax.set_title(f"({tag})", loc="left")
        if not rel:
            _note(ax, "no fluid data in this run")
        elif len(gaps[tag]) == len(rel):  # nothing drawn in this panel: say why
            _note(ax, "\n".join(gaps[tag]))
        elif tag in "ab":
            lo, hi = ax.get_xlim()
            ax.plot([lo, hi], [lo, hi], "k:", lw=0.8, label="equal")
    _legend(a, fontsize=8)
    _legend(c, fontsize=7)
    fig.suptitle("Relative fluid motion against the grains (Fig. 7)")
    return _save(fig, out, stem)


def fig_mixing(cases: Cases, out: Path, stem: str = "fig10_mixing") -> list[Path]:
    """Fig. 10: layer colours at the start and at the end, and the Lacey index over time."""
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(n, 3, figsize=(11, 3.8 * n), constrained_layout=True, squeeze=False)
    for row, (label, res) in enumerate(cases.items()):
        lay = res.get("layers")
        ns = lay.sizes["snap"] if lay is not None else 0
        for col in range(2):  # the start and the end: two distinct snapshots, or a note
            ax = axs[row, col]
            if col >= ns or (col and float(lay["snap"][1]) <= float(lay["snap"][0])):
                _note(ax, "no colour layers in this run" if not ns else "one snapshot only "
                      f"(t = {float(lay['snap'][0]):.3g} s): no later colours")  # fmt: skip
                continue
            vmax = float(np.nanmax(lay["layer_map"].values))
            im = ax.imshow(lay["layer_map"].values[col], origin="lower", cmap="viridis",
                           extent=_extent(lay), vmin=0, vmax=max(vmax, 1), aspect="equal",
                           interpolation="nearest")  # fmt: skip
            ax.set_title(f"{label}: t = {float(lay['snap'].values[col]):.3g} s")
            _lab(ax, "x [mm]", "y [mm]")
            fig.colorbar(im, ax=ax, label="colour layer", shrink=0.8)
        ax = axs[row, 2]
        mx = res["mixing"]
        t = mx["time"].values
        gaps = [f"{v.capitalize()}: {series_gap(t, mx[v].values, 'no value')}"
                for v in ("lacey", "entropy")
                if not _band(ax, t, mx, v, v.capitalize(), marker="o" if v == "lacey" else "s",
                             ms=3)]  # fmt: skip
        if len(gaps) == 2:
            _note(ax, "\n".join(gaps))
        if np.isfinite(float(mx["sediment_lacey"].values)):
            ax.axhline(float(mx["sediment_lacey"].values), color="k", ls=":", lw=1,
                       label="final sediment (Lacey)")  # fmt: skip
        _events(ax, mx, "dynamic")
        ax.set_ylim(-0.05, 1.1)
        _lab(ax, "t [s]", "mixing index (0 segregated, 1 mixed)", f"{label}: mixing of the layers")
        _legend(ax, fontsize=7)
    return _save(fig, out, stem)


def fig_maps(res: Results, out: Path, stem: str, label: str = "") -> list[Path]:
    """Figs. 11-12: u_x/max|u_x|, u_y/max|u_y| (RdBu_r) and rho_d/max rho_d (viridis) at the
    map samples (distinct snapshots through the fall)."""
    plt = _plt()
    f = res["fields"]
    nt = _n_samples(f)
    fig, axs = plt.subplots(3, max(nt, 1), figsize=(2.6 * max(nt, 1) + 1.2, 9),
                            constrained_layout=True, squeeze=False)  # fmt: skip
    ext = _extent(f)
    for j in range(nt):
        for row, (var, cmap, signed) in enumerate(
            (("ux", "RdBu_r", True), ("uy", "RdBu_r", True), ("rho_d", "viridis", False))
        ):
            v = np.asarray(f[var].values[j], np.float64)
            ax = axs[row, j]
            if row == 0:
                ax.set_title(_sample_title(f, j), fontsize=8)
            ax.set_xlabel("x [mm]")
            if j == 0:
                ax.set_ylabel("y [mm]")
            if flat_map(v):  # zero (or NaN) everywhere: no map to normalise
                _note(ax, "nothing moves at this time" if signed else "no grains", fontsize=8)
                continue
            v = v / float(np.nanmax(np.abs(v)))
            ax.imshow(v, origin="lower", extent=ext, cmap=cmap, vmin=-1 if signed else 0,
                      vmax=1, aspect="equal", interpolation="nearest")  # fmt: skip
    for row, name in enumerate(("u_x / max|u_x|", "u_y / max|u_y|", "ρ_d / max ρ_d")):
        ims = [im for ax in axs[row, :] for im in ax.images]
        if ims:
            fig.colorbar(ims[0], ax=axs[row, :].tolist(), label=name, shrink=0.9)
        elif not nt:
            _note(axs[row, 0], "no snapshot in the dynamic region")
    fig.suptitle(f"Velocity and density fields, {label}")
    return _save(fig, out, stem)


def fig_histograms(res: Results, out: Path, stem: str, label: str = "") -> list[Path]:
    """Figs. 13-14: semi-log histograms of u_x/u_a and u_y/u_a of the moving points below the
    surface, one row per histogram sample (distinct times), band: ± std over the seeds. A sample
    filling fewer than ``FINE_BELOW`` bins (early in the fall u_x/u_a can lie within +-0.1, two
    or three bins of 0.1 u_a) is drawn on its finer bins
    (:func:`grainfall.analysis.statistics.resolving_bins`), said in its title."""
    from grainfall.analysis.statistics import resolving_bins

    plt = _plt()
    h = res["histograms"]
    ns = max(_n_samples(h) if "sample" in h.dims else 0, 1)
    fig, axs = plt.subplots(ns, 2, figsize=(9, 2.8 * ns + 0.6), constrained_layout=True,
                            squeeze=False)  # fmt: skip
    x = h["bin"].values
    for r in range(ns):
        for c, comp in enumerate(("ux", "uy")):
            ax = axs[r, c]
            _lab(ax, f"u_{comp[1]} / u_a", "probability density")
            if h.sizes.get("sample", 0) <= r or f"p_{comp}" not in h:
                _note(ax, "no histogram sample: " + too_few_note(h.get("n_points", []),
                                                                 "below the surface"))  # fmt: skip
                continue
            var = resolving_bins([h], comp, r)
            narrow = var.endswith("_fine")  # a distribution a few bins wide: its finer bins
            xs = h["bin_fine"].values if narrow else x
            p = np.asarray(h[var].values[r], np.float64)
            ok = np.isfinite(p) & (p > 0)
            many = _f(h.attrs.get("n_runs", 1)) > 1 and f"{var}_std" in h
            one = many and np.isfinite(p).any() and not np.isfinite(h[f"{var}_std"][r]).any()
            title = _sample_title(h, r) + (" (one run has data)" if one else "")
            if narrow:
                title += f", bins {abs(xs[1] - xs[0]):.2g} u_a (narrow)"
            ax.set_title(title, fontsize=9)
            if np.count_nonzero(ok) < 2:
                _note(ax, "nothing moving at this time (degenerate)")
                continue
            ax.semilogy(xs[ok], p[ok], "o-", ms=3, label=label)
            if f"{var}_std" in h:
                s = np.asarray(h[f"{var}_std"].values[r], np.float64)[ok]
                lo = np.maximum(p[ok] - np.nan_to_num(s), 0.05 * p[ok])
                ax.fill_between(xs[ok], lo, p[ok] + np.nan_to_num(s), alpha=0.3, lw=0,
                                label="± std over seeds")  # fmt: skip
            lim = max(abs(xs[ok]).max(), 0.25 if narrow else 1.0)
            ax.set_xlim(-lim, lim)
    _legend(axs[0, 0], fontsize=8)
    n = int(_f(h.attrs.get("n_runs", 1)) or 1)
    fig.suptitle(f"Velocity-field histograms, {label}: {h.attrs.get('region', 'all points')}"
                 f" ({n} run{'s' if n > 1 else ''})", fontsize=10)  # fmt: skip
    return _save(fig, out, stem)


def fig_autocorrelation(cases: Cases, out: Path, stem: str = "fig15_autocorrelation") -> list[Path]:
    """Fig. 15: C_x(d) and C_y(d) (Eq. 32) at the map samples, lags in mm."""
    plt = _plt()
    rows = []
    for label, res in cases.items():
        ac = res["autocorrelation"]
        rows += [(label, ac, "C_x"), (label, ac, "C_y")]
    nt = max(max(_n_samples(r[1]) for r in rows), 1)
    fig, axs = plt.subplots(len(rows), nt, figsize=(2.5 * nt + 1.2, 2.6 * len(rows)),
                            constrained_layout=True, squeeze=False)  # fmt: skip
    for r, (label, ac, var) in enumerate(rows):
        ext = _extent(ac, "lag_x", "lag_y")
        im = None
        for j in range(nt):
            ax = axs[r, j]
            if j >= _n_samples(ac):
                ax.axis("off")
                if j == 0:
                    _note(ax, f"{label} {var}: no map sample (no snapshot in the dynamic region)")
                continue
            ax.set_title(f"{label} {var}\n{_sample_title(ac, j)}", fontsize=7)
            c = np.asarray(ac[var].values[j], np.float64)
            if not np.any(np.isfinite(c)):
                n = ac["n_moving"].values[j] if "n_moving" in ac else 0
                _note(ax, too_few_note(n, "at this time"), fontsize=8)
                continue
            im = ax.imshow(c, origin="lower", extent=ext, cmap="RdBu_r", vmin=-1, vmax=1,
                           aspect="equal", interpolation="nearest")  # fmt: skip
            ax.set_xlabel("d_x [mm]")
            if j == 0:
                ax.set_ylabel("d_y [mm]")
        if im is not None:
            fig.colorbar(im, ax=axs[r, :].tolist(), label=var + "(d)", shrink=0.9)
    fig.suptitle("2D autocorrelation of the velocity field (Eq. 32)")
    return _save(fig, out, stem)


def fig_wavenumber(cases: Cases, out: Path, which: str, stem: str) -> list[Path]:
    """Figs. 16-17: <k> (Eq. 33) or sigma_k (Eq. 34) against time for u_x, u_y and rho_d; the
    late window (after the first quarter of the fall) shaded, its mean as a line."""
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(n, 3, figsize=(12, 3.3 * n), constrained_layout=True, squeeze=False)
    sym = "⟨k⟩" if which == "kmean" else "σ_k"
    for r, (label, res) in enumerate(cases.items()):
        sp = res["spectra"]
        t = sp["time"].values
        s = res.get("summary")
        for c, (v, name) in enumerate((("ux", "u_x"), ("uy", "u_y"), ("rho_d", "ρ_d"))):
            ax = axs[r, c]
            var = f"{which}_{v}"
            _events(ax, sp, "late")
            drawn = var in sp and _band(ax, t, sp, var, label, 1e-3, why=f"no {name}",
                                        marker="o", ms=2)  # fmt: skip
            if var not in sp:
                _note(ax, f"no {name}")
            lo, hi = _f(sp.attrs.get("window_late_start")), _f(sp.attrs.get("window_late_end"))
            if drawn and s is not None and var in s and np.isfinite(float(s[var])) and hi > lo:
                ax.hlines(float(s[var]) * 1e-3, lo, hi, colors="k", lw=1.5,
                          label=f"late mean {float(s[var]) * 1e-3:.3g}")  # fmt: skip
            _lab(ax, "t [s]", f"{sym} of {name} [rad/mm]", f"{label}: {name}")
            _legend(ax, fontsize=6)
    fig.suptitle(f"{sym} of the row power spectra below the upper surface (band: ± std over "
                 "seeds; grey: the late window)")  # fmt: skip
    return _save(fig, out, stem)


def _front(cases: Cases, out: Path, stem: str, var: str, ylabel: str, title: str,
           lines: bool = False) -> list[Path]:  # fmt: skip
    plt = _plt()
    n = len(cases)
    fig, axs = plt.subplots(1, n, figsize=(4.8 * n, 3.8), constrained_layout=True, squeeze=False)
    for c, (label, res) in enumerate(cases.items()):
        fr = res["front"]
        ax = axs[0, c]
        _events(ax, fr, "pre_impact", end=False)
        none = "no scheduled snapshot before the impact, or no pressure data"
        drawn = bool(fr.sizes.get("time", 0)) and var in fr and _band(
            ax, fr["time"].values, fr, var, label, why=none, marker="o", ms=3)  # fmt: skip
        if not fr.sizes.get("time", 0) or var not in fr:
            _note(ax, none)
        if lines and drawn:  # g and g' to compare the series with
            g = float(fr.attrs.get("gravity", 9.81))
            ax.axhline(g, color="k", ls="--", lw=1, label="g")
            ax.axhline(float(fr.attrs.get("reduced_gravity", g)), color="0.5", ls=":", lw=1,
                       label="g' = g(1 - ρ_f/ρ_m)")  # fmt: skip
        ti = _f(fr.attrs.get("first_impact_time"))
        if np.isfinite(ti) and ti > 0:
            ax.set_xlim(-0.03 * ti, 1.1 * ti)
        ax.set_title(f"{label}: first impact at {ti:.3g} s" if np.isfinite(ti) else label)
        _lab(ax, "t [s]", ylabel)
        _legend(ax, fontsize=7)
    fig.suptitle(title)
    return _save(fig, out, stem)


def fig_front_velocity(cases: Cases, out: Path, stem: str = "fig18_front_velocity") -> list[Path]:
    """Fig. 18: u_y mu of the ten lowest grains until the first impact (scheduled snapshots); for
    a recording, of its front in the images (``front.attrs["front_source"]``)."""
    images = any("front_source" in r["front"].attrs for r in cases.values())
    title = (
        "u_y µ of the falling front (Fig. 18)\nruns: ten lowest grains; recordings: images"
        if images
        else "Vertical velocity x viscosity of the ten lowest grains (Fig. 18)"
    )
    return _front(cases, out, stem, "uy_mu", "u_y µ [Pa m]", title)


def fig_fluid_acceleration(
    cases: Cases, out: Path, stem: str = "fig19_fluid_acceleration"
) -> list[Path]:
    """Fig. 19: a_f = -dP/dy / (rho rho_m) of the ten lowest grains against g and g'."""
    return _front(cases, out, stem, "af_y", "a_f [m/s²] (upward)",
                  "Fluid acceleration of the ten lowest grains (Fig. 19)", lines=True)  # fmt: skip


def fig_summary(cases: Cases, out: Path, stem: str = "fig20_summary") -> list[Path]:
    """Extra: Re_h, interface height, max grain speed, upward fraction, u_a and Lacey index."""
    plt = _plt()
    n = len(cases)
    grains = any(_has_grains(r) for r in cases.values())
    cols = [("reynolds", "Re_h_p99", 1.0, "Re_h (99th pct)")] if grains else []
    cols += [("motion", "interface_y", MM, "upper surface [mm]"),
             ("motion", "max_speed", 1.0, "max speed [m/s]"),
             ("motion", "up_fraction_grains", 1.0, "upward fraction of moving points"),
             ("motion", "u_a", 1.0, "u_a [m/s] (moving points)")]  # fmt: skip
    cols += [("mixing", "lacey", 1.0, "Lacey index")] if grains else []
    labels = [c[3] for c in cols]
    fig, axs = plt.subplots(n, len(cols), figsize=(3.2 * len(cols), 3.2 * n),
                            constrained_layout=True, squeeze=False)  # fmt: skip
    for r, (label, res) in enumerate(cases.items()):
        m = res["motion"]
        t = m["time"].values
        series = [(res.get(name), var, sc) for name, var, sc, _ in cols]
        for c, (ds, var, sc) in enumerate(series):
            ax = axs[r, c]
            _events(ax, m, "dynamic")
            if ds is None or var not in ds:
                _note(ax, "not in a recording" if not _has_grains(res) else "no data")
            else:  # a NaN of the moving points' statistics: nothing (or too little) moves
                why = {"u_a": "too few moving points below the surface",
                       "up_fraction_grains": "no moving grain"}.get(var, "no data")  # fmt: skip
                _band(ax, ds["time"].values if "time" in ds.dims else t, ds, var, label, sc,
                      why=why, marker=".", ms=3)  # fmt: skip
            _lab(ax, "t [s]", labels[c])
        axs[r, 0].set_title(label, loc="left")
        _legend(axs[r, 0], fontsize=6)
    fig.suptitle("Over time, with the events and the dynamic region (grey)")
    return _save(fig, out, stem)


# =============================================================================================
# CIV figures (Figs. 3-4 of the paper and CIV quiver maps)
# =============================================================================================
def _save_civ(fig: Any, path: str | Path) -> list[Path]:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    out = [p.with_suffix(".png"), p.with_suffix(".pdf")]
    for q in out:
        fig.savefig(q, dpi=150, bbox_inches="tight")
    _plt().close(fig)
    return out


def plot_velocity_field(
    ds: Any,
    path: str | Path,
    time_index: int = 0,
    step: int | None = None,
    title: str | None = None,
) -> list[Path]:
    """Speed colour map with a quiver of a velocity-field dataset; writes PNG and PDF."""
    plt = _plt()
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
    _lab(ax, "x [mm]", "y [mm]")
    if title:
        ax.set_title(title)
    return _save_civ(fig, path)


def plot_civ_test_fields(result: Any, path: str | Path, step: int | None = None) -> list[Path]:
    """Fig. 3: the simulation's averaged field (left) and the CIV field (right), same arrows."""
    plt = _plt()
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
    plt = _plt()
    h = result.histograms
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, comp, label in zip(axes, ("x", "y"), ("(a)", "(b)"), strict=True):
        centres = h[f"bin_{comp}"].values
        for src, style in (("civ", "o-"), ("sim", "s--")):
            p = h[f"p_{comp}_{src}"].values
            ax.semilogy(centres[p > 0], p[p > 0], style, ms=3, label=src)
        _lab(ax, f"u_{comp} / u_a", "P", label)
        _legend(ax)
    return _save_civ(fig, path)
