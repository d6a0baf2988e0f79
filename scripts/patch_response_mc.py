"""Monte Carlo over noise against the hand-off covariances, with the indices on patches (issue 9).

One sky (test 1's: uniform indices, Nside 8, seed 7, r = 0) is held fixed; B noise realizations
of it are separated with the indices on Nside_beta patches (default amplitude prior: Jeffreys).
The sample covariance C of the posterior-mean CMB map over the realizations is the map's actual
error covariance about its mean; it is compared with the mean over the realizations of each
hand-off's covariance N (``response``, the default, and ``marginal``):

* per element: sum of the diagonal of C over that of N;
* the coherent mode of each patch block (the sum over its elements, v^T C v against v^T N v),
  where the shared index's uncertainty lives;
* the 20 largest-variance eigenmodes of N.

Each element's sample variance has a relative error sqrt(2 / (B - 1)).  Usage::

    python scripts/patch_response_mc.py NSIDE_BETA B [AMPLITUDE_PRIOR]
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from fgbias.config import get_case
from fgbias.separation import separate
from fgbias.sky.simulate import simulate


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    nb, b = int(argv[0]), int(argv[1])
    prior = argv[2] if len(argv) > 2 else None
    case = get_case("1")
    sky = simulate(case, r=0.0, seed=7, nside=8)
    obs = sky.observation
    model = case.model.model_copy(update={"nside_beta": nb} | ({"amplitude_prior": prior} if prior else {}))
    rng = np.random.default_rng(11)
    means, n_resp, n_marg = [], [], []
    t0 = time.time()
    res = None
    for _ in range(b):
        o = dataclasses.replace(obs, maps=sky.total + obs.sigma * rng.standard_normal(obs.maps.shape))
        res = separate(o, model, n_samples=0)
        means.append(res.cmb.mean.ravel())  # [Q(all pixels), U(all pixels)], uK_CMB
        n_resp.append(res.covariance("response").dense())
        n_marg.append(res.covariance("marginal").dense())
    c = np.cov(np.array(means).T)
    nr, nm = np.mean(n_resp, axis=0), np.mean(n_marg, axis=0)
    keep = np.diag(nr) > 0
    print(f"Nside_beta {nb}, B = {b}, {time.time() - t0:.0f} s")
    print(f"per element: MC / response {np.diag(c)[keep].sum() / np.diag(nr)[keep].sum():.4f}, "
          f"MC / marginal {np.diag(c)[keep].sum() / np.diag(nm)[keep].sum():.4f} "
          f"(relative error per element {np.sqrt(2 / (b - 1)):.3f})")
    vals = []
    for idx, _blk in res.covariance("response").blocks:
        v = np.zeros(nr.shape[0])
        v[idx] = 1.0
        vals.append((v @ c @ v, v @ nr @ v, v @ nm @ v))
    vals = np.array(vals)
    se = np.sqrt(2 / (b - 1)) / np.sqrt(len(vals))
    print(f"coherent patch mode: MC / response {vals[:, 0].sum() / vals[:, 1].sum():.4f}, MC / marginal "
          f"{vals[:, 0].sum() / vals[:, 2].sum():.4f} over {len(vals)} blocks (standard error ~{se:.3f})")
    w, vecs = np.linalg.eigh(nr[np.ix_(keep, keep)])
    top = vecs[:, -20:]
    ratio = np.sum(top * (c[np.ix_(keep, keep)] @ top), axis=0) / w[-20:]
    print(f"20 largest-variance modes of the response covariance: MC / response, mean {ratio.mean():.3f}:",
          np.round(ratio, 3))
    return 0


if __name__ == "__main__":
    sys.exit(main())
