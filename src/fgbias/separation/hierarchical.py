"""Index priors learned from the data: empirical Bayes for the Gaussian index prior (issue 9, item 5).

Model
-----
Each unit's free spectral parameters are drawn from one population,
``beta_u,j ~ N(mu_j, s_j^2)`` (truncated to ``mu_j +- 5 s_j``, the default support, and normalized
over it), independently for each free parameter ``j``.  The hyperparameters ``(mu, s)`` are set by
maximizing the marginal likelihood of all the data (type-II maximum likelihood)::

    ln Z(mu, s) = sum_u ln integral N(beta; mu, s) L_u(beta) dbeta

where ``L_u`` is the unit's likelihood with the amplitudes integrated out (under the model's
amplitude prior).  ``ln Z`` is exactly the total ``log_evidence`` that the exact sampler computes
by quadrature for a model whose priors are ``N(mu, s)`` (:mod:`fgbias.separation.exact`, evidence
convention there), so each evaluation is one run of the exact sampler's moments: no new
integration code and the same grid-resolution checks.  The separation is then the usual one
with the learned prior (a plug-in, empirical-Bayes posterior: the uncertainty of ``(mu, s)`` is not
propagated, which is small when there are many units).

Optimization: Nelder-Mead in ``(mu_j, ln s_j)`` from the model's own prior, with ``s_j`` held at or
above ``S_MIN`` (a population of identical indices -- test 1 -- drives ``s`` to 0, where the prior
becomes the fixed-index model; ``S_MIN = 0.005`` is far below any posterior width at Nside 16, so
the products there are those of the fixed-index model to within the grid check).  A candidate whose
priors make two power laws non-identifiable (:func:`fgbias.separation.model.build_model` refuses
it) scores ``-inf``.

Two evaluations of ``ln Z`` (``method``):

* ``'tabulated'`` (default): the exact sampler runs once, under the model's own prior; each
  unit's ``ln L_u`` is its final grid's log posterior less that log prior (the grid spans the
  unit's ``ln p > max - 15`` box, with the resolution checks).  For a candidate ``(mu, s)`` the
  integral is then a Gauss-Legendre product rule (:data:`GL_NODES` per axis) on the intersection
  of the unit's box with the candidate's support, ``ln L_u`` interpolated between grid nodes by
  4-point (cubic) Lagrange interpolation along each axis.  The Gaussian is integrated on its own
  support however narrow (``s`` down to ``S_MIN``), and ``L_u`` on its box however wide: both
  are resolved.  The approximation is that ``L_u`` outside its box is negligible: that region
  holds ``< e^-15`` of the reference posterior, so a candidate gains from it only where its
  density is ``> e^15`` times the reference prior's, far from any optimum.  About 0.1-0.5 s per
  candidate at Nside 16 instead of a full exact run (1.3-5.5 s on one core).  The learned prior
  is then checked by one exact run: ``ln Z`` by both routes is recorded (``log_evidence_learned``
  exact, ``log_evidence_learned_tabulated``), so the approximation error is visible in every
  ``separation.json``.
* ``'exact'``: every candidate is a full run of the exact sampler (the reference of the tests).

Evidence against the fixed prior: ``ln Z(mu_hat, s_hat) - ln Z(model's prior)``, recorded in
``separation.json`` (``diagnostics.index_prior``).  It is a likelihood ratio at fitted
hyperparameters (2 per free parameter), so it favours the learned prior by about one unit per
hyperparameter even when the fixed prior is right; values of tens to thousands are what matter.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import logsumexp

from fgbias.config import SPECTRAL_KEYS, ModelConfig, Prior
from fgbias.errors import ConfigError

#: Smallest learned prior width (see the module docstring).
S_MIN = 0.005
#: Nelder-Mead tolerances: hyperparameters to 1e-3, ln Z to 1e-2.
XATOL, FATOL, MAX_EVALS = 1e-3, 1e-2, 400
#: Gauss-Legendre nodes per axis of the tabulated evaluation, by the number of free parameters.
GL_NODES = {1: 48, 2: 24, 3: 12}
#: The ways of evaluating ln Z(mu, s) (see the module docstring).
METHODS = ("tabulated", "exact")


def _free_paths(model: ModelConfig) -> list[tuple[str, str]]:
    """(component, key) of every free parameter, in model order."""
    out = []
    for name, comp in model.components():
        for key in SPECTRAL_KEYS:
            if isinstance(getattr(comp, key, None), Prior):
                out.append((name, key))
    return out


def with_priors(model: ModelConfig, priors: dict[tuple[str, str], Prior]) -> ModelConfig:
    """``model`` with the priors of the given (component, key) replaced."""
    upd = {}
    for (name, key), p in priors.items():
        comp = upd.get(name, getattr(model, name))
        upd[name] = comp.model_copy(update={key: p})
    return model.model_copy(update={**upd, "index_prior": "fixed"})


def _lagrange_matrix(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    """(U, q, n) 4-point Lagrange interpolation from ``n`` uniform nodes on [lo, hi] to ``x`` (U, q)."""
    u, q = x.shape
    h = (hi - lo) / (n - 1)
    t = (x - lo[:, None]) / h[:, None]
    i0 = np.clip(np.floor(t).astype(int) - 1, 0, n - 4)
    s = t - i0
    w = np.stack([-(s - 1) * (s - 2) * (s - 3) / 6, s * (s - 2) * (s - 3) / 2,
                  -s * (s - 1) * (s - 3) / 2, s * (s - 1) * (s - 2) / 6], axis=-1)  # (U, q, 4)
    out = np.zeros((u, q, n))
    uu, qq = np.meshgrid(np.arange(u), np.arange(q), indexing="ij")
    for k in range(4):
        out[uu, qq, i0 + k] = w[..., k]
    return out


class TabulatedEvidence:
    """Every unit's ``ln L_u`` on its reference grid, and ``ln Z(mu, s)`` from it (method 'tabulated').

    Parameters
    ----------
    sm0 : SeparationModel
        The model of the reference run (its prior is divided out).
    post0 : UnitPosterior
        The exact sampler's result under ``sm0`` (its final grids).
    """

    def __init__(self, sm0, post0) -> None:
        from fgbias.separation import exact as E
        from fgbias.separation import grid as G

        self.dim = sm0.n_dim
        self.q = GL_NODES[self.dim]
        gx, gw = np.polynomial.legendre.leggauss(self.q)
        self._gl = (0.5 * (gx + 1.0), np.log(0.5 * gw))  # on [0, 1], log weights for unit length
        self.groups = []
        for g in post0.grids:
            if g.n < 4:
                raise ConfigError("the tabulated evidence needs grids of at least 4 nodes per axis")
            ll = g.lnp - E._log_prior_grid(sm0, G.axis_nodes(g.lo, g.hi, g.n))
            finite = np.isfinite(ll)
            # a singular A^T N^-1 A has no density: far below the unit's own range, so the
            # interpolation next to it stays finite and carries no weight
            floor = np.min(np.where(finite, ll, np.inf).reshape(ll.shape[0], -1), axis=1) - 200.0
            ll = np.where(finite, ll, floor.reshape((-1,) + (1,) * self.dim))
            self.groups.append((g.lo, g.hi, g.n, ll))

    def ln_z(self, sm) -> float:
        """Total ``ln Z`` under the priors of ``sm`` (same free parameters as the reference); -inf
        when a unit's box and the candidate's support do not overlap."""
        sup, mu, sig = sm.support, sm.prior_mean, sm.prior_sigma
        t, lw1 = self._gl
        total = 0.0
        for lo, hi, n, ll in self.groups:
            a, b = np.maximum(lo, sup[:, 0]), np.minimum(hi, sup[:, 1])
            if np.any(b <= a):
                return -math.inf
            vals = ll
            logw = np.zeros((lo.shape[0],) + (1,) * self.dim)
            for j in range(self.dim):
                x = a[:, j, None] + (b[:, j] - a[:, j])[:, None] * t  # (U, q)
                bt = np.swapaxes(_lagrange_matrix(x, lo[:, j], hi[:, j], n), 1, 2)  # (U, n, q)
                # contract grid axis 1 + j with the interpolation matrix; the new axis goes last
                moved = np.moveaxis(vals, 1 + j, -1)
                if self.dim == 1:
                    vals = np.matmul(moved[:, None, :], bt)[:, 0, :]
                else:  # (U, ..., rows, n) @ (U, 1, ..., n, q): batch over units only
                    vals = np.matmul(moved, bt.reshape((bt.shape[0],) + (1,) * (self.dim - 2) + bt.shape[1:]))
                vals = np.moveaxis(vals, -1, 1 + j)
                shape = [lo.shape[0]] + [1] * self.dim
                shape[1 + j] = self.q
                z = (x - mu[j]) / sig[j]
                logw = logw + (lw1 + np.log(b[:, j] - a[:, j])[:, None] - 0.5 * z * z).reshape(shape)
            lz = logsumexp((vals + logw).reshape(lo.shape[0], -1), axis=1)
            total += float(np.sum(lz))
        return total - sm._log_prior_norm * sum(g[0].shape[0] for g in self.groups)


def learn_index_prior(model: ModelConfig, obs, grid=None, method: str = "tabulated") -> tuple[ModelConfig, dict]:
    """Empirical-Bayes hyperparameters of the index prior, and the model that uses them.

    Parameters
    ----------
    model : ModelConfig
        Its priors are the starting point (and the "fixed" model the evidence is compared with).
    obs : Observation
    grid : GridSettings, optional
    method : {'tabulated', 'exact'}
        How ``ln Z`` of a candidate is evaluated (module docstring).

    Returns
    -------
    model : ModelConfig
        ``model`` with each free parameter's prior ``N(mu_hat, s_hat)`` (support ``+- 5 s_hat``)
        and ``index_prior = 'fixed'``.
    info : dict
        JSON-able: the learned and the original ``(mean, sigma)`` per parameter, ``ln Z`` of both,
        their difference, the number of evaluations.
    """
    from scipy.optimize import minimize

    from fgbias.separation import exact as E
    from fgbias.separation.model import build_model, make_geometry, unit_data

    if method not in METHODS:
        raise ConfigError(f"unknown empirical-Bayes method {method!r}; choose one of {', '.join(METHODS)}")
    base = model.model_copy(update={"index_prior": "fixed"})
    paths = _free_paths(base)
    if not paths:
        raise ConfigError("index_prior = 'empirical_bayes' needs at least one free spectral parameter")
    sm0, o = build_model(base, obs)
    geom = make_geometry(o.nside, base.nside_beta, base.qu_common)
    data = E.UnitData.build(*unit_data(o, geom))
    start = {pth: getattr(getattr(base, pth[0]), pth[1]) for pth in paths}

    def priors_of(x) -> dict:
        return {pth: Prior(mean=float(x[2 * i]), sigma=max(math.exp(float(x[2 * i + 1])), S_MIN))
                for i, pth in enumerate(paths)}

    def evaluator(total_ln_z):
        """ln Z of a hyperparameter vector through ``total_ln_z(sm)``, memoized; -inf where refused."""
        cache: dict = {}

        def ln_z(x) -> float:
            key = tuple(np.round(x, 12))
            if key not in cache:
                try:
                    sm, _ = build_model(with_priors(base, priors_of(x)), obs)
                except ConfigError:  # two power laws not identifiable under these priors
                    cache[key] = -math.inf
                else:
                    lz = total_ln_z(sm)
                    cache[key] = lz if math.isfinite(lz) else -math.inf
            return cache[key]

        return ln_z

    exact_ln_z = evaluator(lambda sm: float(np.sum(E.run_exact(sm, data, grid).log_evidence)))
    x0 = np.array([v for pth in paths for v in (start[pth].mean, math.log(start[pth].sigma))])
    post0 = E.run_exact(sm0, data, grid)
    z_fixed = float(np.sum(post0.log_evidence))
    tab = TabulatedEvidence(sm0, post0) if method == "tabulated" else None
    objective = exact_ln_z if tab is None else evaluator(tab.ln_z)
    res = minimize(lambda x: -objective(x), x0, method="Nelder-Mead",
                   options={"xatol": XATOL, "fatol": FATOL, "maxfev": MAX_EVALS, "initial_simplex": _simplex(x0)})
    learned = priors_of(res.x)
    z_learned = exact_ln_z(res.x)
    extra = {}
    if tab is not None:
        # the approximation, measured on this sky: both routes at the reference and the learned prior
        z_tab_learned, z_tab_fixed = objective(res.x), tab.ln_z(sm0)
        extra = {"log_evidence_learned_tabulated": z_tab_learned, "log_evidence_fixed_tabulated": z_tab_fixed,
                 "tabulated_minus_exact_learned": z_tab_learned - z_learned,
                 "tabulated_minus_exact_fixed": z_tab_fixed - z_fixed}
    info = {
        "method": "empirical Bayes (type-II maximum likelihood of N(mu, s) per free parameter)",
        "parameters": {f"{c}_{k}": {"mean": learned[(c, k)].mean, "sigma": learned[(c, k)].sigma,
                                    "start_mean": start[(c, k)].mean, "start_sigma": start[(c, k)].sigma,
                                    "sigma_at_floor": learned[(c, k)].sigma <= S_MIN * (1 + 1e-9)}
                       for c, k in paths},
        "log_evidence_learned": z_learned, "log_evidence_fixed": z_fixed,
        "log_evidence_learned_minus_fixed": z_learned - z_fixed,
        "n_hyperparameters": 2 * len(paths), "evaluations": int(res.nfev), "converged": bool(res.success),
        "sigma_floor": S_MIN, "evidence_method": method, **extra,
    }
    return with_priors(base, learned), info


def _simplex(x0: np.ndarray) -> np.ndarray:
    """Initial simplex: each mean moved by its prior sigma / 2, each ln s by -1 (towards narrower)."""
    pts = [x0.copy()]
    for i in range(x0.size):
        p = x0.copy()
        p[i] += 0.5 * math.exp(x0[i + 1]) if i % 2 == 0 else -1.0
        pts.append(p)
    return np.array(pts)
