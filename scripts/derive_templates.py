#!/usr/bin/env python
"""Derive fgbias's shipped foreground templates from the PySM 2 real-sky benchmark maps.

Input: ``../shared/data/pysm2`` (PySM_public commit 3a1298f, test_data/benchmark, MIT licence;
Nside 64, RING, uK_RJ, I/Q/U, unsmoothed). Output: ``src/fgbias/data/templates_nside64.fits``,
one HEALPix table with these columns (all RING, Galactic, COSMO polarization convention):

==================  =========  ===============================================================
SYNC_Q23, SYNC_U23  uK_RJ      synchrotron Q/U at 23 GHz: check2synch_30 (PySM s1 = WMAP 9-yr
                               K-band polarization scaled with the model-4 index) scaled back
                               to 23 GHz with the per-pixel index below
SYNC_BETA_MODEL4    1          model 4 of Miville-Deschenes et al. (2008), recovered per pixel
                               as ln(P100/P30)/ln(100/30) from check2synch (P = sqrt(Q^2+U^2))
DUST_I353, Q, U     uK_RJ      thermal dust at 353 GHz: check1therm_353 (PySM d1, Planck 353 GHz
                               polarization and Commander intensity)
FREEFREE_I30        uK_RJ      free-free intensity at 30 GHz: check4freef_30 (Commander)
AME_I30             uK_RJ      spinning dust intensity at 30 GHz: check3spinn_30 (Commander AME)
MASK_STAT           uK_RJ      the statistic of the P06-like mask: polarized intensity of
                               synchrotron (beta = -3 from 23 GHz) plus dust (beta = 1.5 from
                               353 GHz) at 70 GHz, smoothed with a 10-degree FWHM Gaussian
==================  =========  ===============================================================

Run from the repository root: ``python scripts/derive_templates.py [--shared ../shared]``.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import healpy as hp
import numpy as np

NSIDE = 64
MASK_SMOOTHING_DEG = 10.0
MASK_FREQ_GHZ = 70.0


def _read(folder: Path, name: str) -> np.ndarray:
    return np.asarray(hp.read_map(str(folder / name), field=(0, 1, 2), dtype=np.float64))


def derive(shared: Path) -> dict[str, np.ndarray]:
    pysm = shared / "data" / "pysm2"
    s30 = _read(pysm, "check2synch_30p0_64.fits")
    s100 = _read(pysm, "check2synch_100p0_64.fits")
    beta = np.log(np.hypot(s100[1], s100[2]) / np.hypot(s30[1], s30[2])) / np.log(100.0 / 30.0)
    scale = (23.0 / 30.0) ** beta
    dust = _read(pysm, "check1therm_353p0_64.fits")
    ff = _read(pysm, "check4freef_30p0_64.fits")
    ame = _read(pysm, "check3spinn_30p0_64.fits")

    # mask statistic: the total polarized foreground intensity at 70 GHz (near the foreground
    # minimum, where synchrotron and dust are comparable), smoothed so that the mask is made of
    # coherent regions as the WMAP P06 mask is, not of isolated bright pixels
    q = s30[1] * scale * (MASK_FREQ_GHZ / 23.0) ** -3.0 + dust[1] * (MASK_FREQ_GHZ / 353.0) ** 1.5
    u = s30[2] * scale * (MASK_FREQ_GHZ / 23.0) ** -3.0 + dust[2] * (MASK_FREQ_GHZ / 353.0) ** 1.5
    stat = hp.smoothing(np.hypot(q, u), fwhm=np.radians(MASK_SMOOTHING_DEG), lmax=3 * NSIDE - 1, iter=3)
    return {
        "SYNC_Q23": s30[1] * scale,
        "SYNC_U23": s30[2] * scale,
        "SYNC_BETA_MODEL4": beta,
        "DUST_I353": dust[0],
        "DUST_Q353": dust[1],
        "DUST_U353": dust[2],
        "FREEFREE_I30": ff[0],
        "AME_I30": ame[0],
        "MASK_STAT": stat,
    }


UNITS = {"SYNC_BETA_MODEL4": "dimensionless"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=Path("..") / "shared")
    parser.add_argument("--out", type=Path, default=Path("src/fgbias/data/templates_nside64.fits"))
    args = parser.parse_args()
    maps = derive(args.shared)
    names = list(maps)
    sources = sorted((args.shared / "data" / "pysm2").glob("check*_64.fits"))
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sources)).hexdigest()[:16]
    header = [
        ("POLCCONV", "COSMO", "HEALPix/healpy polarization convention"),
        ("ORIGIN", "PySM_public 3a1298f test_data/benchmark", "MIT licence"),
        ("SRCHASH", digest, "sha256 of the input maps"),
        ("CREATOR", "scripts/derive_templates.py", ""),
        ("MSKSMOOT", MASK_SMOOTHING_DEG, "MASK_STAT smoothing FWHM [deg]"),
        ("MSKFREQ", MASK_FREQ_GHZ, "MASK_STAT frequency [GHz]"),
    ]
    hp.write_map(
        str(args.out), [maps[n].astype(np.float32) for n in names], nest=False, coord="G",
        column_names=names, column_units=[UNITS.get(n, "uK_RJ") for n in names],
        extra_header=header, overwrite=True, dtype=np.float32,
    )
    b = maps["SYNC_BETA_MODEL4"]
    print(f"wrote {args.out}: beta_s model 4 in [{b.min():.3f}, {b.max():.3f}], mean {b.mean():.3f}")


if __name__ == "__main__":
    main()
