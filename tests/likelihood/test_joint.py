"""The joint posterior of r and the indices (fgbias.likelihood.joint, issue 8).

References, each independent of the chain:

* brute force: on toy problems small enough to enumerate every index configuration, the exact
  marginal ``p(r | d) ∝ sum_beta prod_u q_u(beta_u) N(m_beta; 0, S(r) + N_beta)`` (dense
  ``slogdet`` and ``inv`` of each 8 x 8 or 5 x 5 matrix) against the Rao-Blackwellized chain;
  the same toys show that the Gaussian (moment-matched) hand-off differs from it by far more than
  the chain's Monte-Carlo error, so the comparison has the power to see a wrong chain;
* the constrained realization's mean and covariance against ``S C^-1 m`` and ``S - S C^-1 S``;
* the r conditional of a real separation (Nside 4) against the dense pixel likelihood of
  :mod:`fgbias.likelihood.pixlike` with the same map and noise (it fixes the signal matrices:
  pixel window, band limit, tau).
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy.integrate import trapezoid

from fgbias.errors import FgbiasError
from fgbias.likelihood import joint as J


def _toy(seed: int, n_units: int, k: int, p: int, masked: bool, offset: float = 0.3, lnq_scale: float = 1.0) -> J.JointProblem:
    """Random signal matrices, and per-node CMB means scattered about one draw of the signal."""
    rng = np.random.default_rng(seed)
    pos = np.arange(n_units * p).reshape(n_units, p)
    if masked:
        pos[-1, -1] = -1
    n = int((pos >= 0).sum())
    a = rng.normal(size=(n, n))
    b = rng.normal(size=(n, n))
    s_s, s_t = 0.3 * a @ a.T / n, 2.0 * b @ b.T / n
    truth = np.zeros(n_units * p)
    truth[:n] = np.linalg.cholesky(s_s + s_t) @ rng.normal(size=n)
    cv = rng.uniform(0.05, 0.4, size=(n_units, k, p))
    cm = (truth.reshape(n_units, p)[:, None, :] + np.sqrt(cv) * rng.normal(size=cv.shape)
          + rng.normal(scale=offset, size=cv.shape))
    return J.JointProblem.single(rng.normal(scale=lnq_scale, size=(n_units, k)), cm, cv, pos, s_s, s_t)


def _configs(prob: J.JointProblem):
    g = prob.groups[0]
    u = np.arange(g.lnq.shape[0])
    ok = g.pos >= 0
    for ks in itertools.product(range(g.lnq.shape[1]), repeat=g.lnq.shape[0]):
        ks = np.array(ks)
        m, v = np.empty(prob.n), np.empty(prob.n)
        m[g.pos[ok]] = g.cm[u, ks][ok]
        v[g.pos[ok]] = g.cv[u, ks][ok]
        yield g.lnq[u, ks].sum(), m, v


def _gaussian_log_density(prob, m, v, r):
    c = prob.s_scalar[None] + r[:, None, None] * prob.s_tensor[None] + np.diag(v)[None]
    _, ld = np.linalg.slogdet(c)
    return -0.5 * ld - 0.5 * np.einsum("i,rij,j->r", m, np.linalg.inv(c), m)


def _brute(prob, r):
    ln = np.array([lq + _gaussian_log_density(prob, m, v, r) for lq, m, v in _configs(prob)])
    p = np.exp(ln - ln.max()).sum(axis=0)
    return p / trapezoid(p, r)


def _moment_matched(prob, r):
    """The Gaussian hand-off of the same toy: the marginal mean and variance of each element."""
    g = prob.groups[0]
    w = np.exp(g.lnq - g.lnq.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    mean = np.einsum("uk,ukp->up", w, g.cm)
    var = np.einsum("uk,ukp->up", w, g.cv + g.cm**2) - mean**2
    ok = g.pos >= 0
    m, v = np.empty(prob.n), np.empty(prob.n)
    m[g.pos[ok]], v[g.pos[ok]] = mean[ok], var[ok]
    ln = _gaussian_log_density(prob, m, v, r)
    p = np.exp(ln - ln.max())
    return p / trapezoid(p, r)


def _tv(a, b, r):
    return 0.5 * trapezoid(np.abs(a - b), r)


@pytest.mark.parametrize("kw", [dict(n_units=8, k=2, p=1, masked=False), dict(n_units=4, k=3, p=2, masked=True)],
                         ids=["per-element", "two-elements-one-masked"])
def test_chain_reproduces_the_brute_force_marginal(kw):
    # a flat prior on [0, 80]: the toys' few data leave a power-law tail, the same for both
    prob = _toy(0, **kw)
    res = J.run_joint(prob, n_iter=1500, burn_in=50, chains=2, seed=3, r_max=80.0, r_step=2e-2)
    d = res.diagnostics
    assert d["rhat"] < 1.05
    exact = _brute(prob, res.r)
    mean_c, mean_e = trapezoid(res.r * res.posterior, res.r), trapezoid(res.r * exact, res.r)
    sd_e = np.sqrt(trapezoid((res.r - mean_e) ** 2 * exact, res.r))
    sd_c = np.sqrt(trapezoid((res.r - mean_c) ** 2 * res.posterior, res.r))
    se = d["mc_se_mean"]
    print(f"\n{kw}: chain {mean_c:.4f} +- {se:.4f} (ESS {d['ess']:.0f}), brute force {mean_e:.4f}; "
          f"sd {sd_c:.4f} / {sd_e:.4f}; TV {_tv(res.posterior, exact, res.r):.4f}")
    assert abs(mean_c - mean_e) < 4 * se
    assert abs(sd_c / sd_e - 1) < 0.05
    assert _tv(res.posterior, exact, res.r) < 0.03


def test_chain_sees_what_the_gaussian_hand_off_misses():
    """Node means spread by 1 (a non-Gaussian CMB posterior): the moment-matched Gaussian hand-off
    is 0.17 away from the exact marginal in total variation, the chain within 0.05 of it."""
    prob = _toy(0, 8, 2, 1, False, offset=1.0, lnq_scale=0.3)
    res = J.run_joint(prob, n_iter=1500, burn_in=50, chains=2, seed=3, r_max=80.0, r_step=2e-2)
    exact = _brute(prob, res.r)
    gauss = _moment_matched(prob, res.r)
    tv_c, tv_g = _tv(res.posterior, exact, res.r), _tv(gauss, exact, res.r)
    mean_c, mean_e = trapezoid(res.r * res.posterior, res.r), trapezoid(res.r * exact, res.r)
    print(f"\nTV chain {tv_c:.4f}, Gaussian {tv_g:.4f}; mean chain {mean_c:.3f} +- {res.diagnostics['mc_se_mean']:.3f}, "
          f"exact {mean_e:.3f}, Gaussian {trapezoid(res.r * gauss, res.r):.3f}")
    assert tv_c < 0.05 < 0.12 < tv_g
    assert abs(mean_c - mean_e) < 4 * res.diagnostics["mc_se_mean"]


def test_constrained_realization_has_the_conditional_moments():
    rng = np.random.default_rng(5)
    n = 4
    a, b = rng.normal(size=(n, n)), rng.normal(size=(n, n))
    s_s, s_t = a @ a.T / n, b @ b.T / n
    nv = rng.uniform(0.2, 1.0, n)
    m = rng.normal(size=n)
    prob = J.JointProblem.single(np.zeros((n, 1)), m[:, None, None], nv[:, None, None], np.arange(n)[:, None], s_s, s_t)
    r = 0.7
    cond = J._Conditional(prob, m, nv, (np.empty((n, n)), np.empty((n, n))))
    sq_s, sq_t = J._psd_sqrt(s_s), J._psd_sqrt(s_t)
    draws = np.array([J.constrained_realization(cond, r, m, nv, sq_s, sq_t, rng) for _ in range(40000)])
    s = s_s + r * s_t
    c = s + np.diag(nv)
    mean = s @ np.linalg.solve(c, m)
    cov = s - s @ np.linalg.solve(c, s)
    se = np.sqrt(np.diag(cov) / draws.shape[0])
    assert np.all(np.abs(draws.mean(axis=0) - mean) < 4.5 * se)
    assert np.allclose(np.cov(draws.T), cov, atol=0.03 * np.max(np.diag(cov)))


def test_conditional_matches_the_dense_pixel_likelihood():
    """r | beta of a real exact separation (Nside 4, test 1) against PixelLikelihood(dense=True)."""
    from fgbias.config import get_case, with_overrides
    from fgbias.likelihood.pixlike import PixelLikelihood
    from fgbias.products import CMBCovariance
    from fgbias.separation import separate
    from fgbias.sky.simulate import simulate

    case = with_overrides(get_case("1"), nside=4)
    sky = simulate(case, r=0.1, seed=11)
    sep = separate(sky.observation, case.model, sampler="exact", n_samples=0, seed=11)
    prob = J.problem_from_separation(sep, sky.mask)
    assert prob.n == 2 * int(sky.mask.sum())
    assert prob.n_units == 2 * int(sky.mask.sum())  # per pixel and Stokes
    nodes = [np.argmax(g.lnq, axis=1) for g in prob.groups]
    m, nv = J._gather(prob, nodes)
    cond = J._Conditional(prob, m, nv, (np.empty((prob.n, prob.n)), np.empty((prob.n, prob.n))))
    # the same map and noise as full-sky arrays for the reference
    pix = np.flatnonzero(sky.mask)
    k = pix.size
    full_m = np.zeros((2, sky.mask.size))
    full_v = np.ones((2, sky.mask.size))
    full_m[0, pix], full_m[1, pix] = m[:k], m[k:]
    full_v[0, pix], full_v[1, pix] = nv[:k], nv[k:]
    ref = PixelLikelihood(full_m, CMBCovariance("diagonal", full_v), sky.mask, dense=True)
    r = np.linspace(0.0, 2.0, 9)
    want = np.array([ref.log_likelihood(x, 0.1)[0][0] for x in r])
    got = cond.log_density(r)
    assert np.allclose(got - got[0], want - want[0], atol=1e-8)
    # and the chain runs end to end on it
    res = J.run_joint(prob, n_iter=4, burn_in=1, chains=2, seed=1, r_max=3.0, r_step=1e-2)
    assert res.posterior.shape == res.r.shape and np.isfinite(res.diagnostics["seconds_per_iteration"])
    assert abs(trapezoid(res.posterior, res.r) - 1) < 1e-9


def test_bad_problems_are_refused():
    s = np.eye(2)
    with pytest.raises(Exception, match="exactly once"):
        J.JointProblem.single(np.zeros((1, 2)), np.zeros((1, 2, 1)), np.ones((1, 2, 1)), np.array([[0]]), s, s)
    with pytest.raises(Exception, match="not positive"):
        J.JointProblem.single(np.zeros((2, 2)), np.zeros((2, 2, 1)), np.zeros((2, 2, 1)), np.array([[0], [1]]), s, s)
    prob = J.JointProblem.single(np.zeros((2, 2)), np.zeros((2, 2, 1)), np.ones((2, 2, 1)), np.array([[0], [1]]), s, s)
    with pytest.raises(Exception, match="n_iter"):
        J.run_joint(prob, n_iter=1)


def test_a_fitted_sky_wide_parameter_is_refused():
    """A separation that fitted T_d or a curvature sky-wide holds it fixed in its grids: the chain
    would ignore its uncertainty, so problem_from_separation refuses it with one line."""
    from types import SimpleNamespace

    fitted = SimpleNamespace(cmb=SimpleNamespace(mask=np.ones(12, bool)), posterior=object(), unit_data=object(),
                             diagnostics={"global_params": {"parameter": "dust_temperature_k"}})
    with pytest.raises(FgbiasError, match="holds the fitted dust_temperature_k at its best value"):
        J.problem_from_separation(fitted)
    assert J.joint_refusal([]) is None
    # fitted per region (no single posterior): the same refusal, not the generic grid message
    regional = SimpleNamespace(cmb=fitted.cmb, posterior=None, unit_data=None, diagnostics=fitted.diagnostics)
    with pytest.raises(FgbiasError, match="holds the fitted dust_temperature_k"):
        J.problem_from_separation(regional)
    with pytest.raises(FgbiasError, match="exact sampler's grids"):
        J.problem_from_separation(SimpleNamespace(cmb=fitted.cmb, posterior=None, unit_data=None, diagnostics={}))


def _run(argv, capsys):
    from fgbias.cli import main

    code = main([str(a) for a in argv])
    return code, capsys.readouterr()


def test_joint_command_writes_its_outputs_and_refuses_bad_input(tmp_path, capsys):
    sim = tmp_path / "sim"
    code, _ = _run(["simulate", "--test", "1", "--out", sim, "--nside", 4, "--r", 0.1, "--seed", 3], capsys)
    assert code == 0
    out = tmp_path / "joint"
    code, cap = _run(["joint", sim, "--out", out, "--iterations", 6, "--burn-in", 2, "--r-max", 4], capsys)
    assert code == 0, cap.err
    assert "ESS" in cap.out and "R-hat" in cap.out
    s = json.loads((out / "r_summary.json").read_text())
    assert s["method"] == "joint" and s["diagnostics"]["chains"] == 2 and "provenance" in s
    assert s["inputs"]["resolved_model"]["synchrotron"] and s["diagnostics"]["n"] > 0
    lines = (out / "r_grid.csv").read_text().splitlines()
    assert lines[0].startswith("#") and "dimensionless" in lines[0] and lines[1] == "r,ln_posterior,posterior"
    assert (out / "r_likelihood.png").stat().st_size > 0
    for bad, what in ((["--iterations", 1], "--iterations"), (["--tau", 0.1234], "--tau"), (["--r-max", -1], "--r-max")):
        target = tmp_path / f"bad{len(what)}"
        code, cap = _run(["joint", sim, "--out", target, *bad], capsys)
        assert code == 2 and what in cap.err and len(cap.err.strip().splitlines()) == 1
        assert not target.exists()
    # a fitted sky-wide parameter would be held at its best value: refused before the separation
    target = tmp_path / "fitted"
    code, cap = _run(["joint", sim, "--case", "Cc", "--out", target], capsys)
    assert code == 2 and "synchrotron_curvature" in cap.err and len(cap.err.strip().splitlines()) == 1
    assert not target.exists()
    code, cap = _run(["joint", sim, "--out", out], capsys)  # exists, no --overwrite
    assert code == 2 and (out / "r_summary.json").exists()
