"""Issue 21, items 1-3: likelihoods that resolve small r and narrow tau at LiteBIRD-class noise.

The case: Nside 8, the 74% P06-like mask, white noise of 0.01 uK_CMB per Q/U pixel (the same
noise per solid angle as 0.02 uK at Nside 16, the combined CMB map of a LiteBIRD-class
separation), N diagonal, the simulator's CMB at r = 0.001 and tau = 0.1.  There sigma(r) is
3.7e-4 and sigma(tau) 0.0027: on the historical grids (r step 5e-4, the shipped tau step 0.005)
a posterior sigma spans about one point.  Every test below fails on those grids: the points
per sigma (>= 30 across the peak +- 5 sigma) are asserted, and the summary refuses fewer.

The default (low-rank) curves are compared with the dense reference (``dense=True``) over the
dense posterior's 3-sigma range (``ln L >= max - 4.5``), on the fine grid: |Delta ln L| <= 0.01,
sigma within 1%, mean within 0.01 sigma.  Measured on this map: r 7.5e-4 (233 points in the
range), tau 8.8e-5 (200 points); 37 and 36 points per sigma.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import trapezoid

from fgbias.errors import FgbiasError
from fgbias.likelihood import LikelihoodCurve, PixelLikelihood
from fgbias.likelihood.summary import MIN_POINTS_PER_SIGMA
from fgbias.sky.mask import p06like_mask
from fgbias.spectra import tau_grid

from .helpers import diagonal_cov, white_noise_ensemble

NSIDE = 8
SIGMA = 0.01  # uK_CMB per Q/U pixel at Nside 8 (0.02 uK at Nside 16)
R_IN = 0.001
TOL = 0.01


def _three_sigma(curve) -> np.ndarray:
    return curve.lnl >= np.max(curve.lnl) - 4.5


@pytest.fixture(scope="module")
def litebird():
    mask = p06like_mask(NSIDE)
    m = white_noise_ensemble(NSIDE, R_IN, SIGMA, 1, seed=5)[0]
    cov = diagonal_cov(NSIDE, SIGMA)
    fast = PixelLikelihood(m, cov, mask)
    dense = PixelLikelihood(m, cov, mask, dense=True)
    return {"fast": fast, "dense": dense,
            "r": (fast.r_curve(), dense.r_curve()),
            "tau": (fast.tau_curve(r=R_IN), dense.tau_curve(r=R_IN))}


def test_r_resolved_and_low_rank_within_the_bound(litebird):
    cf, cd = litebird["r"]
    assert cf.timing["method"] == "low-rank" and cd.timing["method"] == "dense"
    sf, sd = cf.summary(), cd.summary()
    assert 2e-4 < sd["sigma"] < 6e-4  # LiteBIRD class
    for s in (sf, sd):
        assert s["grid"]["points_per_sigma"] >= MIN_POINTS_PER_SIGMA == 30
        assert s["grid"]["refined_points"] > 0 and s["grid"]["coarse_points"] >= 1001
    # the 3-sigma range on r >= 0, where both grids are fine, compared point by point
    v = cd.values[_three_sigma(cd) & (cd.values >= 0)]
    assert v.size >= 100
    w = cf.values[_three_sigma(cf) & (cf.values >= 0)]
    err = max(np.max(np.abs(cf.exact(v) - cd.exact(v))), np.max(np.abs(cf.lnl[np.isin(cf.values, w)] - cd.exact(w))))
    assert err <= TOL, err
    assert abs(sf["sigma"] / sd["sigma"] - 1) <= 0.01
    assert abs(sf["mean"] - sd["mean"]) <= 0.01 * sd["sigma"]
    assert abs(sf["detection_sigma"] - sd["detection_sigma"]) <= 0.01
    # the summary's numbers against a brute-force integral of the exact dense function
    _check_against_brute_force(cd, sd, 1e-3)


def _check_against_brute_force(curve, s: dict, tol: float) -> None:
    """Posterior mean and sigma of summary ``s`` against a 200,001-point trapezoid integral of the
    curve's exact ln L on [0, mean + 12 sigma] (flat prior r >= 0)."""
    x = np.linspace(0.0, s["mean"] + 12 * s["sigma"], 200_001)
    p = np.exp(curve.exact(x) - s["lnl_max"])
    p /= trapezoid(p, x)
    mean = trapezoid(x * p, x)
    assert abs(s["mean"] - mean) < tol * s["sigma"]
    assert abs(s["sigma"] / np.sqrt(trapezoid((x - mean) ** 2 * p, x)) - 1) < tol


def test_the_old_r_grid_is_refused(litebird):
    """The historical automatic grid (1001 points on [0, 0.5] and a negative side) resolves this
    posterior with about one point per sigma: its summary is refused."""
    _, cd = litebird["r"]
    old = np.union1d(cd.values[cd.values < 0][:50], np.linspace(0.0, 0.5, 1001))
    curve = LikelihoodCurve("r", old, cd.exact(old), np.zeros(old.size), cd.n, {}, prior_min=0.0, exact=cd.exact)
    with pytest.raises(FgbiasError, match="points per posterior sigma"):
        curve.summary()
    loose = LikelihoodCurve("r", old, cd.exact(old), np.zeros(old.size), cd.n, {}, prior_min=0.0, exact=cd.exact,
                            min_points_per_sigma=None)
    assert loose.summary()["grid"]["points_per_sigma"] < 2


def test_tau_resolved_and_low_rank_within_the_bound(litebird):
    cf, cd = litebird["tau"]
    assert cf.timing["method"] == "low-rank" and cd.timing["method"] == "dense"
    sf, sd = cf.summary(), cd.summary()
    assert 0.001 < sd["sigma"] < 0.004  # below the shipped step 0.005
    for c, s in ((cf, sf), (cd, sd)):
        assert s["grid"]["points_per_sigma"] >= 30
        # the refined grid keeps the shipped values (the tails, the containment check)
        assert np.all(np.isin(np.round(tau_grid(), 9), np.round(c.values, 9)))
    # the low-rank curve (its spline on its own fine grid) at the dense curve's points
    inside = _three_sigma(cd)
    assert inside.sum() >= 100
    err = np.max(np.abs(cf._interpolant()(cd.values[inside]) - cd.lnl[inside]))
    assert err <= TOL, err
    assert abs(sf["sigma"] / sd["sigma"] - 1) <= 0.01
    assert abs(sf["mean"] - sd["mean"]) <= 0.01 * sd["sigma"]
    # the low-rank curve is exact at the fiducial tau and its dense nodes, all grid points
    dense = litebird["dense"]
    at = np.isin(np.round(cf.values, 12), np.round(cf.timing["exact_at"], 12))
    assert at.sum() == len(cf.timing["exact_at"]) >= 4
    for t, l in zip(cf.values[at], cf.lnl[at]):
        assert abs(l - dense.log_likelihood(R_IN, t)[0][0]) < 1e-7
    # and the dense curve's points off the shipped grid are exact (interpolated spectra)
    t = float(cd.values[inside][np.argmax(cd.lnl[inside])])
    assert not np.any(np.abs(tau_grid() - t) < 1e-9)
    assert abs(cd.lnl[cd.values == t][0] - dense.log_likelihood(R_IN, t)[0][0]) < 1e-9


def test_the_old_tau_grid_is_refused(litebird):
    _, cd = litebird["tau"]
    on = np.isin(np.round(cd.values, 9), np.round(tau_grid(), 9))
    old = LikelihoodCurve("tau", cd.values[on], cd.lnl[on], cd.quad[on], cd.n, {})
    assert old.values.size == 35
    with pytest.raises(FgbiasError, match="tau grid has 0.* points per posterior sigma"):
        old.summary()


@pytest.mark.parametrize("sigma,r_in,seed", [(0.01, 0.0, 7), (0.42, 0.1, 11)])
def test_resolution_whatever_the_noise_and_r(sigma, r_in, seed):
    """The one-sided posterior of r = 0 at LiteBIRD noise (sigma is its width from 0, the
    window starts at 0), and the Planck-like one (sigma(r) ~ 0.1, where the coarse grid already
    has hundreds of points per sigma and nothing is added): the dense r form and its summary."""
    mask = p06like_mask(NSIDE)
    m = white_noise_ensemble(NSIDE, r_in, sigma, 1, seed=seed)[0]
    c = PixelLikelihood(m, diagonal_cov(NSIDE, sigma), mask, dense=True).r_curve()
    s = c.summary()
    assert s["grid"]["points_per_sigma"] >= 30
    if r_in == 0.0:
        assert s["grid"]["resolution_window"][0] == 0.0 and s["sigma"] < 3e-4
        assert s["grid"]["refined_points"] > 0
    else:
        assert s["sigma"] > 0.03 and s["grid"]["refined_points"] == 0
    _check_against_brute_force(c, s, 2e-3)
