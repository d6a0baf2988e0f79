"""Issue 8: the joint posterior of r and the indices beside the two Gaussian hand-offs, same maps.

For each realization k and cell (case, r) of the study's sky at Nside 8 (``fgbias.sky.simulate``
with the study's seed 2012, realization k, and the separation seed 2012 + 1000 k, as
``fgbias paper --quick`` does), this separates once with the exact sampler and reports r three
ways on the same map:

* ``marginal`` and ``response``: the pixel likelihood with that hand-off's covariance;
* ``joint``: :func:`fgbias.likelihood.joint.joint_r_posterior` (Gibbs over indices, r, CMB map).

Usage::

    python scripts/joint_ensemble.py OUT.json [realizations=10] [iterations=80] [workers=2] [cells]
        cells: "main" (default: tests 1 and 2 at r = 0 and 0.1, F and H at 0.1) or "extra" (A and
        C at 0.1, against test 1); cells already in OUT.json are kept, not recomputed
    python scripts/joint_ensemble.py --summarize OUT.json     # writes OUT.md from OUT.json

Writes per-cell summaries and the ensemble statistics (mean +- SE, scatter, 68% coverage,
spurious 2-sigma detections at r = 0, paired biases of F against test 2 and H against test 1).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

CELLS = [("1", 0.1), ("1", 0.0), ("2", 0.1), ("2", 0.0), ("F", 0.1), ("H", 0.1)]
EXTRA_CELLS = [("A", 0.1), ("C", 0.1)]
BASELINE = {"F": "2", "H": "1", "A": "1", "C": "1"}
SEED = 2012


def _summ(s: dict) -> dict:
    keys = ("mean", "sigma", "ml", "upper95", "detection_sigma", "interval68", "interval95")
    return {k: (list(map(float, s[k])) if isinstance(s[k], (list, tuple)) else float(s[k])) for k in keys}


def cell(args) -> dict:
    case_id, r_in, k, n_iter = args
    import scipy.linalg  # noqa: F401  (load BLAS first: threadpoolctl limits only loaded libraries)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        os.environ["FGBIAS_THREADS"] = "1"
        from fgbias.config import get_case, with_overrides
        from fgbias.likelihood.joint import joint_r_posterior
        from fgbias.likelihood.pixlike import PixelLikelihood
        from fgbias.separation import separate
        from fgbias.sky.simulate import simulate

        case = with_overrides(get_case(case_id), nside=8)
        sky = simulate(case, r=r_in, seed=SEED, realization=k)
        sep = separate(sky.observation, case.model, sampler="exact", n_samples=0, seed=SEED + 1000 * k)
        out = {"case": case_id, "r": r_in, "k": k}
        for name in ("marginal", "response"):
            lik = PixelLikelihood(sep.cmb.mean, sep.covariance(name), sky.mask)
            out[name] = _summ(lik.r_curve(tau=0.1).summary())
        t0 = time.perf_counter()
        res = joint_r_posterior(sep, mask=sky.mask, n_iter=n_iter, burn_in=25, chains=2, seed=SEED, realization=k)
        out["joint"] = _summ(res.curve(2 * int(sky.mask.sum())).summary())
        out["joint"]["diagnostics"] = {a: (float(b) if isinstance(b, (int, float, bool)) else b)
                                       for a, b in res.diagnostics.items()}
        out["joint"]["wall_s"] = time.perf_counter() - t0
        return out


def statistics(rows: list[dict]) -> dict:
    import numpy as np

    def se(v):
        return float(np.std(v, ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")

    by = {(r["case"], r["r"], r["k"]): r for r in rows}
    ks = sorted({r["k"] for r in rows})
    out = {}
    present = {(r["case"], r["r"]) for r in rows}
    for case, r_in in [c for c in CELLS + EXTRA_CELLS if tuple(c) in present]:
        for m in ("marginal", "response", "joint"):
            per = [by[(case, r_in, k)][m] for k in ks if (case, r_in, k) in by]
            if not per:
                continue
            mean = [p["mean"] for p in per]
            ml = [p["ml"] for p in per]
            st = {"N": len(per), "r_mean": float(np.mean(mean)), "r_mean_se": se(mean), "r_mean_scatter": float(np.std(mean, ddof=1)),
                  "r_ml": float(np.mean(ml)), "r_ml_se": se(ml), "sigma_mean": float(np.mean([p["sigma"] for p in per])),
                  "coverage68": float(np.mean([p["interval68"][0] <= r_in <= p["interval68"][1] for p in per])),
                  "coverage95": float(np.mean([p["interval95"][0] <= r_in <= p["interval95"][1] for p in per]))}
            if r_in == 0.0:
                st["spurious_2sigma"] = float(np.mean([p["detection_sigma"] > 2 for p in per]))
            if case in BASELINE:
                b = [by[(BASELINE[case], r_in, k)][m] for k in ks if (case, r_in, k) in by]
                bias = [(p["mean"] - q["mean"]) / p["sigma"] for p, q in zip(per, b)]
                st["bias_sigma"] = float(np.mean(bias))
                st["bias_sigma_se"] = se(bias)
            if m == "joint":
                d = [p["diagnostics"] for p in per]
                st["ess_median"] = float(np.median([x["ess"] for x in d]))
                st["rhat_max"] = float(np.max([x["rhat"] for x in d]))
                st["mc_se_over_sigma_median"] = float(np.median([x["mc_se_mean"] / p["sigma"] for x, p in zip(d, per)]))
                st["all_contained"] = bool(all(x["contained"] for x in d))
                st["seconds_per_iteration_median"] = float(np.median([x["seconds_per_iteration"] for x in d]))
            out[f"{case}/r={r_in:g}/{m}"] = st
    return out


def markdown(doc: dict) -> str:
    """The comparison table of a finished (or partial) run."""
    st = doc["statistics"]
    set_ = doc["settings"]
    lines = [f"# Joint posterior vs the Gaussian hand-offs, Nside {set_['nside']}, same maps",
             "",
             f"`python scripts/joint_ensemble.py` ({set_['realizations']} realizations requested; seed {set_['seed']}; "
             f"joint chain: {set_['chains']} chains x {set_['iterations_per_chain']} kept iterations after "
             f"{set_['burn_in']} burn-in; tau = {set_['tau']}). Wall time {doc['wall_s'] / 60:.0f} min on 2 cores.",
             "",
             "r: posterior mean averaged over realizations +- its standard error (scatter in brackets); "
             "ML: maximum-likelihood r (for `joint`, the marginal posterior's mode on r >= 0); "
             "cov68: fraction of realizations whose central 68% interval holds the input; "
             "spurious: fraction of r = 0 skies with a 2-sigma detection; bias: paired (mean - baseline mean) / sigma, "
             "F against test 2 and H against test 1.",
             "",
             "| cell | method | N | r mean | ML | sigma | cov68 | spurious / bias |",
             "|---|---|---|---|---|---|---|---|"]
    for case, r_in in CELLS + EXTRA_CELLS:
        for m in ("marginal", "response", "joint"):
            x = st.get(f"{case}/r={r_in:g}/{m}")
            if x is None:
                continue
            extra = ""
            if "spurious_2sigma" in x:
                extra = f"{x['spurious_2sigma']:.2f}"
            if "bias_sigma" in x:
                extra = f"{x['bias_sigma']:+.2f} +- {x['bias_sigma_se']:.2f}"
            lines.append(f"| {case} r={r_in:g} | {m} | {x['N']} | {x['r_mean']:.4f} +- {x['r_mean_se']:.4f} "
                         f"({x['r_mean_scatter']:.4f}) | {x['r_ml']:.4f} +- {x['r_ml_se']:.4f} | {x['sigma_mean']:.4f} | "
                         f"{x['coverage68']:.2f} | {extra} |")
    lines += ["", "Joint chains: " + "; ".join(
        f"{c} r={r:g}: median ESS {st[f'{c}/r={r:g}/joint']['ess_median']:.0f}, max R-hat "
        f"{st[f'{c}/r={r:g}/joint']['rhat_max']:.3f}, median MC error {st[f'{c}/r={r:g}/joint']['mc_se_over_sigma_median']:.2f} sigma, "
        f"{st[f'{c}/r={r:g}/joint']['seconds_per_iteration_median']:.2f} s/iteration"
        + ("" if st[f'{c}/r={r:g}/joint']['all_contained'] else ", NOT all contained")
        for c, r in CELLS + EXTRA_CELLS if f"{c}/r={r:g}/joint" in st), ""]
    return "\n".join(lines)


def main() -> None:
    from multiprocessing import get_context

    if sys.argv[1] == "--summarize":
        with open(sys.argv[2]) as fh:
            doc = json.load(fh)
        doc["statistics"] = statistics(doc["rows"])
        with open(sys.argv[2].replace(".json", ".md"), "w") as fh:
            fh.write(markdown(doc))
        print(markdown(doc))
        return
    path = sys.argv[1]
    n_real = int(sys.argv[2]) if len(sys.argv) > 2 else 10
    n_iter = int(sys.argv[3]) if len(sys.argv) > 3 else 80
    workers = int(sys.argv[4]) if len(sys.argv) > 4 else 2
    cells = EXTRA_CELLS if len(sys.argv) > 5 and sys.argv[5] == "extra" else CELLS
    rows = []
    prior_wall = 0.0
    if os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
        rows, prior_wall = old["rows"], float(old.get("wall_s", 0.0))
    done = {(r["case"], r["r"], r["k"]) for r in rows}
    jobs = [(c, r, k, n_iter) for k in range(n_real) for c, r in cells if (c, r, k) not in done]
    t0 = time.perf_counter() - prior_wall
    with get_context("spawn").Pool(workers) as pool:
        for res in pool.imap_unordered(cell, jobs):
            rows.append(res)
            print(f"[{time.perf_counter() - t0:7.0f}s] {res['case']} r={res['r']:g} k={res['k']}: "
                  + ", ".join(f"{m} {res[m]['mean']:.4f}" for m in ("marginal", "response", "joint"))
                  + f" (ess {res['joint']['diagnostics']['ess']:.0f}, rhat {res['joint']['diagnostics']['rhat']:.3f})", flush=True)
            rows.sort(key=lambda x: (x["k"], x["case"], x["r"]))
            doc = {"settings": {"nside": 8, "seed": SEED, "realizations": n_real, "iterations_per_chain": n_iter,
                                "burn_in": 25, "chains": 2, "tau": 0.1,
                                "cells": sorted({(x["case"], x["r"]) for x in rows})},
                   "wall_s": time.perf_counter() - t0, "rows": rows, "statistics": statistics(rows)}
            with open(path + ".tmp", "w") as fh:
                json.dump(doc, fh, indent=1)
            os.replace(path + ".tmp", path)


if __name__ == "__main__":
    main()
