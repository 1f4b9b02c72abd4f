"""Multi-pass CIV with window deformation (grainfall.civ.multipass, beyond Niebling et al. 2010):
the B-spline deformation, the fast median test, accuracy per pass on known fields, masks,
convergence, passes=1 bitwise the paper's method, options, fingerprints, pair files, the CLI."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy import ndimage

from grainfall import civ
from grainfall.civ import CivOptions, CivOptionsError, run_pairs
from grainfall.civ.deform import (
    deform,
    deform_pair,
    fill_invalid,
    resample_field,
    spline_coefficients,
)
from grainfall.civ.residual import residual_correlation
from grainfall.civ.validate import _MEDIAN8_NET, _median_test, _median_test_3x3

PIXEL, FPS = 1e-4, 1000.0
SHAPE = (96, 112)


def smooth_texture(shape, sigma: float = 1.2, seed: int = 3, pad: int = 24) -> np.ndarray:
    """Band-limited random texture (gray levels 30-230), padded by ``pad`` on every side."""
    rng = np.random.default_rng(seed)
    t = ndimage.gaussian_filter(rng.normal(size=(shape[0] + 2 * pad, shape[1] + 2 * pad)), sigma)
    return (t - t.min()) / (t.max() - t.min()) * 200.0 + 30.0


def warp_pair(shape, fr, fc, pad: int = 24, seed: int = 3):
    """Frames (t, t + dt) of a texture moved by ``(fr, fc)(r, c)`` [px]: frame 2 at p shows the
    texture at X^-1(p), X(q) = q + d(q) (fixed-point inverse, quintic splines)."""
    tex = smooth_texture(shape, pad=pad, seed=seed)
    r, c = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    img1 = ndimage.map_coordinates(tex, [r + pad, c + pad], order=5)
    r0, c0 = r.copy(), c.copy()
    for _ in range(30):
        r0, c0 = r - fr(r0, c0), c - fc(r0, c0)
    img2 = ndimage.map_coordinates(tex, [r0 + pad, c0 + pad], order=5)
    return img1, img2


def pixel_field(ds):
    """(drow, dcol) [px] of a CIV dataset in image orientation, and its interior margin."""
    drow = -ds.uy.values[0][::-1] / (PIXEL * FPS)
    dcol = ds.ux.values[0][::-1] / (PIXEL * FPS)
    return drow, dcol, ds.attrs["half_window"] + ds.attrs["search"]


def rms_error(ds, fr, fc, region=None) -> float:
    """RMS error [px] of a CIV dataset against the field ``(fr, fc)`` over valid vectors."""
    drow, dcol, m = pixel_field(ds)
    rr, cc = np.mgrid[m : SHAPE[0] - m, m : SHAPE[1] - m].astype(float)
    e2 = (drow - fr(rr, cc)) ** 2 + (dcol - fc(rr, cc)) ** 2
    ok = np.isfinite(e2) if region is None else np.isfinite(e2) & region(rr, cc)
    return float(np.sqrt(np.mean(e2[ok])))


def lamb_oseen(peak: float, core: float, centre, drift):
    """Lamb-Oseen vortex of largest displacement ``peak`` [px], core radius ``core`` [px]."""
    g = peak * core / 0.6382

    def w(r, c):
        rho2 = (r - centre[0]) ** 2 + (c - centre[1]) ** 2 + 1e-12
        return g * (1.0 - np.exp(-rho2 / core**2)) / rho2

    return (
        lambda r, c: drift[0] + w(r, c) * (c - centre[1]),
        lambda r, c: drift[1] - w(r, c) * (r - centre[0]),
    )


FLOWS = {
    "uniform": (lambda r, c: 1.3 + 0 * r, lambda r, c: -2.6 + 0 * c),
    "shear": (lambda r, c: 0.5 + 0 * r, lambda r, c: 0.15 * (r - 48)),
    "vortex": lamb_oseen(2.5, 15.0, (48.0, 56.0), (0.4, -0.7)),
}


# ---------------------------------------------------------------------------------------------
# the pieces
# ---------------------------------------------------------------------------------------------
def test_spline_deformation_is_scipys_and_a_zero_field_changes_nothing():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (40, 53)).astype(np.uint8)
    coef = spline_coefficients(img)
    np.testing.assert_allclose(coef, ndimage.spline_filter(img.astype(float), 3, mode="mirror"),
                               atol=1e-3)  # fmt: skip
    # a zero field leaves both frames unchanged (to float32 rounding)
    a, b = deform_pair(coef, coef, np.zeros(img.shape), np.zeros(img.shape))
    np.testing.assert_allclose(a, img, atol=2e-3)
    np.testing.assert_allclose(b, img, atol=2e-3)
    # any field: scipy's cubic B-spline interpolation with mirror boundaries
    dr, dc = rng.uniform(-3, 3, img.shape), rng.uniform(-3, 3, img.shape)
    r, c = np.mgrid[0:40, 0:53].astype(float)
    ref = ndimage.map_coordinates(img.astype(float), [r + dr, c + dc], order=3, mode="mirror")
    np.testing.assert_allclose(deform(coef, dr, dc), ref, atol=1e-3)
    # symmetric: half the displacement each way
    a, b = deform_pair(coef, coef, dr, dc)
    np.testing.assert_allclose(a, deform(coef, dr, dc, -0.5), atol=1e-4)
    np.testing.assert_allclose(b, deform(coef, dr, dc, 0.5), atol=1e-4)


def test_residual_correlation_is_symmetric_and_finds_small_shifts():
    tex = smooth_texture((60, 70), pad=0).astype(np.float32)
    rr, rc, q = residual_correlation(tex, tex, 3, 1)
    inner = np.isfinite(rr)
    assert inner.sum() == (60 - 10) * (70 - 10)  # margin i + 2 r
    assert np.abs(rr[inner]).max() < 1e-2 and np.abs(rc[inner]).max() < 1e-2  # equal frames: 0
    np.testing.assert_allclose(q[inner], 1.0, atol=1e-4)
    moved = ndimage.shift(tex.astype(float), (0.3, -0.2), order=5, mode="mirror")
    rr, rc, _ = residual_correlation(tex, moved, 3, 1)
    assert np.nanmedian(rr) == pytest.approx(0.3, abs=0.04)
    assert np.nanmedian(rc) == pytest.approx(-0.2, abs=0.04)


def test_fill_and_the_move_between_frame_and_half_way_positions():
    dr = np.arange(30.0).reshape(5, 6)
    ok = np.ones(dr.shape, bool)
    ok[2, 3] = ok[0, 0] = False
    fr, fc = fill_invalid(dr, -dr, ok)
    assert fr[2, 3] == pytest.approx(np.mean(dr[1:4, 2:5][ok[1:4, 2:5]]))
    assert fr[0, 0] == pytest.approx(np.mean([dr[0, 1], dr[1, 0], dr[1, 1]]))
    np.testing.assert_array_equal(fr[ok], dr[ok])
    # uniform field: the same at both positions; a shear moves by half a displacement
    u = np.full((20, 20), 1.5)
    np.testing.assert_allclose(resample_field(u, -u, 1.0)[0], 1.5)
    r = np.arange(20.0)[:, None] * np.ones((1, 20))
    d_half = 0.1 * r  # d(y) = 0.1 y, dr = 2: D(x) = d(x + D/2) = 0.1 (x + 1)
    out_r, _ = resample_field(np.full((20, 20), 2.0), 0.1 * r, 1.0)
    assert out_r[5, 5] == pytest.approx(2.0)
    _, out_c = resample_field(np.full((20, 20), 2.0), d_half, 1.0)
    assert out_c[5, 5] == pytest.approx(0.1 * 6.0, abs=1e-9)


def test_median_network_and_fast_median_test_equal_the_general_one():
    for bits in itertools.product([0, 1], repeat=8):
        v = list(bits)
        for p, q in _MEDIAN8_NET:
            v[p], v[q] = min(v[p], v[q]), max(v[p], v[q])
        s = sorted(bits)
        assert (v[3], v[4]) == (s[3], s[4])
    rng = np.random.default_rng(7)
    for shape, frac in [((3, 3), 0.0), ((17, 23), 0.0), ((17, 23), 0.3), ((40, 31), 0.6)]:
        u, v = rng.normal(size=shape), rng.normal(size=shape)
        u[rng.random(shape) < 0.05] = 5.0
        valid = rng.random(shape) >= frac
        slow, fast = np.empty(shape), np.empty(shape)
        _median_test(u, v, valid, 1, 0.1, slow)
        _median_test_3x3(u, v, valid, 0.1, fast)
        np.testing.assert_array_equal(fast, slow)  # the same numbers, bit for bit


# ---------------------------------------------------------------------------------------------
# the method
# ---------------------------------------------------------------------------------------------
def test_one_pass_is_bitwise_the_papers_method():
    fr, fc = FLOWS["shear"]
    a, b = warp_pair(SHAPE, fr, fc)
    for kw in ({}, {"subpixel": True, "zero_mean": True, "outlier_threshold": 2.0}):
        ref = civ.civ_pair(a, b, PIXEL, FPS, **kw)
        one = civ.civ_pair(
            a, b, PIXEL, FPS, passes=1, refine_search=2, smooth_half_window=3, tolerance=0.1, **kw
        )  # fmt: skip  (later-pass settings: unused)
        for v in ("ux", "uy", "quality", "mask"):
            np.testing.assert_array_equal(one[v].values, ref[v].values)
        assert one.attrs["passes"] == 1 and "rms_corrections" not in one.attrs
    # ... which is the stages of Eqs. (1)-(7) composed by hand
    res = civ.correlate(a, b)
    dr, dc, _ = civ.weighted_average(res.drow, res.dcol, res.cmax, res.valid, 3)
    drow, dcol, _ = pixel_field(civ.civ_pair(a, b, PIXEL, FPS, passes=1))
    np.testing.assert_array_equal(np.isfinite(drow), np.isfinite(dr))
    np.testing.assert_allclose(drow, dr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dcol, dc, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    ("flow", "limits"),
    [  # rms error [px] after passes 1 (sub-pixel), 2, 3; measured 0.053/0.052/0.011,
        ("uniform", (0.07, 0.07, 0.02)),  # 0.099/0.062/0.030, 0.087/0.074/0.047
        ("shear", (0.13, 0.08, 0.045)),
        ("vortex", (0.11, 0.095, 0.065)),
    ],
)
def test_accuracy_of_each_pass_on_known_fields(flow, limits):
    fr, fc = FLOWS[flow]
    a, b = warp_pair(SHAPE, fr, fc)
    paper = rms_error(civ.civ_pair(a, b, PIXEL, FPS), fr, fc)
    errs = [rms_error(civ.civ_pair(a, b, PIXEL, FPS, subpixel=True), fr, fc)]
    for n in (2, 3):
        ds = civ.civ_pair(a, b, PIXEL, FPS, passes=n)
        assert ds.attrs["passes_run"] == n and len(ds.attrs["rms_corrections"]) == n - 1
        assert float(ds["mask"].mean()) > 0.99
        errs.append(rms_error(ds, fr, fc))
    assert paper > 0.2  # integer displacements (peak locking)
    for e, lim in zip(errs, limits, strict=True):
        assert e < lim, (errs, limits)
    assert errs[2] < errs[1] < paper and errs[2] < 0.6 * errs[0]


def test_pass_two_removes_the_shear_bias_of_fixed_windows():
    """Strong shear (0.3 px per px): fixed-window correlations are biased, deformed ones not."""
    fr, fc = (lambda r, c: 0.3 + 0 * r), (lambda r, c: 0.3 * (r - 48))
    a, b = warp_pair(SHAPE, fr, fc)

    def strong(r, c):
        return np.abs(r - 48) < 18  # up to 5.4 px: inside the search of pass 1 (l = 6)

    sub = rms_error(civ.civ_pair(a, b, PIXEL, FPS, subpixel=True), fr, fc, strong)
    two = rms_error(civ.civ_pair(a, b, PIXEL, FPS, passes=2), fr, fc, strong)
    three = rms_error(civ.civ_pair(a, b, PIXEL, FPS, passes=3), fr, fc, strong)
    assert two < 0.5 * sub and three < 0.3 * sub, (sub, two, three)  # 0.15, 0.049, 0.031 px


def test_masks_are_respected():
    """No vector from masked pixels, none leaking into them; far vectors do not see the block."""
    fr, fc = FLOWS["vortex"]
    a, b = warp_pair(SHAPE, fr, fc)
    rm = np.ones(SHAPE, bool)
    rm[30:60, 20:50] = False
    rng = np.random.default_rng(4)
    fields = []
    for _ in range(2):  # two different garbage contents of the masked block
        bb = b.copy()
        bb[30:60, 20:50] = rng.uniform(0, 255, (30, 30))
        fields.append(civ.civ_pair(a, bb, PIXEL, FPS, passes=3, region_mask=rm))
    ds = fields[0]
    drow, dcol, m = pixel_field(ds)
    inner = rm[m:-m, m:-m]
    mask = ds["mask"].values[0][::-1]
    assert not mask[~inner].any() and np.isnan(drow[~inner]).all()  # nothing in the block
    assert mask[inner].mean() > 0.98
    # next to the block the zones see its garbage (as in the paper's method, which errs more
    # there); from 10 px on, the field is as good as anywhere
    rr, cc = np.mgrid[m : SHAPE[0] - m, m : SHAPE[1] - m]
    dist = np.maximum(np.maximum(30 - rr, rr - 59), np.maximum(20 - cc, cc - 49))
    err = np.hypot(drow - fr(rr, cc), dcol - fc(rr, cc))
    assert np.sqrt(np.mean(err[inner & (dist >= 10) & mask] ** 2)) < 0.08
    pd, pc, _ = pixel_field(civ.civ_pair(a, bb, PIXEL, FPS, region_mask=rm))
    perr = np.hypot(pd - fr(rr, cc), pc - fc(rr, cc))
    near = inner & (dist < 10) & mask
    assert np.sqrt(np.mean(err[near] ** 2)) < np.sqrt(np.mean(perr[near] ** 2))
    # far from the block the field does not depend on what the block holds
    d2, c2, _ = pixel_field(fields[1])
    far = inner & (dist > 40)
    assert far.sum() > 200
    np.testing.assert_allclose(drow[far], d2[far], atol=1e-5)  # float32 rounding of the frame
    np.testing.assert_allclose(dcol[far], c2[far], atol=1e-5)  # means: nothing more
    # a low-texture mask (min_std) works the same way
    flat = a.copy()
    flat[10:40, 60:100] = 120.0
    ds = civ.civ_pair(flat, b, PIXEL, FPS, passes=2, min_std=3.0)
    mask = ds["mask"].values[0][::-1]
    assert not mask[10 : 40 - 12, 60 : 100 - 12].any() and mask.mean() > 0.7


def test_convergence_is_reported_and_the_tolerance_stops_early():
    fr, fc = FLOWS["vortex"]
    a, b = warp_pair(SHAPE, fr, fc)
    ds = civ.civ_pair(a, b, PIXEL, FPS, passes=4, half_window=(4, 3))
    rc = np.atleast_1d(ds.attrs["rms_corrections"])
    assert len(rc) == 3 and rc[0] > rc[1] > rc[2] > 0
    assert list(np.atleast_1d(ds.attrs["half_windows"])) == [4, 3, 3, 3]
    tol = float(rc[1]) * 1.01
    early = civ.civ_pair(a, b, PIXEL, FPS, passes=4, half_window=(4, 3), tolerance=tol)
    assert early.attrs["passes_run"] == 3 and early.attrs["passes"] == 4
    assert early.attrs["tolerance"] == pytest.approx(tol)
    np.testing.assert_allclose(np.atleast_1d(early.attrs["rms_corrections"]), rc[:2])
    assert "multi-pass" in early.attrs["method"] and early.attrs["refine_search"] == 1


def test_options_fingerprints_and_pair_files(tmp_path):
    o = CivOptions(passes=3)
    assert o.half_windows == (3, 4, 4) and o.margin == 9 and o.multipass
    assert CivOptions(half_window="8,5,3", passes=3).half_windows == (8, 5, 3)
    assert CivOptions(half_window=(5, 3), passes=4).half_windows == (5, 3, 3, 3)
    with pytest.raises(CivOptionsError, match="half_window.*3 zone sizes for 1 pass"):
        CivOptions(half_window=(8, 5, 3))
    for bad in ({"passes": 0}, {"refine_search": 0}, {"smooth_half_window": -1},
                {"tolerance": 0.0}, {"half_window": (3, 0)}):  # fmt: skip
        with pytest.raises(CivOptionsError, match=next(iter(bad))):
            CivOptions(**bad)
    # the new options enter the fingerprint only when not at their defaults
    base = CivOptions().fingerprint(PIXEL, FPS)
    same = CivOptions(passes=1, refine_search=1, smooth_half_window=1, tolerance=None)
    assert same.fingerprint(PIXEL, FPS) == base
    fp = json.loads(CivOptions(passes=3, half_window=(8, 5, 3)).fingerprint(PIXEL, FPS))
    assert fp["passes"] == 3 and fp["half_window"] == [8, 5, 3]
    # pair files carry the per-pass record and are reused
    fr, fc = FLOWS["uniform"]
    frames = list(warp_pair((60, 64), fr, fc))
    opts = CivOptions(passes=2)
    first = run_pairs(frames, [(0, 1)], opts, pixel_size=PIXEL, fps=FPS, out=tmp_path)
    assert first.attrs["passes_run"] == 2  # netCDF gives a 1-element attribute as a scalar
    assert np.atleast_1d(first.attrs["rms_corrections"]).shape == (1,)
    seen = []
    again = run_pairs(frames, [(0, 1)], opts, pixel_size=PIXEL, fps=FPS, out=tmp_path,
                      on_pair=lambda pair, fail, reused: seen.append(reused))  # fmt: skip
    assert seen == [True]
    np.testing.assert_array_equal(again.ux.values, first.ux.values)


def test_civ_command_with_passes(tmp_path):
    from typer.testing import CliRunner

    from grainfall.cli import app
    from grainfall.io.images import write_image

    fr, fc = FLOWS["uniform"]
    a, b = warp_pair((60, 64), fr, fc)
    paths = [write_image(tmp_path / f"f{k}.png", f.astype(np.uint8)) for k, f in enumerate((a, b))]
    out = tmp_path / "out"
    base = ["civ", *map(str, paths), "--out", str(out), "--no-figures"]
    r = CliRunner().invoke(app, [*base, "--passes", "3", "--half-window", "4,3"])
    assert r.exit_code == 0, r.output
    import xarray as xr

    with xr.open_dataset(out / "civ.nc") as ds:
        assert ds.attrs["passes_run"] == 3 and list(ds.attrs["half_windows"]) == [4, 3, 3]
    r = CliRunner().invoke(app, [*base, "--passes", "3", "--half-window", "4,x"])
    assert r.exit_code == 2 and "half-window" in r.output
    r = CliRunner().invoke(app, [*base, "--half-window", "4,3"])  # two zones, one pass
    assert r.exit_code != 0 and "passes" in r.output


def test_civ_test_multipass_beats_the_papers_method():
    """Figs. 3-4 on rendered grains: sigma_u and alpha at least 30 % below the paper's method."""
    from grainfall.io import render

    d, dt = 140e-6, 1e-3
    w, h = 0.0096, 0.0128

    def fingers(x, y):
        k = 2 * np.pi / 0.012
        amp = 0.8 * d / dt
        return amp * np.sin(k * x) * np.cos(k * y), -amp * np.cos(k * x) * np.sin(
            k * y
        ) - 2 * d / dt

    a, b = render.advect_snapshot(render.synthetic_snapshot(w, h, seed=2), fingers, dt)
    opts = {"noise": 2.0}
    paper = civ.civ_test(a, b, cell=(w, h), render_options=opts)
    multi = civ.civ_test(a, b, cell=(w, h), render_options=opts, passes=3)
    assert multi.n_points > 0.9 * paper.n_points
    assert multi.sigma_u < 0.7 * paper.sigma_u, (multi.summary(), paper.summary())
    assert multi.alpha_deg < 0.7 * paper.alpha_deg
    assert multi.params["passes"] == 3
