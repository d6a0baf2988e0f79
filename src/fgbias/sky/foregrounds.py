"""Foreground emission models: one class per component, each with ``get_emission(nu_ghz)``.

Every ``get_emission`` returns the Q/U emission (2, npix) in uK_RJ at one frequency; the
numerics are the free functions of :mod:`fgbias.sed`. Models are built from a
:class:`fgbias.config.SimulationConfig` and :class:`fgbias.sky.templates.Templates` by
:func:`build_foregrounds`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgbias import sed
from fgbias.config import SimulationConfig
from fgbias.sky.templates import Templates, user_qu_template


@dataclass(frozen=True)
class Synchrotron:
    """Power law or log-parabola from a Q/U template at ``nu0_ghz`` (paper eq. 7-8).

    ``beta`` is a number (uniform) or a map (model 4); ``curvature`` is C of
    :func:`fgbias.sed.curved_power_law` (0 for a power law).
    """

    qu: np.ndarray
    beta: float | np.ndarray
    curvature: float = 0.0
    nu0_ghz: float = 23.0
    name: str = "synchrotron"

    def get_emission(self, nu_ghz: float) -> np.ndarray:
        if self.curvature == 0.0:
            scale = sed.power_law(nu_ghz, self.nu0_ghz, self.beta)
        else:
            scale = sed.curved_power_law(nu_ghz, self.nu0_ghz, self.beta, self.curvature)
        return self.qu * scale


@dataclass(frozen=True)
class ThermalDust:
    """Thermal dust from a Q/U template at ``nu0_ghz``: power law, one- or two-component MBB,
    or a line-of-sight superposition of MBBs (``mbb_los``).

    ``beta`` and ``temperature_k`` are numbers (uniform) or maps (the PySM-d1 ones).
    """

    qu: np.ndarray
    model: str = "power_law"
    beta: float | np.ndarray = 1.5
    temperature_k: float | np.ndarray = 19.6
    two_component: dict | None = None
    nu0_ghz: float = 353.0
    los: dict | None = None
    name: str = "dust"

    def sed(self, nu_ghz: float):
        if self.model == "power_law":
            return sed.power_law(nu_ghz, self.nu0_ghz, self.beta)
        if self.model == "mbb":
            return sed.modified_blackbody(nu_ghz, self.nu0_ghz, self.beta, self.temperature_k)
        if self.model == "mbb_los":
            return sed.mbb_los(nu_ghz, self.nu0_ghz, self.beta, self.temperature_k, **(self.los or {}))
        if self.model == "two_component":
            return sed.two_component_dust(nu_ghz, self.nu0_ghz, **(self.two_component or {}))
        raise ValueError(f"unknown dust model {self.model!r}")

    def get_emission(self, nu_ghz: float) -> np.ndarray:
        return self.qu * self.sed(nu_ghz)


@dataclass(frozen=True)
class PolarizedFraction:
    """An intensity template polarized by a fixed fraction along given angles (paper 4.2).

    ``Q = p I(nu) cos 2 gamma``, ``U = p I(nu) sin 2 gamma`` with gamma the dust angles: used for
    free-free (power law) and spinning dust (SpDust2) at 1%.
    """

    intensity: np.ndarray
    angle: np.ndarray
    pol_fraction: float
    sed_kind: str
    nu0_ghz: float
    beta: float = -2.14
    nu_peak_ghz: float = 30.0
    name: str = "freefree"

    def get_emission(self, nu_ghz: float) -> np.ndarray:
        if self.sed_kind == "free_free":
            scale = sed.free_free(nu_ghz, self.nu0_ghz, self.beta)
        else:
            scale = sed.spinning_dust(nu_ghz, self.nu0_ghz, self.nu_peak_ghz)
        p = self.pol_fraction * self.intensity * scale
        return np.stack([p * np.cos(2 * self.angle), p * np.sin(2 * self.angle)])


def region_mean(values: np.ndarray, nside: int, nside_region: int) -> np.ndarray:
    """``values`` (npix at ``nside``, RING) replaced in each HEALPix pixel at ``nside_region`` (a region:
    its NESTED descendants, the regions of :mod:`fgbias.separation.global_fit`) by their plain mean."""
    import healpy as hp

    from fgbias.errors import ConfigError

    if nside_region > nside:
        raise ConfigError(f"dust temperature_nside {nside_region} is above the map's Nside {nside}")
    k2 = (nside // nside_region) ** 2
    nest = hp.reorder(np.asarray(values, dtype=np.float64), r2n=True)
    means = nest.reshape(-1, k2).mean(axis=1)
    return hp.reorder(np.repeat(means, k2), n2r=True)


def dust_qu(cfg, templates: Templates, nside: int) -> np.ndarray:
    """The dust Q/U amplitude at 353 GHz under the configured polarization mode."""
    qu, intensity = templates.dust_qu, templates.dust_i
    if cfg.template_fits:
        qu, user_i = user_qu_template(cfg.template_fits, nside, cfg.nu0_ghz)
        intensity = user_i if user_i is not None else None
    if cfg.polarization == "template":
        return qu
    if intensity is None:
        # a Q/U-only template has no intensity to polarize: its own amplitude is used
        return qu
    # the paper's construction: P = p_obs * I along the template's angles
    gamma = 0.5 * np.arctan2(qu[1], qu[0])
    p = cfg.pol_fraction * intensity
    return np.stack([p * np.cos(2 * gamma), p * np.sin(2 * gamma)])


def build_foregrounds(sim: SimulationConfig, templates: Templates, nside: int) -> list:
    """The foreground models a simulation configuration asks for, in a fixed order."""
    comps: list = []
    s = sim.synchrotron
    if s.enabled:
        qu = templates.sync_qu if s.template_fits is None else user_qu_template(s.template_fits, nside, s.nu0_ghz)[0]
        beta = templates.sync_beta if s.beta == "model4" else float(s.beta)
        curv = s.curvature if s.model == "curved_power_law" else 0.0
        comps.append(Synchrotron(qu=s.amplitude_scale * qu, beta=beta, curvature=curv, nu0_ghz=s.nu0_ghz))
    d = sim.dust
    dqu = dust_qu(d, templates, nside)
    if d.enabled:
        two = dict(t2=d.t2_k, alpha1=d.alpha1, alpha2=d.alpha2, f1=d.f1, q1_over_q2=d.q1_over_q2)
        beta = templates.dust_beta_d1 if d.beta == "d1" else float(d.beta)
        temp = templates.dust_t_d1 if d.temperature_k == "d1" else float(d.temperature_k)
        if d.temperature_nside is not None:
            temp = region_mean(temp, nside, d.temperature_nside)
        los = dict(sigma_beta=d.los_sigma_beta, sigma_t_k=d.los_sigma_t_k, points=d.los_points)
        comps.append(ThermalDust(qu=d.amplitude_scale * dqu, model=d.model, beta=beta, temperature_k=temp,
                                 two_component=two, nu0_ghz=d.nu0_ghz, los=los if d.model == "mbb_los" else None))
    gamma = 0.5 * np.arctan2(dqu[1], dqu[0])
    if sim.freefree.enabled:
        f = sim.freefree
        comps.append(PolarizedFraction(intensity=templates.freefree_i, angle=gamma, pol_fraction=f.pol_fraction,
                                       sed_kind="free_free", nu0_ghz=f.nu0_ghz, beta=f.beta, name="freefree"))
    if sim.spinning_dust.enabled:
        a = sim.spinning_dust
        comps.append(PolarizedFraction(intensity=templates.ame_i, angle=gamma, pol_fraction=a.pol_fraction,
                                       sed_kind="spinning_dust", nu0_ghz=a.nu0_ghz, nu_peak_ghz=a.nu_peak_ghz,
                                       name="spinning_dust"))
    return comps
