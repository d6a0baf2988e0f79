"""``fgbias joint``: the joint posterior of r and the spectral indices, from a simulation folder.

A thin command over :mod:`fgbias.likelihood.joint`: it separates the data with the exact sampler
(the same call as ``fgbias separate``, no draws), then runs the Gibbs chain over indices, CMB
map and r, and writes ``r_grid.csv`` (the Rao-Blackwellized posterior), ``r_summary.json``
(summary, chain diagnostics, the resolved model, inputs and provenance) and ``r_likelihood.png``.
Every argument is checked before any computation.  The signal covariance takes the lensing
amplitude the CMB was simulated with (``simulation.cmb.a_lens`` of the folder's
``config.resolved.toml``, 1 without one), recorded as ``a_lens`` in the summary.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgbias.errors import ConfigError


def run_joint_cli(source: Path, out: Path, case: str | None = None, tau: float = 0.1, iterations: int = 200,
                  burn_in: int = 40, chains: int = 2, seed: int = 0, realization: int = 0, r_max: float = 1.0,
                  overwrite: bool = False) -> dict:
    """The work behind ``fgbias joint``; returns the summary written to ``r_summary.json``."""
    import numpy as np

    from fgbias.atomic import atomic_directory, check_output
    from fgbias.io import provenance, write_json
    from fgbias.likelihood.cli import _write_csv, source_a_lens
    from fgbias.likelihood.joint import R_STEP, joint_refusal, problem_from_separation, run_joint
    from fgbias.likelihood.plot import plot_curve
    from fgbias.observation import read_observation
    from fgbias.separation.cli import resolve_model
    from fgbias.separation.pipeline import separate
    from fgbias.spectra import tau_grid

    if int(iterations) < 2 or int(burn_in) < 0 or int(chains) < 1:
        raise ConfigError(f"--iterations must be >= 2, --burn-in >= 0 and --chains >= 1; got {iterations}, {burn_in}, {chains}")
    if not (math.isfinite(r_max) and r_max > 10 * R_STEP):
        raise ConfigError(f"--r-max must be a finite value above {10 * R_STEP:g}, got {r_max}")
    grid = tau_grid()
    if not np.any(np.abs(grid - tau) <= 1e-9):
        raise ConfigError(f"--tau {tau:g} is not on the grid of shipped spectra ({grid[0]:g}..{grid[-1]:g})")
    if seed < 0 or realization < 0:
        raise ConfigError(f"--seed and --realization must be >= 0, got {seed}, {realization}")
    check_output(out, overwrite, inputs=(source,))
    model, origin = resolve_model(source, case, None, None, None)
    obs = read_observation(source)
    if model.nside_beta is not None and model.nside_beta != obs.nside:
        raise ConfigError("fgbias joint is built for per-pixel indices (nside_beta = the map's Nside)")
    refusal = joint_refusal(model.global_params)
    if refusal:
        raise ConfigError(f"fgbias joint: {refusal}")

    # S with the lensing amplitude the CMB was simulated with (1 for data that are no simulation)
    a_lens, a_lens_from = source_a_lens(Path(source))

    sep = separate(obs, model, sampler="exact", n_samples=0, seed=seed)
    prob = problem_from_separation(sep, obs.mask, tau, a_lens)
    res = run_joint(prob, int(iterations), int(burn_in), int(chains), int(seed), int(realization), r_max=float(r_max))
    curve = res.curve(prob.n)
    summary = curve.summary()
    summary.update(param="r", method="joint", tau=float(tau), a_lens=float(a_lens), a_lens_from=a_lens_from,
                   diagnostics=res.diagnostics,
                   inputs={"source": str(Path(source).resolve()), "model_from": origin,
                           "resolved_model": model.model_dump(mode="json"), "n": int(prob.n)},
                   units={"r": "dimensionless", "maps": "uK_CMB", "covariance": "uK_CMB^2"},
                   provenance=provenance(stage="joint"))
    with np.errstate(divide="ignore"):
        ln_post = np.log(res.posterior)
    comment = (f"joint posterior of r (indices, CMB map and r in one Gibbs chain; Rao-Blackwellized) at fixed "
               f"tau = {tau:g}; r dimensionless; ln_posterior natural log of the density per unit r, flat prior r >= 0")
    with atomic_directory(Path(out), overwrite=overwrite, inputs=(Path(source),)) as tmp:
        _write_csv(tmp / "r_grid.csv", ["r", "ln_posterior", "posterior"], [res.r, ln_post, res.posterior], comment)
        write_json(tmp / "r_summary.json", summary)
        plot_curve(curve, tmp / "r_likelihood.png")
    return summary


def joint_cmd(
    source: Annotated[Path, typer.Argument(help="simulation folder (fgbias simulate)", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="output folder (must not exist unless --overwrite)", show_default=False)],
    case: Annotated[Optional[str], typer.Option("--case", help="take the model from this test id or case TOML")] = None,
    tau: Annotated[float, typer.Option("--tau", help="optical depth held fixed (shipped grid)")] = 0.1,
    iterations: Annotated[int, typer.Option("--iterations", help="kept Gibbs iterations per chain")] = 200,
    burn_in: Annotated[int, typer.Option("--burn-in", help="iterations discarded per chain")] = 40,
    chains: Annotated[int, typer.Option("--chains", help="chains (the first starts at the index modes)")] = 2,
    seed: Annotated[int, typer.Option("--seed", help="seed of the chain's random streams")] = 0,
    realization: Annotated[int, typer.Option("--realization", help="realization index of the streams")] = 0,
    r_max: Annotated[float, typer.Option("--r-max", help="upper end of the r grid (every kept conditional is checked to be contained)")] = 1.0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing output folder that fgbias wrote")] = False,
) -> None:
    """Joint posterior of r and the spectral indices (no Gaussian hand-off; slow: a reference)."""
    s = run_joint_cli(source, out, case=case, tau=tau, iterations=iterations, burn_in=burn_in, chains=chains,
                      seed=seed, realization=realization, r_max=r_max, overwrite=overwrite)
    d = s["diagnostics"]
    typer.echo(f"wrote {out}: r = {s['mean']:.4g} +- {s['sigma']:.4g}, r < {s['upper95']:.4g} (95%); "
               f"ESS {d['ess']:.0f}, R-hat {d['rhat']:.3f}, Monte-Carlo error of the mean {d['mc_se_mean']:.2g}"
               + ("" if d["contained"] else "; WARNING: a conditional reached --r-max, rerun with a larger one"))
