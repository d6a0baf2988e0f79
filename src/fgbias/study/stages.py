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

    Params ``noise`` (the hand-off), ``r`` (the input r) and ``tau``; inputs the simulation
    and the separation folders, in that order, and optionally the tau likelihood of the same
    separation and hand-off at fixed r (its exact chi2 at ``tau`` is used instead of a
    factorization of its own).  See :func:`fgbias.study.diagnostics.diagnose`.
    """
    from fgbias.study.diagnostics import diagnose

    sim, sep, *rest = (Path(p) for p in inputs.values())
    tau_dir = rest[0] / "likelihood" if rest else None
    return diagnose(sim / "sim", sep / "separation", params["noise"], r=params["r"], tau=params.get("tau", 0.1),
                    tau_likedir=tau_dir)
