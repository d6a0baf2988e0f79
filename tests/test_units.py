"""fgbias.units: K_CMB <-> K_RJ <-> MJy/sr against astropy's equivalencies and hand values.

astropy and scipy share the exact SI values of h, k_B and c (2019 SI), so the only error left
is floating-point rounding of a few operations: 1e-10 relative is a loose bound on it (the
measured difference is ~1e-15) and still far below any physical effect (a wrong T_CMB of
2.725 K instead of 2.7255 K already changes the 353 GHz factor by 4e-4).
"""

from __future__ import annotations

import math

import astropy.units as u
import numpy as np
import pytest
from scipy import constants as sc

from fgbias import units
from fgbias.errors import MapError

FREQS = [5.0, 23.0, 30.0, 44.0, 61.0, 70.0, 100.0, 143.0, 217.0, 353.0, 545.0, 857.0]
RTOL = 1e-10
T_CMB = 2.7255 * u.K


def _astropy_cmb_to_rj(nu_ghz: float) -> float:
    """dT_RJ/dT_CMB: 1 K_CMB fluctuation -> intensity -> K_RJ, through astropy's equivalencies."""
    nu = nu_ghz * u.GHz
    intensity = (1.0 * u.K).to(u.MJy / u.sr, equivalencies=u.thermodynamic_temperature(nu, T_cmb=T_CMB))
    return intensity.to(u.K, equivalencies=u.brightness_temperature(nu)).value


def _astropy_rj_to_mjysr(nu_ghz: float) -> float:
    return (1.0 * u.K).to(u.MJy / u.sr, equivalencies=u.brightness_temperature(nu_ghz * u.GHz)).value


def _hand_cmb_to_rj(nu_ghz: float) -> float:
    # x^2 e^x / (e^x - 1)^2 written out with scipy's constants, independent of fgbias.units
    x = sc.h * nu_ghz * 1e9 / (sc.k * 2.7255)
    return x * x * math.exp(x) / (math.exp(x) - 1.0) ** 2


@pytest.mark.parametrize("nu", FREQS)
def test_cmb_to_rj_against_astropy(nu: float) -> None:
    assert units.cmb_to_rj(nu) == pytest.approx(_astropy_cmb_to_rj(nu), rel=RTOL)
    assert units.rj_to_cmb(nu) == pytest.approx(1.0 / _astropy_cmb_to_rj(nu), rel=RTOL)


@pytest.mark.parametrize("nu", FREQS)
def test_rj_to_mjysr_against_astropy(nu: float) -> None:
    assert units.rj_to_mjysr(nu) == pytest.approx(_astropy_rj_to_mjysr(nu), rel=RTOL)


def test_vectorized_equals_scalar() -> None:
    vec = units.cmb_to_rj(np.array(FREQS))
    np.testing.assert_allclose(vec, [_astropy_cmb_to_rj(f) for f in FREQS], rtol=RTOL)


def test_hand_values() -> None:
    # x = h nu / k T_CMB at 100 GHz = 0.0479924 K/GHz x 100 GHz / 2.7255 K = 1.76087
    assert units.x_cmb(100.0) == pytest.approx(sc.h * 1e11 / (sc.k * 2.7255), rel=1e-12)
    assert units.x_cmb(100.0) == pytest.approx(1.76087, abs=1e-5)
    for nu, rounded in ((30.0, 0.97707), (143.0, 0.60473), (353.0, 0.077486)):
        assert units.cmb_to_rj(nu) == pytest.approx(_hand_cmb_to_rj(nu), rel=1e-12)
        # the published order of magnitude, to 5 significant digits (guards the formula itself)
        assert units.cmb_to_rj(nu) == pytest.approx(rounded, rel=2e-5)
    # Rayleigh-Jeans limit: the two scales coincide at low frequency, 1 - x^2/12
    x = units.x_cmb(0.1)
    assert units.cmb_to_rj(0.1) == pytest.approx(1.0 - x**2 / 12.0, rel=1e-8)
    # MJy/sr per K_RJ at 100 GHz: 2 k nu^2 / c^2 = 3.0724e-16 W m^-2 Hz^-1 sr^-1 K^-1 = 307.24 MJy/sr
    assert units.rj_to_mjysr(100.0) == pytest.approx(2 * sc.k * 1e22 / sc.c**2 / 1e-20, rel=1e-12)
    assert units.rj_to_mjysr(100.0) == pytest.approx(307.24, rel=1e-4)


@pytest.mark.parametrize(
    "src,dst,nu,expected",
    [
        ("K_CMB", "uK_CMB", 100.0, 1e6),
        ("mK_CMB", "uK_RJ", 61.0, None),
        ("uK_RJ", "K_CMB", 353.0, None),
        ("K_RJ", "MJy/sr", 217.0, None),
        ("MJy/sr", "uK_CMB", 545.0, None),
    ],
)
def test_conversion_factor_against_astropy(src, dst, nu, expected) -> None:
    def to_krj(unit: str) -> float:
        if unit == "MJy/sr":
            return 1.0 / _astropy_rj_to_mjysr(nu)
        prefix = {"K": 1.0, "m": 1e-3, "u": 1e-6}[unit[0]]
        return prefix * (_astropy_cmb_to_rj(nu) if unit.endswith("CMB") else 1.0)

    ref = to_krj(src) / to_krj(dst) if expected is None else expected
    assert units.conversion_factor(src, dst, nu) == pytest.approx(ref, rel=RTOL)
    # round trip
    assert units.conversion_factor(src, dst, nu) * units.conversion_factor(dst, src, nu) == pytest.approx(1.0, rel=1e-14)


@pytest.mark.parametrize(
    "text,scale,factor,name",
    [
        ("uK_CMB", "CMB", 1e-6, "uK_CMB"),
        ("K_CMB", "CMB", 1.0, "K_CMB"),
        ("mK_RJ", "RJ", 1e-3, "mK_RJ"),
        ("KCMB", "CMB", 1.0, "K_CMB"),
        ("Kcmb", "CMB", 1.0, "K_CMB"),
        ("K_ANT", "RJ", 1.0, "K_RJ"),
        ("muK_CMB", "CMB", 1e-6, "uK_CMB"),
        ("µK_RJ", "RJ", 1e-6, "uK_RJ"),
        ("uK_thermo", "CMB", 1e-6, "uK_CMB"),
        (" uK_RJ ", "RJ", 1e-6, "uK_RJ"),
        ("MJy/sr", "MJY_SR", 1.0, "MJy/sr"),
    ],
)
def test_parse_unit_accepts(text, scale, factor, name) -> None:
    unit = units.parse_unit(text)
    assert (unit.scale, unit.name) == (scale, name)
    assert unit.factor == pytest.approx(factor, rel=1e-15)


@pytest.mark.parametrize(
    "text,words",
    [
        ("K", ["ambiguous", "'K'"]),
        ("uK", ["ambiguous", "'uK'"]),
        ("mK", ["ambiguous", "'mK'"]),
        ("", ["missing unit"]),
        (None, ["missing unit"]),
        ("Jy", ["unknown unit", "'Jy'"]),
        ("K_CMB^2", ["unknown unit", "'K_CMB^2'"]),
        ("uK_XYZ", ["unknown unit", "'uK_XYZ'"]),
    ],
)
def test_parse_unit_refuses(text, words) -> None:
    with pytest.raises(MapError) as info:
        units.parse_unit(text)
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_pixel_side() -> None:
    # sqrt(4 pi / 3072) rad = 219.87 arcmin at Nside 16; the side halves with each doubling
    assert units.pixel_side_arcmin(16) == pytest.approx(math.degrees(math.sqrt(4 * math.pi / 3072)) * 60, rel=1e-14)
    assert units.pixel_side_arcmin(16) == pytest.approx(219.87, abs=0.01)
    assert units.pixel_side_arcmin(32) == pytest.approx(units.pixel_side_arcmin(16) / 2, rel=1e-14)
