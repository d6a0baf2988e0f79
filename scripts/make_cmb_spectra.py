#!/usr/bin/env python
"""Regenerate ``src/fgbias/data/cmb_spectra.h5``: CAMB spectra on a grid of optical depth.

For each ``tau`` in ``linspace(0.03, 0.20, 35)`` (step 0.005; 0.10 is index 14) the file holds
the lensed scalar spectra and the unlensed tensor spectra at ``r = 1`` of the WMAP7+BAO+H0
LCDM model, ``C_ell`` in ``uK_CMB^2`` on ``ell = 0..300``, so that
``C_ell(r, tau) = scalar_lensed(tau) + r * tensor_r1(tau)``.  ``A_s exp(-2 tau)`` is held at
its ``tau = 0.1`` value.  The CAMB call is :func:`fgbias.spectra.compute_with_camb`, the same
code the package uses at run time.

Usage::

    python scripts/make_cmb_spectra.py [--output PATH]

Takes about 30 s on two cores (one CAMB run of ~1 s per grid point).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fgbias import spectra

#: The optical-depth grid of the shipped file.
TAU_GRID = np.linspace(0.03, 0.20, 35)

DEFAULT_OUTPUT = Path(__file__).resolve().parents[1] / "src" / "fgbias" / "data" / "cmb_spectra.h5"


def compute_entry(tau: float, r: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One grid entry computed with CAMB.

    Parameters
    ----------
    tau : float
        Optical depth.
    r : float, optional
        Tensor-to-scalar ratio of the returned tensor spectra (the file stores ``r = 1``).

    Returns
    -------
    scalar_lensed, tensor : numpy.ndarray, shape (4, 301)
        ``C_ell`` [uK_CMB^2], rows TT, EE, BB, TE, ``ell = 0..300``.
    """
    scalar, tensor = spectra.compute_with_camb(tau, tensor_r=r, lmax=spectra.LMAX_STORE)
    return scalar.as_array(), tensor.as_array()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)

    import camb
    import h5py

    lmax = spectra.LMAX_STORE
    scalar = np.empty((TAU_GRID.size, 4, lmax + 1))
    tensor = np.empty_like(scalar)
    start = time.perf_counter()
    for i, tau in enumerate(TAU_GRID):
        scalar[i], tensor[i] = compute_entry(float(tau), r=1.0)
        print(f"tau = {tau:.3f}  done  ({time.perf_counter() - start:.1f} s)", flush=True)

    cosmology = spectra.fiducial_cosmology()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(args.output, "w") as f:
        f.attrs["unit"] = spectra.UNIT
        f.attrs["quantity"] = "C_ell"
        f.attrs["description"] = (
            "CMB angular power spectra C_ell (not D_ell) in uK_CMB^2 on ell = 0..lmax "
            "(ell 0, 1 are zero), from CAMB. scalar_lensed: lensed scalar TT, EE, BB, TE. "
            "tensor_r1: unlensed tensor TT, EE, BB, TE for r = 1. "
            "C_ell(r, tau) = scalar_lensed(tau) + r * tensor_r1(tau)."
        )
        f.attrs["cosmology"] = json.dumps(cosmology, sort_keys=True)
        f.attrs["cosmology_keys"] = json.dumps(spectra.cosmology_description(), sort_keys=True)
        f.attrs["camb_settings"] = json.dumps(spectra.camb_settings(), sort_keys=True)
        f.attrs["camb_version"] = camb.__version__
        f.attrs["created_by"] = "scripts/make_cmb_spectra.py"
        f.attrs["fiducial_tau"] = spectra.FIDUCIAL_TAU
        f.attrs["amplitude_convention"] = (
            "A_s at pivot_scalar = 0.002 Mpc^-1 is As_fid * exp(2 (tau - 0.1)), As_fid = "
            f"{cosmology['As_fid']:.4g}: A_s exp(-2 tau) is fixed, i.e. the TT power at the "
            "first acoustic peak (ell = 220) is held fixed as tau varies."
        )
        f.attrs["tensor_convention"] = (
            "r = P_t(k) / P_s(k) at pivot_tensor = 0.002 Mpc^-1 (WMAP convention); tensor "
            "index n_t = 0, so C_ell is exactly linear in r (the consistency relation "
            "n_t = -r/8 would make it non-linear in r)."
        )
        f.attrs["columns"] = json.dumps(list(spectra.COLUMNS))
        f.attrs["lmax"] = lmax
        f.create_dataset("ell", data=np.arange(lmax + 1, dtype=np.int64))
        f.create_dataset("tau", data=TAU_GRID)
        for name, data in (("scalar_lensed", scalar), ("tensor_r1", tensor)):
            ds = f.create_dataset(name, data=data)
            ds.attrs["unit"] = spectra.UNIT
            ds.attrs["columns"] = json.dumps(list(spectra.COLUMNS))
            ds.attrs["axes"] = "(tau, column, ell)"
        f["tau"].attrs["unit"] = "dimensionless"
        f["ell"].attrs["unit"] = "dimensionless"
    print(f"wrote {args.output} in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
