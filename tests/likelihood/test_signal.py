"""The pixel-space signal covariance against independent constructions.

* the Wigner recursion against closed-form Jacobi polynomials (scipy);
* the Wigner/rotation route against the harmonic route (healpy spin-2 syntheses of unit
  coefficients), which shares no angle or sign convention with it;
* against the sample covariance of 20000 maps from the simulator's own generator.
"""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest
from scipy.special import eval_jacobi

from fgbias.errors import FgbiasError
from fgbias.likelihood.signal import (
    clear_geometry_cache,
    signal_covariance,
    signal_covariance_harmonic,
    signal_geometry,
    wigner_d2,
)
from fgbias.seeds import stream
from fgbias.sky.cmb import cmb_from_spectra, qu_from_eb
from fgbias.spectra import load_spectra


@pytest.fixture(scope="module")
def spectra():
    s = load_spectra(r=0.1, tau=0.1)
    return s.ee, s.bb


def _normalized_error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / sqrt(b_ii b_jj): relative to the size a correlation can have."""
    d = np.sqrt(np.diag(b))
    return float(np.max(np.abs(a - b) / np.outer(d, d)))


def test_wigner_recursion_matches_jacobi_closed_form():
    # d^l_{22} = ((1+x)/2)^2 P^(0,4)_{l-2}(x), d^l_{2,-2} = ((1-x)/2)^2 P^(4,0)_{l-2}(x);
    # tolerance: round-off of the recursion, growing ~l (1e-12 at l = 64 is generous)
    x = np.cos(np.linspace(0.0, np.pi, 101))
    d22, d2m2 = wigner_d2(x, 64)
    for ell in (2, 3, 7, 20, 64):
        ref22 = ((1 + x) / 2) ** 2 * eval_jacobi(ell - 2, 0, 4, x)
        ref2m2 = ((1 - x) / 2) ** 2 * eval_jacobi(ell - 2, 4, 0, x)
        assert np.max(np.abs(d22[ell] - ref22)) < 1e-12
        assert np.max(np.abs(d2m2[ell] - ref2m2)) < 1e-12
    assert np.all(d22[:2] == 0) and np.all(d2m2[:2] == 0)
    # stability: normalized Wigner functions are bounded by 1, and equal 1 / 0 at beta = 0
    assert np.max(np.abs(d22)) <= 1 + 1e-12 and np.max(np.abs(d2m2)) <= 1 + 1e-12
    assert np.allclose(d22[2:, 0], 1.0, atol=1e-13) and np.allclose(d2m2[2:, 0], 0.0, atol=1e-13)


@pytest.mark.parametrize("nside", [4, 8])
@pytest.mark.parametrize("pixwin", [True, False])
def test_wigner_route_matches_harmonic_route_full_sky(nside, pixwin, spectra):
    # all pixels: the set holds every coincident pair (diagonal) and every antipodal pair
    pix = np.arange(12 * nside**2)
    vec = np.array(hp.pix2vec(nside, pix))
    assert np.sum(np.isclose(vec.T @ vec, -1.0, atol=1e-12)) == pix.size  # one antipode each
    s = signal_covariance(nside, pix, *spectra, pixwin=pixwin)
    h = signal_covariance_harmonic(nside, pix, *spectra, pixwin=pixwin)
    # the tolerance: 1e-8 relative (we get ~1e-12: both are exact to round-off)
    assert _normalized_error(s, h) < 1e-8
    # the antipodal and coincident elements specifically
    anti = np.argwhere(np.isclose(vec.T @ vec, -1.0, atol=1e-12))
    k = pix.size
    for i, j in anti[:10]:
        for a, b in ((i, j), (i + k, j + k), (i, j + k), (i + k, j)):
            assert abs(s[a, b] - h[a, b]) < 1e-8 * np.sqrt(h[a, a] * h[b, b])
    assert np.allclose(np.diag(s), np.diag(h), rtol=1e-10, atol=0)


def test_wigner_route_on_a_masked_shuffled_pixel_set(spectra):
    # a subset in arbitrary order (the likelihood uses unmasked pixels), lmax below 4 Nside
    rng = np.random.default_rng(5)
    pix = rng.permutation(12 * 8**2)[:300]
    s = signal_covariance(8, pix, *spectra, lmax=20)
    h = signal_covariance_harmonic(8, pix, *spectra, lmax=20)
    assert _normalized_error(s, h) < 1e-8


@pytest.mark.parametrize("nside, npix_used", [(4, None), (8, 300)])
def test_compact_layout_of_large_maps_matches_the_harmonic_route(nside, npix_used, spectra, monkeypatch):
    """Nside 32's layout (two angle arrays, Wigner tables recomputed in chunks), forced on small
    maps: the same S as the harmonic route, coincident and antipodal pairs included (full sky)."""
    import fgbias.likelihood.signal as sig

    monkeypatch.setattr(sig, "ANGLE_BYTES", 0)
    monkeypatch.setattr(sig, "TABLE_BYTES", 0)
    monkeypatch.setattr(sig, "_TABLE_CHUNK", 1000)  # several chunks
    monkeypatch.setattr(sig, "_BUILD_ROWS", 7)  # blocks that do not divide k
    monkeypatch.setattr(sig, "_ASSEMBLY_ROWS", 5)
    clear_geometry_cache()
    pix = np.arange(12 * nside**2)
    if npix_used is not None:
        pix = np.random.default_rng(6).permutation(pix)[:npix_used]
    geo = sig.SignalGeometry.build(nside, pix)
    assert len(geo.angles) == 2 and geo.table_p is None
    s = geo.covariance(*spectra)
    h = signal_covariance_harmonic(nside, pix, *spectra)
    assert _normalized_error(s, h) < 1e-8
    clear_geometry_cache()


def test_convention_matters(spectra):
    # the comparison can fail: with the IAU sign of U (U -> -U) the Q/U cross blocks flip sign
    pix = np.arange(12 * 4**2)
    s = signal_covariance(4, pix, *spectra)
    k = pix.size
    flip = np.concatenate([np.ones(k), -np.ones(k)])
    h = signal_covariance_harmonic(4, pix, *spectra)
    assert _normalized_error(s * np.outer(flip, flip), h) > 0.1


def test_wigner_route_matches_the_simulator_transform(spectra):
    # S from the simulator's own synthesis, fgbias.sky.cmb.qu_from_eb (pixel window and band
    # limit included): sum over unit real/imaginary E and B coefficients of C_l y y^T
    nside, lmax = 4, 16
    ell, m = hp.Alm.getlm(lmax)
    zero = np.zeros(ell.size, complex)
    ref = np.zeros((2 * 12 * nside**2,) * 2)
    for idx in np.flatnonzero(ell >= 2):
        for part in ((1.0,) if m[idx] == 0 else (1.0, 1j)):
            alm = zero.copy()
            alm[idx] = part
            weight = 1.0 if m[idx] == 0 else 0.5  # Re, Im of a_lm (m > 0) each have variance C/2
            for which, cl in ((0, spectra[0]), (1, spectra[1])):
                e, b = (alm, zero) if which == 0 else (zero, alm)
                y = qu_from_eb(e, b, nside, lmax).reshape(-1)
                ref += weight * cl[ell[idx]] * np.outer(y, y)
    s = signal_covariance(nside, np.arange(12 * nside**2), *spectra)
    assert _normalized_error(s, ref) < 1e-8


def test_geometry_is_cached_and_reused(spectra):
    clear_geometry_cache()
    pix = np.arange(0, 12 * 8**2, 3)
    g1 = signal_geometry(8, pix)
    g2 = signal_geometry(8, pix.copy())
    assert g1 is g2
    assert signal_geometry(8, pix[::-1]) is not g1  # another order is another vector
    many = list(g1.covariances([spectra, (spectra[0] * 2, spectra[1] * 2)]))
    assert np.allclose(many[1], 2 * many[0], rtol=1e-12)
    # BLAS round-off (one product for both spectra vs one for each): relative 1e-13, of the
    # matrix's scale where entries cancel (an absolute 1e-16 was 7 float64 roundings of it)
    one = g1.covariance(*spectra)
    assert np.allclose(many[0], one, rtol=1e-13, atol=1e-13 * np.abs(one).max())


def test_signal_covariance_is_positive_semidefinite(spectra):
    s = signal_covariance(8, np.arange(12 * 8**2), *spectra)
    w = np.linalg.eigvalsh(s)
    assert w.min() > -1e-12 * w.max()


def test_bad_pixels_and_spectra(spectra):
    with pytest.raises(FgbiasError, match="out of range"):
        signal_covariance(4, [0, 192], *spectra)
    with pytest.raises(FgbiasError, match="repeat"):
        signal_covariance(4, [1, 1], *spectra)
    with pytest.raises(FgbiasError, match="lmax=16"):
        signal_covariance(4, [0, 1], spectra[0][:10], spectra[1])


def _sample_covariance_check(nside: int, n_maps: int, seed: int, spectra) -> dict:
    """Normalized residuals of the sample covariance of the simulator's maps, with tolerances."""
    pix = np.arange(12 * nside**2)
    x = np.empty((n_maps, 2 * pix.size))
    for i in range(n_maps):
        x[i] = cmb_from_spectra(spectra[0], spectra[1], nside, stream(seed, "likelihood", i)).reshape(-1)
    shat = x.T @ x / n_maps  # zero-mean field: the known-mean estimator
    s = signal_covariance(nside, pix, *spectra)
    var1 = np.outer(np.diag(s), np.diag(s)) + s**2  # N Var(shat_ij) for a Gaussian field
    z = (shat - s) / np.sqrt(var1 / n_maps)
    n2 = z.size
    d = 1.0 / np.sqrt(var1)
    # exact scatter of mean(z): Var(sum z) = 2 tr(D S D S) (z's are correlated through S);
    # bound on the scatter of mean(z^2) (Gaussian z): Var(sum z^2) <= 8 tr(E T E T), E = D^2, T = S^2
    sd_mean = np.sqrt(2.0 * np.sum(s * (d @ s @ d))) / n2  # = sqrt(2 tr(S D S D)) / n^2
    e, t = d**2, s**2
    sd_msq = np.sqrt(8.0 * np.sum(t * (e @ t @ e))) / n2
    return {"mean": float(z.mean()), "sd_mean": float(sd_mean), "mean_sq": float(np.mean(z**2)),
            "sd_mean_sq": float(sd_msq), "std": float(z.std()), "n_maps": n_maps}


def test_sample_covariance_of_simulated_maps_nside4(spectra):
    out = _sample_covariance_check(4, 20000, 41, spectra)
    print("sample covariance, Nside 4, 20000 maps:", out)
    # mean of the normalized residuals within 4 of its exact standard deviation; mean square
    # (the variance, since the mean is ~0) within 4 of the bound on its scatter
    assert abs(out["mean"]) < 4 * out["sd_mean"]
    assert abs(out["mean_sq"] - 1.0) < 4 * out["sd_mean_sq"]


@pytest.mark.slow
def test_sample_covariance_of_simulated_maps_nside8(spectra):
    out = _sample_covariance_check(8, 50000, 42, spectra)
    print("sample covariance, Nside 8, 50000 maps:", out)
    assert abs(out["mean"]) < 4 * out["sd_mean"]
    assert abs(out["mean_sq"] - 1.0) < 4 * out["sd_mean_sq"]
