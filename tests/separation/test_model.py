"""Building blocks: mixing matrix, priors, patch geometry, batched linear algebra, grid sampling."""

from __future__ import annotations

import healpy as hp
import numpy as np
import pytest
from scipy import stats

from fgbias import sed
from fgbias.config import ModelConfig, get_case
from fgbias.seeds import stream
from fgbias.separation import grid as G
from fgbias.separation import linalg
from fgbias.separation.model import build_model, make_geometry
from fgbias.separation.synthetic import synthetic_sky
from fgbias.units import cmb_to_rj


@pytest.fixture(scope="module")
def obs():
    return synthetic_sky(2, seed=51).observation


def test_mixing_matrix_equals_sed_functions(obs):
    nu = obs.freqs_ghz
    m = ModelConfig(synchrotron={"sed": "curved_power_law", "beta": {"mean": -3.0, "sigma": 0.3},
                                 "curvature": -0.1},
                    dust={"sed": "mbb", "beta": {"mean": 1.5, "sigma": 0.5}, "temperature_k": 17.0},
                    freefree={"beta": -2.14}, spinning_dust={"nu_peak_ghz": 25.0})
    sm, _ = build_model(m, obs)
    theta = np.array([[-3.2, 1.7], [-2.8, 1.2]])
    A = sm.mixing_matrix(theta)
    for g, (bs, bd) in enumerate(theta):
        np.testing.assert_allclose(A[g, :, 0], cmb_to_rj(nu), rtol=1e-14)
        np.testing.assert_allclose(A[g, :, 1], sed.curved_power_law(nu, 30.0, bs, -0.1), rtol=1e-13)
        np.testing.assert_allclose(A[g, :, 2], sed.modified_blackbody(nu, 353.0, bd, 17.0), rtol=1e-13)
        np.testing.assert_allclose(A[g, :, 3], sed.free_free(nu, 30.0, -2.14), rtol=1e-13)
        np.testing.assert_allclose(A[g, :, 4], sed.spinning_dust(nu, 30.0, 25.0), rtol=1e-13)
    # the exp-form power law used for speed
    sm1, _ = build_model(ModelConfig(), obs)
    A1 = sm1.mixing_matrix(theta)
    np.testing.assert_allclose(A1[:, :, 1], sed.power_law(nu[None], 30.0, theta[:, :1]), rtol=1e-13)
    np.testing.assert_allclose(A1[:, :, 2], sed.power_law(nu[None], 353.0, theta[:, 1:]), rtol=1e-13)
    # a free spinning-dust peak: sed.spinning_dust broadcast over peaks equals it peak by peak
    peaks = np.array([18.0, 30.0, 41.5])
    grid = sed.spinning_dust(nu[None, :], 30.0, peaks[:, None])
    for k, peak in enumerate(peaks):
        np.testing.assert_allclose(grid[k], sed.spinning_dust(nu, 30.0, float(peak)), rtol=1e-12)


@pytest.mark.parametrize("nside,nside_beta", [(4, 4), (4, 2), (8, 1)])
@pytest.mark.parametrize("qu_common", [False, True])
def test_geometry(nside, nside_beta, qu_common):
    geom = make_geometry(nside, nside_beta, qu_common)
    npix = 12 * nside**2
    theta, phi = hp.pix2ang(nside, np.arange(npix))
    parent = hp.ang2pix(nside_beta, theta, phi)  # from the pixel centres, independently
    np.testing.assert_array_equal(geom.patch_of_pixel, parent)
    # every element of the CMB vector belongs to exactly one unit
    flat = np.sort(geom.elem_index.ravel())
    np.testing.assert_array_equal(flat, np.arange(2 * npix))
    assert geom.n_units == 12 * nside_beta**2 * (1 if qu_common else 2)
    assert geom.cov_kind == ("patch" if nside_beta < nside else ("pixel2x2" if qu_common else "diagonal"))
    vals = np.arange(geom.n_units, dtype=float)
    m = geom.unit_map(vals)
    if qu_common:
        np.testing.assert_array_equal(m, vals[parent])
    else:
        np.testing.assert_array_equal(m[1], vals[parent + 12 * nside_beta**2])


def test_log_prior_is_normalized(obs):
    """The truncated Gaussian prior integrates to 1 over its (clipped) support (scipy dblquad)."""
    from scipy.integrate import dblquad

    sm, _ = build_model(get_case("F").model, obs)
    (lo0, hi0), (lo1, hi1) = sm.support
    val = dblquad(lambda y, x: np.exp(sm.log_prior(np.array([x, y]))), lo0, hi0, lo1, hi1, epsabs=0, epsrel=1e-11)[0]
    assert abs(val - 1) < 1e-9
    assert sm.log_prior(np.array([hi0 + 0.01, 1.0])) == -np.inf


def test_identifiability_clip_of_test_f(obs):
    sm, _ = build_model(get_case("F").model, obs)
    # beta_s -2.5 +- 0.5 and beta_d 1.5 +- 0.5 coincide at -0.5 (4 sigma from both means): the
    # supports stop half a sigma short of it
    np.testing.assert_allclose(sm.support, [[-5.0, -0.75], [-0.25, 4.0]])
    assert sm.notes and "cannot coincide" in sm.notes[0]
    sm1, _ = build_model(get_case("1").model, obs)  # disjoint supports: untouched
    np.testing.assert_allclose(sm1.support, [[-4.5, -1.5], [-1.0, 4.0]])
    assert not sm1.notes


@pytest.mark.parametrize("k,p,pw", [(3, 1, 1), (4, 5, 1), (5, 3, 3)])
def test_conditional_equals_numpy(k, p, pw):
    """The struct-of-arrays Cholesky path vs numpy.linalg on random problems."""
    rng = stream(3, "separation", 0, "linalg-test")
    u, g, c = 4, 6, 9
    cols = [rng.uniform(0.1, 2.0, size=(u, g, c)) for _ in range(k - 1)] + [rng.uniform(0.1, 1.0, size=c)]
    w = rng.uniform(0.5, 3.0, size=(u, pw, c))
    d = rng.normal(size=(u, p, c))
    wT, wdT, dwd, slw = linalg.prepare_data(d, np.broadcast_to(w, (u, p, c)) if pw == p else w)
    cond = linalg.Conditional(cols, wT, wdT, dwd, slw, rank=1)
    z = [rng.normal(size=(u, g, p)) for _ in range(k)]
    draw = cond.draw(z)
    ll = cond.log_like_elements()
    for iu in range(u):
        for ig in range(g):
            A = np.stack([np.broadcast_to(col, (u, g, c))[iu, ig] for col in cols], axis=1)
            for ip in range(p):
                wv = w[iu, ip if pw > 1 else 0]
                M = A.T @ (wv[:, None] * A)
                b = A.T @ (wv * d[iu, ip])
                x = np.linalg.solve(M, b)
                cov = np.linalg.solve(M, np.eye(k))
                # rounding of the mean scales with its posterior sd, not with the mean itself
                # (some means are 0.002 sd here): rtol 1e-11, and 1e-11 sd where it is near 0
                np.testing.assert_allclose(cond.cmb_mean()[iu, ig, ip], x[-1], rtol=1e-11,
                                           atol=1e-11 * np.sqrt(cov[-1, -1]))
                np.testing.assert_allclose(np.broadcast_to(cond.cmb_var(), (u, g, p))[iu, ig, ip], cov[-1, -1], rtol=1e-11)
                chi2 = np.sum(wv * d[iu, ip] ** 2) - b @ x
                ref = (-0.5 * chi2 - 0.5 * np.linalg.slogdet(M)[1] + 0.5 * (k - c) * np.log(2 * np.pi)
                       + 0.5 * np.sum(np.log(wv)))
                np.testing.assert_allclose(ll[iu, ig, ip], ref, rtol=1e-11)
                # a draw is x + L^-T z with L L^T = M: check L^T (draw - x) = z
                L = np.linalg.cholesky(M)
                dv = np.array([draw[j][iu, ig, ip] for j in range(k)]) - x
                np.testing.assert_allclose(L.T @ dv, [z[j][iu, ig, ip] for j in range(k)], rtol=1e-9, atol=1e-10)


def test_tensor_outer_product_path():
    """Columns on disjoint grid axes (the fast outer-product path) == the same on a full grid."""
    rng = stream(4, "separation", 0, "linalg-test")
    u, n0, n1, c, p = 3, 5, 4, 7, 2
    a = rng.uniform(0.1, 2, size=(u, n0, 1, c))
    b = rng.uniform(0.1, 2, size=(u, 1, n1, c))
    f = rng.uniform(0.1, 1, size=c)
    w = rng.uniform(0.5, 2, size=(u, p, c))
    d = rng.normal(size=(u, p, c))
    wT, wdT, dwd, slw = linalg.prepare_data(d, w)
    fast = linalg.Conditional([a, b, f], wT, wdT, dwd, slw, rank=2)
    full = [np.broadcast_to(x, (u, n0, n1, c)).reshape(u, n0 * n1, c) for x in (a, b)] + [f]
    slow = linalg.Conditional(full, wT, wdT, dwd, slw, rank=1)
    # the means' rounding scales with their sd (one mean is 8e-4 sd): 1e-12 sd where they are near 0
    sd = np.sqrt(np.broadcast_to(slow.cmb_var(), slow.cmb_mean().shape))
    np.testing.assert_array_less(np.abs(fast.cmb_mean().reshape(u, -1, p) - slow.cmb_mean()),
                                 1e-12 * (np.abs(slow.cmb_mean()) + sd))
    np.testing.assert_allclose(fast.log_like_elements().reshape(u, -1, p), slow.log_like_elements(), rtol=1e-12)


def test_loglinear_sampler_gaussian():
    """1-D inversion sampling on adaptive-size grids: a Kolmogorov-Smirnov test per width."""
    rng = stream(5, "separation", 0, "grid-test")
    n = 20000
    for h_over_sigma in (0.3, 0.8, 1.2):
        x = np.linspace(-6, 6, int(12 / h_over_sigma) + 1)
        draws = G.sample_loglinear(np.broadcast_to(x, (n, x.size)), np.broadcast_to(-0.5 * x**2, (n, x.size)), rng)
        assert stats.kstest(draws, "norm").pvalue > 1e-3


def test_tensor_sampler_correlated_gaussian():
    """2-D cell sampling: mean and covariance of a correlated Gaussian within MC error."""
    rng = stream(6, "separation", 0, "grid-test")
    rho = 0.6
    ci = np.linalg.inv(np.array([[1, rho], [rho, 1]]))
    lo, hi = np.array([[-6.0, -6.0]]), np.array([[6.0, 6.0]])
    x0, x1 = G.axis_nodes(lo, hi, 21)
    lnp = -0.5 * (ci[0, 0] * x0**2 + 2 * ci[0, 1] * x0 * x1 + ci[1, 1] * x1**2)
    s = G.sample_tensor(np.repeat(lo, 50, 0), np.repeat(hi, 50, 0), np.repeat(lnp, 50, 0), 4000, rng).reshape(-1, 2)
    n = s.shape[0]
    assert np.all(np.abs(s.mean(0)) < 4 / np.sqrt(n))
    cov = np.cov(s.T)
    # standard error of a (co)variance estimate ~ sqrt(2/n) (0.0032 here)
    assert np.all(np.abs(cov - [[1, rho], [rho, 1]]) < 4 * np.sqrt(2 / n))


def test_threshold_box_grows_a_misplaced_box():
    """A posterior cut by the box edge (not a support bound) makes the box grow."""
    sup = np.array([[-10.0, 10.0]])
    lo, hi = np.array([[-1.0]]), np.array([[1.0]])
    x = np.linspace(-1, 1, 11)[None]
    lnp = -0.5 * ((x - 0.9) / 0.3) ** 2  # peak near the upper edge, mass beyond it
    nlo, nhi, grew = G.threshold_box(lnp, lo, hi, 15.0, sup)
    assert grew[0] and nhi[0, 0] > 1.0
    # a box at the support bound does not grow past it
    nlo, nhi, grew = G.threshold_box(lnp, lo, hi, 15.0, np.array([[-1.0, 1.0]]))
    assert not grew[0] and nhi[0, 0] == 1.0
