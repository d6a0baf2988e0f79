"""Isolate what the fitted shared parameter's covariance modes do to r (issue 22, item 6).

A spectral parameter fitted per region (``ModelConfig.global_nside``) or sky-wide enters the
CMB covariance as one mode per region (``CMBCovariance.modes``; fgbias.separation.global_fit).
For chosen (case, input r) cells of a finished study folder this recomputes each realization's r
likelihood twice on the same map, swapping that one ingredient:

1. the hand-off covariance as the separation wrote it (what the study's tables report);
2. the same covariance without its modes (the plug-in posterior at theta_hat).

and prints, as mean +- standard error over the realizations: the posterior mean of r, its
posterior sigma, the ML r, and chi2/n of the map under S(r_in) + N; and once per cell the Fisher
sigma(r) at r_in of the realizations' mean covariance (free of the estimate's scatter: at r_in = 0
the posterior sigma grows with the r each map gives) and the r shift its coherent residual
predicts (fgbias.likelihood.residual.residual_r_shift).  A cell with a baseline on the
same skies (CASE:R:BASELINE) also gets the bias (r - r_baseline) / sigma, per realization then
averaged, for both.

Usage: python scripts/mode_isolation.py STUDY_DIR CASE:R[:BASELINE] [...] [--noise NAME]
Reads the study's cache (fgbias.study.cells); writes nothing; prints a markdown table.
Units: r dimensionless, maps uK_CMB.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgbias.likelihood import PixelLikelihood
from fgbias.likelihood.residual import residual_r_shift
from fgbias.study.cells import read_realization
from fgbias.study.studyfile import cell_folders


def _curves(study: Path, case: str, r: float, noise: str) -> tuple[list[tuple[dict, dict, float, float, int]], list]:
    out, ensemble = [], []
    reals = [read_realization(sim, sep, noise) for sim, sep in cell_folders(study, case, r)]
    for x in reals:
        per = []
        for cov in (x.covariance, replace(x.covariance, modes=None)):
            lik = PixelLikelihood(x.cmb, cov, x.mask, a_lens=x.a_lens)
            per.append((lik.r_curve().summary(), float(np.ravel(lik.chi2(r=r))[0])))
        out.append((per[0][0], per[1][0], per[0][1], per[1][1], x.covariance.n_modes))
    res = np.array([x.residual for x in reals])
    for strip in (False, True):
        covs = [replace(x.covariance, modes=None) if strip else x.covariance for x in reals]
        ensemble.append(residual_r_shift(res, covs, reals[0].mask, r=r, a_lens=reals[0].a_lens))
    return out, ensemble


def _ms(values) -> str:
    v = np.asarray(values, dtype=float)
    return f"{v.mean():.5f} ± {v.std(ddof=1) / math.sqrt(v.size):.5f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study")
    ap.add_argument("cells", nargs="+")
    ap.add_argument("--noise", default="response")
    a = ap.parse_args(argv)
    study = Path(a.study)
    print("| case | r_in | modes | covariance | r (mean) | σ(r) | ML r | χ²/n at r_in | bias (σ) "
          "| Fisher σ(r) at r_in | residual's Δr |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for spec in a.cells:
        case, r, *base = spec.split(":")
        rows, ens = _curves(study, case, float(r), a.noise)
        ref = [b[0] for b in _curves(study, base[0], float(r), a.noise)[0]] if base else None
        for j, label in enumerate(("with its modes", "without (plug-in)")):
            s = [row[j] for row in rows]
            bias = (_ms([(x["mean"] - b["mean"]) / x["sigma"] for x, b in zip(s, ref)]) if ref else "—")
            print(f"| {case} | {r} | {rows[0][4]} | {label} | {_ms([x['mean'] for x in s])} | "
                  f"{_ms([x['sigma'] for x in s])} | {_ms([x['ml'] for x in s])} | "
                  f"{_ms([row[2 + j] for row in rows])} | {bias} | {ens[j]['fisher_sigma_r']:.6f} | "
                  f"{ens[j]['delta_r']:+.6f} |")


if __name__ == "__main__":
    main()
