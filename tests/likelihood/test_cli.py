"""``fgbias likelihood``: outputs and one-line errors with exit status 2."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from fgbias.io import write_map
from fgbias.likelihood import PixelLikelihood
from fgbias.products import CMBCovariance, write_cmb_mean, write_covariance
from fgbias.sky.mask import p06like_mask
from fgbias.spectra import tau_grid

from .helpers import diagonal_cov, white_noise_ensemble

NSIDE = 4
SIGMA = 0.05


def _sepdir(root: Path, cmb=None, cov=None, mask=None) -> Path:
    d = root
    d.mkdir(parents=True, exist_ok=True)
    cmb = white_noise_ensemble(NSIDE, 0.1, SIGMA, 1, seed=21)[0] if cmb is None else cmb
    write_cmb_mean(d / "cmb_mean.fits", cmb)
    write_covariance(d / "cmb_cov.h5", diagonal_cov(NSIDE, SIGMA) if cov is None else cov)
    mk = p06like_mask(NSIDE) if mask is None else mask
    write_map(d / "mask.fits", np.asarray(mk, float)[None], unit="dimensionless", names=("MASK",))
    return d


def _run(argv, capsys):
    from fgbias.cli import main

    code = main([str(a) for a in argv])
    return code, capsys.readouterr()


def _read_csv(path: Path):
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    rows = list(csv.reader(lines))
    return rows[0], np.array(rows[1:], dtype=float)


def test_r_and_tau_outputs(tmp_path, capsys):
    sep = _sepdir(tmp_path / "sep")
    code, io = _run(["likelihood", sep, "--param", "r", "--out", tmp_path / "r"], capsys)
    assert code == 0, io.err
    header, grid = _read_csv(tmp_path / "r" / "r_grid.csv")
    assert header == ["r", "lnL", "posterior", "chi2_per_n"]
    summary = json.loads((tmp_path / "r" / "r_summary.json").read_text())
    assert (tmp_path / "r" / "r_likelihood.png").stat().st_size > 1000
    # the file agrees with the Python API on the same inputs
    cmb = white_noise_ensemble(NSIDE, 0.1, SIGMA, 1, seed=21)[0]
    ref = PixelLikelihood(cmb, diagonal_cov(NSIDE, SIGMA), p06like_mask(NSIDE)).r_curve().summary()
    for key in ("mean", "sigma", "upper95", "ml"):
        assert summary[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12)
    assert grid.shape[0] >= 1000 and np.all(grid[grid[:, 0] < 0, 2] == 0)
    assert abs(np.trapezoid(grid[:, 2], grid[:, 0]) - 1) < 1e-3
    assert summary["inputs"]["n"] == 2 * int(p06like_mask(NSIDE).sum())
    assert "wrote" in io.out and "r <" in io.out

    code, io = _run(["likelihood", sep, "--param", "tau", "--r", "0.1", "--out", tmp_path / "tau"], capsys)
    assert code == 0, io.err
    header, grid = _read_csv(tmp_path / "tau" / "tau_grid.csv")
    assert header == ["tau", "lnL", "posterior", "chi2_per_n"] and grid.shape[0] > 35
    assert np.all(np.isin(np.round(tau_grid(), 9), np.round(grid[:, 0], 9)))  # the shipped grid, refined
    s = json.loads((tmp_path / "tau" / "tau_summary.json").read_text())
    assert s["fixed"] == {"r": 0.1, "a_lens": 1.0} and 0.03 < s["mean"] < 0.2
    assert s["grid"]["points_per_sigma"] >= 30 and s["a_lens"] == 1.0


def test_tau_curve_gives_the_diagnostic_its_exact_chi2(tmp_path, capsys):
    """The study's calibration diagnostic reads chi2 at (r, tau) from the tau likelihood of the
    same map where that curve is exact, instead of factorizing S + N again: the same number."""
    from fgbias.study.diagnostics import exact_chi2_from_tau_curve

    # Nside 8 with the study's noise: the low-rank tau form (at Nside 4 the forms are dense)
    cmb = white_noise_ensemble(8, 0.1, 0.42, 1, seed=22)[0]
    cov, mask = diagonal_cov(8, 0.42), p06like_mask(8)
    sep = _sepdir(tmp_path / "sep", cmb=cmb, cov=cov, mask=mask)
    code, io = _run(["likelihood", sep, "--param", "tau", "--r", "0.1", "--out", tmp_path / "tau"], capsys)
    assert code == 0, io.err
    s = json.loads((tmp_path / "tau" / "tau_summary.json").read_text())
    header, grid = _read_csv(tmp_path / "tau" / "tau_grid.csv")
    lik = PixelLikelihood(cmb, cov, mask)
    exact = s["timing"]["exact_at"]
    assert s["timing"]["method"] == "low-rank" and any(abs(t - 0.1) < 1e-9 for t in exact)
    for tau in exact:
        got = exact_chi2_from_tau_curve(tmp_path / "tau", s["noise"], 0.1, tau)
        assert got == pytest.approx(float(lik.chi2(r=0.1, tau=tau)[0]), rel=1e-9, abs=0)
    # the column is the curve's quadratic form: over the posterior's 3-sigma range (where the
    # residual polynomial is checked) within 0.02 of m^T (S + N)^-1 m, i.e. of 2 x the ln L bound
    inside = grid[:, 1] >= grid[:, 1].max() - 4.5
    ref = np.array([float(lik.chi2(r=0.1, tau=t)[0]) for t in grid[inside, 0]])
    assert inside.sum() >= 3 and np.max(np.abs(grid[inside, 3] - ref)) * lik.n < 0.02
    # another r or hand-off, or a tau where the curve is the polynomial, is not taken
    assert exact_chi2_from_tau_curve(tmp_path / "tau", s["noise"], 0.0, 0.1) is None
    assert exact_chi2_from_tau_curve(tmp_path / "tau", "no-such-hand-off", 0.1, 0.1) is None
    off = next(t for t in grid[:, 0] if not any(abs(t - e) < 1e-9 for e in exact))
    assert exact_chi2_from_tau_curve(tmp_path / "tau", s["noise"], 0.1, float(off)) is None
    assert exact_chi2_from_tau_curve(tmp_path / "missing", s["noise"], 0.1, 0.1) is None
    assert exact_chi2_from_tau_curve(tmp_path / "tau", s["noise"], 0.1, 0.1, sepdir=sep) is not None
    assert exact_chi2_from_tau_curve(tmp_path / "tau", s["noise"], 0.1, 0.1, sepdir=tmp_path / "other") is None


def test_r_curve_gives_the_diagnostic_its_exact_chi2(tmp_path, capsys):
    """The same from the r likelihood at fixed tau: exact at its fiducial r (0, the r = 0 cell
    of every study; its dense nodes lie between grid points), nowhere else, and only for its own
    tau and hand-off."""
    from fgbias.study.diagnostics import exact_chi2_from_curve

    cmb = white_noise_ensemble(8, 0.1, 0.42, 1, seed=23)[0]
    cov, mask = diagonal_cov(8, 0.42), p06like_mask(8)
    sep = _sepdir(tmp_path / "sep", cmb=cmb, cov=cov, mask=mask)
    code, io = _run(["likelihood", sep, "--param", "r", "--out", tmp_path / "r"], capsys)
    assert code == 0, io.err
    s = json.loads((tmp_path / "r" / "r_summary.json").read_text())
    header, grid = _read_csv(tmp_path / "r" / "r_grid.csv")
    lik = PixelLikelihood(cmb, cov, mask)
    exact = s["timing"]["exact_at"]
    assert s["timing"]["method"] == "low-rank" and 0.0 in exact and len(exact) >= 3
    # the nodes fall between grid points (the grid has no value there: None); r = 0 is on it
    on_grid = [r for r in exact if np.min(np.abs(grid[:, 0] - r)) < 1e-9]
    assert 0.0 in on_grid
    for r in exact:
        got = exact_chi2_from_curve(tmp_path / "r", "r", s["noise"], r, 0.1, sepdir=sep)
        if r in on_grid:
            assert got == pytest.approx(float(lik.chi2(r=r, tau=0.1)[0]), rel=1e-9, abs=0)
        else:
            assert got is None
    off = next(r for r in grid[:, 0] if r > 0 and not any(abs(r - e) < 1e-9 for e in exact))
    assert exact_chi2_from_curve(tmp_path / "r", "r", s["noise"], float(off), 0.1) is None
    assert exact_chi2_from_curve(tmp_path / "r", "r", s["noise"], 0.0, 0.06) is None  # another tau
    assert exact_chi2_from_curve(tmp_path / "r", "r", "no-such-hand-off", 0.0, 0.1) is None
    assert exact_chi2_from_curve(tmp_path / "r", "tau", s["noise"], 0.0, 0.1) is None  # no tau curve there
    assert exact_chi2_from_curve(tmp_path / "r", "r", s["noise"], 0.0, 0.1, sepdir=tmp_path / "other") is None


def test_two_dimensional_output(tmp_path, capsys):
    sep = _sepdir(tmp_path / "sep")
    code, io = _run(["likelihood", sep, "--param", "r,tau", "--out", tmp_path / "rt", "--points", "201"], capsys)
    assert code == 0, io.err
    header, grid = _read_csv(tmp_path / "rt" / "r_tau_grid.csv")
    assert header == ["r", "tau", "lnL", "posterior"]
    s = json.loads((tmp_path / "rt" / "r_tau_summary.json").read_text())
    assert set(s) >= {"r", "tau", "correlation"}
    assert (tmp_path / "rt" / "r_tau_likelihood.png").exists()


def _bad_cases(tmp_path):
    npix = 12 * NSIDE**2
    cmb = white_noise_ensemble(NSIDE, 0.1, SIGMA, 1, seed=21)[0]
    nan = cmb.copy()
    nan[1, 5] = np.nan
    asym = np.eye(2 * npix) * SIGMA**2
    asym[0, 1] = 1e-4
    return {
        "wrong shape": (dict(cov=CMBCovariance("diagonal", np.full((2, 12 * 8**2), SIGMA**2))), [], "covariance is for Nside 8"),
        "not symmetric": (dict(cov=CMBCovariance("patch", np.full((2, npix), SIGMA**2), blocks=[(np.arange(2 * npix), asym)])), [], "not symmetric"),
        "nside mismatch": (dict(mask=np.ones(12 * 8**2)), [], "mask has 768 pixels"),
        "nan": (dict(cmb=nan), [], "non-finite"),
        "grid excludes": (dict(cmb=white_noise_ensemble(NSIDE, 2.0, SIGMA, 1, seed=22)[0]), ["--r-max", "0.05"], "not contained"),
        # tau between the shipped values is interpolated (issue 21); beyond their range it is refused
        "tau out of range": ({}, ["--tau", "0.25"], "--tau must be in 0.03..0.2"),
        "bad param": ({}, ["--param", "n_s"], "unknown --param"),
        "negative a_lens": ({}, ["--a-lens", "-0.5"], "--a-lens must be a finite number >= 0"),
        "nan a_lens": ({}, ["--a-lens", "nan"], "--a-lens must be a finite number >= 0"),
    }


@pytest.mark.parametrize("case", ["wrong shape", "not symmetric", "nside mismatch", "nan", "grid excludes", "tau out of range",
                                  "bad param", "negative a_lens", "nan a_lens"])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case):
    kwargs, extra, match = _bad_cases(tmp_path)[case]
    sep = _sepdir(tmp_path / "sep", **kwargs)
    argv = ["likelihood", sep, "--out", tmp_path / "out", *extra]
    if "--param" not in extra:
        argv += ["--param", "r"]
    code, io = _run(argv, capsys)
    assert code == 2
    lines = io.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fgbias: error:")
    assert match in lines[0], lines[0]
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_existing_output_is_kept(tmp_path, capsys):
    sep = _sepdir(tmp_path / "sep")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    code, io = _run(["likelihood", sep, "--param", "tau", "--out", out], capsys)
    assert code == 2 and "already exists" in io.err
    assert (out / "keep.txt").exists()
    # --overwrite replaces only a folder that fgbias wrote: this one is the user's
    code, io = _run(["likelihood", sep, "--param", "tau", "--out", out, "--overwrite"], capsys)
    assert code == 2 and "fgbias did not write" in io.err and (out / "keep.txt").read_text() == "x"
    mine = tmp_path / "mine"
    assert _run(["likelihood", sep, "--param", "tau", "--out", mine], capsys)[0] == 0
    (mine / "tau_summary.json").write_text("old")
    code, io = _run(["likelihood", sep, "--param", "tau", "--out", mine, "--overwrite"], capsys)
    assert code == 0 and (mine / "tau_summary.json").read_text() != "old"



def test_exact_dense_flag_selects_the_dense_reference(tmp_path, capsys):
    # Nside 8 (where the default is the low-rank form), noise of the study's separations
    cmb = white_noise_ensemble(8, 0.1, 0.42, 1, seed=22)[0]
    sep = tmp_path / "sep"
    sep.mkdir()
    write_cmb_mean(sep / "cmb_mean.fits", cmb)
    write_covariance(sep / "cmb_cov.h5", diagonal_cov(8, 0.42))
    write_map(sep / "mask.fits", np.asarray(p06like_mask(8), float)[None], unit="dimensionless", names=("MASK",))
    out = {}
    for flag in ([], ["--exact-dense"]):
        dest = tmp_path / ("dense" if flag else "fast")
        code, io = _run(["likelihood", sep, "--param", "tau", "--r", "0.1", "--out", dest, *flag], capsys)
        assert code == 0, io.err
        out[bool(flag)] = json.loads((dest / "tau_summary.json").read_text())
    assert out[True]["inputs"]["exact_dense"] and not out[False]["inputs"]["exact_dense"]
    assert out[True]["timing"]["method"] == "dense" and out[False]["timing"]["method"] == "low-rank"
    assert abs(out[False]["sigma"] / out[True]["sigma"] - 1) <= 0.01
    assert abs(out[False]["mean"] - out[True]["mean"]) <= 0.01 * out[True]["sigma"]


def test_a_lens_defaults_to_the_simulation_and_is_recorded(tmp_path, capsys):
    """Issue 21: ``--a-lens`` defaults to the lensing amplitude the separation's source
    simulation recorded (``separation.json`` -> source -> ``config.resolved.toml``), else 1, and
    the summary records the value and where it came from."""
    from fgbias.config import case_from_dict, dump_toml, get_case

    sep = _sepdir(tmp_path / "sep")
    code, io = _run(["likelihood", sep, "--param", "r", "--out", tmp_path / "none"], capsys)
    assert code == 0, io.err
    s = json.loads((tmp_path / "none" / "r_summary.json").read_text())
    assert s["a_lens"] == 1.0 and "default 1" in s["a_lens_from"] and s["inputs"]["a_lens"] == 1.0

    data = get_case("1").model_dump()
    data["simulation"]["cmb"]["a_lens"] = 0.3
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "config.resolved.toml").write_text(dump_toml(case_from_dict(data), extra={"r": 0.0}))
    # a relative source, as fgbias separate records it, read from the separation's folder of work
    (sep / "separation.json").write_text(json.dumps({"source": "sim", "provenance": {"cwd": str(tmp_path)}}))
    code, io = _run(["likelihood", sep, "--param", "r", "--out", tmp_path / "sim03"], capsys)
    assert code == 0, io.err
    s = json.loads((tmp_path / "sim03" / "r_summary.json").read_text())
    assert s["a_lens"] == 0.3 and s["fixed"] == {"tau": 0.1, "a_lens": 0.3}
    assert "config.resolved.toml" in s["a_lens_from"]
    ref = PixelLikelihood(white_noise_ensemble(NSIDE, 0.1, SIGMA, 1, seed=21)[0], diagonal_cov(NSIDE, SIGMA),
                          p06like_mask(NSIDE), a_lens=0.3).r_curve().summary()
    assert s["mean"] == pytest.approx(ref["mean"], rel=1e-9)
    # the option wins over the record
    code, io = _run(["likelihood", sep, "--param", "tau", "--a-lens", "1", "--out", tmp_path / "opt"], capsys)
    assert code == 0, io.err
    s = json.loads((tmp_path / "opt" / "tau_summary.json").read_text())
    assert s["a_lens"] == 1.0 and s["a_lens_from"] == "--a-lens" and s["fixed"]["a_lens"] == 1.0
