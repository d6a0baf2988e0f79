"""The joint posterior of r and the spectral indices: no Gaussian hand-off at all (issue 8).

Every other route to r (:mod:`fgbias.separation.handoff`) replaces the separation's CMB
posterior by a Gaussian ``N(m, N)`` and then evaluates ``N(m; 0, S(r) + N)``.  This module
samples the exact joint posterior instead, in the spirit of Eriksen et al. (2008): CMB map,
spectral parameters and r in one Gibbs chain.

Derivation.  Per unit ``u`` (a pixel and Stokes parameter by default) the data ``d_u`` depend on
the CMB amplitudes ``s_u`` (one per element), the foreground amplitudes ``f_u`` and the indices
``beta_u``.  With flat priors on the foreground amplitudes, integrating ``f_u`` out at fixed
``(s_u, beta_u)`` gives exactly::

    p(d_u | s_u, beta_u) = L_u(beta_u) N(s_u; c_u(beta_u), v_u(beta_u))

where ``L_u`` is the unit's marginal likelihood with *every* amplitude integrated out under a
flat prior, and ``c_u``, ``v_u`` are the CMB amplitude's conditional mean and variance at fixed
indices (the GLS solution): both are what the exact sampler tabulates on its grids
(:func:`fgbias.separation.exact.evaluate_nodes`).  Replacing the flat CMB prior by the
cosmological one, ``s ~ N(0, S(r))`` on the unmasked pixels (masked elements integrate out: the
Gaussian in ``s_e`` integrates to 1), gives the joint posterior::

    p(r, s, beta | d)  ∝  p(r) N(s; 0, S(r)) prod_u pi_u(beta_u) N(s_u; c_u(beta_u), v_u(beta_u))

with ``pi_u ∝ prior(beta_u) L_u(beta_u)`` the separation's own per-unit index posterior.
Integrating ``s`` out gives the form quoted in the issue,
``p(r, beta | d) ∝ p(r) prod_u pi_u(beta_u) N(m_beta; 0, S(r) + N_beta)``, with ``m_beta = c(beta)``
and ``N_beta = diag v(beta)``.

The chain (a blocked Gibbs sampler; blocks ``beta`` and ``(r, s)``):

1. ``beta | s``: independent across units, ``p(beta_u = node k | s) ∝ w_k pi_u(k)
   N(s_u; c_uk, v_uk)`` on the exact sampler's final grid of the unit (``w_k`` its trapezoid
   weight), so the chain's index posterior is the same quadrature the separation reports;
2. ``r | beta``, with ``s`` integrated out: ``p(r | beta, d) ∝ p(r) N(m_beta; 0, S(r) + N_beta)``,
   the exact pixel likelihood with that ``beta``'s map and noise (``r >= 0``, flat prior),
   evaluated on an r grid through ``S_scalar + N_beta = L L^T`` and the eigen decomposition of
   ``L^-1 S_tensor L^-T`` (O(n) per r);
3. ``s | r, beta``: the Gaussian constrained realization
   ``s = m - n_0 - N C^-1 (m - s_0 - n_0)``, ``s_0 ~ N(0, S(r))``, ``n_0 ~ N(0, N_beta)``,
   ``C = S(r) + N_beta`` (mean ``S C^-1 m``, covariance ``S - S C^-1 S``; no inverse of the
   possibly singular ``S``).  ``s_0 = S_scalar^{1/2} x_1 + sqrt(r) S_tensor^{1/2} x_2`` with the
   symmetric square roots computed once.

Blocking ``r`` with ``s`` (drawing ``r`` with ``s`` integrated out) avoids the slow mixing of
``r | s`` where the noise dominates (Jewell et al. 2009).  The r posterior is reported by
Rao-Blackwellization: the average over iterations of the normalized conditional densities
``p(r | beta_i, d)``, which has far less Monte-Carlo noise than a histogram of r draws.  Its
Monte-Carlo error is estimated from the chains of the conditional means ``E[r | beta_i]``
(effective sample size and R-hat by :mod:`arviz`).

Cost.  Step 2 needs an ``n x n`` Cholesky, a ``dsygst`` reduction and a symmetric eigen
decomposition per iteration: 0.34 s at Nside 8 (n = 1136, one BLAS thread) and 11.7 s at
Nside 16 (n = 4546, two threads; the eigen decomposition dominates), measured; so it is practical
at Nside 8 (the side-by-side comparison of docs/handoff.md) and a reference, not the default, at
Nside 16.

Amplitude priors.  The identity above needs the foreground amplitudes' conditional to be
the flat-prior one; ``pi_u`` may carry any index prior (the conditional Jeffreys prior of
:mod:`fgbias.separation.amplitude_prior` is a prior on ``beta`` and enters through ``pi_u``).

Units: maps uK_CMB, covariances uK_CMB^2, r dimensionless; tau is held fixed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.linalg as sla

from fgbias.errors import FgbiasError

__all__ = ["JointProblem", "UnitGroup", "JointResult", "build_problem", "problem_from_separation", "run_joint",
           "joint_r_posterior", "joint_refusal"]

#: r grid of the conditionals: [0, R_MAX] with this step (every kept conditional is checked to be
#: contained; ``contained`` in the diagnostics says whether it was).
R_MAX = 1.0
R_STEP = 5e-4
#: A conditional is contained when its log density at the grid's end is this far below its peak.
CONTAINED_DLNL = 10.0
#: Why an input without one model's exact grids is refused.
NEEDS_GRIDS = ("the joint posterior needs the exact sampler's grids of one model (at most 3 free "
               "parameters per unit, no global parameter per region)")


@dataclass(frozen=True, eq=False)
class UnitGroup:
    """Units that share a grid size (no padding: most units have 21^2 nodes, a few 81^2).

    Attributes
    ----------
    lnq : ndarray (Ug, K)
        ``ln(w_k pi_u(k))`` on each unit's grid nodes.
    cm, cv : ndarray (Ug, K, P)
        CMB conditional mean (uK_CMB) and variance (uK_CMB^2) per node and element.
    pos : ndarray of int (Ug, P)
        Position of each element in the likelihood's data vector, -1 where masked.
    """

    lnq: np.ndarray
    cm: np.ndarray
    cv: np.ndarray
    pos: np.ndarray

    def __post_init__(self) -> None:
        u, k = self.lnq.shape
        if self.cm.shape[:2] != (u, k) or self.cv.shape != self.cm.shape or self.pos.shape != (u, self.cm.shape[2]):
            raise FgbiasError("joint problem: inconsistent unit arrays")
        if np.any(self.cv[np.isfinite(self.lnq)] <= 0):
            raise FgbiasError("joint problem: a CMB conditional variance is not positive")

    @cached_property
    def ln_cv(self) -> np.ndarray:
        """``ln cv`` (computed once: the ``beta | s`` step needs it every iteration)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.log(self.cv)

    @cached_property
    def pos_safe(self) -> np.ndarray:
        """``pos`` with the masked elements pointed at element 0 (their terms are dropped)."""
        return np.where(self.pos >= 0, self.pos, 0)


@dataclass(frozen=True, eq=False)
class JointProblem:
    """Everything the chain needs, independent of r.

    Attributes
    ----------
    groups : tuple of UnitGroup
        The units that touch the likelihood's pixels, by grid size.
    s_scalar, s_tensor : ndarray (n, n)
        ``S_scalar(tau)`` and ``S_tensor(tau, r = 1)`` of the unmasked pixels (uK_CMB^2).
    regularization : float
        White noise added to ``N_beta`` (uK_CMB^2; 0 by default, as in the pixel likelihood).
    tau : float
    """

    groups: tuple
    s_scalar: np.ndarray
    s_tensor: np.ndarray
    regularization: float = 0.0
    tau: float = 0.1

    @property
    def n(self) -> int:
        return self.s_scalar.shape[0]

    @property
    def n_units(self) -> int:
        return sum(g.lnq.shape[0] for g in self.groups)

    @classmethod
    def single(cls, lnq, cm, cv, pos, s_scalar, s_tensor, regularization: float = 0.0, tau: float = 0.1):
        """A problem whose units all have the same number of nodes."""
        return cls((UnitGroup(np.asarray(lnq, float), np.asarray(cm, float), np.asarray(cv, float),
                              np.asarray(pos, np.int64)),), s_scalar, s_tensor, regularization, tau)

    def __post_init__(self) -> None:
        inside = np.concatenate([g.pos[g.pos >= 0] for g in self.groups])
        if inside.size != self.n or np.unique(inside).size != self.n:
            raise FgbiasError("joint problem: every unmasked element must appear exactly once")


@dataclass
class JointResult:
    """The chain's output.

    Attributes
    ----------
    r : ndarray (R,)
        r grid (>= 0).
    posterior : ndarray (R,)
        Rao-Blackwellized marginal posterior density of r (flat prior on r >= 0), normalized.
    cond_mean : ndarray (chains, iterations)
        ``E[r | beta_i, d]`` per kept iteration (the Rao-Blackwell terms' means).
    r_draws : ndarray (chains, iterations)
    diagnostics : dict
        ``ess``, ``rhat`` (of ``cond_mean``), ``mc_se_mean`` (Monte-Carlo error of the
        posterior mean), ``contained`` (every kept conditional below ``max - 10`` at the grid's
        end), ``seconds_per_iteration``, and the chain settings.
    """

    r: np.ndarray
    posterior: np.ndarray
    cond_mean: np.ndarray
    r_draws: np.ndarray
    diagnostics: dict = field(default_factory=dict)

    def curve(self, n: int):
        """The posterior as a :class:`~fgbias.likelihood.summary.LikelihoodCurve` (``ln`` density)."""
        from fgbias.likelihood.summary import LikelihoodCurve

        with np.errstate(divide="ignore"):
            lnl = np.log(self.posterior)
        return LikelihoodCurve("r", self.r, lnl, np.full(self.r.size, np.nan), n, {"tau": self.diagnostics.get("tau")},
                               prior_min=0.0, timing={"method": "joint", **self.diagnostics})


# --------------------------------------------------------------------------- pieces
def _psd_sqrt(a: np.ndarray) -> np.ndarray:
    """Symmetric square root of a positive semi-definite matrix (eigenvalues clipped at 0)."""
    lam, vec = sla.eigh(a, check_finite=False)
    return (vec * np.sqrt(np.maximum(lam, 0.0))[None, :]) @ vec.T


def _draw_nodes(lnw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One categorical draw per row of log weights (U, K), by the Gumbel-max trick."""
    g = rng.gumbel(size=lnw.shape)
    return np.argmax(lnw + g, axis=1)


def _not_pd(what: str, n: int) -> FgbiasError:
    return FgbiasError(f"{what} is not positive definite (n = {n})")


def _gather(prob: JointProblem, nodes: list) -> tuple[np.ndarray, np.ndarray]:
    """``m_beta`` and the diagonal of ``N_beta`` (n,) at the chosen nodes (one array per group)."""
    m = np.empty(prob.n)
    nv = np.empty(prob.n)
    for g, k in zip(prob.groups, nodes):
        u = np.arange(g.lnq.shape[0])
        ok = g.pos >= 0
        m[g.pos[ok]] = g.cm[u, k][ok]
        nv[g.pos[ok]] = g.cv[u, k][ok]
    return m, nv + prob.regularization


def _beta_given_s(prob: JointProblem, s: np.ndarray, rng: np.random.Generator) -> list:
    """``beta | s``: per unit, node k with weight ``w_k pi_u(k) prod_e N(s_e; c_ke, v_ke)``."""
    out = []
    for g in prob.groups:
        ok = g.pos >= 0
        se = s[g.pos_safe][:, None, :]  # (Ug, 1, P)
        with np.errstate(invalid="ignore"):
            term = -0.5 * ((se - g.cm) ** 2 / g.cv + g.ln_cv)
        lnw = g.lnq + np.where(ok[:, None, :], term, 0.0).sum(axis=2)
        out.append(_draw_nodes(np.where(np.isfinite(g.lnq), lnw, -np.inf), rng))
    return out


class _Conditional:
    """``p(r | beta, d)`` on the r grid, and ``C(r)^-1`` for the s step.

    The factorization is the pixel likelihood's dense one
    (:func:`fgbias.likelihood.pixlike.dense_r_factor`), into the chain's two work buffers.
    """

    def __init__(self, prob: JointProblem, m: np.ndarray, nv: np.ndarray, work: tuple[np.ndarray, np.ndarray]):
        from fgbias.likelihood.pixlike import dense_r_factor

        a, b = work
        np.copyto(a, prob.s_scalar)
        a[np.diag_indices(prob.n)] += nv
        np.copyto(b, prob.s_tensor)
        fac = dense_r_factor(a, b, prob.tau, "joint chain: S_scalar + N_beta", not_pd=_not_pd)
        self.chol, self.vec = fac.chol, fac.vecs
        self.lam = np.maximum(fac.lam, 0.0)  # S_tensor is PSD: round-off below 0
        self.g2 = fac.project(m) ** 2

    def log_density(self, r: np.ndarray) -> np.ndarray:
        """``ln N(m; 0, S(r) + N)`` up to a constant, for r (R,) >= 0."""
        one = 1.0 + r[:, None] * self.lam[None, :]
        return -0.5 * (np.sum(np.log(one), axis=1) + np.sum(self.g2[None, :] / one, axis=1))

    def solve(self, r: float, x: np.ndarray) -> np.ndarray:
        """``C(r)^-1 x`` with ``C = L (I + r K) L^T``, ``K = V diag(lam) V^T``."""
        y = sla.solve_triangular(self.chol, x, lower=True, check_finite=False)
        y = self.vec @ ((self.vec.T @ y) / (1.0 + r * self.lam))
        return sla.solve_triangular(self.chol, y, lower=True, trans=1, check_finite=False)


def _trapz(y: np.ndarray, x: np.ndarray) -> float:
    from scipy.integrate import trapezoid

    return float(trapezoid(y, x))


def constrained_realization(cond: _Conditional, r: float, m: np.ndarray, nv: np.ndarray, sq_s: np.ndarray,
                            sq_t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A draw of ``s | r, beta, d ~ N(S C^-1 m, S - S C^-1 S)`` with ``C = S(r) + diag(nv)``.

    ``s = m - n0 - N C^-1 (m - s0 - n0)`` with ``s0 = sq_s x1 + sqrt(r) sq_t x2 ~ N(0, S(r))`` and
    ``n0 ~ N(0, N)`` (``sq_*`` the symmetric square roots of ``S_scalar`` and ``S_tensor``).
    """
    n = m.size
    s0 = sq_s @ rng.standard_normal(n) + math.sqrt(r) * (sq_t @ rng.standard_normal(n))
    n0 = np.sqrt(nv) * rng.standard_normal(n)
    return m - n0 - nv * cond.solve(r, m - s0 - n0)


def _normalize(lnp: np.ndarray, r: np.ndarray) -> np.ndarray:
    p = np.exp(lnp - np.max(lnp))
    return p / _trapz(p, r)


def _draw_r(p: np.ndarray, r: np.ndarray, rng: np.random.Generator) -> float:
    """A draw from a density tabulated on a uniform grid (cell by trapezoid mass, then uniform)."""
    mass = 0.5 * (p[1:] + p[:-1])
    cdf = np.cumsum(mass)
    j = int(np.searchsorted(cdf, rng.uniform() * cdf[-1]))
    j = min(j, mass.size - 1)
    return float(r[j] + rng.uniform() * (r[j + 1] - r[j]))


def _r_grid(r_max: float, step: float) -> np.ndarray:
    return np.linspace(0.0, r_max, int(round(r_max / step)) + 1)


# --------------------------------------------------------------------------- the chain
def run_joint(prob: JointProblem, n_iter: int = 200, burn_in: int = 40, chains: int = 2, seed: int = 0,
              realization: int = 0, r_max: float = R_MAX, r_step: float = R_STEP) -> JointResult:
    """Run ``chains`` Gibbs chains of ``burn_in + n_iter`` iterations on ``prob``.

    Chain 0 starts at every unit's posterior mode, the others at independent draws from the
    separation posteriors ``pi_u`` (over-dispersed), so that R-hat can see a burn-in too short.
    Streams: :func:`fgbias.seeds.stream` ``(seed, 'likelihood', realization, 'joint', chain)``.
    """
    from fgbias.progress import progress_bar
    from fgbias.seeds import stream

    if n_iter < 2 or burn_in < 0 or chains < 1:
        raise FgbiasError(f"the joint chain needs n_iter >= 2, burn_in >= 0, chains >= 1; got {n_iter}, {burn_in}, {chains}")
    t0 = time.perf_counter()
    sq_s = _psd_sqrt(prob.s_scalar)
    sq_t = _psd_sqrt(prob.s_tensor)
    work = (np.empty_like(prob.s_scalar), np.empty_like(prob.s_tensor))
    # chain 0 starts at every unit's posterior mode, the others from independent draws of
    # pi_u (over-dispersed: in low signal-to-noise units they scatter by the prior width)
    rngs = [stream(seed, "likelihood", realization, "joint", c) for c in range(chains)]
    starts = [[np.argmax(g.lnq, axis=1) if c == 0 else _draw_nodes(g.lnq, rngs[c]) for g in prob.groups]
              for c in range(chains)]
    rgrid = _r_grid(r_max, r_step)
    t_setup = time.perf_counter() - t0
    keep_p = np.zeros(rgrid.size)
    cond_mean = np.empty((chains, n_iter))
    draws = np.empty((chains, n_iter))
    worst_edge = -np.inf
    n_total = chains * (burn_in + n_iter)
    with progress_bar(n_total, "joint chain", unit="it") as bar:
        for c in range(chains):
            rng, nodes = rngs[c], starts[c]
            for it in range(burn_in + n_iter):
                m, nv = _gather(prob, nodes)
                cond = _Conditional(prob, m, nv, work)
                lnp = cond.log_density(rgrid)
                if it >= burn_in:
                    worst_edge = max(worst_edge, float(lnp[-1] - np.max(lnp)))
                p = _normalize(lnp, rgrid)
                r = _draw_r(p, rgrid, rng)
                s = constrained_realization(cond, r, m, nv, sq_s, sq_t, rng)
                nodes = _beta_given_s(prob, s, rng)
                if it >= burn_in:
                    j = it - burn_in
                    keep_p += p
                    cond_mean[c, j] = _trapz(rgrid * p, rgrid)
                    draws[c, j] = r
                bar.update(1)
    post = keep_p / (chains * n_iter)
    post = post / _trapz(post, rgrid)
    wall = time.perf_counter() - t0
    diag = _chain_diagnostics(cond_mean)
    diag.update(tau=prob.tau, chains=int(chains), iterations=int(n_iter), burn_in=int(burn_in), seed=int(seed),
                realization=int(realization), n=int(prob.n), units=int(prob.n_units),
                nodes_per_unit_max=int(max(g.lnq.shape[1] for g in prob.groups)), r_max=float(rgrid[-1]), r_step=float(r_step),
                worst_edge_dlnl=worst_edge, contained=bool(worst_edge <= -CONTAINED_DLNL),
                setup_s=t_setup, wall_s=wall, seconds_per_iteration=(wall - t_setup) / n_total)
    return JointResult(rgrid, post, cond_mean, draws, diag)


def _chain_diagnostics(cond_mean: np.ndarray) -> dict:
    """ESS and R-hat of the conditional means (arviz), and the posterior mean's Monte-Carlo error."""
    import arviz as az

    x = np.asarray(cond_mean, dtype=float)
    ess = float(az.ess(x[None] if x.ndim == 1 else x)) if x.size > 3 else float("nan")
    rhat = float(az.rhat(x)) if x.shape[0] > 1 else float("nan")
    sd = float(np.std(x, ddof=1))
    return {"ess": ess, "rhat": rhat, "cond_mean_sd": sd, "mc_se_mean": sd / math.sqrt(max(ess, 1.0))}


# --------------------------------------------------------------------------- from the pipeline
def joint_refusal(global_params) -> str | None:
    """Why the joint posterior refuses a model that fits sky-wide parameters, or None.

    A fitted T_d or curvature (``model.global_params``, fgbias.separation.global_fit) is held at its
    best value in the exact grids the chain draws from; its uncertainty would be lost silently (the
    hand-offs carry it as the covariance's modes instead).
    """
    if not global_params:
        return None
    return (f"the joint posterior holds the fitted {', '.join(global_params)} at its best value (per region "
            f"where fitted per region) and would ignore its uncertainty: use the hand-offs (they carry it as "
            f"covariance modes)")


def build_problem(sm, data, post, geom, pixels: np.ndarray, tau: float = 0.1, lmax: int | None = None,
                  regularization: float = 0.0, a_lens: float = 1.0) -> JointProblem:
    """The :class:`JointProblem` of an exact separation (model, unit data, posterior, geometry).

    ``pixels``: the likelihood's unmasked RING pixels (increasing), as in
    :class:`fgbias.likelihood.pixlike.PixelLikelihood`; ``a_lens``: the lensing amplitude of
    ``S_scalar`` (its BB times ``a_lens``, as the simulator and the pixel likelihood use it).
    It trusts its caller: a model whose sky-wide parameters were fitted and then fixed looks like any
    other here, so go through :func:`problem_from_separation`, which refuses it (:func:`joint_refusal`).
    """
    from fgbias.likelihood.signal import signal_geometry
    from fgbias.separation import exact as E
    from fgbias.spectra import scalar_tensor

    if post is None:
        raise FgbiasError(NEEDS_GRIDS)
    npix = geom.npix
    k = pixels.size
    where = np.full(2 * npix, -1, dtype=np.int64)
    where[pixels] = np.arange(k)
    where[npix + pixels] = k + np.arange(k)
    pos_all = where[geom.elem_index]  # (U, P)
    used = np.any(pos_all >= 0, axis=1)
    p_el = geom.elem_index.shape[1]
    groups = []
    for g in post.grids:
        sel = used[g.index]
        if not sel.any():
            continue
        idx = g.index[sel]
        ev = E.evaluate_nodes(sm, data.take(idx), g.lo[sel], g.hi[sel], g.n)
        kk = g.n ** sm.n_dim
        lw = E.quadrature_log_weights(sm, ev["lnp"], g.lo[sel], g.hi[sel], g.n)
        shape = ev["lnp"].shape + (p_el,)
        groups.append(UnitGroup((ev["lnp"] + lw).reshape(idx.size, kk),
                                np.broadcast_to(ev["cm"], shape).reshape(idx.size, kk, p_el).copy(),
                                np.broadcast_to(ev["cv"], shape).reshape(idx.size, kk, p_el).copy(),
                                pos_all[idx]))
    geo = signal_geometry(geom.nside, pixels, lmax)
    scalar, tensor = scalar_tensor(tau, a_lens=a_lens)
    s_s, s_t = geo.covariances([(scalar.ee, scalar.bb), (tensor.ee, tensor.bb)], True)
    return JointProblem(tuple(groups), s_s, s_t, float(regularization), float(tau))


def problem_from_separation(result, mask: np.ndarray | None = None, tau: float = 0.1,
                            a_lens: float = 1.0) -> JointProblem:
    """The :class:`JointProblem` of an exact :class:`~fgbias.separation.result.SeparationResult`.

    ``mask``: the likelihood's (True = used), default the separation's CMB mask; ``a_lens``:
    lensing amplitude of ``S`` (:func:`build_problem`).
    """
    mk = result.cmb.mask if mask is None else mask
    if mk is None:
        raise FgbiasError("the joint posterior needs a mask (the likelihood's unmasked pixels)")
    # before the grid check: a per-region fit has no single posterior, and its refusal says why
    fitted = result.diagnostics.get("global_params")
    if fitted:
        raise FgbiasError(joint_refusal([fitted["parameter"]]))
    if result.posterior is None or result.unit_data is None:
        raise FgbiasError(NEEDS_GRIDS)
    pixels = np.flatnonzero(np.asarray(mk, dtype=float) > 0.5)
    return build_problem(result.model, result.unit_data, result.posterior, result.geometry, pixels, tau,
                         a_lens=a_lens)


def joint_r_posterior(result, mask: np.ndarray | None = None, tau: float = 0.1, n_iter: int = 200,
                      burn_in: int = 40, chains: int = 2, seed: int = 0, realization: int = 0,
                      a_lens: float = 1.0) -> JointResult:
    """The joint posterior of r for an exact separation (see the module docstring).

    Parameters
    ----------
    result : SeparationResult
        From :func:`fgbias.separation.separate` with ``sampler='exact'`` (its grids, unit data,
        model and geometry; Table 1's priors and flat foreground-amplitude priors).
    mask : ndarray (npix,), optional
        The likelihood's mask; default the separation's CMB mask.
    tau : float
        Optical depth held fixed (on the shipped grid).
    n_iter, burn_in, chains, seed, realization
        Chain settings (see :func:`run_joint`).
    """
    prob = problem_from_separation(result, mask, tau, a_lens)
    return run_joint(prob, n_iter, burn_in, chains, seed, realization)
