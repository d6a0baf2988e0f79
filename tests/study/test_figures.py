"""Issue 23 item 5: a figure's axis range comes from what it shows.

The r panels keep the paper's 0..0.4 where it holds everything, and widen where a posterior
(down to 1e-3 of its peak) or a marker lies beyond it: test H's posterior at input r = 0.1
(dust prior) peaks beyond 0.4. Synthetic posteriors, no study run.
"""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest

from fgbias.study import figures

R = np.linspace(-0.02, 1.5, 1521)


def _gauss(mean: float, sigma: float) -> np.ndarray:
    return np.where(R >= 0, np.exp(-0.5 * ((R - mean) / sigma) ** 2), 0.0)


def _tail_end(p: np.ndarray, tail: float = figures.TAIL_FRACTION) -> float:
    """Largest r where the posterior is still ``tail`` of its peak."""
    return float(R[p >= tail * p.max()].max())


def _write_grid(path, p: np.ndarray) -> None:
    """A ``likelihood/<r label>/r_grid.csv`` as the study's r likelihood writes it (comment line, header, rows)."""
    path.mkdir(parents=True)
    lines = ["# synthetic r posterior", "r,lnL,posterior,chi2_per_n"]
    with np.errstate(divide="ignore"):
        lnl = np.log(p)
    lines += [f"{r:.17g},{l:.17g},{q:.17g},1.0" for r, l, q in zip(R, lnl, p / np.trapezoid(p, R))]
    (path / "r_grid.csv").write_text("\n".join(lines) + "\n")


@pytest.fixture()
def synthetic(tmp_path):
    """Cells and results of tests 1 (baseline, inside 0.4) and H (peak at 0.55) at input r = 0.1."""
    posts = {"1": (0.1, 0.03), "H": (0.55, 0.06)}
    cells, results = [], {}
    for cid, (mean, sigma) in posts.items():
        key = f"like-{cid}"
        _write_grid(tmp_path / key / "likelihood" / "r0.1", _gauss(mean, sigma))
        results[key] = SimpleNamespace(path=tmp_path / key, summary={"maps": {"r0.1": {"mean": mean, "sigma": sigma}}})
        cells.append(SimpleNamespace(case=cid, r=0.1, realization=0, like_r=SimpleNamespace(key=key), r_label="r0.1"))
    return cells, results, {cid: _gauss(*ms) for cid, ms in posts.items()}


def test_r_axis_keeps_the_papers_range_where_it_suffices():
    p = _gauss(0.1, 0.03)
    assert _tail_end(p) < 0.4
    assert figures.r_axis_max([(R, p)], markers=[0.1, 0.13, 0.092, 0.125]) == figures.PAPER_R_MAX


def test_r_axis_holds_a_posterior_peaking_beyond_the_papers_range():
    p = _gauss(0.55, 0.06)
    top = figures.r_axis_max([(R, p)], markers=[0.1])
    assert R[np.argmax(p)] > figures.PAPER_R_MAX
    assert top >= _tail_end(p) > R[np.argmax(p)]  # the peak and the tail down to 1e-3 of it
    assert top <= _tail_end(p) + 0.1  # and not far beyond: the next 0.1 above
    # a marker alone (a paper mean + sigma beyond every curve) widens it too
    assert figures.r_axis_max([(R, _gauss(0.1, 0.03))], markers=[0.46]) >= 0.46


def test_r_panel_contains_every_curve_and_marker(synthetic):
    cells, results, posts = synthetic
    fig, ax = plt.subplots()
    figures._plot_curves(ax, figures._cell_index(cells), results, ["1", "H"], 0.1, "dust prior")
    lo, hi = ax.get_xlim()
    assert lo == 0.0 and hi > figures.PAPER_R_MAX
    assert hi >= max(_tail_end(p) for p in posts.values())
    # every marker drawn (our and the paper's means, their whiskers, the input r) is on the panel
    # (the one- and two-point lines: markers and the input r's line; the whiskers' segments)
    xs = [np.asarray(line.get_xdata(), dtype=float) for line in ax.lines if len(line.get_xdata()) <= 2]
    xs = np.concatenate(xs + [seg[:, 0] for c in ax.collections for seg in c.get_segments()])
    assert xs.size > 4 and np.all(xs[xs >= 0] <= hi)
    assert 0.55 + 0.06 <= hi  # test H's mean + sigma
    plt.close(fig)
    # a panel with test 1 only stays on the paper's axis
    fig, ax = plt.subplots()
    figures._plot_curves(ax, figures._cell_index(cells), results, ["1"], 0.1, "baseline")
    assert ax.get_xlim() == (0.0, figures.PAPER_R_MAX)
    plt.close(fig)


def test_priors_and_mitigation_figures_widen_their_dust_panels(synthetic, tmp_path, monkeypatch):
    cells, results, posts = synthetic
    saved = {}
    monkeypatch.setattr(figures, "_save", lambda fig, path: saved.setdefault(path.name, fig))
    cfg = SimpleNamespace(cases=("1", "H"), r_inputs=(0.1,), nside=4)
    made = figures._r_figures(tmp_path, cells, results, cfg)
    assert {"r_priors.png", "r_mitigation.png"} <= set(made)
    for name in ("r_priors.png", "r_mitigation.png"):
        axes = [ax for ax in saved[name].axes if ax.get_xlabel() == "r"]
        assert axes
        for ax in axes:
            assert ax.get_xlim()[1] >= _tail_end(posts["H"]), name
        plt.close(saved[name])


def test_log_axis_range_widens_only_for_what_leaves_the_papers_range():
    nu = np.geomspace(5, 400, 80)
    inside = 10.0 * (nu / 30.0) ** -1.0
    assert figures.log_axis_range([inside], (1e-3, 1e3)) == (1e-3, 1e3)
    bright = 1.2e3 * (nu / 5.0) ** -3.0  # synchrotron at 5 GHz above the paper's 1e3
    lo, hi = figures.log_axis_range([inside, bright], (1e-3, 1e3))
    assert lo == 1e-3 and hi >= bright.max()
    # a curve that falls by 1e10 (spinning dust) is kept down to 1e-3 of its peak, not beyond
    steep = 0.5 * np.exp(-((nu - 20.0) / 15.0) ** 2)
    lo, hi = figures.log_axis_range([steep], (1e-4, 1e2))
    assert (lo, hi) == (1e-4, 1e2) and 1e-3 * steep.max() >= lo
    lo, _ = figures.log_axis_range([steep], (1e-2, 1e2))
    assert lo <= 1e-3 * steep.max()
