"""The low-rank (Woodbury) r and tau likelihoods against the dense exact path.

Three levels: the harmonic basis reproduces the signal covariance of its multipoles; the
Woodbury / determinant-lemma algebra equals a dense Cholesky of the same matrix; and the
default likelihood (low-rank plus residual polynomial) stays within the issue's bounds of the
dense reference (|Delta ln L| <= 0.01 over the 3-sigma range, sigma within 1%).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from fgbias.errors import FgbiasError
from fgbias.likelihood import PixelLikelihood, lowrank
from fgbias.likelihood.signal import _window2, signal_geometry
from fgbias.sky.mask import p06like_mask
from fgbias.spectra import scalar_tensor

from .helpers import diagonal_cov, white_noise_ensemble

NSIDE = 8
#: Planck-like white noise of the study's separations (median 0.42 uK at Nside 16), and a
#: quieter map, where the r information reaches the highest multipoles
SIGMAS = (0.42, 0.1)


def _dense_lnl(cov: np.ndarray, d: np.ndarray) -> float:
    c = sla.cho_factor(cov, lower=True)
    return float(-0.5 * (d @ sla.cho_solve(c, d) + 2 * np.sum(np.log(np.diag(c[0]))) + d.size * np.log(2 * np.pi)))


@pytest.fixture(scope="module")
def geometry():
    mask = p06like_mask(NSIDE)
    pix = np.flatnonzero(mask)
    return mask, pix, signal_geometry(NSIDE, pix)


def test_harmonic_basis_reproduces_the_signal_covariance(geometry):
    _, pix, geo = geometry
    l_cut = 12
    basis = lowrank.harmonic_basis(NSIDE, pix, l_cut)
    assert basis.k == lowrank.mode_count(l_cut) == basis.y.shape[1]
    s, t = scalar_tensor(0.1)
    ee, bb = s.ee + 0.3 * t.ee, s.bb + 0.3 * t.bb
    w2 = _window2(NSIDE, geo.lmax, True)
    low = (basis.y * basis.variances(ee, bb, w2)) @ basis.y.T
    ref = geo.covariance(lowrank._truncate(ee, l_cut, False), lowrank._truncate(bb, l_cut, False))
    assert np.max(np.abs(low - ref)) < 1e-10 * np.max(np.abs(ref))
    # and the two halves add up to the whole: the Wigner-route halves to round-off, the basis's
    # half within its own round-off above (5e-13 of the peak on one BLAS: too close to 1e-12)
    high = geo.covariance(lowrank._truncate(ee, l_cut, True), lowrank._truncate(bb, l_cut, True))
    whole = geo.covariance(ee, bb)
    assert np.allclose(ref + high, whole, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    assert np.allclose(low + high, whole, rtol=0, atol=np.max(np.abs(low - ref)) + 1e-12 * np.max(np.abs(ref)))
    assert lowrank.harmonic_basis(NSIDE, pix, l_cut) is basis  # cached per geometry


def test_split_basis_reproduces_the_covariance_of_its_e_and_b_multipoles(geometry):
    """E modes up to l_cut, B modes up to l_cut_b: the low part is the Wigner-route S of the
    spectra truncated at their own cuts, and equal cuts give the one-cut basis."""
    _, pix, geo = geometry
    basis = lowrank.harmonic_basis(NSIDE, pix, 12, 9)
    assert basis.k == lowrank.mode_count(12, 9) == (13**2 - 4) + (10**2 - 4) == basis.y.shape[1]
    assert basis.ell[~basis.b_mode].max() == 12 and basis.ell[basis.b_mode].max() == 9
    s, t = scalar_tensor(0.12)
    ee, bb = s.ee + 0.3 * t.ee, s.bb + 0.3 * t.bb
    w2 = _window2(NSIDE, geo.lmax, True)
    low = (basis.y * basis.variances(ee, bb, w2)) @ basis.y.T
    ref = geo.covariance(lowrank._truncate(ee, 12, False), lowrank._truncate(bb, 9, False))
    assert np.max(np.abs(low - ref)) < 1e-10 * np.max(np.abs(ref))
    same = lowrank.harmonic_basis(NSIDE, pix, 11, 11)
    one = lowrank.harmonic_basis(NSIDE, pix, 11)
    assert same is one  # (l, l) is the one-cut basis, cached once
    assert np.array_equal(lowrank.harmonic_basis(NSIDE, pix, 11, 10).y[:, ~lowrank.harmonic_basis(NSIDE, pix, 11, 10).b_mode],
                          one.y[:, ~one.b_mode])


def test_information_cuts_keep_what_the_parameter_moves():
    lmax = 40
    ell = np.arange(lmax + 1)
    # E information only below 16, B only below 12: the fewest modes that drop none
    dcl_e = np.where(ell <= 15, 1.0, 0.0)
    dcl_b = np.where(ell <= 11, 1.0, 0.0)
    cl = (np.ones(lmax + 1), np.ones(lmax + 1))
    dropped = lowrank.dropped_information((dcl_e, dcl_b), cl, np.ones(lmax + 1), 1.0, lmax)
    assert dropped[0][15] == 0 and dropped[0][14] > 0 and dropped[1][11] == 0 and dropped[1][10] > 0
    # the isotropic Fisher sum, by hand: (2l+1)/2 (1 / 2)^2 per multipole
    assert np.isclose(dropped[0][13], sum((2 * l + 1) / 8 for l in (14, 15)))
    assert lowrank.information_l_cuts(dropped, lmax, 10_000) == (15, 11)
    # a budget below the pair: the least information dropped within it, then the fewest modes
    le, lb = lowrank.information_l_cuts(dropped, lmax, lowrank.mode_count(15, 10))
    assert lowrank.mode_count(le, lb) <= lowrank.mode_count(15, 10)
    assert dropped[0][le] + dropped[1][lb] <= (1 + lowrank.INFO_SLACK) * (dropped[0][15] + dropped[1][10])
    assert lowrank.information_l_cuts(dropped, lmax, lowrank.mode_count(9, 9)) == (lmax, lmax)
    # the shipped spectra: tau moves EE to l ~ 25 (the reionization bump's tail), BB only below
    # l ~ 14, so the tau cut keeps more E than B multipoles and drops far less than one cut
    tp, t0, tm = scalar_tensor(0.11)[0], scalar_tensor(0.1)[0], scalar_tensor(0.09)[0]
    w2 = _window2(16, 64, True)
    noise_l = 0.42**2 * 4 * np.pi / 3072
    drop = lowrank.dropped_information(((tp.ee - tm.ee) / 0.02, (tp.bb - tm.bb) / 0.02), (t0.ee, t0.bb), w2, noise_l, 64)
    le, lb = lowrank.information_l_cuts(drop, 64, 0.25 * 4546)
    one = lowrank.default_l_cut(4546, 64)
    assert le > one > lb and lowrank.mode_count(le, lb) < lowrank.mode_count(one)
    assert drop[0][le] + drop[1][lb] < 0.25 * (drop[0][one] + drop[1][one])


def test_woodbury_forms_equal_dense_cholesky_of_the_same_matrix(geometry):
    """No truncation involved: F + Y D Y^T by Woodbury vs Cholesky of the assembled matrix."""
    mask, pix, geo = geometry
    rng = np.random.default_rng(1)
    l_cut = 9
    basis = lowrank.harmonic_basis(NSIDE, pix, l_cut)
    n = 2 * pix.size
    x = rng.standard_normal((n, 40))
    s, t = scalar_tensor(0.1)
    fixed = geo.covariance(lowrank._truncate(s.ee, l_cut, True), lowrank._truncate(s.bb, l_cut, True))
    fixed += x @ x.T * 1e-3 + 0.05 * np.eye(n)  # a non-diagonal N
    d_list = [rng.uniform(0, 0.05, basis.k) for _ in range(3)] + [np.zeros(basis.k)]
    data = rng.standard_normal((n, 2))
    lnl, quad = lowrank.low_rank_tau(fixed.copy(), basis, d_list, data, lambda w, k: FgbiasError(w))
    for i, d in enumerate(d_list):
        full = fixed + (basis.y * d) @ basis.y.T
        for j in range(2):
            assert abs(lnl[j, i] - _dense_lnl(full, data[:, j])) < 1e-8
    # r: F + r Y C_t Y^T through the k x k eigendecomposition, negative r included
    ct = basis.variances(t.ee, t.bb, _window2(NSIDE, geo.lmax, True))
    fac = lowrank.low_rank_r_factor(fixed.copy(), basis, ct, 0.1, 0.0, lambda w, k: FgbiasError(w))
    y2 = fac.squared_projections(data)
    rs = np.array([0.5 * fac.r_min, 0.0, 0.07, 0.4, 2.0])
    got = fac.lnl(rs, y2)[0]
    for a, r in enumerate(rs):
        full = fixed + r * (basis.y * ct) @ basis.y.T
        for j in range(2):
            assert abs(got[j, a] - _dense_lnl(full, data[:, j])) < 1e-8
    assert np.all(np.isinf(fac.lnl(np.array([1.01 * fac.r_min]), y2)[0]))


def _three_sigma(curve_lnl: np.ndarray) -> np.ndarray:
    """Grid points of the posterior's 3-sigma range: ln L within 4.5 of the maximum."""
    return curve_lnl >= np.max(curve_lnl) - 4.5


@pytest.mark.parametrize("sigma", SIGMAS)
@pytest.mark.parametrize("r_true", [0.0, 0.1])
def test_default_r_likelihood_matches_dense_within_the_issue_bounds(geometry, sigma, r_true):
    mask = geometry[0]
    maps = white_noise_ensemble(NSIDE, r_true, sigma, 2, seed=11)
    cov = diagonal_cov(NSIDE, sigma)
    fast = PixelLikelihood(maps[0], cov, mask)
    dense = PixelLikelihood(maps[0], cov, mask, dense=True)
    for cf, cd in zip(fast.r_curves(maps), dense.r_curves(maps)):
        assert cd.timing["method"] == "dense"
        if sigma == SIGMAS[0]:  # the study's noise: the low-rank form passes its checks
            assert cf.timing["method"] == "low-rank" and cf.timing["l_cut"] < fast.geometry.lmax
        # (on the quiet map the residual may fail its checks: then the dense forms are used)
        v = cd.values[_three_sigma(cd.lnl) & (cd.values >= 0)]
        err = np.max(np.abs(cf.exact(v) - cd.exact(v)))
        assert err <= 0.01, err
        sf, sd = cf.summary(), cd.summary()
        assert abs(sf["sigma"] / sd["sigma"] - 1) <= 0.01
        assert abs(sf["mean"] - sd["mean"]) <= 0.01 * sd["sigma"]
        if cf.timing["method"] == "dense":
            assert np.array_equal(cf.lnl, cd.lnl)
            continue
        assert cf.timing["check_dlnl"] <= lowrank.R_CHECK_FRACTION * lowrank.DLNL_TOLERANCE
        # exact (to round-off) at the fiducial r and at the nodes of the residual polynomial
        nodes = np.array(cf.timing["exact_at"])
        assert np.max(np.abs(cf.exact(nodes) - cd.exact(nodes))) < 1e-7


@pytest.mark.parametrize("sigma", SIGMAS)
@pytest.mark.parametrize("tau_true", [0.1, 0.13])
def test_default_tau_likelihood_matches_dense_within_the_issue_bounds(geometry, sigma, tau_true):
    mask = geometry[0]
    maps = white_noise_ensemble(NSIDE, 0.1, sigma, 2, seed=12, tau=tau_true)
    cov = diagonal_cov(NSIDE, sigma)
    fast = PixelLikelihood(maps[0], cov, mask)
    dense = PixelLikelihood(maps[0], cov, mask, dense=True)
    for k, (cf, cd) in enumerate(zip(fast.tau_curves(maps, r=0.1), dense.tau_curves(maps, r=0.1))):
        assert cd.timing["method"] == "dense"
        if sigma == SIGMAS[0]:  # the study's noise: the low-rank form passes its checks
            assert cf.timing["method"] == "low-rank"
            assert cf.timing["modes"] == lowrank.mode_count(cf.timing["l_cut"], cf.timing["l_cut_b"])
        if cf.timing["method"] == "dense":  # the residual failed its checks: the dense form
            assert np.array_equal(cf.lnl, cd.lnl)
            continue
        assert cf.timing["check_dlnl"] <= lowrank.CHECK_FRACTION * lowrank.DLNL_TOLERANCE
        # the two grids are refined each about its own posterior (issue 21): the low-rank curve
        # (its spline) at the dense curve's points of the 3-sigma range
        inside = _three_sigma(cd.lnl)
        assert inside.sum() >= 100
        assert np.max(np.abs(cf._interpolant()(cd.values[inside]) - cd.lnl[inside])) <= 0.01
        sf, sd = cf.summary(), cd.summary()
        assert sf["grid"]["points_per_sigma"] >= 30 and sd["grid"]["points_per_sigma"] >= 30
        assert abs(sf["sigma"] / sd["sigma"] - 1) <= 0.01
        assert abs(sf["mean"] - sd["mean"]) <= 0.01 * sd["sigma"]
        # exact (to round-off) at the fiducial tau and the residual's nodes, which are grid points
        at = np.isin(np.round(cf.values, 12), np.round(cf.timing["exact_at"], 12))
        assert at.sum() == len(cf.timing["exact_at"]) >= 4
        exact, quad = np.array([[v[0] for v in dense.log_likelihood(0.1, t, maps[k:k + 1])] for t in cf.values[at]]).T
        assert np.max(np.abs(cf.lnl[at] - exact)) < 1e-7
        # the quadratic form (chi2) is corrected alike
        assert np.max(np.abs(cf.quad[at] - quad)) < 1e-6


def test_surface_uses_the_corrected_low_rank_r(geometry):
    mask = geometry[0]
    m = white_noise_ensemble(NSIDE, 0.1, 0.42, 1, seed=13)[0]
    cov = diagonal_cov(NSIDE, 0.42)
    fast = PixelLikelihood(m, cov, mask)
    dense = PixelLikelihood(m, cov, mask, dense=True)
    r = np.linspace(0, 0.6, 61)
    taus = np.array([0.095, 0.1, 0.105])
    a = fast.r_tau_surface(r_grid=r, tau_grid=taus).lnl
    b = dense.r_tau_surface(r_grid=r, tau_grid=taus).lnl
    inside = b >= b.max() - 4.5
    assert np.max(np.abs(a - b)[inside]) <= 0.01


def test_small_problems_use_the_dense_forms():
    # Nside 4: the modes of l <= MIN_L_CUT outnumber a quarter of the pixels' values
    mask = p06like_mask(4)
    m = white_noise_ensemble(4, 0.1, 0.1, 1, seed=3)[0]
    lik = PixelLikelihood(m, diagonal_cov(4, 0.1), mask)
    assert lik.r_curve().timing["method"] == "dense"
    assert lik.tau_curve().timing["method"] == "dense"
    assert lowrank.default_l_cut(lik.n, lik.geometry.lmax) == lik.geometry.lmax


def test_residual_polynomial_and_its_checked_fit():
    res = lowrank.PolynomialResidual.fit(0.1, (0.05, 0.2, 0.3), np.array([[1.0, -2.0, 0.5], [0.0, 0.0, 3.0]]))
    got = res(np.array([0.1, 0.05, 0.2, 0.3]))
    assert np.allclose(got[:, 0], 0) and np.allclose(got[0, 1:], [1.0, -2.0, 0.5]) and np.allclose(got[1, 1:], [0, 0, 3])
    free = lowrank.PolynomialResidual.fit(0.1, (0.05, 0.2), np.array([[1.0, 3.0]]), anchored=False)
    assert np.allclose(free(np.array([0.05, 0.2]))[0], [1.0, 3.0])
    # a cubic residual: found (three nodes and the anchor), checked by the next node
    calls = []

    def cubic(x):
        calls.append(x)
        v = 2.0 * (x - 0.1) - 30.0 * (x - 0.1) ** 2 + 50.0 * (x - 0.1) ** 3
        return np.array([[v, -2 * v]])

    fit = lowrank.fit_residual(0.1, 0.0, 0.3, cubic)
    assert fit.converged and len(fit.nodes) == 4 and fit.check_error < 1e-10
    xs = np.linspace(0, 0.3, 7)
    assert np.allclose(fit.lnl(xs)[0], [cubic(x)[0, 0] for x in xs]) and np.allclose(fit.quad(xs)[0], -2 * fit.lnl(xs)[0])
    # a range that starts next to the anchor: the node at its lower end would duplicate the
    # anchor (and ill-condition the fit), so it is skipped
    calls.clear()
    fit = lowrank.fit_residual(0.1, 0.101, 0.4, cubic)
    assert fit.converged and all(abs(x - 0.1) > lowrank.MERGE_FRACTION * 0.299 for x in calls)
    assert np.allclose(fit.lnl(np.linspace(0.101, 0.4, 9))[0], [cubic(x)[0, 0] for x in np.linspace(0.101, 0.4, 9)])
    # a residual no polynomial of the nodes predicts is reported as not converged
    fit = lowrank.fit_residual(0.1, 0.0, 0.3, lambda x: np.array([[np.sin(400 * x), 0.0]]))
    assert not fit.converged


def test_the_check_covers_the_whole_range_and_the_continuation_is_linear():
    # anchor x0 = 0.32 on [0, 1]; nodes come at 0.5, 0, 1, then 0.25, near the anchor (not within
    # MERGE_FRACTION of it, which would skip it), where
    # the node polynomial is 10x smaller than its maximum on the range.  The polynomial through
    # the anchor and the first three nodes predicts this quintic residual at 0.25 within the
    # check, while the polynomial through all five points is off by 0.036 elsewhere: a one-point
    # check stopped there (the Nside-16 r likelihood was off by 0.005 that way)
    def quintic(x):
        return (x - 0.32) * x * (x - 0.5) * (x - 0.9) * (x - 0.7)

    def interpolant(nodes):
        return np.polyfit(nodes, [amp * quintic(x) for x in nodes], len(nodes) - 1)

    xs = np.linspace(0.0, 1.0, 201)
    amp = 1.0
    four = interpolant([0.32, 0.5, 0.0, 1.0])
    amp = 0.002 / abs(np.polyval(four, 0.25) - quintic(0.25))
    one_point = abs(np.polyval(interpolant([0.32, 0.5, 0.0, 1.0]), 0.25) - amp * quintic(0.25))
    wrong = np.max(np.abs(np.polyval(interpolant([0.32, 0.5, 0.0, 1.0, 0.25]), xs) - amp * quintic(xs)))
    limit = lowrank.CHECK_FRACTION * lowrank.DLNL_TOLERANCE
    assert abs(0.25 - 0.32) > lowrank.MERGE_FRACTION
    assert one_point < limit < wrong

    fit = lowrank.fit_residual(0.32, 0.0, 1.0, lambda x: np.array([[amp * quintic(x), 0.0]]))
    assert fit.converged and len(fit.nodes) > 4
    assert np.max(np.abs(fit.lnl(xs)[0] - amp * quintic(xs))) < 1e-9
    # beyond the outermost nodes the residual continues with the edge's value and slope
    quad = lowrank.fit_residual(0.0, 0.0, 0.2, lambda x: np.array([[3 * x - 4 * x**2, 0.0]]))
    assert quad.converged
    edge = 3 * 0.2 - 4 * 0.04
    slope = 3 - 8 * 0.2
    assert np.allclose(quad.lnl(np.array([0.2, 0.5]))[0], [edge, edge + slope * 0.3])


def test_fit_range_covers_the_skewed_likelihood_region():
    # a skewed r likelihood: its ln L >= max - 4.5 region reaches beyond mean + 3.5 sigma
    r = np.linspace(0.0, 1.0, 2001)
    lnl = -0.5 * ((np.sqrt(r) - np.sqrt(0.09)) / 0.06) ** 2
    lo, hi = lowrank.fit_range(r, lnl)
    mean, sd = lowrank.moments(r, lnl)
    assert hi > mean + lowrank.RANGE_SIGMA * sd
    inside = r[lnl >= lnl.max() - 4.5]
    assert lo <= inside.min() and hi >= inside.max()


def test_nside16_bench_map_within_the_issue_bounds():
    # the benchmark's problem (Nside 16, the 74% mask, n = 4546): the bound of the issue holds on
    # the likelihood's whole 3-sigma region, which at input r = 0.1 reaches past mean + 3.5 sigma
    from fgbias.likelihood.bench import _errors, _problem

    m, cov, mask = _problem(16)
    fast = PixelLikelihood(m, cov, mask).r_curve(tau=0.1)
    dense = PixelLikelihood(m, cov, mask, dense=True).r_curve(tau=0.1)
    assert fast.timing["method"] == "low-rank"
    err = _errors(fast, dense)
    assert err["max_abs_dlnl_3sigma"] <= lowrank.DLNL_TOLERANCE, err
    assert abs(err["sigma_rel_change"]) <= 0.01 and abs(err["mean_shift_sigma"]) <= 0.01, err


def test_likelihoods_print_nothing_off_a_terminal(geometry, capsys):
    # the progress bars (fgbias.progress) appear only when stderr is a terminal
    m = white_noise_ensemble(NSIDE, 0.1, 0.42, 1, seed=3)[0]
    lik = PixelLikelihood(m, diagonal_cov(NSIDE, 0.42), geometry[0])
    lik.tau_curve(r=0.1)
    lik.r_curve()
    out = capsys.readouterr()
    assert out.err == "" and out.out == ""


def test_large_cholesky_runs_on_one_blas_thread(monkeypatch):
    """Above SINGLE_THREAD_CHOLESKY_N the factor is taken on one BLAS thread (scipy's bundled
    OpenBLAS segfaults in multithreaded dpotrf at n = 18,200): same factor, thread count restored."""
    from threadpoolctl import threadpool_info

    from fgbias.errors import FgbiasError
    from fgbias.likelihood import lowrank

    rng = np.random.default_rng(3)
    x = rng.standard_normal((60, 60))
    a = x @ x.T + 60 * np.eye(60)
    ref = np.linalg.cholesky(a)
    before = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
    monkeypatch.setattr(lowrank, "SINGLE_THREAD_CHOLESKY_N", 10)
    got = lowrank._cholesky(a.copy(), "test", lambda what, n: FgbiasError(what))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
    assert [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"] == before


def test_large_maps_share_one_workspace_for_the_factor_and_the_nodes(geometry, monkeypatch):
    """Above SHARED_WORKSPACE_N (Nside 32) the r factor's Cholesky and the dense nodes share the
    n x n workspace: the same curve, one matrix fewer, and a later call rebuilds the factor."""
    from fgbias.likelihood import pixlike

    mask = geometry[0]
    m = white_noise_ensemble(NSIDE, 0.1, SIGMAS[0], 1, seed=31)[0]
    cov = diagonal_cov(NSIDE, SIGMAS[0])
    own = PixelLikelihood(m, cov, mask).r_curve()
    assert own.timing["method"] == "low-rank"
    monkeypatch.setattr(pixlike, "SHARED_WORKSPACE_N", 0)
    lik = PixelLikelihood(m, cov, mask)
    shared = lik.r_curve()
    assert not lik._rfactors  # dropped before its L was overwritten
    again = lik.r_curve()
    # the tau likelihood takes the workspace too: a factor cached in it is not used afterwards
    lik.r_factor(0.1)
    lik.tau_curve(r=0.1)
    assert not lik._rfactors
    third = lik.r_curve()
    for c in (shared, again, third):
        assert c.timing["method"] == "low-rank"
        assert np.array_equal(c.lnl, own.lnl)
        assert np.array_equal(c.exact(own.values), own.exact(own.values))


def test_quick_benchmark_runs_both_paths_side_by_side():
    # `fgbias bench --quick --only likelihood`: low-rank and dense on one map, their ratio, the
    # repeat on a new instance, and the errors against the dense path within the issue's bounds
    from fgbias.likelihood.bench import run

    out = run(quick=True)
    assert out["n"] == 1136
    for what in ("r", "tau"):
        assert out[f"{what}_curve_s"] > 0 and out[f"{what}_curve_again_s"] > 0 and out["dense"][f"{what}_curve_s"] > 0
        assert out[f"{what}_ratio"] == pytest.approx(out["dense"][f"{what}_curve_s"] / out[f"{what}_curve_s"])
        err = out[f"{what}_error"]
        assert err["max_abs_dlnl_3sigma"] <= lowrank.DLNL_TOLERANCE and abs(err["sigma_rel_change"]) <= 0.01
    assert out["r_points"] >= 1000 and out["tau_points"] >= 35
    assert out["r_points_per_sigma"] >= 30 and out["tau_points_per_sigma"] >= 30


def test_basis_cache_is_bounded_in_bytes(geometry, monkeypatch):
    """Large bases (0.6 GB each at Nside 32, where r and tau use different cuts) are not kept
    two at a time; small ones are."""
    _, pix, _ = geometry
    lowrank.clear_basis_cache()
    a = lowrank.harmonic_basis(NSIDE, pix, 10)
    b = lowrank.harmonic_basis(NSIDE, pix, 11, 10)
    assert lowrank.harmonic_basis(NSIDE, pix, 10) is a and lowrank.harmonic_basis(NSIDE, pix, 11, 10) is b
    monkeypatch.setattr(lowrank, "_CACHE_BYTES", 1.5 * b.y.nbytes)
    c = lowrank.harmonic_basis(NSIDE, pix, 11)
    assert len(lowrank._CACHE) == 1 and lowrank.harmonic_basis(NSIDE, pix, 11) is c
    lowrank.clear_basis_cache()
