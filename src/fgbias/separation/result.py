"""The separation's products in memory (:class:`SeparationResult`) and on disk.

Files written by :func:`write_separation` into a folder (the caller makes it atomic)::

    cmb_mean.fits              CMB posterior mean, Q and U, uK_CMB
    cmb_cov.h5                 its posterior covariance (hand-off ``marginal``) with the block
                               structure explicit (fgbias.products), always with ``variance`` (2, Np)
    cmb_cov_<name>.h5          the covariance of the same map for each other hand-off
                               (fgbias.separation.handoff; ``response`` is the default one)
    mask.fits                  the likelihood's mask (1 = keep), copied from the data
    beta_<name>_mean.fits      posterior mean of each spectral parameter, one map per parameter
    beta_<name>_std.fits       and its posterior standard deviation; <name> is e.g.
                               ``synchrotron_beta_Q`` (Q/U independent) or ``synchrotron_beta``
                               (common); unit 'dimensionless', 'K' (dust temperature) or 'GHz'
    chi2.fits                  posterior mean chi2 of each unit (see fgbias.separation.exact)
    log_evidence.fits          ln evidence of each unit (natural log; convention in
                               fgbias.separation.exact)
    chain.h5                   the samples (see :func:`write_chain`)
    separation.json            summary: sampler, seed, model, grid sizes, timings, diagnostics

Maps of per-unit quantities (beta, chi2, evidence) repeat a patch's value at each of its pixels;
with Q/U-independent parameters they have two fields (``*_Q`` for the Q unit, ``*_U`` for U),
else one.  Sums over units (total chi2, total ln evidence) are in ``separation.json``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from fgbias.io import write_json, write_map
from fgbias.products import CMBCovariance, CMBProduct, covariance_filename, write_cmb_mean, write_covariance
from fgbias.separation.model import Geometry, SeparationModel
from fgbias.units import DIMENSIONLESS, ORDERING, POLARIZATION_CONVENTION


@dataclass
class Samples:
    """Posterior samples in map layout.

    Attributes
    ----------
    sampler : str
        ``'exact'`` (independent draws, one "chain") or ``'gibbs'``.
    cmb : ndarray (n_chains, n_draws, 2, npix), float32, uK_CMB
    beta : dict name -> ndarray (n_chains, n_draws, n_patch), float32
        One entry per output parameter name (``_Q``/``_U`` suffix when Q/U are independent).
    chi2 : ndarray (n_chains, n_draws, n_units), float32
        ``chi2(a, beta)`` of each draw over each unit's data.
    units : dict name -> unit string (parameters, and 'cmb', 'chi2')
    rhat, ess : dict name -> ndarray
        Gibbs only: rank-normalized split R-hat and bulk ESS per parameter (``'cmb'``: (2, npix),
        parameters: (n_patch,)).
    """

    sampler: str
    cmb: np.ndarray
    beta: dict
    chi2: np.ndarray
    units: dict
    rhat: dict = field(default_factory=dict)
    ess: dict = field(default_factory=dict)

    @property
    def n_chains(self) -> int:
        return self.cmb.shape[0]

    @property
    def n_draws(self) -> int:
        return self.cmb.shape[1]


@dataclass
class SeparationResult:
    """Everything the separation produced.

    Attributes
    ----------
    cmb : CMBProduct
        Posterior mean (2, npix) uK_CMB, covariance (kind diagonal / pixel2x2 / patch), mask.
    beta_mean, beta_std : dict name -> ndarray (npix,)
        Posterior mean and standard deviation maps of each spectral parameter (per Stokes
        parameter where independent), in ``param_units[name]``.
    param_units : dict name -> str
    chi2 : ndarray (n_units,)
        Posterior mean chi2 of each unit's data; expectation about ``n_data_per_unit``.
    log_evidence : ndarray (n_units,)
        Natural log of each unit's evidence (flat unit-density amplitude prior).
    n_data_per_unit : int
        Data values per unit (channels x elements).
    geometry : Geometry
    model : SeparationModel
    samples : Samples or None
    sampler : str
    seed : int
    diagnostics : dict
        JSON-able summary (grid refinement and resolution check for exact; R-hat, ESS for gibbs).
    timings : dict
        Wall times in seconds.
    grid : dict
        Grid sizes and node counts.
    posterior : fgbias.separation.exact.UnitPosterior or None
        The exact computation's per-unit grids and moments (None if not computed), and
    unit_data : fgbias.separation.exact.UnitData or None
        the data in the kernel's layout: what :meth:`cmb_cdf` needs.
    handoff_covariances : dict name -> CMBCovariance
        The covariance of the same CMB map for every hand-off other than ``marginal``
        (:mod:`fgbias.separation.handoff`), written as ``cmb_cov_<name>.h5``.
    """

    cmb: CMBProduct
    beta_mean: dict
    beta_std: dict
    param_units: dict
    chi2: np.ndarray
    log_evidence: np.ndarray
    n_data_per_unit: int
    geometry: Geometry
    model: SeparationModel
    samples: Samples | None
    sampler: str
    seed: int
    diagnostics: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    posterior: object = None
    unit_data: object = None
    handoff_covariances: dict = field(default_factory=dict)

    def covariance(self, handoff: str = "marginal") -> CMBCovariance:
        """The CMB map's covariance under hand-off ``handoff`` (uK_CMB^2)."""
        if handoff == "marginal":
            return self.cmb.covariance
        if handoff not in self.handoff_covariances:
            from fgbias.separation.handoff import get_handoff

            get_handoff(handoff)  # an unknown name says so
            raise ValueError(f"hand-off {handoff!r} was not computed for this separation")
        return self.handoff_covariances[handoff]

    def cmb_cdf(self, values: np.ndarray) -> np.ndarray:
        """Posterior CDF of the CMB at ``values`` (2, npix) uK_CMB, per pixel and Stokes parameter.

        Computed from the exact mixture of Gaussians over the grid (no sampling), whichever
        sampler ran; e.g. ``cmb_cdf(truth)`` is the probability integral transform of a
        simulation's truth, uniform for a calibrated posterior.
        """
        from fgbias.separation.exact import cmb_cdf

        if self.posterior is None:
            raise ValueError("no exact posterior in this result (more than 3 free parameters per unit, or a "
                             "global parameter fitted per region: one model per region)")
        geom = self.geometry
        x = np.asarray(values, dtype=float).reshape(-1)[geom.elem_index]
        out = np.empty(2 * geom.npix)
        out[geom.elem_index] = cmb_cdf(self.model, self.unit_data, self.posterior, x)
        return out.reshape(2, geom.npix)

    @property
    def unit_fields(self) -> tuple[str, ...]:
        """Field suffixes of per-unit maps: ('Q', 'U') when Q/U are independent, else ('',)."""
        return ("",) if self.geometry.qu_common else ("Q", "U")

    def unit_maps(self, values: np.ndarray) -> np.ndarray:
        """Per-unit values (n_units,) as maps (n_fields, npix): see :attr:`unit_fields`."""
        m = self.geometry.unit_map(np.asarray(values))
        return m[None] if self.geometry.qu_common else m

    @property
    def _global_offset(self) -> float:
        return float(self.diagnostics.get("global_params", {}).get("log_evidence_offset", 0.0))

    def _model_description(self) -> dict:
        """The model's description; a global parameter fitted per region is listed with its values."""
        out = self.model.describe()
        g = self.diagnostics.get("global_params", {})
        if g.get("regions"):
            for c in out["components"]:
                for key, v in c["parameters"].items():
                    if f"{c['name']}_{key}" == g["parameter"]:
                        v["fixed"] = [f["theta_hat"] for f in g["regions"]]
                        v["fixed_in"] = f"regions {[f['region'] for f in g['regions']]} (RING, Nside {g['global_nside']})"
            out["summary"] += f"; one {g['parameter']} per Nside-{g['global_nside']} region fitted"
        return out

    def summary(self) -> dict:
        """The content of ``separation.json`` (without provenance and caller extras)."""
        lz = self.log_evidence
        return {
            "sampler": self.sampler,
            "seed": self.seed,
            "settings": self.settings,
            "model": self._model_description(),
            "geometry": {"nside": self.geometry.nside, "nside_beta": self.geometry.nside_beta,
                         "qu_common": self.geometry.qu_common, "n_units": self.geometry.n_units,
                         "elements_per_unit": self.geometry.n_elem, "covariance_kind": self.cmb.covariance.kind,
                         # a fitted shared parameter's uncertainty: one mode per region (fgbias.products)
                         "covariance_modes": self.cmb.covariance.n_modes},
            "parameters": {k: {"unit": u, "mean_of_map": float(np.mean(self.beta_mean[k])),
                               "median_std": float(np.median(self.beta_std[k]))}
                           for k, u in self.param_units.items()},
            "chi2": {"definition": "posterior mean of chi2(a, beta) over each unit's data",
                     "n_data_per_unit": self.n_data_per_unit, "expected_per_unit": self.n_data_per_unit,
                     "mean_per_unit": float(np.mean(self.chi2)), "total": float(np.sum(self.chi2)),
                     "n_data_total": int(self.n_data_per_unit * self.geometry.n_units)},
            "log_evidence": {"convention": "ln p(d | model), amplitudes marginalized under " + (
                                 "a flat prior of unit density per uK (uK_CMB for the CMB, uK_RJ for foregrounds)"
                                 if self.model.amplitude_prior.name == "flat" else
                                 f"the {self.model.amplitude_prior.name} amplitude prior (density |A^T N^-1 A|^(1/2) "
                                 f"per element; comparable only with the same amplitude prior)") +
                             ", spectral prior normalized over its bounds, Gaussian noise normalization included",
                             # a sky-wide (or per-region) parameter's integral (fgbias.separation.global_fit) is
                             # not in the per-unit maps, which are conditional on its fitted value
                             "total": (float(np.sum(lz)) + self._global_offset) if np.all(np.isfinite(lz)) else None,
                             "global_offset": self._global_offset,
                             "method": self.diagnostics.get("log_evidence_method", "quadrature") + (
                                 "; plus the integral over the global parameter" if self._global_offset else "")},
            "handoffs": {name: {"file": covariance_filename(name), "summary": _handoff_summary(name)}
                         for name in ("marginal", *self.handoff_covariances)},
            "timings_s": self.timings,
            "grid": self.grid,
            "diagnostics": self.diagnostics,
            "units": {"cmb": "uK_CMB", "cmb_covariance": "uK_CMB^2", "chi2": "dimensionless",
                      "log_evidence": "dimensionless (natural log)", **self.param_units},
        }


def _handoff_summary(name: str) -> str:
    from fgbias.separation.handoff import HANDOFFS

    return HANDOFFS[name].summary


def write_chain(path: Path, result: SeparationResult) -> None:
    """Write ``chain.h5``: the samples, with names and units.

    Layout: ``cmb`` (n_chains, n_draws, 2, npix) uK_CMB; ``beta/<name>`` (n_chains, n_draws,
    n_patch) in the parameter's unit, with attrs ``unit``, ``stokes`` and the patch geometry
    (``nside_beta``, RING patch index); ``chi2`` (n_chains, n_draws, n_units); for gibbs
    ``rhat/<name>`` and ``ess/<name>`` (and ``rhat/cmb``, ``ess/cmb`` of shape (2, npix)).
    Samples are float32.
    """
    s = result.samples
    geom = result.geometry
    with h5py.File(path, "w") as h5:
        h5.attrs.update({"sampler": result.sampler, "seed": result.seed, "ordering": ORDERING,
                         "polarization_convention": POLARIZATION_CONVENTION, "nside": geom.nside,
                         "nside_beta": geom.nside_beta, "qu_common": geom.qu_common,
                         "dims": "chain, draw, ...", "precision": "float32"})
        if s is None:
            h5.attrs["n_draws"] = 0
            return
        h5.attrs.update({"n_chains": s.n_chains, "n_draws": s.n_draws})
        if result.sampler == "gibbs":
            h5.attrs["burn_in_discarded"] = int(result.settings.get("burn_in", 0))
        d = h5.create_dataset("cmb", data=s.cmb, dtype=np.float32)
        d.attrs.update({"unit": "uK_CMB", "dims": "chain, draw, stokes (Q, U), pixel (RING)"})
        g = h5.create_group("beta")
        g.attrs["patch_ordering"] = f"RING pixel index at nside_beta = {geom.nside_beta}"
        for name, arr in s.beta.items():
            d = g.create_dataset(name, data=arr, dtype=np.float32)
            d.attrs.update({"unit": s.units[name], "dims": "chain, draw, patch",
                            "stokes": name[-1] if not geom.qu_common else "QU"})
        d = h5.create_dataset("chi2", data=s.chi2, dtype=np.float32)
        d.attrs.update({"unit": "dimensionless", "dims": "chain, draw, unit",
                        "n_data_per_unit": result.n_data_per_unit})
        d = h5.create_dataset("unit_patch", data=geom.unit_patch)
        d.attrs.update({"unit": "index", "description": "patch (RING pixel at nside_beta) of each unit"})
        d = h5.create_dataset("unit_stokes", data=geom.unit_stokes)
        d.attrs.update({"unit": "index", "description": "Stokes parameter of each unit: 0 = Q, 1 = U, -1 = both"})
        for key, store in (("rhat", s.rhat), ("ess", s.ess)):
            if store:
                grp = h5.create_group(key)
                grp.attrs["method"] = ("rank-normalized split R-hat (arviz)" if key == "rhat" else "bulk ESS (arviz)")
                grp.attrs["unit"] = "dimensionless" if key == "rhat" else "effective draws"
                for name, arr in store.items():
                    d = grp.create_dataset(name, data=np.asarray(arr, dtype=np.float64))
                    d.attrs["unit"] = grp.attrs["unit"]


def write_separation(result: SeparationResult, out_dir: Path, extra_json: dict | None = None) -> None:
    """Write every product of ``result`` into the existing folder ``out_dir`` (see module doc)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    geom = result.geometry
    write_cmb_mean(out / "cmb_mean.fits", result.cmb.mean)
    for name in ("marginal", *result.handoff_covariances):
        write_covariance(out / covariance_filename(name), result.covariance(name),
                         attrs={"sampler": result.sampler, "nside_beta": geom.nside_beta, "qu_common": geom.qu_common,
                                "handoff": name, "handoff_summary": _handoff_summary(name)})
    mask = result.cmb.mask
    mask_map = np.ones(geom.npix) if mask is None else np.asarray(mask, dtype=float)
    write_map(out / "mask.fits", mask_map[None], unit=DIMENSIONLESS, names=("MASK",),
              extra={"CONTENT": "likelihood mask, 1 = keep", "MASKSRC": "data" if mask is not None else "none (all kept)"})
    for name, unit in result.param_units.items():
        for kind, store in (("mean", result.beta_mean), ("std", result.beta_std)):
            write_map(out / f"beta_{name}_{kind}.fits", store[name][None], unit, (name.upper()[:60],),
                      extra={"CONTENT": f"posterior {kind} of {name}", "NSIDEB": geom.nside_beta})
    fields = result.unit_fields
    for fname, values, content in (("chi2.fits", result.chi2, "posterior mean chi2 per unit"),
                                   ("log_evidence.fits", result.log_evidence, "ln evidence per unit")):
        names = tuple(("CHI2" if fname == "chi2.fits" else "LNZ") + (f"_{f}" if f else "") for f in fields)
        write_map(out / fname, result.unit_maps(values), DIMENSIONLESS, names,
                  extra={"CONTENT": content, "NDATA": result.n_data_per_unit, "NSIDEB": geom.nside_beta})
    write_chain(out / "chain.h5", result)
    summary = result.summary()
    if extra_json:
        summary.update(extra_json)
    write_json(out / "separation.json", summary)
