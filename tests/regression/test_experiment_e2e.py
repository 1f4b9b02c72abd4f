"""End to end (issue 12): a rendered run treated as an experiment agrees with the run itself.

An air run at scale 0.08 (a 4 x 6.4 mm cell, about 1000 grains 140 um across, 80 ms, one snapshot
per ms: the front lands at about 25 ms and bubbles rise through the packing after it, so that
the grains move sideways as well as down) is rendered with the realistic camera defects at 25 um
per pixel (160 x 256 frames, 1000 frames/s), made an experiment by ``grainfall civ --t0 0
--passes 3`` and analysed by ``analyze_experiment``; the run itself by ``analyze_run`` with the
options of ``matching_run_options`` (its grains averaged on the camera's pixels over the zone and
window the CIV averaged over, Sec. II's "equivalent procedure"). The issue's tolerances,
experiment against run: u_a within 10 %, the histograms' widths within 15 %, <k> within 20 %, the
front within 2 grain diameters. They are the test's, measured first over six seeds (the table
below, "0.08" rows): the widths are within 7.6 %, <k> within 6.7 % and the density fronts within
1.79 d in every seed; u_a is within 2.6 % in five seeds and 11.1 % off in seed 6 (a miss of the
issue's 10 %, explained below); the test runs seed 1 (u_a 2.1 %, widths 6.5 and 7.6 %, <k> 3.6
and 1.5 %, density front 1.61 d). The images' front (front.nc) follows the run's ten lowest
grains within 2 d until 5 ms before the impact and parts from them in the last frames before it
(below).

Measured again on 2026-12-23 with the analysis' present defaults (issue 26: u = 0 and rho_d
as it is in cells without grains, the upper surface found per column, <k> averaged over the
"landed" window, after the first quarter of the time until 95 % of the fall; docs/analysis.md),
this chain at 0.08, seeds 1-6, relative error of the experiment's value:

====  ======  ======  ======  ========  ========
seed  u_a     std_ux  std_uy  kmean_ux  kmean_uy
====  ======  ======  ======  ========  ========
1     +3.2 %  +2.1 %  -7.2 %  -5.0 %    -19.5 %
2     +2.2 %  +3.8 %  -8.5 %  -9.7 %    -14.4 %
3     -0.5 %  +10.6 % -5.1 %  -5.8 %    -16.4 %
4     +0.0 %  +9.8 %  -2.4 %  -5.4 %    -14.2 %
5     +1.4 %  +6.9 %  -5.3 %  -3.1 %    -18.1 %
6     +0.9 %  +2.5 %  -8.5 %  -14.9 %   -22.1 %
====  ======  ======  ======  ========  ========

- u_a is within 3.2 % in every seed now: seed 6's former -11 % came from the experiment's
  surface lying 4-11 d above the run's (the row-mean rule on the gray-level density, below); the
  per-column rule puts the two surfaces within a few pixels of each other through the fall.
- <k> of u_y is 14-22 % low (it was 1.5-6.7 % with the former window, "after the first quarter"
  of the 80 ms to the end of the data): in these runs the mass lands at about 35 ms, so the
  window is about 9-35 ms, across the first impact, where <k> of u_y is still coarsening from
  about 13 to 3 rad/mm and the CIV resolves the finest u_y structure least. Seed 6 misses the
  issue's 20 % by 2 points; the test's seed 1 is at -19.5 %. With the former window
  (``late_window="time"``) the six seeds are within 4.7-11 % for <k> of u_y and the widths as
  above. The tables below were measured with the former analysis (row-mean fill, row-mean
  surface, the time window).

A narrow cell does not meet them: at scale 0.04 (2 x 3.2 mm, 14 grains across, 30 ms) the grains
hardly move sideways before the impact (std u_x/u_a about 0.03-0.08 in the run), so the CIV's
noise dominates u_x: its width is 28-56 % and its <k> 13-41 % off (seven seeds, table below), while
u_a, std_uy and <k> of u_y are within the tolerances.

Measured at scale 0.04 (seeds 1-6 and 11, relative error of the experiment's summary value;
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
lowest grains.) Besides the CIV's noise (0.04-0.1 px per pair where the displacements are
0.5-1.5 px), the points at the lower edge of the falling front (no texture behind them) and the
first pairs after the flip (a pair's mean displacement against the run's velocity at its first
frame, when the fall starts from rest) widen u_x there.

With the paper's one-pass integer CIV instead of ``--passes 3`` (peak locking at displacements
below 1.5 px) the misses are larger and std_uy and kmean_uy miss too (std_ux +87 to +164 %,
std_uy +18 to +30 %, kmean_ux +79 to +125 %, kmean_uy +22 to +58 %; u_a +0.7 to +8.3 %; against
the run averaged like that CIV, seeds 1-4 and 11).

The ideal camera is not closer than the realistic one for u_a: its error is -0.3 to -17 %, larger
than the realistic camera's in 6 of the 7 seeds (the defects' noise adds speed to a field that
the CIV measures a little too slow), so no such assertion is made.

Wider cells, where the grains do move sideways, measured (at 60c4927, this chain, seeds 1-3 and
1-6 at 0.08, one thread, on two cores shared with background runs): air at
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

The test uses the cheapest of them, scale 0.08 at 25 um (stages: run 8-9 s, render 2-3 s, civ
9-10 s, analyses 8-11 s), with seed 1; its u_a miss in seed 6 and the images' front at the impact
are the findings above, not tolerances widened.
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
SCALE = 0.08  # a 4 x 6.4 mm cell, about 1000 grains: bubbles and fingers move the grains sideways
UNTIL = 0.08  # s: the front lands at about 25 ms, the bubbles rise through the packing after it
PX = 2.5e-5  # m per pixel: 160 x 256 frames, a grain 5.6 pixels across
FPS = 1000.0  # frames/s: one snapshot per frame

# the tolerances; the worst of six seeds at this cell (module docstring) in brackets
TOL_UA = 0.10  # relative (3.2 %; seed 1: 3.2 %)
TOL_WIDTH = 0.15  # relative (std_ux 10.6 %, std_uy 8.5 %)
TOL_K = 0.20  # relative (kmean_ux 14.9 %, kmean_uy 22.1 %: seed 6 misses; seed 1: 19.5 %)
TOL_FRONT = 2.0  # grain diameters, the density fronts (1.79 d)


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


def test_histogram_width_of_ux(chain):
    e, r, err = rel(chain, "std_ux")
    assert abs(err) <= TOL_WIDTH, f"std u_x/u_a: experiment {e:.4g}, run {r:.4g}, {err:+.1%}"


def test_mean_wave_number_of_uy(chain):
    e, r, err = rel(chain, "kmean_uy")
    assert abs(err) <= TOL_K, f"<k> of u_y: experiment {e:.5g}, run {r:.5g} rad/m, {err:+.1%}"


def test_mean_wave_number_of_ux(chain):
    e, r, err = rel(chain, "kmean_ux")
    assert abs(err) <= TOL_K, f"<k> of u_x: experiment {e:.5g}, run {r:.5g} rad/m, {err:+.1%}"


def test_density_front(chain):
    """The experiment's density front (images, the whole cell) against the run's, snapshot by
    snapshot, from the flip through the impact to the end."""
    em, rm = chain.ex["motion"], chain.rn["motion"]
    te, tr = np.asarray(em["time"].values), np.asarray(rm["time"].values)
    j = np.abs(tr[None, :] - te[:, None]).argmin(axis=1)
    assert np.all(np.abs(tr[j] - te) < 0.1 / FPS) and te.size == int(round(UNTIL * FPS))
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
    """front.nc's front against the bottom of the run's ten lowest grains, from the flip to 5 ms
    before the run's first impact. In the last frames before the impact (and here only) the
    two part: the leading grains reach the bottom while the dilute material above them, dimmed by
    the uneven illumination, falls below the threshold of the calibrated density (measured: 4.8
    and 6.0 d in the two frames before the impact of seed 1, within 0.2 d from the impact on)."""
    t_imp = float(chain.rn["summary"]["first_impact_time"])
    fr = chain.exp.front
    p = chain.run.particles
    tp = np.asarray(p["time"].values)
    r = np.asarray(p["radius"].values)
    diffs = []
    for t, y in zip(np.asarray(fr["time"].values), np.asarray(fr["front_y"].values), strict=True):
        if t >= t_imp - 0.005:
            continue
        i = int(np.argmin(np.abs(tp - t)))
        assert abs(tp[i] - t) < 0.1 / FPS
        low = float(np.sort(np.asarray(p["y"].isel(time=i).values) - r)[:10].mean())
        diffs.append((float(y) - low) / chain.d)
    diffs = np.asarray(diffs)
    assert diffs.size >= 15, (diffs.size, t_imp)  # most of the fall
    worst = int(np.argmax(np.abs(diffs)))
    assert abs(diffs[worst]) <= TOL_FRONT, (
        f"images' front: {diffs[worst]:+.2f} grain diameters from the ten lowest grains at "
        f"frame {worst} (all: {np.round(diffs, 2).tolist()})"
    )
