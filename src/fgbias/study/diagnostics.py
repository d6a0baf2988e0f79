"""Calibration diagnostics of a hand-off on a simulation whose truth is known (issue 8).

For one simulated sky, its separation and one hand-off (:mod:`fgbias.separation.handoff`):

``chi2_per_n``
    ``m^T (S(r_in, tau) + N)^-1 m / n`` of the separated CMB map ``m`` over the ``n`` unmasked
    Q/U values, with ``S`` at the *input* r and tau: ``1 +- sqrt(2/n)`` when ``N`` is the map's
    error covariance and the model matches;
``z2_bins``
    the standardized residuals ``z = (m - s_cmb) / sqrt(N_ii)`` against the true CMB, per
    unmasked pixel and Stokes parameter, binned by the element's foreground signal-to-noise
    ``snr = sqrt(sum_c (f_c / sigma_c)^2)`` (``f_c`` the true total foreground in channel ``c``,
    ``sigma_c`` its noise, both uK_CMB): the mean of ``z^2`` in each bin (1 for a calibrated
    ``N``; below 1 where ``N`` is too large) and the mean of ``z`` (0 without a foreground
    residual).  The bins show *where* a covariance is wrong: the marginal one fails in the
    low-S/N pixels where the index prior dominates.

``index``
    the spectral parameters against the truth, per separation unit (a pixel, or a patch of
    ``nside_beta``; Q and U apart unless ``qu_common``), for every fitted parameter the sky has
    a true map of: ``z = (posterior mean - truth) / posterior sd`` with the truth of a patch the
    mean of the true map over its pixels (so where the index varies inside a patch, ``z``
    measures that physical bias too), pooled as ``n_far3`` of ``n_z`` beyond 3 (0.27% by chance
    for a calibrated posterior), ``max_abs_z``, the mean bias ``mean - truth`` per parameter,
    and ``near_bound`` (units whose posterior-mean index lies within one prior sigma of a
    support bound: the separation's own diagnostic); the CMB residual rms per Stokes parameter
    over the unmasked pixels (``rms_q_uK``, ``rms_u_uK``).  What ``scripts/patch_ensemble.py``
    measured (issue 23, item 2).

``fit``
    the separation's goodness of fit and evidence, what an analyst without the truth sees
    (:func:`fit_summary`): the total posterior-mean chi^2 over all units with its expectation
    ``U n_data`` and p-value, the total log evidence of the exact sampler, and the amplitude
    components (two fits' evidences compare only with the same amplitudes: each is normalized
    per unit of its amplitudes, fgbias.separation.exact).

Uses the truth, so it is a diagnostic of the method, never a method.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Edges of the foreground signal-to-noise bins.
SNR_EDGES = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, np.inf)


def foreground_snr(simdir: Path) -> np.ndarray:
    """``sqrt(sum_c (f_c / sigma_c)^2)`` per pixel and Stokes parameter (2, npix) of a simulation folder."""
    from fgbias.io import read_map
    from fgbias.observation import read_observation
    from fgbias.units import MAP_UNIT

    simdir = Path(simdir)
    obs = read_observation(simdir)
    cmb = read_map(simdir / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    acc = np.zeros_like(cmb)
    for ch, sigma in zip(obs.channels, obs.sigma):
        fg = read_map(simdir / "truth" / ch.name / "total.fits", to_unit=MAP_UNIT).maps - cmb
        acc += (fg / sigma) ** 2
    return np.sqrt(acc)


def residual_bins(z: np.ndarray, snr: np.ndarray, edges=SNR_EDGES) -> list[dict]:
    """Per S/N bin: count, mean z, mean z^2 of the standardized residuals."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (snr >= lo) & (snr < hi)
        k = int(sel.sum())
        out.append({"snr_lo": float(lo), "snr_hi": float(hi), "count": k,
                    "z_mean": float(z[sel].mean()) if k else None, "z2_mean": float((z[sel] ** 2).mean()) if k else None})
    return out


def fit_summary(sepdir: Path) -> dict:
    """Goodness of fit and evidence of one separation, from its ``separation.json``.

    Returns ``chi2_total`` (the sum over units of the posterior-mean chi^2), ``n_data`` (its
    expectation for a model that matches: one per datum, ``U n_data_per_unit``; the few fitted
    indices per unit are counted in the posterior mean), ``chi2_p`` (the upper tail of a chi^2
    distribution of ``n_data`` degrees of freedom), ``chi2_excess_sigma`` ((chi2 - n) /
    sqrt(2 n)), ``log_evidence`` (natural log, summed over units; None where the sampler gives
    none), ``amplitudes`` (component -> unit), ``amplitude_prior`` (two evidences compare only
    under the same amplitude prior and amplitudes: each is per unit of its amplitudes) and
    ``free_parameters``.
    """
    import json

    from scipy.stats import chi2 as chi2_dist

    s = json.loads((Path(sepdir) / "separation.json").read_text())
    total, n = float(s["chi2"]["total"]), int(s["chi2"]["n_data_total"])
    lnz = s.get("log_evidence", {}).get("total")
    return {"chi2_total": total, "n_data": n, "chi2_p": float(chi2_dist.sf(total, n)),
            "chi2_excess_sigma": (total - n) / float(np.sqrt(2.0 * n)),
            "log_evidence": None if lnz is None or not np.isfinite(lnz) else float(lnz),
            "amplitudes": dict(s["model"].get("amplitudes", {})), "amplitude_prior": s["model"].get("amplitude_prior"),
            "free_parameters": list(s["model"].get("free_parameters", []))}


#: The parameter prefixes of the simulator's truth files (``beta_synchrotron``, ...; the
#: separation names the same parameter ``synchrotron_beta``), longest first.
_TRUTH_PREFIXES = ("nu_peak", "curvature", "temperature", "beta")


def index_recovery(simdir: Path, sepdir: Path) -> dict:
    """The fitted spectral parameters against the truth, per unit (module docstring, ``index``)."""
    import json

    from fgbias.io import read_map
    from fgbias.separation.model import make_geometry

    simdir, sepdir = Path(simdir), Path(sepdir)
    summary = json.loads((sepdir / "separation.json").read_text())
    g = summary["geometry"]
    geom = make_geometry(int(g["nside"]), int(g["nside_beta"]), bool(g["qu_common"]))
    truth_by_name = {}
    for path in sorted((simdir / "truth").glob("*.fits")):
        stem = path.stem
        for prefix in _TRUTH_PREFIXES:
            if stem.startswith(prefix + "_"):
                truth_by_name[f"{stem[len(prefix) + 1:]}_{prefix}"] = path
                break
    first = geom.patch_pixels[:, 0]
    n_z = n_far3 = 0
    max_z = 0.0
    bias: dict[str, float] = {}
    for name, meta in summary["parameters"].items():
        stokes = name[-2:] if name[-2:] in ("_Q", "_U") else ""
        base = name[: len(name) - len(stokes)]
        if base not in truth_by_name:
            continue  # a parameter the sky does not have (a fitted temperature of a power-law sky)
        unit = meta.get("unit")
        truth = read_map(truth_by_name[base], fields=(0,), unit=unit).maps[0][geom.patch_pixels].mean(axis=1)
        mean = read_map(sepdir / f"beta_{name}_mean.fits", fields=(0,), unit=unit).maps[0][first]
        sd = read_map(sepdir / f"beta_{name}_std.fits", fields=(0,), unit=unit).maps[0][first]
        ok = sd > 0  # a unit the data fix exactly has no z
        z = (mean[ok] - truth[ok]) / sd[ok]
        n_z += int(z.size)
        n_far3 += int(np.sum(np.abs(z) > 3.0))
        max_z = max(max_z, float(np.max(np.abs(z)))) if z.size else max_z
        bias[name] = float(np.mean(mean - truth))
    diag = summary.get("diagnostics", {})
    return {"n_units": int(g.get("n_units", 0)), "near_bound": diag.get("units_near_bound"),
            "n_z": n_z, "n_far3": n_far3, "max_abs_z": max_z, "bias": bias}


def exact_chi2_from_curve(likedir: Path, param: str, noise: str, r: float, tau: float,
                          sepdir: Path | None = None) -> float | None:
    """``chi2_per_n`` at ``(r, tau)`` from a likelihood folder of ``param``, where that curve is exact there.

    A tau likelihood of the same map and hand-off at fixed ``r`` has already factorized
    ``S(r, tau_0) + N``, and an r likelihood at fixed ``tau`` ``S(r_0, tau) + N`` (each low-rank
    form is exact at its fiducial value and at its dense nodes, the dense form everywhere), so the
    diagnostic need not factorize it again.  ``likedir`` holds ``<param>_summary.json`` and
    ``<param>_grid.csv``.  Returns None when the folder is for another separation (``sepdir``,
    when given), hand-off or fixed value, was computed with a regularization, or the curve is not
    exact at the point.
    """
    import json

    from fgbias.likelihood.cli import read_grid

    if param not in ("r", "tau"):
        raise ValueError(f"param must be 'r' or 'tau', got {param!r}")
    fixed_name, fixed, point = ("r", r, tau) if param == "tau" else ("tau", tau, r)
    likedir = Path(likedir)
    try:
        s = json.loads((likedir / f"{param}_summary.json").read_text())
    except (OSError, ValueError):
        return None
    inputs = s.get("inputs", {})
    if float(inputs.get("regularization_uK2", 0.0)) != 0.0:
        return None
    if sepdir is not None and inputs.get("sepdir") != str(Path(sepdir).resolve()):
        return None
    timing = s.get("timing", {})
    exact_at = [float(t) for t in timing.get("exact_at", [])]
    held = s.get("fixed", {}).get(fixed_name)
    if (s.get("noise") != noise or held is None or abs(float(held) - fixed) > 1e-12
            or not (timing.get("method") == "dense" or any(abs(t - point) < 1e-9 for t in exact_at))):
        return None
    grid = read_grid(likedir / f"{param}_grid.csv")
    at = np.flatnonzero(np.abs(grid[param] - point) < 1e-9)
    if "chi2_per_n" not in grid or at.size == 0:
        return None
    return float(grid["chi2_per_n"][at[0]])


def exact_chi2_from_tau_curve(likedir: Path, noise: str, r: float, tau: float,
                              sepdir: Path | None = None) -> float | None:
    """:func:`exact_chi2_from_curve` of a tau likelihood folder."""
    return exact_chi2_from_curve(likedir, "tau", noise, r, tau, sepdir)


def diagnose(simdir: Path, sepdir: Path, noise: str, r: float, tau: float = 0.1,
             tau_likedir: Path | None = None, r_likedir: Path | None = None) -> dict:
    """chi2/n under ``S(r, tau) + N`` and the binned standardized residuals (see the module docstring).

    ``tau_likedir``, ``r_likedir``: a tau likelihood folder (at fixed r) and an r likelihood folder
    (at fixed tau) of the same separation and hand-off (:func:`exact_chi2_from_curve`); the first
    that is exact at ``(r, tau)`` gives chi2 instead of a Cholesky of ``S + N`` of its own (one
    n x n factorization per cell fewer in the study; equal to round-off).
    """
    from fgbias.io import nside_of_length, read_map
    from fgbias.likelihood.cli import _read_inputs
    from fgbias.likelihood.pixlike import PixelLikelihood, _mask_pixels
    from fgbias.units import MAP_UNIT

    cmb, cov, mask, _ = _read_inputs(Path(sepdir), None, noise)
    truth = read_map(Path(simdir) / "truth" / "cmb.fits", to_unit=MAP_UNIT).maps
    chi2 = None
    for param, likedir in (("tau", tau_likedir), ("r", r_likedir)):
        if chi2 is None and likedir is not None:
            chi2 = exact_chi2_from_curve(Path(likedir), param, noise, r, tau, sepdir)
    if chi2 is None:
        lik = PixelLikelihood(cmb, cov, mask)
        chi2 = float(np.ravel(lik.chi2(r=r, tau=tau))[0])
        keep = lik.pixels
    else:
        keep = _mask_pixels(mask, cmb.shape[-1], nside_of_length(cmb.shape[-1], "CMB map"))
    n = 2 * keep.size
    # the full diagonal: a region's shared-parameter modes (CMBCovariance.modes) included
    z = ((cmb - truth) / np.sqrt(cov.total_variance()))[:, keep].ravel()
    snr = foreground_snr(Path(simdir))[:, keep].ravel()
    resid = (cmb - truth)[:, keep]
    return {"noise": noise, "r_input": float(r), "tau": float(tau), "n": int(n), "chi2_per_n": chi2,
            "rms_q_uK": float(np.sqrt(np.mean(resid[0] ** 2))), "rms_u_uK": float(np.sqrt(np.mean(resid[1] ** 2))),
            "index": index_recovery(Path(simdir), Path(sepdir)), "fit": fit_summary(Path(sepdir)),
            "chi2_per_n_expected_sd": float(np.sqrt(2.0 / n)), "z_mean": float(z.mean()),
            "z2_mean": float(np.mean(z**2)), "residual_ms_uK2": float(np.mean(((cmb - truth)[:, keep]) ** 2)),
            "noise_mean_var_uK2": float(cov.total_variance()[:, keep].mean()), "z2_bins": residual_bins(z, snr)}
