"""The hand-off from the command line: files written, --noise chosen, refused, or defaulted."""

from __future__ import annotations

import json

import h5py
import pytest

from fgbias.cli import main
from fgbias.separation.handoff import DEFAULT_HANDOFF, HANDOFFS, SIM_DRAWS


@pytest.fixture(scope="module")
def sepdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("handoff")
    assert main(["simulate", "--test", "1", "--nside", "4", "--r", "0.1", "--seed", "3", "--out", str(root / "sim")]) == 0
    assert main(["separate", str(root / "sim"), "--out", str(root / "sep"), "--samples", "0"]) == 0
    return root / "sep"


def test_separation_writes_every_handoff(sepdir):
    summary = json.loads((sepdir / "separation.json").read_text())
    skipped = set(summary["diagnostics"].get("handoffs_skipped", []))
    assert skipped == {n for n, h in HANDOFFS.items() if h.needs_reference_sky}  # no reference sky given
    assert set(summary["handoffs"]) == set(HANDOFFS) - skipped
    for name, entry in summary["handoffs"].items():
        with h5py.File(sepdir / entry["file"]) as h5:
            assert h5.attrs["handoff"] == name and h5.attrs["unit"] == "uK_CMB^2"


def test_likelihood_uses_the_default_and_each_named_handoff(sepdir, tmp_path, capsys):
    # per pixel the default (auto) is response
    assert DEFAULT_HANDOFF == "auto"
    sig = {}
    for noise in (None, "auto", "response", "marginal"):
        out = tmp_path / f"like_{noise}"
        args = ["likelihood", str(sepdir), "--out", str(out)] + ([] if noise is None else ["--noise", noise])
        assert main(args) == 0
        s = json.loads((out / "r_summary.json").read_text())
        assert s["noise"] == (noise if noise not in (None, "auto") else "response") and "noise_note" not in s
        assert s["noise_requested"] == (noise or DEFAULT_HANDOFF)
        sig[noise] = s["sigma"]
    assert sig[None] == sig["auto"] == sig["response"] != sig["marginal"]


def test_unknown_or_missing_handoff_is_one_line(sepdir, tmp_path, capsys):
    assert main(["likelihood", str(sepdir), "--out", str(tmp_path / "x"), "--noise", "bogus"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bogus" in err[0] and "response" in err[0]
    assert not (tmp_path / "x").exists()


def test_folder_with_only_the_posterior_covariance(sepdir, tmp_path, capsys):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(sepdir, other)
    (other / "cmb_cov_response.h5").unlink()
    # asked for explicitly: refused
    assert main(["likelihood", str(other), "--out", str(tmp_path / "a"), "--noise", "response"]) == 2
    assert "cmb_cov_response.h5" in capsys.readouterr().err
    # by default: the folder's own covariance, and a note that says so
    assert main(["likelihood", str(other), "--out", str(tmp_path / "b")]) == 0
    s = json.loads((tmp_path / "b" / "r_summary.json").read_text())
    assert s["noise"] == "marginal" and "cmb_cov.h5" in s["noise_note"]
    assert "note:" in capsys.readouterr().err


def test_reference_sky_from_the_command_line(sepdir, tmp_path, capsys):
    sim = sepdir.parent / "sim"
    out = tmp_path / "sep_sim"
    assert main(["separate", str(sim), "--out", str(out), "--samples", "0", "--nside-beta", "2", "--reference-sky"]) == 0
    summary = json.loads((out / "separation.json").read_text())
    assert set(summary["handoffs"]) == set(HANDOFFS)
    assert summary["settings"]["sim_draws"] == SIM_DRAWS
    like = tmp_path / "like_sim"
    assert main(["likelihood", str(out), "--out", str(like), "--noise", "response_sim"]) == 0
    explicit = json.loads((like / "r_summary.json").read_text())
    assert explicit["noise"] == "response_sim"
    # on patches with the simulated hand-off present, auto (the default) is response_sim
    assert main(["likelihood", str(out), "--out", str(tmp_path / "like_auto")]) == 0
    auto = json.loads((tmp_path / "like_auto" / "r_summary.json").read_text())
    assert auto["noise"] == "response_sim" and auto["noise_requested"] == "auto" and auto["sigma"] == explicit["sigma"]
    # a bad number of draws: one line, exit 2, nothing written
    capsys.readouterr()
    assert main(["separate", str(sim), "--out", str(tmp_path / "z"), "--nside-beta", "2", "--reference-sky",
                 "--sim-draws", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sim_draws" in err[0] and not (tmp_path / "z").exists()
    # without it the hand-off is absent, and asking for it says how to get it, in one line
    capsys.readouterr()
    assert main(["likelihood", str(sepdir), "--out", str(tmp_path / "x"), "--noise", "response_sim"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reference_sky" in err[0] and not (tmp_path / "x").exists()
    # data without a noiseless sky are refused, in one line, before any computation
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(sim, bare)
    shutil.rmtree(bare / "truth")
    capsys.readouterr()
    assert main(["separate", str(bare), "--out", str(tmp_path / "y"), "--reference-sky"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "noiseless sky" in err[0] and not (tmp_path / "y").exists()
