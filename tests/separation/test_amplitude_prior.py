"""Amplitude priors (issue 9): flat (the paper) and the conditional Jeffreys prior.

* Per pixel the default is the paper's flat prior, bit for bit (every Table 2 case), and on
  patches the Jeffreys prior; both are recorded in separation.json.
* Reparametrization: moving the synchrotron pivot from 30 to 23 GHz rescales its amplitude by
  ``(30/23)^beta_s``.  The Jeffreys index posterior must not change at all; the flat one must
  change by exactly ``P beta_s ln(23/30)`` (+ a constant), the analytic Jacobian of the flat
  density (the test can fail either way: it fixes the size of the flat prior's tilt too).
* The Jeffreys posterior against brute force and the Gibbs sampler: tests/separation/
  test_exact_brute.py::test_one_patch and test_gibbs.py::test_gibbs_one_patch.
* The near-bound diagnostic on hand-made posterior means.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import ModelConfig, get_case
from fgbias.errors import ConfigError
from fgbias.separation import exact as E
from fgbias.separation import separate
from fgbias.separation.amplitude_prior import AMPLITUDE_PRIORS, resolve_amplitude_prior
from fgbias.separation.model import build_model, make_geometry, unit_data
from fgbias.separation.pipeline import near_bound
from fgbias.separation.synthetic import synthetic_sky


def test_registry_matches_config():
    """The config accepts exactly the registry's names and 'auto'."""
    from typing import get_args

    field = ModelConfig.model_fields["amplitude_prior"]
    assert set(get_args(field.annotation)) == {"auto", *AMPLITUDE_PRIORS}
    assert resolve_amplitude_prior("auto", True).name == "flat"
    assert resolve_amplitude_prior("auto", False).name == "jeffreys"
    with pytest.raises(ConfigError, match="unknown amplitude prior"):
        resolve_amplitude_prior("uniform", True)


@pytest.mark.parametrize("case", ["1", "F", "F2", "G2"])
def test_per_pixel_default_is_the_flat_posterior(case):
    """Per pixel, 'auto' is the flat prior and gives bit-identical products to an explicit 'flat'."""
    sky = synthetic_sky(2, seed=41, qu_common_beta=get_case(case).model.qu_common)
    model = get_case(case).model
    assert model.amplitude_prior == "auto"
    a = separate(sky.observation, model, n_samples=0)
    b = separate(sky.observation, model.model_copy(update={"amplitude_prior": "flat"}), n_samples=0)
    assert a.model.amplitude_prior.name == "flat"
    assert a.summary()["model"]["amplitude_prior"] == {**AMPLITUDE_PRIORS["flat"].describe("auto")}
    for x, y in [(a.cmb.mean, b.cmb.mean), (a.cmb.covariance.variance, b.cmb.covariance.variance),
                 (a.log_evidence, b.log_evidence), (a.chi2, b.chi2)] + [(a.beta_mean[k], b.beta_mean[k]) for k in a.beta_mean]:
        assert np.array_equal(x, y)
    for name, cov in a.handoff_covariances.items():
        assert np.array_equal(cov.variance, b.handoff_covariances[name].variance)


def test_patch_default_is_jeffreys_and_differs_from_flat():
    sky = synthetic_sky(4, seed=42, beta_nside=1, sync_range_uk=(0.3, 1.0), dust_range_uk=(0.1, 0.5))
    j = separate(sky.observation, ModelConfig(nside_beta=1), n_samples=0)
    f = separate(sky.observation, ModelConfig(nside_beta=1, amplitude_prior="flat"), n_samples=0)
    assert j.model.amplitude_prior.name == "jeffreys"
    assert j.summary()["model"]["amplitude_prior"]["requested"] == "auto"
    assert "jeffreys" in j.summary()["log_evidence"]["convention"]
    assert not np.allclose(j.beta_mean["dust_beta_Q"], f.beta_mean["dust_beta_Q"])


def _unit_lnp(obs, model, n=11):
    """Index log posterior of every unit on a common n x n grid over the prior support."""
    sm, o = build_model(model, obs)
    geom = make_geometry(o.nside, model.nside_beta, model.qu_common)
    d, w = unit_data(o, geom)
    data = E.UnitData.build(d, w)
    sup = sm.support
    lo = np.broadcast_to(sup[:, 0], (geom.n_units, 2)).copy()
    hi = np.broadcast_to(sup[:, 1], (geom.n_units, 2)).copy()
    # stay off the corner where the two power laws come closest (the posterior there is tiny)
    hi[:, 0] -= 0.5
    lo[:, 1] += 0.5
    *_, lnp = E.conditional_on_nodes(sm, data, lo, hi, n)
    bs = np.linspace(lo[0, 0], hi[0, 0], n)
    return lnp, bs, geom.n_elem


@pytest.mark.parametrize("prior", ["flat", "jeffreys"])
def test_pivot_reparametrization(prior):
    sky = synthetic_sky(4, seed=43, beta_nside=1)
    base = ModelConfig(nside_beta=1, amplitude_prior=prior)
    moved = base.model_copy(update={"synchrotron": base.synchrotron.model_copy(update={"nu0_ghz": 23.0})})
    l30, bs, p_el = _unit_lnp(sky.observation, base)
    l23, _, _ = _unit_lnp(sky.observation, moved)
    diff = l23 - l30  # (U, n, n)
    expected = np.zeros_like(bs) if prior == "jeffreys" else p_el * bs * np.log(23.0 / 30.0)  # along the beta_s axis
    resid = diff - np.asarray(expected)[None, :, None]
    resid = resid - resid.mean(axis=(1, 2), keepdims=True)  # up to a constant per unit
    scale = np.abs(l30 - l30.max(axis=(1, 2), keepdims=True)).max()
    print(f"\n{prior}: P = {p_el}, largest residual {np.abs(resid).max():.2e} of a ln p range {scale:.3g}, "
          f"flat-prior tilt over the grid {p_el * (bs[-1] - bs[0]) * np.log(30 / 23):.1f}")
    assert np.abs(resid).max() < 1e-8 * max(scale, 1.0)
    if prior == "flat":  # the tilt is there and far above the check's precision
        assert p_el * (bs[-1] - bs[0]) * np.log(30 / 23) > 10


def test_near_bound_definition():
    """Units whose posterior-mean index lies within one prior sigma of a bound, per parameter."""
    obs = synthetic_sky(1, seed=44).observation
    sm, o = build_model(ModelConfig(), obs)
    geom = make_geometry(1, 1, False)
    lo, hi = sm.support.T  # synchrotron [-4.5, -1.5] (sigma 0.3), dust [-1, 4] (sigma 0.5)
    mean = np.tile(sm.prior_mean, (geom.n_units, 1))
    mean[0, 0] = hi[0] - 0.29  # inside one sigma of the upper bound: counted
    mean[1, 0] = hi[0] - 0.31  # outside: not counted
    mean[2, 1] = lo[1] + 0.1   # dust at its lower bound
    mean[2, 0] = lo[0] + 0.2   # and synchrotron too (one unit)
    mean[geom.n_patch + 3, 1] = hi[1] - 0.4  # a U unit
    out = near_bound(sm, geom, mean)
    assert out["units_near_bound"] == 3
    assert out["units_near_bound_by_parameter"] == {"synchrotron_beta_Q": 2, "synchrotron_beta_U": 0,
                                                    "dust_beta_Q": 1, "dust_beta_U": 1}


@pytest.mark.parametrize("realizations", [1, pytest.param(5, marks=pytest.mark.slow)])
def test_patches_acceptance_small(realizations):
    """CI-sized version of issue 9's acceptance ensembles (the Nside-16 ones: docs/patches.md).

    Test 1 (uniform indices) at Nside 8 (one realization; five in the slow variant), indices on Nside-1 and Nside-2
    patches with the default (Jeffreys) amplitude prior: no unit's posterior-mean index within one
    prior sigma of a support bound, no more 3-sigma outliers than chance allows (truth -3 and 1.5
    everywhere), and a CMB residual no worse than the per-pixel fit's in Q and in U.
    """
    from scipy.stats import poisson

    from fgbias.sky.simulate import simulate

    case = get_case("1")
    n_far, n_z = 0, 0
    for k in range(realizations):
        sky = simulate(case, 0.1, 2012, nside=8, realization=k)
        keep = sky.mask > 0.5
        pix = separate(sky.observation, case.model, n_samples=0)
        rms_pix = np.sqrt(np.mean((pix.cmb.mean - sky.cmb)[:, keep] ** 2, axis=1))
        for nb in (1, 2):
            res = separate(sky.observation, case.model.model_copy(update={"nside_beta": nb}), n_samples=0)
            assert res.model.amplitude_prior.name == "jeffreys"
            assert res.diagnostics["units_near_bound"] == 0, (k, nb)
            post = res.posterior
            truth = np.array([-3.0, 1.5])
            z = (post.beta_mean - truth) / np.sqrt(np.diagonal(post.beta_cov, axis1=1, axis2=2))
            n_far += int(np.sum(np.abs(z) > 3))
            n_z += z.size
            rms = np.sqrt(np.mean((res.cmb.mean - sky.cmb)[:, keep] ** 2, axis=1))
            assert np.all(rms <= rms_pix * 1.02), (k, nb, rms, rms_pix)
    # at least this many outliers happens by chance with probability > 1%
    assert poisson.sf(n_far - 1, 0.0027 * n_z) > 0.01 if n_far else True
