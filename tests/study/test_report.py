"""Issue 11: the report says what was run; the figures carry the paper's values, labelled
colorbars and the truth, and a subset run draws no empty panel; simulate writes the true indices."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest

from fgbias.config import get_case
from fgbias.io import read_map, write_map
from fgbias.study import figures
from fgbias.study.paper import StudyConfig, run_paper
from fgbias.study.report import run_summary

SUBSET = dict(cases=("1", "A"), nside=4, samples=100, quick=True)  # `--quick --cases 1,A --nside 4`


@pytest.fixture(scope="module")
def subset_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "study"
    res = run_paper(out, StudyConfig(**SUBSET), executor="serial", progress=False)
    return out, res


def _text(html: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def test_first_screen_says_what_was_run(subset_run):
    out, res = subset_run
    html = (out / "report.html").read_text()
    head = _text(html[: html.index("<h2>Table 2</h2>")])  # everything before the table
    cfg = StudyConfig(**SUBSET)
    assert "What was run" in head
    assert f"Nside (maps) {cfg.nside}" in head
    assert f"Realizations {cfg.realizations} (seed {cfg.seed})" in head
    assert f"Sampler {cfg.sampler}, {cfg.samples} samples" in head
    assert f"Hand-off to the likelihood {cfg.noise[0]}" in head
    assert "QUICK" in head and f"Quick run at Nside {cfg.nside}" in head
    wall = res["timings"]["total_wall_s"]
    # seconds below two minutes, minutes above (a loaded machine can take longer)
    assert re.search(r"Wall time of this run [0-9.]+ (s|min)", head) and wall > 0
    assert "Cases 2: 1, A" in head


def test_run_summary_names_the_hand_off_and_full_runs():
    rows = dict(run_summary({"nside": 16, "quick": False, "noise": "conditional", "cases": ["1"]},
                            {"total_wall_s": 600.0}, {}))
    assert rows["Hand-off to the likelihood"] == "conditional"
    assert rows["Run"] == "full" and rows["Nside (maps)"] == "16" and rows["Wall time of this run"].startswith("10.0 min")


def test_subset_run_draws_no_empty_figure(subset_run):
    out, res = subset_run
    made = set(res["figures"])
    # 1 and A: the wrong-model figure only; no figure of priors, extra components, mitigation
    # or index maps, whose cases did not run
    assert "r_wrong_model.png" in made
    assert not made & {"r_priors.png", "r_extra_components.png", "r_mitigation.png", "beta_s_maps.png"}
    assert sorted(p.name for p in (out / "figures").iterdir()) == sorted(made)


def test_r_panels_carry_ours_and_the_papers_values(subset_run, monkeypatch):
    out, res = subset_run
    from fgbias.study.paper import build_tasks
    from fgbias.study.stages import r_summary
    from fgbias.study.cache import ResultCache
    from fgbias.study.executors import run_tasks

    cfg = StudyConfig(**SUBSET)
    tasks, cells = build_tasks(cfg)
    results = run_tasks(tasks, ResultCache(out / "cache"), executor="serial", progress=False)
    fig, ax = plt.subplots()
    figures._plot_curves(ax, figures._cell_index(cells), results, ["1", "A"], 0.1, "t")
    xs = [(round(float(line.get_xdata()[0]), 6),) for line in ax.lines if len(line.get_xdata()) == 1]
    for cid in ("1", "A"):
        paper = get_case(cid).paper
        assert (round(paper.r01_mean, 6),) in xs, (cid, xs)  # the paper's mean, as a marker
        cell = next(c for c in cells if c.case == cid and c.r == 0.1)
        assert (round(r_summary(results, cell)["mean"], 6),) in xs  # and ours
    labels = ax.get_legend_handles_labels()[1] + [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("paper" in t for t in labels) and any("ours" in t for t in labels)
    plt.close(fig)


def test_index_maps_show_the_truth_with_labelled_colorbars(tmp_path, monkeypatch):
    from fgbias.sky.simulate import simulate, write_simulation

    sky = simulate(get_case("F"), r=0.1, seed=1, nside=4)
    sim_res, sep_res = tmp_path / "sim", tmp_path / "sep"
    write_simulation(sky, sim_res / "sim")
    (sep_res / "separation").mkdir(parents=True)
    beta = sky.parameters["beta_synchrotron"][0]
    write_map(sep_res / "separation" / "beta_synchrotron_mean.fits", (beta + 0.1)[None], "dimensionless", ("S",))
    write_map(sep_res / "separation" / "beta_synchrotron_std.fits", np.full((1, beta.size), 0.2), "dimensionless",
              ("S",))
    cell = SimpleNamespace(case="F", r=0.1, realization=0, simulate=SimpleNamespace(key="s"),
                           separate=SimpleNamespace(key="p"))
    results = {"s": SimpleNamespace(path=sim_res), "p": SimpleNamespace(path=sep_res)}
    saved = {}
    monkeypatch.setattr(figures, "_save", lambda fig, path: saved.setdefault(path.name, fig))
    cfg = SimpleNamespace(cases=("2", "F"), r_inputs=(0.0, 0.1), nside=4)
    assert figures._beta_maps(tmp_path, [cell], results, cfg) == ["beta_s_maps.png"]
    fig = saved["beta_s_maps.png"]
    titles = [ax.get_title() for ax in fig.axes]
    assert any("true" in t for t in titles) and any("mean" in t for t in titles) and any("std" in t for t in titles)
    # healpy writes the unit as a text under each colorbar (an axes without a title)
    cbar_labels = [t.get_text() for ax in fig.axes if not ax.get_title() for t in ax.texts]
    assert cbar_labels == ["dimensionless"] * 3, cbar_labels
    plt.close(fig)


# --------------------------------------------------------------------------- truth maps of simulate


@pytest.mark.parametrize("case_id", ["1", "C", "F"])
def test_simulate_writes_the_true_spectral_parameters(case_id, tmp_path):
    from fgbias.sky.simulate import simulate, write_simulation
    from fgbias.sky.templates import real_templates

    case = get_case(case_id)
    sky = simulate(case, r=0.0, seed=2, nside=4)
    write_simulation(sky, tmp_path / "sim")
    truth = tmp_path / "sim" / "truth"
    sync = read_map(truth / "beta_synchrotron.fits", fields=(0,))
    assert sync.unit == "dimensionless" and sync.header["BUNIT"] == "dimensionless"
    s = case.simulation.synchrotron
    expected = real_templates(4).sync_beta if s.beta == "model4" else np.full(sync.maps.shape[-1], float(s.beta))
    np.testing.assert_allclose(sync.maps[0], expected)
    dust = read_map(truth / "beta_dust.fits", fields=(0,))
    np.testing.assert_allclose(dust.maps[0], case.simulation.dust.beta)
    assert (truth / "curvature_synchrotron.fits").is_file() == (s.model == "curved_power_law")
    if s.model == "curved_power_law":
        np.testing.assert_allclose(read_map(truth / "curvature_synchrotron.fits", fields=(0,)).maps[0], s.curvature)
