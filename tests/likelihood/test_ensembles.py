"""Unbiasedness and coverage of the pixel likelihood with no foregrounds.

CMB from the simulator's generator (:func:`fgbias.sky.cmb.cmb_realization`, r and tau = 0.1)
plus white noise with the known diagonal N, on the 74% P06-like mask.  One factorization
serves every realization (the covariance is the same for all).

Tolerances (N realizations):
* mean of the maximum-likelihood estimates within 3 standard errors (s.e. = sample std / sqrt N)
  of the input;
* the central 68% posterior interval covers the input with frequency 0.68 +- 2 sqrt(0.68 0.32 / N);
* r = 0: a spurious "2-sigma detection" (the likelihood-ratio 95% interval, i.e. the 2-sigma
  lower bound, above 0) in at most 5% + 2 sqrt(0.05 0.95 / N) of realizations (Wilks: ~2.3%);
* chi^2 / n at the input is 1 +- sqrt(2/n) per realization: ensemble mean within
  3 sqrt(2/n) / sqrt(N) of 1 and the ensemble scatter within 3 standard errors of sqrt(2/n)
  (relative s.e. of a standard deviation ~ 1 / sqrt(2 (N - 1))).

The slow tests (Nside 16, n = 4546, 200 realizations each) are the issue's acceptance runs;
the fast one (Nside 8, 60 realizations) keeps the same checks in the default suite.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgbias.likelihood import PixelLikelihood
from fgbias.sky.mask import p06like_mask

from .helpers import diagonal_cov, white_noise_ensemble


def _report(name: str, values: dict) -> None:
    print(f"\n[{name}] " + ", ".join(f"{k} = {v:.5g}" if isinstance(v, float) else f"{k} = {v}" for k, v in values.items()))


def run_r_ensemble(nside: int, sigma: float, r_true: float, n_real: int, seed: int):
    mask = p06like_mask(nside)
    maps = white_noise_ensemble(nside, r_true, sigma, n_real, seed)
    lik = PixelLikelihood(maps[0], diagonal_cov(nside, sigma), mask)
    curves = lik.r_curves(maps, tau=0.1)
    sums = [c.summary() for c in curves]
    ml = np.array([s["ml"] for s in sums])
    mean = np.array([s["mean"] for s in sums])
    cover = np.array([s["interval68"][0] <= r_true <= s["interval68"][1] for s in sums])
    lr_cover = np.array([s["lr_interval68"][0] <= r_true <= s["lr_interval68"][1] for s in sums])
    detect = np.array([s["lr_interval95"][0] > 0 and s["lr_intervals_closed"] for s in sums])
    chi2 = lik.chi2(r_true, 0.1, maps)
    out = {
        "nside": nside, "n": lik.n, "realizations": n_real, "r_true": r_true,
        "ml_mean": float(ml.mean()), "ml_se": float(ml.std(ddof=1) / math.sqrt(n_real)),
        "ml_std": float(ml.std(ddof=1)),
        "posterior_mean_mean": float(mean.mean()), "posterior_mean_se": float(mean.std(ddof=1) / math.sqrt(n_real)),
        "sigma_mean": float(np.mean([s["sigma"] for s in sums])),
        "upper95_mean": float(np.mean([s["upper95"] for s in sums])),
        "cover68": float(cover.mean()), "cover68_lr": float(lr_cover.mean()),
        "detections_2sigma": float(detect.mean()),
        "chi2_mean": float(chi2.mean()), "chi2_std": float(chi2.std(ddof=1)), "chi2_expected_std": math.sqrt(2 / lik.n),
        "all_contained": bool(all(s["contained"] for s in sums)),
    }
    return out, lik, maps


def run_tau_ensemble(lik: PixelLikelihood, maps: np.ndarray, r_fixed: float, tau_true: float = 0.1):
    sums = [c.summary() for c in lik.tau_curves(maps, r=r_fixed)]
    n_real = len(sums)
    ml = np.array([s["ml"] for s in sums])
    mean = np.array([s["mean"] for s in sums])
    cover = np.array([s["interval68"][0] <= tau_true <= s["interval68"][1] for s in sums])
    lr_cover = np.array([s["lr_interval68"][0] <= tau_true <= s["lr_interval68"][1] for s in sums])
    return {
        "tau_true": tau_true, "r_fixed": r_fixed, "realizations": n_real,
        "ml_mean": float(ml.mean()), "ml_se": float(ml.std(ddof=1) / math.sqrt(n_real)), "ml_std": float(ml.std(ddof=1)),
        "posterior_mean_mean": float(mean.mean()), "posterior_mean_se": float(mean.std(ddof=1) / math.sqrt(n_real)),
        "sigma_mean": float(np.mean([s["sigma"] for s in sums])),
        "cover68": float(cover.mean()), "cover68_lr": float(lr_cover.mean()),
        "all_contained": bool(all(s["contained"] for s in sums)),
    }


def _check_r(out: dict) -> None:
    n_real = out["realizations"]
    assert out["all_contained"]
    assert abs(out["ml_mean"] - out["r_true"]) < 3 * out["ml_se"]
    if out["r_true"] > 0:
        assert abs(out["cover68"] - 0.68) < 2 * math.sqrt(0.68 * 0.32 / n_real)
    else:
        assert out["detections_2sigma"] <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / n_real)
    _check_chi2(out)


def _check_chi2(out: dict) -> None:
    n_real, expected = out["realizations"], out["chi2_expected_std"]
    assert abs(out["chi2_mean"] - 1) < 3 * expected / math.sqrt(n_real)
    assert abs(out["chi2_std"] / expected - 1) < 3 / math.sqrt(2 * (n_real - 1))


def _check_tau(out: dict) -> None:
    n_real = out["realizations"]
    assert out["all_contained"]
    assert abs(out["ml_mean"] - out["tau_true"]) < 3 * out["ml_se"]
    assert abs(out["cover68"] - 0.68) < 2 * math.sqrt(0.68 * 0.32 / n_real)


def test_unbiased_and_covering_fast():
    # Nside 8, 0.1 uK noise (sigma_r ~ 0.025 at r = 0.1, ~0.004 at r = 0; sigma_tau ~ 0.004)
    out, lik, maps = run_r_ensemble(8, 0.1, 0.1, 60, seed=101)
    _report("fast r=0.1", out)
    _check_r(out)
    tau = run_tau_ensemble(lik, maps, r_fixed=0.1)
    _report("fast tau (r=0.1 maps)", tau)
    _check_tau(tau)
    out0, _, _ = run_r_ensemble(8, 0.1, 0.0, 60, seed=102)
    _report("fast r=0", out0)
    _check_r(out0)


@pytest.mark.slow
def test_unbiased_and_covering_r01_nside16():
    # Nside 16 with the 74% mask (n = 4546); 0.4 uK noise gives sigma_r ~ 0.04 at r = 0.1 and
    # ~0.014 at r = 0, close to the paper's r = 0.09 +- 0.03 and r < 0.03
    out, lik, maps = run_r_ensemble(16, 0.4, 0.1, 200, seed=201)
    _report("Nside 16 r=0.1", out)
    tau = run_tau_ensemble(lik, maps, r_fixed=0.1)
    _report("Nside 16 tau=0.1 (r=0.1 maps, r fixed at 0.1)", tau)
    _check_r(out)
    _check_tau(tau)


@pytest.mark.slow
def test_unbiased_and_no_spurious_detection_r0_nside16():
    out, lik, maps = run_r_ensemble(16, 0.4, 0.0, 200, seed=202)
    _report("Nside 16 r=0", out)
    tau = run_tau_ensemble(lik, maps, r_fixed=0.0)
    _report("Nside 16 tau=0.1 (r=0 maps, r fixed at 0)", tau)
    _check_r(out)
    _check_tau(tau)
