"""What Q/U-common indices buy, pixel by pixel: index information and the foreground residual.

Q/U-common indices (test F2) can only reduce a prior-driven bias where the data carry information
on the index: in a pixel whose index posterior is the prior, pooling Q and U changes nothing.
This script measures that on the maps of a study (``fgbias paper``; realizations 0..N-1, r = 0.1):

* per bin of synchrotron signal-to-noise at 30 GHz (|Q| / sigma_30 and |U| / sigma_30, true
  synchrotron, uK_RJ): the mean index error <beta_mean - beta_true> and the mean posterior sigma of
  beta_s, for the separate (F: Q and U columns) and the common (F2) model, beside test 2's;
* the *systematic* CMB residual: the mean over realizations of (posterior-mean CMB - true CMB),
  uK_CMB (the foregrounds are the same in every realization, the noise and CMB are not, so the
  mean keeps the foreground residual and 1/sqrt(N) of the noise), its rms per bin of
  P / sigma_30, and its pseudo-C_l (anafast on the masked map, l = 2..10, uK_CMB^2) less test 2's.

Usage::

    python scripts/qu_common_information.py STUDY_DIR [--cases 2,F,F2] [--realizations 10]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _beta(sep: Path, comp: str) -> tuple[np.ndarray, np.ndarray]:
    """(2, npix) posterior mean and sigma of an index, Q and U (a common index is repeated)."""
    import healpy as hp

    b = sep / f"beta_{comp}_beta"
    if (sep / f"beta_{comp}_beta_mean.fits").exists():
        m, s = hp.read_map(str(b) + "_mean.fits"), hp.read_map(str(b) + "_std.fits")
        return np.array([m, m]), np.array([s, s])
    return (np.array([hp.read_map(f"{b}_{x}_mean.fits") for x in "QU"]),
            np.array([hp.read_map(f"{b}_{x}_std.fits") for x in "QU"]))


def main(argv=None) -> int:
    import healpy as hp

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--cases", default="2,F,F2", help="baseline first, then the cases to compare")
    ap.add_argument("--realizations", type=int, default=10)
    a = ap.parse_args(argv)
    cases = a.cases.split(",")
    base = a.study / "cases"
    edges = np.array([0, 1, 2, 4, 8, 16, np.inf])
    err = {c: np.zeros((2, edges.size - 1)) for c in cases}
    sd = {c: np.zeros((2, edges.size - 1)) for c in cases}
    cnt = np.zeros((2, edges.size - 1))
    resid = {c: [] for c in cases}
    for k in range(a.realizations):
        sim = base / cases[1] / f"r0.1_real{k}" / "simulation" / "sim"
        tb = hp.read_map(str(sim / "truth" / "beta_synchrotron.fits"))
        sync = hp.read_map(str(sim / "truth" / "P030" / "synchrotron.fits"), field=None)
        sig = json.loads((sim / "noise.json").read_text())["channels"]["P030"]["sigma_uK_RJ"]
        cmb = hp.read_map(str(sim / "truth" / "cmb.fits"), field=None)
        mask = hp.read_map(str(base / cases[1] / f"r0.1_real{k}" / "separation" / "separation" / "mask.fits")) > 0
        snr = np.abs(sync) / sig
        idx = np.digitize(snr, edges) - 1
        for s in range(2):
            for j in range(edges.size - 1):
                cnt[s, j] += np.sum(mask & (idx[s] == j))
        for c in cases:
            sep = base / c / f"r0.1_real{k}" / "separation" / "separation"
            m, sg = _beta(sep, "synchrotron")
            for s in range(2):
                for j in range(edges.size - 1):
                    sel = mask & (idx[s] == j)
                    err[c][s, j] += np.sum(m[s, sel] - tb[sel])
                    sd[c][s, j] += np.sum(sg[s, sel])
            resid[c].append(hp.read_map(str(sep / "cmb_mean.fits"), field=None) - cmb)
    print("## Index error and posterior sigma of beta_s per |Stokes| S/N bin at 30 GHz "
          f"({a.realizations} realizations; prior sigma of F 0.5)\n")
    print("| Stokes | S/N bin | pixels | " + " | ".join(f"{c} error" for c in cases) + " | "
          + " | ".join(f"{c} sigma" for c in cases) + " |")
    print("|" + " --- |" * (3 + 2 * len(cases)))
    for s, st in enumerate("QU"):
        for j in range(edges.size - 1):
            n = max(cnt[s, j], 1)
            print(f"| {st} | {edges[j]:g}-{edges[j + 1]:g} | {int(cnt[s, j])} | "
                  + " | ".join(f"{err[c][s, j] / n:+.3f}" for c in cases) + " | "
                  + " | ".join(f"{sd[c][s, j] / n:.3f}" for c in cases) + " |")
    sysm = {c: np.mean(resid[c], axis=0) for c in cases}
    P = np.hypot(sync[0], sync[1]) / sig
    pidx = np.digitize(P, edges) - 1
    print("\n## Systematic CMB residual (mean over realizations of m - CMB), rms per P/sigma_30 bin, uK_CMB\n")
    print("| P/sigma_30 | pixels | " + " | ".join(cases) + " |")
    print("|" + " --- |" * (2 + len(cases)))
    for j in range(edges.size - 1):
        sel = mask & (pidx == j)
        print(f"| {edges[j]:g}-{edges[j + 1]:g} | {sel.sum()} | "
              + " | ".join(f"{np.sqrt(np.mean(sysm[c][:, sel] ** 2)):.3f}" for c in cases) + " |")
    print(f"| all | {mask.sum()} | " + " | ".join(f"{np.sqrt(np.mean(sysm[c][:, mask] ** 2)):.3f}" for c in cases) + " |")
    print("\n## Pseudo-C_l of the systematic residual less the baseline's, mean over l = 2..10, uK_CMB^2\n")
    print("| case | EE | BB |\n| --- | --- | --- |")
    for c in cases[1:]:
        m = np.zeros((3, mask.size))
        m[1:] = np.where(mask, sysm[c] - sysm[cases[0]], 0.0)
        cl = hp.anafast(m, lmax=47)
        print(f"| {c} | {cl[1][2:11].mean():.2e} | {cl[2][2:11].mean():.2e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
