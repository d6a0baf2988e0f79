"""Acceptance ensembles of issue 9: tests 1 and 2 with the spectral indices on patches.

For each test, realization (seed, realization i) and Nside_beta, with the default settings (the
amplitude prior 'auto': flat per pixel, Jeffreys on patches) or ``--amplitude-prior``:

* ``near_bound``: units whose posterior-mean index lies within one prior sigma of a support
  bound (the separation's own diagnostic; the truth is never there in tests 1 and 2);
* ``far3``: the fraction of (unit, index) pairs more than 3 posterior sigma from the truth, with
  the truth of a patch the mean of the true index map over its pixels (test 1: uniform, so the
  fraction should be ~0.0027 by chance; test 2: the truth varies inside a patch, a physical bias);
* ``rms_q``, ``rms_u``: the CMB residual rms (posterior mean - true CMB) over the unmasked pixels,
  uK_CMB, beside the per-pixel fit's on the same sky;
* with ``--r``: the maximum-likelihood r and its sigma from the pixel likelihood (default
  hand-off), at fixed tau = 0.1.

Writes a JSON with every row and prints a markdown summary: mean +- standard error over the
realizations.  Usage::

    python scripts/patch_ensemble.py --tests 1,2 --nside-beta 1,2,4,8,16 --realizations 10 --out ens.json [--r]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def unit_truth(geom, sm, params: dict) -> np.ndarray:
    """(U, D) true index of each unit: the mean of the true map over the patch's pixels."""
    key = {"synchrotron_beta": "beta_synchrotron", "dust_beta": "beta_dust"}
    out = np.empty((geom.n_units, sm.n_dim))
    for j, name in enumerate(sm.free_names):
        m = params[key[name]][0]
        per_patch = m[geom.patch_pixels].mean(axis=1)
        out[:, j] = per_patch[geom.unit_patch]
    return out


def one(case, model, r: float, seed: int, realization: int, nside_beta: int, do_r: bool, sky=None,
        noise: str = "response") -> dict:
    from fgbias.separation import separate, write_separation
    from fgbias.separation.handoff import get_handoff

    t0 = time.perf_counter()
    ref = sky.total if get_handoff(noise).needs_reference_sky else None
    # a seed per realization, as the study uses: response_sim's noise draws differ from map to map
    res = separate(sky.observation, model.model_copy(update={"nside_beta": nside_beta}), n_samples=0,
                   reference_sky=ref, seed=seed + 1000 * realization)
    geom = res.geometry
    post = res.posterior
    truth = unit_truth(geom, res.model, sky.parameters)
    z = (post.beta_mean - truth) / np.sqrt(np.diagonal(post.beta_cov, axis1=1, axis2=2))
    keep = sky.mask > 0.5
    resid = res.cmb.mean - sky.cmb
    row = {"test": case.id, "realization": realization, "nside_beta": nside_beta,
           "amplitude_prior": res.model.amplitude_prior.name, "noise": noise, "n_units": geom.n_units,
           "near_bound": res.diagnostics["units_near_bound"], "far3": float(np.mean(np.abs(z) > 3)),
           "n_far3": int(np.sum(np.abs(z) > 3)), "n_z": int(z.size), "max_abs_z": float(np.max(np.abs(z))),
           "rms_q": float(np.sqrt(np.mean(resid[0, keep] ** 2))), "rms_u": float(np.sqrt(np.mean(resid[1, keep] ** 2))),
           "grid_check_max": res.diagnostics.get("grid_check_max"),
           "beta_bias": (post.beta_mean - truth).mean(axis=0).tolist()}
    if do_r:
        from fgbias.likelihood.cli import run_likelihood

        with tempfile.TemporaryDirectory() as tmp:
            write_separation(res, Path(tmp) / "sep")
            s = run_likelihood(Path(tmp) / "sep", "r", Path(tmp) / "like", tau=0.1, noise=noise)
            row.update(r_ml=s.get("ml"), r_mean=s.get("mean"), r_sigma=s.get("sigma"))
            if noise != "response":  # the default hand-off on the same map, for the paired difference
                s0 = run_likelihood(Path(tmp) / "sep", "r", Path(tmp) / "like0", tau=0.1, noise="response")
                row.update(r_ml_response=s0.get("ml"), r_mean_response=s0.get("mean"), r_sigma_response=s0.get("sigma"))
    row["wall_s"] = time.perf_counter() - t0
    return row


def summarize(rows: list[dict], r_input: float = 0.1) -> str:
    """Markdown: per (test, Nside_beta) the acceptance quantities, mean +- SE over realizations.

    ``far3``: the pooled count against the chance rate 0.0027 with its Poisson probability of at
    least that many; ``rms - per pixel``: the paired difference from the per-pixel fit of the same
    realization (negative: the patch fit is better); ``r bias``: (mean r_ML - r_input) / mean sigma,
    with its standard error.
    """
    from scipy.stats import poisson

    keys = sorted({(r["test"], r["nside_beta"]) for r in rows}, key=lambda k: (k[0], k[1]))
    finest = max(r["nside_beta"] for r in rows)  # the per-pixel fit
    pix = {(r["test"], r["realization"]): r for r in rows if r["nside_beta"] == finest}
    lines = ["| test | Nside_beta | prior | N | near bound (units) | > 3 sigma (pooled; P(>= k) by chance) | "
             "rms Q − per pixel (uK) | rms U − per pixel (uK) | r_ML (mean ± SE) | sigma_r | r bias (sigma) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for t, nb in keys:
        sub = [r for r in rows if r["test"] == t and r["nside_beta"] == nb]
        n = len(sub)

        def ms(vals, fmt="{:+.3f}"):
            v = np.asarray([x for x in vals if x is not None], dtype=float)
            if v.size == 0:
                return "-"
            se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else float("nan")
            return (fmt + " ± " + fmt.replace("+", "")).format(v.mean(), se)

        nz = sum(r["n_z"] for r in sub)
        nf = sum(r["n_far3"] for r in sub)
        p_chance = float(poisson.sf(nf - 1, 0.0027 * nz)) if nf > 0 else 1.0
        dq = [r["rms_q"] - pix[(t, r["realization"])]["rms_q"] for r in sub if (t, r["realization"]) in pix]
        du = [r["rms_u"] - pix[(t, r["realization"])]["rms_u"] for r in sub if (t, r["realization"]) in pix]
        r_ml = np.array([r["r_ml"] for r in sub if r.get("r_ml") is not None], dtype=float)
        sig = np.array([r["r_sigma"] for r in sub if r.get("r_sigma") is not None], dtype=float)
        bias = "-"
        if r_ml.size > 1:
            bias = f"{(r_ml.mean() - r_input) / sig.mean():+.2f} ± {r_ml.std(ddof=1) / np.sqrt(r_ml.size) / sig.mean():.2f}"
        lines.append(f"| {t} | {nb} | {sub[0]['amplitude_prior']} | {n} | {sum(r['near_bound'] for r in sub)} of "
                     f"{sum(r['n_units'] for r in sub)} | {nf}/{nz} = {nf / nz:.4f} (expected {0.0027 * nz:.1f}; "
                     f"P = {p_chance:.2f}) | {ms(dq)} | {ms(du)} | {ms(r_ml, '{:.4f}')} | {sig.mean():.4f} | {bias} |")
    paired = [r for r in rows if r.get("r_ml_response") is not None]

    def _vs_pixel(sub, key, sigma):
        """Mean ± SE of (patch r_ML - per-pixel r_ML) over the realizations that have both, in sigma."""
        base = [pix.get((r["test"], r["realization"])) for r in sub]
        d = np.array([r[key] - b["r_ml"] for r, b in zip(sub, base)
                      if b is not None and b is not r and b.get("r_ml") is not None])
        if d.size < 2:
            return "-"
        return f"{d.mean() / sigma:+.2f} ± {d.std(ddof=1) / np.sqrt(d.size) / sigma:.2f} (N = {d.size})"

    if paired:
        lines += ["", f"Hand-off {paired[0]['noise']} against the default (response) on the same maps: ML r mean ± SE, "
                  "scatter (sd), bias in units of the mean sigma, the coverage of r_ML ± sigma (68% nominal), and the "
                  "paired difference.", "",
                  "| test | Nside_beta | N | hand-off | r_ML | sd | bias (sigma) | coverage | "
                  "response r_ML | response bias (sigma) | response coverage | paired difference (sigma) | "
                  "hand-off − per-pixel r_ML (sigma) | response − per-pixel r_ML (sigma) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for t, nb in sorted({(r["test"], r["nside_beta"]) for r in paired}):
            sub = [r for r in paired if r["test"] == t and r["nside_beta"] == nb]
            a = np.array([r["r_ml"] for r in sub])
            b = np.array([r["r_ml_response"] for r in sub])
            sa = np.array([r["r_sigma"] for r in sub])
            sb = np.array([r["r_sigma_response"] for r in sub])
            n = a.size
            se = lambda v: v.std(ddof=1) / np.sqrt(n)  # noqa: E731
            cov_a, cov_b = np.mean(np.abs(a - r_input) <= sa), np.mean(np.abs(b - r_input) <= sb)
            cse = np.sqrt(0.68 * 0.32 / n)
            lines.append(f"| {t} | {nb} | {n} | {sub[0]['noise']} | {a.mean():.4f} ± {se(a):.4f} | {a.std(ddof=1):.4f} | "
                         f"{(a.mean() - r_input) / sa.mean():+.2f} ± {se(a) / sa.mean():.2f} | {cov_a:.2f} (± {cse:.2f}) | "
                         f"{b.mean():.4f} ± {se(b):.4f} | {(b.mean() - r_input) / sb.mean():+.2f} ± {se(b) / sb.mean():.2f} | "
                         f"{cov_b:.2f} | {(a - b).mean() / sa.mean():+.2f} ± {se(a - b) / sa.mean():.2f} "
                         f"({int(np.sum(a > b))} of {n} higher) | {_vs_pixel(sub, 'r_ml', sa.mean())} | "
                         f"{_vs_pixel(sub, 'r_ml_response', sb.mean())} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tests", default="1,2")
    ap.add_argument("--nside-beta", default="1,2,4,8,16")
    ap.add_argument("--realizations", type=int, default=10)
    ap.add_argument("--first", type=int, default=0, help="first realization index")
    ap.add_argument("--seed", type=int, default=2012)
    ap.add_argument("--r-input", type=float, default=0.1)
    ap.add_argument("--nside", type=int, default=None, help="override the map Nside (default: the case's, 16)")
    ap.add_argument("--amplitude-prior", default=None, help="override the model's amplitude prior")
    ap.add_argument("--r", action="store_true", help="also the pixel likelihood of r (slow)")
    ap.add_argument("--r-nside-beta", default=None, help="with --r: only at these Nside_beta (default all)")
    ap.add_argument("--noise", default="response", help="the hand-off of the r likelihood (response_sim: "
                    "simulated about the simulator's sky)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    from fgbias.config import get_case
    from fgbias.sky.simulate import simulate

    rows = []
    out = Path(a.out)
    if out.exists():
        rows = json.loads(out.read_text())["rows"]
    done = {(r["test"], r["realization"], r["nside_beta"]) for r in rows}
    nbs = [int(x) for x in a.nside_beta.split(",")]
    r_nbs = set(nbs if a.r_nside_beta is None else [int(x) for x in a.r_nside_beta.split(",")])
    for t in a.tests.split(","):
        case = get_case(t)
        model = case.model
        if a.amplitude_prior:
            model = model.model_copy(update={"amplitude_prior": a.amplitude_prior})
        for i in range(a.first, a.first + a.realizations):
            todo = [nb for nb in nbs if (t, i, nb) not in done]
            if not todo:
                continue
            sky = simulate(case, a.r_input, a.seed, nside=a.nside, realization=i)
            for nb in todo:
                if nb > sky.nside:
                    continue
                row = one(case, model, a.r_input, a.seed, i, nb, a.r and nb in r_nbs, sky=sky, noise=a.noise)
                rows.append(row)
                print(json.dumps(row), flush=True)
                out.write_text(json.dumps({"args": vars(a), "rows": rows}, indent=1))
    print(summarize(rows, a.r_input))
    return 0


if __name__ == "__main__":
    sys.exit(main())
