"""One separation and one r factorization per sky (issue 23, item 1), against the per-cell route.

The shared route separates the sky of the smallest input r once and translates the result to
every other r (fgbias.separation.shift), and factorizes the r likelihood once per (case,
realization, hand-off) for the maps of every r (PixelLikelihood.r_curves_each).  The reference
is the per-cell route of the same code (``share_exact_work=False``): a separation and an r
likelihood per (case, r), from scratch.

Comparison rule.  Grid points are compared where both routes placed them at the same value
(to 1e-12): refined blocks sit at positions derived from the posterior, which the 1e-10 uK
difference of the two separations' maps moves by ~1e-9 in tau, and there ln L differs by its
slope times that shift, not by an error.  The first point of the r grid sits 1e-6 above r_min,
where S + N becomes singular and ln L runs to -inf: its value moves by ~1e-6 with the same
rounding and is left out (it serves only the ML of a sky whose ML is negative).  Every other
common point must agree to 1e-8 in ln L, and the moments (mean, sigma, 95% limit) to 1e-8
relative.  The maximum-likelihood value is where ln L is flat: two curves that agree to
``eps`` in ln L put their maxima up to ``sqrt(2 eps) sigma`` apart, so the ML is held to that
(1.4e-4 sigma; measured 6.7e-8 relative, 1.3e-7 sigma, on the quick study).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgbias.study.cache import ResultCache
from fgbias.study.paper import StudyConfig, build_tasks, run_paper
from fgbias.study.stages import r_curve_dir, r_summary, read_curve

LNL_TOL = 1e-8
REL_TOL = 1e-8
ML_TOL_SIGMA = math.sqrt(2 * LNL_TOL)
# cases on two skies, a per-pixel and a patch case (F4: response_sim, simulated about the sky)
QUICK = dict(cases=("1", "2", "F4"), nside=8, samples=100, quick=True)


def _results(out, cfg):
    tasks, cells = build_tasks(cfg)
    cache = ResultCache(out / "cache")
    return cells, {t.key: cache.get(t) for t in tasks}


def _common_points(x_a, x_b, skip_first: bool):
    """Index pairs of grid values both routes placed at the same value (to 1e-12)."""
    j = np.searchsorted(x_b, x_a)
    j = np.clip(j, 0, x_b.size - 1)
    ok = np.abs(x_b[j] - x_a) <= 1e-12
    if skip_first:
        ok[0] = False
    return np.nonzero(ok)[0], j[ok]


def _compare_curves(a, b, x: str, skip_first: bool) -> float:
    ia, ib = _common_points(a[x], b[x], skip_first)
    assert ia.size >= 0.5 * a[x].size, f"only {ia.size} of {a[x].size} {x} points in common"
    return float(np.max(np.abs(a["lnL"][ia] - b["lnL"][ib])))


def _compare_summary(sa: dict, sb: dict, keys) -> float:
    worst = 0.0
    for k in keys:
        va, vb = sa[k], sb[k]
        worst = max(worst, abs(va - vb) / max(abs(vb), 1e-300) if vb != 0 else abs(va))
    return worst


def compare_routes(shared_out, cell_out, cfg_kw: dict) -> dict:
    """Largest differences between the routes over every cell: r and tau, ln L and summaries."""
    cs, rs = _results(shared_out, StudyConfig(**cfg_kw))
    cp, rp = _results(cell_out, StudyConfig(**cfg_kw, share_exact_work=False))
    worst = {"r_lnl": 0.0, "r_summary": 0.0, "r_ml_sigma": 0.0, "tau_lnl": 0.0, "tau_summary": 0.0,
             "tau_ml_sigma": 0.0}
    for a, b in zip(cs, cp):
        assert (a.case, a.r, a.realization) == (b.case, b.r, b.realization)
        for noise in a.like_r_by:
            ga = read_curve(r_curve_dir(rs, a, noise) / "r_grid.csv")
            gb = read_curve(r_curve_dir(rp, b, noise) / "r_grid.csv")
            worst["r_lnl"] = max(worst["r_lnl"], _compare_curves(ga, gb, "r", skip_first=True))
            sa, sb = r_summary(rs, a, noise), r_summary(rp, b, noise)
            worst["r_summary"] = max(worst["r_summary"], _compare_summary(sa, sb, ("mean", "sigma", "upper95")))
            worst["r_ml_sigma"] = max(worst["r_ml_sigma"], abs(sa["ml"] - sb["ml"]) / sb["sigma"])
        if a.like_tau is not None:
            ta = read_curve(rs[a.like_tau.key].path / "likelihood" / "tau_grid.csv")
            tb = read_curve(rp[b.like_tau.key].path / "likelihood" / "tau_grid.csv")
            worst["tau_lnl"] = max(worst["tau_lnl"], _compare_curves(ta, tb, "tau", skip_first=False))
            sa, sb = rs[a.like_tau.key].summary, rp[b.like_tau.key].summary
            worst["tau_summary"] = max(worst["tau_summary"], _compare_summary(sa, sb, ("mean", "sigma")))
            worst["tau_ml_sigma"] = max(worst["tau_ml_sigma"], abs(sa["ml"] - sb["ml"]) / sb["sigma"])
    return worst


def test_duplicate_or_empty_input_r_is_refused():
    from fgbias.errors import ConfigError
    from fgbias.study.paper import validate_config

    for r_inputs in ((0.0, 0.0, 0.1), (0.1, 0.1000001), ()):
        with pytest.raises(ConfigError, match="r-inputs"):
            validate_config(StudyConfig(**{**QUICK, "r_inputs": r_inputs}))


def test_unknown_tau_at_is_refused():
    from fgbias.errors import ConfigError
    from fgbias.study.paper import validate_config

    with pytest.raises(ConfigError, match="tau_at"):
        validate_config(StudyConfig(**{**QUICK, "tau_at": "all"}))


def test_task_graph_shares_the_separation_and_the_r_factorization():
    tasks, cells = build_tasks(StudyConfig(**QUICK, r_inputs=(0.0, 0.001, 0.1)))
    stages = [t.stage for t in tasks]
    n_case = len(QUICK["cases"])
    assert stages.count("separate") == n_case  # one per (case, realization), at r = 0
    assert stages.count("derive") == 2 * n_case  # the two other input r
    assert stages.count("likelihood_r") == n_case  # one hand-off: one factorization per case
    # tau at fixed r = r_in: by default only the sky the table's tau column reads (the largest r)
    assert stages.count("likelihood_tau") == n_case
    assert {c.r for c in cells if c.like_tau is not None} == {0.1}
    tasks_e, cells_e = build_tasks(StudyConfig(**QUICK, r_inputs=(0.0, 0.001, 0.1), tau_at="every"))
    assert [t.stage for t in tasks_e].count("likelihood_tau") == 3 * n_case  # one per cell
    # the table's tau is the same task either way
    key = {(c.case, c.realization): c.like_tau.key for c in cells if c.like_tau is not None}
    assert all(c.like_tau.key == key[(c.case, c.realization)] for c in cells_e if c.r == 0.1)
    assert StudyConfig(tau_at="every").fingerprint != StudyConfig().fingerprint
    assert {c.like_r.key for c in cells if c.case == "1"} == {next(c.like_r.key for c in cells if c.case == "1")}
    # Gibbs keeps a separation and an r likelihood per cell (shift.shift_exact)
    tasks_g, _ = build_tasks(StudyConfig(**QUICK, sampler="gibbs"))
    stages_g = [t.stage for t in tasks_g]
    assert stages_g.count("derive") == 0 and stages_g.count("separate") == 2 * n_case
    assert stages_g.count("likelihood_r") == 2 * n_case
    # the shared route does not change a study's fingerprint; the per-cell route is marked
    assert StudyConfig().fingerprint == StudyConfig(share_exact_work=True).fingerprint
    assert StudyConfig(share_exact_work=False).fingerprint != StudyConfig().fingerprint


def test_shared_route_equals_the_per_cell_route(tmp_path):
    shared, per_cell = tmp_path / "shared", tmp_path / "cell"
    run_paper(shared, StudyConfig(**QUICK), executor="local", workers=2, progress=False)
    res = run_paper(per_cell, StudyConfig(**QUICK, share_exact_work=False), executor="local", workers=2,
                    progress=False)
    worst = compare_routes(shared, per_cell, QUICK)
    assert worst["r_lnl"] <= LNL_TOL and worst["tau_lnl"] <= LNL_TOL, worst
    assert worst["r_summary"] <= REL_TOL and worst["tau_summary"] <= REL_TOL, worst
    assert worst["r_ml_sigma"] <= ML_TOL_SIGMA and worst["tau_ml_sigma"] <= ML_TOL_SIGMA, worst
    # the translated separation is the separation: its map equals the one separated from scratch
    cs, rs = _results(shared, StudyConfig(**QUICK))
    cp, rp = _results(per_cell, StudyConfig(**QUICK, share_exact_work=False))
    from fgbias.products import read_cmb_mean

    for a, b in zip(cs, cp):
        ma = read_cmb_mean(rs[a.separate.key].path / "separation" / "cmb_mean.fits")
        mb = read_cmb_mean(rp[b.separate.key].path / "separation" / "cmb_mean.fits")
        assert np.max(np.abs(ma - mb)) <= 1e-8 * np.std(mb), (a.case, a.r)
        if a.r > 0:
            assert a.separate.stage == "derive" and b.separate.stage == "separate"
    # and so are its covariances (every hand-off's file), index maps and per-unit chi2
    import healpy as hp

    from fgbias.products import read_covariance

    for a, b in zip(cs, cp):
        if a.r == 0.0:
            continue
        da, db = rs[a.separate.key].path / "separation", rp[b.separate.key].path / "separation"
        for f in sorted(db.glob("cmb_cov*.h5")):
            ca, cb = read_covariance(da / f.name), read_covariance(f)
            assert ca.kind == cb.kind
            np.testing.assert_allclose(ca.variance, cb.variance, rtol=1e-8, err_msg=f"{a.case} {f.name}")
            if cb.qu_covariance is not None:
                np.testing.assert_allclose(ca.qu_covariance, cb.qu_covariance, rtol=1e-8,
                                           atol=1e-8 * float(np.max(np.abs(cb.variance))))
            for (ia, ma), (ib, mb) in zip(ca.blocks, cb.blocks):
                assert np.array_equal(ia, ib)
                np.testing.assert_allclose(ma, mb, rtol=1e-8, atol=1e-8 * float(np.max(np.abs(mb))))
        for f in sorted(db.glob("beta_*.fits")) + [db / "chi2.fits"]:
            ma, mb = (np.atleast_2d(hp.read_map(str(x), field=None, dtype=np.float64)) for x in (da / f.name, f))
            np.testing.assert_allclose(ma, mb, rtol=1e-8, atol=1e-10, err_msg=f"{a.case} {f.name}")
    # the shared task's curve of a map is the one `fgbias likelihood SEPDIR --param r` gives it
    from fgbias.likelihood.cli import read_grid, run_likelihood

    cell = next(c for c in cs if c.case == "F4" and c.r == 0.1)
    alone = run_likelihood(rs[cell.separate.key].path / "separation", "r", tmp_path / "alone",
                           noise=cell.like_r.params["noise"])
    ga, gb = read_grid(tmp_path / "alone" / "r_grid.csv"), read_grid(r_curve_dir(rs, cell) / "r_grid.csv")
    assert np.array_equal(ga["r"], gb["r"])
    assert np.max(np.abs(ga["lnL"] - gb["lnL"])) <= LNL_TOL
    assert alone["mean"] == pytest.approx(r_summary(rs, cell)["mean"], rel=REL_TOL)
    # skies that differ by more than their CMB are refused, not translated (case 2's sky is another)
    from fgbias.errors import FgbiasError
    from fgbias.study.stages import derive_separation_task

    one = next(c for c in cs if c.case == "1" and c.r == 0.0)
    two = next(c for c in cs if c.case == "2" and c.r == 0.1)
    inputs = {"sep": rs[one.separate.key].path, "from": rs[one.simulate.key].path, "to": rs[two.simulate.key].path}
    (tmp_path / "derive").mkdir()
    with pytest.raises(FgbiasError, match="differ by more than their CMB"):
        derive_separation_task({"r_from": 0.0, "r": 0.1}, inputs, tmp_path / "derive")
    # the second map of each shared r likelihood reused the factor (the work was shared)
    timing = [r_summary(rs, c)["timing"] for c in cs if c.r == max(QUICK.get("r_inputs", (0.0, 0.1)))]
    assert all(t["setup_reused"] for t in timing)
    # and the table (the rows of Table 2) is the per-cell route's
    again = run_paper(shared, StudyConfig(**QUICK), progress=False)["rows"]
    for ra, rb in zip(again, res["rows"]):
        for key, vb in rb.items():
            if isinstance(vb, float) and math.isfinite(vb) and key != "r_ml":
                assert ra[key] == pytest.approx(vb, rel=REL_TOL, abs=1e-12), (ra["case"], ra["r_input"], key)


@pytest.mark.slow
def test_shared_route_equals_the_per_cell_route_default_study(tmp_path):
    """The issue's acceptance: every cell of the default study (Nside 16, 16 cases, r = 0, 0.1)."""
    kw: dict = {}
    shared, per_cell = tmp_path / "shared", tmp_path / "cell"
    run_paper(shared, StudyConfig(**kw), executor="local", workers=2, progress=False)
    run_paper(per_cell, StudyConfig(**kw, share_exact_work=False), executor="local", workers=2, progress=False)
    worst = compare_routes(shared, per_cell, kw)
    print("shared vs per-cell, default study:", worst)
    assert worst["r_lnl"] <= LNL_TOL and worst["tau_lnl"] <= LNL_TOL, worst
    assert worst["r_summary"] <= REL_TOL and worst["tau_summary"] <= REL_TOL, worst
    assert worst["r_ml_sigma"] <= ML_TOL_SIGMA and worst["tau_ml_sigma"] <= ML_TOL_SIGMA, worst
    assert math.isfinite(sum(worst.values()))
