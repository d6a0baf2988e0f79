"""Paired mitigation statistics as a study output (issue 23, item 2: what scripts/mitigation_paired.py did).

A case and its mitigated twin share every map of a realization; ``[outputs] pairs`` makes the
study write their per-realization biases and the paired statistics (paired.json / paired.md).
References: an exact linear relation between the two biases (slope, intercept, zero residual,
correlation 1, the prediction at a given bias), and the table's own per-realization bias
recomputed from the r summaries of a small study.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fgbias.cli import main
from fgbias.errors import ConfigError
from fgbias.study.ensemble import paired_from_biases
from fgbias.study.paper import StudyConfig, build_tasks, run_paper, validate_config


def test_paired_statistics_of_an_exact_linear_relation():
    bx = np.array([2.1, 1.5, 2.6, 1.9, 2.3])
    by = 0.7 * bx - 0.1
    rec = paired_from_biases(bx, by, given=2.0)
    assert rec["slope"] == pytest.approx(0.7, rel=1e-12) and rec["intercept"] == pytest.approx(-0.1, abs=1e-12)
    assert rec["residual_scatter"] == pytest.approx(0.0, abs=1e-12) and rec["correlation"] == pytest.approx(1.0)
    assert rec["given"]["bias_y_predicted"] == pytest.approx(1.3, rel=1e-12)
    red = bx - by
    assert rec["reduction"]["mean"] == pytest.approx(red.mean(), rel=1e-12)
    assert rec["reduction"]["se"] == pytest.approx(red.std(ddof=1) / math.sqrt(5), rel=1e-12)
    assert rec["ratio"]["mean"] == pytest.approx(np.mean(by / bx), rel=1e-12)


SMALL = dict(cases=("2", "F", "F2"), nside=4, samples=100, quick=True, realizations=3, tau_likelihood=False,
             pairs=("F:F2",), pairs_given={"F": 2.1})


def test_study_writes_the_paired_statistics(tmp_path):
    from fgbias.study.cache import ResultCache
    from fgbias.study.stages import r_summary

    cfg = StudyConfig(**SMALL)
    assert cfg.fingerprint == StudyConfig(**{**SMALL, "pairs": (), "pairs_given": {}}).fingerprint  # an output only
    run_paper(tmp_path / "s", cfg, executor="serial", progress=False)
    paired = json.loads((tmp_path / "s" / "paired.json").read_text())
    assert "F:F2" in (tmp_path / "s" / "paired.md").read_text()
    _, cells = build_tasks(cfg)
    cache = ResultCache(tmp_path / "s" / "cache")
    tasks = {t.key: t for t in build_tasks(cfg)[0]}
    results = {k: cache.get(t) for k, t in tasks.items()}
    by = {(c.case, c.r, c.realization): c for c in cells}
    for rec in paired:
        r = rec["r_input"]

        def bias(cid):
            out = []
            for k in range(3):
                s, b = r_summary(results, by[(cid, r, k)]), r_summary(results, by[("2", r, k)])
                out.append((s["mean"] - b["mean"]) / s["sigma"])
            return out

        assert rec["per_realization"]["bias_x"] == pytest.approx(bias("F"), rel=1e-12)
        assert rec["per_realization"]["bias_y"] == pytest.approx(bias("F2"), rel=1e-12)
        assert rec["given"]["bias_x"] == 2.1
    # the table's bias column is the mean of the same per-realization biases
    rows = {(row["case"], row["r_input"]): row for row in json.loads((tmp_path / "s" / "table.json").read_text())}
    for rec in paired:
        assert rows[("F", rec["r_input"])]["r_bias_sigma"] == pytest.approx(rec["bias_x"]["mean"], rel=1e-12)


def test_bad_pairs_are_refused(tmp_path, capsys):
    for pairs, given, msg in ((("F-F2",), {}, "must read X:Y"), (("F:Z",), {}, "not in the study"),
                              (("2:F",), {}, "is a baseline"), (("F:F2",), {"G": 1.0}, "the X of no pair")):
        with pytest.raises(ConfigError, match=msg):
            validate_config(StudyConfig(**{**SMALL, "pairs": pairs, "pairs_given": given}))
    study = tmp_path / "bad.toml"
    study.write_text('format = "fgbias-study/1"\n[cases]\nids = ["2", "F"]\n[outputs]\npairs = ["F:F9"]\n')
    out = tmp_path / "out"
    assert main(["paper", "--study", str(study), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "F:F9" in err[0] and not out.exists()
