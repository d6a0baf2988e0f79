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
from pathlib import Path

import numpy as np

from fgbias.likelihood.harmonic import harmonic_r_shift
from fgbias.likelihood.residual import mean_covariance, residual_r_shift
from fgbias.products import CMBCovariance
from fgbias.study.cells import read_realization
from fgbias.study.studyfile import cell_folders


def main(folder: str, cells: list[str]) -> None:
    print("| case | r_in | pixel Δr | pixel Δr, uniform noise | harmonic Δr | pixel σ(r) | pixel σ(r), uniform | harmonic σ(r) |")
    print("|---|---|---|---|---|---|---|---|")
    for spec in cells:
        case, r = spec.split(":")
        reals = [read_realization(sim, sep, "response") for sim, sep in cell_folders(Path(folder), case, float(r))]
        res = np.array([x.residual for x in reals])
        covs = [x.covariance for x in reals]
        mask = reals[0].mask
        keep = mask > 0.5
        var = float(np.mean(mean_covariance(covs).variance[:, keep]))
        uniform = CMBCovariance("diagonal", np.full_like(covs[0].variance, var))
        p = residual_r_shift(res, covs, mask, r=float(r))
        u = residual_r_shift(res, [uniform] * len(covs), mask, r=float(r))
        h = harmonic_r_shift(res.mean(axis=0), var, mask, r=float(r), n_real=len(covs))
        print(f"| {case} | {r} | {p['delta_r']:+.2e} | {u['delta_r']:+.2e} | {h['delta_r']:+.2e} "
              f"| {p['fisher_sigma_r']:.2e} | {u['fisher_sigma_r']:.2e} | {h['sigma_r']:.2e} |")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
