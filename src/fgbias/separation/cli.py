"""``fgbias separate``: component separation of a simulation folder or a data TOML.

The lead's CLI registers :func:`separate_cmd` as ``app.command("separate")``; every user error is
raised as a :class:`fgbias.errors.FgbiasError` with a one-line message.

Where the model comes from, in order: ``--case ID`` (an embedded test id or a case TOML); else
for a simulation folder its ``config.resolved.toml`` (the case it was simulated with, so the
separation uses that case's model); else for a data TOML its ``[model]`` table.
``--nside-beta``, ``--qu-common/--no-qu-common`` and ``--amplitude-prior`` then override the model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from pydantic import ValidationError

from fgbias.config import ModelConfig, _format_validation_error, case_from_dict, get_case, load_toml
from fgbias.errors import ConfigError


def _model_from_source(source: Path) -> tuple[ModelConfig, str]:
    if source.is_dir():
        cfg = source / "config.resolved.toml"
        if not cfg.is_file():
            raise ConfigError(f"{source} has no config.resolved.toml to take the model from; give --case ID")
        data = load_toml(cfg)
        data.pop("run", None)
        return case_from_dict(data, str(cfg)).model, str(cfg)
    if source.suffix == ".toml" and source.is_file():
        data = load_toml(source)
        if "model" not in data:
            raise ConfigError(f"data file {source} has no [model] table; give --case ID")
        return validate_model(data["model"], f"[model] of {source}"), f"[model] of {source}"
    raise ConfigError(f"not a simulation folder or data TOML: {source}")


def validate_model(data: dict, source: str) -> ModelConfig:
    """A :class:`ModelConfig` from a dict, with pydantic's error as a one-line ConfigError."""
    try:
        return ModelConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, source)) from None


def resolve_model(source: Path, case: str | None, nside_beta: int | None, qu_common: bool | None,
                  amplitude_prior: str | None = None) -> tuple[ModelConfig, str]:
    """The model to separate with, and a description of where it came from."""
    if case is not None:
        model, origin = get_case(case).model, f"case {case}"
    else:
        model, origin = _model_from_source(source)
    overrides = {}
    if nside_beta is not None:
        overrides["nside_beta"] = nside_beta
    if qu_common is not None:
        overrides["qu_common"] = qu_common
    if amplitude_prior is not None:
        overrides["amplitude_prior"] = amplitude_prior
    if overrides:
        model = validate_model({**model.model_dump(), **overrides}, "command-line options")
        origin += " with " + ", ".join(f"{k} = {v}" for k, v in overrides.items())
    return model, origin


#: A fit whose posterior mean chi^2 per datum exceeds this is not a fit (about 1 is expected):
#: the data and the noise levels disagree by orders of magnitude, which is what maps in one unit
#: with a header stating another give (uK labelled K_CMB: chi^2 ~ 1e13).
CHI2_PER_DATUM_MAX = 100.0


def check_fit(result, source: Path) -> float:
    """The mean chi^2 per datum of a separation, or FgbiasError when it is absurd (> 100).

    Parameters
    ----------
    result : SeparationResult
    source : Path
        The input, named in the message.
    """
    import numpy as np

    per_datum = float(np.mean(result.chi2)) / max(int(result.n_data_per_unit), 1)
    _refuse_absurd_fit(per_datum, source)
    return per_datum


def _refuse_absurd_fit(per_datum: float, source: Path) -> None:
    """FgbiasError (exit 2, a units problem of the input) for a chi^2 per datum above the limit."""
    import numpy as np

    from fgbias.errors import FgbiasError

    if not np.isfinite(per_datum) or per_datum > CHI2_PER_DATUM_MAX:
        raise FgbiasError(
            f"the separation of {source} does not fit its data: mean chi^2 per datum {per_datum:.3g} (expected "
            f"about 1, refused above {CHI2_PER_DATUM_MAX:g}); the likely cause is units -- maps whose values "
            f"are not in the unit their header states (BUNIT/TUNITn, e.g. uK labelled K_CMB), or noise levels "
            f"in noise.json in another unit than uK_CMB; nothing was written"
        )


def separate_cmd(
    source: Annotated[Path, typer.Argument(help="simulation folder (fgbias simulate) or data TOML", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="output folder (must not exist)", show_default=False)],
    case: Annotated[Optional[str], typer.Option("--case", help="take the model from this test id or case TOML")] = None,
    sampler: Annotated[str, typer.Option("--sampler", help="exact (grid quadrature + independent draws) or gibbs")] = "exact",
    samples: Annotated[int, typer.Option("--samples", help="posterior draws (exact; 0 for none) or kept Gibbs iterations per chain")] = 1000,
    seed: Annotated[int, typer.Option("--seed", help="seed of the sampler's random stream")] = 0,
    chains: Annotated[int, typer.Option("--chains", help="Gibbs chains")] = 4,
    burn_in: Annotated[Optional[int], typer.Option("--burn-in", help="Gibbs iterations discarded per chain (default samples/4)")] = None,
    nside_beta: Annotated[Optional[int], typer.Option("--nside-beta", help="Nside of the spectral-parameter patches")] = None,
    qu_common: Annotated[Optional[bool], typer.Option("--qu-common/--no-qu-common", help="one set of indices for Q and U")] = None,
    amplitude_prior: Annotated[Optional[str], typer.Option("--amplitude-prior", help="auto (flat per pixel, jeffreys on patches), flat (the paper) or jeffreys")] = None,
    progress: Annotated[bool, typer.Option("--progress", help="show a progress bar (gibbs)")] = False,
    full_sky: Annotated[bool, typer.Option("--full-sky", help="analyse every pixel: accept data without a mask")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing output folder that fgbias wrote")] = False,
    reference_sky: Annotated[bool, typer.Option("--reference-sky", help="SOURCE is a simulation folder: also the "
                                                "hand-off simulated about its noiseless sky (response_sim)")] = False,
    sim_draws: Annotated[Optional[int], typer.Option("--sim-draws", help="simulations of response_sim (even: antithetic "
                                                     "pairs; default fgbias.separation.handoff.SIM_DRAWS)")] = None,
) -> None:
    """Bayesian parametric component separation: CMB mean map and covariance, spectral indices."""
    from fgbias.atomic import atomic_directory, check_output
    from fgbias.io import provenance
    from fgbias.observation import read_observation
    from fgbias.separation.pipeline import separate
    from fgbias.separation.result import write_separation

    from fgbias.separation.handoff import SIM_DRAWS, check_sim_draws

    # the output folder first: a bad --out must not cost a separation
    check_output(out, overwrite, inputs=(source,))
    sim_draws = check_sim_draws(SIM_DRAWS if sim_draws is None else sim_draws)
    model, origin = resolve_model(source, case, nside_beta, qu_common, amplitude_prior)
    obs = read_observation(source, full_sky=full_sky)
    ref = None
    if reference_sky:
        from fgbias.sky.simulate import read_noiseless_sky

        ref = read_noiseless_sky(source, obs.names, obs.nside)
    from fgbias.errors import NumericalError

    try:
        result = separate(obs, model, sampler=sampler, n_samples=samples, seed=seed, n_chains=chains,
                          burn_in=burn_in, progress=progress, reference_sky=ref, sim_draws=sim_draws)
    except NumericalError as exc:
        # data in the wrong unit fit nowhere and defeat the grid too: say units, not numerics
        _refuse_absurd_fit(getattr(exc, "chi2_per_datum", 0.0), source)
        raise
    check_fit(result, source)
    extra = {"source": str(source), "model_from": origin, "resolved_model": model.model_dump(mode="json"),
             "full_sky": obs.mask is None, "provenance": provenance()}
    with atomic_directory(out, overwrite=overwrite, inputs=(source,)) as tmp:
        write_separation(result, tmp, extra_json=extra)
    typer.echo(summary_line(result, out))


def summary_line(result, out: Path) -> str:
    """The one-line summary ``fgbias separate`` prints: geometry, fit, and what a user should check.

    Besides the fit it names the units whose index sits within one prior sigma of a support
    bound (a patch driven there by its prior, not its data: issue 9) and the largest change of
    the exact grid's resolution check with the number of units above its tolerance.
    """
    t = result.timings
    g = result.geometry
    dg = result.diagnostics
    line = (f"wrote {out}: {result.sampler} sampler, {g.n_units} units "
            f"(Nside_beta {g.nside_beta}, Q/U {'common' if g.qu_common else 'independent'}, "
            f"{result.model.amplitude_prior.name} amplitude prior), "
            f"covariance {result.cmb.covariance.kind}, mean chi2/unit {float(result.chi2.mean()):.2f} "
            f"(expected ~{result.n_data_per_unit}), {dg.get('units_near_bound', 0)} units at a prior bound")
    if "grid_check_max" in dg:
        line += (f", grid check max {dg['grid_check_max']:.1e} ({dg['grid_check_units_above_tol']} units above "
                 f"{result.grid.get('check_tol', 0):g})")
    if dg.get("units_misfit"):
        w = dg["worst_unit"]
        line += (f", {dg['units_misfit']} units misfit at p < {dg['misfit_p_threshold']:g} (worst {w['where']}: "
                 f"chi2 {w['chi2']:.4g} for {w['n_data']} data; total chi2 {dg['chi2_total_excess_sigma']:+.1f} sigma "
                 f"from its expectation)")
    return line + f", {t['total_s']:.1f} s"
