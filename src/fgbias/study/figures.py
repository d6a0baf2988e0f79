"""The study's figures, after the paper's Figs. 1-7 (PNG, matplotlib's Agg backend).

* ``r_wrong_model.png`` (Fig. 1), ``r_extra_components.png`` (Fig. 2), ``r_priors.png``
  (Fig. 4), ``r_mitigation.png`` (Fig. 5): posteriors of r of mismatch cases against their
  baseline, for input r = 0 and r = 0.1 (realization 0);
* ``beta_s_maps.png`` (Fig. 6): posterior mean and standard deviation of the Q synchrotron
  index for F, F2 and F3;
* ``frequency_rms.png`` (Fig. 3) and ``frequency_rms_ff_sd.png`` (Fig. 7): rms over the
  unmasked sky of each foreground component against frequency, in uK_RJ, with the rms of the
  CMB E-mode (tau = 0.1) and B-mode (r = 0.1) signals.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fgbias.study.stages import read_curve  # noqa: E402

GROUPS = {
    "r_wrong_model.png": ("Incorrect model (paper Fig. 1)", ["1", "A", "B", "C"]),
    "r_extra_components.png": ("Extra components (paper Fig. 2)", ["1", "D", "E"]),
    "r_priors.png": ("Incorrect priors (paper Fig. 4)", ["2", "F", "G", "1", "H", "I"]),
    "r_mitigation.png": ("Mitigation (paper Fig. 5)", ["2", "F", "F2", "F3", "G", "G2"]),
}


def _cell_index(cells):
    return {(c.case, c.r, c.realization): c for c in cells}


def _plot_curves(ax, idx, results, cases, r_in, title):
    for cid in cases:
        cell = idx.get((cid, r_in, 0))
        if cell is None:
            continue
        curve = read_curve(Path(results[cell.like_r.key].path) / "likelihood" / "r_grid.csv")
        keep = curve["r"] >= 0
        x, p = curve["r"][keep], curve["posterior"][keep]
        style = "-" if cid in ("1", "2") else "--"
        ax.plot(x, p / p.max(), style, label=f"test {cid}")
    ax.axvline(r_in, color="k", lw=0.8, alpha=0.5)
    ax.set_xlabel("r")
    ax.set_ylabel("posterior / max")
    ax.set_xlim(0, 0.4)
    ax.set_title(title, fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def _r_figures(fig_dir, cells, results, cfg) -> list[str]:
    idx = _cell_index(cells)
    made = []
    for fname, (title, cases) in GROUPS.items():
        cases = [c for c in cases if c in cfg.cases]
        if not cases:
            continue
        if fname == "r_priors.png":
            fig, axes = plt.subplots(2, 2, figsize=(10, 7))
            for j, r_in in enumerate(cfg.r_inputs[:2]):
                _plot_curves(axes[0, j], idx, results, [c for c in ["2", "F", "G"] if c in cases], r_in,
                             f"synchrotron prior, input r = {r_in:g}")
                _plot_curves(axes[1, j], idx, results, [c for c in ["1", "H", "I"] if c in cases], r_in,
                             f"dust prior, input r = {r_in:g}")
        else:
            fig, axes = plt.subplots(1, len(cfg.r_inputs), figsize=(10, 3.8), squeeze=False)
            for j, r_in in enumerate(cfg.r_inputs):
                _plot_curves(axes[0, j], idx, results, cases, r_in, f"{title}, input r = {r_in:g}")
        fig.tight_layout()
        _save(fig, fig_dir / fname)
        made.append(fname)
    return made


def _beta_maps(fig_dir, cells, results, cfg) -> list[str]:
    import healpy as hp

    from fgbias.io import read_map

    idx = _cell_index(cells)
    cases = [c for c in ("F", "F2", "F3") if c in cfg.cases]
    r_in = 0.1 if 0.1 in cfg.r_inputs else cfg.r_inputs[0]
    found = []
    for cid in cases:
        cell = idx.get((cid, r_in, 0))
        sep = Path(results[cell.separate.key].path) / "separation"
        mean = sorted(sep.glob("beta_synchrotron*mean*.fits"))
        std = sorted(sep.glob("beta_synchrotron*std*.fits"))
        if mean and std:
            found.append((cid, read_map(mean[0], fields=(0,), unit="dimensionless").maps[0],
                          read_map(std[0], fields=(0,), unit="dimensionless").maps[0]))
    if not found:
        return []
    fig = plt.figure(figsize=(5 * len(found), 6.5))
    for j, (cid, m, s) in enumerate(found):
        hp.mollview(m, fig=fig.number, sub=(2, len(found), j + 1), title=f"test {cid}: mean beta_s (Q)",
                    min=-3.5, max=-2.0, cbar=True)
        hp.mollview(s, fig=fig.number, sub=(2, len(found), len(found) + j + 1), title=f"test {cid}: std beta_s (Q)",
                    min=0.0, max=0.5, cbar=True)
    _save(fig, fig_dir / "beta_s_maps.png")
    return ["beta_s_maps.png"]


def cmb_rms_rj(nu_ghz, nside, r=0.1, tau=0.1):
    """rms per Stokes parameter (uK_RJ) of the E-only and B-only CMB at ``nside`` (pixel window, lmax 4 Nside)."""
    from fgbias.spectra import lmax_for_nside, load_spectra, pixel_window
    from fgbias.units import cmb_to_rj

    lmax = lmax_for_nside(nside)
    s = load_spectra(r=r, tau=tau)
    _, wp = pixel_window(nside, lmax)
    ell = np.arange(lmax + 1)
    # <Q^2 + U^2> = sum (2l+1)/(4 pi) (C_EE + C_BB) w_l^2; per Stokes half of it
    e = np.sqrt(np.sum((2 * ell + 1) / (8 * np.pi) * s.ee[: lmax + 1] * wp**2))
    b = np.sqrt(np.sum((2 * ell + 1) / (8 * np.pi) * s.bb[: lmax + 1] * wp**2))
    f = cmb_to_rj(np.asarray(nu_ghz))
    return e * f, b * f


def _finish_rms(fig, ax, nu, e, b, nside, ylim, title, path) -> None:
    """Add the CMB E and B rms curves and the common axes of the frequency figures, and save."""
    ax.loglog(nu, e, "b-", label="CMB E, tau = 0.1")
    ax.loglog(nu, b, "b--", label="CMB B, r = 0.1")
    ax.set_xlabel("frequency [GHz]")
    ax.set_ylabel(f"rms over the unmasked sky [uK_RJ], Nside {nside}")
    ax.set_ylim(*ylim)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path: Path) -> None:
    """Save a figure atomically (a killed run leaves no half-written PNG) and close it."""
    from fgbias.atomic import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _frequency_figures(fig_dir, cfg) -> list[str]:
    from fgbias.config import get_case, with_overrides
    from fgbias.sky.foregrounds import build_foregrounds
    from fgbias.sky.mask import p06like_mask
    from fgbias.sky.templates import real_templates

    nside = cfg.nside
    nu = np.geomspace(5, 400, 80)
    mask = p06like_mask(nside)
    tmpl = real_templates(nside)

    def rms(model):
        return np.array([np.sqrt(np.mean(model.get_emission(v)[:, mask] ** 2)) for v in nu])

    def comps(case_id):
        case = with_overrides(get_case(case_id), nside=nside)
        return {m.name: m for m in build_foregrounds(case.simulation, tmpl, nside)}

    base = comps("1")
    e, b = cmb_rms_rj(nu, nside)
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.loglog(nu, rms(base["synchrotron"]), "r-", label="synchrotron, beta_s = -3 (test 1)")
    ax.loglog(nu, rms(base["dust"]), "m-", label="dust, beta_d = 1.5 (test 1)")
    ax.loglog(nu, rms(comps("C")["synchrotron"]), "r--", label="synchrotron with curvature C = -0.3 (test C)")
    ax.loglog(nu, rms(comps("A")["dust"]), "m--", label="two-component dust (tests A, B)")
    # the priors' effect in low signal-to-noise pixels: the index set to the prior mean, pivots 30 / 353 GHz
    s30 = base["synchrotron"].get_emission(30.0)
    d353 = base["dust"].get_emission(353.0)
    ax.loglog(nu, [np.sqrt(np.mean((s30 * (v / 30.0) ** -2.5)[:, mask] ** 2)) for v in nu], "r:",
              label="synchrotron extrapolated from 30 GHz with beta_s = -2.5 (test F prior)")
    ax.loglog(nu, [np.sqrt(np.mean((d353 * (v / 353.0) ** 2.0)[:, mask] ** 2)) for v in nu], "m:",
              label="dust extrapolated from 353 GHz with beta_d = 2.0 (test H prior)")
    _finish_rms(fig, ax, nu, e, b, nside, (1e-3, 1e3), "Foreground and CMB polarization rms (paper Fig. 3)",
                fig_dir / "frequency_rms.png")

    fig, ax = plt.subplots(figsize=(7, 5))
    ax.loglog(nu, rms(comps("D")["freefree"]), "g-", label="1% polarized free-free (test D)")
    ax.loglog(nu, rms(comps("E")["spinning_dust"]), "c-", label="1% polarized spinning dust (test E)")
    _finish_rms(fig, ax, nu, e, b, nside, (1e-4, 1e2), "Free-free and spinning dust (paper Fig. 7)",
                fig_dir / "frequency_rms_ff_sd.png")
    return ["frequency_rms.png", "frequency_rms_ff_sd.png"]


def make_figures(out: Path, cfg, cells, results) -> list[str]:
    """Write every figure into ``out/figures`` and return their file names."""
    fig_dir = Path(out) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    made = _r_figures(fig_dir, cells, results, cfg)
    made += _beta_maps(fig_dir, cells, results, cfg)
    made += _frequency_figures(fig_dir, cfg)
    return made
