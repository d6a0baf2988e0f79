"""The exact sampler against brute-force integration on dense grids (issue 3 acceptance).

One pixel (1, 2 and 3 free parameters) and one patch (Q/U independent and common): the beta
marginals and moments, the CMB posterior mean and variance, the log evidence and the posterior
mean chi2 of the exact sampler must equal the brute-force values to relative 1e-3 (means in
units of the posterior sigma).  The brute force (tests/separation/conftest.py) builds the mixing
matrix from fgbias.sed itself and solves every dense-grid node with numpy.linalg.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias import sed
from fgbias.config import ModelConfig
from fgbias.seeds import stream
from fgbias.separation import exact as E
from fgbias.separation import separate
from fgbias.separation.model import build_model, make_geometry, unit_data
from fgbias.units import cmb_to_rj

#: Relative agreement required (issue 3).  The brute-force grids below are fine enough that their
#: own error is far below it: each test checks >= 3 dense nodes per posterior sigma of every
#: parameter, where the trapezoid sum of a smooth posterior that has decayed at the support edges
#: is exact to ~1e-70 (error ~ exp(-2 pi^2 (sigma/h)^2)); a plain dense grid, no refinement.
TOL = 1e-3
MIN_NODES_PER_SIGMA = 3


def _pixel_data(nu, sigma, a_cmb, a_s, a_d, b_s, b_d, rng, t_d=None):
    """One element's data (C,) in uK_RJ: CMB + power-law synchrotron + dust + noise."""
    dust = sed.power_law(nu, 353.0, b_d) if t_d is None else sed.modified_blackbody(nu, 353.0, b_d, t_d)
    s = cmb_to_rj(nu) * a_cmb + sed.power_law(nu, 30.0, b_s) * a_s + dust * a_d
    return s + sigma * rng.standard_normal(nu.size)


def _sky(sep_ref, nside, elements, rng):
    """A map whose first pixels (Q) hold ``elements`` and the rest random faint pixels."""
    chans = sep_ref.planck
    nu = np.array([c.freq_ghz for c in chans])
    sig = np.array([c.sigma_pix(16) for c in chans]) * cmb_to_rj(nu)  # uK_RJ, the Nside-16 levels
    npix = 12 * nside**2
    maps = np.empty((nu.size, 2, npix))
    for s in range(2):
        for p in range(npix):
            maps[:, s, p] = _pixel_data(nu, sig, rng.normal(0, 0.5), rng.normal(0, 3), rng.normal(0, 3), -3.0, 1.5, rng)
    for (s, p), vec in elements.items():
        maps[:, s, p] = vec
    sigma = np.broadcast_to(sig[:, None, None], maps.shape).copy()
    return sep_ref.observation_from(maps, sigma, chans), nu, sig


def _compare(res, b, unit, elems, names, npix):
    """Assert exact (separate() result) == brute force for one unit."""
    for i, (s, p) in enumerate(elems):
        sd = np.sqrt(b.cmb_var[i])
        assert abs(res.cmb.mean[s, p] - b.cmb_mean[i]) < TOL * sd
        assert abs(res.cmb.covariance.variance[s, p] / b.cmb_var[i] - 1) < TOL
    s0, p0 = elems[0]
    for j, name in enumerate(names):
        assert abs(res.beta_mean[name][p0] - b.beta_mean[j]) < TOL * b.beta_sd[j]
        assert abs(res.beta_std[name][p0] / b.beta_sd[j] - 1) < TOL
    assert abs(res.log_evidence[unit] - b.log_evidence) < TOL
    assert abs(res.chi2[unit] / b.chi2_mean - 1) < TOL


def _marginal_check(sm, data, post, unit, b):
    """The exact sampler's beta marginals on its own final grid vs the brute-force marginals."""
    g = next(g for g in post.grids if unit in g.index)
    i = int(np.flatnonzero(g.index == unit)[0])
    lnp = g.lnp[i]
    dim = lnp.ndim
    dens = np.exp(lnp - lnp.max())
    for j in range(dim):
        x = np.linspace(g.lo[i, j], g.hi[i, j], g.n)
        m = dens
        for a in sorted((a for a in range(dim) if a != j), reverse=True):
            m = np.trapezoid(m, np.linspace(g.lo[i, a], g.hi[i, a], g.n), axis=a)
        m = m / np.trapezoid(m, x)
        xb, mb = b.marginals[j]
        ref = np.interp(x, xb, mb)
        sel = ref > 1e-2 * ref.max()  # relative comparison where the density is not negligible
        assert np.max(np.abs(m[sel] / ref[sel] - 1)) < 3 * TOL


@pytest.mark.parametrize("amps", [(0.4, 6.0, 4.0), (-0.3, 0.8, 0.5)], ids=["moderate_sn", "low_sn"])
def test_one_pixel_two_indices(sep_ref, amps):
    rng = stream(11, "separation", 0, "test-pixel")
    nu = np.array([c.freq_ghz for c in sep_ref.planck])
    sig = np.array([c.sigma_pix(16) for c in sep_ref.planck]) * cmb_to_rj(nu)
    vec = _pixel_data(nu, sig, *amps, -2.9, 1.6, rng)
    obs, nu, sig = _sky(sep_ref, 1, {(0, 0): vec}, rng)
    model = ModelConfig()
    res = separate(obs, model, n_samples=0)
    priors = [(-3.0, 0.3, -4.5, -1.5), (1.5, 0.5, -1.0, 4.0)]
    b = sep_ref.brute(nu, vec[None], sig[None], priors, {"free": ["bs", "bd"]}, n=401)
    assert np.all(b.beta_sd / (np.array([3.0, 5.0]) / 400) > MIN_NODES_PER_SIGMA)
    _compare(res, b, 0, [(0, 0)], ["synchrotron_beta_Q", "dust_beta_Q"], 12)
    sm, o = build_model(model, obs)
    geom = make_geometry(o.nside, None, False)
    data = E.UnitData.build(*unit_data(o, geom))
    _marginal_check(sm, data, E.run_exact(sm, data), 0, b)


def test_one_pixel_one_index(sep_ref):
    rng = stream(12, "separation", 0, "test-pixel")
    nu = np.array([c.freq_ghz for c in sep_ref.planck])
    sig = np.array([c.sigma_pix(16) for c in sep_ref.planck]) * cmb_to_rj(nu)
    vec = _pixel_data(nu, sig, 0.2, 2.0, 1.0, -3.1, 1.5, rng)
    obs, nu, sig = _sky(sep_ref, 1, {(1, 3): vec}, rng)
    model = ModelConfig(dust={"beta": 1.5})
    res = separate(obs, model, n_samples=0)
    b = sep_ref.brute(nu, vec[None], sig[None], [(-3.0, 0.3, -4.5, -1.5)], {"free": ["bs"], "bd": 1.5}, n=4001)
    assert b.beta_sd[0] / (3.0 / 4000) > MIN_NODES_PER_SIGMA
    _compare(res, b, 12 + 3, [(1, 3)], ["synchrotron_beta_U"], 12)


def test_one_pixel_three_parameters(sep_ref):
    """Dust as a modified black body with free temperature: a 3-d grid."""
    rng = stream(13, "separation", 0, "test-pixel")
    nu = np.array([c.freq_ghz for c in sep_ref.planck])
    sig = np.array([c.sigma_pix(16) for c in sep_ref.planck]) * cmb_to_rj(nu)
    vec = _pixel_data(nu, sig, 0.3, 3.0, 8.0, -3.0, 1.6, rng, t_d=18.0)
    obs, nu, sig = _sky(sep_ref, 1, {(0, 5): vec}, rng)
    model = ModelConfig(dust={"sed": "mbb", "beta": {"mean": 1.5, "sigma": 0.5},
                              "temperature_k": {"mean": 19.0, "sigma": 3.0}})
    res = separate(obs, model, n_samples=0)
    priors = [(-3.0, 0.3, -4.5, -1.5), (1.5, 0.5, -1.0, 4.0), (19.0, 3.0, 4.0, 34.0)]
    b = sep_ref.brute(nu, vec[None], sig[None], priors, {"free": ["bs", "bd", "td"]}, n=101)
    assert np.all(b.beta_sd / (np.array([3.0, 5.0, 30.0]) / 100) > MIN_NODES_PER_SIGMA)
    _compare(res, b, 5, [(0, 5)], ["synchrotron_beta_Q", "dust_beta_Q", "dust_temperature_k_Q"], 12)


@pytest.mark.parametrize("amplitude_prior,volume_power", [("flat", 1.0), ("jeffreys", 0.0)])
@pytest.mark.parametrize("qu_common", [False, True], ids=["qu_independent", "qu_common"])
def test_one_patch(sep_ref, qu_common, amplitude_prior, volume_power):
    """A patch of 4 pixels at Nside_beta 1 in an Nside 2 map (Q/U independent: 4 elements;
    common: 8), its members found from the pixel centres with healpy; under the paper's flat
    amplitude prior and the conditional Jeffreys prior (issue 9, the default on patches)."""
    rng = stream(14, "separation", 0, "test-patch")
    nu = np.array([c.freq_ghz for c in sep_ref.planck])
    sig = np.array([c.sigma_pix(16) for c in sep_ref.planck]) * cmb_to_rj(nu)
    patch = sep_ref.patch_of(2, 1)
    pix = np.flatnonzero(patch == 7)
    elems = {}
    for s in range(2):
        for p in pix:
            elems[(s, int(p))] = _pixel_data(nu, sig, rng.normal(0, 0.5), 1.5 * rng.normal(), 1.0 * rng.normal(), -2.9, 1.7, rng)
    obs, nu, sig = _sky(sep_ref, 2, elems, rng)
    model = ModelConfig(nside_beta=1, qu_common=qu_common, amplitude_prior=amplitude_prior)
    res = separate(obs, model, n_samples=0)
    assert res.model.amplitude_prior.name == amplitude_prior
    use = [(0, int(p)) for p in pix] + ([(1, int(p)) for p in pix] if qu_common else [])
    d = np.array([elems[e] for e in use])
    priors = [(-3.0, 0.3, -4.5, -1.5), (1.5, 0.5, -1.0, 4.0)]
    b = sep_ref.brute(nu, d, np.broadcast_to(sig, d.shape), priors, {"free": ["bs", "bd"]}, n=401,
                      volume_power=volume_power)
    assert np.all(b.beta_sd / (np.array([3.0, 5.0]) / 400) > MIN_NODES_PER_SIGMA)
    suffix = "" if qu_common else "_Q"
    _compare(res, b, 7, use, [f"synchrotron_beta{suffix}", f"dust_beta{suffix}"], 48)
    # the patch block of the covariance: its off-diagonal terms from the shared indices, > 0
    assert res.cmb.covariance.kind == "patch"
    block = res.cmb.covariance.dense(pix)
    assert np.all(np.linalg.eigvalsh(block) > 0)


def test_exact_draws_match_quadrature():
    """Independent draws reproduce the quadrature moments within their Monte-Carlo error."""
    from fgbias.separation.synthetic import synthetic_sky

    sky = synthetic_sky(2, seed=4)
    res = separate(sky.observation, ModelConfig(), n_samples=4000, seed=2)
    x = res.samples.cmb[0].astype(float)  # (S, 2, npix)
    n = x.shape[0]
    var = res.cmb.covariance.variance
    z_mean = (x.mean(axis=0) - res.cmb.mean) / np.sqrt(var / n)
    # sample variance: its standard error from the sample's own fourth moment
    dev = x - x.mean(axis=0)
    m4 = np.mean(dev**4, axis=0)
    z_var = (x.var(axis=0) - var) / np.sqrt((m4 - var**2) / n)
    print(f"\nexact draws vs quadrature, {z_mean.size} elements: z(mean) mean {z_mean.mean():+.3f} std {z_mean.std():.3f}; "
          f"z(var) mean {z_var.mean():+.3f} std {z_var.std():.3f}")
    # 96 independent z-scores each: mean within 4/sqrt(96) of 0, std within 25% of 1
    for z in (z_mean, z_var):
        assert abs(z.mean()) < 4 / np.sqrt(z.size)
        assert 0.75 < z.std() < 1.25
