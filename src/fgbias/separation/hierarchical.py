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

Evidence against the fixed prior: ``ln Z(mu_hat, s_hat) - ln Z(model's prior)``, recorded in
``separation.json`` (``diagnostics.index_prior``).  It is a likelihood ratio at fitted
hyperparameters (2 per free parameter), so it favours the learned prior by about one unit per
hyperparameter even when the fixed prior is right; values of tens to thousands are what matter.
"""

from __future__ import annotations

import math

import numpy as np

from fgbias.config import ModelConfig, Prior
from fgbias.errors import ConfigError

#: Smallest learned prior width (see the module docstring).
S_MIN = 0.005
#: Nelder-Mead tolerances: hyperparameters to 1e-3, ln Z to 1e-2.
XATOL, FATOL, MAX_EVALS = 1e-3, 1e-2, 400


def _free_paths(model: ModelConfig) -> list[tuple[str, str]]:
    """(component, key) of every free parameter, in model order."""
    out = []
    for name, comp in model.components():
        for key in ("beta", "curvature", "temperature_k", "nu_peak_ghz"):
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


def learn_index_prior(model: ModelConfig, obs, grid=None) -> tuple[ModelConfig, dict]:
    """Empirical-Bayes hyperparameters of the index prior, and the model that uses them.

    Parameters
    ----------
    model : ModelConfig
        Its priors are the starting point (and the "fixed" model the evidence is compared with).
    obs : Observation
    grid : GridSettings, optional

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

    base = model.model_copy(update={"index_prior": "fixed"})
    paths = _free_paths(base)
    if not paths:
        raise ConfigError("index_prior = 'empirical_bayes' needs at least one free spectral parameter")
    sm0, o = build_model(base, obs)
    geom = make_geometry(o.nside, base.nside_beta, base.qu_common)
    data = E.UnitData.build(*unit_data(o, geom))
    start = {pth: getattr(getattr(base, pth[0]), pth[1]) for pth in paths}
    cache: dict = {}

    def priors_of(x) -> dict:
        return {pth: Prior(mean=float(x[2 * i]), sigma=max(math.exp(float(x[2 * i + 1])), S_MIN))
                for i, pth in enumerate(paths)}

    def ln_z(x) -> float:
        key = tuple(np.round(x, 12))
        if key not in cache:
            try:
                sm, _ = build_model(with_priors(base, priors_of(x)), obs)
            except ConfigError:
                cache[key] = -math.inf
            else:
                lz = float(np.sum(E.run_exact(sm, data, grid).log_evidence))
                cache[key] = lz if math.isfinite(lz) else -math.inf
        return cache[key]

    x0 = np.array([v for pth in paths for v in (start[pth].mean, math.log(start[pth].sigma))])
    z_fixed = float(np.sum(E.run_exact(sm0, data, grid).log_evidence))
    res = minimize(lambda x: -ln_z(x), x0, method="Nelder-Mead",
                   options={"xatol": XATOL, "fatol": FATOL, "maxfev": MAX_EVALS, "initial_simplex": _simplex(x0)})
    learned = priors_of(res.x)
    z_learned = ln_z(res.x)
    info = {
        "method": "empirical Bayes (type-II maximum likelihood of N(mu, s) per free parameter)",
        "parameters": {f"{c}_{k}": {"mean": learned[(c, k)].mean, "sigma": learned[(c, k)].sigma,
                                    "start_mean": start[(c, k)].mean, "start_sigma": start[(c, k)].sigma,
                                    "sigma_at_floor": learned[(c, k)].sigma <= S_MIN * (1 + 1e-9)}
                       for c, k in paths},
        "log_evidence_learned": z_learned, "log_evidence_fixed": z_fixed,
        "log_evidence_learned_minus_fixed": z_learned - z_fixed,
        "n_hyperparameters": 2 * len(paths), "evaluations": len(cache), "converged": bool(res.success),
        "sigma_floor": S_MIN,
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
