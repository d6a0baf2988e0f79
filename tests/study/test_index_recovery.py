"""The study's index diagnostics (``diagnostics.index_recovery``) against the in-memory posterior.

The diagnostic reads the separation's and the simulation's FITS files and rebuilds the units
from ``separation.json``; the reference here takes the posterior's unit arrays and the sky's
parameter maps directly (what ``scripts/patch_ensemble.py`` did), so a wrong unit order, a
patch truth taken over the wrong pixels or a Q/U swap shows up as a mismatch.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import get_case, with_overrides
from fgbias.separation import separate, write_separation
from fgbias.sky.simulate import simulate, write_simulation
from fgbias.study.diagnostics import index_recovery


def _reference(res, sky) -> dict:
    geom, post = res.geometry, res.posterior
    key = {"synchrotron_beta": "beta_synchrotron", "dust_beta": "beta_dust"}
    names = res.model.free_names
    truth = np.empty((geom.n_units, len(names)))
    for j, name in enumerate(names):
        per_patch = sky.parameters[key[name]][0][geom.patch_pixels].mean(axis=1)
        truth[:, j] = per_patch[geom.unit_patch]
    sd = np.sqrt(np.diagonal(post.beta_cov, axis1=1, axis2=2))
    z = (post.beta_mean - truth) / sd
    return {"n_z": z.size, "n_far3": int(np.sum(np.abs(z) > 3)), "max_abs_z": float(np.max(np.abs(z))),
            "truth": truth, "units": geom.n_units, "stokes": geom.unit_stokes}


@pytest.mark.parametrize("case_id, nside_beta, qu_common", [("2", None, False), ("F", 2, False), ("2", 2, True)])
def test_index_recovery_matches_the_posterior(tmp_path, case_id, nside_beta, qu_common):
    case = with_overrides(get_case(case_id), nside=4)
    sky = simulate(case, r=0.0, seed=5, realization=1)
    model = case.model.model_copy(update={"nside_beta": nside_beta, "qu_common": qu_common})
    res = separate(sky.observation, model, n_samples=0, seed=5)
    write_simulation(sky, tmp_path / "sim")
    write_separation(res, tmp_path / "sep")
    got = index_recovery(tmp_path / "sim", tmp_path / "sep")
    ref = _reference(res, sky)
    assert got["n_units"] == ref["units"] and got["n_z"] == ref["n_z"]
    assert got["n_far3"] == ref["n_far3"]
    assert got["max_abs_z"] == pytest.approx(ref["max_abs_z"], rel=1e-9)
    assert got["near_bound"] == res.diagnostics["units_near_bound"]
    # the per-parameter bias: one value per map the separation writes (Q and U apart, or common)
    dev = res.posterior.beta_mean - ref["truth"]
    expected = {}
    for j, name in enumerate(res.model.free_names):
        if qu_common:
            expected[name] = dev[:, j].mean()
        else:
            for s, tag in ((0, "_Q"), (1, "_U")):
                expected[name + tag] = dev[ref["stokes"] == s, j].mean()
    assert set(got["bias"]) == set(expected)
    for name, value in expected.items():
        assert got["bias"][name] == pytest.approx(value, rel=1e-9, abs=1e-12)
    if case_id == "F":
        # the prior -2.5 +- 0.5 on a sky of mean index -3 pulls beta_s up: the bias is seen
        assert min(v for k, v in got["bias"].items() if k.startswith("synchrotron")) > 0.05


def test_index_statistics_pooled_counts_and_poisson():
    """Pooled counts over realizations, and P(>= k) by chance from the Poisson sum written out."""
    import math

    from fgbias.study.ensemble import FAR3_CHANCE, index_statistics

    diags = [{"rms_q_uK": q, "rms_u_uK": u, "index": {"n_units": 100, "near_bound": nb, "n_z": 200, "n_far3": k,
                                                    "max_abs_z": z, "bias": {"synchrotron_beta": b}}}
             for q, u, nb, k, z, b in ((0.2, 0.3, 1, 2, 3.5, 0.01), (0.4, 0.1, 0, 3, 4.1, 0.03))]
    st = index_statistics(diags)
    mu = FAR3_CHANCE * 400
    p_ref = 1.0 - sum(math.exp(-mu) * mu ** j / math.factorial(j) for j in range(5))
    assert st["n_far3"] == 5 and st["n_z"] == 400 and st["near_bound"] == 1 and st["max_abs_z"] == 4.1
    assert st["far3_p"] == pytest.approx(p_ref, rel=1e-9)
    assert st["bias"]["synchrotron_beta"]["mean"] == pytest.approx(0.02)
    assert st["bias"]["synchrotron_beta"]["se"] == pytest.approx(0.01)  # sd sqrt(2) * 0.01 over sqrt(2)
    assert st["rms_q_uK"] == pytest.approx(0.3) and st["rms_q_uK_se"] == pytest.approx(0.1)


def test_study_writes_the_index_table_with_paired_rms(tmp_path):
    """A study of test 1 beside its Nside-2-patch fit (a case file) writes the index record of
    each case, the patch case's rms paired with the per-pixel fit of the same skies."""
    import json

    from fgbias.study.paper import StudyConfig, run_paper

    text = (__import__("importlib.resources", fromlist=["files"]).files("fgbias.data.cases")
            .joinpath("case_1.toml").read_text())
    case = tmp_path / "p2.toml"
    case.write_text(text.replace('id = "1"', 'id = "1p2"\nbaseline = "1"')
                    .replace("[simulation.synchrotron]", "[model]\nnside_beta = 2\n\n[simulation.synchrotron]"))
    out = tmp_path / "out"
    cfg = StudyConfig(cases=("1", str(case)), nside=4, samples=0, quick=True, realizations=2, r_inputs=(0.1,),
                      noise=("response",), tau_likelihood=False, residual=False)
    run_paper(out, cfg, executor="serial", progress=False)
    ens = {s["case"]: s for s in json.loads((out / "ensemble.json").read_text())}
    assert ens["1"]["index"]["n_units"] == 2 * 2 * 12 * 16 and "rms_q_uK_minus_baseline" not in ens["1"]["index"]
    diag = {}
    for f in (out / "cache").glob("*/_result.json"):
        r = json.loads(f.read_text())
        if r["func"].endswith("diagnose_task"):
            diag[r["name"].split("/")[1], r["name"].split("/")[3]] = r["summary"]
    d = [diag["case=1p2", f"real={k}"]["rms_q_uK"] - diag["case=1", f"real={k}"]["rms_q_uK"] for k in (0, 1)]
    assert ens["1p2"]["index"]["n_units"] == 2 * 2 * 12 * 4
    assert ens["1p2"]["index"]["rms_q_uK_minus_baseline"] == pytest.approx(np.mean(d), rel=1e-12)
    assert "Spectral indices against the truth" in (out / "ensemble.md").read_text()
