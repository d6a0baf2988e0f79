"""Summaries of likelihood curves against analytic distributions (scipy.stats)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from fgbias.errors import FgbiasError
from fgbias.likelihood import LikelihoodCurve, LikelihoodSurface, bias_sigma


def _gauss_curve(param, mu, sd, grid, prior_min=-np.inf, exact=False, resolved=None):
    """A Gaussian ln L on ``grid``.  These tests check the summaries' arithmetic on the grids
    given, some coarser than 30 points per sigma (the spline's accuracy there): the resolution
    check is off unless ``resolved`` names the minimum (see test_coarse_grids_are_refused)."""
    f = lambda x: -0.5 * ((np.asarray(x) - mu) / sd) ** 2  # noqa: E731
    return LikelihoodCurve(param, grid, f(grid), np.zeros(grid.size), 100, {}, prior_min=prior_min,
                           exact=f if exact else None, min_points_per_sigma=resolved)


def test_gaussian_tau_curve_on_a_coarse_grid():
    # tau-like: 35 points of step 0.005, sigma 0.012: the spline summaries must match the
    # Gaussian to well below the grid step (tolerances 1e-5, i.e. < 1e-3 sigma)
    grid = np.linspace(0.03, 0.2, 35)
    c = _gauss_curve("tau", 0.1, 0.012, grid)
    s = c.summary()
    assert abs(s["mean"] - 0.1) < 1e-5 and abs(s["sigma"] - 0.012) < 1e-5
    assert abs(s["ml"] - 0.1) < 1e-6
    lo, hi = stats.norm.ppf([0.16, 0.84], 0.1, 0.012)
    assert np.allclose(s["interval68"], [lo, hi], atol=1e-5)
    assert np.allclose(s["lr_interval68"], [0.1 - 0.012, 0.1 + 0.012], atol=1e-6)
    assert np.allclose(s["lr_interval95"], [0.1 - 0.024, 0.1 + 0.024], atol=1e-6)
    assert s["contained"] and s["lr_intervals_closed"]
    assert abs(np.trapezoid(c.posterior(), grid) - 1) < 2e-3  # trapezoid on the coarse grid


def test_r_curve_with_flat_prior_is_a_truncated_gaussian():
    # ML at r = 0.01 with sigma 0.02 and the prior r >= 0: the posterior is a truncated normal
    mu, sd = 0.01, 0.02
    grid = np.concatenate([np.linspace(-0.03, 0, 60, endpoint=False), np.linspace(0, 0.5, 1001)])
    c = _gauss_curve("r", mu, sd, grid, prior_min=0.0, exact=True)
    s = c.summary()
    ref = stats.truncnorm((0 - mu) / sd, np.inf, loc=mu, scale=sd)
    assert abs(s["mean"] - ref.mean()) < 1e-6
    assert abs(s["sigma"] - ref.std()) < 1e-6
    assert abs(s["upper95"] - ref.ppf(0.95)) < 1e-5
    assert np.allclose(s["interval68"], ref.ppf([0.16, 0.84]), atol=1e-5)
    assert abs(s["ml"] - mu) < 1e-8  # the ML is not restricted by the prior
    assert abs(s["detection_sigma"] - mu / sd) < 1e-6
    assert np.all(c.posterior()[grid < 0] == 0)


def test_ml_below_zero_and_detection():
    grid = np.concatenate([np.linspace(-0.05, 0, 100, endpoint=False), np.linspace(0, 0.5, 1001)])
    s = _gauss_curve("r", -0.01, 0.02, grid, prior_min=0.0, exact=True).summary()
    assert abs(s["ml"] + 0.01) < 1e-8 and s["detection_sigma"] == 0.0
    s = _gauss_curve("r", 0.09, 0.03, grid, prior_min=0.0, exact=True).summary()
    assert abs(s["detection_sigma"] - 3.0) < 1e-6
    assert s["lr_interval95"][0] > 0  # a 2-sigma detection: the LR interval excludes 0


def test_uncontained_posterior_is_flagged():
    s = _gauss_curve("tau", 0.19, 0.02, np.linspace(0.03, 0.2, 35)).summary()
    assert not s["contained"] and not s["lr_intervals_closed"]


def test_bias_sigma_is_the_paper_definition():
    grid = np.linspace(0.03, 0.2, 35)
    base = _gauss_curve("tau", 0.1, 0.01, grid)
    test = _gauss_curve("tau", 0.12, 0.015, grid)  # 5.3 sigma from the grid edge: untruncated
    assert abs(bias_sigma(test, base) - (0.12 - 0.1) / 0.015) < 1e-4
    assert bias_sigma({"mean": 0.17, "sigma": 0.05}, {"mean": 0.02, "sigma": 0.01}) == pytest.approx(3.0)
    with pytest.raises(FgbiasError, match="sigma must be positive"):
        bias_sigma({"mean": 0.1, "sigma": 0.0}, {"mean": 0.0})


def test_surface_marginals_of_a_correlated_gaussian():
    # 2-D Gaussian in (r, tau), correlation 0.5: marginals and correlation recovered
    r = np.linspace(0, 0.4, 201)
    tau = np.linspace(0.03, 0.2, 35)
    mr, sr, mt, st, rho = 0.15, 0.03, 0.1, 0.01, 0.5
    x, y = (r[None, :] - mr) / sr, (tau[:, None] - mt) / st
    lnl = -0.5 * (x**2 - 2 * rho * x * y + y**2) / (1 - rho**2)
    s = LikelihoodSurface(r, tau, lnl, 10).summary()
    assert abs(s["r"]["mean"] - mr) < 1e-4 and abs(s["r"]["sigma"] - sr) < 1e-4
    assert abs(s["tau"]["mean"] - mt) < 1e-5 and abs(s["tau"]["sigma"] - st) < 1e-5
    assert abs(s["correlation"] - rho) < 1e-3


def test_coarse_grids_are_refused_and_the_resolution_is_reported():
    """Issue 21: a summary states its grid's points per posterior sigma about the peak and, by
    default, refuses fewer than 30 (the LiteBIRD-class r posterior, sigma 4e-4, on the historical
    grid of step 5e-4; the tau posterior, sigma 0.002, on the shipped step 0.005)."""
    from fgbias.likelihood.summary import MIN_POINTS_PER_SIGMA

    assert MIN_POINTS_PER_SIGMA == 30
    old_r = np.concatenate([np.linspace(-0.002, 0, 50, endpoint=False), np.linspace(0, 0.5, 1001)])
    with pytest.raises(FgbiasError, match="points per posterior sigma"):
        _gauss_curve("r", 0.001, 4e-4, old_r, prior_min=0.0, exact=True, resolved=30.0).summary()
    with pytest.raises(FgbiasError, match="points per posterior sigma"):
        LikelihoodCurve("tau", np.linspace(0.03, 0.2, 35), -0.5 * ((np.linspace(0.03, 0.2, 35) - 0.1) / 0.002) ** 2,
                        np.zeros(35), 100, {}).summary()  # the default refuses
    # the same posteriors on grids with a dense block about the peak: accepted, and exact
    block = np.linspace(0.0, 0.004, 801)  # 5e-6 apart: 80 per sigma (40 for the one-sided posterior below)
    fine_r = np.union1d(old_r, block)
    c = _gauss_curve("r", 0.001, 4e-4, fine_r, prior_min=0.0, exact=True, resolved=30.0)
    s = c.summary()
    ref = stats.truncnorm((0 - 0.001) / 4e-4, np.inf, loc=0.001, scale=4e-4)
    assert s["grid"]["points_per_sigma"] >= 30 and s["grid"]["min_points_per_sigma"] == 30
    assert abs(s["mean"] - ref.mean()) < 1e-3 * ref.std() and abs(s["sigma"] / ref.std() - 1) < 1e-3
    assert abs(s["detection_sigma"] - 2.5) < 1e-4
    # r at the edge: the window starts at 0 and sigma is the one-sided posterior's width
    s0 = _gauss_curve("r", -2e-4, 4e-4, fine_r, prior_min=0.0, exact=True, resolved=30.0).summary()
    ref0 = stats.truncnorm((0 + 2e-4) / 4e-4, np.inf, loc=-2e-4, scale=4e-4)
    assert s0["grid"]["resolution_window"][0] == 0.0 and abs(s0["sigma"] / ref0.std() - 1) < 1e-3
    # refinement: a block that brings the coarse grid to >= 30 points per sigma
    coarse = _gauss_curve("r", 0.001, 4e-4, old_r, prior_min=0.0, exact=True)
    new = coarse.refinement(40.0, 6.0)
    refined = _gauss_curve("r", 0.001, 4e-4, np.union1d(old_r, new), prior_min=0.0, exact=True, resolved=30.0)
    assert refined.summary()["grid"]["points_per_sigma"] >= 30
    assert refined.refinement(40.0, 6.0).size == 0
