"""Fixed spectral parameters: the posterior is the generalized-least-squares solution.

With every spectral parameter fixed and flat amplitude priors, the CMB posterior mean and
covariance of each pixel and Stokes parameter are the GLS estimate ``(A^T N^-1 A)^-1 A^T N^-1 d``
and its covariance; computed here independently with ``numpy.linalg.lstsq`` on the whitened
system ``N^-1/2 A a = N^-1/2 d`` (covariance from its QR factor).  Agreement to 1e-10 (relative:
both are double-precision solutions of 3x3 systems with condition numbers ~1e4).
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias import sed
from fgbias.config import ModelConfig
from fgbias.seeds import stream
from fgbias.separation import separate
from fgbias.separation.synthetic import synthetic_sky
from fgbias.units import cmb_to_rj

FIXED = ModelConfig(synchrotron={"beta": -3.1}, dust={"beta": 1.6})


def _gls(obs):
    """Per element GLS mean (2, npix), variance (2, npix), chi2_min (2, npix) with lstsq."""
    nu = obs.freqs_ghz
    A = np.stack([cmb_to_rj(nu), sed.power_law(nu, 30.0, -3.1), sed.power_law(nu, 353.0, 1.6)], axis=1)
    d, s = obs.in_rj()
    mean = np.empty(d.shape[1:])
    var = np.empty(d.shape[1:])
    chi2 = np.empty(d.shape[1:])
    for st in range(2):
        for p in range(d.shape[2]):
            aw = A / s[:, st, p, None]
            dw = d[:, st, p] / s[:, st, p]
            x, res, *_ = np.linalg.lstsq(aw, dw, rcond=None)
            r = np.linalg.qr(aw, mode="r")
            rinv_e0 = np.linalg.solve(r.T, np.eye(3)[0])  # (R^-T e0): var = |R^-T e0|^2
            mean[st, p], var[st, p], chi2[st, p] = x[0], rinv_e0 @ rinv_e0, res[0]
    return mean, var, chi2


def _with_noise_maps(obs):
    """The same sky with a different noise sigma in every pixel and Stokes parameter."""
    rng = stream(5, "noise", 0, "noise-map-test")
    scale = rng.uniform(0.5, 2.0, size=obs.sigma.shape)
    from dataclasses import replace

    return replace(obs, sigma=obs.sigma * scale)


@pytest.mark.parametrize("geometry", [{}, {"qu_common": True}, {"nside_beta": 1}, {"nside_beta": 2, "qu_common": True}],
                         ids=["pixel", "pixel_qu_common", "patch", "patch_qu_common"])
@pytest.mark.parametrize("noise_maps", [False, True], ids=["uniform_noise", "noise_maps"])
def test_fixed_beta_is_gls(geometry, noise_maps):
    obs = synthetic_sky(4, seed=7).observation
    if noise_maps:
        obs = _with_noise_maps(obs)
    model = FIXED.model_copy(update=geometry)
    res = separate(obs, model, n_samples=0)
    mean, var, chi2 = _gls(obs)
    assert np.max(np.abs(res.cmb.mean - mean) / np.abs(mean).max()) < 1e-10
    assert np.max(np.abs(res.cmb.covariance.variance / var - 1)) < 1e-10
    # fixed indices: no coupling between elements, whatever the block structure
    cov = res.cmb.covariance
    if cov.kind == "pixel2x2":
        assert np.max(np.abs(cov.qu_covariance)) < 1e-12 * var.max()
    if cov.kind == "patch":
        for index, block in cov.blocks:
            off = block - np.diag(np.diag(block))
            assert np.max(np.abs(off)) < 1e-12 * var.max()
    # posterior mean chi2 = chi2_min + K per element (K = 3 amplitudes); the expected value of
    # the sum over a unit is its number of data values
    # chi2_min = d^T N^-1 d - b^T x cancels terms of size d^T N^-1 d (up to 1e6 here): rounding
    # scales with that (measured 7e-16 of it, up to 9e-11 of chi2), so 1e-14 of it is allowed too
    per_unit = res.unit_maps(res.chi2)  # (n_fields, npix)
    d, s = obs.in_rj()
    wd2 = np.sum((d / s) ** 2, axis=0)  # (2, npix)
    if res.geometry.qu_common and res.geometry.per_pixel:
        want = chi2.sum(axis=0) + 6
        np.testing.assert_array_less(np.abs(per_unit[0] - want), 1e-9 * want + 1e-14 * wd2.sum(axis=0))
    elif res.geometry.per_pixel:
        want = chi2 + 3
        np.testing.assert_array_less(np.abs(per_unit - want), 1e-9 * want + 1e-14 * wd2)
    assert res.samples is None


def test_fixed_beta_evidence():
    """ln Z of a pixel with fixed indices: the Gaussian integral over the amplitudes, written out."""
    obs = synthetic_sky(1, seed=8).observation
    res = separate(obs, FIXED, n_samples=0)
    nu = obs.freqs_ghz
    A = np.stack([cmb_to_rj(nu), sed.power_law(nu, 30.0, -3.1), sed.power_law(nu, 353.0, 1.6)], axis=1)
    d, s = obs.in_rj()
    for st in range(2):
        for p in range(12):
            w = 1 / s[:, st, p] ** 2
            M = A.T @ (w[:, None] * A)
            b = A.T @ (w * d[:, st, p])
            x = np.linalg.solve(M, b)
            wd2 = np.sum(w * d[:, st, p] ** 2)
            c2 = wd2 - b @ x
            ln_z = (-0.5 * c2 - 0.5 * np.linalg.slogdet(M)[1] + 0.5 * (3 - 7) * np.log(2 * np.pi)
                    + 0.5 * np.sum(np.log(w)))
            # chi2_min = d^T N^-1 d - b^T x cancels terms of size d^T N^-1 d (up to 1e7 here, for
            # ln Z ~ -5e3): rounding scales with that, not with ln Z (measured <= 4e-16 of it on
            # two CPUs, up to 3e-9 in ln Z); 1e-14 of it is 50 float64 roundings
            assert abs(res.log_evidence[st * 12 + p] - ln_z) < 1e-14 * (wd2 + abs(ln_z))


def test_fixed_beta_gibbs_draws_are_gls():
    """Gibbs with nothing to sample in beta draws the GLS Gaussian: moments within MC error."""
    obs = synthetic_sky(2, seed=9).observation
    res = separate(obs, FIXED, sampler="gibbs", n_samples=2000, n_chains=2, burn_in=0, seed=3)
    mean, var, _ = _gls(obs)
    n = 4000  # independent draws: the amplitudes do not depend on the previous state
    z = (res.cmb.mean - mean) / np.sqrt(var / n)
    r = res.cmb.covariance.variance / var
    print(f"\nfixed-beta gibbs: z(mean) mean {z.mean():+.3f} std {z.std():.3f}; var ratio mean {r.mean():.4f}")
    assert abs(z.mean()) < 4 / np.sqrt(z.size) and 0.8 < z.std() < 1.2
    # sample variance of n Gaussian draws: relative standard error sqrt(2/n) = 0.022
    assert np.all(np.abs(r - 1) < 5 * np.sqrt(2 / n))
