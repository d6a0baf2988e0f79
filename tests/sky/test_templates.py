"""Foreground templates: the shipped Nside-64 maps against the PySM 2 maps they come from
(``shared/data/pysm2``, kept in ``tests/data/pysm2_nside64.npz``: conftest ``pysm2``).

The shipped file is float32 (as are the PySM inputs), so "equal" means equal to float32
rounding: 2^-24 = 6e-8 relative per value; the tolerances below allow a few such roundings.
"""

from __future__ import annotations

from importlib import resources

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits

from fgbias.config import get_case
from fgbias.sky.foregrounds import Synchrotron, build_foregrounds
from fgbias.sky.templates import COLUMNS, gaussian_qu, gaussian_templates, real_templates, shipped

F32 = 1e-6  # a few float32 roundings (6e-8 each) of values of order 1..10


def _beta_from_pysm(pysm2) -> np.ndarray:
    s30, s100 = pysm2("check2synch_30p0", "QU"), pysm2("check2synch_100p0", "QU")
    return np.log(np.hypot(*s100) / np.hypot(*s30)) / np.log(100.0 / 30.0)


def test_shipped_file_states_units() -> None:
    ref = resources.files("fgbias.data").joinpath("templates_nside64.fits")
    with resources.as_file(ref) as path, fits.open(path) as hdul:
        hdr = hdul[1].header
        names = [hdr[f"TTYPE{i + 1}"] for i in range(hdr["TFIELDS"])]
        unit = {n: hdr[f"TUNIT{i + 1}"] for i, n in enumerate(names)}
        assert tuple(names) == COLUMNS
        assert hdr["ORDERING"] == "RING" and hdr["NSIDE"] == 64 and hdr["POLCCONV"] == "COSMO"
    assert unit["SYNC_BETA_MODEL4"] == "dimensionless"
    assert all(unit[n] == "uK_RJ" for n in COLUMNS if n != "SYNC_BETA_MODEL4")


def test_model4_beta_recovered_from_pysm(pysm2) -> None:
    beta = _beta_from_pysm(pysm2)
    np.testing.assert_allclose(shipped("SYNC_BETA_MODEL4", 64), beta, atol=F32)


@pytest.mark.parametrize("nside", [64, 16])
def test_model4_beta_statistics(nside: int) -> None:
    # Miville-Deschenes et al. 2008 model 4 as PySM's s1 uses it: mean -3.0, range about
    # -3.3..-2.7 (the paper says -3.3..-2.8; the Nside-64 map spans -3.281..-2.739, averaging
    # to Nside 16 narrows it to -3.267..-2.761). Measured mean -3.000 at every Nside
    # (averaging preserves the mean of an equal-area pixelization).
    b = shipped("SYNC_BETA_MODEL4", nside)
    assert b.mean() == pytest.approx(-3.0, abs=0.01)
    assert -3.30 < b.min() < -3.25
    assert -2.77 < b.max() < -2.70
    # test 2's simulation uses exactly this map
    assert np.array_equal(real_templates(nside).sync_beta, b)


def test_downgrade_is_subpixel_mean() -> None:
    # Nside 64 -> 16: each parent is the mean of its 16 NESTED children 16 p .. 16 p + 15
    hi, lo = shipped("DUST_Q353", 64), shipped("DUST_Q353", 16)
    parents_nest = hp.ring2nest(16, np.arange(lo.size))
    children = hp.nest2ring(64, 16 * parents_nest[:, None] + np.arange(16)[None, :])
    np.testing.assert_allclose(lo, hi[children].mean(axis=1), rtol=1e-12, atol=1e-12 * np.abs(hi).max())


def test_intensity_templates_are_the_pysm_maps(pysm2) -> None:
    dust = pysm2("check1therm_353p0", "IQU")
    for col, k in (("DUST_I353", 0), ("DUST_Q353", 1), ("DUST_U353", 2)):
        np.testing.assert_array_equal(shipped(col, 64), dust[k])
    np.testing.assert_array_equal(shipped("FREEFREE_I30", 64), pysm2("check4freef_30p0", "I")[0])
    np.testing.assert_array_equal(shipped("AME_I30", 64), pysm2("check3spinn_30p0", "I")[0])


def test_test2_synchrotron_equals_pysm_at_100ghz(pysm2) -> None:
    """Test 2's synchrotron at 100 GHz, built at Nside 64 from the shipped 23 GHz template and the
    model-4 index, reproduces PySM's s1 map at 100 GHz: this validates the template derivation
    (scaling 30 -> 23 GHz and back up to 100 GHz is only consistent if the index is right)."""
    s100 = pysm2("check2synch_100p0", "QU")
    t = real_templates(64)
    ref_scale = np.abs(s100).max()
    direct = t.sync_qu * (100.0 / 23.0) ** t.sync_beta
    # float32 template and index: relative error ~ (1 + |ln(100/23) beta|) 6e-8 < 1e-6; 1e-5 margin
    np.testing.assert_allclose(direct, s100, rtol=1e-5, atol=1e-6 * ref_scale)
    models = build_foregrounds(get_case("2").simulation, t, 64)
    sync = next(m for m in models if isinstance(m, Synchrotron))
    np.testing.assert_allclose(sync.get_emission(100.0), s100, rtol=1e-5, atol=1e-6 * ref_scale)
    # and at 30 GHz, the map the 23 GHz template was derived from
    s30 = pysm2("check2synch_30p0", "QU")
    np.testing.assert_allclose(sync.get_emission(30.0), s30, rtol=1e-5, atol=1e-6 * np.abs(s30).max())


def test_gaussian_field_spectrum() -> None:
    # unit-rms GRF with C_ell ∝ ell^-3: slope of the mean pseudo-spectrum over 20 seeds,
    # fitted on ell = 2..2 Nside (measured -3.00 / -3.01 for EE / BB); 0.1 is ~3 sigma of the fit
    nside, lmax = 16, 32
    est = np.mean([hp.anafast([np.zeros(12 * nside**2), *gaussian_qu(nside, -3.0, np.random.default_rng(s))],
                              lmax=lmax, pol=True)[1:3] for s in range(20)], axis=0)
    ell = np.arange(2, lmax + 1)
    for k in (0, 1):
        slope = np.polyfit(np.log(ell), np.log(est[k][2:]), 1)[0]
        assert slope == pytest.approx(-3.0, abs=0.1)
    qu = gaussian_qu(nside, -2.4, np.random.default_rng(0))
    assert np.sqrt(np.mean(qu**2)) == pytest.approx(1.0, rel=1e-12)


def test_gaussian_templates() -> None:
    real = real_templates(8)
    a = gaussian_templates(8, 1, 0, -3.0, -2.4, 0.3, 0.1)
    b = gaussian_templates(8, 1, 0, -3.0, -2.4, 0.3, 0.1)
    c = gaussian_templates(8, 2, 0, -3.0, -2.4, 0.3, 0.1)
    np.testing.assert_array_equal(a.sync_qu, b.sync_qu)
    assert abs(np.corrcoef(a.dust_qu.ravel(), c.dust_qu.ravel())[0, 1]) < 0.5
    # rms matched to the real templates, so the signal-to-noise is realistic
    for got, ref in ((a.sync_qu, real.sync_qu), (a.dust_qu, real.dust_qu)):
        assert np.sqrt(np.mean(got**2)) == pytest.approx(np.sqrt(np.mean(ref**2)), rel=1e-10)
    # the latitude modulation concentrates the emission on the plane
    _, lat = hp.pix2ang(8, np.arange(768), lonlat=True)
    p = np.hypot(*a.dust_qu)
    assert p[np.abs(lat) < 20].mean() > 2 * p[np.abs(lat) > 45].mean()
