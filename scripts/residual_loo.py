"""Does an ensemble's coherent residual explain its r bias?  Leave-one-out subtraction.

For every realization k of one (case, input r) of a finished study, the r likelihood of the map
``m_k`` and of ``m_k - R_(-k)``, where ``R_(-k)`` is the mean of ``m_j - CMB_j`` over the other
realizations (independent of ``m_k``'s noise): if the bias of the ML r is a map error that every
realization shares, the second column's mean sits at the input r.  The study itself predicts the
shift to first order (``[outputs] residual``, ``fgbias.likelihood.residual``); this measures it
exactly, re-running each cell's r likelihood on a modified map, which no study task does (a study
evaluates the maps its separations made).  Costs one r likelihood per realization (about 10 s at
Nside 16).

    python scripts/residual_loo.py STUDY_DIR --case 2 --r 0 [--noise response] [--json OUT]

Prints the mean and standard error of the ML r of both columns and of their paired difference.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from fgbias.io import read_map
from fgbias.likelihood.cli import _read_inputs, simulation_a_lens
from fgbias.likelihood.pixlike import PixelLikelihood
from fgbias.products import read_cmb_mean
from fgbias.units import MAP_UNIT


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--case", required=True)
    ap.add_argument("--r", type=float, required=True, help="input r of the cells")
    ap.add_argument("--noise", default="response", help="the hand-off (its covariance file)")
    ap.add_argument("--tau", type=float, default=0.1)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cells = sorted((a.study / "cases" / a.case).glob(f"r{a.r:g}_real*"), key=lambda p: int(p.name.split("real")[-1]))
    if len(cells) < 3:
        raise SystemExit(f"need >= 3 realizations of case {a.case} at r = {a.r:g} in {a.study}, found {len(cells)}")
    res = np.array([read_cmb_mean(c / "separation" / "separation" / "cmb_mean.fits")
                    - read_map(c / "simulation" / "sim" / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps for c in cells])
    total, n = res.sum(axis=0), len(cells)
    rows = []
    for k, c in enumerate(cells):
        sep = c / "separation" / "separation"
        cmb, cov, mask, _ = _read_inputs(sep, None, a.noise)
        lik = PixelLikelihood(cmb, cov, mask, a_lens=simulation_a_lens(sep)[0])
        loo = (total - res[k]) / (n - 1)
        s0, s1 = (cv.summary() for cv in lik.r_curves_each(np.stack([cmb, cmb - loo]), tau=a.tau))
        rows.append({"realization": k, "ml": s0["ml"], "ml_subtracted": s1["ml"], "sigma": s0["sigma"]})
        print(f"{c.name}: ML r {s0['ml']:+.6f}, less the others' mean residual {s1['ml']:+.6f}", flush=True)

    def mean_se(v):
        v = np.asarray(v)
        return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))

    out = {"study": str(a.study), "case": a.case, "r_input": a.r, "noise": a.noise, "realizations": n,
           "ml": mean_se([r["ml"] for r in rows]), "ml_subtracted": mean_se([r["ml_subtracted"] for r in rows]),
           "shift": mean_se([r["ml"] - r["ml_subtracted"] for r in rows]), "rows": rows}
    for key in ("ml", "ml_subtracted", "shift"):
        print(f"{key}: {out[key][0]:+.3e} +- {out[key][1]:.1e}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
