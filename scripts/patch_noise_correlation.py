"""Why r comes back low with the indices on patches: swap one ingredient of the hand-off (issue 9).

Two measurements on the same maps (test T, Nside 16, r = 0.1, seed 2012, indices at Nside_beta NB):

``scale``
    The response covariance split as ``N = N_0 + (N - N_0)``, ``N_0`` the fixed-index GLS
    variance at the posterior indices (diagonal) and ``N - N_0`` the index-induced part; the ML r
    with ``N_0 + alpha (N - N_0)`` for each alpha: how much the *size* of the coherent part matters.
``indep``
    The map ``m(d)`` with its own ``N(d)`` (the default hand-off) and with ``N(d')``, ``d'`` the same
    sky with an independent noise realization: whether ``N``'s dependence on the map's own noise
    moves r (docs/patches.md section 5).
``kconv``
    The map with its own ``N`` and with ``response_sim`` averaged over K = K1, K2, ... simulations
    of the known sky (cumulative draws from one stream per realization): whether the simulated
    covariance has converged at the default K (``fgbias.separation.handoff.SIM_DRAWS``).
``kanti``
    The same with antithetic pairs ``+n*, -n*`` (K even; another stream, so the draws are
    independent of ``kconv``'s on the same maps).

Usage::

    python scripts/patch_noise_correlation.py scale T NB REALIZATIONS(comma list) ALPHAS(comma list) OUT.json
    python scripts/patch_noise_correlation.py indep T NB FIRST STOP OUT.json
    python scripts/patch_noise_correlation.py kconv T NB FIRST STOP K1,K2,... OUT.json
    python scripts/patch_noise_correlation.py kanti T NB FIRST STOP K1,K2,... OUT.json   (K even)
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np

from fgbias.config import get_case
from fgbias.likelihood.pixlike import PixelLikelihood
from fgbias.separation import separate
from fgbias.separation.pipeline import _covariance
from fgbias.sky.simulate import simulate


def split_response(res):
    """(N, N_0) per unit: the response covariance and its fixed-index part as a diagonal block."""
    from fgbias.separation.response import response_parts

    cov, fixed = response_parts(res.model, res.unit_data, res.posterior)
    cov0 = np.zeros_like(cov)
    idx = np.arange(cov.shape[1])
    cov0[:, idx, idx] = fixed
    return cov, cov0


def r_of(cmb, cov, mask) -> dict:
    like = PixelLikelihood(cmb, cov, mask)
    cur = like.r_curve(tau=0.1)
    s = cur.summary()
    return {"ml": cur.max_likelihood()[0], "mean": s["mean"], "sigma": s["sigma"],
            "chi2n": float(np.ravel(like.chi2(r=0.1, tau=0.1))[0])}


def k_covariances(res, sky, model, ks, seed: int, antithetic: bool = False) -> dict:
    """``response_sim`` covariances averaged over the first K simulations, for each K in ``ks``
    (with ``antithetic``, K counts draws in pairs ``+n*, -n*``)."""
    from fgbias.separation.model import unit_data
    from fgbias.separation.response import simulated_response_covariance

    ref = unit_data(dataclasses.replace(sky.observation, maps=sky.total).select(model.channels), res.geometry)[0]
    rng = np.random.default_rng(seed)
    step = 2 if antithetic else 1
    acc, out = None, {}
    for k in range(step, max(ks) + 1, step):
        c = step * simulated_response_covariance(res.model, res.unit_data, res.posterior, ref, rng, step,
                                                 antithetic=antithetic)
        acc = c if acc is None else acc + c
        if k in ks:
            out[f"K{k}"] = _covariance(res.geometry, acc / k)
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    mode, test, nb = argv[0], argv[1], int(argv[2])
    case = get_case(test)
    model = case.model.model_copy(update={"nside_beta": nb})
    rows = []
    if mode == "scale":
        reals, alphas, out = [int(x) for x in argv[3].split(",")], [float(a) for a in argv[4].split(",")], argv[5]
    elif mode in ("kconv", "kanti"):
        reals, ks, out = range(int(argv[3]), int(argv[4])), [int(k) for k in argv[5].split(",")], argv[6]
    else:
        reals, out = range(int(argv[3]), int(argv[4])), argv[5]
    for i in reals:
        t0 = time.time()
        sky = simulate(case, 0.1, 2012, realization=i)
        res = separate(sky.observation, model, n_samples=0)
        row = {"real": i}
        if mode == "scale":
            cov, cov0 = split_response(res)
            for a in alphas:
                s = r_of(res.cmb.mean, _covariance(res.geometry, cov0 + a * (cov - cov0)), sky.mask)
                row.update({f"{k}_{a}": v for k, v in s.items()})
        elif mode in ("kconv", "kanti"):
            anti = mode == "kanti"
            covs = {"own": res.handoff_covariances["response"],
                    **k_covariances(res, sky, model, ks, (41_000 if anti else 31_000) + i, antithetic=anti)}
            for tag, cov in covs.items():
                s = r_of(res.cmb.mean, cov, sky.mask)
                row.update({"ml_" + tag: s["ml"], "mean_" + tag: s["mean"], "sig_" + tag: s["sigma"],
                            "chi2n_" + tag: s["chi2n"]})
        else:
            rng = np.random.default_rng(90_000 + i)
            o2 = dataclasses.replace(sky.observation, maps=sky.total + sky.observation.sigma * rng.standard_normal(sky.total.shape))
            res2 = separate(o2, model, n_samples=0)
            for tag, cov in (("own", res.handoff_covariances["response"]), ("indep", res2.handoff_covariances["response"])):
                s = r_of(res.cmb.mean, cov, sky.mask)
                row.update({"ml_" + tag: s["ml"], "sig_" + tag: s["sigma"], "chi2n_" + tag: s["chi2n"]})
        row["s"] = time.time() - t0
        rows.append(row)
        print(json.dumps(row), flush=True)
        with open(out, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
