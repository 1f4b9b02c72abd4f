"""Row power spectra, <k> (Eq. 33) and sigma_k (Eq. 34)."""

from __future__ import annotations

import numpy as np
import xarray as xr

from grainfall.analysis.spectra import mean_wavenumber, row_power_spectrum, spectra


def test_single_sinusoid():
    nx, dx = 512, 1e-4
    x = (np.arange(nx) + 0.5) * dx
    n0 = 40
    k0 = 2 * np.pi * n0 / (nx * dx)
    f = np.tile(np.sin(k0 * x + 0.3), (30, 1)) + 2.0
    k, s = row_power_spectrum(f, dx)
    km, sk = mean_wavenumber(k, s)
    assert abs(km - k0) < 1e-3 * k0
    dk = k[1] - k[0]
    assert sk < 0.6 * dk  # only the Hamming main lobe: sigma_k ~ 0
    assert sk < 0.02 * km


def test_spectra_below_the_detected_surface():
    ny, nx, dx = 80, 256, 1e-4
    x = (np.arange(nx) + 0.5) * dx
    y = (np.arange(ny) + 0.5) * dx
    n_low, n_top = 16, 50
    kl = 2 * np.pi * n_low / (nx * dx)
    kt = 2 * np.pi * n_top / (nx * dx)
    ux = np.where(y[:, None] < 5e-3, np.sin(kl * x)[None, :], np.sin(kt * x)[None, :])
    rho = np.where(y[:, None] < 5e-3, 0.3 + 0.1 * np.sin(kl * x)[None, :], 0.8)
    ds = xr.Dataset(
        {v: (("time", "y", "x"), a[None]) for v, a in (("ux", ux), ("uy", ux), ("rho_d", rho))},
        coords={"time": [0.0], "y": y, "x": x},
    )
    sp = spectra(ds)
    assert abs(float(sp["surface"][0]) - 5e-3) <= dx
    assert abs(float(sp["kmean_ux"][0]) - kl) < 1e-3 * kl  # the top layer is excluded
    assert abs(float(sp["kmean_rho_d"][0]) - kl) < 1e-3 * kl
    assert int(sp["n_rows"][0]) == 50


def test_white_noise_mean_wavenumber():
    rng = np.random.default_rng(6)
    f = rng.standard_normal((200, 256))
    k, s = row_power_spectrum(f, 1.0, window="none")
    km, _ = mean_wavenumber(k, s)
    assert abs(km / k.max() - 0.5) < 0.03  # flat spectrum: <k> in the middle
