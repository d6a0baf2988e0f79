"""Instruments as data: channels, frequencies and white-noise levels.

Presets live in ``fgbias/data/instruments.toml`` (Planck, WMAP K, C-BASS, LiteBIRD and its 600-GHz extension); a user instrument is
a TOML file of the same form, so a new experiment needs no code.  Noise is white and diagonal
(the paper's assumption; no 1/f), equal in Q and U, and stored as a map depth in
uK_CMB arcmin, from which the per-pixel sigma at any Nside follows as depth / pixel side.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

from fgbias.errors import ConfigError
from fgbias.units import T_CMB, conversion_factor, pixel_side_arcmin


@dataclass(frozen=True)
class Channel:
    """One frequency channel.

    Attributes
    ----------
    name : str
        Unique label, also the file name of its map (``maps/<name>.fits``).
    freq_ghz : float
        Centre frequency in GHz (delta-function bandpass).
    depth_uk_arcmin : float
        White-noise depth of the Q and U maps in uK_CMB arcmin.
    fwhm_arcmin : float
        Beam FWHM in arcmin; recorded, not applied (the paper applies no beam).
    """

    name: str
    freq_ghz: float
    depth_uk_arcmin: float
    fwhm_arcmin: float = 0.0

    def sigma_pix(self, nside: int) -> float:
        """Per-pixel white-noise sigma in Q and U at ``nside``, in uK_CMB."""
        return self.depth_uk_arcmin / pixel_side_arcmin(nside)


@dataclass(frozen=True)
class Instrument:
    """An ordered set of channels."""

    name: str
    channels: tuple[Channel, ...]

    @property
    def freqs_ghz(self) -> list[float]:
        return [c.freq_ghz for c in self.channels]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.channels]

    def __add__(self, other: "Instrument") -> "Instrument":
        merged = self.channels + other.channels
        names = [c.name for c in merged]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate channel names in {self.name} + {other.name}: {names}")
        return Instrument(f"{self.name}+{other.name}", merged)

    def sorted(self) -> "Instrument":
        """Channels ordered by frequency (the order of maps and of the separation's data)."""
        return Instrument(self.name, tuple(sorted(self.channels, key=lambda c: c.freq_ghz)))


def _channel_from_dict(spec: dict, where: str) -> Channel:
    allowed = {"name", "freq_ghz", "fwhm_arcmin", "delta_t_over_t", "depth_uk_arcmin",
               "sigma_pix_uk", "sigma_pix_nside", "depth_unit"}
    unknown = set(spec) - allowed
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r} in channel of {where}")
    try:
        name = str(spec["name"])
        freq = float(spec["freq_ghz"])
    except KeyError as exc:
        raise ConfigError(f"channel of {where} lacks {exc.args[0]!r}") from None
    if not (freq > 0 and math.isfinite(freq)):
        raise ConfigError(f"channel {name}: frequency must be positive, got {freq}")
    fwhm = float(spec.get("fwhm_arcmin", 0.0))
    unit = str(spec.get("depth_unit", "uK_CMB"))
    forms = [k for k in ("delta_t_over_t", "depth_uk_arcmin", "sigma_pix_uk") if k in spec]
    if len(forms) != 1:
        raise ConfigError(
            f"channel {name}: give exactly one noise level (delta_t_over_t, depth_uk_arcmin or "
            f"sigma_pix_uk), got {forms or 'none'}"
        )
    form = forms[0]
    value = float(spec[form])
    # Test-suite fix: zero is refused too -- the separation and likelihood weight by 1/sigma^2,
    # and Observation rejected a zero sigma later with a message that did not name the channel.
    if not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"channel {name}: negative, zero or non-finite noise level {form} = {value}")
    if form == "delta_t_over_t":
        if fwhm <= 0:
            raise ConfigError(f"channel {name}: delta_t_over_t needs a positive fwhm_arcmin, got {fwhm}")
        depth = value * T_CMB * 1e6 * fwhm  # uK_CMB arcmin: sigma per FWHM-side pixel x its side
        unit = "uK_CMB"
    elif form == "depth_uk_arcmin":
        depth = value
    else:
        nside_ref = int(spec.get("sigma_pix_nside", 16))
        depth = value * pixel_side_arcmin(nside_ref)
    depth *= conversion_factor(unit, "uK_CMB", freq)
    return Channel(name=name, freq_ghz=freq, depth_uk_arcmin=depth, fwhm_arcmin=fwhm)


def instrument_from_dict(name: str, spec: dict) -> Instrument:
    """Build an :class:`Instrument` from a TOML table ``{description?, channels = [...]}``."""
    if "channels" not in spec or not spec["channels"]:
        raise ConfigError(f"instrument {name!r} has no channels")
    unknown = set(spec) - {"channels", "description"}
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r} in instrument {name!r}")
    chans = tuple(_channel_from_dict(c, name) for c in spec["channels"])
    names = [c.name for c in chans]
    if len(set(names)) != len(names):
        raise ConfigError(f"instrument {name!r} has duplicate channel names: {names}")
    return Instrument(name, chans)


@lru_cache(maxsize=1)
def _presets() -> dict:
    with resources.files("fgbias.data").joinpath("instruments.toml").open("rb") as fh:
        return tomllib.load(fh)


def preset_names() -> list[str]:
    return sorted(_presets())


def load_instrument(name_or_path: str | Path) -> Instrument:
    """A preset by name (``'planck'``, ``'wmap_k'``, ``'cbass'``) or a user TOML file.

    A user file holds either one instrument (``channels = [...]`` at top level) or tables of
    instruments like the presets file, in which case all of them are concatenated.
    """
    presets = _presets()
    key = str(name_or_path)
    if key in presets:
        return instrument_from_dict(key, presets[key])
    path = Path(key)
    if not path.suffix == ".toml":
        raise ConfigError(f"unknown instrument {key!r}: presets are {', '.join(sorted(presets))}, or give a .toml file")
    if not path.is_file():
        raise ConfigError(f"instrument file not found: {key}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"malformed TOML in {key}: {exc}") from None
    if "channels" in data:
        return instrument_from_dict(path.stem, data)
    insts = [instrument_from_dict(k, v) for k, v in data.items() if isinstance(v, dict)]
    if not insts:
        raise ConfigError(f"no instrument found in {key}")
    out = insts[0]
    for inst in insts[1:]:
        out = out + inst
    return out


def combine(names: list[str]) -> Instrument:
    """Concatenate presets or files, ordered by frequency (e.g. ``['planck', 'wmap_k', 'cbass']``)."""
    if not names:
        raise ConfigError("no instrument given")
    inst = load_instrument(names[0])
    for n in names[1:]:
        inst = inst + load_instrument(n)
    return inst.sorted()
