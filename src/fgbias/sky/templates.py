"""Foreground amplitude templates: shipped real-sky maps, Gaussian random fields, user FITS.

The shipped templates (``fgbias/data/templates_nside64.fits``, derived by
``scripts/derive_templates.py`` from PySM 2 real-sky maps; see ``data/PROVENANCE.md``) are at
Nside 64 and are downgraded to the simulation's Nside by sub-pixel averaging
(``healpy.ud_grade``). The model-4 index map is averaged the same way, which is the index of
the downgraded emission to first order in its (small, +-0.3) spread.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import healpy as hp
import numpy as np

from fgbias.io import read_map
from fgbias.seeds import stream
from fgbias.sky.cmb import gaussian_alm

TEMPLATE_NSIDE = 64
COLUMNS = ("SYNC_Q23", "SYNC_U23", "SYNC_BETA_MODEL4", "DUST_I353", "DUST_Q353", "DUST_U353",
           "FREEFREE_I30", "AME_I30", "MASK_STAT")


#: The PySM-d1-like dust index (dimensionless) and temperature (K) maps, in their own file
#: (``fgbias/data/dust_d1_nside64.fits``, ``scripts/derive_dust_d1.py``).
D1_COLUMNS = ("DUST_BETA_D1", "DUST_T_D1")


@lru_cache(maxsize=1)
def _shipped64() -> dict[str, np.ndarray]:
    out = {}
    for fname, cols in (("templates_nside64.fits", COLUMNS), ("dust_d1_nside64.fits", D1_COLUMNS)):
        ref = resources.files("fgbias.data").joinpath(fname)
        with resources.as_file(ref) as path:
            data = hp.read_map(str(path), field=tuple(range(len(cols))), dtype=np.float64)
        for name, col in zip(cols, data):
            col = np.asarray(col)
            col.setflags(write=False)
            out[name] = col
    return out


@lru_cache(maxsize=16)
def _shipped(nside: int) -> dict[str, np.ndarray]:
    maps = _shipped64()
    if nside == TEMPLATE_NSIDE:
        return maps
    if nside > TEMPLATE_NSIDE:
        raise ValueError(f"templates are shipped at Nside {TEMPLATE_NSIDE}; cannot make Nside {nside}")
    out = {}
    for name, m in maps.items():
        d = np.asarray(hp.ud_grade(m, nside, order_in="RING", order_out="RING"))
        d.setflags(write=False)
        out[name] = d
    return out


def shipped(name: str, nside: int) -> np.ndarray:
    """One shipped template column at ``nside`` (read-only array; see :data:`COLUMNS`)."""
    return _shipped(int(nside))[name]


@dataclass(frozen=True)
class Templates:
    """The amplitude maps the foreground models scale, at one Nside (uK_RJ unless stated).

    Attributes
    ----------
    sync_qu : (2, npix) synchrotron Q/U at its template frequency (23 GHz)
    sync_beta : (npix,) model-4 synchrotron index (dimensionless)
    dust_i, dust_qu : (npix,), (2, npix) dust intensity and Q/U at 353 GHz
    freefree_i : (npix,) free-free intensity at 30 GHz
    ame_i : (npix,) spinning dust intensity at 30 GHz
    dust_beta_d1, dust_t_d1 : (npix,) PySM-d1 dust index (dimensionless) and temperature (K),
        averaged over the Nside-64 sub-pixels (first order in their spread, as the model-4 index)
    """

    sync_qu: np.ndarray
    sync_beta: np.ndarray
    dust_i: np.ndarray
    dust_qu: np.ndarray
    freefree_i: np.ndarray
    ame_i: np.ndarray
    dust_beta_d1: np.ndarray | None = None
    dust_t_d1: np.ndarray | None = None

    @property
    def dust_angle(self) -> np.ndarray:
        """Dust polarization angle gamma (rad) in the healpy convention: Q + iU = P e^{2 i gamma}."""
        return 0.5 * np.arctan2(self.dust_qu[1], self.dust_qu[0])


def real_templates(nside: int) -> Templates:
    """The shipped real-sky templates at ``nside``."""
    t = _shipped(int(nside))
    return Templates(
        sync_qu=np.stack([t["SYNC_Q23"], t["SYNC_U23"]]),
        sync_beta=t["SYNC_BETA_MODEL4"],
        dust_i=t["DUST_I353"],
        dust_qu=np.stack([t["DUST_Q353"], t["DUST_U353"]]),
        freefree_i=t["FREEFREE_I30"],
        ame_i=t["AME_I30"],
        dust_beta_d1=t["DUST_BETA_D1"],
        dust_t_d1=t["DUST_T_D1"],
    )


def latitude_profile(nside: int, scale: float, floor: float) -> np.ndarray:
    """Amplitude modulation ``exp(-|sin b| / scale) + floor``, peaked on the Galactic plane."""
    _, lat = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)), lonlat=True)
    return np.exp(-np.abs(np.sin(np.radians(lat))) / scale) + floor


def gaussian_qu(nside: int, slope: float, rng: np.random.Generator, lmax: int | None = None) -> np.ndarray:
    """A unit-rms Q/U Gaussian random field with ``C_ell^EE = C_ell^BB ∝ (ell/80)^slope``, ell >= 2."""
    lmax = 3 * nside - 1 if lmax is None else lmax
    ell = np.arange(lmax + 1, dtype=float)
    cl = np.zeros(lmax + 1)
    cl[2:] = (ell[2:] / 80.0) ** slope
    alm_e = gaussian_alm(cl, lmax, rng)
    alm_b = gaussian_alm(cl, lmax, rng)
    qu = np.asarray(hp.alm2map([np.zeros_like(alm_e), alm_e, alm_b], nside, lmax=lmax, pol=True))[1:]
    return qu / np.sqrt(np.mean(qu**2))


def gaussian_templates(nside: int, seed: int, realization: int, slope_sync: float, slope_dust: float,
                       latitude_scale: float, latitude_floor: float) -> Templates:
    """Gaussian-random-field templates for ensembles over foreground realizations.

    Q/U of synchrotron and dust are independent Gaussian fields with power-law spectra, modulated
    in latitude and scaled to the rms of the real templates, so that the signal-to-noise is
    realistic; the model-4 index and the free-free and spinning-dust intensities are the real
    ones (they set spectra, not the polarized morphology). The dust intensity is set to
    ``P / 0.04`` so that the 'fraction' polarization mode reproduces the field.
    """
    real = real_templates(nside)
    prof = latitude_profile(nside, latitude_scale, latitude_floor)
    out = {}
    for name, slope, ref in (("sync", slope_sync, real.sync_qu), ("dust", slope_dust, real.dust_qu)):
        rng = stream(seed, "foreground", realization, name)
        field = gaussian_qu(nside, slope, rng) * prof
        out[name] = field * np.sqrt(np.mean(ref**2) / np.mean(field**2))
    p_dust = np.hypot(*out["dust"])
    return Templates(sync_qu=out["sync"], sync_beta=real.sync_beta, dust_i=p_dust / 0.04, dust_qu=out["dust"],
                     freefree_i=real.freefree_i, ame_i=real.ame_i, dust_beta_d1=real.dust_beta_d1,
                     dust_t_d1=real.dust_t_d1)


def user_qu_template(path: str, nside: int, freq_ghz: float) -> tuple[np.ndarray, np.ndarray | None]:
    """A user template FITS: (Q/U in uK_RJ, I or None). I/Q/U files give all three, Q/U files two."""
    from astropy.io import fits

    with fits.open(path) as hdul:
        ncol = len(hdul[1].columns) if len(hdul) > 1 and hasattr(hdul[1], "columns") else 1
    fields = (0, 1, 2) if ncol >= 3 else (0, 1)
    mf = read_map(path, fields=fields, to_unit="uK_RJ", nside=nside, freq_ghz=freq_ghz, what=f"template {path}")
    if ncol >= 3:
        return mf.maps[1:3], mf.maps[0]
    return mf.maps, None
