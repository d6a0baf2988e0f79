"""Frequentist error covariance of the posterior-mean CMB map: the linear response to the data.

Why
---
The likelihood of r treats the separated CMB map ``m`` as ``m = s_cmb + n_eff`` with
``n_eff ~ N(0, N)``: ``N`` must be the covariance of the map's error over *noise realizations*
(the sky held fixed).  The index-marginalized posterior covariance (the paper's recipe,
``'marginal'``) is that only for skies drawn from the index prior: it contains the prior's
assertion that each pixel's index scatters by the prior width, which the paper's skies (uniform
indices at the prior means) do not do, so in low signal-to-noise pixels it overstates the map's
error (chi^2/n of the map ~0.78, r biased low; issue 8).

Derivation
----------
For one unit (parameter set) with elements ``e`` (pixel and Stokes), channels ``c``, data
``d_ec`` (uK_RJ), inverse noise variances ``w_ec`` and model ``s_ec(theta) = [A(beta) a_e]_c``
(``theta = (beta, a)``), the Gaussian likelihood gives::

    d/d d_ec  ln p(d | theta) = w_ec (s_ec(theta) - d_ec)

and, since ``d_ec`` does not depend on ``theta``, the derivative of any posterior mean is a
posterior covariance (the posterior is an exponential family in ``d``)::

    J_{e, e'c} = d E[a_cmb,e | d] / d d_e'c = w_e'c Cov_post(a_cmb,e , s_e'c) .

To first order in the noise the posterior mean moves by ``J n``, so its covariance over noise
realizations is ``J W^-1 J^T``::

    N_resp[e, f] = sum_{e', c} K[e, e'c] w_e'c K[f, e'c],   K[e, e'c] = Cov_post(a_cmb,e , s_e'c)

The covariance is computed exactly (no sampling) by the law of total covariance on the exact
sampler's grid, with ``x(beta) = M^-1 e_cmb`` the CMB column of the conditional amplitude
covariance ``M^-1`` (``M = A^T W A``) and hats the conditional means::

    K[e, e'c] = delta_ee' E_beta[ (A(beta) x(beta))_c ] + Cov_beta( a_hat_cmb,e(beta) , s_hat_e'c(beta) ).

Checks: at fixed indices ``K = A M^-1 e_cmb`` and ``N_resp = (M^-1)_cmb,cmb``, the GLS variance
(the marginal covariance then agrees); against a parametric bootstrap of the whole separation
(tests/separation/test_response.py).  Like the marginal covariance it is diagonal per pixel and
Stokes parameter with independent Q/U indices, 2x2 per pixel with common Q/U indices, and a dense
block per patch otherwise; it does not depend on the CMB amplitude (flat CMB prior), so the r = 0
and r = 0.1 skies of one seed share it up to their different data.

What it is not: the error about the *truth*.  ``E[m] - s_cmb`` (the foreground residual that the
posterior's shrinkage towards the prior leaves, and the whole point of the mismatch cases) is not
in it; it is the bias the study measures.
"""

from __future__ import annotations

import numpy as np

from fgbias.separation import grid as G
from fgbias.separation import linalg
from fgbias.separation.model import SeparationModel

__all__ = ["response_covariance", "posterior_mean_sky", "response_parts", "simulated_response_covariance"]


def _mix(cols: list[np.ndarray], amps: list[np.ndarray]) -> np.ndarray:
    """``sum_k A_ck a_k`` as (U, *grid, P, C) from columns (U|1, *grid, C) and amplitudes (U, *grid, P).

    Built one (P, C) element at a time over the whole (U, *grid) block and returned as a
    transposed view: P and C are a few each, so an inner loop over them (the broadcast of
    ``col[..., None, :] * a[..., None]``) ran at a fraction of the speed of one over the grid.
    The same products and sums in the same order as ``out = out + col a``, so bitwise the same
    result, in 0.4 of the time (measured on the shapes of a 161 x 161 index grid; the old form
    was 16% of a two-index separation).
    """
    shape = np.broadcast_shapes(*(np.broadcast_shapes(c.shape[:-1], a.shape[:-1]) for c, a in zip(cols, amps)))
    n_p, n_c = amps[0].shape[-1], cols[0].shape[-1]
    out = np.empty((n_p, n_c) + shape, dtype=np.result_type(*cols, *amps))
    tmp = np.empty(shape, dtype=out.dtype) if len(cols) > 1 else None
    for p in range(n_p):
        for c in range(n_c):
            o = out[p, c]
            np.multiply(cols[0][..., c], amps[0][..., p], out=o)
            for col, a in zip(cols[1:], amps[1:]):
                np.multiply(col[..., c], a[..., p], out=tmp)
                o += tmp
    return np.moveaxis(out, (0, 1), (-2, -1))


def _unit_response(sm: SeparationModel, data, lo: np.ndarray, hi: np.ndarray, n: int):
    """Posterior mean (U, P), response covariance (U, P, P), posterior-mean model sky (U, P, C)
    and the covariance's fixed-index part (U, P; the diagonal ``E_beta[h] W E_beta[h]``) of one
    batch of units on their grids.

    The node sums are batched matrix products over the flattened grid (one per unit), not
    three-operand einsums: ``K = (p dc)^T ds`` and ``E_beta[h] = sum_k (p x_k)^T A_k`` (the
    latter without forming ``h`` per node).  The same sums (to 1e-13): 1.9x faster on F4's
    patches, 3.4x on test 1 at Nside_beta 2, 1.1x per pixel (``scripts/response_speed.py``, one
    thread, the old einsum form beside it).
    """
    u, dim = lo.shape
    from fgbias.separation.exact import conditional_on_nodes, quadrature_log_weights

    shape = (u,) + (n,) * dim
    cols, cond, _, lnp = conditional_on_nodes(sm, data, lo, hi, n)
    p, _ = G.normalized_weights(lnp, quadrature_log_weights(sm, lnp, lo, hi, n))  # (U, Gn)
    gn = p.shape[1]
    ok = p > 0
    some_bad = not bool(ok.all())
    k = cond.k
    p_el = data.n_elem
    # conditional means of all amplitudes and the model sky they make, per node
    a_hat = [np.broadcast_to(a, shape + (p_el,)) for a in cond.mean()]
    s_hat = _mix(cols, a_hat).reshape(u, gn, p_el, -1)  # (U, Gn, P, C), a view of a (P, C, U, Gn) array
    n_c = s_hat.shape[-1]
    # node-major (P C, U, Gn) layout of s_hat: each unit's (P C, Gn) block is a strided matrix
    s_pc = np.moveaxis(s_hat, (2, 3), (0, 1)).reshape(p_el * n_c, u, gn)
    cmb = a_hat[-1].reshape(u, gn, p_el)
    # x = M^-1 e_cmb: forward solve of e_cmb gives (0, .., 0, 1/L_KK), then the backward solve
    zero = np.zeros_like(cond.inv_diag[-1])
    x = linalg.backward(cond.L, cond.inv_diag, [zero] * (k - 1) + [cond.inv_diag[-1]])
    pw = cond.pw
    # nodes of zero weight may hold NaN (a failed factorization): drop them before the sums
    if some_bad:
        s_pc = np.where(ok[None], s_pc, 0.0)
    cmb = np.where(ok[..., None], cmb, 0.0)
    pu = p[:, None, :]  # (U, 1, Gn)
    mean = np.matmul(pu, cmb)[:, 0]  # (U, P)
    s_bar = np.matmul(np.swapaxes(s_pc, 0, 1), p[:, :, None])[..., 0].reshape(u, p_el, n_c)  # (U, P, C)
    pdc = p[..., None] * (cmb - mean[:, None, :])  # (U, Gn, P)
    # K[u, e, f, c] = Cov_beta(a_hat_e, s_hat_fc) + delta_ef E_beta[h_ec]; sum_g p dc = 0, so the
    # centring of s_hat is the rank-one term below (round-off), not a pass over s_hat
    kk = np.matmul(np.swapaxes(s_pc, 0, 1), pdc)  # (U, P C, P)
    kk -= s_bar.reshape(u, p_el * n_c, 1) * pdc.sum(axis=1)[:, None, :]
    kk = np.ascontiguousarray(np.moveaxis(kk.reshape(u, p_el, n_c, p_el), 3, 1))  # (U, e, f, c)
    h_mean = np.zeros((u, pw, n_c))
    for xi, col in zip(x, cols):
        px = np.broadcast_to(xi, shape + (pw,)).reshape(u, gn, pw) * p[..., None]
        if some_bad:
            px = np.where(ok[..., None], px, 0.0)
        h_mean += np.matmul(np.swapaxes(px, 1, 2), np.broadcast_to(col, shape + (n_c,)).reshape(-1, gn, n_c))
    h_mean = np.broadcast_to(h_mean, (u, p_el, n_c))
    idx = np.arange(p_el)
    kk[:, idx, idx, :] += h_mean
    w = np.broadcast_to(np.swapaxes(data.wT, 1, 2), (u, p_el, n_c))  # (U, P, C)
    kw = (kk * w[:, None]).reshape(u, p_el, p_el * n_c)
    cov = np.matmul(kw, np.swapaxes(kk.reshape(u, p_el, p_el * n_c), 1, 2))
    fixed = np.einsum("uec,uec,uec->ue", h_mean, w, h_mean)
    return mean, cov, s_bar, fixed


def _over_grids(sm: SeparationModel, data, post, target: int):
    """``_unit_response`` over every grid group of ``post``, in batches; arrays in unit order."""
    u, p_el = data.n_units, data.n_elem
    c = data.wT.shape[1]
    mean = np.empty((u, p_el))
    cov = np.empty((u, p_el, p_el))
    sky = np.empty((u, p_el, c))
    fixed = np.empty((u, p_el))
    dim = sm.n_dim
    for g in post.grids:
        n = g.n if dim else 1
        per = max(1, n**dim) * p_el * max(p_el, c) * c
        chunk = int(max(1, target // per))
        for start in range(0, g.index.size, chunk):
            sl = slice(start, min(g.index.size, start + chunk))
            idx = g.index[sl]
            mean[idx], cov[idx], sky[idx], fixed[idx] = _unit_response(sm, data.take(idx), g.lo[sl], g.hi[sl], n)
    return mean, cov, sky, fixed


def response_covariance(sm: SeparationModel, data, post, target: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """The linear-response covariance of the posterior-mean CMB of every unit (see the module docstring).

    Parameters
    ----------
    sm : SeparationModel
    data : fgbias.separation.exact.UnitData
    post : fgbias.separation.exact.UnitPosterior
        The exact sampler's result: its final grids are reused (the nodes are evaluated again).
    target : int
        Rough bound on the (units x nodes x elements x channels) temporaries per batch.

    Returns
    -------
    mean : ndarray (U, P)
        The posterior mean on the same grids (equals ``post.cmb_mean``; returned as a check), uK_CMB.
    cov : ndarray (U, P, P)
        ``J W^-1 J^T``, uK_CMB^2.
    """
    mean, cov, _, _ = _over_grids(sm, data, post, target)
    return mean, cov


def posterior_mean_sky(sm: SeparationModel, data, post, target: int = 4_000_000) -> np.ndarray:
    """``E[A(beta) a | d]`` per unit, element and channel (U, P, C) in uK_RJ: the fitted sky
    (what a parametric bootstrap re-simulates noise around)."""
    return _over_grids(sm, data, post, target)[2]


def response_parts(sm: SeparationModel, data, post, target: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """The response covariance (U, P, P) and the part of it that the indices' uncertainty does not
    make, the diagonal ``E_beta[h_e] W E_beta[h_e]`` (U, P), both uK_CMB^2: the GLS variance at the
    posterior indices to first order; their difference is the index-induced part
    (``scripts/patch_noise_correlation.py scale`` scales it)."""
    _, cov, _, fixed = _over_grids(sm, data, post, target)
    return cov, fixed


def simulated_response_covariance(sm: SeparationModel, data, post, sky: np.ndarray, rng: np.random.Generator,
                                  draws: int, target: int = 4_000_000, antithetic: bool = False) -> np.ndarray:
    """The response covariance averaged over simulations of a known noise-free sky.

    ``N = (1/K) sum_k J(d*_k) W^-1 J(d*_k)^T`` with ``d*_k = sky + n*_k``, ``n*_k ~ N(0, W^-1)``
    drawn from ``rng``, and ``J(d*)`` the response at ``d*`` (the exact sampler run again on it,
    with the same model and grid settings).  It is the same first-order covariance as
    :func:`response_covariance`, taken where it does not depend on the map's own noise.

    Why (issue 9; ``docs/patches.md`` section 5): on patches, ``J`` at the data contains the
    shared index's coherent mode ``Cov_beta(a_hat_cmb,e, s_hat_f)``, whose element weights
    ``dG_e/dbeta d_e`` carry the fitted foreground amplitudes' noise; that noise is correlated with
    the CMB estimate's noise in the same element (through ``(M^-1)_fg,cmb``), so ``N`` leans
    towards the map's own noise: chi^2/n 0.985 and r low by 0.43 sigma on test 1 at Nside_beta 2,
    both removed when ``N`` comes from an independent noise realization of the same sky.  The
    fitted sky cannot stand in for ``sky``: its foreground amplitudes carry the same noise
    (measured: no change in r).  Any unbiased estimate of the foreground amplitudes from the
    data is correlated with the CMB estimate where ``(M^-1)_fg,cmb != 0``, so ``sky`` must come
    from outside the data: the simulator's sky in a simulation study, a sky model otherwise.

    Parameters
    ----------
    sm, data, post
        As for :func:`response_covariance`.
    sky : ndarray (U, P, C)
        The noise-free sky per unit, element and channel, uK_RJ (the layout of the unit data).
    rng : numpy.random.Generator
    draws : int
        Simulations ``K`` (at least 1; even with ``antithetic``).
    antithetic : bool
        Draw the noise in pairs ``+n*, -n*``.  ``J(sky + n) W^-1 J(sky + n)^T`` is a smooth
        function of ``n``; its random error is led by the part odd in ``n``, which a pair cancels
        exactly, so a pair's mean scatters less about the expectation than two independent
        draws do (the expectation is the same: ``n*`` and ``-n*`` have one distribution).

    Returns
    -------
    ndarray (U, P, P)
        uK_CMB^2.
    """
    from fgbias.separation.exact import UnitData, run_exact

    draws = int(draws)
    if draws < 1 or (antithetic and draws % 2):
        raise ValueError(f"draws must be at least 1{' and even (antithetic pairs)' if antithetic else ''}, got {draws}")
    w = np.swapaxes(data.wT, 1, 2)  # (U, Pw, C), 1/uK_RJ^2
    sigma = 1.0 / np.sqrt(w)
    acc = None
    noise = None
    for k in range(draws):
        # antithetic: the odd-numbered draw reuses the previous noise with its sign flipped
        noise = -noise if antithetic and k % 2 else sigma * rng.standard_normal(sky.shape)
        data_k = UnitData.build(sky + noise, w)
        post_k = run_exact(sm, data_k, post.settings)
        cov = response_covariance(sm, data_k, post_k, target)[1]
        acc = cov if acc is None else acc + cov
    return acc / draws
