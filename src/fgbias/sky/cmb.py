"""CMB Q/U realizations.

Gaussian E and B harmonic coefficients are drawn from C_ell^EE and C_ell^BB with a
:class:`numpy.random.Generator` (healpy's ``synalm`` uses numpy's global state, which would
break per-stream reproducibility), multiplied by the HEALPix polarization pixel window, and
transformed to Q/U with ``healpy.alm2map`` (healpy/COSMO convention).

Band limit: ``lmax = 4 Nside`` (:func:`fgbias.spectra.lmax_for_nside`), the convention shared
with the pixel likelihood, so that the likelihood's signal covariance describes exactly the
maps simulated here. No beam (the paper applies none). Temperature is not simulated: Q/U
depend on E and B only, so the TE correlation does not affect them.

The scalar and tensor parts are drawn from separate streams and added,
``a = sqrt(C_s) z_s + sqrt(r C_t) z_t``, so r = 0 and r = 0.1 skies of the same seed share
their scalar CMB exactly.

Lensing amplitude ``A_lens`` (issue 21): the scalar B coefficients are drawn from
``A_lens C_l^BB`` (the lensed scalar BB, :func:`fgbias.spectra.scalar_tensor` with ``a_lens``),
E unchanged.  The normal deviates do not depend on it, so skies of one seed and different
``A_lens`` differ only by the factor ``sqrt(A_lens)`` on their scalar B modes.  The pixel
likelihood builds its signal covariance from the same function and value.
"""

from __future__ import annotations

import healpy as hp
import numpy as np

from fgbias.seeds import stream
from fgbias.spectra import lmax_for_nside, pixel_window, scalar_tensor


def gaussian_alm(cl: np.ndarray, lmax: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``a_lm`` with ``<|a_lm|^2> = C_l`` in healpy's (m-major) ordering, up to ``lmax``.

    ``a_l0 = sqrt(C_l) x``, ``a_lm = sqrt(C_l / 2) (x + i y)`` for m > 0, x, y ~ N(0, 1).
    """
    cl = np.asarray(cl, dtype=float)
    if cl.size < lmax + 1:
        raise ValueError(f"spectrum has lmax {cl.size - 1} < {lmax}")
    ell, m = hp.Alm.getlm(lmax)
    z = rng.standard_normal((2, ell.size))
    amp = np.sqrt(np.clip(cl[ell], 0.0, None))
    real = np.where(m == 0, amp * z[0], amp * z[0] / np.sqrt(2.0))
    imag = np.where(m == 0, 0.0, amp * z[1] / np.sqrt(2.0))
    return real + 1j * imag


def qu_from_eb(alm_e: np.ndarray, alm_b: np.ndarray, nside: int, lmax: int) -> np.ndarray:
    """Q/U map (2, npix) from E and B coefficients, pixel window applied."""
    _, wp = pixel_window(nside, lmax)
    alm_e = hp.almxfl(alm_e, wp[: lmax + 1])
    alm_b = hp.almxfl(alm_b, wp[: lmax + 1])
    alm_t = np.zeros_like(alm_e)
    maps = hp.alm2map([alm_t, alm_e, alm_b], nside, lmax=lmax, pol=True)
    return np.asarray(maps[1:])


def cmb_realization(
    nside: int,
    r: float,
    seed: int,
    realization: int = 0,
    tau: float = 0.1,
    lmax: int | None = None,
    a_lens: float = 1.0,
) -> np.ndarray:
    """The CMB Q/U map (2, npix), uK_CMB, of stream (seed, realization) for this r, tau and
    lensing amplitude ``a_lens`` (scalar BB times ``a_lens``; 1 = no delensing)."""
    lmax = lmax_for_nside(nside) if lmax is None else lmax
    scalar, tensor = scalar_tensor(tau, a_lens=a_lens)
    rng_s = stream(seed, "cmb_scalar", realization)
    alm_e = gaussian_alm(scalar.ee, lmax, rng_s)
    alm_b = gaussian_alm(scalar.bb, lmax, rng_s)
    if r != 0.0:
        if r < 0:
            raise ValueError(f"r must be non-negative to simulate, got {r}")
        rng_t = stream(seed, "cmb_tensor", realization)
        alm_e = alm_e + gaussian_alm(r * tensor.ee, lmax, rng_t)
        alm_b = alm_b + gaussian_alm(r * tensor.bb, lmax, rng_t)
    return qu_from_eb(alm_e, alm_b, nside, lmax)


def cmb_from_spectra(
    ee: np.ndarray, bb: np.ndarray, nside: int, rng: np.random.Generator, lmax: int | None = None
) -> np.ndarray:
    """One Q/U map (2, npix) in uK_CMB from arbitrary EE and BB spectra and a generator."""
    lmax = lmax_for_nside(nside) if lmax is None else lmax
    return qu_from_eb(gaussian_alm(ee, lmax, rng), gaussian_alm(bb, lmax, rng), nside, lmax)
