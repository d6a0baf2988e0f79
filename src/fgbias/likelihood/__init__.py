"""Exact pixel likelihood of r and tau from the CMB Q/U map and its covariance (paper sect. 2.2).

* :mod:`fgbias.likelihood.signal` -- pixel-space signal covariance ``S(C_l^EE, C_l^BB)``;
* :mod:`fgbias.likelihood.pixlike` -- :class:`PixelLikelihood` (r and tau curves, 2-D surface);
* :mod:`fgbias.likelihood.summary` -- :class:`LikelihoodCurve` summaries and :func:`bias_sigma`;
* :mod:`fgbias.likelihood.cli` -- ``fgbias likelihood``; :mod:`fgbias.likelihood.bench` -- timings.
"""

from fgbias.likelihood.pixlike import PixelLikelihood, default_r_grid
from fgbias.likelihood.signal import (
    SignalGeometry,
    signal_covariance,
    signal_covariance_harmonic,
    signal_geometry,
)
from fgbias.likelihood.summary import LikelihoodCurve, LikelihoodSurface, bias_sigma

__all__ = [
    "LikelihoodCurve",
    "LikelihoodSurface",
    "PixelLikelihood",
    "SignalGeometry",
    "bias_sigma",
    "default_r_grid",
    "signal_covariance",
    "signal_covariance_harmonic",
    "signal_geometry",
]
