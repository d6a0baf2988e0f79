"""Plots of likelihood curves (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fgbias.likelihood.summary import LikelihoodCurve, LikelihoodSurface

__all__ = ["plot_curve", "plot_curves", "plot_surface"]

_LABEL = {"r": "tensor-to-scalar ratio $r$", "tau": r"optical depth $\tau$"}


def _figure(*args, **kwargs):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt, plt.subplots(*args, **kwargs)


def plot_curves(curves: Sequence[LikelihoodCurve], path: str | Path, labels: Sequence[str] | None = None,
                truth: float | None = None, title: str | None = None) -> Path:
    """Normalized posteriors of several curves of the same parameter on one axis (PNG).

    Parameters
    ----------
    curves : sequence of LikelihoodCurve
        Same ``param`` (e.g. a mismatch test and its baseline, as the paper's figures).
    path : path
        Output PNG.
    labels : sequence of str, optional
    truth : float, optional
        Input value, drawn as a vertical line.
    """
    if not curves:
        raise ValueError("no curve to plot")
    param = curves[0].param
    plt, (fig, ax) = _figure(figsize=(5.5, 3.8))
    lo, hi = math.inf, -math.inf
    for k, c in enumerate(curves):
        x, post = c.fine_posterior()
        lab = None if labels is None else labels[k]
        rel = post / max(post.max(), 1e-300)
        ax.plot(x, rel, label=lab)
        seen = x[rel > 1e-4]
        if seen.size:
            lo, hi = min(lo, float(seen[0])), max(hi, float(seen[-1]))
    if truth is not None:
        ax.axvline(truth, color="k", ls=":", lw=1, label="input")
        lo, hi = min(lo, truth), max(hi, truth)
    if hi > lo:
        # the posteriors, not the whole grid: at LiteBIRD-class noise a posterior of r is 4e-4
        # wide on a grid reaching 0.5 (issue 21)
        pad = 0.05 * (hi - lo)
        ax.set_xlim(lo - pad, hi + pad)
    ax.set_xlabel(_LABEL.get(param, param))
    ax.set_ylabel("posterior / peak")
    ax.set_ylim(0, 1.05)
    if title:
        ax.set_title(title, fontsize=9)
    if labels is not None or truth is not None:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_curve(curve: LikelihoodCurve, path: str | Path, truth: float | None = None) -> Path:
    """One curve with its summary in the title (mean +- sigma; r < upper95 for r)."""
    s = curve.summary()
    title = f"{curve.param} = {s['mean']:.4g} $\\pm$ {s['sigma']:.4g}"
    if curve.param == "r":
        title += f",  r < {s['upper95']:.3g} (95%)"
    title += "  (" + ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in curve.fixed.items()) + ")"
    return plot_curves([curve], path, truth=truth, title=title)


def plot_surface(surface: LikelihoodSurface, path: str | Path) -> Path:
    """2-D (r, tau) posterior: 68% and 95% contours (of the grid density) and both marginals."""
    plt, (fig, axes) = _figure(1, 3, figsize=(11, 3.6))
    tau_fine, post = surface.fine_posterior()
    # highest-density levels enclosing 68% and 95% (cell areas are uniform on this grid)
    flat = np.sort(post.ravel())[::-1]
    cum = np.cumsum(flat) / flat.sum()
    levels = sorted({float(flat[min(np.searchsorted(cum, q), flat.size - 1)]) for q in (0.95, 0.68)})
    ax = axes[0]
    ax.contourf(surface.r, tau_fine, post, levels=20, cmap="Blues")
    if len(levels) == 2 and levels[0] < levels[1]:
        ax.contour(surface.r, tau_fine, post, levels=levels, colors="k", linewidths=1)
    ax.set_xlabel(_LABEL["r"])
    ax.set_ylabel(_LABEL["tau"])
    for ax, param in zip(axes[1:], ("r", "tau")):
        m = surface.marginal(param)
        x, p = m.fine_posterior()
        ax.plot(x, p / max(p.max(), 1e-300))
        s = m.summary()
        ax.set_title(f"{param} = {s['mean']:.4g} $\\pm$ {s['sigma']:.4g}", fontsize=9)
        ax.set_xlabel(_LABEL[param])
        ax.set_ylim(0, 1.05)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
