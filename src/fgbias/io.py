"""Reading and writing maps, JSON and provenance.

Every map fgbias writes is a HEALPix binary-table FITS file (healpy's layout) whose header
states ``ORDERING = 'RING'``, ``COORDSYS = 'G'``, ``POLCCONV = 'COSMO'``, ``BUNIT`` and
``TUNITn`` (the unit), and, for a map at one frequency, ``FREQ`` (GHz).

Reading accepts any HEALPix map in K, mK or uK, thermodynamic or antenna (or MJy/sr), at any
Nside, RING or NESTED: the unit comes from the header (``TUNITn``/``BUNIT``) or from the caller;
a map whose unit is stated nowhere is refused.  Maps at a higher Nside are downgraded by
averaging the sub-pixels (``healpy.ud_grade``, the usual way to degrade Q/U to low resolution:
it is the beam-free, pixel-window-only analogue of the paper's unsmoothed maps; for Q/U it
neglects the rotation of the polarization frame between sub-pixels, an error of order
(pixel size)^2 ~ 1e-3 at Nside 16).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from fgbias import __version__
from fgbias.errors import MapError
from fgbias.units import DIMENSIONLESS, ORDERING, PARAMETER_UNITS, POLARIZATION_CONVENTION, conversion_factor, parse_unit


def check_nside(nside: int, lo: int = 1, hi: int = 8192) -> int:
    """Return ``nside`` if it is a power of two in [lo, hi], else raise MapError."""
    try:
        n = int(nside)
    except (TypeError, ValueError):
        raise MapError(f"Nside must be an integer power of two, got {nside!r}") from None
    if n != nside or n < lo or n > hi or n & (n - 1):
        raise MapError(f"Nside must be a power of two from {lo} to {hi}, got {nside}")
    return n


def nside_of_length(npix: int, what: str = "map") -> int:
    """Nside of a map of ``npix`` pixels, or MapError naming the wrong length."""
    import healpy as hp
    if npix <= 0 or not hp.isnpixok(npix):
        raise MapError(f"{what} has {npix} pixels, which is not 12 Nside^2 for any Nside")
    return hp.npix2nside(npix)


def check_finite(maps: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(maps)
    if bad.any():
        idx = np.argwhere(bad)[0]
        raise MapError(f"{what} has {int(bad.sum())} non-finite pixel values (NaN/inf), first at index {tuple(int(i) for i in idx)}")


def write_map(
    path: str | Path,
    maps: np.ndarray,
    unit: str,
    names: tuple[str, ...] = ("Q_POLARISATION", "U_POLARISATION"),
    freq_ghz: float | None = None,
    extra: dict | None = None,
) -> None:
    """Write ``maps`` (shape (n_fields, npix), RING) to a HEALPix FITS file stating its unit."""
    import healpy as hp
    maps = np.atleast_2d(np.asarray(maps, dtype=np.float64))
    if unit not in PARAMETER_UNITS:
        parse_unit(unit)  # refuse to write a sky-brightness unit we could not read back
    header = [("POLCCONV", POLARIZATION_CONVENTION, "HEALPix/healpy (COSMO) polarization convention"),
              ("BUNIT", unit, "unit of every field"),
              ("CREATOR", f"fgbias {__version__}", "")]
    if freq_ghz is not None:
        header.append(("FREQ", float(freq_ghz), "frequency [GHz]"))
    for key, value in (extra or {}).items():
        header.append((key[:8].upper(), value, ""))
    hp.write_map(str(path), list(maps), nest=False, coord="G", column_names=list(names),
                 column_units=unit, extra_header=header, overwrite=True, dtype=np.float64)


@dataclass(frozen=True)
class MapFile:
    """A map read from disk, converted and downgraded as asked."""

    maps: np.ndarray  # (n_fields, npix), RING
    unit: str
    nside: int
    freq_ghz: float | None
    header: dict
    source_nside: int


def _header_unit(header: fits.Header, field: int) -> str | None:
    for key in (f"TUNIT{field + 1}", "BUNIT"):
        val = header.get(key)
        if val is not None and str(val).strip() and str(val).strip().lower() not in {"unknown", "none"}:
            return str(val).strip()
    return None


def _check_table_length(hdul, fields: tuple[int, ...], what: str) -> None:
    """MapError naming the length when a full-sky binary table is not 12 Nside^2 pixels long."""
    if len(hdul) < 2 or not hasattr(hdul[1], "columns"):
        return
    hdr, cols = hdul[1].header, hdul[1].columns
    if str(hdr.get("INDXSCHM", "IMPLICIT")).strip().upper() == "EXPLICIT":
        return  # partial-sky (explicit pixel index) files: healpy checks those
    if max(fields) >= len(cols):
        raise MapError(f"{what} has {len(cols)} field(s); field index {max(fields)} was asked for")
    npix = int(hdr.get("NAXIS2", 0)) * int(getattr(cols[fields[0]].format, "repeat", 1) or 1)
    nside_of_length(npix, what)


def read_map(
    path: str | Path,
    fields: tuple[int, ...] = (0, 1),
    unit: str | None = None,
    to_unit: str | None = None,
    nside: int | None = None,
    freq_ghz: float | None = None,
    what: str | None = None,
) -> MapFile:
    """Read fields of a HEALPix FITS map.

    Parameters
    ----------
    path : path
        The FITS file.
    fields : tuple of int
        Columns to read (``(1, 2)`` for Q, U of an I/Q/U file).
    unit : str, optional
        Unit of the file, overriding its header (needed for files whose header does not say,
        such as the WMAP maps: ``unit='mK_CMB'``).
    to_unit : str, optional
        Convert to this unit (needs the frequency: from ``freq_ghz`` or the header ``FREQ``).
    nside : int, optional
        Downgrade to this Nside by sub-pixel averaging; upgrading is refused.
    """
    import healpy as hp
    from astropy.io import fits
    what = what or str(path)
    p = Path(path)
    if not p.is_file():
        raise MapError(f"map file not found: {p}")
    try:
        with fits.open(p) as hdul:
            hdr = hdul[1].header if len(hdul) > 1 else hdul[0].header
            header = dict(hdr)
            file_unit = unit or _header_unit(hdr, fields[0])
            # Test-suite fix: healpy's own message for a table of the wrong length ("Wrong pixel
            # number") does not name the length; check it first so the error does.
            _check_table_length(hdul, fields, what)
        data = hp.read_map(str(p), field=list(fields), nest=False, dtype=np.float64)
    except (OSError, IndexError, ValueError, TypeError, KeyError) as exc:
        raise MapError(f"cannot read HEALPix map {p}: {exc}") from None
    data = np.atleast_2d(np.asarray(data, dtype=np.float64))
    npix = data.shape[-1]
    file_nside = nside_of_length(npix, what)
    # healpy's UNSEEN marks missing pixels; treat them as NaN so that they are refused below
    data = np.where(np.isclose(data, hp.UNSEEN), np.nan, data)
    check_finite(data, what)
    if file_unit is None:
        raise MapError(f"missing unit for {what}: the header has no TUNITn/BUNIT; pass the unit (e.g. mK_CMB)")
    if file_unit != DIMENSIONLESS:
        parse_unit(file_unit)
    source_nside = file_nside
    freq = freq_ghz if freq_ghz is not None else header.get("FREQ")
    out_unit = file_unit
    if to_unit is not None:
        if freq is None and parse_unit(file_unit).scale != parse_unit(to_unit).scale:
            raise MapError(f"cannot convert {what} from {file_unit} to {to_unit}: its frequency is unknown")
        data = data * conversion_factor(file_unit, to_unit, float(freq) if freq is not None else 100.0)
        out_unit = to_unit
    if nside is not None:
        target = check_nside(nside)
        if target > file_nside:
            raise MapError(f"{what} has Nside {file_nside}; it cannot be upgraded to Nside {target}")
        if target < file_nside:
            data = np.asarray(hp.ud_grade(data, target, order_in=ORDERING, order_out=ORDERING))
            data = np.atleast_2d(data)
        file_nside = target
    return MapFile(maps=data, unit=out_unit, nside=file_nside, freq_ghz=None if freq is None else float(freq), header=header, source_nside=source_nside)


def write_json(path: str | Path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj)}")


def git_commit() -> str | None:
    """The git commit of the fgbias source tree, when it is a checkout."""
    src = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=5).stdout.strip()
    return out.stdout.strip() + ("-dirty" if dirty else "")


#: The command line of this process, set by :func:`fgbias.cli.main` (``sys.argv`` otherwise).
COMMAND_LINE: list[str] | None = None


def provenance(**extra) -> dict:
    """Who made a product and how: version, commit, command line, platform, time."""
    import healpy
    import scipy

    return {
        "package": "fgbias",
        "version": __version__,
        "git_commit": git_commit(),
        "command_line": COMMAND_LINE if COMMAND_LINE is not None else [Path(sys.argv[0]).name, *sys.argv[1:]],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "healpy": healpy.__version__,
        "platform": platform.platform(),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "cwd": os.getcwd(),
        **extra,
    }
