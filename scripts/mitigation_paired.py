"""Paired mitigation statistics from a study folder: how much a remedy removes, realization by realization.

The paper ran one sky per test, so its mitigation statements ("reduced from more than 2 sigma to
1 sigma", section 5.1) compare two values from *the same* simulation.  Our ensembles hold the
same pairing: case X and its mitigated twin X2 share every map (CMB, noise, foregrounds) of a
realization and differ only in the model.  This script reads the per-realization r posteriors of
a study (``cases/<case>/r<r>_real<k>/likelihood_r/r_summary.json``, written by ``fgbias paper``) and
prints, for each pair ``X:Y``:

* the per-realization biases b = (r_case - r_baseline) / sigma_case of X and Y (the study's own
  definition, against the baseline of the same realization), their mean +- standard error and
  scatter;
* the paired reduction b_X - b_Y and ratio b_Y / b_X, mean +- SE and scatter, and the correlation
  of b_X and b_Y over the realizations;
* with ``--given X=v``: the regression prediction of b_Y for a realization in which b_X = v
  (least squares of b_Y on b_X over the ensemble), with its residual scatter -- the value our sky
  predicts for the paper's Y given the paper's own X.

Every number is a realization statistic; nothing is fitted to the paper.  Usage::

    python scripts/mitigation_paired.py STUDY_DIR --baseline 2 --pairs F:F2,F:F3,G:G2 [--r 0.1] [--given F=2.1]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def biases(study: Path, case: str, baseline: str, r: float) -> np.ndarray:
    """Per-realization bias in sigma of r of ``case`` against ``baseline`` (same realization)."""
    out = []
    k = 0
    while True:
        p = study / "cases" / case / f"r{r:g}_real{k}" / "likelihood_r" / "r_summary.json"
        q = study / "cases" / baseline / f"r{r:g}_real{k}" / "likelihood_r" / "r_summary.json"
        if not (p.exists() and q.exists()):
            break
        s, b = json.loads(p.read_text()), json.loads(q.read_text())
        out.append((s["mean"] - b["mean"]) / s["sigma"])
        k += 1
    if not out:
        raise SystemExit(f"no realizations of case {case} (or baseline {baseline}) at r = {r:g} under {study}/cases")
    return np.asarray(out)


def ms(v: np.ndarray) -> str:
    return f"{v.mean():+.2f} ± {v.std(ddof=1) / np.sqrt(v.size):.2f} (scatter {v.std(ddof=1):.2f}, N = {v.size})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--baseline", default="2")
    ap.add_argument("--pairs", default="F:F2,F:F3,G:G2")
    ap.add_argument("--r", type=float, default=0.1)
    ap.add_argument("--given", action="append", default=[], help="X=v: predict the twin's bias where X's is v")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    a = ap.parse_args(argv)
    given = {k: float(v) for k, v in (g.split("=") for g in a.given)}
    report = {}
    for pair in a.pairs.split(","):
        x, y = pair.split(":")
        bx, by = biases(a.study, x, a.baseline, a.r), biases(a.study, y, a.baseline, a.r)
        n = min(bx.size, by.size)
        bx, by = bx[:n], by[:n]
        red, ratio = bx - by, by / bx
        rho = float(np.corrcoef(bx, by)[0, 1])
        slope, icpt = np.polyfit(bx, by, 1)
        resid = by - (slope * bx + icpt)
        row = {"x": x, "y": y, "bias_x": bx.tolist(), "bias_y": by.tolist(), "reduction_mean": red.mean(),
               "reduction_se": red.std(ddof=1) / np.sqrt(n), "reduction_scatter": red.std(ddof=1),
               "ratio_mean": ratio.mean(), "ratio_se": ratio.std(ddof=1) / np.sqrt(n), "correlation": rho,
               "slope": slope, "intercept": icpt, "residual_scatter": resid.std(ddof=2) if n > 2 else float("nan")}
        print(f"{x}: {ms(bx)}")
        print(f"{y}: {ms(by)}")
        print(f"{x} - {y} (reduction): {ms(red)};  {y}/{x}: {ms(ratio)};  correlation {rho:.2f}")
        if x in given:
            v = given[x]
            pred = slope * v + icpt
            row["given"] = {"x": v, "y_predicted": pred, "y_scatter": row["residual_scatter"]}
            print(f"  where {x} = {v:+.2f}: {y} predicted {pred:+.2f} ± {row['residual_scatter']:.2f} (residual scatter of the regression)")
        report[pair] = row
    if a.json:
        a.json.write_text(json.dumps({"study": str(a.study), "baseline": a.baseline, "r": a.r, "pairs": report}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
