"""``fgbias simulate``: the folder it writes, read back with astropy/healpy, and bad input.

The folder of ``fgbias simulate --test 1 --r 0.1 --seed 3`` (conftest ``sim_dir``, Nside 16) is
read with the generic readers only, so these tests check what a user of the files sees.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits

import fgbias
from fgbias.cli import main
from fgbias.config import case_from_dict, get_case, load_toml
from fgbias.observation import read_observation

PLANCK = ["P030", "P044", "P070", "P100", "P143", "P217", "P353"]


def run_cli(argv: list) -> int:
    """The fgbias command in-process (its output goes to capsys); returns the exit status."""
    return main([str(a) for a in argv])


def _read(path: Path) -> np.ndarray:
    return np.asarray(hp.read_map(str(path), field=(0, 1), dtype=np.float64))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- the folder


def test_layout_and_headers(sim_dir: Path) -> None:
    names = set(_files(sim_dir))
    expected = {f"maps/{c}.fits" for c in PLANCK}
    expected |= {f"truth/{c}/{k}.fits" for c in PLANCK for k in ("cmb", "synchrotron", "dust", "total")}
    expected |= {"truth/cmb.fits", "mask.fits", "noise.json", "config.resolved.toml", "provenance.json"}
    # the true spectral indices (test 1: power-law synchrotron and dust) and fgbias's marker
    expected |= {"truth/beta_synchrotron.fits", "truth/beta_dust.fits", ".fgbias-output"}
    assert names == expected
    for c in PLANCK:
        for rel in (f"maps/{c}.fits", f"truth/{c}/total.fits", f"truth/{c}/dust.fits"):
            with fits.open(sim_dir / rel) as hdul:
                h = hdul[1].header
                assert h["FREQ"] == float(c[1:]), rel
                assert h["BUNIT"] == h["TUNIT1"] == h["TUNIT2"] == "uK_CMB", rel
                assert (h["ORDERING"], h["POLCCONV"], h["NSIDE"]) == ("RING", "COSMO", 16), rel
    with fits.open(sim_dir / "mask.fits") as hdul:
        assert hdul[1].header["TUNIT1"] == "dimensionless"
        assert hdul[1].header["FSKY"] == pytest.approx(0.74, abs=0.01)


def test_noise_from_files(sim_dir: Path, ref) -> None:
    table = json.loads((sim_dir / "noise.json").read_text())
    assert table["unit"] == "uK_CMB"
    ratios = {}
    for c in PLANCK:
        noise = _read(sim_dir / "maps" / f"{c}.fits") - _read(sim_dir / "truth" / c / "total.fits")
        want = ref.bluebook_sigma(c, 16)
        # 6144 samples: 0.9% standard error on the std, 3% is 3.3 sigma
        ratios[c] = noise.std() / want
        assert ratios[c] == pytest.approx(1.0, abs=0.03), c
        entry = table["channels"][c]
        assert entry["sigma_uK_CMB"] == pytest.approx(want, rel=1e-10)
        assert entry["sigma_uK_RJ"] == pytest.approx(want * ref.cmb_to_rj(float(c[1:])), rel=1e-10)
        assert entry["uniform"] is True and entry["freq_ghz"] == float(c[1:])
    print("noise std / Bluebook sigma (seed 3, Nside 16):", {k: round(v, 4) for k, v in ratios.items()})


def test_truth_is_consistent(sim_dir: Path) -> None:
    cmb = _read(sim_dir / "truth" / "cmb.fits")
    for c in PLANCK:
        d = sim_dir / "truth" / c
        np.testing.assert_array_equal(_read(d / "cmb.fits"), cmb)  # uK_CMB: the same at every channel
        parts = cmb + _read(d / "synchrotron.fits") + _read(d / "dust.fits")
        np.testing.assert_allclose(_read(d / "total.fits"), parts, rtol=0, atol=1e-10 * np.abs(parts).max())
    mask = hp.read_map(str(sim_dir / "mask.fits"), dtype=np.float64)
    assert set(np.unique(mask)) == {0.0, 1.0} and mask.mean() == pytest.approx(0.74, abs=0.01)


def test_read_observation(sim_dir: Path, ref) -> None:
    obs = read_observation(sim_dir)
    assert obs.names == PLANCK and obs.nside == 16
    for i, c in enumerate(PLANCK):
        np.testing.assert_array_equal(obs.maps[i], _read(sim_dir / "maps" / f"{c}.fits"))
        np.testing.assert_allclose(obs.sigma[i], ref.bluebook_sigma(c, 16), rtol=1e-10)
    # downgraded to Nside 8 on reading: white noise averaged over 4 pixels has sigma / 2, and the
    # downgraded noise maps measure it (3072 samples: 1.3% standard error, 5% is 3.9 sigma)
    obs8 = read_observation(sim_dir, nside=8)
    assert obs8.nside == 8
    np.testing.assert_allclose(obs8.sigma, obs.sigma[:, :, :768] / 2, rtol=1e-12)
    for i, c in enumerate(PLANCK):
        noise = _read(sim_dir / "maps" / f"{c}.fits") - _read(sim_dir / "truth" / c / "total.fits")
        assert np.asarray(hp.ud_grade(noise, 8)).std() / obs8.sigma[i, 0, 0] == pytest.approx(1.0, abs=0.05), c


def test_resolved_config_and_provenance(sim_dir: Path) -> None:
    data = load_toml(sim_dir / "config.resolved.toml")
    assert data.pop("run") == {"r": 0.1, "seed": 3, "realization": 0}
    assert case_from_dict(data) == get_case("1")
    prov = json.loads((sim_dir / "provenance.json").read_text())
    assert prov["version"] == fgbias.__version__
    assert prov["seeds"]["seed"] == 3 and prov["seeds"]["realization"] == 0
    assert prov["case"] == "1" and prov["r"] == 0.1 and prov["nside"] == 16
    assert "git_commit" in prov and "command_line" in prov
    # the CMB's truth, the lensing amplitude included (issue 21; also in [simulation.cmb])
    assert prov["cmb"] == {"enabled": True, "r": 0.1, "tau": 0.1, "a_lens": 1.0}
    assert data["simulation"]["cmb"]["a_lens"] == 1.0


# --------------------------------------------------------------------------- reproducibility


def test_same_seed_same_bytes(sim_dir: Path, sim_args, tmp_path: Path) -> None:
    # a second run in a separate process: the bytes of every map and table must be identical
    out = tmp_path / "again"
    args = ["simulate", *sim_args, "--out", str(out)]
    proc = subprocess.run([sys.executable, "-m", "fgbias.cli", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    first, second = _files(sim_dir), _files(out)
    assert set(first) == set(second)
    for name in first:
        if name != "provenance.json":  # holds the time, the folder and the command line
            assert first[name] == second[name], name
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["command_line"][1:] == args


def test_different_seeds_differ(sim_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed4"
    assert run_cli(["simulate", "--test", "1", "--r", "0.1", "--seed", "4", "--out", out]) == 0
    for c in PLANCK:
        assert not np.array_equal(_read(out / "maps" / f"{c}.fits"), _read(sim_dir / "maps" / f"{c}.fits"))
        # the foregrounds come from the real templates: the same in both
        assert (out / "truth" / c / "dust.fits").read_bytes() == (sim_dir / "truth" / c / "dust.fits").read_bytes()
    assert not np.array_equal(_read(out / "truth" / "cmb.fits"), _read(sim_dir / "truth" / "cmb.fits"))


@pytest.mark.parametrize("cid", ["A", "F3"])
def test_cmb_and_noise_shared_across_cases(sim_dir: Path, tmp_path: Path, cid: str) -> None:
    out = tmp_path / cid
    assert run_cli(["simulate", "--test", cid, "--r", "0.1", "--seed", "3", "--out", out]) == 0
    assert (out / "truth" / "cmb.fits").read_bytes() == (sim_dir / "truth" / "cmb.fits").read_bytes()
    for c in PLANCK:
        n1 = _read(sim_dir / "maps" / f"{c}.fits") - _read(sim_dir / "truth" / c / "total.fits")
        n2 = _read(out / "maps" / f"{c}.fits") - _read(out / "truth" / c / "total.fits")
        # the same noise draws; sums of different foregrounds round differently at ~1e-13 uK
        np.testing.assert_allclose(n2, n1, rtol=0, atol=1e-9)
    if cid == "F3":
        assert {p.name for p in (out / "maps").iterdir()} == {f"{c}.fits" for c in PLANCK} | {"WMAP_K.fits", "CBASS.fits"}
        table = json.loads((out / "noise.json").read_text())["channels"]
        assert table["WMAP_K"]["sigma_uK_CMB"] == pytest.approx(1.4, rel=1e-10)  # the level
        # C-BASS: 4400 uK_RJ arcmin over a 219.9' pixel, 20.0 uK_RJ (instruments.toml)
        pix = np.degrees(np.sqrt(4 * np.pi / 3072)) * 60
        assert table["CBASS"]["sigma_uK_RJ"] == pytest.approx(4400.0 / pix, rel=1e-10)
        for name in ("WMAP_K", "CBASS"):
            noise = _read(out / "maps" / f"{name}.fits") - _read(out / "truth" / name / "total.fits")
            assert noise.std() / table[name]["sigma_uK_CMB"] == pytest.approx(1.0, abs=0.03), name


def test_nside_option(tmp_path: Path) -> None:
    out = tmp_path / "n8"
    assert run_cli(["simulate", "--test", "2", "--seed", "1", "--nside", "8", "--out", out]) == 0
    assert hp.get_nside(_read(out / "maps" / "P100.fits")[0]) == 8
    data = load_toml(out / "config.resolved.toml")
    data.pop("run")
    assert data["simulation"]["nside"] == 8 and case_from_dict(data).simulation.synchrotron.beta == "model4"


# --------------------------------------------------------------------------- bad input


def _write_fits_columns(path: Path, n: int, unit: str | None, nan_at: int | None = None) -> None:
    """A two-column (Q, U) table written with astropy, of any length (HEALPix or not)."""
    q = np.ones(n)
    if nan_at is not None:
        q[nan_at] = np.nan
    cols = [fits.Column(name=name, format="D", array=arr, unit=unit) for name, arr in (("Q", q), ("U", np.ones(n)))]
    hdu = fits.BinTableHDU.from_columns(cols)
    if hp.isnpixok(n):
        hdu.header.update({"PIXTYPE": "HEALPIX", "ORDERING": "RING", "NSIDE": hp.npix2nside(n)})
    hdu.writeto(path)


def _case_file(tmp: Path, body: str) -> Path:
    path = tmp / "case.toml"
    path.write_text('id = "user"\nname = "user case"\n' + body)
    return path


def _bad_inputs(tmp: Path) -> dict[str, tuple[list[str], list[str]]]:
    """name -> (command-line arguments after 'simulate', words the error line must contain)."""
    out: dict[str, tuple[list[str], list[str]]] = {}
    malformed = tmp / "malformed.toml"
    malformed.write_text("id = \"x\"\nname = [\n")
    out["malformed_toml"] = (["--test", str(malformed)], ["malformed TOML", "malformed.toml"])
    unknown = tmp / "unknown.toml"
    unknown.write_text('id = "x"\nname = "x"\n[simulation.dust]\nbetta = 1.5\n')
    out["unknown_key"] = (["--test", str(unknown)], ["unknown key 'simulation.dust.betta'"])
    out["unknown_test"] = (["--test", "Z9"], ["unknown test id 'Z9'"])
    out["nside_12"] = (["--test", "1", "--nside", "12"], ["nside", "power of two", "12"])
    out["nside_128"] = (["--test", "1", "--nside", "128"], ["nside", "128"])
    sub = tmp / "inputs"
    sub.mkdir()
    _write_fits_columns(sub / "short.fits", 1000, "uK_RJ")
    _write_fits_columns(sub / "nan.fits", 12 * 16**2, "uK_RJ", nan_at=5)
    _write_fits_columns(sub / "nounit.fits", 12 * 16**2, None)
    cases = {
        "template_length": (f'[simulation.synchrotron]\ntemplate_fits = "{sub / "short.fits"}"\n', ["1000 pixels", "short.fits"]),
        "template_nan": (f'[simulation.synchrotron]\ntemplate_fits = "{sub / "nan.fits"}"\n', ["non-finite", "nan.fits", "(0, 5)"]),
        "template_no_unit": (f'[simulation.dust]\ntemplate_fits = "{sub / "nounit.fits"}"\n', ["missing unit", "nounit.fits"]),
        "mask_length": (f'[simulation.mask]\nkind = "fits"\npath = "{sub / "short.fits"}"\n', ["mask", "1000 pixels"]),
    }
    inst = sub / "instrument.toml"
    inst.write_text('channels = [{name = "X100", freq_ghz = 100.0, depth_uk_arcmin = -5.0}]\n')
    cases["negative_noise"] = (f'[simulation]\ninstrument = ["{inst}"]\n', ["X100", "negative", "-5.0"])
    for name, (body, words) in cases.items():
        folder = tmp / name
        folder.mkdir()
        out[name] = (["--test", str(_case_file(folder, body))], words)
    return out


BAD = ["malformed_toml", "unknown_key", "unknown_test", "nside_12", "nside_128", "template_length", "template_nan",
       "template_no_unit", "mask_length", "negative_noise"]


@pytest.mark.parametrize("name", BAD)
def test_bad_input(name: str, tmp_path: Path, capsys) -> None:
    args, words = _bad_inputs(tmp_path)[name]
    parent = tmp_path / "outputs"
    parent.mkdir()
    status = run_cli(["simulate", *args, "--out", parent / "DIR"])
    captured = capsys.readouterr()
    assert status == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fgbias: error: "), captured.err
    assert "Traceback" not in captured.err
    for w in words:
        assert w in lines[0], lines[0]
    # nothing left in or beside DIR: no DIR, no hidden temporary in its parent
    assert list(parent.iterdir()) == []


def test_bad_input_in_a_real_process(tmp_path: Path) -> None:
    # the same contract through the installed entry module, in its own process
    bad = tmp_path / "bad.toml"
    bad.write_text("x = [\n")
    proc = subprocess.run([sys.executable, "-m", "fgbias.cli", "simulate", "--test", str(bad), "--out",
                           str(tmp_path / "DIR")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "malformed TOML" in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_existing_output_folder(tmp_path: Path, capsys) -> None:
    out = tmp_path / "DIR"
    out.mkdir()
    (out / "keep.txt").write_text("old content")
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    assert run_cli(["simulate", "--test", "1", "--nside", "4", "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists" in err and str(out) in err
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR"]
    # --overwrite does not replace a folder that fgbias did not write
    assert run_cli(["simulate", "--test", "1", "--nside", "4", "--out", out, "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fgbias did not write" in err
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()} == before
    # a folder fgbias wrote is replaced whole
    mine = tmp_path / "MINE"
    assert run_cli(["simulate", "--test", "1", "--nside", "4", "--out", mine]) == 0
    (mine / "keep.txt").write_text("added by hand")
    assert run_cli(["simulate", "--test", "1", "--nside", "4", "--out", mine, "--overwrite"]) == 0
    assert not (mine / "keep.txt").exists() and (mine / "maps" / "P030.fits").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR", "MINE"]


def test_failure_while_writing_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    from fgbias.sky import simulate as sim_module

    sky = sim_module.simulate(get_case("1"), 0.0, 0, nside=4)
    calls = {"n": 0}
    real = sim_module.write_map

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(sim_module, "write_map", failing)
    with pytest.raises(OSError, match="disk full"):
        sim_module.write_simulation(sky, tmp_path / "DIR")
    assert list(tmp_path.iterdir()) == []


def test_resolved_config_names_every_default(sim_dir: Path) -> None:
    # every simulation key of the schema is written out (nothing left to an implicit default)
    text = (sim_dir / "config.resolved.toml").read_text()
    sim = tomllib.loads(text)["simulation"]
    for key in ("nside", "instrument", "noise", "cmb", "templates", "synchrotron", "dust", "freefree",
                "spinning_dust", "mask"):
        assert key in sim, key
    assert sim["dust"]["pol_fraction"] == 0.04 and sim["mask"]["fsky"] == 0.74
