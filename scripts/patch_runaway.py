"""Terms of one unit's index log posterior along a straight path from the truth to a support corner.

Issue 9, item 1.  For a unit (patch and Stokes parameter) with P elements, amplitudes integrated
out under an amplitude prior of density ``|M_e(beta)|^((1 - c) / 2)`` per element (c = 1: the
paper's flat prior; c = 0: the conditional Jeffreys prior), the log posterior of the indices is::

    ln p(beta | d) = ln prior(beta) - (1/2) sum_e chi2_min,e(beta) - (c/2) sum_e ln|M_e(beta)| + const

This prints the three terms (relative to their value at the truth) at points
``beta(t) = truth + t (corner - truth)``, t = 0 .. 1, and the exact posterior moments of the
unit under both amplitude priors.  It also prints the expected value of the chi2 term over noise
realizations, ``E[chi2_min(beta)] = sum_e |P_perp(beta) W^1/2 A0 a_e|^2 + P (C - K)``, evaluated
at the unit's own best-fit amplitudes at the truth, which separates what the data say from the
noise.

Usage::

    python scripts/patch_runaway.py SIMDIR [--nside-beta 1] [--patch 2] [--stokes U] [--corner -1.5,-1.0]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("simdir")
    ap.add_argument("--nside-beta", type=int, default=1)
    ap.add_argument("--patch", type=int, default=2)
    ap.add_argument("--stokes", choices=["Q", "U"], default="U")
    ap.add_argument("--truth", default="-3.0,1.5", help="beta_s,beta_d at t = 0")
    ap.add_argument("--corner", default=None, help="beta_s,beta_d at t = 1 (default: the exact posterior mean)")
    ap.add_argument("--n", type=int, default=11)
    ap.add_argument("--json", default=None, help="write the table here")
    a = ap.parse_args(argv)

    from fgbias.config import case_from_dict, load_toml
    from fgbias.observation import read_observation
    from fgbias.separation import exact as E
    from fgbias.separation import linalg
    from fgbias.separation.model import build_model, make_geometry, unit_data

    data_cfg = load_toml(f"{a.simdir}/config.resolved.toml")
    data_cfg.pop("run", None)
    model = case_from_dict(data_cfg).model.model_copy(update={"nside_beta": a.nside_beta})
    obs = read_observation(a.simdir)
    out = {}
    for prior in ("flat", "jeffreys"):
        m = model.model_copy(update={"amplitude_prior": prior})
        sm, obs_sel = build_model(m, obs)
        geom = make_geometry(obs_sel.nside, a.nside_beta, m.qu_common)
        unit = a.patch + (geom.n_patch if a.stokes == "U" else 0)
        d, w = unit_data(obs_sel, geom)
        data = E.UnitData.build(d[unit:unit + 1], w[unit:unit + 1])
        post = E.run_exact(sm, data)
        out[prior] = {"beta_mean": post.beta_mean[0].tolist(), "beta_std": np.sqrt(np.diag(post.beta_cov[0])).tolist()}
    truth = np.array([float(x) for x in a.truth.split(",")])
    corner = np.array([float(x) for x in a.corner.split(",")]) if a.corner else np.array(out["flat"]["beta_mean"])
    t = np.linspace(0.0, 1.0, a.n)
    path = truth[None, :] + t[:, None] * (corner - truth)[None, :]  # (n, D)
    sm, _ = build_model(model, obs)
    cols = [linalg._full(c, 1) for c in sm.columns([path[None, :, 0], path[None, :, 1]])]
    cond = linalg.Conditional(cols, data.wT, data.wdT, data.dwd, data.sum_ln_w, rank=1)
    chi2_e = cond.chi2_min()[0]  # (n, P)
    ld = np.broadcast_to(linalg.log_det(cond.L, cond.k)[0], chi2_e.shape[:1] + (cond.pw,))  # (n, Pw)
    p_el = data.n_elem
    chi2 = chi2_e.sum(axis=-1)
    vol = -0.5 * (ld.sum(axis=-1) * (p_el // ld.shape[-1]))
    lprior = sm.log_prior(path)
    # expected chi2_min over noise at the best-fit amplitudes of the truth (signal s_e = A0 a_e)
    a0 = cond.mean()
    s_true = sum(a0[k][0, 0][:, None] * cols[k][0, 0][None, :] for k in range(cond.k))  # (P, C) uK_RJ
    wv = data.wT[0, :, 0]  # (C,) uniform noise
    e_chi2 = []
    for i in range(a.n):
        A = np.stack([c[0, i] if c.shape[1] > 1 else c[0, 0] for c in cols], axis=-1)  # (C, K)
        Aw = A * np.sqrt(wv)[:, None]
        q, _ = np.linalg.qr(Aw)
        x = s_true * np.sqrt(wv)[None, :]
        perp = x - (x @ q) @ q.T
        e_chi2.append(float(np.sum(perp * perp) + p_el * (len(wv) - cond.k)))
    e_chi2 = np.array(e_chi2)
    snr = float(np.sum(s_true**2 * wv[None, :]) / p_el)
    rows = []
    print(f"unit: patch {a.patch} {a.stokes} at Nside_beta {a.nside_beta}, P = {p_el} elements, C = {len(wv)} channels, "
          f"signal chi2 per element at the truth (|W^1/2 A0 a_e|^2) = {snr:.2f}")
    for prior, o in out.items():
        print(f"  exact posterior, {prior:8s} amplitude prior: beta = " +
              ", ".join(f"{mu:+.3f} +- {sd:.3f}" for mu, sd in zip(o["beta_mean"], o["beta_std"])))
    print(f"{'t':>5} {'beta_s':>7} {'beta_d':>7} {'ln prior':>9} {'-chi2/2':>9} {'-E[chi2]/2':>10} {'-lnM/2 sum':>10} "
          f"{'flat':>9} {'jeffreys':>9}")
    for i in range(a.n):
        r = {"t": float(t[i]), "beta": path[i].tolist(), "ln_prior": float(lprior[i] - lprior[0]),
             "minus_half_chi2": float(-0.5 * (chi2[i] - chi2[0])), "minus_half_expected_chi2": float(-0.5 * (e_chi2[i] - e_chi2[0])),
             "volume": float(vol[i] - vol[0])}
        r["flat"] = r["ln_prior"] + r["minus_half_chi2"] + r["volume"]
        r["jeffreys"] = r["ln_prior"] + r["minus_half_chi2"]
        rows.append(r)
        print(f"{t[i]:5.2f} {path[i, 0]:7.3f} {path[i, 1]:7.3f} {r['ln_prior']:9.2f} {r['minus_half_chi2']:9.2f} "
              f"{r['minus_half_expected_chi2']:10.2f} {r['volume']:10.2f} {r['flat']:9.2f} {r['jeffreys']:9.2f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "P": p_el, "signal_chi2_per_element": snr, "posterior": out, "path": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
