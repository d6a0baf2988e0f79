"""One sky-wide spectral parameter fitted by its marginal posterior (fgbias.separation.global_fit).

References:
* a brute-force scan of ``ln p(theta) + sum_u ln Z_u(theta)`` on a dense grid, each point an exact
  run written out here, integrated by the trapezoid rule: its maximum, its width and its integral
  (the model's evidence) against the fit's ``theta_hat``, ``sigma_theta`` and evidence offset;
* a Monte-Carlo ensemble of skies: ``theta_hat`` against the simulation's value (its bias bounded
  against its own width; see the test for why not zero) and its scatter against ``sigma_theta``.

The sky is test C's curvature, the model a curved power law pivoted at the sky's 23 GHz so that
the index prior (-3 +- 0.3) is the sky's own (at the 30 GHz pivot it is not, and the curvature
absorbs the difference: docs/future_study.md), Nside 4, Planck channels.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgbias.config import get_case
from fgbias.errors import ConfigError, NumericalError
from fgbias.separation import exact as E
from fgbias.separation.global_fit import fit_global_params, with_value
from fgbias.separation.model import build_model, make_geometry, unit_data
from fgbias.sky.simulate import simulate

NSIDE = 4
TRUE_C = -0.3


def _model():
    m = get_case("Cc").model
    return m.model_copy(update={"synchrotron": m.synchrotron.model_copy(update={"nu0_ghz": 23.0})})


def _sky(k: int):
    return simulate(get_case("Cc"), 0.0, k, nside=NSIDE).observation


def _scan_point(model, obs, theta: float) -> tuple[float, np.ndarray]:
    """ln p(theta) + sum_u ln Z_u(theta), the prior normalized on its support (independent code),
    and the CMB posterior means per unit at theta (U, P), uK_CMB."""
    from scipy.stats import truncnorm

    p = model.synchrotron.curvature
    lo, hi = p.support
    lp = truncnorm.logpdf(theta, (lo - p.mean) / p.sigma, (hi - p.mean) / p.sigma, loc=p.mean, scale=p.sigma)
    sm, o = build_model(with_value(model, ("synchrotron", "curvature"), theta), obs)
    geom = make_geometry(o.nside, None, False)
    post = E.run_exact(sm, E.UnitData.build(*unit_data(o, geom)))
    return float(np.sum(post.log_evidence)) + lp, post.cmb_mean


def _log_post(model, obs, theta: float) -> float:
    return _scan_point(model, obs, theta)[0]


def test_global_fit_against_a_brute_force_scan() -> None:
    """The fit's maximum, width, evidence and CMB mode against a 41-point scan of the marginal
    posterior.  The mode's reference is the scan's own marginalization over theta: the
    posterior-weighted covariance of the CMB means, ``int p(theta|d) (m(theta) - m_bar)(...)^T``
    (trapezoid), whose leading eigenvector and trace the rank-one ``v v^T`` must match."""
    from fgbias.separation.global_fit import fit_global_regions

    model, obs = _model(), _sky(0)
    regions, info = fit_global_regions(model, obs)  # what fit_global_params returns, with the mode
    fixed = regions[0].model
    t, s = info["theta_hat"], info["sigma_theta"]
    assert fixed.synchrotron.curvature == pytest.approx(t, rel=1e-15) and fixed.global_params == []
    grid = t + s * np.linspace(-5, 5, 41)
    scan = [_scan_point(model, obs, x) for x in grid]
    f = np.array([lp for lp, _ in scan])
    w = np.exp(f - f.max())
    # theta's contribution to the CMB's posterior covariance, by brute force over the scan
    means = np.array([m.ravel() for _, m in scan])  # (41, U P)
    tw = np.concatenate([[0.5], np.ones(39), [0.5]]) * np.diff(grid)[0] * w
    tw /= tw.sum()
    dev = (means - tw @ means) * np.sqrt(tw)[:, None]
    u_svd, sv, vt = np.linalg.svd(dev, full_matrices=False)
    mode = regions[0].mode.ravel()
    assert float(np.sum(sv**2)) == pytest.approx(float(mode @ mode), rel=0.03)  # the trace
    assert sv[1] ** 2 < 1e-3 * sv[0] ** 2  # rank one: the map is linear in theta across the posterior
    assert abs(float(vt[0] @ mode)) / np.linalg.norm(mode) > 0.999  # its direction
    z = np.trapezoid(w, grid)
    mean = np.trapezoid(w * grid, grid) / z
    sd = math.sqrt(np.trapezoid(w * (grid - mean) ** 2, grid) / z)
    # the maximum, the width and the evidence integral of the scan
    assert abs(grid[np.argmax(f)] - t) <= 0.25 * s + 1e-12
    assert abs(mean - t) < 0.05 * s
    assert sd == pytest.approx(s, rel=0.03)
    ln_integral = math.log(z) + f.max()
    # the model's evidence: the per-unit sum at theta_hat plus the offset, against the scan
    assert _sum_ln_z(model, obs, t) + info["log_evidence_offset"] == pytest.approx(ln_integral, abs=0.01)
    assert info["log_posterior_max"] == pytest.approx(_log_post(model, obs, t), abs=1e-9 * abs(ln_integral))


def _sum_ln_z(model, obs, theta: float) -> float:
    sm, o = build_model(with_value(model, ("synchrotron", "curvature"), theta), obs)
    geom = make_geometry(o.nside, None, False)
    return float(np.sum(E.run_exact(sm, E.UnitData.build(*unit_data(o, geom))).log_evidence))


@pytest.mark.slow
def test_global_fit_is_nearly_unbiased_and_its_width_is_its_scatter() -> None:
    """16 LiteBIRD skies at Nside 4 (the regime the fit is for: the curvature set by the data).

    Measured: mean -0.2963 +- 0.0018 (SE) against -0.3, scatter 0.0072, mean sigma_theta 0.0070.
    The residual 0.5 sigma_theta is the marginal likelihood's own: the skies have beta_s = -3 in
    every pixel, not beta_s drawn from the model's N(-3, 0.3), so the hierarchical likelihood is
    misspecified at second order (at Planck noise and Nside 4 the offset is -0.016 +- 0.006, 0.7
    sigma_theta, flat or Jeffreys amplitudes alike).  So the test bounds the bias against the fit's
    own width, with the power to see one of a sigma_theta (SE 0.25 sigma_theta), and checks that
    the width is the scatter.  Slow (about 100 s): outside CI; its fast guard is the brute-force
    scan above, which fails on a wrong maximum, width or evidence."""
    from fgbias.study.paper import observed_case

    case = observed_case(get_case("Cc"), ("litebird",))
    n = 16
    fits = [fit_global_params(_model(), simulate(case, 0.0, k, nside=NSIDE).observation)[1] for k in range(n)]
    t = np.array([f["theta_hat"] for f in fits])
    s = np.array([f["sigma_theta"] for f in fits])
    se = t.std(ddof=1) / math.sqrt(n)
    assert se < 0.3 * s.mean()
    assert abs(t.mean() - TRUE_C) < 0.75 * s.mean(), (t.mean(), se, s.mean())
    # the scatter over skies is the fit's own width (chi with n - 1 dof: 0.65-1.35 at ~2.5 sigma)
    assert 0.65 < t.std(ddof=1) / s.mean() < 1.35, (t.std(ddof=1), s.mean())
    # and the width is small against the prior's: the data, not the prior, set the value
    assert s.mean() < 0.05 * 0.5


@pytest.mark.slow
def test_the_mode_is_the_map_error_s_scatter_along_it() -> None:
    """16 LiteBIRD skies at Nside 4: along each sky's mode direction ``u = v/|v|`` the map error
    ``e = m - CMB_in`` scatters by ``sqrt(u^T (C + v v^T) u)`` (the response hand-off with the
    mode), not by ``sqrt(u^T C u)`` (the plug-in's).  There the fitted curvature's uncertainty
    (``|v|^2``) is about 2.6 times the blocks' variance along u, so without the mode the scatter
    would be about 1.9 times its stated size.  The test checks the scatter (ddof 1), not the
    mean: the offset of theta_hat (0.5 sigma_theta, test above) and the per-pixel index
    posteriors leave a coherent residual along u, which is the study's bias, not the
    covariance's.  Slow (about 5 min): outside CI; its fast guards are the scan's mixture and the
    finite-difference test of the regional separation."""
    from fgbias.separation import separate
    from fgbias.study.paper import observed_case

    case = observed_case(get_case("Cc"), ("litebird",))
    z_with, z_plain, ratio = [], [], []
    for k in range(16):
        sky = simulate(case, 0.0, k, nside=NSIDE)
        res = separate(sky.observation, _model(), n_samples=0)
        cov = res.handoff_covariances["response"]
        v = cov.modes[0].ravel()
        u = v / np.linalg.norm(v)
        full = cov.dense()
        blocks = u @ (full - np.outer(v, v)) @ u
        e = float(u @ (res.cmb.mean - sky.cmb).ravel())
        z_with.append(e / math.sqrt(u @ full @ u))
        z_plain.append(e / math.sqrt(blocks))
        ratio.append(float(v @ v) / blocks)
    z_with, z_plain = np.array(z_with), np.array(z_plain)
    assert np.mean(ratio) > 1.5, np.mean(ratio)  # the mode is a large part of the error along u
    # the variance of 16 unit normals (ddof 1): 0.39-1.83 holds 99%
    assert 0.39 < z_with.var(ddof=1) < 1.83, (z_with.var(ddof=1), z_with.mean())
    assert z_plain.var(ddof=1) > 1.83, z_plain.var(ddof=1)  # the plug-in's covariance fails it


def test_global_fit_refuses_what_it_cannot_do() -> None:
    from pydantic import ValidationError

    m = _model()
    with pytest.raises(ValidationError, match="needs a prior"):
        type(m).model_validate({**m.model_dump(), "synchrotron": {**m.synchrotron.model_dump(), "curvature": -0.2}})
    with pytest.raises(ValidationError, match="unknown global parameter"):
        type(m).model_validate({**m.model_dump(), "global_params": ["dust_curvature"]})
    with pytest.raises(ValidationError, match="at most one"):
        type(m).model_validate({**m.model_dump(), "global_params": ["synchrotron_curvature", "dust_beta"]})
    with pytest.raises(ValidationError, match="empirical_bayes"):
        type(m).model_validate({**m.model_dump(), "index_prior": "empirical_bayes"})
    # a prior whose support stops short of the data's value: the maximum is on its edge
    narrow = m.model_copy(update={"synchrotron": m.synchrotron.model_copy(
        update={"curvature": m.synchrotron.curvature.model_copy(update={"mean": 0.3, "sigma": 0.1})})})
    with pytest.raises(NumericalError, match="edge"):
        fit_global_params(narrow, _sky(0))
    with pytest.raises(ConfigError, match="one global parameter"):
        fit_global_params(m.model_copy(update={"global_params": []}), _sky(0))


def test_maximize_1d_finds_the_highest_of_two_maxima() -> None:
    """The bug the scan fixes: on a broad local maximum beside a narrow, higher one, bounded
    Brent alone stops at the wrong one (as it did on one Planck sky of test C, curvature +0.80
    against a maximum near -0.5); the scan-then-Brent maximizer finds the higher one, and an
    unresolvable (non-finite) region does not stop it."""
    from scipy.optimize import minimize_scalar

    from fgbias.separation.global_fit import maximize_1d

    def f(t: float) -> float:
        if 1.9 < t < 2.1:
            return -math.inf
        return max(-0.5 * ((t - 0.8) / 0.5) ** 2, 40.0 - 0.5 * ((t + 1.6) / 0.05) ** 2)

    brent = minimize_scalar(lambda t: -f(t) if math.isfinite(f(t)) else 1e300, bounds=(-2.5, 2.5), method="bounded")
    assert abs(brent.x - 0.8) < 0.01  # Brent alone: the lower maximum
    assert maximize_1d(f, -2.5, 2.5, 1e-6) == pytest.approx(-1.6, abs=1e-5)
    # a maximum on the support's edge is returned as the edge
    assert maximize_1d(lambda t: t, -1.0, 1.0, 1e-6) == pytest.approx(1.0, abs=1e-5)


# --------------------------------------------------------------------------- one value per region
def _regional_model(nside_region: int = 1):
    return _model().model_copy(update={"global_nside": nside_region})


def _litebird_sky(k: int):
    from fgbias.study.paper import observed_case

    return simulate(observed_case(get_case("Cc"), ("litebird",)), 0.0, k, nside=NSIDE).observation


def _region_units(obs, nside_region: int) -> np.ndarray:
    """Region (RING at nside_region) of each per-pixel unit, from the pixel centres (independent of
    the NESTED parent arithmetic of global_fit.region_of_units)."""
    import healpy as hp

    pix = np.tile(np.arange(12 * obs.nside**2), 2)  # units: Q of every pixel, then U
    theta, phi = hp.pix2ang(obs.nside, pix)
    return hp.ang2pix(nside_region, theta, phi)


@pytest.fixture(scope="module")
def regional():
    """One LiteBIRD sky separated with the curvature fitted per Nside-1 region (12 regions)."""
    from fgbias.separation import separate

    model, obs = _regional_model(1), _litebird_sky(0)
    return model, obs, separate(obs, model, n_samples=8, seed=3)


def test_regional_fit_against_per_region_brute_force_scans(regional) -> None:
    """global_nside = 1 (12 regions), LiteBIRD channels: two regions' maximum and width against a
    scan of ln p(theta) + the region's summed exact evidences (full-sky exact runs, the region's
    units picked by pixel centre), and the regions' pulls against the sky's curvature."""
    from scipy.stats import truncnorm

    model, obs, res = regional
    info = res.diagnostics["global_params"]
    fits = {f["region"]: f for f in info["regions"]}
    region = _region_units(obs, 1)
    assert sorted(fits) == list(range(12)) and all(f["units"] == int(np.sum(region == k)) for k, f in fits.items())
    p = model.synchrotron.curvature
    a, b = (p.support[0] - p.mean) / p.sigma, (p.support[1] - p.mean) / p.sigma
    for k in (0, 7):  # a northern polar and a southern equatorial region
        t, s = fits[k]["theta_hat"], fits[k]["sigma_theta"]
        grid = t + s * np.linspace(-5, 5, 17)
        f = []
        for x in grid:
            sm, o = build_model(with_value(model, ("synchrotron", "curvature"), x), obs)
            lz = E.run_exact(sm, E.UnitData.build(*unit_data(o, make_geometry(o.nside, None, False)))).log_evidence
            f.append(float(np.sum(lz[region == k])) + truncnorm.logpdf(x, a, b, loc=p.mean, scale=p.sigma))
        f = np.array(f)
        w = np.exp(f - f.max())
        mean = np.trapezoid(w * grid, grid) / np.trapezoid(w, grid)
        sd = math.sqrt(np.trapezoid(w * (grid - mean) ** 2, grid) / np.trapezoid(w, grid))
        assert abs(mean - t) < 0.05 * s, (k, mean, t, s)
        assert sd == pytest.approx(s, rel=0.05)
        # the region's evidence: its units' sum at theta_hat plus its offset, against the scan's integral
        ln_integral = math.log(np.trapezoid(w, grid)) + f.max()
        at_t = f[8] - truncnorm.logpdf(t, a, b, loc=p.mean, scale=p.sigma)
        assert at_t + fits[k]["log_evidence_offset"] == pytest.approx(ln_integral, abs=0.01)
    # the summed offsets are the model's evidence offset
    assert info["log_evidence_offset"] == pytest.approx(sum(f["log_evidence_offset"] for f in fits.values()), rel=1e-12)
    # the regions measure the sky's one curvature: pulls of 12 regions (their mean within ~3 SE
    # of zero; the sky-wide bias is 0.5 sigma_theta, here 0.15 of a region's sigma)
    pulls = np.array([(f["theta_hat"] - TRUE_C) / f["sigma_theta"] for f in fits.values()])
    assert abs(pulls.mean()) < 3 / math.sqrt(12), pulls
    assert 0.5 < np.sqrt(np.mean(pulls**2)) < 1.6, pulls


def test_regional_separation_is_each_region_separated_with_its_own_value(regional) -> None:
    """The separation with a value per region equals, on each region's pixels, the full-sky
    separation with that region's value fixed (mean, covariance, chi2, evidence, index maps and
    the response hand-off), and its evidence total adds the regions' offsets."""
    from fgbias.separation import separate

    model, obs, res = regional
    g = res.diagnostics["global_params"]
    assert res.posterior is None and res.unit_data is None
    region = _region_units(obs, 1)
    npix = 12 * NSIDE**2
    for f in (g["regions"][0], g["regions"][7]):
        k = f["region"]
        ref = separate(obs, with_value(model, ("synchrotron", "curvature"), f["theta_hat"]), n_samples=0)
        units = np.flatnonzero(region == k)
        pix = units[units < npix]
        np.testing.assert_allclose(res.cmb.mean[:, pix], ref.cmb.mean[:, pix], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(res.cmb.covariance.variance[:, pix], ref.cmb.covariance.variance[:, pix],
                                   rtol=1e-12)
        np.testing.assert_allclose(res.log_evidence[units], ref.log_evidence[units], rtol=1e-12)
        np.testing.assert_allclose(res.chi2[units], ref.chi2[units], rtol=1e-12)
        for name in res.beta_mean:
            np.testing.assert_allclose(res.beta_mean[name][..., pix], ref.beta_mean[name][..., pix], rtol=1e-12)
        hr, hf = res.handoff_covariances["response"], ref.handoff_covariances["response"]
        np.testing.assert_allclose(hr.variance[:, pix], hf.variance[:, pix], rtol=1e-12)
        # the region's CMB mode: sigma_theta dm/dtheta, the difference of the full-sky separations
        # at theta_hat +- sigma_theta on its pixels, zero on every other pixel
        t, sg = f["theta_hat"], f["sigma_theta"]
        up, down = (separate(obs, with_value(model, ("synchrotron", "curvature"), t + x), n_samples=0).cmb.mean
                    for x in (sg, -sg))
        mode = res.cmb.covariance.modes[k]
        np.testing.assert_allclose(mode[:, pix], 0.5 * (up - down)[:, pix], rtol=1e-9, atol=1e-12)
        others = np.setdiff1d(np.arange(npix), pix)
        assert np.all(mode[:, others] == 0.0)
        assert f["cmb_mode_rms_uK"] == pytest.approx(float(np.sqrt(np.mean(mode[:, pix] ** 2))), rel=1e-12)
    # one mode per region, the same in every hand-off's covariance
    assert res.cmb.covariance.n_modes == 12
    for name, cov in res.handoff_covariances.items():
        assert np.array_equal(cov.modes, res.cmb.covariance.modes), name
    # the draws: each region's CMB amplitudes from its own model, so their mean is the posterior
    # mean within the 8 draws' Monte-Carlo error in every pixel (one model for all regions would
    # put the CMB tens of sigma off in the others at LiteBIRD noise)
    cmb = res.samples.cmb.astype(np.float64)[0]  # (8, 2, npix)
    z = (cmb.mean(axis=0) - res.cmb.mean) / np.sqrt(res.cmb.covariance.variance / cmb.shape[0])
    assert 0.7 < math.sqrt(np.mean(z**2)) < 1.3 and abs(np.mean(z)) < 0.2, (np.sqrt(np.mean(z**2)), np.mean(z))
    summ = res.summary()
    assert summ["log_evidence"]["total"] == pytest.approx(float(np.sum(res.log_evidence)) + g["log_evidence_offset"],
                                                          rel=1e-12)
    curv = next(c for c in summ["model"]["components"] if c["name"] == "synchrotron")["parameters"]["curvature"]
    assert curv["fixed"] == [f["theta_hat"] for f in g["regions"]]


def test_regional_fit_refusals() -> None:
    from pydantic import ValidationError

    from fgbias.separation import separate

    m = _model()
    with pytest.raises(ValidationError, match="global_nside needs a parameter"):
        type(m).model_validate({**m.model_dump(), "global_params": [], "global_nside": 1})
    with pytest.raises(ValidationError, match="above nside_beta"):
        type(m).model_validate({**m.model_dump(), "global_nside": 4, "nside_beta": 2})
    with pytest.raises(ValidationError, match="global_nside"):
        type(m).model_validate({**m.model_dump(), "global_nside": 3})
    with pytest.raises(ConfigError, match="exact sampler"):
        separate(_sky(0), _regional_model(1), sampler="gibbs")
    with pytest.raises(ConfigError, match="fit_global_regions"):
        fit_global_params(_regional_model(1), _sky(0))
    # regions finer than the map's own pixels (global_nside 8 on an Nside-4 map): before any exact run
    from fgbias.separation.global_fit import fit_global_regions

    with pytest.raises(ConfigError, match="above the parameters' Nside"):
        fit_global_regions(_regional_model(8), _sky(0))
