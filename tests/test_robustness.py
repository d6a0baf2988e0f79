"""Issue 11: every bad input is one line and exit 2, found before any computation, and loses nothing.

Each test gives the command a bad input that was observed to produce a traceback, a silently
wrong result or a deleted input, and checks the exit status, that stderr is one line with no
traceback, and that nothing was written (no output, no hidden temporary) and nothing the user
had was changed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import h5py
import healpy as hp
import numpy as np
import pytest

from fgbias.atomic import MARKER
from fgbias.cli import main
from fgbias.io import read_map, write_map


def run_cli(argv: list) -> int:
    return main([str(a) for a in argv])


def _snapshot(root: Path) -> dict[str, tuple[str, int]]:
    """sha256 and mtime of every file under ``root`` (hidden ones included)."""
    if root.is_file():
        return {root.name: (hashlib.sha256(root.read_bytes()).hexdigest(), root.stat().st_mtime_ns)}
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def _one_line_error(err: str, *words: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fgbias: error: "), err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _run(argv, capsys) -> tuple[int, str]:
    code = run_cli(argv)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def sim4(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim4") / "sim"
    assert run_cli(["simulate", "--test", "1", "--nside", "4", "--seed", "5", "--out", out]) == 0
    return out


@pytest.fixture(scope="module")
def sep4(sim4, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sep4") / "sep"
    assert run_cli(["separate", sim4, "--out", out, "--samples", "20"]) == 0
    return out


@pytest.fixture
def no_compute(monkeypatch):
    """Make the separation and the likelihood fail loudly if they are reached."""
    import fgbias.likelihood.cli as lcli
    import fgbias.separation.pipeline as pipeline

    def boom(*a, **k):
        raise AssertionError("computation started before the input was refused")

    monkeypatch.setattr(pipeline, "separate", boom)
    monkeypatch.setattr(lcli, "_read_inputs", boom)


# --------------------------------------------------------------------------- simulate


def test_negative_realization(tmp_path, capsys):
    code, err = _run(["simulate", "--test", "1", "--nside", "4", "--realization", "-1", "--out", tmp_path / "D"], capsys)
    assert code == 2
    _one_line_error(err, "--realization", "-1")
    assert list(tmp_path.iterdir()) == []


def test_impossible_out(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("mine")
    code, err = _run(["simulate", "--test", "1", "--nside", "4", "--out", blocker / "sub" / "D"], capsys)
    assert code == 2
    _one_line_error(err, str(blocker), "not a folder")
    assert blocker.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write in a read-only folder")
def test_read_only_out(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, err = _run(["simulate", "--test", "1", "--nside", "4", "--out", ro / "D"], capsys)
        assert code == 2
        _one_line_error(err, "permission")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


# --------------------------------------------------------------------------- incomplete or inconsistent inputs


def _wrong_nside(sim: Path) -> None:
    path = sim / "maps" / "P030.fits"
    m = read_map(path).maps
    write_map(path, hp.ud_grade(m, 2), "uK_CMB", freq_ghz=30.0)


def _noise_list(sim: Path) -> None:
    (sim / "noise.json").write_text(json.dumps([1, 2, 3]))


def _noise_lacks_key(sim: Path) -> None:
    table = json.loads((sim / "noise.json").read_text())
    del table["channels"]["P044"]["sigma_uK_CMB"]
    (sim / "noise.json").write_text(json.dumps(table))


def _noise_lacks_channel(sim: Path) -> None:
    table = json.loads((sim / "noise.json").read_text())
    del table["channels"]["P070"]
    (sim / "noise.json").write_text(json.dumps(table))


def _map_missing(sim: Path) -> None:
    (sim / "maps" / "P100.fits").unlink()


def _no_mask(sim: Path) -> None:
    (sim / "mask.fits").unlink()


BAD_SIMS = {
    "wrong_nside": (_wrong_nside, ["P030", "Nside 2", "Nside 4"]),
    "noise_json_list": (_noise_list, ["noise.json", "list"]),
    "noise_entry_lacks_key": (_noise_lacks_key, ["P044", "sigma_uK_CMB"]),
    "map_without_noise": (_noise_lacks_channel, ["P070", "no entry in noise.json"]),
    "noise_without_map": (_map_missing, ["P100", "missing"]),
    "no_mask": (_no_mask, ["mask.fits", "--full-sky"]),
}


@pytest.mark.parametrize("name", sorted(BAD_SIMS))
def test_incomplete_simulation_folder(name, sim4, tmp_path, capsys, no_compute):
    mutate, words = BAD_SIMS[name]
    sim = tmp_path / "sim"
    shutil.copytree(sim4, sim)
    mutate(sim)
    before = _snapshot(sim)
    outs = tmp_path / "outs"
    outs.mkdir()
    code, err = _run(["separate", sim, "--out", outs / "SEP"], capsys)
    assert code == 2
    _one_line_error(err, *words)
    assert list(outs.iterdir()) == [] and _snapshot(sim) == before


def test_full_sky_must_be_asked_for(sim4, tmp_path, capsys):
    sim = tmp_path / "sim"
    shutil.copytree(sim4, sim)
    _no_mask(sim)
    code, _ = _run(["separate", sim, "--out", tmp_path / "SEP", "--samples", "5", "--full-sky"], capsys)
    assert code == 0
    assert json.loads((tmp_path / "SEP" / "separation.json").read_text())["full_sky"] is True
    assert np.all(read_map(tmp_path / "SEP" / "mask.fits", fields=(0,)).maps == 1.0)


def test_maps_in_the_wrong_unit_are_an_error(sim4, tmp_path, capsys):
    # the values are uK_CMB but the headers say K_CMB: a fit of chi^2 ~ 1e12 per datum
    sim = tmp_path / "sim"
    shutil.copytree(sim4, sim)
    for path in sorted((sim / "maps").glob("*.fits")):
        mf = read_map(path)
        write_map(path, mf.maps, "K_CMB", freq_ghz=mf.freq_ghz)
    outs = tmp_path / "outs"
    outs.mkdir()
    code, err = _run(["separate", sim, "--out", outs / "SEP", "--samples", "5"], capsys)
    assert code == 2
    _one_line_error(err, "chi^2 per datum", "units")
    assert list(outs.iterdir()) == []


def test_covariance_without_unit(sep4, tmp_path, capsys):
    sep = tmp_path / "sep"
    shutil.copytree(sep4, sep)
    for name in ("cmb_cov.h5", "cmb_cov_response.h5"):  # every hand-off's covariance
        with h5py.File(sep / name, "a") as h5:
            del h5.attrs["unit"]
    for args, name in (([], "cmb_cov_response.h5"), (["--noise", "marginal"], "cmb_cov.h5")):
        code, err = _run(["likelihood", sep, "--param", "tau", "--out", tmp_path / "L", *args], capsys)
        assert code == 2
        _one_line_error(err, name, "no unit")
        assert not (tmp_path / "L").exists()


# --------------------------------------------------------------------------- --out checked first, --overwrite


def test_separate_checks_out_before_computing(sim4, tmp_path, capsys, no_compute):
    out = tmp_path / "SEP"
    out.mkdir()
    code, err = _run(["separate", sim4, "--out", out], capsys)
    assert code == 2
    _one_line_error(err, "already exists", str(out))
    assert list(out.iterdir()) == []


def test_likelihood_checks_out_before_reading(sep4, tmp_path, capsys, no_compute):
    out = tmp_path / "L"
    out.mkdir()
    code, err = _run(["likelihood", sep4, "--out", out], capsys)
    assert code == 2
    _one_line_error(err, "already exists")


def test_overwrite_never_deletes_an_input(sim4, sep4, tmp_path, capsys, no_compute):
    for argv, inp in ((["likelihood", sep4, "--out", sep4, "--overwrite"], sep4),
                      (["likelihood", sep4, "--out", sep4.parent, "--overwrite"], sep4),
                      (["separate", sim4, "--out", sim4, "--overwrite"], sim4)):
        before = _snapshot(inp)
        code, err = _run(argv, capsys)
        assert code == 2
        _one_line_error(err, "input")
        assert _snapshot(inp) == before


def test_overwrite_only_a_folder_fgbias_wrote(sim4, tmp_path, capsys):
    target = tmp_path / "plain.txt"
    target.write_text("precious")
    user_dir = tmp_path / "user"
    user_dir.mkdir()
    (user_dir / "notes.txt").write_text("mine")
    link = tmp_path / "link"
    link.symlink_to(sim4, target_is_directory=True)
    for out, word in ((target, "is a file"), (user_dir, "did not write"), (link, "symbolic link")):
        before = _snapshot(out)
        code, err = _run(["simulate", "--test", "1", "--nside", "4", "--out", out, "--overwrite"], capsys)
        assert code == 2
        _one_line_error(err, word)
        assert _snapshot(out) == before
    assert (sim4 / MARKER).is_file()  # the symlink's target is untouched too
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


# --------------------------------------------------------------------------- paper: validated before writing


@pytest.mark.parametrize("bad", [["--executor", "bogus"], ["--workers", "0"], ["--seed", "-1"], ["--nside", "12"],
                                 ["--sampler", "metropolis"], ["--cases", "1,Z"]])
def test_paper_validates_before_writing(bad, tmp_path, capsys):
    out = tmp_path / "study"
    code, err = _run(["paper", "--quick", "--cases", "1", "--out", out, "--no-progress", *bad], capsys)
    assert code == 2
    _one_line_error(err)
    assert not out.exists()


# --------------------------------------------------------------------------- the last-resort handler


def _crash(monkeypatch):
    import fgbias.config

    def broken(*a, **k):
        raise RuntimeError("kaboom\nsecond line")

    monkeypatch.setattr(fgbias.config, "get_case", broken)


def test_unexpected_error_is_one_line_naming_the_report(tmp_path, capsys, monkeypatch):
    _crash(monkeypatch)
    monkeypatch.delenv("FGBIAS_DEBUG", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    code, err = _run(["simulate", "--test", "1", "--out", tmp_path / "D"], capsys)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert "internal error: RuntimeError: kaboom" in lines[0] and "report" in lines[0] and "--debug" in lines[0]
    crash = [p for p in tmp_path.iterdir() if p.name.startswith("fgbias-crash-")]
    assert len(crash) == 1 and str(crash[0]) in lines[0]
    assert "Traceback" in crash[0].read_text() and "kaboom" in crash[0].read_text()
    assert not (tmp_path / "D").exists()


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(how, tmp_path, capsys, monkeypatch):
    _crash(monkeypatch)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    argv = ["simulate", "--test", "1", "--out", tmp_path / "D"]
    if how == "flag":
        argv.append("--debug")
        monkeypatch.delenv("FGBIAS_DEBUG", raising=False)
    else:
        monkeypatch.setenv("FGBIAS_DEBUG", "1")
    code, err = _run(argv, capsys)
    assert code == 1 and "Traceback" in err and "kaboom" in err
    assert err.strip().splitlines()[-1].startswith("fgbias: internal error: RuntimeError")
