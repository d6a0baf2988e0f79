"""Exact pixel likelihood of r and tau from a CMB Q/U map and its covariance (paper sect. 2.2).

``ln L(C_l) = -1/2 [m^T (S + N)^-1 m + ln det (S + N) + n ln 2 pi]`` over the unmasked pixels,
with ``m = [Q(p), U(p)]`` in uK_CMB, ``N`` the separation's posterior covariance of those
pixels and ``S`` the signal covariance (:mod:`fgbias.likelihood.signal`) of
``C_l = scalar(tau) + r tensor(tau)`` from the shipped spectra (``A_s e^{-2 tau}`` fixed).
``N`` holds the covariance's blocks and, where it has them, its low-rank modes ``V V^T`` (a
spectral parameter fitted per region: :mod:`fgbias.products`), added wherever ``N`` enters.

r (tau fixed).  ``S(r) + N = A + r B`` with ``A = S_scalar + N = L L^T`` and ``B = S_tensor``.
With ``L^-1 B L^-T = V diag(lambda) V^T`` (one Cholesky, one reduction, one symmetric
eigendecomposition) and ``y = V^T L^-1 m``::

    ln L(r) = -1/2 [sum_i y_i^2 / (1 + r lambda_i) + sum_i ln(1 + r lambda_i) + ln det A + n ln 2 pi]

which costs O(n) per r, for any r with ``1 + r lambda_max > 0`` (``S + N`` positive definite),
slightly negative r included.

tau (r fixed).  One Cholesky of ``S(tau) + N`` per tau; ``ln det`` from the factor's diagonal,
the quadratic form from one triangular solve.  The spectra at any tau of the shipped range
0.03..0.20 are the shipped grid interpolated in tau (:func:`fgbias.spectra.scalar_tensor` with
``interpolate=True``; nodes unchanged, accuracy in :mod:`fgbias.spectra`).

Grids that resolve the posterior (issue 21).  At LiteBIRD-class noise ``sigma(r) ~ 4e-4`` and
``sigma(tau) ~ 0.002-0.003``, below the step of the coarse grids (r: 1001 points on [0, 0.5],
5e-4 apart; tau: the 35 shipped values, 0.005 apart).  So each curve is computed on the coarse
grid first, which keeps the tails and the containment check, and then in union with a dense
block about the posterior (:meth:`~fgbias.likelihood.summary.LikelihoodCurve.refinement`):
spacing ``sigma / 40`` for r (O(n) or O(k) per point, to +-6 sigma) and ``sigma / 33`` for tau
(one k x k Cholesky per point in the low-rank form, to +-5.25 sigma, about 350 points), across
the peak, the maximum likelihood and the mean, sigma measured on the curve itself (for r near 0
the width of the one-sided posterior); a block is added again until the curve has 30 points per
sigma across the peak +- 5 sigma (36 for r, cheap), which its summary records and requires.
Where the form is low-rank the residual polynomial is fitted on the refined grid (its range
measured there), then the grid is refined on the corrected curve; if the corrected 3-sigma
region has left the fitted range the fit is redone on the union of the ranges.  The tau nodes of
the residual are grid points, and the tau grid is shared by the maps of one call (one block
across their posteriors).  The low-rank tau form first scouts the uncorrected curve at 4 points
per sigma (that curve can be far from the corrected one: Nside 8 at 0.01 uK, sigma 0.0038
against 0.0027), enough for the residual's range, and places the fine block on the corrected
curve.  Measured on the LiteBIRD-class test case (``tests/likelihood/test_resolution.py``,
Nside 8, 0.01 uK): r 37 points per sigma, max |Delta ln L| against the dense form 7.5e-4 over
the 3-sigma range; tau 36 points per sigma, 8.8e-5.

Lensing amplitude.  ``a_lens`` scales the lensed scalar BB of ``S`` (``S_scalar`` above), as the
simulator draws it (:mod:`fgbias.sky.cmb`); EE unchanged.

Low-rank forms (default).  Unless ``dense=True`` (``--exact-dense``), both likelihoods use the
Woodbury forms of :mod:`fgbias.likelihood.lowrank`: one Cholesky of a fixed part per map and
k x k problems per point for the multipoles ``l <= l_cut``, the dependence above ``l_cut``
restored by a residual polynomial fitted on a few dense values about the posterior and
checked on the next one; where a check fails the dense forms above are used.  They stay the
exact reference of the tests.  ``r_curves`` of more than ``lowrank.MAX_MAPS`` maps uses the
dense r form (one eigendecomposition shared by all maps).

Numerics: Cholesky and triangular solves only, no explicit inverse.  If ``S + N`` is not
positive definite a :class:`~fgbias.errors.FgbiasError` says so; ``regularization`` (uK_CMB^2)
adds that much white noise to the diagonal of ``N``, only when asked.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
import scipy.linalg as sla
from scipy.linalg import lapack

from fgbias.errors import FgbiasError, MapError
from fgbias.io import nside_of_length
from fgbias.likelihood import lowrank
from fgbias.likelihood.signal import SignalGeometry, signal_geometry
from fgbias.likelihood.summary import CONTAINED_DLNL, LikelihoodCurve, LikelihoodSurface, block_points
from fgbias.products import CMBCovariance
from fgbias.progress import progress_bar
from fgbias.spectra import (INTERPOLATION_RTOL, INTERPOLATION_RTOL_LOW, LOW_TAU, CMBSpectra, check_a_lens,
                            scalar_tensor, tau_grid)

__all__ = ["PixelLikelihood", "default_r_grid", "DEFAULT_R_MAX", "DEFAULT_R_POINTS"]

#: Default r grid: DEFAULT_R_POINTS points on [0, DEFAULT_R_MAX] (extended if needed).
DEFAULT_R_MAX = 0.5
DEFAULT_R_POINTS = 1001
#: Largest r the automatic extension goes to before giving up.
R_EXTEND_LIMIT = 1000.0
#: Above this many unmasked values (Nside 32: 18,186) the low-rank r factor's Cholesky shares the
#: n x n workspace with the dense nodes of its residual (2.6 GB less at Nside 32; the factor then
#: serves one r_curves call).  Below it the factor is kept for later maps.
SHARED_WORKSPACE_N = 8192
#: Relative asymmetry of N tolerated (round-off of a covariance written by another code).
_SYMMETRY_RTOL = 1e-10
_LN2PI = math.log(2.0 * math.pi)
#: r values evaluated together by the O(n) formula (bounds the (chunk, n) temporaries).
_R_CHUNK = 256
#: Refinement of the grids about the posterior (issue 21, module docstring): spacing at most
#: sigma / *_PER_SIGMA over the peak, ML and mean +- *_SIGMAS sigma.  r points cost O(n), so r
#: takes a margin (40 for the 30 required, to 6 sigma, and a new block below 36); a tau point
#: costs a k x k Cholesky (18 ms at Nside 16), so tau takes 33 per sigma to 5.25 sigma (about 350
#: points), a margin of 10% for the change of sigma between the block's estimate and the end.
R_REFINE_PER_SIGMA = 40.0
R_REFINE_SIGMAS = 6.0
R_REFINE_ACCEPT = 36.0
TAU_REFINE_PER_SIGMA = 33.0
TAU_REFINE_SIGMAS = 5.25
#: Points per sigma of the low-rank tau form's first block, on the curve without its residual
#: (enough for the trapezoid moments of the residual's fit range: exact to ~1e-8 for a Gaussian).
TAU_SCOUT_PER_SIGMA = 4.0
#: Most points one tau block may add (a coarser step beyond).
TAU_REFINE_MAX = 2000
#: Rounds of refinement (a block measured on a coarse grid can miss: the next round uses the
#: width measured on the block) and of residual fits (when the corrected posterior leaves the
#: fitted range).
REFINE_ROUNDS = 4
REFIT_ROUNDS = 3
#: Spectra whose Wigner sums the dense tau form takes at once.
_TAU_CHUNK = 32

SpectraFn = Callable[[float], tuple[CMBSpectra, CMBSpectra]]


def default_r_grid(r_max: float = DEFAULT_R_MAX, points: int = DEFAULT_R_POINTS) -> np.ndarray:
    """``points`` values evenly spaced on ``[0, r_max]``."""
    if not (math.isfinite(r_max) and r_max > 0):
        raise FgbiasError(f"r_max must be a positive number, got {r_max}")
    if int(points) < 3:
        raise FgbiasError(f"the r grid needs at least 3 points, got {points}")
    return np.linspace(0.0, float(r_max), int(points))


def _not_pd(what: str, n: int) -> FgbiasError:
    return FgbiasError(
        f"S + N is not positive definite ({what}, n = {n}); the covariance may be singular: "
        f"pass regularization=V (white noise of V uK_CMB^2 added to the diagonal of N, "
        f"--regularization V) if that is acceptable"
    )


def _cholesky(a: np.ndarray, what: str) -> np.ndarray:
    """In-place lower Cholesky factor (:func:`fgbias.likelihood.lowrank._cholesky`) with this
    module's not-positive-definite message."""
    return lowrank._cholesky(a, what, _not_pd)


_logdet = lowrank._logdet


def dense_r_factor(a: np.ndarray, s_tensor: np.ndarray, tau: float, what: str = "S_scalar + N",
                   t0: float | None = None, not_pd: Callable[[str, int], FgbiasError] | None = None) -> _RFactor:
    """The exact O(n)-per-r factor of ``A + r S_tensor``: ``A = L L^T`` and the eigenpairs of
    ``L^-1 S_tensor L^-T``.

    Both arguments (n, n, uK_CMB^2) are overwritten: ``a`` (``S_scalar + N``) by ``L``,
    ``s_tensor`` by the eigenvectors.  ``not_pd`` builds the error raised if ``a`` is not
    positive definite (default: this module's message).
    """
    t0 = time.perf_counter() if t0 is None else t0
    chol = lowrank._cholesky(a, what, not_pd or _not_pd)
    # K = L^-1 S_t L^-T (LAPACK sygst: one reduction, n^3 flops, lower triangle referenced)
    # (S_t is symmetric, so its transpose is the same matrix in Fortran order: no copy)
    k, info = lapack.dsygst(s_tensor.T, chol, itype=1, lower=1, overwrite_a=1)
    if info != 0:  # pragma: no cover - only on invalid arguments
        raise RuntimeError(f"LAPACK dsygst failed with info={info}")
    lam, vecs = sla.eigh(k, lower=True, driver="evd", overwrite_a=True, check_finite=False)
    return _RFactor(tau, chol, lam, vecs, _logdet(chol), time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class _RFactor:
    """Everything the O(n) r likelihood needs at one tau: ``L``, eigenpairs, ``ln det A``."""

    tau: float
    chol: np.ndarray  # L, lower, A = S_scalar + N = L L^T
    lam: np.ndarray  # eigenvalues of L^-1 S_tensor L^-T, increasing
    vecs: np.ndarray  # their eigenvectors (columns)
    logdet_a: float
    setup_s: float

    method = "dense"

    @property
    def r_min(self) -> float:
        """Smallest r at which ``S + N`` stays positive definite (``-1/lambda_max``)."""
        top = float(self.lam[-1])
        return -math.inf if top <= 0 else -1.0 / top

    def project(self, data: np.ndarray) -> np.ndarray:
        """``y = V^T L^-1 m`` for data columns (n, k)."""
        z = sla.solve_triangular(self.chol, data, lower=True, check_finite=False)
        return self.vecs.T @ z

    def squared_projections(self, data: np.ndarray) -> np.ndarray:
        """``y^2`` (n, k), what :meth:`lnl` needs, for data columns (n, k)."""
        return self.project(data) ** 2

    def exact_fn(self, y2: np.ndarray) -> _RExact:
        """ln L(r) of one map (column ``y2``), without the n x n factors."""
        return _RExact(self, y2)

    def lnl(self, r: np.ndarray, y2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ln L and the quadratic form, shape (k, r.size), for squared projections y2 (n, k)."""
        r = np.atleast_1d(np.asarray(r, dtype=float))
        n = self.lam.size
        quad = np.empty((y2.shape[1], r.size))
        logdet = np.empty(r.size)
        ok = 1.0 + r * self.lam[-1] > 0
        if self.lam[0] < 0:
            ok &= 1.0 + r * self.lam[0] > 0
        for a in range(0, r.size, _R_CHUNK):  # bounded temporaries: (chunk, n)
            rc = np.where(ok[a:a + _R_CHUNK], r[a:a + _R_CHUNK], 0.0)
            one = 1.0 + rc[:, None] * self.lam[None, :]
            quad[:, a:a + _R_CHUNK] = ((1.0 / one) @ y2).T
            logdet[a:a + _R_CHUNK] = np.sum(np.log(one), axis=1)
        lnl = -0.5 * (quad + (logdet + self.logdet_a)[None, :] + n * _LN2PI)
        lnl = np.where(ok[None, :], lnl, -np.inf)
        quad = np.where(ok[None, :], quad, np.nan)
        return lnl, quad


class PixelLikelihood:
    """Exact pixel likelihood of a CMB Q/U map, for r and tau.

    Parameters
    ----------
    cmb_map : ndarray, shape (2, npix)
        Q, U in uK_CMB (healpy/COSMO convention, RING): the separation's posterior mean.
    covariance : CMBCovariance
        Its posterior covariance (uK_CMB^2), same Nside.
    mask : ndarray, shape (npix,)
        True (or > 0.5) where the pixel is used.
    lmax : int, optional
        Band limit of ``S``; default ``4 Nside``, that of the simulator.
    regularization : float
        White noise (uK_CMB^2) added to the diagonal of ``N``; 0 (default) adds nothing.  Use it
        only to rescue a singular covariance, and say so when reporting results.
    pixwin : bool
        Include the HEALPix polarization pixel window in ``S`` (the simulator applies it).
    spectra : callable, optional
        ``tau -> (scalar, tensor at r = 1)``; default :func:`fgbias.spectra.scalar_tensor` with
        ``interpolate=True`` (any tau of the shipped range 0.03..0.20) and ``a_lens``.
    taus : array_like, optional
        Optical depths at which ``spectra`` can be evaluated (a custom ``spectra`` is used there
        only: no refinement of the tau grid); default the shipped grid, the coarse pass of the
        tau likelihood, which the default spectra refine anywhere in its range.
    dense : bool
        Use the dense exact forms for r and tau (the reference) instead of the low-rank ones
        of :mod:`fgbias.likelihood.lowrank` (default False).
    l_cut : int, optional
        Multipole split of the low-rank forms; default
        :func:`fgbias.likelihood.lowrank.default_l_cut` (by cost).
    a_lens : float
        Lensing amplitude of ``S``: the lensed scalar BB times ``a_lens`` (1, the default: no
        delensing; finite, >= 0); it must be that of the map's CMB (the simulator's
        ``simulation.cmb.a_lens``).  Only with the default spectra.

    Notes
    -----
    Factorizations are cached on the instance: the r likelihood at a given tau is set up once
    and then serves any r grid and any other map with the same covariance
    (:meth:`r_curves`), which is what makes ensembles cheap.
    """

    def __init__(
        self,
        cmb_map: np.ndarray,
        covariance: CMBCovariance,
        mask: np.ndarray,
        lmax: int | None = None,
        regularization: float = 0.0,
        pixwin: bool = True,
        spectra: SpectraFn | None = None,
        taus=None,
        dense: bool = False,
        l_cut: int | None = None,
        a_lens: float = 1.0,
    ) -> None:
        t0 = time.perf_counter()
        m = np.asarray(cmb_map, dtype=np.float64)
        if m.ndim != 2 or m.shape[0] != 2:
            raise MapError(f"the CMB map must have shape (2, npix) = (Q, U), got {m.shape}")
        nside = nside_of_length(m.shape[1], "CMB map")
        _check_finite(m, "CMB map")
        if not isinstance(covariance, CMBCovariance):
            raise FgbiasError(f"covariance must be a CMBCovariance, got {type(covariance).__name__}")
        if covariance.npix != m.shape[1]:
            raise MapError(f"covariance is for Nside {nside_of_length(covariance.npix, 'covariance')} "
                           f"({covariance.npix} pixels) but the CMB map has Nside {nside} ({m.shape[1]} pixels)")
        keep = _mask_pixels(mask, m.shape[1], nside)
        reg = float(regularization)
        if not (math.isfinite(reg) and reg >= 0):
            raise FgbiasError(f"regularization must be a finite non-negative variance (uK_CMB^2), got {regularization}")

        self.nside = nside
        self.pixels = keep
        self.n = 2 * keep.size
        self.lmax = lmax
        self.pixwin = bool(pixwin)
        self.regularization = reg
        self.dense = bool(dense)
        self.l_cut = l_cut
        self.a_lens = check_a_lens(a_lens, "a_lens")
        if spectra is not None and self.a_lens != 1.0:
            raise FgbiasError("a_lens scales the shipped spectra; a spectra function must include the "
                              "lensing amplitude itself (pass a_lens=1)")
        # the default spectra interpolate the shipped grid in tau (fgbias.spectra): any tau of
        # its range, so the tau grid can be refined about a narrow posterior
        self._interpolable = spectra is None
        self._spectra = spectra or partial(scalar_tensor, interpolate=True, a_lens=self.a_lens)
        self._taus = np.asarray(tau_grid() if taus is None else taus, dtype=float)
        self.data = np.concatenate([m[0, keep], m[1, keep]])
        # N of the unmasked pixels: its diagonal and its off-diagonal entries (the Q-U pairs of a
        # pixel2x2 covariance, a patch's blocks), never a dense n x n matrix (2.6 GB at Nside 32)
        self.noise_is_diagonal = covariance.kind == "diagonal"
        if self.noise_is_diagonal:
            self.noise_diag = _diagonal_noise(covariance, keep)
            self._noise_off = None
        else:
            self.noise_diag, self._noise_off = _sparse_noise(covariance, keep)
        self.noise_diag = self.noise_diag + reg
        # the low-rank part (CMBCovariance.modes: a spectral parameter shared by a region), as
        # columns V (n, k) of the unmasked values: N = blocks + V V^T, added wherever N is
        self._noise_modes = covariance.mode_matrix(keep) if covariance.n_modes else None
        self.geometry: SignalGeometry = signal_geometry(nside, keep, lmax)
        self._rfactors: dict[float, _RFactor] = {}
        self._work: np.ndarray | None = None
        self.setup_s = time.perf_counter() - t0

    # --- helpers ---------------------------------------------------------------------------
    def _check_tau(self, tau: float) -> float:
        """``tau`` (a grid value to 1e-9 becomes that value), or FgbiasError: off the range of
        the spectra (default spectra: interpolated between their values, never extrapolated),
        or off the grid of a custom ``spectra``."""
        tau = float(tau)
        i = int(np.argmin(np.abs(self._taus - tau)))
        if abs(self._taus[i] - tau) <= 1e-9:
            return float(self._taus[i])
        lo, hi = float(self._taus[0]), float(self._taus[-1])
        if self._interpolable:
            if math.isfinite(tau) and lo <= tau <= hi:
                return tau
            raise FgbiasError(f"tau={tau:g} is outside the range of the shipped spectra ({lo:g}..{hi:g}; "
                              f"interpolated between their values, not extrapolated)")
        raise FgbiasError(f"tau={tau:g} is not on the grid of shipped spectra "
                          f"({lo:g}..{hi:g} in steps of {(hi - lo) / max(1, self._taus.size - 1):g})")

    def _data_matrix(self, maps) -> np.ndarray:
        if maps is None:
            return self.data[:, None]
        arr = np.asarray(maps, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[1] != 2 or arr.shape[2] != 12 * self.nside**2:
            raise MapError(f"maps must have shape (n_maps, 2, {12 * self.nside ** 2}), got {np.shape(maps)}")
        _check_finite(arr, "maps")
        return np.concatenate([arr[:, 0, self.pixels], arr[:, 1, self.pixels]], axis=1).T

    @property
    def noise(self) -> np.ndarray:
        """``N`` of the unmasked pixels (n, n) in uK_CMB^2, regularization included."""
        return self._add_noise(np.zeros((self.n, self.n)))

    def _add_noise(self, s: np.ndarray) -> np.ndarray:
        s[np.diag_indices(self.n)] += self.noise_diag
        if self._noise_off is not None:
            rows, cols, vals = self._noise_off
            s[rows, cols] += vals  # distinct (row, col) pairs: no entry is added twice
        if self._noise_modes is not None:
            v = self._noise_modes
            s += v @ v.T
        return s

    def _workspace(self) -> np.ndarray:
        """This instance's n x n scratch matrix (allocated once: a fresh one is paged in again).

        Whoever takes it may overwrite it, so a cached r factor whose Cholesky lives in it (above
        :data:`SHARED_WORKSPACE_N`) is dropped first; a later call rebuilds it.
        """
        if self._work is None:
            self._work = np.empty((self.n, self.n))
        self._rfactors = {key: f for key, f in self._rfactors.items() if not np.may_share_memory(f.chol, self._work)}
        return self._work

    def total_covariance(self, r: float = 0.0, tau: float = 0.1, out: np.ndarray | None = None) -> np.ndarray:
        """``S(r, tau) + N`` (n, n) in uK_CMB^2, written into ``out`` when given."""
        scalar, tensor = self._spectra(self._check_tau(tau))
        s = self.geometry.covariance(scalar.ee + r * tensor.ee, scalar.bb + r * tensor.bb, self.pixwin, out=out)
        return self._add_noise(s)

    def log_likelihood(self, r: float = 0.0, tau: float = 0.1, maps=None) -> tuple[np.ndarray, np.ndarray]:
        """Brute-force ``ln L`` and ``m^T (S+N)^-1 m`` at one (r, tau), by Cholesky.

        Returns arrays of length ``n_maps`` (1 for the instance's own map).
        """
        return self._dense_at(r, tau, self._data_matrix(maps))

    def _dense_at(self, r: float, tau: float, data: np.ndarray, cov: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Dense ``ln L`` and quadratic form at (r, tau) for data columns (n, n_maps).

        ``cov``: ``S(r, tau) + N`` when the caller has it (it is overwritten), else it is assembled.
        """
        cov = self.total_covariance(r, tau) if cov is None else cov
        chol = _cholesky(cov, f"r={r:g}, tau={tau:g}")
        z = sla.solve_triangular(chol, data, lower=True, check_finite=False)
        quad = np.sum(z * z, axis=0)
        return -0.5 * (quad + _logdet(chol) + self.n * _LN2PI), quad

    def chi2(self, r: float = 0.0, tau: float = 0.1, maps=None) -> np.ndarray:
        """``m^T (S+N)^-1 m / n`` at (r, tau): 1 +- sqrt(2/n) for a map drawn from ``S + N``."""
        return self.log_likelihood(r, tau, maps)[1] / self.n

    # --- r -----------------------------------------------------------------------------------
    def r_factor(self, tau: float = 0.1) -> _RFactor:
        """The (cached) generalized eigendecomposition of S_tensor against S_scalar + N at tau."""
        tau = self._check_tau(tau)
        if tau in self._rfactors:
            return self._rfactors[tau]
        fac = self._make_rfactor(tau)
        self._rfactors = {tau: fac}  # keep one: each holds n x n matrices
        return fac

    def _make_rfactor(self, tau: float):
        if not self.dense:
            fac = self._low_rank_rfactor(tau)
            if fac is not None:
                return fac
        return self._dense_rfactor(tau)

    def _dense_rfactor(self, tau: float) -> _RFactor:
        t0 = time.perf_counter()
        scalar, tensor = self._spectra(tau)
        s_scalar, s_tensor = self.geometry.covariances([(scalar.ee, scalar.bb), (tensor.ee, tensor.bb)], self.pixwin)
        return dense_r_factor(self._add_noise(s_scalar), s_tensor, tau, f"r=0, tau={tau:g}", t0)

    def r_curve(self, r_grid=None, tau: float = 0.1, points: int = DEFAULT_R_POINTS) -> LikelihoodCurve:
        """Exact ln L(r) at fixed tau for the instance's map; see :meth:`r_curves`."""
        return self.r_curves(None, r_grid, tau, points)[0]

    def r_curves(self, maps=None, r_grid=None, tau: float = 0.1, points: int = DEFAULT_R_POINTS) -> list[LikelihoodCurve]:
        """Exact ln L(r) at fixed tau, one curve per map, sharing one factorization.

        Parameters
        ----------
        maps : ndarray (n_maps, 2, npix), optional
            Other Q/U maps (uK_CMB) with the same covariance; default the instance's map.
        r_grid : array_like, optional
            Explicit grid (dimensionless).  Default: :data:`DEFAULT_R_POINTS` points on
            ``[0, 0.5]``, doubled in range (same spacing) until the posterior is contained,
            plus points on ``(r_min, 0)`` where ``S + N`` stays positive definite (for an
            unbiased maximum-likelihood r at r = 0).  An explicit grid must contain the
            posterior, else FgbiasError.  Either is then refined about each map's posterior
            to at least 30 points per sigma (module docstring); its own points are kept.
        tau : float
            Optical depth held fixed (on the shipped grid).
        points : int
            Points of the default grid on [0, 0.5] (at least 3; the spacing is kept when the
            grid is extended).
        """
        t0 = time.perf_counter()
        if int(points) < 3:
            raise FgbiasError(f"the r grid needs at least 3 points, got {points}")
        reused = self._check_tau(tau) in self._rfactors
        with progress_bar(2 + (0 if self.dense else 3), "r likelihood", unit="step") as bar:
            return self._r_curves(maps, r_grid, tau, points, t0, reused, bar)

    def _r_curves(self, maps, r_grid, tau, points, t0, reused, bar) -> list[LikelihoodCurve]:
        data = self._data_matrix(maps)
        if data.shape[1] > lowrank.MAX_MAPS and not self.dense:
            # many maps share one dense factor, O(n) per map and r: cheaper than checked nodes
            fac = self._cached_dense_rfactor(tau)
        else:
            fac = self.r_factor(tau)
        bar.update(1)
        explicit = r_grid is not None
        grid = None
        if explicit:
            grid = np.asarray(r_grid, dtype=float)
            if grid.ndim != 1 or grid.size < 3 or not np.all(np.isfinite(grid)) or np.any(np.diff(grid) <= 0):
                raise FgbiasError(f"the r grid must hold >= 3 finite increasing values, got {grid.size} values")
        t1 = time.perf_counter()
        y2, grids, lnls, quads = self._r_grids(fac, data, grid, int(points))
        coarse = [g.size for g in grids]
        # resolve each posterior (O(n) or O(k) per added point), before the residual's range is
        # measured on the grid: on the coarse grid a posterior of sigma 4e-4 spans two points
        grids, lnls, quads = self._refine_r(fac, y2, grids, lnls, quads, None)
        bar.update(1)
        residual = None
        if fac.method == "low-rank":
            residual, grids, lnls, quads = self._corrected_r(fac, data, y2, grids, lnls, quads, bar.update)
            if residual is None:  # the residual is not smooth enough: exact dense forms
                fac = self._cached_dense_rfactor(tau)
                y2, grids, lnls, quads = self._r_grids(fac, data, grid, int(points))
                coarse = [g.size for g in grids]
                grids, lnls, quads = self._refine_r(fac, y2, grids, lnls, quads, None)
        curves = []
        for col in range(y2.shape[1]):
            values, lnl, quad = grids[col], lnls[col], quads[col]
            exact = fac.exact_fn(y2[:, col:col + 1])
            if residual is not None:
                exact = lowrank.CorrectedExact(exact, residual.lnl, col)
                lnl = lnl + residual.lnl(values)[col]
                quad = quad + residual.quad(values)[col]
            curve = LikelihoodCurve("r", values, lnl, quad, self.n, {"tau": fac.tau, "a_lens": self.a_lens},
                                    prior_min=0.0, timing={}, exact=exact,
                                    grid_info={"coarse_points": int(coarse[col]),
                                               "refined_points": int(values.size - coarse[col]),
                                               **self._interpolation_info([fac.tau])})
            if explicit:
                _require_contained(curve)
            curves.append(curve)
        t_eval = time.perf_counter() - t1
        per_point = t_eval / max(1, sum(c.values.size for c in curves))
        info = {"method": fac.method}
        if residual is not None:
            info.update(l_cut=int(fac.l_cut), modes=lowrank.mode_count(fac.l_cut), fiducial=float(fac.r0),
                        exact_at=[*residual.exact_points(fac.r0)], check_dlnl=float(residual.check_error))
        timing = {**info, "setup_s": float(fac.setup_s), "setup_reused": reused,
                  "eval_s": float(t_eval), "per_point_s": float(per_point),
                  "total_s": float(time.perf_counter() - t0)}
        for c in curves:
            c.timing.update(timing)
        return curves

    def _refine_r(self, fac, y2: np.ndarray, grids, lnls, quads, residual):
        """Each map's grid with dense blocks about its posterior (:meth:`LikelihoodCurve.refinement`)
        until it has :data:`~fgbias.likelihood.summary.MIN_POINTS_PER_SIGMA` points per sigma.

        ``lnls``, ``quads`` are and stay those of ``fac`` (the low-rank form without its residual);
        the blocks are placed on the curve ``residual`` corrects, when given.  A block costs
        O(n) (dense) or O(k) (low-rank) per point, and stays within the grid's range.
        """
        out_g, out_l, out_q = [], [], []
        for col in range(y2.shape[1]):
            yc = y2[:, col:col + 1]
            values, lnl, quad = grids[col], lnls[col], quads[col]
            base = fac.exact_fn(yc)
            fn = base if residual is None else lowrank.CorrectedExact(base, residual.lnl, col)
            for _ in range(REFINE_ROUNDS):
                shown = lnl if residual is None else lnl + residual.lnl(values)[col]
                curve = LikelihoodCurve("r", values, shown, quad, self.n, {}, prior_min=0.0, exact=fn,
                                        min_points_per_sigma=None)
                new = curve.refinement(R_REFINE_PER_SIGMA, R_REFINE_SIGMAS, accept=R_REFINE_ACCEPT)
                if new.size == 0:
                    break
                l_new, q_new = fac.lnl(new, yc)
                values, (lnl, quad) = _merge(values, (lnl, quad), new, (l_new[0], q_new[0]))
            out_g.append(values)
            out_l.append(lnl)
            out_q.append(quad)
        return out_g, out_l, out_q

    def _r_fit_range(self, grids, lnls, residual, n_sigma: float = lowrank.RANGE_SIGMA,
                     dlnl: float = lowrank.RANGE_DLNL) -> tuple[float, float]:
        """Union over maps of :func:`lowrank.fit_range` on ``r >= 0`` (of the corrected curves
        when ``residual`` is given)."""
        lo, hi = math.inf, -math.inf
        for col, (values, lnl) in enumerate(zip(grids, lnls)):
            pos = values >= 0
            shown = lnl if residual is None else lnl + residual.lnl(values)[col]
            a, b = lowrank.fit_range(values[pos], shown[pos], n_sigma, dlnl)
            lo, hi = min(lo, a), max(hi, b)
        return max(lo, 0.0), hi

    def _corrected_r(self, fac, data, y2, grids, lnls, quads, progress):
        """The residual of the low-rank r form, fitted on the refined grids, and the grids
        refined again on the corrected curves.

        The residual is fitted on the union over maps of :func:`lowrank.fit_range` of the
        uncorrected curves.  If the corrected curves' 3-sigma region (``ln L >= max - 4.5`` and
        mean +- 3 sigma, where the acceptance bound is stated) leaves that range, the fit is redone
        on the union of both ranges (at most :data:`REFIT_ROUNDS` fits).  Returns ``(None, ...)``
        when a fit does not converge or the range does not settle (the caller uses the dense form).
        """
        lo, hi = self._r_fit_range(grids, lnls, None)
        for _ in range(REFIT_ROUNDS):
            fit = self._r_residual(fac, data, y2, lo, hi, progress)
            if not fit.converged:
                return None, grids, lnls, quads
            grids, lnls, quads = self._refine_r(fac, y2, grids, lnls, quads, fit)
            a, b = self._r_fit_range(grids, lnls, fit, 3.0, 4.5)
            if a >= lo and b <= hi:
                return fit, grids, lnls, quads
            a, b = self._r_fit_range(grids, lnls, fit)
            lo, hi = min(lo, a), max(hi, b)
        return None, grids, lnls, quads

    def _cached_dense_rfactor(self, tau: float) -> _RFactor:
        tau = self._check_tau(tau)
        key = ("dense", tau)
        if key not in self._rfactors:
            self._rfactors = {key: self._dense_rfactor(tau)}  # keep one: n x n matrices
        return self._rfactors[key]

    def _r_grids(self, fac, data: np.ndarray, grid: np.ndarray | None, points: int):
        """Squared projections, then per map the grid (given or automatic), ln L and quadratic form."""
        if grid is not None and grid[0] <= fac.r_min:
            raise FgbiasError(f"r={grid[0]:g} makes S + N not positive definite: the r grid must start "
                              f"above {fac.r_min:.4g}")
        y2 = fac.squared_projections(data)
        grids, lnls, quads = [], [], []
        for col in range(y2.shape[1]):
            yc = y2[:, col:col + 1]
            values = grid if grid is not None else self._auto_r_grid(fac, yc, points)
            lnl, quad = fac.lnl(values, yc)
            grids.append(values)
            lnls.append(lnl[0])
            quads.append(quad[0])
        return y2, grids, lnls, quads

    def _r_residual(self, fac, data: np.ndarray, y2: np.ndarray, lo: float, hi: float, progress) -> lowrank.ResidualFit:
        """The truncation residual of the low-rank r form, fitted and checked on dense values on
        ``[lo, hi]`` (:meth:`_r_fit_range`, r >= 0)."""
        # the fit range is where the posterior lives, r >= 0 (the prior): S + N stays positive
        # definite down to r_min < 0, but near it the dense and low-rank ln det both have a log
        # singularity, at slightly different r, so the residual is far from polynomial on the
        # negative side (a degree-8 fit on [-0.02, 0.35] missed by 2e-3 at Nside 16), and even
        # its nearness slows the convergence on [0, hi]: with nodes down to r_min / 4 the bench
        # map needed 8 dense values, from r = 0 (the exact anchor) 4.  Below 0 the residual is
        # continued linearly from the anchor; that curve serves only the maximum-likelihood r of
        # a sky whose ML is negative (tested against the dense one)
        lo = max(lo, 0.0)

        # every node refills one n x n buffer (the workspace of this instance): assembling
        # S(r) + N afresh costs 0.11 s at Nside 16, less than a Cholesky's third, and a buffer
        # per node would page in 165 MB each (2.6 GB at Nside 32)
        # (above SHARED_WORKSPACE_N the factor's L is this buffer: what follows needs only its
        # eigenvalues and the projections already taken, and _workspace drops it from the cache)
        buf = self._workspace()

        def diff(x: float) -> np.ndarray:
            e_lnl, e_quad = self._dense_at(x, fac.tau, data, self.total_covariance(x, fac.tau, out=buf))
            a_lnl, a_quad = fac.lnl(np.array([x]), y2)
            progress(1)
            return np.stack([e_lnl - a_lnl[:, 0], e_quad - a_quad[:, 0]], axis=1)

        return lowrank.fit_residual(fac.r0, lo, hi, diff, check_fraction=lowrank.R_CHECK_FRACTION)

    def r_curves_each(self, maps, tau: float = 0.1, points: int = DEFAULT_R_POINTS) -> list[LikelihoodCurve]:
        """ln L(r) of each map exactly as :meth:`r_curve` computes it for that map alone.

        For maps that share this covariance (issue 23: the maps of one separation at every input
        r).  Unlike :meth:`r_curves`, whose low-rank residual is fitted once on the union of the
        maps' ranges, each map gets its own grid, refinement and residual fit, so each curve is the
        one a likelihood of that map alone returns (to rounding).  What the maps share is the
        factor at ``tau`` (the low-rank setup: basis, projections and k x k factorization), built
        once.  The residual's dense nodes are the map's own (they are placed on its range; the
        anchor at the fiducial r needs none), so they are not shared.  Two cases rebuild the
        factor for a later map: above :data:`SHARED_WORKSPACE_N` (Nside 32), where the factor's
        Cholesky lives in the n x n buffer that the dense nodes overwrite, and after a map that
        fell back to the dense form (one factor is cached); each curve is still exact.

        Parameters
        ----------
        maps : ndarray (n_maps, 2, npix)
            Q/U maps, uK_CMB, with this instance's covariance.
        tau, points
            As for :meth:`r_curves`.
        """
        arr = np.asarray(maps, dtype=np.float64)
        self._data_matrix(arr)  # shape and finiteness, before any work
        return [self.r_curves(arr[col:col + 1], None, tau, points)[0] for col in range(arr.shape[0])]

    def _auto_r_grid(self, fac: _RFactor, y2: np.ndarray, points: int) -> np.ndarray:
        r_max, base = DEFAULT_R_MAX, points
        step = r_max / (points - 1)
        while True:
            pos = np.linspace(0.0, r_max, points)
            lnl, _ = fac.lnl(pos, y2)
            if lnl[0, -1] < np.max(lnl) - CONTAINED_DLNL or r_max >= R_EXTEND_LIMIT:
                break
            r_max *= 2.0
            points = int(round(r_max / step)) + 1
            points = min(points, 64 * base)  # a very wide posterior does not need the fine step
        # negative side, down to just above r_min (ln L -> -inf there)
        lo = max(fac.r_min * (1.0 - 1e-6), -r_max)
        n_neg = int(min(max(50, math.ceil(-lo / step)), base))
        neg = np.linspace(lo, 0.0, n_neg + 1)[:-1]
        return np.concatenate([neg, pos])

    # --- tau ---------------------------------------------------------------------------------
    def tau_curve(self, tau_grid=None, r: float = 0.0) -> LikelihoodCurve:
        """Exact ln L(tau) at fixed r for the instance's map; see :meth:`tau_curves`."""
        return self.tau_curves(None, tau_grid, r)[0]

    def tau_curves(self, maps=None, tau_grid=None, r: float = 0.0) -> list[LikelihoodCurve]:
        """Exact ln L(tau) at fixed r, one curve per map, on one grid shared by all maps.

        The coarse pass runs on ``tau_grid`` (default the 35 shipped values, 0.03..0.20); then,
        with the default (interpolated) spectra, dense blocks are added about each map's
        posterior until the grid has :data:`~fgbias.likelihood.summary.MIN_POINTS_PER_SIGMA`
        points per sigma across the peak +- 5 sigma (one k x k Cholesky per added point in the
        low-rank form, one n x n in the dense one; module docstring).

        Parameters
        ----------
        maps : ndarray (n_maps, 2, npix), optional
            Other Q/U maps (uK_CMB); default the instance's map.
        tau_grid : array_like, optional
            Coarse grid: increasing values in the range of the spectra (any value of 0.03..0.20
            with the default spectra; a custom ``spectra``: its ``taus``).  An explicit grid
            must contain the posterior, else FgbiasError.
        r : float
            Tensor-to-scalar ratio held fixed (>= 0).
        """
        t0 = time.perf_counter()
        r = float(r)
        if not (math.isfinite(r) and r >= 0):
            raise FgbiasError(f"the fixed r must be finite and >= 0, got {r}")
        explicit = tau_grid is not None
        taus = self._taus if not explicit else np.array([self._check_tau(t) for t in np.atleast_1d(tau_grid)])
        if taus.size < 3 or np.any(np.diff(taus) <= 0):
            raise FgbiasError(f"the tau grid must hold >= 3 increasing values, got {taus.size}")
        data = self._data_matrix(maps)
        spectra = self._tau_spectra(taus, r)
        coarse = taus.size
        with progress_bar(taus.size, "tau likelihood", unit="tau") as bar:
            if self.dense:
                lnl, quad = self._dense_tau(data, taus, spectra, r, bar.update)
                taus, lnl, quad = self._refine_tau(taus, lnl, quad, self._dense_tau_fn(data, r), None)
                info: dict = {"method": "dense"}
            else:
                taus, lnl, quad, info = self._low_rank_tau(data, taus, spectra, r, bar.update)
        total = time.perf_counter() - t0
        timing = {**info, "setup_s": 0.0, "eval_s": float(total), "per_point_s": float(total / taus.size),
                  "total_s": float(total)}
        grid_info = {"coarse_points": int(coarse), "refined_points": int(taus.size - coarse),
                     **self._interpolation_info(taus)}
        curves = [LikelihoodCurve("tau", taus, lnl[k], quad[k], self.n, {"r": r, "a_lens": self.a_lens},
                                  timing=dict(timing), grid_info=dict(grid_info))
                  for k in range(data.shape[1])]
        if explicit:
            for c in curves:
                _require_contained(c)
        return curves

    def _interpolation_info(self, taus) -> dict:
        """For a summary's grid record: whether spectra between the shipped values were used,
        and their stated relative accuracy (:mod:`fgbias.spectra`: coarser below ``LOW_TAU``)."""
        taus = np.asarray(taus, dtype=float)
        off = taus[np.min(np.abs(taus[:, None] - self._taus[None, :]), axis=1) > 1e-9]
        if not self._interpolable or off.size == 0:
            return {"spectra_interpolated": False}
        rtol = INTERPOLATION_RTOL_LOW if float(off.min()) < LOW_TAU else INTERPOLATION_RTOL
        return {"spectra_interpolated": True, "spectra_rtol": float(rtol)}

    def _tau_spectrum(self, tau: float, r: float) -> tuple[np.ndarray, np.ndarray]:
        """``(C_l^EE, C_l^BB)`` of ``scalar(tau) + r tensor(tau)`` (uK_CMB^2)."""
        s, t = self._spectra(float(tau))
        return s.ee + r * t.ee, s.bb + r * t.bb

    def _tau_spectra(self, taus, r: float) -> list[tuple[np.ndarray, np.ndarray]]:
        return [self._tau_spectrum(t, r) for t in taus]

    def _dense_tau(self, data, taus, spectra, r, progress) -> tuple[np.ndarray, np.ndarray]:
        """One Cholesky of ``S(tau) + N`` per tau (the exact reference)."""
        lnl = np.empty((data.shape[1], len(taus)))
        quad = np.empty_like(lnl)
        # the Wigner sums of a chunk of spectra at once (a fine grid's 350 at once would hold
        # two (distinct separations x 350) arrays, 0.7 GB at Nside 16)
        for a in range(0, len(taus), _TAU_CHUNK):
            chunk = spectra[a:a + _TAU_CHUNK]
            for j, s in enumerate(self.geometry.covariances(chunk, self.pixwin, reuse=True)):
                i = a + j
                chol = _cholesky(self._add_noise(s), f"r={r:g}, tau={taus[i]:g}")
                z = sla.solve_triangular(chol, data, lower=True, check_finite=False)
                quad[:, i] = np.sum(z * z, axis=0)
                lnl[:, i] = -0.5 * (quad[:, i] + _logdet(chol) + self.n * _LN2PI)
                if progress is not None:
                    progress(1)
        return lnl, quad

    def _dense_tau_fn(self, data, r: float):
        """``taus -> (lnl, quad)`` by the dense form (for :meth:`_refine_tau`)."""
        return lambda taus: self._dense_tau(data, taus, self._tau_spectra(taus, r), r, None)

    def _refine_tau(self, taus, lnl, quad, evaluate, residual, per_sigma: float = TAU_REFINE_PER_SIGMA,
                    accept: float | None = None):
        """The grid shared by all maps, with dense blocks about each map's posterior
        (:meth:`LikelihoodCurve.refinement`, the spline of ln L) until every curve has
        :data:`~fgbias.likelihood.summary.MIN_POINTS_PER_SIGMA` points per sigma.

        ``evaluate(taus) -> (lnl, quad)`` (n_maps, taus.size) gives the values of the new points
        (the low-rank form without its residual, or the dense form); ``lnl``, ``quad`` stay of
        that form, the blocks are placed on the curves ``residual`` corrects, when given.  The
        blocks stay in the grid's range.  ``per_sigma`` and ``accept`` as in
        :meth:`LikelihoodCurve.refinement_block` (a scout: a few points per sigma, enough to
        measure the fit range of the residual).  A custom ``spectra`` (no interpolation) is not
        refined.
        """
        if not self._interpolable:
            return taus, lnl, quad
        for _ in range(REFINE_ROUNDS):
            shown = lnl if residual is None else lnl + residual.lnl(taus)
            blocks = []
            for k in range(lnl.shape[0]):
                curve = LikelihoodCurve("tau", taus, shown[k], quad[k], self.n, {}, min_points_per_sigma=None)
                blk = curve.refinement_block(per_sigma, TAU_REFINE_SIGMAS, max_points=TAU_REFINE_MAX, accept=accept)
                if blk is not None:
                    blocks.append(blk)
            if not blocks:
                break
            # one block for all maps (their union at the finest step), not one per map: the maps
            # of an ensemble would interleave their blocks into one far denser than any needs
            start, stop = min(b[0] for b in blocks), max(b[1] for b in blocks)
            new = block_points(taus, start, stop, max(min(b[2] for b in blocks), (stop - start) / TAU_REFINE_MAX))
            if new.size == 0:
                break
            l_new, q_new = evaluate(new)
            taus, (lnl, quad) = _merge(taus, (lnl, quad), new, (l_new, q_new))
        return taus, lnl, quad

    def _tau_fit_range(self, taus, lnl, residual, n_sigma: float = lowrank.RANGE_SIGMA,
                       dlnl: float = lowrank.RANGE_DLNL) -> tuple[float, float]:
        shown = lnl if residual is None else lnl + residual.lnl(taus)
        lo, hi = math.inf, -math.inf
        for row in shown:
            a, b = lowrank.fit_range(taus, row, n_sigma, dlnl)
            lo, hi = min(lo, a), max(hi, b)
        return lo, hi

    def _low_rank_tau(self, data, taus, spectra, r, progress):
        """The tau likelihood by Woodbury about ``tau_0`` plus the checked residual polynomial
        (:mod:`~fgbias.likelihood.lowrank`), on the grid refined about the posterior; dense for a
        short grid or when a check fails.  Returns ``(taus, lnl, quad, info)``.

        Order: the coarse pass and the refinement on the low-rank form (k x k per point), then
        the residual fitted on the refined grid (its range measured there, its nodes snapped to
        grid points, so the curve is exact at grid points), then the grid refined again on the
        corrected curves; if their 3-sigma region left the fitted range the fit is redone on the
        union of both ranges (dense values are cached by tau, so a refit pays only new nodes).
        """
        i0 = int(np.argmin(np.abs(taus - lowrank.TAU_FIDUCIAL)))
        tau0 = float(taus[i0])
        l_cut, l_cut_b = self._tau_l_cuts(taus, spectra, i0)
        if taus.size <= 8 or max(l_cut, l_cut_b) >= self.geometry.lmax:
            return (*self._dense_refined_tau(data, taus, spectra, r, progress), {"method": "dense"})
        coarse, coarse_spectra = taus, spectra
        ref = spectra[i0]
        basis = lowrank.harmonic_basis(self.nside, self.pixels, l_cut, l_cut_b)
        high = (lowrank._truncate(ref[0], l_cut, True), lowrank._truncate(ref[1], l_cut_b, True))
        fixed = self._add_noise(self.geometry.covariance(*high, self.pixwin, out=self._workspace()))
        w2 = self._window2()
        form = lowrank.LowRankTau(fixed, basis, data, _not_pd)
        # fixed (the workspace) now holds its Cholesky factor, which nothing references any more:
        # every dense node refills it (a fresh n x n array costs more than its assembly where the
        # machine backs new pages lazily: 0.4 s against 0.16 s at Nside 16 on the reference VM)
        buf = fixed

        def low(x):
            return form.lnl([basis.variances(*self._tau_spectrum(t, r), w2) for t in x])

        lnl, quad = form.lnl([basis.variances(ee, bb, w2) for ee, bb in spectra], progress)
        # a scout of the uncorrected curve, enough to measure the residual's range: that curve
        # can be far from the corrected one (Nside 8 at 0.01 uK: sigma 0.0038 against 0.0027),
        # so resolving it at 30 points per sigma would mostly be spent where the final block is not
        # (there: 454 points in all with a scout at 8 per sigma, 666 without one)
        taus, lnl, quad = self._refine_tau(taus, lnl, quad, low, None, TAU_SCOUT_PER_SIGMA, 0.75 * TAU_SCOUT_PER_SIGMA)
        dense_values: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        lo, hi = self._tau_fit_range(taus, lnl, None)
        for _ in range(REFIT_ROUNDS):
            fit = self._tau_residual(data, taus, lnl, quad, r, tau0, lo, hi, buf, dense_values, progress)
            if not fit.converged:
                break
            taus, lnl, quad = self._refine_tau(taus, lnl, quad, low, fit)
            a, b = self._tau_fit_range(taus, lnl, fit, 3.0, 4.5)
            if a >= lo and b <= hi:
                info = {"method": "low-rank", "l_cut": int(l_cut), "l_cut_b": int(l_cut_b), "modes": int(basis.k),
                        "fiducial": tau0, "exact_at": [*fit.exact_points(tau0)],
                        "check_dlnl": float(fit.check_error), "dense_values": len(dense_values)}
                return taus, lnl + fit.lnl(taus), quad + fit.quad(taus), info
            a, b = self._tau_fit_range(taus, lnl, fit)
            lo, hi = min(lo, a), max(hi, b)
        # the residual is not smooth enough (or its range did not settle): exact dense forms
        return (*self._dense_refined_tau(data, coarse, coarse_spectra, r, progress), {"method": "dense"})

    def _dense_refined_tau(self, data, taus, spectra, r, progress):
        lnl, quad = self._dense_tau(data, taus, spectra, r, progress)
        return self._refine_tau(taus, lnl, quad, self._dense_tau_fn(data, r), None)

    def _tau_residual(self, data, taus, lnl, quad, r, tau0, lo, hi, buf, cache, progress) -> lowrank.ResidualFit:
        """The truncation residual of the low-rank tau form on ``[lo, hi]``, from dense values at
        grid points (``cache``: tau -> dense (lnl, quad), filled and reused)."""
        index = {float(t): j for j, t in enumerate(taus)}

        def snap(x: float) -> float:
            return float(taus[int(np.argmin(np.abs(taus - x)))])

        def diff(x: float) -> np.ndarray:
            j = index[x]
            if x not in cache:
                cache[x] = self._dense_at(r, x, data, self.total_covariance(r, x, out=buf))
                progress(0)
            e_lnl, e_quad = cache[x]
            return np.stack([e_lnl - lnl[:, j], e_quad - quad[:, j]], axis=1)

        return lowrank.fit_residual(tau0, lo, hi, diff, snap=snap)


    # --- low-rank forms (fgbias.likelihood.lowrank) --------------------------------------------
    def _window2(self) -> np.ndarray:
        from fgbias.likelihood.signal import _window2

        return _window2(self.nside, self.geometry.lmax, self.pixwin)

    def _l_cut(self) -> int:
        return lowrank.default_l_cut(self.n, self.geometry.lmax) if self.l_cut is None else int(self.l_cut)

    def _tau_l_cuts(self, taus: np.ndarray, spectra, i0: int) -> tuple[int, int]:
        """E and B cuts of the tau likelihood: by tau information (:func:`lowrank.information_l_cuts`).

        tau moves ``C_l^EE`` up to ``l ~ 25`` (the tail of the reionization bump, by tens of per
        cent at ``l = 23``) but ``C_l^BB`` only below ``l ~ 12`` (the tensor bump), so one cut for
        both would spend half its modes where tau has no information and leave out the EE tail.
        The derivative is the central difference over +-2 grid steps about ``tau_0``, the noise
        the mean pixel variance.  An explicit ``l_cut`` of the instance is used for both.
        """
        if self.l_cut is not None:
            return int(self.l_cut), int(self.l_cut)
        lmax = self.geometry.lmax
        lo, hi = max(0, i0 - 2), min(len(taus) - 1, i0 + 2)
        if hi == lo:
            return lmax, lmax
        step = float(taus[hi] - taus[lo])
        dcl = tuple((np.asarray(spectra[hi][x]) - np.asarray(spectra[lo][x])) / step for x in (0, 1))
        noise_l = float(np.mean(self.noise_diag)) * 4.0 * math.pi / (12 * self.nside**2)
        dropped = lowrank.dropped_information(dcl, spectra[i0], self._window2(), noise_l, lmax)
        return lowrank.information_l_cuts(dropped, lmax, lowrank.RANK_BUDGET * self.n)

    def _low_rank_rfactor(self, tau: float):
        """The low-rank r factor at ``tau`` about ``r_0`` (no residual yet), or None."""
        t0 = time.perf_counter()
        l_cut = self._l_cut()
        if l_cut >= self.geometry.lmax:
            return None
        scalar, tensor = self._spectra(tau)
        r0 = lowrank.R_FIDUCIAL
        basis = lowrank.harmonic_basis(self.nside, self.pixels, l_cut)
        # above SHARED_WORKSPACE_N the factor's Cholesky lives in the workspace, which the dense
        # nodes then refill (the factor is dropped from the cache first): one n x n matrix fewer
        out = self._workspace() if self.n > SHARED_WORKSPACE_N else None
        fixed = self.geometry.covariance(scalar.ee + r0 * lowrank._truncate(tensor.ee, l_cut, True),
                                         scalar.bb + r0 * lowrank._truncate(tensor.bb, l_cut, True), self.pixwin,
                                         out=out)
        ct = basis.variances(tensor.ee, tensor.bb, self._window2())
        return lowrank.low_rank_r_factor(self._add_noise(fixed), basis, ct, tau, r0, _not_pd, t0)

    # --- r and tau ---------------------------------------------------------------------------
    def r_tau_surface(self, r_grid=None, tau_grid=None) -> LikelihoodSurface:
        """Exact ln L on an (r, tau) grid: one r factorization per tau (the paper did not do this).

        Parameters
        ----------
        r_grid : array_like, optional
            r >= 0; default as many points as the r curve at tau = 0.1 on [0, 1.5 r_5sigma],
            r_5sigma being where that curve is 12.5 below its maximum.
        tau_grid : array_like, optional
            Values in the range of the spectra; default the shipped values where the tau
            likelihood at the r curve's best r is within 12.5 of its maximum (5 sigma), plus one
            each side.  (The surface's tau axis stays this coarse, one r factorization per tau;
            its marginals report their resolution without refusing it: module
            :mod:`fgbias.likelihood.summary`.)
        """
        t0 = time.perf_counter()
        if r_grid is None or tau_grid is None:
            ref_tau = 0.1 if np.any(np.abs(self._taus - 0.1) < 1e-9) else float(self._taus[self._taus.size // 2])
            rc = self.r_curve(tau=ref_tau)
            if r_grid is None:
                # up to 1.5 x the r where the 1-D likelihood is 5 sigma (12.5) below its peak,
                # so the posterior stays contained at the other tau values
                pos = rc.values >= 0
                inside = rc.values[pos][rc.lnl[pos] >= np.max(rc.lnl) - 12.5]
                r_grid = np.linspace(0.0, 1.5 * float(inside[-1]), int(np.sum(pos)))
            if tau_grid is None:
                r_best = max(0.0, rc.summary()["ml"])
                tc = self.tau_curve(r=r_best)
                # the refined tau curve's 5-sigma region, in indices of the shipped grid
                near_tau = tc.values[tc.lnl >= np.max(tc.lnl) - 12.5]
                near = np.flatnonzero((self._taus >= near_tau[0] - 1e-12) & (self._taus <= near_tau[-1] + 1e-12))
                if near.size == 0:  # the region lies between two shipped values
                    near = np.array([int(np.searchsorted(self._taus, near_tau[0])) - 1])
                lo, hi = max(0, near[0] - 1), min(self._taus.size - 1, near[-1] + 1)
                tau_grid = self._taus[lo:hi + 1]
                if tau_grid.size < 3:
                    tau_grid = self._taus[max(0, lo - 1):min(self._taus.size, hi + 2)]
        r_grid = np.asarray(r_grid, dtype=float)
        if r_grid.ndim != 1 or r_grid.size < 3 or np.any(np.diff(r_grid) <= 0) or r_grid[0] < 0:
            raise FgbiasError("the r grid of a 2-D likelihood must hold >= 3 increasing values >= 0")
        taus = np.array([self._check_tau(t) for t in np.atleast_1d(tau_grid)])
        if taus.size < 2 or np.any(np.diff(taus) <= 0):
            raise FgbiasError(f"the tau grid must hold >= 2 increasing values, got {taus.size}")
        lnl = np.empty((taus.size, r_grid.size))
        y = self.data[:, None]
        for i, tau in enumerate(taus):
            fac = self._make_rfactor(float(tau))
            lnl[i] = fac.lnl(r_grid, fac.squared_projections(y))[0][0]
            if fac.method == "low-rank":
                lo, hi = self._r_fit_range([r_grid], [lnl[i]], None)
                fit = self._r_residual(fac, y, fac.squared_projections(y), lo, hi, lambda k: None)
                if fit.converged:
                    lnl[i] += fit.lnl(r_grid)[0]
                else:
                    fac = self._dense_rfactor(float(tau))
                    lnl[i] = fac.lnl(r_grid, fac.squared_projections(y))[0][0]
            del fac
        total = time.perf_counter() - t0
        surf = LikelihoodSurface(r_grid, taus, lnl, self.n,
                                 timing={"total_s": float(total), "per_tau_s": float(total / taus.size)})
        return surf


class _RExact:
    """ln L(r) of one map, O(n) per r (picklable, unlike a closure).

    Holds only the eigenvalues, ``ln det A`` and the squared projections (O(n) memory), not the
    n x n factors, so that curves kept by a caller do not keep the factorization alive.
    """

    def __init__(self, fac: _RFactor, y2: np.ndarray) -> None:
        self.fac = _RFactor(fac.tau, np.empty((0, 0)), fac.lam, np.empty((0, 0)), fac.logdet_a, fac.setup_s)
        self.y2 = y2

    def __call__(self, r: np.ndarray) -> np.ndarray:
        return self.fac.lnl(r, self.y2)[0][0]


def _merge(values: np.ndarray, arrays: tuple, new: np.ndarray, new_arrays: tuple):
    """``values`` and ``new`` (distinct) in increasing order, with the arrays along their last axis."""
    v = np.concatenate([values, new])
    order = np.argsort(v, kind="stable")
    return v[order], tuple(np.concatenate([a, b], axis=-1)[..., order] for a, b in zip(arrays, new_arrays))


def _require_contained(curve: LikelihoodCurve) -> None:
    s = curve.summary()
    if not s["contained"]:
        v = curve.values
        raise FgbiasError(
            f"the {curve.param} posterior is not contained in the grid {v[0]:g}..{v[-1]:g} "
            f"(maximum near {curve.param}={s['ml']:.4g}); widen the grid"
            + (" (--r-max)" if curve.param == "r" else "")
        )


def _check_finite(arr: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise MapError(f"{what} has {int(bad.sum())} non-finite values (NaN/inf), first at index {idx}: {arr[idx]}")


def _mask_pixels(mask, npix: int, nside: int) -> np.ndarray:
    mk = np.asarray(mask)
    if mk.ndim == 2 and mk.shape[0] == 1:
        mk = mk[0]
    if mk.ndim != 1:
        raise MapError(f"the mask must be one map of shape (npix,), got {mk.shape}")
    if mk.size != npix:
        try:
            other = f"Nside {nside_of_length(mk.size, 'mask')}"
        except MapError:
            other = "no valid Nside"
        raise MapError(f"the mask has {mk.size} pixels ({other}) but the CMB map has Nside {nside} ({npix} pixels)")
    if mk.dtype != bool:
        mk = mk.astype(float)
        _check_finite(mk, "mask")
        mk = mk > 0.5
    keep = np.flatnonzero(mk)
    if keep.size == 0:
        raise MapError("the mask keeps no pixel")
    return keep


def _diagonal_noise(cov: CMBCovariance, keep: np.ndarray) -> np.ndarray:
    var = np.asarray(cov.variance, dtype=float)
    _check_finite(var, "covariance variance")
    if np.any(var[:, keep] < 0):
        i = np.argwhere(var[:, keep] < 0)[0]
        raise MapError(f"covariance has a negative variance {var[i[0], keep[i[1]]]:g} (Stokes {'QU'[i[0]]}, pixel {keep[i[1]]})")
    return np.concatenate([var[0, keep], var[1, keep]])


def _sparse_noise(cov: CMBCovariance, keep: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``N`` of ``[Q(keep), U(keep)]`` as its diagonal (n,) and off-diagonal entries ``(rows, cols,
    values)`` (both triangles, distinct pairs), uK_CMB^2: the entries of :meth:`CMBCovariance.dense`
    without the n x n matrix.  An asymmetric block (beyond round-off) is an error."""
    diag = _diagonal_noise(cov, keep)  # validated: finite, non-negative
    k = keep.size
    if cov.kind == "pixel2x2":
        c = np.asarray(cov.qu_covariance, dtype=float)
        _check_finite(c, "covariance qu_covariance")
        ar = np.arange(k)
        return diag, (np.concatenate([ar, ar + k]), np.concatenate([ar + k, ar]), np.concatenate([c[keep], c[keep]]))
    # patch: the blocks, at their positions among the kept values (CMBCovariance.dense's layout)
    npix2 = 2 * cov.npix
    pos = np.full(npix2, -1)
    pos[np.concatenate([keep, keep + cov.npix])] = np.arange(2 * k)
    rows, cols, vals = [], [], []
    for b, (index, mat) in enumerate(cov.blocks):
        idx, mm = np.asarray(index), np.asarray(mat, dtype=float)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise MapError(f"covariance block {b}: index must be a 1-D integer array, got shape {idx.shape}")
        if mm.shape != (idx.size, idx.size):
            raise MapError(f"covariance block {b} has shape {mm.shape}, expected ({idx.size}, {idx.size}) for its index")
        if idx.size and (idx.min() < 0 or idx.max() >= npix2):
            raise MapError(f"covariance block {b} indexes position {int(idx.max())} outside 0..{npix2 - 1}")
        _check_finite(mm, f"covariance block {b}")
        asym = np.abs(mm - mm.T)
        if asym.size and float(asym.max()) > _SYMMETRY_RTOL * max(float(np.max(np.abs(mm))), 1e-300):
            i, j = np.unravel_index(int(np.argmax(asym)), asym.shape)
            pi, pj = pos[idx[i]], pos[idx[j]]
            raise MapError(f"the CMB covariance is not symmetric: N[{pi},{pj}] = {mm[i, j]:g} but N[{pj},{pi}] = {mm[j, i]:g}")
        p = pos[idx]
        inside = np.flatnonzero(p >= 0)
        rr, cc = np.meshgrid(p[inside], p[inside], indexing="ij")
        rows.append(rr.ravel())
        cols.append(cc.ravel())
        vals.append((0.5 * (mm + mm.T))[np.ix_(inside, inside)].ravel())
    rows, cols, vals = (np.concatenate(x) if x else np.empty(0, dtype=t) for x, t in ((rows, int), (cols, int), (vals, float)))
    # a later block overwrites an earlier one where they overlap, as in CMBCovariance.dense
    flat = rows * (2 * k) + cols
    _, last = np.unique(flat[::-1], return_index=True)
    pick = flat.size - 1 - last
    rows, cols, vals = rows[pick], cols[pick], vals[pick]
    diag = np.zeros(2 * k)
    on = rows == cols
    diag[rows[on]] = vals[on]
    off = ~on & (vals != 0)
    return diag, (rows[off], cols[off], vals[off])
