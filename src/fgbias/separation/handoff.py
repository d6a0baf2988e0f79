"""Hand-offs: which covariance of the separated CMB map is handed to the likelihood.

The likelihood (:mod:`fgbias.likelihood.pixlike`) models the separation's CMB map as
``m = s_cmb + n_eff``, ``n_eff ~ N(0, N)``; a *hand-off* is the choice of ``N``.  Each is one
entry of :data:`HANDOFFS`: a name, a one-line summary, and a function of the exact posterior
that returns the per-unit covariance blocks (U, P, P) in uK_CMB^2.  The separation computes every
registered hand-off and writes each as its own covariance file
(:func:`fgbias.products.covariance_filename`); ``fgbias likelihood --noise NAME`` and
``fgbias paper --noise NAME`` choose.  A new hand-off is one more :func:`register` call.

``marginal``
    The index-marginalized posterior covariance ``Cov_post(a_cmb | d)``: the paper's recipe
    (Commander's CMB posterior from the Gibbs chain).  Calibrated for skies whose indices are
    drawn from the index prior; conservative for skies that sit at the prior means, where it
    biases r low (issue 8; ``docs/handoff.md``).
``response`` (what ``auto`` uses per pixel)
    The frequentist covariance of the posterior-mean map over noise realizations, to first
    order: ``J W^-1 J^T`` with ``J = dE[a_cmb | d]/dd = Cov_post(a_cmb, A(beta) a) W``
    (:mod:`fgbias.separation.response`).  It is the map's error about its own mean, so the
    foreground residual (the mean's offset from the truth that a wrong model leaves) stays
    where the study measures it: in the bias.

``response_sim``
    The same first-order covariance averaged over ``K`` simulations ``sky + n*`` of a known
    noise-free sky (``separate(..., reference_sky=..., sim_draws=K)``, default
    :data:`SIM_DRAWS`), drawn in antithetic pairs ``+n*, -n*``: in a simulation study the
    simulator's sky.  Computed only when a reference sky is given.  On patches the ``response``
    at the data leans towards the map's own noise and biases r low (issue 9; ``docs/patches.md``
    section 5); this one does not.  Per pixel its random error is large (each pixel's response
    depends on that pixel's own index posterior), which biases r high with few simulations; there
    ``response`` stays the hand-off (issue 8's ensembles: -0.17 and -0.09 sigma).  At Nside 8, 12
    maps of test 1 per pixel, chi^2/n is 0.978 with ``response`` and 1.007 +- 0.013 with
    ``response_sim``.

``auto`` (default)
    Not a covariance of its own but the choice between the two above, made per separation
    (:func:`resolve_handoff`): ``response_sim`` where the indices are on patches and the
    separation has it (it was given the noise-free sky: every cell of ``fgbias paper``), else
    ``response``.  What was used is recorded beside the name asked for.

Choice of default: by the ensembles of ``docs/handoff.md`` (tests 1 and 2, r = 0 and 0.1,
20+ realizations): per pixel ``response`` returns the input r within the acceptance of issue 8,
``marginal`` does not; on patches ``response`` biases r low by 0.3-0.5 sigma and
``response_sim`` does not (``docs/patches.md`` section 5).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["AUTO", "Handoff", "HandoffContext", "HANDOFFS", "DEFAULT_HANDOFF", "SIM_DRAWS", "check_handoff_name",
           "check_sim_draws", "register", "get_handoff", "handoff_names", "resolve_handoff"]


@dataclass(frozen=True)
class Handoff:
    """One hand-off method.

    Attributes
    ----------
    name : str
        Its name on the command line and in files (``cmb_cov_<name>.h5``; ``marginal`` is
        ``cmb_cov.h5``).
    summary : str
        One line for ``separation.json`` and the report.
    compute : callable
        ``(model, unit_data, posterior, context) -> (U, P, P)`` covariance blocks in uK_CMB^2
        from the exact posterior (:class:`fgbias.separation.exact.UnitPosterior`) and a
        :class:`HandoffContext`.
    needs_exact : bool
        Whether it needs the exact posterior's grids (not available beyond 3 free parameters
        per unit).
    needs_reference_sky : bool
        Whether it needs the noise-free sky (skipped, and listed in ``separation.json``
        ``diagnostics.handoffs_skipped``, when none is given).
    """

    name: str
    summary: str
    compute: Callable[..., np.ndarray]
    needs_exact: bool = True
    needs_reference_sky: bool = False


#: Simulations averaged by ``response_sim`` (``separate(..., sim_draws=)``), in antithetic pairs:
#: each costs one exact separation.  The mean of K first-order covariances has a random error
#: that biases r high; a pair ``+n*, -n*`` cancels its part odd in the noise exactly.  Measured on
#: the same maps (scripts/patch_noise_correlation.py kconv / kanti, posterior-mean r): with
#: independent draws K = 1 and K = 4 were +0.59 and +0.20 sigma above K = 16 on F4 (a wrong prior
#: holds the indices off the truth); one antithetic pair is +0.08 +- 0.03 sigma above four pairs
#: there and +0.00 +- 0.01 sigma for test 1 (docs/patches.md section 5,
#: docs/results/response_sim_antithetic.json).
SIM_DRAWS = 2


@dataclass(frozen=True)
class HandoffContext:
    """What a hand-off may use beyond the posterior.

    Attributes
    ----------
    rng : numpy.random.Generator
        Its own stream (``fgbias.seeds.stream(seed, 'handoff', 0, name)``), for hand-offs that
        simulate.
    reference_sky : ndarray (U, P, C) or None
        The noise-free sky in the unit layout, uK_RJ.
    sim_draws : int
        Simulations of the hand-offs that simulate (even: antithetic pairs), :data:`SIM_DRAWS` by default.
    """

    rng: np.random.Generator
    reference_sky: np.ndarray | None = None
    sim_draws: int = SIM_DRAWS


HANDOFFS: dict[str, Handoff] = {}
#: The policy name: ``response_sim`` on patches where the separation has it, ``response`` else.
AUTO = "auto"
#: The hand-off ``fgbias likelihood`` and ``fgbias paper`` use unless told otherwise.
DEFAULT_HANDOFF = AUTO


def check_sim_draws(k) -> int:
    """``k`` as the number of ``response_sim`` draws: an even integer >= 2 (ConfigError otherwise)."""
    from fgbias.errors import ConfigError

    try:
        ok = int(k) == k and int(k) >= 2 and int(k) % 2 == 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(f"sim_draws must be an even integer >= 2 (antithetic pairs), got {k!r}")
    return int(k)


def register(h: Handoff) -> Handoff:
    """Add a hand-off to :data:`HANDOFFS` (names are unique)."""
    if h.name in HANDOFFS:
        raise ValueError(f"hand-off {h.name!r} is registered already")
    HANDOFFS[h.name] = h
    return h


def handoff_names() -> tuple[str, ...]:
    return tuple(HANDOFFS)


def get_handoff(name: str) -> Handoff:
    """The registered hand-off ``name``; a ConfigError naming the choices otherwise."""
    from fgbias.errors import ConfigError

    if name not in HANDOFFS:
        raise ConfigError(f"unknown hand-off (--noise) {name!r}: choose {', '.join((*HANDOFFS, AUTO))}")
    return HANDOFFS[name]


def check_handoff_name(name: str) -> str:
    """``name`` if it is a registered hand-off or :data:`AUTO`; a ConfigError otherwise."""
    if name != AUTO:
        get_handoff(name)
    return name


def resolve_handoff(name: str, patches: bool, available) -> str:
    """The hand-off ``name`` stands for in one separation.

    Parameters
    ----------
    name : str
        A registered hand-off (returned as it is) or :data:`AUTO`.
    patches : bool
        Whether the separation's indices are on patches (``Nside_beta < Nside``).
    available : container of str
        The hand-offs the separation has (or will have) covariances for.

    ``auto`` is ``response_sim`` on patches where it is available, else ``response``: on patches
    the response at the data biases r low (docs/patches.md section 5); per pixel ``response`` is
    the validated hand-off and ``response_sim``'s random error is large (issue 8, issue 9).
    """
    if name != AUTO:
        return check_handoff_name(name)
    return "response_sim" if patches and "response_sim" in available else "response"


def _marginal(sm, data, post, ctx: HandoffContext) -> np.ndarray:
    return post.cmb_cov


def _response(sm, data, post, ctx: HandoffContext) -> np.ndarray:
    from fgbias.separation.response import response_covariance

    return response_covariance(sm, data, post)[1]


def _response_sim(sm, data, post, ctx: HandoffContext) -> np.ndarray:
    from fgbias.separation.response import simulated_response_covariance

    return simulated_response_covariance(sm, data, post, ctx.reference_sky, ctx.rng, ctx.sim_draws, antithetic=True)


register(Handoff("marginal", "index-marginalized posterior covariance of the CMB (the paper's recipe)", _marginal,
                 needs_exact=False))
register(Handoff("response", "linear-response (frequentist) covariance of the posterior-mean CMB map, "
                             "J W^-1 J^T with J = Cov_post(a_cmb, A a) W", _response))
register(Handoff("response_sim", "linear-response covariance averaged over simulations (antithetic pairs) of the "
                                 "known noise-free sky, not of the data: on patches the response at the data leans "
                                 "towards the map's own noise", _response_sim, needs_reference_sky=True))
