"""Galactic masks for the likelihood.

``p06like``: a stand-in for the WMAP P06 polarization mask (Page et al. 2007), which removes
26% of the sky where the polarized foregrounds are brightest. fgbias thresholds the shipped
``MASK_STAT`` map -- the polarized intensity of synchrotron plus dust at 70 GHz smoothed with a
10-degree beam (see ``scripts/derive_templates.py``) -- downgraded to the map Nside, keeping the
``fsky`` fraction of pixels where it is lowest. The mask depends only on the real-sky templates,
never on a test case, so every case is analysed on the same pixels, as in the paper.
"""

from __future__ import annotations

import numpy as np

from fgbias.config import MaskSim
from fgbias.errors import MapError
from fgbias.io import read_map
from fgbias.sky.templates import shipped
from fgbias.units import DIMENSIONLESS


def p06like_mask(nside: int, fsky: float = 0.74) -> np.ndarray:
    """Boolean mask (True = keep) keeping the ``fsky`` fraction of faintest pixels."""
    stat = shipped("MASK_STAT", nside)
    n_keep = int(round(fsky * stat.size))
    order = np.argsort(stat, kind="stable")
    keep = np.zeros(stat.size, dtype=bool)
    keep[order[:n_keep]] = True
    return keep


def user_mask(path: str, nside: int) -> np.ndarray:
    """A user mask FITS (1 = keep), downgraded by averaging and kept where the average > 0.5."""
    mf = read_map(path, fields=(0,), unit=DIMENSIONLESS, nside=nside, what=f"mask {path}")
    m = mf.maps[0]
    if np.any((m < 0) | (m > 1)):
        raise MapError(f"mask {path} has values outside [0, 1] (min {m.min():g}, max {m.max():g})")
    return m > 0.5


def make_mask(cfg: MaskSim, nside: int) -> np.ndarray:
    if cfg.kind == "p06like":
        return p06like_mask(nside, cfg.fsky)
    if cfg.kind == "fits":
        if not cfg.path:
            raise MapError("mask kind 'fits' needs a path")
        return user_mask(cfg.path, nside)
    return np.ones(12 * nside**2, dtype=bool)
