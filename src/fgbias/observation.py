"""The data that flows from the sky to the separation: multi-frequency Q/U maps and their noise.

On disk (``fgbias simulate --out DIR``, or a user's own folder of the same layout)::

    DIR/maps/<channel>.fits   Q, U in uK_CMB (header: FREQ [GHz], BUNIT, POLCCONV)
    DIR/noise.json            per channel: frequency, sigma per pixel (uK_CMB and uK_RJ), depth
    DIR/mask.fits             1 = keep (the likelihood's Galactic mask)

A user may instead give a TOML file listing maps in any unit and Nside (see
:func:`read_observation`); the maps are converted to uK_CMB and downgraded on reading.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fgbias.errors import ConfigError, MapError
from fgbias.instrument import Channel
from fgbias.io import check_finite, nside_of_length, read_map
from fgbias.units import DIMENSIONLESS, MAP_UNIT, cmb_to_rj


@dataclass(frozen=True)
class Observation:
    """Multi-frequency Q/U maps with white noise.

    Attributes
    ----------
    channels : tuple of Channel
        In the order of the first axis of ``maps``.
    maps : ndarray, shape (n_chan, 2, npix)
        Q and U in uK_CMB, RING.
    sigma : ndarray, shape (n_chan, 2, npix)
        Per-pixel white-noise standard deviation in uK_CMB (uncorrelated between pixels,
        Stokes parameters and channels).
    mask : ndarray of bool, shape (npix,), optional
        True where the likelihood keeps the pixel.
    """

    channels: tuple[Channel, ...]
    maps: np.ndarray
    sigma: np.ndarray
    mask: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.channels)
        if self.maps.ndim != 3 or self.maps.shape[:2] != (n, 2):
            raise MapError(f"maps must have shape ({n}, 2, npix) for {n} channels, got {self.maps.shape}")
        nside_of_length(self.maps.shape[-1], "observation maps")
        if self.sigma.shape != self.maps.shape:
            raise MapError(f"noise sigma has shape {self.sigma.shape}, maps have {self.maps.shape}")
        check_finite(self.maps, "observation maps")
        if not np.all(np.isfinite(self.sigma)) or np.any(self.sigma <= 0):
            raise MapError(f"noise sigma must be positive and finite; minimum is {float(np.nanmin(self.sigma))}")
        if self.mask is not None and self.mask.shape != (self.maps.shape[-1],):
            raise MapError(f"mask has {self.mask.shape[0]} pixels, maps have {self.maps.shape[-1]}")

    @property
    def nside(self) -> int:
        return nside_of_length(self.maps.shape[-1])

    @property
    def npix(self) -> int:
        return self.maps.shape[-1]

    @property
    def freqs_ghz(self) -> np.ndarray:
        return np.array([c.freq_ghz for c in self.channels])

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.channels]

    def in_rj(self) -> tuple[np.ndarray, np.ndarray]:
        """``(maps, sigma)`` in uK_RJ, the unit of the parametric model."""
        f = cmb_to_rj(self.freqs_ghz)[:, None, None]
        return self.maps * f, self.sigma * f

    def select(self, names: list[str] | None) -> "Observation":
        """The observation restricted to channels ``names`` (in the given order)."""
        if names is None:
            return self
        index = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise ConfigError(f"channel {missing[0]!r} is not in the data; channels are {', '.join(self.names)}")
        idx = [index[n] for n in names]
        return replace(self, channels=tuple(self.channels[i] for i in idx), maps=self.maps[idx], sigma=self.sigma[idx])


def noise_table(channels, sigma: np.ndarray) -> dict:
    """The content of ``noise.json``: per-channel sigma (uniform or summarized) and units."""
    out = {"unit": MAP_UNIT, "description": "white noise standard deviation per pixel in Q and U", "channels": {}}
    for ch, s in zip(channels, sigma):
        uniform = bool(np.all(s == s.flat[0]))
        f = float(cmb_to_rj(ch.freq_ghz))
        entry = {
            "freq_ghz": ch.freq_ghz,
            "sigma_uK_CMB": float(s.flat[0]) if uniform else None,
            "sigma_uK_RJ": float(s.flat[0]) * f if uniform else None,
            "depth_uK_CMB_arcmin": ch.depth_uk_arcmin,
            "fwhm_arcmin": ch.fwhm_arcmin,
            "uniform": uniform,
        }
        if not uniform:
            entry["sigma_map"] = f"noise/{ch.name}.fits"
        out["channels"][ch.name] = entry
    return out


def _noise_entries(noise_path: Path) -> dict[str, dict]:
    """The per-channel entries of ``noise.json``, each checked for the keys it needs."""
    try:
        table = json.loads(noise_path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read {noise_path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"malformed {noise_path}: not JSON ({exc})") from None
    if not isinstance(table, dict) or not isinstance(table.get("channels"), dict):
        raise ConfigError(f"malformed {noise_path}: expected an object with a \"channels\" object "
                          f"(channel name -> entry), got {type(table).__name__}"
                          + ("" if not isinstance(table, dict) else " without one"))
    chans = table["channels"]
    if not chans:
        raise ConfigError(f"malformed {noise_path}: \"channels\" is empty")
    for name, entry in chans.items():
        if not isinstance(entry, dict):
            raise ConfigError(f"malformed {noise_path}: the entry of channel {name!r} is not an object")
        need = ["freq_ghz"] + (["sigma_uK_CMB"] if entry.get("uniform", True) else ["sigma_map"])
        for key in need:
            if entry.get(key) is None:
                raise ConfigError(f"malformed {noise_path}: channel {name!r} lacks {key!r}")
        try:
            float(entry["freq_ghz"])
            if entry.get("uniform", True):
                float(entry["sigma_uK_CMB"])
        except (TypeError, ValueError):
            raise ConfigError(f"malformed {noise_path}: channel {name!r} has a non-numeric freq_ghz or "
                              f"sigma_uK_CMB") from None
    return chans


def read_observation(path: str | Path, nside: int | None = None, full_sky: bool = False) -> Observation:
    """Read an observation from a simulation folder (``maps/``, ``noise.json``, ``mask.fits``).

    Channels are taken from ``noise.json`` (which gives their frequencies and noise); the maps
    are read in whatever unit their headers state and converted to uK_CMB.  The inputs must be
    complete: every ``maps/*.fits`` needs its ``noise.json`` entry and the reverse, every map the
    same Nside, and ``mask.fits`` must be there unless ``full_sky`` asks for a full-sky
    analysis -- a missing piece is an error, never a silently smaller analysis.

    Parameters
    ----------
    path : str or Path
        The folder, or a data TOML (:func:`read_observation_config`).
    nside : int, optional
        Downgrade every map to this Nside.
    full_sky : bool
        Accept a folder without ``mask.fits`` (every pixel kept).

    Raises
    ------
    ConfigError, MapError
        A missing or malformed file, a channel map without noise or noise without a map, maps
        of different Nside, or no mask (unless ``full_sky``).
    """
    root = Path(path)
    if root.suffix == ".toml":
        return read_observation_config(root, nside=nside, full_sky=full_sky)
    if not root.is_dir():
        raise ConfigError(f"not a simulation folder or data TOML: {root}")
    noise_path = root / "noise.json"
    if not noise_path.is_file():
        raise ConfigError(f"not a simulation folder (no noise.json): {root}")
    chan_table = _noise_entries(noise_path)
    on_disk = {p.stem for p in (root / "maps").glob("*.fits")} if (root / "maps").is_dir() else set()
    no_noise = sorted(on_disk - set(chan_table))
    if no_noise:
        raise ConfigError(f"channel map maps/{no_noise[0]}.fits of {root} has no entry in noise.json "
                          f"(channels there: {', '.join(chan_table)}); add its noise or remove the map")
    no_map = [n for n in chan_table if n not in on_disk]
    if no_map:
        raise ConfigError(f"noise.json of {root} lists channel {no_map[0]!r} but maps/{no_map[0]}.fits is missing")
    if not (root / "mask.fits").is_file() and not full_sky:
        raise ConfigError(f"{root} has no mask.fits: add the mask (1 = keep), or ask for a full-sky analysis "
                          f"explicitly (--full-sky)")
    channels, maps, sigmas = [], [], []
    for name, entry in chan_table.items():
        freq = float(entry["freq_ghz"])
        mf = read_map(root / "maps" / f"{name}.fits", fields=(0, 1), to_unit=MAP_UNIT, freq_ghz=freq, nside=nside)
        if maps and mf.maps.shape != maps[0].shape:
            raise MapError(f"channel map maps/{name}.fits of {root} has Nside {mf.nside}, the first channel "
                           f"{channels[0].name} has Nside {nside_of_length(maps[0].shape[-1])}; every channel must "
                           f"have one Nside")
        try:
            channels.append(Channel(name=name, freq_ghz=freq,
                                    depth_uk_arcmin=float(entry.get("depth_uK_CMB_arcmin") or 0.0),
                                    fwhm_arcmin=float(entry.get("fwhm_arcmin") or 0.0)))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"malformed {noise_path}: channel {name!r}: {exc}") from None
        maps.append(mf.maps)
        if entry.get("uniform", True):
            s = float(entry["sigma_uK_CMB"])
            if not s > 0 or not np.isfinite(s):
                raise MapError(f"negative, zero or non-finite noise level for channel {name}: {s}")
            # white noise averaged over k^2 sub-pixels when downgrading: sigma / k
            scale = mf.nside / mf.source_nside
            sigmas.append(np.full_like(mf.maps, s * scale))
        else:
            sm = read_map(root / str(entry["sigma_map"]), fields=(0, 1), to_unit=MAP_UNIT, freq_ghz=freq)
            if sm.maps.shape != mf.maps.shape:
                raise MapError(f"noise map of {name} has Nside {sm.nside}, its map Nside {mf.nside}; downgrading "
                               "noise maps is not supported")
            sigmas.append(sm.maps)
    mask = None
    if (root / "mask.fits").is_file():
        mask = read_map(root / "mask.fits", fields=(0,), unit=DIMENSIONLESS, nside=nside).maps[0]
        if mask.shape[0] != maps[0].shape[-1]:
            raise MapError(f"mask has {mask.shape[0]} pixels, maps have {maps[0].shape[-1]}")
        mask = mask > 0.5
    order = np.argsort([c.freq_ghz for c in channels], kind="stable")
    return Observation(
        channels=tuple(channels[i] for i in order),
        maps=np.stack([maps[i] for i in order]),
        sigma=np.stack([sigmas[i] for i in order]),
        mask=mask,
        meta={"source": str(root), "full_sky": mask is None},
    )


_CHANNEL_KEYS = {"name", "freq_ghz", "map", "unit", "fields", "sigma_uk", "sigma_unit", "sigma_map", "depth_uk_arcmin"}


def read_observation_config(path: str | Path, nside: int | None = None, full_sky: bool = False) -> Observation:
    """An observation of user maps described by a TOML file (real data, e.g. WMAP).

    Example::

        nside = 16                      # downgrade everything to this Nside (optional)
        mask = "mask.fits"              # 1 = keep (optional; downgraded, kept where > 0.5)
        [[channels]]
        name = "WMAP_V"
        freq_ghz = 61.0
        map = "wmap_band_iqumap_r9_7yr_V_v4_udgraded32.fits"
        unit = "mK_CMB"                 # only if the FITS header does not state it
        fields = [1, 2]                 # the Q and U columns (default [0, 1])
        sigma_uk = 8.0                  # white-noise sigma per pixel AT THE TARGET Nside ...
        sigma_unit = "uK_CMB"           # ... in this unit (default uK_CMB); or depth_uk_arcmin

    Paths are relative to the TOML file. The maps are converted to uK_CMB.  Without ``mask``
    the file is refused unless ``full_sky`` asks for a full-sky analysis explicitly.
    """
    from fgbias.config import load_toml
    from fgbias.sky.mask import user_mask
    from fgbias.units import conversion_factor, pixel_side_arcmin

    path = Path(path)
    data = load_toml(path)
    base = path.resolve().parent
    unknown = set(data) - {"nside", "mask", "channels", "model", "description"}
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r} in {path}")
    target = data.get("nside", nside) if nside is None else nside
    specs = data.get("channels") or []
    if not specs:
        raise ConfigError(f"no [[channels]] in {path}")
    channels, maps, sigmas = [], [], []
    for spec in specs:
        bad = set(spec) - _CHANNEL_KEYS
        if bad:
            raise ConfigError(f"unknown key {sorted(bad)[0]!r} in a channel of {path}")
        try:
            name, freq, fname = str(spec["name"]), float(spec["freq_ghz"]), str(spec["map"])
        except KeyError as exc:
            raise ConfigError(f"a channel of {path} lacks {exc.args[0]!r}") from None
        mf = read_map(base / fname, fields=tuple(spec.get("fields", (0, 1))), unit=spec.get("unit"),
                      to_unit=MAP_UNIT, nside=target, freq_ghz=freq, what=f"channel {name} map {fname}")
        px = pixel_side_arcmin(mf.nside)
        unit = spec.get("sigma_unit", MAP_UNIT)
        if "sigma_uk" in spec:
            sig = float(spec["sigma_uk"]) * conversion_factor(unit, MAP_UNIT, freq)
            sigma = np.full_like(mf.maps, sig)
        elif "depth_uk_arcmin" in spec:
            sigma = np.full_like(mf.maps, float(spec["depth_uk_arcmin"]) / px * conversion_factor(unit, MAP_UNIT, freq))
        elif "sigma_map" in spec:
            sigma = read_map(base / spec["sigma_map"], fields=(0, 1), unit=spec.get("sigma_unit"), to_unit=MAP_UNIT,
                             freq_ghz=freq, what=f"channel {name} sigma map").maps
            if sigma.shape != mf.maps.shape:
                raise MapError(f"channel {name}: sigma map has {sigma.shape[-1]} pixels, the map {mf.maps.shape[-1]}")
        else:
            raise ConfigError(f"channel {name} of {path}: give its noise as sigma_uk, depth_uk_arcmin or sigma_map")
        if np.any(sigma <= 0):
            raise MapError(f"channel {name}: negative or zero noise level {float(sigma.min())}")
        channels.append(Channel(name=name, freq_ghz=freq, depth_uk_arcmin=float(sigma.flat[0]) * px))
        maps.append(mf.maps)
        sigmas.append(sigma)
    shapes = {m.shape for m in maps}
    if len(shapes) != 1:
        raise MapError(f"the channels of {path} have different Nside; set nside = N to downgrade them to one")
    mask = None
    if data.get("mask"):
        mask = user_mask(str(base / data["mask"]), nside_of_length(maps[0].shape[-1]))
    elif not full_sky:
        raise ConfigError(f"{path} names no mask: add mask = \"FILE\" (1 = keep), or ask for a full-sky analysis "
                          "explicitly (--full-sky)")
    order = np.argsort([c.freq_ghz for c in channels], kind="stable")
    return Observation(channels=tuple(channels[i] for i in order), maps=np.stack([maps[i] for i in order]),
                       sigma=np.stack([sigmas[i] for i in order]), mask=mask, meta={"source": str(path)})
