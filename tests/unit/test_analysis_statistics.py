"""u_a (Eq. 8), histograms and the autocorrelation (Eq. 32) against fields with known answers."""

from __future__ import annotations

import numpy as np
import xarray as xr
from scipy import ndimage

from grainfall.analysis.statistics import (
    FINE_BELOW,
    autocorrelation_2d,
    autocorrelations,
    average_speed,
    correlation_length,
    velocity_histograms,
)


def _ds(ux, uy, spacing=1e-4, mask=None):
    ny, nx = ux.shape[-2:]
    ux = np.atleast_3d(ux).reshape(-1, ny, nx)
    uy = np.atleast_3d(uy).reshape(-1, ny, nx)
    ds = xr.Dataset(
        {"ux": (("time", "y", "x"), ux), "uy": (("time", "y", "x"), uy)},
        coords={
            "time": np.arange(ux.shape[0]) * 0.1,
            "y": (np.arange(ny) + 0.5) * spacing,
            "x": (np.arange(nx) + 0.5) * spacing,
        },  # fmt: skip
        attrs={"source": "civ", "spacing": spacing},
    )
    if mask is not None:
        ds["mask"] = (("time", "y", "x"), mask.reshape(-1, ny, nx))
    return ds


def test_u_a_of_uniform_field():
    ds = _ds(np.full((20, 30), 3.0), np.full((20, 30), -4.0))
    assert np.isclose(float(average_speed(ds)[0]), 5.0)


def test_u_a_is_mask_aware():
    ux = np.full((20, 30), 3.0)
    ux[:, :10] = 100.0
    m = np.ones((20, 30), bool)
    m[:, :10] = False
    assert np.isclose(float(average_speed(_ds(ux, 0 * ux, mask=m))[0]), 3.0)


def test_laplace_field_gives_exponential_histogram():
    rng = np.random.default_rng(3)
    b = 0.7
    ux = rng.laplace(0.0, b, (400, 500))
    uy = rng.laplace(0.0, b, (400, 500))
    uy = np.where(uy < 0, 3 * uy, uy)  # a wider downward branch
    h = velocity_histograms(_ds(ux, uy), fit_range=(0.3, 4.0))
    ua = float(h["u_a"][0])
    expected = -ua / b  # p(u/u_a) ~ exp(-|u| / b) = exp(-(u/u_a) ua / b)
    for side in ("pos", "neg"):
        assert abs(float(h[f"slope_ux_{side}"][0]) / expected - 1) < 0.05
    assert abs(float(h["skew_ux"][0])) < 0.05  # symmetric
    assert float(h["skew_uy"][0]) < -0.2  # more downward
    area = float((h["p_ux"][0] * np.diff(h["bin_edges"].values)).sum())
    assert 0.98 < area <= 1.0


def test_a_narrow_distribution_is_resolved_by_the_fine_bins_and_drawn_on_them(
    tmp_path, monkeypatch
):
    """Early in the fall u_x/u_a can lie within +-0.1 u_a: two or three of the 0.1 u_a bins.
    ``fine`` adds the same histogram on bins ``fine`` times narrower (the coarse counts are its
    sums, the measures unchanged), and Figs. 13-14 draw a sample that fills fewer than
    FINE_BELOW bins on them."""
    from grainfall import plotting

    rng = np.random.default_rng(5)
    ux = rng.normal(0.0, 0.03, (200, 250))  # std u_x / u_a ~ 0.03
    uy = -1.0 + rng.normal(0.0, 0.3, (200, 250))
    plain = velocity_histograms(_ds(ux, uy))
    h = velocity_histograms(_ds(ux, uy), fine=5)
    assert "p_ux_fine" not in plain and h["p_ux_fine"].shape == (1, 1005)
    for c in ("ux", "uy"):
        n = h[f"n_{c}_fine"].values[0].reshape(201, 5).sum(axis=1)
        np.testing.assert_array_equal(n, h[f"n_{c}"].values[0])
        area = float((h[f"p_{c}_fine"][0] * np.diff(h["bin_edges_fine"].values)).sum())
        assert 0.99 < area <= 1.0 + 1e-12
    for v in ("u_a", "std_ux", "skew_ux", "slope_uy_neg", "up_fraction"):
        np.testing.assert_array_equal(h[v].values, plain[v].values)
    coarse = np.count_nonzero(h["p_ux"].values[0] > 0)
    fine = np.count_nonzero(h["p_ux_fine"].values[0] > 0)
    assert coarse < FINE_BELOW <= fine, (coarse, fine)

    rows = h.rename({"time": "sample"}).assign(
        sample_time=("sample", [0.02]), sample_phase=("sample", [0.3])
    )
    titles = []
    real = plotting._save

    def keep(fig, out, stem):
        titles.extend(ax.get_title() for ax in fig.axes)
        xs = [ln.get_xdata() for ln in fig.axes[0].get_lines()]
        titles.append(len(xs[0]))
        return real(fig, out, stem)

    monkeypatch.setattr(plotting, "_save", keep)
    plotting.fig_histograms({"histograms": rows}, tmp_path, "fig13", "air")
    assert (tmp_path / "fig13.png").is_file()
    assert "bins 0.02 u_a (narrow)" in titles[0] and "narrow" not in titles[1], titles
    assert titles[-1] == fine  # u_x drawn on every populated fine bin

    # side by side (grainfall compare): common bins, the fine ones if either side is narrow
    from grainfall import plotting_compare
    from grainfall.analysis.statistics import resolving_bins

    wide = velocity_histograms(_ds(rng.normal(0.0, 0.5, (200, 250)), uy), fine=5)
    wide = wide.rename({"time": "sample"}).assign(
        sample_time=("sample", [0.02]), sample_phase=("sample", [0.3])
    )
    assert resolving_bins([wide], "ux", 0) == "p_ux"
    assert resolving_bins([rows, wide], "ux", 0) == "p_ux_fine"
    assert resolving_bins([rows, wide.drop_vars("p_ux_fine")], "ux", 0) == "p_ux"
    assert resolving_bins([rows, wide], "uy", 0) == "p_uy"
    titles.clear()
    monkeypatch.setattr(plotting_compare, "_save", keep)
    sides = [("experiment", {"histograms": rows}, "k"), ("run", {"histograms": wide}, "C0")]
    plotting_compare.fig_histograms_compare(sides, tmp_path, "cmp13")
    assert "both on bins 0.02 u_a (narrow)" in titles[0] and "narrow" not in titles[1], titles


def test_degenerate_histogram_is_nan_not_a_spike():
    """Nothing moving (the dynamic region empty, or u = 0 everywhere: 0/0) gives NaN histograms
    and measures, never a point at u/u_a ~ 1e-16 (issue 11, Fig. 13)."""
    from grainfall.analysis.fields import dynamic_mask

    ux = np.zeros((2, 20, 30))
    ux[1, :, :15] = 1e-3  # below a 2 mm/s rest speed
    ds = _ds(ux, 0 * ux, mask=np.ones((2, 20, 30), bool))
    h = velocity_histograms(ds, min_points=10)
    assert np.all(np.isnan(h["p_ux"].values[0])) and np.isnan(float(h["u_a"][0]))
    assert np.isnan(float(h["std_ux"][0])) and int(h["n_points"][0]) == 600
    dyn = dynamic_mask(ds, rest_speed=2e-3)
    assert not dyn.any()
    h = velocity_histograms(ds.assign(mask=(("time", "y", "x"), dyn)), min_points=10)
    assert np.all(np.isnan(h["p_ux"].values)) and h["n_points"].values.tolist() == [0, 0]
    # a moving half below the surface at 1.05 mm: only those points count
    ux[1, :, :15] = 0.01
    ds = _ds(ux, 0 * ux, mask=np.ones((2, 20, 30), bool))
    dyn = dynamic_mask(ds, 2e-3, surface=[np.nan, 1.05e-3])
    assert dyn[1].sum() == 10 * 15 and not dyn[0].any()
    h = velocity_histograms(ds.assign(mask=(("time", "y", "x"), dyn)), min_points=10)
    assert np.isclose(float(h["u_a"][1]), 0.01) and np.isclose(float(h["std_ux"][1]), 0.0)


def _smooth_random(rng, shape, sigma):
    f = ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return f / f.std()


def test_random_field_autocorrelation():
    rng = np.random.default_rng(4)
    sigma = 3.0
    f = _smooth_random(rng, (256, 256), sigma)
    c = autocorrelation_2d(f, max_lag=(60, 60))
    assert c.shape == (121, 121)
    assert np.isclose(c[60, 60], 1.0)
    # beyond the correlation length (a Gaussian of width sqrt(2) sigma) it is about zero
    far = np.abs(c[60, 60 + 30 :])
    assert far.max() < 0.1
    assert abs(c[60 + 40, 60]) < 0.1
    # at one sigma lag it is exp(-1/4) for a Gaussian-smoothed white noise
    assert abs(c[60, 63] - np.exp(-0.25)) < 0.08
    lags = np.arange(-60, 61) * 1.0
    assert abs(correlation_length(c, lags, 1) - 2 * sigma) < 1.0


def test_autocorrelation_dataset_and_mask():
    rng = np.random.default_rng(5)
    f = _smooth_random(rng, (120, 100), 2.0)
    m = np.ones_like(f, bool)
    m[:, 50:] = False
    g = f.copy()
    g[:, 50:] = 1e3  # garbage where masked: must not matter
    ac = autocorrelations(_ds(g, g, mask=m), max_lag=2e-3)
    ref = autocorrelation_2d(f[:, :50], max_lag=(20, 20))
    np.testing.assert_allclose(ac["C_x"].values[0], ref, atol=1e-10)
    assert ac["lag_x"].attrs["units"] == "m"


def test_histogram_figure_without_samples_says_so(tmp_path, monkeypatch):
    """A run where nothing moves yet (issue 24: ``grainfall run --preset water --scale 0.05
    --until 0.01``) has a histograms result with no sample: the figure says why, no IndexError."""
    from grainfall import plotting

    rng = np.random.default_rng(2)
    h = velocity_histograms(_ds(rng.normal(0, 0.3, (50, 60)), rng.normal(0, 0.3, (50, 60))))
    rows = h.rename({"time": "sample"}).isel(sample=slice(0, 0))
    notes = []
    real = plotting._save

    def keep(fig, out, stem):
        notes.extend(" ".join(t.get_text().split()) for ax in fig.axes for t in ax.texts)
        return real(fig, out, stem)

    monkeypatch.setattr(plotting, "_save", keep)
    plotting.fig_histograms({"histograms": rows}, tmp_path, "fig14", "water")
    assert (tmp_path / "fig14.png").is_file()
    assert notes == ["no histogram sample: nothing moves below the surface"] * 2, notes
