"""Adaptive tensor grids in the spectral parameters, quadrature and inversion sampling.

Grids
-----
Every unit (see :mod:`fgbias.separation.model`) has its own axis-aligned box ``[lo, hi]`` in
its D free parameters, and a tensor grid of ``n`` equally spaced nodes per axis on it (the same
``n`` for every unit, so that all units are processed as one array).  Integrals over the
posterior use the product trapezoid rule with nodes on the box edges.  For a smooth integrand
that has decayed to ~0 at the edges of the box the trapezoid rule converges *exponentially*
with the number of nodes (its error is the integrand's Fourier transform at ``2 pi / h``: for a
Gaussian of width sigma, ``exp(-2 pi^2 sigma^2 / h^2)``, 3e-9 for ``h = sigma``), so about
two nodes per posterior sigma give moments accurate to far better than 1e-3 without any
Monte-Carlo noise.

Refinement (:func:`threshold_box`)
----------------------------------
Level 0 is a coarse grid over the whole prior support.  At each level the new box is the
bounding box of the nodes with ``ln p > max ln p - delta`` (``delta = 15`` by default: the
posterior mass left outside is of order ``e^-15`` relative), widened by one cell of the current
grid on each side (so that a peak narrower than a cell, which lies between the best node and
its neighbours, stays inside), and clipped to the support.  Where that region reaches an edge
of the current box that is not a bound of the support, the box was too small -- a coarse grid
whose cells are wider than a narrow, correlated posterior can misplace it -- and it is grown
by half its width on that side instead.  A unit is evaluated again while its box shrinks by
more than the factor ``shrink`` in some dimension or grows; once neither happens the posterior
region fills most of the grid and is contained in it, i.e. the spacing is a fraction of the
posterior width and the tails are in.  The number of levels adapts per unit (bright pixels,
whose posteriors are ~1000 times narrower than the prior, need three or four), up to
``max_levels``.

Inversion sampling
------------------
1-D (the Gibbs conditionals, :func:`sample_loglinear`): ``ln p`` is interpolated linearly
between nodes, i.e. the density is exponential within a cell, and the cumulative distribution of
that interpolant is inverted in closed form.  For a Gaussian this interpolant has the same
variance as the Gaussian to 1e-6 at a node spacing of 1.2 sigma (1e-10 at 0.9 sigma).

D-dimensional (the exact sampler, :func:`sample_tensor`): a grid cell by its mass, then the
position in the cell, with ``ln p`` approximated in each cell by a plane (log-linear along
every axis, the cross terms dropped): one categorical draw on a per-unit table and a
closed-form inversion per axis, so a draw costs O(log n) whatever the grid.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp


def trapezoid_1d(n: int) -> np.ndarray:
    """Trapezoid weights of ``n`` nodes with unit spacing (1/2 at the ends).

    The plain trapezoid rule, not an end-corrected one (Gregory, Simpson): its exponential
    convergence for integrands that have decayed at the box edges -- the usual case here --
    is lost by any end correction, whose weights perturb nodes where a coarse-grid Gaussian
    has not decayed yet.  Where a prior bound truncates the posterior with non-negligible
    density the rule is O(h^2), and the resolution check of :mod:`fgbias.separation.exact`
    refines the grid -- and where that cut-off is at a support bound the moments use Simpson's
    weights on that axis instead (:func:`simpson_log_correction`).
    """
    w = np.ones(n)
    if n > 1:
        w[0] = w[-1] = 0.5
    return w


def axis_nodes(lo: np.ndarray, hi: np.ndarray, n: int) -> list[np.ndarray]:
    """Nodes of the tensor grid on boxes ``lo, hi`` (U, D), one array per axis.

    Axis ``j`` has shape (U, 1, ..., n, ..., 1) (``n`` at position ``1 + j``), so that the
    arrays broadcast to the full grid (U, n, ..., n) and a function of one axis stays 1-D.
    """
    u, dim = lo.shape
    t = np.linspace(0.0, 1.0, n)
    out = []
    for j in range(dim):
        shape = [u] + [1] * dim
        shape[1 + j] = n
        out.append((lo[:, j, None] + (hi[:, j] - lo[:, j])[:, None] * t).reshape(shape))
    return out


def log_trapezoid_weights(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    """(U, n, ..., n) log of the product-trapezoid weights including the cell volume."""
    u, dim = lo.shape
    lw1 = np.log(trapezoid_1d(n))
    out = np.zeros((u,) + (1,) * dim)
    for j in range(dim):
        h = (hi[:, j] - lo[:, j]) / (n - 1) if n > 1 else np.ones(u)
        shape = [1] * (dim + 1)
        shape[1 + j] = n
        out = out + np.log(h).reshape((u,) + (1,) * dim) + lw1.reshape(shape)
    return out


def truncated_axes(lnp: np.ndarray, lo: np.ndarray, hi: np.ndarray, support: np.ndarray,
                   delta: float = 8.0) -> np.ndarray:
    """(U, D) bool: the box edge on axis j lies on a support bound where the posterior has not
    decayed (its largest ``ln p`` on that face is within ``delta`` of the unit's maximum).

    There the integrand is cut off with a finite value and the trapezoid rule is only O(h^2)
    (a wrong model at high signal-to-noise drives indices onto the bounds); see
    :func:`simpson_log_correction`.  ``delta = 8``: below a relative density e^-8 = 3e-4 at the
    cut, the trapezoid rule's O(h^2) term ``(h^2/12) f'(b)`` is below 1e-5 of the integral for
    nodes at sigma / 3, far inside the resolution check's 1e-3 -- a prior-dominated posterior,
    whose Gaussian prior is cut at 5 sigma (e^-12.5), keeps the exponentially convergent rule.
    """
    u, dim = lo.shape
    n = lnp.shape[1]
    flat = np.where(np.isfinite(lnp), lnp, -np.inf)
    top = flat.reshape(u, -1).max(axis=1)
    out = np.zeros((u, dim), dtype=bool)
    for j in range(dim):
        tol = 1e-9 * (support[j, 1] - support[j, 0])
        other = tuple(1 + a for a in range(dim) if a != j)
        for edge, bound, at in ((0, support[j, 0], lo[:, j]), (n - 1, support[j, 1], hi[:, j])):
            face = np.take(flat, edge, axis=1 + j)
            fmax = face.reshape(u, -1).max(axis=1) if other else face
            out[:, j] |= (np.abs(at - bound) <= tol) & (fmax > top - delta)
    return out


def simpson_log_correction(axes: np.ndarray, n: int) -> np.ndarray:
    """(U, n, ..., n) log of Simpson's weights over the trapezoid's on the flagged ``axes`` (U, D).

    Simpson's rule (``h/3 [1, 4, 2, 4, ..., 4, 1]``, ``n`` odd) is O(h^4) where the integrand is
    cut off at a bound, where the trapezoid rule (``h [1/2, 1, ..., 1, 1/2]``) is O(h^2); the
    ratio is 2/3 on even nodes and 4/3 on odd ones.  Used only on truncated axes: where the
    integrand has decayed at both edges the trapezoid rule converges exponentially and an
    alternating weight would spoil that.  Zero (no change) for even ``n``.
    """
    u, dim = axes.shape
    out = np.zeros((u,) + (1,) * dim)
    if n < 3 or n % 2 == 0:
        return out
    c = np.where(np.arange(n) % 2 == 0, np.log(2.0 / 3.0), np.log(4.0 / 3.0))
    for j in range(dim):
        shape = [1] * (dim + 1)
        shape[1 + j] = n
        out = out + np.where(axes[:, j].reshape((u,) + (1,) * dim), c.reshape(shape), 0.0)
    return out


def kept_box(keep: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Bounding box of the kept nodes ``keep`` (U, n, ..., n) of the grids on ``lo, hi`` (U, D),
    widened by one cell each side within the grid; also the first and last kept node index per
    axis (U, D).  A unit with no kept node gets its whole grid."""
    u, dim = lo.shape
    n = keep.shape[1]
    new_lo, new_hi = lo.copy(), hi.copy()
    firsts = np.zeros((u, dim), dtype=int)
    lasts = np.zeros((u, dim), dtype=int)
    for j in range(dim):
        other = tuple(1 + a for a in range(dim) if a != j)
        k = keep.any(axis=other) if other else keep
        firsts[:, j] = np.argmax(k, axis=1)
        lasts[:, j] = n - 1 - np.argmax(k[:, ::-1], axis=1)
        h = (hi[:, j] - lo[:, j]) / (n - 1)
        new_lo[:, j] = lo[:, j] + np.maximum(firsts[:, j] - 1, 0) * h
        new_hi[:, j] = lo[:, j] + np.minimum(lasts[:, j] + 1, n - 1) * h
    return new_lo, new_hi, firsts, lasts


def threshold_box(lnp: np.ndarray, lo: np.ndarray, hi: np.ndarray, delta: float,
                  support: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Next box: the nodes with ``lnp > max - delta``, widened by one cell, grown where needed.

    Parameters
    ----------
    lnp : ndarray (U, n, ..., n)
    lo, hi : ndarray (U, D)
        Current boxes.
    support : ndarray (D, 2)
        Prior support (no box leaves it).

    Returns
    -------
    new_lo, new_hi : ndarray (U, D)
    grew : ndarray of bool (U,)
        The region above the threshold reaches an edge of the current box that is not a
        support bound: the box was too small (a coarse grid can misplace it when the posterior
        is narrower than its cells) and is extended by half its width on that side.
    """
    u, dim = lo.shape
    n = lnp.shape[1]
    flat = lnp.reshape(u, -1)
    top = np.max(flat, axis=1)
    keep = lnp > (top - delta).reshape((u,) + (1,) * dim)
    new_lo, new_hi, firsts, lasts = kept_box(keep, lo, hi)
    grew = np.zeros(u, dtype=bool)
    for j in range(dim):
        first, last = firsts[:, j], lasts[:, j]
        span = hi[:, j] - lo[:, j]
        # tolerance: boxes are built from the support by exact node arithmetic, up to rounding
        tol = 1e-9 * (support[j, 1] - support[j, 0])
        g_lo = (first == 0) & (lo[:, j] > support[j, 0] + tol)
        g_hi = (last == n - 1) & (hi[:, j] < support[j, 1] - tol)
        new_lo[:, j] = np.where(g_lo, np.maximum(support[j, 0], lo[:, j] - 0.5 * span), new_lo[:, j])
        new_hi[:, j] = np.where(g_hi, np.minimum(support[j, 1], hi[:, j] + 0.5 * span), new_hi[:, j])
        grew |= g_lo | g_hi
    # a unit whose nodes are all -inf/NaN keeps its box
    bad = ~np.isfinite(top)
    new_lo[bad], new_hi[bad] = lo[bad], hi[bad]
    grew[bad] = False
    return new_lo, new_hi, grew


def normalized_weights(lnp: np.ndarray, log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posterior quadrature weights (U, G) summing to 1, and ``ln sum exp(lnp + log_w)`` (U,)."""
    u = lnp.shape[0]
    lw = (lnp + log_w).reshape(u, -1)
    lw = np.where(np.isnan(lw), -np.inf, lw)
    log_z = logsumexp(lw, axis=1)
    return np.exp(lw - log_z[:, None]), log_z


# ----------------------------------------------------------------------------- sampling


def _loglinear_cells(x: np.ndarray, lnp: np.ndarray):
    """Cell masses of the log-linear interpolant: (mass (R, n-1), s (R, n-1), h (R, n-1))."""
    lnp = lnp - np.max(lnp, axis=-1, keepdims=True)
    lnp = np.fmax(lnp, -700.0)  # keep exp finite and the cells well defined (NaN -> -700)
    e = np.exp(lnp)
    h = np.diff(x, axis=-1)
    s = np.diff(lnp, axis=-1)  # log-density rise across each cell
    de = np.diff(e, axis=-1)
    # cell mass h (e^b - e^a) / (b - a); its limit h (e^a + e^b) / 2 where b ~ a (error s^2/24)
    small = np.abs(s) < 1e-6
    mass = np.where(small, 0.5 * (e[..., 1:] + e[..., :-1]), de / np.where(small, 1.0, s))
    mass *= h
    return mass, s, h


def _invert_cell(frac: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Position t in [0, 1] in a cell where ``ln p`` rises by ``s``, for CDF fraction ``frac``."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        t = np.where(np.abs(s) < 1e-8, frac, np.log1p(frac * np.expm1(s)) / s)
    return np.where(np.isfinite(t), np.clip(t, 0.0, 1.0), frac)


def sample_loglinear(x: np.ndarray, lnp: np.ndarray, rng: np.random.Generator,
                     n_draws: int | None = None, return_cell: bool = False):
    """Draws from the density whose log is linear between the nodes ``x``, row by row.

    Parameters
    ----------
    x : ndarray (R, n)
        Increasing nodes per row.
    lnp : ndarray (R, n)
        Unnormalized log density at the nodes (-inf allowed).
    n_draws : int, optional
        Draws per row (shape (R, n_draws)); default one draw per row (shape (R,)).
    return_cell : bool
        Also return the cell index and the position ``t`` in [0, 1] within it.
    """
    mass, s, h = _loglinear_cells(x, lnp)
    cdf = np.cumsum(mass, axis=1)
    rows_n = x.shape[0]
    k = 1 if n_draws is None else n_draws
    ncell = cdf.shape[1]
    cdf_n = cdf / cdf[:, -1:]
    # one searchsorted for all rows: row r's normalized CDF shifted by r is globally increasing
    glob = (cdf_n + np.arange(rows_n)[:, None]).ravel()
    r = rng.random((rows_n, k))
    q = (np.arange(rows_n)[:, None] + r).ravel()
    cell = np.searchsorted(glob, q, side="right") - np.repeat(np.arange(rows_n) * ncell, k)
    cell = np.clip(cell, 0, ncell - 1).reshape(rows_n, k)
    rows = np.arange(rows_n)[:, None]
    prev = np.where(cell > 0, cdf_n[rows, np.maximum(cell - 1, 0)], 0.0)
    width = cdf_n[rows, cell] - prev
    frac = np.clip(np.where(width > 0, (r - prev) / np.where(width > 0, width, 1.0), 0.5), 0.0, 1.0)
    t = _invert_cell(frac, s[rows, cell])
    out = x[rows, cell] + t * h[rows, cell]
    if n_draws is None:
        out, cell, t = out[:, 0], cell[:, 0], t[:, 0]
    return (out, cell, t) if return_cell else out


def _sinhc(s: np.ndarray) -> np.ndarray:
    """``2 sinh(s/2) / s``: the mean of ``exp(s (t - 1/2))`` over t in [0, 1]."""
    small = np.abs(s) < 1e-4
    ss = np.where(small, 1.0, s)
    return np.where(small, 1.0 + s * s / 24.0, 2.0 * np.sinh(0.5 * ss) / ss)


def sample_tensor(lo: np.ndarray, hi: np.ndarray, lnp: np.ndarray, n_draws: int,
                  rng: np.random.Generator) -> np.ndarray:
    """Independent draws from a gridded posterior (one tensor grid per unit), by inversion.

    Within each grid cell ``ln p`` is approximated by the plane through the average of its
    2^D corner values with the average slope along each axis (log-linear, i.e. exactly the
    1-D scheme, for D = 1).  A cell is drawn with probability equal to its mass under that
    approximation (one categorical draw per sample on a per-unit table), then the position in
    the cell from the exponentially tilted uniform along each axis (closed-form inversion).
    The approximation drops only the cross terms of ``ln p`` inside a cell, which changes the
    covariance of the draws by order ``(h / sigma)^4 / 144`` relative (1e-3 at ``h = sigma``).

    Parameters
    ----------
    lo, hi : ndarray (U, D)
    lnp : ndarray (U, n, ..., n)
        Log posterior on the nodes (any constant offset).
    n_draws : int

    Returns
    -------
    ndarray (U, n_draws, D)
    """
    u, dim = lo.shape
    if dim == 0:
        return np.zeros((u, n_draws, 0))
    n = lnp.shape[1]
    top = np.max(lnp.reshape(u, -1), axis=1)
    f = np.fmax(lnp - top.reshape((u,) + (1,) * dim), -700.0)  # NaN and -inf -> -700

    def pair_mean(g, ax):
        return 0.5 * (np.take(g, np.arange(n - 1), axis=ax) + np.take(g, np.arange(1, n), axis=ax))

    centre = f
    for j in range(dim):
        centre = pair_mean(centre, 1 + j)
    slopes = []
    for j in range(dim):
        g = np.diff(f, axis=1 + j)
        for k in range(dim):
            if k != j:
                g = pair_mean(g, 1 + k)
        slopes.append(g)
    logm = centre.copy()
    for g in slopes:
        logm += np.log(_sinhc(g))
    w = np.exp(logm - np.max(logm.reshape(u, -1), axis=1).reshape((u,) + (1,) * dim)).reshape(u, -1)
    cdf = np.cumsum(w, axis=1)
    cdf /= cdf[:, -1:]
    ncell = cdf.shape[1]
    glob = (cdf + np.arange(u)[:, None]).ravel()
    q = (np.arange(u)[:, None] + rng.random((u, n_draws))).ravel()
    idx = np.searchsorted(glob, q, side="right") - np.repeat(np.arange(u) * ncell, n_draws)
    idx = np.clip(idx, 0, ncell - 1).reshape(u, n_draws)
    sub = np.unravel_index(idx, (n - 1,) * dim)
    rows = np.arange(u)[:, None]
    out = np.empty((u, n_draws, dim))
    for j in range(dim):
        sj = slopes[j].reshape(u, -1)[rows, idx]
        t = _invert_cell(rng.random((u, n_draws)), sj)
        h = (hi[:, j] - lo[:, j]) / (n - 1)
        out[..., j] = lo[:, j, None] + (sub[j] + t) * h[:, None]
    return out
