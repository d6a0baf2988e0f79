"""The study's figures, after the paper's Figs. 1-7 (PNG, matplotlib's Agg backend).

* ``r_wrong_model.png`` (Fig. 1), ``r_extra_components.png`` (Fig. 2), ``r_priors.png``
  (Fig. 4), ``r_mitigation.png`` (Fig. 5): posteriors of r of mismatch cases against their
  baseline, for input r = 0 and r = 0.1 (realization 0), with our and the paper's mean +- sigma
  (or 95% upper limit) as markers above the curves; a panel is drawn only for cases that ran;
  its r axis is the paper's 0 to 0.4, widened where a posterior (to 1e-3 of its peak) or a
  marker reaches beyond it (:func:`r_axis_max`);
* ``beta_s_maps.png`` (Fig. 6): the true synchrotron index beside its posterior mean and
  standard deviation for F, F2 and F3;
* ``frequency_rms.png`` (Fig. 3) and ``frequency_rms_ff_sd.png`` (Fig. 7): rms over the
  unmasked sky of each foreground component against frequency, in uK_RJ, with the rms of the
  CMB E-mode (tau = 0.1) and B-mode (r = 0.1) signals; the paper's rms range, widened where a
  curve (down to 1e-3 of its peak) leaves it (:func:`log_axis_range`);
* ``model_comparison.png`` (issue 22): detectability against bias, one point per compared pair
  and input r (:func:`fgbias.study.ensemble.comparison_statistics`): the r bias of the fit under
  test in its sigma against how far its chi^2 moved in units of the chi^2's own scatter (left)
  and against the evidence for the other model (right, where the two compare), realization
  mean +- SE, with the adaptive choice's bias as an open marker; the thresholds an analyst would
  act on are drawn (chi^2 p = 0.01 on one map, ln B = 5).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fgbias.study.stages import r_curve_dir, r_summary, read_curve  # noqa: E402

GROUPS = {
    "r_wrong_model.png": ("Incorrect model (paper Fig. 1)", ["1", "A", "B", "C"]),
    "r_extra_components.png": ("Extra components (paper Fig. 2)", ["1", "D", "E"]),
    "r_priors.png": ("Incorrect priors (paper Fig. 4)", ["2", "F", "G", "1", "H", "I"]),
    "r_mitigation.png": ("Mitigation (paper Fig. 5)", ["2", "F", "F2", "F3", "F4", "F5", "G", "G2", "G5", "1", "H", "H4",
                                                        "H5", "I5"]),
}


#: The sub-panels of a group figure: (title, cases) per row.  A row is drawn only when at least
#: one of its mismatch cases was run (a subset run draws no empty or baseline-only panel).
PANELS = {
    "r_priors.png": [("synchrotron prior", ["2", "F", "G"]), ("dust prior", ["1", "H", "I"])],
    # F4, H4: indices on Nside-4 patches, the paper's "larger pixels"; F5-I5: index priors learned
    # from the data (issue 9; drawn when run, e.g. fgbias paper --cases 1,2,F,F5)
    "r_mitigation.png": [("synchrotron prior", ["2", "F", "F2", "F3", "F4", "F5", "G", "G2", "G5"]),
                         ("dust prior", ["1", "H", "H4", "H5", "I", "I5"])],
}
BASELINES = ("1", "2")

#: The paper's r axis in Figs. 1, 2, 4 and 5: 0 to 0.4.
PAPER_R_MAX = 0.4
#: A curve is kept on its panel out to where it has fallen to this fraction of its peak.
TAIL_FRACTION = 1e-3


def r_axis_max(curves, markers=(), paper_max: float = PAPER_R_MAX, tail: float = TAIL_FRACTION,
               step: float = 0.1) -> float:
    """Upper end of a panel's r axis (its lower end is r = 0).

    ``curves``: ``(r, posterior)`` pairs; each must be shown out to the largest r where it is
    still ``tail`` of its peak. ``markers``: r values that must be on the panel (means,
    mean + sigma, 95% limits, the input r). The paper's ``paper_max`` where it holds all of
    them; else the next multiple of ``step`` that leaves 3% of room beyond the farthest.
    """
    need = 0.0
    for x, p in curves:
        x, p = np.asarray(x, dtype=float), np.asarray(p, dtype=float)
        ok = np.isfinite(x) & np.isfinite(p)
        if not ok.any() or not np.max(p[ok]) > 0:
            continue
        x, p = x[ok], p[ok]
        need = max(need, float(np.max(x[p >= tail * np.max(p)])))
    for m in markers:
        if m is not None and math.isfinite(m):
            need = max(need, float(m))
    if need <= paper_max:
        return paper_max
    return step * math.ceil(round(need * 1.03 / step, 9))


def log_axis_range(curves, paper: tuple[float, float], tail: float = TAIL_FRACTION) -> tuple[float, float]:
    """Limits of a logarithmic axis: the paper's ``paper`` range, widened (to the next factor of
    1.5 beyond the data) where a curve's peak lies above it or the curve, down to ``tail`` of its
    peak, below it (a curve that falls steeply, such as spinning dust above 100 GHz, may leave
    the panel below that)."""
    lo, hi = paper
    for y in curves:
        y = np.asarray(y, dtype=float)
        y = y[np.isfinite(y) & (y > 0)]
        if not y.size:
            continue
        peak = float(y.max())
        floor = max(float(y.min()), tail * peak)
        if peak > hi:
            hi = 1.5 * peak
        if floor < lo:
            lo = floor / 1.5
    return lo, hi


def _cell_index(cells):
    return {(c.case, c.r, c.realization): c for c in cells}


def _paper_r(case_id: str, r_in: float) -> tuple[float | None, float | None, float | None]:
    """The paper's (mean, sigma, 95% upper limit) of r for a case at input r (Table 2)."""
    from fgbias.config import get_case

    p = get_case(case_id).paper
    if r_in == 0.0:
        return p.r0_mean, p.r0_sigma, p.r0_upper95
    return p.r01_mean, p.r01_sigma, None


def _plot_curves(ax, idx, results, cases, r_in, title):
    """Posteriors of r (ours, curves) with ours and the paper's mean +- sigma (or 95% limit) above them."""
    n = 0
    shown, markers = [], [r_in]  # what the r axis must hold
    for cid in cases:
        cell = idx.get((cid, r_in, 0))
        if cell is None:
            continue
        curve = read_curve(r_curve_dir(results, cell) / "r_grid.csv")
        keep = curve["r"] >= 0
        x, p = curve["r"][keep], curve["posterior"][keep]
        style = "-" if cid in BASELINES else "--"
        (line,) = ax.plot(x, p / p.max(), style, label=f"test {cid}")
        shown.append((x, p))
        color = line.get_color()
        y = 1.10 + 0.12 * n
        ours = r_summary(results, cell)
        ax.errorbar([ours["mean"]], [y], xerr=[[ours["sigma"]]], fmt="o", color=color, ms=4, capsize=2, lw=1)
        markers += [ours["mean"], ours["mean"] + ours["sigma"]]
        pm, ps, pu = _paper_r(cid, r_in)
        if pm is not None and ps is not None:
            ax.errorbar([pm], [y + 0.05], xerr=[[ps]], fmt="D", mfc="white", color=color, ms=4, capsize=2, lw=1)
            markers += [pm, pm + ps]
        elif pu is not None:
            markers.append(pu)
            ax.annotate("", xy=(0.0, y + 0.05), xytext=(pu, y + 0.05),
                        arrowprops=dict(arrowstyle="->", color=color, lw=1, ls="--"))
            ax.plot([pu], [y + 0.05], "|", color=color, ms=8)
        n += 1
    ax.axvline(r_in, color="k", lw=0.8, alpha=0.5)
    ax.set_xlabel("r")
    ax.set_ylabel("posterior / max")
    # the paper's 0..0.4 where it holds every curve and marker (test H's posterior at input
    # r = 0.1 peaks beyond it); whiskers below r = 0, outside the prior, are cut at the axis
    ax.set_xlim(0, r_axis_max(shown, markers))
    ax.set_ylim(0, 1.12 + 0.12 * max(n, 1))
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_title(title, fontsize=9)
    from matplotlib.lines import Line2D

    handles, labels = ax.get_legend_handles_labels()
    handles += [Line2D([], [], marker="o", color="0.3", ls="", ms=4),
                Line2D([], [], marker="D", mfc="white", color="0.3", ls="", ms=4),
                Line2D([], [], color="0.3", ls="--", marker="|", ms=8),
                Line2D([], [], color="k", lw=0.8, alpha=0.5)]
    labels += ["ours: mean ± σ", "paper: mean ± σ", "paper: 95% upper limit", f"input r = {r_in:g}"]
    # lower right: empty on the paper's axis (the posteriors fall to zero by r ~ 0.25, the markers
    # sit above 1); on a widened axis the tail of the farthest posterior may pass under the
    # (translucent) legend, which elsewhere would cover the markers or a peak
    ax.legend(handles, labels, fontsize=7, loc="lower right")


def _r_figures(fig_dir, cells, results, cfg) -> list[str]:
    idx = _cell_index(cells)
    made = []
    for fname, (title, group) in GROUPS.items():
        rows = PANELS.get(fname, [(title, group)])
        # a row is drawn when a mismatch case of it ran; its baselines come along if they ran
        rows = [(t, [c for c in cs if c in cfg.cases]) for t, cs in rows]
        rows = [(t, cs) for t, cs in rows if any(c not in BASELINES for c in cs)]
        if not rows:
            continue
        ncol = len(cfg.r_inputs)
        fig, axes = plt.subplots(len(rows), ncol, figsize=(5.2 * ncol, 4.2 * len(rows)), squeeze=False)
        for i, (row_title, cases) in enumerate(rows):
            for j, r_in in enumerate(cfg.r_inputs):
                _plot_curves(axes[i, j], idx, results, cases, r_in, f"{row_title}, input r = {r_in:g}")
        fig.suptitle(f"{title}: posterior of r, Nside {cfg.nside}, realization 0", fontsize=10)
        fig.tight_layout()
        _save(fig, fig_dir / fname)
        made.append(fname)
    return made


def _read_param(path: Path):
    from fgbias.io import read_map

    mf = read_map(path, fields=(0,), unit=None)
    return mf.maps[0], mf.unit


def _beta_maps(fig_dir, cells, results, cfg) -> list[str]:
    """Fig. 6: for each of F, F2, F3 run, the true synchrotron index, its posterior mean and std."""
    import healpy as hp

    idx = _cell_index(cells)
    cases = [c for c in ("F", "F2", "F3") if c in cfg.cases]
    r_in = 0.1 if 0.1 in cfg.r_inputs else cfg.r_inputs[0]
    found = []
    for cid in cases:
        cell = idx.get((cid, r_in, 0))
        if cell is None:
            continue
        sep = Path(results[cell.separate.key].path) / "separation"
        mean = sorted(sep.glob("beta_synchrotron*mean*.fits"))
        std = sorted(sep.glob("beta_synchrotron*std*.fits"))
        truth = Path(results[cell.simulate.key].path) / "sim" / "truth" / "beta_synchrotron.fits"
        if mean and std:
            stokes = "Q" if "_Q_" in mean[0].name or mean[0].name.endswith("Q_mean.fits") else "Q, U"
            t = _read_param(truth)[0] if truth.is_file() else None
            found.append((cid, stokes, t, _read_param(mean[0])[0], _read_param(std[0])[0]))
    if not found:
        return []
    lo, hi = -3.5, -2.0  # the paper's Fig. 6 range of beta_s
    fig = plt.figure(figsize=(13, 3.3 * len(found)))
    for i, (cid, stokes, t, m, sd) in enumerate(found):
        panels = [(t, "true $\\beta_s$", lo, hi, "viridis"), (m, f"posterior mean $\\beta_s$ ({stokes})", lo, hi, "viridis"),
                  (sd, f"posterior std $\\beta_s$ ({stokes})", 0.0, 0.5, "magma")]
        for j, (mp, label, vmin, vmax, cmap) in enumerate(panels):
            sub = (len(found), 3, 3 * i + j + 1)
            if mp is None:  # a simulation written before truth maps existed
                ax = fig.add_subplot(*sub)
                ax.axis("off")
                ax.text(0.5, 0.5, f"test {cid}: no truth map in the simulation", ha="center", va="center")
                continue
            hp.mollview(mp, fig=fig.number, sub=sub, title=f"test {cid}: {label}", min=vmin, max=vmax, cmap=cmap,
                        unit="dimensionless", cbar=True, notext=True,
                        fontsize={"title": 9, "cbar_label": 8, "cbar_tick_label": 8})
    fig.suptitle(f"Synchrotron spectral index (paper Fig. 6), input r = {r_in:g}, Nside {cfg.nside}; "
                 "colour range of the paper", fontsize=10)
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
    """Add the CMB E and B rms curves, the channels and the common axes of the frequency figures, and save.

    ``ylim``: the paper's range, widened to hold every curve drawn (:func:`log_axis_range`)."""
    from fgbias.config import get_case
    from fgbias.instrument import combine

    ax.loglog(nu, e, "b-", label=r"CMB E, $\tau$ = 0.1")
    ax.loglog(nu, b, "b--", label="CMB B, r = 0.1")
    curves = [line.get_ydata() for line in ax.get_lines()]  # the rms curves (not the channel lines below)
    for k, ch in enumerate(combine(get_case("1").simulation.instrument).channels):
        ax.axvline(ch.freq_ghz, color="0.6", lw=0.6, ls=":", label="channels of the simulation" if k == 0 else None)
    ax.set_xlabel("frequency [GHz]")
    ax.set_ylabel(r"rms of Q, U over the unmasked sky [$\mu$K$_{\rm RJ}$]")
    ax.set_ylim(*log_axis_range(curves, ylim))
    ax.set_xlim(nu[0], nu[-1])
    # outside the axes: inside, the legend hides the curves where they cross
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.set_title(f"{title}, Nside {nside}", fontsize=9)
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
    fig, ax = plt.subplots(figsize=(10, 5))
    ax.loglog(nu, rms(base["synchrotron"]), "r-", label=r"synchrotron, $\beta_s$ = -3 (test 1)")
    ax.loglog(nu, rms(base["dust"]), "m-", label=r"dust, $\beta_d$ = 1.5 (test 1)")
    ax.loglog(nu, rms(comps("C")["synchrotron"]), "r--", label="synchrotron with curvature C = -0.3 (test C)")
    ax.loglog(nu, rms(comps("A")["dust"]), "m--", label="two-component dust (tests A, B)")
    # the priors' effect in low signal-to-noise pixels: the index set to the prior mean, pivots 30 / 353 GHz
    s30 = base["synchrotron"].get_emission(30.0)
    d353 = base["dust"].get_emission(353.0)
    ax.loglog(nu, [np.sqrt(np.mean((s30 * (v / 30.0) ** -2.5)[:, mask] ** 2)) for v in nu], "r:",
              label="synchrotron extrapolated from 30 GHz\n" r"with $\beta_s$ = -2.5 (test F prior)")
    ax.loglog(nu, [np.sqrt(np.mean((d353 * (v / 353.0) ** 2.0)[:, mask] ** 2)) for v in nu], "m:",
              label="dust extrapolated from 353 GHz\n" r"with $\beta_d$ = 2.0 (test H prior)")
    _finish_rms(fig, ax, nu, e, b, nside, (1e-3, 1e3), "Foreground and CMB polarization rms (paper Fig. 3)",
                fig_dir / "frequency_rms.png")

    fig, ax = plt.subplots(figsize=(10, 5))
    ax.loglog(nu, rms(comps("D")["freefree"]), "g-", label="1% polarized free-free (test D)")
    ax.loglog(nu, rms(comps("E")["spinning_dust"]), "c-", label="1% polarized spinning dust (test E)")
    _finish_rms(fig, ax, nu, e, b, nside, (1e-4, 1e2), "Free-free and spinning dust (paper Fig. 7)",
                fig_dir / "frequency_rms_ff_sd.png")
    return ["frequency_rms.png", "frequency_rms_ff_sd.png"]


def make_figures(out: Path, cfg, cells, results, comparison: list[dict] | None = None) -> list[str]:
    """Write every figure into ``out/figures`` and return their file names."""
    fig_dir = Path(out) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    made = _r_figures(fig_dir, cells, results, cfg)
    made += _beta_maps(fig_dir, cells, results, cfg)
    made += _frequency_figures(fig_dir, cfg)
    if comparison:
        made += _comparison_figure(fig_dir, comparison)
    return made


def _comparison_figure(fig_dir: Path, records: list[dict]) -> list[str]:
    """``model_comparison.png``: detectability (x) against the r bias in sigma (y)."""
    return ["model_comparison.png"] if comparison_figure(fig_dir / "model_comparison.png", {"": records}) else []


#: Markers of the studies in one comparison figure (``fgbias compare``), in the order given.
STUDY_MARKERS = ("o", "s", "^", "D", "v", "P")


def comparison_figure(path: Path, groups: dict[str, list[dict]]) -> bool:
    """Detectability (x: Delta chi^2 in its own sigma, and Delta ln Z) against the r bias of X in
    its sigma (y), one point per compared pair and input r, from one or more studies' comparison
    records (:func:`fgbias.study.ensemble.comparison_statistics`): colour = input r, marker =
    study (``groups``: label -> records; one unlabelled group for a study's own figure).  An open
    circle is the adaptive choice's bias (Y where ln B > 5).  Returns False when there is nothing
    to draw."""
    from scipy.stats import norm

    from fgbias.study.ensemble import CHI2_P_FLAG, EVIDENCE_DECISIVE

    groups = {k: [q for q in v if q.get("bias_x") is not None] for k, v in groups.items()}
    if not any(groups.values()):
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    r_ins = sorted({q["r_input"] for v in groups.values() for q in v})
    for ax, key, label in ((axes[0], "delta_chi2_sigma", r"$\Delta\chi^2 / \sqrt{2n}$  (X − Y)"),
                           (axes[1], "delta_ln_z", r"$\Delta\ln Z = \ln Z_Y - \ln Z_X$")):
        xs = []
        for g, (name, rec) in enumerate(groups.items()):
            marker = STUDY_MARKERS[g % len(STUDY_MARKERS)]
            for q in rec:
                if q.get(key) is None:
                    continue
                c = colors[r_ins.index(q["r_input"]) % len(colors)]
                se = q.get(key + "_se") if key == "delta_ln_z" else (
                    None if q.get("delta_chi2_se") is None else q["delta_chi2_se"] / math.sqrt(2.0 * q["n_data"]))
                ax.errorbar(q[key], q["bias_x"], xerr=se, yerr=q.get("bias_x_se"), fmt=marker, color=c, ms=5, capsize=2)
                if q.get("bias_adaptive") is not None and key == "delta_ln_z":
                    ax.plot(q[key], q["bias_adaptive"], "o", mfc="none", color=c, ms=9)
                ax.annotate(f"{q['x']}:{q['y']}", (q[key], q["bias_x"]), fontsize=7, xytext=(4, 3),
                            textcoords="offset points")
                xs.append(q[key])
        if not xs:
            ax.set_visible(False)
            continue
        # the threshold an analyst acts on: one map's chi2 at p = 0.01, or ln B = 5
        thr = float(norm.isf(CHI2_P_FLAG)) if key == "delta_chi2_sigma" else EVIDENCE_DECISIVE
        ax.axvline(thr, color="k", ls=":", lw=1)
        ax.axhline(0.0, color="0.6", lw=0.8)
        if max(abs(v) for v in xs) > 30:
            ax.set_xscale("symlog", linthresh=max(thr, 1.0))
        ax.margins(x=0.12, y=0.12)  # every marker and error bar inside the panel (issue 23, item 5)
        ax.set_xlabel(label)
        ax.set_ylabel("r bias of X (σ)")
    handles = [plt.Line2D([], [], marker="o", ls="", color=colors[i % len(colors)], label=f"r_in = {r:g}")
               for i, r in enumerate(r_ins)]
    handles += [plt.Line2D([], [], marker=STUDY_MARKERS[g % len(STUDY_MARKERS)], ls="", color="0.3", label=name)
                for g, name in enumerate(groups) if name]
    handles.append(plt.Line2D([], [], marker="o", ls="", mfc="none", color="k", ms=9,
                              label="adaptive: Y where ln B > 5"))
    axes[0].legend(handles=handles, fontsize=7, loc="best")
    fig.suptitle("Would a goodness-of-fit check have caught it? (realization mean ± SE)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
