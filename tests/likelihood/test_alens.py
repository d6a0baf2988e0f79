"""Issue 21, item 4: the lensing amplitude A_lens in the signal covariance, as the simulator
draws it (the lensed scalar BB times A_lens, EE unchanged).

Nside 8, the 74% mask, 0.01 uK of white noise per pixel (LiteBIRD class, where the lensing B
modes dominate the B power and sigma(r) ~ 4e-4), r = 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.errors import FgbiasError
from fgbias.likelihood import PixelLikelihood, signal_covariance
from fgbias.sky.mask import p06like_mask
from fgbias.spectra import scalar_tensor

from .helpers import diagonal_cov, white_noise_ensemble

NSIDE = 8
SIGMA = 0.01
N_MAPS = 4


def test_signal_covariance_scales_the_lensing_b_modes():
    mask = p06like_mask(NSIDE)
    pix = np.flatnonzero(mask)
    m = white_noise_ensemble(NSIDE, 0.0, SIGMA, 1, seed=3)[0]
    cov = diagonal_cov(NSIDE, SIGMA)
    s, t = scalar_tensor(0.1)
    noise = SIGMA**2 * np.eye(2 * pix.size)
    for a in (0.0, 0.3, 1.0):
        lik = PixelLikelihood(m, cov, mask, a_lens=a)
        assert lik.a_lens == a
        got = lik.total_covariance(0.05, 0.1) - noise
        ref = signal_covariance(NSIDE, pix, s.ee + 0.05 * t.ee, a * s.bb + 0.05 * t.bb)
        assert np.max(np.abs(got - ref)) < 1e-12 * np.max(np.abs(ref))
    assert PixelLikelihood(m, cov, mask, a_lens=0.3).r_curve().fixed == {"tau": 0.1, "a_lens": 0.3}
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(FgbiasError, match="a_lens must be a finite number >= 0"):
            PixelLikelihood(m, cov, mask, a_lens=bad)


def test_matching_a_lens_is_unbiased_and_a_wrong_one_biases_r_low():
    """Maps simulated with A_lens = 0.3 and r = 0: the likelihood with A_lens = 0.3 finds ML r
    consistent with 0; with A_lens = 1 it expects 0.7 of the lensing B power that the maps lack
    and pulls r low, map by map (the same maps, so the comparison is paired): the ML, the
    posterior mean and the 95% upper limit all drop.  At r = 0 the drop is bounded by r_min,
    where S + N stops being positive definite (-1.1e-4 and -1.6e-4 here), so it is about one
    likelihood width (measured: ML -0.5e-4 to -1.1e-4, widths 8.5e-5); at r = 0.002 the same
    maps give ML 0.0007 lower, 1.2 sigma (checked by hand, not here).
    """
    mask = p06like_mask(NSIDE)
    maps = white_noise_ensemble(NSIDE, 0.0, SIGMA, N_MAPS, seed=41, a_lens=0.3)
    cov = diagonal_cov(NSIDE, SIGMA)
    out = {}
    for a in (0.3, 1.0):
        lik = PixelLikelihood(maps[0], cov, mask, a_lens=a, dense=True)
        sums = [c.summary() for c in lik.r_curves(maps, tau=0.1)]
        # the likelihood's width about its maximum: half the likelihood-ratio 68% interval
        out[a] = {k: np.array([s[k] for s in sums]) for k in ("ml", "mean", "upper95")}
        out[a]["width"] = np.array([0.5 * (s["lr_interval68"][1] - s["lr_interval68"][0]) for s in sums])
        assert min(s["grid"]["points_per_sigma"] for s in sums) >= 30
    good, bad = out[0.3], out[1.0]
    # the scale: the median width (one map's ML sits on the spike of ln L next to r_min, and its
    # own width is tiny)
    scale = float(np.median(good["width"]))
    # matched: each ML within 3 widths of 0, and their mean within 3 / sqrt(N)
    assert np.all(np.abs(good["ml"]) < 3 * scale), good
    assert abs(good["ml"].mean()) < 3 * scale / np.sqrt(N_MAPS), good
    # mismatched: lower on every map, by half a width or more on average
    for key in ("ml", "mean", "upper95"):
        assert np.all(bad[key] < good[key]), (key, good, bad)
    assert np.mean(bad["ml"] - good["ml"]) < -0.5 * scale, (good, bad)
    assert bad["ml"].mean() < -scale / np.sqrt(N_MAPS), bad
