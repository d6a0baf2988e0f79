"""Spectral parameters shared by the whole sky or by regions, fitted by their marginal posterior (issue 22).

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

Regions (``ModelConfig.global_nside``).  The parameter may instead take one value per region,
a HEALPix pixel at ``global_nside`` (1: 12 regions, 2: 48), as Fuskeland et al. (2023) fit T_d on
patches.  Regions hold whole parameter patches (``global_nside <= nside_beta``), so they are
independent given their values and each is fitted exactly as above from its own units only:
``ln p(theta_k | d) = ln p(theta_k) + sum_{u in k} ln Z_u(theta_k)``.  The separation then runs
each region with its own value (:func:`fgbias.separation.exact.merge_posteriors` joins them), the
evidence offset is the sum of the regions' offsets, and an edge or an undecayed posterior names
its region.  The cost is that of one sky-wide fit (the same unit evaluations, split).

Estimate: ``theta_hat`` maximizes ``ln p(theta | d)``: a scan of :data:`N_SCAN` points over the
support brackets the highest maximum, then bounded Brent refines it to :data:`XATOL` of the prior
width (:func:`maximize_1d`); its width ``sigma_theta`` comes from a parabola through
``theta_hat +- h`` with ``h`` first 1% of the prior width, then the parabola's own sigma (a second,
scale-matched pass), and both widths are recorded.  The separation is the usual one at
``theta_hat``: its map and index maps are those of the plug-in (empirical-Bayes) posterior.  The
spread of ``theta`` is not neglected in the CMB's covariance: to first order it moves the map of
every unit of the region together, ``delta a_u = (dE[a_cmb,u | d, theta]/dtheta) delta theta``
with ``delta theta ~ N(0, sigma_theta^2)``, a rank-one term ``v v^T`` per region with
``v = sigma_theta dE[a_cmb | d, theta]/dtheta``, zero outside the region.  ``v`` is the central
difference of the CMB posterior means at ``theta_hat +- sigma_theta`` (quadrature nodes already
evaluated; a secant across the 1-sigma range, so the curvature of the map in theta within it is
included), and every hand-off's covariance carries it as a mode
(:class:`fgbias.products.CMBCovariance`).  The same term is right for the frequentist hand-offs:
the noise moves ``theta_hat`` by ``sigma_theta`` to first order (asymptotically the posterior
width is the estimator's scatter), and the map with it.  What a mode cannot hold: the
dependence of each unit's own covariance on ``theta`` (second order).

Evidence of the model (for model comparison against a model without the global parameter, same
amplitudes and amplitude prior): the integral over ``theta``::

    ln Z = sum_u ln Z_u(theta_hat) + ln p(theta_hat) + ln int exp(ln p(theta | d) - ln p(theta_hat | d)) dtheta,

the offset beyond the per-unit sum being ``log_evidence_offset`` in ``separation.json`` (the
per-unit ``log_evidence.fits`` are those at ``theta_hat``).  The integral is a trapezoid rule on
``theta_hat + k sigma_theta``, ``|k| <= QUAD_HALF`` (clipped to the support): spectrally accurate
for a smooth peak, where the Laplace value ``0.5 ln(2 pi sigma_theta^2)`` is not for a skewed one
(T_d in a region of faint dust: ln p off the parabola by 0.53 at 2 sigma in one Nside-2 region
of V's sky).  The Laplace value and ``ln p`` at ``theta_hat +- 2 sigma_theta`` (a Gaussian: -2)
are recorded beside it.  The nodes extend beyond 6 sigma, one sigma at a time, until ``ln p`` has
fallen by :data:`QUAD_DECAY` (a long tail, as T_d has toward warm values) or reach the support's
bound.  A maximum on the support's edge, or a posterior still undecayed at :data:`QUAD_MAX` sigma
(its width misstated), ends the run with one line naming the parameter (and region).  Cost: 11
scan points, about 12 Brent steps, 4 for the width and 10 or more for the quadrature, each one
exact run over the units concerned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from fgbias.config import ModelConfig, Prior
from fgbias.errors import ConfigError, NumericalError

#: Brent's tolerance on theta, in units of the prior's sigma.
XATOL = 1e-4
#: Points of the scan over the prior's support that brackets the maximum before Brent.
N_SCAN = 11
#: The evidence quadrature's nodes: theta_hat + k sigma_theta for |k| <= QUAD_HALF.
QUAD_HALF = 6
#: The quadrature extends until ln p is this far below the maximum (a Gaussian: 18 at 6 sigma).
QUAD_DECAY = 12.0
#: ... but no further than this many sigma_theta (a width that far off is an error).
QUAD_MAX = 30


@dataclass(frozen=True)
class GlobalRegion:
    """One region's fit: its units, the model fixed at its ``theta_hat``, and its CMB mode.

    Attributes
    ----------
    units : ndarray of int
        Indices of its units in the separation's unit order
        (:func:`fgbias.separation.model.make_geometry`).
    model : ModelConfig
        The model with the global parameter fixed to the region's ``theta_hat``.
    mode : ndarray, shape (len(units), P)
        ``sigma_theta dE[a_cmb | d, theta]/dtheta`` at ``theta_hat`` per unit element, uK_CMB
        (module docstring): the CMB error that the region's uncertainty in theta adds.
    """

    units: np.ndarray
    model: ModelConfig
    mode: np.ndarray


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


def region_of_units(geom, nside_region: int | None) -> np.ndarray:
    """Region index (RING at ``nside_region``) of every unit of ``geom``; all 0 without regions.

    Regions are HEALPix pixels at ``nside_region``; a unit's patch (at ``geom.nside_beta``) lies
    in exactly one of them because ``nside_region <= nside_beta`` (NESTED parents).
    """
    if nside_region is None:
        return np.zeros(geom.n_units, dtype=np.int64)
    import healpy as hp

    if nside_region > geom.nside_beta:
        raise ConfigError(f"global_nside {nside_region} is above the parameters' Nside {geom.nside_beta} "
                          f"(nside_beta, else the map Nside): a region must hold whole patches")
    k2 = (geom.nside_beta // nside_region) ** 2
    parent = hp.ring2nest(geom.nside_beta, geom.unit_patch) // k2
    return hp.nest2ring(nside_region, parent).astype(np.int64)


def _fit_one(model: ModelConfig, obs, data, grid, path: tuple[str, str], label: str) -> tuple[float, np.ndarray, dict]:
    """Maximum, CMB mode (U, P; uK_CMB), width and evidence integral of ``ln p(theta) + sum_u ln Z_u(theta)``
    over the units of ``data``."""
    from fgbias.separation import exact as E
    from fgbias.separation.model import build_model

    name = model.global_params[0]
    prior: Prior = getattr(getattr(model, path[0]), path[1])
    lo, hi = prior.support
    # the prior's normalization over its support, as the unit priors are normalized
    from fgbias.separation.model import log_truncated_normal_norm

    log_norm = float(log_truncated_normal_norm(prior.mean, prior.sigma, lo, hi))

    def log_prior(theta: float) -> float:
        return -0.5 * ((theta - prior.mean) / prior.sigma) ** 2 - log_norm

    cache: dict[float, float] = {}
    cmb_means: dict[float, np.ndarray] = {}  # E[a_cmb | d, theta] per unit (U, P), uK_CMB
    failed_evals = []

    def key_of(theta: float) -> float:
        # evaluations are cached at theta rounded to 12 decimals (the same node, however computed)
        return round(float(theta), 12)

    def log_post(theta: float) -> float:
        key = key_of(theta)
        if key not in cache:
            sm, _ = build_model(with_value(model, path, theta), obs)
            post = E.run_exact(sm, data, grid, strict=False)
            if post.failed:
                failed_evals.append(key)
                cache[key] = -math.inf
            else:
                cache[key] = float(np.sum(post.log_evidence)) + log_prior(theta)
                cmb_means[key] = post.cmb_mean
        return cache[key]

    t_hat = maximize_1d(log_post, lo, hi, XATOL * prior.sigma)
    f0 = log_post(t_hat)
    edge = 1e-3 * prior.sigma
    if not math.isfinite(f0) or t_hat - lo < edge or hi - t_hat < edge:
        raise NumericalError(f"global {name}{label}: the marginal posterior peaks at {t_hat:.6g}, on the prior's edge "
                             f"[{lo:g}, {hi:g}] (or nowhere resolvable); widen the prior or fix the parameter")

    def parabola_sigma(h: float) -> float:
        # -d2 ln p / dtheta2 by central differences, kept inside the support
        h = min(h, 0.5 * (t_hat - lo), 0.5 * (hi - t_hat))
        curv = -(log_post(t_hat + h) - 2 * f0 + log_post(t_hat - h)) / (h * h)
        if not (math.isfinite(curv) and curv > 0):
            raise NumericalError(f"global {name}{label}: the marginal posterior is not peaked at {t_hat:.6g} "
                                 f"(curvature {curv:g} over a step {h:g}); the grid or the prior is at fault")
        return 1.0 / math.sqrt(curv)

    s1 = parabola_sigma(0.01 * prior.sigma)
    s2 = parabola_sigma(s1)
    # the evidence integral over theta by the trapezoid rule on theta_hat + k sigma_theta, |k| >=
    # QUAD_HALF and extended on each side until ln p has fallen by QUAD_DECAY (a skewed T_d
    # posterior has a long warm tail: ln p -9.9 at +6 sigma in one Nside-2 region of V's sky), or
    # to the support's bound, where the truncated prior ends; spectrally accurate for a smooth
    # peak (a Gaussian's error at unit step is ~exp(-2 pi^2))
    ks = list(range(-QUAD_HALF, QUAD_HALF + 1))
    for sign in (-1, 1):
        k = sign * QUAD_HALF
        while lo < t_hat + k * s2 < hi and log_post(t_hat + k * s2) - f0 >= -QUAD_DECAY:
            if abs(k) >= QUAD_MAX:
                raise NumericalError(f"global {name}{label}: its marginal posterior has not decayed "
                                     f"{QUAD_MAX} sigma from its maximum {t_hat:.6g}; the width {s2:.3g} "
                                     f"from the curvature misstates it")
            k += sign
            ks.append(k)
    nodes = np.unique(np.clip(t_hat + s2 * np.array(ks, dtype=float), lo, hi))
    lp = np.array([log_post(float(x)) for x in nodes])
    if not np.all(np.isfinite(lp)):
        bad = ", ".join(f"{x:.6g}" for x in nodes[~np.isfinite(lp)])
        raise NumericalError(f"global {name}{label}: units unresolved at the evidence quadrature's nodes {bad}; "
                             f"the integral over it would be wrong")
    # the CMB mode of theta's uncertainty (module docstring): sigma_theta dE[a_cmb | d, theta]/dtheta
    # by central differences at +-sigma_theta (nodes already evaluated), kept inside the support
    h = min(s2, 0.5 * (t_hat - lo), 0.5 * (hi - t_hat))
    ends = []
    for t in (t_hat + h, t_hat - h):
        log_post(t)  # already evaluated unless h was shortened by the support
        ends.append(cmb_means.get(key_of(t)))
    if any(e is None for e in ends):
        raise NumericalError(f"global {name}{label}: units unresolved at {t_hat:.6g} +- {h:.3g}, where the CMB's "
                             f"dependence on it is measured")
    mode = (ends[0] - ends[1]) * (s2 / (2.0 * h))
    w = np.exp(lp - f0)
    ln_int = math.log(float(np.sum(0.5 * (w[1:] + w[:-1]) * np.diff(nodes))))
    dev = [log_post(t_hat + k * 2 * s2) - f0 + 2.0 for k in (-1, 1)
           if lo <= t_hat + k * 2 * s2 <= hi]
    laplace = log_prior(t_hat) + 0.5 * math.log(2 * math.pi * s2 * s2)
    return t_hat, mode, {
        "theta_hat": t_hat, "sigma_theta": s2, "sigma_theta_first_pass": s1,
        "log_posterior_at_prior_mean": log_post(prior.mean),
        "log_posterior_max": f0, "log_evidence_offset": log_prior(t_hat) + ln_int,
        "log_evidence_offset_laplace": laplace, "quadrature_nodes": int(nodes.size),
        "laplace_check_2sigma": dev, "exact_runs": len(cache), "unresolved_evaluations": failed_evals,
        "cmb_mode_rms_uK": float(np.sqrt(np.mean(mode ** 2))), "cmb_mode_max_uK": float(np.max(np.abs(mode))),
    }


def fit_global_regions(model: ModelConfig, obs, grid=None) -> tuple[list[GlobalRegion], dict]:
    """The global parameter's marginal posterior maximum in every region, and the models fixed there.

    Parameters
    ----------
    model : ModelConfig
        With exactly one name in ``global_params`` (module docstring); ``global_nside`` gives the
        regions (HEALPix pixels at that Nside), ``None`` one region, the whole sky.
    obs : Observation
    grid : GridSettings, optional

    Returns
    -------
    regions : list of GlobalRegion
        Per region with units, in region order: the indices of its units, ``model`` with the
        global parameter fixed to that region's ``theta_hat``, and its CMB mode.
    info : dict
        JSON-able: the prior, the summed ``log_evidence_offset`` (one integral per
        region), the number of exact runs; with one region its ``theta_hat`` and ``sigma_theta``
        at the top level, with several a list ``regions`` of them (region index RING at
        ``global_nside``).

    Raises
    ------
    ConfigError
        More than one global parameter, one that is not free, or regions finer than the patches.
    NumericalError
        A maximum on the prior's edge, or a posterior of theta that has not decayed at the
        quadrature's outer nodes (the region is named).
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
    base = with_value(model, path, prior.mean)
    _, o = build_model(base, obs)
    geom = make_geometry(o.nside, base.nside_beta, base.qu_common)
    region = region_of_units(geom, model.global_nside)
    data = E.UnitData.build(*unit_data(o, geom))
    regions, fits = [], []
    for k in np.unique(region):
        idx = np.flatnonzero(region == k)
        label = "" if model.global_nside is None else f" (region {int(k)} of Nside {model.global_nside})"
        sub = data if idx.size == geom.n_units else data.take(idx)
        t_hat, mode, fit = _fit_one(model, obs, sub, grid, path, label)
        regions.append(GlobalRegion(idx, with_value(model, path, t_hat), mode))
        fits.append({"region": int(k), "units": int(idx.size), **fit})
    where = "one sky-wide parameter" if model.global_nside is None else "one parameter per region"
    info = {
        "method": f"marginal posterior maximum of {where} (plug-in map; its uncertainty one CMB covariance mode "
                  f"per region; evidence by quadrature over it)",
        "parameter": name, "global_nside": model.global_nside,
        "prior": {"mean": prior.mean, "sigma": prior.sigma, "bounds": list(prior.support)},
        "log_evidence_offset": float(sum(f["log_evidence_offset"] for f in fits)),
        "exact_runs": int(sum(f["exact_runs"] for f in fits)),
    }
    if model.global_nside is None:
        info.update({k: v for k, v in fits[0].items() if k not in ("region", "units")})
    else:
        info["regions"] = fits
        info["exact_runs_note"] = "each on one region's units"
    return regions, info


def fit_global_params(model: ModelConfig, obs, grid=None) -> tuple[ModelConfig, dict]:
    """The sky-wide parameter's marginal posterior maximum, and the model fixed there.

    :func:`fit_global_regions` for a model without ``global_nside`` (one region).

    Returns
    -------
    model : ModelConfig
        ``model`` with the global parameter fixed to ``theta_hat`` (its unit as in the model).
    info : dict
        JSON-able: ``theta_hat``, ``sigma_theta`` (both passes), the prior, ``log_evidence_offset``
        (quadrature; the Laplace value beside it), the number of exact runs.
    """
    if model.global_nside is not None:
        raise ConfigError("fit_global_params fits one sky-wide value; a model with global_nside "
                          "needs fit_global_regions")
    regions, info = fit_global_regions(model, obs, grid)
    return regions[0].model, info
