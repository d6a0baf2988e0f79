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
    0.993 +- 0.011 with ``response_sim``; paired difference +0.0086 +- 0.0023 (10 of 12 maps
    higher).  At Nside 16 (20 maps, N from one independent noise realization): 0.985 and 0.999, ML r up 0.43 sigma.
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
