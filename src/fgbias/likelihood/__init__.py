"""Exact pixel likelihood of r and tau from the CMB Q/U map and its covariance (paper sect. 2.2).

* :mod:`fgbias.likelihood.signal` -- pixel-space signal covariance ``S(C_l^EE, C_l^BB)``;
* :mod:`fgbias.likelihood.pixlike` -- :class:`PixelLikelihood` (r and tau curves, 2-D surface);
* :mod:`fgbias.likelihood.lowrank` -- the low-rank (Woodbury) r and tau forms it uses by default;
* :mod:`fgbias.likelihood.summary` -- :class:`LikelihoodCurve` summaries and :func:`bias_sigma`;
* :mod:`fgbias.likelihood.cli` -- ``fgbias likelihood``; :mod:`fgbias.likelihood.bench` -- timings.
"""


# Names are imported on first use (PEP 562): registering ``fgbias likelihood`` must not import
# healpy and scipy for every command.
from fgbias.lazy import lazy_exports

_LAZY = {
    "PixelLikelihood": "fgbias.likelihood.pixlike",
    "default_r_grid": "fgbias.likelihood.pixlike",
    "SignalGeometry": "fgbias.likelihood.signal",
    "signal_covariance": "fgbias.likelihood.signal",
    "signal_covariance_harmonic": "fgbias.likelihood.signal",
    "signal_geometry": "fgbias.likelihood.signal",
    "LikelihoodCurve": "fgbias.likelihood.summary",
    "LikelihoodSurface": "fgbias.likelihood.summary",
    "bias_sigma": "fgbias.likelihood.summary",
}

__all__ = sorted(_LAZY)


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__)
