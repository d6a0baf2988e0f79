"""Benchmark of the pixel likelihood: Nside 16 with the 74% P06-like mask (n = 4546).

Times, in seconds, on a CMB (r = 0.1, tau = 0.1) plus white-noise map with diagonal N:

``geometry_s``        the signal-covariance geometry and Wigner tables (once per mask);
``r_setup_s``         S_scalar, S_tensor, Cholesky, reduction and eigendecomposition;
``r_per_point_s``     each further r value (O(n));
``r_curve_s``         a full r likelihood (>= 1000 points, summary included; target <= 20 s);
``r_brute_per_point_s``  one r value by Cholesky, for comparison;
``tau_per_point_s``, ``tau_curve_s``  the tau likelihood on the 35 shipped values (target <= 60 s).

``load_average`` is the machine's 1-minute load when the benchmark started: dense linear
algebra slows down several-fold when another process competes for the cores.
"""

from __future__ import annotations

import os
import time

import numpy as np

#: Targets of the issue on the 2-core reference machine (seconds).
TARGET_R_CURVE_S = 20.0
TARGET_TAU_CURVE_S = 60.0
#: White noise per Q/U pixel [uK_CMB] (about the combined Planck-like sensitivity at Nside 16
#: inflated by foreground marginalization).
NOISE_UK = 0.4


def _problem(nside: int, seed: int = 2024):
    from fgbias.products import CMBCovariance
    from fgbias.seeds import stream
    from fgbias.sky.cmb import cmb_realization
    from fgbias.sky.mask import p06like_mask

    npix = 12 * nside**2
    mask = p06like_mask(nside, 0.74)
    cmb = cmb_realization(nside, 0.1, seed)
    m = cmb + NOISE_UK * stream(seed, "noise", 0, "bench").standard_normal((2, npix))
    cov = CMBCovariance("diagonal", np.full((2, npix), NOISE_UK**2))
    return m, cov, mask


def run(quick: bool = False) -> dict:
    """Time the likelihood stages; ``quick`` uses Nside 8 (n = 1136)."""
    from fgbias.likelihood.pixlike import PixelLikelihood
    from fgbias.likelihood.signal import clear_geometry_cache

    nside = 8 if quick else 16
    load = os.getloadavg()[0]
    m, cov, mask = _problem(nside)
    clear_geometry_cache()
    t0 = time.perf_counter()
    lik = PixelLikelihood(m, cov, mask)
    t_geo = time.perf_counter() - t0

    t0 = time.perf_counter()
    curve = lik.r_curve(tau=0.1)
    summary = curve.summary()
    t_rcurve = time.perf_counter() - t0
    fac = lik.r_factor(0.1)

    many = np.linspace(0.0, 0.5, 20001)
    t0 = time.perf_counter()
    curve.exact(many)
    t_point = (time.perf_counter() - t0) / many.size

    r_brute = (0.0, 0.1, 0.2)
    t0 = time.perf_counter()
    for r in r_brute:
        lik.log_likelihood(r, 0.1)
    t_brute = (time.perf_counter() - t0) / len(r_brute)

    t0 = time.perf_counter()
    tcurve = lik.tau_curve(r=0.1)
    tsum = tcurve.summary()
    t_tau = time.perf_counter() - t0

    return {
        "nside": nside,
        "n": int(lik.n),
        "n_pixels": int(lik.pixels.size),
        "load_average_1min": float(load),
        "geometry_s": float(t_geo),
        "geometry_mbytes": float(lik.geometry.nbytes / 1e6),
        "r_setup_s": float(fac.setup_s),
        "r_points": int(curve.values.size),
        "r_per_point_s": float(t_point),
        "r_curve_s": float(t_rcurve),
        "r_curve_with_geometry_s": float(t_rcurve + t_geo),
        "r_brute_per_point_s": float(t_brute),
        "tau_points": int(tcurve.values.size),
        "tau_per_point_s": float(t_tau / tcurve.values.size),
        "tau_curve_s": float(t_tau),
        "target_r_curve_s": TARGET_R_CURVE_S,
        "target_tau_curve_s": TARGET_TAU_CURVE_S,
        "r_curve_within_target": bool(t_rcurve + t_geo <= TARGET_R_CURVE_S),
        "tau_curve_within_target": bool(t_tau <= TARGET_TAU_CURVE_S),
        "r_summary": {k: summary[k] for k in ("mean", "sigma", "ml", "upper95")},
        "tau_summary": {k: tsum[k] for k in ("mean", "sigma", "ml")},
    }
