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


def exact_chi2_from_tau_curve(likedir: Path, noise: str, r: float, tau: float,
                              sepdir: Path | None = None) -> float | None:
    """``chi2_per_n`` at ``(r, tau)`` from a tau likelihood folder, where that curve is exact there.

    The tau likelihood of the same map and hand-off at fixed ``r`` has already factorized
    ``S(r, tau_0) + N`` (its low-rank form is exact at ``tau_0`` and at its dense nodes; the
    dense form everywhere), so the diagnostic need not factorize it again.  Returns None when
    the folder is for another separation (``sepdir``, when given), hand-off or r, was computed
    with a regularization, or the curve is not exact at ``tau``.
    """
    import json

    from fgbias.likelihood.cli import read_grid

    likedir = Path(likedir)
    try:
        s = json.loads((likedir / "tau_summary.json").read_text())
    except (OSError, ValueError):
        return None
    inputs = s.get("inputs", {})
    if float(inputs.get("regularization_uK2", 0.0)) != 0.0:
        return None
    if sepdir is not None and inputs.get("sepdir") != str(Path(sepdir).resolve()):
        return None
    timing = s.get("timing", {})
    exact_at = [float(t) for t in timing.get("exact_at", [])]
    if (s.get("noise") != noise or s.get("fixed", {}).get("r") is None or abs(float(s["fixed"]["r"]) - r) > 1e-12
            or not (timing.get("method") == "dense" or any(abs(t - tau) < 1e-9 for t in exact_at))):
        return None
    grid = read_grid(likedir / "tau_grid.csv")
    at = np.flatnonzero(np.abs(grid["tau"] - tau) < 1e-9)
    if "chi2_per_n" not in grid or at.size == 0:
        return None
    return float(grid["chi2_per_n"][at[0]])


def diagnose(simdir: Path, sepdir: Path, noise: str, r: float, tau: float = 0.1,
             tau_likedir: Path | None = None) -> dict:
    """chi2/n under ``S(r, tau) + N`` and the binned standardized residuals (see the module docstring).

    ``tau_likedir``: a tau likelihood folder of the same separation (:func:`exact_chi2_from_tau_curve`),
    whose exact value at ``(r, tau)`` is used instead of a Cholesky of ``S + N`` of its own
    (one n x n factorization per cell fewer in the study; equal to round-off).
    """
    from fgbias.io import nside_of_length, read_map
    from fgbias.likelihood.cli import _read_inputs
    from fgbias.likelihood.pixlike import PixelLikelihood, _mask_pixels
    from fgbias.units import MAP_UNIT

    cmb, cov, mask, _ = _read_inputs(Path(sepdir), None, noise)
    truth = read_map(Path(simdir) / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    chi2 = None if tau_likedir is None else exact_chi2_from_tau_curve(Path(tau_likedir), noise, r, tau, sepdir)
    if chi2 is None:
        lik = PixelLikelihood(cmb, cov, mask)
        chi2 = float(np.ravel(lik.chi2(r=r, tau=tau))[0])
        keep = lik.pixels
    else:
        keep = _mask_pixels(mask, cmb.shape[-1], nside_of_length(cmb.shape[-1], "CMB map"))
    n = 2 * keep.size
    z = ((cmb - truth) / np.sqrt(cov.variance))[:, keep].ravel()
    snr = foreground_snr(Path(simdir))[:, keep].ravel()
    return {"noise": noise, "r_input": float(r), "tau": float(tau), "n": int(n), "chi2_per_n": chi2,
            "chi2_per_n_expected_sd": float(np.sqrt(2.0 / n)), "z_mean": float(z.mean()),
            "z2_mean": float(np.mean(z**2)), "residual_ms_uK2": float(np.mean(((cmb - truth)[:, keep]) ** 2)),
            "noise_mean_var_uK2": float(cov.variance[:, keep].mean()), "z2_bins": residual_bins(z, snr)}
