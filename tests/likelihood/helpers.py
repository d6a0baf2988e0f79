"""Helpers of the likelihood tests: simulated CMB + white-noise skies with known N."""

from __future__ import annotations

import numpy as np

from fgbias.products import CMBCovariance
from fgbias.seeds import stream
from fgbias.sky.cmb import cmb_realization


def white_noise_ensemble(nside: int, r: float, sigma: float, n_real: int, seed: int, tau: float = 0.1,
                         a_lens: float = 1.0):
    """``n_real`` maps (n_real, 2, npix) of the simulator's CMB (r, tau, lensing amplitude
    ``a_lens``) plus white noise ``sigma`` uK.

    The CMB comes from :func:`fgbias.sky.cmb.cmb_realization` (the simulator's own generator and
    streams); the noise from the ``noise`` stream with an extra key, so it is independent of it.
    """
    npix = 12 * nside**2
    maps = np.empty((n_real, 2, npix))
    for i in range(n_real):
        noise = sigma * stream(seed, "noise", i, "likelihood-test").standard_normal((2, npix))
        maps[i] = cmb_realization(nside, r, seed, realization=i, tau=tau, a_lens=a_lens) + noise
    return maps


def diagonal_cov(nside: int, sigma: float) -> CMBCovariance:
    return CMBCovariance("diagonal", np.full((2, 12 * nside**2), float(sigma) ** 2))
