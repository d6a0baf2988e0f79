"""Per-unit modes of the marginal spectral-parameter posterior, to seed the exact sampler's grid.

Why
---
At the noise of a LiteBIRD-class mission the foregrounds are detected at high signal-to-noise
in every pixel, and a unit's marginal posterior ``p(beta | d)`` (amplitudes integrated out, see
:mod:`fgbias.separation.exact`) is up to ~1000 times narrower than its prior (sigma(beta_d) ~
1e-4 against a prior sigma of 0.5).  A coarse tensor grid over the prior support (13 x 13 nodes:
cells of 0.25 in beta_s and 0.42 in beta_d) then never lands within many posterior sigma of the
mode, and where the prior is off-centre and the posterior is a narrow, curved ridge, the box that
follows the best coarse node can settle on a part of the ridge hundreds of nats below the mode
(issue 21: test-1 sky with test H's dust prior and the LiteBIRD bands; 75 units with chi^2 of
60-18,500 and beta_s = -3.97 where the truth is -3.0).  The mode is found here instead, by a
local optimizer that is not limited by any grid's resolution.

Method
------
Damped Newton ascent on ``f(beta) = ln p(beta | d)``, vectorized over units (D <= 3):

* gradient and Hessian by central differences on a 3^D stencil of half-widths ``h`` (one call of
  the exact kernel per iteration on a 3-node-per-axis box ``[x - h, x + h]``, so the same code
  that tabulates the posterior evaluates it here);
* the step ``s = (-H)^-1 g`` with the Hessian's eigenvalues replaced by ``-max(|e|, e_floor)``, so
  that every step ascends even on a saddle or a ridge, scaled as a whole (its direction kept) into
  a per-unit trust region that doubles after an accepted step and shrinks by 4 after a rejected
  one (the step is accepted only if ``f`` rises);
* ``h`` follows the local posterior width ``sd = sqrt(diag((-H)^-1))`` (``h = sd / 2``, clipped),
  so the differences stay accurate from the coarse scale down to sigma ~ 1e-5;
* converged when an accepted step is below ``tol`` sd on every axis with ``h <= sd`` and the
  quadratic model predicts less than 1e-3 nat from a full Newton step.

Several starts per unit (the best coarse node, the prior mean) guard against a local maximum;
the best end point wins.  Points stay inside the prior support; a coordinate that reaches a
bound with its gradient pointing out is held there and the step is taken in the others
(projected Newton), so a mode on a bound -- a wrong model at high signal-to-noise drives
indices there -- converges onto the bound with the free coordinates at their conditional
optimum.

The result seeds the grid (a box of ``+- sqrt(2 delta) + 1`` sd about the mode, joined with
the coarse nodes within ``delta`` of the mode's ``ln p``) and is the reference the final grid is
checked against: a unit whose finest grid's best node lies more than ``MODE_TOL`` nats below the
optimizer's mode has missed it (:mod:`fgbias.separation.exact`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: A final grid whose best node is this many nats below the optimizer's mode has missed the mode.
#: Nodes are spaced at <= 1/3 posterior sigma on a converged grid, so the best node lies within
#: ~(h/2)^2/2 ~ 0.01 nat of the peak; 1 nat is far outside that and far inside any real miss.
MODE_TOL = 1.0

#: ``lnp_box(index, lo, hi, n)``: ln p of units ``index`` on the n^D tensor grids of boxes lo..hi.
LnpBox = Callable[[np.ndarray, np.ndarray, np.ndarray, int], np.ndarray]


@dataclass
class Modes:
    """Per-unit modes (U units, D parameters).

    Attributes
    ----------
    x : (U, D) the mode; lnp : (U,) ln p there (the kernel's normalization)
    sd : (U, D) the Laplace widths ``sqrt(diag((-H)^-1))`` at the mode
    converged : (U,) bool; iterations : (U,) Newton iterations of the best start
    """

    x: np.ndarray
    lnp: np.ndarray
    sd: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray

    def take(self, idx) -> "Modes":
        """The modes of units ``idx``."""
        return Modes(self.x[idx], self.lnp[idx], self.sd[idx], self.converged[idx], self.iterations[idx])


def _derivatives(g: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre value, gradient (A, D) and Hessian (A, D, D) from ln p on a 3^D stencil (A, 3, ..., 3)."""
    a, dim = h.shape
    c = (slice(None),) + (1,) * dim
    f0 = g[c]
    grad = np.empty((a, dim))
    hess = np.empty((a, dim, dim))
    for j in range(dim):
        ip = list(c)
        im = list(c)
        ip[1 + j], im[1 + j] = 2, 0
        fp, fm = g[tuple(ip)], g[tuple(im)]
        grad[:, j] = (fp - fm) / (2.0 * h[:, j])
        hess[:, j, j] = (fp - 2.0 * f0 + fm) / h[:, j] ** 2
        for k in range(j):
            idx = {}
            for sj, sk in ((2, 2), (2, 0), (0, 2), (0, 0)):
                t = list(c)
                t[1 + j], t[1 + k] = sj, sk
                idx[(sj, sk)] = g[tuple(t)]
            hess[:, j, k] = hess[:, k, j] = (idx[(2, 2)] - idx[(2, 0)] - idx[(0, 2)] + idx[(0, 0)]) / (
                4.0 * h[:, j] * h[:, k])
    return f0, grad, hess


def _newton_step(grad: np.ndarray, hess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ascent step ``(-H_reg)^-1 g`` and the widths ``sqrt(diag((-H_reg)^-1))`` (A, D) each."""
    hess = np.where(np.isfinite(hess), hess, 0.0)
    e, v = np.linalg.eigh(hess)
    scale = np.max(np.abs(e), axis=1, keepdims=True)
    # negative definite with a floor: a saddle or a flat direction still gives an ascent step
    curv = np.maximum(np.abs(e), np.maximum(1e-8 * scale, 1e-300))
    inv = np.einsum("aij,aj,akj->aik", v, 1.0 / curv, v)
    step = np.einsum("aij,aj->ai", inv, np.where(np.isfinite(grad), grad, 0.0))
    sd = np.sqrt(np.maximum(np.diagonal(inv, axis1=1, axis2=2), 0.0))
    return step, sd


def find_modes(lnp_box: LnpBox, starts: np.ndarray, support: np.ndarray, max_iter: int = 100,
               tol: float = 1e-3) -> Modes:
    """The best of local Newton ascents from ``starts`` (U, K, D), per unit.

    Parameters
    ----------
    lnp_box : callable
        ``lnp_box(units, lo, hi, n)`` -> ln p of ``units`` on n^D grids over boxes ``lo, hi`` (A, D).
    starts : ndarray (U, K, D)
        K starting points per unit, inside ``support``.
    support : ndarray (D, 2)
        Prior support; every evaluated point stays inside it.
    max_iter : int
        Newton iterations per start.
    tol : float
        Convergence: the last step is below ``tol`` posterior widths on every axis.
    """
    u, k, dim = starts.shape
    width = support[:, 1] - support[:, 0]
    lo_s, hi_s = support[:, 0], support[:, 1]
    unit = np.repeat(np.arange(u), k)
    x = starts.reshape(u * k, dim).astype(float).copy()
    a = x.shape[0]
    h = np.broadcast_to(0.02 * width, (a, dim)).copy()
    trust = np.broadcast_to(0.1 * width, (a, dim)).copy()
    h_min, h_max = 1e-9 * width, 0.05 * width
    f = np.full(a, -np.inf)
    sd = np.broadcast_to(width, (a, dim)).copy()
    done = np.zeros(a, dtype=bool)
    iters = np.zeros(a, dtype=int)
    for it in range(max_iter):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        hh = h[idx]
        # the stencil inside the support: its centre moves in from a bound by at most h
        c = np.clip(x[idx], lo_s + hh, hi_s - hh)
        g = lnp_box(unit[idx], c - hh, c + hh, 3)
        f0, grad, hess = _derivatives(g, hh)
        # active bounds: a coordinate on (within h of) a support bound whose gradient points out
        # is held on the bound and the Newton step is taken in the others (projected Newton)
        xi = x[idx]
        at_lo = (xi <= lo_s + hh) & (grad < 0)
        at_hi = (xi >= hi_s - hh) & (grad > 0)
        active = at_lo | at_hi
        if active.any():
            keep = ~active
            grad = np.where(keep, grad, 0.0)
            hess = np.where(keep[:, :, None] & keep[:, None, :], hess, 0.0)
            eye = np.broadcast_to(np.eye(dim), hess.shape)
            scale = np.max(np.abs(np.where(np.isfinite(hess), hess, 0.0)), axis=(1, 2), keepdims=True)
            hess = hess - np.where(active[:, :, None] & eye.astype(bool), np.maximum(scale, 1.0), 0.0)
        full, sdi = _newton_step(grad, hess)
        # the step scaled as a whole into the trust region: clipping each axis separately would
        # turn a step along a narrow, tilted ridge off the ridge
        ratio = np.min(trust[idx] / np.maximum(np.abs(full), 1e-300), axis=1)
        step = full * np.minimum(1.0, ratio)[:, None]
        cand = np.clip(c + step, lo_s, hi_s)
        cand = np.where(at_lo, lo_s, np.where(at_hi, hi_s, cand))
        fc = lnp_box(unit[idx], cand, cand, 1).reshape(-1)
        better = np.isfinite(fc) & (fc >= f0)
        x[idx] = np.where(better[:, None], cand, c)
        f[idx] = np.where(better, fc, f0)
        moved = np.abs(cand - c)
        trust[idx] = np.where(better[:, None], np.maximum(trust[idx], 2.0 * moved), 0.25 * trust[idx])
        trust[idx] = np.clip(trust[idx], h_min, width)
        ok_sd = np.isfinite(sdi) & (sdi > 0)
        sd[idx] = np.where(ok_sd, sdi, sd[idx])
        h[idx] = np.clip(np.where(ok_sd, 0.5 * sdi, 0.5 * hh), h_min, h_max)
        iters[idx] = it + 1
        # predicted rise of ln p along the full Newton step (a quadratic model): ~0 at the mode
        gain = 0.5 * np.einsum("ai,ai->a", np.where(np.isfinite(grad), grad, 0.0), full)
        small = better & np.all(moved <= tol * sd[idx], axis=1) & np.all(hh <= sd[idx] * 1.0001, axis=1)
        # a rejected step with a trust region already below tol widths and nothing left to gain
        stuck = ~better & np.all(trust[idx] <= tol * sd[idx], axis=1) & (gain < 1e-3)
        done[idx] = (small & (gain < 1e-3)) | stuck
    # the widths at the end point (one more stencil, at h = sd / 2)
    hh = np.clip(0.5 * sd, h_min, h_max)
    c = np.clip(x, lo_s + hh, hi_s - hh)
    g = lnp_box(unit, c - hh, c + hh, 3)
    _, _, hess = _derivatives(g, hh)
    _, sd = _newton_step(np.zeros_like(x), hess)
    # best start per unit
    fk = np.where(np.isfinite(f), f, -np.inf).reshape(u, k)
    best = np.argmax(fk, axis=1)
    pick = np.arange(u) * k + best
    return Modes(x=x[pick], lnp=f[pick], sd=np.minimum(sd[pick], width), converged=done[pick],
                 iterations=iters[pick])
