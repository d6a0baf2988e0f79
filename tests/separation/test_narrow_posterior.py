"""Narrow, offset posteriors at LiteBIRD-class noise (issue 21, item 2).

With the 15 LiteBIRD bands a bright pixel's index posterior is ~1000 times narrower than the
prior; with test H's dust prior (2.0 +- 0.5, truth 1.5) it is also 1 prior sigma off-centre.
The grid that followed the best coarse node (landed main cf6feb4) lost such modes: on the units
below it returned beta_s = -3.6 to -3.97 with chi^2 of 140 to 31,000 for 15 data (the reference
values are in the docstring of :mod:`fgbias.separation.mode`).  Now the mode is located by a
Newton optimizer first, and the grid must agree with references that share none of its code:

* the mode of scipy's Nelder-Mead on a log posterior built from :mod:`fgbias.sed` directly
  (``conftest.brute_force``'s mixing matrix), from several starts;
* brute-force moments on a dense grid about that mode (>= 10 nodes per posterior sigma);
* per-unit chi^2 consistent with its 15 degrees of freedom (the model matches the sky).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from fgbias import sed
from fgbias.config import get_case
from fgbias.errors import NumericalError
from fgbias.instrument import load_instrument
from fgbias.separation import exact as E
from fgbias.separation import separate
from fgbias.separation.model import build_model, make_geometry, unit_data
from fgbias.units import cmb_to_rj

#: (synchrotron at 30 GHz, dust at 353 GHz) amplitudes of the bright units, uK_RJ.
BRIGHT = [(a_s, a_d) for a_s in (30, 100, 300) for a_d in (100, 1000, 3000)]


def _litebird_map(seed: int, observation_from):
    """Nside-2 LiteBIRD map (Nside-16 noise per pixel): faint pixels, and the BRIGHT units in Q."""
    chans = load_instrument("litebird").channels
    nu = np.array([c.freq_ghz for c in chans])
    sig = np.array([c.sigma_pix(16) for c in chans]) * cmb_to_rj(nu)
    rng = np.random.default_rng(seed)

    def pix(a_c, a_s, a_d):
        return (cmb_to_rj(nu) * a_c + sed.power_law(nu, 30.0, -3.0) * a_s + sed.power_law(nu, 353.0, 1.5) * a_d
                + sig * rng.standard_normal(nu.size))

    maps = np.empty((nu.size, 2, 48))
    for s in range(2):
        for p in range(48):
            maps[:, s, p] = pix(rng.normal(0, 0.5), rng.normal(0, 3), rng.normal(0, 3))
    for k, (a_s, a_d) in enumerate(BRIGHT):
        maps[:, 0, k] = pix(0.3, a_s, a_d)
    obs = observation_from(maps, np.broadcast_to(sig[:, None, None], maps.shape).copy(), chans)
    return obs, nu, sig, maps


def _reference_lnp(nu, d, sig, support, prior):
    """ln p(beta_s, beta_d | d) of one element, from fgbias.sed directly (flat amplitude prior)."""
    w = 1.0 / sig**2

    def lnp(theta):
        bs, bd = theta
        if not (support[0][0] <= bs <= support[0][1] and support[1][0] <= bd <= support[1][1]):
            return -np.inf
        a = np.stack([cmb_to_rj(nu), sed.power_law(nu, 30.0, bs), sed.power_law(nu, 353.0, bd)], axis=1)
        m = a.T @ (w[:, None] * a)
        b = a.T @ (w * d)
        chi2 = np.sum(w * d * d) - b @ np.linalg.solve(m, b)
        zs = (bs - prior[0][0]) / prior[0][1]
        zd = (bd - prior[1][0]) / prior[1][1]
        return -0.5 * chi2 - 0.5 * np.linalg.slogdet(m)[1] - 0.5 * (zs * zs + zd * zd)

    return lnp


def _scipy_mode(lnp, starts):
    best = None
    for x0 in starts:
        r = minimize(lambda t: -lnp(t), x0, method="Nelder-Mead",
                     options={"xatol": 1e-9, "fatol": 1e-10, "maxiter": 20000, "maxfev": 40000})
        if best is None or r.fun < best.fun:
            best = r
    return best.x


def _hessian(lnp, x, h):
    """Central-difference Hessian of ``lnp`` at ``x`` with steps ``h``."""
    dim = x.size
    hess = np.empty((dim, dim))
    e = np.eye(dim) * h
    for i in range(dim):
        for j in range(dim):
            hess[i, j] = (lnp(x + e[i] + e[j]) - lnp(x + e[i] - e[j]) - lnp(x - e[i] + e[j])
                          + lnp(x - e[i] - e[j])) / (4 * h[i] * h[j])
    return hess


@pytest.fixture(scope="module")
def narrow(sep_ref):
    obs, nu, sig, maps = _litebird_map(3, sep_ref.observation_from)
    model = get_case("H").model  # test H: dust prior 2.0 +- 0.5 for a sky at 1.5
    res = separate(obs, model, n_samples=0)
    return res, nu, sig, maps


def test_narrow_offset_modes_match_an_independent_optimizer_and_brute_force(narrow, sep_ref) -> None:
    res, nu, sig, maps = narrow
    sm = res.model
    support = [tuple(b) for b in sm.support]
    prior = list(zip(sm.prior_mean, sm.prior_sigma))
    geom = res.geometry
    for k, amps in enumerate(BRIGHT):
        unit = int(np.flatnonzero((geom.unit_patch == k) & (geom.unit_stokes == 0))[0])
        d = maps[:, 0, k]
        lnp = _reference_lnp(nu, d, sig, support, prior)
        # starts: the prior mean, the truth region and a far corner (Nelder-Mead is local)
        x_ref = _scipy_mode(lnp, [np.array([-3.0, 2.0]), np.array([-3.1, 1.55]), np.array([-2.5, 1.45])])
        sd_guess = np.sqrt(np.diag(np.linalg.inv(-_hessian(lnp, x_ref, np.array([1e-4, 1e-5])))))
        sd = np.sqrt(np.diag(np.linalg.inv(-_hessian(lnp, x_ref, 0.3 * sd_guess))))
        # the exact sampler's posterior mean sits at the mode to a fraction of a sigma here
        beta = np.array([res.beta_mean["synchrotron_beta_Q"][k], res.beta_mean["dust_beta_Q"][k]])
        assert np.all(np.abs(beta - x_ref) < 0.5 * sd), (amps, beta, x_ref, sd)
        # brute-force moments on a dense grid of +-9 sd about the independent mode
        box = [(max(lo, x - 9 * s), min(hi, x + 9 * s)) for (lo, hi), x, s in zip(support, x_ref, sd)]
        pri = [(m, s, lo, hi) for (m, s), (lo, hi) in zip(prior, support)]
        b = sep_ref.brute(nu, d[None, :], sig[None, :], pri, {"free": ["bs", "bd"]}, n=181, box=box)
        assert abs(res.cmb.mean[0, k] - b.cmb_mean[0]) < 1e-3 * np.sqrt(b.cmb_var[0]), amps
        assert abs(res.cmb.covariance.variance[0, k] / b.cmb_var[0] - 1) < 1e-3, amps
        for j, name in enumerate(("synchrotron_beta_Q", "dust_beta_Q")):
            assert abs(res.beta_mean[name][k] - b.beta_mean[j]) < 1e-3 * b.beta_sd[j], (amps, name)
            assert abs(res.beta_std[name][k] / b.beta_sd[j] - 1) < 1e-3, (amps, name)
        assert abs(res.chi2[unit] / b.chi2_mean - 1) < 1e-3, amps


def test_narrow_offset_units_pass_the_grid_checks_with_chi2_at_their_dof(narrow) -> None:
    res = narrow[0]
    post = res.posterior
    assert np.all(post.check <= post.settings.check_tol)
    assert np.all(post.mode_gap <= 1.0)
    n_data = res.n_data_per_unit
    # the model matches the sky: 6 sigma of chi^2 with 15 dof is 15 + 6 sqrt(30) = 48 (old grid: up to 31,000)
    assert np.max(res.chi2) < n_data + 6 * np.sqrt(2 * n_data)


def test_the_old_grid_seed_misses_these_modes(narrow) -> None:
    """The guard's premise: seeded only by the coarse grid (the box of landed main), the same units
    settle hundreds of nats below the mode.  Reproduced here by a seed box from the coarse nodes
    alone, so the test fails if the optimizer stops being what finds the mode."""
    res = narrow[0]
    sm, data = res.model, res.unit_data
    s = res.posterior.settings
    u = data.n_units
    sup = sm.support
    lo = np.broadcast_to(sup[:, 0], (u, 2)).copy()
    hi = np.broadcast_to(sup[:, 1], (u, 2)).copy()
    coarse = E.evaluate_nodes(sm, data, lo, hi, s.n_coarse)["lnp"]
    from fgbias.separation import grid as G

    c_lo, c_hi, _ = G.threshold_box(coarse, lo, hi, s.delta, sup)
    out = E._locate_and_integrate(sm, data, s, c_lo, c_hi, s.max_doublings)
    geom = res.geometry
    bright = [int(np.flatnonzero((geom.unit_patch == k) & (geom.unit_stokes == 0))[0]) for k in range(len(BRIGHT))]
    # ln p at the optimizer's mode = the new grid's best node + the recorded gap
    new_best = np.empty(len(bright))
    for i, unit in enumerate(bright):
        g = next(g for g in res.posterior.grids if np.any(g.index == unit))
        new_best[i] = E._grid_max(g.lnp[g.index == unit])[0]
    mode_lnp = new_best + res.posterior.mode_gap[bright]
    missed = mode_lnp - out["grid_max"][bright]
    assert np.sum(missed > 10.0) >= 3, missed


def test_an_unresolvable_unit_ends_the_run_with_one_line_naming_it(sep_ref) -> None:
    obs = _litebird_map(3, sep_ref.observation_from)[0]
    # a grid that cannot resolve anything: 3 nodes per axis, no refinement, no doubling
    bad = E.GridSettings(n_coarse=3, n_fine=3, max_levels=1, max_doublings=0)
    with pytest.raises(NumericalError, match=r"could not resolve the posterior of pixel \d+ \([QU]\)") as exc:
        separate(obs, get_case("1").model, n_samples=0, grid=bad)
    assert exc.value.exit_code == 3
    assert "\n" not in str(exc.value)
    post = E.run_exact(*_model_and_data(obs), settings=bad, strict=False)
    assert post.failed and all(isinstance(v, str) for v in post.failed.values())


def _model_and_data(obs):
    model = get_case("1").model
    sm, o = build_model(model, obs)
    geom = make_geometry(o.nside, model.nside_beta, model.qu_common)
    d, w = unit_data(o, geom)
    return sm, E.UnitData.build(d, w)


@pytest.mark.slow
def test_gibbs_agrees_with_the_exact_sampler_at_litebird_noise(sep_ref) -> None:
    """The Commander-style Gibbs chain (an independent sampler) on the bright units, test 1's priors.

    At this signal-to-noise the chain mixes slowly (bulk ESS ~100 of 8000 draws of the CMB
    amplitude), so the comparison is in units of the chain's Monte-Carlo error: every unit's CMB
    mean within 4 MC standard errors, and its sd within 25%."""
    obs = _litebird_map(3, sep_ref.observation_from)[0]
    model = get_case("1").model
    ex = separate(obs, model, n_samples=0)
    gb = separate(obs, model, sampler="gibbs", n_samples=2000, n_chains=4, seed=1)
    for k in range(len(BRIGHT)):
        sd = np.sqrt(ex.cmb.covariance.variance[0, k])
        ess = gb.samples.ess["cmb"][0, k]
        assert ess > 30
        assert abs(gb.cmb.mean[0, k] - ex.cmb.mean[0, k]) < 4 * sd / np.sqrt(ess)
        assert abs(np.sqrt(gb.cmb.covariance.variance[0, k]) / sd - 1) < 0.25
