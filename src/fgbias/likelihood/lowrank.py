"""Low-rank (Woodbury) r and tau likelihoods: one Cholesky per map, small problems per point.

What changes with r and tau lives at low multipoles: the reionization bump (``l < 30``) for
tau, with ``A_s e^{-2 tau}`` fixed, and the tensor spectrum for r.  Split the signal at a
multipole ``l_cut``::

    S(theta) = S_low(theta) + S_high(theta)         (l <= l_cut  |  l_cut < l <= lmax)

``S_low`` is exactly low rank: with ``y_j`` the Q/U maps (at the unmasked pixels) of a unit
real or imaginary E or B coefficient of degree ``l_j <= l_cut`` (``healpy.alm2map_spin``, the
simulator's transform; :func:`harmonic_basis`) and ``d_j = C_{l_j} w_{l_j}^2 v_j`` (``w`` the
pixel window, ``v_j`` = 1 for ``m = 0`` and 1/2 for each part of ``m > 0``)::

    S_low = Y diag(d) Y^T,     Y = [y_1 .. y_k],   k = 2 ((l_cut + 1)^2 - 4).

The high part is held at a fiducial value ``theta_0`` inside the fixed matrix
``F = N + S_high(theta_0) [+ the theta-independent low part]``, factorized once,
``F = L L^T``.  With ``W = L^-1 Y`` and ``z = L^-1 m`` (triangular solves), ``G = W^T W``,
``h = W^T z`` and ``u = D^{1/2} h``, the Woodbury identity and the matrix determinant lemma
give, for ``D = diag(d) >= 0``::

    ln det(F + Y D Y^T)        = ln det F + ln det M,        M = I + D^{1/2} G D^{1/2}
    m^T (F + Y D Y^T)^-1 m     = z^T z - u^T M^-1 u

(``M`` is symmetric positive definite for any ``d >= 0``; one k x k Cholesky per point).

tau at fixed r.  ``F = N + S_high(tau_0, r)`` (scalar + r tensor above ``l_cut``), the low part
carries the whole low-l spectrum ``C_l(tau) = C_l^scalar(tau) + r C_l^tensor(tau)`` (>= 0).

r at fixed tau.  ``F = N + S_scalar(tau) + r_0 S_tensor,high(tau)`` and the low part is
``r Y C_t Y^T``.  With ``U = W C_t^{1/2}`` and the k x k eigendecomposition
``U^T U = Q diag(mu) Q^T``, ``g = Q^T U^T z``::

    ln L(r) = -1/2 [z^T z - sum_i r g_i^2 / (1 + r mu_i) + sum_i ln(1 + r mu_i) + ln det F + n ln 2 pi]

O(k) per r, for ``1 + r mu_max > 0``.

Truncation, residual and the stated criterion.  Above ``l_cut`` the parameter dependence is
dropped, so the low-rank ``ln L_lr`` is exact at ``theta_0`` only.  Its error
``R(theta) = ln L(theta) - ln L_lr(theta)`` is not small: for Planck-like noise the tensor
spectrum carries r information at every multipole (``C_l^t w_l^2 / N_l`` is still ~0.03 at
``l = 4 Nside``) and ``C_l^EE`` still moves by a few % at ``l ~ 40-60`` across the tau grid (the
isotropic estimate ``sigma_R^2 = 1/2 sum_{l > l_cut} f_sky (2l+1) sum_X [dC_l w_l^2 /
(C_l w_l^2 + N_l)]^2`` (:func:`dropped_information`) is 0.1-0.5 for |dr| = 0.1 or |dtau| = 0.02
at any affordable ``l_cut``).  But ``R`` is a smooth function of the parameter, because what
was dropped is a sum of many weak, nearly linear modes.  So:

1. For r, ``l_cut`` is chosen by cost (:func:`default_l_cut`): the largest with ``k <= n / 4``
   (``l_cut = 22``, k = 1050 at Nside 16 with the 74% mask; 11 at Nside 8); the reionization
   bump (l < 10) and the strongly nonlinear low-l B modes are always inside.  r's information
   per mode is alike in E and B (the tensor E and B spectra are of one size, and noise, not the
   scalar E, dominates both above l ~ 20), so one cut serves both.
   For tau the basis has one cut per spectrum (``harmonic_basis(.., l_cut, l_cut_b)``), chosen by
   information (:func:`information_l_cuts`): within the same budget, the fewest modes that drop
   at most ``1 + INFO_SLACK`` times the least isotropic tau information any split drops.  tau
   moves ``C_l^EE`` by tens of per cent up to ``l ~ 25`` (at ``l = 23``: -4% to +14% for tau =
   0.09-0.12: the tail of the reionization bump), ``C_l^BB`` only below ``l ~ 14`` (the tensor
   bump); at Nside 16 the cuts are E 25, B 10-14 (789-893 modes, against 1050), and the tau
   information left out is 6.5 times smaller than with one cut at 22.  In the one-realization
   study 29 of the 32 tau cells took one or two dense values fewer (165 instead of 199); on 8
   of those maps the largest error against the dense curve was 2.3e-3.
2. ``R`` is fitted by a polynomial in ``theta - theta_0`` (zero at ``theta_0``, where it is
   exact) through dense values (one Cholesky of ``S + N`` each) at nested points of the fit
   range (:data:`NODE_FRACTIONS`): the middle, the ends, then the quarter points (a point within
   1/16 of the range of one already taken, or of the anchor, is skipped: :data:`MERGE_FRACTION`).  The fit
   range (:func:`fit_range`) is the union of the posterior's +-3.5 sigma and the region where
   the low-rank ln L is within :data:`RANGE_DLNL` = 6 of its maximum, on the prior's range
   (r >= 0: the log singularity of ln det at r_min < 0 makes the residual non-polynomial near
   it, and nodes down to r_min / 4 took 8 dense values on the benchmark map where r >= 0 takes
   4; below 0 the residual continues linearly from the exact anchor r_0 = 0): a skewed r likelihood
   (ML 0.085, sigma 0.045 at input 0.1) has its ``ln L >= max - 4.5`` region, where the
   acceptance bound is stated, reaching 0.28 while mean + 3.5 sigma is 0.26, and a polynomial
   of degree 7 fitted on the shorter range was off by 0.2 in ln L at 0.28 (and by 8 at 0.4).
   Outside the range the residual is continued linearly from the edge (value and slope), never
   by the polynomial's own extrapolation.
3. Criterion: after each new dense value the polynomial is refitted; the fit is accepted when
   the new node moved it by at most ``CHECK_FRACTION x 0.01 = 0.003`` in ln L anywhere on the
   range for tau, ``R_CHECK_FRACTION x 0.01 = 0.006`` for r (:func:`fit_residual`; at the node
   itself this is the previous polynomial's prediction error, which alone was not enough: a
   one-point check passed while the fit was off by 0.005 elsewhere).  The move estimates the
   error of the fit *before* the node; the fit returned is the one *with* it.  Measured against
   the dense path on the bench map and five of the study's maps (posterior means 0.009-0.41):
   r errors 2.5e-5 to 3.6e-3 even when the move was allowed to reach 0.01, one node fewer on
   four maps; for tau, whose nodes snap to the 35-value grid and so do not fall where the error
   is largest, a move of 0.01 once left an error of 9e-3, so tau keeps the margin of 0.3.  If
   the nodes run out first, the dense forms are used instead (the caller's fallback), so the
   result is either checked or exact.  (Since issue 21 the tau spectra are interpolated between
   the shipped values and the tau nodes snap to the grid refined about the posterior, ``sigma /
   33`` apart: they fall where they are wanted, as r's do; the margin is kept.)

The curve is then exact (to round-off) at ``theta_0`` and the nodes, and within the check
elsewhere in the range; the tests and ``fgbias bench`` compare it with the dense path over the
3-sigma range (|Delta ln L| <= 0.01, sigma within 1%).  Outside the range the posterior weight
is below e^-6 and the curve is the low-rank form plus the residual's linear continuation.

Refined grids (issue 21, :mod:`fgbias.likelihood.pixlike`).  The fit range is measured on the
curve's grid after it has been refined to tens of points per posterior sigma (on the coarse
grids a LiteBIRD-class posterior spans two points and its trapezoid moments are off by tens of
per cent), and the corrected curve is checked to keep its 3-sigma region inside the fitted
range, else the fit is redone on the union.  A tau point of the refined grid costs one k x k
Cholesky (:class:`LowRankTau`: the fixed part is factorized once per curve).

Cost, and why the r curve does not reach 2 s at Nside 16 (issue 10).  Per r curve the method
needs the fixed part's Cholesky, ``L^-1 Y``, ``G = U^T U`` and its k x k eigendecomposition,
and the exact values of the check: the residual is 2.1 in ln L across a typical range
(r = 0-0.3 on the bench map) and curved, so an anchored quadratic through two nodes still misses
by 5.5e-3 and a cubic (three nodes) by 1.3e-3; a check needs one exact value beyond the fit's
own, so three dense nodes is the least for a verified |Delta ln L| <= 0.01.  On the 2-core
reference machine (medians of 5, n = 4546, k = 1050): assembly 0.105 s, Cholesky 0.313 s,
``L^-1 Y`` 0.225 s, Gram 0.049 s, eigendecomposition 0.129 s, so 4 x (0.105 + 0.313) + 0.40 =
2.08 s of primitives; the whole curve takes 2.4-2.6 s.  What was tried and measured: a blocked
Cholesky from BLAS-3 calls (no faster than OpenBLAS's dpotrf); single-precision nodes (2x faster
factorizations, but ln L errors of 1e-4 at the bench's noise grow to 7.6e-3 at 0.03 uK, beyond
the check's margin without a guard the method cannot verify cheaply); splitting the cut by r
information per E and B (the dropped information is alike in both: 27.3 against 27.6); a larger
``l_cut`` (the residual's curvature comes from l = 23-64, the eigendecomposition grows as k^3).

Numerics: Cholesky, triangular solves and symmetric eigendecompositions only, no explicit
inverse.  All quantities in uK_CMB (maps) and uK_CMB^2 (covariances, spectra).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from fgbias.errors import FgbiasError

__all__ = [
    "DLNL_TOLERANCE",
    "HarmonicBasis",
    "LowRankRFactor",
    "LowRankTau",
    "PolynomialResidual",
    "ResidualFit",
    "default_l_cut",
    "dropped_information",
    "fit_residual",
    "harmonic_basis",
    "information_l_cuts",
    "low_rank_r_factor",
    "low_rank_tau",
    "mode_count",
]

#: Allowed |Delta ln L| of the truncation over the posterior's 3-sigma range (the acceptance bound).
DLNL_TOLERANCE = 0.01
#: Fiducial tau (the value nearest it on the grid) and r at which the dropped part is held.
TAU_FIDUCIAL = 0.1
R_FIDUCIAL = 0.0
#: Smallest l_cut considered (the reionization bump must always be in the low part).
MIN_L_CUT = 10
#: r_curves with more maps than this share one dense factor (O(n) per map and r) instead.
MAX_MAPS = 4
#: l_cut by cost: the largest with k <= RANK_BUDGET * n (see :func:`default_l_cut`).
RANK_BUDGET = 0.25
#: Harmonic bases kept in memory: at most this many, and beyond the newest at most this many
#: bytes in all (Nside 16: 40 MB each; Nside 32: 0.6 GB each, and r and tau use different cuts,
#: so keeping both would raise the Nside-32 peak by 0.6 GB).
_CACHE_SIZE = 2
_CACHE_BYTES = 1.0e9
#: r values evaluated together (bounds the (chunk, k) temporaries).
_R_CHUNK = 256
_LN2PI = math.log(2.0 * math.pi)


def mode_count(l_cut: int, l_cut_b: int | None = None) -> int:
    """Number of real E modes with ``2 <= l <= l_cut`` and B modes with ``2 <= l <= l_cut_b``
    (default ``l_cut``): ``(l_cut + 1)^2 - 4 + (l_cut_b + 1)^2 - 4``."""
    l_cut_b = l_cut if l_cut_b is None else l_cut_b
    return (int(l_cut) + 1) ** 2 - 4 + (int(l_cut_b) + 1) ** 2 - 4


@dataclass(frozen=True, eq=False)
class HarmonicBasis:
    """Q/U maps of the unit E coefficients with ``l <= l_cut`` and B ones with ``l <= l_cut_b``.

    Attributes
    ----------
    nside, l_cut, l_cut_b : int
        HEALPix resolution; highest E and highest B multipole of the basis.
    y : ndarray, shape (n, k)
        Column ``j``: ``[Q(pixels), U(pixels)]`` of one unit real or imaginary coefficient.
    ell : ndarray of int, shape (k,)
    b_mode : ndarray of bool, shape (k,)
        True for B coefficients.
    weight : ndarray, shape (k,)
        Variance weight: 1 for ``m = 0``, 1/2 for each of the two parts of ``m > 0``.
    """

    nside: int
    l_cut: int
    l_cut_b: int
    y: np.ndarray
    ell: np.ndarray
    b_mode: np.ndarray
    weight: np.ndarray

    @property
    def k(self) -> int:
        return self.ell.size

    def variances(self, cl_ee: np.ndarray, cl_bb: np.ndarray, window2: np.ndarray) -> np.ndarray:
        """``d_j = C_{l_j} w_{l_j}^2 v_j`` (uK_CMB^2) for spectra on ``l = 0..>= l_cut``."""
        cl = np.where(self.b_mode, np.asarray(cl_bb)[self.ell], np.asarray(cl_ee)[self.ell])
        return cl * window2[self.ell] * self.weight


_CACHE: OrderedDict[tuple, HarmonicBasis] = OrderedDict()


def harmonic_basis(nside: int, pixels: np.ndarray, l_cut: int, l_cut_b: int | None = None) -> HarmonicBasis:
    """The (cached) :class:`HarmonicBasis` of ``(nside, pixels, l_cut, l_cut_b)``.

    E modes up to ``l_cut``, B modes up to ``l_cut_b`` (default ``l_cut``).

    One ``healpy.alm2map_spin`` per coefficient (about 0.1 ms each at Nside 16), computed
    once per pixel geometry and shared by every map with the same mask.
    """
    import healpy as hp

    pix = np.asarray(pixels, dtype=np.int64)
    l_cut = int(l_cut)
    l_cut_b = l_cut if l_cut_b is None else int(l_cut_b)
    key = (int(nside), l_cut, l_cut_b, pix.size, hashlib.sha1(pix.tobytes()).hexdigest())
    got = _CACHE.get(key)
    if got is not None:
        _CACHE.move_to_end(key)
        return got
    top = max(l_cut, l_cut_b)
    ell_all, m_all = hp.Alm.getlm(top)
    zero = np.zeros(ell_all.size, dtype=np.complex128)
    modes = [(b, idx, part) for b in (False, True)
             for idx in np.flatnonzero((ell_all >= 2) & (ell_all <= (l_cut_b if b else l_cut)))
             for part in (1.0, 1j) if not (m_all[idx] == 0 and part == 1j)]  # a_l0 is real
    # filled column by column: a list of columns stacked afterwards would hold Y three times
    # over at its peak (1.9 GB at Nside 32)
    y = np.empty((2 * pix.size, len(modes)))
    ells, bmode, weight = [], [], []
    for j, (b, idx, part) in enumerate(modes):
        alm = zero.copy()
        alm[idx] = part
        e, bb = (zero, alm) if b else (alm, zero)
        q, u = hp.alm2map_spin([e, bb], int(nside), 2, top)
        y[: pix.size, j] = q[pix]
        y[pix.size:, j] = u[pix]
        ells.append(ell_all[idx])
        bmode.append(b)
        weight.append(1.0 if m_all[idx] == 0 else 0.5)
    basis = HarmonicBasis(int(nside), l_cut, l_cut_b, y, np.array(ells), np.array(bmode), np.array(weight))
    for arr in (basis.y, basis.ell, basis.b_mode, basis.weight):
        arr.setflags(write=False)
    _CACHE[key] = basis
    while len(_CACHE) > _CACHE_SIZE or (len(_CACHE) > 1 and sum(b.y.nbytes for b in _CACHE.values()) > _CACHE_BYTES):
        _CACHE.popitem(last=False)
    return basis


def clear_basis_cache() -> None:
    """Forget the cached harmonic bases."""
    _CACHE.clear()


# --- the multipole split ---------------------------------------------------------------------
def default_l_cut(n: int, lmax: int, budget: float = RANK_BUDGET) -> int:
    """Largest ``l_cut < lmax`` with ``mode_count(l_cut) <= budget n``.

    Returns ``lmax`` (use the dense forms) when even ``MIN_L_CUT`` exceeds the budget: a small
    problem gains nothing from the split.
    """
    if MIN_L_CUT >= lmax or mode_count(MIN_L_CUT) > budget * n:
        return int(lmax)
    l_cut = MIN_L_CUT
    while l_cut + 1 < lmax and mode_count(l_cut + 1) <= budget * n:
        l_cut += 1
    return min(l_cut, lmax)


#: A split of the tau likelihood is accepted if it drops at most (1 + INFO_SLACK) times the tau
#: information that the best split within the budget drops (:func:`information_l_cuts`).
INFO_SLACK = 0.05


def dropped_information(dcl: tuple[np.ndarray, np.ndarray], cl: tuple[np.ndarray, np.ndarray],
                        window2: np.ndarray, noise_l: float, lmax: int) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic Fisher information of a parameter above each multipole, for E and for B.

    ``I_l^X = (2l+1)/2 [dC_l^X w_l^2 / (C_l^X w_l^2 + N_l)]^2`` (full sky; ``f_sky`` scales every
    split alike), summed over ``l' > l``: element ``l`` of each returned array (length lmax + 1)
    is what a cut at ``l`` leaves out of the low-rank part.

    Parameters
    ----------
    dcl : (ndarray, ndarray)
        ``dC_l^EE``, ``dC_l^BB`` per unit parameter (uK_CMB^2), ``l = 0..>= lmax``.
    cl : (ndarray, ndarray)
        ``C_l^EE``, ``C_l^BB`` at the fiducial point (uK_CMB^2).
    window2 : ndarray
        Squared pixel window on ``l = 0..>= lmax``.
    noise_l : float
        White-noise power ``N_l`` (uK_CMB^2): mean pixel variance times the pixel solid angle.
    """
    ell = np.arange(lmax + 1)
    out = []
    for d, c in zip(dcl, cl):
        d, c, w = (np.asarray(x, dtype=float)[: lmax + 1] for x in (d, c, window2))
        den = c * w + noise_l
        # no power and no noise (l < 2, or a noiseless test map's zero multipoles): nothing to learn
        ratio = np.divide(d * w, den, out=np.zeros_like(den), where=den > 0)
        per_l = 0.5 * (2 * ell + 1) * ratio**2
        per_l[:2] = 0.0
        above = np.concatenate([np.cumsum(per_l[::-1])[::-1][1:], [0.0]])  # sum over l' > l
        out.append(above)
    return out[0], out[1]


def information_l_cuts(dropped: tuple[np.ndarray, np.ndarray], lmax: int, max_modes: float,
                       slack: float = INFO_SLACK) -> tuple[int, int]:
    """``(l_cut, l_cut_b)``: the fewest modes that drop at most ``(1 + slack)`` times the least
    information any split with ``mode_count <= max_modes`` drops (``dropped`` from
    :func:`dropped_information`).  Both cuts are at least :data:`MIN_L_CUT`.

    Returns ``(lmax, lmax)`` when even ``(MIN_L_CUT, MIN_L_CUT)`` exceeds the budget.
    """
    cuts = [(le, lb) for le in range(MIN_L_CUT, lmax) for lb in range(MIN_L_CUT, lmax)
            if mode_count(le, lb) <= max_modes]
    if not cuts:
        return int(lmax), int(lmax)
    drop = np.array([dropped[0][le] + dropped[1][lb] for le, lb in cuts])
    ok = [c for c, d in zip(cuts, drop) if d <= (1.0 + slack) * drop.min() + 1e-300]
    return min(ok, key=lambda c: (mode_count(*c), c))


def _truncate(cl: np.ndarray, l_cut: int, high: bool) -> np.ndarray:
    """``cl`` with the multipoles ``<= l_cut`` (``high=True``) or ``> l_cut`` zeroed."""
    out = np.array(cl, dtype=float, copy=True)
    if high:
        out[: l_cut + 1] = 0.0
    else:
        out[l_cut + 1:] = 0.0
    return out


#: Above this order a Cholesky runs on one BLAS thread: the multithreaded dpotrf of the OpenBLAS
#: that scipy bundles (0.3.31 on the reference machine) segfaults on large matrices (n = 18,200 on
#: 2 threads: SIGSEGV inside libscipy_openblas, the Nside-32 likelihood's first factorization;
#: on 1 thread the same matrix factors correctly in 36 s).  n = 4546 (Nside 16) is fine on 2
#: threads; the threshold between is not located, so it is set at 2^13, above every Nside-16 case.
SINGLE_THREAD_CHOLESKY_N = 8192


def _blas_guard(n: int):
    """One BLAS thread for a factorization of order ``n`` above :data:`SINGLE_THREAD_CHOLESKY_N`."""
    if n <= SINGLE_THREAD_CHOLESKY_N:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _cholesky(a: np.ndarray, what: str, not_pd: Callable[[str, int], FgbiasError]) -> np.ndarray:
    try:
        # a is symmetric, so a.T is the same matrix in Fortran order, which LAPACK factors in
        # place (a C-ordered argument would be copied first: 2.6 GB at Nside 32); U^T = L
        with _blas_guard(a.shape[0]):
            return sla.cholesky(a.T, lower=False, overwrite_a=True, check_finite=False).T
    except np.linalg.LinAlgError:
        raise not_pd(what, a.shape[0]) from None


def _logdet(chol: np.ndarray) -> float:
    return 2.0 * float(np.sum(np.log(np.diag(chol))))


# --- tau --------------------------------------------------------------------------------------
class LowRankTau:
    """``ln L`` and ``m^T (S + N)^-1 m`` for ``S + N = fixed + Y diag(d) Y^T``, any ``d >= 0``.

    The fixed part is factorized once (in the constructor); each parameter value then costs one
    k x k Cholesky of the capacitance ``M = I + D^{1/2} G D^{1/2}`` (module docstring), so a
    fine grid of tau about a narrow posterior (issue 21) costs k^3 / 3 flops per point instead
    of a dense value's n^3 / 3 (Nside 16: 18 ms against 0.4 s on one core).

    Parameters
    ----------
    fixed : ndarray (n, n)
        ``F`` (uK_CMB^2), overwritten by its Cholesky factor (not referenced afterwards).
    basis : HarmonicBasis
        ``Y`` (n, k).
    data : ndarray (n, n_maps)
        Maps (uK_CMB).
    not_pd : callable
        Builds the error raised if ``F`` is not positive definite.
    """

    def __init__(self, fixed: np.ndarray, basis: HarmonicBasis, data: np.ndarray,
                 not_pd: Callable[[str, int], FgbiasError]) -> None:
        self.n = fixed.shape[0]
        self.not_pd = not_pd
        chol = _cholesky(fixed, "fixed part of the low-rank tau likelihood", not_pd)
        self.logdet_f = _logdet(chol)
        w = sla.solve_triangular(chol, basis.y, lower=True, check_finite=False)
        z = sla.solve_triangular(chol, data, lower=True, check_finite=False)
        del chol
        self.gram = w.T @ w
        self.h = w.T @ z
        self.zz = np.sum(z * z, axis=0)

    @property
    def k(self) -> int:
        return self.gram.shape[0]

    def lnl(self, low_variances: list[np.ndarray], progress: Callable[[int], None] | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
        """``(lnl, quad)``, each (n_maps, len(low_variances)), for the variances ``d`` (k,) of
        each parameter value (>= 0, uK_CMB^2)."""
        lnl = np.empty((self.h.shape[1], len(low_variances)))
        quad = np.empty_like(lnl)
        k = self.k
        m = np.empty_like(self.gram)  # refilled per value: (gram * s_i) * s_j in place, no temporaries
        diag = np.diag_indices(k)
        for i, d in enumerate(low_variances):
            if np.any(d < 0):
                raise FgbiasError("the low-multipole spectrum must be non-negative")
            s = np.sqrt(d)
            np.multiply(self.gram, s[:, None], out=m)
            m *= s[None, :]
            m[diag] += 1.0
            try:
                # m's lower triangle, factored in place through its transpose (Fortran order):
                # no k x k copy per value (12% of a point at Nside 16)
                r = sla.cholesky(m.T, lower=False, overwrite_a=True, check_finite=False).T
            except np.linalg.LinAlgError:  # pragma: no cover - I + PSD is positive definite
                raise self.not_pd("low-rank capacitance matrix", k) from None
            v = sla.solve_triangular(r, s[:, None] * self.h, lower=True, check_finite=False)
            quad[:, i] = self.zz - np.sum(v * v, axis=0)
            lnl[:, i] = -0.5 * (quad[:, i] + self.logdet_f + _logdet(r) + self.n * _LN2PI)
            if progress is not None:
                progress(1)
        return lnl, quad


def low_rank_tau(
    fixed: np.ndarray,
    basis: HarmonicBasis,
    low_variances: list[np.ndarray],
    data: np.ndarray,
    not_pd: Callable[[str, int], FgbiasError],
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``ln L`` and ``m^T (S + N)^-1 m`` for ``S + N = fixed + Y diag(d_i) Y^T``, each ``d_i``
    (a :class:`LowRankTau` used once).

    Parameters
    ----------
    fixed : ndarray (n, n)
        ``F`` (uK_CMB^2), overwritten by its Cholesky factor.
    basis : HarmonicBasis
        ``Y`` (n, k).
    low_variances : list of ndarray (k,)
        ``d`` (>= 0, uK_CMB^2) for each parameter value.
    data : ndarray (n, n_maps)
        Maps (uK_CMB).
    not_pd : callable
        Builds the error raised if ``F`` is not positive definite.
    progress : callable, optional
        Called with 1 after each parameter value.

    Returns
    -------
    lnl, quad : ndarray (n_maps, n_values)
    """
    return LowRankTau(fixed, basis, data, not_pd).lnl(low_variances, progress)


# --- r ----------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LowRankRFactor:
    """The O(k) r likelihood at one tau: ``ln det F``, eigenvalues ``mu`` and the projector.

    ``squared_projections(data)`` returns, per map, the column ``[z^T z, g_1^2 .. g_k^2]`` that
    :meth:`lnl` needs (see the module docstring).
    """

    tau: float
    n: int
    chol: np.ndarray  # L, F = L L^T
    u: np.ndarray  # (n, k): U = L^-1 Y C_t^{1/2}
    q: np.ndarray  # (k, k): eigenvectors of U^T U (g = Q^T U^T z, cheaper than forming Q^T U^T)
    mu: np.ndarray  # eigenvalues of U^T U, increasing
    logdet_f: float
    l_cut: int
    r0: float
    setup_s: float
    method: str = "low-rank"

    @property
    def r_min(self) -> float:
        top = float(self.mu[-1]) if self.mu.size else 0.0
        return -math.inf if top <= 0 else -1.0 / top

    def squared_projections(self, data: np.ndarray) -> np.ndarray:
        """Columns ``[z^T z, g_1^2 .. g_k^2]`` for data columns (n, n_maps)."""
        z = sla.solve_triangular(self.chol, data, lower=True, check_finite=False)
        g = self.q.T @ (self.u.T @ z)
        return np.vstack([np.sum(z * z, axis=0)[None, :], g * g])

    def lnl(self, r: np.ndarray, y2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ln L and the quadratic form, shape (n_maps, r.size), for ``squared_projections`` columns ``y2``."""
        r = np.atleast_1d(np.asarray(r, dtype=float))
        zz, g2 = y2[0], y2[1:]
        mu = self.mu
        quad = np.empty((y2.shape[1], r.size))
        logdet = np.empty(r.size)
        ok = 1.0 + r * (mu[-1] if mu.size else 0.0) > 0
        for a in range(0, r.size, _R_CHUNK):
            rc = np.where(ok[a:a + _R_CHUNK], r[a:a + _R_CHUNK], 0.0)
            one = 1.0 + rc[:, None] * mu[None, :]
            quad[:, a:a + _R_CHUNK] = (zz[:, None] - ((rc[:, None] / one) @ g2).T)
            logdet[a:a + _R_CHUNK] = np.sum(np.log(one), axis=1)
        lnl = -0.5 * (quad + (logdet + self.logdet_f)[None, :] + self.n * _LN2PI)
        lnl = np.where(ok[None, :], lnl, -np.inf)
        quad = np.where(ok[None, :], quad, np.nan)
        return lnl, quad

    def exact_fn(self, y2: np.ndarray) -> _LowRankRExact:
        return _LowRankRExact(self, y2)


class _LowRankRExact:
    """ln L(r) of one map, O(k) per r (picklable; holds no n x n matrix)."""

    def __init__(self, fac: LowRankRFactor, y2: np.ndarray) -> None:
        none = np.empty((0, 0))
        self.fac = LowRankRFactor(fac.tau, fac.n, none, none, none, fac.mu, fac.logdet_f, fac.l_cut, fac.r0,
                                  fac.setup_s)
        self.y2 = y2

    def __call__(self, r: np.ndarray) -> np.ndarray:
        return self.fac.lnl(r, self.y2)[0][0]


def low_rank_r_factor(
    fixed: np.ndarray,
    basis: HarmonicBasis,
    tensor_variances: np.ndarray,
    tau: float,
    r0: float,
    not_pd: Callable[[str, int], FgbiasError],
    t0: float | None = None,
) -> LowRankRFactor:
    """Factorize ``F`` (overwritten) and diagonalize the low-rank tensor part ``Y diag(c_t) Y^T``."""
    t0 = time.perf_counter() if t0 is None else t0
    n = fixed.shape[0]
    chol = _cholesky(fixed, f"fixed part of the low-rank r likelihood, tau={tau:g}", not_pd)
    u = sla.solve_triangular(chol, basis.y, lower=True, check_finite=False)
    u *= np.sqrt(tensor_variances)[None, :]
    mu, q = sla.eigh(u.T @ u, driver="evd", check_finite=False)
    mu = np.maximum(mu, 0.0)  # round-off below 0 of a Gram matrix
    return LowRankRFactor(float(tau), n, chol, u, q, mu, _logdet(chol), basis.l_cut, float(r0),
                          time.perf_counter() - t0)


# --- residual correction ----------------------------------------------------------------------
def moments(values: np.ndarray, lnl: np.ndarray) -> tuple[float, float]:
    """Mean and standard deviation of ``exp(lnl)`` on the grid ``values`` (trapezoid rule)."""
    from scipy.integrate import trapezoid

    v = np.asarray(values, dtype=float)
    f = np.where(np.isfinite(lnl), lnl, -np.inf)
    w = np.exp(f - np.max(f))
    norm = trapezoid(w, v)
    mean = float(trapezoid(w * v, v) / norm)
    var = float(trapezoid(w * (v - mean) ** 2, v) / norm)
    return mean, math.sqrt(max(var, 0.0))


#: Where the exact values are taken, as fractions of the posterior's 3-sigma range: nested, so
#: that each new value first checks the current polynomial and then joins it.
NODE_FRACTIONS = (0.5, 0.0, 1.0, 0.25, 0.75, 0.125, 0.875, 0.375, 0.625)
#: A check passes when adding a node moves the polynomial by at most CHECK_FRACTION x
#: tolerance anywhere on CHECK_POINTS points of the range (at the node itself that is the
#: previous polynomial's prediction error).
CHECK_FRACTION = 0.3
#: The same for the r residual, whose nodes fall where they are wanted (module docstring, item 3).
R_CHECK_FRACTION = 0.6
CHECK_POINTS = 201
#: A wanted node closer than this fraction of the range to a node already taken (or to the
#: anchor) is skipped: it adds no information but makes the fit ill-conditioned.  (On a study
#: map whose range started at r = 0.0027, next to the anchor at 0, the r residual took 8 dense
#: values, 4 without that node; errors 3e-4 and 3e-3.)  Half the finest spacing of NODE_FRACTIONS.
MERGE_FRACTION = 1.0 / 16.0
#: Half-width, in posterior sigma, of the range on which the residual is fitted and checked
#: (a little beyond the 3-sigma range the acceptance bound is stated for).
RANGE_SIGMA = 3.5
#: The fit range also covers where the (uncorrected) low-rank ln L is within this of its
#: maximum: the acceptance region is ln L >= max - 4.5, and the margin absorbs the residual.
RANGE_DLNL = 6.0


def fit_range(values: np.ndarray, lnl: np.ndarray, n_sigma: float = RANGE_SIGMA,
              dlnl: float = RANGE_DLNL) -> tuple[float, float]:
    """The range on which a residual is fitted: posterior mean +- ``n_sigma`` sigma (default
    RANGE_SIGMA), widened to every ``values`` whose ``lnl`` is within ``dlnl`` (RANGE_DLNL) of
    the maximum.  (With 3 and 4.5: the region where the acceptance bound is stated, which the
    likelihood checks stays inside the fitted range after its grid is refined.)

    ``values`` are the points the posterior lives on (r >= 0 for r); returns ``(lo, hi)``.
    The moments are trapezoid sums on ``values``: measured on a grid refined about the
    posterior (issue 21), not on a coarse one where a narrow posterior spans two points.
    """
    v = np.asarray(values, dtype=float)
    f = np.where(np.isfinite(lnl), lnl, -np.inf)
    mean, sd = moments(v, f)
    near = v[f >= np.max(f) - dlnl]
    return min(mean - n_sigma * sd, float(near.min())), max(mean + n_sigma * sd, float(near.max()))


@dataclass(frozen=True)
class ResidualFit:
    """The residual polynomials (ln L and quadratic form) and how they were verified."""

    lnl: PolynomialResidual
    quad: PolynomialResidual
    nodes: tuple[float, ...]
    check_error: float  # |predicted - exact| ln L at the last check (max over maps)
    converged: bool

    def exact_points(self, x0: float) -> tuple[float, ...]:
        """Where the corrected curve is exact: the nodes, and the fiducial ``x0`` if the fit is
        anchored there (a free fit, used when ``x0`` is far outside the range, is not zero at it)."""
        return ((float(x0),) if self.lnl.first_power == 1 else ()) + tuple(float(x) for x in self.nodes)


def fit_residual(
    x0: float,
    lo: float,
    hi: float,
    exact_minus_low_rank: Callable[[float], np.ndarray],
    tolerance: float = DLNL_TOLERANCE,
    snap: Callable[[float], float | None] | None = None,
    check_fraction: float = CHECK_FRACTION,
) -> ResidualFit:
    """Fit the truncation residual on ``[lo, hi]`` from exact values until it predicts the next one.

    Parameters
    ----------
    x0 : float
        Fiducial value, where the residual is zero (the low-rank form is exact there).  Used as
        an anchor when it lies within half a range of ``[lo, hi]``.
    lo, hi : float
        The posterior's 3-sigma range.
    exact_minus_low_rank : callable
        ``x -> array (n_maps, 2)``: dense minus low-rank ln L and quadratic form at ``x`` (one
        dense Cholesky per call).
    tolerance : float
        Allowed |Delta ln L|; a check passes at ``check_fraction * tolerance``.
    snap : callable, optional
        Maps a wanted node onto an allowed one (the tau grid), or None if none is left.
    check_fraction : float
        :data:`CHECK_FRACTION` (tau) or :data:`R_CHECK_FRACTION` (r).

    Returns
    -------
    ResidualFit
        ``converged`` is False when :data:`NODE_FRACTIONS` ran out before a check passed; the
        caller then uses the dense forms.
    """
    span = max(hi - lo, 1e-12)
    anchored = lo - 0.5 * span <= x0 <= hi + 0.5 * span
    check_x = np.linspace(lo, hi, CHECK_POINTS)
    nodes: list[float] = []
    values: list[np.ndarray] = []
    fit = None
    err = math.inf
    for frac in NODE_FRACTIONS:
        x = lo + frac * span
        if snap is not None:
            x = snap(x)
            if x is None:
                continue
        close = MERGE_FRACTION * span
        if any(abs(x - y) < close for y in nodes) or (anchored and abs(x - x0) < close):
            continue
        val = np.asarray(exact_minus_low_rank(x), dtype=float)  # (n_maps, 2)
        nodes.append(x)
        values.append(val)
        if len(nodes) >= 2:
            res = np.stack(values, axis=1)  # (n_maps, P, 2)
            new = (PolynomialResidual.fit(x0, tuple(nodes), res[:, :, 0], anchored),
                   PolynomialResidual.fit(x0, tuple(nodes), res[:, :, 1], anchored))
            if fit is not None:
                # how much the new node moved the polynomial anywhere in the range: at the
                # node itself this is the old polynomial's prediction error, and a one-point
                # check alone passed while the fit was off by 0.005 elsewhere
                err = float(np.max(np.abs(new[0](check_x) - fit[0](check_x))))
            fit = new
        if err <= check_fraction * tolerance:
            break
    if fit is None:  # pragma: no cover - at least two nodes exist on any grid we accept
        raise FgbiasError("too few points to fit the low-rank residual")
    # beyond the outermost nodes (and the anchor) the residual continues linearly
    ends = [*nodes, x0] if anchored else nodes
    fit = tuple(f.bounded(min(ends), max(ends)) for f in fit)
    return ResidualFit(fit[0], fit[1], tuple(nodes), err, err <= check_fraction * tolerance)


@dataclass(frozen=True)
class PolynomialResidual:
    """``R(x) = sum_p c_p (x - x0)^p`` with one row of ``c`` per map, exact at the nodes.

    Anchored (``p = 1..P``): zero at ``x0``, where the low-rank form is exact, and exact at the
    ``P`` nodes.  Free (``p = 0..P-1``): exact at the ``P`` nodes only (used when ``x0`` lies
    outside the range the nodes cover, where the anchor would be an extrapolation point).
    """

    x0: float
    coef: np.ndarray  # (n_maps, P)
    first_power: int = 1
    #: Outside [lo, hi] the polynomial is continued linearly (value and slope at the edge): a
    #: degree-P polynomial's own extrapolation grows without bound.
    lo: float = -math.inf
    hi: float = math.inf

    def bounded(self, lo: float, hi: float) -> PolynomialResidual:
        """The same polynomial on ``[lo, hi]``, linear outside."""
        return PolynomialResidual(self.x0, self.coef, self.first_power, float(lo), float(hi))

    @classmethod
    def fit(cls, x0: float, nodes: tuple[float, ...], residuals: np.ndarray, anchored: bool = True) -> PolynomialResidual:
        """``residuals`` (n_maps, P): exact minus low-rank value at the ``P`` distinct ``nodes``."""
        d = np.asarray(nodes, dtype=float) - x0
        first = 1 if anchored else 0
        vand = d[:, None] ** np.arange(first, first + d.size)[None, :]  # (P nodes, P powers)
        coef = np.linalg.solve(vand, np.asarray(residuals, dtype=float).T).T  # a P x P solve, P <= 3
        return cls(float(x0), coef, first)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Shape (n_maps, x.size)."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        xc = np.clip(x, self.lo, self.hi)
        d = xc - self.x0
        p = np.arange(self.first_power, self.first_power + self.coef.shape[1])
        value = self.coef @ (d[None, :] ** p[:, None])
        out = x - xc
        if np.any(out != 0):
            # d/dx of sum c_p d^p is sum p c_p d^(p-1) (the factor p removes a p = 0 term)
            dpow = d[None, :] ** np.maximum(p - 1, 0)[:, None]
            value = value + (self.coef @ (p[:, None] * dpow)) * out[None, :]
        return value

    def row(self, col: int) -> PolynomialResidual:
        return PolynomialResidual(self.x0, self.coef[col:col + 1], self.first_power, self.lo, self.hi)


class CorrectedExact:
    """ln L(x) of one map: the low-rank form plus its residual polynomial (picklable)."""

    def __init__(self, base: Callable[[np.ndarray], np.ndarray], residual: PolynomialResidual, col: int) -> None:
        self.base = base
        self.residual = residual.row(col)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.base(x) + self.residual(x)[0]
