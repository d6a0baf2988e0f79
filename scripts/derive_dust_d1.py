#!/usr/bin/env python
"""Derive the PySM-d1-like dust index and temperature maps that fgbias ships.

PySM 2's d1 dust model scales Planck's 353 GHz dust maps with a modified black body whose index
beta_d and temperature T_d vary over the sky (the Planck 2015 Commander fits).  Those two maps are
not in the benchmark data, but its three d1 frequencies determine them per pixel: in antenna
temperature the d1 SED relative to 353 GHz is

    R(nu) = (nu/353)^(beta + 1) (e^{x_353} - 1) / (e^{x_nu} - 1),   x = h nu / (k T),

so the ratios R(30) = I_30/I_353 and R(100) = I_100/I_353 give two equations in (beta, T).
Eliminating beta,

    ln R(30) / ln(30/353) - ln R(100) / ln(100/353)
        = g(T, 30) / ln(30/353) - g(T, 100) / ln(100/353),   g(T, nu) = ln[(e^{x_353}-1)/(e^{x_nu}-1)],

a one-dimensional root in T (bisection over 5-100 K, monotonic there), then beta from R(100).
The check: the polarized d1 maps at 30 and 100 GHz, predicted from Q/U at 353 GHz with these
maps, match PySM's own (printed; the maximum relative error is recorded in the header).

Input: ``../shared/data/pysm2/check1therm_{30,100,353}p0_64.fits`` (PySM_public commit 3a1298f,
MIT licence).  Output: ``src/fgbias/data/dust_d1_nside64.fits`` with columns DUST_BETA_D1
(dimensionless) and DUST_T_D1 (K), HEALPix Nside 64, RING, Galactic.

Run from the repository root: ``python scripts/derive_dust_d1.py [--shared ../shared]``.
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import healpy as hp
import numpy as np

from fgbias import sed

NU0 = 353.0


def _read(folder: Path, name: str) -> np.ndarray:
    return np.asarray(hp.read_map(str(folder / name), field=(0, 1, 2), dtype=np.float64))


def _g(t: np.ndarray, nu: float) -> np.ndarray:
    # ln of the Planck-shape ratio in antenna temperature, 353 GHz over nu (fgbias.sed's own shape)
    return np.log(sed._planck_rj_shape(nu, t) / sed._planck_rj_shape(NU0, t)) - np.log(nu / NU0)


def solve(r30: np.ndarray, r100: np.ndarray, t_lo: float = 5.0, t_hi: float = 100.0, iters: int = 200):
    """Per-pixel (beta, T) of the modified black body through the two ratios (vectorized bisection)."""
    l30, l100 = np.log(30.0 / NU0), np.log(100.0 / NU0)
    target = np.log(r30) / l30 - np.log(r100) / l100

    def f(t):
        return _g(t, 30.0) / l30 - _g(t, 100.0) / l100 - target

    lo = np.full_like(r30, t_lo)
    hi = np.full_like(r30, t_hi)
    flo = f(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        same = np.sign(fm) == np.sign(flo)
        lo = np.where(same, mid, lo)
        flo = np.where(same, fm, flo)
        hi = np.where(same, hi, mid)
    t = 0.5 * (lo + hi)
    beta = (np.log(r100) - _g(t, 100.0)) / l100 - 1.0
    return beta, t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=Path("..") / "shared")
    parser.add_argument("--out", type=Path, default=Path("src/fgbias/data/dust_d1_nside64.fits"))
    args = parser.parse_args()
    pysm = args.shared / "data" / "pysm2"
    names = [f"check1therm_{f}p0_64.fits" for f in (30, 100, 353)]
    d30, d100, d353 = (_read(pysm, n) for n in names)
    beta, t = solve(d30[0] / d353[0], d100[0] / d353[0])
    if not (np.all(np.isfinite(beta)) and np.all((t > 5.01) & (t < 99.9))):
        raise SystemExit("the d1 ratios have no modified-black-body solution in 5-100 K somewhere")
    # the check: Q/U at 30 and 100 GHz from 353 GHz with these maps against PySM's own
    worst = 0.0
    for nu, ref in ((30.0, d30), (100.0, d100)):
        pred = d353[1:] * sed.modified_blackbody(nu, NU0, beta, t)
        p = np.hypot(ref[1], ref[2])
        err = np.max(np.abs(pred - ref[1:]) / p)
        worst = max(worst, float(err))
        print(f"{nu:g} GHz: max |Q,U predicted - PySM| / P = {err:.2e}")
    digest = hashlib.sha256(b"".join((pysm / n).read_bytes() for n in names)).hexdigest()[:16]
    header = [("ORIGIN", "PySM_public 3a1298f test_data/benchmark", "MIT licence"),
              ("SRCHASH", digest, "sha256 of check1therm_{30,100,353}"),
              ("CREATOR", "scripts/derive_dust_d1.py", ""),
              ("MAXRELER", worst, "max rel. error of Q/U at 30, 100 GHz")]
    hp.write_map(str(args.out), [beta.astype(np.float32), t.astype(np.float32)], nest=False, coord="G",
                 column_names=["DUST_BETA_D1", "DUST_T_D1"], column_units=["dimensionless", "K"],
                 extra_header=header, overwrite=True, dtype=np.float32)
    print(f"wrote {args.out}: beta_d in [{beta.min():.3f}, {beta.max():.3f}] mean {beta.mean():.3f}; "
          f"T_d in [{t.min():.2f}, {t.max():.2f}] K mean {t.mean():.2f} K")


if __name__ == "__main__":
    main()
