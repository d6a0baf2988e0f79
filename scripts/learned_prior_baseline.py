"""What a learned index prior does on the matched sky (issue 9, item 5): test 1 and test 2.

Test 1's sky has the same indices in every pixel (beta_s = -3, beta_d = 1.5), so a prior that
learns the population must find a width near 0, and the CMB posterior covariance must then
approach the fixed-index one (the GLS covariance at the true indices, which is the map's actual
error for this sky).  Test 2's synchrotron index varies over the sky (model 4, -3.28 to -2.74),
so its learned width must stay finite.  For each realization (seed, realization k, r = 0.1) this
separates the sky three ways on the same maps:

* ``fixed``: the paper's priors (Table 1);
* ``learned``: ``index_prior = 'empirical_bayes'`` (fgbias.separation.hierarchical);
* ``true``: both indices fixed at the truth (test 1 only: its truth is one value).

and prints the learned mean and width of each index with the evidence for the learned prior, the
CMB posterior variance (uK_CMB^2, mean over the unmasked Q/U pixels) of each, the ratio of the
learned to the fixed-index variance per pixel (median and 5-95%), and the maximum-likelihood r
and sigma of the default pixel likelihood (response hand-off, tau = 0.1).

Usage::

    python scripts/learned_prior_baseline.py [--tests 1,2] [--realizations 3] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _r(res) -> dict:
    from fgbias.likelihood.cli import run_likelihood
    from fgbias.separation import write_separation

    with tempfile.TemporaryDirectory() as tmp:
        write_separation(res, Path(tmp) / "sep")
        s = run_likelihood(Path(tmp) / "sep", "r", Path(tmp) / "like", tau=0.1)
    return {"r_ml": s["ml"], "r_mean": s["mean"], "r_sigma": s["sigma"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tests", default="1,2")
    ap.add_argument("--realizations", type=int, default=3)
    ap.add_argument("--seed", type=int, default=2012)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    from fgbias.config import get_case
    from fgbias.separation import separate
    from fgbias.sky.simulate import simulate

    rows = []
    for t in a.tests.split(","):
        case = get_case(t)
        fixed = case.model
        variants = {"fixed": fixed, "learned": fixed.model_copy(update={"index_prior": "empirical_bayes"})}
        if t == "1":
            variants["true"] = fixed.model_copy(update={
                "synchrotron": fixed.synchrotron.model_copy(update={"beta": -3.0}),
                "dust": fixed.dust.model_copy(update={"beta": 1.5})})
        for k in range(a.realizations):
            sky = simulate(case, 0.1, a.seed, realization=k)
            keep = sky.mask > 0.5
            var = {}
            row = {"test": t, "realization": k}
            for name, model in variants.items():
                t0 = time.perf_counter()
                res = separate(sky.observation, model, n_samples=0)
                row[f"{name}_wall_s"] = time.perf_counter() - t0
                var[name] = np.asarray(res.cmb.covariance.variance)  # (2, npix) marginal posterior variance
                row[f"{name}_cmb_var_mean"] = float(np.mean(var[name][:, keep]))
                row.update({f"{name}_{key}": val for key, val in _r(res).items()})
                if name == "learned":
                    ip = res.diagnostics["index_prior"]
                    row["learned"] = {p: (v_["mean"], v_["sigma"]) for p, v_ in ip["parameters"].items()}
                    row["evidence_learned_minus_fixed"] = ip["log_evidence_learned_minus_fixed"]
                    row["tabulated_minus_exact"] = ip.get("tabulated_minus_exact_learned")
            if "true" in var:
                ratio = var["learned"][:, keep] / var["true"][:, keep]
                row["learned_over_true_var"] = [float(np.median(ratio)), float(np.percentile(ratio, 5)),
                                                float(np.percentile(ratio, 95))]
                ratio = var["fixed"][:, keep] / var["true"][:, keep]
                row["fixed_over_true_var"] = [float(np.median(ratio)), float(np.percentile(ratio, 5)),
                                              float(np.percentile(ratio, 95))]
            print(json.dumps(row), flush=True)
            rows.append(row)
            if a.out:
                a.out.write_text(json.dumps({"args": {k_: str(v_) for k_, v_ in vars(a).items()}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
