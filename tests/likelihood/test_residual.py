"""The r shift a coherent residual carries (fgbias.likelihood.residual), against Monte Carlo.

The case: Nside 4, the P06-like mask, white noise of 0.05 uK_CMB per Q/U pixel, r = 0, tau = 0.1.
A deterministic residual R (a fixed white map of 0.02 uK rms) is added to every map.  The
reference is brute force: the ML r of K simulated CMB + noise maps with and without R, each from
the exact likelihood (paired, so the difference has a small scatter).  The prediction sees only
an ensemble of residuals R + n_k (n_k the maps' noise), as a study does.

Measured (K = 200, 100 residuals): Monte Carlo shift 1.38e-3 +- 0.15e-3, predicted 1.32e-3: the
first-order formula holds to 5% at a shift of 0.36 Fisher sigma.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.errors import FgbiasError
from fgbias.likelihood import PixelLikelihood
from fgbias.likelihood.residual import mean_covariance, residual_r_shift
from fgbias.products import CMBCovariance
from fgbias.seeds import stream
from fgbias.sky.mask import p06like_mask

from .helpers import diagonal_cov, white_noise_ensemble

NSIDE = 4
SIGMA = 0.05
NPIX = 12 * NSIDE**2


def _residual_ensemble(coherent: np.ndarray, n: int, seed: int) -> np.ndarray:
    return coherent[None] + SIGMA * stream(seed, "noise", 0, "residual-test").standard_normal((n, 2, NPIX))


def test_predicted_shift_matches_monte_carlo():
    mask, cov = p06like_mask(NSIDE), diagonal_cov(NSIDE, SIGMA)
    k = 200
    x = white_noise_ensemble(NSIDE, 0.0, SIGMA, k, seed=11)
    coherent = 0.02 * stream(3, "noise", 0, "residual-map").standard_normal((2, NPIX))
    curves = PixelLikelihood(x[0], cov, mask).r_curves(maps=np.concatenate([x, x + coherent[None]]))
    ml = np.array([c.summary()["ml"] for c in curves])
    diff = ml[k:] - ml[:k]
    mc, mc_se = float(diff.mean()), float(diff.std(ddof=1) / np.sqrt(k))
    assert mc > 5 * mc_se  # the residual moves r: the comparison below is not vacuous
    pred = residual_r_shift(_residual_ensemble(coherent, 100, 4), [cov] * 100, mask, r=0.0)
    tol = 3 * np.hypot(mc_se, pred["delta_r_se"])
    assert abs(pred["delta_r"] - mc) < tol, (pred, mc, mc_se)
    assert abs(pred["delta_r"] - mc) < 0.25 * mc
    # a residual this size is many sigma in the ensemble's chi2
    assert pred["p_value"] < 1e-6 and pred["chi2_per_dof"] > 1.5


def test_null_ensembles_predict_no_shift():
    """With no coherent residual the prediction scatters about 0; without its noise term
    (the bias of |R_hat|^2 from the ensemble's own noise) it would sit many SE above."""
    mask, cov = p06like_mask(NSIDE), diagonal_cov(NSIDE, SIGMA)
    zero = np.zeros((2, NPIX))
    runs = [residual_r_shift(_residual_ensemble(zero, 30, 100 + j), [cov] * 30, mask, r=0.0) for j in range(20)]
    d = np.array([p["delta_r"] for p in runs])
    raw = np.array([p["delta_r_raw"] for p in runs])
    se = d.std(ddof=1) / np.sqrt(d.size)
    assert abs(d.mean()) < 3 * se, (d.mean(), se)
    assert raw.mean() > 5 * se  # the noise term matters at this size
    # the jackknife error is not smaller than the scatter of independent ensembles (near the null
    # it is conservative: measured 1.45 times the scatter, whose own error is 16% with 20 runs)
    ratio = np.mean([p["delta_r_se"] for p in runs]) / d.std(ddof=1)
    assert 0.8 < ratio < 2.0, ratio
    # chi2 of a null mean residual: chi2(n_data), mean per dof 1 +- sqrt(2 / n_data) per run
    c = np.array([p["chi2_per_dof"] for p in runs])
    assert abs(c.mean() - 1.0) < 3 * np.sqrt(2.0 / runs[0]["n_data"]) / np.sqrt(c.size)


def test_bad_input_is_refused():
    mask, cov = p06like_mask(NSIDE), diagonal_cov(NSIDE, SIGMA)
    one = np.zeros((1, 2, NPIX))
    with pytest.raises(FgbiasError, match="2 realizations"):
        residual_r_shift(one, [cov], mask, r=0.0)
    with pytest.raises(FgbiasError, match="shape"):
        residual_r_shift(np.zeros((3, NPIX)), [cov] * 3, mask, r=0.0)
    with pytest.raises(FgbiasError, match="r must be"):
        residual_r_shift(np.zeros((2, 2, NPIX)), [cov] * 2, mask, r=-1.0)
    other = CMBCovariance("pixel2x2", np.full((2, NPIX), SIGMA**2), qu_covariance=np.zeros(NPIX))
    with pytest.raises(FgbiasError, match="kind"):
        mean_covariance([cov, other])


def test_mean_covariance_averages_each_part():
    a = CMBCovariance("pixel2x2", np.full((2, NPIX), 1.0), qu_covariance=np.full(NPIX, 0.2))
    b = CMBCovariance("pixel2x2", np.full((2, NPIX), 3.0), qu_covariance=np.full(NPIX, -0.4))
    m = mean_covariance([a, b])
    assert np.allclose(m.variance, 2.0) and np.allclose(m.qu_covariance, -0.1)
    assert np.allclose(m.dense(), 0.5 * (a.dense() + b.dense()))
    # low-rank modes (a region's shared parameter): the mean of v v^T over realizations, exactly,
    # with one realization that has none
    rng = np.random.default_rng(4)
    c = CMBCovariance("pixel2x2", np.full((2, NPIX), 2.0), qu_covariance=np.full(NPIX, 0.1),
                      modes=0.3 * rng.standard_normal((2, 2, NPIX)))
    d = CMBCovariance("pixel2x2", np.full((2, NPIX), 1.0), qu_covariance=np.full(NPIX, 0.0),
                      modes=0.3 * rng.standard_normal((1, 2, NPIX)))
    m = mean_covariance([a, c, d])
    assert m.n_modes == 3
    np.testing.assert_allclose(m.dense(), (a.dense() + c.dense() + d.dense()) / 3, rtol=1e-13, atol=1e-15)
