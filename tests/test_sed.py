"""fgbias.sed: every SED against an independent evaluation.

References: astropy's Planck function (``astropy.modeling.physical_models.BlackBody``), the
FDS99 energy balance integrated numerically with ``scipy.integrate.quad`` (not the zeta/Gamma
closed form fgbias uses), the PySM 2 free-free maps and the SpDust2 table of ``shared/data/pysm2``
(copied to ``tests/data``: conftest ``pysm2``, ``test_data``) interpolated with scipy. All SEDs are antenna-temperature (K_RJ) scalings, i.e. intensity / nu^2.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import interp1d

from fgbias import sed, units

NU = np.array([5.0, 23.0, 30.0, 44.0, 70.0, 100.0, 143.0, 217.0, 353.0, 545.0, 857.0])



def test_cmb_is_the_unit_conversion() -> None:
    np.testing.assert_array_equal(sed.cmb(NU), units.cmb_to_rj(NU))


def test_power_law_and_broadcasting() -> None:
    beta = np.array([-3.1, -3.0, -2.9])
    got = sed.power_law(NU[None, :], 23.0, beta[:, None])
    assert got.shape == (3, NU.size)
    np.testing.assert_allclose(got, np.exp(beta[:, None] * np.log(NU[None, :] / 23.0)), rtol=1e-13)
    assert sed.power_law(23.0, 23.0, -3.0) == 1.0


def test_curved_power_law() -> None:
    # C = 0 is the power law, exactly
    np.testing.assert_allclose(sed.curved_power_law(NU, 23.0, -3.0, 0.0), sed.power_law(NU, 23.0, -3.0), rtol=1e-14)
    # local index d ln T / d ln nu = beta + 2 C ln(nu/nu0), by a central finite difference
    # (exact up to rounding for a parabola in ln nu; h = 1e-4 -> rounding ~ 1e-12 / h = 1e-8)
    beta, c, h = -3.0, -0.3, 1e-4
    lnu = np.log(NU)
    fd = (np.log(sed.curved_power_law(np.exp(lnu + h), 23.0, beta, c))
          - np.log(sed.curved_power_law(np.exp(lnu - h), 23.0, beta, c))) / (2 * h)
    np.testing.assert_allclose(fd, beta + 2 * c * np.log(NU / 23.0), atol=1e-7)
    # the steepening test C relies on: local index -3 + 2 (-0.3) ln(100/23) = -3.88 at 100 GHz
    assert fd[NU == 100.0][0] == pytest.approx(-3.0 - 0.6 * np.log(100 / 23), abs=1e-7)


@pytest.mark.parametrize("beta,temp", [(1.5, 19.6), (1.6, 16.4), (2.0, 9.0)])
def test_modified_blackbody_against_astropy(beta: float, temp: float, ref) -> None:
    # T_RJ ∝ I_nu / nu^2 = nu^beta B_nu(T) / nu^2, normalized at 353 GHz; float64 rounding only
    want = (NU / 353.0) ** beta * ref.blackbody(NU, temp) / ref.blackbody(353.0, temp) * (353.0 / NU) ** 2
    np.testing.assert_allclose(sed.modified_blackbody(NU, 353.0, beta, temp), want, rtol=1e-10)


def test_modified_blackbody_hot_limit() -> None:
    # T -> infinity: the Planck factor tends to the RJ law, the mbb to the power law; the first
    # correction is -(x - x0)/2 with x = h nu / k T ~ 1.7e-5 at 353 GHz and T = 1e6 K
    np.testing.assert_allclose(sed.modified_blackbody(NU, 353.0, 1.5, 1e6), sed.power_law(NU, 353.0, 1.5), rtol=2e-5)


def test_fds_t1_energy_balance(ref) -> None:
    t1 = ref.fds_t1(16.4, 1.5, 2.6, 11.2)
    assert t1 == pytest.approx(9.62, abs=0.005)  # FDS99 Table 3, model 7: T1 = 9.6 K
    assert float(sed.fds_t1(16.4)) == pytest.approx(t1, rel=1e-9)
    # another point of the relation, off the default (checks the exponents, not just one number)
    assert float(sed.fds_t1(20.0, 1.67, 2.70, 13.0)) == pytest.approx(ref.fds_t1(20.0, 1.67, 2.70, 13.0), rel=1e-9)


def test_two_component_dust_formula(ref) -> None:
    # T1 from the quadrature agrees with the closed form to ~1e-10, which moves the SED by less
    # than that times x1 = h nu / k T1 (< 4.3 at 857 GHz): 1e-8 is a safe bound
    np.testing.assert_allclose(sed.two_component_dust(NU, 353.0), ref.fds_sed(NU, 353.0), rtol=1e-8)
    assert sed.two_component_dust(353.0, 353.0) == pytest.approx(1.0, rel=1e-15)
    # with f1 = 0 only the warm species is left: a modified black body (alpha2, T2)
    np.testing.assert_allclose(sed.two_component_dust(NU, 353.0, f1=0.0), sed.modified_blackbody(NU, 353.0, 2.6, 16.4),
                               rtol=1e-12)


def test_free_free_index_against_pysm(pysm2) -> None:
    i30, i100 = pysm2("check4freef_30p0", "I")[0], pysm2("check4freef_100p0", "I")[0]
    assert np.all(i30 > 0)
    index = np.log(i100 / i30) / np.log(100.0 / 30.0)
    # float32 maps: relative rounding 6e-8 per map -> 1e-7 on the index; 1e-5 leaves margin
    np.testing.assert_allclose(index, -2.14, atol=1e-5)
    ratio = float(np.median(i100 / i30))
    assert sed.free_free(100.0, 30.0) == pytest.approx(ratio, rel=1e-5)
    from fgbias.config import FreeFreeModel, FreeFreeSim

    assert FreeFreeSim().beta == FreeFreeModel().beta == -2.14


def _spdust_reference(test_data):
    table = np.loadtxt(test_data / "spdust2_emissivity.txt")  # shared/data/pysm2/emissivity.txt
    return table[:, 0], table[:, 1]


def test_spinning_dust_against_table(test_data) -> None:
    nu_tab, j_tab = _spdust_reference(test_data)
    # at the table's own nodes no interpolation is involved: T_RJ ∝ j_nu / nu^2 exactly
    idx = np.searchsorted(nu_tab, [5.0, 10.0, 20.0, 30.0, 44.0, 70.0, 100.0, 143.0, 200.0])
    nodes, j_nodes = nu_tab[idx], j_tab[idx]
    i0 = np.searchsorted(nu_tab, 30.0)
    got = sed.spinning_dust(nodes, nu_tab[i0])
    np.testing.assert_allclose(got, j_nodes / j_tab[i0] * (nu_tab[i0] / nodes) ** 2, rtol=1e-10)
    # between nodes: linear interpolation in (ln nu, ln j), done with scipy
    lnj = interp1d(np.log(nu_tab), np.log(j_tab))
    ref = np.exp(lnj(np.log(NU[NU < 500])) - lnj(np.log(30.0))) * (30.0 / NU[NU < 500]) ** 2
    np.testing.assert_allclose(sed.spinning_dust(NU[NU < 500], 30.0), ref, rtol=1e-10)


def test_spinning_dust_peak(test_data) -> None:
    nu_tab, j_tab = _spdust_reference(test_data)
    grid = np.geomspace(5.0, 300.0, 4000)  # spacing 0.1% in frequency
    t_rj = sed.spinning_dust(grid, 30.0)
    # j_nu (intensity, the quantity SpDust2 tabulates) peaks near 30 GHz for the CNM table
    assert nu_tab[np.argmax(j_tab)] == pytest.approx(30.0, abs=0.5)
    assert grid[np.argmax(t_rj * grid**2)] == pytest.approx(nu_tab[np.argmax(j_tab)], rel=2e-3)
    # in antenna temperature the extra nu^-2 moves the peak down, to the table's argmax of j/nu^2
    # (17.4 GHz), and above it T_RJ falls monotonically: physically right for a j_nu peaked at 30
    assert grid[np.argmax(t_rj)] == pytest.approx(nu_tab[np.argmax(j_tab / nu_tab**2)], rel=2e-3)
    assert 15.0 < grid[np.argmax(t_rj)] < 20.0
    above = grid > 20.0
    assert np.all(np.diff(t_rj[above]) < 0)
    # a peak frequency of 60 GHz shifts the emissivity in frequency (PySM's convention)
    shifted = sed.spinning_dust(grid, 30.0, nu_peak_ghz=60.0)
    assert grid[np.argmax(shifted * grid**2)] == pytest.approx(2 * nu_tab[np.argmax(j_tab)], rel=2e-3)
