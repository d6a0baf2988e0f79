"""The harmonic (f_sky) approximation of the r likelihood (fgbias.likelihood.harmonic).

References:
* the exact pixel likelihood's first-order shift and Fisher error
  (:func:`fgbias.likelihood.residual.residual_r_shift`), on the full sky with uniform white noise,
  where the f_sky approximation is exact up to the band limit: the same residual map must give
  the same shift and the same sigma(r);
* an analytic expectation by Monte Carlo: a residual drawn with the tensor spectrum at r = eps
  shifts r by eps on average, and a residual of pure noise (the noise of a mean of n maps)
  by zero once its N_l / n is removed.
"""

from __future__ import annotations

import math

import healpy as hp
import numpy as np
import pytest

from fgbias.errors import FgbiasError
from fgbias.likelihood.harmonic import harmonic_fisher, harmonic_r_shift
from fgbias.likelihood.residual import residual_r_shift
from fgbias.products import CMBCovariance
from fgbias.spectra import pixel_window, scalar_tensor

NSIDE = 8
NPIX = 12 * NSIDE**2
SIG2 = 0.05**2  # uK_CMB^2 per Q/U pixel: LiteBIRD-like after separation at Nside 8


def _tensor_map(eps: float, seed: int) -> np.ndarray:
    """Q, U of a Gaussian sky with eps times the r = 1 tensor spectra (and the pixel window)."""
    lmax = 4 * NSIDE
    _, te = scalar_tensor(0.1, interpolate=True)
    w2 = pixel_window(NSIDE, lmax)[1][: lmax + 1] ** 2
    cl = [np.zeros(lmax + 1), eps * w2 * np.asarray(te.ee)[: lmax + 1], eps * w2 * np.asarray(te.bb)[: lmax + 1],
          np.zeros(lmax + 1)]
    np.random.seed(seed)  # healpy's synfast draws from numpy's global generator
    return hp.synfast(cl, NSIDE, lmax=lmax, pol=True, new=True, pixwin=False)[1:]


def test_harmonic_equals_the_pixel_likelihood_on_the_full_sky() -> None:
    """Full sky, uniform noise: shift and Fisher sigma as the pixel likelihood's (measured 0.2% and
    0.08%; the remainder is the band limit, l <= 3 Nside - 1 against the pixel likelihood's 4 Nside)."""
    mask = np.ones(NPIX)
    cov = CMBCovariance("diagonal", np.full((2, NPIX), SIG2))
    for seed in (1, 2):
        resid = _tensor_map(0.01, seed)
        h = harmonic_r_shift(resid, SIG2, mask, 0.001, n_real=10**12)
        # two identical "realizations" of the residual; the pixel shift without its noise
        # subtraction (delta_r_raw) is the harmonic one without it (n_real -> infinity)
        p = residual_r_shift(np.stack([resid, resid]), [cov, cov], mask, 0.001)
        assert h["delta_r"] == pytest.approx(p["delta_r_raw"], rel=0.01)
        assert h["sigma_r"] == pytest.approx(p["fisher_sigma_r"], rel=0.005)
        assert h["f_sky"] == 1.0


def test_harmonic_shift_of_a_tensor_shaped_residual_is_its_amplitude() -> None:
    """A residual with the spectrum of r = eps tensors moves r by eps on average (200 skies: the
    realized spectrum's cosmic variance is the scatter), and the noise of a mean of n maps by zero
    once N_l / n is removed (without the removal it would be many standard errors off)."""
    mask = np.ones(NPIX)
    eps = 0.01
    d = np.array([harmonic_r_shift(_tensor_map(eps, 100 + k), SIG2, mask, 0.001, n_real=10**12)["delta_r"]
                  for k in range(200)])
    se = d.std(ddof=1) / math.sqrt(d.size)
    assert abs(d.mean() - eps) < 3 * se and se < 0.05 * eps, (d.mean(), se)
    rng = np.random.default_rng(5)
    n = 10
    noise = [rng.normal(0.0, math.sqrt(SIG2 / n), (2, NPIX)) for _ in range(200)]
    z = np.array([harmonic_r_shift(x, SIG2, mask, 0.001, n_real=n)["delta_r"] for x in noise])
    raw = np.array([harmonic_r_shift(x, SIG2, mask, 0.001, n_real=10**12)["delta_r"] for x in noise])
    se_z = z.std(ddof=1) / math.sqrt(z.size)
    assert abs(z.mean()) < 3 * se_z, (z.mean(), se_z)
    assert raw.mean() > 10 * se_z


def test_harmonic_shift_on_a_cut_sky_is_low_by_the_masks_mode_coupling() -> None:
    """On a cut sky (|cos theta| >= 0.3, f_sky 0.71) the pseudo-spectrum / f_sky of a tensor-shaped
    residual is biased low at the reionization bump (the mask spreads its power over neighbouring
    multipoles), so the harmonic shift is 0.87 +- 0.02 of the true one (measured, 200 skies; 0.80
    at f_sky 0.5).  Without the 1/f_sky it would be 0.62, with it twice 1.23."""
    theta, _ = hp.pix2ang(NSIDE, np.arange(NPIX))
    mask = (np.abs(np.cos(theta)) >= 0.3).astype(float)
    eps = 0.01
    d = np.array([harmonic_r_shift(_tensor_map(eps, 100 + k), SIG2, mask, 0.001, n_real=10**12)["delta_r"]
                  for k in range(200)])
    assert 0.78 < d.mean() / eps < 0.95, d.mean() / eps


def test_harmonic_fisher_scales_with_the_sky_fraction_and_refuses_bad_input() -> None:
    full = harmonic_fisher(NSIDE, 1.0, SIG2, 0.001)
    half = harmonic_fisher(NSIDE, 0.5, SIG2, 0.001)
    assert half["sigma_r"] == pytest.approx(full["sigma_r"] * math.sqrt(2), rel=1e-12)
    assert full["sigma_r"] < full["sigma_r_bb_only"]
    with pytest.raises(FgbiasError, match="f_sky"):
        harmonic_fisher(NSIDE, 0.0, SIG2, 0.001)
    with pytest.raises(FgbiasError, match="noise variance"):
        harmonic_fisher(NSIDE, 1.0, -1.0, 0.001)
    with pytest.raises(FgbiasError, match=r"\(2, npix\)"):
        harmonic_r_shift(np.zeros((3, NPIX)), SIG2, np.ones(NPIX), 0.001, n_real=2)
    with pytest.raises(FgbiasError, match="n_real"):
        harmonic_r_shift(np.zeros((2, NPIX)), SIG2, np.ones(NPIX), 0.001, n_real=0)


def test_harmonic_fisher_by_multipole_range() -> None:
    """``lmax`` counts the multipoles 2..lmax: each added multipole adds the textbook term
    nu_l (w_l^2 C^t_l / C_l)^2 per spectrum, computed here from the spectra themselves."""
    r, fsky, nside = 0.001, 0.7, 16
    full = harmonic_fisher(nside, fsky, SIG2, r)
    assert harmonic_fisher(nside, fsky, SIG2, r, lmax=3 * nside - 1)["fisher"] == full["fisher"]
    scalar, tensor = scalar_tensor(0.1, interpolate=True)
    w2 = pixel_window(nside, 3 * nside - 1)[1] ** 2
    noise_l = SIG2 * 4 * math.pi / (12 * nside**2)
    previous = harmonic_fisher(nside, fsky, SIG2, r, lmax=2)["fisher"]
    for lmax in (3, 10, 23, 24, 47):
        f = harmonic_fisher(nside, fsky, SIG2, r, lmax=lmax)
        ell = np.arange(2, lmax + 1)
        ref = 0.0
        for x in ("ee", "bb"):
            t = w2[ell] * np.asarray(getattr(tensor, x))[ell]
            c = w2[ell] * (np.asarray(getattr(scalar, x))[ell] + r * np.asarray(getattr(tensor, x))[ell]) + noise_l
            ref += float(np.sum(fsky * (2 * ell + 1) / 2 * (t / c) ** 2))
        assert f["fisher"] == pytest.approx(ref, rel=1e-10)
        assert f["lmax"] == lmax and f["fisher"] > previous
        previous = f["fisher"]
    for bad in (1, 48, 10.5):
        with pytest.raises(FgbiasError, match="lmax"):
            harmonic_fisher(nside, fsky, SIG2, r, lmax=bad)
