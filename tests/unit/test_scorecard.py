"""The scorecard's claims table and verdicts (grainfall.analysis.scorecard) and the scale study's
numbers (grainfall.analysis.study), on constructed inputs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from grainfall.analysis.scorecard import (
    BY_ID,
    CLAIMS,
    FAMILIES,
    K_SIGMA,
    claim_value,
    claims_markdown,
    format_scorecard,
    scorecard,
    verdict,
    write_scorecard,
)
from grainfall.analysis.study import fit_trend, format_study_scorecard, scorecard_dataset

WINDOWED = [c for c in CLAIMS if math.isfinite(c.lo) or math.isfinite(c.hi)]
DOCS = Path(__file__).resolve().parents[2] / "docs" / "analysis.md"


def test_the_table():
    ids = [c.id for c in CLAIMS]
    assert len(ids) == len(set(ids))
    for c in CLAIMS:
        assert c.family in FAMILIES, c.id
        assert c.lo < c.hi, c.id
        kind, _, var = c.quantity.partition(":")
        assert kind in ("air", "water", "ratio", "diff", "exponent"), c.id
        if kind == "exponent":
            assert var in BY_ID and BY_ID[var].target == "value", c.id
    assert {c.family for c in CLAIMS} == set(FAMILIES)


def test_docs_quote_the_table():
    """docs/analysis.md holds the claims table exactly as the code writes it."""
    assert claims_markdown() in DOCS.read_text(encoding="utf-8")


@pytest.mark.parametrize("claim", WINDOWED, ids=[c.id for c in WINDOWED])
def test_verdict_at_both_edges(claim):
    for edge, inward in ((claim.lo, 1.0), (claim.hi, -1.0)):
        if not math.isfinite(edge):
            continue
        tiny = 1e-9 * max(1.0, abs(edge))
        s = 0.01 * max(1.0, abs(edge))  # a standard error
        assert verdict(edge, 0.0, claim) == "yes"  # edges are inside
        assert verdict(edge - inward * tiny, 0.0, claim) == "no"
        assert verdict(edge + inward * tiny, float("nan"), claim) == "yes"  # no error bar
        assert verdict(edge + inward * 2 * K_SIGMA * s, s, claim) == "yes"
        assert verdict(edge + inward * 0.5 * K_SIGMA * s, s, claim) == "marginal"
        assert verdict(edge - inward * 0.5 * K_SIGMA * s, s, claim) == "marginal"
        assert verdict(edge - inward * 2 * K_SIGMA * s, s, claim) == "no"
    assert verdict(float("nan"), 0.1, claim) == "n/a"


def test_measures_are_information():
    c = BY_ID["k_air_ux"]
    assert verdict(1234.0, 1.0, c) == "info" and c.rule == "measure (no window)"


def _summary(**kw: float) -> xr.Dataset:
    return xr.Dataset({k: ((), float(v)) for k, v in kw.items()})


def test_claim_values_and_error_propagation():
    air = _summary(kmean_ux=1000.0, kmean_ux_sem=50.0, up_fraction=0.1, up_fraction_sem=0.03)
    water = _summary(kmean_ux=2000.0, kmean_ux_sem=200.0, up_fraction=0.3, up_fraction_sem=0.04)
    v, e = claim_value(BY_ID["k_ratio_ux"], air, water)
    assert v == 2.0 and e == pytest.approx(2.0 * math.hypot(0.05, 0.1))
    v, e = claim_value(BY_ID["up_field"], air, water)
    assert v == pytest.approx(0.2) and e == pytest.approx(0.05)
    v, e = claim_value(BY_ID["k_air_ux"], air, water)
    assert (v, e) == (1000.0, 50.0)
    # the Lacey claim falls back on lacey_final where the sediment's is NaN
    a, w = _summary(sediment_lacey=np.nan, lacey_final=0.2), _summary(sediment_lacey=0.9)
    assert claim_value(BY_ID["lacey"], a, w)[0] == pytest.approx(0.7)


def test_one_scale_scorecard(tmp_path):
    air = _summary(kmean_ux=1000.0, sigmak_ux=500.0, accel_ratio=0.6, af_over_geff=0.4,
                   skew_ux=0.1, skew_uy=-1.0, std_ux=0.5, std_uy=1.0, up_fraction=0.05,
                   sediment_lacey=0.2, max_speed=0.5, Re_h_p99=8.0)  # fmt: skip
    water = _summary(kmean_ux=2000.0, sigmak_ux=750.0, accel_ratio=0.01, af_over_geff=1.0,
                     skew_ux=-0.1, skew_uy=-0.5, std_ux=0.8, std_uy=1.2, up_fraction=0.3,
                     sediment_lacey=0.9, max_speed=0.05, Re_h_p99=3.0)  # fmt: skip
    rows = scorecard(air, water)
    by = {r["id"]: r for r in rows}
    assert by["k_ratio_ux"]["ours"] == 2.0 and by["k_ratio_ux"]["verdict"] == "yes"
    assert by["k_ratio_ux"]["flag"] == "no error bar"
    assert by["sk_ratio_ux"]["verdict"] == "yes"
    assert by["lacey"]["verdict"] == "yes"
    assert by["accel_water"]["verdict"] == "yes" and by["accel_air"]["verdict"] == "yes"
    assert by["k_ratio_uy"]["verdict"] == "n/a"
    assert "inv_k_air" not in by  # needs several scales
    paths = write_scorecard(rows, tmp_path)
    assert all(p.exists() for p in paths)
    ds = xr.open_dataset(paths[1], engine="h5netcdf")
    assert ds.sizes["claim_index"] == len(rows) and float(ds["ours"][0]) == 2.0
    assert "Re_h" in format_scorecard(rows)


def test_fit_trend():
    x = np.log([0.1, 0.2, 0.4])
    slope, err = fit_trend(x, 2 * x + 1, [0.1, 0.1, 0.1])
    assert slope == pytest.approx(2.0) and err == pytest.approx(
        0.1 / np.sqrt(np.sum((x - x.mean()) ** 2))
    )
    slope, err = fit_trend(x[:2], [1.0, 2.0], [np.nan, np.nan])
    assert slope == pytest.approx(1 / np.log(2)) and np.isnan(err)
    assert np.isnan(fit_trend(x[:1], [1.0], [0.1])[0])


def _stats(scale: float, k_air: float, k_water: float, n: int = 3) -> dict:
    cell = {"width": (0.05 * scale, 0.0, n), "height": (0.08 * scale, 0.0, n),
            "diameter": (140e-6, 0.0, n), "gravity": (9.81, 0.0, n)}  # fmt: skip
    air = {"kmean_ux": (k_air, 0.02 * k_air, n), "accel_ratio": (0.6, 0.01, n), **cell}
    water = {"kmean_ux": (k_water, 0.02 * k_water, n), "accel_ratio": (0.01, 0.005, n), **cell}
    return {("air", scale): air, ("water", scale): water}


def test_study_scorecard_numbers():
    """<k> ~ 1/W in air (scale invariance), <k> set by the grains in water."""
    scales = [0.125, 0.25, 0.5, 1.0]
    stats: dict = {}
    for s in scales:
        stats.update(_stats(s, 200.0 / s, 400.0))
    sc = scorecard_dataset(stats)
    assert sc.sizes == {"claim": len(CLAIMS), "scale": 4}
    ka = sc.sel(claim="k_air_ux")
    np.testing.assert_allclose(ka["mean"], [200 / s for s in scales])
    np.testing.assert_allclose(ka["norm_cell"], 200 * 0.05)  # k W constant
    np.testing.assert_allclose(ka["norm_grain"], [200 / s * 140e-6 for s in scales])
    assert float(ka["exponent"]) == pytest.approx(-1.0)
    inv = sc.sel(claim="inv_k_air")
    assert float(inv["study_value"]) == pytest.approx(-1.0)
    assert str(inv["study_verdict"].item()) == "yes"
    assert str(sc.sel(claim="inv_k_water")["study_verdict"].item()) == "no"  # exponent 0
    assert str(sc.sel(claim="k_water_ux")["trend"].item()) == "flat"
    # the ratio water / air grows as 2 s: towards the window (1.4 .. 2.8), inside at scale 1
    kr = sc.sel(claim="k_ratio_ux")
    np.testing.assert_allclose(kr["mean"], [2 * s for s in scales])
    assert [str(v) for v in kr["verdict"].values] == ["no", "no", "no", "yes"]
    assert str(kr["trend"].item()) == "converging"
    assert str(kr["study_verdict"].item()) == "yes" and float(kr["study_scale"]) == 1.0
    assert str(sc.sel(claim="accel_air")["verdict"].values[0]) == "yes"
    # a claim without data: NaN, n/a
    assert np.all(np.isnan(sc.sel(claim="re_air")["mean"]))
    assert set(sc.sel(claim="re_air")["verdict"].values.tolist()) == {"n/a"}
    table = format_study_scorecard(sc)
    assert table.count("\n") == len(CLAIMS) + 1 and "scale 0.125" in table
    assert "converging" in format_study_scorecard(sc, markdown=False)


def test_one_seed_is_flagged():
    stats = {**_stats(0.1, 2000.0, 4000.0, n=1), **_stats(0.2, 1000.0, 2000.0, n=1)}
    for key in stats:
        stats[key] = {k: (v[0], np.nan, 1) for k, v in stats[key].items()}
    sc = scorecard_dataset(stats)
    kr = sc.sel(claim="k_ratio_ux")
    np.testing.assert_allclose(kr["mean"], 2.0)
    assert np.all(np.isnan(kr["sem"])) and set(kr["flag"].values.tolist()) == {"n=1: no error bar"}
    assert set(kr["verdict"].values.tolist()) == {"yes"}
    assert float(sc.sel(claim="inv_k_air")["study_value"]) == pytest.approx(-1.0)


def test_overall_scale_claims_score_the_exponents():
    """Vinningland et al. (2007): invariance under an overall change of scale is an exponent 0 of
    every dimensionless measure against the factor; |a| <= 0.1 agrees."""
    from grainfall.analysis.scorecard import OVERALL_SCALE_CLAIMS, score_overall_scale

    measures = [c.quantity.split(":", 1)[1] for c in OVERALL_SCALE_CLAIMS]
    assert measures == ["kW_ux", "kW_uy", "kW_rho", "xi_x", "v_i/u_D", "T u_D/H"]
    exps = {m: (0.0, 0.03) for m in measures}
    exps["kW_ux"] = (0.57, 0.05)  # the measured air study: no
    exps["xi_x"] = (-0.12, 0.05)  # outside, but within one standard error of the edge
    del exps["T u_D/H"]  # not measured
    rows = {r["claim"]: r for r in score_overall_scale(exps)}
    assert rows["overall_kW_ux"]["verdict"] == "no"
    assert rows["overall_xi"]["verdict"] == "marginal"
    assert rows["overall_kW_uy"]["verdict"] == "yes" and rows["overall_speed"]["verdict"] == "yes"
    assert rows["overall_duration"]["verdict"] == "n/a"
    assert rows["overall_kW_rho"]["rule"] == "-0.1 .. 0.1"
