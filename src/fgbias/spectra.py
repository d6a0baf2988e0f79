"""CMB angular power spectra and HEALPix pixel windows: the theory side of the pipeline.

Spectra
-------
The CMB skies are drawn from, and the pixel likelihood is evaluated with, the angular power
spectra ``C_ell`` (not ``D_ell``) in ``uK_CMB^2`` of a flat LCDM model, the WMAP7+BAO+H0
mean of Komatsu et al. (2011), see :func:`fiducial_cosmology`.  Two parameters vary:

* the optical depth to reionization ``tau``, at fixed ``A_s exp(-2 tau)`` (equal to its value
  at ``tau = 0.1``), i.e. at fixed temperature power at the first acoustic peak
  (``ell = 220``) as in the paper;
* the tensor-to-scalar ratio ``r`` at the pivot ``k = 0.002 Mpc^-1`` (the WMAP convention),
  with tensor index ``n_t = 0`` so that ``C_ell`` is exactly linear in ``r``::

      C_ell(r, tau) = scalar_lensed(tau) + r * tensor_r1(tau)

  (the inflationary consistency relation ``n_t = -r/8`` would make the tensor shape depend on
  ``r``, hence ``C_ell`` non-linear in ``r``; at ``r = 0.1`` it would change the tensor
  spectra by about 1.5 per cent over ``ell = 2..100``, well below the errors on ``r`` here).

The package ships a grid of these spectra (``fgbias/data/cmb_spectra.h5``, made by
``scripts/make_cmb_spectra.py`` with CAMB): lensed scalar TT, EE, BB, TE and unlensed tensor
spectra at ``r = 1``, for ``tau = 0.03, 0.035, ..., 0.20`` and ``ell = 0..300``.  Other values
of ``tau`` or another cosmology are computed at run time with CAMB (:func:`compute_with_camb`,
optional dependency ``pip install fgbias[camb]``); the script calls the same function, so
there is one implementation.

Between the grid values (issue 21): ``scalar_tensor(tau, interpolate=True)`` interpolates the
shipped ``C_ell(tau)`` in ``tau``, one not-a-knot cubic spline per spectrum and multipole
through the 35 nodes (the nodes themselves are returned unchanged).  At LiteBIRD-class noise the
tau posterior is ~0.002 wide, below the grid step, so the likelihood needs spectra at any
``tau`` of ``[0.03, 0.20]``, and a CAMB run (~2 s) per point would cost more than the point.
Measured against CAMB (the installed version reproduces the shipped nodes to < 1e-15) at 14
off-grid values from 0.031 to 0.1975 (midpoints of intervals, and 0.101), for ``2 <= ell <= 64``
(the band limit at Nside 16), worst over scalar EE and BB and tensor EE and BB:

* ``tau >= 0.05``: relative error at most 1.2e-4 (:data:`INTERPOLATION_RTOL`; scalar EE 4e-5 ..
  3e-6, tensor EE <= 1e-4, tensor BB <= 4e-6, lensed BB <= 7e-6);
* ``0.03 <= tau < 0.05``: at most 1.0e-3 (:data:`INTERPOLATION_RTOL_LOW`; scalar EE at
  ``ell = 7-12`` and tensor EE at ``ell = 2-5``, where the bump moves fastest).  Splines of
  ``ln C_ell``, of ``C_ell / tau^2``, in ``ln tau`` or ``sqrt tau``, and quintic or septic
  splines were no better (1.1e-3 to 3.5e-3 worst), and CAMB itself is not smooth there at
  that level: its tensor EE at ``ell = 2`` jitters by 5e-4 between values 0.0005 apart near
  ``tau = 0.044``.  A finer shipped grid below 0.05 would be the remedy.

Induced ln L error (``tests/test_spectra.py``; dense likelihood at LiteBIRD-class noise,
Nside 8 at 0.01 uK and Nside 16 at 0.02 uK per pixel, 74% mask, CAMB spectra at the off-grid
tau against interpolated ones): |Delta ln L| <= 1.6e-4 at tau = 0.101, 0.1025, 0.1275 and
0.1975, against the likelihoods' tolerance of 0.01; at tau = 0.0325 it is 1.4e-3 (Nside 8)
and 7.3e-3 (Nside 16), close to that tolerance, so posteriors below tau = 0.05 carry that
caveat (a likelihood summary's ``grid`` says ``spectra_interpolated`` and ``spectra_rtol``).
Outside ``[0.03, 0.20]`` nothing is extrapolated: a :class:`ConfigError` names the range.

Lensing amplitude
-----------------
``A_lens`` scales the lensing B modes: the lensed scalar spectra are used with
``BB -> A_lens BB`` (``A_lens = 1``: no delensing; ``0.3``: 70% of the lensing B power removed),
TT, EE and TE unchanged.  At ``r = 0`` the scalar BB is lensing alone (the lensed scalar BB of
CAMB), so this is the usual template-delensing parametrization.  EE keeps its lensed value:
lensing changes EE by at most 2% at ``ell <= 64`` (in the trough near ``ell = 23``, which it
fills; CAMB's lensed against unlensed EE at ``tau = 0.1``), so the delensed EE would differ by
up to ``2% x (1 - A_lens)`` there, which this parametrization leaves out.  The simulator (:mod:`fgbias.sky.cmb`)
and the likelihood's signal covariance (:mod:`fgbias.likelihood.pixlike`) both take their
spectra from :func:`scalar_tensor` with the same ``a_lens``, which keeps them consistent.

Band limit and windows
----------------------
The harmonic band limit of the project is ``lmax = 4 Nside`` (:func:`lmax_for_nside`); the
simulation and the likelihood both use it.  The HEALPix pixel window is applied to E and B
(polarization window, :func:`pixel_window`); no beam is applied: the paper applies no beam or
smoothing.  The windows are HEALPix's own tables (healpy 1.14.0 package data, shipped as
``fgbias/data/pixel_windows.h5`` because recent healpy downloads them on first use).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from importlib.resources import as_file, files
from typing import Any

import numpy as np

from fgbias.errors import ConfigError
from fgbias.units import T_CMB

#: Unit of every C_ell in this module.
UNIT = "uK_CMB^2"
#: Column order of the shipped arrays.
COLUMNS = ("TT", "EE", "BB", "TE")
#: Highest multipole shipped in ``cmb_spectra.h5``.
LMAX_STORE = 300
#: Optical depth at which ``A_s`` is quoted; ``A_s exp(-2 tau)`` is held at its value here.
FIDUCIAL_TAU = 0.1
#: CAMB accuracy: lensed scalar spectra need the lensing potential well beyond LMAX_STORE.
CAMB_LMAX = 2500
CAMB_LENS_POTENTIAL_ACCURACY = 1
#: Highest multipole of the tensor transfer functions (CAMB default 600; tensors die by ell~300).
CAMB_MAX_L_TENSOR = 600
CAMB_MAX_ETA_K_TENSOR = 1200.0
#: Nside values whose pixel windows are shipped.
SHIPPED_NSIDES = (4, 8, 16, 32, 64)

_TAU_MATCH = 1e-9  # how close a requested tau must be to a grid value [dimensionless]
#: Largest relative error of the tau interpolation against CAMB for ``2 <= ell <= 64``, for
#: ``tau >= LOW_TAU`` and below it (module docstring); ``tests/test_spectra.py`` checks both.
INTERPOLATION_RTOL = 2e-4
INTERPOLATION_RTOL_LOW = 1.5e-3
LOW_TAU = 0.05

_SPECTRA_FILE = "cmb_spectra.h5"
_WINDOW_FILE = "pixel_windows.h5"

# WMAP7+BAO+H0 mean, Komatsu et al. (2011) Table 1.  Massless neutrinos and Y_p = 0.24 are the
# WMAP7 LCDM assumptions; T_CMB is the project's value (WMAP7 used 2.725 K, a 4e-4 change).
_FIDUCIAL: dict[str, Any] = {
    "ombh2": 0.02255,
    "omch2": 0.1126,
    "H0": 70.4,
    "omk": 0.0,
    "ns": 0.968,
    "nrun": 0.0,
    "As_fid": 2.430e-9,
    "tau_fid": FIDUCIAL_TAU,
    "pivot_scalar": 0.002,
    "pivot_tensor": 0.002,
    "nt": 0.0,
    "mnu": 0.0,
    "nnu": 3.046,
    "YHe": 0.24,
    "TCMB": T_CMB,
}

_COSMOLOGY_DOC = {
    "ombh2": "physical baryon density Omega_b h^2",
    "omch2": "physical cold dark matter density Omega_c h^2",
    "H0": "Hubble constant [km/s/Mpc]",
    "omk": "curvature density (0 = flat)",
    "ns": "scalar spectral index at pivot_scalar",
    "nrun": "running of the scalar index",
    "As_fid": "scalar amplitude at pivot_scalar for tau = tau_fid; "
    "A_s(tau) = As_fid * exp(2 (tau - tau_fid)) keeps A_s exp(-2 tau) fixed",
    "tau_fid": "optical depth at which As_fid is quoted",
    "pivot_scalar": "scalar pivot [Mpc^-1]",
    "pivot_tensor": "tensor pivot [Mpc^-1]; r = P_t / P_s at this k (WMAP convention)",
    "nt": "tensor spectral index (0: C_ell exactly linear in r)",
    "mnu": "sum of neutrino masses [eV] (0: massless, the WMAP7 LCDM assumption)",
    "nnu": "effective number of neutrino species",
    "YHe": "primordial helium mass fraction (WMAP7 value)",
    "TCMB": "CMB monopole temperature [K]",
}


@dataclass(frozen=True, eq=False)
class CMBSpectra:
    """CMB angular power spectra on ``ell = 0..lmax``.

    Parameters
    ----------
    ell : numpy.ndarray of int, shape (lmax+1,)
        Multipoles ``0, 1, ..., lmax``.
    tt, ee, bb, te : numpy.ndarray of float, shape (lmax+1,)
        ``C_ell`` (not ``D_ell``) in ``uK_CMB^2``; zero at ``ell = 0, 1``.
    r : float
        Tensor-to-scalar ratio at ``k = 0.002 Mpc^-1`` these spectra include (for a tensor-only
        spectrum, the ``r`` it was computed for).
    tau : float
        Optical depth to reionization.
    """

    ell: np.ndarray
    tt: np.ndarray
    ee: np.ndarray
    bb: np.ndarray
    te: np.ndarray
    r: float
    tau: float

    def __post_init__(self) -> None:
        ell = np.asarray(self.ell)
        if ell.ndim != 1 or ell.size < 1 or not np.array_equal(ell, np.arange(ell.size)):
            raise ConfigError(f"CMBSpectra: ell must be 0..lmax, got shape {ell.shape}")
        object.__setattr__(self, "ell", _readonly(ell.astype(np.int64, copy=False)))
        for name in ("tt", "ee", "bb", "te"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != ell.shape:
                raise ConfigError(
                    f"CMBSpectra: {name} has shape {arr.shape}, expected {ell.shape}"
                )
            object.__setattr__(self, name, _readonly(arr))
        object.__setattr__(self, "r", float(self.r))
        object.__setattr__(self, "tau", float(self.tau))

    @property
    def lmax(self) -> int:
        """Highest multipole held."""
        return int(self.ell[-1])

    def truncate(self, lmax: int) -> CMBSpectra:
        """The same spectra on ``ell = 0..lmax``.

        Parameters
        ----------
        lmax : int
            New highest multipole, ``0 <= lmax <= self.lmax``.
        """
        if not 0 <= lmax <= self.lmax:
            raise ConfigError(f"truncate: lmax={lmax} outside 0..{self.lmax}")
        n = lmax + 1
        return CMBSpectra(
            self.ell[:n], self.tt[:n], self.ee[:n], self.bb[:n], self.te[:n], self.r, self.tau
        )

    def as_array(self) -> np.ndarray:
        """Spectra stacked as shape ``(4, lmax+1)`` in the order TT, EE, BB, TE [uK_CMB^2]."""
        return np.stack([self.tt, self.ee, self.bb, self.te])


def _readonly(arr: np.ndarray) -> np.ndarray:
    # Instances come out of lru_caches and are shared between callers; forbid in-place edits.
    arr = np.array(arr, copy=True)
    arr.setflags(write=False)
    return arr


def _from_array(cl: np.ndarray, r: float, tau: float) -> CMBSpectra:
    cl = np.asarray(cl, dtype=np.float64)
    return CMBSpectra(np.arange(cl.shape[1]), cl[0], cl[1], cl[2], cl[3], r, tau)


def fiducial_cosmology() -> dict[str, Any]:
    """Parameters of the shipped spectra: WMAP7+BAO+H0 mean LCDM (Komatsu et al. 2011).

    Returns
    -------
    dict
        A fresh copy; keys ``ombh2, omch2, H0 [km/s/Mpc], omk, ns, nrun, As_fid, tau_fid,
        pivot_scalar [Mpc^-1], pivot_tensor [Mpc^-1], nt, mnu [eV], nnu, YHe, TCMB [K]``.
        The scalar amplitude at optical depth ``tau`` is
        ``As_fid * exp(2 (tau - tau_fid))``.
    """
    return dict(_FIDUCIAL)


def cosmology_description() -> dict[str, str]:
    """One-line meaning and unit of each key of :func:`fiducial_cosmology`."""
    return dict(_COSMOLOGY_DOC)


def camb_settings() -> dict[str, Any]:
    """CAMB accuracy settings used for the shipped grid and by :func:`compute_with_camb`."""
    return {
        "lmax": CAMB_LMAX,
        "lens_potential_accuracy": CAMB_LENS_POTENTIAL_ACCURACY,
        "max_l_tensor": CAMB_MAX_L_TENSOR,
        "max_eta_k_tensor": CAMB_MAX_ETA_K_TENSOR,
        "NonLinear": "NonLinear_lens (set by set_for_lmax with lens_potential_accuracy=1)",
        "reionization": "CAMB TanhReionization, delta_redshift=0.5, helium reionization at z=3.5",
        "lensed": "scalar spectra lensed; tensor spectra unlensed",
    }


def scalar_amplitude(tau: float, cosmology: dict[str, Any] | None = None) -> float:
    """Scalar amplitude ``A_s`` at the scalar pivot that keeps ``A_s exp(-2 tau)`` fixed.

    Parameters
    ----------
    tau : float
        Optical depth to reionization.
    cosmology : dict, optional
        Overrides of :func:`fiducial_cosmology` (only ``As_fid`` and ``tau_fid`` matter).
    """
    cosmo = _merged_cosmology(cosmology)
    return float(cosmo["As_fid"] * math.exp(2.0 * (tau - cosmo["tau_fid"])))


def _merged_cosmology(cosmology: dict[str, Any] | None) -> dict[str, Any]:
    cosmo = fiducial_cosmology()
    if cosmology:
        unknown = sorted(set(cosmology) - set(cosmo))
        if unknown:
            raise ConfigError(
                f"unknown cosmology parameter(s) {unknown}; known: {sorted(cosmo)}"
            )
        for key, value in cosmology.items():
            try:
                cosmo[key] = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"cosmology parameter {key}={value!r} is not a number") from None
    return cosmo


def _check_tau(tau: float) -> float:
    tau = float(tau)
    if not (math.isfinite(tau) and 0.0 < tau < 1.0):
        raise ConfigError(f"optical depth tau={tau} must be finite and in (0, 1)")
    return tau


def check_a_lens(a_lens: float, what: str = "A_lens") -> float:
    """``a_lens`` as a float, or ConfigError unless it is finite and >= 0 (1 = no delensing)."""
    try:
        value = float(a_lens)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be a number >= 0 (1 = no delensing), got {a_lens!r}") from None
    if isinstance(a_lens, bool) or not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{what} must be a finite number >= 0 (1 = no delensing), got {a_lens!r}")
    return value


def _check_r(r: float) -> float:
    r = float(r)
    if not (math.isfinite(r) and r >= 0.0):
        raise ConfigError(f"tensor-to-scalar ratio r={r} must be finite and >= 0")
    return r


def compute_with_camb(
    tau: float,
    cosmology: dict[str, Any] | None = None,
    *,
    tensor_r: float = 1.0,
    lmax: int = LMAX_STORE,
) -> tuple[CMBSpectra, CMBSpectra]:
    """Lensed scalar and tensor spectra from CAMB, at run time.

    This is the single implementation behind the shipped grid (``scripts/make_cmb_spectra.py``
    calls it for every grid value of ``tau``).

    Parameters
    ----------
    tau : float
        Optical depth to reionization; ``A_s = As_fid exp(2 (tau - tau_fid))``.
    cosmology : dict, optional
        Overrides of :func:`fiducial_cosmology` (same keys).
    tensor_r : float, optional
        Tensor-to-scalar ratio of the returned tensor spectra (default 1).  With ``n_t = 0``
        the result is ``tensor_r`` times the ``r = 1`` spectra.
    lmax : int, optional
        Highest multipole returned (default 300, at most ``CAMB_LMAX``).

    Returns
    -------
    scalar, tensor : CMBSpectra
        Lensed scalar spectra (``r = 0``) and unlensed tensor spectra (``r = tensor_r``),
        ``C_ell`` in ``uK_CMB^2``.

    Raises
    ------
    ConfigError
        If CAMB is not installed, a parameter is invalid, or CAMB rejects the cosmology.
    """
    tau = _check_tau(tau)
    tensor_r = _check_r(tensor_r)
    if tensor_r == 0.0:
        # CAMB skips tensors at r = 0; the tensor part is then exactly zero.
        raise ConfigError("compute_with_camb: tensor_r=0 gives no tensor spectra; use r > 0")
    if not 2 <= int(lmax) <= CAMB_LMAX:
        raise ConfigError(f"compute_with_camb: lmax={lmax} outside 2..{CAMB_LMAX}")
    lmax = int(lmax)
    cosmo = _merged_cosmology(cosmology)
    try:
        import camb
    except ImportError:
        raise ConfigError(
            "CAMB is needed to compute spectra off the shipped grid: pip install fgbias[camb]"
        ) from None

    try:
        pars = camb.CAMBparams()
        pars.set_cosmology(
            H0=cosmo["H0"],
            ombh2=cosmo["ombh2"],
            omch2=cosmo["omch2"],
            omk=cosmo["omk"],
            mnu=cosmo["mnu"],
            nnu=cosmo["nnu"],
            num_massive_neutrinos=1 if cosmo["mnu"] > 0 else 0,
            YHe=cosmo["YHe"],
            TCMB=cosmo["TCMB"],
            tau=tau,
        )
        pars.InitPower.set_params(
            As=scalar_amplitude(tau, cosmo),
            ns=cosmo["ns"],
            nrun=cosmo["nrun"],
            r=tensor_r,
            nt=cosmo["nt"],
            pivot_scalar=cosmo["pivot_scalar"],
            pivot_tensor=cosmo["pivot_tensor"],
        )
        pars.WantTensors = True
        pars.set_for_lmax(CAMB_LMAX, lens_potential_accuracy=CAMB_LENS_POTENTIAL_ACCURACY)
        pars.max_l_tensor = max(CAMB_MAX_L_TENSOR, lmax)
        pars.max_eta_k_tensor = max(CAMB_MAX_ETA_K_TENSOR, 2.0 * pars.max_l_tensor)
        results = camb.get_results(pars)
        scalar = results.get_lensed_scalar_cls(lmax=lmax, CMB_unit="muK", raw_cl=True)
        tensor = results.get_tensor_cls(lmax=lmax, CMB_unit="muK", raw_cl=True)
    except camb.CAMBError as exc:
        raise ConfigError(f"CAMB rejected the cosmology {cosmo} at tau={tau}: {exc}") from None
    # CAMB's columns are TT, EE, BB, TE, as ours; rows are ell = 0..lmax.
    return _from_array(scalar.T, 0.0, tau), _from_array(tensor.T, tensor_r, tau)


def _data_path(name: str):
    return files("fgbias.data").joinpath(name)


@lru_cache(maxsize=1)
def _read_spectra_file() -> dict[str, np.ndarray]:
    import h5py

    with as_file(_data_path(_SPECTRA_FILE)) as path, h5py.File(path, "r") as f:
        columns = tuple(str(c) for c in json.loads(f.attrs["columns"]))
        if columns != COLUMNS:
            raise RuntimeError(f"{_SPECTRA_FILE}: columns {columns}, expected {COLUMNS}")
        data = {k: _readonly(f[k][...]) for k in ("ell", "tau", "scalar_lensed", "tensor_r1")}
    return data


@lru_cache(maxsize=1)
def _read_window_file() -> dict[int, tuple[np.ndarray, np.ndarray]]:
    import h5py

    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    with as_file(_data_path(_WINDOW_FILE)) as path, h5py.File(path, "r") as f:
        for name, group in f.items():
            nside = int(group.attrs["nside"])
            out[nside] = (
                _readonly(group["temperature"][...]),
                _readonly(group["polarization"][...]),
            )
    return out


def tau_grid() -> np.ndarray:
    """Optical depths of the shipped spectra: ``0.03, 0.035, ..., 0.20`` (35 values)."""
    return _read_spectra_file()["tau"]


def _grid_index(tau: float) -> int:
    grid = tau_grid()
    i = int(np.argmin(np.abs(grid - tau)))
    if not abs(grid[i] - tau) <= _TAU_MATCH:
        step = (grid[-1] - grid[0]) / (grid.size - 1)
        raise ConfigError(
            f"tau={tau} is not on the shipped grid {grid[0]:g}..{grid[-1]:g} in steps of "
            f"{step:g}; pass interpolate=True to interpolate between them or camb=True to compute it with CAMB"
        )
    return i


def tau_range() -> tuple[float, float]:
    """``(first, last)`` optical depth of the shipped grid: where :func:`scalar_tensor` can
    interpolate (``0.03, 0.20``)."""
    grid = tau_grid()
    return float(grid[0]), float(grid[-1])


def scalar_tensor(
    tau: float = FIDUCIAL_TAU,
    *,
    camb: bool = False,
    cosmology: dict[str, Any] | None = None,
    interpolate: bool = False,
    a_lens: float = 1.0,
) -> tuple[CMBSpectra, CMBSpectra]:
    """Lensed scalar spectra and tensor spectra at ``r = 1``, for optical depth ``tau``.

    Parameters
    ----------
    tau : float, optional
        Optical depth; must be on :func:`tau_grid` (to 1e-9) unless CAMB is used or
        ``interpolate`` is set.
    camb : bool, optional
        Compute with CAMB at run time (:func:`compute_with_camb`) instead of reading the
        shipped grid.  Implied when ``cosmology`` is given.
    cosmology : dict, optional
        Overrides of :func:`fiducial_cosmology`; forces a CAMB computation.
    interpolate : bool, optional
        Off the grid, interpolate the shipped spectra in ``tau`` (cubic spline per ``ell``,
        module docstring) instead of raising;
        ``tau`` must lie in :func:`tau_range`.  On the grid the shipped values are returned.
        (Relative accuracy :data:`INTERPOLATION_RTOL` for ``tau >= LOW_TAU``,
        :data:`INTERPOLATION_RTOL_LOW` below.)
    a_lens : float, optional
        Lensing amplitude: the scalar BB is multiplied by it (1 = no delensing; finite, >= 0).

    Returns
    -------
    scalar, tensor : CMBSpectra
        ``C_ell`` in ``uK_CMB^2`` on ``ell = 0..300``; ``scalar.r == 0``, ``tensor.r == 1``.
    """
    tau = _check_tau(tau)
    a_lens = check_a_lens(a_lens)
    if camb or cosmology is not None:
        scalar, tensor = compute_with_camb(tau, cosmology)
    elif interpolate:
        scalar, tensor = _interpolated_entry(tau)
    else:
        scalar, tensor = _grid_entry(_grid_index(tau))
    if a_lens != 1.0:
        scalar = _with_lensing(scalar, a_lens)
    return scalar, tensor


def _with_lensing(scalar: CMBSpectra, a_lens: float) -> CMBSpectra:
    """``scalar`` with its (lensing) BB scaled by ``a_lens``."""
    return CMBSpectra(scalar.ell, scalar.tt, scalar.ee, a_lens * scalar.bb, scalar.te, scalar.r, scalar.tau)


@lru_cache(maxsize=1)
def _tau_splines():
    from scipy.interpolate import CubicSpline

    data = _read_spectra_file()
    # not-a-knot cubic splines along tau (axis 0) of the (35, 4, 301) arrays: every spectrum and
    # multipole at once; C_ell itself, not ln C_ell (more accurate here, and TE changes sign)
    return (CubicSpline(data["tau"], data["scalar_lensed"], axis=0),
            CubicSpline(data["tau"], data["tensor_r1"], axis=0))


def _interpolated_entry(tau: float) -> tuple[CMBSpectra, CMBSpectra]:
    grid = tau_grid()
    i = int(np.argmin(np.abs(grid - tau)))
    if abs(grid[i] - tau) <= _TAU_MATCH:
        return _grid_entry(i)  # the node itself, bit for bit
    lo, hi = tau_range()
    if not lo <= tau <= hi:
        raise ConfigError(f"tau={tau:g} is outside the range of the shipped spectra ({lo:g}..{hi:g}); "
                          f"pass camb=True to compute it with CAMB")
    s_spline, t_spline = _tau_splines()
    return _from_array(s_spline(tau), 0.0, tau), _from_array(t_spline(tau), 1.0, tau)


@lru_cache(maxsize=64)
def _grid_entry(i: int) -> tuple[CMBSpectra, CMBSpectra]:
    data = _read_spectra_file()
    tau = float(data["tau"][i])
    return (
        _from_array(data["scalar_lensed"][i], 0.0, tau),
        _from_array(data["tensor_r1"][i], 1.0, tau),
    )


def load_spectra(
    r: float = 0.0,
    tau: float = FIDUCIAL_TAU,
    *,
    camb: bool = False,
    cosmology: dict[str, Any] | None = None,
    interpolate: bool = False,
    a_lens: float = 1.0,
) -> CMBSpectra:
    """Total CMB spectra ``scalar_lensed(tau) + r * tensor_r1(tau)``, the scalar BB times ``a_lens``.

    Parameters
    ----------
    r : float, optional
        Tensor-to-scalar ratio at ``k = 0.002 Mpc^-1`` (``>= 0``).
    tau : float, optional
        Optical depth; on :func:`tau_grid` unless ``camb`` or ``cosmology`` is given.
    camb, cosmology, interpolate, a_lens
        As in :func:`scalar_tensor`.

    Returns
    -------
    CMBSpectra
        ``C_ell`` in ``uK_CMB^2`` on ``ell = 0..300``.
    """
    r = _check_r(r)
    scalar, tensor = scalar_tensor(tau, camb=camb, cosmology=cosmology, interpolate=interpolate, a_lens=a_lens)
    total = scalar.as_array() + r * tensor.as_array()
    return _from_array(total, r, scalar.tau)


def lmax_for_nside(nside: int) -> int:
    """Harmonic band limit of the project, ``lmax = 4 Nside``.

    Parameters
    ----------
    nside : int
        HEALPix resolution, a positive power of two.
    """
    n = int(nside)
    if n != nside or n < 1 or n & (n - 1):
        raise ConfigError(f"Nside={nside} is not a positive power of two")
    return 4 * n


def pixel_window(nside: int, lmax: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """HEALPix pixel window functions ``b_ell`` (dimensionless).

    Parameters
    ----------
    nside : int
        HEALPix resolution; 4, 8, 16, 32 or 64 are shipped.
    lmax : int, optional
        Highest multipole returned; default and maximum ``4 Nside`` (the extent of HEALPix's
        tables and the project band limit).

    Returns
    -------
    temperature, polarization : numpy.ndarray, shape (lmax+1,)
        Windows for T and for E/B; the polarization window is 0 at ``ell = 0, 1``.
    """
    windows = _read_window_file()
    if nside not in windows:
        raise ConfigError(
            f"no pixel window shipped for Nside={nside}; available: {sorted(windows)}"
        )
    temperature, polarization = windows[nside]
    top = temperature.size - 1
    if lmax is None:
        lmax = top
    if not 0 <= int(lmax) <= top:
        raise ConfigError(f"pixel_window: lmax={lmax} outside 0..{top} for Nside={nside}")
    n = int(lmax) + 1
    return temperature[:n], polarization[:n]


__all__ = [
    "COLUMNS",
    "LMAX_STORE",
    "UNIT",
    "CMBSpectra",
    "INTERPOLATION_RTOL",
    "INTERPOLATION_RTOL_LOW",
    "LOW_TAU",
    "camb_settings",
    "check_a_lens",
    "compute_with_camb",
    "cosmology_description",
    "fiducial_cosmology",
    "lmax_for_nside",
    "load_spectra",
    "pixel_window",
    "scalar_amplitude",
    "scalar_tensor",
    "tau_grid",
    "tau_range",
]
