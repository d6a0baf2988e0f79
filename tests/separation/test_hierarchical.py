"""Index priors learned from the data (issue 9, item 5): empirical Bayes for N(mu, s).

Reference: the population the synthetic skies' indices are drawn from.  With indices drawn from
N(mu*, s*) per unit the learned mean must be within 4 standard errors of mu*, where the standard
error is sqrt((s*^2 + v) / n_units) with v the median posterior variance of a unit under the
model's own wide prior (the data's information about one unit; the spread of a unit's estimate
about mu*), and the learned width within 4 standard errors of s* (standard error of a variance
estimate from n_units values, propagated to s).  With identical indices in every unit
(test 1's sky) the width must go to its floor and the evidence must favour the learned prior.
"""

from __future__ import annotations

import numpy as np

from fgbias.config import ModelConfig
from fgbias.separation import separate
from fgbias.separation.hierarchical import S_MIN
from fgbias.separation.synthetic import synthetic_sky


def _check(res, wide, name, mu_true, s_true):
    info = res.diagnostics["index_prior"]["parameters"][name]
    n = res.geometry.n_units
    post_var = np.median(np.concatenate([wide.beta_std[f"{name}_{q}"] for q in "QU"]) ** 2)
    se_mu = np.sqrt((s_true**2 + post_var) / n)
    se_s = np.sqrt((s_true**2 + post_var) ** 2 * 2 / n) / (2 * max(s_true, 1e-3))
    print(f"\n{name}: learned {info['mean']:+.4f} +- {info['sigma']:.4f} (truth {mu_true} +- {s_true}; SE {se_mu:.4f}, {se_s:.4f})")
    assert abs(info["mean"] - mu_true) < 4 * se_mu
    return info, se_s


def test_learns_the_population():
    sky = synthetic_sky(4, seed=51, beta_s=("normal", -2.8, 0.15), beta_d=("normal", 1.7, 0.2),
                        sync_range_uk=(3.0, 30.0), dust_range_uk=(3.0, 30.0))
    res = separate(sky.observation, ModelConfig(index_prior="empirical_bayes"), n_samples=0)
    wide = separate(sky.observation, ModelConfig(), n_samples=0)
    for name, mu, s in (("synchrotron_beta", -2.8, 0.15), ("dust_beta", 1.7, 0.2)):
        info, se_s = _check(res, wide, name, mu, s)
        assert abs(info["sigma"] - s) < 4 * se_s
    dg = res.diagnostics["index_prior"]
    assert dg["log_evidence_learned_minus_fixed"] > 0
    # the separation used the learned prior
    assert res.model.prior_mean[0] == dg["parameters"]["synchrotron_beta"]["mean"]


def test_identical_indices_drive_the_width_to_its_floor():
    sky = synthetic_sky(4, seed=52, beta_s=("uniform", -3.0, -3.0), beta_d=("uniform", 1.5, 1.5),
                        sync_range_uk=(3.0, 30.0), dust_range_uk=(3.0, 30.0))
    res = separate(sky.observation, ModelConfig(index_prior="empirical_bayes"), n_samples=0)
    wide = separate(sky.observation, ModelConfig(), n_samples=0)
    dg = res.diagnostics["index_prior"]
    for name, mu in (("synchrotron_beta", -3.0), ("dust_beta", 1.5)):
        info, _ = _check(res, wide, name, mu, 0.0)
        assert info["sigma"] < 2 * S_MIN
    assert dg["log_evidence_learned_minus_fixed"] > 10


def test_tabulated_evidence_reproduces_the_exact_optimization():
    """The fast route (one exact run, ln L_u tabulated) against every candidate run exactly."""
    from fgbias.separation.hierarchical import learn_index_prior

    sky = synthetic_sky(4, seed=51, beta_s=("normal", -2.8, 0.15), beta_d=("normal", 1.7, 0.2),
                        sync_range_uk=(3.0, 30.0), dust_range_uk=(3.0, 30.0))
    model = ModelConfig(index_prior="empirical_bayes")
    _, tab = learn_index_prior(model, sky.observation, method="tabulated")
    _, ex = learn_index_prior(model, sky.observation, method="exact")
    for name, p in ex["parameters"].items():
        q = tab["parameters"][name]
        print(f"\n{name}: exact {p['mean']:+.5f} +- {p['sigma']:.5f}, tabulated {q['mean']:+.5f} +- {q['sigma']:.5f}")
        # the optimizer's own tolerance is 1e-3 in the hyperparameters
        assert abs(p["mean"] - q["mean"]) < 2e-3 and abs(p["sigma"] - q["sigma"]) < 2e-3
    # the tabulated ln Z at the learned and the fixed prior, against the exact sampler's
    assert abs(tab["tabulated_minus_exact_learned"]) < 0.05 and abs(tab["tabulated_minus_exact_fixed"]) < 0.05
    assert abs(tab["log_evidence_learned"] - ex["log_evidence_learned"]) < 0.05
    assert tab["evidence_method"] == "tabulated" and ex["evidence_method"] == "exact"


def test_unknown_method_is_refused_before_any_computation():
    import pytest

    from fgbias.errors import ConfigError
    from fgbias.separation.hierarchical import learn_index_prior

    sky = synthetic_sky(4, seed=51)
    with pytest.raises(ConfigError, match="unknown empirical-Bayes method"):
        learn_index_prior(ModelConfig(index_prior="empirical_bayes"), sky.observation, method="newton")
