"""Benchmark of the pixel likelihood: Nside 16 with the 74% P06-like mask (n = 4546).

The default (low-rank, :mod:`fgbias.likelihood.lowrank`) and the dense exact forms run side
by side on the same map, so that their ratio is meaningful on a loaded machine.  Times in
seconds, on a CMB (r = 0.1, tau = 0.1) plus white-noise (0.42 uK, the median of the study's
separations) map with diagonal N:

``geometry_s``              signal-covariance geometry and Wigner tables (once per mask);
``basis_s``                 the harmonic basis of the low-rank forms (once per mask);
``r_curve_s``               a full r likelihood (>= 1000 points, setup and summary included;
                            target <= 2 s), ``dense.r_curve_s`` the dense one, ``r_ratio`` their
                            ratio (dense / low-rank);
``tau_curve_s``             the tau likelihood on the 35 shipped values refined to >= 30 points
                            per posterior sigma (issue 21; target <= 3 s set before the
                            refinement), with ``dense.tau_curve_s`` and ``tau_ratio``;
``*_curve_again_s``         the same low-rank curve again, on a new instance in the same process:
                            the first call pages its n x n matrices in, which on the reference VM
                            (whose free memory goes back to its host) costs up to 0.7 s per
                            165 MB; a study worker pays that once (:mod:`fgbias.memory`);
``r_error``, ``tau_error``  max ``|Delta ln L|`` over the dense curve's 3-sigma range
                            (``ln L >= max - 4.5``), relative change of sigma and mean shift in
                            sigma, against the dense path (bounds 0.01, 1%);
``*_cpu_s``, ``*_cpu_ratio``  the same in CPU seconds of this process (all its threads): on a
                            machine shared with other jobs the wall times measure the others,
                            and with one thread (``FGBIAS_THREADS=1``) the CPU time is close to
                            the wall time the same work takes on a quiet core;
``load_average_1min``       the machine's load when the section started.

``fgbias bench --only likelihood32`` times Nside 32 (n about 18,000) with the same code in a
child process and reports its peak resident memory (low-rank forms only: the dense r form
needs an 18,000 x 18,000 eigendecomposition).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

#: Targets of the issue on the 2-core reference machine (seconds).
TARGET_R_CURVE_S = 2.0
TARGET_TAU_CURVE_S = 3.0
#: Peak memory allowed at Nside 32 (bytes).
TARGET_PEAK_BYTES = 8e9
#: White noise per Q/U pixel [uK_CMB]: the median posterior sigma of the study's separations
#: at Nside 16 (Planck-like noise inflated by foreground marginalization).
NOISE_UK = 0.42
#: Timing fields of a low-rank curve that the benchmark reports.
_LOWRANK_KEYS = ("l_cut", "l_cut_b", "modes", "exact_at", "check_dlnl")


def _problem(nside: int, seed: int = 2024, noise: float = NOISE_UK):
    from fgbias.products import CMBCovariance
    from fgbias.seeds import stream
    from fgbias.sky.cmb import cmb_realization
    from fgbias.sky.mask import p06like_mask

    npix = 12 * nside**2
    mask = p06like_mask(nside, 0.74)
    cmb = cmb_realization(nside, 0.1, seed)
    m = cmb + noise * stream(seed, "noise", 0, "bench").standard_normal((2, npix))
    cov = CMBCovariance("diagonal", np.full((2, npix), noise**2))
    return m, cov, mask


def _errors(fast, dense) -> dict:
    """Max |Delta ln L| over the dense curve's 3-sigma range, sigma ratio, mean shift.

    r: both exact functions at the dense curve's grid points there.  tau: the two curves are on
    grids refined each about its own posterior (issue 21), so the points the grids share (the
    shipped values) and the low-rank curve's interpolant at the dense curve's points are compared.
    """
    inside = dense.lnl >= np.max(dense.lnl) - 4.5
    if dense.param == "r":
        v = dense.values[inside & (dense.values >= 0)]
        dl = float(np.max(np.abs(fast.exact(v) - dense.exact(v))))
    else:
        dl = float(np.max(np.abs(fast._interpolant()(dense.values[inside]) - dense.lnl[inside])))
    sf, sd = fast.summary(), dense.summary()
    return {"max_abs_dlnl_3sigma": dl, "sigma_rel_change": float(sf["sigma"] / sd["sigma"] - 1),
            "mean_shift_sigma": float((sf["mean"] - sd["mean"]) / sd["sigma"])}


def _timed_curves(lik, what: str):
    """The curve, its wall time and its CPU time (all threads of this process), seconds."""
    t0, c0 = time.perf_counter(), time.process_time()
    curve = lik.r_curve(tau=0.1) if what == "r" else lik.tau_curve(r=0.1)
    curve.summary()
    return curve, time.perf_counter() - t0, time.process_time() - c0


def run(quick: bool = False) -> dict:
    """Time the likelihood, low-rank and dense side by side; ``quick`` uses Nside 8 (n = 1136)."""
    from fgbias.likelihood import lowrank
    from fgbias.likelihood.pixlike import PixelLikelihood
    from fgbias.likelihood.signal import clear_geometry_cache

    nside = 8 if quick else 16
    load = os.getloadavg()[0]
    m, cov, mask = _problem(nside)
    clear_geometry_cache()
    lowrank.clear_basis_cache()
    t0 = time.perf_counter()
    fast = PixelLikelihood(m, cov, mask)
    t_geo = time.perf_counter() - t0
    t0 = time.perf_counter()
    lowrank.harmonic_basis(nside, fast.pixels, lowrank.default_l_cut(fast.n, fast.geometry.lmax))
    t_basis = time.perf_counter() - t0
    dense = PixelLikelihood(m, cov, mask, dense=True)

    out: dict = {"nside": nside, "n": int(fast.n), "n_pixels": int(fast.pixels.size),
                 "load_average_1min": float(load), "noise_uK": NOISE_UK,
                 "geometry_s": float(t_geo), "geometry_mbytes": float(fast.geometry.nbytes / 1e6),
                 "basis_s": float(t_basis), "dense": {}}
    for what in ("r", "tau"):
        cf, tf, cpu_f = _timed_curves(fast, what)
        cd, td, cpu_d = _timed_curves(dense, what)
        # the same again on a new instance (nothing cached but the geometry and the harmonic
        # basis): what each further map costs once this process has paged its memory in
        _, t_again, _ = _timed_curves(PixelLikelihood(m, cov, mask), what)
        out[f"{what}_curve_again_s"] = float(t_again)
        out[f"{what}_curve_s"] = float(tf)
        out[f"{what}_curve_cpu_s"] = float(cpu_f)
        out["dense"][f"{what}_curve_cpu_s"] = float(cpu_d)
        out[f"{what}_cpu_ratio"] = float(cpu_d / cpu_f)
        out[f"{what}_points"] = int(cf.values.size)
        out[f"{what}_method"] = cf.timing.get("method")
        out[f"{what}_lowrank"] = {k: cf.timing[k] for k in _LOWRANK_KEYS if k in cf.timing}
        out["dense"][f"{what}_curve_s"] = float(td)
        out[f"{what}_ratio"] = float(td / tf)
        out[f"{what}_error"] = _errors(cf, cd)
        sf = cf.summary()
        out[f"{what}_summary"] = {k: sf[k] for k in ("mean", "sigma", "ml")}
        out[f"{what}_points_per_sigma"] = float(sf["grid"]["points_per_sigma"])
    out["load_average_1min_end"] = float(os.getloadavg()[0])
    out.update(target_r_curve_s=TARGET_R_CURVE_S, target_tau_curve_s=TARGET_TAU_CURVE_S,
               r_curve_within_target=bool(out["r_curve_s"] <= TARGET_R_CURVE_S),
               tau_curve_within_target=bool(out["tau_curve_s"] <= TARGET_TAU_CURVE_S))
    return out


def _child(nside: int) -> None:  # pragma: no cover - run in a subprocess by run_nside32
    import resource

    from fgbias.likelihood.pixlike import PixelLikelihood
    from fgbias.memory import keep_freed_memory

    keep_freed_memory()  # as in the command line that runs the benchmark

    m, cov, mask = _problem(nside)
    res: dict = {"nside": nside}
    t0 = time.perf_counter()
    lik = PixelLikelihood(m, cov, mask)
    res.update(n=int(lik.n), geometry_s=time.perf_counter() - t0)
    for what in ("tau", "r"):
        curve, t, cpu = _timed_curves(lik, what)
        res[f"{what}_curve_s"] = t
        res[f"{what}_curve_cpu_s"] = cpu
        res[f"{what}_method"] = curve.timing.get("method")
        res[f"{what}_lowrank"] = {k: curve.timing[k] for k in _LOWRANK_KEYS if k in curve.timing}
        res[f"{what}_summary"] = {k: curve.summary()[k] for k in ("mean", "sigma")}
    res["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps(res))


def run_nside32(quick: bool = False) -> dict:
    """Nside 32 (Nside 16 with ``quick``) in a child process: times and peak resident memory."""
    nside = 16 if quick else 32
    load = os.getloadavg()[0]
    code = f"from fgbias.likelihood.bench import _child; _child({nside})"
    env = dict(os.environ, FGBIAS_PROGRESS="0")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        # a negative code is the signal that ended the child (-11: SIGSEGV, -9: SIGKILL, e.g. the
        # out-of-memory killer); say which, since such a child leaves no Python traceback
        import signal

        why = (f"killed by {signal.Signals(-proc.returncode).name}" if proc.returncode < 0
               else f"exit status {proc.returncode}")
        return {"nside": nside, "failed": proc.stderr.strip().splitlines()[-1:] or ["no output"],
                "returncode": proc.returncode, "why": why, "wall_s": time.perf_counter() - t0}
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res.update(load_average_1min=float(load), wall_s=time.perf_counter() - t0,
               peak_gbytes=res["peak_rss_bytes"] / 1e9, target_peak_gbytes=TARGET_PEAK_BYTES / 1e9,
               peak_within_target=bool(res["peak_rss_bytes"] <= TARGET_PEAK_BYTES))
    return res
