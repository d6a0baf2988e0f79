"""Pixel-space covariance of the CMB polarization signal, ``S(C_l^EE, C_l^BB)``.

The vector is ``x = [Q(p_0) .. Q(p_{k-1}), U(p_0) .. U(p_{k-1})]`` for a set of HEALPix RING
pixels ``p``, in the healpy (COSMO) convention of :func:`fgbias.sky.cmb.qu_from_eb`: the maps
are the band-limited (``l <= lmax``, by default ``4 Nside``) synthesis of E/B coefficients
multiplied by the HEALPix polarization pixel window, evaluated at the pixel centres.  Hence
``S = <x x^T>`` describes exactly the CMB maps the simulator draws.

Legendre/Wigner route (:class:`SignalGeometry`, used by the likelihood)
----------------------------------------------------------------------
For a pair of pixels at angular distance ``beta``, in the frame whose first axis at each
pixel is the great circle joining them, Q and U are uncorrelated with (Tegmark &
de Oliveira-Costa 2001, written with the Wigner functions ``d^l_{2,+-2}``, which are
``F12 -+ F22`` up to the normalisation)::

    P = (<Q_r Q_r> + <U_r U_r>) / 2 = sum_l (2l+1)/(8 pi) d^l_{2, 2}(beta) (C_l^EE + C_l^BB)
    M = (<Q_r Q_r> - <U_r U_r>) / 2 = sum_l (2l+1)/(8 pi) d^l_{2,-2}(beta) (C_l^EE - C_l^BB)

(``C_l`` times the squared pixel window).  The ``d^l_{2,+-2}`` come from the three-term
recursion in ``l`` of the normalised Wigner functions, which is stable at every angle
including ``beta = 0`` and ``pi`` (the Legendre ``P_l^2`` form divides by ``sin^2 beta``).

Rotation to the HEALPix frame.  In the COSMO convention Q and U refer to the basis
``(e_theta, e_phi)`` with ``U = 2 P_{theta phi}``; turning the first axis by ``psi`` from
``e_theta`` towards ``e_phi`` maps ``Q + iU -> e^{-2 i psi} (Q + iU)``.  With ``psi_i`` the
angle at pixel ``i`` of the great circle towards ``j`` (and ``psi_j`` that at ``j`` towards
``i``; the sense along the circle does not matter for a spin-2 quantity)::

    Cov(Q_i, Q_j) = cos 2(psi_i - psi_j) P + cos 2(psi_i + psi_j) M
    Cov(U_i, U_j) = cos 2(psi_i - psi_j) P - cos 2(psi_i + psi_j) M
    Cov(Q_i, U_j) = sin 2(psi_j - psi_i) P + sin 2(psi_i + psi_j) M

For coincident pixels ``M = 0`` and the angles drop out; for antipodal pixels ``P = 0`` and
only ``psi_i + psi_j`` matters, which is the same for every great circle through the pair, so
the meridian (``psi_i = psi_j = 0``) is used.  These formulas are checked against the
harmonic route below to 1e-8 (tests/likelihood/test_signal.py), which is what fixes every
sign: the whole derivation is independent of it.

Everything that depends only on the geometry -- the angles, the distinct values of
``cos beta`` (HEALPix rings make them few: about 1.2e5 at Nside 16 for all 4.7e6 pairs) and
the tables of ``(2l+1)/(8 pi) d^l_{2,+-2}`` on them -- is computed once per (Nside, pixel set,
lmax) and kept (:func:`signal_geometry`); ``S`` for any spectra is then two small matrix
products, a gather and a few element-wise products.

Harmonic route (:func:`signal_covariance_harmonic`, the independent reference)
-----------------------------------------------------------------------------
``S = sum_modes C_l w_l^2 y y^T`` over the Q/U maps ``y`` that ``healpy.alm2map`` makes from
a single unit real or imaginary E or B coefficient (weight 1 for ``m = 0``, 1/2 for the real
and imaginary parts of ``m > 0``).  Cost grows as ``lmax^2`` map syntheses, fine for tests.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import healpy as hp
import numpy as np

from fgbias.errors import FgbiasError
from fgbias.spectra import lmax_for_nside, pixel_window

__all__ = [
    "SignalGeometry",
    "clear_geometry_cache",
    "signal_covariance",
    "signal_covariance_harmonic",
    "signal_geometry",
    "wigner_d2",
]

#: Rounding of cos(beta) when collecting its distinct values: d^l changes by at most
#: ~l^2 |d cos beta| (< 1e-9 at l = 64), far below the 1e-8 agreement required.
_COS_DECIMALS = 13
#: sin^2(beta) below which a pair is treated as coincident or antipodal (HEALPix pixel centres
#: are either exactly so, up to rounding ~1e-32, or at least a pixel apart, ~1e-3 at Nside 64).
_DEGENERATE_SIN2 = 1e-20
#: Geometries kept in memory (about 190 MB each for the 74% mask at Nside 16).
_CACHE_SIZE = 2


def wigner_d2(x: np.ndarray, lmax: int) -> tuple[np.ndarray, np.ndarray]:
    """Wigner functions ``d^l_{2,2}(beta)`` and ``d^l_{2,-2}(beta)`` for ``l = 0..lmax``.

    Parameters
    ----------
    x : array_like
        ``cos(beta)``, in [-1, 1].
    lmax : int
        Highest multipole (>= 2).

    Returns
    -------
    d22, d2m2 : ndarray, shape (lmax + 1,) + x.shape
        Rows ``l < 2`` are zero.  Three-term recursion in ``l`` of the unit-normalised functions
        (bounded by 1), stable at all angles; starts ``d^2_{2,+-2} = ((1 +- x)/2)^2``.
    """
    x = np.asarray(x, dtype=np.float64)
    if lmax < 2:
        raise ValueError(f"lmax must be >= 2 for spin-2 functions, got {lmax}")
    out = []
    for mm, start in ((4.0, ((1.0 + x) / 2.0) ** 2), (-4.0, ((1.0 - x) / 2.0) ** 2)):
        d = np.zeros((lmax + 1,) + x.shape)
        d[2] = start
        for ell in range(2, lmax):
            # d^{l+1} = (l+1)(2l+1)/sqrt(((l+1)^2-4)^2) [(x - m m'/(l(l+1))) d^l
            #            - sqrt((l^2-4)^2)/(l(2l+1)) d^{l-1}]   with m = 2, m' = +-2
            a = (ell + 1.0) * (2.0 * ell + 1.0) / ((ell - 1.0) * (ell + 3.0))
            b = (ell - 2.0) * (ell + 2.0) / (ell * (2.0 * ell + 1.0))
            d[ell + 1] = a * ((x - mm / (ell * (ell + 1.0))) * d[ell] - b * d[ell - 1])
        out.append(d)
    return out[0], out[1]


def _check_pixels(nside: int, pixels) -> np.ndarray:
    pix = np.asarray(pixels)
    if pix.ndim != 1 or pix.size == 0:
        raise FgbiasError(f"pixels must be a non-empty 1-D index array, got shape {pix.shape}")
    if not np.issubdtype(pix.dtype, np.integer):
        raise FgbiasError(f"pixels must be integer indices, got dtype {pix.dtype}")
    npix = 12 * nside * nside
    if pix.min() < 0 or pix.max() >= npix:
        raise FgbiasError(f"pixel index out of range 0..{npix - 1} for Nside {nside}: {int(pix.min())}..{int(pix.max())}")
    if np.unique(pix).size != pix.size:
        raise FgbiasError("pixels must not repeat")
    return pix.astype(np.int64)


def _band_limit(nside: int, lmax: int | None) -> int:
    top = lmax_for_nside(nside)
    lmax = top if lmax is None else int(lmax)
    if lmax < 2:
        raise FgbiasError(f"lmax must be >= 2 for polarization, got {lmax}")
    return lmax


def _window2(nside: int, lmax: int, pixwin: bool) -> np.ndarray:
    if not pixwin:
        return np.ones(lmax + 1)
    top = lmax_for_nside(nside)
    if lmax > top:
        raise FgbiasError(f"lmax={lmax} exceeds 4 Nside = {top}, the extent of the HEALPix pixel window; use pixwin=False")
    return pixel_window(nside, lmax)[1] ** 2


def _spectrum(cl, lmax: int, what: str) -> np.ndarray:
    cl = np.asarray(cl, dtype=np.float64)
    if cl.ndim != 1 or cl.size < lmax + 1:
        raise FgbiasError(f"{what} must be a 1-D C_l array reaching lmax={lmax}, got shape {cl.shape}")
    if not np.all(np.isfinite(cl[: lmax + 1])):
        raise FgbiasError(f"{what} has non-finite values")
    return cl[: lmax + 1]


@dataclass(frozen=True, eq=False)
class SignalGeometry:
    """Spectrum-independent part of ``S`` for one (Nside, pixel set, lmax).

    Attributes
    ----------
    nside, lmax : int
    pixels : ndarray of int, shape (k,)
        RING indices, in the order of the vector ``[Q(pixels), U(pixels)]``.
    cos_unique : ndarray, shape (n_u,)
        Distinct values of ``cos beta`` over all pairs.
    index : ndarray of int32, shape (k, k)
        Position of each pair's ``cos beta`` in ``cos_unique``.
    table_p, table_m : ndarray, shape (lmax - 1, n_u)
        ``(2l+1)/(8 pi) d^l_{2,2}`` and ``(2l+1)/(8 pi) d^l_{2,-2}`` for ``l = 2..lmax``.
    cos_minus, cos_plus, sin_minus, sin_plus : ndarray, shape (k, k)
        ``cos 2(psi_i - psi_j)``, ``cos 2(psi_i + psi_j)``, ``sin 2(psi_j - psi_i)``,
        ``sin 2(psi_i + psi_j)`` of each pair (see the module docstring).
    """

    nside: int
    lmax: int
    pixels: np.ndarray
    cos_unique: np.ndarray
    index: np.ndarray
    table_p: np.ndarray
    table_m: np.ndarray
    cos_minus: np.ndarray
    cos_plus: np.ndarray
    sin_minus: np.ndarray
    sin_plus: np.ndarray

    @property
    def n(self) -> int:
        """Length of the Q/U vector, ``2 k``."""
        return 2 * self.pixels.size

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, a).nbytes for a in ("cos_unique", "index", "table_p", "table_m",
                                                      "cos_minus", "cos_plus", "sin_minus", "sin_plus"))

    @classmethod
    def build(cls, nside: int, pixels, lmax: int | None = None) -> SignalGeometry:
        """Compute the geometry (angles, distinct separations, Wigner tables)."""
        nside = int(nside)
        lmax_for_nside(nside)  # validates Nside
        lmax = _band_limit(nside, lmax)
        pix = _check_pixels(nside, pixels)
        theta, phi = hp.pix2ang(nside, pix)
        vec = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
        e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], axis=1)
        e_phi = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)

        cosb = np.clip(vec @ vec.T, -1.0, 1.0)
        # components, in pixel i's (e_theta, e_phi), of the tangent towards j (unnormalised:
        # v_j minus its radial part, whose projections on e_theta, e_phi vanish)
        a = e_theta @ vec.T
        b = e_phi @ vec.T
        rho = a * a + b * b  # = sin^2 beta
        degenerate = rho < _DEGENERATE_SIN2
        rho_safe = np.where(degenerate, 1.0, rho)
        c2 = np.where(degenerate, 1.0, (a * a - b * b) / rho_safe)  # cos 2 psi_ij
        s2 = np.where(degenerate, 0.0, 2.0 * a * b / rho_safe)  # sin 2 psi_ij
        del a, b, rho, rho_safe, degenerate
        c2t, s2t = c2.T, s2.T  # angle at j towards i
        cos_minus = c2 * c2t + s2 * s2t
        cos_plus = c2 * c2t - s2 * s2t
        sin_minus = c2 * s2t - s2 * c2t
        sin_plus = s2 * c2t + c2 * s2t
        del c2, s2, c2t, s2t

        key = np.round(cosb, _COS_DECIMALS)
        cos_unique, inverse = np.unique(key.ravel(), return_inverse=True)
        index = inverse.reshape(cosb.shape).astype(np.int32)
        d22, d2m2 = wigner_d2(cos_unique, lmax)
        ell = np.arange(2, lmax + 1, dtype=np.float64)[:, None]
        weight = (2.0 * ell + 1.0) / (8.0 * np.pi)
        table_p = np.ascontiguousarray(weight * d22[2:])
        table_m = np.ascontiguousarray(weight * d2m2[2:])
        for arr in (pix, cos_unique, index, table_p, table_m, cos_minus, cos_plus, sin_minus, sin_plus):
            arr.setflags(write=False)
        return cls(nside, lmax, pix, cos_unique, index, table_p, table_m, cos_minus, cos_plus, sin_minus, sin_plus)

    def _coefficients(self, spectra: Iterable[tuple], pixwin: bool) -> tuple[np.ndarray, np.ndarray]:
        w2 = _window2(self.nside, self.lmax, pixwin)[2:]
        plus, minus = [], []
        for k, (cl_ee, cl_bb) in enumerate(spectra):
            ee = _spectrum(cl_ee, self.lmax, f"cl_ee[{k}]")[2:] * w2
            bb = _spectrum(cl_bb, self.lmax, f"cl_bb[{k}]")[2:] * w2
            plus.append(ee + bb)
            minus.append(ee - bb)
        if not plus:
            raise FgbiasError("no spectra given")
        # (n_u, L) @ (L, K): the only spectrum-dependent sums, for all spectra at once
        p_u = self.table_p.T @ np.stack(plus, axis=1)
        m_u = self.table_m.T @ np.stack(minus, axis=1)
        return p_u, m_u

    def _assemble(self, p_u: np.ndarray, m_u: np.ndarray, out: np.ndarray | None) -> np.ndarray:
        k = self.pixels.size
        if out is None:
            out = np.empty((2 * k, 2 * k))
        p = p_u[self.index]
        m = m_u[self.index]
        qq, uu, qu = out[:k, :k], out[k:, k:], out[:k, k:]
        cp_m = self.cos_plus * m
        np.multiply(self.cos_minus, p, out=qq)
        np.subtract(qq, cp_m, out=uu)
        qq += cp_m
        np.multiply(self.sin_plus, m, out=cp_m)
        np.multiply(self.sin_minus, p, out=qu)
        qu += cp_m
        out[k:, :k] = qu.T
        return out

    def covariance(self, cl_ee, cl_bb, pixwin: bool = True, out: np.ndarray | None = None) -> np.ndarray:
        """``S`` (2k, 2k) in the unit of the spectra squared-amplitude (uK_CMB^2 for C_l in uK_CMB^2).

        Parameters
        ----------
        cl_ee, cl_bb : array_like
            ``C_l`` for ``l = 0..>= lmax`` (``l < 2`` ignored).
        pixwin : bool
            Multiply by the squared HEALPix polarization pixel window (as the simulator does).
        out : ndarray, optional
            A (2k, 2k) float64 array to fill (saves an allocation when S is rebuilt often).
        """
        p_u, m_u = self._coefficients([(cl_ee, cl_bb)], pixwin)
        return self._assemble(p_u[:, 0], m_u[:, 0], out)

    def covariances(self, spectra: Iterable[tuple], pixwin: bool = True, reuse: bool = False) -> Iterator[np.ndarray]:
        """``S`` for each ``(cl_ee, cl_bb)`` in ``spectra``, one at a time.

        The Wigner sums for all spectra are one matrix product; the matrices are assembled
        lazily so that only one is in memory.  With ``reuse=True`` the same array is refilled
        for every item (the caller must be done with it before asking for the next).
        """
        p_u, m_u = self._coefficients(list(spectra), pixwin)
        buf = None
        for j in range(p_u.shape[1]):
            mat = self._assemble(p_u[:, j], m_u[:, j], buf if reuse else None)
            if reuse:
                buf = mat
            yield mat


_CACHE: OrderedDict[tuple, SignalGeometry] = OrderedDict()


def signal_geometry(nside: int, pixels, lmax: int | None = None) -> SignalGeometry:
    """The :class:`SignalGeometry` of (nside, pixels, lmax), computed once and kept.

    The last few geometries are cached in memory (the study evaluates many likelihoods on one
    mask); the key includes a hash of the pixel list, so a different mask or order is a new
    geometry.
    """
    nside = int(nside)
    lmax_key = _band_limit(nside, lmax)
    pix = _check_pixels(nside, pixels)
    key = (nside, lmax_key, pix.size, hashlib.sha1(pix.tobytes()).hexdigest())
    geo = _CACHE.get(key)
    if geo is not None:
        _CACHE.move_to_end(key)
        return geo
    geo = SignalGeometry.build(nside, pix, lmax_key)
    _CACHE[key] = geo
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return geo


def clear_geometry_cache() -> None:
    """Forget all cached geometries (frees their memory)."""
    _CACHE.clear()


def signal_covariance(nside: int, pixels, cl_ee, cl_bb, lmax: int | None = None, pixwin: bool = True) -> np.ndarray:
    """Signal covariance of ``[Q(pixels), U(pixels)]`` by the Wigner (Legendre) route.

    Parameters
    ----------
    nside : int
        HEALPix resolution of the maps.
    pixels : array_like of int
        RING pixel indices (distinct), in the order of the vector.
    cl_ee, cl_bb : array_like
        ``C_l^EE``, ``C_l^BB`` in uK_CMB^2 on ``l = 0..>= lmax``.
    lmax : int, optional
        Band limit, default ``4 Nside`` (that of the simulator).
    pixwin : bool
        Include the HEALPix polarization pixel window (the simulator does).

    Returns
    -------
    ndarray, shape (2k, 2k)
        ``S`` in uK_CMB^2.
    """
    return signal_geometry(nside, pixels, lmax).covariance(cl_ee, cl_bb, pixwin)


def _basis_maps(nside: int, lmax: int, pixels: np.ndarray, which: str) -> tuple[np.ndarray, np.ndarray]:
    """Q/U at ``pixels`` of every unit real/imaginary E (or B) coefficient, and its variance weight."""
    ell, m = hp.Alm.getlm(lmax)
    nalm = ell.size
    cols, degree, weight = [], [], []
    zero = np.zeros(nalm, dtype=np.complex128)
    for idx in np.flatnonzero(ell >= 2):
        for part, wt in ((1.0, 1.0 if m[idx] == 0 else 0.5), (1j, 0.5)):
            if m[idx] == 0 and part == 1j:
                continue  # a_l0 is real
            alm = zero.copy()
            alm[idx] = part
            e, b = (alm, zero) if which == "E" else (zero, alm)
            maps = hp.alm2map([zero, e, b], nside, lmax=lmax, pol=True)
            cols.append(np.concatenate([maps[1][pixels], maps[2][pixels]]))
            degree.append(ell[idx])
            weight.append(wt)
    return np.array(cols).T, np.array(degree), np.array(weight)


def signal_covariance_harmonic(nside: int, pixels, cl_ee, cl_bb, lmax: int | None = None, pixwin: bool = True) -> np.ndarray:
    """The same ``S`` as :func:`signal_covariance`, built from healpy spin-2 syntheses.

    Each unit E or B coefficient (real and imaginary parts separately) is synthesised with
    ``healpy.alm2map(..., pol=True)``, the transform of the simulator, and ``S`` is the sum of
    the outer products weighted by ``C_l w_l^2`` (and 1/2 for the two parts of ``m > 0``).
    Independent of every angle and sign convention of the Wigner route; slow (``~lmax^2``
    syntheses), meant as a reference for tests.
    """
    nside = int(nside)
    lmax = _band_limit(nside, lmax)
    pix = _check_pixels(nside, pixels)
    w2 = _window2(nside, lmax, pixwin)
    ee = _spectrum(cl_ee, lmax, "cl_ee") * w2
    bb = _spectrum(cl_bb, lmax, "cl_bb") * w2
    out = np.zeros((2 * pix.size, 2 * pix.size))
    for which, cl in (("E", ee), ("B", bb)):
        y, degree, weight = _basis_maps(nside, lmax, pix, which)
        out += (y * (cl[degree] * weight)) @ y.T
    return out
