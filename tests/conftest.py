"""Shared fixtures of the test suite.

``test_data``: the folder ``tests/data`` of reference data fgbias did not make (HEALPix's pixel
window table, the SpDust2 table, WMAP 7-year maps), copied from the project's ``../shared`` by
``scripts/make_test_data.py`` (provenance: ``tests/data/PROVENANCE.md``), so the suite runs on a
fresh clone. ``pysm2``: the PySM 2 benchmark maps' Stokes fields that the tests use, from the
same folder.

``ref``: independent reference implementations (astropy, scipy quadrature) of physics that
several test files compare against.

``sim_dir``: one ``fgbias simulate --test 1 --r 0.1 --seed 3 --out DIR`` run through the CLI entry
point, shared by the tests that read the written folder (noise, truth, reproducibility).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import astropy.units as u
import numpy as np
import pytest
from astropy.modeling.physical_models import BlackBody
from scipy import constants as sc
from scipy.integrate import quad
from scipy.optimize import brentq

ROOT = Path(__file__).resolve().parents[1]
TEST_DATA = ROOT / "tests" / "data"

#: The run that ``sim_dir`` writes (Nside 16, the simulator's default).
SIM_ARGS = ("--test", "1", "--r", "0.1", "--seed", "3")


def run_cli(argv: list[str]) -> int:
    """Run the fgbias command in-process and return its exit status."""
    from fgbias.cli import main

    return main([str(a) for a in argv])


@pytest.fixture(scope="session")
def test_data() -> Path:
    return TEST_DATA


def read_pysm2(name: str, fields: str = "IQU") -> np.ndarray:
    """Stokes ``fields`` of the PySM 2 map ``shared/data/pysm2/<name>_64.fits`` (Nside 64, RING,
    uK_RJ), as float64 rows: the file's float32 values, kept bit for bit in
    ``tests/data/pysm2_nside64.npz`` (only the fields some test reads are kept; another one is a
    KeyError: add it to ``scripts/make_test_data.py``)."""
    with np.load(TEST_DATA / "pysm2_nside64.npz") as z:
        return np.stack([z[f"{name}_64_{s}"].astype(np.float64) for s in fields])


@pytest.fixture(scope="session")
def pysm2():
    return read_pysm2


@pytest.fixture(scope="session")
def sim_args() -> tuple[str, ...]:
    return SIM_ARGS


@pytest.fixture(scope="session")
def sim_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "run1"
    assert run_cli(["simulate", *SIM_ARGS, "--out", out]) == 0
    return out


# --------------------------------------------------------------------------- references


def blackbody(nu_ghz, t_k) -> np.ndarray:
    """B_nu(T) from astropy, as a plain array (erg s^-1 cm^-2 Hz^-1 sr^-1)."""
    return BlackBody(temperature=t_k * u.K)(np.asarray(nu_ghz, dtype=float) * u.GHz).value


def cmb_to_rj(nu_ghz: float) -> float:
    """dT_RJ/dT_CMB: 1 K_CMB fluctuation -> intensity -> K_RJ, through astropy's equivalencies."""
    nu = float(nu_ghz) * u.GHz
    i = (1.0 * u.K).to(u.MJy / u.sr, equivalencies=u.thermodynamic_temperature(nu, T_cmb=2.7255 * u.K))
    return float(i.to(u.K, equivalencies=u.brightness_temperature(nu)).value)


def fds_t1_by_quadrature(t2: float, a1: float, a2: float, q1_over_q2: float, nu_ref: float = 3000.0) -> float:
    """Cold temperature from FDS99's energy balance, integrated numerically (not the closed form).

    Both species absorb the same radiation field and emit what they absorb:
    q1 ∫ (nu/nu_ref)^a1 B_nu(T1) dnu = q2 ∫ (nu/nu_ref)^a2 B_nu(T2) dnu.
    """
    def power(t: float, a: float) -> float:
        # nu in GHz; B_nu up to the constant 2h/c^2, which cancels in the balance
        kth = sc.k * t / sc.h / 1e9  # k T / h in GHz
        f = lambda nu: (nu / nu_ref) ** a * nu**3 / np.expm1(nu / kth)  # noqa: E731
        return quad(f, 0.0, 60.0 * kth, limit=400, epsabs=0.0, epsrel=1e-13)[0]

    target = power(t2, a2) / q1_over_q2
    return brentq(lambda t1: power(t1, a1) - target, 2.0, t2, xtol=1e-13, rtol=1e-14)


def fds_sed(nu, nu0, t2=16.4, a1=1.5, a2=2.6, f1=0.0309, q=11.2) -> np.ndarray:
    """FDS99 eq. (6) in antenna temperature (I_nu / nu^2), normalized at nu0, from astropy's
    B_nu and the quadrature T1."""
    t1 = fds_t1_by_quadrature(t2, a1, a2, q)

    def intensity(x):
        return f1 * q * (x / 3000.0) ** a1 * blackbody(x, t1) + (1 - f1) * (x / 3000.0) ** a2 * blackbody(x, t2)

    return intensity(nu) / intensity(nu0) * (nu0 / np.asarray(nu, dtype=float)) ** 2


#: Planck Bluebook (ESA-SCI(2005)1) Table 1.1, polarization, 14 months:
#: channel name -> (frequency GHz, Delta T / T per FWHM-side pixel, FWHM arcmin)
BLUEBOOK = {
    "P030": (30.0, 2.8e-6, 33.0),
    "P044": (44.0, 3.9e-6, 24.0),
    "P070": (70.0, 6.7e-6, 14.0),
    "P100": (100.0, 4.0e-6, 10.0),
    "P143": (143.0, 4.2e-6, 7.1),
    "P217": (217.0, 9.8e-6, 5.0),
    "P353": (353.0, 29.8e-6, 5.0),
}


def bluebook_sigma(name: str, nside: int = 16) -> float:
    """Per-pixel white-noise sigma in Q and U, uK_CMB: (Delta T/T) T_CMB FWHM / sqrt(4 pi / N_pix)."""
    _, dtt, fwhm = BLUEBOOK[name]
    pixel_arcmin = np.degrees(np.sqrt(4 * np.pi / (12 * nside**2))) * 60
    return float(dtt * 2.7255e6 * fwhm / pixel_arcmin)


@pytest.fixture(scope="session")
def ref() -> SimpleNamespace:
    return SimpleNamespace(blackbody=blackbody, cmb_to_rj=cmb_to_rj, fds_t1=fds_t1_by_quadrature, fds_sed=fds_sed,
                           bluebook=BLUEBOOK, bluebook_sigma=bluebook_sigma)
