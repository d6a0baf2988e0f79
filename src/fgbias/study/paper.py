"""The paper's study end to end: every case of Table 1 for r = 0 and 0.1, as a task graph.

For each realization k, input r and case c the graph holds four tasks: simulate (keyed by the
simulation part of c only, so cases on the same sky share it), separate (c's model), and the r
and tau likelihoods. Results live in ``DIR/cache/<key>`` (:mod:`fgbias.study.cache`); a second
run, or a run resumed after a kill, computes only what is missing. The table, figures and report
are then made from the cached results.

Definitions (the paper's, section 4 and Table 2):

* bias in sigma = (mean_test - mean_baseline) / sigma_test, the baseline being test 1 for A-E,
  H, I and test 2 for F, G and their variants, evaluated on the same CMB and noise realization;
* for input r = 0 the 95% upper limit is reported, and mean +- sigma where the posterior is
  "detached" from zero; fgbias calls it detached when L(r=0) < exp(-1/2) L_max, i.e. zero lies
  outside the 1-sigma likelihood interval (the paper quotes mean +- sigma for A at 0.02 +- 0.016,
  about 1.2 sigma from zero, and upper limits otherwise);
* with ``--realizations N`` every number is averaged over the N realizations and the bias gets
  its standard error, which separates the bias of the mismatch from realization scatter (the
  paper used one realization); ``ensemble.json`` / ``ensemble.md`` give, per case, input r and
  hand-off, the ensemble mean of r with its standard error, the scatter, the coverage, the map's
  chi2/n and its residuals by foreground S/N, and the spectral indices against the truth
  (:mod:`fgbias.study.ensemble`);
* ``comparison.json`` / ``comparison.md`` / ``figures/model_comparison.png``: would a
  goodness-of-fit check have caught a mismatch?  The chi2 and evidence of each case against its
  baseline where the two share the sky, and of the ``compare`` pairs, beside the r bias
  (:func:`fgbias.study.ensemble.comparison_statistics`);
* ``--noise A,B``: the hand-offs (:mod:`fgbias.separation.handoff`) computed side by side on the
  same maps; the first one (default ``auto``: ``response_sim`` for the cases with indices on
  patches, ``response`` for the others) gives the table's main columns, the tau
  likelihood and the figures, the others an r column and a bias column each.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgbias.config import CASE_ORDER, CaseConfig, get_case, with_overrides
from fgbias.errors import ConfigError
from fgbias.likelihood.joint import joint_refusal
from fgbias.separation.handoff import DEFAULT_HANDOFF, get_handoff
from fgbias.study.stages import r_curve_dir, r_summary
from fgbias.study.tasks import Task, canonical_json

R_INPUTS = (0.0, 0.1)
TAU_INPUT = 0.1
#: The joint chain's settings (``joint_options`` overrides them) and their least values: those
#: of the former scripts/joint_ensemble.py (docs/results/joint_ensemble_nside8.md, whose chains
#: reached R-hat 1.06-1.30 with them at Nside 8); a chain above R-hat 1.1 is rerun longer
#: (fgbias.study.stages.JOINT_RETRIES).
JOINT_DEFAULTS = {"iterations": 80, "burn_in": 25, "chains": 2}
JOINT_LEAST = {"iterations": 2, "burn_in": 0, "chains": 1}


def joint_settings(cfg) -> dict[str, int]:
    """The joint chain's settings of a study: :data:`JOINT_DEFAULTS` with ``cfg.joint_options``."""
    return {**JOINT_DEFAULTS, **dict(cfg.joint_options)}


#: Fewest realizations for the coherent-residual output (its jackknife error needs three).
RESIDUAL_MIN_REALIZATIONS = 3
STUDY_FORMAT = "fgbias-paper-study/1"


@dataclass(frozen=True)
class StudyConfig:
    """Everything a study's results depend on (its fingerprint guards the output folder)."""

    cases: tuple[str, ...] = tuple(CASE_ORDER)
    r_inputs: tuple[float, ...] = R_INPUTS
    tau: float = TAU_INPUT
    seed: int = 2012
    realizations: int = 1
    nside: int = 16
    sampler: str = "exact"
    samples: int = 200
    separation_options: dict = field(default_factory=dict)
    quick: bool = False
    #: hand-offs (fgbias.separation.handoff): the first gives the table, the figures and tau;
    #: the others get the r likelihood and the diagnostics too, side by side on the same maps
    noise: tuple[str, ...] = (DEFAULT_HANDOFF,)
    #: run the tau likelihood (``--no-tau`` leaves it out: r-only ensembles, tau columns empty)
    tau_likelihood: bool = True
    #: which skies get the tau likelihood (at fixed r = their r_in): ``"table"`` (default) those
    #: of the largest input r only, the one the table's tau column reads (the paper's Table 2 has
    #: one tau per test); ``"every"`` each (case, r) cell.  The tau likelihood takes S(tau, r_in)
    #: + N, a factorization per tau point that no other input r can share (docs/choices.md)
    tau_at: str = "table"
    #: observe every case with these instrument presets or TOML files instead of the case's own
    #: (``--instrument litebird``: the future-mission study, issue 21); None keeps the cases'
    #: channels (the paper's Planck).  Only cases on the default Planck channels whose model
    #: names no channels can be re-observed; the others are refused before anything runs.
    instrument: tuple[str, ...] | None = None
    #: one separation per (case, realization) translated to every input r, and one r likelihood
    #: factorization per (case, realization, hand-off) for all of their maps (issue 23;
    #: fgbias.separation.shift); False computes every (case, r) cell from scratch, the route the
    #: shared one is tested against.  Only the exact sampler shares (shift.shift_exact)
    share_exact_work: bool = True
    #: outputs only (not in the fingerprint): pairs "X:Y" of a case and its mitigated twin on the
    #: same maps, whose paired bias statistics are written to paired.json / paired.md
    #: (fgbias.study.ensemble.paired_statistics), and for some X the bias at which Y is predicted
    pairs: tuple[str, ...] = ()
    pairs_given: tuple[tuple[str, float], ...] = ()
    #: outputs only (not in the fingerprint): pairs "X:Y" of two models of one sky (X the fit
    #: under test, Y e.g. X with the curvature fitted) whose goodness of fit and evidence are
    #: compared in comparison.json / comparison.md (fgbias.study.ensemble.comparison_statistics),
    #: beside every case against its baseline where the two share the sky
    compare: tuple[str, ...] = ()
    #: the joint posterior of r, the indices and the CMB map (fgbias.likelihood.joint: a Gibbs
    #: chain, no hand-off) of every cell, beside the hand-offs' r in ensemble.md as "joint"
    #: (what the former scripts/joint_ensemble.py ran); per-pixel indices and the exact sampler only.
    #: ``joint_options``: iterations (kept per chain), burn_in, chains
    joint: bool = False
    joint_options: tuple[tuple[str, int], ...] = ()
    #: outputs only (not in the fingerprint): with RESIDUAL_MIN_REALIZATIONS or more
    #: realizations, the coherent residual of every (case, r) -- the ensemble mean of m - CMB,
    #: its chi2 and the ML r shift it predicts (fgbias.likelihood.residual) -- in ensemble.json/md
    residual: bool = True
    #: the study file's name and description (fgbias.study.studyfile): labels only, left out of
    #: the comparison and of as_dict, so they change neither the fingerprint nor the cache
    name: str = field(default="paper", compare=False)
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        from fgbias.separation.handoff import check_handoff_name

        if not self.noise or len(set(self.noise)) != len(self.noise):
            raise ConfigError(f"--noise needs one or more distinct hand-offs, got {','.join(self.noise) or 'none'}")
        for name in self.noise:
            check_handoff_name(name)
        object.__setattr__(self, "pairs", tuple(self.pairs))
        object.__setattr__(self, "compare", tuple(self.compare))
        opts = self.joint_options.items() if isinstance(self.joint_options, dict) else self.joint_options
        object.__setattr__(self, "joint_options", tuple(sorted((str(k), v) for k, v in opts)))
        object.__setattr__(self, "pairs_given", tuple((str(k), float(v)) for k, v in
                                                      (self.pairs_given.items() if isinstance(self.pairs_given, dict)
                                                       else self.pairs_given)))

    def as_dict(self) -> dict:
        return {"format": STUDY_FORMAT, "cases": list(self.cases), "r_inputs": list(self.r_inputs), "tau": self.tau,
                "seed": self.seed, "realizations": self.realizations, "nside": self.nside, "sampler": self.sampler,
                "samples": self.samples, "separation_options": self.separation_options, "quick": self.quick,
                "noise": list(self.noise), "tau_likelihood": self.tau_likelihood,
                # present only when set, so the fingerprint (and cache) of every Planck study is unchanged
                **({"instrument": list(self.instrument)} if self.instrument else {}),
                # the shared and the per-cell routes give the same numbers (to 1e-8 in ln L): the
                # default leaves the fingerprint as it was, the per-cell route is marked
                **({} if self.share_exact_work else {"share_exact_work": False}),
                # tau at the table's r only (the default) leaves every number the table shows as it
                # was; tau at every input r adds rows' tau columns, marked
                **({} if self.tau_at == "table" else {"tau_at": self.tau_at}),
                # present only when asked for: every other study's fingerprint is unchanged
                **({"joint": True, "joint_options": dict(self.joint_options)} if self.joint else {})}

    @property
    def tau_r_inputs(self) -> tuple[float, ...]:
        """The input r whose skies get the tau likelihood (:attr:`tau_at`; none without it)."""
        if not self.tau_likelihood:
            return ()
        return tuple(self.r_inputs) if self.tau_at == "every" else (max(self.r_inputs),)

    @property
    def fingerprint(self) -> str:
        d = self.as_dict()
        d.pop("realizations")  # more realizations extend a study, they do not change it
        return hashlib.sha256(canonical_json(d).encode()).hexdigest()[:16]


def quick_config(**kw) -> StudyConfig:
    """The reduced run of ``--quick``: Nside 8 (every case, both r), for CI and a first look."""
    base = dict(nside=8, samples=100, quick=True)
    base.update(kw)
    return StudyConfig(**base)


def observed_case(case: CaseConfig, instrument: tuple[str, ...] | None) -> CaseConfig:
    """``case`` observed with ``instrument`` (presets or TOML files), or unchanged for None."""
    if not instrument:
        return case
    if list(case.simulation.instrument) != ["planck"] or case.model.channels:
        raise ConfigError(f"case {case.id} has channels of its own ({'+'.join(case.simulation.instrument)}"
                          f"{', model channels ' + ','.join(case.model.channels) if case.model.channels else ''}); "
                          f"--instrument applies only to cases on the default channels")
    return with_overrides(case, instrument=list(instrument))


def resolve_cases(ids, instrument: tuple[str, ...] | None = None) -> list[CaseConfig]:
    cases = [observed_case(get_case(i), instrument) for i in ids]
    # a baseline is named by its id, which a case file states inside it (its path is not its id)
    present = {c.id for c in cases}
    for c in cases:
        if c.baseline is not None and c.baseline not in present:
            raise ConfigError(f"case {c.id} needs its baseline case {c.baseline}, which is not in the study")
    return cases


@dataclass(frozen=True)
class CellTasks:
    """The tasks of one (case, r, realization) cell.

    ``like_r`` and ``like_tau`` use the study's first hand-off; ``like_r_by`` and ``diagnose_by``
    hold the r likelihood and the calibration diagnostics of every hand-off, by name.
    """

    case: str
    r: float
    realization: int
    simulate: Task
    separate: Task
    like_r: Task
    like_tau: Task | None
    like_r_by: dict = field(default_factory=dict)
    diagnose_by: dict = field(default_factory=dict)
    #: this cell's curve in its r likelihood task (stages.r_label): ``likelihood/<label>/``
    r_label: str = ""
    #: the coherent residual of this (case, r) over all realizations (stages.residual_task), one
    #: task shared by the cells of every realization; None below RESIDUAL_MIN_REALIZATIONS
    residual: Task | None = None
    #: the joint posterior of r, the indices and the CMB map of this cell's sky
    #: (stages.joint_task; ``[likelihood] joint``), or None
    joint: Task | None = None


def cell_handoffs(cfg: StudyConfig, case: CaseConfig) -> dict[str, str]:
    """The concrete hand-off of each of ``cfg.noise`` in one case's cells (``auto`` resolved by
    :func:`fgbias.separation.handoff.resolve_handoff`: ``response_sim`` where the case's indices
    are on patches, since the study always knows its simulated sky; ``response`` per pixel)."""
    from fgbias.separation.handoff import HANDOFFS, resolve_handoff

    nb = case.model.nside_beta
    patches = nb is not None and nb < cfg.nside
    return {n: resolve_handoff(n, patches, HANDOFFS) for n in cfg.noise}


def build_tasks(cfg: StudyConfig) -> tuple[list[Task], list[CellTasks]]:
    """The task graph of a study (deduplicated: shared simulations appear once).

    Per realization k and case c: a simulation per input r (keyed by the sky only, shared by
    the cases on one sky); with the exact sampler (:func:`fgbias.separation.shift.shift_exact`)
    one separation, of the sky at the smallest input r, translated to each other r by a
    ``derive`` task, and per hand-off one r likelihood task for the maps of every r (one
    factorization: :func:`fgbias.likelihood.cli.run_r_likelihoods`); otherwise (Gibbs, or
    ``share_exact_work=False``) a separation and an r likelihood per (c, r).  The tau
    likelihood is taken at fixed r = r_in, so each input r has its own ``S(tau, r_in) + N``: it
    runs for the cells of :attr:`StudyConfig.tau_r_inputs` only (by default the largest input r,
    the sky the table's tau column reads), in both routes.
    """
    from fgbias.separation.shift import shift_exact
    from fgbias.study import stages

    cases = resolve_cases(cfg.cases, cfg.instrument)
    share = cfg.share_exact_work and shift_exact(cfg.sampler)[0]
    r_from = min(cfg.r_inputs)
    tasks: dict[str, Task] = {}
    cells: dict[tuple, CellTasks] = {}

    def add(*ts: Task | None) -> None:
        for t in ts:
            if t is not None:
                tasks.setdefault(t.key, t)

    for k in range(cfg.realizations):
        for case in cases:
            case_n = with_overrides(case, nside=cfg.nside)
            # the concrete hand-off behind each requested one (``auto``: by the cell's geometry)
            handoff = cell_handoffs(cfg, case_n)
            reference = any(get_handoff(h).needs_reference_sky for h in handoff.values())
            sims, seps = {}, {}
            for r in cfg.r_inputs:
                sims[r] = Task(
                    name=f"simulate/r={r:g}/real={k}/sky={case.id}",
                    func="fgbias.study.stages:simulate_task",
                    params={"simulation": case_n.simulation.model_dump(mode="json"), "r": r, "seed": cfg.seed,
                            "realization": k},
                    code_deps=stages.SIM_CODE,
                )
            sep_params = {"model": case_n.model.model_dump(mode="json"), "sampler": cfg.sampler,
                          "samples": cfg.samples, "seed": cfg.seed + 1000 * k, "options": cfg.separation_options,
                          # hand-offs simulated about the known sky get the simulator's sky; the
                          # key is absent otherwise, so the cache of every other study is unchanged
                          **({"reference_sky": True} if reference else {})}
            for r in cfg.r_inputs:
                if share and r != r_from:
                    continue
                seps[r] = Task(name=f"separate/case={case.id}/r={r:g}/real={k}", func="fgbias.study.stages:separate_task",
                               params=sep_params, deps=(sims[r].key,), code_deps=stages.SEP_CODE)
            if share:
                for r in cfg.r_inputs:
                    if r != r_from:
                        seps[r] = Task(name=f"derive/case={case.id}/r={r:g}/real={k}",
                                       func="fgbias.study.stages:derive_separation_task",
                                       params={"r_from": r_from, "r": r},
                                       deps=(seps[r_from].key, sims[r_from].key, sims[r].key),
                                       code_deps=stages.DERIVE_CODE)
            # the r likelihood: one task per hand-off for all input r (shared), else one per cell
            groups = [tuple(cfg.r_inputs)] if share else [(r,) for r in cfg.r_inputs]
            like_r: dict[tuple, dict[str, Task]] = {}
            for group in groups:
                label = ",".join(f"{r:g}" for r in group)
                like_r[group] = {noise: Task(
                    name=f"likelihood_r/case={case.id}/r={label}/real={k}/noise={handoff[noise]}",
                    func="fgbias.study.stages:likelihood_r_task",
                    params={"tau": cfg.tau, "noise": handoff[noise], "labels": [stages.r_label(r) for r in group]},
                    deps=tuple(seps[r].key for r in group), code_deps=stages.LIKE_CODE) for noise in cfg.noise}
            for r in cfg.r_inputs:
                group = next(g for g in groups if r in g)
                lt = (Task(name=f"likelihood_tau/case={case.id}/r={r:g}/real={k}",
                           func="fgbias.study.stages:likelihood_task",
                           params={"param": "tau", "r": r, "noise": handoff[cfg.noise[0]]}, deps=(seps[r].key,),
                           code_deps=stages.LIKE_CODE) if r in cfg.tau_r_inputs else None)
                diag = {}
                for noise in cfg.noise:
                    # the tau likelihood of this hand-off at the input r has factorized S(r, tau) + N
                    # already, and so has its r likelihood at its fiducial r (0: the r = 0 cells):
                    # the diagnostic takes the exact chi2 of either
                    # (diagnostics.exact_chi2_from_curve) and factorizes only where neither is exact
                    tau_dep = (lt.key,) if lt is not None and noise == cfg.noise[0] else ()
                    curves = ["tau"] * len(tau_dep) + ["r"]
                    diag[noise] = Task(
                        name=f"diagnose/case={case.id}/r={r:g}/real={k}/noise={handoff[noise]}",
                        func="fgbias.study.stages:diagnose_task",
                        params={"noise": handoff[noise], "r": r, "tau": cfg.tau, "curves": curves,
                                "r_label": stages.r_label(r)},
                        deps=(sims[r].key, seps[r].key, *tau_dep, like_r[group][noise].key),
                        code_deps=stages.DIAG_CODE)
                joint = None
                if cfg.joint:
                    # a Gibbs chain per sky: stochastic, so not shared across input r (choices.md)
                    joint = Task(name=f"joint/case={case.id}/r={r:g}/real={k}", func="fgbias.study.stages:joint_task",
                                 params={"model": case_n.model.model_dump(mode="json"), "tau": cfg.tau,
                                         "seed": cfg.seed, "realization": k, "sep_seed": cfg.seed + 1000 * k,
                                         **joint_settings(cfg)},
                                 deps=(sims[r].key,), code_deps=stages.SEP_CODE + stages.LIKE_CODE)
                add(sims[r], seps[r], *like_r[group].values(), lt, *diag.values(), joint)
                cells[(k, r, case.id)] = CellTasks(case.id, r, k, sims[r], seps[r], like_r[group][cfg.noise[0]], lt,
                                                   like_r[group], diag, stages.r_label(r), joint=joint)
    if cfg.residual and cfg.realizations >= RESIDUAL_MIN_REALIZATIONS:
        # per (case, r): the ensemble's mean map error and the r it predicts (first hand-off)
        for case in cases:
            for r in cfg.r_inputs:
                mine = [cells[(k, r, case.id)] for k in range(cfg.realizations)]
                task = Task(name=f"residual/case={case.id}/r={r:g}/noise={mine[0].like_r.params['noise']}",
                            func="fgbias.study.stages:residual_task",
                            params={"r": r, "tau": cfg.tau, "noise": mine[0].like_r.params["noise"]},
                            deps=tuple(key for c in mine for key in (c.simulate.key, c.separate.key)),
                            code_deps=stages.LIKE_CODE)
                add(task)
                for c in mine:
                    cells[(c.realization, r, case.id)] = dataclasses.replace(c, residual=task)
    # cells in the order (realization, input r, case), as the table reads them
    order = [cells[(k, r, c.id)] for k in range(cfg.realizations) for r in cfg.r_inputs for c in cases]
    return list(tasks.values()), order


# --------------------------------------------------------------------------- aggregation


def _fmt_paper(case: CaseConfig, r: float) -> dict:
    p = case.paper
    if r == 0.0:
        out = {"paper_r_mean": p.r0_mean, "paper_r_sigma": p.r0_sigma, "paper_r_upper95": p.r0_upper95,
               "paper_r_bias_sigma": None}
    else:
        out = {"paper_r_mean": p.r01_mean, "paper_r_sigma": p.r01_sigma, "paper_r_upper95": None,
               "paper_r_bias_sigma": p.r_bias_sigma}
    # the paper's tau column is one per test (simulations with tau = 0.1); shown on both rows
    out.update({"paper_tau_mean": p.tau_mean, "paper_tau_sigma": p.tau_sigma, "paper_tau_bias_sigma": p.tau_bias_sigma})
    return out


def _se(v) -> float | None:
    return float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None


def _r_columns(per: list[dict], base: list[dict] | None) -> dict:
    """The r columns of a row from per-realization r summaries (and the baseline's, paired)."""
    rb = [(s["mean"] - b["mean"]) / s["sigma"] for s, b in zip(per, base)] if base is not None else []
    # the same bias in r itself, beside a mission's delta-r budget (LiteBIRD: 0.001 in total)
    dr = [s["mean"] - b["mean"] for s, b in zip(per, base)] if base is not None else []

    def avg(key: str) -> float:
        return float(np.mean([s[key] for s in per]))

    # detached: zero outside the 1-sigma likelihood-ratio interval, L(0) < exp(-1/2) L_max
    detached = float(np.mean([s["detection_sigma"] > 1.0 for s in per]))

    return {"r_mean": avg("mean"), "r_mean_se": _se([s["mean"] for s in per]), "r_sigma": avg("sigma"),
            "r_upper95": avg("upper95"), "r_ml": avg("ml"),
            "r_detection_sigma": avg("detection_sigma"),
            "r_detached_fraction": detached, "r_detached": detached >= 0.5,
            "r_bias_sigma": float(np.mean(rb)) if rb else None, "r_bias_sigma_se": _se(rb),
            "r_delta": float(np.mean(dr)) if dr else None, "r_delta_se": _se(dr)}


def aggregate(cfg: StudyConfig, cells: list[CellTasks], results: dict) -> list[dict]:
    """One table row per (case, r): the paper's Table 2 with our numbers and the paper's.

    The row's r and tau columns are those of the study's first hand-off; ``by_noise`` holds the
    r columns (and the map's chi2/n under ``S(r_in) + N``) of every hand-off.
    """
    cases = {c.id: c for c in resolve_cases(cfg.cases, cfg.instrument)}
    by = {(cell.case, cell.r, cell.realization): cell for cell in cells}
    rows = []
    for r in cfg.r_inputs:
        # by case id: a case TOML named in the study is keyed by the id it declares
        for cid in cases:
            case = cases[cid]
            mine = [by[(cid, r, k)] for k in range(cfg.realizations)]
            base = case.baseline
            theirs = [by[(base, r, k)] for k in range(cfg.realizations)] if base is not None else None
            by_noise = {}
            handoff = cell_handoffs(cfg, case)
            for noise in cfg.noise:
                per = [r_summary(results, c, noise) for c in mine]
                ref = [r_summary(results, c, noise) for c in theirs] if theirs is not None else None
                by_noise[noise] = _r_columns(per, ref)
                by_noise[noise]["chi2_per_n"] = float(np.mean([results[c.diagnose_by[noise].key].summary["chi2_per_n"]
                                                               for c in mine]))
                by_noise[noise]["handoff"] = handoff[noise]
            tau = [results[c.like_tau.key].summary for c in mine] if r in cfg.tau_r_inputs else []
            tb = ([(s["mean"] - results[b.like_tau.key].summary["mean"]) / s["sigma"] for s, b in zip(tau, theirs)]
                  if theirs is not None and tau else [])
            row = {"case": cid, "name": case.name, "category": case.category, "baseline": base, "r_input": r,
                   "noise": cfg.noise[0], **by_noise[cfg.noise[0]],
                   "tau_mean": float(np.mean([s["mean"] for s in tau])) if tau else None,
                   "tau_mean_se": _se([s["mean"] for s in tau]) if tau else None,
                   "tau_sigma": float(np.mean([s["sigma"] for s in tau])) if tau else None,
                   "tau_bias_sigma": float(np.mean(tb)) if tb else None, "tau_bias_sigma_se": _se(tb),
                   # a tau posterior piled against the shipped spectra's edge (0.03-0.2) is no
                   # measurement: the tables show a bound there, never the grid's edge as a value
                   "tau_contained": bool(all(s.get("contained", True) for s in tau)) if tau else None,
                   "r_contained": bool(all(r_summary(results, c, cfg.noise[0]).get("contained", True) for c in mine)),
                   "realizations": cfg.realizations, "by_noise": by_noise}
            # the paper's numbers are for Planck at r = 0 and 0.1: shown only beside those
            if not cfg.instrument and r in (0.0, 0.1):
                row.update(_fmt_paper(case, r))
            else:
                row.update({k: None for k in _fmt_paper(case, 0.1)})
            rows.append(row)
    return rows


def _r_decimals(rows: list[dict]) -> int:
    """Decimals of the r columns: at least 3, and two significant digits of the smallest sigma."""
    sig = [r["r_sigma"] for r in rows if r.get("r_sigma")]
    return max(3, 1 - math.floor(math.log10(min(sig)))) if sig and min(sig) > 0 else 3


def _tau_cells(ref: dict | None) -> tuple[str, str]:
    """The tau value and bias cells of a row: a bound where the posterior is not contained in the
    shipped spectra's tau range (the edge is the grid's, not the data's)."""
    if ref is None or ref.get("tau_mean") is None:
        return "—", "---"
    if ref.get("tau_contained") is False:
        edge = 0.2 if ref["tau_mean"] > 0.1 else 0.03
        return (f"{'≥' if edge > 0.1 else '≤'} {edge:g} (edge)", "beyond the range")
    return f"{ref['tau_mean']:.3f} ± {ref['tau_sigma']:.3f}", _fmt_bias(ref["tau_bias_sigma"], ref["tau_bias_sigma_se"])


def _fmt(v, nd=3):
    return "" if v is None else f"{v:.{nd}f}"


def _fmt_bias(v, se):
    if v is None:
        return "---"
    return f"{v:+.1f}" + (f" ± {se:.1f}" if se is not None else "")


def _alt_cells(row: dict | None, noise: str) -> str:
    if row is None:
        return "| | "
    c = row["by_noise"][noise]
    dec = max(3, 1 - math.floor(math.log10(c["r_sigma"]))) if c.get("r_sigma") else 3
    return f"| {c['r_mean']:.{dec}f} ± {c['r_sigma']:.{dec}f} | {_fmt_bias(c['r_bias_sigma'], c['r_bias_sigma_se'])} "


#: The total systematic budget on r of a LiteBIRD-class mission (LiteBIRD Collaboration 2023,
#: PTEP 2023 042F01, section 3: delta r < 0.001 for all systematics together), against which a
#: mission study's absolute bias is shown (:func:`mission_table_markdown`).
DELTA_R_REQUIREMENT = 0.001


def mission_table_markdown(rows: list[dict], requirement: float = DELTA_R_REQUIREMENT) -> str:
    """The Table-2 analogue of a mission study (channels other than the paper's Planck): for
    every input r, the recovered r, the bias in sigma and as an absolute delta r (mean over the
    realizations, against the baseline on the same skies), marked where it exceeds the
    requirement; then tau and its bias at the tau likelihood's input r."""
    by = {(r["case"], r["r_input"]): r for r in rows}
    ids = list(dict.fromkeys(r["case"] for r in rows))
    r_ins = sorted({r["r_input"] for r in rows})
    dec = _r_decimals(rows)

    def rr(v: float) -> str:
        return f"{v:.{dec}f}"

    def dr_txt(row) -> str:
        if row is None or row.get("r_delta") is None:
            return "---"
        se = row.get("r_delta_se")
        mark = " ✗" if abs(row["r_delta"]) > requirement else ""
        return f"{row['r_delta']:+.{dec}f}" + (f" ± {se:.{dec}f}" if se is not None else "") + mark

    head = "| Test |" + "".join(f" r (r={r:g}) | bias (σ) | Δr |" for r in r_ins) + " τ | τ bias (σ) |"
    out = [head, "|---|" + "---|---|---|" * len(r_ins) + "---|---|"]
    for cid in ids:
        cells = []
        for r in r_ins:
            row = by.get((cid, r))
            if row is None:
                cells.append(" | | |")
                continue
            detected = r > 0 or row["r_detached"]
            rt = f"{rr(row['r_mean'])} ± {rr(row['r_sigma'])}" if detected else f"< {rr(row['r_upper95'])}"
            cells.append(f" {rt} | {_fmt_bias(row['r_bias_sigma'], row['r_bias_sigma_se'])} | {dr_txt(row)} |")
        ref = next((by[(cid, r)] for r in reversed(r_ins) if (cid, r) in by and by[(cid, r)]["tau_mean"] is not None),
                   by.get((cid, r_ins[-1])))
        tau, tb = _tau_cells(ref)
        out.append(f"| ({cid}) {ref['name']} |" + "".join(cells) + f" {tau} | {tb} |")
    n = rows[0].get("realizations", 1) if rows else 1
    if any(r.get("tau_contained") is False for r in rows):
        out += ["", "τ ≥ 0.2 (edge): in some realization the τ posterior lies against the edge of the shipped "
                "spectra (τ = 0.03-0.2), so no τ or τ bias is given (the mismatch moves τ beyond what fgbias computes)."]
    if any(r.get("r_contained") is False for r in rows):
        out += ["", "r not contained in its grid in some realization: see the cells' r_summary.json."]
    out += ["", f"r and σ: means over {n} realization(s); r_in = 0 shows the 95% upper limit unless zero is "
            f"detached.  Bias: (r − r_baseline)/σ on the same skies, ± its standard error; Δr: r − r_baseline.  "
            f"✗: |Δr| above the requirement δr < {requirement:g} (LiteBIRD, all systematics together)."]
    return "\n".join(out) + "\n"


def study_table_markdown(rows: list[dict], cfg) -> str:
    """The study's table: the paper's layout on the paper's Planck channels, the mission layout
    (:func:`mission_table_markdown`) where the study observes every case with other channels."""
    return mission_table_markdown(rows) if cfg.instrument else table_markdown(rows)


def table_markdown(rows: list[dict]) -> str:
    """The table laid out as the paper's Table 2, ours beside the paper's."""
    by = {(r["case"], r["r_input"]): r for r in rows}
    ids = list(dict.fromkeys(r["case"] for r in rows))
    # the paper's columns are r_in = 0 and 0.1; a study at other inputs (0.001 for LiteBIRD) shows
    # its largest nonzero input in the second
    r_hi = max((r["r_input"] for r in rows if r["r_input"] > 0), default=0.1)
    dec = _r_decimals(rows)

    def rr(v: float) -> str:
        return f"{v:.{dec}f}"

    alts = [k for k in rows[0].get("by_noise", {}) if k != rows[0].get("noise")] if rows else []
    alt_head = "".join(f" | r (r={r_hi:g}): {a} | bias (σ): {a}" for a in alts)
    # with --noise auto the hand-off differs between rows: the most common one is unmarked
    used = [r.get("handoff") for r in rows if r.get("handoff")]
    common = max(set(used), key=used.count) if used else None
    marked = sorted({h for h in used if h != common})
    out = [f"| Test | r (r=0): ours | paper | r (r={r_hi:g}): ours | paper | bias (σ): ours | paper" + alt_head +
           " | τ (τ=0.1): ours | paper | bias (σ): ours | paper |",
           "|---|---|---|---|---|---|---" + "|---|---" * len(alts) + "|---|---|---|---|"]
    for cid in ids:
        r0, r1 = by.get((cid, 0.0)), by.get((cid, r_hi))
        ref = r1 or r0

        def r0_txt(row, paper=False):
            if row is None:
                return ""
            if paper:
                if row["paper_r_mean"] is not None:
                    return f"{row['paper_r_mean']:.3f} ± {row['paper_r_sigma']:.3f}"
                return f"< {row['paper_r_upper95']:.2f}" if row["paper_r_upper95"] is not None else "—"
            if row["r_detached"]:
                return f"{rr(row['r_mean'])} ± {rr(row['r_sigma'])}"
            return f"< {rr(row['r_upper95'])}"

        r1_txt = f"{rr(r1['r_mean'])} ± {rr(r1['r_sigma'])}" if r1 else ""
        r1_pap = f"{r1['paper_r_mean']:.3f} ± {r1['paper_r_sigma']:.3f}" if r1 and r1["paper_r_mean"] is not None else "—"
        tau_txt, tau_bias_txt = _tau_cells(ref)
        tau_pap = f"{ref['paper_tau_mean']:.3f} ± {ref['paper_tau_sigma']:.3f}" if ref["paper_tau_mean"] is not None else "—"
        mark = " †" if ref.get("handoff") and ref["handoff"] != common else ""
        out.append(
            f"| ({cid}) {ref['name']}{mark} | {r0_txt(r0)} | {r0_txt(r0, True)} | {r1_txt} | {r1_pap} "
            f"| {_fmt_bias(r1['r_bias_sigma'], r1['r_bias_sigma_se']) if r1 else ''} | {(r1 or {}).get('paper_r_bias_sigma') or '—'} "
            + "".join(_alt_cells(r1, a) for a in alts) +
            f"| {tau_txt} | {tau_pap} | {tau_bias_txt} "
            f"| {ref.get('paper_tau_bias_sigma') or '—'} |"
        )
    if marked:
        out.append("")
        out.append(f"Hand-off {rows[0].get('noise')}: N is {common}, and {', '.join(marked)} in the rows marked † "
                   f"(indices on patches, where the response at the data biases r low: docs/patches.md section 5).")
    return "\n".join(out) + "\n"


CSV_KEYS = ["case", "name", "r_input", "noise", "handoff", "r_mean", "r_mean_se", "r_sigma", "r_upper95", "r_detached", "r_bias_sigma", "r_bias_sigma_se",
            "r_delta", "r_delta_se", "r_contained", "tau_contained",
            "chi2_per_n",
            "tau_mean", "tau_mean_se", "tau_sigma", "tau_bias_sigma", "tau_bias_sigma_se", "paper_r_mean", "paper_r_sigma",
            "paper_r_upper95", "paper_r_bias_sigma", "paper_tau_mean", "paper_tau_sigma", "paper_tau_bias_sigma",
            "realizations"]


def table_csv(rows: list[dict]) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_KEYS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in CSV_KEYS})
    return buf.getvalue()


# --------------------------------------------------------------------------- the run


def check_output_folder(out: Path, cfg: StudyConfig) -> None:
    """Refuse a folder that holds anything but this study (nothing already there is touched)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"output path exists and is not a folder: {out}")
    marker = out / "study.json"
    if not marker.is_file():
        # the lock file alone is what a run stopped before its first write leaves
        if any(p.name != ".fgbias.lock" for p in out.iterdir()):
            raise ConfigError(f"output folder {out} is not empty and holds no fgbias study; choose another --out")
        return
    try:
        prev = json.loads(marker.read_text())
    except json.JSONDecodeError:
        raise ConfigError(f"output folder {out} has an unreadable study.json; choose another --out") from None
    if prev.get("fingerprint") != cfg.fingerprint:
        raise ConfigError(
            f"output folder {out} holds another study's results (fingerprint {prev.get('fingerprint')}, "
            f"this study {cfg.fingerprint}); choose another --out"
        )


def link_case_folders(out: Path, cells: list[CellTasks], results: dict) -> None:
    """``DIR/cases/<case>/r<r>_real<k>/{sim,separation,likelihood_r,likelihood_tau}`` -> cache entries."""
    import os

    for cell in cells:
        d = out / "cases" / cell.case / f"r{cell.r:g}_real{cell.realization}"
        d.mkdir(parents=True, exist_ok=True)
        for name, task in (("simulation", cell.simulate), ("separation", cell.separate),
                           ("likelihood_r", cell.like_r), ("likelihood_tau", cell.like_tau)):
            if task is None:
                continue
            link = d / name
            # the r likelihood's entry holds every input r's curve: the link is to this cell's
            # folder in it (r_grid.csv directly inside)
            path = r_curve_dir(results, cell) if name == "likelihood_r" else results[task.key].path
            target = os.path.relpath(path, d)
            if link.is_symlink() or link.exists():
                if link.is_symlink() and os.readlink(link) == target:
                    continue
                link.unlink()
            os.symlink(target, link)


def validate_config(cfg: StudyConfig) -> None:
    """ConfigError for a study that cannot run, found before anything is computed or written."""
    from fgbias.io import check_nside

    if isinstance(cfg.realizations, bool) or not isinstance(cfg.realizations, int) or cfg.realizations < 1:
        raise ConfigError(f"--realizations must be at least 1, got {cfg.realizations}")
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {cfg.seed}")
    if cfg.sampler not in ("exact", "gibbs"):
        raise ConfigError(f"unknown sampler {cfg.sampler!r}: choose exact or gibbs")
    # the exact sampler's moments need no draws (0 is allowed, as in `fgbias separate`); Gibbs needs iterations
    least = 0 if cfg.sampler == "exact" else 1
    if isinstance(cfg.samples, bool) or not isinstance(cfg.samples, int) or cfg.samples < least:
        raise ConfigError(f"the number of samples must be an integer >= {least} for the {cfg.sampler} sampler, "
                          f"got {cfg.samples}")
    if not cfg.cases:
        raise ConfigError("no case to run: --cases is empty")
    from fgbias.study.stages import r_label

    if not cfg.r_inputs:
        raise ConfigError("no input r: --r-inputs is empty")
    labels = [r_label(r) for r in cfg.r_inputs]
    if len(set(labels)) != len(labels):
        # one sky, task name and output folder per input r (r0.1_real0, likelihood/r0.1)
        raise ConfigError(f"--r-inputs must be distinct values (as printed to 6 digits), got "
                          f"{','.join(f'{r:g}' for r in cfg.r_inputs)}")
    check_nside(cfg.nside, 4, 64)
    if cfg.tau_at not in ("table", "every"):
        raise ConfigError(f"tau_at must be table (the largest input r only) or every (each input r), got {cfg.tau_at!r}")
    if cfg.instrument:
        from fgbias.instrument import combine

        combine(list(cfg.instrument))  # an unknown preset or a bad file: one line, before anything runs
    cases = {c.id: c for c in resolve_cases(cfg.cases, cfg.instrument)}
    for pair in cfg.pairs:
        parts = pair.split(":") if isinstance(pair, str) else []
        if len(parts) != 2 or not all(parts):
            raise ConfigError(f"a pair must read X:Y (a case and its twin), got {pair!r}")
        for cid in parts:
            if cid not in cases:
                raise ConfigError(f"pair {pair}: case {cid} is not in the study")
            if cases[cid].baseline is None:
                raise ConfigError(f"pair {pair}: case {cid} is a baseline (it has no bias to pair)")
    for key, value in cfg.joint_options:
        if key not in JOINT_DEFAULTS:
            raise ConfigError(f"joint_options has an unknown option {key!r} (known: {', '.join(JOINT_DEFAULTS)})")
        if isinstance(value, bool) or not isinstance(value, int) or value < JOINT_LEAST[key]:
            raise ConfigError(f"joint_options {key} must be an integer >= {JOINT_LEAST[key]}, got {value!r}")
    for cid, case in cases.items():
        tn = case.simulation.dust.temperature_nside
        if tn is not None and tn > cfg.nside:
            raise ConfigError(f"case {cid}: dust temperature_nside {tn} is above the study's Nside {cfg.nside}")
        # a parameter per region (fgbias.separation.global_fit): regions hold whole index patches,
        # and each region has its own model, so the exact sampler and no joint posterior
        g = case.model.global_nside
        if g is not None:
            if g > (case.model.nside_beta or cfg.nside):
                raise ConfigError(f"case {cid}: global_nside {g} is above its parameters' Nside "
                                  f"{case.model.nside_beta or cfg.nside}")
            if cfg.sampler != "exact":
                raise ConfigError(f"case {cid} fits a parameter per region (global_nside): set sampler = \"exact\"")
        if cfg.joint and case.model.global_params:
            raise ConfigError(f"case {cid}: {joint_refusal(case.model.global_params)}")
    if cfg.joint:
        if cfg.sampler != "exact":
            raise ConfigError("the joint posterior is built on the exact sampler's grids: set sampler = \"exact\"")
        for cid, case in cases.items():
            if case.model.nside_beta not in (None, cfg.nside):
                raise ConfigError(f"the joint posterior needs per-pixel indices; case {cid} has nside_beta "
                                  f"{case.model.nside_beta}")
    for pair in cfg.compare:
        parts = pair.split(":") if isinstance(pair, str) else []
        if len(parts) != 2 or not all(parts) or parts[0] == parts[1]:
            raise ConfigError(f"a compare pair must read X:Y (two cases on one sky), got {pair!r}")
        for cid in parts:
            if cid not in cases:
                raise ConfigError(f"compare {pair}: case {cid} is not in the study")
        if cases[parts[0]].simulation != cases[parts[1]].simulation:
            raise ConfigError(f"compare {pair}: cases {parts[0]} and {parts[1]} simulate different skies (a model "
                              f"comparison needs the same data)")
    firsts = {p.split(":")[0] for p in cfg.pairs}
    for key, value in cfg.pairs_given:
        if key not in firsts:
            raise ConfigError(f"pairs_given names {key}, which is the X of no pair")
        if not math.isfinite(value):
            raise ConfigError(f"pairs_given {key} must be a finite bias in sigma, got {value}")


def run_paper(out: Path, cfg: StudyConfig, executor: str = "local", workers: int | None = None,
              scheduler: str | None = None, progress: bool = True) -> dict:
    """Run (or resume) the study into ``out``; returns the table rows and timings.

    Everything is validated first (the configuration, the executor settings, the output
    folder), so that a bad value leaves nothing behind; the folder is then locked
    (:func:`fgbias.atomic.folder_lock`) so that a second run on it is refused at once.
    """
    from fgbias.atomic import folder_lock
    from fgbias.study.executors import resolve_executor

    out = Path(out)
    t_start = time.perf_counter()
    validate_config(cfg)
    resolve_executor(executor, workers, scheduler)
    check_output_folder(out, cfg)
    tasks, cells = build_tasks(cfg)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot create the study folder {out}: {err.strerror or err}") from None
    with folder_lock(out, "study folder"):
        check_output_folder(out, cfg)  # again: another run may have written it while we waited for the lock
        return _run_locked(out, cfg, tasks, cells, executor, workers, scheduler, progress, t_start)


def _run_locked(out, cfg, tasks, cells, executor, workers, scheduler, progress, t_start) -> dict:
    """The study proper, run while this process holds the lock of ``out``."""
    from fgbias.atomic import atomic_write_json, atomic_write_text
    from fgbias.io import provenance
    from fgbias.study.cache import ResultCache
    from fgbias.study.ensemble import ensemble_markdown, ensemble_statistics
    from fgbias.study.executors import run_tasks, stage_timings
    from fgbias.study.figures import make_figures
    from fgbias.study.report import write_report
    from fgbias.study.studyformat import study_toml

    atomic_write_json(out / "study.json", {"fingerprint": cfg.fingerprint, "config": cfg.as_dict()})
    # the study as run, every key explicit: `fgbias paper --study DIR/study.resolved.toml` runs it again
    atomic_write_text(out / "study.resolved.toml", study_toml(cfg))
    t0 = time.perf_counter()
    results = run_tasks(tasks, ResultCache(out / "cache"), executor=executor, workers=workers, scheduler=scheduler,
                        progress=progress)
    t_tasks = time.perf_counter() - t0
    rows = aggregate(cfg, cells, results)
    atomic_write_json(out / "table.json", rows)
    atomic_write_text(out / "table.md", study_table_markdown(rows, cfg))
    atomic_write_text(out / "table.csv", table_csv(rows))
    ens = ensemble_statistics(cfg, cells, results, {row["case"]: row["baseline"] for row in rows})
    atomic_write_json(out / "ensemble.json", ens)
    atomic_write_text(out / "ensemble.md", ensemble_markdown(ens))
    if cfg.realizations >= 2:
        from fgbias.study.ensemble import realization_markdown

        # Table 2 with every number's realization error (the paper's had one realization)
        atomic_write_text(out / "table_realizations.md", realization_markdown(rows, ens))
    if cfg.pairs:
        from fgbias.study.ensemble import paired_markdown, paired_statistics

        baselines = {row["case"]: row["baseline"] for row in rows}
        paired = paired_statistics(cfg, cells, results, baselines)
        atomic_write_json(out / "paired.json", paired)
        atomic_write_text(out / "paired.md", paired_markdown(paired))
    from fgbias.study.ensemble import comparison_markdown, comparison_pairs, comparison_statistics

    compared = comparison_pairs(cfg, {c.id: c for c in resolve_cases(cfg.cases, cfg.instrument)})
    comparison = []
    if compared:
        comparison = comparison_statistics(cfg, cells, results, {row["case"]: row["baseline"] for row in rows},
                                           compared)
        atomic_write_json(out / "comparison.json", comparison)
        atomic_write_text(out / "comparison.md", comparison_markdown(comparison))
    link_case_folders(out, cells, results)
    t1 = time.perf_counter()
    figures = make_figures(out, cfg, cells, results, comparison)
    t_fig = time.perf_counter() - t1
    stages = stage_timings(tasks, results)
    timings = {"tasks_wall_s": t_tasks, "figures_wall_s": t_fig, "stages": stages,
               "executor": executor, "workers": workers, "total_wall_s": time.perf_counter() - t_start}
    prov = provenance(study=cfg.as_dict(), fingerprint=cfg.fingerprint)
    atomic_write_json(out / "provenance.json", {**prov, "timings": timings})
    write_report(out, rows, figures, prov, timings, study_table_markdown(rows, cfg), cfg.as_dict())
    return {"rows": rows, "timings": timings, "figures": figures, "ensemble": ens}
