"""The r that a coherent residual carries: an ensemble's systematic map error and its r shift.

Why (issue 21).  A separation whose posterior-mean map is biased the same way in every
realization -- a foreground residual of a wrong model, or the conditional bias that an index
prior leaves in a matched one (``docs/litebird.md`` section 4) -- adds a deterministic map ``R``
to every realization's CMB estimate.  The likelihood models the map as ``s + n`` with covariance
``C = S(r) + N``; ``R R^T`` is extra power it attributes to r.  This module measures ``R`` from an
ensemble and predicts the shift of the maximum-likelihood r it causes, so a study can say how much
of an r bias a coherent residual explains (and whether there is one at all).

Derivation (first order in ``R R^T``).  The ML r solves the score equation
``u(r) = 1/2 [m^T Z B Z m - tr(Z B)] = 0`` with ``Z = C^-1`` and ``B = dC/dr = S_tensor`` (C is
linear in r).  With ``E[m m^T] = C + R R^T`` at the true r the expected score is
``1/2 R^T Z B Z R`` and the Fisher information ``F = 1/2 tr(Z B Z B)``, so::

    E[delta r_ML] = R^T Z B Z R / tr(Z B Z B)

(the same expression for the maximum of the expected ln L).  From ``n`` independent realizations
with residuals ``R_k = m_k - cmb_k`` (``cmb_k`` the input CMB map) and error covariances ``N_k``,
``R_hat = mean_k R_k`` has ``E[R_hat R_hat^T] = R R^T + N_bar / n`` (``N_bar = mean_k N_k``), so
the unbiased estimate is::

    delta r = [R_hat^T Z B Z R_hat - tr(Z B Z N_bar) / n] / tr(Z B Z B)

with ``C = S(r_in, tau) + N_bar``.  Its standard error is the jackknife over realizations (the
leave-one-out means ``R_(-k)`` with ``n - 1``); near ``R = 0`` the jackknife of this quadratic
statistic is conservative (1.45 times the scatter of independent null ensembles, measured in
``tests/likelihood/test_residual.py``).  Beside it, the residual's significance:
``chi2 = n R_hat^T N_bar^-1 R_hat`` over the ``n_data`` unmasked values is ``chi2(n_data)``
distributed when there is no coherent residual (``R = 0``), whatever the realizations' noise.

Computation: with ``C = L L^T``, ``P = L^-1 B L^-T`` and ``x = L^-1 R_hat``::

    R_hat^T Z B Z R_hat = x^T P x,   tr(Z B Z B) = |P|_F^2,   tr(Z B Z N_bar) = sum(P * L^-1 N_bar L^-T)

one Cholesky and four triangular solves with ``n`` right-hand sides (about 4 s at Nside 16, f_sky
0.74, n = 4546, on one core).

Units: maps and residuals in uK_CMB (Q, U; COSMO convention, RING), covariances in uK_CMB^2,
r dimensionless.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import scipy.linalg as sla
from scipy import stats

from fgbias.errors import FgbiasError
from fgbias.products import CMBCovariance

__all__ = ["mean_covariance", "residual_r_shift"]


def mean_covariance(covs: list[CMBCovariance]) -> CMBCovariance:
    """The mean of the realizations' covariances (same kind and block layout), uK_CMB^2.

    Low-rank modes average exactly as ``mean_i V_i V_i^T = W W^T`` with ``W`` every realization's
    modes side by side, each divided by ``sqrt(R)``.
    """
    if not covs:
        raise FgbiasError("no covariance to average")
    first = covs[0]
    if any(c.kind != first.kind or c.variance.shape != first.variance.shape for c in covs):
        raise FgbiasError("the realizations' covariances differ in kind or Nside: they cannot be averaged")
    variance = np.mean([c.variance for c in covs], axis=0)
    with_modes = [np.asarray(c.modes) for c in covs if c.n_modes]
    first = replace(first, modes=np.concatenate(with_modes) / math.sqrt(len(covs)) if with_modes else None)
    if first.kind == "diagonal":
        return replace(first, variance=variance)
    if first.kind == "pixel2x2":
        return replace(first, variance=variance, qu_covariance=np.mean([c.qu_covariance for c in covs], axis=0))
    for c in covs[1:]:
        if len(c.blocks) != len(first.blocks) or any(not np.array_equal(a[0], b[0]) for a, b in zip(c.blocks, first.blocks)):
            raise FgbiasError("the realizations' patch covariances have different blocks: they cannot be averaged")
    blocks = [(idx, np.mean([c.blocks[j][1] for c in covs], axis=0)) for j, (idx, _) in enumerate(first.blocks)]
    return replace(first, variance=variance, blocks=blocks)


def residual_r_shift(residuals: np.ndarray, covs: list[CMBCovariance], mask: np.ndarray, r: float, tau: float = 0.1,
                     a_lens: float = 1.0) -> dict:
    """The coherent residual of an ensemble and the ML r shift it predicts (module docstring).

    Parameters
    ----------
    residuals : ndarray (n, 2, npix)
        ``m_k - cmb_k`` of each realization (posterior-mean CMB map less the input CMB), uK_CMB.
    covs : list of CMBCovariance
        Each realization's hand-off covariance of its map (the ``N_k`` of the likelihood).
    mask : ndarray (npix,)
        The likelihood's mask (1 = kept).
    r, tau : float
        The input r of the skies and the optical depth: ``C = S(r, tau) + N_bar``.
    a_lens : float
        Lensing amplitude of ``S`` (as in the likelihood).

    Returns
    -------
    dict
        ``realizations``; ``n_data`` (unmasked values); ``chi2`` and ``chi2_per_dof`` of the mean
        residual against ``N_bar / n`` and the ``p_value`` of ``chi2(n_data)`` (small: a coherent
        residual); ``rms_uK`` (of ``R_hat`` over the unmasked values); ``delta_r`` (the predicted
        ML r shift), ``delta_r_se`` (jackknife; None for n < 3), ``delta_r_raw`` (without the noise
        term), ``noise_term``; ``fisher_sigma_r`` (``sqrt(2 / tr(ZBZB))``, the Fisher error of r at
        ``r``).
    """
    from fgbias.likelihood.pixlike import PixelLikelihood

    res = np.asarray(residuals, dtype=float)
    if res.ndim != 3 or res.shape[1] != 2:
        raise FgbiasError(f"residuals must have shape (n, 2, npix), got {res.shape}")
    n = res.shape[0]
    if n < 2 or len(covs) != n:
        raise FgbiasError(f"a coherent residual needs >= 2 realizations, each with its covariance "
                          f"(got {n} maps, {len(covs)} covariances)")
    r = float(r)
    if not (math.isfinite(r) and r >= 0):
        raise FgbiasError(f"r must be finite and >= 0, got {r}")
    nbar = mean_covariance(list(covs))
    mean = res.mean(axis=0)
    lik = PixelLikelihood(mean, nbar, mask, a_lens=a_lens)
    keep = lik.pixels
    x_all = np.concatenate([res[:, 0, keep], res[:, 1, keep]], axis=1).T  # (n_data, n)
    noise = lik.noise  # N_bar of the unmasked values, dense
    c = lik.total_covariance(r, tau)
    b = lik.total_covariance(r + 1.0, tau) - c  # S_tensor(tau): C is linear in r
    low = sla.cholesky(c, lower=True, overwrite_a=True, check_finite=False)

    def half(a: np.ndarray) -> np.ndarray:  # L^-1 a L^-T for a symmetric a
        t = sla.solve_triangular(low, a, lower=True, check_finite=False)
        return sla.solve_triangular(low, t.T, lower=True, check_finite=False)

    p = half(b)
    q = half(noise)
    f2 = float(np.sum(p * p))  # tr(Z B Z B)
    noise_tr = float(np.sum(p * q))  # tr(Z B Z N_bar)
    y = sla.solve_triangular(low, x_all, lower=True, check_finite=False)  # L^-1 R_k, (n_data, n)

    def shift(ysum: np.ndarray, m: int) -> tuple[float, float]:
        yr = ysum / m
        quad = float(yr @ p @ yr)
        return (quad - noise_tr / m) / f2, quad / f2

    total = y.sum(axis=1)
    delta, raw = shift(total, n)
    se = None
    if n >= 3:
        loo = np.array([shift(total - y[:, k], n - 1)[0] for k in range(n)])
        se = float(math.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))
    # chi2 of the mean residual against N_bar / n (Cholesky of N_bar: block or diagonal)
    xm = x_all.mean(axis=1)
    nl = sla.cholesky(noise, lower=True, check_finite=False)
    z = sla.solve_triangular(nl, xm, lower=True, check_finite=False)
    chi2 = float(n * z @ z)
    dof = int(xm.size)
    return {"realizations": int(n), "r_input": r, "tau": float(tau), "n_data": dof, "chi2": chi2,
            "chi2_per_dof": chi2 / dof, "p_value": float(stats.chi2.sf(chi2, dof)),
            "rms_uK": float(np.sqrt(np.mean(xm**2))), "delta_r": float(delta), "delta_r_se": se,
            "delta_r_raw": float(raw), "noise_term": float(noise_tr / n / f2),
            "fisher_sigma_r": float(math.sqrt(2.0 / f2))}
