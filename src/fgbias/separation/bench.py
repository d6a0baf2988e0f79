"""Benchmark of the separation (the ``separation`` section of ``fgbias bench``).

Problem: the default one, test 1 simulated at Nside 16 (``fgbias.sky.simulate``, r = 0, seed 1;
Nside 8 with ``quick``): 7 Planck channels, one synchrotron and one dust index per pixel and
Stokes parameter (6144 units of 2 free parameters each), the paper's priors.

Reported (seconds, per second, MB):

* ``exact_mean_cov_s``: wall time of the exact CMB mean + covariance (``separate`` with no
  draws: grid refinement, quadrature, covariance assembly), best and median of 3 runs;
* ``exact_draws_per_s``: full-map independent draws per second (after the grid is built);
* ``gibbs_iterations_per_s``: full-map Gibbs iterations per second;
* ``*_ess_per_s_slowest_cmb_pixel``: bulk ESS (arviz) of the CMB pixel/Stokes element with the
  smallest ESS, divided by the sampler's wall time (exact: grid + draws; gibbs: all iterations
  including burn-in), and their ratio (target >= 100);
* ``peak_traced_mb``: peak memory allocated during each stage (tracemalloc, which sees numpy
  arrays), and ``max_rss_mb`` of the process.

* ``litebird``: the exact mean + covariance of the same sky in the 15 LiteBIRD bands (and with
  test H's off-centre dust prior), timed in the same loop as the Planck one, and their ratio.

Targets (issue 3, this 2-core machine): exact mean + covariance <= 2 s; exact at least 100x
more effective samples per second than gibbs.  Issue 21: the 15-band separation at most 3x the
7-channel one.
"""

from __future__ import annotations

import resource
import statistics
import time
import tracemalloc

import numpy as np


def _problem(quick: bool):
    from fgbias.config import get_case

    case = get_case("1")
    nside = 8 if quick else 16
    try:
        from fgbias.sky.simulate import simulate
    except ModuleNotFoundError:  # pragma: no cover - the simulator ships with the package
        from fgbias.separation.synthetic import synthetic_sky

        return synthetic_sky(nside, seed=1).observation, case.model, "synthetic per-pixel sky"
    return simulate(case, r=0.0, seed=1, nside=nside).observation, case.model, f"test 1, r = 0, seed 1, Nside {nside}"


def _litebird_problem(quick: bool):
    from fgbias.config import get_case, with_overrides
    from fgbias.sky.simulate import simulate

    case = with_overrides(get_case("1"), instrument=["litebird"])
    nside = 8 if quick else 16
    return (simulate(case, r=0.001, seed=7, nside=nside).observation, case.model,
            f"test 1 with the litebird preset (15 bands), r = 0.001, seed 7, Nside {nside}")


def _traced(fn):
    tracemalloc.start()
    try:
        out = fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return out, peak / 2**20


def run(quick: bool = False) -> dict:
    """Run the benchmark; returns a JSON-able dict (see the module docstring)."""
    from fgbias.separation import separate
    from fgbias.separation.gibbs import diagnostics

    obs, model, what = _problem(quick)
    out: dict = {"problem": what, "channels": len(obs.channels), "nside": obs.nside,
                 "units": None, "free_parameters_per_unit": None}

    # the same sky seen by the 15 LiteBIRD bands (issue 21), timed in the same loop as the
    # 7 Planck channels so that the two share the machine's state; and test H's off-centre
    # dust prior on it (narrow posteriors 1 prior sigma from the prior mean)
    lb_obs, lb_model, lb_what = _litebird_problem(quick)
    from fgbias.config import get_case

    times, lb_times, lbh_times = [], [], []
    for _ in range(3):
        t0 = time.perf_counter()
        res = separate(obs, model, n_samples=0)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        lb = separate(lb_obs, lb_model, n_samples=0)
        lb_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        lbh = separate(lb_obs, get_case("H").model, n_samples=0)
        lbh_times.append(time.perf_counter() - t0)
    out["litebird"] = {
        "problem": lb_what, "channels": len(lb_obs.channels),
        "exact_mean_cov_s": min(lb_times), "exact_mean_cov_median_s": statistics.median(lb_times),
        "over_planck": min(lb_times) / min(times), "target_over_planck": 3.0,
        "grid_check_max": lb.diagnostics["grid_check_max"], "mode_gap_max": lb.diagnostics["mode_gap_max"],
        "units_retried": lb.diagnostics["units_retried"], "refinement_levels": lb.grid["refinement_levels"],
        "test_H_prior_exact_mean_cov_s": min(lbh_times),
        "test_H_prior_over_planck": min(lbh_times) / min(times),
        "test_H_prior_grid_check_max": lbh.diagnostics["grid_check_max"],
        "test_H_prior_units_retried": lbh.diagnostics["units_retried"],
        "test_H_prior_chi2_max": float(np.max(lbh.chi2)),
    }
    out.update(units=res.geometry.n_units, free_parameters_per_unit=res.model.n_dim,
               exact_mean_cov_s=min(times), exact_mean_cov_median_s=statistics.median(times),
               exact_grid=res.grid, exact_grid_check_max=res.diagnostics["grid_check_max"],
               target_exact_mean_cov_s=2.0)
    _, out["peak_traced_mb_exact_mean_cov"] = _traced(lambda: separate(obs, model, n_samples=0))

    n_draws = 200 if quick else 1000
    t0 = time.perf_counter()
    ex = separate(obs, model, n_samples=n_draws, seed=1)
    exact_wall = time.perf_counter() - t0
    out["exact_draws"] = n_draws
    out["exact_draws_per_s"] = ex.timings["exact_draws_per_s"]
    out["exact_wall_s"] = exact_wall
    _, ess = diagnostics(ex.samples.cmb)
    out["exact_ess_min_cmb"] = float(np.min(ess))
    # independent draws have ESS = n_draws; the estimator's scatter makes the minimum over
    # thousands of pixels lower (iid normals: about 0.6 n at n = 1000), so the median is shown too
    out["exact_ess_median_cmb"] = float(np.median(ess))
    out["exact_ess_per_s_slowest_cmb_pixel"] = float(np.min(ess)) / exact_wall

    n_keep, chains, burn = (100, 2, 50) if quick else (500, 2, 125)
    t0 = time.perf_counter()
    gb = separate(obs, model, sampler="gibbs", n_samples=n_keep, n_chains=chains, burn_in=burn, seed=1)
    out["gibbs_iterations"] = chains * (n_keep + burn)
    out["gibbs_iterations_per_s"] = gb.timings["gibbs_iterations_per_s"]
    out["gibbs_wall_s"] = gb.timings["gibbs_s"]
    out["gibbs_ess_min_cmb"] = float(np.nanmin(gb.samples.ess["cmb"]))
    out["gibbs_ess_median_cmb"] = float(np.nanmedian(gb.samples.ess["cmb"]))
    out["gibbs_rhat_max_cmb"] = float(np.nanmax(gb.samples.rhat["cmb"]))
    out["gibbs_ess_per_s_slowest_cmb_pixel"] = out["gibbs_ess_min_cmb"] / gb.timings["gibbs_s"]
    out["exact_over_gibbs_ess_per_s"] = out["exact_ess_per_s_slowest_cmb_pixel"] / out["gibbs_ess_per_s_slowest_cmb_pixel"]
    out["target_exact_over_gibbs"] = 100.0
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out
