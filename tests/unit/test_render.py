"""Camera-like rendering of snapshots and the CIV test of Figs. 3-4 on synthetic grains."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

from grainfall import civ
from grainfall.io import render
from grainfall.io.images import Camera, FrameSequence

D = 140e-6  # mean grain diameter [m]
W, H = 0.0192, 0.0256  # a 192 x 256 pixel window of the cell at 100 um per pixel
DT = 1e-3  # one frame at 1000 fps [s]


def falling_fingers(x, y):
    """A smooth test flow [m/s]: uniform fall of 2 diameters per frame plus convection cells of
    0.8 diameters per frame and 12 mm wavelength (the grains move 1.2-2.8 diameters per frame)."""
    k = 2 * np.pi / 0.012
    amp = 0.8 * D / DT
    return amp * np.sin(k * x) * np.cos(k * y), -amp * np.cos(k * x) * np.sin(k * y) - 2 * D / DT


@pytest.fixture(scope="module")
def packing():
    return render.synthetic_snapshot(W, H, seed=1)


@pytest.fixture(scope="module")
def pair(packing):
    return render.advect_snapshot(packing, falling_fingers, DT)


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
def test_disk_coverage_is_area_and_orientation():
    snap = {"x": np.array([2.03e-3]), "y": np.array([1.017e-3]), "radius": np.array([4.3e-4])}
    cam = Camera(1e-4, 1000.0, (30, 40))
    sums, cov = render.rasterize(snap, cam, np.ones(1), supersample=8)
    assert cov.sum() == pytest.approx(np.pi * 4.3**2, rel=5e-3)
    assert cov.max() == 1.0 and cov.min() == 0.0
    # centre (x, y) = (20.3, 10.17) px from the bottom-left: row from the top = 30 - 10.17
    rows, cols = np.mgrid[0:30, 0:40]
    assert (cov * (rows + 0.5)).sum() / cov.sum() == pytest.approx(30 - 10.17, abs=0.02)
    assert (cov * (cols + 0.5)).sum() / cov.sum() == pytest.approx(20.3, abs=0.02)


def test_frame_gray_levels_and_tracers():
    snap = {
        "x": np.array([1e-3, 3e-3]),
        "y": np.array([1e-3, 1e-3]),
        "radius": np.array([4e-4, 4e-4]),
        "tracer": np.array([False, True]),
    }
    img = render.render_frame(snap, cell=(4e-3, 2e-3), shade_jitter=0.0)
    assert img.dtype == np.uint8 and img.shape == (20, 40)
    assert img[10, 10] == 190 and img[10, 30] == 25 and img[0, 0] == 60
    bright = render.render_frame(snap, cell=(4e-3, 2e-3), background=240.0, shade_jitter=0.0)
    assert bright[0, 0] == 240
    noisy = render.render_frame(snap, cell=(4e-3, 2e-3), noise=3.0, blur=0.7, noise_seed=1)
    assert noisy.shape == img.shape and not np.array_equal(noisy, img)
    paper = render.render_frame(snap, cell=(4e-3, 2e-3), frame_shape=(1024, 512))
    assert paper.shape == (1024, 512)


def test_synthetic_packing_is_realistic(packing):
    r = packing.radius.values
    assert r.min() >= 0.5 * D * 0.9 - 1e-12 and r.max() <= 0.5 * D * 1.1 + 1e-12
    phi = np.sum(np.pi * r**2) / (W * H)
    assert phi == pytest.approx(0.8, abs=0.01)
    assert packing.tracer.values.mean() == pytest.approx(0.1, abs=0.005)
    img = render.render_frame(packing, cell=(W, H))
    assert img.shape == (256, 192)
    # 10 % dark tracers on light grains: the darkest tenth of pixels is well below the median
    assert np.percentile(img, 5) < 0.5 * np.median(img)


def test_layers_picture(packing):
    img = render.render_layers(packing, cell=(W, H))
    assert img.shape == (512, 384, 3) and img.dtype == np.uint8
    top = img[:40].reshape(-1, 3).mean(0)
    bottom = img[-40:].reshape(-1, 3).mean(0)
    assert np.abs(top - bottom).max() > 30  # different layers, different colours
    with pytest.raises(ValueError, match="layer"):
        render.render_layers({"x": [0.0], "y": [0.0], "radius": [1e-4]})


# ---------------------------------------------------------------------------------------------
# the CIV test (Figs. 3-4)
# ---------------------------------------------------------------------------------------------
def test_civ_test_reaches_paper_accuracy_and_subpixel_does_better(pair, tmp_path):
    a, b = pair
    opts = {"noise": 2.0}
    paper = civ.civ_test(a, b, cell=(W, H), render_options=opts)
    sub = civ.civ_test(a, b, cell=(W, H), render_options=opts, subpixel=True)
    # the paper: sigma_u = 0.19, alpha = 6.07 deg
    assert paper.sigma_u <= 0.19 and paper.alpha_deg <= 6.1, paper.summary()
    assert sub.sigma_u < paper.sigma_u and sub.alpha_deg < paper.alpha_deg, sub.summary()
    # sub-pixel + zero-mean correlation + median test: better still (0.04, 1.4 deg here)
    best = civ.civ_test(
        a, b, cell=(W, H), render_options=opts, subpixel=True, zero_mean=True,
        outlier_threshold=2.0,
    )  # fmt: skip
    assert best.sigma_u < 0.75 * sub.sigma_u and best.alpha_deg < sub.alpha_deg
    # the region covers the moving grains: most of the frame's interior
    assert paper.n_points > 0.9 * (256 - 18) * (192 - 18)
    assert paper.fields.displacement.values.min() > 0.9
    # Fig. 4 data: histograms of u/u_a (Eq. 8) for both fields; same mean and width
    h = paper.histograms
    f = paper.fields
    for comp in ("x", "y"):
        for src in ("civ", "sim"):
            p = h[f"p_{comp}_{src}"].values
            width = float(h[f"bin_{comp}"][1] - h[f"bin_{comp}"][0])
            assert np.sum(p) * width == pytest.approx(1.0, rel=1e-6)
        uc = f[f"u{comp}_civ"].values / h.attrs["u_a_civ"]
        us = f[f"u{comp}_sim"].values / h.attrs["u_a_sim"]
        assert np.nanmean(uc) == pytest.approx(np.nanmean(us), abs=0.03)
        assert np.nanstd(uc) == pytest.approx(np.nanstd(us), rel=0.2)
    written = paper.save(tmp_path / "civ_test")
    names = {p.name for p in written}
    for n in (
        "fig3_civ_test_fields.png",
        "fig3_civ_test_fields.pdf",
        "fig4_civ_test_histograms.pdf",
    ):
        assert n in names
    assert (tmp_path / "civ_test" / "summary.json").exists()


def _fake_run(tmp_path, pair, far):
    a, b = pair
    c, d = far
    snaps = [a, b, c, d]
    per_time = ["x", "y", "vx", "vy"]
    parts = xr.concat([s[per_time] for s in snaps], dim="time")
    parts = parts.assign_coords(time=[0.0, DT, 0.05, 0.05 + DT])
    for k in ("radius", "tracer", "layer"):
        parts[k] = a[k]
    cfg = SimpleNamespace(width=W, height=H, output=SimpleNamespace(pair_interval=DT))
    return SimpleNamespace(path=tmp_path, config=cfg, particles=parts)


def test_civ_test_and_render_on_a_run(pair, packing, tmp_path):
    far = render.advect_snapshot(packing, falling_fingers, DT, t0=0.05)
    run = _fake_run(tmp_path, pair, far)
    assert civ.select_pair(run.particles, 0.04, DT) == (2, 3)
    assert civ.select_pair(run.particles, 0.0, DT) == (0, 1)
    assert civ.select_pair(run.particles, 0.0, None) == (0, 1)
    res = civ.civ_test_run(run, time=0.0)
    assert res.params["snapshots"] == [0, 1] and res.sigma_u <= 0.19
    out = render.render_run(run, tmp_path / "frames", times=[0.0, DT], video=True, layers=True)
    assert len(out["frames"]) == 2 and len(out["layers"]) == 2 and len(out["video"]) == 1
    seq = FrameSequence(out["video"])
    assert len(seq) == 2 and seq.shape == (256, 192)
    ds = civ.civ_pair(seq[0], seq[1], 1e-4, 1.0 / DT)
    assert float(np.nanmean(ds.uy)) == pytest.approx(-2 * D / DT, rel=0.1)


# ---------------------------------------------------------------------------------------------
# camera defects (issue 12): each does what it says, seeded, off by default
# ---------------------------------------------------------------------------------------------
CELL = (0.004, 0.003)  # a 40 x 30 pixel frame at 100 um per pixel


@pytest.fixture(scope="module")
def small():
    return render.synthetic_snapshot(*CELL, seed=3).assign_coords(time=0.02)


def _blank(gray: float = 100.0):
    """A snapshot whose one grain is outside the frame: the frame is the background only."""
    snap = {"x": np.array([-1.0]), "y": np.array([-1.0]), "radius": np.array([1e-4])}

    def frame(**kw):
        return render.render_frame(snap, cell=(0.02, 0.012), background=gray, **kw).astype(float)

    return frame


@pytest.mark.parametrize(
    ("kw", "digest"),
    [
        ({}, "f839057d0e653574"),
        ({"blur": 0.7, "noise": 3.0, "noise_seed": 5}, "63d1686c41b201c8"),
        ({"background": 240.0, "shade_jitter": 0.0}, "50f2f19710ae603d"),
        ({"frame_shape": (40, 64), "seed": 2}, "141dee874400f9d6"),
    ],
)
def test_defaults_give_the_frames_of_before(small, kw, digest):
    """The digests are those of the frames rendered before the defects existed (grainfall
    e0b8a6b); the defects off, given as a preset or as zeros, change nothing."""
    import hashlib

    img = render.render_frame(small, cell=CELL, **kw)
    assert hashlib.sha256(img.tobytes()).hexdigest()[:16] == digest
    same = render.render_frame(small, cell=CELL, defects="ideal", **kw)
    zeros = render.render_frame(
        small, cell=CELL, illumination=0.0, background_drift=0.0, dead_pixels=0.0, bits=8, **kw
    )
    assert np.array_equal(img, same) and np.array_equal(img, zeros)


def test_noise_and_blur_statistics(small):
    frame = _blank(100.0)
    noisy = frame(noise=4.0, noise_seed=1) - frame()
    assert noisy.std() == pytest.approx(4.0, rel=0.06) and abs(noisy.mean()) < 0.2
    sharp = render.render_frame(small, cell=CELL).astype(float)
    soft = render.render_frame(small, cell=CELL, blur=1.0).astype(float)
    lap = lambda a: np.diff(a, 2, axis=0)[:, 1:-1] + np.diff(a, 2, axis=1)[1:-1]  # noqa: E731
    assert lap(soft).std() < 0.5 * lap(sharp).std()  # fine detail damped
    assert soft.mean() == pytest.approx(sharp.mean(), abs=0.5)  # light conserved


def test_uneven_illumination_is_a_smooth_relative_field():
    frame = _blank(100.0)
    lit = frame(illumination=0.2) / 100.0
    assert np.ptp(lit) == pytest.approx(0.2, abs=0.021)  # peak to peak, up to the 8-bit steps
    assert lit.min() >= 0.89 and lit.max() <= 1.11
    assert np.abs(np.diff(lit, axis=1)).max() <= 0.011  # smooth: at most one gray level a pixel
    other = frame(illumination=0.2, seed=5) / 100.0
    assert not np.array_equal(lit, other)  # the camera seed sets the lamp's direction


def test_background_drift_is_slow_and_smooth():
    frame = _blank(100.0)
    period = 0.5
    a = frame(background_drift=6.0, drift_period=period, frame_time=0.0) - 100.0
    b = frame(background_drift=6.0, drift_period=period, frame_time=0.001) - 100.0
    c = frame(background_drift=6.0, drift_period=period, frame_time=0.25) - 100.0
    assert a.std() == pytest.approx(6.0, rel=0.6) and 1.0 < np.sqrt((a**2).mean()) < 12.0
    assert np.abs(np.diff(a, axis=1)).max() <= 1.0  # smooth in space (8-bit steps)
    assert np.abs(b - a).max() <= 1.0  # one frame later: the same within a gray level
    assert np.sqrt(((c - a) ** 2).mean()) > 2.0  # half a period later: changed
    # the drift follows the snapshot's time when no frame_time is given
    snap = {"x": np.array([-1.0]), "y": np.array([-1.0]), "radius": np.array([1e-4]),
            "time": 0.25}  # fmt: skip
    via_time = render.render_frame(snap, cell=(0.02, 0.012), background=100.0,
                                   background_drift=6.0, drift_period=period)  # fmt: skip
    assert np.array_equal(via_time.astype(float) - 100.0, c)


def test_dead_pixels_are_fixed_and_stuck(small):
    frac = 0.01
    a = render.render_frame(small, cell=CELL, dead_pixels=frac, noise=2.0, noise_seed=1)
    b = render.render_frame(small, cell=CELL, dead_pixels=frac, noise=2.0, noise_seed=2)
    clean = render.render_frame(small, cell=CELL, noise=2.0, noise_seed=1)
    changed = a != clean
    n = round(frac * a.size)
    assert n - 2 <= changed.sum() <= n  # a stuck pixel may already have had its value
    stuck = (a == 0) | (a == 255)
    from grainfall.io.defects import dead_pixel_map

    r, c, v = dead_pixel_map(a.shape, frac, 0)
    assert r.size == n and set(np.unique(v)) <= {0, 255}
    assert np.array_equal(a[r, c], v) and np.array_equal(b[r, c], v)  # every frame
    assert stuck[r, c].all()
    r2, c2, _ = dead_pixel_map(a.shape, frac, 1)
    assert set(zip(r, c, strict=True)) != set(zip(r2, c2, strict=True))  # another camera


def test_bits_and_8_bit_quantisation(small):
    img = render.render_frame(small, cell=CELL, noise=3.0, noise_seed=1)
    assert img.dtype == np.uint8
    six = render.render_frame(small, cell=CELL, noise=3.0, noise_seed=1, bits=6)
    assert np.all(six % 4 == 0) and np.unique(six).size <= 64
    assert np.array_equal(six, (img >> 2) << 2)


def test_realistic_preset_is_seeded(small):
    a = render.render_frame(small, cell=CELL, defects="realistic", noise_seed=1)
    b = render.render_frame(small, cell=CELL, defects="realistic", noise_seed=1)
    c = render.render_frame(small, cell=CELL, defects="realistic", noise_seed=2)
    ideal = render.render_frame(small, cell=CELL)
    assert np.array_equal(a, b) and not np.array_equal(a, c) and not np.array_equal(a, ideal)
    d = render.CAMERA_PRESETS["realistic"]
    assert d.active and d.blur > 0 and d.noise > 0 and d.illumination > 0
    assert d.background_drift > 0 and d.dead_pixels > 0 and d.bits == 8
    # a value given replaces the preset's
    sharp = render.render_frame(small, cell=CELL, defects="realistic", blur=0.0, noise_seed=1)
    assert not np.array_equal(sharp, a)


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        ({"defects": "fancy"}, ["fancy", "ideal, realistic"]),
        ({"illumination": 1.5}, ["illumination", "[0, 1)"]),
        ({"noise": -1.0}, ["noise", ">= 0"]),
        ({"dead_pixels": 0.5}, ["dead_pixels", "[0, 0.1]"]),
        ({"bits": 12}, ["bits", "1-8"]),
        ({"drift_period": 0.0}, ["drift_period", "> 0"]),
    ],
)
def test_bad_defects_name_the_field_and_range(small, kw, words):
    with pytest.raises(ValueError) as err:
        render.render_frame(small, cell=CELL, **kw)
    assert all(w in str(err.value) for w in words) and "\n" not in str(err.value)
