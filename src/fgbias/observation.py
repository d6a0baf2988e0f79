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


def read_observation(path: str | Path, nside: int | None = None) -> Observation:
    """Read an observation from a simulation folder (``maps/``, ``noise.json``, ``mask.fits``).

    Channels are taken from ``noise.json`` (which gives their frequencies and noise); the maps
    are read in whatever unit their headers state and converted to uK_CMB.
    """
    root = Path(path)
    if root.suffix == ".toml":
        return read_observation_config(root, nside=nside)
    noise_path = root / "noise.json"
    if not noise_path.is_file():
        raise ConfigError(f"not a simulation folder (no noise.json): {root}")
    try:
        table = json.loads(noise_path.read_text())
        chan_table = table["channels"]
    except (json.JSONDecodeError, KeyError) as exc:
        raise ConfigError(f"malformed {noise_path}: {exc}") from None
    channels, maps, sigmas = [], [], []
    for name, entry in chan_table.items():
        freq = float(entry["freq_ghz"])
        mf = read_map(root / "maps" / f"{name}.fits", fields=(0, 1), to_unit=MAP_UNIT, freq_ghz=freq, nside=nside)
        channels.append(Channel(name=name, freq_ghz=freq, depth_uk_arcmin=float(entry.get("depth_uK_CMB_arcmin", 0.0)),
                                fwhm_arcmin=float(entry.get("fwhm_arcmin", 0.0))))
        maps.append(mf.maps)
        if entry.get("uniform", True):
            s = float(entry["sigma_uK_CMB"])
            if not s > 0:
                raise MapError(f"negative or zero noise level for channel {name}: {s}")
            # white noise averaged over k^2 sub-pixels when downgrading: sigma / k
            scale = mf.nside / mf.source_nside
            sigmas.append(np.full_like(mf.maps, s * scale))
        else:
            sm = read_map(root / entry["sigma_map"], fields=(0, 1), to_unit=MAP_UNIT, freq_ghz=freq)
            if nside is not None and sm.nside != mf.nside:
                raise MapError(f"noise map of {name} has Nside {sm.nside}; downgrading noise maps is not supported")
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
        meta={"source": str(root)},
    )


_CHANNEL_KEYS = {"name", "freq_ghz", "map", "unit", "fields", "sigma_uk", "sigma_unit", "sigma_map", "depth_uk_arcmin"}


def read_observation_config(path: str | Path, nside: int | None = None) -> Observation:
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

    Paths are relative to the TOML file. The maps are converted to uK_CMB.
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
    order = np.argsort([c.freq_ghz for c in channels], kind="stable")
    return Observation(channels=tuple(channels[i] for i in order), maps=np.stack([maps[i] for i in order]),
                       sigma=np.stack([sigmas[i] for i in order]), mask=mask, meta={"source": str(path)})
