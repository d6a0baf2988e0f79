"""``fgbias likelihood SEPDIR --param r|tau|r,tau --out DIR``: the pixel likelihood of a separation.

Reads ``SEPDIR/cmb_mean.fits`` (Q/U, uK_CMB), the covariance of the chosen hand-off
(``--noise``: by default ``auto``, ``SEPDIR/cmb_cov_response_sim.h5`` where the indices are on
patches and the separation has it, else ``SEPDIR/cmb_cov_response.h5``; ``SEPDIR/cmb_cov.h5`` for ``marginal``;
uK_CMB^2, with its block structure; see :mod:`fgbias.separation.handoff`) and ``SEPDIR/mask.fits`` (1 = keep; or ``--mask FILE``), and writes, atomically
(the folder appears complete or not at all):

``DIR/<param>_grid.csv``
    the grid: value(s), ``lnL`` (natural log, constant included), the normalized posterior
    density (flat prior, r >= 0) and, for r and tau, ``chi2_per_n = m^T (S + N)^-1 m / n`` at
    each point; ``<param>`` is ``r``, ``tau`` or ``r_tau``.  The r and tau grids are the coarse
    grid (r: 0..0.5 in 1001 points, extended as needed, or ``--r-max``/``--points``; tau: the 35
    shipped values) with a dense block about the posterior, so that it has at least 30 points
    per posterior sigma (:mod:`fgbias.likelihood.summary`, "Resolution"): the points are not
    evenly spaced;
``DIR/<param>_summary.json``
    mean, sigma, 95% upper limit (r), maximum likelihood, intervals, the grid (with its
    ``points_per_sigma``), ``a_lens`` and where it came from (``a_lens_from``), timings and
    provenance;
``DIR/<param>_likelihood.png``
    the curve (or the 2-D contours with marginals).

``--a-lens`` (issue 21) is the lensing amplitude of the signal covariance (the lensed scalar BB
times A_lens; 1 = no delensing).  By default it is the one the CMB was simulated with: the
separation's ``separation.json`` names its source folder, whose ``config.resolved.toml`` holds
``simulation.cmb.a_lens`` (a simulation written before the option existed has none: 1); a
source that is not a simulation folder, or is gone, gives 1, and the summary says which.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from fgbias.errors import ConfigError, MapError

__all__ = ["likelihood_cmd", "read_grid", "run_likelihood", "run_r_likelihoods", "PARAMS"]

PARAMS = ("r", "tau", "r,tau")


def _read_inputs(sepdir: Path, mask_path: Path | None, noise: str = "marginal"):
    from fgbias.io import read_map
    from fgbias.products import covariance_filename, read_cmb_mean, read_covariance

    sepdir = Path(sepdir)
    if not sepdir.is_dir():
        raise MapError(f"separation folder not found: {sepdir}")
    cov_path = sepdir / covariance_filename(noise)
    if not cov_path.is_file():
        from fgbias.separation.handoff import HANDOFFS

        how = ("it is computed only when the separation is given the noise-free sky (reference_sky)"
               if noise in HANDOFFS and HANDOFFS[noise].needs_reference_sky else "separate again with this version of fgbias")
        raise MapError(f"{sepdir} has no covariance for the hand-off --noise {noise} ({cov_path.name}); "
                       f"{how}, or choose --noise marginal")
    cmb = read_cmb_mean(sepdir / "cmb_mean.fits")
    cov = read_covariance(cov_path)
    mpath = Path(mask_path) if mask_path is not None else sepdir / "mask.fits"
    mask = read_map(mpath, fields=(0,), unit="dimensionless", what=f"mask {mpath}").maps[0]
    if np.any((mask < 0) | (mask > 1)):
        raise MapError(f"mask {mpath} has values outside [0, 1] (min {mask.min():g}, max {mask.max():g})")
    return cmb, cov, mask, mpath


def _choose_noise(sepdir: Path, noise: str | None, default: str) -> tuple[str, str | None]:
    """The hand-off to use, and a note when the default's covariance is absent.

    ``auto`` (:func:`fgbias.separation.handoff.resolve_handoff`) is resolved from the folder:
    patches if its ``separation.json`` says ``nside_beta < nside``, and the hand-offs whose
    covariance files it holds.  Without ``--noise`` the default is used where the folder has its
    covariance; a folder with only ``cmb_cov.h5`` (written by another code, or by an fgbias older
    than the hand-offs) is read as it is, and the note says so (printed and kept in the summary).
    """
    from fgbias.products import covariance_filename
    from fgbias.separation.handoff import HANDOFFS, resolve_handoff

    patches = False
    meta = sepdir / "separation.json"
    if meta.is_file():
        import json

        try:
            geom = json.loads(meta.read_text()).get("geometry", {})
            patches = geom.get("nside_beta") is not None and int(geom["nside_beta"]) < int(geom["nside"])
        except (ValueError, TypeError, AttributeError, KeyError):
            patches = False
    available = {h for h in HANDOFFS if (sepdir / covariance_filename(h)).is_file()}
    chosen = resolve_handoff(default if noise is None else noise, patches, available)
    if noise is not None or chosen in available or "marginal" not in available:
        return chosen, None
    return "marginal", (f"{sepdir} has no {covariance_filename(chosen)}: its {covariance_filename('marginal')} "
                        f"is used as N (as --noise marginal)")


def simulation_a_lens(sepdir: Path) -> tuple[float, str]:
    """The lensing amplitude the separation's CMB was simulated with, and where it was read.

    ``SEPDIR/separation.json`` names the source (a relative name is taken from the separation's
    working folder, ``provenance.cwd``); its ``config.resolved.toml`` holds
    ``simulation.cmb.a_lens``.  Returns ``(1.0, why)`` where there is no such record.
    """
    import json

    sepdir = Path(sepdir)
    try:
        meta = json.loads((sepdir / "separation.json").read_text())
    except (OSError, ValueError):
        return 1.0, f"default 1 ({sepdir} has no readable separation.json)"
    source = meta.get("source") if isinstance(meta, dict) else None
    if not isinstance(source, str) or not source:
        return 1.0, "default 1 (separation.json names no source)"
    src = Path(source)
    cwd = (meta.get("provenance") or {}).get("cwd") if isinstance(meta.get("provenance"), dict) else None
    if not src.is_absolute() and cwd:
        src = Path(cwd) / src
    return source_a_lens(src)


def source_a_lens(source: Path) -> tuple[float, str]:
    """``simulation.cmb.a_lens`` of a simulation folder's ``config.resolved.toml`` and where it
    was read; ``(1.0, why)`` for a folder without one (a data TOML, a moved folder)."""
    from fgbias.config import load_toml
    from fgbias.spectra import check_a_lens

    src = Path(source)
    cfg = src / "config.resolved.toml"
    if not cfg.is_file():
        return 1.0, f"default 1 (the source {src} is not a simulation folder with config.resolved.toml)"
    data = load_toml(cfg)
    cmb = data.get("simulation", {}).get("cmb", {}) if isinstance(data.get("simulation"), dict) else {}
    if not isinstance(cmb, dict) or "a_lens" not in cmb:
        return 1.0, f"{cfg} (no simulation.cmb.a_lens: simulated with 1)"
    return check_a_lens(cmb["a_lens"], f"simulation.cmb.a_lens of {cfg}"), f"{cfg} (simulation.cmb.a_lens)"


def _write_csv(path: Path, header: list[str], columns: list[np.ndarray], comment: str) -> None:
    with open(path, "w", newline="") as fh:
        fh.write(f"# {comment}\n")
        w = csv.writer(fh)
        w.writerow(header)
        for row in zip(*columns):
            w.writerow([repr(float(x)) for x in row])


def read_grid(path: Path) -> dict[str, np.ndarray]:
    """A ``<param>_grid.csv`` written by :func:`run_likelihood` (``#`` comment line, then a CSV
    header), as one float array per column."""
    with open(path, newline="") as fh:
        rows = [row for row in csv.reader(line for line in fh if not line.startswith("#"))]
    head, body = rows[0], np.array(rows[1:], dtype=float)
    return {h: body[:, i] for i, h in enumerate(head)}


def run_likelihood(
    sepdir: Path,
    param: str,
    out: Path,
    tau: float = 0.1,
    r: float = 0.0,
    r_max: float | None = None,
    points: int = 1001,
    regularization: float = 0.0,
    mask: Path | None = None,
    overwrite: bool = False,
    noise: str | None = None,
    dense: bool = False,
    a_lens: float | None = None,
) -> dict:
    """The work behind ``fgbias likelihood``; returns the summary written to ``*_summary.json``.

    ``noise`` names the hand-off (:mod:`fgbias.separation.handoff`): which of the separation's
    covariances of the CMB map is used as ``N`` (default :data:`DEFAULT_HANDOFF`).
    ``dense=True`` (``--exact-dense``) uses the dense exact forms instead of the low-rank ones
    (:mod:`fgbias.likelihood.lowrank`), the reference they are tested against.  ``a_lens``
    (``--a-lens``): lensing amplitude of ``S``; None takes the simulation's
    (:func:`simulation_a_lens`).
    """
    from fgbias.atomic import atomic_directory, check_output
    from fgbias.separation.handoff import DEFAULT_HANDOFF, check_handoff_name
    from fgbias.io import provenance, write_json
    from fgbias.likelihood.pixlike import PixelLikelihood, default_r_grid
    from fgbias.likelihood.plot import plot_curve, plot_surface
    from fgbias.spectra import check_a_lens, tau_range

    param = param.replace(" ", "")
    if param not in PARAMS:
        raise ConfigError(f"unknown --param {param!r}: choose r, tau or r,tau")
    lo, hi = tau_range()
    if not (math.isfinite(tau) and lo <= tau <= hi):
        raise ConfigError(f"--tau must be in {lo:g}..{hi:g} (the shipped spectra, interpolated between their "
                          f"values), got {tau}")
    if a_lens is not None:
        a_lens = check_a_lens(a_lens, "--a-lens")
    if not (math.isfinite(r) and r >= 0):
        raise ConfigError(f"--r must be finite and >= 0, got {r}")
    if int(points) < 3:
        raise ConfigError(f"--points must be at least 3, got {points}")
    r_grid = None if r_max is None else default_r_grid(r_max, points)
    requested = DEFAULT_HANDOFF if noise is None else check_handoff_name(noise)
    # a registered hand-off (resolve_handoff checked the name) or marginal
    noise, fallback = _choose_noise(Path(sepdir), noise, DEFAULT_HANDOFF)
    # the output folder before any reading: --out SEPDIR --overwrite must not destroy the input
    check_output(Path(out), overwrite, inputs=(Path(sepdir), mask))
    if a_lens is None:
        a_lens, a_lens_from = simulation_a_lens(Path(sepdir))
    else:
        a_lens_from = "--a-lens"

    cmb, cov, mk, mpath = _read_inputs(Path(sepdir), mask, noise)
    lik = PixelLikelihood(cmb, cov, mk, regularization=regularization, dense=dense, a_lens=a_lens)
    tag = param.replace(",", "_")
    inputs = _inputs_record(Path(sepdir), mpath, noise, cov, lik, regularization, dense, a_lens)

    if param == "r":
        curve = lik.r_curve(r_grid, tau=tau, points=points)
        summary, cols, header, comment = _r_outputs(curve, tau, a_lens)
    elif param == "tau":
        curve = lik.tau_curve(None, r=r)
        summary = curve.summary()
        post = curve.posterior()
        cols, header = [curve.values, curve.lnl, post, curve.quad / curve.n], ["tau", "lnL", "posterior", "chi2_per_n"]
        comment = (f"tau likelihood at fixed r = {r:g}, A_s exp(-2 tau) fixed, A_lens = {a_lens:g}; tau dimensionless; lnL natural log; "
                   f"posterior density per unit tau (flat prior on the grid); chi2_per_n = m^T (S + N)^-1 m / n")
    else:
        surf = lik.r_tau_surface(r_grid=None if r_grid is None else r_grid[r_grid >= 0])
        summary = surf.summary()
        post = surf.posterior()
        rr, tt = np.meshgrid(surf.r, surf.tau)
        cols, header = [rr.ravel(), tt.ravel(), surf.lnl.ravel(), post.ravel()], ["r", "tau", "lnL", "posterior"]
        comment = f"2-D (r, tau) likelihood, A_lens = {a_lens:g}; lnL natural log; posterior density per unit r per unit tau (flat prior, r >= 0)"
    _complete_summary(summary, a_lens, a_lens_from, noise, requested, fallback, inputs)

    with atomic_directory(Path(out), overwrite=overwrite, inputs=(Path(sepdir), mask)) as tmp:
        _write_csv(tmp / f"{tag}_grid.csv", header, cols, comment)
        write_json(tmp / f"{tag}_summary.json", summary)
        if param == "r,tau":
            plot_surface(surf, tmp / f"{tag}_likelihood.png")
        else:
            plot_curve(curve, tmp / f"{tag}_likelihood.png")
    return summary


def _r_outputs(curve, tau: float, a_lens: float) -> tuple[dict, list, list[str], str]:
    """Summary, CSV columns, header and comment line of an r curve."""
    summary = curve.summary()
    post = curve.posterior()
    cols, header = [curve.values, curve.lnl, post, curve.quad / curve.n], ["r", "lnL", "posterior", "chi2_per_n"]
    comment = (f"r likelihood at fixed tau = {tau:g}, A_lens = {a_lens:g}; r dimensionless; lnL natural log (constant -n/2 ln 2pi "
               f"included, maps in uK_CMB); posterior density per unit r, flat prior r >= 0 (0 below); "
               f"chi2_per_n = m^T (S + N)^-1 m / n")
    return summary, cols, header, comment


def _inputs_record(sepdir: Path, mpath: Path, noise: str, cov, lik, regularization: float, dense: bool,
                   a_lens: float) -> dict:
    """The summary's ``inputs``: where the map, mask and covariance came from, and the sizes."""
    return {"sepdir": str(Path(sepdir).resolve()), "mask": str(Path(mpath).resolve()),
            "noise": noise, "covariance_kind": cov.kind, "covariance_modes": cov.n_modes,
            "n_pixels": int(lik.pixels.size), "n": int(lik.n),
            "nside": int(lik.nside), "regularization_uK2": float(regularization),
            "exact_dense": bool(dense), "a_lens": float(a_lens)}


def _complete_summary(summary: dict, a_lens: float, a_lens_from: str, noise: str, requested: str,
                      fallback: str | None, inputs: dict) -> None:
    from fgbias.io import provenance

    summary["a_lens"] = float(a_lens)
    summary["a_lens_from"] = a_lens_from
    summary["noise"] = noise
    summary["noise_requested"] = requested
    if fallback:
        summary["noise_note"] = fallback
    summary["inputs"] = inputs
    summary["units"] = {"r": "dimensionless", "tau": "dimensionless", "maps": "uK_CMB", "covariance": "uK_CMB^2"}
    summary["provenance"] = provenance(stage="likelihood")


def run_r_likelihoods(sepdirs: dict[str, Path], out: Path, tau: float = 0.1, noise: str | None = None,
                      points: int = 1001) -> dict[str, dict]:
    """The r likelihood of several separations that share one covariance, factorized once.

    ``sepdirs`` maps a label to a separation folder; all of them must hold the same covariance
    file for the hand-off and the same mask, byte for byte (the maps of one separation at every
    input r, :mod:`fgbias.separation.shift`), else FgbiasError.  Each map's curve is the one
    :func:`run_likelihood` returns for it (:meth:`PixelLikelihood.r_curves_each`), written as
    ``out/<label>/r_grid.csv``, ``r_summary.json`` and ``r_likelihood.png`` into the existing
    folder ``out`` (the study task's working folder: its cache entry is made atomic there).
    Returns the summaries by label.
    """
    import hashlib

    from fgbias.errors import FgbiasError
    from fgbias.io import write_json
    from fgbias.likelihood.pixlike import PixelLikelihood
    from fgbias.likelihood.plot import plot_curve
    from fgbias.products import covariance_filename, read_cmb_mean
    from fgbias.separation.handoff import DEFAULT_HANDOFF, check_handoff_name

    if not sepdirs:
        raise FgbiasError("run_r_likelihoods needs at least one separation folder")
    requested = DEFAULT_HANDOFF if noise is None else check_handoff_name(noise)
    labels = list(sepdirs)
    first = Path(sepdirs[labels[0]])
    chosen, fallback = _choose_noise(first, noise, DEFAULT_HANDOFF)

    def digest(path: Path) -> str:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()

    shared = {name: digest(first / name) for name in (covariance_filename(chosen), "mask.fits")}
    for label in labels[1:]:
        d = Path(sepdirs[label])
        if _choose_noise(d, noise, DEFAULT_HANDOFF)[0] != chosen:
            raise FgbiasError(f"{d} resolves the hand-off to another covariance than {first}")
        for name, h in shared.items():
            if not (d / name).is_file() or digest(d / name) != h:
                raise FgbiasError(f"{d / name} differs from {first / name}: the r likelihoods of "
                                  f"{', '.join(labels)} cannot share one factorization")
    a_lens, a_lens_from = simulation_a_lens(first)
    for label in labels[1:]:
        if simulation_a_lens(Path(sepdirs[label]))[0] != a_lens:
            raise FgbiasError(f"the separations {', '.join(labels)} were simulated with different A_lens")
    # the first folder's covariance and mask are byte for byte those of every other (checked
    # above): read once; of the others only the map
    cmb, cov, mk, _ = _read_inputs(first, None, chosen)
    maps = [cmb] + [read_cmb_mean(Path(sepdirs[label]) / "cmb_mean.fits") for label in labels[1:]]
    lik = PixelLikelihood(maps[0], cov, mk, a_lens=a_lens)
    curves = lik.r_curves_each(np.stack(maps), tau=tau, points=points)
    out = Path(out)
    summaries = {}
    for label, curve in zip(labels, curves):
        summary, cols, header, comment = _r_outputs(curve, tau, a_lens)
        sepdir = Path(sepdirs[label])
        inputs = {**_inputs_record(sepdir, sepdir / "mask.fits", chosen, cov, lik, 0.0, False, a_lens),
                  "shared_with": [lab for lab in labels if lab != label]}
        _complete_summary(summary, a_lens, a_lens_from, chosen, requested, fallback, inputs)
        d = out / label
        d.mkdir(parents=True, exist_ok=False)
        _write_csv(d / "r_grid.csv", header, cols, comment)
        write_json(d / "r_summary.json", summary)
        plot_curve(curve, d / "r_likelihood.png")
        summaries[label] = summary
    return summaries


def likelihood_cmd(
    sepdir: Annotated[Path, typer.Argument(help="separation output folder (cmb_mean.fits, cmb_cov.h5, mask.fits)")],
    out: Annotated[Path, typer.Option("--out", help="output folder (must not exist unless --overwrite)")],
    param: Annotated[str, typer.Option("--param", help="r, tau or r,tau")] = "r",
    tau: Annotated[float, typer.Option("--tau", help="optical depth held fixed for the r likelihood (0.03..0.20: the shipped spectra, interpolated between their values)")] = 0.1,
    r: Annotated[float, typer.Option("--r", help="tensor-to-scalar ratio held fixed for the tau likelihood")] = 0.0,
    r_max: Annotated[Optional[float], typer.Option("--r-max", help="explicit r grid 0..R_MAX (must contain the posterior); default 0..0.5, extended automatically")] = None,
    points: Annotated[int, typer.Option("--points", help="points of the r grid")] = 1001,
    regularization: Annotated[float, typer.Option("--regularization", help="white noise (uK_CMB^2) added to the covariance diagonal, only if S + N is singular")] = 0.0,
    mask: Annotated[Optional[Path], typer.Option("--mask", help="mask FITS (1 = keep) instead of SEPDIR/mask.fits")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing output folder")] = False,
    noise: Annotated[Optional[str], typer.Option("--noise", help="hand-off: which covariance of the CMB map is N: auto "
                                                                 "(the default: response_sim on patches where the separation "
                                                                 "has it, else response), response (frequentist error of "
                                                                 "the posterior-mean map), response_sim (the same, simulated "
                                                                 "about the known sky) or marginal (the posterior covariance, "
                                                                 "the paper's recipe)",
                                                 show_default=False)] = None,
    exact_dense: Annotated[bool, typer.Option("--exact-dense", help="dense exact forms (the reference; slow) instead of the low-rank ones")] = False,
    a_lens: Annotated[Optional[float], typer.Option("--a-lens", help="lensing amplitude of the signal covariance: the lensed scalar BB "
                                                                     "times A_LENS (1 = no delensing); default: the one the "
                                                                     "separation's simulation recorded, else 1",
                                                    show_default=False)] = None,
) -> None:
    """Exact pixel likelihood of r and/or tau from a separation's CMB map and covariance."""
    s = run_likelihood(sepdir, param, out, tau=tau, r=r, r_max=r_max, points=points,
                       regularization=regularization, mask=mask, overwrite=overwrite, noise=noise,
                       dense=exact_dense, a_lens=a_lens)
    if s.get("noise_note"):
        typer.echo(f"note: {s['noise_note']}", err=True)
    typer.echo(f"wrote {out}: " + _one_line(s))


def _one_line(s: dict) -> str:
    if s.get("param") == "r,tau":
        return f"{_one_line(s['r'])}; {_one_line(s['tau'])}; correlation {s['correlation']:.3f}"
    text = f"{s['param']} = {s['mean']:.4g} +- {s['sigma']:.4g} (ML {s['ml']:.4g})"
    if s["param"] == "r" and "upper95" in s:
        text += f", r < {s['upper95']:.4g} (95%)"
    return text

