"""Spectral energy distributions, as free functions.

Every function returns the *antenna-temperature* (K_RJ) scaling of a component from its pivot
frequency ``nu0_ghz`` to ``nu_ghz``: the amplitude map at the pivot, in uK_RJ, times this factor
is the emission at ``nu_ghz`` in uK_RJ. All arguments broadcast against each other with the
usual numpy rules, so a caller vectorizes over frequencies, pixels and grid points by arranging
axes (e.g. ``power_law(nu[None, :], 30.0, beta[:, None])``).

The CMB is the exception: its amplitude is in K_CMB and its antenna-temperature factor is
:func:`cmb`, i.e. :func:`fgbias.units.cmb_to_rj`.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources

import numpy as np
from scipy.special import gamma as _gamma
from scipy.special import zeta as _zeta

from fgbias.units import H_OVER_K_GHZ, cmb_to_rj

__all__ = [
    "cmb",
    "power_law",
    "curved_power_law",
    "modified_blackbody",
    "two_component_dust",
    "fds_t1",
    "free_free",
    "spinning_dust",
    "FDS_MODEL7",
]


def cmb(nu_ghz):
    """Antenna-temperature factor of a K_CMB amplitude (the CMB is a black body)."""
    return cmb_to_rj(nu_ghz)


def power_law(nu_ghz, nu0_ghz, beta):
    """``(nu / nu0) ** beta``: synchrotron and simple dust in antenna temperature."""
    return (np.asarray(nu_ghz, dtype=float) / nu0_ghz) ** np.asarray(beta, dtype=float)


def curved_power_law(nu_ghz, nu0_ghz, beta, curvature):
    """Log-parabola ``(nu/nu0) ** (beta + C ln(nu/nu0))``.

    The local spectral index is ``d ln T / d ln nu = beta + 2 C ln(nu/nu0)``. fgbias reads the
    paper's "index decreases by 0.3 above 23 GHz" (test C) as ``C = -0.3`` in this form with
    ``nu0 = 23 GHz`` -- the form of Kogut (2012) and PySM's s3 model. This reading steepens the
    effective index ``beta + C ln(nu/23)`` from -3.08 at 30 GHz to -3.44 at 100 GHz, which is
    what produces the over-subtraction of order 0.05 uK_RJ at 100 GHz that the paper describes;
    a broken power law (``beta - 0.3`` above 23 GHz) would be an exact power law over the
    30-353 GHz data and could bias nothing.
    """
    lr = np.log(np.asarray(nu_ghz, dtype=float) / nu0_ghz)
    return np.exp(lr * (np.asarray(beta, dtype=float) + np.asarray(curvature, dtype=float) * lr))


def _planck_rj_shape(nu_ghz, temperature_k):
    """``B_nu(T) / nu^2`` up to a constant: ``nu / (exp(h nu / k T) - 1)``."""
    nu = np.asarray(nu_ghz, dtype=float)
    return nu / np.expm1(H_OVER_K_GHZ * nu / np.asarray(temperature_k, dtype=float))


def modified_blackbody(nu_ghz, nu0_ghz, beta, temperature_k):
    """One-component dust ``I_nu ∝ nu^beta B_nu(T)``, in antenna temperature.

    ``T_RJ ∝ I_nu / nu^2``, hence ``(nu/nu0)^beta * [nu/(e^{x}-1)] / [nu0/(e^{x0}-1)]`` with
    ``x = h nu / k T``. Tends to ``power_law(nu, nu0, beta)`` for ``T -> infinity``.
    """
    return (
        power_law(nu_ghz, nu0_ghz, beta)
        * _planck_rj_shape(nu_ghz, temperature_k)
        / _planck_rj_shape(nu0_ghz, temperature_k)
    )


def mbb_los(nu_ghz, nu0_ghz, beta, temperature_k, sigma_beta=0.0, sigma_t_k=0.0, points=5):
    """A line-of-sight superposition of modified black bodies, in antenna temperature.

    Along each line of sight the dust column is spread over index and temperature as independent
    Gaussians about ``(beta, T)`` with rms ``sigma_beta`` and ``sigma_t_k``; each layer emits
    ``nu^beta B_nu(T)`` per unit column, and the sum is normalized to 1 at ``nu0``::

        f(nu) = E_z[ g(nu; b, t) ] / E_z[ g(nu0; b, t) ],   g = (nu/nu0)^b nu / (e^{h nu/k t} - 1),
        b = beta + sigma_beta z_b,   t = T + sigma_t_k z_t.

    Weighting by column, not by each layer's share of the pivot emission, keeps cold layers faint
    as they are (a share of the 353 GHz emission fixed for arbitrarily cold dust diverges at low
    frequency).  Integrated by ``points``-node probabilists' Gauss-Hermite quadrature in each
    spread; the caller keeps ``T - z_max sigma_t_k`` positive (:class:`fgbias.config.DustSim`
    checks > 2 K).  To second order in the spreads this is the moment expansion of Chluba, Hill &
    Abitbol (2017); the quadrature keeps every order.  ``beta``, ``temperature_k`` may be arrays.
    """
    from numpy.polynomial.hermite_e import hermegauss

    z, w = hermegauss(int(points))
    w = w / w.sum()
    zb, wb = (z, w) if sigma_beta > 0 else (np.zeros(1), np.ones(1))
    zt, wt = (z, w) if sigma_t_k > 0 else (np.zeros(1), np.ones(1))
    beta = np.asarray(beta, dtype=float)
    t = np.asarray(temperature_k, dtype=float)
    num = den = 0.0
    for a, wa in zip(zb, wb):
        for c, wc in zip(zt, wt):
            b, tt = beta + sigma_beta * a, t + sigma_t_k * c
            num = num + wa * wc * power_law(nu_ghz, nu0_ghz, b) * _planck_rj_shape(nu_ghz, tt)
            den = den + wa * wc * _planck_rj_shape(nu0_ghz, tt)
    return num / den


#: Finkbeiner, Davis & Schlegel (1999) model 7 parameters, and their reference frequency.
FDS_MODEL7 = {
    "alpha1": 1.5,
    "alpha2": 2.6,
    "f1": 0.0309,
    "q1_over_q2": 11.2,
    "t2": 16.4,
    "nu_ref_ghz": 3000.0,
}


def fds_t1(t2, alpha1=1.5, alpha2=2.6, q1_over_q2=11.2, nu_ref_ghz=3000.0):
    """Temperature of the cold FDS component from the hot one (FDS99 energy balance).

    Both grain species absorb the same interstellar radiation field, so they emit equal power
    per unit optical absorption: ``q_i * integral (nu/nu_ref)^alpha_i B_nu(T_i) dnu`` is the
    same for i = 1, 2. With ``integral x^(3+a)/(e^x-1) dx = zeta(4+a) Gamma(4+a)``::

        T1^(4+a1) = (q2/q1) [zeta(4+a2) Gamma(4+a2) / zeta(4+a1) Gamma(4+a1)]
                    (h nu_ref / k)^(a1-a2) T2^(4+a2)

    For model 7 and T2 = 16.4 K this gives T1 = 9.62 K.
    """
    hk = H_OVER_K_GHZ * nu_ref_ghz
    ratio = (_zeta(4 + alpha2) * _gamma(4 + alpha2)) / (_zeta(4 + alpha1) * _gamma(4 + alpha1))
    t2 = np.asarray(t2, dtype=float)
    return (ratio / q1_over_q2 * hk ** (alpha1 - alpha2) * t2 ** (4 + alpha2)) ** (1.0 / (4 + alpha1))


def _fds_intensity_shape(nu_ghz, t2, alpha1, alpha2, f1, q1_over_q2, nu_ref_ghz):
    """FDS99 eq. (6) intensity up to a constant, divided by nu^2 (so antenna temperature)."""
    t1 = fds_t1(t2, alpha1, alpha2, q1_over_q2, nu_ref_ghz)
    nu = np.asarray(nu_ghz, dtype=float)
    cold = f1 * q1_over_q2 * (nu / nu_ref_ghz) ** alpha1 * _planck_rj_shape(nu, t1)
    warm = (1.0 - f1) * (nu / nu_ref_ghz) ** alpha2 * _planck_rj_shape(nu, t2)
    return cold, warm


def two_component_dust(
    nu_ghz,
    nu0_ghz,
    t2=FDS_MODEL7["t2"],
    alpha1=FDS_MODEL7["alpha1"],
    alpha2=FDS_MODEL7["alpha2"],
    f1=FDS_MODEL7["f1"],
    q1_over_q2=FDS_MODEL7["q1_over_q2"],
    nu_ref_ghz=FDS_MODEL7["nu_ref_ghz"],
):
    """Two-component dust of Finkbeiner, Davis & Schlegel (1999), in antenna temperature.

    ``I_nu ∝ f1 (q1/q2) (nu/nu_ref)^a1 B_nu(T1) + (1 - f1) (nu/nu_ref)^a2 B_nu(T2)`` with
    ``nu_ref = 3000 GHz`` and ``T1`` from :func:`fds_t1`; defaults are their model 7
    (a1 = 1.5, a2 = 2.6, f1 = 0.0309, q1/q2 = 11.2, T2 = 16.4 K, so T1 = 9.62 K).
    Normalized to 1 at ``nu0_ghz``.
    """
    c, w = _fds_intensity_shape(nu_ghz, t2, alpha1, alpha2, f1, q1_over_q2, nu_ref_ghz)
    c0, w0 = _fds_intensity_shape(nu0_ghz, t2, alpha1, alpha2, f1, q1_over_q2, nu_ref_ghz)
    return (c + w) / (c0 + w0)


def free_free(nu_ghz, nu0_ghz, beta=-2.14):
    """Free-free emission as a power law in antenna temperature (index about -2.14)."""
    return power_law(nu_ghz, nu0_ghz, beta)


@lru_cache(maxsize=1)
def _spdust_table() -> tuple[np.ndarray, np.ndarray]:
    """SpDust2 CNM emissivity shipped with the package: (nu [GHz], j_nu [arbitrary])."""
    with resources.files("fgbias.data").joinpath("spdust2_emissivity.txt").open() as fh:
        table = np.loadtxt(fh, comments="#")
    return table[:, 0], table[:, 1]


def spinning_dust(nu_ghz, nu0_ghz, nu_peak_ghz=30.0):
    """Spinning dust (AME) from the SpDust2 emissivity table, in antenna temperature.

    ``T_RJ ∝ j_nu / nu^2``, interpolated in log-log, with the table (peaked near 30 GHz)
    shifted in frequency by ``nu_peak/30`` as PySM does. Normalized to 1 at ``nu0_ghz``.
    ``nu_peak_ghz`` broadcasts like the other arguments (a free peak frequency on a grid).
    """
    nu_tab, j_tab = _spdust_table()
    shift = 30.0 / np.asarray(nu_peak_ghz, dtype=float)
    lx, ly = np.log(nu_tab), np.log(j_tab)

    def log_t(nu):
        nu = np.asarray(nu, dtype=float)
        return np.interp(np.log(nu * shift), lx, ly) - 2.0 * np.log(nu)

    return np.exp(log_t(nu_ghz) - log_t(nu0_ghz))
