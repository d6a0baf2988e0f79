"""The matched model at LiteBIRD noise returns the input r (issue 21, item 4): slow ensembles.

``fgbias paper --instrument litebird --cases 1,2 --r-inputs 0.001,0 --realizations 30
--noise response,response_sim,marginal --no-tau``: 30 realizations of tests 1 and 2 in the 15
LiteBIRD bands, r_in = 0.001 and 0, three hand-offs on the same maps.  About an hour on 2 cores;
the numbers are quoted in docs/litebird.md section 4.

* Test 1 (uniform beta_s): the default hand-off per pixel (``auto`` -> ``response``) and
  ``response_sim`` meet every check of :mod:`fgbias.study.ensemble`: ML r within 2 SE and 0.2
  sigma of 0.001, 68% coverage within 2 binomial SE, at most 5% spurious 2-sigma detections at
  r_in = 0, chi2/n within its scatter.
* Test 2 (the model-4 beta_s map fitted per pixel with the N(-3, 0.3) prior) does not: its ML r
  is +1.6e-4 high (5 SE at 60 realizations).  What is asserted is the cause, measured in
  docs/litebird.md section 4.1: a coherent residual (the ensemble mean of m - CMB, chi2 far
  above its degrees of freedom) whose predicted r shift (:mod:`fgbias.likelihood.residual`)
  accounts for the measured bias within the errors.
* The remedy of section 4.2 (``test_litebird_test2_sky_on_patches``): test 2's sky with one index
  per Nside-8 patch common to Q and U (docs/results/studies/case_2p8q.toml), 60 realizations
  (about 40 minutes): no excess of spurious detections, calibrated coverage and chi2/n, and a
  coherent residual whose predicted shift is below 0.2 sigma at both input r, the measured bias
  being consistent with it.

The CI-sized guards of the numerics it rests on are tests/separation/test_narrow_posterior.py,
the adaptive-grid tests of tests/likelihood and tests/likelihood/test_residual.py.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from fgbias.study.paper import StudyConfig, run_paper

STUDIES = Path(__file__).resolve().parents[2] / "docs" / "results" / "studies"


def _consistent_with_residual(s: dict) -> bool:
    """The measured ML bias lies within 2 combined standard errors of the residual's prediction."""
    q = s["residual"]
    return abs((s["r_ml"] - s["r_input"]) - q["delta_r"]) < 2 * math.hypot(s["r_ml_se"], q["delta_r_se"])


@pytest.mark.slow
def test_litebird_matched_model_zero_point(tmp_path) -> None:
    cfg = StudyConfig(cases=("1", "2"), r_inputs=(0.001, 0.0), realizations=30, instrument=("litebird",),
                      noise=("response", "response_sim", "marginal"), tau_likelihood=False)
    res = run_paper(tmp_path / "study", cfg, progress=False)
    stats = {(s["case"], s["r_input"], s["noise"]): s for s in res["ensemble"]}
    for noise in ("response", "response_sim"):
        hi = stats[("1", 0.001, noise)]
        assert hi["checks"]["unbiased_ml"], (noise, hi["r_ml"], hi["r_ml_se"], hi["sigma_mean"])
        assert hi["checks"]["coverage68_ok"], (noise, hi["coverage68"])
        assert hi["checks"]["chi2_ok"], (noise, hi["chi2_per_n"])
        zero = stats[("1", 0.0, noise)]
        assert zero["checks"]["spurious_ok"], (noise, zero["spurious_2sigma"])
        assert zero["checks"]["chi2_ok"], (noise, zero["chi2_per_n"])
    # test 2: the bias is a residual every realization shares, and it explains the bias
    for r_in in (0.0, 0.001):
        s = stats[("2", r_in, "response")]
        assert s["residual"]["p_value"] < 1e-6 and s["residual"]["delta_r"] > 0, s["residual"]
        assert _consistent_with_residual(s), (r_in, s["r_ml"], s["r_ml_se"], s["residual"])
    assert stats[("1", 0.0, "response")]["checks"]["residual_r_ok"]


@pytest.mark.slow
def test_litebird_test2_sky_on_patches(tmp_path) -> None:
    from fgbias.study.studyfile import load_study

    cfg = dataclasses.replace(load_study(STUDIES / "study_2pq.toml"), cases=("2", str(STUDIES / "case_2p8q.toml")))
    res = run_paper(tmp_path / "study", cfg, progress=False)
    stats = {(s["case"], s["r_input"]): s for s in res["ensemble"] if s["noise"] == "auto"}
    zero, hi = stats[("2p8q", 0.0)], stats[("2p8q", 0.001)]
    assert zero["handoff"] == "response_sim"
    assert zero["checks"]["spurious_ok"] and zero["checks"]["chi2_ok"], zero
    assert abs(zero["r_ml"]) < 2 * zero["r_ml_se"], zero
    assert hi["checks"]["coverage68_ok"] and hi["checks"]["chi2_ok"], hi
    for s in (zero, hi):
        assert s["checks"]["residual_r_ok"], s["residual"]
        assert _consistent_with_residual(s), (s["r_input"], s["r_ml"], s["r_ml_se"], s["residual"])
    # the per-pixel fit of the same skies keeps its bias (the comparison is not vacuous)
    assert not stats[("2", 0.0)]["checks"]["residual_r_ok"]
