"""PixelLikelihood: the dense exact paths against brute-force Cholesky, numerics and input checks."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from fgbias.errors import FgbiasError, MapError
from fgbias.likelihood import PixelLikelihood, signal_covariance
from fgbias.products import CMBCovariance
from fgbias.sky.mask import p06like_mask
from fgbias.spectra import scalar_tensor, tau_grid

from .helpers import diagonal_cov, white_noise_ensemble

NSIDE = 8
SIGMA = 0.1  # uK per Q/U pixel


@pytest.fixture(scope="module")
def setup():
    mask = p06like_mask(NSIDE)
    maps = white_noise_ensemble(NSIDE, 0.1, SIGMA, 3, seed=7)
    # the dense forms, exact to round-off (the low-rank default is tested against them in
    # test_lowrank.py)
    lik = PixelLikelihood(maps[0], diagonal_cov(NSIDE, SIGMA), mask, dense=True)
    return lik, maps, mask


def _reference_lnl(m, cov_dense, mask, r, tau):
    """ln L straight from the definition, with numpy's slogdet and solve (no shared code path
    beyond the signal covariance, which is tested on its own)."""
    pix = np.flatnonzero(mask)
    s, t = scalar_tensor(tau)
    c = signal_covariance(NSIDE, pix, s.ee + r * t.ee, s.bb + r * t.bb) + cov_dense
    d = np.concatenate([m[0, pix], m[1, pix]])
    sign, logdet = np.linalg.slogdet(c)
    assert sign > 0
    return -0.5 * (d @ np.linalg.solve(c, d) + logdet + d.size * np.log(2 * np.pi))


def test_fast_r_path_matches_brute_force(setup):
    lik, maps, mask = setup
    curve = lik.r_curve(tau=0.1)
    rs = np.array([-0.002, 0.0, 0.01, 0.03, 0.07, 0.1, 0.15, 0.2, 0.35, 0.5])
    fast = curve.exact(rs)
    brute = np.array([lik.log_likelihood(r, 0.1)[0][0] for r in rs])
    # issue tolerance 1e-6 on |Delta ln L| (we see ~1e-10: both are exact to round-off)
    assert np.max(np.abs(fast - brute)) < 1e-6
    # and the grid values themselves are the exact function
    assert np.allclose(curve.lnl, curve.exact(curve.values), rtol=0, atol=1e-9)
    # an independent evaluation (numpy slogdet/solve) at two r values
    dense = lik.noise
    for r in (0.0, 0.2):
        assert abs(_reference_lnl(maps[0], dense, mask, r, 0.1) - curve.exact(np.array([r]))[0]) < 1e-6


def test_r_grid_defaults_and_negative_side(setup):
    lik, _, _ = setup
    curve = lik.r_curve()
    pos = curve.values[curve.values >= 0]
    assert pos.size >= 1000 and pos[0] == 0.0 and pos[-1] >= 0.5
    neg = curve.values[curve.values < 0]
    fac = lik.r_factor(0.1)
    assert neg.size >= 50 and neg[0] > fac.r_min  # S + N positive definite on the whole grid
    # the positive-definiteness edge is where it should be: Cholesky fails just below it
    with pytest.raises(FgbiasError, match="not positive definite"):
        lik.log_likelihood(fac.r_min * 1.01, 0.1)
    lik.log_likelihood(fac.r_min * 0.99, 0.1)
    post = curve.posterior()
    assert np.all(post[curve.values < 0] == 0)
    assert abs(np.trapezoid(post, curve.values) - 1) < 1e-3


def test_r_grid_is_extended_until_the_posterior_is_contained():
    # a map with far more B power than r = 0.5 gives: the default grid must grow
    mask = p06like_mask(4)
    m = white_noise_ensemble(4, 3.0, 0.05, 1, seed=9)[0]
    lik = PixelLikelihood(m, diagonal_cov(4, 0.05), mask)
    curve = lik.r_curve()
    s = curve.summary()
    assert curve.values[-1] > 0.5 and s["contained"]
    assert s["mean"] > 0.5
    with pytest.raises(FgbiasError, match="not contained"):
        lik.r_curve(np.linspace(0, 0.5, 200))


def test_r_curves_share_the_factorization(setup):
    lik, maps, _ = setup
    many = lik.r_curves(maps[1:], tau=0.1)
    one = PixelLikelihood(maps[2], diagonal_cov(NSIDE, SIGMA), p06like_mask(NSIDE), dense=True).r_curve(many[1].values)
    # round-off of ln L (1e-8 near its peak, ~650) scales with |ln L|: at the grid's lowest r, next
    # to where S + N stops being positive definite, ln L = -5e4 and the two differ by 1e-9
    assert np.allclose(many[1].lnl, one.lnl, rtol=1e-12, atol=1e-8)
    assert many[0].timing["setup_reused"]


def test_tau_curve_matches_brute_force(setup):
    lik, maps, _ = setup
    taus = tau_grid()[10:20]
    curve = lik.tau_curve(r=0.1)
    # the shipped values and a block about the posterior (issue 21)
    assert curve.values.size > 35 and np.all(np.isin(np.round(tau_grid(), 9), np.round(curve.values, 9)))
    assert curve.summary()["grid"]["points_per_sigma"] >= 30
    for tau in taus[::3]:
        k = int(np.argmin(np.abs(curve.values - tau)))
        assert abs(curve.lnl[k] - lik.log_likelihood(0.1, tau)[0][0]) < 1e-8
    s = curve.summary()
    assert 0.03 < s["mean"] < 0.2 and s["contained"]


def test_surface_matches_the_one_dimensional_curves(setup):
    lik, _, _ = setup
    taus = tau_grid()[13:16]
    surf = lik.r_tau_surface(r_grid=np.linspace(0, 0.4, 81), tau_grid=taus)
    rc = lik.r_curve(tau=0.1)
    tc = lik.tau_curve(r=0.1)
    i = int(np.argmin(np.abs(taus - 0.1)))
    assert np.allclose(surf.lnl[i], rc.exact(surf.r), atol=1e-8)
    j = int(np.argmin(np.abs(surf.r - 0.1)))
    for a, tau in enumerate(taus):
        k = int(np.argmin(np.abs(tc.values - tau)))
        assert abs(surf.lnl[a, j] - tc.lnl[k]) < 1e-7
    s = surf.summary()
    assert -1 <= s["correlation"] <= 1


def test_non_diagonal_covariances_match_brute_force():
    # pixel2x2 (Q-U coupled per pixel) and patch (dense blocks) covariances of the separation
    nside = 4
    npix = 12 * nside**2
    rng = np.random.default_rng(3)
    mask = p06like_mask(nside)
    var = rng.uniform(0.005, 0.02, (2, npix))
    qu = 0.5 * np.sqrt(var[0] * var[1]) * rng.uniform(-1, 1, npix)
    c2 = CMBCovariance("pixel2x2", var, qu_covariance=qu)
    idx = np.arange(0, 40)
    x = rng.standard_normal((40, 40)) * 0.01
    block = x @ x.T + 0.01 * np.eye(40)
    rest = np.arange(40, 2 * npix)
    cp = CMBCovariance("patch", var, blocks=[(idx, block), (rest, np.diag(np.full(rest.size, 0.01)))])
    m = white_noise_ensemble(nside, 0.1, 0.1, 1, seed=4)[0]
    for cov in (c2, cp):
        lik = PixelLikelihood(m, cov, mask)
        curve = lik.r_curve()
        dense = cov.dense(np.flatnonzero(mask))
        # N is kept as its diagonal and off-diagonal entries, never as a dense n x n matrix
        np.testing.assert_allclose(lik.noise, 0.5 * (dense + dense.T), rtol=0, atol=1e-15)
        for r in (0.0, 0.3):
            ref = _reference_lnl_nside(m, dense, mask, r, 0.1, nside)
            assert abs(curve.exact(np.array([r]))[0] - ref) < 1e-6


def test_covariance_modes_match_brute_force():
    """A covariance with low-rank modes (a spectral parameter fitted per region: N = blocks +
    sum_j v_j v_j^T) against the definition: the modes' outer products added by hand to the
    diagonal, r at three values on the default (low-rank) and the dense path, tau at two."""
    nside = 4
    npix = 12 * nside**2
    rng = np.random.default_rng(11)
    mask = p06like_mask(nside)
    pix = np.flatnonzero(mask)
    var = rng.uniform(0.005, 0.02, (2, npix))
    # three regions' modes, each on its own pixels and of the size of a pixel's noise (as measured)
    modes = np.zeros((3, 2, npix))
    for j, (a, b) in enumerate(((0, 40), (60, 130), (150, npix))):
        modes[j, :, a:b] = 0.1 * rng.standard_normal((2, b - a))
    cov = CMBCovariance("diagonal", var, modes=modes)
    ref_n = np.diag(np.concatenate([var[0, pix], var[1, pix]]))
    for v in modes:
        x = np.concatenate([v[0, pix], v[1, pix]])
        ref_n += np.outer(x, x)
    m = white_noise_ensemble(nside, 0.1, 0.1, 1, seed=5)[0]
    np.testing.assert_allclose(cov.dense(pix), ref_n, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(cov.total_variance()[:, pix].ravel(), np.diag(ref_n), rtol=1e-14)
    for dense in (False, True):
        lik = PixelLikelihood(m, cov, mask, dense=dense)
        np.testing.assert_allclose(lik.noise, ref_n, rtol=1e-14, atol=1e-16)
        curve = lik.r_curve()
        for r in (0.0, 0.05, 0.3):
            assert abs(curve.exact(np.array([r]))[0] - _reference_lnl_nside(m, ref_n, mask, r, 0.1, nside)) < 1e-6
        tc = lik.tau_curve(r=0.05)
        # at two shipped-grid values of tau (the reference reads the shipped spectra there)
        on_grid = [i for i, t in enumerate(tc.values) if np.min(np.abs(tau_grid() - t)) < 1e-9]
        for i in (on_grid[len(on_grid) // 3], on_grid[2 * len(on_grid) // 3]):
            t = float(tau_grid()[np.argmin(np.abs(tau_grid() - tc.values[i]))])
            assert abs(tc.lnl[i] - _reference_lnl_nside(m, ref_n, mask, 0.05, t, nside)) < 1e-6
    # the modes matter: without them ln L differs by far more than the tolerance
    plain = PixelLikelihood(m, CMBCovariance("diagonal", var), mask).r_curve()
    assert abs(plain.exact(np.array([0.05]))[0] - _reference_lnl_nside(m, ref_n, mask, 0.05, 0.1, nside)) > 1.0


def test_covariance_modes_are_checked_and_survive_the_file(tmp_path):
    from fgbias.products import read_covariance, write_covariance

    npix = 192
    var = np.full((2, npix), 0.01)
    modes = np.random.default_rng(2).standard_normal((2, 2, npix))
    path = tmp_path / "cov.h5"
    write_covariance(path, CMBCovariance("diagonal", var, modes=modes))
    back = read_covariance(path)
    assert back.n_modes == 2 and np.array_equal(back.modes, modes)
    write_covariance(path, CMBCovariance("diagonal", var))
    assert read_covariance(path).modes is None and read_covariance(path).n_modes == 0
    with pytest.raises(MapError, match="modes must be finite"):
        CMBCovariance("diagonal", var, modes=modes[:, :, :10])
    bad = modes.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(MapError, match="modes must be finite"):
        CMBCovariance("diagonal", var, modes=bad)


def _reference_lnl_nside(m, cov_dense, mask, r, tau, nside):
    pix = np.flatnonzero(mask)
    s, t = scalar_tensor(tau)
    c = signal_covariance(nside, pix, s.ee + r * t.ee, s.bb + r * t.bb) + cov_dense
    d = np.concatenate([m[0, pix], m[1, pix]])
    cf = sla.cho_factor(c)
    return -0.5 * (d @ sla.cho_solve(cf, d) + 2 * np.sum(np.log(np.diag(cf[0]))) + d.size * np.log(2 * np.pi))


def test_singular_covariance_is_reported_and_regularization_is_white_noise():
    # no noise and lmax = 8 at Nside 4: S has rank 2 (9^2 - 4) = 154 < n = 384, so S + N is
    # singular and Cholesky must fail loudly, pointing to the regularization
    nside = 4
    npix = 12 * nside**2
    mask = np.ones(npix, bool)
    m = white_noise_ensemble(nside, 0.0, 0.0, 1, seed=5)[0]
    zero = CMBCovariance("diagonal", np.zeros((2, npix)))
    lik = PixelLikelihood(m, zero, mask, lmax=8)
    with pytest.raises(FgbiasError, match="not positive definite.*regularization"):
        lik.r_curve()
    with pytest.raises(FgbiasError, match="not positive definite"):
        lik.tau_curve()
    reg = 1e-4
    a = PixelLikelihood(m, zero, mask, lmax=8, regularization=reg).log_likelihood(0.0, 0.1)[0]
    b = PixelLikelihood(m, CMBCovariance("diagonal", np.full((2, npix), reg)), mask, lmax=8).log_likelihood(0.0, 0.1)[0]
    assert np.allclose(a, b, rtol=0, atol=1e-10)


def test_chi2_of_the_data_model(setup):
    lik, maps, _ = setup
    c = lik.chi2(0.1, 0.1, maps)
    # three realizations: each within 4 sigma of 1, sigma = sqrt(2/n)
    assert np.all(np.abs(c - 1) < 4 * np.sqrt(2 / lik.n))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda m, c, k: (m[:, :-1], c, k), "pixels"),
        (lambda m, c, k: (m, c, k[: 12 * 4**2]), "mask has 768 pixels \\(Nside 8\\)|mask has 192 pixels"),
        (lambda m, c, k: (m, CMBCovariance("diagonal", np.ones((2, 12 * 4**2))), k), "covariance is for Nside 4"),
        (lambda m, c, k: (np.where(np.arange(m.size).reshape(m.shape) == 7, np.nan, m), c, k), "non-finite.*index \\(0, 7\\)"),
        (lambda m, c, k: (m[:1], c, k), "shape \\(2, npix\\)"),
        (lambda m, c, k: (m, CMBCovariance("diagonal", -np.ones((2, m.shape[1]))), k), "negative variance"),
    ],
)
def test_bad_input(make, match):
    nside = 8
    m = np.zeros((2, 12 * nside**2))
    c = diagonal_cov(nside, 0.1)
    k = p06like_mask(nside)
    with pytest.raises((FgbiasError, MapError), match=match) as info:
        PixelLikelihood(*make(m, c, k))
    assert "\n" not in str(info.value)


def test_asymmetric_or_misshapen_patch_covariance():
    nside = 4
    npix = 12 * nside**2
    m = np.zeros((2, npix))
    k = np.ones(npix, bool)
    idx = np.arange(2 * npix)
    mat = np.eye(idx.size) * 0.01
    mat[3, 5] = 0.001  # not mirrored
    with pytest.raises(MapError, match="not symmetric: N\\[3,5\\]"):
        PixelLikelihood(m, CMBCovariance("patch", np.ones((2, npix)), blocks=[(idx, mat)]), k)
    with pytest.raises(MapError, match="block 0 has shape \\(10, 10\\)"):
        PixelLikelihood(m, CMBCovariance("patch", np.ones((2, npix)), blocks=[(idx, np.eye(10))]), k)


def test_tau_off_the_grid_and_bad_grids(setup):
    lik, _, _ = setup
    # between the shipped values the spectra are interpolated (issue 21), beyond them refused
    assert lik.r_curve(tau=0.1234).fixed["tau"] == 0.1234
    with pytest.raises(FgbiasError, match="tau=0.25 is outside the range of the shipped spectra"):
        lik.tau_curve([0.1, 0.25, 0.3])
    with pytest.raises(FgbiasError, match="tau=0.01 is outside the range"):
        lik.r_curve(tau=0.01)
    with pytest.raises(FgbiasError, match="not contained"):
        lik.tau_curve(tau_grid()[:5], r=0.1)  # 0.03..0.05 excludes the input tau = 0.1
    with pytest.raises(FgbiasError, match="not positive definite"):
        lik.r_curve(np.linspace(-1.0, 0.5, 100))
    with pytest.raises(FgbiasError, match="fixed r"):
        lik.tau_curve(r=-0.1)
