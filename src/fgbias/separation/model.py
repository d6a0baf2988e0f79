"""The parametric model of the separation: mixing matrix, spectral parameters, and their geometry.

Model (paper eq. 3), in antenna temperature (uK_RJ), for one pixel and Stokes parameter::

    s_nu = f(nu) A_cmb + sum_k alpha_k(nu; beta_k) A_k

with ``f = fgbias.units.cmb_to_rj`` (so ``A_cmb`` is in uK_CMB) and the foreground SEDs of
:mod:`fgbias.sed`, normalized to 1 at their pivot ``nu0`` (so ``A_k`` is the component's
amplitude at its pivot in uK_RJ):

==============  ==================  ==============================================
component       sed                 parameters (name, unit)
==============  ==================  ==============================================
synchrotron     power_law           beta (dimensionless)
synchrotron     curved_power_law    beta, curvature (dimensionless)
dust            power_law           beta
dust            mbb                 beta, temperature_k (K)
freefree        power_law           beta
spinning_dust   spdust2             nu_peak_ghz (GHz)
==============  ==================  ==============================================

A parameter given as a float in the :class:`fgbias.config.ModelConfig` is fixed; one given as a
:class:`fgbias.config.Prior` is free, with a Gaussian prior ``N(mean, sigma^2)`` truncated to
hard bounds (``Prior.support``: the bounds given, else ``mean +- 5 sigma``) and normalized over
them.  Free parameters are named ``<component>_<parameter>`` (``synchrotron_beta``,
``dust_temperature_k``) in model order.

Geometry of the spectral parameters
-----------------------------------
The parameters are constant over a *patch*: a HEALPix pixel at ``nside_beta`` (default the map
Nside, i.e. one set per pixel as in the paper).  A patch contains the ``(Nside/Nside_beta)^2``
map pixels whose centres it contains (exact HEALPix nesting: a map pixel's NESTED index
divided by ``(Nside/Nside_beta)^2``).  For Q and U the parameters are either independent
(paper default: each patch carries two parameter sets, one per Stokes parameter, and output
names get a ``_Q`` / ``_U`` suffix) or common (tests F2, G2).

The posterior then factorizes into independent *units*: a unit is one parameter set with the
data it explains -- (patch, Stokes) when Q and U are independent, a patch when common.  A unit
holds ``P`` *elements* (one pixel and Stokes parameter each, ``P = m`` or ``2 m`` with ``m``
pixels per patch), each with its own amplitude vector (amplitudes are always per pixel and
Stokes parameter, 6 N_p of them for three components), so that the likelihood of a unit is the
product of its elements' likelihoods at common spectral parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import healpy as hp
import numpy as np
from scipy.special import ndtr

from fgbias import sed
from fgbias.config import ModelConfig, Prior, describe_model
from fgbias.errors import ConfigError, MapError
from fgbias.observation import Observation
from fgbias.separation.amplitude_prior import AMPLITUDE_PRIORS, AmplitudePrior, resolve_amplitude_prior
from fgbias.units import cmb_to_rj

#: Unit of each spectral parameter (by its key in the component's model table).
PARAM_UNITS = {"beta": "dimensionless", "curvature": "dimensionless", "temperature_k": "K", "nu_peak_ghz": "GHz"}
#: Most free parameters per unit the exact (tensor-grid) sampler accepts.
MAX_EXACT_DIM = 3


@dataclass(frozen=True)
class ParamSpec:
    """One spectral parameter of a component.

    Attributes
    ----------
    component : str
        Component name (``'synchrotron'``, ``'dust'``, ``'freefree'``, ``'spinning_dust'``).
    key : str
        Parameter key in the component's table (``'beta'``, ``'temperature_k'``, ...).
    value : float or None
        The fixed value, or None when free.
    prior : Prior or None
        The Gaussian prior when free.
    """

    component: str
    key: str
    value: float | None
    prior: Prior | None

    @property
    def name(self) -> str:
        return f"{self.component}_{self.key}"

    @property
    def unit(self) -> str:
        return PARAM_UNITS[self.key]

    @property
    def free(self) -> bool:
        return self.prior is not None


@dataclass(frozen=True)
class Component:
    """A foreground component: its SED and its parameters (fixed and free)."""

    name: str
    sed: str
    nu0_ghz: float
    params: tuple[ParamSpec, ...]


def _check_prior(spec: ParamSpec) -> None:
    """Re-check a prior (a Prior built with ``model_construct`` skips pydantic's validation)."""
    p = spec.prior
    if not (isinstance(p.sigma, (int, float)) and math.isfinite(p.sigma) and p.sigma > 0):
        raise ConfigError(f"prior on {spec.name} must have a positive sigma, got {p.sigma}")
    if not math.isfinite(p.mean):
        raise ConfigError(f"prior on {spec.name} must have a finite mean, got {p.mean}")
    lo, hi = p.support
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"prior bounds on {spec.name} must be finite and increasing, got {[lo, hi]}")
    if not lo <= p.mean <= hi:
        raise ConfigError(f"prior bounds {[lo, hi]} on {spec.name} exclude the prior mean {p.mean}")
    if spec.key in ("temperature_k", "nu_peak_ghz") and lo <= 0:
        raise ConfigError(f"prior support of {spec.name} reaches {lo:g} {spec.unit}; it must stay positive "
                          f"(give bounds, e.g. bounds = [{max(p.mean / 4, 1e-3):g}, {p.mean + 5 * p.sigma:g}])")


#: Closest (in prior sigmas) that a point where two power-law SEDs coincide may come to a prior
#: mean before the model is refused as not identifiable (beyond it the support is clipped).
IDENTIFIABILITY_SIGMA = 3.5
#: Gap (in prior sigmas) left between a clipped support and that point.
IDENTIFIABILITY_GAP = 0.5


def _identifiable(comps: list[Component]) -> tuple[list[Component], list[str]]:
    """Clip supports so that no two power-law SEDs can coincide; refuse models where they must.

    Two power laws ``(nu/nu_a)^beta_a`` and ``(nu/nu_b)^beta_b`` are proportional whenever
    ``beta_a = beta_b``, whatever their pivots.  There the two amplitudes are degenerate, and
    with flat (improper) amplitude priors the marginal posterior diverges like
    ``1 / |beta_a - beta_b|`` -- an improper posterior.  The paper's tests F and G (synchrotron
    -2.5 +- 0.5 or -2.8 +- 0.5, dust 1.5 +- 0.5, default +-5 sigma supports) put that line 4 (3.7)
    prior sigmas from both means, where a Gibbs chain never goes, but a grid does -- and near it
    the conditional CMB mean swings wildly (large amplitudes that cancel), so even at prior
    density e^-16 it adds visibly to the CMB variance of low signal-to-noise pixels.  So the two
    supports are split at the point equally many sigmas (k) from both means, each stopping
    ``IDENTIFIABILITY_GAP = 0.5`` of its sigma short of it, where the two SEDs still differ by an
    index of one sigma: a cut of the prior mass of 2e-4 (4e-4 for test G) per parameter.  With a
    fixed power law (free-free at -2.14) the free index's support stops half a sigma short of that
    value.  Where the coincidence point lies within ``IDENTIFIABILITY_SIGMA`` prior sigmas of a
    mean the model is refused: give bounds.
    """
    notes = []
    pl = [(ci, c.params[0]) for ci, c in enumerate(comps) if c.sed == "power_law"]
    new = {ci: c.params[0] for ci, c in enumerate(comps)}
    for i in range(len(pl)):
        for j in range(i + 1, len(pl)):
            (ca, a), (cb, b) = (pl[i][0], new[pl[i][0]]), (pl[j][0], new[pl[j][0]])
            if not a.free and not b.free:
                continue
            if a.free and b.free:
                lo_a, hi_a = a.prior.support
                lo_b, hi_b = b.prior.support
                if max(lo_a, lo_b) >= min(hi_a, hi_b):
                    continue
                (low, cl), (high, ch) = sorted([(a, ca), (b, cb)], key=lambda t: t[0].prior.mean)
                x = (low.prior.mean * high.prior.sigma + high.prior.mean * low.prior.sigma) / (low.prior.sigma + high.prior.sigma)
                k = (x - low.prior.mean) / low.prior.sigma
                if k < IDENTIFIABILITY_SIGMA:
                    raise ConfigError(
                        f"the model is not identifiable: {low.name} and {high.name} are both power laws and their "
                        f"priors overlap ({k:.1f} sigma apart from the point where they coincide); give bounds that "
                        f"keep {low.name} below and {high.name} above some value")
                lo_l, hi_l = low.prior.support
                lo_h, hi_h = high.prior.support
                cut_l = x - IDENTIFIABILITY_GAP * low.prior.sigma
                cut_h = x + IDENTIFIABILITY_GAP * high.prior.sigma
                new[cl] = ParamSpec(low.component, low.key, None,
                                    Prior(mean=low.prior.mean, sigma=low.prior.sigma, bounds=(lo_l, min(hi_l, cut_l))))
                new[ch] = ParamSpec(high.component, high.key, None,
                                    Prior(mean=high.prior.mean, sigma=high.prior.sigma, bounds=(max(lo_h, cut_h), hi_h)))
                notes.append(f"supports of {low.name} and {high.name} cut at {cut_l:.3f} and {cut_h:.3f} "
                             f"({k - IDENTIFIABILITY_GAP:.1f} prior sigma from their means) so that the two power "
                             f"laws cannot coincide")
            else:
                free, fixed, cf = (a, b, ca) if a.free else (b, a, cb)
                lo, hi = free.prior.support
                v = fixed.value
                if not lo < v < hi:
                    continue
                k = abs(v - free.prior.mean) / free.prior.sigma
                if k < IDENTIFIABILITY_SIGMA:
                    raise ConfigError(
                        f"the model is not identifiable: {free.name} can equal the fixed power-law index "
                        f"{fixed.name} = {v:g} ({k:.1f} prior sigma from its mean); give {free.name} bounds that exclude it")
                gap = IDENTIFIABILITY_GAP * free.prior.sigma
                bounds = (lo, min(hi, v - gap)) if v > free.prior.mean else (max(lo, v + gap), hi)
                new[cf] = ParamSpec(free.component, free.key, None,
                                    Prior(mean=free.prior.mean, sigma=free.prior.sigma, bounds=bounds))
                notes.append(f"support of {free.name} cut half a prior sigma short of {v:g} ({k:.1f} prior sigma "
                             f"from its mean), where it would coincide with the fixed {fixed.name}")
    out = []
    for ci, c in enumerate(comps):
        if c.sed == "power_law":
            c = Component(c.name, c.sed, c.nu0_ghz, (new[ci],) + c.params[1:])
        out.append(c)
    return out, notes


def _components(model: ModelConfig) -> tuple[Component, ...]:
    out = []
    for name, comp in model.components():
        if name == "synchrotron":
            keys = ["beta"] + (["curvature"] if comp.sed == "curved_power_law" else [])
        elif name == "dust":
            keys = ["beta"] + (["temperature_k"] if comp.sed == "mbb" else [])
        elif name == "freefree":
            keys = ["beta"]
        elif name == "spinning_dust":
            keys = ["nu_peak_ghz"]
        else:  # pragma: no cover - ModelConfig knows only these
            raise ConfigError(f"unknown model component {name!r}")
        params = []
        for key in keys:
            v = getattr(comp, key)
            if isinstance(v, Prior):
                spec = ParamSpec(name, key, None, v)
                _check_prior(spec)
            else:
                fv = float(v)
                if not math.isfinite(fv):
                    raise ConfigError(f"fixed parameter {name}_{key} must be finite, got {v}")
                if key in ("temperature_k", "nu_peak_ghz") and fv <= 0:
                    raise ConfigError(f"fixed parameter {name}_{key} must be positive, got {fv}")
                spec = ParamSpec(name, key, fv, None)
            params.append(spec)
        out.append(Component(name, comp.sed, float(comp.nu0_ghz), tuple(params)))
    return tuple(out)


def resolve_components(model: ModelConfig) -> tuple[tuple[Component, ...], list[str]]:
    """Components with checked priors, supports clipped for identifiability, and notes on it."""
    comps, notes = _identifiable(list(_components(model)))
    return tuple(comps), notes


@dataclass(frozen=True)
class Geometry:
    """Pixels, patches and units of the spectral parameters (all indices RING).

    Attributes
    ----------
    nside, nside_beta : int
        Map Nside and Nside of the parameter patches.
    qu_common : bool
        One parameter set for Q and U.
    patch_pixels : ndarray of int, shape (n_patch, m)
        Map pixels of each patch, increasing.
    unit_patch, unit_stokes : ndarray of int, shape (n_units,)
        Patch of each unit and its Stokes parameter (0 = Q, 1 = U; -1 when Q/U are common).
    elem_index : ndarray of int, shape (n_units, P)
        Position of each element in the CMB vector ``[Q_0..Q_{Np-1}, U_0..U_{Np-1}]``.
    """

    nside: int
    nside_beta: int
    qu_common: bool
    patch_pixels: np.ndarray
    unit_patch: np.ndarray
    unit_stokes: np.ndarray
    elem_index: np.ndarray

    @property
    def npix(self) -> int:
        return 12 * self.nside**2

    @property
    def n_patch(self) -> int:
        return self.patch_pixels.shape[0]

    @property
    def n_units(self) -> int:
        return self.elem_index.shape[0]

    @property
    def n_elem(self) -> int:
        return self.elem_index.shape[1]

    @property
    def per_pixel(self) -> bool:
        return self.nside_beta == self.nside

    @property
    def cov_kind(self) -> str:
        """Block structure of the CMB covariance (see :mod:`fgbias.products`)."""
        if not self.per_pixel:
            return "patch"
        return "pixel2x2" if self.qu_common else "diagonal"

    @cached_property
    def patch_of_pixel(self) -> np.ndarray:
        out = np.empty(self.npix, dtype=np.int64)
        out[self.patch_pixels] = np.arange(self.n_patch)[:, None]
        return out

    def unit_map(self, values: np.ndarray) -> np.ndarray:
        """Per-unit values (n_units, ...) as maps: (2, npix, ...) if Q/U independent, else (npix, ...)."""
        values = np.asarray(values)
        if self.qu_common:
            return values[self.patch_of_pixel]
        per = values.reshape(2, self.n_patch, *values.shape[1:])
        return per[:, self.patch_of_pixel]


def make_geometry(nside: int, nside_beta: int | None, qu_common: bool) -> Geometry:
    """Patches and units for a map at ``nside`` and parameters at ``nside_beta``."""
    nb = nside if nside_beta is None else int(nside_beta)
    if nb > nside:
        raise ConfigError(f"nside_beta {nb} is above the map Nside {nside}; it must be at most {nside}")
    if nb < 1 or nb & (nb - 1):
        raise ConfigError(f"nside_beta must be a power of two, got {nb}")
    k2 = (nside // nb) ** 2
    n_patch = 12 * nb**2
    parent_nest = hp.ring2nest(nb, np.arange(n_patch))
    children_nest = parent_nest[:, None] * k2 + np.arange(k2)[None, :]
    patch_pixels = np.sort(hp.nest2ring(nside, children_nest), axis=1).astype(np.int64)
    npix = 12 * nside**2
    if qu_common:
        elem = np.concatenate([patch_pixels, patch_pixels + npix], axis=1)
        unit_patch = np.arange(n_patch)
        unit_stokes = np.full(n_patch, -1)
    else:
        elem = np.concatenate([patch_pixels, patch_pixels + npix], axis=0)
        unit_patch = np.tile(np.arange(n_patch), 2)
        unit_stokes = np.repeat([0, 1], n_patch)
    return Geometry(nside, nb, bool(qu_common), patch_pixels, unit_patch, unit_stokes, elem)


def log_truncated_normal_norm(mean, sigma, lo, hi):
    """``ln(sigma sqrt(2 pi) [Phi((hi - mean)/sigma) - Phi((lo - mean)/sigma)])`` elementwise: the log
    normalization of a Gaussian prior truncated to its support ``[lo, hi]`` (same units as ``mean``)."""
    mass = ndtr((np.asarray(hi) - mean) / sigma) - ndtr((np.asarray(lo) - mean) / sigma)
    return np.log(sigma) + 0.5 * np.log(2.0 * np.pi) + np.log(mass)


@dataclass(frozen=True)
class SeparationModel:
    """A :class:`ModelConfig` resolved against the channels of the data.

    Attributes
    ----------
    config : ModelConfig
    freqs_ghz : ndarray, shape (C,)
    channel_names : tuple of str
    components : tuple of Component
        Foregrounds in model order.
    amplitude_prior : AmplitudePrior
        The resolved amplitude prior (:mod:`fgbias.separation.amplitude_prior`).
    free : tuple of ParamSpec
        Free parameters, in the order of the last axis of every parameter array.
    """

    config: ModelConfig
    freqs_ghz: np.ndarray
    channel_names: tuple[str, ...]
    components: tuple[Component, ...]
    notes: tuple[str, ...] = ()
    amplitude_prior: AmplitudePrior = AMPLITUDE_PRIORS["flat"]
    free: tuple[ParamSpec, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "free", tuple(p for c in self.components for p in c.params if p.free))

    # ------------------------------------------------------------------ description
    @property
    def n_dim(self) -> int:
        """Number of free spectral parameters per unit."""
        return len(self.free)

    @property
    def n_amp(self) -> int:
        """Amplitudes per element (CMB + foregrounds)."""
        return 1 + len(self.components)

    @property
    def amplitude_names(self) -> list[str]:
        return ["cmb"] + [c.name for c in self.components]

    @property
    def amplitude_units(self) -> list[str]:
        return ["uK_CMB"] + ["uK_RJ"] * len(self.components)

    @property
    def free_names(self) -> list[str]:
        return [p.name for p in self.free]

    @property
    def free_units(self) -> list[str]:
        return [p.unit for p in self.free]

    @property
    def support(self) -> np.ndarray:
        """(D, 2) lower and upper bounds of the free parameters."""
        return np.array([p.prior.support for p in self.free], dtype=float).reshape(-1, 2)

    @property
    def prior_mean(self) -> np.ndarray:
        return np.array([p.prior.mean for p in self.free], dtype=float)

    @property
    def prior_sigma(self) -> np.ndarray:
        return np.array([p.prior.sigma for p in self.free], dtype=float)

    def describe(self) -> dict:
        """JSON-able description: components, SEDs, pivots, fixed values and priors."""
        comps = []
        for c in self.components:
            comps.append({
                "name": c.name, "sed": c.sed, "nu0_ghz": c.nu0_ghz,
                "parameters": {p.key: ({"prior_mean": p.prior.mean, "prior_sigma": p.prior.sigma,
                                        "bounds": list(p.prior.support), "unit": p.unit}
                                       if p.free else {"fixed": p.value, "unit": p.unit}) for p in c.params},
            })
        return {"summary": describe_model(self.config), "channels": list(self.channel_names),
                "freqs_ghz": [float(f) for f in self.freqs_ghz], "components": comps,
                "amplitudes": dict(zip(self.amplitude_names, self.amplitude_units)),
                "free_parameters": self.free_names, "qu_common": self.config.qu_common,
                "nside_beta": self.config.nside_beta,
                "amplitude_prior": self.amplitude_prior.describe(self.config.amplitude_prior),
                "notes": list(self.notes)}

    # ------------------------------------------------------------------ prior
    @cached_property
    def _log_prior_norm(self) -> float:
        if not self.free:
            return 0.0
        lo, hi = self.support.T
        return float(np.sum(log_truncated_normal_norm(self.prior_mean, self.prior_sigma, lo, hi)))

    def log_prior(self, theta: np.ndarray) -> np.ndarray:
        """Normalized log prior density of ``theta`` (..., D); -inf outside the bounds."""
        theta = np.asarray(theta, dtype=float)
        if not self.free:
            return np.zeros(theta.shape[:-1])
        z = (theta - self.prior_mean) / self.prior_sigma
        lp = -0.5 * np.sum(z * z, axis=-1) - self._log_prior_norm
        lo, hi = self.support.T
        inside = np.all((theta >= lo) & (theta <= hi), axis=-1)
        return np.where(inside, lp, -np.inf)

    def log_prior_1d(self, j: int, x: np.ndarray) -> np.ndarray:
        """Unnormalized log prior of free parameter ``j`` alone (Gibbs conditionals)."""
        z = (np.asarray(x) - self.prior_mean[j]) / self.prior_sigma[j]
        return -0.5 * z * z

    # ------------------------------------------------------------------ mixing matrix
    def param_dims(self, comp: Component) -> list[int]:
        """Indices of the free parameters that the column of ``comp`` depends on."""
        idx = {p.name: i for i, p in enumerate(self.free)}
        return [idx[p.name] for p in comp.params if p.free]

    def cmb_column(self) -> np.ndarray:
        """(C,) antenna-temperature factor of the CMB amplitude."""
        return cmb_to_rj(self.freqs_ghz)

    def column(self, comp: Component, thetas: list[np.ndarray] | None) -> np.ndarray:
        """SED column of ``comp``: shape (..., C), or (C,) if it has no free parameter.

        ``thetas[j]`` holds the values of free parameter ``j``: any arrays that broadcast
        against each other (e.g. ``(U, N0, 1)`` and ``(U, 1, N1)`` for a tensor grid, whose
        columns then only span the axes they depend on).
        """
        nu = self.freqs_ghz
        vals = {}
        depends = False
        for i, p in enumerate(self.free):
            if p.component == comp.name:
                vals[p.key] = np.asarray(thetas[i], dtype=float)[..., None]
                depends = True
        for p in comp.params:
            if not p.free:
                vals[p.key] = p.value
        if comp.sed == "power_law":
            # exp(beta ln(nu/nu0)) == sed.power_law (tested), and about twice as fast as pow
            col = np.exp(np.multiply(vals["beta"], np.log(nu / comp.nu0_ghz)))
        elif comp.sed == "curved_power_law":
            col = sed.curved_power_law(nu, comp.nu0_ghz, vals["beta"], vals["curvature"])
        elif comp.sed == "mbb":
            col = sed.modified_blackbody(nu, comp.nu0_ghz, vals["beta"], vals["temperature_k"])
        elif comp.sed == "spdust2":
            col = sed.spinning_dust(nu, comp.nu0_ghz, vals["nu_peak_ghz"])
        else:  # pragma: no cover
            raise ConfigError(f"unknown SED {comp.sed!r} of {comp.name}")
        col = np.asarray(col, dtype=float)
        if not depends and col.shape != nu.shape:
            col = np.broadcast_to(col, nu.shape).copy()
        return col

    def columns(self, thetas: list[np.ndarray] | None) -> list[np.ndarray]:
        """Mixing-matrix columns in *solver order*: foregrounds first, the CMB last.

        The CMB is put last so that, in the Cholesky factor of ``A^T N^-1 A``, its conditional
        mean and variance are one division away (see :mod:`fgbias.separation.linalg`).
        """
        return [self.column(c, thetas) for c in self.components] + [self.cmb_column()]

    @staticmethod
    def split(theta: np.ndarray) -> list[np.ndarray]:
        """Parameter array (..., D) as the list of D arrays that :meth:`columns` takes."""
        theta = np.asarray(theta, dtype=float)
        return [theta[..., j] for j in range(theta.shape[-1])]

    def mixing_matrix(self, theta: np.ndarray | None) -> np.ndarray:
        """(..., C, K) mixing matrix at ``theta`` (..., D), in *model* order (CMB first)."""
        cols = self.columns(None if theta is None else self.split(theta))
        cols = [cols[-1]] + cols[:-1]
        shape = np.broadcast_shapes(*[c.shape for c in cols])
        return np.stack([np.broadcast_to(c, shape) for c in cols], axis=-1)


def build_model(model: ModelConfig, obs: Observation, sampler: str = "exact") -> tuple[SeparationModel, Observation]:
    """Resolve ``model`` against ``obs``: select channels, check priors, channels, dimensions.

    Returns the model and the observation restricted to the model's channels.

    Raises
    ------
    ConfigError, MapError
        With a one-line message naming the offending value.
    """
    if not isinstance(model, ModelConfig):
        raise ConfigError(f"model must be a fgbias.config.ModelConfig, got {type(model).__name__}")
    validate_observation(obs)
    obs = obs.select(model.channels)
    comps, notes = resolve_components(model)
    per_pixel = model.nside_beta is None or model.nside_beta == obs.nside
    amp_prior = resolve_amplitude_prior(model.amplitude_prior, per_pixel)
    sm = SeparationModel(model, np.asarray(obs.freqs_ghz, dtype=float), tuple(obs.names), comps, tuple(notes),
                         amp_prior)
    if len(obs.channels) < sm.n_amp:
        raise ConfigError(f"the model has {sm.n_amp} amplitude components ({', '.join(sm.amplitude_names)}) "
                          f"but the data have only {len(obs.channels)} channels")
    if sampler == "exact" and sm.n_dim > MAX_EXACT_DIM:
        raise ConfigError(f"the exact sampler handles at most {MAX_EXACT_DIM} free spectral parameters per "
                          f"patch, the model has {sm.n_dim} ({', '.join(sm.free_names)}); use sampler 'gibbs'")
    if model.nside_beta is not None and model.nside_beta > obs.nside:
        raise ConfigError(f"nside_beta {model.nside_beta} is above the map Nside {obs.nside}")
    return sm, obs


def validate_observation(obs: Observation) -> None:
    """Re-check an observation's shapes and values (arrays are mutable after construction)."""
    if not isinstance(obs, Observation):
        raise MapError(f"expected a fgbias.observation.Observation, got {type(obs).__name__}")
    n = len(obs.channels)
    maps, sigma = np.asarray(obs.maps), np.asarray(obs.sigma)
    if maps.ndim != 3 or maps.shape[:2] != (n, 2):
        raise MapError(f"the data have {n} channels but maps of shape {maps.shape}; expected ({n}, 2, npix)")
    if sigma.shape != maps.shape:
        raise MapError(f"noise sigma has shape {sigma.shape}, maps have {maps.shape}")
    bad = ~np.isfinite(maps)
    if bad.any():
        c, s, p = (int(i) for i in np.argwhere(bad)[0])
        raise MapError(f"non-finite data: {int(bad.sum())} NaN/inf values, first in channel "
                       f"{obs.channels[c].name} {'QU'[s]} pixel {p}")
    if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
        raise MapError(f"noise sigma must be positive and finite; minimum is {float(np.nanmin(sigma))}")


def unit_data(obs: Observation, geom: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Data and inverse noise variance per unit and element, in uK_RJ: (U, P, C) each.

    Returns
    -------
    d : ndarray (U, P, C)
        Data in uK_RJ.
    w : ndarray (U, Pw, C)
        ``1 / sigma^2`` in uK_RJ^-2, with ``Pw = 1`` when the noise is the same for all the
        elements of every unit (the usual uniform-noise case, which saves work) else ``P``.
    """
    maps, sig = obs.in_rj()
    c = maps.shape[0]
    flat_d = maps.reshape(c, -1)
    flat_w = 1.0 / sig.reshape(c, -1) ** 2
    d = np.ascontiguousarray(np.moveaxis(flat_d[:, geom.elem_index], 0, -1))
    w = np.ascontiguousarray(np.moveaxis(flat_w[:, geom.elem_index], 0, -1))
    if np.all(w == w[:, :1, :]):
        w = np.ascontiguousarray(w[:, :1, :])
    return d, w
