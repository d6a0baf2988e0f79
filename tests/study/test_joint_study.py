"""The joint posterior as a study output (``[likelihood] joint``; was scripts/joint_ensemble.py).

The study's joint task must give, cell by cell, the posterior ``fgbias joint`` gives on the same
simulation folder with the same model, chain settings and streams (the joint sampler itself is
validated in tests/likelihood/test_joint.py); its ensemble rows sit beside the hand-offs'; a
chain that does not converge is rerun longer or ends the run; bad settings are refused first.
"""

from __future__ import annotations

import json

import pytest

from fgbias.cli import main
from fgbias.likelihood.joint_cli import run_joint_cli

STUDY = ('format = "fgbias-study/1"\n[sky]\nnside = 4\nr_inputs = [0.1]\nrealizations = 1\n'
         '[cases]\nids = ["2", "F"]\n[separation]\nsamples = 0\n'
         '[likelihood]\nnoise = ["response"]\ntau_likelihood = false\njoint = true\n{extra}[outputs]\nresidual = false\n')


def _run(tmp_path, extra: str = "", name: str = "out") -> tuple[int, object]:
    (tmp_path / f"{name}.toml").write_text(STUDY.format(extra=extra))
    return main(["paper", "--study", str(tmp_path / f"{name}.toml"), "--out", str(tmp_path / name),
                 "--executor", "serial", "--no-progress"]), tmp_path / name


def test_joint_cells_equal_fgbias_joint_and_sit_in_the_ensemble(tmp_path):
    code, out = _run(tmp_path)
    assert code == 0
    tasks = {}
    for f in (out / "cache").glob("*/_result.json"):
        rec = json.loads(f.read_text())
        tasks[rec["name"].split("/")[0], rec["name"].split("/")[1]] = (f.parent, rec)
    folder, rec = tasks["joint", "case=F"]
    sim = tasks["simulate", "r=0.1"][0] / "sim"
    d = rec["summary"]["diagnostics"]
    ref = run_joint_cli(sim, tmp_path / "ref", case="F", tau=0.1, iterations=d["iterations"], burn_in=d["burn_in"],
                        chains=d["chains"], seed=2012, realization=0)
    for key in ("mean", "sigma", "upper95"):
        assert rec["summary"][key] == pytest.approx(ref[key], rel=1e-12), key
    # the ML is a maximizer's answer: equal to its tolerance (1.6e-8 relative seen; xtol ~1.5e-8)
    assert rec["summary"]["ml"] == pytest.approx(ref["ml"], rel=1e-6)
    assert d["rhat"] <= 1.1 and d["contained"]
    ens = {(s["case"], s["noise"]): s for s in json.loads((out / "ensemble.json").read_text())}
    assert ens[("F", "joint")]["r_mean"] == pytest.approx(ref["mean"], rel=1e-12)
    two = tasks["joint", "case=2"][1]["summary"]
    assert ens[("F", "joint")]["bias_vs_baseline"] == pytest.approx((ref["mean"] - two["mean"]) / ref["sigma"],
                                                                    rel=1e-9)
    assert "chi2_per_n" not in ens[("F", "joint")] and "chi2_per_n" in ens[("F", "response")]
    text = (out / "ensemble.md").read_text()
    assert "| F | 0.1 | joint | 1 |" in text and "The joint posterior's chains" in text


@pytest.mark.parametrize("extra, message", [
    ("joint_options = {iterations = 1}\n", "iterations must be an integer >= 2"),
    ("joint_options = {thin = 2}\n", "unknown option 'thin'"),
])
def test_bad_joint_settings_are_refused_first(tmp_path, capsys, extra, message):
    code, out = _run(tmp_path, extra)
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_joint_needs_per_pixel_indices(tmp_path, capsys):
    # at Nside 8 F4's Nside-4 patches are patches (at the Nside 4 of the other tests, pixels)
    (tmp_path / "s.toml").write_text(STUDY.format(extra="").replace('ids = ["2", "F"]', 'ids = ["2", "F4"]')
                                     .replace("nside = 4", "nside = 8"))
    assert main(["paper", "--study", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "needs per-pixel indices; case F4" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_an_unconverged_chain_is_rerun_then_refused(monkeypatch, tmp_path, capsys):
    """R-hat above the bound: the task reruns with twice the iterations, twice, then the run
    ends with one line naming the setting to raise (the serial executor runs the task here)."""
    import fgbias.likelihood.joint as J

    orig, calls = J.run_joint, []

    def unconverged(prob, n_iter, burn_in, chains, seed, realization, **kw):
        calls.append((n_iter, burn_in))
        res = orig(prob, 2, 0, chains, seed, realization, **kw)  # short: only the diagnostics matter
        res.diagnostics.update(rhat=2.0, contained=True)
        return res

    monkeypatch.setattr(J, "run_joint", unconverged)
    code, out = _run(tmp_path)
    assert code == 2  # a numerical failure of a task: fgbias's one-line error (exit 2), as for the sampler's
    assert calls[:3] == [(80, 25), (160, 50), (320, 100)]
    err = capsys.readouterr().err
    assert "did not converge (R-hat 2.000 > 1.1 after 320 kept iterations" in err
