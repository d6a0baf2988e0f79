"""``fgbias paper``: the study of the paper's Table 1 and 2 from one command."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgbias.errors import ConfigError


def paper_cmd(
    out: Annotated[Path, typer.Option("--out", help="output folder (resumed if it holds this study)")] = Path("fgbias_paper"),
    quick: Annotated[bool, typer.Option("--quick", help="reduced run at Nside 8 (a few minutes)")] = False,
    realizations: Annotated[int, typer.Option("--realizations", help="independent seeds per case")] = 1,
    seed: Annotated[int, typer.Option("--seed", help="base seed")] = 2012,
    cases: Annotated[Optional[str], typer.Option("--cases", help="comma-separated case ids (default: the 16 of Table 1 and section 5.1; F5-I5 only when named)")] = None,
    nside: Annotated[Optional[int], typer.Option("--nside", help="override the Nside (default 16; 8 with --quick)")] = None,
    sampler: Annotated[str, typer.Option("--sampler", help="separation sampler: exact or gibbs")] = "exact",
    executor: Annotated[str, typer.Option("--executor", help="local, serial, dask or mpi")] = "local",
    workers: Annotated[Optional[int], typer.Option("--workers", help="worker processes")] = None,
    scheduler: Annotated[Optional[str], typer.Option("--scheduler", help="Dask scheduler address tcp://HOST:PORT")] = None,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="no progress bar")] = False,
    noise: Annotated[Optional[str], typer.Option("--noise", help="hand-offs, comma-separated: the first gives the table "
                                                                 "(default auto: response_sim where the indices are on "
                                                                 "patches, response per pixel); others (e.g. marginal) are computed "
                                                                 "side by side", show_default=False)] = None,
    no_tau: Annotated[bool, typer.Option("--no-tau", help="skip the tau likelihood (r-only ensembles)")] = False,
    r_inputs: Annotated[Optional[str], typer.Option("--r-inputs", help="comma-separated input r of the skies (default 0,0.1)",
                                                    show_default=False)] = None,
    instrument: Annotated[Optional[str], typer.Option("--instrument", help="observe every case with these presets or "
                                                      "TOML files, comma-separated (e.g. litebird; default: the cases' own, Planck)",
                                                      show_default=False)] = None,
) -> None:
    """Run every case of the paper's Table 1 for r = 0 and 0.1: table, figures, report."""
    from fgbias.config import CASE_ORDER
    from fgbias.study.paper import StudyConfig, quick_config, run_paper

    if realizations < 1:
        raise ConfigError(f"--realizations must be at least 1, got {realizations}")
    if sampler not in ("exact", "gibbs"):
        raise ConfigError(f"unknown sampler {sampler!r}: choose exact or gibbs")
    if scheduler is not None and executor == "local":
        executor = "dask"
    ids = tuple(CASE_ORDER) if cases is None else tuple(c.strip() for c in cases.split(",") if c.strip())
    kw = dict(cases=ids, realizations=realizations, seed=seed, sampler=sampler, tau_likelihood=not no_tau)
    if r_inputs is not None:
        try:
            kw["r_inputs"] = tuple(float(x) for x in r_inputs.split(",") if x.strip())
        except ValueError:
            raise ConfigError(f"--r-inputs must be comma-separated numbers, got {r_inputs!r}") from None
        if not kw["r_inputs"] or any(not (0 <= x < 10) for x in kw["r_inputs"]):
            raise ConfigError(f"--r-inputs must be one or more values in [0, 10), got {r_inputs!r}")
    if noise is not None:
        kw["noise"] = tuple(n.strip() for n in noise.split(",") if n.strip())
    if instrument is not None:
        kw["instrument"] = tuple(n.strip() for n in instrument.split(",") if n.strip())
        if not kw["instrument"]:
            raise ConfigError("--instrument needs one or more presets or TOML files")
    if nside is not None:
        kw["nside"] = nside
    cfg = quick_config(**kw) if quick else StudyConfig(**kw)
    # the study's own log (stage timings); third-party loggers (healpy's INFO chatter) stay quiet
    log = logging.getLogger("fgbias")
    if not log.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S"))
        log.addHandler(handler)
    log.setLevel(logging.INFO)
    from fgbias.progress import show_progress

    # the bar only on a terminal (and not with FGBIAS_PROGRESS=0), as the other stages' bars
    res = run_paper(out, cfg, executor=executor, workers=workers, scheduler=scheduler,
                    progress=not no_progress and show_progress())
    t = res["timings"]
    typer.echo(f"wrote {out}/table.md, table.json, table.csv, figures/ ({len(res['figures'])}), report.html "
               f"in {t['tasks_wall_s'] + t['figures_wall_s']:.0f} s")
    for stage, s in t["stages"].items():
        typer.echo(f"  {stage:16s} {s['tasks']:3d} tasks ({s['computed']} computed, {s['cached']} cached), "
                   f"{s['seconds']:.1f} s task time")
