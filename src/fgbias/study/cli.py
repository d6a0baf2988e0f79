"""``fgbias paper``: the study of the paper's Table 1 and 2 from one command."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from fgbias.errors import ConfigError


def paper_cmd(
    out: Annotated[Path, typer.Option("--out", help="output folder (resumed if it holds this study)")] = Path("fgbias_paper"),
    study: Annotated[str, typer.Option("--study", help="study file (TOML, format fgbias-study/1) or built-in study: "
                                       "paper (the default), litebird (the LiteBIRD zero point) or future (the future-mission study); the flags below override its keys where given")] = "paper",
    quick: Annotated[bool, typer.Option("--quick", help="reduced run at Nside 8 (a few minutes)")] = False,
    realizations: Annotated[Optional[int], typer.Option("--realizations", help="independent seeds per case (default: the study's, 1)",
                                                        show_default=False)] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="base seed (default: the study's, 2012)", show_default=False)] = None,
    cases: Annotated[Optional[str], typer.Option("--cases", help="comma-separated case ids (default: the study's; paper: the 16 of Table 1 and section 5.1; F5-I5 only when named)")] = None,
    nside: Annotated[Optional[int], typer.Option("--nside", help="override the Nside (default: the study's, 16; 8 with --quick)")] = None,
    sampler: Annotated[Optional[str], typer.Option("--sampler", help="separation sampler: exact or gibbs (default: the study's, exact)",
                                                   show_default=False)] = None,
    executor: Annotated[str, typer.Option("--executor", help="local, serial, dask or mpi")] = "local",
    workers: Annotated[Optional[int], typer.Option("--workers", help="worker processes")] = None,
    scheduler: Annotated[Optional[str], typer.Option("--scheduler", help="Dask scheduler address tcp://HOST:PORT")] = None,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="no progress bar")] = False,
    noise: Annotated[Optional[str], typer.Option("--noise", help="hand-offs, comma-separated: the first gives the table "
                                                                 "(default auto: response_sim where the indices are on "
                                                                 "patches, response per pixel); others (e.g. marginal) are computed "
                                                                 "side by side", show_default=False)] = None,
    tau: Annotated[Optional[bool], typer.Option("--tau/--no-tau", help="run the tau likelihood, or skip it (r-only ensembles; "
                                                "default: the study's, run it)", show_default=False)] = None,
    tau_at: Annotated[Optional[str], typer.Option("--tau-at", help="skies of the tau likelihood: table (the largest "
                                                  "input r, the one the table reads) or every (each input r); default: "
                                                  "the study's, table", show_default=False)] = None,
    r_inputs: Annotated[Optional[str], typer.Option("--r-inputs", help="comma-separated input r of the skies (default: the study's; paper 0,0.1)",
                                                    show_default=False)] = None,
    instrument: Annotated[Optional[str], typer.Option("--instrument", help="observe every case with these presets or "
                                                      "TOML files, comma-separated (e.g. litebird; default: the study's; paper: the cases' own, Planck)",
                                                      show_default=False)] = None,
) -> None:
    """Run a study (default: every case of the paper's Table 1 for r = 0 and 0.1): table, figures, report.

    The study is a study file or a built-in one (--study); every run writes it, resolved, to
    OUT/study.resolved.toml.
    """
    from fgbias.study.paper import run_paper
    from fgbias.study.studyfile import study_config

    if scheduler is not None and executor == "local":
        executor = "dask"
    kw: dict = dict(realizations=realizations, seed=seed, sampler=sampler, nside=nside,
                    tau_likelihood=tau, tau_at=tau_at)
    if cases is not None:
        kw["cases"] = tuple(c.strip() for c in cases.split(",") if c.strip())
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
    # the study file first, then --quick's reduction, then the flags given (None: not given)
    cfg = study_config(study, quick=quick, **kw)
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
    typer.echo(f"wrote {out}/table.md, table.json, table.csv, figures/ ({len(res['figures'])}), report.html, "
               f"study.resolved.toml "
               f"in {t['tasks_wall_s'] + t['figures_wall_s']:.0f} s")
    for stage, s in t["stages"].items():
        typer.echo(f"  {stage:16s} {s['tasks']:3d} tasks ({s['computed']} computed, {s['cached']} cached), "
                   f"{s['seconds']:.1f} s task time")


def compare_cmd(
    studies: Annotated[list[Path], typer.Argument(help="study output folders (of fgbias paper), each with its comparison.json")],
    out: Annotated[Path, typer.Option("--out", help="the figure to write (PNG; must not exist)")] = Path("model_comparison.png"),
) -> None:
    """One detectability-against-bias figure for several studies (issue 22: Planck and LiteBIRD side by side).

    Reads each folder's comparison.json (written by every study with a compared pair) and marks
    each study's points with its own symbol, labelled by the study's instrument (or 'Planck
    (Table 1)' for the cases' own channels) and Nside.
    """
    import json

    from fgbias.study.figures import comparison_figure

    if out.exists():
        raise ConfigError(f"--out {out} exists; fgbias compare does not overwrite a file it did not just write")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: folder {out.parent} does not exist")
    groups = {}
    for d in studies:
        comp, study = d / "comparison.json", d / "study.json"
        if not (comp.is_file() and study.is_file()):
            raise ConfigError(f"{d} is not a study folder with compared pairs (no comparison.json / study.json)")
        try:
            records, cfg = json.loads(comp.read_text()), json.loads(study.read_text())["config"]
        except (ValueError, KeyError) as exc:
            raise ConfigError(f"{d}: unreadable comparison.json or study.json ({exc})") from None
        inst = "+".join(cfg.get("instrument") or []) or "Planck (Table 1)"
        label = f"{inst}, Nside {cfg.get('nside')}, {cfg.get('realizations')} real."
        while label in groups:
            label += "'"
        groups[label] = records
    if not comparison_figure(out, groups):
        raise ConfigError("no compared pair with an r bias in the studies given")
    typer.echo(f"wrote {out} ({len(groups)} studies)")
