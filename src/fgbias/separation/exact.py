"""The exact sampler: amplitudes integrated out analytically, spectral parameters on a grid.

With flat amplitude priors and white noise the amplitudes of each element integrate out in
closed form (:mod:`fgbias.separation.linalg`), leaving for each unit (patch and Stokes, or
patch) the marginal posterior of its D <= 3 spectral parameters::

    ln p(beta | d) = ln prior(beta) + sum_elements [ -c ln|M_e| / 2 + b_e^T M_e^-1 b_e / 2 ] + const

with ``M_e = A^T N_e^-1 A`` and ``b_e = A^T N_e^-1 d_e`` per element (pixel and Stokes parameter),
and ``c = 1`` for the paper's flat amplitude prior, ``c = 0`` for the conditional Jeffreys prior
(:mod:`fgbias.separation.amplitude_prior`, issue 9).
The amplitudes are per element -- 6 N_p of them for three components, as in the paper -- so a
patch's likelihood is the *sum of its elements' marginal log-likelihoods* at common indices (for
uniform noise ``-(P/2) ln|M| + (1/2) sum_e b_e^T M^-1 b_e``), not one amplitude per patch.

This is tabulated on an adaptive tensor grid (:mod:`fgbias.separation.grid`) and everything
else follows without Monte-Carlo noise:

* CMB posterior mean and covariance by quadrature, with the law of total covariance
  ``Cov(a) = E_beta[Cov(a | beta)] + Cov_beta(E[a | beta])``; the second term is computed
  about the final mean (two passes), so no cancellation;
* the spectral parameters' posterior mean and standard deviation, by quadrature;
* independent samples: beta from the gridded posterior by inversion, then the amplitudes from
  their Gaussian conditional ``N(M^-1 b, M^-1)``.

Default grid sizes (``n_coarse`` nodes per axis on the prior support, ``n_fine`` on each refined
box; see :data:`DEFAULT_GRIDS`)::

    D = 1: 33 -> 49      D = 2: 13 x 13 -> 21 x 21      D = 3: 9^3 -> 13^3

with ``delta = 15`` and refinement while a box shrinks by more than 0.6 or grows (at most 10
levels).  At ``n_fine = 21`` a converged box spans the ``ln p > max - 15`` region (about
+-5.5 sigma for a Gaussian) plus one cell each side in at least ``0.6 x 20 = 12`` cells, i.e.
about one node per posterior sigma or better, where the trapezoid rule is accurate to ~1e-6.

Resolution check.  A posterior that is not Gaussian-like -- a narrow peak on a broad shoulder,
as the dust index has when the likelihood flattens for steep spectra -- can fill the box and
still be under-resolved.  So on every unit's final grid the moments (CMB mean and variance per
element, spectral parameters' mean and variance) are also computed from every other node; where
they change by more than ``check_tol = 1e-3`` (means in units of the posterior sigma, variances
relative), the unit is evaluated again on ``2 n - 1`` nodes per axis over the same box (whose
every-other-node grid is the previous one), up to three times (twice for D = 3).  Spectral
convergence makes this conservative for smooth posteriors: when the half grid is good to 1e-3,
the full grid is good to far better.  It is not conservative where a prior bound truncates an
integrand that has not decayed, where the trapezoid rule is only O(h^2): the check then costs
doublings (test F's synchrotron prior -2.5 +- 0.5 reaches beta_s ~ -1, where a power law mimics
the CMB in antenna temperature and the CMB's conditional variance rises steeply toward the bound;
about 90% of test F's units double at least once).  The largest change left is reported per unit
(``UnitPosterior.check``) and summarized in ``separation.json``.

Locating the mode (issue 21).  At LiteBIRD-class noise a bright pixel's posterior is ~1000
times narrower than its prior, and the coarse grid's best node can lie on a narrow ridge hundreds
of nats below the mode.  So each unit's mode is found first by a projected Newton ascent on
``ln p(beta | d)`` (:mod:`fgbias.separation.mode`), and the first refined box is the Laplace box
``mode +- (sqrt(2 delta) + 1) sd`` joined with the coarse nodes within ``delta`` of the mode.
The final grid must hold the mode: its best node at most ``mode.MODE_TOL`` = 1 nat below the
optimizer's ``ln p`` (``mode_gap``).  A unit that misses it, whose box never settles, or whose
resolution check still fails is done again from the Laplace box alone with more doublings; if
it still fails, :func:`run_exact` raises :class:`UnresolvedUnits` (the command line: one line
naming the pixel, exit status 3).

Truncated posteriors.  Where the posterior is cut off at a support bound without having decayed
(``ln p`` on that face of the box within 8 of the maximum: :func:`grid.truncated_axes`), the
trapezoid rule is only O(h^2) and the resolution check would need many doublings (a wrong
dust model at LiteBIRD noise pushes beta_s onto its bound in hundreds of pixels: after three
doublings the check still changed by 2e-3 to 7e-3).  Along such axes the quadrature uses
Simpson's rule, O(h^4), on the same (odd) nodes (:func:`quadrature_log_weights`); elsewhere the
plain trapezoid rule keeps its exponential convergence.

Supports are those of :func:`fgbias.separation.model.build_model`, which clips them where two
power laws could coincide (an improper posterior under flat amplitude priors).

Draws: :func:`fgbias.separation.grid.sample_tensor` (a cell by its mass, then the position in
the cell; one categorical draw per sample); they reproduce the quadrature moments within their
Monte-Carlo error (tested).  Chunks of units run on the available cores in threads.

Evidence convention
-------------------
``log_evidence`` of a unit is ``ln p(d_unit | model) = ln integral prior(beta) L(beta) dbeta``
with the amplitudes marginalized under a flat prior of *unit density* (1 per uK_RJ for
foregrounds and per uK_CMB for the CMB, per element), the spectral prior normalized over its
bounds, and the Gaussian noise normalization included.  The improper amplitude prior makes the
absolute value convention dependent, but it is the same for any two models with the same
amplitude components, so differences (Bayes factors) between models that differ in their SEDs,
their priors or their parameter geometry are meaningful.

Goodness of fit
---------------
``chi2`` of a unit is the posterior mean of ``chi2(a, beta) = sum (d - A a)^T N^-1 (d - A a)``
over its data, ``E[chi2] = E_beta[chi2_min(beta)] + K P`` (K amplitudes per element, P elements).
For a correct model its expectation over noise realizations is close to the number of data
values ``n_data = C P`` (exactly ``n_data`` with fixed spectral parameters, since
``E[chi2_min] = n_data - K P``; the free parameters move it by less than their number), with a
scatter of about ``sqrt(2 n_data)``; a wrong SED shows up as an excess.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from fgbias.errors import NumericalError
from fgbias.separation import grid as G
from fgbias.separation import linalg
from fgbias.separation import mode as M
from fgbias.separation.model import SeparationModel

#: (n_coarse, n_fine) nodes per axis for D free parameters per unit (n_fine odd: the
#: resolution check compares with the grid of every other node).
DEFAULT_GRIDS = {0: (1, 1), 1: (33, 49), 2: (13, 21), 3: (9, 13)}


@dataclass(frozen=True)
class GridSettings:
    """Adaptive grid parameters (see :mod:`fgbias.separation.grid` and this module's docstring)."""

    n_coarse: int
    n_fine: int
    delta: float = 15.0
    shrink: float = 0.6
    max_levels: int = 10
    check_tol: float = 1e-3
    max_doublings: int = 3

    @classmethod
    def default(cls, dim: int) -> "GridSettings":
        nc, nf = DEFAULT_GRIDS[dim]
        # 13^3 -> 25^3 -> 49^3 nodes is as far as a 3-d unit goes
        return cls(nc, nf, max_doublings=3 if dim < 3 else 2)

    def __post_init__(self) -> None:
        if self.n_fine > 1 and self.n_fine % 2 == 0:
            raise ValueError(f"n_fine must be odd, got {self.n_fine}")


@dataclass
class GridGroup:
    """Units that share a grid size: their boxes and the log posterior on their nodes."""

    index: np.ndarray  # (Ug,) unit indices
    lo: np.ndarray  # (Ug, D)
    hi: np.ndarray  # (Ug, D)
    lnp: np.ndarray  # (Ug, n, ..., n)

    @property
    def n(self) -> int:
        return self.lnp.shape[1] if self.lnp.ndim > 1 else 1


@dataclass
class UnitPosterior:
    """Per-unit results of the exact computation (U units, D parameters, P elements).

    Attributes
    ----------
    grids : list of GridGroup
        Final grids (one group per grid size; most units share the default size).
    levels : (U,) refinement levels used; doublings : (U,) resolution doublings used
    log_evidence, chi2_mean : (U,)
    beta_mean : (U, D); beta_cov : (U, D, D)
    cmb_mean : (U, P) uK_CMB; cmb_cov : (U, P, P) uK_CMB^2
    check : (U,) the resolution check's largest relative change (see the module docstring)
    mode_gap : (U,) ln p of the optimizer's mode minus the best node of the final grid (nats;
        <= ``mode.MODE_TOL`` where the grid holds the mode, slightly negative is normal)
    retried : (U,) bool, the unit was done again from the Laplace box (see :func:`_refine`)
    failed : dict, unit -> reason, for units still unresolved (only with ``strict=False``)
    """

    grids: list
    levels: np.ndarray
    doublings: np.ndarray
    log_evidence: np.ndarray
    chi2_mean: np.ndarray
    beta_mean: np.ndarray
    beta_cov: np.ndarray
    cmb_mean: np.ndarray
    cmb_cov: np.ndarray
    check: np.ndarray
    mode_gap: np.ndarray = None
    retried: np.ndarray = None
    failed: dict = field(default_factory=dict)
    n_nodes: int = 0
    settings: GridSettings | None = None
    timings: dict = field(default_factory=dict)


@dataclass
class UnitData:
    """The data of a set of units in the form the kernel wants (see linalg.prepare_data)."""

    wT: np.ndarray
    wdT: np.ndarray
    dwd: np.ndarray
    sum_ln_w: np.ndarray

    @classmethod
    def build(cls, d: np.ndarray, w: np.ndarray) -> "UnitData":
        return cls(*linalg.prepare_data(d, w))

    def take(self, idx) -> "UnitData":
        return UnitData(self.wT[idx], self.wdT[idx], self.dwd[idx], self.sum_ln_w[idx])

    @property
    def n_units(self) -> int:
        return self.wdT.shape[0]

    @property
    def n_elem(self) -> int:
        return self.wdT.shape[2]


def _log_prior_grid(sm: SeparationModel, nodes: list[np.ndarray]) -> np.ndarray:
    """Normalized log prior on a tensor grid (the prior is separable)."""
    lp = -sm._log_prior_norm
    for j, x in enumerate(nodes):
        z = (x - sm.prior_mean[j]) / sm.prior_sigma[j]
        lp = lp - 0.5 * z * z
    return np.asarray(lp)


def conditional_on_nodes(sm: SeparationModel, data: UnitData, lo: np.ndarray, hi: np.ndarray, n: int):
    """The amplitude posterior and the log posterior of the spectral parameters on a batch's grids.

    Returns ``(cols, cond, chi2_e, lnp)``: the mixing-matrix columns with their grid axes
    (:func:`fgbias.separation.linalg._full`), the :class:`~fgbias.separation.linalg.Conditional`,
    the per-element ``chi2_min`` and ``lnp`` (U, n, ..., n), ``-inf`` where ``A^T N^-1 A`` is singular.
    """
    u, dim = lo.shape
    nodes = G.axis_nodes(lo, hi, n)
    cols = [linalg._full(c, dim) for c in sm.columns(nodes)]
    cond = linalg.Conditional(cols, data.wT, data.wdT, data.dwd, data.sum_ln_w, rank=dim)
    chi2_e = cond.chi2_min()
    ll = cond.log_like_elements(chi2_e, sm.amplitude_prior.volume_power)
    lnp = np.broadcast_to(ll.sum(axis=-1) + _log_prior_grid(sm, nodes), (u,) + (n,) * dim)
    # a singular A^T N^-1 A (NaN, or +inf from ln|M| = -inf) has no posterior density
    lnp = np.where(np.isfinite(lnp), lnp, -np.inf)
    return cols, cond, chi2_e, lnp


def evaluate_nodes(sm: SeparationModel, data: UnitData, lo: np.ndarray, hi: np.ndarray, n: int) -> dict:
    """Everything the quadrature needs at the nodes of the tensor grids of a batch of units.

    Returns a dict: ``lnp`` (U, n, ..., n) log posterior, ``cm`` (U, n, ..., n, P) and ``cv``
    (U, n, ..., n, Pw) the CMB's conditional mean and variance, ``chi2`` (U, n, ..., n) the
    unit's ``chi2_min``, and the box ``lo``, ``hi`` and ``n``.
    """
    u, dim = lo.shape
    shape = (u,) + (n,) * dim
    _, cond, chi2_e, lnp = conditional_on_nodes(sm, data, lo, hi, n)
    cm = cond.cmb_mean()
    cv = cond.cmb_var()
    return {"lnp": lnp, "cm": np.broadcast_to(cm, shape + cm.shape[-1:]),
            "cv": np.broadcast_to(cv, shape + cv.shape[-1:]),
            "chi2": np.broadcast_to(chi2_e.sum(axis=-1), shape), "lo": lo, "hi": hi, "n": n}


def _sub(a: np.ndarray, dim: int, stride: int) -> np.ndarray:
    """Every ``stride``-th node along the D grid axes (which follow the unit axis)."""
    return a[(slice(None),) + (slice(None, None, stride),) * dim] if stride > 1 else a


def quadrature_log_weights(sm: SeparationModel, lnp: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    """Log quadrature weights of a unit's tensor grid: the product trapezoid rule, with Simpson's
    rule along the axes where the posterior is cut off at a support bound (:func:`grid.truncated_axes`)."""
    lw = G.log_trapezoid_weights(lo, hi, n)
    if n >= 3 and n % 2 == 1 and lo.shape[1]:
        axes = G.truncated_axes(lnp, lo, hi, sm.support)
        if axes.any():
            lw = lw + G.simpson_log_correction(axes, n)
    return lw


def moments(sm: SeparationModel, ev: dict, stride: int = 1) -> dict:
    """Quadrature moments of evaluated nodes (product trapezoid rule), on every ``stride``-th node.

    Returns per-unit ``log_evidence``, ``chi2_mean``, ``beta_mean``, ``beta_cov``, ``cmb_mean``,
    ``cmb_cov``.
    """
    lo, hi = ev["lo"], ev["hi"]
    u, dim = lo.shape
    n = (ev["n"] - 1) // stride + 1
    lnp = _sub(ev["lnp"], dim, stride)
    p, log_z = G.normalized_weights(lnp, quadrature_log_weights(sm, lnp, lo, hi, n))  # (U, Gn)
    shape = (u,) + (n,) * dim
    nodes = [np.broadcast_to(x, shape).reshape(u, -1) for x in G.axis_nodes(lo, hi, n)]
    beta_mean = np.empty((u, dim))
    for j in range(dim):
        beta_mean[:, j] = np.einsum("ug,ug->u", p, nodes[j])
    beta_cov = np.empty((u, dim, dim))
    dev = [x - beta_mean[:, j, None] for j, x in enumerate(nodes)]
    for i in range(dim):
        for j in range(i + 1):
            beta_cov[:, i, j] = beta_cov[:, j, i] = np.einsum("ug,ug,ug->u", p, dev[i], dev[j])
    ok = p > 0  # nodes of zero weight may hold NaN (failed factorization)
    cm = _sub(ev["cm"], dim, stride).reshape(u, p.shape[1], -1)
    cv = _sub(ev["cv"], dim, stride).reshape(u, p.shape[1], -1)
    cm = np.where(ok[..., None], cm, 0.0)
    cv = np.where(ok[..., None], cv, 0.0)
    p_el = cm.shape[-1]
    mean = np.einsum("ug,ugp->up", p, cm)
    dm = cm - mean[:, None, :]
    cov = np.matmul(np.swapaxes(dm * p[..., None], 1, 2), dm)
    idx = np.arange(p_el)
    cov[:, idx, idx] += np.broadcast_to(np.einsum("ug,ugp->up", p, cv), (u, p_el))
    chi2 = np.where(ok, _sub(ev["chi2"], dim, stride).reshape(u, -1), 0.0)
    chi2_mean = np.einsum("ug,ug->u", p, chi2) + sm.n_amp * p_el
    return {"log_evidence": log_z, "chi2_mean": chi2_mean, "beta_mean": beta_mean, "beta_cov": beta_cov,
            "cmb_mean": mean, "cmb_cov": cov}


def moment_change(a: dict, b: dict) -> np.ndarray:
    """Largest change between two moment sets, per unit: in means relative to the standard
    deviation, in variances relative to the variance (CMB elements and spectral parameters)."""
    with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate grid: inf/NaN -> inf below
        return _moment_change(a, b)


def _moment_change(a: dict, b: dict) -> np.ndarray:
    sd = np.sqrt(np.diagonal(a["cmb_cov"], axis1=1, axis2=2))
    out = np.max(np.abs(a["cmb_mean"] - b["cmb_mean"]) / sd, axis=1)
    var_a = np.diagonal(a["cmb_cov"], axis1=1, axis2=2)
    var_b = np.diagonal(b["cmb_cov"], axis1=1, axis2=2)
    out = np.maximum(out, np.max(np.abs(var_a - var_b) / var_a, axis=1))
    if a["beta_mean"].shape[1]:
        bv_a = np.diagonal(a["beta_cov"], axis1=1, axis2=2)
        bv_b = np.diagonal(b["beta_cov"], axis1=1, axis2=2)
        out = np.maximum(out, np.max(np.abs(a["beta_mean"] - b["beta_mean"]) / np.sqrt(bv_a), axis=1))
        out = np.maximum(out, np.max(np.abs(bv_a - bv_b) / bv_a, axis=1))
    return np.where(np.isfinite(out), out, np.inf)


def _chunk_size(n_units: int, n_nodes: int, n_elem: int, target: int = 150_000) -> int:
    return int(max(1, min(n_units, target // max(1, n_nodes * n_elem))))


def _lnp_box(sm: SeparationModel, data: UnitData):
    """``f(units, lo, hi, n)``: ln p of ``units`` on their n^D grids (the optimizer's view of the kernel)."""

    def f(units, lo, hi, n):
        return conditional_on_nodes(sm, data.take(units), lo, hi, n)[3]

    return f


def _starts(sm: SeparationModel, lnp: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Optimizer starts (U, 2, D): each unit's best coarse node and the prior mean (inside the support)."""
    u, dim = lo.shape
    n = lnp.shape[1]
    best = np.argmax(np.where(np.isfinite(lnp), lnp, -np.inf).reshape(u, -1), axis=1)
    sub = np.unravel_index(best, (n,) * dim)
    node = np.stack([lo[:, j] + (hi[:, j] - lo[:, j]) * sub[j] / (n - 1) for j in range(dim)], axis=1)
    sup = sm.support
    width = sup[:, 1] - sup[:, 0]
    prior = np.clip(sm.prior_mean, sup[:, 0] + 1e-6 * width, sup[:, 1] - 1e-6 * width)
    return np.stack([node, np.broadcast_to(prior, (u, dim))], axis=1)


def _seed_box(lnp_c: np.ndarray, lo: np.ndarray, hi: np.ndarray, modes: M.Modes, delta: float,
              sup: np.ndarray, with_coarse: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The first refined box: the Laplace box about the mode, joined with the coarse nodes within
    ``delta`` of the best ln p known (the mode's or a coarse node's), widened by one coarse cell."""
    u, dim = lo.shape
    half = (np.sqrt(2.0 * delta) + 1.0) * modes.sd
    # edges snapped outwards to multiples of a power of two below sd / 2: the optimizer's end point
    # moves with rounding (the BLAS kernel of a batch of another size, say), a snapped box does not,
    # so the same unit gets the same grid -- and bitwise the same moments -- in any batch
    q = np.exp2(np.floor(np.log2(np.maximum(0.5 * modes.sd, 1e-300))))
    b_lo = np.maximum(sup[:, 0], np.floor((modes.x - half) / q) * q)
    b_hi = np.minimum(sup[:, 1], np.ceil((modes.x + half) / q) * q)
    if not with_coarse:
        return b_lo, b_hi
    flat = np.where(np.isfinite(lnp_c), lnp_c, -np.inf).reshape(u, -1)
    top = np.maximum(flat.max(axis=1), np.where(np.isfinite(modes.lnp), modes.lnp, -np.inf))
    keep = lnp_c > (top - delta).reshape((u,) + (1,) * dim)
    anyk = keep.reshape(u, -1).any(axis=1)[:, None]
    n = lnp_c.shape[1]
    c_lo, c_hi, _, _ = G.kept_box(keep, lo, hi)
    b_lo = np.where(anyk, np.minimum(b_lo, c_lo), b_lo)
    b_hi = np.where(anyk, np.maximum(b_hi, c_hi), b_hi)
    # a degenerate box (a mode pinned to a bound with zero width) gets one coarse cell
    thin = b_hi - b_lo <= 1e-12 * (sup[:, 1] - sup[:, 0])
    cell = (hi - lo) / max(n - 1, 1)
    b_lo = np.where(thin, np.maximum(sup[:, 0], b_lo - cell), b_lo)
    b_hi = np.where(thin, np.minimum(sup[:, 1], b_hi + cell), b_hi)
    return b_lo, b_hi


def _refine(sm: SeparationModel, data: UnitData, s: GridSettings) -> dict:
    """Adaptive refinement of one batch of units; returns moments, grids and bookkeeping.

    Steps: coarse grid on the support; the mode by Newton ascent (:mod:`fgbias.separation.mode`)
    seeds the first refined box; boxes are refined while they shrink or grow; the resolution
    check doubles the nodes where it fails.  A unit whose grid then misses the optimizer's mode,
    whose box never settled, or whose check still fails is done again from the Laplace box alone
    with two more doublings (one for D = 3); the units that still fail are listed in ``failed``.
    """
    u = data.n_units
    dim = sm.n_dim
    sup = sm.support
    lo = np.broadcast_to(sup[:, 0], (u, dim)).copy()
    hi = np.broadcast_to(sup[:, 1], (u, dim)).copy()
    zeros = np.zeros(u, dtype=int)
    if dim == 0:
        ev = evaluate_nodes(sm, data, lo, hi, 1)
        mom = moments(sm, ev)
        mom.update(grids=[(np.arange(u), lo, hi, np.ascontiguousarray(ev["lnp"]))], levels=zeros,
                   doublings=zeros.copy(), check=np.zeros(u), n_nodes=u, mode_gap=np.zeros(u),
                   retried=np.zeros(u, dtype=bool), failed={})
        return mom
    ev = evaluate_nodes(sm, data, lo, hi, s.n_coarse)
    lnp_c = np.ascontiguousarray(ev["lnp"])
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):  # nodes of no density: -inf, NaN
        modes = M.find_modes(_lnp_box(sm, data), _starts(sm, lnp_c, lo, hi), sup)
    seed_lo, seed_hi = _seed_box(lnp_c, lo, hi, modes, s.delta, sup)
    out = _locate_and_integrate(sm, data, s, seed_lo, seed_hi, s.max_doublings)
    out["n_nodes"] += u * s.n_coarse**dim + int(np.sum(modes.iterations)) * (3**dim + 1)
    retried = np.zeros(u, dtype=bool)
    bad = _failures(out, modes, s)
    if bad:
        idx = np.array(sorted(bad), dtype=int)
        retried[idx] = True
        b_lo, b_hi = _seed_box(lnp_c[idx], lo[idx], hi[idx], modes.take(idx), s.delta, sup, with_coarse=False)
        again = _locate_and_integrate(sm, data.take(idx), s, b_lo, b_hi, s.max_doublings + (2 if dim < 3 else 1))
        _merge(out, again, idx)
    out["mode_gap"] = modes.lnp - out["grid_max"]
    out["retried"] = retried
    out["failed"] = _failures(out, modes, s)
    return out


def _failures(out: dict, modes: M.Modes, s: GridSettings) -> dict[int, str]:
    """Units whose result is not reliable, with the reason (one line each)."""
    bad: dict[int, str] = {}
    gap = modes.lnp - out["grid_max"]
    for k in np.flatnonzero(out["unsettled"]):
        bad[int(k)] = f"its grid box did not settle in {s.max_levels} refinements"
    for k in np.flatnonzero(np.isfinite(modes.lnp) & (gap > M.MODE_TOL)):
        bad[int(k)] = (f"its grid's best node lies {gap[k]:.3g} nats below the mode an optimizer finds "
                       f"at {np.array2string(modes.x[k], precision=5)}")
    for k in np.flatnonzero(~(out["check"] <= s.check_tol)):
        bad.setdefault(int(k), f"the resolution check still changes its moments by {out['check'][k]:.2g} "
                               f"(tolerance {s.check_tol:g}) after {int(out['doublings'][k])} doublings")
    return bad


def _merge(out: dict, again: dict, idx: np.ndarray) -> None:
    """Put the results of units ``idx`` done again into ``out`` (their old grids are dropped)."""
    for key in ("log_evidence", "chi2_mean", "beta_mean", "beta_cov", "cmb_mean", "cmb_cov", "levels",
                "doublings", "check", "grid_max", "unsettled"):
        out[key][idx] = again[key]
    gone = set(int(i) for i in idx)
    grids = []
    for units, glo, ghi, glnp in out["grids"]:
        keep = np.array([int(v) not in gone for v in units], dtype=bool)
        if keep.any():
            grids.append((units[keep], glo[keep], ghi[keep], glnp[keep]))
    for units, glo, ghi, glnp in again["grids"]:
        grids.append((idx[units], glo, ghi, glnp))
    # one group per grid size, units in increasing order
    by_n: dict = {}
    for g in grids:
        by_n.setdefault(g[3].shape[1:], []).append(g)
    merged = []
    for _, gs in sorted(by_n.items()):
        units = np.concatenate([g[0] for g in gs])
        order = np.argsort(units, kind="stable")
        merged.append(tuple(np.concatenate([g[i] for g in gs])[order] for i in range(4)))
    out["grids"] = merged
    out["n_nodes"] += again["n_nodes"]


def _locate_and_integrate(sm: SeparationModel, data: UnitData, s: GridSettings, seed_lo: np.ndarray,
                          seed_hi: np.ndarray, max_doublings: int) -> dict:
    """Refinement from the seed boxes, moments, and resolution doublings (one batch of units)."""
    u = data.n_units
    dim = sm.n_dim
    sup = sm.support
    zeros = np.zeros(u, dtype=int)
    lo, hi = seed_lo.copy(), seed_hi.copy()
    n_nodes = 0
    levels = zeros.copy()
    # locate: boxes that shrink or grow are evaluated again (every unit at least once on n_fine)
    lnp = None
    keep_ev: list = []  # (indices, evaluation) of the units' final grids, later pieces win
    unsettled = np.zeros(u, dtype=bool)
    for level in range(1, s.max_levels + 2):
        if level == 1:
            new_lo, new_hi, need = lo, hi, np.ones(u, dtype=bool)
        else:
            new_lo, new_hi, grew = G.threshold_box(lnp, lo, hi, s.delta, sup)
            need = grew | np.any(new_hi - new_lo < s.shrink * (hi - lo), axis=1)
        if not need.any():
            break
        if level == s.max_levels + 1:  # still moving after the last allowed refinement
            unsettled = need
            break
        idx = np.flatnonzero(need)
        sub = evaluate_nodes(sm, data.take(idx), new_lo[idx], new_hi[idx], s.n_fine)
        n_nodes += idx.size * s.n_fine**dim
        if level == 1:
            lnp = np.ascontiguousarray(sub["lnp"])
        else:
            lnp[idx] = sub["lnp"]
        lo[idx], hi[idx] = new_lo[idx], new_hi[idx]
        levels[idx] = level
        keep_ev.append((idx, sub))
    # moments on each unit's final grid, and the resolution check against every other node
    final = np.full(u, -1)
    for k, (idx, _) in enumerate(keep_ev):
        final[idx] = k
    out = None
    check = np.zeros(u)
    doublings = zeros.copy()
    grid_max = np.full(u, -np.inf)
    groups_lnp = {}
    for k, (idx, sub) in enumerate(keep_ev):
        mine = final[idx] == k
        if not mine.any():
            continue
        sel = np.flatnonzero(mine)
        ev_k = {key: (val[sel] if isinstance(val, np.ndarray) else val) for key, val in sub.items()}
        mom = moments(sm, ev_k)
        half = moments(sm, ev_k, stride=2)
        if out is None:
            out = {key: np.empty((u,) + v.shape[1:], dtype=v.dtype) for key, v in mom.items()}
        units = idx[sel]
        for key, v in mom.items():
            out[key][units] = v
        check[units] = moment_change(mom, half)
        grid_max[units] = _grid_max(ev_k["lnp"])
        groups_lnp.setdefault(s.n_fine, []).append((units, ev_k["lnp"]))
    # resolution doublings (n -> 2n - 1 on the same box) where the check fails
    n_cur = s.n_fine
    for dbl in range(1, max_doublings + 1):
        bad = np.flatnonzero(~(check <= s.check_tol))
        if bad.size == 0:
            break
        n_new = 2 * n_cur - 1
        prev = {key: v[bad] for key, v in out.items()}
        sub = evaluate_nodes(sm, data.take(bad), lo[bad], hi[bad], n_new)
        n_nodes += bad.size * n_new**dim
        mom = moments(sm, sub)
        for key, v in mom.items():
            out[key][bad] = v
        check[bad] = moment_change(mom, prev)
        grid_max[bad] = _grid_max(sub["lnp"])
        doublings[bad] = dbl
        groups_lnp.setdefault(n_new, []).append((bad, np.ascontiguousarray(sub["lnp"])))
        n_cur = n_new
    # each unit's grid is its last (finest) evaluation
    owner = {}
    for n_g in sorted(groups_lnp):
        for units, l in groups_lnp[n_g]:
            for j, unit in enumerate(units):
                owner[int(unit)] = (n_g, l, j)
    grids = []
    for n_g in sorted(groups_lnp):
        units = np.array(sorted(k for k, v in owner.items() if v[0] == n_g), dtype=int)
        if units.size == 0:
            continue
        lnp_g = np.stack([owner[int(k)][1][owner[int(k)][2]] for k in units])
        grids.append((units, lo[units], hi[units], lnp_g))
    out.update(grids=grids, levels=levels, doublings=doublings, check=check, n_nodes=n_nodes,
               grid_max=grid_max, unsettled=unsettled)
    return out


def _grid_max(lnp: np.ndarray) -> np.ndarray:
    u = lnp.shape[0]
    flat = np.where(np.isfinite(lnp), lnp, -np.inf).reshape(u, -1)
    return flat.max(axis=1)


def _threads() -> int:
    """Worker threads for the chunks: :func:`fgbias.threads.thread_count` (``FGBIAS_THREADS``), at most 8."""
    from fgbias.threads import thread_count

    return min(thread_count(), 8)


class UnresolvedUnits(NumericalError):
    """Units whose posterior the grid could not resolve (``failed``: unit index -> reason)."""

    def __init__(self, failed: dict[int, str]) -> None:
        self.failed = dict(sorted(failed.items()))
        k, why = next(iter(self.failed.items()))
        more = f" (and {len(self.failed) - 1} more units)" if len(self.failed) > 1 else ""
        super().__init__(f"the exact sampler could not resolve unit {k}{more}: {why}")


#: The per-unit arrays of a :class:`UnitPosterior` (axis 0 the unit), joined by chunk or region.
UNIT_ARRAYS = ("levels", "doublings", "log_evidence", "chi2_mean", "beta_mean", "beta_cov", "cmb_mean", "cmb_cov",
               "check", "mode_gap", "retried")


def _group_grids(pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> list[GridGroup]:
    """(units, lo, hi, lnp) pieces as one :class:`GridGroup` per grid size, in size order."""
    by_size: dict = {}
    for piece in pieces:
        by_size.setdefault(piece[3].shape[1:], []).append(piece)
    return [GridGroup(*(np.concatenate([g[j] for g in gs]) for j in range(4))) for _, gs in sorted(by_size.items())]


def run_exact(sm: SeparationModel, data: UnitData, settings: GridSettings | None = None,
              chunk: int | None = None, strict: bool = True) -> UnitPosterior:
    """The exact posterior of every unit (moments by quadrature), processed in chunks of units.

    With ``strict`` (the default) a unit that the grid could not resolve even after its retry
    (:func:`_refine`) raises :class:`UnresolvedUnits`; otherwise the failures are listed in
    ``UnitPosterior.failed`` (diagnostic scripts).
    """
    s = settings or GridSettings.default(sm.n_dim)
    t0 = time.perf_counter()
    u, p_el = data.n_units, data.n_elem
    dim = sm.n_dim
    if chunk is None:
        chunk = _chunk_size(u, max(s.n_fine, s.n_coarse) ** dim, max(p_el, sm.n_amp))
    parts = {k: [] for k in UNIT_ARRAYS}
    pieces: list = []
    n_nodes = 0
    failed: dict[int, str] = {}
    starts = list(range(0, u, chunk))

    def work(start):
        return _refine(sm, data.take(slice(start, min(u, start + chunk))), s)

    from fgbias.progress import progress_bar

    n_threads = _threads() if len(starts) > 1 else 1
    results = []
    with progress_bar(len(starts), "separation", unit="chunk") as bar:
        if n_threads > 1:
            # numpy releases the GIL in its array loops: chunks on two cores run ~1.5-1.8x faster;
            # each chunk is independent and deterministic, so the result does not depend on it
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(n_threads) as pool:
                for res in pool.map(work, starts):
                    results.append(res)
                    bar.update(1)
        else:
            for st in starts:
                results.append(work(st))
                bar.update(1)
    for start, res in zip(starts, results):
        for k in UNIT_ARRAYS:
            parts[k].append(res[k])
        pieces += [(units + start, lo, hi, lnp) for units, lo, hi, lnp in res["grids"]]
        n_nodes += res["n_nodes"]
        failed.update({start + k: why for k, why in res["failed"].items()})
    if failed and strict:
        raise UnresolvedUnits(failed)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return UnitPosterior(grids=_group_grids(pieces), n_nodes=n_nodes, settings=s, failed=failed,
                         timings={"grid_s": time.perf_counter() - t0}, **cat)


def merge_posteriors(parts: list[tuple[np.ndarray, UnitPosterior]], n_units: int) -> UnitPosterior:
    """One :class:`UnitPosterior` of ``n_units`` units from posteriors of disjoint subsets.

    ``parts`` pairs each subset's unit indices (into the merged order) with its posterior, as
    when a parameter fitted per region (:mod:`fgbias.separation.global_fit`) gives each region
    its own model.  Per-unit arrays are scattered, grids re-indexed and grouped by size again,
    failures re-keyed; node counts and grid times add up.
    """
    if len(parts) == 1 and np.array_equal(parts[0][0], np.arange(n_units)):
        return parts[0][1]
    first = parts[0][1]
    out = {}
    for k in UNIT_ARRAYS:
        ref = getattr(first, k)
        arr = np.empty((n_units,) + ref.shape[1:], dtype=ref.dtype)
        for idx, post in parts:
            arr[idx] = getattr(post, k)
        out[k] = arr
    grids = _group_grids([(idx[g.index], g.lo, g.hi, g.lnp) for idx, post in parts for g in post.grids])
    failed = {int(idx[k]): why for idx, post in parts for k, why in post.failed.items()}
    return UnitPosterior(grids=grids, n_nodes=sum(p.n_nodes for _, p in parts), settings=first.settings,
                         failed=failed, timings={"grid_s": sum(p.timings.get("grid_s", 0.0) for _, p in parts)},
                         **out)


def draw_amplitudes(sm: SeparationModel, data: UnitData, theta: np.ndarray, rng: np.random.Generator,
                    chunk: int | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Amplitudes from ``a | beta, d`` at parameters ``theta`` (U, S, D).

    Returns the K amplitude arrays (U, S, P) in solver order (CMB last) and the
    ``chi2(a, beta)`` (U, S) of each draw (over the unit's data).
    """
    u, n_s, _ = theta.shape
    p_el = data.n_elem
    k = sm.n_amp
    if chunk is None:
        chunk = _chunk_size(u, n_s, p_el * k, target=400_000)
    amps = [np.empty((u, n_s, p_el)) for _ in range(k)]
    chi2 = np.empty((u, n_s))
    for start in range(0, u, chunk):
        sl = slice(start, min(u, start + chunk))
        sub = data.take(sl)
        th = sm.split(theta[sl])
        cond = linalg.Conditional(sm.columns(th), sub.wT, sub.wdT, sub.dwd, sub.sum_ln_w, rank=1)
        z = [rng.standard_normal((sl.stop - sl.start, n_s, p_el)) for _ in range(k)]
        a = cond.draw(z)
        for i in range(k):
            amps[i][sl] = a[i]
        # chi2(a) = chi2_min + (a - a_hat)^T M (a - a_hat) = chi2_min + |z|^2
        zz = sum(zi * zi for zi in z)
        chi2[sl] = (cond.chi2_min() + zz).sum(axis=-1)
    return amps, chi2


def draw_exact(sm: SeparationModel, data: UnitData, post: UnitPosterior, n_samples: int,
               rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Independent posterior draws: beta by inversion on the grid, then the amplitudes.

    Returns
    -------
    theta : (U, S, D); amplitudes : K arrays (U, S, P), solver order; chi2 : (U, S)
    """
    u = data.n_units
    dim = sm.n_dim
    theta = np.zeros((u, n_samples, dim))
    if dim:
        for g in post.grids:
            chunk = max(1, 400_000 // max(n_samples, g.n**dim))
            for start in range(0, g.index.size, chunk):
                sl = slice(start, min(g.index.size, start + chunk))
                theta[g.index[sl]] = G.sample_tensor(g.lo[sl], g.hi[sl], g.lnp[sl], n_samples, rng)
    amps, chi2 = draw_amplitudes(sm, data, theta, rng)
    return theta, amps, chi2


def cmb_cdf(sm: SeparationModel, data: UnitData, post: UnitPosterior, x: np.ndarray) -> np.ndarray:
    """Posterior CDF of each CMB element at ``x`` (U, P), uK_CMB.

    The CMB posterior is a mixture of the Gaussians ``N(cm(beta), cv(beta))`` over the grid
    nodes with the quadrature weights, so its CDF is ``sum_g w_g Phi((x - cm_g) / sqrt(cv_g))``
    (no sampling).  Credible intervals and calibration (probability integral transform) tests
    use it.
    """
    from scipy.special import ndtr

    dim = sm.n_dim
    out = np.empty(x.shape)
    for g in post.grids:
        for start in range(0, g.index.size, 256):
            sl = slice(start, min(g.index.size, start + 256))
            idx = g.index[sl]
            ev = evaluate_nodes(sm, data.take(idx), g.lo[sl], g.hi[sl], g.n if dim else 1)
            p, _ = G.normalized_weights(ev["lnp"], quadrature_log_weights(sm, ev["lnp"], g.lo[sl], g.hi[sl], g.n if dim else 1))
            cm = ev["cm"].reshape(idx.size, p.shape[1], -1)
            cv = ev["cv"].reshape(idx.size, p.shape[1], -1)
            ok = p > 0
            z = (x[idx][:, None, :] - np.where(ok[..., None], cm, 0.0)) / np.sqrt(np.where(ok[..., None], cv, 1.0))
            out[idx] = np.einsum("ug,ugp->up", p, ndtr(z))
    return out
