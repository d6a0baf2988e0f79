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

__all__ = ["__version__"]


def __getattr__(name: str):
    # The version on first use, not at import: ``python -m fgbias`` imports this package before
    # its __main__ can set the signal handlers, and importlib.metadata costs a tenth of a
    # second there, a tenth in which a Ctrl-C would be a traceback (fgbias.errors).
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("fgbias")
        except PackageNotFoundError:  # running from a source tree that is not installed
            value = "0.0.0+unknown"
        globals()["__version__"] = value
        return value
    raise AttributeError(f"module 'fgbias' has no attribute {name!r}")
