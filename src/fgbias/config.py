"""Configuration: one TOML file in, a fully resolved copy out.

A *case* (one row of the paper's Table 1) has a ``[simulation]`` part, read by
:mod:`fgbias.sky`, and a ``[model]`` part, read by :mod:`fgbias.separation`.  The embedded cases
live in ``fgbias/data/cases/*.toml``; a user case is a TOML file of the same form, and any key
left out takes the default documented next to it below.  Unknown keys are errors (a typo must
not silently fall back to a default).  Every run writes ``config.resolved.toml``: the case with
every default filled in, which loads back to the same configuration.
"""

from __future__ import annotations

import math
import tomllib
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from fgbias.errors import ConfigError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


#: The keys a component's spectral parameters may have (a float: fixed; a Prior: free), in model
#: order within a component; global parameters and the hierarchical fit walk these.
SPECTRAL_KEYS = ("beta", "curvature", "temperature_k", "nu_peak_ghz")


def _check_nside(value: int, lo: int = 1, hi: int = 64, what: str = "nside") -> int:
    if value < lo or value > hi or value & (value - 1):
        raise ValueError(f"{what} must be a power of two from {lo} to {hi}, got {value}")
    return value


# --------------------------------------------------------------------------- simulation


class CMBSim(_Strict):
    enabled: bool = Field(True, description="include the CMB")
    tau: float = Field(0.1, description="optical depth of the simulated CMB (must be on the shipped tau grid)")
    # issue 21: the lensing amplitude of the simulated CMB (fgbias.spectra, "Lensing amplitude");
    # the likelihood reads it back from the simulation folder (fgbias likelihood --a-lens)
    a_lens: float = Field(1.0, description="lensing amplitude: the lensed scalar BB is multiplied by it "
                          "(1 = no delensing, 0.3 = 70% of the lensing B power removed); EE unchanged")

    @field_validator("a_lens")
    @classmethod
    def _a_lens(cls, v: float) -> float:
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"a_lens must be a finite number >= 0 (1 = no delensing), got {v}")
        return v


class TemplateSim(_Strict):
    """Where the foreground amplitude templates come from."""

    kind: Literal["real", "gaussian"] = Field(
        "real",
        description="'real': the shipped templates derived from PySM 2 real-sky maps; 'gaussian': "
        "Gaussian random fields with power-law spectra and latitude modulation (ensembles over "
        "foreground realizations)",
    )
    # Gaussian-random-field options (kind = 'gaussian'): C_ell ∝ (ell/80)^slope for ell >= 2,
    # amplitude profile exp(-|sin b| / scale) + floor, rms of P matched to the real template.
    ell_slope_sync: float = Field(-3.0, description="GRF EE=BB slope of synchrotron (C_ell ∝ ell^slope)")
    ell_slope_dust: float = Field(-2.4, description="GRF EE=BB slope of dust")
    latitude_scale: float = Field(0.3, description="GRF latitude modulation scale in |sin b|")
    latitude_floor: float = Field(0.1, description="GRF modulation floor at the poles")


class SynchrotronSim(_Strict):
    enabled: bool = True
    model: Literal["power_law", "curved_power_law"] = "power_law"
    beta: float | Literal["model4"] = Field(
        -3.0, description="uniform index, or 'model4': the Miville-Deschenes et al. (2008) model-4 map"
    )
    curvature: float = Field(0.0, description="C in (nu/nu0)^(beta + C ln(nu/nu0)); test C: -0.3")
    nu0_ghz: float = Field(23.0, gt=0, description="template frequency (WMAP K band)")
    # description corrected by the test suite: a map whose header states no unit is refused
    template_fits: str | None = Field(None, description="user Q/U (or I/Q/U) template FITS at nu0; its header "
                                      "must state the unit (TUNITn/BUNIT, e.g. uK_RJ)")
    # a one-ingredient swap of the amplitude alone (the paper's 0.1 uK at 100 GHz against ours:
    # docs/paper_comparison.md); the mask is a shipped statistic, so it does not move with it
    amplitude_scale: float = Field(1.0, gt=0, description="factor on the template's Q/U (1 = as shipped)")


class DustSim(_Strict):
    enabled: bool = True
    model: Literal["power_law", "mbb", "mbb_los", "two_component"] = "power_law"
    beta: float | Literal["d1"] = Field(
        1.5, description="emissivity index (power_law, mbb, mbb_los), or 'd1': the PySM-d1 map (Planck 2015 "
        "Commander; fgbias/data/dust_d1_nside64.fits, 1.26-1.79)")
    # gt=0 (test-suite fix): a negative temperature or frequency gave finite but meaningless maps
    temperature_k: float | Literal["d1"] = Field(
        19.6, description="temperature of the one-component mbb [K], or 'd1': the PySM-d1 map (14-31 K)")
    # issue 22, item 6: the sky a T_d per region (ModelConfig.global_nside) fits exactly, so that
    # its sigma(r) can be compared across band sets with the model right (Fuskeland et al. 2023)
    temperature_nside: int | None = Field(
        None, description="with temperature_k = 'd1': the map averaged over each HEALPix pixel at this Nside "
        "(a power of two, at most the map's), one temperature per region; default none (the map as it is)")
    # mbb_los: a line-of-sight superposition of modified black bodies about (beta, T) -- the SED
    # distortion that moment expansions address (Chluba et al. 2017); Gaussian spreads, integrated
    # by Gauss-Hermite quadrature over the fraction of the 353 GHz emission (fgbias.sed.mbb_los)
    los_sigma_t_k: float = Field(0.0, ge=0, description="mbb_los: rms of T along the line of sight [K]")
    los_sigma_beta: float = Field(0.0, ge=0, description="mbb_los: rms of beta along the line of sight")
    los_points: int = Field(5, ge=2, le=20, description="mbb_los: Gauss-Hermite nodes per spread")
    nu0_ghz: float = Field(353.0, gt=0, description="template frequency")
    polarization: Literal["fraction", "template"] = Field(
        "fraction",
        description="'fraction': P = pol_fraction * I_dust along the real dust angles (the paper's "
        "construction, 12% intrinsic x geometric depolarization = ~4% observed); 'template': the "
        "real Planck 353 GHz Q/U amplitude",
    )
    pol_fraction: float = Field(0.04, description="observed dust polarization fraction (paper: ~4%)")
    # two-component (FDS 1999 model 7) parameters
    t2_k: float = Field(16.4, gt=0)
    alpha1: float = 1.5
    alpha2: float = 2.6
    f1: float = Field(0.0309, ge=0, le=1)
    q1_over_q2: float = Field(11.2, gt=0)
    template_fits: str | None = Field(None, description="user I/Q/U or Q/U template FITS at nu0; its header "
                                      "must state the unit (TUNITn/BUNIT)")
    amplitude_scale: float = Field(1.0, gt=0, description="factor on the dust Q/U at nu0, after the polarization "
                                   "construction (1 = as shipped; the angles, and so free-free and spinning dust, "
                                   "do not change)")

    @field_validator("pol_fraction")
    @classmethod
    def _frac(cls, v: float) -> float:
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"pol_fraction must be in [0, 1], got {v}")
        return v

    @field_validator("temperature_k")
    @classmethod
    def _temperature(cls, v):
        if v != "d1" and not v > 0:
            raise ValueError(f"temperature_k must be greater than 0 K, or 'd1', got {v}")
        return v

    @model_validator(mode="after")
    def _los(self) -> "DustSim":
        if self.temperature_nside is not None:
            n = self.temperature_nside
            if self.temperature_k != "d1":
                raise ValueError("temperature_nside averages the d1 temperature map: it needs temperature_k = 'd1'")
            if not (isinstance(n, int) and n >= 1 and n & (n - 1) == 0):
                raise ValueError(f"temperature_nside must be a power of two >= 1, got {n}")
        if "d1" in (self.beta, self.temperature_k) and self.model not in ("mbb", "mbb_los"):
            raise ValueError(f"the d1 maps are a modified black body's: model 'mbb' or 'mbb_los', not {self.model!r}")
        if self.model == "mbb_los":
            if self.los_sigma_t_k == 0 and self.los_sigma_beta == 0:
                raise ValueError("mbb_los needs los_sigma_t_k or los_sigma_beta > 0 (otherwise it is mbb)")
            # the d1 map's coldest pixel at Nside 64 (data/PROVENANCE.md); averaging to a lower
            # Nside only raises it, so the check holds at every Nside
            t_min = 14.14 if self.temperature_k == "d1" else float(self.temperature_k)
            from numpy.polynomial.hermite_e import hermegauss

            z = float(max(hermegauss(self.los_points)[0]))
            if t_min - z * self.los_sigma_t_k <= 2.0:
                raise ValueError(f"mbb_los: T - {z:.2f} los_sigma_t_k reaches {t_min - z * self.los_sigma_t_k:.2f} K "
                                 f"(the coldest node must stay above 2 K); lower los_sigma_t_k or los_points")
        elif self.los_sigma_t_k or self.los_sigma_beta:
            raise ValueError(f"los_sigma_t_k / los_sigma_beta apply to model 'mbb_los' only, not {self.model!r}")
        return self


class FreeFreeSim(_Strict):
    enabled: bool = False
    beta: float = Field(-2.14, description="power-law index in antenna temperature")
    nu0_ghz: float = Field(30.0, gt=0)
    pol_fraction: float = Field(0.01, ge=0, le=1, description="polarized along the dust angles (paper: 1%)")


class SpinningDustSim(_Strict):
    enabled: bool = False
    nu_peak_ghz: float = Field(30.0, gt=0, description="peak frequency of the SpDust2 CNM emissivity")
    nu0_ghz: float = Field(30.0, gt=0)
    pol_fraction: float = Field(0.01, ge=0, le=1, description="polarized along the dust angles (paper: 1%)")


class MaskSim(_Strict):
    kind: Literal["p06like", "none", "fits"] = Field(
        "p06like", description="P06-like Galactic mask from the smoothed polarized foreground intensity"
    )
    fsky: float = Field(0.74, description="sky fraction kept by the p06like mask (P06 removes 26%)")
    smoothing_deg: float = Field(10.0, description="FWHM of the smoothing of the foreground intensity [deg]")
    path: str | None = Field(None, description="user mask FITS (kind = 'fits'; 1 = keep)")

    @field_validator("fsky")
    @classmethod
    def _fsky(cls, v: float) -> float:
        if not 0.0 < v <= 1.0:
            raise ValueError(f"fsky must be in (0, 1], got {v}")
        return v


class SimulationConfig(_Strict):
    nside: int = Field(16, description="HEALPix Nside of every map (power of two, 4-64)")
    instrument: list[str] = Field(["planck"], description="presets or TOML files, concatenated")
    noise: bool = True
    cmb: CMBSim = CMBSim()
    templates: TemplateSim = TemplateSim()
    synchrotron: SynchrotronSim = SynchrotronSim()
    dust: DustSim = DustSim()
    freefree: FreeFreeSim = FreeFreeSim()
    spinning_dust: SpinningDustSim = SpinningDustSim()
    mask: MaskSim = MaskSim()

    @field_validator("nside")
    @classmethod
    def _nside(cls, v: int) -> int:
        return _check_nside(v, 4, 64)


# --------------------------------------------------------------------------- model


class Prior(_Strict):
    """Gaussian prior with hard bounds on a spectral parameter.

    ``bounds`` default to ``mean +- 5 sigma``: wide enough that they never cut the Gaussian
    prior's mass noticeably (5.7e-7), narrow enough to give the grid a finite support.
    """

    mean: float
    sigma: float
    bounds: tuple[float, float] | None = None

    @field_validator("sigma")
    @classmethod
    def _sigma(cls, v: float) -> float:
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"prior sigma must be positive, got {v}")
        return v

    @model_validator(mode="after")
    def _bounds(self) -> "Prior":
        if self.bounds is not None:
            lo, hi = self.bounds
            if not lo < hi:
                raise ValueError(f"prior bounds must be increasing, got {list(self.bounds)}")
            if not lo <= self.mean <= hi:
                raise ValueError(f"prior bounds {list(self.bounds)} exclude the prior mean {self.mean}")
        return self

    @property
    def support(self) -> tuple[float, float]:
        if self.bounds is not None:
            return self.bounds
        return (self.mean - 5.0 * self.sigma, self.mean + 5.0 * self.sigma)


#: A spectral parameter: a float (fixed) or a Gaussian prior (free).
Param = Annotated[float | Prior, Field(union_mode="left_to_right")]


class SynchrotronModel(_Strict):
    sed: Literal["power_law", "curved_power_law"] = "power_law"
    nu0_ghz: float = Field(30.0, description="pivot: the paper pivots synchrotron at 30 GHz")
    beta: Param = Prior(mean=-3.0, sigma=0.3)
    curvature: Param = 0.0


class DustModel(_Strict):
    sed: Literal["power_law", "mbb"] = "power_law"
    nu0_ghz: float = Field(353.0, description="pivot: the paper pivots dust at 353 GHz")
    beta: Param = Prior(mean=1.5, sigma=0.5)
    temperature_k: Param = Field(16.4, description="mbb temperature; test B fixes it to T2 = 16.4 K")


class FreeFreeModel(_Strict):
    sed: Literal["power_law"] = "power_law"
    nu0_ghz: float = 30.0
    beta: Param = -2.14


class SpinningDustModel(_Strict):
    sed: Literal["spdust2"] = "spdust2"
    nu0_ghz: float = 30.0
    nu_peak_ghz: Param = 30.0


class ModelConfig(_Strict):
    """The parametric model of the separation (paper eq. 3): CMB + the components listed."""

    synchrotron: SynchrotronModel | None = SynchrotronModel()
    dust: DustModel | None = DustModel()
    freefree: FreeFreeModel | None = None
    spinning_dust: SpinningDustModel | None = None
    channels: list[str] | None = Field(None, description="subset of the data's channels (default: all)")
    qu_common: bool = Field(False, description="one set of indices for Q and U (tests F2, G2); paper default: independent")
    nside_beta: int | None = Field(None, description="Nside of the spectral-parameter patches (default: the map Nside)")
    # issue 9: the flat amplitude prior's volume term -(P/2) ln|A^T N^-1 A| grows with the P
    # elements of a patch and drags low signal-to-noise patches to a support corner; 'jeffreys'
    # (p(a | beta) ∝ |A^T N^-1 A|^(1/2) per element) removes it.  Registry and derivation:
    # fgbias.separation.amplitude_prior.  'auto': flat per pixel (the paper), jeffreys on patches.
    # issue 9, item 5: 'empirical_bayes' replaces each Gaussian index prior by N(mu, s) with mu and s
    # fitted to all the data (fgbias.separation.hierarchical); the priors given are its start.
    index_prior: Literal["fixed", "empirical_bayes"] = Field(
        "fixed", description="'fixed': the priors as given (the paper); 'empirical_bayes': learn their mean and "
        "width from the data")
    amplitude_prior: Literal["auto", "flat", "jeffreys"] = Field(
        "auto", description="amplitude prior: 'flat' (the paper), 'jeffreys' (conditional Jeffreys "
        "prior, |A^T N^-1 A|^(1/2) per element), or 'auto' (flat per pixel, jeffreys when nside_beta < nside)")
    # issue 22, item 3: a parameter with one value for the whole sky (the dust temperature, a
    # synchrotron curvature), fitted by its marginal posterior over all units first
    # (fgbias.separation.global_fit); the prior given in its component is that value's prior
    global_params: list[str] = Field(
        [], description="parameters with one sky-wide value, <component>_<parameter> (e.g. dust_temperature_k), "
        "fitted by their marginal posterior before the separation; at most one")
    # issue 22, items 3 and 6: the same parameter with one value per region (HEALPix pixels at this
    # Nside, each fitted by the marginal posterior of its own units), as Fuskeland et al. 2023 fit
    # T_d on patches; regions hold whole parameter patches (global_nside <= nside_beta)
    global_nside: int | None = Field(
        None, description="Nside of the regions of the global parameter, one value per region "
        "(default: one value for the whole sky; 1 gives 12 regions)")

    @field_validator("nside_beta")
    @classmethod
    def _nside_beta(cls, v: int | None) -> int | None:
        return None if v is None else _check_nside(v, 1, 64, "nside_beta")

    @field_validator("global_nside")
    @classmethod
    def _global_nside(cls, v: int | None) -> int | None:
        return None if v is None else _check_nside(v, 1, 64, "global_nside")

    @model_validator(mode="after")
    def _global(self) -> "ModelConfig":
        if self.global_nside is not None:
            if not self.global_params:
                raise ValueError("global_nside needs a parameter in global_params")
            if self.nside_beta is not None and self.global_nside > self.nside_beta:
                raise ValueError(f"global_nside {self.global_nside} is above nside_beta {self.nside_beta}: "
                                 f"a region must hold whole patches")
        if self.global_params:
            if self.index_prior == "empirical_bayes":
                raise ValueError("global_params and index_prior = 'empirical_bayes' do not combine: "
                                 "learn the priors or fit a sky-wide value, not both")
            if len(self.global_params) > 1:
                raise ValueError(f"at most one global parameter, got {self.global_params}")
            self.global_path(self.global_params[0])
        return self

    def global_path(self, name: str) -> tuple[str, str]:
        """(component, key) of a global parameter ``<component>_<key>`` that the model has free."""
        for comp, c in self.components():
            for key in SPECTRAL_KEYS:
                if name == f"{comp}_{key}" and hasattr(c, key):
                    if not isinstance(getattr(c, key), Prior):
                        raise ValueError(f"global parameter {name!r} needs a prior ({{ mean = ..., sigma = ... }}) "
                                         f"in [model.{comp}], not a fixed value")
                    return comp, key
        raise ValueError(f"unknown global parameter {name!r}: give <component>_<parameter> of a free parameter "
                         f"of the model, e.g. dust_temperature_k or synchrotron_curvature")

    def components(self) -> list[tuple[str, BaseModel]]:
        """Foreground components in model order (the CMB is always first and implicit)."""
        out = []
        for name in ("synchrotron", "dust", "freefree", "spinning_dust"):
            comp = getattr(self, name)
            if comp is not None:
                out.append((name, comp))
        return out


# --------------------------------------------------------------------------- case


class PaperValues(_Strict):
    """The paper's Table 2 entries for a case (None where the paper gives none)."""

    r0_upper95: float | None = None
    r0_mean: float | None = None
    r0_sigma: float | None = None
    r01_mean: float | None = None
    r01_sigma: float | None = None
    r_bias_sigma: str | None = None
    tau_mean: float | None = None
    tau_sigma: float | None = None
    tau_bias_sigma: str | None = None


class CaseConfig(_Strict):
    id: str
    name: str
    category: str = ""
    description: str = ""
    baseline: str | None = Field(None, description="id of the case this one's bias is measured against")
    simulation: SimulationConfig = SimulationConfig()
    model: ModelConfig = ModelConfig()
    paper: PaperValues = PaperValues()

    def summary(self) -> dict:
        return {"id": self.id, "name": self.name, "simulation": describe_simulation(self.simulation),
                "model": describe_model(self.model)}


def _describe_param(p) -> str:
    return f"{p.mean:g}±{p.sigma:g}" if isinstance(p, Prior) else f"{p:g} (fixed)"


def describe_simulation(sim: SimulationConfig) -> str:
    parts = []
    s = sim.synchrotron
    if s.enabled:
        b = "model-4 map" if s.beta == "model4" else f"{s.beta:g}"
        parts.append(f"sync {s.model.replace('_', '-')} beta={b}" + (f" C={s.curvature:g}" if s.model == "curved_power_law" else ""))
    d = sim.dust
    if d.enabled:
        b = "d1 map" if d.beta == "d1" else f"{d.beta:g}"
        t = "d1 map" if d.temperature_k == "d1" else f"{d.temperature_k:g}K"
        if d.temperature_nside is not None:
            t += f" (mean per Nside-{d.temperature_nside} region)"
        parts.append({"power_law": f"dust power-law beta={b}", "mbb": f"dust mbb beta={b} T={t}",
                      "mbb_los": f"dust mbb line-of-sight superposition about beta={b} T={t} "
                                 f"(rms {d.los_sigma_beta:g}, {d.los_sigma_t_k:g}K)",
                      "two_component": "dust 2-component (FDS99 model 7)"}[d.model])
    if sim.freefree.enabled:
        parts.append(f"{100 * sim.freefree.pol_fraction:g}% pol free-free")
    if sim.spinning_dust.enabled:
        parts.append(f"{100 * sim.spinning_dust.pol_fraction:g}% pol spinning dust")
    if sim.instrument != ["planck"]:
        parts.append("channels: " + "+".join(sim.instrument))
    if sim.cmb.a_lens != 1.0:
        parts.append(f"CMB A_lens={sim.cmb.a_lens:g}")
    return "; ".join(parts)


def describe_model(model: ModelConfig) -> str:
    parts = []
    for name, comp in model.components():
        if name == "synchrotron":
            txt = f"sync {comp.sed.replace('_', '-')} beta={_describe_param(comp.beta)}"
            if comp.sed == "curved_power_law":
                txt += f" C={_describe_param(comp.curvature)}"
        elif name == "dust":
            txt = f"dust {comp.sed.replace('_', '-')} beta={_describe_param(comp.beta)}"
            if comp.sed == "mbb":
                txt += f" T={_describe_param(comp.temperature_k)}"
        else:
            txt = name.replace("_", "-")
        parts.append(txt)
    if model.qu_common:
        parts.append("Q/U common indices")
    if model.nside_beta is not None:
        parts.append(f"indices at Nside {model.nside_beta}")
    if model.index_prior != "fixed":
        parts.append("index priors learned (empirical Bayes)")
    if model.global_params:
        where = "sky-wide" if model.global_nside is None else f"per Nside-{model.global_nside} region"
        parts.append(f"one {where} {', '.join(model.global_params)} fitted")
    if model.amplitude_prior != "auto":
        parts.append(f"{model.amplitude_prior} amplitude prior")
    return "; ".join(parts)


# --------------------------------------------------------------------------- loading


#: pydantic error types that only say "this union branch does not fit the input's type".
_BRANCH_MISMATCH = {"float_type", "float_parsing", "int_type", "int_parsing", "model_type", "dict_type",
                    "literal_error", "string_type", "bool_type", "bool_parsing", "list_type"}


def _is_branch_tag(part) -> bool:
    # pydantic names union branches in error locations ('float', "literal['model4']",
    # 'function-after[_bounds(), Prior]'); they are not keys the user wrote
    return isinstance(part, str) and (part in {"float", "int", "str", "bool"} or "[" in part)


def _format_validation_error(exc: ValidationError, source: str) -> str:
    # Test-suite fix: for a union field (a number or a prior table) pydantic lists one error per
    # branch and the first, "Input should be a valid number", hid the real problem (e.g. a
    # negative prior sigma); report the first error that is not a mere branch-type mismatch,
    # without the branch tags in its location, and name a missing key as such.
    errors = exc.errors()
    err = next((e for e in errors if e["type"] not in _BRANCH_MISMATCH), errors[0])
    loc = ".".join(str(p) for p in err["loc"] if not _is_branch_tag(p))
    if err["type"] == "extra_forbidden":
        return f"unknown key {loc!r} in {source}"
    if err["type"] == "missing":
        return f"missing key {loc!r} in {source}"
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] in _BRANCH_MISMATCH:
        # no branch fits: say what each would have accepted ("a valid number or 'model4'")
        alts = [e["msg"].split(", unable to")[0] for e in errors if e["type"] in _BRANCH_MISMATCH
                and [p for p in e["loc"] if not _is_branch_tag(p)] == [p for p in err["loc"] if not _is_branch_tag(p)]]
        alts = list(dict.fromkeys(alts))
        msg = alts[0] + "".join(" or " + x.removeprefix("Input should be ") for x in alts[1:])
    inp = err.get("input")
    shown = "" if isinstance(inp, dict) or msg.endswith(repr(inp)) or str(inp) in msg else f" (got {inp!r})"
    return f"invalid {loc} in {source}: {msg}{shown}"


def case_from_dict(data: dict, source: str = "case") -> CaseConfig:
    try:
        return CaseConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, source)) from None


def load_toml(path: str | Path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"malformed TOML in {p}: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file is not UTF-8 text: {p}") from None


@lru_cache(maxsize=1)
def _embedded() -> dict[str, CaseConfig]:
    cases = {}
    for entry in sorted(resources.files("fgbias.data.cases").iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text())
            case = case_from_dict(data, f"embedded case {entry.name}")
            cases[case.id] = case
    return cases


#: The paper's order of Table 1 / Table 2, then the variants of its discussion.
CASE_ORDER = ["1", "2", "A", "B", "C", "D", "E", "F", "G", "H", "I", "F2", "G2", "F3", "F4", "H4"]
#: Embedded cases beyond the paper that the default study leaves out (``fgbias paper --cases`` runs
#: them): F5-I5 learn their index priors (issue 9, item 5), 100-200 exact-sampler passes each.
EXTRA_CASES = ["F5", "G5", "H5", "I5"]
#: The future-mission study's cases beyond Table 1 (issue 22; ``fgbias paper --study future``):
#: milder curvature, d1-like varying dust, a line-of-sight superposition, and the paper's fitted
#: extensions (one sky-wide curvature or dust temperature).
FUTURE_CASES = ["C1", "Cc", "C1c", "V", "VT", "VT2", "L", "BT"]


def case_ids() -> list[str]:
    cases = _embedded()
    known = CASE_ORDER + EXTRA_CASES + FUTURE_CASES
    return [c for c in known if c in cases] + sorted(set(cases) - set(known))


def _resolve_paths(data: dict, base: Path) -> None:
    """Make the file paths of a user case absolute, relative to the case file's folder.

    The resolved config written with every run then names the same files wherever it is read.
    """
    sim = data.get("simulation")
    if not isinstance(sim, dict):
        return

    def fix(value):
        if isinstance(value, str) and value.endswith((".fits", ".fits.gz", ".fit", ".toml")):
            p = Path(value).expanduser()
            return str(p if p.is_absolute() else (base / p))
        return value

    for comp in ("synchrotron", "dust"):
        if isinstance(sim.get(comp), dict) and "template_fits" in sim[comp]:
            sim[comp]["template_fits"] = fix(sim[comp]["template_fits"])
    if isinstance(sim.get("mask"), dict) and "path" in sim["mask"]:
        sim["mask"]["path"] = fix(sim["mask"]["path"])
    if isinstance(sim.get("instrument"), list):
        sim["instrument"] = [fix(v) for v in sim["instrument"]]


def get_case(case_id: str) -> CaseConfig:
    """An embedded case by id (``'1'``, ``'A'``, ..., ``'F3'``), or a user case TOML file."""
    cases = _embedded()
    if case_id in cases:
        return cases[case_id]
    if str(case_id).endswith(".toml"):
        data = load_toml(case_id)
        _resolve_paths(data, Path(case_id).resolve().parent)
        return case_from_dict(data, str(case_id))
    raise ConfigError(f"unknown test id {case_id!r}: known ids are {', '.join(case_ids())}")


def with_overrides(case: CaseConfig, **simulation: object) -> CaseConfig:
    """A copy of ``case`` with simulation fields replaced (validated), e.g. ``nside=8``."""
    data = case.model_dump()
    data["simulation"].update({k: v for k, v in simulation.items() if v is not None})
    return case_from_dict(data, f"case {case.id} with overrides")


def dump_toml(case: CaseConfig, extra: dict | None = None) -> str:
    """The fully resolved case as TOML (None values, which TOML cannot hold, are left out)."""
    data = case.model_dump(mode="json", exclude_none=True)
    if extra:
        data = {"run": extra, **data}
    return tomli_w.dumps(data)
