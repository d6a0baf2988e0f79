"""The task functions of the study: simulate, separate, likelihood (r or tau), diagnose.

Each is a pure function of its parameters and its input folders (the contract of
:mod:`fgbias.study.tasks`), so its result can be cached under the hash of its inputs and
computed by any executor with identical results. The simulation task's parameters hold only the
*simulation* part of a case, so cases that share a sky (1, H, I; 2, F, G, F2, G2) share one
simulation task, as the paper holds the sky fixed and varies the model.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: modules whose source enters the task keys (editing the physics invalidates the cache)
SIM_CODE = ("fgbias.sky", "fgbias.sed", "fgbias.units", "fgbias.instrument", "fgbias.spectra", "fgbias.seeds",
            "fgbias.config", "fgbias.io", "fgbias.observation")
SEP_CODE = ("fgbias.separation", "fgbias.sed", "fgbias.units", "fgbias.config", "fgbias.products", "fgbias.observation")
LIKE_CODE = ("fgbias.likelihood", "fgbias.spectra", "fgbias.products", "fgbias.separation.handoff")
DIAG_CODE = LIKE_CODE + ("fgbias.study.diagnostics",)
DERIVE_CODE = ("fgbias.separation", "fgbias.io", "fgbias.products", "fgbias.units")


def _only(inputs: dict[str, Path]) -> Path:
    (path,) = inputs.values()
    return Path(path)


def simulate_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Simulate one sky: params ``simulation`` (a SimulationConfig dump), ``r``, ``seed``, ``realization``."""
    from fgbias.config import CaseConfig, SimulationConfig
    from fgbias.sky.simulate import simulate, write_simulation

    sim = SimulationConfig.model_validate(params["simulation"])
    case = CaseConfig(id=params.get("label", "study"), name="simulation shared by the study's cases", simulation=sim)
    sky = simulate(case, r=params["r"], seed=params["seed"], realization=params["realization"])
    write_simulation(sky, Path(workdir) / "sim")
    return {"nside": sky.nside, "fsky": float(sky.mask.mean()), "channels": sky.observation.names}


def separate_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """Separate one simulated sky: params ``model`` (a ModelConfig dump), ``sampler``, ``samples``, ``seed``."""
    from fgbias.config import ModelConfig
    from fgbias.observation import read_observation
    from fgbias.separation import separate, write_separation
    from fgbias.sky.simulate import read_noiseless_sky

    simdir = _only(inputs) / "sim"
    obs = read_observation(simdir)
    model = ModelConfig.model_validate(params["model"])
    ref = read_noiseless_sky(simdir, obs.names, obs.nside) if params.get("reference_sky") else None
    result = separate(obs, model, sampler=params["sampler"], n_samples=params["samples"], seed=params["seed"],
                      reference_sky=ref, **params.get("options", {}))
    write_separation(result, Path(workdir) / "separation")
    summary = json.loads((Path(workdir) / "separation" / "separation.json").read_text())
    return {"timings": summary.get("timings", {}), "sampler": params["sampler"]}


def derive_separation_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """The separation of the sky at input r ``r`` made from the one at ``r_from`` by translation.

    Inputs, in order: the separation task of the sky at ``r_from``, its simulation, and the
    simulation at ``r``; writes ``separation/`` as :func:`separate_task` does
    (:func:`fgbias.separation.shift.write_shifted`: exact for the exact sampler).
    """
    import json

    from fgbias.errors import FgbiasError
    from fgbias.io import read_map
    from fgbias.observation import read_observation
    from fgbias.separation.shift import write_shifted
    from fgbias.units import MAP_UNIT

    sep, sim_from, sim_to = (Path(p) for p in inputs.values())
    how = "set share_exact_work = false in the study file"
    sampler = json.loads((sep / "separation" / "separation.json").read_text()).get("sampler")
    if sampler != "exact":
        raise FgbiasError(f"cannot derive a separation made by the {sampler} sampler by translation; {how}")
    cmb_from = read_map(sim_from / "sim" / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    cmb_to = read_map(sim_to / "sim" / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    # the translation is exact only for skies that differ by their CMB alone: same noise, same
    # foregrounds, same channels (the simulator's streams do not depend on r); checked, since a
    # simulator whose draws came to depend on r would otherwise give wrong maps without a word
    obs_from, obs_to = read_observation(sim_from / "sim"), read_observation(sim_to / "sim")
    rest = (obs_to.maps - cmb_to[None]) - (obs_from.maps - cmb_from[None])
    scale = float(np.sqrt(np.mean(obs_from.maps ** 2)))
    if (obs_to.names != obs_from.names or not np.array_equal(obs_to.sigma, obs_from.sigma)
            or not np.array_equal(obs_to.mask, obs_from.mask) or float(np.max(np.abs(rest))) > 1e-9 * scale):
        raise FgbiasError(f"cannot derive the separation at r={params['r']:g} from r={params['r_from']:g}: the two "
                          f"skies differ by more than their CMB (max {float(np.max(np.abs(rest))):.3g} uK_CMB); {how}")
    out = Path(workdir) / "separation"
    out.mkdir()
    derived = write_shifted(sep / "separation", out, cmb_to - cmb_from,
                            {"r_from": params["r_from"], "r": params["r"]})
    return {"derived": derived}


def r_label(r: float) -> str:
    """The folder of input r's curve in a shared r likelihood: ``r0``, ``r0.1``, ``r0.001``."""
    return f"r{r:g}"


def likelihood_r_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """The r likelihood at fixed ``tau`` of the maps of one separation at every input r.

    Params ``tau``, ``noise`` and ``labels`` (one per input, :func:`r_label`, in the order of
    ``inputs``: separation folders that share one covariance).  Writes
    ``likelihood/<label>/r_grid.csv``, ``r_summary.json`` and the plot
    (:func:`fgbias.likelihood.cli.run_r_likelihoods`: one factorization, each curve the one
    ``fgbias likelihood SEPDIR --param r`` gives that map).  Returns ``{"maps": {label: summary}}``.
    """
    from fgbias.errors import FgbiasError
    from fgbias.likelihood.cli import run_r_likelihoods

    labels = list(params["labels"])
    if len(set(labels)) != len(labels) or len(labels) != len(inputs):
        # a repeated input collapses in the inputs mapping: refuse rather than pair wrongly
        raise FgbiasError(f"likelihood_r_task needs one distinct label per separation, got {labels} for "
                          f"{len(inputs)} inputs")
    seps = {label: Path(p) / "separation" for label, p in zip(labels, inputs.values())}
    out = Path(workdir) / "likelihood"
    out.mkdir()
    summaries = run_r_likelihoods(seps, out, tau=params.get("tau", 0.1), noise=params.get("noise"))
    for s in summaries.values():
        s.pop("provenance", None)
        s.pop("inputs", None)
    return {"maps": summaries}


#: A joint chain whose R-hat (of the conditional means of r, over the chains) exceeds this did
#: not converge: the task fails with one line instead of a posterior that looks fine.
JOINT_RHAT_MAX = 1.1
#: How often a chain that fails JOINT_RHAT_MAX is rerun with twice the iterations.
JOINT_RETRIES = 2


def joint_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """The joint posterior of r, the indices and the CMB map of one simulated sky (no hand-off).

    Params ``model`` (a ModelConfig dump, per-pixel indices), ``tau``, ``iterations``,
    ``burn_in``, ``chains``, ``seed`` (the study's: the chain's streams are ``(seed,
    'likelihood', realization, 'joint', chain)``), ``realization`` and ``sep_seed``; input the
    simulation folder.  Separates it with the exact sampler (no draws: the same moments as the
    study's separation of that sky), runs :func:`fgbias.likelihood.joint.run_joint` and writes
    ``likelihood/r_summary.json``, ``r_grid.csv`` and the plot as ``fgbias joint`` does; returns
    the summary (the r summary's keys, and ``diagnostics``).  A chain that did not converge
    (R-hat > :data:`JOINT_RHAT_MAX`) is rerun with twice the iterations, up to
    :data:`JOINT_RETRIES` times, and is then an error, as is one whose conditionals reached the
    r grid's end.
    """
    from fgbias.config import ModelConfig
    from fgbias.errors import NumericalError
    from fgbias.io import write_json
    from fgbias.likelihood.cli import _write_csv, source_a_lens
    from fgbias.likelihood.joint import problem_from_separation, run_joint
    from fgbias.likelihood.plot import plot_curve
    from fgbias.observation import read_observation
    from fgbias.separation import separate

    simdir = _only(inputs) / "sim"
    obs = read_observation(simdir)
    model = ModelConfig.model_validate(params["model"])
    a_lens = source_a_lens(simdir)[0]
    sep = separate(obs, model, sampler="exact", n_samples=0, seed=params["sep_seed"])
    prob = problem_from_separation(sep, obs.mask, params["tau"], a_lens)
    # a chain whose R-hat is too large is run again, longer (the same streams, twice the kept
    # iterations and burn-in), up to JOINT_RETRIES times; then the task fails with one line
    n_iter, burn = int(params["iterations"]), int(params["burn_in"])
    for attempt in range(JOINT_RETRIES + 1):
        res = run_joint(prob, n_iter, burn, params["chains"], params["seed"], params["realization"])
        d = res.diagnostics
        if not d["contained"]:
            raise NumericalError(f"a conditional of the joint chain reached r = {d['r_max']:g}: the r grid is too short")
        if params["chains"] < 2 or d["rhat"] <= JOINT_RHAT_MAX:
            break
        if attempt == JOINT_RETRIES:
            raise NumericalError(f"the joint chain did not converge (R-hat {d['rhat']:.3f} > {JOINT_RHAT_MAX} after "
                                 f"{n_iter} kept iterations per chain); raise [likelihood] joint_options iterations")
        n_iter, burn = 2 * n_iter, 2 * burn
    d["retries"] = attempt
    curve = res.curve(prob.n)
    summary = curve.summary()
    summary.update(param="r", method="joint", noise="joint", tau=float(params["tau"]), a_lens=float(a_lens),
                   diagnostics=d)
    out = Path(workdir) / "likelihood"
    out.mkdir()
    with np.errstate(divide="ignore"):
        ln_post = np.log(res.posterior)
    _write_csv(out / "r_grid.csv", ["r", "ln_posterior", "posterior"], [res.r, ln_post, res.posterior],
               f"joint posterior of r at fixed tau = {params['tau']:g}; r dimensionless; ln_posterior natural log "
               f"of the density per unit r, flat prior r >= 0")
    write_json(out / "r_summary.json", summary)
    plot_curve(curve, out / "r_likelihood.png")
    return summary


def r_summary(results: dict, cell, noise: str | None = None) -> dict:
    """The r likelihood summary of a study cell (``fgbias.study.paper.CellTasks``): its first
    hand-off's, or that of ``noise``."""
    if noise == "joint":
        return results[cell.joint.key].summary
    task = cell.like_r if noise is None else cell.like_r_by[noise]
    return results[task.key].summary["maps"][cell.r_label]


def r_curve_dir(results: dict, cell, noise: str | None = None) -> Path:
    """The folder holding a cell's ``r_grid.csv``, ``r_summary.json`` and plot."""
    task = cell.like_r if noise is None else cell.like_r_by[noise]
    return Path(results[task.key].path) / "likelihood" / cell.r_label


def read_curve(path: Path) -> dict[str, np.ndarray]:
    """A likelihood grid written by ``fgbias likelihood``: :func:`fgbias.likelihood.cli.read_grid`."""
    from fgbias.likelihood.cli import read_grid

    return read_grid(path)


def likelihood_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """The 1-D likelihood of ``param`` ('r' at fixed ``tau``, or 'tau' at fixed ``r``).

    Writes ``likelihood/<param>_grid.csv``, ``<param>_summary.json`` and the plot, exactly as
    ``fgbias likelihood SEPDIR --param P`` does.
    """
    from fgbias.likelihood.cli import run_likelihood

    sepdir = _only(inputs) / "separation"
    summary = run_likelihood(sepdir, params["param"], Path(workdir) / "likelihood", tau=params.get("tau", 0.1),
                             r=params.get("r", 0.0), noise=params.get("noise"))
    summary.pop("provenance", None)
    summary.pop("inputs", None)
    return summary


def diagnose_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """How well a hand-off's covariance describes the map's actual error (needs the truth).

    Params ``noise`` (the hand-off), ``r`` (the input r), ``tau`` and, where likelihood tasks of
    the same separation and hand-off follow the two first inputs, ``curves``: what each is, in
    order, ``"tau"`` (a tau likelihood at fixed r) or ``"r"`` (an r likelihood task at fixed
    ``tau``, whose curve of this map is the folder ``r_label``).  Inputs the simulation and the
    separation folders, in that order, then those likelihood tasks: their exact chi2 at
    ``(r, tau)`` is used instead of a factorization of its own where the curve is exact there.
    See :func:`fgbias.study.diagnostics.diagnose`.
    """
    from fgbias.errors import FgbiasError
    from fgbias.study.diagnostics import diagnose

    sim, sep, *rest = (Path(p) for p in inputs.values())
    kinds = list(params.get("curves", ["tau"] * len(rest)))
    if len(kinds) != len(rest) or not set(kinds) <= {"r", "tau"}:
        raise FgbiasError(f"diagnose_task: curves {kinds} do not describe its {len(rest)} likelihood inputs")
    dirs = {kind: folder / "likelihood" for kind, folder in zip(kinds, rest)}
    r_dir = dirs["r"] / params["r_label"] if "r" in dirs else None
    return diagnose(sim / "sim", sep / "separation", params["noise"], r=params["r"], tau=params.get("tau", 0.1),
                    tau_likedir=dirs.get("tau"), r_likedir=r_dir)


def residual_task(params: dict, inputs: dict[str, Path], workdir: Path) -> dict:
    """The coherent residual of one (case, input r) over its realizations and the r it carries.

    Inputs, in order: the simulation and the separation of each realization (``sim_0, sep_0,
    sim_1, sep_1, ...``); params ``r`` (the input r), ``tau``, ``noise`` (the hand-off whose
    covariance the likelihood uses).  Writes ``residual/residual_mean.fits``: the ensemble mean of
    the posterior-mean CMB map less the input CMB (Q, U in uK_CMB), and returns
    :func:`fgbias.likelihood.residual.residual_r_shift`'s summary, with the same residual's shift
    and the Fisher error in the harmonic approximation under ``harmonic``
    (:func:`fgbias.likelihood.harmonic.harmonic_r_shift`).
    """
    from fgbias.errors import FgbiasError
    from fgbias.io import write_map
    from fgbias.likelihood.residual import residual_r_shift
    from fgbias.study.cells import read_realization
    from fgbias.units import MAP_UNIT

    folders = [Path(p) for p in inputs.values()]
    if len(folders) % 2 or len(folders) < 4:
        raise FgbiasError(f"residual_task needs (simulation, separation) pairs of >= 2 realizations, got "
                          f"{len(folders)} inputs")
    residuals, covs, mask, a_lens = [], [], None, None
    for sim, sep in zip(folders[0::2], folders[1::2]):
        one = read_realization(sim, sep / "separation", params["noise"])
        residuals.append(one.residual)
        covs.append(one.covariance)
        if mask is None:
            mask, a_lens = one.mask, one.a_lens
        elif not np.array_equal(one.mask, mask) or one.a_lens != a_lens:
            raise FgbiasError(f"{sep / 'separation'} has another mask or A_lens than the first realization: "
                              f"no common residual")
    res = np.array(residuals)
    out = Path(workdir) / "residual"
    out.mkdir()
    write_map(out / "residual_mean.fits", res.mean(axis=0), MAP_UNIT,
              extra={"NREAL": len(residuals), "RINPUT": float(params["r"]), "CONTENT": "mean of m - CMB_in"})
    out_d = residual_r_shift(res, covs, mask, r=params["r"], tau=params.get("tau", 0.1), a_lens=a_lens)
    # the same residual in the harmonic (f_sky) approximation, where fgbuster-style forecasts live
    from fgbias.likelihood.harmonic import harmonic_r_shift
    from fgbias.likelihood.residual import mean_covariance

    keep = mask > 0.5
    noise_var = float(np.mean(mean_covariance(covs).variance[:, keep]))
    out_d["harmonic"] = harmonic_r_shift(res.mean(axis=0), noise_var, mask, r=params["r"], n_real=len(residuals),
                                         tau=params.get("tau", 0.1), a_lens=a_lens)
    return out_d
