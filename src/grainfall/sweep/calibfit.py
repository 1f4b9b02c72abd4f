"""The fit of a calibration (docs/experiments.md): which parameter value makes the simulated
statistic match the measured one, and how well the seeds pin it down.

Input: the sweep's points ``x_i`` (values of the calibrated config key), the mean ``m_i`` of the
statistic over the ``n_i`` seeds of each point and its sample standard deviation ``s_i``; the
target ``y*`` (the experiment's statistic).

1. **Seed scatter.** The seeds' variance pooled over the points, ``s_p^2 = sum (n_i - 1) s_i^2 /
   sum (n_i - 1)`` (every point's own ``s_i`` has a single degree of freedom with two seeds); with
   one seed per point, the fit's residual variance. The standard error of a point's mean is
   ``s_p / sqrt(n_i)``.
2. **Curve.** A weighted least-squares polynomial ``f`` through the points (degree 1 for up to
   three points, 2 from four on, or as asked), weights ``n_i / s_p^2``; its coefficients'
   covariance ``C`` follows from those standard errors.
3. **Value.** The root of ``f(x) = y*`` in the swept range (:func:`scipy.optimize.brentq`; of
   several, the one nearest the point whose mean is nearest ``y*``).
4. **Uncertainty.** The target is one recording, itself one realisation of the fall: its scatter
   is the seeds', ``sigma_t = s_p`` (or as given, e.g. 0 for an exact target). Delta method:
   ``sigma_x = t * sqrt(J C J^T + sigma_t^2) / |f'(x)|``, ``J`` the gradient of ``f(x)`` in the
   coefficients, ``t`` the Student factor of a one-sigma interval for the pooled scatter's
   degrees of freedom (1.14 for 4). A parametric bootstrap (the scatter redrawn from its
   chi-square distribution, then the point means and the target from their normal ones,
   refitted, solved) gives the 68 % and 95 % intervals, which stay honest where ``f`` is curved
   or flat.
5. **Identifiable?** Only if the statistic changes over the range by at least three times the
   uncertainty of a comparison with one recording, ``|f(hi) - f(lo)| >= 3 sqrt(sigma_t^2 +
   var(f(hi) - f(lo)))``; if not, every value in the range fits and the intervals are the range.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = ["CalibrationFit", "fit_calibration", "pooled_std"]

#: The change of the statistic over the range must exceed this many times its uncertainty.
IDENTIFIABLE_SIGMAS = 3.0


def pooled_std(std: np.ndarray, n: np.ndarray) -> tuple[float, int]:
    """``(s_p, dof)``: the seeds' standard deviation pooled over the points (NaN, 0 without
    replicates)."""
    s = np.asarray(std, np.float64)
    k = np.asarray(n, np.float64)
    ok = np.isfinite(s) & (k >= 2)
    dof = int(np.sum(k[ok] - 1))
    if dof == 0:
        return float("nan"), 0
    return math.sqrt(float(np.sum((k[ok] - 1) * s[ok] ** 2)) / dof), dof


@dataclass
class CalibrationFit:
    """The result of :func:`fit_calibration` (units: the key's for ``value``, ``sigma`` and the
    intervals; the statistic's for ``target``, ``target_sigma``, ``seed_std``, ``change``)."""

    value: float
    sigma: float
    interval68: tuple[float, float]
    interval95: tuple[float, float]
    identifiable: bool
    in_range: bool
    unique: bool
    target: float
    target_sigma: float
    seed_std: float
    seed_dof: int
    degree: int
    range: tuple[float, float]
    change: float
    change_sigma: float
    slope: float
    no_root_fraction: float
    message: str
    coef: list[float] = field(default_factory=list)
    cov: list[list[float]] = field(default_factory=list)
    centre: float = 0.0
    half_width: float = 1.0

    def curve(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fitted statistic at ``x`` and its standard error (from the coefficients)."""
        u = (np.asarray(x, np.float64) - self.centre) / self.half_width
        a = np.vander(np.atleast_1d(u), self.degree + 1)
        c = np.asarray(self.coef)
        cov = np.asarray(self.cov) if self.cov else np.full((c.size, c.size), np.nan)
        return a @ c, np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", a, cov, a), 0.0))

    def to_dict(self) -> dict[str, Any]:
        """The fit as plain data (calibration.json)."""
        return asdict(self)


def _student(dof: int) -> float:
    """The Student-t factor of a one-sigma (68.3 %) interval with ``dof`` degrees of freedom
    of the scatter, relative to the normal one (1 without a finite dof)."""
    if dof <= 0:
        return 1.0
    from scipy.stats import t

    return float(t.ppf(0.8413447, dof))


def _weighted_fit(u: np.ndarray, y: np.ndarray, sem: np.ndarray, deg: int):
    a = np.vander(u, deg + 1)
    w = 1.0 / sem**2
    ata = a.T @ (a * w[:, None])
    cov = np.linalg.inv(ata)
    proj = cov @ (a * w[:, None]).T  # coef = proj @ y
    return proj @ y, cov, proj, a


def _roots(coef: np.ndarray, target: float, lo: float = -1.0, hi: float = 1.0) -> list[float]:
    from scipy.optimize import brentq

    grid = np.linspace(lo, hi, 401)
    g = np.polyval(coef, grid) - target
    out = []
    for i in range(grid.size - 1):
        if g[i] == 0:
            out.append(float(grid[i]))
        elif g[i] * g[i + 1] < 0:
            out.append(float(brentq(lambda u: np.polyval(coef, u) - target, grid[i], grid[i + 1])))
    if g[-1] == 0:
        out.append(float(grid[-1]))
    return out


def _boot_roots(coefs: np.ndarray, targets: np.ndarray, near: float) -> np.ndarray:
    """For each bootstrap draw, the root of its curve in [-1.5, 1.5] nearest ``near`` (NaN if
    none), by linear interpolation on a fine grid."""
    grid = np.linspace(-1.5, 1.5, 1201)
    deg = coefs.shape[1] - 1
    powers = np.vander(grid, deg + 1)  # (grid, deg + 1)
    vals = coefs @ powers.T - targets[:, None]  # (draws, grid)
    s = np.sign(vals)
    cross = (s[:, :-1] * s[:, 1:]) <= 0
    out = np.full(coefs.shape[0], np.nan)
    idx_draw, idx_grid = np.nonzero(cross)
    if idx_draw.size == 0:
        return out
    v0, v1 = vals[idx_draw, idx_grid], vals[idx_draw, idx_grid + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(v0 != v1, v0 / (v0 - v1), 0.0)
    u = grid[idx_grid] + frac * (grid[1] - grid[0])
    dist = np.abs(u - near)
    order = np.lexsort((dist, idx_draw))
    first = np.ones(order.size, bool)
    first[1:] = idx_draw[order][1:] != idx_draw[order][:-1]
    out[idx_draw[order][first]] = u[order][first]
    return out


def fit_calibration(
    x: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    n: np.ndarray,
    target: float,
    *,
    target_sigma: float | None = None,
    degree: int | None = None,
    lo: float | None = None,
    hi: float | None = None,
    n_boot: int = 4000,
    seed: int = 0,
) -> CalibrationFit:
    """The value of the swept key whose statistic matches ``target`` (see the module).

    ``x``: the points (values of the key); ``mean``, ``std``: the statistic's mean and sample
    standard deviation over the seeds of each point (NaN std with one seed); ``n``: the seeds
    of each point; ``target``: the measured statistic; ``target_sigma``: its scatter (None: the
    seeds' pooled standard deviation, a recording being one realisation); ``degree``: of the
    curve (None: 1 for <= 3 points, else 2); ``lo``, ``hi``: the range (default the points').
    Points with no finite mean are left out. Raises ``ValueError`` with fewer than two points.
    """
    x = np.asarray(x, np.float64)
    m = np.asarray(mean, np.float64)
    s = np.asarray(std, np.float64)
    k = np.asarray(n, np.float64)
    ok = np.isfinite(x) & np.isfinite(m) & (k >= 1)
    x, m, s, k = x[ok], m[ok], s[ok], k[ok]
    if x.size < 2:
        raise ValueError(f"a calibration needs the statistic at two points or more, got {x.size}")
    if not np.isfinite(target):
        raise ValueError("the target statistic is not a finite number")
    lo = float(x.min()) if lo is None else float(lo)
    hi = float(x.max()) if hi is None else float(hi)
    deg = (1 if x.size <= 3 else 2) if degree is None else int(degree)
    deg = max(0, min(deg, x.size - 1))
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo) if hi > lo else 1.0
    u = (x - centre) / half
    sp, dof = pooled_std(s, k)
    if not np.isfinite(sp) or sp <= 0:
        # no replicates (or identical ones): the residual scatter about the curve, if any dof
        coef0, *_ = _weighted_fit(u, m, np.ones_like(m), deg)
        res = m - np.polyval(coef0, u)
        rdof = x.size - deg - 1
        sp = math.sqrt(float(np.sum(res**2)) / rdof) if rdof > 0 else float("nan")
        dof = rdof if rdof > 0 else 0
        if np.isfinite(sp) and sp <= 0:
            sp = 1e-12 * max(1.0, float(np.max(np.abs(m))))
    sem = (sp if np.isfinite(sp) else 1.0) / np.sqrt(k)
    coef, cov, proj, _ = _weighted_fit(u, m, sem, deg)
    if not np.isfinite(sp):
        cov = np.full_like(cov, np.nan)
    st = float(sp) if target_sigma is None else float(target_sigma)
    roots = _roots(coef, target)
    in_range = bool(roots)
    if not roots:
        roots = _roots(coef, target, -3.0, 3.0)  # up to one range beyond: say where, flag it
    near = float(u[np.argmin(np.abs(m - target))])
    u_hat = min(roots, key=lambda r: abs(r - near)) if roots else float("nan")
    value = centre + half * u_hat
    dcoef = np.polyder(coef) if deg > 0 else np.zeros(1)
    slope_u = float(np.polyval(dcoef, u_hat)) if roots else float("nan")
    jac = u_hat ** np.arange(deg, -1, -1) if roots else np.full(deg + 1, np.nan)
    var_f = float(jac @ cov @ jac)
    widen = _student(dof)
    sigma = widen * math.sqrt(var_f + st**2) / abs(slope_u) * half if slope_u else math.inf
    j_diff = 1.0 ** np.arange(deg, -1, -1) - (-1.0) ** np.arange(deg, -1, -1)
    change = float(np.polyval(coef, 1.0) - np.polyval(coef, -1.0))
    change_sigma = math.sqrt(float(j_diff @ cov @ j_diff) + st**2)
    identifiable = bool(np.isfinite(change_sigma)) and abs(change) >= (
        IDENTIFIABLE_SIGMAS * change_sigma
    )
    # parametric bootstrap
    rng = np.random.default_rng(seed)
    nb = max(0, int(n_boot))
    i68 = i95 = (float("nan"), float("nan"))
    no_root = float("nan")
    if nb and np.isfinite(sp):
        # the pooled scatter is itself uncertain (dof degrees of freedom): redraw it too
        scale = np.sqrt(dof / rng.chisquare(dof, nb)) if dof > 0 else np.ones(nb)
        ys = m[None, :] + rng.standard_normal((nb, m.size)) * sem[None, :] * scale[:, None]
        ts = target + rng.standard_normal(nb) * st * (scale if target_sigma is None else 1.0)
        ub = _boot_roots(ys @ proj.T, ts, near if not np.isfinite(u_hat) else u_hat)
        xb = centre + half * ub
        good = np.isfinite(xb)
        no_root = float(1.0 - good.mean())
        if good.sum() >= 20:
            q = np.percentile(xb[good], [2.5, 16, 84, 97.5])
            i68, i95 = (float(q[1]), float(q[2])), (float(q[0]), float(q[3]))
    msg = ""
    if not identifiable:
        i68 = i95 = (lo, hi)
        msg = (
            f"not identifiable: over the range the statistic changes by {abs(change):.3g}, less "
            f"than {IDENTIFIABLE_SIGMAS:g} x its uncertainty {change_sigma:.3g} (seed scatter "
            f"{sp:.3g}); every value in [{lo:g}, {hi:g}] fits"
        )
    elif not in_range:
        where = "below" if np.isfinite(value) and value < lo else "above"
        msg = (
            f"the measured statistic {target:.4g} is outside the simulated range "
            f"[{min(np.polyval(coef, [-1, 1])):.4g}, {max(np.polyval(coef, [-1, 1])):.4g}]: the "
            f"value lies {where} the swept range [{lo:g}, {hi:g}]; widen it"
        )
    return CalibrationFit(
        value=float(value), sigma=float(sigma), interval68=i68, interval95=i95,
        identifiable=identifiable, in_range=in_range, unique=len(roots) <= 1,
        target=float(target), target_sigma=st, seed_std=float(sp), seed_dof=int(dof),
        degree=deg, range=(lo, hi), change=change, change_sigma=change_sigma,
        slope=slope_u / half if np.isfinite(slope_u) else float("nan"),
        no_root_fraction=no_root, message=msg, coef=[float(c) for c in coef],
        cov=[[float(v) for v in row] for row in cov], centre=centre, half_width=half,
    )  # fmt: skip
