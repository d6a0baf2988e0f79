"""fgbias: the bias on r and tau from mis-modelled polarized Galactic foregrounds.

The package reads as the pipeline of Armitage-Caplan et al. (2012):

``fgbias.sky``         simulate multi-frequency Q/U skies (CMB, foregrounds, noise, mask)
``fgbias.separation``  Bayesian parametric component separation (exact and Gibbs samplers)
``fgbias.likelihood``  exact pixel likelihood of r and tau from the CMB map and covariance
``fgbias.study``       the grid of model-versus-sky mismatch tests (the paper's Table 2)

Conventions (owned by :mod:`fgbias.units` and :mod:`fgbias.maps`): HEALPix RING ordering,
healpy (COSMO) polarization convention, maps in micro-Kelvin, the unit (``uK_CMB`` or
``uK_RJ``) stated in every file written, frequencies in GHz.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("fgbias")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
