"""Amplitude priors: how the amplitudes, once integrated out, weigh the spectral indices.

Derivation
----------
For one element ``e`` (pixel and Stokes parameter) with data ``d_e`` (C channels, uK_RJ), inverse
noise variances ``W_e`` and mixing matrix ``A(beta)`` (C x K), write ``M_e = A^T W_e A`` and
``chi2_min,e(beta) = d_e^T W_e d_e - b_e^T M_e^-1 b_e`` (:mod:`fgbias.separation.linalg`).  With an
amplitude prior of density ``p(a_e | beta) = |M_e(beta)|^((1 - c) / 2)`` (per uK^K; constant in
``a_e``, so the conditional ``a_e | beta, d ~ N(M_e^-1 b_e, M_e^-1)`` is the same for every ``c``)
the amplitudes integrate out to::

    ln p(beta | d) = ln prior(beta) + sum_e [ -chi2_min,e(beta) / 2 - (c / 2) ln|M_e(beta)| ] + const

* ``c = 1``, **flat** (the paper, section 2: "a flat prior on amplitude-type parameters").  The
  volume term ``-(1/2) ln|M_e|`` is the log of the amplitudes' posterior volume: it rewards
  indices where the mixing matrix is near-degenerate (large amplitudes that cancel fit the data
  as well as small ones, and the improper prior counts all of them).  A unit of ``P`` elements
  carries it ``P`` times.
* ``c = 0``, **jeffreys**: ``p(a_e | beta) ∝ |M_e(beta)|^(1/2)``, the Jeffreys prior of the
  amplitudes of the linear Gaussian model at given indices (the square root of the determinant
  of their Fisher matrix ``M_e``).  The marginal is then the profile likelihood
  ``-sum_e chi2_min,e / 2``, the "spectral likelihood" of Stompor et al. (2009, MNRAS 392, 216),
  times the index prior.

Why the flat prior fails on patches (issue 9, measured in ``docs/patches.md``).  Over noise
realizations, with true indices ``beta0`` and signals ``s_e = A(beta0) a_e``::

    E[chi2_min,e(beta)] = |P_perp(beta) W^1/2 s_e|^2 + (C - K)

where ``P_perp(beta)`` projects out the columns of ``W^1/2 A(beta)``; the noise part
``tr P_perp = C - K`` does not depend on ``beta``.  So the expected profile term is maximal at
the truth for any signal-to-noise (``c = 0`` is consistent), while the flat prior adds the
deterministic tilt ``-(P/2) ln|M(beta)|`` (uniform noise), which grows with ``P`` as fast as the
signal term does.  Where the signal per element is small (``|P_perp W^1/2 s_e|^2`` of order 1
or below over the prior's range), the tilt wins however many pixels the patch has: the index
posterior converges to a point set by ``ln|M|``, not by the data -- a corner of the support,
where the foreground SEDs come closest to each other and to the CMB.  Per pixel (``P = 1`` or 2)
the tilt is a fraction of the prior's own curvature and the flat prior is the paper's posterior.

A second property: the flat prior depends on the amplitudes' parametrization.  Moving a power
law's pivot from ``nu0`` to ``nu0'`` rescales its amplitude by ``(nu0'/nu0)^beta`` and so tilts
the flat-prior index posterior by ``P beta ln(nu0'/nu0)`` (68 per unit of ``beta_s`` for 30 ->
23 GHz at P = 256); the Jeffreys prior transforms with the amplitudes and leaves the index
posterior unchanged (tested).

Gibbs sampling (:mod:`fgbias.separation.gibbs`) of the joint ``p(a, beta | d)``: the amplitude
step is unchanged, and the index conditional ``beta_j | a, beta_-j`` gains ``(1 - c)/2
sum_e ln|M_e(beta)|`` (:func:`gibbs_log_density`), so both samplers draw from the same posterior.

Choice of default (``'auto'``): ``flat`` per pixel (``nside_beta`` equal to the map Nside: every
Table 2 case, as in the paper), ``jeffreys`` on patches, where the flat prior's tilt is ``P``
times larger.  The resolved prior is recorded in ``separation.json`` (``model.amplitude_prior``).
Evidences (``log_evidence``) are comparable only between separations with the same amplitude
prior (the Jeffreys density carries the data's noise units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgbias.errors import ConfigError


@dataclass(frozen=True)
class AmplitudePrior:
    """An amplitude prior ``p(a_e | beta) ∝ |M_e(beta)|^((1 - volume_power) / 2)``.

    Attributes
    ----------
    name : str
    volume_power : float
        ``c`` in ``-(c/2) sum_e ln|M_e|``, the term of the marginal index posterior (1: flat).
    summary : str
        One line for ``separation.json``.
    """

    name: str
    volume_power: float
    summary: str

    def describe(self, requested: str) -> dict:
        return {"name": self.name, "requested": requested, "volume_power": self.volume_power,
                "summary": self.summary}


#: The registry of amplitude priors (``ModelConfig.amplitude_prior``; ``'auto'`` picks one).
AMPLITUDE_PRIORS = {
    "flat": AmplitudePrior("flat", 1.0, "flat (improper, unit density per uK) on every amplitude: the paper's prior; "
                                        "the index posterior carries -(1/2) sum_e ln|A^T N_e^-1 A|"),
    "jeffreys": AmplitudePrior("jeffreys", 0.0, "conditional Jeffreys prior |A^T N_e^-1 A|^(1/2) per element: the index "
                                                "posterior is the index prior times the profile (spectral) likelihood"),
}


def resolve_amplitude_prior(name: str, per_pixel: bool) -> AmplitudePrior:
    """The amplitude prior for ``name`` (``'auto'``: flat per pixel, jeffreys on patches).

    Raises
    ------
    ConfigError
        For a name that is not in :data:`AMPLITUDE_PRIORS` (nor ``'auto'``).
    """
    if name == "auto":
        name = "flat" if per_pixel else "jeffreys"
    if name not in AMPLITUDE_PRIORS:
        raise ConfigError(f"unknown amplitude prior {name!r}: choose auto, {', '.join(AMPLITUDE_PRIORS)}")
    return AMPLITUDE_PRIORS[name]


def gibbs_log_density(prior: AmplitudePrior, log_det_m: np.ndarray, n_elem: int) -> np.ndarray | float:
    """The amplitude prior's term of an index conditional ``beta_j | a, beta_-j``.

    Parameters
    ----------
    log_det_m : ndarray (..., Pw)
        ``ln|M_e|`` at the nodes, per element (``Pw = 1``: the same for all ``n_elem`` elements).
    n_elem : int
        Elements of the unit (``P``).

    Returns
    -------
    ndarray (...)
        ``(1 - c)/2 sum_e ln|M_e|`` (0 for the flat prior).
    """
    k = 0.5 * (1.0 - prior.volume_power)
    if k == 0.0:
        return 0.0
    scale = n_elem // log_det_m.shape[-1]
    return k * scale * log_det_m.sum(axis=-1)
