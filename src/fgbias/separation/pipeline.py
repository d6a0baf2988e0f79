"""``separate``: observation + model -> :class:`SeparationResult` (either sampler).

Random numbers: the exact sampler's draws use ``fgbias.seeds.stream(seed, "separation", 0)``;
Gibbs chain ``c`` uses ``stream(seed, "gibbs", 0, c)``.  The exact sampler's means, covariances,
chi2 and evidence do not depend on the seed at all.

With ``sampler='gibbs'`` the CMB mean and covariance, the spectral parameters' moments and chi2
are Monte-Carlo estimates from the chains (after burn-in); the log evidence, which a Gibbs chain
cannot estimate, is still computed by quadrature on the exact sampler's grid (when the model has
at most three free parameters per unit; NaN otherwise).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from fgbias.config import ModelConfig
from fgbias.errors import ConfigError, MapError, NumericalError
from fgbias.observation import Observation
from fgbias.products import CMBCovariance, CMBProduct
from fgbias.seeds import stream
from fgbias.separation import exact as E
from fgbias.separation import gibbs as Gb
from fgbias.separation.handoff import HANDOFFS, SIM_DRAWS, HandoffContext, check_sim_draws
from fgbias.separation.model import MAX_EXACT_DIM, Geometry, SeparationModel, build_model, make_geometry, unit_data
from fgbias.separation.result import Samples, SeparationResult

SAMPLERS = ("exact", "gibbs")


def _check_args(sampler: str, n_samples: int, n_chains: int, burn_in: int | None, seed: int) -> None:
    if sampler not in SAMPLERS:
        raise ConfigError(f"unknown sampler {sampler!r}: choose exact or gibbs")
    if not isinstance(n_samples, (int, np.integer)) or n_samples < (0 if sampler == "exact" else 1):
        raise ConfigError(f"number of samples must be a {'non-negative' if sampler == 'exact' else 'positive'} integer, got {n_samples}")
    if sampler == "gibbs" and (not isinstance(n_chains, (int, np.integer)) or n_chains < 1):
        raise ConfigError(f"number of chains must be a positive integer, got {n_chains}")
    if burn_in is not None and (not isinstance(burn_in, (int, np.integer)) or burn_in < 0):
        raise ConfigError(f"burn-in must be a non-negative integer, got {burn_in}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed}")


def _to_vector(geom: Geometry, per_unit: np.ndarray) -> np.ndarray:
    """Per-unit element values (..., U, P) scattered into CMB vectors (..., 2 npix)."""
    out = np.empty(per_unit.shape[:-2] + (2 * geom.npix,), dtype=per_unit.dtype)
    out[..., geom.elem_index] = per_unit
    return out


def _covariance(geom: Geometry, cov: np.ndarray, modes: np.ndarray | None = None) -> CMBCovariance:
    """The CMB covariance with its block structure from per-unit blocks (U, P, P), and the
    low-rank ``modes`` (k, 2, npix) in uK_CMB when given."""
    var = _to_vector(geom, np.diagonal(cov, axis1=1, axis2=2).copy()).reshape(2, geom.npix)
    kind = geom.cov_kind
    if kind == "diagonal":
        return CMBCovariance("diagonal", var, modes=modes)
    if kind == "pixel2x2":
        qu = np.empty(geom.npix)
        qu[geom.patch_pixels[:, 0]] = cov[:, 0, 1]
        return CMBCovariance("pixel2x2", var, qu_covariance=qu, modes=modes)
    blocks = [(geom.elem_index[u].astype(np.int64), cov[u]) for u in range(geom.n_units)]
    return CMBCovariance("patch", var, blocks=blocks, modes=modes)


def _region_modes(geom: Geometry, regions) -> np.ndarray:
    """The CMB modes (k, 2, npix), uK_CMB, of k fitted regions (:class:`fgbias.separation.global_fit.GlobalRegion`):
    each region's ``sigma_theta dE[a_cmb]/dtheta`` on its own pixels, zero elsewhere."""
    out = np.zeros((len(regions), 2 * geom.npix))
    for j, g in enumerate(regions):
        full = np.zeros((geom.n_units, g.mode.shape[-1]))
        full[g.units] = g.mode
        out[j] = _to_vector(geom, full)
    return out.reshape(len(regions), 2, geom.npix)


def _param_names(sm: SeparationModel, geom: Geometry) -> list[tuple[str, int, int]]:
    """Output parameter names with (free-parameter index, Stokes index or -1)."""
    out = []
    for j, name in enumerate(sm.free_names):
        if geom.qu_common:
            out.append((name, j, -1))
        else:
            out += [(f"{name}_Q", j, 0), (f"{name}_U", j, 1)]
    return out


def _per_patch(geom: Geometry, per_unit: np.ndarray, stokes: int) -> np.ndarray:
    """Values of the units of one Stokes parameter (or all, when common) in patch order (..., n_patch)."""
    if geom.qu_common:
        return per_unit
    return per_unit[..., stokes * geom.n_patch:(stokes + 1) * geom.n_patch]


def _samples(sm: SeparationModel, geom: Geometry, sampler: str, theta: np.ndarray, cmb: np.ndarray,
             chi2: np.ndarray) -> Samples:
    """Map-layout samples from unit-layout arrays theta (C, S, U, D), cmb (C, S, U, P), chi2 (C, S, U)."""
    beta, units = {}, {}
    for name, j, st in _param_names(sm, geom):
        beta[name] = np.ascontiguousarray(_per_patch(geom, theta[..., j], st), dtype=np.float32)
        units[name] = sm.free_units[j]
    cmb_maps = _to_vector(geom, cmb.astype(np.float32)).reshape(cmb.shape[:2] + (2, geom.npix))
    units.update(cmb="uK_CMB", chi2="dimensionless")
    return Samples(sampler, cmb_maps, beta, chi2.astype(np.float32), units)


def _beta_maps(sm: SeparationModel, geom: Geometry, mean: np.ndarray, var: np.ndarray):
    bm, bs, units = {}, {}, {}
    for name, j, st in _param_names(sm, geom):
        bm[name] = _per_patch(geom, mean[:, j], st)[geom.patch_of_pixel]
        bs[name] = np.sqrt(np.maximum(_per_patch(geom, var[:, j], st), 0.0))[geom.patch_of_pixel]
        units[name] = sm.free_units[j]
    return bm, bs, units


#: A unit's index is "at a bound" when its posterior mean is within this many prior sigmas of a
#: support bound (issue 9: a run-away patch sits there with a tiny posterior width).
NEAR_BOUND_SIGMA = 1.0


#: A unit whose chi^2 has a p-value below this (for its number of data) is reported as a misfit.
MISFIT_P = 1e-6


def goodness_of_fit(geom: Geometry, chi2: np.ndarray, n_data: int) -> dict:
    """Per-unit and total goodness of fit of the separation (the posterior-mean chi^2 of each unit).

    A unit's chi^2 is compared with a chi^2 distribution of ``n_data`` degrees of freedom (its
    expectation for a model that matches the sky, within the few free indices); the total with
    its expectation ``U n_data`` and scatter ``sqrt(2 U n_data)``.  A misfit is not a numerical
    failure -- a wrong foreground model at high signal-to-noise is what a mismatch study measures --
    so it is recorded and named in the summary line, not an error; a grid that loses a unit's
    mode is an error (:class:`fgbias.separation.exact.UnresolvedUnits`).
    """
    from scipy.stats import chi2 as chi2_dist

    chi2 = np.asarray(chi2, dtype=float)
    u = chi2.size
    p = chi2_dist.sf(chi2, n_data)
    bad = np.flatnonzero(p < MISFIT_P)
    total = float(np.sum(chi2))
    out = {"chi2_total": total, "chi2_total_expected": float(u * n_data),
           "chi2_total_excess_sigma": float((total - u * n_data) / np.sqrt(2.0 * u * n_data)) if u else 0.0,
           "misfit_p_threshold": MISFIT_P, "units_misfit": int(bad.size)}
    if bad.size:
        k = int(bad[np.argmax(chi2[bad])])
        out["worst_unit"] = {"unit": k, "where": unit_name(geom, k), "chi2": float(chi2[k]), "n_data": int(n_data)}
    return out


def unit_name(geom: Geometry, unit: int) -> str:
    """``'pixel 1504 (Q)'``, ``'patch 3 (Q/U)'``: where a unit is on the sky (RING indices)."""
    patch = int(geom.unit_patch[unit])
    st = int(geom.unit_stokes[unit])
    stokes = "Q/U" if st < 0 else "QU"[st]
    if geom.nside_beta == geom.nside:
        return f"pixel {int(geom.patch_pixels[patch, 0])} ({stokes})"
    return f"patch {patch} of Nside_beta {geom.nside_beta} ({stokes})"


def unresolved_message(geom: Geometry, failed: dict[int, str]) -> str:
    """One line for the units the exact sampler could not resolve (the first one named)."""
    k, why = next(iter(sorted(failed.items())))
    more = f"; {len(failed) - 1} more units failed too" if len(failed) > 1 else ""
    return f"the exact sampler could not resolve the posterior of {unit_name(geom, k)}: {why}{more}"


def near_bound(sm: SeparationModel, geom: Geometry, beta_mean: np.ndarray) -> dict:
    """Units whose posterior-mean index lies within ``NEAR_BOUND_SIGMA`` prior sigmas of a support bound.

    Returns the diagnostics entries: the number of such units, the count per output parameter
    name, and the definition.
    """
    if not sm.n_dim:
        return {"units_near_bound": 0, "units_near_bound_by_parameter": {}}
    lo, hi = sm.support.T
    gap = NEAR_BOUND_SIGMA * sm.prior_sigma
    near = (beta_mean < lo + gap) | (beta_mean > hi - gap)  # (U, D)
    by = {name: int(np.sum(_per_patch(geom, near[:, j], st))) for name, j, st in _param_names(sm, geom)}
    return {"units_near_bound": int(np.sum(near.any(axis=1))), "units_near_bound_by_parameter": by,
            "near_bound_definition": f"posterior mean of an index within {NEAR_BOUND_SIGMA:g} prior sigma of its "
                                     f"support bound"}


def _draw_by_region(parts: list, posts: list, data: E.UnitData, n_samples: int, rng: np.random.Generator):
    """:func:`fgbias.separation.exact.draw_exact` per region (its own model), scattered to all units."""
    u = data.n_units
    theta = amps = chi2 = None
    for (idx, sm_r), post in zip(parts, posts):
        t, a, c = E.draw_exact(sm_r, data.take(idx), post, n_samples, rng)
        if theta is None:
            theta = np.empty((u,) + t.shape[1:])
            amps = [np.empty((u,) + x.shape[1:]) for x in a]
            chi2 = np.empty((u,) + c.shape[1:])
        theta[idx], chi2[idx] = t, c
        for full, x in zip(amps, a):
            full[idx] = x
    return theta, amps, chi2


def separate(obs: Observation, model: ModelConfig, sampler: str = "exact", n_samples: int = 1000, seed: int = 0,
             n_chains: int = 4, burn_in: int | None = None, progress: bool = False,
             grid: E.GridSettings | None = None, reference_sky: np.ndarray | None = None,
             sim_draws: int = SIM_DRAWS) -> SeparationResult:
    """Bayesian parametric component separation of ``obs`` with ``model``.

    Parameters
    ----------
    obs : Observation
        Q/U maps (uK_CMB) and white-noise sigma per channel.
    model : ModelConfig
        Components, SEDs, priors (floats are fixed), channels, ``qu_common``, ``nside_beta``.
    sampler : {'exact', 'gibbs'}
        ``'exact'``: grid quadrature (moments) plus ``n_samples`` independent draws
        (0 for none); ``'gibbs'``: ``n_chains`` chains of ``burn_in + n_samples`` iterations.
    n_samples : int
    seed : int
    n_chains : int
        Gibbs chains (the exact sampler's draws form one "chain").
    burn_in : int, optional
        Gibbs iterations discarded per chain (default ``n_samples // 4``).
    progress : bool
        Show a progress bar (Gibbs).
    grid : GridSettings, optional
        Override the exact sampler's grid (default :data:`fgbias.separation.exact.DEFAULT_GRIDS`).
    reference_sky : ndarray, shape of ``obs.maps``, optional
        The noise-free sky of ``obs`` (Q/U per channel, uK_CMB like ``obs.maps``): the
        simulator's sky in a simulation study.  Given, the hand-offs that simulate the map's
        noise about it (``response_sim``) are computed too; otherwise they are skipped.
    sim_draws : int
        Simulations of ``response_sim`` (even: antithetic pairs; each one exact separation).

    Returns
    -------
    SeparationResult

    Raises
    ------
    FgbiasError
        (ConfigError / MapError) for bad input, with a one-line message naming the value.
    """
    _check_args(sampler, n_samples, n_chains, burn_in, seed)
    sim_draws = check_sim_draws(sim_draws)
    if reference_sky is not None:
        reference_sky = np.asarray(reference_sky, dtype=np.float64)
        if reference_sky.shape != np.shape(obs.maps) or not np.all(np.isfinite(reference_sky)):
            raise MapError(f"reference_sky must be finite with the shape of the observation's maps "
                           f"{np.shape(obs.maps)}, got {reference_sky.shape}")
    t_start = time.perf_counter()
    learned = None
    if isinstance(model, ModelConfig) and model.index_prior == "empirical_bayes":
        # issue 9, item 5: the index priors' means and widths fitted to all the data first
        from fgbias.separation.hierarchical import learn_index_prior

        model, learned = learn_index_prior(model, obs, grid)
        learned["wall_s"] = time.perf_counter() - t_start
    fitted = None
    regions = None
    if isinstance(model, ModelConfig) and model.global_params:
        # issue 22, item 3: a sky-wide parameter (T_d, a curvature) fitted to all units first, or
        # one value per region (global_nside), each region then separated with its own model
        from fgbias.separation.global_fit import fit_global_regions

        if model.global_nside is not None and sampler != "exact":
            raise ConfigError(f"a global parameter per region (global_nside) needs the exact sampler, not {sampler!r}")
        t0 = time.perf_counter()
        regions, fitted = fit_global_regions(model, obs, grid)
        model = regions[0].model
        fitted["wall_s"] = time.perf_counter() - t0
    sm, obs_sel = build_model(model, obs, sampler)
    geom = make_geometry(obs_sel.nside, model.nside_beta, model.qu_common)
    d, w = unit_data(obs_sel, geom)
    data = E.UnitData.build(d, w)
    # (units, model) per region; one part, all units, without regions
    parts = ([(np.arange(geom.n_units), sm)] if regions is None or len(regions) == 1
             else [(g.units, build_model(g.model, obs, sampler)[0]) for g in regions])
    regional = len(parts) > 1
    t_setup = time.perf_counter() - t_start
    timings = {"setup_s": t_setup}
    diagnostics: dict = {}
    if learned is not None:
        diagnostics["index_prior"] = learned
        timings["index_prior_s"] = learned["wall_s"]
    if fitted is not None:
        diagnostics["global_params"] = fitted
        timings["global_params_s"] = fitted["wall_s"]
    grid_info: dict = {"free_parameters_per_unit": sm.n_dim}
    settings = {"sampler": sampler, "n_samples": int(n_samples), "seed": int(seed),
                "reference_sky": reference_sky is not None,
                "sim_draws": sim_draws if reference_sky is not None else None}
    post = None
    if sampler == "exact" or sm.n_dim <= MAX_EXACT_DIM:
        t0 = time.perf_counter()
        region_posts = [E.run_exact(sm_r, data if not regional else data.take(idx), grid, strict=False)
                        for idx, sm_r in parts]
        post = E.merge_posteriors([(idx, p) for (idx, _), p in zip(parts, region_posts)], geom.n_units)
        if post.failed:
            err = NumericalError(unresolved_message(geom, post.failed))
            # the fit's chi^2 per datum, for the caller to tell a units problem (data 1e6 x too
            # large fit nowhere, and their posteriors are not resolvable either) from a grid failure
            err.chi2_per_datum = float(np.mean(post.chi2_mean)) / max(len(sm.channel_names) * geom.n_elem, 1)
            raise err
        timings["exact_moments_s"] = time.perf_counter() - t0
        s = post.settings
        grid_info.update(n_coarse=s.n_coarse, n_fine=s.n_fine, delta_lnp=s.delta, shrink=s.shrink,
                         max_levels=s.max_levels, check_tol=s.check_tol, max_doublings=s.max_doublings,
                         nodes_evaluated=post.n_nodes,
                         final_grid_sizes={str(g.n): int(g.index.size) for g in post.grids},
                         refinement_levels=np.bincount(post.levels).tolist(),
                         resolution_doublings=np.bincount(post.doublings).tolist())
        diagnostics["grid_check_max"] = float(np.max(post.check)) if post.check.size else 0.0
        diagnostics["grid_check_units_above_tol"] = int(np.sum(post.check > post.settings.check_tol))
        diagnostics["mode_gap_max"] = float(np.max(post.mode_gap)) if post.mode_gap.size else 0.0
        diagnostics["units_retried"] = int(np.sum(post.retried))
        diagnostics["log_evidence_method"] = "quadrature on the exact sampler's grid"
    if sampler == "exact":
        mean_u, cov_u = post.cmb_mean, post.cmb_cov
        beta_mean, beta_var = post.beta_mean, np.diagonal(post.beta_cov, axis1=1, axis2=2)
        chi2, log_z = post.chi2_mean, post.log_evidence
        samples = None
        if n_samples > 0:
            t0 = time.perf_counter()
            rng = stream(seed, "separation", 0)
            if not regional:
                theta, amps, chi2s = E.draw_exact(sm, data, post, int(n_samples), rng)
            else:
                theta, amps, chi2s = _draw_by_region(parts, region_posts, data, int(n_samples), rng)
            # (U, S, ...) -> (1 chain, S, U, ...)
            samples = _samples(sm, geom, "exact", np.moveaxis(theta, 1, 0)[None], np.moveaxis(amps[-1], 1, 0)[None],
                               np.moveaxis(chi2s, 1, 0)[None])
            timings["exact_draws_s"] = time.perf_counter() - t0
            timings["exact_draws_per_s"] = n_samples / timings["exact_draws_s"]
        diagnostics["draws"] = "independent (inversion on the grid, then the Gaussian amplitudes)"
    else:
        settings.update(n_chains=int(n_chains), burn_in=int(n_samples // 4 if burn_in is None else burn_in))
        ch = Gb.run_gibbs(sm, d, w, int(n_samples), seed, int(n_chains), burn_in, progress)
        timings["gibbs_s"] = ch.wall_s
        timings["gibbs_iterations_per_s"] = ch.iterations_per_s
        cm = ch.cmb.astype(np.float64)  # (C, S, U, P)
        flat = cm.reshape(-1, cm.shape[2], cm.shape[3])
        mean_u = flat.mean(axis=0)
        dev = flat - mean_u
        cov_u = np.einsum("sup,suq->upq", dev, dev) / max(flat.shape[0] - 1, 1)
        th = ch.theta.astype(np.float64).reshape((-1,) + ch.theta.shape[2:]) if sm.n_dim else np.zeros((1, geom.n_units, 0))
        beta_mean, beta_var = th.mean(axis=0), th.var(axis=0, ddof=1) if th.shape[0] > 1 else np.zeros(th.shape[1:])
        chi2 = ch.chi2.astype(np.float64).reshape(-1, ch.chi2.shape[2]).mean(axis=0)
        log_z = post.log_evidence if post is not None else np.full(geom.n_units, np.nan)
        if post is None:
            diagnostics["log_evidence_method"] = "not available (more than 3 free parameters per unit)"
        samples = _samples(sm, geom, "gibbs", ch.theta, ch.cmb, ch.chi2)
        t0 = time.perf_counter()
        r_c, e_c = Gb.diagnostics(ch.cmb)
        samples.rhat["cmb"] = _to_vector(geom, r_c).reshape(2, geom.npix)
        samples.ess["cmb"] = _to_vector(geom, e_c).reshape(2, geom.npix)
        if sm.n_dim:
            r_b, e_b = Gb.diagnostics(ch.theta)
            for name, j, st in _param_names(sm, geom):
                samples.rhat[name] = _per_patch(geom, r_b[:, j], st)
                samples.ess[name] = _per_patch(geom, e_b[:, j], st)
        timings["diagnostics_s"] = time.perf_counter() - t0
        diagnostics.update({
            "n_chains": int(n_chains), "burn_in": settings["burn_in"], "draws_per_chain": int(n_samples),
            "rhat_max": {k: float(np.nanmax(v)) for k, v in samples.rhat.items()} if n_chains > 1 else None,
            "ess_min": {k: float(np.nanmin(v)) for k, v in samples.ess.items()},
            "ess_median": {k: float(np.nanmedian(v)) for k, v in samples.ess.items()},
            "cmb_ess_per_s_slowest_pixel": float(np.nanmin(samples.ess["cmb"]) / ch.wall_s),
        })
    cmb_mean = _to_vector(geom, mean_u).reshape(2, geom.npix)
    # a fitted shared parameter's uncertainty: one mode per region in every hand-off's covariance
    modes = None if regions is None else _region_modes(geom, regions)
    product = CMBProduct(mean=cmb_mean, covariance=_covariance(geom, cov_u, modes), mask=obs.mask)
    # the other hand-offs' covariances of the same map (the marginal one is the product's own);
    # with Gibbs they come from the exact grid, as the evidence does
    handoff_cov = {}
    t0 = time.perf_counter()
    ref_units = None
    if reference_sky is not None:  # the same channels and unit layout as the data
        ref_units = unit_data(replace(obs, maps=reference_sky).select(model.channels), geom)[0]
    for name, h in HANDOFFS.items():
        if name == "marginal":
            continue
        if (post is None and h.needs_exact) or (ref_units is None and h.needs_reference_sky):
            diagnostics.setdefault("handoffs_skipped", []).append(name)
            continue
        try:
            if not regional:
                cov = h.compute(sm, data, post, HandoffContext(stream(seed, "handoff", 0, name), ref_units, sim_draws))
            else:
                cov = np.empty_like(post.cmb_cov)
                for k, (idx, sm_r) in enumerate(parts):
                    ctx = HandoffContext(stream(seed, "handoff", 0, name, k),
                                         None if ref_units is None else ref_units[idx], sim_draws)
                    try:
                        cov[idx] = h.compute(sm_r, data.take(idx), region_posts[k], ctx)
                    except E.UnresolvedUnits as exc:  # name the unit in the sky's numbering
                        raise E.UnresolvedUnits({int(idx[j]): why for j, why in exc.failed.items()}) from None
            handoff_cov[name] = _covariance(geom, cov, modes)
        except E.UnresolvedUnits as exc:  # a simulated separation of response_sim
            raise NumericalError(f"hand-off {name}: " + unresolved_message(geom, exc.failed)) from None
    timings["handoffs_s"] = time.perf_counter() - t0
    diagnostics.update(near_bound(sm, geom, beta_mean))
    diagnostics.update(goodness_of_fit(geom, chi2, len(sm.channel_names) * geom.n_elem))
    bm, bs, units = _beta_maps(sm, geom, beta_mean, beta_var)
    timings["total_s"] = time.perf_counter() - t_start
    return SeparationResult(cmb=product, beta_mean=bm, beta_std=bs, param_units=units, chi2=chi2, log_evidence=log_z,
                            n_data_per_unit=len(sm.channel_names) * geom.n_elem, geometry=geom, model=sm,
                            samples=samples, sampler=sampler, seed=int(seed), diagnostics=diagnostics,
                            timings=timings, grid=grid_info, settings=settings,
                            # one model per region: no single (model, grids) pair to reuse (cdf, joint)
                            posterior=None if regional else post, unit_data=None if regional else data,
                            handoff_covariances=handoff_cov)
