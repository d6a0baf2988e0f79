"""The simulated foreground truth of each Table-1 case against its SED formula.

The truth maps are stored in uK_CMB; they are taken back to uK_RJ here with astropy's
equivalencies (conftest ``ref.cmb_to_rj``), so the unit conversion of the simulator is checked
along the way. Every pixel of a component shares one SED, so the maps at two channels must be
proportional with the formula's ratio; the comparisons use ``atol = 1e-12 x max`` for pixels
where Q or U crosses zero and rtol at float64 rounding (1e-10: a handful of operations on
values that span 4 decades).
"""

from __future__ import annotations

import numpy as np
import pytest

from fgbias import sed
from fgbias.config import get_case
from fgbias.sky.foregrounds import PolarizedFraction, build_foregrounds
from fgbias.sky.simulate import simulate
from fgbias.sky.templates import real_templates

NSIDE = 8
RTOL = 1e-10


def _truth_rj(sky, name: str, ref) -> dict[float, np.ndarray]:
    """Component ``name`` at each channel, in uK_RJ (astropy's conversion)."""
    return {ch.freq_ghz: sky.components[name][i] * ref.cmb_to_rj(ch.freq_ghz)
            for i, ch in enumerate(sky.observation.channels)}


def _close(a: np.ndarray, b: np.ndarray, rtol: float = RTOL) -> None:
    np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-12 * np.abs(b).max())


@pytest.fixture(scope="module")
def templates():
    return real_templates(NSIDE)


def test_test1_power_laws(templates, ref) -> None:
    sky = simulate(get_case("1"), 0.0, 0, nside=NSIDE)
    sync, dust = _truth_rj(sky, "synchrotron", ref), _truth_rj(sky, "dust", ref)
    for nu in sync:
        _close(sync[nu], templates.sync_qu * (nu / 23.0) ** -3.0)
        _close(dust[nu], dust[353.0] * (nu / 353.0) ** 1.5)
    # the paper's dust: P = 4% of the dust intensity at 353 GHz, along the real dust angles
    p353 = np.hypot(*dust[353.0])
    _close(p353, 0.04 * templates.dust_i)
    gamma = 0.5 * np.arctan2(dust[353.0][1], dust[353.0][0])
    np.testing.assert_allclose(np.cos(2 * (gamma - templates.dust_angle)), 1.0, atol=1e-10)


def test_amplitude_scale(templates, ref) -> None:
    """``amplitude_scale`` multiplies one component's template and nothing else (the swap of
    docs/paper_comparison.md): the other component, the CMB, the noise and the mask are those
    of the unscaled sky, realization for realization."""
    from fgbias.config import case_from_dict

    base = get_case("2").model_dump(mode="json", exclude_none=True)
    for comp, other, scale in (("synchrotron", "dust", 0.79), ("dust", "synchrotron", 1.7)):
        data = {**base, "id": "2x", "baseline": None}
        data["simulation"] = {**base["simulation"], comp: {**base["simulation"][comp], "amplitude_scale": scale}}
        a = simulate(get_case("2"), 0.1, 5, nside=NSIDE)
        b = simulate(case_from_dict(data, "test"), 0.1, 5, nside=NSIDE)
        _close(b.components[comp], scale * a.components[comp])
        np.testing.assert_array_equal(b.components[other], a.components[other])
        np.testing.assert_array_equal(b.cmb, a.cmb)
        np.testing.assert_array_equal(b.mask, a.mask)
        noise_a = a.observation.maps - a.total
        np.testing.assert_allclose(b.observation.maps - b.total, noise_a, rtol=0, atol=1e-9 * np.abs(noise_a).max())
    from fgbias.errors import ConfigError

    with pytest.raises(ConfigError, match="amplitude_scale"):
        case_from_dict({**base, "id": "2y", "baseline": None, "simulation": {
            **base["simulation"], "synchrotron": {**base["simulation"]["synchrotron"], "amplitude_scale": 0.0}}}, "t")


def test_test2_model4_synchrotron(templates, ref) -> None:
    sky = simulate(get_case("2"), 0.0, 0, nside=NSIDE)
    sync = _truth_rj(sky, "synchrotron", ref)
    for nu in sync:
        _close(sync[nu], templates.sync_qu * (nu / 23.0) ** templates.sync_beta)
    # the index of the truth, recovered per pixel from two channels, is the model-4 map
    beta = np.log(np.hypot(*sync[100.0]) / np.hypot(*sync[30.0])) / np.log(100.0 / 30.0)
    np.testing.assert_allclose(beta, templates.sync_beta, atol=1e-10)


def test_testA_two_component_dust(ref) -> None:
    sky = simulate(get_case("A"), 0.0, 0, nside=NSIDE)
    dust = _truth_rj(sky, "dust", ref)
    formula = ref.fds_sed(np.array(list(dust)), 353.0)  # FDS99 model 7, T1 by quadrature
    for (nu, m), f in zip(dust.items(), formula):
        # T1 by quadrature vs fgbias's closed form differ by ~1e-10 relative: rtol 1e-8 (test_sed)
        _close(m, dust[353.0] * f, rtol=1e-8)
    # what test A is about: relative to the baseline's beta_d = 1.5 power law pivoted at 353 GHz,
    # the two-component sky is brighter by 19% at 217 GHz, 39% at 100 GHz and 53% at 30 GHz
    # (Planck-law suppression of the warm species at 353 GHz, the cold species at low frequency)
    excess = [np.median(np.hypot(*dust[nu]) / np.hypot(*dust[353.0])) / (nu / 353.0) ** 1.5
              for nu in (217.0, 100.0, 30.0)]
    assert excess[0] > 1.1 and excess[0] < excess[1] < excess[2]


def test_testC_curvature(templates, ref) -> None:
    sky = simulate(get_case("C"), 0.0, 0, nside=NSIDE)
    sync = _truth_rj(sky, "synchrotron", ref)
    for nu in sync:
        lr = np.log(nu / 23.0)
        _close(sync[nu], templates.sync_qu * (nu / 23.0) ** (-3.0 - 0.3 * lr))
    # ratio between two channels: the log-parabola, not a power law
    lr30, lr100 = np.log(30.0 / 23.0), np.log(100.0 / 23.0)
    expected = np.exp((-3.0 - 0.3 * lr100) * lr100 - (-3.0 - 0.3 * lr30) * lr30)
    _close(sync[100.0], sync[30.0] * expected)
    assert expected < (100.0 / 30.0) ** -3.0 * 0.75  # curvature steepens by > 25% in amplitude


def test_testD_free_free(templates, ref) -> None:
    sky = simulate(get_case("D"), 0.0, 0, nside=NSIDE)
    ff, dust = _truth_rj(sky, "freefree", ref), _truth_rj(sky, "dust", ref)
    for nu in ff:
        # 1% of the intensity, power law -2.14 from 30 GHz, along the dust angles
        _close(np.hypot(*ff[nu]), 0.01 * templates.freefree_i * (nu / 30.0) ** -2.14)
        cos = np.sum(ff[nu] * dust[nu], axis=0) / (np.hypot(*ff[nu]) * np.hypot(*dust[nu]))
        np.testing.assert_allclose(cos, 1.0, atol=1e-10)


def test_testD_free_free_against_pysm_100ghz(pysm2) -> None:
    # at Nside 64, the shipped resolution, 1% of the PySM free-free intensity at 100 GHz
    # (shared/data/pysm2/check4freef_100p0_64.fits, field I: conftest ``pysm2``)
    i100 = pysm2("check4freef_100p0", "I")[0]
    models = build_foregrounds(get_case("D").simulation, real_templates(64), 64)
    ff = next(m for m in models if m.name == "freefree")
    # float32 maps and an index reproduced to 4e-8 (test_sed): 1e-6
    np.testing.assert_allclose(np.hypot(*ff.get_emission(100.0)), 0.01 * i100, rtol=1e-6)


def test_testE_spinning_dust(templates, ref, test_data) -> None:
    sky = simulate(get_case("E"), 0.0, 0, nside=NSIDE)
    ame = _truth_rj(sky, "spinning_dust", ref)
    table = np.loadtxt(test_data / "spdust2_emissivity.txt")  # shared/data/pysm2/emissivity.txt
    lnj = lambda nu: np.interp(np.log(nu), np.log(table[:, 0]), np.log(table[:, 1]))  # noqa: E731
    for nu in ame:
        scale = np.exp(lnj(nu) - lnj(30.0)) * (30.0 / nu) ** 2  # T_RJ ∝ j_nu / nu^2
        _close(np.hypot(*ame[nu]), 0.01 * templates.ame_i * scale)
    assert isinstance(next(m for m in build_foregrounds(get_case("E").simulation, templates, NSIDE)
                           if m.name == "spinning_dust"), PolarizedFraction)


def test_cases_without_extra_components() -> None:
    # tests 1, A, C have only synchrotron and dust; D adds free-free, E spinning dust
    names = {cid: sorted(simulate(get_case(cid), 0.0, 0, nside=4).components) for cid in ("1", "A", "C", "D", "E")}
    assert names["1"] == names["A"] == names["C"] == ["dust", "synchrotron"]
    assert names["D"] == ["dust", "freefree", "synchrotron"]
    assert names["E"] == ["dust", "spinning_dust", "synchrotron"]
    # the SED module's two-component dust is what test A's dust model calls
    assert sed.two_component_dust(100.0, 353.0) != sed.power_law(100.0, 353.0, 1.5)


def test_user_templates(tmp_path, ref) -> None:
    """User FITS templates replace the shipped ones: a synchrotron Q/U map in K_RJ at Nside 16
    and a dust I/Q/U map in MJy/sr at Nside 16, simulated at Nside 8 (downgraded on reading)."""
    import healpy as hp

    from fgbias.config import case_from_dict
    from fgbias.io import write_map

    rng = np.random.default_rng(0)
    sync = rng.normal(size=(2, 3072)) * 1e-5  # K_RJ at 23 GHz
    write_map(tmp_path / "sync.fits", sync, "K_RJ", freq_ghz=23.0)
    dust_i = np.abs(rng.normal(size=3072)) + 1.0  # MJy/sr at 353 GHz
    dust_qu = rng.normal(size=(2, 3072)) * 0.05
    write_map(tmp_path / "dust.fits", np.vstack([dust_i, dust_qu]), "MJy/sr", freq_ghz=353.0,
              names=("I_STOKES", "Q_STOKES", "U_STOKES"))
    case = case_from_dict({"id": "u", "name": "u", "simulation": {
        "synchrotron": {"template_fits": str(tmp_path / "sync.fits")},
        "dust": {"template_fits": str(tmp_path / "dust.fits")}}})
    sky = simulate(case, 0.0, 0, nside=NSIDE)
    truth_sync, truth_dust = _truth_rj(sky, "synchrotron", ref), _truth_rj(sky, "dust", ref)
    # MJy/sr -> uK_RJ at 353 GHz: 1 / (2 k nu^2 / c^2) in MJy/sr per K (astropy via brightness_temperature)
    import astropy.units as u

    mjysr_to_ukrj = (1.0 * u.MJy / u.sr).to(u.uK, equivalencies=u.brightness_temperature(353.0 * u.GHz)).value
    down = lambda m: np.atleast_2d(hp.ud_grade(m, NSIDE))  # noqa: E731 - sub-pixel mean
    _close(truth_sync[30.0], down(sync) * 1e6 * (30.0 / 23.0) ** -3.0)
    i353, qu353 = down(dust_i)[0] * mjysr_to_ukrj, down(dust_qu) * mjysr_to_ukrj
    # 'fraction' mode: P = 4% of the user's intensity along the user's angles
    _close(np.hypot(*truth_dust[353.0]), 0.04 * i353)
    cos = np.sum(truth_dust[353.0] * qu353, axis=0) / (np.hypot(*truth_dust[353.0]) * np.hypot(*qu353))
    np.testing.assert_allclose(cos, 1.0, atol=1e-10)


def test_d1_dust_matches_pysm(pysm2) -> None:
    """The shipped d1 index and temperature maps, applied to PySM's own 353 GHz Q/U, give PySM's
    d1 Q/U at 30 and 100 GHz (an independent reference: PySM 2's output, not our derivation).
    Float32 data: 1e-6 of the polarized intensity."""
    from fgbias.config import DustSim, SimulationConfig

    d353 = pysm2("check1therm_353p0", "QU")
    sim = SimulationConfig(nside=64, dust=DustSim(model="mbb", beta="d1", temperature_k="d1",
                                                  polarization="template"))
    (sync, dust) = build_foregrounds(sim, real_templates(64), 64)
    np.testing.assert_allclose(dust.get_emission(353.0), d353, rtol=1e-6, atol=1e-6 * np.abs(d353).max())
    for nu in (30.0, 100.0):
        ref = pysm2(f"check1therm_{nu:g}p0", "QU")
        err = np.abs(dust.get_emission(nu) - ref) / np.hypot(*ref)
        assert err.max() < 1e-6, (nu, err.max())
    # the maps span what Planck's Commander fit does
    t = real_templates(64)
    assert 1.2 < t.dust_beta_d1.min() < t.dust_beta_d1.max() < 1.9
    assert 13.0 < t.dust_t_d1.min() < t.dust_t_d1.max() < 32.0


def test_mbb_los_against_direct_integration() -> None:
    """The line-of-sight superposition's quadrature against scipy's adaptive integral over the
    Gaussian spreads, its normalization at the pivot, and its zero-spread limit (the mbb)."""
    from scipy import constants, integrate, stats

    hk = constants.h / constants.k * 1e9  # K per GHz
    beta, t, sb, st = 1.55, 19.0, 0.15, 2.0

    def column(nu, zb, zt):  # nu^beta B_nu(T) per unit column, in antenna temperature (up to a constant)
        b, tt = beta + sb * zb, t + st * zt
        return stats.norm.pdf(zb) * stats.norm.pdf(zt) * (nu / 353.0) ** b * nu / np.expm1(hk * nu / tt)

    def integral(nu):  # T >= 5 K over +-7 sigma: the Gaussian's mass beyond is 3e-12
        return integrate.dblquad(lambda zt, zb: column(nu, zb, zt), -7, 7, -7, 7, epsabs=0, epsrel=1e-10)[0]

    den = integral(353.0)
    for nu in (40.0, 140.0, 600.0):
        ref = integral(nu) / den
        got = sed.mbb_los(nu, 353.0, beta, t, sigma_beta=sb, sigma_t_k=st, points=16)
        assert abs(got / ref - 1) < 1e-8, (nu, got, ref)
        # the default 5 nodes: a smooth integrand, 1e-4 already
        assert abs(sed.mbb_los(nu, 353.0, beta, t, sb, st) / ref - 1) < 1e-4
        # and the distortion, far from the pivot, is not small against that: it is not the mbb
        if nu in (40.0, 600.0):
            assert abs(sed.modified_blackbody(nu, 353.0, beta, t) / ref - 1) > 1e-3
    assert sed.mbb_los(353.0, 353.0, beta, t, sb, st) == pytest.approx(1.0, rel=1e-14)
    np.testing.assert_allclose(sed.mbb_los(100.0, 353.0, np.array([1.4, 1.6]), np.array([18.0, 22.0])),
                               sed.modified_blackbody(100.0, 353.0, np.array([1.4, 1.6]), np.array([18.0, 22.0])),
                               rtol=1e-14)


def test_dust_d1_and_los_options_are_checked() -> None:
    from pydantic import ValidationError

    from fgbias.config import DustSim

    with pytest.raises(ValidationError, match="d1"):
        DustSim(model="power_law", beta="d1")
    with pytest.raises(ValidationError, match="mbb_los"):
        DustSim(model="mbb", los_sigma_t_k=2.0)
    with pytest.raises(ValidationError, match="los_sigma"):
        DustSim(model="mbb_los")
    with pytest.raises(ValidationError, match="2 K"):
        DustSim(model="mbb_los", temperature_k=10.0, los_sigma_t_k=4.0)
    with pytest.raises(ValidationError, match="temperature_k"):
        DustSim(model="mbb", temperature_k=-1.0)
    DustSim(model="mbb_los", beta="d1", temperature_k="d1", los_sigma_t_k=3.0, los_sigma_beta=0.1)
    with pytest.raises(ValidationError, match="needs temperature_k = 'd1'"):
        DustSim(model="mbb", temperature_nside=2)
    with pytest.raises(ValidationError, match="power of two"):
        DustSim(model="mbb", temperature_k="d1", temperature_nside=3)


def test_dust_temperature_averaged_per_region(templates) -> None:
    """temperature_nside: the d1 temperature map averaged over each Nside-2 pixel, against
    healpy's own degrade-and-upgrade (ud_grade: the mean of a pixel's children), and the sky's
    truth map is that one; a region finer than the map is refused with one line."""
    import healpy as hp

    from fgbias.config import DustSim, SimulationConfig
    from fgbias.errors import ConfigError

    sim = SimulationConfig(nside=NSIDE, dust=DustSim(model="mbb", beta="d1", temperature_k="d1", temperature_nside=2))
    dust = next(c for c in build_foregrounds(sim, templates, NSIDE) if c.name == "dust")
    ref = hp.ud_grade(hp.ud_grade(templates.dust_t_d1, 2), NSIDE)
    np.testing.assert_allclose(dust.temperature_k, ref, rtol=1e-14)
    assert np.unique(dust.temperature_k).size == 48  # one value per region
    np.testing.assert_array_equal(dust.beta, templates.dust_beta_d1)  # the index map untouched
    fine = SimulationConfig(nside=NSIDE, dust=DustSim(model="mbb", beta="d1", temperature_k="d1",
                                                      temperature_nside=2 * NSIDE))
    with pytest.raises(ConfigError, match="above the map's Nside"):
        build_foregrounds(fine, templates, NSIDE)
