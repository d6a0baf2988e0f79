#!/usr/bin/env python
"""Regenerate ``src/fgbias/data/pixel_windows.h5`` from HEALPix's pixel-window FITS tables.

Reads ``pixel_window_n00XX.fits`` (Nside 4, 8, 16, 32, 64; columns TEMPERATURE, POLARIZATION)
from healpy 1.14.0's package data, kept under ``../shared/data/healpy`` next to the repository,
and writes one group per Nside (``nside_0016/temperature``, ``nside_0016/polarization``).
Recent healpy releases download these tables on first use, which fails without internet, so
the simulator and the likelihood read the shipped copy (:func:`fgbias.spectra.pixel_window`).

Usage::

    python scripts/make_pixel_windows.py [--source DIR] [--output PATH]
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SOURCE = ROOT / ".." / "shared" / "data" / "healpy"
DEFAULT_OUTPUT = ROOT / "src" / "fgbias" / "data" / "pixel_windows.h5"
NSIDES = (4, 8, 16, 32, 64)


def read_fits_window(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Temperature and polarization pixel windows ``b_ell`` from a HEALPix FITS table."""
    from astropy.io import fits

    with fits.open(path) as hdul:
        data = hdul[1].data
        return (
            np.asarray(data["TEMPERATURE"], dtype=np.float64),
            np.asarray(data["POLARIZATION"], dtype=np.float64),
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, default=DEFAULT_SOURCE)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)

    import h5py

    with h5py.File(args.output, "w") as f:
        f.attrs["quantity"] = "HEALPix pixel window functions b_ell"
        f.attrs["unit"] = "dimensionless"
        f.attrs["description"] = (
            "HEALPix pixel window functions b_ell on ell = 0..4 Nside: 'temperature' for T, "
            "'polarization' for E and B (zero at ell 0, 1). Multiply a_lm by b_ell (C_ell by "
            "b_ell^2) to go from the sky to the pixelized map."
        )
        f.attrs["source"] = (
            "healpy 1.14.0 package data (healpy/data/pixel_window_n00XX.fits), GPL-2; "
            "computed by E. Hivon (exact average of the individual pixel windows for "
            "Nside <= 128)"
        )
        f.attrs["license"] = "GPL-2.0 (HEALPix / healpy)"
        f.attrs["created_by"] = "scripts/make_pixel_windows.py"
        for nside in NSIDES:
            path = args.source / f"pixel_window_n{nside:04d}.fits"
            temperature, polarization = read_fits_window(path)
            group = f.create_group(f"nside_{nside:04d}")
            group.attrs["nside"] = nside
            group.attrs["lmax"] = temperature.size - 1
            group.attrs["source_file"] = path.name
            group.attrs["source_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
            for name, data in (("temperature", temperature), ("polarization", polarization)):
                ds = group.create_dataset(name, data=data)
                ds.attrs["unit"] = "dimensionless"
            print(f"Nside {nside:3d}: lmax {temperature.size - 1}")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
