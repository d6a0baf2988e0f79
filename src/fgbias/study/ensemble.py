"""Ensemble statistics of a study: is r unbiased, are its intervals calibrated (issue 8)?

For every (case, input r, hand-off) of a study with N realizations (``fgbias paper
--realizations N --noise response,marginal --cases 1,2``), from the per-realization r summaries
(:mod:`fgbias.likelihood.summary`) and diagnostics (:mod:`fgbias.study.diagnostics`):

``r_mean``, ``r_mean_se``, ``r_scatter``
    mean over realizations of the posterior mean of r, its standard error
    ``scatter / sqrt(N)``, and the scatter (sample standard deviation, ddof = 1);
``r_ml``, ``r_ml_se``, ``r_ml_scatter``
    the same for the maximum-likelihood r (unrestricted by the r >= 0 prior, hence unbiased at
    r = 0 when the likelihood is);
``sigma_mean``
    mean posterior standard deviation; ``bias_in_sigma = (r_mean - r_in) / sigma_mean``;
``coverage68``, ``coverage95``
    fraction of realizations whose central 68% / 95% posterior interval contains r_in (only
    for r_in > 0: with the prior r >= 0 a central interval never contains 0), and the same for
    the likelihood-ratio intervals (``lr_coverage68``, ``lr_coverage95``, any r_in); binomial
    standard error at the nominal rate ``sqrt(p (1 - p) / N)``;
``r_upper95``, ``r_upper95_se``
    (r_in = 0) mean 95% upper limit on r (flat prior r >= 0) and its standard error;
``spurious_2sigma``
    (r_in = 0) fraction of realizations with a 2-sigma detection (``detection_sigma >= 2``, the
    lower end of the 95% likelihood-ratio interval above 0), nominally 2.3% for a Gaussian
    likelihood, with its binomial error;
``chi2_per_n``
    mean and standard error of the map's chi2/n under ``S(r_in) + N`` (expected
    ``1 +- sqrt(2/n)`` per realization);
``z2_bins``
    the mean over realizations of the standardized residuals' ``<z^2>`` per foreground S/N bin;
``checks``
    the acceptance of issue 8 evaluated on these numbers: ``unbiased_ml`` (|r_ml - r_in| < 2 SE
    and < 0.2 sigma; r_in > 0) and the same for the posterior mean (``unbiased_mean``, which a
    perfectly calibrated likelihood fails at low signal-to-noise: the prior r >= 0 pushes it up),
    ``coverage68_ok`` (within 2 binomial SE of 0.68), ``spurious_ok`` (r_in = 0: at most 5%
    within 2 binomial SE), ``chi2_ok`` (mean chi2/n within its per-map scatter sqrt(2/n) of 1;
    ``chi2_per_n_se`` gives the ensemble's resolution beyond that), and ``residual_r_ok`` (the
    coherent residual's predicted ML shift below 0.2 sigma) where ``residual`` is given;
``index``
    the spectral parameters against the truth (:func:`fgbias.study.diagnostics.index_recovery`),
    pooled over the realizations: units near a support bound (``near_bound`` of
    ``n_units``), the (unit, parameter) pairs beyond 3 posterior sigma (``n_far3`` of ``n_z``,
    against the chance rate :data:`FAR3_CHANCE` with the Poisson probability of at least that
    many, ``far3_p``), the largest ``|z|``, the mean bias of each parameter with its standard
    error, and the CMB residual rms per Stokes parameter (``rms_q_uK``, ``rms_u_uK``) with, for
    a case whose baseline shares its sky, the paired difference from the baseline's
    (``rms_*_minus_baseline``: negative where this fit leaves the smaller CMB error);
``residual``
    (the study's first hand-off, 3 or more realizations) the coherent residual of the (case,
    r_in): the ensemble mean of ``m - CMB``, its chi2 against ``N_bar / N`` (``chi2_per_dof``,
    ``p_value``), and the ML r shift it predicts with its jackknife error (``delta_r``,
    ``delta_r_se``; :mod:`fgbias.likelihood.residual`), to set beside the measured ``r_ml - r_in``:
    a bias the residual explains is a map error that every realization shares.
"""

from __future__ import annotations

import math

import numpy as np

#: Nominal rate of spurious detections tolerated (issue 8) and the coverage tested.
SPURIOUS_MAX = 0.05
#: Two-sided probability of |z| > 3 for a Gaussian posterior.
FAR3_CHANCE = 0.0027


def _mean_se(v) -> tuple[float, float | None, float | None]:
    v = np.asarray(v, dtype=float)
    if v.size < 2:
        return float(v.mean()), None, None
    sd = float(np.std(v, ddof=1))
    return float(v.mean()), sd / math.sqrt(v.size), sd


def _inside(interval, x: float) -> bool:
    lo, hi = interval
    lo = -math.inf if lo is None else lo
    hi = math.inf if hi is None else hi
    return bool(lo <= x <= hi)


def cell_statistics(r_in: float, summaries: list[dict], diagnostics: list[dict], residual: dict | None = None) -> dict:
    """Ensemble statistics of one (case, r_in, hand-off) from its N per-realization records and,
    when given, the coherent residual of its realizations (:func:`fgbias.study.stages.residual_task`)."""
    n = len(summaries)
    out: dict = {"realizations": n, "r_input": r_in}
    out["r_mean"], out["r_mean_se"], out["r_scatter"] = _mean_se([s["mean"] for s in summaries])
    out["r_ml"], out["r_ml_se"], out["r_ml_scatter"] = _mean_se([s["ml"] for s in summaries])
    out["sigma_mean"] = float(np.mean([s["sigma"] for s in summaries]))
    out["bias_in_sigma"] = (out["r_mean"] - r_in) / out["sigma_mean"]
    out["ml_bias_in_sigma"] = (out["r_ml"] - r_in) / out["sigma_mean"]

    def rate(flags, p0):
        k = float(np.mean(flags))
        return k, math.sqrt(p0 * (1 - p0) / n)

    for p0, key in ((0.68, "68"), (0.95, "95")):
        out[f"lr_coverage{key}"], out[f"coverage{key}_se"] = rate(
            [_inside(s[f"lr_interval{key}"], r_in) for s in summaries], p0)
        if r_in > 0:
            out[f"coverage{key}"] = rate([_inside(s[f"interval{key}"], r_in) for s in summaries], p0)[0]
    if r_in == 0:
        out["spurious_2sigma"], out["spurious_2sigma_se"] = rate([s["detection_sigma"] >= 2.0 for s in summaries],
                                                                  SPURIOUS_MAX)
        # the 95% upper limit a null sky gives (flat prior r >= 0), to set beside a requirement
        # such as LiteBIRD's delta r < 0.001
        out["r_upper95"], out["r_upper95_se"], out["r_upper95_scatter"] = _mean_se(
            [s["upper95"] for s in summaries])
    bins = []
    if diagnostics:  # none for the joint posterior: it has no hand-off covariance to calibrate
        out["chi2_per_n"], out["chi2_per_n_se"], out["chi2_per_n_scatter"] = _mean_se(
            [d["chi2_per_n"] for d in diagnostics])
        out["chi2_per_n_expected_sd"] = diagnostics[0]["chi2_per_n_expected_sd"]
        out["z2_mean"] = float(np.mean([d["z2_mean"] for d in diagnostics]))
    for j, b in enumerate(diagnostics[0]["z2_bins"] if diagnostics else []):
        vals = [d["z2_bins"][j]["z2_mean"] for d in diagnostics if d["z2_bins"][j]["z2_mean"] is not None]
        zs = [d["z2_bins"][j]["z_mean"] for d in diagnostics if d["z2_bins"][j]["z_mean"] is not None]
        bins.append({"snr_lo": b["snr_lo"], "snr_hi": b["snr_hi"],
                     "count_per_map": float(np.mean([d["z2_bins"][j]["count"] for d in diagnostics])),
                     "z2_mean": float(np.mean(vals)) if vals else None, "z_mean": float(np.mean(zs)) if zs else None})
    out["z2_bins"] = bins
    checks = {}
    if n >= 2:
        if r_in > 0:
            # the ML r is the estimator a calibrated likelihood makes unbiased; the posterior mean
            # under the prior r >= 0 sits above the input even then (+0.4 sigma at Nside 16, see
            # docs/handoff.md), so its check is reported beside, not instead
            for key, est in (("unbiased_ml", "r_ml"), ("unbiased_mean", "r_mean")):
                err = abs(out[est] - r_in)
                checks[key] = bool(err < 2 * out[f"{est}_se"] and err < 0.2 * out["sigma_mean"])
            checks["coverage68_ok"] = bool(abs(out["coverage68"] - 0.68) <= 2 * out["coverage68_se"])
        else:
            checks["spurious_ok"] = bool(out["spurious_2sigma"] <= SPURIOUS_MAX + 2 * out["spurious_2sigma_se"])
        # "within its expected scatter": the per-map standard deviation sqrt(2/n)
        if diagnostics:
            checks["chi2_ok"] = bool(abs(out["chi2_per_n"] - 1.0) < out["chi2_per_n_expected_sd"])
    if diagnostics and all("index" in d for d in diagnostics):
        out["index"] = index_statistics(diagnostics)
    if residual is not None:
        out["residual"] = dict(residual)
        # the shift a shared map error predicts, against the same 0.2 sigma as the ML bias
        checks["residual_r_ok"] = bool(abs(residual["delta_r"]) < 0.2 * out["sigma_mean"])
    out["checks"] = checks
    return out


def index_statistics(diagnostics: list[dict]) -> dict:
    """The ``index`` record of :func:`cell_statistics` from the per-realization diagnostics."""
    from scipy.stats import poisson

    idx = [d["index"] for d in diagnostics]
    n_z, n_far3 = sum(i["n_z"] for i in idx), sum(i["n_far3"] for i in idx)
    expected = FAR3_CHANCE * n_z
    out = {"n_units": sum(i["n_units"] for i in idx),
           "near_bound": sum(i["near_bound"] or 0 for i in idx) if all(i["near_bound"] is not None for i in idx) else None,
           "n_z": n_z, "n_far3": n_far3, "far3_expected": expected,
           "far3_p": float(poisson.sf(n_far3 - 1, expected)) if n_far3 > 0 and expected > 0 else 1.0,
           "max_abs_z": max((i["max_abs_z"] for i in idx), default=0.0)}
    out["bias"] = {}
    for name in idx[0]["bias"]:
        m, se, _ = _mean_se([i["bias"][name] for i in idx])
        out["bias"][name] = {"mean": m, "se": se}
    for key in ("rms_q_uK", "rms_u_uK"):
        out[key], out[key + "_se"], _ = _mean_se([d[key] for d in diagnostics])
    return out


def ensemble_statistics(cfg, cells, results, baselines: dict[str, str | None] | None = None) -> list[dict]:
    """One record per (case, input r, hand-off) of a study (see the module docstring).

    ``baselines`` (each case id's baseline id) adds, for a case whose baseline is in the study
    and shares its sky, the paired CMB-residual rms differences to its ``index`` record.
    """
    from fgbias.study.stages import r_summary

    by = {(c.case, c.r, c.realization): c for c in cells}
    out = []
    for r in cfg.r_inputs:
        # the cells' case ids, in the study's order (a case TOML is keyed by the id it declares)
        for cid in dict.fromkeys(c.case for c in cells):
            mine = [by[(cid, r, k)] for k in range(cfg.realizations)]
            for noise in cfg.noise:
                summ = [r_summary(results, c, noise) for c in mine]
                diag = [results[c.diagnose_by[noise].key].summary for c in mine]
                task = mine[0].residual
                res = results[task.key].summary if task is not None and noise == cfg.noise[0] else None
                rec = {"case": cid, "noise": noise, "handoff": mine[0].like_r_by[noise].params["noise"],
                       **cell_statistics(float(r), summ, diag, res)}
                base = (baselines or {}).get(cid)
                if "index" in rec and base is not None and (base, r, 0) in by:
                    theirs = [by[(base, r, k)] for k in range(cfg.realizations)]
                    # paired only on the same sky: the same simulation task, realization by realization
                    if all(a.simulate.key == b.simulate.key for a, b in zip(mine, theirs)):
                        bd = [results[c.diagnose_by[noise].key].summary for c in theirs]
                        for key in ("rms_q_uK", "rms_u_uK"):
                            m, se, _ = _mean_se([a[key] - b[key] for a, b in zip(diag, bd)])
                            rec["index"][key + "_minus_baseline"], rec["index"][key + "_minus_baseline_se"] = m, se
                out.append(rec)
            if cfg.joint:
                # the joint posterior beside the hand-offs, on the same skies (its own separation)
                summ = [r_summary(results, c, "joint") for c in mine]
                d = [x["diagnostics"] for x in summ]
                rec = {"case": cid, "noise": "joint", "handoff": "joint", **cell_statistics(float(r), summ, [])}
                rec["chain"] = {"ess_median": float(np.median([x["ess"] for x in d])),
                                "rhat_max": float(np.max([x["rhat"] for x in d])),
                                "mc_se_over_sigma_median": float(np.median([x["mc_se_mean"] / q["sigma"]
                                                                            for x, q in zip(d, summ)])),
                                "all_contained": bool(all(x["contained"] for x in d))}
                base = (baselines or {}).get(cid)
                if base is not None and (base, r, 0) in by:
                    # the table's bias, with the joint posterior of both: (mean - mean_baseline) / sigma
                    theirs = [r_summary(results, by[(base, r, k)], "joint") for k in range(cfg.realizations)]
                    b = [(q["mean"] - t["mean"]) / q["sigma"] for q, t in zip(summ, theirs)]
                    rec["bias_vs_baseline"], rec["bias_vs_baseline_se"], _ = _mean_se(b)
                out.append(rec)
    return out


def _f(v, fmt="{:.3f}") -> str:
    return "—" if v is None else fmt.format(v)


def _r_format(sigma: float) -> str:
    """Decimals for r values: two significant digits of the posterior width, at least four
    (0.0312 at Planck noise, 0.000391 at LiteBIRD's)."""
    if not (sigma > 0 and math.isfinite(sigma)):
        return "{:.4f}"
    return "{:.%df}" % max(4, 1 - math.floor(math.log10(sigma)))


def _handoff(s: dict) -> str:
    """The hand-off asked for, and the one used where they differ (``auto -> response_sim``)."""
    used = s.get("handoff", s["noise"])
    return s["noise"] if used == s["noise"] else f"{s['noise']} → {used}"


def ensemble_markdown(stats: list[dict]) -> str:
    """The ensemble statistics as two Markdown tables (r, then the residuals by foreground S/N)."""
    lines = ["| case | r_in | hand-off | N | <r> ± SE | scatter | <σ> | bias/σ | <r_ML> ± SE | 68% cov. | 95% cov. "
             "| LR 68% | spurious 2σ | 95% UL | χ²/n ± SE | checks |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in stats:
        checks = ", ".join(f"{k} {'✓' if v else '✗'}" for k, v in s["checks"].items())
        rf = _r_format(s["sigma_mean"])
        lines.append(
            f"| {s['case']} | {s['r_input']:g} | {_handoff(s)} | {s['realizations']} "
            f"| {rf.format(s['r_mean'])} ± {_f(s['r_mean_se'], rf)} | {_f(s['r_scatter'], rf)} | {rf.format(s['sigma_mean'])} "
            f"| {s['bias_in_sigma']:+.2f} | {rf.format(s['r_ml'])} ± {_f(s['r_ml_se'], rf)} "
            f"| {_f(s.get('coverage68'), '{:.2f}')} | {_f(s.get('coverage95'), '{:.2f}')} | {s['lr_coverage68']:.2f} "
            f"| {_f(s.get('spurious_2sigma'), '{:.2f}')} | {_f(s.get('r_upper95'), rf)} "
            f"| {_f(s.get('chi2_per_n'), '{:.4f}')} ± {_f(s.get('chi2_per_n_se'), '{:.4f}')} "
            f"| {checks} |")
    with_chain = [s for s in stats if s.get("chain")]
    if with_chain:
        lines += ["", "The joint posterior's chains (Gibbs over indices, CMB map and r; fgbias.likelihood.joint): "
                  "effective sample size of the conditional mean of r (median over realizations), largest R-hat, "
                  "Monte-Carlo error of the mean over sigma (median):", "",
                  "| case | r_in | N | ESS | R-hat max | MC error / σ | contained | bias against the baseline's joint (σ) |",
                  "|---|---|---|---|---|---|---|---|"]
        for s in with_chain:
            c = s["chain"]
            b = ("—" if s.get("bias_vs_baseline") is None else
                 f"{s['bias_vs_baseline']:+.2f} ± {_f(s.get('bias_vs_baseline_se'), '{:.2f}')}")
            lines.append(f"| {s['case']} | {s['r_input']:g} | {s['realizations']} | {c['ess_median']:.0f} "
                         f"| {c['rhat_max']:.3f} | {c['mc_se_over_sigma_median']:.3f} | {'yes' if c['all_contained'] else 'no'} "
                         f"| {b} |")
    edges = next((s["z2_bins"] for s in stats if s.get("z2_bins")), [])
    head = " | ".join(f"S/N {b['snr_lo']:g}-{b['snr_hi']:g}" for b in edges)
    lines += ["", "Mean z² of the CMB map's standardized residuals (m - truth)/sqrt(N), by foreground S/N "
              "(1 = calibrated; elements per map in brackets):", "",
              f"| case | r_in | hand-off | all | {head} |", "|---|---|---|---|" + "---|" * len(edges)]
    for s in stats:
        if "z2_mean" not in s:
            continue  # the joint posterior: no hand-off covariance
        cells = " | ".join(f"{_f(b['z2_mean'])} ({b['count_per_map']:.0f})" for b in s["z2_bins"])
        lines.append(f"| {s['case']} | {s['r_input']:g} | {_handoff(s)} | {s['z2_mean']:.3f} | {cells} |")
    with_idx = [s for s in stats if s.get("index") and s["index"]["n_z"]]
    if with_idx:
        lines += ["", "Spectral indices against the truth, per separation unit, pooled over the realizations "
                  "(fgbias.study.diagnostics.index_recovery): units whose index lies within one prior sigma of a "
                  "support bound; (unit, parameter) pairs beyond 3 posterior sigma from the truth (a patch's truth is "
                  "its pixels' mean), against the 0.27% of chance with the Poisson probability of at least that many; "
                  "the mean index bias ± SE; the CMB residual rms (uK_CMB) ± SE and its paired difference from the "
                  "baseline on the same sky:", "",
                  "| case | r_in | N | near bound | > 3σ (expected; P) | max abs z | index bias ± SE | rms Q | rms U "
                  "| rms Q − baseline | rms U − baseline |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        seen = set()
        for s in with_idx:
            if (s["case"], s["r_input"]) in seen:
                continue  # one row per separation: the indices do not depend on the hand-off
            seen.add((s["case"], s["r_input"]))
            q = s["index"]
            nb = "—" if q["near_bound"] is None else f"{q['near_bound']} of {q['n_units']}"
            bias = "; ".join(f"{k} {v['mean']:+.4f} ± {_f(v['se'], '{:.4f}')}" for k, v in q["bias"].items())
            diff = [f"{q[k]:+.5f} ± {_f(q.get(k + '_se'), '{:.5f}')}" if k in q else "—"
                    for k in ("rms_q_uK_minus_baseline", "rms_u_uK_minus_baseline")]
            lines.append(f"| {s['case']} | {s['r_input']:g} | {s['realizations']} | {nb} "
                         f"| {q['n_far3']}/{q['n_z']} ({q['far3_expected']:.1f}; {q['far3_p']:.2g}) | {q['max_abs_z']:.2f} "
                         f"| {bias} | {q['rms_q_uK']:.4f} ± {_f(q['rms_q_uK_se'], '{:.4f}')} "
                         f"| {q['rms_u_uK']:.4f} ± {_f(q['rms_u_uK_se'], '{:.4f}')} | {diff[0]} | {diff[1]} |")
    with_res = [s for s in stats if s.get("residual")]
    if with_res:
        lines += ["", "Coherent residual: the ensemble mean of m - CMB (the map error every realization shares), its "
                  "chi² against N/N_real, and the ML r shift it predicts to first order (fgbias.likelihood.residual; "
                  "± jackknife), beside the measured bias of the ML r; then the same residual's shift and the Fisher "
                  "σ(r) in the harmonic f_sky approximation of fgbuster-style forecasts (fgbias.likelihood.harmonic: "
                  "pseudo-spectra / f_sky, white noise at the mean variance), each over the pixel likelihood's:", "",
                  "| case | r_in | hand-off | N | rms (uK) | χ²/dof | p | predicted Δr_ML ± SE | measured r_ML − r_in ± SE "
                  "| predicted / σ | harmonic Δr | harmonic / pixel Δr | harmonic / pixel Fisher σ(r) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in with_res:
            q = s["residual"]
            # shifts far below sigma: two significant digits each, whatever their size
            se = "—" if q["delta_r_se"] is None else f"{q['delta_r_se']:.1e}"
            lines.append(f"| {s['case']} | {s['r_input']:g} | {_handoff(s)} | {q['realizations']} | {q['rms_uK']:.4f} "
                         f"| {q['chi2_per_dof']:.3f} | {q['p_value']:.1e} | {q['delta_r']:+.2e} ± {se} "
                         f"| {s['r_ml'] - s['r_input']:+.2e} ± {_f(s['r_ml_se'], '{:.1e}')} "
                         f"| {q['delta_r'] / s['sigma_mean']:+.2f} | {_harmonic_cells(q)} |")
    return "\n".join(lines) + "\n"


def _harmonic_cells(q: dict) -> str:
    """The harmonic approximation's Δr, and its ratios to the pixel likelihood's Δr and Fisher σ(r)."""
    h = q.get("harmonic")
    if not h:
        return "— | — | —"
    ratio = f"{h['delta_r'] / q['delta_r']:.2f}" if q["delta_r"] else "—"
    return f"{h['delta_r']:+.2e} | {ratio} | {h['sigma_r'] / q['fisher_sigma_r']:.3f}"


# --------------------------------------------------------------------------- paired mitigations


def paired_from_biases(bx: np.ndarray, by: np.ndarray, given: float | None = None) -> dict:
    """Paired statistics of two cases' per-realization biases (in sigma) on the same maps.

    ``bias_x``/``bias_y`` mean, SE (``scatter / sqrt(N)``) and scatter (ddof 1); the paired
    reduction ``b_x - b_y`` and ratio ``b_y / b_x`` the same way; their correlation; the least
    squares line of ``b_y`` on ``b_x`` with its residual scatter (ddof 2) and, with ``given``,
    its prediction of ``b_y`` for a realization whose ``b_x`` is ``given``.
    """
    bx, by = np.asarray(bx, dtype=float), np.asarray(by, dtype=float)
    n = bx.size

    def stat(v: np.ndarray) -> dict:
        sd = float(np.std(v, ddof=1)) if n > 1 else None
        return {"mean": float(np.mean(v)), "se": sd / math.sqrt(n) if sd is not None else None, "scatter": sd}

    out = {"realizations": int(n), "bias_x": stat(bx), "bias_y": stat(by), "reduction": stat(bx - by),
           "ratio": stat(by / bx), "per_realization": {"bias_x": bx.tolist(), "bias_y": by.tolist()}}
    if n > 2:
        slope, icpt = np.polyfit(bx, by, 1)
        out.update(correlation=float(np.corrcoef(bx, by)[0, 1]), slope=float(slope), intercept=float(icpt),
                   residual_scatter=float(np.std(by - (slope * bx + icpt), ddof=2)))
        if given is not None:
            out["given"] = {"bias_x": float(given), "bias_y_predicted": float(slope * given + icpt),
                            "scatter": out["residual_scatter"]}
    return out


def realization_biases(cfg, by: dict, results: dict, cid: str, base: str, r: float) -> np.ndarray:
    """The table's bias of case ``cid`` against ``base`` in each realization, in ``cid``'s sigma:
    ``(mean_cid - mean_base) / sigma_cid`` (first hand-off); ``by``: (case, r, realization) -> cell."""
    from fgbias.study.stages import r_summary

    out = []
    for k in range(cfg.realizations):
        s, b = r_summary(results, by[(cid, r, k)]), r_summary(results, by[(base, r, k)])
        out.append((s["mean"] - b["mean"]) / s["sigma"])
    return np.asarray(out)


def paired_statistics(cfg, cells, results, baselines: dict[str, str | None]) -> list[dict]:
    """One record per input r and pair ``X:Y`` of ``cfg.pairs`` (the study's first hand-off).

    The paper compares a case and its mitigated twin on one simulation ("reduced from more than
    2 sigma to 1 sigma", section 5.1); a study holds the same pairing in every realization, since X
    and Y share every map and differ in the model.  The per-realization bias is the table's,
    ``(mean_case - mean_baseline) / sigma_case`` against the case's baseline on the same
    realization; :func:`paired_from_biases` gives the statistics, with ``cfg.pairs_given[X]``
    as the bias of X at which Y is predicted.  ``baselines``: each case id's baseline id.
    """
    by = {(c.case, c.r, c.realization): c for c in cells}

    def biases(cid: str, r: float) -> np.ndarray:
        return realization_biases(cfg, by, results, cid, baselines[cid], r)

    records = []
    for r in cfg.r_inputs:
        for pair in cfg.pairs:
            x, y = pair.split(":")
            rec = paired_from_biases(biases(x, r), biases(y, r), dict(cfg.pairs_given).get(x))
            records.append({"r_input": float(r), "pair": pair, "x": x, "y": y, "noise": cfg.noise[0], **rec})
    return records


def paired_markdown(records: list[dict]) -> str:
    """The paired statistics as a Markdown table (biases in sigma of r)."""

    def ms(s: dict) -> str:
        return f"{s['mean']:+.2f}" + (f" ± {s['se']:.2f} ({s['scatter']:.2f})" if s["se"] is not None else "")

    lines = ["Per-realization bias of r in sigma against each case's baseline on the same maps; mean ± SE "
             "(scatter) over the realizations.", "",
             "| r_in | pair X:Y | N | bias X | bias Y | X − Y | Y / X | correlation | Y where X = v |",
             "|---|---|---|---|---|---|---|---|---|"]
    for rec in records:
        g = rec.get("given")
        pred = f"{g['bias_y_predicted']:+.2f} ± {g['scatter']:.2f} (v = {g['bias_x']:+.2f})" if g else "—"
        corr = f"{rec['correlation']:.2f}" if "correlation" in rec else "—"
        lines.append(f"| {rec['r_input']:g} | {rec['pair']} | {rec['realizations']} | {ms(rec['bias_x'])} "
                     f"| {ms(rec['bias_y'])} | {ms(rec['reduction'])} | {ms(rec['ratio'])} | {corr} | {pred} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- model comparison

#: An analyst flags a fit whose total chi^2 has a p-value below this (for its n data).
CHI2_P_FLAG = 0.01
#: ln Z_Y - ln Z_X above this is a decisive preference for Y (Kass & Raftery 1995: 2 ln B > 10,
#: "very strong"); the adaptive choice takes Y where the evidence says so.
EVIDENCE_DECISIVE = 5.0


def comparison_pairs(cfg, cases: dict) -> list[tuple[str, str, str]]:
    """The (X, Y, why) pairs of the model-comparison output: every case against its baseline
    where the two share the sky (same simulation: the baseline is the matched fit of that sky),
    then the study's ``compare`` pairs ``X:Y`` (Y another model of X's sky, e.g. X with the
    curvature fitted).  ``cases``: id -> CaseConfig."""
    out = []
    for cid, case in cases.items():
        base = case.baseline
        if base in cases and cases[base].simulation == case.simulation:
            out.append((cid, base, "baseline"))
    # a case on another sky than its baseline's (a wrong SED, an extra component) has no matched
    # fit of its own sky; its baseline, the matched fit of the same CMB and noise, gives the chi2
    # that the mismatch costs (an oracle number: an analyst has no such fit), never an evidence
    # (only with the same channels: F3's extra bands are other data, and its chi2 counts more of them)
    for cid, case in cases.items():
        base = case.baseline
        if (base in cases and cases[base].simulation != case.simulation
                and cases[base].simulation.instrument == case.simulation.instrument):
            out.append((cid, base, "same_noise"))
    for pair in cfg.compare:
        x, y = pair.split(":")
        if (x, y) not in {(a, b) for a, b, _ in out}:
            out.append((x, y, "compare"))
    return out


def comparison_statistics(cfg, cells, results, baselines: dict[str, str | None],
                          pairs: list[tuple[str, str, str]]) -> list[dict]:
    """Would a goodness-of-fit check have caught a mismatch?  One record per input r and pair.

    For X (the fit under test) and Y (another model of the same sky, the matched one for a
    baseline pair), per realization, from their separations (:func:`fgbias.study.diagnostics.fit_summary`):

    * ``delta_chi2 = chi2_X - chi2_Y`` (total posterior-mean chi^2), mean ± SE over the
      realizations, also in units of the chi^2's own scatter ``sqrt(2 n)`` (``delta_chi2_sigma``)
      with its one-sided normal p-value: how far the mismatch moves the statistic an analyst
      compares with its expectation;
    * the analyst's own check on X alone: the p-value of ``chi2_X`` for ``n`` data (median over
      realizations) and the fraction flagged, ``p < CHI2_P_FLAG``; beside it Y's excess in sigma,
      which says whether the expectation ``n`` holds for a matched fit;
    * ``delta_ln_z = ln Z_Y - ln Z_X`` (the exact sampler's evidences; None where the two
      models' amplitudes or amplitude priors differ, since each evidence is per unit of its own
      amplitudes) and the
      fraction decisive for Y (``> EVIDENCE_DECISIVE``);
    * the r bias of X and of Y in their own sigma, against X's baseline on the same realization
      (the table's definition), and that of the *adaptive* choice, Y where the evidence is
      decisive for it and X otherwise.
    """
    from scipy.stats import norm

    by = {(c.case, c.r, c.realization): c for c in cells}
    noise = cfg.noise[0]
    records = []
    for r in cfg.r_inputs:
        for x, y, why in pairs:
            fx = [results[by[(x, r, k)].diagnose_by[noise].key].summary["fit"] for k in range(cfg.realizations)]
            fy = [results[by[(y, r, k)].diagnose_by[noise].key].summary["fit"] for k in range(cfg.realizations)]
            n = fx[0]["n_data"]
            d = np.array([a["chi2_total"] - b["chi2_total"] for a, b in zip(fx, fy)])
            rec: dict = {"r_input": float(r), "x": x, "y": y, "kind": why, "noise": noise,
                         "realizations": cfg.realizations, "n_data": n}
            rec["delta_chi2"], rec["delta_chi2_se"], rec["delta_chi2_scatter"] = _mean_se(d)
            rec["delta_chi2_sigma"] = rec["delta_chi2"] / math.sqrt(2.0 * n)
            rec["delta_chi2_p"] = float(norm.sf(rec["delta_chi2_sigma"]))
            px = np.array([a["chi2_p"] for a in fx])
            rec["chi2_p_x_median"] = float(np.median(px))
            rec["flagged_by_chi2"] = float(np.mean(px < CHI2_P_FLAG))
            rec["chi2_excess_sigma_x"] = float(np.mean([a["chi2_excess_sigma"] for a in fx]))
            rec["chi2_excess_sigma_y"] = float(np.mean([b["chi2_excess_sigma"] for b in fy]))
            same_amps = all(a["amplitudes"] == b["amplitudes"] and a.get("amplitude_prior") == b.get("amplitude_prior")
                            for a, b in zip(fx, fy))
            have = all(a["log_evidence"] is not None and b["log_evidence"] is not None for a, b in zip(fx, fy))
            same_sky = why != "same_noise"
            dz = (np.array([b["log_evidence"] - a["log_evidence"] for a, b in zip(fx, fy)])
                  if same_amps and have and same_sky else None)
            if dz is None:
                rec["delta_ln_z"] = rec["delta_ln_z_se"] = rec["decisive_for_y"] = None
                rec["delta_ln_z_note"] = ("different skies: the two evidences are of different data" if not same_sky
                                          else "the two models have different amplitudes or amplitude priors"
                                          if not same_amps else "an evidence is missing (more than 3 free parameters per unit)")
            else:
                rec["delta_ln_z"], rec["delta_ln_z_se"], _ = _mean_se(dz)
                rec["decisive_for_y"] = float(np.mean(dz > EVIDENCE_DECISIVE))
            base = baselines.get(x)
            if base is not None:
                bx, bw = (realization_biases(cfg, by, results, cid, base, r) for cid in (x, y))
                for key, v in (("bias_x", bx), ("bias_y", bw)):
                    rec[key], rec[key + "_se"], _ = _mean_se(v)
                if not same_sky:  # Y is X's baseline itself: its bias against itself is no number
                    rec["bias_y"] = rec["bias_y_se"] = None
                if dz is not None:
                    rec["bias_adaptive"], rec["bias_adaptive_se"], _ = _mean_se(np.where(dz > EVIDENCE_DECISIVE, bw, bx))
            rec["verdict"] = comparison_verdict(rec)
            records.append(rec)
    return records


def comparison_verdict(rec: dict) -> str:
    """One sentence: would a goodness-of-fit check, or the evidence, have caught X?"""
    n = rec["realizations"]
    chi = round(rec["flagged_by_chi2"] * n)
    parts = [f"chi2 flags {rec['x']} in {chi} of {n} realizations (p < {CHI2_P_FLAG:g})"]
    if rec.get("delta_ln_z") is not None:
        dec = round(rec["decisive_for_y"] * n)
        parts.append(f"the evidence prefers {rec['y']} decisively in {dec} of {n} (ln B > {EVIDENCE_DECISIVE:g})")
    caught = chi > n / 2 or (rec.get("decisive_for_y") or 0.0) > 0.5
    return ("caught: " if caught else "not caught: ") + "; ".join(parts)


def comparison_markdown(records: list[dict]) -> str:
    """The model comparison as a Markdown table."""
    lines = [f"Model comparison (the study's first hand-off for r): X the fit under test, Y another model "
             f"of its sky (its baseline where they share the simulation: the matched fit), or, marked ‡, X's baseline on "
             f"its own sky with the same CMB and noise (no matched fit of X's sky exists: Δχ² is then the χ² the mismatch "
             f"costs, an oracle number, and there is no evidence). Δχ² = χ²_X − χ²_Y of the "
             f"separations (total posterior-mean χ², n data), mean ± SE over the realizations and in units of the χ²'s "
             f"own scatter √(2n) with its p-value; the p-value of χ²_X alone (median; flagged: p < {CHI2_P_FLAG:g}); "
             f"ΔlnZ = ln Z_Y − ln Z_X (exact sampler; decisive: > {EVIDENCE_DECISIVE:g}); r bias in σ against X's "
             f"baseline, for X, Y and the adaptive choice (Y where the evidence is decisive).", "",
             "| r_in | X | Y | N | Δχ² ± SE | Δχ²/√(2n) (p) | p(χ²_X) | flagged | Y excess (σ) | ΔlnZ ± SE | decisive "
             "| bias X (σ) | bias Y (σ) | bias adaptive (σ) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for q in records:
        dz = "—" if q["delta_ln_z"] is None else f"{q['delta_ln_z']:+.1f} ± {_f(q['delta_ln_z_se'], '{:.1f}')}"
        dec = "—" if q["decisive_for_y"] is None else f"{q['decisive_for_y']:.2f}"
        b = [("—" if q.get(k) is None else f"{q[k]:+.2f} ± {_f(q.get(k + '_se'), '{:.2f}')}")
             for k in ("bias_x", "bias_y", "bias_adaptive")]
        mark = " ‡" if q.get("kind") == "same_noise" else ""
        lines.append(f"| {q['r_input']:g} | {q['x']} | {q['y']}{mark} | {q['realizations']} "
                     f"| {q['delta_chi2']:+.1f} ± {_f(q['delta_chi2_se'], '{:.1f}')} "
                     f"| {q['delta_chi2_sigma']:+.2f} ({q['delta_chi2_p']:.2g}) | {q['chi2_p_x_median']:.2g} "
                     f"| {q['flagged_by_chi2']:.2f} | {q['chi2_excess_sigma_y']:+.2f} | {dz} | {dec} "
                     f"| {b[0]} | {b[1]} | {b[2]} | {q['verdict']} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- Table 2 with realization errors


def _pm(mean, se, fmt="{:.3f}") -> str:
    if mean is None:
        return "—"
    return fmt.format(mean) + (f" ± {fmt.format(se)}" if se is not None else "")


def _bias(mean, se) -> str:
    if mean is None:
        return "---"
    return f"{mean:+.2f}" + (f" ± {se:.2f}" if se is not None else "")


def _paper_z(paper, mean, se, n: int) -> str:
    """``(paper - mean) / sqrt(scatter^2 + se^2)``: is the paper's one-realization bias a plausible
    draw from our distribution of paired biases (scatter ``se sqrt(n)``)?  '—' if not numeric."""
    try:
        p = float(str(paper).replace("−", "-"))
    except (TypeError, ValueError):
        return "—"
    if mean is None or se is None:
        return "—"
    return f"{(p - mean) / math.sqrt(se**2 * n + se**2):+.1f}"


def realization_markdown(rows: list[dict], stats: list[dict], note: str = "") -> str:
    """Table 2 of a multi-realization study, every number with its realization error.

    From the study's table rows (:func:`fgbias.study.paper.aggregate`) and its ensemble records
    (:func:`ensemble_statistics`): per case, at the largest input r the realization mean of the
    posterior mean +- its standard error (and the mean posterior sigma) for every hand-off, the
    paired bias +- SE beside the paper's and ``z`` of the paper's value against our distribution
    of biases (the paper's Table 2 is one realization); at r_in = 0 the mean +- SE, the mean 95%
    upper limit and the fraction of realizations detached from 0; tau +- SE and its bias.
    ``note`` is appended to the heading line (e.g. where the other hand-offs come from).
    """
    if not rows:
        return ""
    noises = list(rows[0]["by_noise"])
    primary = rows[0]["noise"]
    alts = [n for n in noises if n != primary]
    n_real = rows[0]["realizations"]
    r_hi = max((float(r["r_input"]) for r in rows if r["r_input"] > 0), default=None)
    by = {(r["case"], float(r["r_input"])): r for r in rows}
    ens = {(s["case"], float(s["r_input"]), s["noise"]): s for s in stats}
    sig = [s["sigma_mean"] for s in stats if s.get("sigma_mean")]
    rf = _r_format(min(sig)) if sig else "{:.4f}"
    hi = f"{r_hi:g}" if r_hi is not None else "—"
    head = ["Test", f"r (r={hi}): {primary}", "paper", f"bias (σ): {primary}", "paper"]
    for a in alts:
        head += [f"r (r={hi}): {a}", f"bias (σ): {a}"]
    head += ["paper − ours (z)", f"r (r=0): {primary}", "detached", "paper", f"τ: {primary}", "paper", "τ bias (σ)",
             "paper"]
    out = [f"Realizations per cell: {n_real}. Values: realization mean ± standard error of that mean; σ is the mean "
           f"posterior width of one realization.{(' ' + note) if note else ''}", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cid in dict.fromkeys(r["case"] for r in rows):
        r1 = by.get((cid, r_hi)) if r_hi is not None else None
        r0 = by.get((cid, 0.0))
        ref = r1 or r0
        cells = [f"({cid}) {ref['name']}"]

        def r_cell(noise: str, r_in: float) -> str:
            g = ens.get((cid, r_in, noise))
            return "—" if g is None else f"{_pm(g['r_mean'], g.get('r_mean_se'), rf)} (σ {rf.format(g['sigma_mean'])})"

        if r1 is not None:
            paper = (_pm(r1["paper_r_mean"], r1["paper_r_sigma"]) if r1.get("paper_r_mean") is not None else "—")
            cells += [r_cell(primary, r_hi), paper, _bias(r1["r_bias_sigma"], r1["r_bias_sigma_se"]),
                      str(r1.get("paper_r_bias_sigma") or "—")]
            for a in alts:
                c = r1["by_noise"][a]
                cells += [r_cell(a, r_hi), _bias(c["r_bias_sigma"], c["r_bias_sigma_se"])]
            cells.append(_paper_z(r1.get("paper_r_bias_sigma"), r1["r_bias_sigma"], r1["r_bias_sigma_se"], n_real))
        else:
            cells += ["—"] * (5 + 2 * len(alts))
        if r0 is not None:
            g0 = ens.get((cid, 0.0, primary))
            paper0 = (_pm(r0["paper_r_mean"], r0["paper_r_sigma"]) if r0.get("paper_r_mean") is not None
                      else (f"< {r0['paper_r_upper95']:.2f}" if r0.get("paper_r_upper95") is not None else "—"))
            mean0 = _pm(g0["r_mean"], g0.get("r_mean_se"), rf) if g0 else "—"
            cells += [f"{mean0} (< {rf.format(r0['r_upper95'])})", f"{r0['r_detached_fraction']:.2f}", paper0]
        else:
            cells += ["—", "—", "—"]
        tau_row = ref  # the table's tau: the sky at the largest input r (StudyConfig.tau_at)
        cells += [_pm(tau_row.get("tau_mean"), tau_row.get("tau_mean_se")),
                  _pm(tau_row.get("paper_tau_mean"), tau_row.get("paper_tau_sigma")),
                  _bias(tau_row.get("tau_bias_sigma"), tau_row.get("tau_bias_sigma_se")),
                  str(tau_row.get("paper_tau_bias_sigma") or "—")]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"
