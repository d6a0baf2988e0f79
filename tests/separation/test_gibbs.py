"""The Gibbs sampler against the exact one, on one pixel and one patch (issue 3 acceptance).

The data of one pixel (or one patch) are copied into every pixel (patch) of a small map, so one
``separate(sampler='gibbs')`` call runs ``n_units x n_chains`` independent chains of the same
posterior.  The pooled chain mean of each quantity is compared with the exact sampler's value;
its Monte-Carlo error is the scatter of the per-chain means divided by sqrt(number of chains)
(valid whatever the autocorrelation, the chains being independent), and the z-scores must be
within 4 (probability of a false alarm ~1e-4 per score).  The long runs are ``slow``.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import ModelConfig
from fgbias.seeds import stream
from fgbias.separation import separate
from fgbias.separation.synthetic import synthetic_sky


def _replicated_pixel(seed: int, nside: int = 2):
    """A map whose every pixel and Stokes parameter holds the data of one synthetic pixel."""
    from dataclasses import replace

    sky = synthetic_sky(1, seed=seed, sync_range_uk=(1.0, 1.0), dust_range_uk=(0.8, 0.8))
    obs = sky.observation
    npix = 12 * nside**2
    maps = np.broadcast_to(obs.maps[:, :1, :1], (obs.maps.shape[0], 2, npix)).copy()
    sigma = np.broadcast_to(obs.sigma[:, :1, :1], maps.shape).copy()
    return replace(obs, maps=maps, sigma=sigma)


def _replicated_patch(seed: int, nside: int = 4, nside_beta: int = 2):
    """A map whose every patch (at nside_beta) holds the data of patch 0 (Q and U alike)."""
    from dataclasses import replace

    from fgbias.separation.model import make_geometry

    sky = synthetic_sky(nside, seed=seed, beta_nside=nside_beta, sync_range_uk=(0.5, 3.0), dust_range_uk=(0.3, 2.0))
    obs = sky.observation
    geom = make_geometry(nside, nside_beta, False)
    pp = geom.patch_pixels  # (n_patch, m)
    maps = obs.maps.copy()
    maps[:, :, pp] = obs.maps[:, :1, pp[:1]]  # every patch, both Stokes: patch 0's Q data
    return replace(obs, maps=maps, sigma=obs.sigma.copy())


def _zscores(gibbs, exact, names):
    """z of pooled chain means of the CMB mean / variance and the betas, per element of unit 0."""
    s = gibbs.samples
    geom = gibbs.geometry
    n_chains = s.n_chains * geom.n_units
    # chains x draws for each element of the unit: all units are copies, pool them as chains
    cmb = s.cmb.astype(float).reshape(s.n_chains, s.n_draws, -1)[:, :, geom.elem_index]  # (C, S, U, P)
    cmb = np.moveaxis(cmb, 2, 1).reshape(n_chains, s.n_draws, -1)  # (C*U, S, P)
    means = cmb.mean(axis=1)
    # per-chain mean square deviation from the pooled mean: unbiased for the posterior variance
    # (a chain's variance about its own mean is biased low by ~tau/n for autocorrelated draws)
    varis = np.mean((cmb - means.mean(axis=0)) ** 2, axis=1)
    out = {}
    e0 = geom.elem_index[0]
    ex_mean = exact.cmb.mean.reshape(-1)[e0]
    ex_var = exact.cmb.covariance.variance.reshape(-1)[e0]
    out["cmb_mean"] = (means.mean(0) - ex_mean) / (means.std(0, ddof=1) / np.sqrt(n_chains))
    out["cmb_var"] = (varis.mean(0) - ex_var) / (varis.std(0, ddof=1) / np.sqrt(n_chains))
    p0 = geom.patch_pixels[0, 0]
    for name in names:
        b = s.beta[name].astype(float)  # (C, S, n_patch)
        per = np.moveaxis(b, 2, 1).reshape(-1, s.n_draws).mean(axis=1)
        out[name] = np.array([(per.mean() - exact.beta_mean[name][p0]) / (per.std(ddof=1) / np.sqrt(per.size))])
    return out


def _report(tag, z):
    print(f"\n{tag}: " + "; ".join(f"z({k}) = " + ", ".join(f"{v:+.2f}" for v in np.atleast_1d(vals)) for k, vals in z.items()))


@pytest.mark.parametrize("n_samples,burn", [pytest.param(300, 100, id="short"),
                                            pytest.param(4000, 500, id="long", marks=pytest.mark.slow)])
def test_gibbs_one_pixel(n_samples, burn):
    obs = _replicated_pixel(31)
    model = ModelConfig()
    exact = separate(obs, model, n_samples=0)
    gibbs = separate(obs, model, sampler="gibbs", n_samples=n_samples, n_chains=2, burn_in=burn, seed=5)
    z = _zscores(gibbs, exact, ["synchrotron_beta_Q", "dust_beta_Q"])
    _report(f"gibbs vs exact, one pixel, {2 * gibbs.geometry.n_units} chains x {n_samples}", z)
    for k, v in z.items():
        assert np.all(np.abs(v) < 4), k
    # diagnostics exist for every parameter and pixel
    assert set(gibbs.samples.rhat) == {"cmb", "synchrotron_beta_Q", "synchrotron_beta_U", "dust_beta_Q", "dust_beta_U"}
    assert np.all(np.isfinite(gibbs.samples.ess["cmb"])) and np.all(gibbs.samples.ess["cmb"] > 0)


@pytest.mark.parametrize("amplitude_prior", ["flat", "jeffreys"])
@pytest.mark.parametrize("n_samples,burn", [pytest.param(200, 100, id="short"),
                                            pytest.param(3000, 500, id="long", marks=pytest.mark.slow)])
def test_gibbs_one_patch(n_samples, burn, amplitude_prior):
    """Both samplers on the flat-prior posterior (the paper's) and on the Jeffreys one (issue 9),
    whose index conditional carries the extra ``(1/2) sum_e ln|M_e(beta)|``."""
    obs = _replicated_patch(32)
    model = ModelConfig(nside_beta=2, amplitude_prior=amplitude_prior)
    exact = separate(obs, model, n_samples=0)
    gibbs = separate(obs, model, sampler="gibbs", n_samples=n_samples, n_chains=2, burn_in=burn, seed=6)
    z = _zscores(gibbs, exact, ["synchrotron_beta_Q", "dust_beta_Q"])
    _report(f"gibbs vs exact, one patch of 4 pixels, {amplitude_prior} amplitude prior, "
            f"{2 * gibbs.geometry.n_units} chains x {n_samples}", z)
    for k, v in z.items():
        assert np.all(np.abs(v) < 4), k
    # how far apart the two priors' posteriors are, in units of this test's Monte-Carlo error
    other = separate(obs, model.model_copy(update={"amplitude_prior": "jeffreys" if amplitude_prior == "flat" else "flat"}),
                     n_samples=0)
    _report("  the same chains against the other amplitude prior's exact posterior",
            _zscores(gibbs, other, ["synchrotron_beta_Q", "dust_beta_Q"]))


def test_gibbs_jeffreys_large_patch():
    """A patch of 16 pixels (the Jeffreys prior's Gibbs conditional with 16 elements per unit, issue 9).

    The distance of the same chains to the flat prior's exact posterior is printed: on this
    patch it is below 2 Monte-Carlo errors (measured), so this test checks the agreement, not
    that the chains could tell the two priors apart."""
    obs = _replicated_patch(34, nside=8, nside_beta=2)
    model = ModelConfig(nside_beta=2, amplitude_prior="jeffreys")
    exact = separate(obs, model, n_samples=0)
    flat = separate(obs, model.model_copy(update={"amplitude_prior": "flat"}), n_samples=0)
    gibbs = separate(obs, model, sampler="gibbs", n_samples=300, n_chains=2, burn_in=100, seed=7)
    names = ["synchrotron_beta_Q", "dust_beta_Q"]
    z, z_flat = _zscores(gibbs, exact, names), _zscores(gibbs, flat, names)
    _report("gibbs vs exact, Jeffreys, one patch of 16 pixels", z)
    _report("  the same chains against the flat prior's exact posterior", z_flat)
    for k, v in z.items():
        assert np.all(np.abs(v) < 4), k


def test_gibbs_streams_and_reproducibility():
    """Same seed, same chains; another seed, other chains; chains of one run differ."""
    obs = synthetic_sky(1, seed=33).observation
    a = separate(obs, ModelConfig(), sampler="gibbs", n_samples=20, n_chains=2, seed=1)
    b = separate(obs, ModelConfig(), sampler="gibbs", n_samples=20, n_chains=2, seed=1)
    c = separate(obs, ModelConfig(), sampler="gibbs", n_samples=20, n_chains=2, seed=2)
    assert np.array_equal(a.samples.cmb, b.samples.cmb)
    assert not np.array_equal(a.samples.cmb, c.samples.cmb)
    assert not np.array_equal(a.samples.cmb[0], a.samples.cmb[1])
    # chain 0 of a run is the stream (seed, "gibbs", 0, 0): a 1-chain run reproduces it
    one = separate(obs, ModelConfig(), sampler="gibbs", n_samples=20, n_chains=1, seed=1)
    assert np.array_equal(one.samples.cmb[0], a.samples.cmb[0])
    assert stream(1, "gibbs", 0, 0).random() != stream(1, "gibbs", 0, 1).random()
