"""Bad input to the separation: a FgbiasError with one line naming the offending value."""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import ModelConfig, Prior, SynchrotronModel, case_from_dict, get_case
from fgbias.errors import FgbiasError
from fgbias.separation import separate
from fgbias.separation.cli import resolve_model, validate_model
from fgbias.separation.synthetic import synthetic_sky


@pytest.fixture()
def obs():
    return synthetic_sky(1, seed=41).observation


def _raises(fn, *needles):
    with pytest.raises(FgbiasError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for needle in needles:
        assert needle in msg, (needle, msg)
    return msg


def test_channel_count_differs_from_maps(obs):
    from fgbias.observation import Observation

    _raises(lambda: Observation(channels=obs.channels[:3], maps=obs.maps, sigma=obs.sigma), "3 channels", "(7, 2, 12)")
    # an Observation changed after construction is checked again by separate()
    object.__setattr__(obs, "channels", obs.channels[:5])
    _raises(lambda: separate(obs, ModelConfig()), "5 channels", "(7, 2, 12)")


def test_model_channel_not_in_data(obs):
    _raises(lambda: separate(obs, ModelConfig(channels=["P030", "P999"])), "'P999'")


def test_fewer_channels_than_components(obs):
    _raises(lambda: separate(obs, ModelConfig(channels=["P030", "P044"])), "3 amplitude components", "only 2 channels")


def test_prior_sigma_not_positive(obs):
    # through the configuration (TOML -> dict): pydantic's check, as a one-line ConfigError
    data = get_case("1").model_dump()
    data["model"]["synchrotron"]["beta"] = {"mean": -3.0, "sigma": 0.0}
    _raises(lambda: case_from_dict(data, "case.toml"), "sigma", "0")
    _raises(lambda: validate_model({"dust": {"beta": {"mean": 1.5, "sigma": -0.5}}}, "model"), "sigma", "-0.5")
    # a Prior built without validation is caught by separate() itself
    bad = ModelConfig.model_construct(synchrotron=SynchrotronModel.model_construct(
        sed="power_law", nu0_ghz=30.0, beta=Prior.model_construct(mean=-3.0, sigma=0.0, bounds=None), curvature=0.0),
        dust=ModelConfig().dust, freefree=None, spinning_dust=None, channels=None, qu_common=False, nside_beta=None)
    _raises(lambda: separate(obs, bad), "synchrotron_beta", "positive sigma", "got 0.0")


def test_bounds_exclude_prior_mean(obs):
    _raises(lambda: validate_model({"synchrotron": {"beta": {"mean": -3.0, "sigma": 0.3, "bounds": [-2.5, -1.0]}}}, "model"),
            "exclude the prior mean", "-3.0")
    bad = ModelConfig.model_construct(synchrotron=SynchrotronModel.model_construct(
        sed="power_law", nu0_ghz=30.0, beta=Prior.model_construct(mean=-3.0, sigma=0.3, bounds=(-2.5, -1.0)), curvature=0.0),
        dust=ModelConfig().dust, freefree=None, spinning_dust=None, channels=None, qu_common=False, nside_beta=None)
    _raises(lambda: separate(obs, bad), "bounds [-2.5, -1.0]", "synchrotron_beta", "exclude the prior mean -3.0")


def test_nside_beta_above_map_nside(obs):
    _raises(lambda: separate(obs, ModelConfig(nside_beta=2)), "nside_beta 2", "map Nside 1")
    # not a power of two: refused by the configuration
    _raises(lambda: resolve_model(obs, "1", 3, None), "nside_beta", "3")


def test_non_finite_data(obs):
    from fgbias.observation import Observation

    maps = obs.maps.copy()
    maps[2, 1, 7] = np.nan
    _raises(lambda: Observation(channels=obs.channels, maps=maps, sigma=obs.sigma), "non-finite")
    obs.maps[2, 1, 7] = np.inf  # changed after construction
    _raises(lambda: separate(obs, ModelConfig()), "non-finite", "P070", "U", "pixel 7")


def test_bad_sampler_arguments(obs):
    _raises(lambda: separate(obs, ModelConfig(), sampler="metropolis"), "'metropolis'")
    _raises(lambda: separate(obs, ModelConfig(), n_samples=-1), "-1")
    _raises(lambda: separate(obs, ModelConfig(), sampler="gibbs", n_chains=0), "chains", "0")
    _raises(lambda: separate(obs, ModelConfig(), sampler="gibbs", burn_in=-5), "burn-in", "-5")


def test_exact_needs_at_most_three_parameters(obs):
    m = ModelConfig(synchrotron={"sed": "curved_power_law", "beta": {"mean": -3.0, "sigma": 0.3},
                                 "curvature": {"mean": 0.0, "sigma": 0.1}},
                    dust={"sed": "mbb", "beta": {"mean": 1.5, "sigma": 0.5}, "temperature_k": {"mean": 19.0, "sigma": 3.0}})
    _raises(lambda: separate(obs, m), "at most 3", "4", "gibbs")


def test_not_identifiable(obs):
    # synchrotron and dust power laws whose priors overlap: the posterior would be improper
    m = ModelConfig(synchrotron={"beta": {"mean": -1.0, "sigma": 0.5}}, dust={"beta": {"mean": 0.0, "sigma": 0.5}})
    _raises(lambda: separate(obs, m), "not identifiable", "synchrotron_beta", "dust_beta")
    # a fixed free-free power law inside the synchrotron prior
    m = ModelConfig(freefree={"beta": -2.14}, synchrotron={"beta": {"mean": -2.5, "sigma": 0.3}})
    _raises(lambda: separate(obs, m), "not identifiable", "-2.14")


def test_temperature_support_must_stay_positive(obs):
    m = ModelConfig(dust={"sed": "mbb", "beta": 1.5, "temperature_k": {"mean": 10.0, "sigma": 3.0}})
    _raises(lambda: separate(obs, m), "dust_temperature_k", "-5")
