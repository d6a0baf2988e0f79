"""The Gibbs sampler: the Commander recipe, for comparison with (and a check of) the exact one.

Each iteration of each chain, for all units at once:

1. ``a | beta, d``: every element's amplitudes from their Gaussian conditional
   ``N(M^-1 b, M^-1)`` (:mod:`fgbias.separation.linalg`);
2. ``beta_j | a, beta_-j, d`` for each free parameter in turn: the conditional
   ``ln p = ln prior(beta_j) - chi2(a, beta) / 2`` summed over the unit's elements (plus, for a
   non-flat amplitude prior, its ``(1 - c)/2 sum_e ln|M_e(beta)|``:
   :mod:`fgbias.separation.amplitude_prior`), which needs
   only two C-vectors per unit (``chi2 = -2 alpha . u + alpha^2 . v + const`` with ``alpha`` the
   column of the parameter's component), is tabulated on an adaptive 1-D grid (17 nodes on the
   prior support, then 33 nodes on the ``ln p > max - 15`` box, refined while it shrinks or grows,
   at most 10 levels: :mod:`fgbias.separation.grid`; then 65, 129 or 257 nodes on that box where
   the moments from every other node differ by more than 1e-3) and sampled by exact inversion
   of its log-linear interpolant.

Chains start from independent draws of the spectral parameters from their prior truncated to
+-1 sigma (``INIT_WIDTH``): dispersed, since the prior is wider than the posterior wherever the
data constrain the parameters, as the R-hat diagnostic assumes.  Not from the whole prior: a
start 4 sigma out (the dust index at -0.7, say) puts the chain on the amplitude-index
degeneracy ridge, where the CMB and foreground amplitudes grow large and cancel and every
conditional is so narrow that the chain needs far more than any practical burn-in to return
(observed: a chain stuck for 2500 iterations at a point whose marginal log posterior is 770
below the mode).  The first ``burn_in`` iterations of every chain are discarded (default
``n_samples // 4``).  Diagnostics per parameter (each beta of each unit, each CMB pixel and
Stokes parameter): rank-normalized split R-hat and bulk effective sample size, from arviz.  In
low signal-to-noise pixels, where the degeneracy makes the chain move slowly, the ESS is low
and, for chains of a few thousand iterations, itself an overestimate.

A recorded sample is the state after step 1: the amplitudes just drawn and the spectral
parameters they were drawn at (a valid state of the joint chain), with its ``chi2(a, beta)``.
Random numbers: chain ``c`` uses ``fgbias.seeds.stream(seed, "gibbs", 0, c)``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

from fgbias.separation import grid as G
from fgbias.separation import linalg
from fgbias.separation.amplitude_prior import gibbs_log_density
from fgbias.separation.exact import UnitData
from fgbias.separation.model import SeparationModel
from fgbias.seeds import stream

#: 1-D grid of the conditionals: nodes on the prior support, nodes per refined box.
N_COARSE_1D, N_FINE_1D = 17, 33
DELTA_1D, SHRINK_1D, MAX_LEVELS_1D = 15.0, 0.6, 10
#: Resolution check of the conditionals (see :func:`sample_conditional_1d`).
CHECK_TOL_1D = 1e-3
#: Chains start from the prior truncated to +- INIT_WIDTH sigma (see the module docstring).
INIT_WIDTH = 1.0


@dataclass
class GibbsChains:
    """Recorded states: ``theta`` (chains, draws, U, D), ``cmb`` (chains, draws, U, P) uK_CMB,
    ``chi2`` (chains, draws, U); float32 to bound memory (4 chains x 1000 draws x 6144 units)."""

    theta: np.ndarray
    cmb: np.ndarray
    chi2: np.ndarray
    burn_in: int
    wall_s: float
    iterations_per_s: float


def truncated_prior_draw(sm: SeparationModel, n: int, rng: np.random.Generator, width: float = INIT_WIDTH) -> np.ndarray:
    """(n, D) draws from the priors truncated to +-``width`` sigma and their bounds."""
    dim = sm.n_dim
    out = np.empty((n, dim))
    lo, hi = sm.support.T
    lo = np.maximum(lo, sm.prior_mean - width * sm.prior_sigma)
    hi = np.minimum(hi, sm.prior_mean + width * sm.prior_sigma)
    for j in range(dim):
        x = rng.normal(sm.prior_mean[j], sm.prior_sigma[j], n)
        bad = (x < lo[j]) | (x > hi[j])
        while bad.any():
            x[bad] = rng.normal(sm.prior_mean[j], sm.prior_sigma[j], int(bad.sum()))
            bad = (x < lo[j]) | (x > hi[j])
        out[:, j] = x
    return out


def _moments_1d(x: np.ndarray, lnp: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Trapezoid mean and variance of the density exp(lnp) on equally spaced rows ``x``."""
    x, lnp = x[:, ::stride], lnp[:, ::stride]
    p, _ = G.normalized_weights(lnp, np.log(G.trapezoid_1d(x.shape[1]))[None, :])
    m = np.einsum("un,un->u", p, x)
    v = np.einsum("un,un->u", p, (x - m[:, None]) ** 2)
    return m, v


def sample_conditional_1d(logp, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw per unit from a 1-D density on an adaptive grid.

    Locating: a grid on the support, then boxes refined while they shrink or grow
    (:func:`fgbias.separation.grid.threshold_box`).  Resolution check: where the mean or the
    variance computed from every other node differs by more than ``CHECK_TOL_1D`` (in sigma /
    relative), the density is evaluated again on ``2 n - 1`` nodes, up to three times.

    Parameters
    ----------
    logp : callable (idx, x) -> ndarray
        Log density of units ``idx`` at nodes ``x`` (len(idx), n).
    lo, hi : ndarray (U,)
    """
    u = lo.shape[0]
    support = np.array([[lo.min(), hi.max()]])
    all_idx = np.arange(u)
    t = np.linspace(0.0, 1.0, N_COARSE_1D)
    x = lo[:, None] + (hi - lo)[:, None] * t
    lnp = logp(all_idx, x)
    lo2, hi2 = lo[:, None].copy(), hi[:, None].copy()
    tf = np.linspace(0.0, 1.0, N_FINE_1D)
    for level in range(1, MAX_LEVELS_1D + 1):
        nlo, nhi, grew = G.threshold_box(lnp, lo2, hi2, DELTA_1D, support)
        if level == 1:
            need = np.ones(u, dtype=bool)
        else:
            need = grew | ((nhi - nlo)[:, 0] < SHRINK_1D * (hi2 - lo2)[:, 0])
        if not need.any():
            break
        idx = all_idx[need]
        xn = nlo[need] + (nhi - nlo)[need] * tf
        ln = logp(idx, xn)
        if level == 1:
            x, lnp = xn, ln
        else:
            x[need], lnp[need] = xn, ln
        lo2[need], hi2[need] = nlo[need], nhi[need]
    m, v = _moments_1d(x, lnp)
    mh, vh = _moments_1d(x, lnp, 2)
    bad = np.flatnonzero((np.abs(m - mh) > CHECK_TOL_1D * np.sqrt(v)) | (np.abs(v - vh) > CHECK_TOL_1D * v))
    out = np.empty(u)
    good = np.ones(u, dtype=bool)
    good[bad] = False
    out[good] = G.sample_loglinear(x[good], lnp[good], rng)
    n = N_FINE_1D
    for dbl in range(3):
        if bad.size == 0:
            break
        n = 2 * n - 1
        xb = lo2[bad] + (hi2 - lo2)[bad] * np.linspace(0.0, 1.0, n)
        lb = logp(bad, xb)
        mb, vb = _moments_1d(xb, lb)
        still = (np.abs(mb - m[bad]) > CHECK_TOL_1D * np.sqrt(vb)) | (np.abs(vb - v[bad]) > CHECK_TOL_1D * vb)
        if dbl == 2:
            still[:] = False
        done = ~still
        out[bad[done]] = G.sample_loglinear(xb[done], lb[done], rng)
        m[bad], v[bad] = mb, vb
        bad = bad[still]
    return out


class _Sampler:
    """Per-unit data in both layouts and the moves of one chain."""

    def __init__(self, sm: SeparationModel, d: np.ndarray, w: np.ndarray):
        self.sm = sm
        self.d, self.w = d, w  # (U, P, C), (U, Pw, C)
        self.data = UnitData.build(d, w)
        self.comp_index = {c.name: i for i, c in enumerate(sm.components)}  # solver order
        self.param_comp = [self.comp_index[p.component] for p in sm.free]
        sup = sm.support
        self.lo, self.hi = sup[:, 0], sup[:, 1]

    def draw_amplitudes(self, theta: np.ndarray, rng: np.random.Generator):
        """Amplitudes (K arrays (U, P), solver order) | theta, the columns used, and chi2 (U,)."""
        cols = self.sm.columns(self.sm.split(theta[:, None, :]))
        dt = self.data
        cond = linalg.Conditional(cols, dt.wT, dt.wdT, dt.dwd, dt.sum_ln_w, rank=1)
        u, p_el = theta.shape[0], self.d.shape[1]
        z = [rng.standard_normal((u, 1, p_el)) for _ in range(self.sm.n_amp)]
        a = cond.draw(z)
        zz = sum(zi * zi for zi in z)
        chi2 = (cond.chi2_min() + zz).sum(axis=-1)[:, 0]
        return [ai[:, 0, :] for ai in a], chi2

    def amplitude_prior_term(self, idx: np.ndarray, th: list) -> np.ndarray | float:
        """The amplitude prior's ``(1 - c)/2 sum_e ln|M_e(beta)|`` at the nodes ``th`` (0 when flat)."""
        prior = self.sm.amplitude_prior
        if prior.volume_power == 1.0:
            return 0.0
        ld = linalg.log_det_normal(self.sm.columns(th), self.data.wT[idx], rank=1)  # (n_idx, n, Pw)
        return gibbs_log_density(prior, ld, self.d.shape[1])

    def update_beta(self, theta: np.ndarray, amps: list, rng: np.random.Generator) -> np.ndarray:
        """One sweep over the free parameters, each from its conditional given a and the rest."""
        sm = self.sm
        theta = theta.copy()
        for j in range(sm.n_dim):
            kc = self.param_comp[j]
            comp = sm.components[kc]
            cols = [np.broadcast_to(c, (theta.shape[0], c.shape[-1])) if c.ndim == 1 else c[:, 0, :]
                    for c in sm.columns(sm.split(theta[:, None, :]))]
            # residual of the data without the component that parameter j scales
            r0 = self.d.copy()
            for k, (a, col) in enumerate(zip(amps, cols)):
                if k != kc:
                    r0 -= a[:, :, None] * col[:, None, :]
            ak = amps[kc]  # (U, P)
            wb = np.broadcast_to(self.w, self.d.shape)
            uvec = np.einsum("upc,upc,up->uc", wb, r0, ak)
            vvec = np.einsum("upc,up->uc", wb, ak * ak)
            others = theta

            def logp(idx, x, j=j, comp=comp, uvec=uvec, vvec=vvec, others=others):
                th = [others[idx, i][:, None] for i in range(sm.n_dim)]
                th[j] = x
                col = sm.column(comp, th)  # (n_idx, n, C)
                chi2 = -2.0 * np.einsum("unc,uc->un", col, uvec[idx]) + np.einsum("unc,uc->un", col * col, vvec[idx])
                return sm.log_prior_1d(j, x) - 0.5 * chi2 + self.amplitude_prior_term(idx, th)

            lo = np.full(theta.shape[0], self.lo[j])
            hi = np.full(theta.shape[0], self.hi[j])
            theta[:, j] = sample_conditional_1d(logp, lo, hi, rng)
        return theta


def run_gibbs(sm: SeparationModel, d: np.ndarray, w: np.ndarray, n_samples: int, seed: int,
              n_chains: int = 4, burn_in: int | None = None, progress: bool = False) -> GibbsChains:
    """Run ``n_chains`` Gibbs chains of ``burn_in + n_samples`` iterations over all units."""
    burn = n_samples // 4 if burn_in is None else int(burn_in)
    u, p_el = d.shape[0], d.shape[1]
    dim = sm.n_dim
    smp = _Sampler(sm, d, w)
    theta_s = np.empty((n_chains, n_samples, u, dim), dtype=np.float32)
    cmb_s = np.empty((n_chains, n_samples, u, p_el), dtype=np.float32)
    chi2_s = np.empty((n_chains, n_samples, u), dtype=np.float32)
    total = n_chains * (burn + n_samples)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="gibbs", unit="it")
    t0 = time.perf_counter()
    for c in range(n_chains):
        rng = stream(seed, "gibbs", 0, c)
        theta = truncated_prior_draw(sm, u, rng)
        for it in range(burn + n_samples):
            amps, chi2 = smp.draw_amplitudes(theta, rng)
            if it >= burn:
                i = it - burn
                theta_s[c, i] = theta
                cmb_s[c, i] = amps[-1]
                chi2_s[c, i] = chi2
            if dim:
                theta = smp.update_beta(theta, amps, rng)
            if bar is not None:
                bar.update(1)
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    return GibbsChains(theta_s, cmb_s, chi2_s, burn, wall, total / wall if wall > 0 else float("inf"))


def diagnostics(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank-normalized split R-hat and bulk ESS (arviz) of ``x`` (chains, draws, ...) per element."""
    with warnings.catch_warnings():
        # arviz announces its refactor with a FutureWarning at import: noise on the user's stderr
        warnings.simplefilter("ignore", FutureWarning)
        import arviz as az

    shape = x.shape[2:]
    flat = np.asarray(x, dtype=np.float64).reshape(x.shape[0], x.shape[1], -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = az.convert_to_dataset({"x": flat})
        ess = np.asarray(az.ess(ds, method="bulk")["x"]).reshape(shape)
        rhat = np.asarray(az.rhat(ds, method="rank")["x"]).reshape(shape) if x.shape[0] > 1 else np.full(shape, np.nan)
    return rhat, ess
