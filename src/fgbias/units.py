"""Units and conventions: the one place that knows them.

Temperature units
-----------------
Two temperature scales are in use and confusing them is the classic bug of the field:

``K_CMB`` (thermodynamic)
    the temperature change of a 2.7255 K black body that gives the observed intensity change.
    The CMB has a frequency-independent amplitude in these units. Noise levels of CMB
    experiments (the Planck Bluebook) are quoted in K_CMB.
``K_RJ`` (antenna, Rayleigh-Jeans brightness)
    ``T_RJ = c^2 I_nu / (2 k nu^2)``. Foreground spectral models (power laws) are written in
    these units; the parametric model of the separation works in them.

The conversion is ``dT_RJ / dT_CMB = x^2 e^x / (e^x - 1)^2`` with ``x = h nu / (k T_CMB)``
(small-fluctuation limit, exact for the micro-Kelvin signals here).

Unit strings are ``<prefix>K_<scale>`` with prefix '', 'm', 'u' and scale 'CMB' or 'RJ'
(``uK_CMB``, ``mK_RJ``, ...). Common spellings (``uK``+``CMB``, ``KCMB``, ``K_ANT``, ``Kcmb``,
``muK_CMB``) are accepted by :func:`parse_unit`; a bare ``K`` or ``uK`` is refused because it
does not say which scale is meant.  ``MJy/sr`` is accepted for intensity maps.

Map conventions (stated in every FITS header written by :mod:`fgbias.io`)
----------------------------------------------------------------------
* HEALPix RING ordering, Galactic coordinates.
* Polarization in the HEALPix/healpy convention (``POLCCONV = 'COSMO'``), the convention of
  Planck, WMAP and PySM maps. Its U has the opposite sign of the IAU convention.
* Frequencies in GHz; maps in micro-Kelvin.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

# SI defining constants (exact since 2019; the values scipy.constants has), written out so
# that importing the units does not import scipy (command start-up time).
_H = 6.62607015e-34  # Planck constant [J s]
_K = 1.380649e-23  # Boltzmann constant [J/K]
_C = 299792458.0  # speed of light [m/s]

from fgbias.errors import MapError

#: CMB monopole temperature [K] (Fixsen 2009).
T_CMB = 2.7255
#: h / k_B in K / GHz.
H_OVER_K_GHZ = _H / _K * 1e9
#: 1 Jy in SI units.
JANSKY = 1e-26

#: Polarization convention of every map fgbias reads or writes.
POLARIZATION_CONVENTION = "COSMO"
#: Pixel ordering of every map fgbias reads or writes.
ORDERING = "RING"
#: The unit in which fgbias writes maps of observed sky (data, truth, CMB).
MAP_UNIT = "uK_CMB"
#: The "unit" of masks and other pure numbers.
DIMENSIONLESS = "dimensionless"
#: Units of maps of model parameters (an index, a physical dust temperature, a peak frequency):
#: written as stated and never converted; not sky-brightness units, so :func:`parse_unit`
#: still refuses a bare 'K' for a map of the sky.
PARAMETER_UNITS = frozenset({DIMENSIONLESS, "K", "GHz"})
#: The unit in which the parametric model of the separation is written.
MODEL_UNIT = "uK_RJ"


def x_cmb(nu_ghz):
    """Dimensionless frequency ``x = h nu / (k T_CMB)``."""
    return H_OVER_K_GHZ * np.asarray(nu_ghz, dtype=float) / T_CMB


def cmb_to_rj(nu_ghz):
    """Factor converting a K_CMB fluctuation to K_RJ at ``nu_ghz`` (GHz), ``dT_RJ/dT_CMB``.

    Equal to 1 at low frequency, 0.975 at 30 GHz, 0.0780 at 353 GHz (roughly).
    """
    x = x_cmb(nu_ghz)
    ex = np.exp(x)
    return x**2 * ex / np.expm1(x) ** 2


def rj_to_cmb(nu_ghz):
    """Factor converting a K_RJ fluctuation to K_CMB at ``nu_ghz`` (GHz)."""
    return 1.0 / cmb_to_rj(nu_ghz)


def rj_to_mjysr(nu_ghz):
    """Factor converting K_RJ to MJy/sr at ``nu_ghz``: ``I = 2 k nu^2 T / c^2``."""
    nu = np.asarray(nu_ghz, dtype=float) * 1e9
    return 2.0 * _K * nu**2 / _C**2 / JANSKY / 1e6


@dataclass(frozen=True)
class Unit:
    """A parsed temperature or intensity unit.

    Attributes
    ----------
    scale : str
        ``'CMB'``, ``'RJ'`` or ``'MJY_SR'``.
    factor : float
        Multiplier from this unit to the base unit of its scale (K for temperatures,
        MJy/sr for intensity).
    name : str
        Canonical spelling, e.g. ``'uK_CMB'``.
    """

    scale: str
    factor: float
    name: str


_PREFIX = {"": 1.0, "m": 1e-3, "u": 1e-6, "mu": 1e-6, "µ": 1e-6, "μ": 1e-6}
_SCALE_ALIASES = {
    "CMB": "CMB", "THERMO": "CMB", "THERMODYNAMIC": "CMB",
    "RJ": "RJ", "ANT": "RJ", "ANTENNA": "RJ", "BRIGHTNESS": "RJ",
}
_UNIT_RE = re.compile(r"^(mu|µ|μ|m|u)?k[_\s\-]?(.*)$", re.IGNORECASE)


def parse_unit(text: str) -> Unit:
    """Parse a unit string such as ``'uK_CMB'``, ``'mK_RJ'``, ``'K_CMB'`` or ``'MJy/sr'``.

    Raises
    ------
    MapError
        For a missing unit, or a temperature unit that does not state its scale.
    """
    if text is None or not str(text).strip():
        raise MapError("missing unit: give one of K_CMB, mK_CMB, uK_CMB, K_RJ, mK_RJ, uK_RJ, MJy/sr")
    raw = str(text).strip()
    if raw.replace(" ", "").lower() in {"mjy/sr", "mjysr", "mjy_sr"}:
        return Unit("MJY_SR", 1.0, "MJy/sr")
    m = _UNIT_RE.match(raw)
    if m:
        prefix = (m.group(1) or "")
        prefix = prefix.lower() if prefix.lower() in ("m", "u", "mu") else prefix
        scale_txt = m.group(2).strip().upper()
        scale = _SCALE_ALIASES.get(scale_txt)
        if scale is not None:
            factor = _PREFIX[prefix]
            canon = {1.0: "", 1e-3: "m", 1e-6: "u"}[factor] + "K_" + scale
            return Unit(scale, factor, canon)
        if scale_txt == "":
            raise MapError(
                f"ambiguous unit {raw!r}: say whether it is thermodynamic or antenna "
                f"temperature, e.g. {prefix or ''}K_CMB or {prefix or ''}K_RJ"
            )
    raise MapError(f"unknown unit {raw!r}: expected one of K_CMB, mK_CMB, uK_CMB, K_RJ, mK_RJ, uK_RJ, MJy/sr")


def conversion_factor(from_unit: str, to_unit: str, nu_ghz: float) -> float:
    """Multiplicative factor taking a map in ``from_unit`` to ``to_unit`` at ``nu_ghz`` GHz.

    Examples
    --------
    >>> round(float(conversion_factor("K_CMB", "uK_RJ", 30.0)), 1)
    977066.0
    """
    src, dst = parse_unit(from_unit), parse_unit(to_unit)
    # everything goes through K_RJ
    to_krj = {"CMB": cmb_to_rj(nu_ghz), "RJ": 1.0, "MJY_SR": 1.0 / rj_to_mjysr(nu_ghz)}
    value_in_krj = src.factor * to_krj[src.scale]
    return float(value_in_krj / (dst.factor * to_krj[dst.scale]))


def convert(maps, from_unit: str, to_unit: str, nu_ghz: float):
    """Return ``maps`` converted from ``from_unit`` to ``to_unit`` at ``nu_ghz`` GHz."""
    return np.asarray(maps) * conversion_factor(from_unit, to_unit, nu_ghz)


def pixel_side_arcmin(nside: int) -> float:
    """Side of a HEALPix pixel, ``sqrt(4 pi / N_pix)``, in arcmin (219.9' at Nside 16)."""
    npix = 12 * int(nside) ** 2
    return float(np.degrees(np.sqrt(4.0 * np.pi / npix)) * 60.0)
