"""The paper study end to end (issue 5): quick run, executors, resume, corrupted cache, bad input."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fgbias.cli import main
from fgbias.config import CASE_ORDER
from fgbias.study.paper import StudyConfig, build_tasks, run_paper

# A small study for the executor tests: Nside 4 keeps each task well under a second.
SMALL = dict(cases=("1", "C"), nside=4, samples=100, quick=True)  # = what `--quick --cases 1,C --nside 4` gives


#: JSON keys that record when, where and how fast a result was made, not what it is
VOLATILE = {"timing", "timings", "timings_s", "provenance", "created_utc", "cwd", "command_line"}


def _strip(obj, root: str):
    """Drop volatile keys; paths inside the study folder are made relative to it."""
    if isinstance(obj, dict):
        return {k: _strip(v, root) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_strip(v, root) for v in obj]
    if isinstance(obj, str):
        return obj.replace(root, "<study>")
    return obj


def _digest_results(out: Path) -> dict[str, str]:
    """sha256 of every result file in the cache; JSON files without their timing/provenance keys.

    ``_result.json`` (the cache's record of timings, host and pid) is left out. Every data file
    (maps, covariances, chains, likelihood grids) is compared byte for byte.
    """
    out_map = {}
    for p in sorted((out / "cache").rglob("*")):
        if p.is_file() and p.name != "_result.json":
            data = p.read_bytes()
            if p.suffix == ".json":
                data = json.dumps(_strip(json.loads(data), str(out.resolve())), sort_keys=True).encode()
            out_map[str(p.relative_to(out / "cache"))] = hashlib.sha256(data).hexdigest()
    return out_map


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick") / "paper"
    t0 = time.perf_counter()
    rc = main(["paper", "--quick", "--out", str(out), "--no-progress"])
    return out, rc, time.perf_counter() - t0


def test_quick_end_to_end(quick_run):
    out, rc, wall = quick_run
    assert rc == 0
    rows = json.loads((out / "table.json").read_text())
    # every case (CASE_ORDER) for both input r, with finite numbers in every cell we report
    assert {(r["case"], r["r_input"]) for r in rows} == {(c, r) for c in CASE_ORDER for r in (0.0, 0.1)}
    for row in rows:
        # tau at the table's r (the largest input r) only: the sky the table's tau column reads
        with_tau = row["r_input"] == 0.1
        for key in ("r_mean", "r_sigma", "r_upper95") + (("tau_mean", "tau_sigma") if with_tau else ()):
            assert math.isfinite(row[key]), (row["case"], key)
        if not with_tau:
            assert row["tau_mean"] is None and row["tau_bias_sigma"] is None, row["case"]
        if row["baseline"] is not None:
            assert math.isfinite(row["r_bias_sigma"]) and (not with_tau or math.isfinite(row["tau_bias_sigma"]))
        else:
            assert row["r_bias_sigma"] is None
        assert "paper_r_mean" in row and "paper_tau_mean" in row
    # the paper's numbers stand beside ours
    by = {(r["case"], r["r_input"]): r for r in rows}
    assert by[("H", 0.1)]["paper_r_mean"] == 0.224 and by[("1", 0.0)]["paper_r_upper95"] == 0.03
    for name in ("table.md", "table.csv", "report.html", "provenance.json"):
        assert (out / name).is_file()
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    # the paper's Figs. 1-7 (the four r groups, beta_s maps, two frequency figures) and the model
    # comparison: the cases that share their baseline's sky, and (same_noise, chi2 only) those on
    # another sky with the same channels (not F3: its extra channels are other data)
    assert len(figs) == 8 and "model_comparison.png" in figs, figs
    cmp = json.loads((out / "comparison.json").read_text())
    assert {(q["x"], q["y"], q["kind"]) for q in cmp} == {
        *((x, y, "baseline") for x, y in (("F", "2"), ("G", "2"), ("F2", "2"), ("G2", "2"), ("F4", "2"),
                                          ("H", "1"), ("I", "1"), ("H4", "1"))),
        *((x, "1", "same_noise") for x in ("A", "B", "C", "D", "E"))}
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(figs)
    # each case's intermediate products in its own folder
    for c in CASE_ORDER:
        d = out / "cases" / c / "r0.1_real0"
        assert (d / "simulation" / "sim" / "maps").is_dir() and (d / "separation" / "separation" / "cmb_mean.fits").is_file()


def test_quick_rerun_reuses_everything(quick_run):
    out, _, _ = quick_run
    before = (out / "table.json").read_text()
    res = run_paper(out, StudyConfig(nside=8, samples=100, quick=True), progress=False)
    assert all(s["computed"] == 0 for s in res["timings"]["stages"].values())
    assert (out / "table.json").read_text() == before


def test_dask_local_cluster_identical(tmp_path):
    local = tmp_path / "local"
    dask_out = tmp_path / "dask"
    run_paper(local, StudyConfig(**SMALL), executor="local", workers=2, progress=False)
    run_paper(dask_out, StudyConfig(**SMALL), executor="dask", workers=2, progress=False)
    assert _digest_results(local) == _digest_results(dask_out)
    assert (local / "table.json").read_text() == (dask_out / "table.json").read_text()


def test_killed_run_resumes_without_recomputing(tmp_path):
    ref = tmp_path / "ref"
    run_paper(ref, StudyConfig(**SMALL), executor="serial", progress=False)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fgbias", "paper", "--out", str(out), "--cases", "1,C", "--nside", "4", "--quick",
           "--executor", "serial", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    n_tasks = len(build_tasks(StudyConfig(**SMALL))[0])
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline:
        entries = [p for p in (out / "cache").glob("*") if (p / "_result.json").is_file()] if (out / "cache").is_dir() else []
        done = len(entries)
        if done >= 3:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= done < n_tasks, f"kill came too late or too early ({done} of {n_tasks} done)"
    # a hidden temporary killed after its record was written but before its rename is not finished
    finished = {p.name for p in (out / "cache").glob("*")
                if (p / "_result.json").is_file() and not p.name.startswith(".")}
    res = run_paper(out, StudyConfig(**SMALL), executor="serial", progress=False)
    computed = sum(s["computed"] for s in res["timings"]["stages"].values())
    assert computed == n_tasks - len(finished)
    assert _digest_results(out) == _digest_results(ref)
    assert (out / "table.json").read_text() == (ref / "table.json").read_text()


def test_corrupted_cache_entry_is_recomputed(tmp_path):
    out = tmp_path / "c"
    run_paper(out, StudyConfig(**SMALL), executor="serial", progress=False)
    before = _digest_results(out)
    csvs = sorted((out / "cache").glob("*/likelihood/*/r_grid.csv"))
    victim = csvs[0]
    victim.write_text(victim.read_text()[:100])  # truncated: a partial write
    partial = sorted((out / "cache").glob("*/separation/cmb_cov.h5"))[0].parent.parent / "_result.json"
    partial.unlink()  # an entry without its record is an unfinished one
    res = run_paper(out, StudyConfig(**SMALL), executor="serial", progress=False)
    assert sum(s["computed"] for s in res["timings"]["stages"].values()) == 2
    assert _digest_results(out) == before


def _run_cli(args, capsys):
    rc = main(args)
    err = capsys.readouterr().err
    return rc, err


def test_bad_input(tmp_path, capsys):
    rc, err = _run_cli(["paper", "--out", str(tmp_path / "a"), "--cases", "1,Z", "--quick"], capsys)
    assert rc == 2 and "unknown test id 'Z'" in err and "Traceback" not in err
    assert not (tmp_path / "a").exists()
    rc, err = _run_cli(["paper", "--out", str(tmp_path / "b"), "--realizations", "0", "--quick"], capsys)
    assert rc == 2 and "--realizations" in err and "0" in err
    assert not (tmp_path / "b").exists()
    # another study's results: refused, and left as they were
    other = tmp_path / "other"
    run_paper(other, StudyConfig(**SMALL), executor="serial", progress=False)
    before = _digest_results(other)
    rc, err = _run_cli(["paper", "--out", str(other), "--quick"], capsys)
    assert rc == 2 and "another study" in err
    assert _digest_results(other) == before
    # an unreachable scheduler: refused in one line, and nothing already computed is lost
    rc, err = _run_cli(["paper", "--out", str(other), "--cases", "1,C", "--nside", "4", "--quick", "--realizations", "2",
                        "--scheduler", "tcp://127.0.0.1:1", "--no-progress"], capsys)
    assert rc == 2 and "cannot reach Dask scheduler at tcp://127.0.0.1:1" in err
    assert before.items() <= _digest_results(other).items()


def test_realizations_average_and_standard_error(tmp_path):
    out = tmp_path / "ens"
    res = run_paper(out, StudyConfig(**SMALL, realizations=3), executor="serial", progress=False)
    rows = {(r["case"], r["r_input"]): r for r in res["rows"]}
    row = rows[("C", 0.1)]
    assert row["realizations"] == 3
    assert math.isfinite(row["r_bias_sigma_se"]) and row["r_bias_sigma_se"] > 0
    # the table's bias is the mean over realizations of the per-realization (paired) biases
    from fgbias.study.cache import ResultCache

    _, cells = build_tasks(StudyConfig(**SMALL, realizations=3))
    cache = ResultCache(out / "cache")
    summ = {(c.case, c.r, c.realization): cache.load(c.like_r.key).summary["maps"][c.r_label] for c in cells}
    per = [(summ[("C", 0.1, k)]["mean"] - summ[("1", 0.1, k)]["mean"]) / summ[("C", 0.1, k)]["sigma"] for k in range(3)]
    assert row["r_bias_sigma"] == pytest.approx(sum(per) / 3, rel=1e-12)
    assert rows[("1", 0.1)]["r_bias_sigma"] is None
    # the realization scatter of the posterior mean (and of tau's) as a standard error of the row's mean
    import numpy as np

    means = [summ[("C", 0.1, k)]["mean"] for k in range(3)]
    assert row["r_mean_se"] == pytest.approx(np.std(means, ddof=1) / np.sqrt(3), rel=1e-12)
    taus = [cache.load(c.like_tau.key).summary["mean"] for c in cells if (c.case, c.r) == ("C", 0.1)]
    assert row["tau_mean_se"] == pytest.approx(np.std(taus, ddof=1) / np.sqrt(3), rel=1e-12)
    dets = [summ[("C", 0.0, k)]["detection_sigma"] > 1.0 for k in range(3)]
    assert rows[("C", 0.0)]["r_detached_fraction"] == pytest.approx(np.mean(dets))
    # Table 2 with realization errors, from the same rows and ensemble records
    text = (out / "table_realizations.md").read_text()
    (line,) = [ln for ln in text.splitlines() if ln.startswith("| (C)")]
    ens = {(s["case"], s["r_input"], s["noise"]): s for s in res["ensemble"]}
    g = ens[("C", 0.1, row["noise"])]
    assert f"{row['r_bias_sigma']:+.2f} ± {row['r_bias_sigma_se']:.2f}" in line
    assert f"{row['tau_mean']:.3f} ± {row['tau_mean_se']:.3f}" in line
    assert g["r_mean"] == pytest.approx(row["r_mean"], rel=1e-12)
    assert "Realizations per cell: 3" in text


def test_mission_table_gives_delta_r_beside_the_requirement():
    """A mission study's table (issue 22, item 1): every input r, the bias in sigma and as delta r
    (the mean of r - r_baseline over the realizations, its SE from their scatter), marked where
    |delta r| exceeds the 0.001 requirement; the numbers are recomputed here by hand."""
    from fgbias.study.paper import DELTA_R_REQUIREMENT, _r_columns, mission_table_markdown

    def summ(mean, sigma):
        return {"mean": mean, "sigma": sigma, "upper95": mean + 2 * sigma, "ml": mean, "detection_sigma": mean / sigma}

    base = [summ(0.0011, 0.0005), summ(0.0008, 0.0005), summ(0.0012, 0.0005)]
    case = [summ(0.0031, 0.0006), summ(0.0030, 0.0006), summ(0.0029, 0.0006)]
    cols = _r_columns(case, base)
    d = [c["mean"] - b["mean"] for c, b in zip(case, base)]
    assert cols["r_delta"] == pytest.approx(sum(d) / 3, rel=1e-12)
    sd = math.sqrt(sum((x - sum(d) / 3) ** 2 for x in d) / 2)
    assert cols["r_delta_se"] == pytest.approx(sd / math.sqrt(3), rel=1e-12)
    assert DELTA_R_REQUIREMENT == 0.001

    def row(cid, r, cols):
        return {"case": cid, "name": f"case {cid}", "r_input": r, "tau_mean": None, "tau_sigma": None,
                "tau_bias_sigma": None, "tau_bias_sigma_se": None, "realizations": 3, **cols}

    rows = [row("1", 0.001, _r_columns(base, None)), row("X", 0.001, cols),
            row("Y", 0.001, _r_columns([summ(b["mean"] + 0.0004, 0.0005) for b in base], base))]
    text = mission_table_markdown(rows)
    lines = {ln.split("|")[1].strip(): ln for ln in text.splitlines() if ln.startswith("| (")}
    assert "✗" in lines["(X) case X"] and f"{cols['r_delta']:+.5f}" in lines["(X) case X"]
    assert "✗" not in lines["(Y) case Y"] and "+0.00040" in lines["(Y) case Y"]
    assert "---" in lines["(1) case 1"] and "δr < 0.001" in text
