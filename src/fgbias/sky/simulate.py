"""Simulated multi-frequency Q/U skies (paper section 3, Table 1).

``d_nu = f_nu^-1 [sum_k s_k(nu)] + CMB + n_nu`` in uK_CMB: the foregrounds are computed in
uK_RJ by the models of :mod:`fgbias.sky.foregrounds` and converted with
:func:`fgbias.units.rj_to_cmb`; the CMB is drawn by :mod:`fgbias.sky.cmb`; the noise is white,
N(0, sigma^2) per pixel in Q and U, sigma from :class:`fgbias.instrument.Channel`.

Randomness: the CMB and noise streams are keyed by (seed, realization) and the channel name,
never by the case, so every case of a given seed sees the same CMB and noise
(:mod:`fgbias.seeds`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgbias.atomic import atomic_directory
from fgbias.config import CaseConfig, dump_toml, with_overrides
from fgbias.errors import ConfigError
from fgbias.instrument import Instrument, combine
from fgbias.io import provenance, write_json, write_map
from fgbias.observation import Observation, noise_table
from fgbias.seeds import stream
from fgbias.sky.cmb import cmb_realization
from fgbias.sky.foregrounds import build_foregrounds
from fgbias.sky.mask import make_mask
from fgbias.sky.templates import gaussian_templates, real_templates
from fgbias.spectra import lmax_for_nside
from fgbias.units import DIMENSIONLESS, MAP_UNIT, rj_to_cmb


@dataclass(frozen=True)
class SimulatedSky:
    """A simulated observation and its truth.

    Attributes
    ----------
    case : CaseConfig
        The resolved case (its ``simulation.nside`` is the Nside used).
    r, seed, realization : the CMB tensor-to-scalar ratio and the random stream.
    observation : Observation
        Data maps (n_chan, 2, npix) in uK_CMB with their noise sigma and the mask.
    cmb : ndarray (2, npix)
        The CMB Q/U in uK_CMB.
    components : dict of str -> ndarray (n_chan, 2, npix)
        Each foreground at each channel, in uK_CMB.
    noise : ndarray (n_chan, 2, npix)
        The noise realization in uK_CMB.
    parameters : dict
        The true spectral parameters (:func:`spectral_truth`): name -> (map, unit, description).
    """

    case: CaseConfig
    r: float
    seed: int
    realization: int
    observation: Observation
    cmb: np.ndarray
    components: dict[str, np.ndarray]
    noise: np.ndarray
    parameters: dict = field(default_factory=dict)

    @property
    def nside(self) -> int:
        return self.observation.nside

    @property
    def mask(self) -> np.ndarray:
        return self.observation.mask

    @property
    def total(self) -> np.ndarray:
        """The noiseless sky (n_chan, 2, npix) in uK_CMB: CMB plus every foreground."""
        out = np.broadcast_to(self.cmb, self.observation.maps.shape).copy()
        for comp in self.components.values():
            out += comp
        return out


def resolve_case(case: CaseConfig, nside: int | None = None) -> CaseConfig:
    return case if nside is None else with_overrides(case, nside=nside)


def check_run(r: float, seed: int, realization: int) -> None:
    """ConfigError unless r >= 0 (finite), seed >= 0 and realization >= 0 (integers)."""
    if not (isinstance(r, (int, float)) and np.isfinite(r) and r >= 0):
        raise ConfigError(f"--r must be a non-negative number, got {r}")
    for name, value in (("seed", seed), ("realization", realization)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ConfigError(f"--{name} must be a non-negative integer, got {value}")


def simulate(case: CaseConfig, r: float, seed: int, nside: int | None = None, realization: int = 0) -> SimulatedSky:
    """Simulate the sky of ``case`` for tensor-to-scalar ratio ``r``.

    Parameters
    ----------
    case : CaseConfig
        Its ``simulation`` part is used.
    r : float
        Tensor-to-scalar ratio of the CMB (>= 0).
    seed : int
        Seed of the random streams (>= 0).
    nside : int, optional
        Override of ``case.simulation.nside``.
    realization : int
        Index of the realization within an ensemble.
    """
    check_run(r, seed, realization)
    case = resolve_case(case, nside)
    sim = case.simulation
    nside = sim.nside
    npix = 12 * nside**2
    instrument: Instrument = combine(sim.instrument)

    if sim.templates.kind == "real":
        templates = real_templates(nside)
    else:
        t = sim.templates
        templates = gaussian_templates(nside, seed, realization, t.ell_slope_sync, t.ell_slope_dust,
                                       t.latitude_scale, t.latitude_floor)
    models = build_foregrounds(sim, templates, nside)

    cmb = (cmb_realization(nside, r, seed, realization, tau=sim.cmb.tau, lmax=lmax_for_nside(nside),
                           a_lens=sim.cmb.a_lens)
           if sim.cmb.enabled else np.zeros((2, npix)))
    freqs = np.array(instrument.freqs_ghz)
    to_cmb = rj_to_cmb(freqs)
    components = {m.name: np.stack([m.get_emission(nu) * k for nu, k in zip(freqs, to_cmb)]) for m in models}

    sigma = np.stack([np.full((2, npix), ch.sigma_pix(nside)) for ch in instrument.channels])
    if sim.noise:
        noise = np.stack([stream(seed, "noise", realization, ch.name).standard_normal((2, npix))
                          for ch in instrument.channels]) * sigma
    else:
        noise = np.zeros_like(sigma)
    maps = cmb[None] + noise
    for comp in components.values():
        maps = maps + comp
    obs = Observation(channels=instrument.channels, maps=maps, sigma=sigma, mask=make_mask(sim.mask, nside),
                      meta={"case": case.id, "r": r, "tau": sim.cmb.tau, "a_lens": sim.cmb.a_lens, "seed": seed,
                            "realization": realization})
    return SimulatedSky(case=case, r=float(r), seed=int(seed), realization=int(realization), observation=obs,
                        cmb=cmb, components=components, noise=noise, parameters=spectral_truth(models, npix))


def spectral_truth(models: list, npix: int) -> dict[str, tuple[np.ndarray, str, str]]:
    """The true spectral parameters of the foreground ``models``, as maps of ``npix`` pixels.

    Returns
    -------
    dict
        file stem (``beta_synchrotron``, ``curvature_synchrotron``, ``beta_dust``,
        ``temperature_dust``, ``beta_freefree``, ``nu_peak_spinning_dust``) -> (map of shape
        (npix,), unit, description).  Uniform parameters are written as constant maps so that
        every truth map is read the same way as the separation's index maps.  A two-component
        dust has no single index and gets no ``beta_dust``.
    """
    from fgbias.sky.foregrounds import PolarizedFraction, Synchrotron, ThermalDust

    def full(value) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=float), (npix,)).copy()

    out: dict[str, tuple[np.ndarray, str, str]] = {}
    for m in models:
        if isinstance(m, Synchrotron):
            out["beta_synchrotron"] = (full(m.beta), DIMENSIONLESS, f"true synchrotron index (pivot {m.nu0_ghz:g} GHz)")
            if m.curvature != 0.0:
                out["curvature_synchrotron"] = (full(m.curvature), DIMENSIONLESS, "true synchrotron curvature C")
        elif isinstance(m, ThermalDust):
            # a line-of-sight superposition is written as the centre of its spreads
            if m.model in ("power_law", "mbb", "mbb_los"):
                out["beta_dust"] = (full(m.beta), DIMENSIONLESS, f"true dust index ({m.model}, pivot {m.nu0_ghz:g} GHz)")
            if m.model in ("mbb", "mbb_los"):
                out["temperature_dust"] = (full(m.temperature_k), "K", "true dust temperature")
        elif isinstance(m, PolarizedFraction) and m.sed_kind == "free_free":
            out["beta_freefree"] = (full(m.beta), DIMENSIONLESS, "true free-free index")
        elif isinstance(m, PolarizedFraction):
            out["nu_peak_spinning_dust"] = (full(m.nu_peak_ghz), "GHz", "true spinning-dust peak frequency")
    return out


def write_simulation(sky: SimulatedSky, out: str | Path, overwrite: bool = False) -> Path:
    """Write a simulation folder atomically (see :mod:`fgbias.observation` for the layout).

    Layout: ``maps/<channel>.fits``, ``truth/<channel>/<component>.fits`` and ``total.fits``
    (noiseless sky), ``truth/cmb.fits``, the true spectral parameters
    ``truth/beta_synchrotron.fits``, ``truth/beta_dust.fits`` (and curvature, temperature,
    free-free index, spinning-dust peak where the case has them; :func:`spectral_truth`, unit in
    ``BUNIT``), ``mask.fits``, ``noise.json``, ``config.resolved.toml`` and ``provenance.json``.
    Maps in uK_CMB.
    """
    out = Path(out)
    obs = sky.observation
    with atomic_directory(out, overwrite=overwrite) as tmp:
        (tmp / "maps").mkdir()
        truth = tmp / "truth"
        truth.mkdir()
        total = sky.total
        for i, ch in enumerate(obs.channels):
            write_map(tmp / "maps" / f"{ch.name}.fits", obs.maps[i], MAP_UNIT, freq_ghz=ch.freq_ghz,
                      extra={"CHANNEL": ch.name, "CONTENT": "simulated data"})
            cdir = truth / ch.name
            cdir.mkdir()
            write_map(cdir / "cmb.fits", sky.cmb, MAP_UNIT, freq_ghz=ch.freq_ghz, extra={"CONTENT": "cmb"})
            for name, comp in sky.components.items():
                write_map(cdir / f"{name}.fits", comp[i], MAP_UNIT, freq_ghz=ch.freq_ghz, extra={"CONTENT": name})
            write_map(cdir / "total.fits", total[i], MAP_UNIT, freq_ghz=ch.freq_ghz,
                      extra={"CONTENT": "noiseless sky"})
        write_map(truth / "cmb.fits", sky.cmb, MAP_UNIT, extra={"CONTENT": "cmb"})
        for stem, (values, unit, content) in sky.parameters.items():
            write_map(truth / f"{stem}.fits", values[None], unit, (stem.upper()[:60],), extra={"CONTENT": content})
        write_map(tmp / "mask.fits", obs.mask.astype(float)[None], DIMENSIONLESS, names=("MASK",),
                  extra={"CONTENT": "mask, 1 = keep", "FSKY": float(obs.mask.mean())})
        write_json(tmp / "noise.json", noise_table(obs.channels, obs.sigma))
        run = {"r": sky.r, "seed": sky.seed, "realization": sky.realization}
        (tmp / "config.resolved.toml").write_text(dump_toml(sky.case, extra=run))
        cmb = sky.case.simulation.cmb
        write_json(tmp / "provenance.json", provenance(
            seeds={"seed": sky.seed, "realization": sky.realization,
                   "streams": "SeedSequence(seed, spawn_key=(stream, realization, crc32(channel)))"},
            case=sky.case.id, r=sky.r, nside=sky.nside,
            # the CMB's truth (also in config.resolved.toml, [simulation.cmb]): fgbias likelihood
            # takes its default --a-lens from here
            cmb={"enabled": cmb.enabled, "r": sky.r, "tau": cmb.tau, "a_lens": cmb.a_lens}))
    return out


def read_noiseless_sky(simdir: str | Path, names, nside: int) -> np.ndarray:
    """The noiseless sky of a simulation folder written by :func:`write_simulation`.

    Parameters
    ----------
    simdir : path
        The folder (``truth/<channel>/total.fits``).
    names : sequence of str
        Channels, in the order wanted (an observation's ``names``).
    nside : int

    Returns
    -------
    ndarray (C, 2, npix)
        Q/U in uK_CMB: what the ``response_sim`` hand-off simulates the noise about.

    Raises
    ------
    MapError
        When the folder has no noiseless sky for a channel (not a simulation folder).
    """
    from fgbias.errors import MapError
    from fgbias.io import read_map

    simdir = Path(simdir)
    out = []
    for name in names:
        path = simdir / "truth" / name / "total.fits"
        if not path.is_file():
            raise MapError(f"{simdir} has no noiseless sky for channel {name} ({path.relative_to(simdir)}): "
                           f"a reference sky needs a simulation folder written by fgbias simulate")
        out.append(read_map(path, unit=MAP_UNIT, nside=nside, what=f"noiseless sky of {name}").maps)
    return np.stack(out)
