"""The linear-response hand-off (fgbias.separation.response) against independent references.

* finite differences: ``J = dE[a_cmb | d]/dd`` by central differences of the whole separation
  (grids re-adapted at every step), ``N_fd = sum_c J_c^2 sigma_c^2``, per pixel and with Q/U
  common indices (2x2 blocks);
* fixed indices: the response covariance equals the GLS variance (= the marginal one);
* Monte Carlo over noise: one sky (test 1's, indices at the prior means: the regime where the
  marginal covariance is too large), B noise realizations, the empirical variance of the
  posterior-mean map against the response covariance; the marginal covariance fails the same
  check (the test has the power to see the bug it guards);
* parametric bootstrap: noise re-drawn around the *fitted* sky (no truth used), re-separated.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgbias.config import ModelConfig, get_case
from fgbias.observation import Observation
from fgbias.separation import separate
from fgbias.separation.response import response_covariance
from fgbias.separation.synthetic import synthetic_sky
from fgbias.sky.simulate import simulate


def _shifted(obs: Observation, c: int, stokes: int | None, eps: float) -> Observation:
    maps = obs.maps.copy()
    if stokes is None:
        maps[c] += eps
    else:
        maps[c, stokes] += eps
    return dataclasses.replace(obs, maps=maps)


@pytest.mark.parametrize("qu_common", [False, True])
def test_response_equals_finite_differences(qu_common):
    sky = synthetic_sky(2, seed=5, qu_common_beta=qu_common)
    obs = sky.observation
    model = ModelConfig(qu_common=qu_common)
    res = separate(obs, model, n_samples=0)
    cov = res.covariance("response").dense()
    npix = obs.npix
    # every unit is independent, so shifting a channel's map in all pixels at once gives each
    # element's derivative with respect to its own unit's data
    jac = np.zeros((2 * npix, len(obs.channels), 2))  # d m_e / d d_(c, stokes of the same pixel)
    for c in range(len(obs.channels)):
        for st in range(2):
            eps = 1e-3 * float(obs.sigma[c, st].min())
            up = separate(_shifted(obs, c, st, eps), model, n_samples=0).cmb.mean.reshape(-1)
            dn = separate(_shifted(obs, c, st, -eps), model, n_samples=0).cmb.mean.reshape(-1)
            jac[:, c, st] = (up - dn) / (2 * eps)
    sig2 = obs.sigma[:, :, 0] ** 2  # (C, 2): uniform per channel and Stokes here
    q = np.arange(npix)
    jq = jac[q]  # element Q_p
    ju = jac[q + npix]  # element U_p
    # the derivative of Q_p with respect to U-data of the same pixel vanishes unless indices are common
    var_q = np.sum(jq**2 * sig2[None], axis=(1, 2))
    var_u = np.sum(ju**2 * sig2[None], axis=(1, 2))
    cov_qu = np.sum(jq * ju * sig2[None], axis=(1, 2))
    np.testing.assert_allclose(np.diag(cov)[:npix], var_q, rtol=2e-4)
    np.testing.assert_allclose(np.diag(cov)[npix:], var_u, rtol=2e-4)
    if qu_common:
        np.testing.assert_allclose(cov[q, q + npix], cov_qu, rtol=2e-3, atol=2e-4 * np.sqrt(var_q * var_u).max())
        assert np.max(np.abs(cov_qu) / np.sqrt(var_q * var_u)) > 1e-3  # the coupling is really there
    else:
        assert np.max(np.abs(jac[q][:, :, 1])) < 1e-6 * np.max(np.abs(jac[q][:, :, 0]))


def test_response_fixed_indices_is_gls():
    sky = synthetic_sky(4, seed=3)
    model = ModelConfig.model_validate({"synchrotron": {"beta": -3.0}, "dust": {"beta": 1.5}})
    res = separate(sky.observation, model, n_samples=0)
    np.testing.assert_allclose(res.covariance("response").variance, res.cmb.covariance.variance, rtol=1e-12)
    mean, _ = response_covariance(res.model, res.unit_data, res.posterior)
    np.testing.assert_allclose(mean.ravel(), res.posterior.cmb_mean.ravel(), rtol=0, atol=1e-12)


def _noise_ensemble(obs: Observation, noiseless: np.ndarray, model, n: int, seed: int):
    rng = np.random.default_rng(seed)
    means, var_resp, var_marg = [], [], []
    for _ in range(n):
        o = dataclasses.replace(obs, maps=noiseless + obs.sigma * rng.standard_normal(obs.maps.shape))
        r = separate(o, model, n_samples=0)
        means.append(r.cmb.mean)
        var_resp.append(r.covariance("response").variance)
        var_marg.append(r.cmb.covariance.variance)
    return np.array(means), np.mean(var_resp, axis=0), np.mean(var_marg, axis=0)


def _ratio(means: np.ndarray, var: np.ndarray) -> tuple[float, float]:
    """Sum over elements of the Monte-Carlo variance over that of ``var``, and its standard error."""
    b = means.shape[0]
    v_mc = means.var(axis=0, ddof=1)
    ratio = float(v_mc.sum() / var.sum())
    # each element's sample variance has relative error sqrt(2 / (b - 1)); the elements are independent
    w = var.ravel() / var.sum()
    se = float(ratio * np.sqrt(2.0 / (b - 1) * np.sum(w**2)))
    return ratio, se


def test_response_matches_noise_monte_carlo():
    case = get_case("1")
    sky = simulate(case, r=0.0, seed=7, nside=4)
    obs = sky.observation
    means, v_resp, v_marg = _noise_ensemble(obs, sky.total, case.model, 60, seed=11)
    ratio, se = _ratio(means, v_resp)
    ratio_m, se_m = _ratio(means, v_marg)
    print(f"\nMonte Carlo variance / response variance {ratio:.4f} +- {se:.4f}; / marginal {ratio_m:.4f} +- {se_m:.4f}")
    assert abs(ratio - 1) < 3 * se
    assert ratio_m < 1 - 5 * se_m  # the marginal covariance is too large for this sky: the bug this guards


def test_parametric_bootstrap_around_fitted_sky():
    """Noise re-drawn around the posterior-mean model sky (no truth), separated again."""
    case = get_case("1")
    sky = simulate(case, r=0.0, seed=8, nside=4)
    obs = sky.observation
    res = separate(obs, case.model, n_samples=0)
    fitted = fitted_sky(res, obs)
    means, v_resp, _ = _noise_ensemble(obs, fitted, case.model, 60, seed=12)
    ratio, se = _ratio(means, res.covariance("response").variance)
    print(f"\nbootstrap variance / response variance of the data {ratio:.4f} +- {se:.4f}")
    assert abs(ratio - 1) < 3 * se + 0.03  # + the change of N between the data and the fitted sky


def fitted_sky(res, obs: Observation) -> np.ndarray:
    """The posterior-mean model sky in every channel (C, 2, npix), uK_CMB."""
    from fgbias.separation.response import posterior_mean_sky
    from fgbias.units import cmb_to_rj

    s_rj = posterior_mean_sky(res.model, res.unit_data, res.posterior)  # (U, P, C) uK_RJ
    out = np.empty((obs.maps.shape[0], 2 * obs.npix))
    out[:, res.geometry.elem_index.reshape(-1)] = s_rj.reshape(-1, s_rj.shape[-1]).T
    return out.reshape(obs.maps.shape) / cmb_to_rj(obs.freqs_ghz)[:, None, None]


def test_mix_is_the_broadcast_sum_bitwise():
    """The blocked mixing of columns and amplitudes equals ``sum_k col_k[..., None, :] a_k[..., None]``
    (same products, same order) on the shapes the exact sampler gives it: separable index
    columns, a constant CMB column, amplitudes broadcast over P or not."""
    from fgbias.separation.response import _mix

    rng = np.random.default_rng(5)
    for u, g, p in ((1, 161, 2), (6, 21, 1), (3, 9, 2)):
        cols = [rng.standard_normal((u, g, 1, 7)), rng.standard_normal((u, 1, g, 7)), rng.standard_normal((1, 1, 1, 7))]
        amps = [np.broadcast_to(rng.standard_normal((u, g, g, 1)), (u, g, g, p)), rng.standard_normal((u, g, g, p)),
                rng.standard_normal((u, g, g, p))]
        ref = 0.0
        for c, a in zip(cols, amps):
            ref = ref + c[..., None, :] * a[..., None]
        got = _mix(cols, amps)
        assert got.shape == ref.shape == (u, g, g, p, 7) and np.array_equal(got, ref)
