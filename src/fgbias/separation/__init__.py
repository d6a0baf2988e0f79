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

from fgbias.separation.exact import DEFAULT_GRIDS, GridSettings
from fgbias.separation.pipeline import SAMPLERS, separate
from fgbias.separation.result import Samples, SeparationResult, write_separation

__all__ = ["separate", "write_separation", "SeparationResult", "Samples", "GridSettings", "DEFAULT_GRIDS", "SAMPLERS"]
