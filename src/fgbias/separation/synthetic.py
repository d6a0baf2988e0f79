"""Synthetic per-pixel skies drawn from the parametric model itself (tests and benchmarks).

Each pixel and Stokes parameter is an independent draw: a CMB amplitude (uK_CMB), power-law
synchrotron and dust amplitudes at their pivots (uK_RJ, log-uniform magnitudes with random
signs, so that the sky spans low and high signal-to-noise), spectral indices drawn from given
distributions, and white noise at the instrument's per-pixel level.  Unlike the full simulator
(:mod:`fgbias.sky`) there are no spatial correlations: every pixel is an independent
realization, which is what calibration tests of the separation want.
"""

from __future__ import annotations

from dataclasses import dataclass

import healpy as hp
import numpy as np

from fgbias.instrument import combine
from fgbias.observation import Observation
from fgbias.sed import power_law
from fgbias.seeds import stream
from fgbias.units import cmb_to_rj


@dataclass(frozen=True)
class SyntheticSky:
    """An observation and the truth behind it (maps (2, npix); amplitudes at the pivots)."""

    observation: Observation
    cmb: np.ndarray  # uK_CMB
    synchrotron: np.ndarray  # uK_RJ at 30 GHz
    dust: np.ndarray  # uK_RJ at 353 GHz
    beta_s: np.ndarray
    beta_d: np.ndarray


def synthetic_sky(nside: int = 16, instrument: tuple[str, ...] = ("planck",), seed: int = 0, realization: int = 0,
                  beta_s: tuple[str, float, float] = ("normal", -3.0, 0.3),
                  beta_d: tuple[str, float, float] = ("normal", 1.5, 0.5),
                  qu_common_beta: bool = False,
                  sync_range_uk: tuple[float, float] = (0.3, 30.0),
                  dust_range_uk: tuple[float, float] = (0.1, 30.0),
                  cmb_rms_uk: float = 0.5, noise: bool = True,
                  beta_bounds: dict | None = None, beta_nside: int | None = None) -> SyntheticSky:
    """Draw a synthetic sky.

    Parameters
    ----------
    beta_s, beta_d : (kind, a, b)
        Index distribution: ``('normal', mean, sigma)`` (truncated to ``beta_bounds`` if given,
        default mean +- 5 sigma, like the model's default prior support) or
        ``('uniform', lo, hi)``.
    qu_common_beta : bool
        One index per pixel (patch) for Q and U (else independent draws).
    beta_nside : int, optional
        Indices constant over the pixels of each HEALPix pixel at this Nside (default: per pixel).
    sync_range_uk, dust_range_uk : (lo, hi)
        Range of the log-uniform |amplitude| at 30 GHz / 353 GHz, uK_RJ.
    cmb_rms_uk : float
        Standard deviation of the (white) CMB amplitude, uK_CMB.
    """
    inst = combine(list(instrument))
    npix = 12 * nside**2
    rng = stream(seed, "foreground", realization, "synthetic")
    nb = nside if beta_nside is None else int(beta_nside)
    n_b = 12 * nb**2
    shape = (n_b,) if qu_common_beta else (2, n_b)
    # the patch (pixel at nb) of each map pixel, by HEALPix nesting
    patch = hp.nest2ring(nb, hp.ring2nest(nside, np.arange(npix)) // (nside // nb) ** 2)

    def index(spec, key):
        kind, a, b = spec
        if kind == "uniform":
            x = rng.uniform(a, b, size=shape)
        else:
            lo, hi = (beta_bounds or {}).get(key, (a - 5 * b, a + 5 * b))
            x = rng.normal(a, b, size=shape)
            bad = (x < lo) | (x > hi)
            while bad.any():
                x[bad] = rng.normal(a, b, size=int(bad.sum()))
                bad = (x < lo) | (x > hi)
        return np.broadcast_to(x[..., patch], (2, npix)).copy()

    def amplitude(lo, hi):
        mag = 10 ** rng.uniform(np.log10(lo), np.log10(hi), size=(2, npix))
        return mag * rng.choice([-1.0, 1.0], size=(2, npix))

    bs, bd = index(beta_s, "beta_s"), index(beta_d, "beta_d")
    a_s, a_d = amplitude(*sync_range_uk), amplitude(*dust_range_uk)
    cmb = rng.normal(0.0, cmb_rms_uk, size=(2, npix))
    nu = np.array(inst.freqs_ghz)
    f = cmb_to_rj(nu)
    rj = (f[:, None, None] * cmb[None] + power_law(nu[:, None, None], 30.0, bs[None]) * a_s[None]
          + power_law(nu[:, None, None], 353.0, bd[None]) * a_d[None])
    sigma_cmb = np.array([c.sigma_pix(nside) for c in inst.channels])
    sigma = np.broadcast_to(sigma_cmb[:, None, None], rj.shape).copy()
    maps = rj / f[:, None, None]
    if noise:
        nrng = stream(seed, "noise", realization, "synthetic")
        maps = maps + sigma * nrng.standard_normal(maps.shape)
    obs = Observation(channels=inst.channels, maps=maps, sigma=sigma, mask=None, meta={"source": "synthetic"})
    return SyntheticSky(obs, cmb, a_s, a_d, bs, bd)
