"""Calibration diagnostics of a hand-off on a simulation whose truth is known (issue 8).

For one simulated sky, its separation and one hand-off (:mod:`fgbias.separation.handoff`):

``chi2_per_n``
    ``m^T (S(r_in, tau) + N)^-1 m / n`` of the separated CMB map ``m`` over the ``n`` unmasked
    Q/U values, with ``S`` at the *input* r and tau: ``1 +- sqrt(2/n)`` when ``N`` is the map's
    error covariance and the model matches;
``z2_bins``
    the standardized residuals ``z = (m - s_cmb) / sqrt(N_ii)`` against the true CMB, per
    unmasked pixel and Stokes parameter, binned by the element's foreground signal-to-noise
    ``snr = sqrt(sum_c (f_c / sigma_c)^2)`` (``f_c`` the true total foreground in channel ``c``,
    ``sigma_c`` its noise, both uK_CMB): the mean of ``z^2`` in each bin (1 for a calibrated
    ``N``; below 1 where ``N`` is too large) and the mean of ``z`` (0 without a foreground
    residual).  The bins show *where* a covariance is wrong: the marginal one fails in the
    low-S/N pixels where the index prior dominates.

Uses the truth, so it is a diagnostic of the method, never a method.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Edges of the foreground signal-to-noise bins.
SNR_EDGES = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, np.inf)


def foreground_snr(simdir: Path) -> np.ndarray:
    """``sqrt(sum_c (f_c / sigma_c)^2)`` per pixel and Stokes parameter (2, npix) of a simulation folder."""
    from fgbias.io import read_map
    from fgbias.observation import read_observation
    from fgbias.units import MAP_UNIT

    simdir = Path(simdir)
    obs = read_observation(simdir)
    cmb = read_map(simdir / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    acc = np.zeros_like(cmb)
    for ch, sigma in zip(obs.channels, obs.sigma):
        fg = read_map(simdir / "truth" / ch.name / "total.fits", to_unit=MAP_UNIT).maps - cmb
        acc += (fg / sigma) ** 2
    return np.sqrt(acc)


def residual_bins(z: np.ndarray, snr: np.ndarray, edges=SNR_EDGES) -> list[dict]:
    """Per S/N bin: count, mean z, mean z^2 of the standardized residuals."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (snr >= lo) & (snr < hi)
        k = int(sel.sum())
        out.append({"snr_lo": float(lo), "snr_hi": float(hi), "count": k,
                    "z_mean": float(z[sel].mean()) if k else None, "z2_mean": float((z[sel] ** 2).mean()) if k else None})
    return out


def diagnose(simdir: Path, sepdir: Path, noise: str, r: float, tau: float = 0.1) -> dict:
    """chi2/n under ``S(r, tau) + N`` and the binned standardized residuals (see the module docstring)."""
    from fgbias.io import read_map
    from fgbias.likelihood.cli import _read_inputs
    from fgbias.likelihood.pixlike import PixelLikelihood
    from fgbias.units import MAP_UNIT

    cmb, cov, mask, _ = _read_inputs(Path(sepdir), None, noise)
    truth = read_map(Path(simdir) / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    lik = PixelLikelihood(cmb, cov, mask)
    chi2 = float(np.ravel(lik.chi2(r=r, tau=tau))[0])
    keep = lik.pixels
    z = ((cmb - truth) / np.sqrt(cov.variance))[:, keep].ravel()
    snr = foreground_snr(Path(simdir))[:, keep].ravel()
    return {"noise": noise, "r_input": float(r), "tau": float(tau), "n": int(lik.n), "chi2_per_n": chi2,
            "chi2_per_n_expected_sd": float(np.sqrt(2.0 / lik.n)), "z_mean": float(z.mean()),
            "z2_mean": float(np.mean(z**2)), "residual_ms_uK2": float(np.mean(((cmb - truth)[:, keep]) ** 2)),
            "noise_mean_var_uK2": float(cov.variance[:, keep].mean()), "z2_bins": residual_bins(z, snr)}
