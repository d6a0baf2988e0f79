"""Products on disk: write_separation and the ``separate`` command function."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from astropy.io import fits

from fgbias.config import ModelConfig, get_case
from fgbias.errors import FgbiasError
from fgbias.io import read_map
from fgbias.products import read_cmb_mean, read_covariance
from fgbias.separation import separate, write_separation
from fgbias.separation.cli import separate_cmd
from fgbias.separation.synthetic import synthetic_sky


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory):
    from fgbias.sky.simulate import simulate, write_simulation

    out = tmp_path_factory.mktemp("sep") / "simF"
    write_simulation(simulate(get_case("F"), r=0.0, seed=2, nside=4), out)
    return out


@pytest.mark.parametrize("model", [ModelConfig(), ModelConfig(qu_common=True), ModelConfig(nside_beta=2)],
                         ids=["diagonal", "pixel2x2", "patch"])
@pytest.mark.parametrize("sampler", ["exact", "gibbs"])
def test_write_and_read_back(tmp_path, model, sampler):
    obs = synthetic_sky(4, seed=61).observation
    res = separate(obs, model, sampler=sampler, n_samples=30, n_chains=2, seed=1)
    write_separation(res, tmp_path, extra_json={"note": "test"})
    np.testing.assert_array_equal(read_cmb_mean(tmp_path / "cmb_mean.fits"), res.cmb.mean)
    cov = read_covariance(tmp_path / "cmb_cov.h5")
    assert cov.kind == res.cmb.covariance.kind
    np.testing.assert_array_equal(cov.variance, res.cmb.covariance.variance)
    np.testing.assert_allclose(cov.dense(np.arange(8)), res.cmb.covariance.dense(np.arange(8)))
    mask = read_map(tmp_path / "mask.fits", fields=(0,))
    assert mask.unit == "dimensionless" and np.all(mask.maps == 1)  # no mask in the data: all kept
    for name, unit in res.param_units.items():
        for kind in ("mean", "std"):
            hdr = fits.getheader(tmp_path / f"beta_{name}_{kind}.fits", 1)
            assert hdr["BUNIT"] == unit and hdr["ORDERING"] == "RING"
        got = read_map(tmp_path / f"beta_{name}_mean.fits", fields=(0,)).maps[0]
        np.testing.assert_array_equal(got, res.beta_mean[name])
    chi2 = read_map(tmp_path / "chi2.fits", fields=tuple(range(len(res.unit_fields))))
    np.testing.assert_array_equal(chi2.maps, res.unit_maps(res.chi2))
    with h5py.File(tmp_path / "chain.h5") as h5:
        assert h5["cmb"].attrs["unit"] == "uK_CMB"
        assert h5["cmb"].shape == (res.samples.n_chains, 30, 2, obs.npix)
        for name, unit in res.param_units.items():
            assert h5["beta"][name].attrs["unit"] == unit
        assert ("rhat" in h5) == (sampler == "gibbs") and ("ess" in h5) == (sampler == "gibbs")
    summary = json.loads((tmp_path / "separation.json").read_text())
    assert summary["sampler"] == sampler and summary["note"] == "test"
    assert summary["chi2"]["n_data_per_unit"] == res.n_data_per_unit
    assert "grid" in summary and "timings_s" in summary and summary["model"]["components"]


def test_dust_temperature_map_unit(tmp_path):
    obs = synthetic_sky(1, seed=62).observation
    m = ModelConfig(dust={"sed": "mbb", "beta": 1.5, "temperature_k": {"mean": 20.0, "sigma": 3.0}})
    write_separation(separate(obs, m, n_samples=5), tmp_path)
    assert fits.getheader(tmp_path / "beta_dust_temperature_k_Q_mean.fits", 1)["BUNIT"] == "K"


def test_separate_command(sim_folder, tmp_path, capsys):
    out = tmp_path / "sepF"
    separate_cmd(sim_folder, out, samples=10)
    summary = json.loads((out / "separation.json").read_text())
    # issue 9: the line names the amplitude prior, the units at a prior bound and the grid check,
    # with the values of separation.json
    line = capsys.readouterr().out
    dg = summary["diagnostics"]
    assert "flat amplitude prior" in line and summary["model"]["amplitude_prior"]["name"] == "flat"
    assert f"{dg['units_near_bound']} units at a prior bound" in line
    assert f"grid check max {dg['grid_check_max']:.1e} ({dg['grid_check_units_above_tol']} units above" in line
    assert set(dg["units_near_bound_by_parameter"]) == {"synchrotron_beta_Q", "synchrotron_beta_U", "dust_beta_Q", "dust_beta_U"}
    # the model comes from the simulation's config.resolved.toml: test F's prior
    assert summary["resolved_model"]["synchrotron"]["beta"]["mean"] == -2.5
    assert summary["model_from"].endswith("config.resolved.toml")
    assert summary["provenance"]["package"] == "fgbias"
    # the likelihood's mask is the simulation's
    np.testing.assert_array_equal(read_map(out / "mask.fits", fields=(0,)).maps[0],
                                  read_map(sim_folder / "mask.fits", fields=(0,)).maps[0])
    # an existing output folder is refused, and nothing is overwritten
    with pytest.raises(FgbiasError, match="exists"):
        separate_cmd(sim_folder, out, samples=10)
    # --case and the geometry overrides
    out2 = tmp_path / "sep1"
    separate_cmd(sim_folder, out2, case="1", nside_beta=2, qu_common=True, samples=0, sampler="exact")
    s2 = json.loads((out2 / "separation.json").read_text())
    assert s2["resolved_model"]["synchrotron"]["beta"]["mean"] == -3.0
    assert s2["model"]["amplitude_prior"] == {**s2["model"]["amplitude_prior"], "name": "jeffreys", "requested": "auto"}
    out3 = tmp_path / "sep1flat"
    separate_cmd(sim_folder, out3, case="1", nside_beta=2, amplitude_prior="flat", samples=0)
    assert json.loads((out3 / "separation.json").read_text())["model"]["amplitude_prior"]["name"] == "flat"
    assert s2["geometry"] == {**s2["geometry"], "nside_beta": 2, "qu_common": True, "covariance_kind": "patch"}
    with pytest.raises(FgbiasError, match="nside_beta 8"):
        separate_cmd(sim_folder, tmp_path / "x", nside_beta=8)
    assert not (tmp_path / "x").exists()
