"""The matched model at LiteBIRD noise returns the input r (issue 21, item 4): slow ensembles.

``fgbias paper --instrument litebird --cases 1,2 --r-inputs 0.001,0 --realizations 30
--noise response,response_sim,marginal --no-tau``: 30 realizations of tests 1 and 2 in the 15
LiteBIRD bands, r_in = 0.001 and 0, three hand-offs on the same maps.  The default hand-off
per pixel (``auto`` -> ``response``) must give an ensemble-mean ML r within 2 SE and 0.2 sigma
of 0.001 with 68% coverage within 2 binomial SE of 0.68, at most 5% spurious 2-sigma detections
at r_in = 0, and chi2/n within its scatter (the checks of :mod:`fgbias.study.ensemble`).  About
an hour on 2 cores; the numbers are quoted in docs/litebird.md.  Measured: test 1 passes every
check; test 2 misses ``unbiased_ml`` (ML r +0.21 sigma at 30 realizations, +0.35 sigma and 3.2 SE at
60: a real +1.6e-4 bias, docs/litebird.md section 4), the open item of issue 21.  The CI-sized guards of the
numerics it rests on are tests/separation/test_narrow_posterior.py and the adaptive-grid tests
of tests/likelihood.
"""

from __future__ import annotations

import pytest

from fgbias.study.paper import StudyConfig, run_paper


@pytest.mark.slow
def test_litebird_matched_model_zero_point(tmp_path) -> None:
    cfg = StudyConfig(cases=("1", "2"), r_inputs=(0.001, 0.0), realizations=30, instrument=("litebird",),
                      noise=("response", "response_sim", "marginal"), tau_likelihood=False)
    res = run_paper(tmp_path / "study", cfg, progress=False)
    stats = {(s["case"], s["r_input"], s["noise"]): s for s in res["ensemble"]}
    for case in ("1", "2"):
        for noise in ("response", "response_sim"):
            hi = stats[(case, 0.001, noise)]
            assert hi["checks"]["unbiased_ml"], (case, noise, hi["r_ml"], hi["r_ml_se"], hi["sigma_mean"])
            assert hi["checks"]["coverage68_ok"], (case, noise, hi["coverage68"])
            assert hi["checks"]["chi2_ok"], (case, noise, hi["chi2_per_n"])
            zero = stats[(case, 0.0, noise)]
            assert zero["checks"]["spurious_ok"], (case, noise, zero["spurious_2sigma"])
            assert zero["checks"]["chi2_ok"], (case, noise, zero["chi2_per_n"])
