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

Everything that depends only on the geometry -- the angles (``cos 2 psi_ij``, ``sin 2 psi_ij``),
the distinct values of ``cos beta`` (HEALPix rings make them few: about 1.2e5 at Nside 16 for all
5.2e6 pairs, 1.75e6 at Nside 32 for 8.3e7) and the tables of ``(2l+1)/(8 pi) d^l_{2,+-2}`` on them
(where they fit :data:`TABLE_BYTES`) -- is computed once per (Nside, pixel set, lmax) and kept
(:func:`signal_geometry`); ``S`` for any spectra is then two small matrix products, a gather and
a few element-wise products, row block by row block.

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
#: Rows of the pair arrays computed at a time by :meth:`SignalGeometry.build`.
_BUILD_ROWS = 256
#: The four pair-angle arrays are kept when they take at most this (bytes); else two (see SignalGeometry).
ANGLE_BYTES = 1e9
#: The Wigner tables are kept when they take at most this (bytes); else recomputed per assembly.
TABLE_BYTES = 512e6
#: Distinct separations whose Wigner functions are computed at a time (bounds the recursion's arrays).
_TABLE_CHUNK = 65536
#: Rows of the k x k blocks assembled at a time (bounds the temporaries of :meth:`SignalGeometry._assemble`).
_ASSEMBLY_ROWS = 32
#: Geometries kept in memory (225 MB each for the 74% mask at Nside 16, 1.7 GB at Nside 32).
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


def _wigner_tables(cos_beta: np.ndarray, lmax: int) -> tuple[np.ndarray, np.ndarray]:
    """``(2l+1)/(8 pi) d^l_{2,+-2}(beta)`` for ``l = 2..lmax`` (rows), at ``cos_beta`` (columns)."""
    d22, d2m2 = wigner_d2(cos_beta, lmax)
    weight = (2.0 * np.arange(2, lmax + 1, dtype=np.float64)[:, None] + 1.0) / (8.0 * np.pi)
    return weight * d22[2:], weight * d2m2[2:]


def _pair_angles(cos2: np.ndarray, sin2: np.ndarray, a: int, b: int, out: list[np.ndarray]) -> list[np.ndarray]:
    """``cos 2(psi_i - psi_j)``, ``cos 2(psi_i + psi_j)``, ``sin 2(psi_j - psi_i)``, ``sin 2(psi_i +
    psi_j)`` for rows ``i = a..b-1`` (and every ``j``), written into the four ``(b - a, k)`` arrays
    ``out``, from ``cos2[i, j] = cos 2 psi_ij``, ``sin2[i, j] = sin 2 psi_ij``."""
    cm, cp, sm, sp = out
    ci, si = cos2[a:b], sin2[a:b]
    # the angle at j towards i is a column block: copied once, so every product runs on rows
    cj, sj = np.ascontiguousarray(cos2[:, a:b].T), np.ascontiguousarray(sin2[:, a:b].T)
    cc, ss, cs, sc = ci * cj, si * sj, ci * sj, si * cj
    np.add(cc, ss, out=cm)
    np.subtract(cc, ss, out=cp)
    np.subtract(cs, sc, out=sm)
    np.add(cs, sc, out=sp)
    return out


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
    angles : tuple of ndarray, shape (k, k) each
        Where four k x k arrays take at most :data:`ANGLE_BYTES` (Nside 16: 165 MB):
        ``cos 2(psi_i - psi_j)``, ``cos 2(psi_i + psi_j)``, ``sin 2(psi_j - psi_i)``,
        ``sin 2(psi_i + psi_j)`` of each pair (the module docstring).  Otherwise (Nside 32:
        2.6 GB) only ``cos 2 psi_ij`` and ``sin 2 psi_ij``, ``psi_ij`` the angle at ``i`` of the
        great circle towards ``j``, and the four are formed block by block when ``S`` is assembled
        (0.07 s more per assembly at Nside 16, where it is not needed).
    table_p, table_m : ndarray, shape (lmax - 1, n_u), or None
        ``(2l+1)/(8 pi) d^l_{2,2}`` and ``(2l+1)/(8 pi) d^l_{2,-2}`` for ``l = 2..lmax``, kept
        when they take at most :data:`TABLE_BYTES` (Nside 16: 121 MB); otherwise (Nside 32: 3.6 GB
        for 1.75 million distinct separations) each assembly runs the Wigner recursion again,
        in chunks, which costs less than the assembly itself.
    """

    nside: int
    lmax: int
    pixels: np.ndarray
    cos_unique: np.ndarray
    index: np.ndarray
    angles: tuple[np.ndarray, ...]
    table_p: np.ndarray | None
    table_m: np.ndarray | None

    @property
    def n(self) -> int:
        """Length of the Q/U vector, ``2 k``."""
        return 2 * self.pixels.size

    @property
    def nbytes(self) -> int:
        arrays = (self.cos_unique, self.index, *self.angles, self.table_p, self.table_m)
        return sum(a.nbytes for a in arrays if a is not None)

    @classmethod
    def build(cls, nside: int, pixels, lmax: int | None = None) -> SignalGeometry:
        """Compute the geometry (angles, distinct separations, Wigner tables).

        In blocks of rows (:data:`_BUILD_ROWS`): the temporaries are a few ``(rows, k)`` arrays,
        not a dozen ``k x k`` ones (0.66 GB each at Nside 32), so the peak is the result itself.
        """
        nside = int(nside)
        lmax_for_nside(nside)  # validates Nside
        lmax = _band_limit(nside, lmax)
        pix = _check_pixels(nside, pixels)
        theta, phi = hp.pix2ang(nside, pix)
        vec = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
        e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], axis=1)
        e_phi = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)
        k = pix.size
        blocks = [(a, min(k, a + _BUILD_ROWS)) for a in range(0, k, _BUILD_ROWS)]

        def rounded_cos(a: int, b: int) -> np.ndarray:
            return np.round(np.clip(vec[a:b] @ vec.T, -1.0, 1.0), _COS_DECIMALS)

        cos2, sin2 = np.empty((k, k)), np.empty((k, k))
        for a, b in blocks:
            # the components, in pixel i's (e_theta, e_phi), of the tangent towards j
            # (unnormalised: v_j minus its radial part, whose projections on e_theta, e_phi vanish)
            ta = e_theta[a:b] @ vec.T
            tb = e_phi[a:b] @ vec.T
            rho = ta * ta + tb * tb  # = sin^2 beta
            degenerate = rho < _DEGENERATE_SIN2
            rho[degenerate] = 1.0
            cos2[a:b] = np.where(degenerate, 1.0, (ta * ta - tb * tb) / rho)
            sin2[a:b] = np.where(degenerate, 0.0, 2.0 * ta * tb / rho)

        # the distinct values of cos beta, then each pair's position among them
        cos_unique = np.unique(np.concatenate([np.unique(rounded_cos(a, b)) for a, b in blocks]))
        index = np.empty((k, k), dtype=np.int32)
        for a, b in blocks:
            index[a:b] = np.searchsorted(cos_unique, rounded_cos(a, b))
        table_p = table_m = None
        if 2 * (lmax - 1) * cos_unique.size * 8 <= TABLE_BYTES:
            table_p, table_m = _wigner_tables(cos_unique, lmax)
        angles: tuple[np.ndarray, ...] = (cos2, sin2)
        if 4 * cos2.nbytes <= ANGLE_BYTES:
            four = tuple(np.empty((k, k)) for _ in range(4))
            for a in range(0, k, _ASSEMBLY_ROWS):
                b = min(k, a + _ASSEMBLY_ROWS)
                _pair_angles(cos2, sin2, a, b, [x[a:b] for x in four])
            angles = four
            del cos2, sin2
        for arr in (pix, cos_unique, index, *angles, table_p, table_m):
            if arr is not None:
                arr.setflags(write=False)
        return cls(nside, lmax, pix, cos_unique, index, angles, table_p, table_m)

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
        plus, minus = np.stack(plus, axis=1), np.stack(minus, axis=1)
        # (n_u, L) @ (L, K): the only spectrum-dependent sums, for all spectra at once
        if self.table_p is not None:
            return self.table_p.T @ plus, self.table_m.T @ minus
        p_u = np.empty((self.cos_unique.size, plus.shape[1]))
        m_u = np.empty_like(p_u)
        for a in range(0, self.cos_unique.size, _TABLE_CHUNK):
            b = min(self.cos_unique.size, a + _TABLE_CHUNK)
            tp, tm = _wigner_tables(self.cos_unique[a:b], self.lmax)
            p_u[a:b] = tp.T @ plus
            m_u[a:b] = tm.T @ minus
        return p_u, m_u

    def _assemble(self, p_u: np.ndarray, m_u: np.ndarray, out: np.ndarray | None) -> np.ndarray:
        k = self.pixels.size
        if out is None:
            out = np.empty((2 * k, 2 * k))
        # in blocks of rows: the temporaries are (_ASSEMBLY_ROWS, k) arrays, which stay in cache,
        # instead of k x k ones (0.66 GB each at Nside 32)
        rows = max(1, min(k, _ASSEMBLY_ROWS))
        p, m, tmp = (np.empty((rows, k)) for _ in range(3))
        bufs = [np.empty((rows, k)) for _ in range(4)] if len(self.angles) == 2 else None
        for a in range(0, k, rows):
            b = min(k, a + rows)
            pb, mb, tb = p[: b - a], m[: b - a], tmp[: b - a]
            np.take(p_u, self.index[a:b], out=pb)
            np.take(m_u, self.index[a:b], out=mb)
            if bufs is None:
                cos_minus, cos_plus, sin_minus, sin_plus = (x[a:b] for x in self.angles)
            else:
                cos_minus, cos_plus, sin_minus, sin_plus = _pair_angles(*self.angles, a, b, [x[: b - a] for x in bufs])
            qq, uu, qu = out[a:b, :k], out[k + a:k + b, k:], out[a:b, k:]
            np.multiply(cos_plus, mb, out=tb)
            np.multiply(cos_minus, pb, out=qq)
            np.subtract(qq, tb, out=uu)
            qq += tb
            np.multiply(sin_plus, mb, out=tb)
            np.multiply(sin_minus, pb, out=qu)
            qu += tb
        out[k:, :k] = out[:k, k:].T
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
