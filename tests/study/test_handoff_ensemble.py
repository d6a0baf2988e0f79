"""The hand-off's calibration over an ensemble, through the study harness (issue 8).

The fast variant (default suite): test 1 (matched model, uniform indices at the prior means)
at Nside 8, 8 realizations, r = 0 and 0.1, both hand-offs side by side on the same maps, through
``run_paper`` (executors, cache, ``ensemble.json``).  It checks that

* the default hand-off (``response``) gives an unbiased maximum-likelihood r at input 0.1
  (within 2 standard errors), a map chi2/n under ``S(r_in) + N`` within its per-map scatter
  ``sqrt(2/n)`` of 1, standardized residuals with <z^2> within 5% of 1, and no excess of
  spurious 2-sigma detections at r = 0;
* the paper's ``marginal`` hand-off fails the same checks on the same maps (r low by more than
  3 standard errors, chi2/n below 1 by more than 3 sqrt(2/n)): the test has the power to catch
  the miscalibration it guards against.

The slow variant is the acceptance run at Nside 16 with 20 realizations (its output is in
docs/results/handoff_ensemble_nside16.md).
"""

from __future__ import annotations

import math

import pytest

from fgbias.study.paper import StudyConfig, quick_config, run_paper


def _stats(res, case, r_in, noise):
    (s,) = [x for x in res["ensemble"] if x["case"] == case and x["r_input"] == r_in and x["noise"] == noise]
    return s


def _print(res):
    for s in res["ensemble"]:
        print(f"\n[{s['case']} r={s['r_input']:g} {s['noise']}] N={s['realizations']} r_mean {s['r_mean']:.4f} +- "
              f"{s['r_mean_se']:.4f}, r_ml {s['r_ml']:.4f} +- {s['r_ml_se']:.4f}, sigma {s['sigma_mean']:.4f}, "
              f"cov68 {s.get('coverage68')}, spurious {s.get('spurious_2sigma')}, chi2/n {s['chi2_per_n']:.4f} +- "
              f"{s['chi2_per_n_se']:.4f}, z2 {s['z2_mean']:.3f}")


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    cfg = quick_config(cases=("1",), realizations=8, noise=("response", "marginal"), tau_likelihood=False, samples=0)
    out = tmp_path_factory.mktemp("ens") / "study"
    res = run_paper(out, cfg, executor="local", workers=2, progress=False)
    _print(res)
    return {**res, "out": out, "cfg": cfg}


def test_response_is_calibrated(ensemble):
    s = _stats(ensemble, "1", 0.1, "response")
    sd = s["chi2_per_n_expected_sd"]
    assert abs(s["r_ml"] - 0.1) < 2 * s["r_ml_se"]
    assert abs(s["chi2_per_n"] - 1) < sd and s["checks"]["chi2_ok"]
    assert abs(s["z2_mean"] - 1) < 0.05
    s0 = _stats(ensemble, "1", 0.0, "response")
    assert abs(s0["r_ml"]) < 2 * s0["r_ml_se"]
    assert s0["checks"]["spurious_ok"]


def test_marginal_fails_the_same_checks(ensemble):
    s = _stats(ensemble, "1", 0.1, "marginal")
    sd = s["chi2_per_n_expected_sd"]
    assert 0.1 - s["r_ml"] > 3 * s["r_ml_se"]
    assert 1 - s["chi2_per_n"] > 3 * sd
    assert not s["checks"]["unbiased_ml"] and not s["checks"]["chi2_ok"]


def test_ensemble_table_and_defaults(ensemble):
    rows = ensemble["rows"]
    assert StudyConfig().noise == ("auto",)
    r1 = [r for r in rows if r["r_input"] == 0.1][0]
    assert r1["noise"] == "response"
    assert set(r1["by_noise"]) == {"response", "marginal"}
    assert r1["r_mean"] == r1["by_noise"]["response"]["r_mean"]
    assert r1["tau_mean"] is None  # --no-tau
    assert all(math.isfinite(s["r_mean"]) for s in ensemble["ensemble"])


@pytest.mark.slow
def test_nside16_acceptance(tmp_path):
    """Issue 8's acceptance run: tests 1 and 2, r = 0 and 0.1, 20 realizations, Nside 16, both hand-offs.

    About 40 minutes on 2 cores (each r likelihood is a dense n = 4546 factorization).  The
    default hand-off must meet every check on both baselines; the marginal one must fail them.
    """
    cfg = StudyConfig(cases=("1", "2"), realizations=20, noise=("response", "marginal"), tau_likelihood=False)
    res = run_paper(tmp_path / "study", cfg, executor="local", workers=2, progress=False)
    _print(res)
    for case in ("1", "2"):
        s = _stats(res, case, 0.1, "response")
        err = abs(s["r_ml"] - 0.1)
        assert err < 2 * s["r_ml_se"] and err < 0.2 * s["sigma_mean"]
        assert s["checks"]["coverage68_ok"]
        assert abs(s["chi2_per_n"] - 1) < s["chi2_per_n_expected_sd"]
        assert _stats(res, case, 0.0, "response")["checks"]["spurious_ok"]
        m = _stats(res, case, 0.1, "marginal")
        assert 0.1 - m["r_ml"] > 3 * m["r_ml_se"]


def test_coherent_residual_output(ensemble):
    """The ensemble's coherent residual (fgbias.likelihood.residual) is the mean of the cells' own
    m - CMB, and its predicted shift the function's on those maps; only the first hand-off has it."""
    import numpy as np

    from fgbias.io import read_map
    from fgbias.likelihood.residual import residual_r_shift
    from fgbias.products import read_cmb_mean, read_covariance
    from fgbias.study.cache import ResultCache
    from fgbias.study.paper import build_tasks

    cfg, out = ensemble["cfg"], ensemble["out"]
    _, cells = build_tasks(cfg)
    cache = ResultCache(out / "cache")
    mine = [c for c in cells if c.r == 0.1]
    assert len({c.residual.key for c in mine}) == 1  # one task for the (case, r)
    res, covs = [], []
    for c in mine:
        sep = cache.load(c.separate.key).path / "separation"
        truth = read_map(cache.load(c.simulate.key).path / "sim" / "truth" / "cmb.fits").maps
        res.append(read_cmb_mean(sep / "cmb_mean.fits") - truth)
        covs.append(read_covariance(sep / "cmb_cov_response.h5"))
    # the research scripts' reader (fgbias.study.cells) finds the same realizations in order
    from fgbias.study.cells import read_realization
    from fgbias.study.studyfile import cell_folders

    found = cell_folders(out, "1", 0.1)
    assert [sep for _, sep in found] == [cache.load(c.separate.key).path / "separation"
                                         for c in sorted(mine, key=lambda c: c.realization)]
    assert np.array_equal(read_realization(*found[0], "response").covariance.variance,
                          read_covariance(found[0][1] / "cmb_cov_response.h5").variance)
    entry = cache.load(mine[0].residual.key)
    written = read_map(entry.path / "residual" / "residual_mean.fits").maps
    assert np.allclose(written, np.mean(res, axis=0), rtol=0, atol=1e-12)
    mask = read_map(sep / "mask.fits", fields=(0,), unit="dimensionless").maps[0]
    direct = residual_r_shift(np.array(res), covs, mask, r=0.1)
    s = _stats(ensemble, "1", 0.1, "response")
    assert s["residual"]["delta_r"] == pytest.approx(direct["delta_r"], rel=1e-10)
    assert s["residual"]["realizations"] == 8 and "residual_r_ok" in s["checks"]
    assert "residual" not in _stats(ensemble, "1", 0.1, "marginal")
    assert "Coherent residual" in (out / "ensemble.md").read_text()
    # the same residual in the harmonic approximation (fgbias.likelihood.harmonic), its noise the
    # mean variance of the realizations' covariances over the unmasked pixels
    from fgbias.likelihood.harmonic import harmonic_r_shift
    from fgbias.likelihood.residual import mean_covariance

    keep = mask > 0.5
    h = harmonic_r_shift(np.mean(res, axis=0), float(np.mean(mean_covariance(covs).variance[:, keep])), mask,
                         r=0.1, n_real=8)
    assert s["residual"]["harmonic"]["delta_r"] == pytest.approx(h["delta_r"], rel=1e-10)
    assert s["residual"]["harmonic"]["sigma_r"] == pytest.approx(h["sigma_r"], rel=1e-12)
    assert "harmonic / pixel Fisher σ(r)" in (out / "ensemble.md").read_text()
