"""Isolate why the harmonic (f_sky) approximation and the pixel likelihood disagree (issue 22).

For chosen (case, input r) cells of a finished study folder, the coherent residual's predicted r
shift and the Fisher sigma(r) are computed four ways, swapping one ingredient at a time:

1. pixel likelihood, the separations' own covariances (what ensemble.md reports);
2. pixel likelihood, the same maps with a uniform diagonal noise at their mean variance
   (removes the noise's anisotropy, keeps the mask);
3. harmonic approximation on the mask (what ensemble.md reports beside 1);
4. pixel and harmonic on the full sky are equal to 0.2% (tests/likelihood/test_harmonic.py), so
   1 -> 2 is the noise's anisotropy and 2 -> 3 is the mask's mode coupling.

Usage: python scripts/harmonic_isolation.py STUDY_DIR CASE:R [CASE:R ...]
Reads the study's cache (fgbias.study.cache); writes nothing; prints a markdown table.
Units: r dimensionless, maps uK_CMB.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgbias.io import read_map
from fgbias.likelihood.harmonic import harmonic_r_shift
from fgbias.likelihood.residual import mean_covariance, residual_r_shift
from fgbias.products import CMBCovariance, covariance_filename, read_cmb_mean, read_covariance
from fgbias.study.cache import ResultCache
from fgbias.study.paper import build_tasks
from fgbias.study.studyfile import load_study


def main(folder: str, cells: list[str]) -> None:
    out = Path(folder)
    cfg = load_study(out / "study.resolved.toml")
    _, all_cells = build_tasks(cfg)
    cache = ResultCache(out / "cache")
    print("| case | r_in | pixel Δr | pixel Δr, uniform noise | harmonic Δr | pixel σ(r) | pixel σ(r), uniform | harmonic σ(r) |")
    print("|---|---|---|---|---|---|---|---|")
    for spec in cells:
        case, r = spec.split(":")
        mine = [c for c in all_cells if c.case == case and abs(c.r - float(r)) < 1e-12]
        res, covs = [], []
        for c in mine:
            sep = cache.load(c.separate.key).path / "separation"
            truth = read_map(cache.load(c.simulate.key).path / "sim" / "truth" / "cmb.fits").maps
            res.append(read_cmb_mean(sep / "cmb_mean.fits") - truth)
            covs.append(read_covariance(sep / covariance_filename("response")))
        mask = read_map(sep / "mask.fits", fields=(0,), unit="dimensionless").maps[0]
        keep = mask > 0.5
        res = np.array(res)
        var = float(np.mean(mean_covariance(covs).variance[:, keep]))
        uniform = CMBCovariance("diagonal", np.full_like(covs[0].variance, var))
        p = residual_r_shift(res, covs, mask, r=float(r))
        u = residual_r_shift(res, [uniform] * len(covs), mask, r=float(r))
        h = harmonic_r_shift(res.mean(axis=0), var, mask, r=float(r), n_real=len(covs))
        print(f"| {case} | {r} | {p['delta_r']:+.2e} | {u['delta_r']:+.2e} | {h['delta_r']:+.2e} "
              f"| {p['fisher_sigma_r']:.2e} | {u['fisher_sigma_r']:.2e} | {h['sigma_r']:.2e} |")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
