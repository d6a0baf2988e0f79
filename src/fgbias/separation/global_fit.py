"""Spectral parameters shared by the whole sky, fitted by their marginal posterior (issue 22, item 3).

Model
-----
A parameter named in ``ModelConfig.global_params`` (``dust_temperature_k``,
``synchrotron_curvature``) takes one value ``theta`` for every unit, with the Gaussian prior the
model gives it (truncated to its support and normalized there); every other parameter stays per
unit.  The units are independent given ``theta``, so its marginal posterior is::

    ln p(theta | d) = ln p(theta) + sum_u ln Z_u(theta) + const,

where ``Z_u(theta)`` is unit ``u``'s evidence with ``theta`` fixed: the exact sampler's quadrature
(:mod:`fgbias.separation.exact`), so each evaluation is one exact run and carries its grid checks.
This is what the paper's section 5.2 asks for when it proposes fitting the dust temperature or a
synchrotron curvature: with thousands of units the data fix ``theta`` far better than any one
pixel could (a per-pixel T_d or curvature beside the index is a ridge the tensor grid cannot
resolve: docs/choices.md).

Estimate: ``theta_hat`` maximizes ``ln p(theta | d)``: a scan of :data:`N_SCAN` points over the
support brackets the highest maximum, then bounded Brent refines it to :data:`XATOL` of the prior
width (:func:`maximize_1d`); its width ``sigma_theta`` comes from a parabola through
``theta_hat +- h`` with ``h`` first 1% of the prior width, then the parabola's own sigma (a second,
scale-matched pass), and both widths are recorded.  The separation is the usual one at
``theta_hat``: a plug-in (empirical-Bayes) posterior whose neglected spread of ``theta`` is recorded
beside it (``sigma_theta``; it is small against each unit's own uncertainty when the data constrain
``theta`` much better than a pixel does, which the record lets the user check).

Evidence of the model (for model comparison against a model without the global parameter, same
amplitudes and amplitude prior): the Laplace approximation of the integral over ``theta``::

    ln Z = sum_u ln Z_u(theta_hat) + ln p(theta_hat) + 0.5 ln(2 pi sigma_theta^2),

the offset beyond the per-unit sum being ``log_evidence_offset`` in ``separation.json`` (the
per-unit ``log_evidence.fits`` are those at ``theta_hat``).  The Laplace check evaluates
``ln p(theta | d)`` at ``theta_hat +- 2 sigma_theta``, where a Gaussian gives -2; the deviation is
recorded, and a posterior that is not near Gaussian there (deviation > :data:`LAPLACE_TOL`) or a
maximum on the support's edge ends the run with one line (a plug-in there would be silently wrong).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar

from fgbias.config import ModelConfig, Prior
from fgbias.errors import ConfigError, NumericalError

#: Brent's tolerance on theta, in units of the prior's sigma.
XATOL = 1e-4
#: Points of the scan over the prior's support that brackets the maximum before Brent.
N_SCAN = 11
#: Largest |ln p(theta_hat +- 2 sigma) - ln p(theta_hat) + 2| accepted (a Gaussian gives 0).
LAPLACE_TOL = 0.5
def maximize_1d(f, lo: float, hi: float, xatol: float, n_scan: int = N_SCAN) -> float:
    """The maximum of ``f`` on ``[lo, hi]``: the best of ``n_scan`` evenly spaced points, then
    bounded Brent between that point's neighbours (to ``xatol``).

    Brent alone converges to whichever local maximum its first golden-section points fall
    towards: on one Planck sky of test C it returned a curvature of +0.80 while the marginal
    posterior's maximum is near -0.5 (docs/future_study.md), so the scan comes first.  Points
    where ``f`` is not finite (unresolvable) count as far from the maximum.
    """
    xs = np.linspace(lo, hi, n_scan)
    fs = np.array([f(float(x)) for x in xs])
    if not np.any(np.isfinite(fs)):
        return float(xs[n_scan // 2])
    i = int(np.argmax(np.where(np.isfinite(fs), fs, -np.inf)))
    a, b = float(xs[max(i - 1, 0)]), float(xs[min(i + 1, n_scan - 1)])

    def objective(t: float) -> float:
        v = f(t)
        # a large finite value keeps Brent's arithmetic finite at an unresolvable point
        return -v if math.isfinite(v) else 1e300

    res = minimize_scalar(objective, bounds=(a, b), method="bounded", options={"xatol": xatol, "maxiter": 200})
    # Brent returns an interior point; the scan's own best stands if it is higher (a maximum on an edge)
    return float(res.x) if -res.fun >= fs[i] else float(xs[i])


def with_value(model: ModelConfig, path: tuple[str, str], value: float) -> ModelConfig:
    """``model`` with the parameter at ``path`` fixed to ``value`` and no global parameters left."""
    comp = getattr(model, path[0]).model_copy(update={path[1]: float(value)})
    return model.model_copy(update={path[0]: comp, "global_params": []})


def fit_global_params(model: ModelConfig, obs, grid=None) -> tuple[ModelConfig, dict]:
    """The global parameter's marginal posterior maximum, and the model fixed there.

    Parameters
    ----------
    model : ModelConfig
        With exactly one name in ``global_params`` (module docstring).
    obs : Observation
    grid : GridSettings, optional

    Returns
    -------
    model : ModelConfig
        ``model`` with the global parameter fixed to ``theta_hat`` (its unit as in the model).
    info : dict
        JSON-able: ``theta_hat``, ``sigma_theta`` (both passes), the prior, ``log_evidence_offset``
        (Laplace), the Laplace check, the number of exact runs.

    Raises
    ------
    ConfigError
        More than one global parameter, or one that is not free.
    NumericalError
        The maximum is on the prior's edge, or the posterior of theta is not near Gaussian.
    """
    from fgbias.separation import exact as E
    from fgbias.separation.model import build_model, make_geometry, unit_data

    if len(model.global_params) != 1:
        raise ConfigError(f"one global parameter is supported, got {len(model.global_params)}: "
                          f"{', '.join(model.global_params)}")
    name = model.global_params[0]
    try:
        path = model.global_path(name)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    prior: Prior = getattr(getattr(model, path[0]), path[1])
    lo, hi = prior.support
    # the prior's normalization over its support, as the unit priors are normalized
    from scipy.special import ndtr

    log_norm = math.log(prior.sigma * math.sqrt(2 * math.pi)) + math.log(
        ndtr((hi - prior.mean) / prior.sigma) - ndtr((lo - prior.mean) / prior.sigma))

    def log_prior(theta: float) -> float:
        return -0.5 * ((theta - prior.mean) / prior.sigma) ** 2 - log_norm

    base = with_value(model, path, prior.mean)
    _, o = build_model(base, obs)
    geom = make_geometry(o.nside, base.nside_beta, base.qu_common)
    data = E.UnitData.build(*unit_data(o, geom))
    cache: dict[float, float] = {}
    failed_evals = []

    def log_post(theta: float) -> float:
        key = round(float(theta), 12)
        if key not in cache:
            sm, _ = build_model(with_value(model, path, theta), obs)
            post = E.run_exact(sm, data, grid, strict=False)
            if post.failed:
                failed_evals.append(key)
                cache[key] = -math.inf
            else:
                cache[key] = float(np.sum(post.log_evidence)) + log_prior(theta)
        return cache[key]

    t_hat = maximize_1d(log_post, lo, hi, XATOL * prior.sigma)
    f0 = log_post(t_hat)
    edge = 1e-3 * prior.sigma
    if not math.isfinite(f0) or t_hat - lo < edge or hi - t_hat < edge:
        raise NumericalError(f"global {name}: the marginal posterior peaks at {t_hat:.6g}, on the prior's edge "
                             f"[{lo:g}, {hi:g}] (or nowhere resolvable); widen the prior or fix the parameter")

    def parabola_sigma(h: float) -> float:
        # -d2 ln p / dtheta2 by central differences, kept inside the support
        h = min(h, 0.5 * (t_hat - lo), 0.5 * (hi - t_hat))
        curv = -(log_post(t_hat + h) - 2 * f0 + log_post(t_hat - h)) / (h * h)
        if not (math.isfinite(curv) and curv > 0):
            raise NumericalError(f"global {name}: the marginal posterior is not peaked at {t_hat:.6g} "
                                 f"(curvature {curv:g} over a step {h:g}); the grid or the prior is at fault")
        return 1.0 / math.sqrt(curv)

    s1 = parabola_sigma(0.01 * prior.sigma)
    s2 = parabola_sigma(s1)
    dev = [log_post(t_hat + k * 2 * s2) - f0 + 2.0 for k in (-1, 1)
           if lo <= t_hat + k * 2 * s2 <= hi]
    worst = max((abs(d) for d in dev), default=0.0)
    if worst > LAPLACE_TOL:
        raise NumericalError(f"global {name}: its marginal posterior is not Gaussian at 2 sigma "
                             f"(ln p off the parabola by {worst:.2f}, tolerance {LAPLACE_TOL}); "
                             f"a plug-in at {t_hat:.6g} would misstate the fit")
    offset = log_prior(t_hat) + 0.5 * math.log(2 * math.pi * s2 * s2)
    info = {
        "method": "marginal posterior maximum of one sky-wide parameter (plug-in; Laplace evidence)",
        "parameter": name, "theta_hat": t_hat, "sigma_theta": s2, "sigma_theta_first_pass": s1,
        "prior": {"mean": prior.mean, "sigma": prior.sigma, "bounds": [lo, hi]},
        "log_posterior_at_prior_mean": log_post(prior.mean),
        "log_posterior_max": f0, "log_evidence_offset": offset,
        "laplace_check_2sigma": dev, "laplace_tol": LAPLACE_TOL,
        "exact_runs": len(cache), "unresolved_evaluations": failed_evals,
    }
    return with_value(model, path, t_hat), info
