"""Products of the default per-pixel separation, for a bitwise comparison of two code trees.

Issue 9: the default per-pixel posterior (the Table 2 cases) must be unchanged.  Run with each
tree on PYTHONPATH and compare the two files array by array::

    git archive 262f361 src | tar -x -C base
    PYTHONPATH=base/src python scripts/bitcheck_per_pixel.py base.npz
    PYTHONPATH=src python scripts/bitcheck_per_pixel.py branch.npz
    python -c "import numpy as np; a, b = np.load('base.npz'), np.load('branch.npz'); \
               print([k for k in a.files if not np.array_equal(a[k], b[k])])"
"""
import sys
import numpy as np
from fgbias.config import get_case
from fgbias.separation import separate
from fgbias.separation.synthetic import synthetic_sky
from fgbias.sky.simulate import simulate

out = {}
for cid in ("1", "F", "F2"):
    sky = simulate(get_case(cid), 0.1, 2012, nside=4)
    res = separate(sky.observation, get_case(cid).model, n_samples=20, seed=3)
    out[f"{cid}_mean"] = res.cmb.mean
    out[f"{cid}_var"] = res.cmb.covariance.variance
    out[f"{cid}_lz"] = res.log_evidence
    out[f"{cid}_chi2"] = res.chi2
    out[f"{cid}_draws"] = res.samples.cmb
    for k, v in res.handoff_covariances.items():
        out[f"{cid}_{k}"] = v.variance
    for k, v in res.beta_mean.items():
        out[f"{cid}_{k}"] = v
sky = simulate(get_case("1"), 0.1, 2012, nside=4)
g = separate(sky.observation, get_case("1").model, sampler="gibbs", n_samples=20, n_chains=2, seed=4)
out["gibbs_cmb"] = g.samples.cmb
out["gibbs_beta"] = g.samples.beta["dust_beta_Q"]
np.savez(sys.argv[1], **out)
