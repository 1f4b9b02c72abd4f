"""The figures of the scale study (issue 11): each claim family of the scorecard against scale,
and each scale's paper figures (air and water ensembles over seeds side by side).

matplotlib comes through :func:`grainfall.plotting._plt` (``grainfall.plotting`` is the only
module that imports it); the panels' numbers come from :func:`grainfall.analysis.study.panels`.
Writes PNG and PDF like :mod:`grainfall.plotting`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from grainfall.plotting import _lab, _note, _plt, _save, make_figures

__all__ = ["study_figure_names", "make_study_figures", "fig_study_family", "study_figures"]


def study_figure_names() -> list[str]:
    """Stems of the figures :func:`make_study_figures` writes."""
    from grainfall.analysis.scorecard import FAMILIES

    return [f"study_{f}" for f in FAMILIES]


def make_study_figures(sc: Any, out: str | Path) -> list[Path]:
    """One figure per claim family of a study scorecard
    (:func:`grainfall.analysis.study.study_scorecard`) into ``out``; returns the files."""
    from grainfall.analysis.scorecard import FAMILIES

    paths: list[Path] = []
    for fam in FAMILIES:
        paths += fig_study_family(sc, fam, Path(out))
    return paths


def fig_study_family(sc: Any, family: str, out: Path, stem: str | None = None) -> list[Path]:
    """Value ± sem against scale (log) for each claim of ``family`` of a study scorecard, the
    paper's window as a band and its value as a line, points coloured by verdict; for a
    size-dependent measure also its cell- and grain-unit normalisations relative to their mean
    over scales (flat = that scaling holds). Panels: :func:`grainfall.analysis.study.panels`."""
    from grainfall.analysis.study import panels as make_panels

    plt = _plt()
    panels = make_panels(sc, family)
    nc = min(4, max(len(panels), 1))
    nr = max(1, math.ceil(len(panels) / nc))
    fig, axs = plt.subplots(nr, nc, figsize=(4.1 * nc, 3.3 * nr), constrained_layout=True,
                            squeeze=False)  # fmt: skip
    for k, ax in enumerate(axs.ravel()):
        if k >= len(panels):
            ax.axis("off")
            continue
        pan = panels[k]
        x = pan["x"]
        ax.set_xscale("log")
        ax.set_xlim(float(np.min(x)) / 1.25, float(np.max(x)) * 1.25)
        if pan.get("logy"):
            ax.set_yscale("log")
        for se in pan["series"]:
            ax.errorbar(x, se["y"], yerr=se["yerr"], fmt=se.get("fmt", "-"), color=se.get("color"),
                        capsize=3, label=se.get("label"), zorder=1)  # fmt: skip
            for xi, yi, col in zip(x, se["y"], se.get("colors", []), strict=False):
                ax.plot(xi, yi, "o", color=col, zorder=2)
        if not any(np.any(np.isfinite(se["y"])) for se in pan["series"]):
            _note(ax, "no value at any scale")
        # the y range holds the data and the paper's window edges and value
        ys = [np.asarray(se["y"], float) + sg * np.nan_to_num(np.asarray(se["yerr"], float))
              for se in pan["series"] for sg in (-1, 1)]  # fmt: skip
        ys += [np.asarray([v], float) for v in (*(pan.get("band") or ()),
                                               *(h[0] for h in pan.get("hlines", [])))]  # fmt: skip
        yy = np.concatenate(ys) if ys else np.zeros(0)
        yy = yy[np.isfinite(yy)]
        if yy.size:
            y0, y1 = float(yy.min()), float(yy.max())
            pad = 0.08 * (y1 - y0) if y1 > y0 else 0.1 * max(abs(y0), 1e-12)
            ax.set_ylim(y0 - pad, y1 + pad)
        if pan.get("band"):
            lo, hi = pan["band"]
            y0, y1 = ax.get_ylim()
            ax.axhspan(max(lo, y0 - 10 * abs(y1 - y0)), min(hi, y1 + 10 * abs(y1 - y0)),
                       color="C2", alpha=0.15, label="paper's window")  # fmt: skip
            ax.set_ylim(y0, y1)
        for yv, lab, kw in pan.get("hlines", []):
            ax.axhline(yv, lw=1, label=lab, **kw)
        ax.set_xticks(x, [f"{s:g}" for s in x])
        ax.tick_params(axis="x", which="minor", length=0, labelbottom=False)
        _lab(ax, "cell.scale", pan["ylabel"], pan["title"], fontsize=7)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    if not panels:
        _note(axs[0, 0], f"no claim of family {family}")
    fig.suptitle(f"Scale study, {family}: mean ± sem over seeds (green yes, orange marginal, "
                 "red no, blue measure)", fontsize=9)  # fmt: skip
    return _save(fig, out, stem or f"study_{family}")


def study_figures(study_dir: str | Path, scorecard: Any = None, analyze: bool = True) -> list[Path]:
    """Every figure of a study directory: one per claim family against scale into
    STUDY/figures (:func:`make_study_figures`; ``scorecard`` from
    :func:`grainfall.analysis.study.study_scorecard`, computed when None) and each scale's
    paper figures (:func:`grainfall.plotting.make_figures` of the air and water ensembles over
    seeds) into STUDY/figures/scale=S. Members are analysed first where their analysis is not
    current and ``analyze``. Returns the files."""
    from grainfall.analysis.study import study_ensembles, study_scorecard

    out = Path(study_dir) / "figures"
    sc = study_scorecard(study_dir, analyze=analyze) if scorecard is None else scorecard
    files = make_study_figures(sc, out)
    for scale, cases in study_ensembles(study_dir, analyze=analyze).items():
        files += make_figures(cases, out / f"scale={scale:g}")
    return files
