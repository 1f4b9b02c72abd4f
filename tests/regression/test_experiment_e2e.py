"""End to end (issue 12): a rendered run treated as an experiment agrees with the run itself.

A tiny air run (scale 0.04: a 2 x 3.2 mm cell, about 250 grains 140 um across, 30 ms, one
snapshot per ms) is rendered with the realistic camera defects at 25 um per pixel (80 x 128
frames, 1000 frames/s), made an experiment by ``grainfall civ --t0 0 --passes 3`` and analysed by
``analyze_experiment``; the run itself by ``analyze_run`` with the options of
``matching_run_options`` (its grains averaged on the camera's pixels over the zone and window the
CIV averaged over, Sec. II's "equivalent procedure"). The issue's tolerances, experiment against
run: u_a within 10 %, the histograms' widths within 15 %, <k> within 20 %, the front within 2
grain diameters.

Measured first (this chain, seeds 1-6 and 11, relative error of the experiment's summary value;
the front: the largest difference over the snapshots, in grain diameters d = 140 um):

====  ======  ======  ======  ========  ========  =============  ============
seed  u_a     std_ux  std_uy  kmean_ux  kmean_uy  front_y (d)    images (d)
====  ======  ======  ======  ========  ========  =============  ============
1     -0.0 %  +37 %   -6.1 %  +13 %     +4.7 %    0.71           0.12
2     +4.8 %  +46 %   -12 %   +16 %     -7.6 %    0.71           0.48
3     -2.7 %  +56 %   -6.6 %  +18 %     -4.7 %    0.36           0.23
4     -0.5 %  +29 %   -9.3 %  +16 %     -2.4 %    0.71           0.25
5     +1.4 %  +28 %   -8.1 %  +19 %     -7.1 %    0.54           0.10
6     -8.8 %  +30 %   +0.7 %  +41 %     -3.0 %    0.54           0.17
11    +0.3 %  +39 %   -3.1 %  +23 %     +13 %     0.71           0.22
====  ======  ======  ======  ========  ========  =============  ============

("front_y": the experiment's density front ``motion.front_y`` against the run's at the same
times; "images": the images' front, front.nc ``front_y``, against the bottom edge of the run's ten
lowest grains.) The tolerances are the issue's where the worst seed meets them with room, tighter
where the measurement allows it; a margin is what is left above the worst seed:

- u_a: 10 % (worst 8.8 %, margin 1.2 points);
- std_uy: 15 % (worst 12.1 %, margin 2.9 points);
- kmean_uy: 20 % (worst 13.3 %, margin 6.7 points);
- fronts: 1 grain diameter, tighter than the issue's 2 (worst 0.71 d and 0.48 d; margin 0.29 d,
  1.6 pixels: the fronts move in steps of one pixel row, 0.18 d).

Two of the issue's numbers are missed, and are recorded as expected failures against the issue's
tolerance (and, separately, bounded so that they do not grow unnoticed):

- the width of u_x/u_a (+28 to +56 %, every seed): the grains hardly move sideways in a cell 14
  grains wide before the impact (std u_x/u_a about 0.03-0.08 in the run), and the CIV's noise
  (0.04-0.1 px per pair where the displacements are 0.5-1.5 px), the points at the lower edge of
  the falling front where the uneven illumination lifts the gray-level density of the empty cell
  above ``min_density`` (no texture there: vectors of order u_a in any direction), and the first
  pairs after the flip (a pair's mean displacement against the run's velocity at its first frame,
  when the fall starts from rest) all widen it;
- <k> of u_x (+13 to +41 %, above 20 % in 2 of 7 seeds): the same small u_x, whose noise puts
  power at high wave numbers.

With the paper's one-pass integer CIV instead of ``--passes 3`` (peak locking at displacements
below 1.5 px) the misses are larger and std_uy and kmean_uy miss too (std_ux +87 to +164 %,
std_uy +18 to +30 %, kmean_ux +79 to +125 %, kmean_uy +22 to +58 %; u_a +0.7 to +8.3 %; against
the run averaged like that CIV, seeds 1-4 and 11).

The ideal camera is not closer than the realistic one for u_a: its error is -0.3 to -17 %, larger
than the realistic camera's in 6 of the 7 seeds (the defects' noise adds speed to a field that
the CIV measures a little too slow), so no such assertion is made.

Wider cells, where the grains do move sideways, were measured and are not used (at 60c4927, this
chain, seeds 1-3 and 1-6 at 0.08, one thread, on two cores shared with background runs): air at
scales 0.08, 0.10 and 0.12 (4 x 6.4, 5 x 8 and 6 x 9.6 mm; 1000, 1560 and 2240 grains) for 80,
100 and 120 ms, at 25 um per pixel ("sx run": the run's std u_x/u_a; "chain": the wall time of
the run, render, civ and both analyses):

=====  ====  ======  ======  ======  ========  ========  ===========  ==========  ======  =====
cell   seed  u_a     std_ux  std_uy  kmean_ux  kmean_uy  front_y (d)  images (d)  sx run  chain
=====  ====  ======  ======  ======  ========  ========  ===========  ==========  ======  =====
0.08   1     +2.1 %  -6.5 %  -7.6 %  +3.6 %    -1.5 %    1.61         5.99        0.30    30 s
0.08   2     +2.6 %  +5.6 %  -7.0 %  -1.3 %    -4.2 %    1.79         2.41        0.33    31 s
0.08   3     +0.8 %  +3.2 %  -5.7 %  +0.4 %    -3.7 %    0.71         1.91        0.33    30 s
0.08   4     -1.4 %  +6.4 %  -1.8 %  -0.1 %    -4.4 %    0.18         1.12        0.31    31 s
0.08   5     +0.5 %  +4.9 %  -3.5 %  -0.8 %    -6.7 %    0.54         1.12        0.31    30 s
0.08   6     -11 %   +5.7 %  +4.5 %  -3.7 %    -4.6 %    0.89         1.53        0.33    27 s
0.10   1     -0.4 %  +3.6 %  -4.3 %  -5.2 %    -3.3 %    0.71         2.32        0.32    46 s
0.10   2     -0.8 %  +1.5 %  -1.9 %  -0.2 %    -2.7 %    1.96         2.51        0.38    50 s
0.10   3     -7.8 %  +5.2 %  +4.9 %  -3.0 %    -2.7 %    1.25         2.27        0.33    46 s
0.12   1     -3.6 %  +5.5 %  -0.9 %  -1.8 %    +2.8 %    2.50         3.57        0.35    67 s
0.12   2     +2.2 %  -8.4 %  -5.7 %  -5.0 %    -3.2 %    1.07         2.96        0.36    65 s
0.12   3     -3.6 %  +0.8 %  -2.4 %  -5.0 %    -2.2 %    1.61         2.49        0.43    60 s
=====  ====  ======  ======  ======  ========  ========  ===========  ==========  ======  =====

- The velocity statistics meet the issue's tolerances with room there (widths within 8.4 %, <k>
  within 6.7 %), and so does u_a except in seed 6 of scale 0.08 (-11 %: the experiment's upper
  surface, ``detect_surface`` on the gray-level density, lies 4-11 d above the run's through the
  fall, 1-4 d in seed 1, so that its region below the surface takes in the slow top layer; over
  all moving points its mean speed is 6-26 % above the run's). The misses of u_x here are a
  narrow cell's.
- At 50 um per pixel (2.8 pixels per grain) they do not: u_a +0.6 to +16 %, std_ux +14 to +25 %,
  std_uy to -18 %, kmean_ux +8 to +48 %, kmean_uy +11 to +32 % (the same cells, seeds 1-3; the
  density front 1.8 to 11 d off; 25-43 s a chain).
- The fronts miss at the first impact, where the uneven illumination (+-12.5 %) dims the dilute
  material arriving at the bottom: the images' front (front.nc, a threshold on the globally
  calibrated density) jumps back up in the last frames before it (by 2.5 d in seed 1 of scale
  0.08), and the density front (thresholded on the packing's level) lags by up to 2.5 d. With
  the realistic camera less its illumination (``--illumination 0``, scale 0.08, seed 1) they are
  within 0.18 d and 1.7 d (the ten lowest grains lead the dense row by a finger's tip); u_a of
  seed 6 stays -10.9 % so.

So no measured cell meets the four tolerances with a margin in every seed: the closest, scale
0.08 at 25 um (stages: run 8-9 s, render 2-3 s, civ 9-10 s, analyses 8-11 s), misses u_a in 1
of 6 seeds and the images' front in 2 of 6, and its density front's margin is one pixel row
(worst 1.79 d). At 60c4927 the tiny cell above (10-11 s a chain) gives, for seeds 1, 2 and 3:
u_a -0.9, +4.1 and -3.4 %, std_ux +21, +29 and +42 %, std_uy -12.5, -17.2 and -10.2 %,
kmean_ux +14.1, +19.6 and +20.6 %, kmean_uy +4.7, -7.2 and -5.1 %, and the fronts within 0.89 d
(density) and 0.48 d (images): std_uy misses 15 % in seed 2, which this test (seed 1) does not
see.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

import grainfall
from grainfall.analysis.ensemble import analyze_run
from grainfall.analysis.experiment import analyze_experiment, civ_averaging, matching_run_options

SEED = 1
SCALE = 0.04  # a 2 x 3.2 mm cell
UNTIL = 0.03  # s: the front lands at about 17 ms
PX = 2.5e-5  # m per pixel: 80 x 128 frames, a grain 5.6 pixels across
FPS = 1000.0  # frames/s: one snapshot per frame

TOL_UA = 0.10  # relative; measured worst 0.088
TOL_WIDTH = 0.15  # relative; std_uy measured worst 0.121 (std_ux: a miss, +0.28 to +0.56)
TOL_K = 0.20  # relative; kmean_uy measured worst 0.133 (kmean_ux: +0.13 to +0.41)
TOL_FRONT = 1.0  # grain diameters; measured worst 0.71 (density front), 0.48 (images)
# bounds of the known misses (not the issue's tolerances): the worst seed plus a third
BOUND_STD_UX = 0.75  # measured +0.28 to +0.56
BOUND_K_UX = 0.55  # measured +0.13 to +0.41


def base_config(**over: object) -> grainfall.Config:
    """The tiny air cell of tests/regression/test_calibrate.py: short deposition, one thread."""
    kw = {
        "output.progress": False,
        "output.snapshot_interval": 1.0 / FPS,
        "output.pair_interval": None,
        "output.fluid": False,
        "deposition.growth_time": 50.0,
        "deposition.damping": 0.05,
        "run.threads": 1,
    }
    kw.update(over)
    return grainfall.preset("air").with_overrides(kw)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The run, its realistic frames made an experiment, and both analysed."""
    from grainfall.cli import app

    root = tmp_path_factory.mktemp("e2e")
    cfg = base_config(**{"cell.scale": SCALE, "run.seed": SEED})
    grainfall.Simulation(cfg, out=root / "run", progress=False).run(until=UNTIL)
    runner = CliRunner()
    res = runner.invoke(app, ["render", str(root / "run"), "--out", str(root / "frames"),
                              "--pixel-size", str(PX), "--camera", "realistic"])  # fmt: skip
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["civ", str(root / "frames"), "--pixel-size", str(PX), "--fps",
                              str(FPS), "--t0", "0", "--passes", "3", "--out", str(root / "exp"),
                              "--no-figures"])  # fmt: skip
    assert res.exit_code == 0, res.output
    exp = grainfall.open_experiment(root / "exp")
    run = grainfall.open_run(root / "run")
    ns = SimpleNamespace(
        run=run,
        exp=exp,
        ex=analyze_experiment(exp),
        rn=analyze_run(run, matching_run_options(exp)),
        d=2.0 * float(cfg.mean_radius),
    )
    yield ns
    exp.close()


def rel(chain: SimpleNamespace, key: str) -> tuple[float, float, float]:
    """(experiment, run, relative error) of one summary value."""
    e, r = float(chain.ex["summary"][key]), float(chain.rn["summary"][key])
    return e, r, e / r - 1.0


def test_the_run_is_averaged_as_the_civ_averaged(chain):
    # multi-pass: the zone of the last pass (i + 1 = 4) and the passes' 3 x 3 smoothing
    assert civ_averaging(chain.exp) == (4, 1)
    opt = matching_run_options(chain.exp)
    assert (opt.spacing, opt.half_window, opt.average_half_window) == (PX, 4, 1)
    assert chain.ex["summary"].attrs["kind"] == chain.rn["summary"].attrs["kind"] == "gas"


def test_average_speed(chain):
    e, r, err = rel(chain, "u_a")
    assert r > 0.01, r  # things move: u_a of a few cm/s
    assert abs(err) <= TOL_UA, f"u_a: experiment {e:.5g} m/s, run {r:.5g} m/s, error {err:+.1%}"


def test_histogram_width_of_uy(chain):
    e, r, err = rel(chain, "std_uy")
    assert abs(err) <= TOL_WIDTH, f"std u_y/u_a: experiment {e:.4g}, run {r:.4g}, {err:+.1%}"


@pytest.mark.xfail(strict=True, reason="known miss: +28 to +56 % over 7 seeds (module docstring)")
def test_histogram_width_of_ux_issue_tolerance(chain):
    e, r, err = rel(chain, "std_ux")
    assert abs(err) <= TOL_WIDTH, f"std u_x/u_a: experiment {e:.4g}, run {r:.4g}, {err:+.1%}"


def test_mean_wave_number_of_uy(chain):
    e, r, err = rel(chain, "kmean_uy")
    assert abs(err) <= TOL_K, f"<k> of u_y: experiment {e:.5g}, run {r:.5g} rad/m, {err:+.1%}"


@pytest.mark.xfail(strict=False, reason="known miss in 2 of 7 seeds: +13 to +41 % (docstring)")
def test_mean_wave_number_of_ux_issue_tolerance(chain):
    e, r, err = rel(chain, "kmean_ux")
    assert abs(err) <= TOL_K, f"<k> of u_x: experiment {e:.5g}, run {r:.5g} rad/m, {err:+.1%}"


def test_known_misses_do_not_grow(chain):
    """Not the issue's tolerances: bounds of the misses above, so that a change that makes the
    experiment's u_x worse is seen."""
    for key, bound in (("std_ux", BOUND_STD_UX), ("kmean_ux", BOUND_K_UX)):
        e, r, err = rel(chain, key)
        assert abs(err) <= bound, f"{key}: experiment {e:.5g}, run {r:.5g}, error {err:+.1%}"


def test_density_front(chain):
    """The experiment's density front (images, the whole cell) against the run's, snapshot by
    snapshot, from the flip through the impact to the end."""
    em, rm = chain.ex["motion"], chain.rn["motion"]
    te, tr = np.asarray(em["time"].values), np.asarray(rm["time"].values)
    j = np.abs(tr[None, :] - te[:, None]).argmin(axis=1)
    assert np.all(np.abs(tr[j] - te) < 0.1 / FPS) and te.size == 30
    diff = (np.asarray(em["front_y"].values) - np.asarray(rm["front_y"].values)[j]) / chain.d
    assert np.all(np.isfinite(diff)), diff
    worst = int(np.argmax(np.abs(diff)))
    assert abs(diff[worst]) <= TOL_FRONT, (
        f"density front: {diff[worst]:+.2f} grain diameters off at t = {te[worst]:.4g} s "
        f"(all: {np.round(diff, 2).tolist()})"
    )
    # it falls, lands and stays on the bottom: the run's front is not a constant
    y = np.asarray(rm["front_y"].values)
    assert y[0] - y[-1] > 3 * chain.d and y[-1] < chain.d


def test_images_front_follows_the_lowest_grains(chain):
    fr = chain.exp.front
    p = chain.run.particles
    tp = np.asarray(p["time"].values)
    r = np.asarray(p["radius"].values)
    diffs = []
    for t, y in zip(np.asarray(fr["time"].values), np.asarray(fr["front_y"].values), strict=True):
        i = int(np.argmin(np.abs(tp - t)))
        assert abs(tp[i] - t) < 0.1 / FPS
        low = float(np.sort(np.asarray(p["y"].isel(time=i).values) - r)[:10].mean())
        diffs.append((float(y) - low) / chain.d)
    diffs = np.asarray(diffs)
    worst = int(np.argmax(np.abs(diffs)))
    assert abs(diffs[worst]) <= TOL_FRONT, (
        f"images' front: {diffs[worst]:+.2f} grain diameters from the ten lowest grains at "
        f"frame {worst} (all: {np.round(diffs, 2).tolist()})"
    )
