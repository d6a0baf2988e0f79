#!/usr/bin/env python
"""Regenerate ``tests/data`` (the reference files of the test suite) from ``../shared``.

The tests compare fgbias against real data that fgbias did not make: PySM 2 benchmark maps,
HEALPix's pixel-window table, the SpDust2 emissivity table and WMAP 7-year maps. Those live in the
read-only folder ``../shared`` next to the repository, which a fresh clone does not have, so the
test suite reads this copy instead (provenance: ``tests/data/PROVENANCE.md``).

What is written:

* ``pixel_window_n0016.fits``, ``spdust2_emissivity.txt`` and ``wmap7/*.fits``: the source files
  copied byte for byte (the tests read them as files: FITS headers, a missing unit, ...);
* ``pysm2_nside64.npz``: only the Stokes fields of the PySM 2 maps the tests use, as float32
  arrays of 49152 RING pixels (the files' own float32 values, bit for bit; a whole FITS file
  carries I, Q and U where most tests need one or two). Array names are
  ``<file stem>_<I|Q|U>``, e.g. ``check2synch_30p0_64_Q``. The zip members carry a fixed
  timestamp, so the same sources give the same bytes.

Usage, from the repository root::

    python scripts/make_test_data.py [--shared ../shared] [--output tests/data]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import shutil
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SHARED = ROOT / ".." / "shared"
DEFAULT_OUTPUT = ROOT / "tests" / "data"

#: Files copied unchanged: source path under shared/ -> path under tests/data.
COPIED = {
    "data/healpy/pixel_window_n0016.fits": "pixel_window_n0016.fits",
    "data/pysm2/emissivity.txt": "spdust2_emissivity.txt",
    "data/wmap7/wmap_band_iqumap_r9_7yr_V_v4_udgraded32.fits": "wmap7/wmap_band_iqumap_r9_7yr_V_v4_udgraded32.fits",
    "data/wmap7/wmap_band_iqumap_r9_7yr_W_v4_udgraded32.fits": "wmap7/wmap_band_iqumap_r9_7yr_W_v4_udgraded32.fits",
    "data/wmap7/wmap_temperature_analysis_mask_r9_7yr_v4_udgraded32.fits":
        "wmap7/wmap_temperature_analysis_mask_r9_7yr_v4_udgraded32.fits",
}

#: PySM 2 maps (shared/data/pysm2/<stem>.fits) -> the Stokes fields the tests read.
PYSM_FIELDS = {
    "check2synch_30p0_64": "QU",      # model-4 index, test 2's synchrotron at 30 GHz
    "check2synch_100p0_64": "QU",     # model-4 index, test 2's synchrotron at 100 GHz
    "check1therm_353p0_64": "IQU",    # the dust templates
    "check1therm_30p0_64": "QU",      # d1 dust at 30 GHz: the shipped d1 index and temperature maps
    "check1therm_100p0_64": "QU",     # d1 dust at 100 GHz: the same
    "check4freef_30p0_64": "I",       # the free-free template and index
    "check4freef_100p0_64": "I",      # the free-free index, test D at 100 GHz
    "check3spinn_30p0_64": "I",       # the AME template
}
PYSM_OUTPUT = "pysm2_nside64.npz"
_FIXED_TIME = (1980, 1, 1, 0, 0, 0)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_pysm_fields(path: Path, fields: str) -> dict[str, np.ndarray]:
    """The requested Stokes fields of a PySM 2 map, as stored (float32, RING)."""
    from astropy.io import fits

    with fits.open(path) as hdul:
        hdu = hdul[1]
        hdr = hdu.header
        assert hdr["ORDERING"].strip() == "RING" and int(str(hdr["NSIDE"]).strip()) == 64, path
        names = hdu.columns.names
        out = {}
        for s in fields:
            k = "IQU".index(s)
            assert names[k] == f"{s}_STOKES" and hdr[f"TUNIT{k + 1}"].strip() == "uK_RJ", (path, names)
            col = np.asarray(hdu.data.field(k)).ravel()
            assert col.dtype.kind == "f" and col.dtype.itemsize == 4 and col.size == 12 * 64**2, (path, col.dtype)
            out[s] = col.astype(np.float32)  # big-endian on disk -> native, values unchanged
        return out


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """np.savez_compressed's format with a fixed member timestamp (reproducible bytes)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=DEFAULT_SHARED)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)
    shared, out = args.shared.resolve(), args.output
    out.mkdir(parents=True, exist_ok=True)

    for src, dst in COPIED.items():
        target = out / dst
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shared / src, target)
        print(f"shared/{src} -> {target.relative_to(out)}  sha256 {sha256(target)[:16]}")

    arrays = {}
    for stem, fields in PYSM_FIELDS.items():
        src = shared / "data" / "pysm2" / f"{stem}.fits"
        for s, col in read_pysm_fields(src, fields).items():
            arrays[f"{stem}_{s}"] = col
        print(f"shared/data/pysm2/{stem}.fits (sha256 {sha256(src)[:16]}) -> {PYSM_OUTPUT}: {', '.join(fields)}")
    write_npz(out / PYSM_OUTPUT, arrays)
    print(f"wrote {out / PYSM_OUTPUT}  sha256 {sha256(out / PYSM_OUTPUT)[:16]}")


if __name__ == "__main__":
    main()
