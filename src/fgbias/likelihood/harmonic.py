"""The harmonic (f_sky) approximation of the r likelihood, beside the exact pixel one (issue 22).

Why.  Forecasts of foreground residuals for B-mode missions (fgbuster's ``xForecast``, the
LiteBIRD PTEP forecasts) replace the pixel likelihood by a Gaussian likelihood of the power
spectra with ``nu_l = f_sky (2l + 1) / 2`` modes per multipole.  fgbias has the exact pixel
likelihood, so for the same maps it can say where that approximation holds: this module gives
the approximation's Fisher error of r and the r shift a residual map causes, to set beside the
pixel-domain ones of :func:`fgbias.likelihood.residual.residual_r_shift` and the measured bias.

Derivation.  Per multipole and spectrum X in (EE, BB), with the data's spectrum
``C^X_l = w_l^2 (C^{s,X}_l + r C^{t,X}_l) + N_l`` (``w_l`` the HEALPix polarization pixel window,
``C^s`` the lensed scalar spectra at the likelihood's ``A_lens``, ``C^t`` the tensor spectra at
``r = 1``, both at ``tau``), the Gaussian spectrum likelihood has the Fisher information::

    F = sum_l sum_X nu_l (w_l^2 C^{t,X}_l / C^X_l)^2,          sigma(r) = F^(-1/2),

and a residual whose spectra ``C^{R,X}_l`` add to the data moves its maximum, to first order
(the expected score over the Fisher information; the pixel formula ``R^T Z B Z R / tr(ZBZB)``
with ``Z`` and ``B`` diagonal in ``(l, m)`` and the modes counted by ``f_sky``), by::

    delta r = F^-1 sum_l sum_X nu_l w_l^2 C^{t,X}_l C^{R,X}_l / (C^X_l)^2.

What it takes from the maps: the white-noise level ``N_l = Omega_pix sigma^2`` with
``sigma^2`` the mean Q/U noise variance over the unmasked pixels (the hand-off covariance's
diagonal), and ``C^{R,X}_l`` the pseudo-spectrum of the masked mean residual (``healpy.anafast``)
divided by ``f_sky`` (the mean of the binary mask), less ``N_l / n`` (the noise left in a mean
of ``n`` realizations), for ``2 <= l <= 3 Nside - 1`` (anafast's range; above it the noise
dominates the r information at these Nside).

What it neglects, and the pixel likelihood keeps: the mask's mode coupling (E-to-B leakage and
the correlation of neighbouring multipoles at low l, where the reionization bump is), the
anisotropy of the noise (foreground-bright pixels have larger separation errors), and the
non-Gaussian shape of the likelihood at low l.  These are the differences the comparison
measures.

Units: maps in uK_CMB (Q, U; COSMO, RING), spectra in uK_CMB^2, r dimensionless.
"""

from __future__ import annotations

import math

import healpy as hp
import numpy as np

from fgbias.errors import FgbiasError
from fgbias.spectra import pixel_window, scalar_tensor

__all__ = ["harmonic_fisher", "harmonic_r_shift"]


def _lrange(nside: int, lmax: int | None = None) -> np.ndarray:
    top = 3 * nside - 1
    if lmax is None:
        lmax = top
    if not (isinstance(lmax, (int, np.integer)) and 2 <= lmax <= top):
        raise FgbiasError(f"lmax must be an integer from 2 to 3 Nside - 1 = {top}, got {lmax!r}")
    return np.arange(2, int(lmax) + 1)


def harmonic_fisher(nside: int, f_sky: float, noise_var: float, r: float, tau: float = 0.1,
                    a_lens: float = 1.0, lmax: int | None = None) -> dict:
    """The f_sky Fisher information of r from EE and BB (module docstring).

    Parameters
    ----------
    nside : int
    f_sky : float
        Observed fraction of the sky, in (0, 1].
    noise_var : float
        Mean white-noise variance per Q or U pixel, uK_CMB^2.
    r, tau, a_lens : float
        The fiducial model of the spectra.
    lmax : int, optional
        The highest multipole counted (default ``3 Nside - 1``, the pixel likelihood's band
        limit): the information of a lower resolution's range from the same noise level, to
        tell what a wider multipole range changes (docs/future_study.md, the Fuskeland section).

    Returns
    -------
    dict
        ``sigma_r`` (``F^-1/2``), ``sigma_r_bb_only`` (BB alone), ``noise_l`` (uK_CMB^2 sr),
        ``lmax``, and the arrays ``ell``, ``weight`` (``nu_l w_l^2 C^t / C^2`` per X, the kernel of
        :func:`harmonic_r_shift`) and ``fisher``.
    """
    if not (0 < f_sky <= 1):
        raise FgbiasError(f"f_sky must be in (0, 1], got {f_sky}")
    if not (math.isfinite(noise_var) and noise_var >= 0):
        raise FgbiasError(f"the noise variance must be finite and >= 0, got {noise_var}")
    ell = _lrange(nside, lmax)
    scalar, tensor = scalar_tensor(tau, interpolate=True, a_lens=a_lens)
    w2 = pixel_window(nside, int(ell[-1]))[1][ell] ** 2
    noise_l = noise_var * 4.0 * math.pi / (12 * nside**2)
    nu = f_sky * (2 * ell + 1) / 2.0
    weight, fisher = {}, {}
    for x in ("ee", "bb"):
        t = w2 * np.asarray(getattr(tensor, x))[ell]
        c = w2 * (np.asarray(getattr(scalar, x))[ell] + r * np.asarray(getattr(tensor, x))[ell]) + noise_l
        weight[x] = nu * t / (c * c)
        fisher[x] = float(np.sum(weight[x] * t))
    f = fisher["ee"] + fisher["bb"]
    return {"sigma_r": 1.0 / math.sqrt(f), "sigma_r_bb_only": 1.0 / math.sqrt(fisher["bb"]), "noise_l": noise_l,
            "lmax": int(ell[-1]), "ell": ell, "weight": weight, "fisher": f}


def harmonic_r_shift(mean_residual: np.ndarray, noise_var: float, mask: np.ndarray, r: float, n_real: int,
                     tau: float = 0.1, a_lens: float = 1.0) -> dict:
    """The r shift a coherent residual causes in the f_sky approximation (module docstring).

    Parameters
    ----------
    mean_residual : ndarray (2, npix)
        Ensemble mean of ``m_k - cmb_k``, Q and U in uK_CMB.
    noise_var : float
        Mean Q/U noise variance of one realization's map over the unmasked pixels, uK_CMB^2.
    mask : ndarray (npix,)
        The likelihood's mask (1 = kept; binary).
    r : float
        Input r of the skies.
    n_real : int
        Realizations in the mean (its noise, ``N_l / n``, is removed from the residual's spectra).
    tau, a_lens : float

    Returns
    -------
    dict
        JSON-able: ``delta_r`` (EE and BB), ``delta_r_bb_only``, ``sigma_r``, ``sigma_r_bb_only``,
        ``f_sky``, ``lmax``, ``noise_l``, ``method``.
    """
    m = np.asarray(mean_residual, dtype=float)
    mk = np.asarray(mask, dtype=float)
    if m.ndim != 2 or m.shape[0] != 2 or mk.shape != m.shape[1:]:
        raise FgbiasError(f"the residual must be (2, npix) with a mask of npix values, got {m.shape} and {mk.shape}")
    if n_real < 1:
        raise FgbiasError(f"n_real must be >= 1, got {n_real}")
    nside = hp.npix2nside(m.shape[1])
    keep = mk > 0.5
    f_sky = float(np.mean(keep))
    fish = harmonic_fisher(nside, f_sky, noise_var, r, tau, a_lens)
    ell = fish["ell"]
    q, u = np.where(keep, m[0], 0.0), np.where(keep, m[1], 0.0)
    cl = hp.anafast([np.zeros_like(q), q, u], lmax=int(ell[-1]), pol=True, use_pixel_weights=False)
    cr = {"ee": cl[1][ell] / f_sky - fish["noise_l"] / n_real, "bb": cl[2][ell] / f_sky - fish["noise_l"] / n_real}
    num = {x: float(np.sum(fish["weight"][x] * cr[x])) for x in ("ee", "bb")}
    f_bb = fish["sigma_r_bb_only"] ** -2
    return {"method": "f_sky Gaussian spectrum likelihood (fgbias.likelihood.harmonic): pseudo-spectra / f_sky, "
                      "white noise at the mean variance, EE and BB, 2 <= l <= 3 Nside - 1",
            "delta_r": (num["ee"] + num["bb"]) / fish["fisher"], "delta_r_bb_only": num["bb"] / f_bb,
            "sigma_r": fish["sigma_r"], "sigma_r_bb_only": fish["sigma_r_bb_only"], "f_sky": f_sky,
            "lmax": fish["lmax"], "noise_l": fish["noise_l"]}
