"""Carman-Kozeny permeability (Eq. 9) and the plate ratio f (SPEC §5)."""

from __future__ import annotations

import numpy as np
import pytest

from grainfall.fluid.permeability import carman_kozeny, kappa_field, kappa_plate, plate_ratio

A = 70e-6  # grain radius [m]
H = 1e-3  # plate spacing [m]


@pytest.mark.parametrize(("rho_s", "f"), [(0.6, 0.0057), (0.15, 0.063)])
def test_plate_ratio_matches_paper(rho_s, f):
    assert plate_ratio(rho_s, A, H) == pytest.approx(f, rel=0.01)


def test_carman_kozeny_formula_and_cutoff():
    rs = 0.6
    assert carman_kozeny(rs, A) == pytest.approx(A**2 / 45.0 * 0.4**3 / 0.36, rel=1e-14)
    assert carman_kozeny(0.05, A) == carman_kozeny(0.15, A)
    assert carman_kozeny(0.0, A) == carman_kozeny(0.15, A)
    assert kappa_plate(0.4, H) == pytest.approx(H**2 * 0.4**2.5 / 12.0)


def test_kappa_field_uses_two_thirds_of_rho_s2d():
    rho_s2d = np.array([[0.0, 0.1, 0.3], [0.6, 0.9, 1.2]])
    k = np.empty_like(rho_s2d)
    phi = np.empty_like(rho_s2d)
    kom = np.empty_like(rho_s2d)
    kappa_field(rho_s2d, A, 5.0, 0.15, 2.26e-3, k, phi, kom)
    np.testing.assert_allclose(k, carman_kozeny(rho_s2d * 2 / 3, A), rtol=1e-14)
    np.testing.assert_allclose(phi, 1 - rho_s2d * 2 / 3, rtol=1e-14)
    np.testing.assert_allclose(kom, k / 2.26e-3, rtol=1e-14)
    assert k.max() / k.min() > 100  # the contrast the pressure solver has to take
