"""The simulated-response hand-off ``response_sim`` (issue 9) against independent references.

* fixed indices: the response does not depend on the data, so the response averaged over
  simulations equals the response at the data (the GLS variance) to rounding;
* the bug it guards, by a Monte-Carlo ensemble: with the indices on patches, the response at the
  data leans towards the map's own noise, so ``m^T (S + N)^-1 m / n`` under the true ``S`` comes
  out low; the covariance simulated about the known sky is calibrated (chi^2/n consistent with 1)
  and higher than the data's response on the same maps (docs/patches.md section 5);
* bookkeeping: skipped without a reference sky, seeded (same seed, same N), bad input refused.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias.config import ModelConfig, get_case
from fgbias.errors import MapError
from fgbias.likelihood.pixlike import PixelLikelihood
from fgbias.separation import separate
from fgbias.separation.synthetic import synthetic_sky
from fgbias.sky.simulate import simulate


def test_fixed_indices_simulated_response_is_the_response():
    sky = synthetic_sky(4, seed=3)
    model = ModelConfig.model_validate({"synchrotron": {"beta": -3.0}, "dust": {"beta": 1.5}, "nside_beta": 2})
    res = separate(sky.observation, model, n_samples=0, reference_sky=sky.observation.maps * 0.5)
    a = res.covariance("response").dense()
    b = res.covariance("response_sim").dense()
    np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12 * np.abs(a).max())


def test_skipped_without_sky_seeded_and_checked():
    case = get_case("1")
    sky = simulate(case, r=0.1, seed=2012, nside=4)
    model = case.model.model_copy(update={"nside_beta": 2})
    plain = separate(sky.observation, model, n_samples=0)
    assert "response_sim" not in plain.handoff_covariances
    assert "response_sim" in plain.diagnostics["handoffs_skipped"]
    one = separate(sky.observation, model, n_samples=0, reference_sky=sky.total, seed=4)
    two = separate(sky.observation, model, n_samples=0, reference_sky=sky.total, seed=4)
    other = separate(sky.observation, model, n_samples=0, reference_sky=sky.total, seed=5)
    v1 = one.covariance("response_sim").dense()
    np.testing.assert_array_equal(v1, two.covariance("response_sim").dense())
    assert not np.array_equal(v1, other.covariance("response_sim").dense())
    # the map and the data's own hand-offs do not depend on the reference sky
    np.testing.assert_array_equal(one.cmb.mean, plain.cmb.mean)
    np.testing.assert_array_equal(one.covariance("response").dense(), plain.covariance("response").dense())
    with pytest.raises(MapError, match="reference_sky"):
        separate(sky.observation, model, n_samples=0, reference_sky=sky.total[:, :1])
    bad = sky.total.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(MapError, match="reference_sky"):
        separate(sky.observation, model, n_samples=0, reference_sky=bad)


def test_simulated_response_is_calibrated_where_the_data_response_leans_to_the_noise():
    """Test 1 (the matched model) at Nside 8, indices at Nside_beta 2, r = 0.1, 12 realizations.

    Measured (seed 2012, realizations 0-11): chi^2/n 0.985 +- 0.011 with ``response`` and
    0.992 +- 0.011 with ``response_sim`` (one antithetic pair per map); paired difference
    +0.0070 +- 0.0022 (with four independent draws: 0.993, +0.0086 +- 0.0023).  At Nside 16 (20 maps, N from one independent noise realization): 0.985 and 0.999, ML r up 0.43 sigma.
    """
    case = get_case("1")
    model = case.model.model_copy(update={"nside_beta": 2})
    chi2 = []
    for k in range(12):
        sky = simulate(case, r=0.1, seed=2012, nside=8, realization=k)
        res = separate(sky.observation, model, n_samples=0, reference_sky=sky.total)
        row = []
        for name in ("response", "response_sim"):
            like = PixelLikelihood(res.cmb.mean, res.covariance(name), sky.mask)
            row.append(float(np.ravel(like.chi2(r=0.1, tau=0.1))[0]))
        chi2.append(row)
    chi2 = np.array(chi2)
    diff = chi2[:, 1] - chi2[:, 0]
    se_diff = diff.std(ddof=1) / np.sqrt(diff.size)
    se_sim = chi2[:, 1].std(ddof=1) / np.sqrt(diff.size)
    print(f"\nchi2/n response {chi2[:, 0].mean():.4f}, response_sim {chi2[:, 1].mean():.4f} +- {se_sim:.4f}; "
          f"paired difference {diff.mean():+.4f} +- {se_diff:.4f}")
    assert diff.mean() > 2 * se_diff  # the data's response leans towards the map's noise: the bug
    assert abs(chi2[:, 1].mean() - 1.0) < 3 * se_sim  # the simulated one is calibrated


def test_study_separation_task_simulates_about_the_simulators_sky(tmp_path):
    from fgbias.observation import read_observation
    from fgbias.sky.simulate import read_noiseless_sky, write_simulation
    from fgbias.study.stages import separate_task

    case = get_case("1")
    sky = simulate(case, r=0.1, seed=2012, nside=4)
    write_simulation(sky, tmp_path / "s" / "sim")
    obs = read_observation(tmp_path / "s" / "sim")
    np.testing.assert_array_equal(read_noiseless_sky(tmp_path / "s" / "sim", obs.names, obs.nside), sky.total)
    model = case.model.model_copy(update={"nside_beta": 2})
    (tmp_path / "w").mkdir()
    params = {"model": model.model_dump(mode="json"), "sampler": "exact", "samples": 0, "seed": 1}
    separate_task({**params, "reference_sky": True}, {"sim": tmp_path / "s"}, tmp_path / "w")
    assert (tmp_path / "w" / "separation" / "cmb_cov_response_sim.h5").is_file()


def test_antithetic_pairs_are_the_mean_of_plus_and_minus_draws():
    """``response_sim`` draws its noise in pairs ``+n*, -n*`` (the odd part of N(sky + n) cancels):
    one pair equals the mean of the two responses computed by hand from the same draw."""
    from fgbias.separation.exact import UnitData, run_exact
    from fgbias.separation.model import unit_data
    from fgbias.separation.response import response_covariance, simulated_response_covariance

    case = get_case("1")
    sky = simulate(case, r=0.1, seed=2012, nside=4)
    model = case.model.model_copy(update={"nside_beta": 2})
    res = separate(sky.observation, model, n_samples=0)
    import dataclasses

    ref = unit_data(dataclasses.replace(sky.observation, maps=sky.total).select(model.channels), res.geometry)[0]
    pair = simulated_response_covariance(res.model, res.unit_data, res.posterior, ref, np.random.default_rng(7), 2,
                                         antithetic=True)
    w = np.swapaxes(res.unit_data.wT, 1, 2)
    n = np.random.default_rng(7).standard_normal(ref.shape) / np.sqrt(w)
    by_hand = []
    for sign in (1.0, -1.0):
        d = UnitData.build(ref + sign * n, w)
        by_hand.append(response_covariance(res.model, d, run_exact(res.model, d, res.posterior.settings))[1])
    # batched vs one by one: rounding relative to the matrix's scale, 1e-12 of it also where entries
    # cancel (measured 1e-13 of it; the former 1e-14 left a 4x margin on one BLAS)
    np.testing.assert_allclose(pair, 0.5 * (by_hand[0] + by_hand[1]), rtol=1e-12, atol=1e-12 * np.abs(pair).max())
    # the two halves differ (the odd part is not zero), so the pair is not one draw twice
    assert not np.allclose(by_hand[0], by_hand[1])
    with pytest.raises(ValueError, match="even"):
        simulated_response_covariance(res.model, res.unit_data, res.posterior, ref, np.random.default_rng(7), 3,
                                      antithetic=True)


def test_sim_draws_is_checked_first_and_recorded():
    from fgbias.errors import ConfigError
    from fgbias.separation.handoff import SIM_DRAWS, check_sim_draws

    case = get_case("1")
    sky = simulate(case, r=0.1, seed=2012, nside=4)
    model = case.model.model_copy(update={"nside_beta": 2})
    for bad in (0, 1, 3, 2.5, "4", None):
        with pytest.raises(ConfigError, match="sim_draws"):
            check_sim_draws(bad)
    with pytest.raises(ConfigError, match="sim_draws"):
        separate(sky.observation, model, n_samples=0, reference_sky=sky.total, sim_draws=5)
    res = separate(sky.observation, model, n_samples=0, reference_sky=sky.total, sim_draws=4)
    assert res.settings["sim_draws"] == 4 and SIM_DRAWS == 2
    assert separate(sky.observation, model, n_samples=0).settings["sim_draws"] is None


def test_auto_is_response_sim_on_patches_and_response_per_pixel():
    from fgbias.errors import ConfigError
    from fgbias.separation.handoff import AUTO, DEFAULT_HANDOFF, HANDOFFS, resolve_handoff
    from fgbias.study.paper import StudyConfig, build_tasks, cell_handoffs

    assert DEFAULT_HANDOFF == AUTO
    assert resolve_handoff(AUTO, True, HANDOFFS) == "response_sim"
    assert resolve_handoff(AUTO, True, {"response", "marginal"}) == "response"  # no simulated one: what there is
    assert resolve_handoff(AUTO, False, HANDOFFS) == "response"
    assert resolve_handoff("marginal", True, HANDOFFS) == "marginal"
    with pytest.raises(ConfigError, match="auto"):
        resolve_handoff("bogus", True, HANDOFFS)
    # the study: only the cells with indices on patches simulate about the sky (the others' keys
    # are those of a study that never asked for response_sim)
    cfg = StudyConfig(cases=("2", "F4"), realizations=1)
    assert cell_handoffs(cfg, get_case("F4")) == {"auto": "response_sim"}
    assert cell_handoffs(cfg, get_case("2")) == {"auto": "response"}
    _, cells = build_tasks(cfg)
    for cell in cells:
        patched = cell.case == "F4"
        # the separation of the cell's sky, or the one it is translated from (fgbias.separation.shift)
        sep = cell.separate if cell.separate.stage == "separate" else next(
            c.separate for c in cells if c.case == cell.case and c.separate.stage == "separate")
        assert sep.params.get("reference_sky", False) is patched
        assert cell.like_r.params["noise"] == ("response_sim" if patched else "response")
        if cell.like_tau is not None:  # the table's input r (tau_at "table")
            assert cell.like_tau.params["noise"] == cell.like_r.params["noise"]
    plain = StudyConfig(cases=("2", "F4"), realizations=1, noise=("response",))
    assert all("reference_sky" not in c.separate.params for c in build_tasks(plain)[1] if c.separate.stage == "separate")
