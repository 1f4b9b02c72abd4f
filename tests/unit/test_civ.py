"""CIV (Sec. II, Eqs. 1-7 of Niebling et al. 2010): exactness, sub-pixel accuracy, references."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from grainfall import civ
from grainfall.io.images import FrameSequence, write_image

RNG = np.random.default_rng(20100101)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def smooth_texture(n: int, sigma: float = 1.2, seed: int = 3, pad: int = 24) -> np.ndarray:
    """Band-limited random texture (gray levels 30-230), ``(n + 2 pad)^2``."""
    rng = np.random.default_rng(seed)
    t = ndimage.gaussian_filter(rng.normal(size=(n + 2 * pad, n + 2 * pad)), sigma)
    return (t - t.min()) / (t.max() - t.min()) * 200.0 + 30.0


def warp_pair(n: int, fr, fc, pad: int = 24):
    """Frames (t, t + dt) of a texture moved by the displacement field ``(fr, fc)(r, c)``.

    Frame 2 at pixel p shows the texture point that was at X^-1(p) in frame 1, with
    X(q) = q + d(q); the inverse is found by fixed-point iteration, and the texture is sampled with
    quintic splines.
    """
    tex = smooth_texture(n, pad=pad)
    r, c = np.mgrid[0:n, 0:n].astype(float)
    img1 = ndimage.map_coordinates(tex, [r + pad, c + pad], order=5)
    r0, c0 = r.copy(), c.copy()
    for _ in range(30):
        r0, c0 = r - fr(r0, c0), c - fc(r0, c0)
    img2 = ndimage.map_coordinates(tex, [r0 + pad, c0 + pad], order=5)
    return img1, img2


def displacement_error(img1, img2, fr, fc, **kw) -> float:
    """RMS error [px] of the averaged CIV displacement (Eqs. 6-7) against the truth."""
    res = civ.correlate(img1, img2, subpixel=kw.pop("subpixel", False), **kw)
    dr, dc, _ = civ.weighted_average(res.drow, res.dcol, res.cmax, res.valid, res.half_window)
    m = res.margin
    n0, n1 = img1.shape
    rr, cc = np.mgrid[m : n0 - m, m : n1 - m].astype(float)
    er, ec = dr - fr(rr, cc), dc - fc(rr, cc)
    return float(np.sqrt(np.mean(er**2 + ec**2)))


def reference_correlation(a, b, half, search, zero_mean=False):
    """Direct, slow Eqs. (1)-(5): (C_max, drow, dcol) on the interior grid, shortest-shift ties."""
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    m = half + search
    ny, nx = a.shape
    shifts = sorted(
        ((dr, dc) for dr in range(-search, search + 1) for dc in range(-search, search + 1)),
        key=lambda s: (s[0] ** 2 + s[1] ** 2, s[0], s[1]),
    )
    cm = np.full((ny - 2 * m, nx - 2 * m), -np.inf)
    dr_ = np.zeros(cm.shape, int)
    dc_ = np.zeros(cm.shape, int)
    for r in range(m, ny - m):
        for c in range(m, nx - m):
            za = a[r - half : r + half + 1, c - half : c + half + 1]
            if zero_mean:
                za = za - za.mean()
            for dr, dc in shifts:
                zb = b[r + dr - half : r + dr + half + 1, c + dc - half : c + dc + half + 1]
                if zero_mean:
                    zb = zb - zb.mean()
                val = np.sum(za * zb) / np.sqrt(np.sum(za * za) * np.sum(zb * zb))
                if val > cm[r - m, c - m] + 1e-6:
                    cm[r - m, c - m] = val
                    dr_[r - m, c - m] = dr
                    dc_[r - m, c - m] = dc
    return cm, dr_, dc_


def reference_average(d, cmax, valid, half):
    """Direct, slow Eqs. (6)-(7): <w d>_i / <w>_i, w = 1/(3 - 2 C_max), truncated windows."""
    ny, nx = d.shape
    out = np.full(d.shape, np.nan)
    for r in range(ny):
        for c in range(nx):
            num = den = 0.0
            for p in range(max(0, r - half), min(ny, r + half + 1)):
                for q in range(max(0, c - half), min(nx, c + half + 1)):
                    if valid[p, q]:
                        w = 1.0 / (3.0 - 2.0 * cmax[p, q])
                        num += w * d[p, q]
                        den += w
            if den > 0:
                out[r, c] = num / den
    return out


# ---------------------------------------------------------------------------------------------
# the paper's method
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shift", [(0, 0), (2, -3), (-6, 6), (5, 1), (-1, -4)])
def test_integer_shift_recovered_exactly(shift):
    a = RNG.integers(0, 256, (96, 128)).astype(np.uint8)
    b = np.roll(a, shift, axis=(0, 1))
    res = civ.correlate(a, b)  # Eqs. (1)-(5): every pixel finds the shift exactly
    np.testing.assert_array_equal(res.drow, shift[0])
    np.testing.assert_array_equal(res.dcol, shift[1])
    ds = civ.civ_pair(a, b, pixel_size=1e-4, fps=1000.0)
    # velocity: dcol * pixel * fps in x; rows grow downwards so uy = -drow * pixel * fps
    assert np.all(ds.mask.values)
    np.testing.assert_allclose(ds.ux.values, shift[1] * 1e-4 * 1000.0, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ds.uy.values, -shift[0] * 1e-4 * 1000.0, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ds.quality.values, 1.0, atol=1e-6)


def test_correlation_matches_direct_reference():
    a = RNG.integers(0, 256, (26, 30)).astype(np.uint8)
    b = np.clip(np.roll(a, (1, -2), axis=(0, 1)) + RNG.normal(0, 25, a.shape), 0, 255)
    b = b.astype(np.uint8)
    for zero_mean in (False, True):
        res = civ.correlate(a, b, half_window=2, search=3, zero_mean=zero_mean)
        cm, dr, dc = reference_correlation(a, b, 2, 3, zero_mean)
        np.testing.assert_allclose(res.cmax, cm, atol=2e-5)
        np.testing.assert_array_equal(res.drow, dr)
        np.testing.assert_array_equal(res.dcol, dc)


def test_weighting_eqs_6_7_matches_direct_reference():
    d = RNG.integers(-6, 7, (17, 23)).astype(float)
    cmax = RNG.uniform(0.2, 1.0, d.shape)
    valid = RNG.uniform(size=d.shape) > 0.2
    for half in (1, 3):
        dr, dc, wsum = civ.weighted_average(d, -d, cmax, valid, half)
        ref = reference_average(d, cmax, valid, half)
        np.testing.assert_allclose(dr, ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(dc, -ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(civ.correlation_weight([1.0, 0.0, 0.5]), [1.0, 1 / 3, 0.5])


def test_weighting_favours_good_correlations():
    """Two pixels, displacements 0 and 1 px, C_max 1 and 0: the average is 1/(1 + 1/3) * 0 ..."""
    d = np.array([[0.0, 1.0]])
    out, _, _ = civ.weighted_average(d, d, np.array([[1.0, 0.0]]), np.ones((1, 2), bool), 1)
    np.testing.assert_allclose(out[0], (1.0 / 3.0) / (1.0 + 1.0 / 3.0))


# ---------------------------------------------------------------------------------------------
# sub-pixel option
# ---------------------------------------------------------------------------------------------
def _vortex(n: int, rc: float = 18.0, umax: float = 3.0):
    """Lamb-Oseen vortex centred in the frame, peak displacement ``umax`` px near r = 1.12 rc."""
    gamma = umax * 2 * np.pi * 1.12 * rc / (1 - np.exp(-(1.12**2)))

    def ut(r, c):
        y, x = r - n / 2, c - n / 2
        rr = np.hypot(x, y) + 1e-12
        return gamma / (2 * np.pi * rr) * (1 - np.exp(-(rr**2) / rc**2)), x / rr, y / rr

    def fr(r, c):
        u, cx, _ = ut(r, c)
        return u * cx

    def fc(r, c):
        u, _, cy = ut(r, c)
        return -u * cy

    return fr, fc


N = 128
FLOWS = {
    "uniform": (lambda r, c: 1.3 + 0 * r, lambda r, c: -2.6 + 0 * c),
    "shear": (lambda r, c: 0.5 + 0 * r, lambda r, c: 0.035 * (r - N / 2)),
    "lamb_oseen": _vortex(N),
}


@pytest.mark.parametrize("flow", list(FLOWS))
def test_subpixel_recovers_smooth_flows(flow):
    fr, fc = FLOWS[flow]
    img1, img2 = warp_pair(N, fr, fc)
    err_sub = displacement_error(img1, img2, fr, fc, subpixel=True)
    err_int = displacement_error(img1, img2, fr, fc, subpixel=False)
    assert err_sub < 0.1, (flow, err_sub)
    assert err_sub < 0.5 * err_int
    assert displacement_error(img1, img2, fr, fc, subpixel=True, zero_mean=True) < 0.1


def test_subpixel_three_point_fit_on_axis_shift():
    fr, fc = (lambda r, c: 0.3 + 0 * r), (lambda r, c: 0 * c)
    img1, img2 = warp_pair(96, fr, fc)
    assert displacement_error(img1, img2, fr, fc, subpixel="gauss3") < 0.1
    with pytest.raises(ValueError, match="subpixel"):
        civ.correlate(img1, img2, subpixel="spline")


# ---------------------------------------------------------------------------------------------
# the dataset, masks, outliers
# ---------------------------------------------------------------------------------------------
def test_dataset_contract_and_orientation():
    a = RNG.integers(0, 256, (64, 80)).astype(np.uint8)
    b = np.roll(a, (-2, 1), axis=(0, 1))  # texture moves up 2 rows, right 1 column
    ds = civ.civ_pair(a, b, 2e-4, 50.0, time=0.3, stride=2, origin=(1e-3, 2e-3))
    assert ds.ux.dims == ("time", "y", "x")
    assert ds.attrs["source"] == "civ"
    for k in ("spacing", "pixel_size", "fps", "half_window", "search"):
        assert k in ds.attrs
    assert ds.attrs["spacing"] == pytest.approx(4e-4)
    assert ds.ux.attrs["units"] == "m/s"
    assert np.all(np.diff(ds.y.values) > 0) and np.all(np.diff(ds.x.values) > 0)
    m = 3 + 6
    # pixel centres, y up from the frame's bottom-left corner
    assert ds.x.values[0] == pytest.approx(1e-3 + (m + 0.5) * 2e-4)
    # grid rows 9, 11, ..., 53 of the image (stride 2): row 53 is the lowest y
    assert ds.y.values[0] == pytest.approx(2e-3 + (64 - 53 - 0.5) * 2e-4)
    assert ds.y.values[-1] == pytest.approx(2e-3 + (64 - m - 0.5) * 2e-4)
    np.testing.assert_allclose(ds.uy.values, 2 * 2e-4 * 50.0)
    np.testing.assert_allclose(ds.ux.values, 1 * 2e-4 * 50.0)
    assert float(ds.time.values[0]) == 0.3


def test_region_and_texture_masks():
    a = RNG.integers(0, 256, (64, 64)).astype(np.uint8)
    a[:, :30] = 100  # flat region: no grains
    b = np.roll(a, (1, 1), axis=(0, 1))
    ds = civ.civ_pair(a, b, 1e-4, 1000.0, min_std=5.0)
    mask = ds.mask.values[0][::-1]  # image orientation
    cols = np.arange(9, 64 - 9)
    flat = cols + 3 + 3 < 30  # zone and averaging window inside the flat part
    assert not mask[:, flat].any()
    assert mask[:, cols - 3 > 33].all()
    assert np.isnan(ds.ux.values[0][::-1][:, flat]).all()
    region = np.zeros((64, 64), bool)
    region[20:40, 20:40] = True
    ds2 = civ.civ_pair(a, b, 1e-4, 1000.0, region_mask=region)
    assert ds2.mask.values.sum() < 20 * 20 + 1
    with pytest.raises(ValueError, match="region_mask"):
        civ.civ_pair(a, b, 1e-4, 1000.0, region_mask=region[:10])


def test_median_test_detects_and_replacement_is_separate():
    u = np.full((20, 20), 2.0)
    v = np.full((20, 20), -1.0)
    u[5, 7] = 6.0
    v[12, 3] = 4.0
    bad = civ.normalized_median_test(u, v)
    assert bad[5, 7] and bad[12, 3] and bad.sum() == 2
    a = RNG.integers(0, 256, (48, 48)).astype(np.uint8)
    ds = civ.civ_pair(a, np.roll(a, (1, 2), axis=(0, 1)), 1e-4, 1000.0, average_half_window=0)
    ds.ux.values[0, 4, 6] = 9.0
    out = civ.normalized_median_test(ds)
    assert out.dims == ("time", "y", "x") and bool(out[0, 4, 6]) and int(out.sum()) == 1
    rep = civ.replace_outliers(ds, out, "median")
    assert rep.ux.values[0, 4, 6] == pytest.approx(0.2)
    assert ds.ux.values[0, 4, 6] == 9.0  # input untouched
    nan = civ.replace_outliers(ds, out, "nan")
    assert np.isnan(nan.ux.values[0, 4, 6]) and not nan["mask"].values[0, 4, 6]


def test_outlier_threshold_excludes_outliers_from_average():
    a = RNG.integers(0, 256, (60, 60)).astype(np.uint8)
    b = np.roll(a, (2, 1), axis=(0, 1))
    b[30:33, 30:33] = RNG.integers(0, 256, (3, 3))  # a corrupted patch
    ds = civ.civ_pair(a, b, 1e-4, 1000.0, outlier_threshold=2.0)
    ok = ds.mask.values
    np.testing.assert_allclose(ds.ux.values[ok], 0.1, atol=1e-9)
    np.testing.assert_allclose(ds.uy.values[ok], -0.2, atol=1e-9)


def test_bad_inputs_give_clear_errors():
    a = np.zeros((40, 40), np.uint8)
    with pytest.raises(ValueError, match="differ in shape"):
        civ.civ_pair(a, np.zeros((40, 41), np.uint8), 1e-4, 1000.0)
    with pytest.raises(ValueError, match="2-D"):
        civ.civ_pair(np.zeros((40, 40, 3), np.uint8), np.zeros((40, 40, 3), np.uint8), 1e-4, 1e3)
    with pytest.raises(ValueError, match="too small"):
        civ.civ_pair(a[:15, :15], a[:15, :15], 1e-4, 1000.0)
    with pytest.raises(ValueError, match="pixel_size"):
        civ.civ_pair(a, a, -1.0, 1000.0)


# ---------------------------------------------------------------------------------------------
# sequences and batches
# ---------------------------------------------------------------------------------------------
def test_sequence_and_batch_keep_finished_pairs(tmp_path):
    base = RNG.integers(0, 256, (48, 56)).astype(np.uint8)
    paths = []
    for k in range(5):
        p = write_image(tmp_path / f"f{k}.png", np.roll(base, (0, k), axis=(0, 1)))
        paths.append(p)
    paths[3].write_bytes(b"\x89PNG\r\n\x1a\n garbage")  # corrupt frame 3
    seq = FrameSequence(paths)
    mem = civ.civ_sequence([seq[0], seq[1], seq[2]], 1e-4, 100.0)
    assert mem.sizes["time"] == 2
    np.testing.assert_allclose(mem.time.values, [0.0, 0.01])
    rep = civ.civ_batch(seq, 1e-4, 100.0, tmp_path / "out")
    assert rep.done == [(0, 1), (1, 2)]
    assert [f["pair"] for f in rep.failed] == [[2, 3], [3, 4]]
    assert "f3.png" in rep.failed[0]["error"]
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert len(saved["done"]) == 2 and len(saved["failed"]) == 2
    import xarray as xr

    with xr.open_dataset(tmp_path / "out" / "civ.nc", engine="h5netcdf") as ds:
        assert ds.sizes["time"] == 2
        np.testing.assert_allclose(ds.ux.values, 1e-4 * 100.0)
    # on_error="raise": saves the finished pairs, then re-raises
    with pytest.raises(Exception, match="f3.png"):
        civ.civ_batch(seq, 1e-4, 100.0, tmp_path / "out2", on_error="raise")
    assert (tmp_path / "out2" / "civ.nc").exists()
    assert len(json.loads((tmp_path / "out2" / "report.json").read_text())["done"]) == 2
