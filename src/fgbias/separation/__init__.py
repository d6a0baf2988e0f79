"""Bayesian parametric component separation (paper section 2.1).

Given multi-frequency Q/U maps, the joint posterior of per-pixel amplitudes (CMB, synchrotron,
dust, ...) and spectral parameters, with flat amplitude priors and Gaussian priors with hard
bounds on the spectral parameters, reduced to a CMB mean map and covariance for the likelihood.

Two samplers of the same posterior:

``exact`` (default, :mod:`fgbias.separation.exact`)
    amplitudes integrated out analytically, spectral parameters on adaptive grids: moments by
    quadrature (no Monte-Carlo noise), independent draws by inversion.
``gibbs`` (:mod:`fgbias.separation.gibbs`)
    the Commander recipe, several chains, R-hat and ESS.

Modules: :mod:`~fgbias.separation.model` (mixing matrix, priors, patch geometry),
:mod:`~fgbias.separation.linalg` (batched amplitude posterior), :mod:`~fgbias.separation.grid`
(adaptive grids, quadrature, inversion sampling), :mod:`~fgbias.separation.result` (products
and files), :mod:`~fgbias.separation.cli` (``fgbias separate``),
:mod:`~fgbias.separation.bench` (``fgbias bench``), :mod:`~fgbias.separation.synthetic`
(per-pixel test skies).
"""


# Names are imported on first use (PEP 562), so that ``fgbias --help`` and the command-line
# registration do not pay for healpy and scipy.
from fgbias.lazy import lazy_exports

_LAZY = {
    "DEFAULT_GRIDS": "fgbias.separation.exact",
    "GridSettings": "fgbias.separation.exact",
    "SAMPLERS": "fgbias.separation.pipeline",
    "separate": "fgbias.separation.pipeline",
    "Samples": "fgbias.separation.result",
    "SeparationResult": "fgbias.separation.result",
    "write_separation": "fgbias.separation.result",
}

__all__ = ["separate", "write_separation", "SeparationResult", "Samples", "GridSettings", "DEFAULT_GRIDS", "SAMPLERS"]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__)
