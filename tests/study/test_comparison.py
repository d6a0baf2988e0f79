"""The model-comparison output (issue 22, item 4): chi2 and evidence of two fits of one sky.

A small study (Nside 4, two realizations, r = 0 and 0.1) of tests 1, A and B (A's two-component
dust sky fitted with a power law and with a modified blackbody: the pair A:B), and of test 2
with F (its baseline on the
same sky, paired automatically).  The comparison's numbers are checked against the separations'
own files: the chi2 totals of ``separation.json`` and the per-unit evidences of
``log_evidence.fits`` summed here, the r means of the likelihood summaries.
"""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np
import pytest

from fgbias.cli import main
from fgbias.io import read_map
from fgbias.study.ensemble import EVIDENCE_DECISIVE, comparison_verdict


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmp")
    (tmp / "s.toml").write_text(
        'format = "fgbias-study/1"\n[sky]\nnside = 4\nr_inputs = [0.0, 0.1]\nrealizations = 2\n'
        f'[cases]\nids = ["1", "2", "F", "A", "B"]\n[separation]\nsamples = 0\n'
        '[likelihood]\nnoise = ["response"]\ntau_likelihood = false\n[outputs]\ncompare = ["A:B"]\nresidual = false\n')
    out = tmp / "out"
    assert main(["paper", "--study", str(tmp / "s.toml"), "--out", str(out), "--executor", "serial",
                 "--no-progress"]) == 0
    return out


def _cells(out):
    """(case, r, realization) -> {stage: result folder} from the cache's records."""
    cells: dict = {}
    for f in (out / "cache").glob("*/_result.json"):
        rec = json.loads(f.read_text())
        parts = dict(p.split("=", 1) for p in rec["name"].split("/")[1:] if "=" in p)
        stage = rec["name"].split("/")[0]
        if stage in ("separate", "derive", "likelihood_r"):
            for r in parts["r"].split(","):
                cells.setdefault((parts["case"], float(r), int(parts["real"])), {})[stage] = f.parent
    return cells


def test_pairs_and_numbers_from_the_separations(study):
    recs = json.loads((study / "comparison.json").read_text())
    pairs = {(q["x"], q["y"], q["r_input"]): q for q in recs}
    # F against its baseline 2 (same sky) automatically; A and B against 1 (different skies, same
    # CMB and noise) only for the chi2 the mismatch costs, never with an evidence
    assert {(x, y, q["kind"]) for (x, y, _), q in pairs.items()} == {
        ("F", "2", "baseline"), ("A", "B", "compare"), ("A", "1", "same_noise"), ("B", "1", "same_noise")}
    for (x, y, r), q in pairs.items():
        if q["kind"] == "same_noise":
            assert q["delta_ln_z"] is None and "different skies" in q["delta_ln_z_note"] and q["bias_y"] is None
            assert q["bias_x"] is not None and "evidence" not in q["verdict"]
    cells = _cells(study)
    for (x, y, r), q in pairs.items():
        dchi2, dlnz = [], []
        for k in range(2):
            sep = {c: cells[(c, r, k)].get("derive", cells[(c, r, k)].get("separate")) / "separation" for c in (x, y)}
            chi = {c: json.loads((sep[c] / "separation.json").read_text())["chi2"]["total"] for c in (x, y)}
            lnz = {c: _lnz(sep[c]) for c in (x, y)}
            dchi2.append(chi[x] - chi[y])
            dlnz.append(lnz[y] - lnz[x])
        assert q["delta_chi2"] == pytest.approx(np.mean(dchi2), rel=1e-9)
        assert q["delta_chi2_se"] == pytest.approx(np.std(dchi2, ddof=1) / math.sqrt(2), rel=1e-9)
        assert q["delta_chi2_sigma"] == pytest.approx(np.mean(dchi2) / math.sqrt(2 * q["n_data"]), rel=1e-9)
        if q["kind"] != "same_noise":
            assert q["delta_ln_z"] == pytest.approx(np.mean(dlnz), rel=1e-6, abs=1e-6)
            assert q["decisive_for_y"] == np.mean(np.array(dlnz) > EVIDENCE_DECISIVE)
    # the bias of X in its sigma against X's baseline, realization by realization (the table's)
    q = pairs[("F", "2", 0.1)]
    b = []
    for k in range(2):
        sx = json.loads((cells[("F", 0.1, k)]["likelihood_r"] / "likelihood" / "r0.1" / "r_summary.json").read_text())
        s2 = json.loads((cells[("2", 0.1, k)]["likelihood_r"] / "likelihood" / "r0.1" / "r_summary.json").read_text())
        b.append((sx["mean"] - s2["mean"]) / sx["sigma"])
    assert q["bias_x"] == pytest.approx(np.mean(b), rel=1e-9) and q["bias_y"] == 0.0
    text = (study / "comparison.md").read_text()
    assert "| 0.1 | F | 2 | 2 |" in text and "| A | B |" in text and "| A | 1 ‡ |" in text
    assert (study / "figures" / "model_comparison.png").stat().st_size > 10_000


def _lnz(sepdir) -> float:
    """The total evidence summed here over the units of ``log_evidence.fits`` (a unit's value
    sits on every pixel of its patch: one pixel per patch, Q and U fields apart)."""
    from fgbias.separation.model import make_geometry

    g = json.loads((sepdir / "separation.json").read_text())["geometry"]
    geom = make_geometry(g["nside"], g["nside_beta"], g["qu_common"])
    fields = (0,) if g["qu_common"] else (0, 1)
    maps = read_map(sepdir / "log_evidence.fits", fields=fields, unit="dimensionless").maps
    total = float(np.sum(maps[:, geom.patch_pixels[:, 0]]))
    assert total == pytest.approx(json.loads((sepdir / "separation.json").read_text())["log_evidence"]["total"],
                                  rel=1e-9)
    return total


def test_verdict():
    base = {"x": "C", "y": "Cc", "realizations": 10, "flagged_by_chi2": 0.8, "delta_ln_z": 12.0, "decisive_for_y": 0.9}
    assert comparison_verdict(base).startswith("caught: chi2 flags C in 8 of 10")
    assert comparison_verdict({**base, "flagged_by_chi2": 0.1, "decisive_for_y": 0.2}).startswith("not caught")
    assert comparison_verdict({**base, "flagged_by_chi2": 0.0, "decisive_for_y": 0.6}).startswith("caught")
    no_z = comparison_verdict({**base, "flagged_by_chi2": 0.0, "delta_ln_z": None, "decisive_for_y": None})
    assert no_z.startswith("not caught") and "evidence" not in no_z


def test_compare_refuses_different_skies(tmp_path, capsys):
    (tmp_path / "s.toml").write_text('format = "fgbias-study/1"\n[sky]\nnside = 4\n[cases]\nids = ["1", "C"]\n'
                                     '[outputs]\ncompare = ["C:1"]\n')
    assert main(["paper", "--study", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "simulate different skies" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_compare_command_draws_several_studies_in_one_figure(study, tmp_path, capsys):
    """``fgbias compare``: one figure from several study folders (Planck and LiteBIRD side by side in
    docs/future_study.md); a figure already there, or a folder without a comparison, is refused
    with one line and exit 2, before anything is drawn, and the existing file is left as it was."""
    from PIL import Image

    png = tmp_path / "both.png"
    assert main(["compare", str(study), str(study), "--out", str(png)]) == 0
    assert "2 studies" in capsys.readouterr().out
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 800
    before = png.read_bytes()
    assert main(["compare", str(study), "--out", str(png)]) == 2
    assert png.read_bytes() == before
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0]
    assert main(["compare", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "comparison.json" in capsys.readouterr().err and not (tmp_path / "x.png").exists()
