"""The simulated observation (fgbias.sky.simulate): noise levels, shared random streams, sums.

Noise reference: the Planck Bluebook (ESA-SCI(2005)1) Table 1.1 polarization Delta T / T per
FWHM-side pixel (14 months), scaled to a HEALPix pixel in conftest (``ref.bluebook_sigma``),
independently of fgbias.instrument: sigma = (Delta T / T) T_CMB FWHM / sqrt(4 pi / N_pix).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgbias.config import get_case
from fgbias.sky.simulate import simulate

NSIDE = 16
NPIX = 12 * NSIDE**2
def expected_sigma(name: str, ref) -> float:
    if name in ref.bluebook:
        return ref.bluebook_sigma(name, NSIDE)
    if name == "WMAP_K":
        return 1.4  # uK_CMB per Nside-16 pixel, the level for the 7-year K band
    if name == "CBASS":
        # 0.1 mK_RJ per 44' beam = 4400 uK_RJ arcmin (instruments.toml), per 219.9' pixel, to K_CMB
        pixel_arcmin = math.degrees(math.sqrt(4 * math.pi / NPIX)) * 60
        return 4400.0 / pixel_arcmin / ref.cmb_to_rj(5.0)
    raise KeyError(name)


@pytest.fixture(scope="module")
def skies():
    return {cid: simulate(get_case(cid), 0.1, 3, nside=NSIDE) for cid in ("1", "A", "F3")}


def test_bluebook_hand_values(ref) -> None:
    # the numbers: about 1.15 uK at 30 GHz and 0.37 uK at 143 GHz at Nside 16
    assert ref.bluebook_sigma("P030", NSIDE) == pytest.approx(1.15, abs=0.01)
    assert ref.bluebook_sigma("P143", NSIDE) == pytest.approx(0.37, abs=0.005)


def test_noise_std_per_channel(skies, ref) -> None:
    sky = skies["F3"]
    names = [c.name for c in sky.observation.channels]
    assert set(names) == set(ref.bluebook) | {"WMAP_K", "CBASS"}
    for i, name in enumerate(names):
        want = expected_sigma(name, ref)
        noise = sky.noise[i]
        # 6144 samples (Q and U): the sample std has a 1/sqrt(2 x 6144) = 0.9% standard error,
        # so 3% is 3.3 sigma. Measured ratios (seed 3): see the issue note.
        assert noise.std() / want == pytest.approx(1.0, abs=0.03), name
        assert abs(noise.mean()) < 4 * want / math.sqrt(noise.size)
        # the sigma handed to the separation is the same number, uniform over pixels and Q/U
        np.testing.assert_allclose(sky.observation.sigma[i], want, rtol=1e-10)


def test_noise_is_white(skies) -> None:
    n = skies["1"].noise / skies["1"].observation.sigma  # unit variance
    # correlations between Q and U, neighbouring pixels and channels: each ~ N(0, 1/sqrt(3072));
    # 4.5 sigma = 0.081
    lim = 4.5 / math.sqrt(NPIX)
    assert abs(np.mean(n[:, 0] * n[:, 1])) < lim
    assert abs(np.mean(n[0, 0, :-1] * n[0, 0, 1:])) < lim
    assert abs(np.mean(n[0] * n[1])) < lim / math.sqrt(2)


def test_cmb_and_noise_shared_between_cases(skies) -> None:
    one, a, f3 = skies["1"], skies["A"], skies["F3"]
    np.testing.assert_array_equal(one.cmb, a.cmb)
    np.testing.assert_array_equal(one.cmb, f3.cmb)
    np.testing.assert_array_equal(one.noise, a.noise)
    # F3 adds WMAP K and C-BASS: the Planck channels keep their noise
    idx = {c.name: i for i, c in enumerate(f3.observation.channels)}
    for i, ch in enumerate(one.observation.channels):
        np.testing.assert_array_equal(one.noise[i], f3.noise[idx[ch.name]])
    # the foregrounds differ (two-component dust in A)
    assert not np.allclose(one.components["dust"], a.components["dust"])
    np.testing.assert_array_equal(one.components["synchrotron"], a.components["synchrotron"])


def test_maps_are_cmb_plus_foregrounds_plus_noise(skies) -> None:
    for sky in skies.values():
        total = sky.cmb[None] + sum(sky.components.values())
        np.testing.assert_allclose(sky.total, total, rtol=0, atol=1e-12 * np.abs(total).max())
        np.testing.assert_allclose(sky.observation.maps, total + sky.noise, rtol=0, atol=1e-12 * np.abs(total).max())
        # channels ordered by frequency (the order of the separation's data)
        freqs = [c.freq_ghz for c in sky.observation.channels]
        assert freqs == sorted(freqs)


def test_seeds_realizations_and_noise_switch() -> None:
    case = get_case("1")
    a = simulate(case, 0.0, 5, nside=4)
    b = simulate(case, 0.0, 5, nside=4)
    np.testing.assert_array_equal(a.observation.maps, b.observation.maps)
    for other in (simulate(case, 0.0, 6, nside=4), simulate(case, 0.0, 5, nside=4, realization=1)):
        assert not np.array_equal(a.cmb, other.cmb)
        assert not np.array_equal(a.noise, other.noise)
        np.testing.assert_array_equal(a.components["dust"], other.components["dust"])  # real templates
    quiet = simulate(case.model_copy(update={"simulation": case.simulation.model_copy(update={"noise": False})}),
                     0.0, 5, nside=4)
    assert not quiet.noise.any()
    np.testing.assert_array_equal(quiet.observation.maps, quiet.total)


@pytest.mark.parametrize("kwargs,words", [({"r": -0.1}, ["r must be", "-0.1"]),
                                          ({"r": float("nan")}, ["r must be", "nan"]),
                                          ({"seed": -1}, ["seed", "-1"])])
def test_bad_arguments(kwargs, words) -> None:
    from fgbias.errors import ConfigError

    args = {"r": 0.0, "seed": 0, **kwargs}
    with pytest.raises(ConfigError) as info:
        simulate(get_case("1"), args["r"], args["seed"], nside=4)
    for w in words:
        assert w in str(info.value)
