"""One sky-wide spectral parameter fitted by its marginal posterior (fgbias.separation.global_fit).

References:
* a brute-force scan of ``ln p(theta) + sum_u ln Z_u(theta)`` on a dense grid, each point an exact
  run written out here, integrated by the trapezoid rule: its maximum, its width and its integral
  (the model's evidence) against the fit's ``theta_hat``, ``sigma_theta`` and Laplace offset;
* a Monte-Carlo ensemble of skies: ``theta_hat`` against the simulation's value (its bias bounded
  against its own width; see the test for why not zero) and its scatter against ``sigma_theta``.

The sky is test C's curvature, the model a curved power law pivoted at the sky's 23 GHz so that
the index prior (-3 +- 0.3) is the sky's own (at the 30 GHz pivot it is not, and the curvature
absorbs the difference: docs/future_study.md), Nside 4, Planck channels.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgbias.config import get_case
from fgbias.errors import ConfigError, NumericalError
from fgbias.separation import exact as E
from fgbias.separation.global_fit import fit_global_params, with_value
from fgbias.separation.model import build_model, make_geometry, unit_data
from fgbias.sky.simulate import simulate

NSIDE = 4
TRUE_C = -0.3


def _model():
    m = get_case("Cc").model
    return m.model_copy(update={"synchrotron": m.synchrotron.model_copy(update={"nu0_ghz": 23.0})})


def _sky(k: int):
    return simulate(get_case("Cc"), 0.0, k, nside=NSIDE).observation


def _log_post(model, obs, theta: float) -> float:
    """ln p(theta) + sum_u ln Z_u(theta), the prior normalized on its support (independent code)."""
    from scipy.stats import truncnorm

    p = model.synchrotron.curvature
    lo, hi = p.support
    lp = truncnorm.logpdf(theta, (lo - p.mean) / p.sigma, (hi - p.mean) / p.sigma, loc=p.mean, scale=p.sigma)
    sm, o = build_model(with_value(model, ("synchrotron", "curvature"), theta), obs)
    geom = make_geometry(o.nside, None, False)
    return float(np.sum(E.run_exact(sm, E.UnitData.build(*unit_data(o, geom))).log_evidence)) + lp


def test_global_fit_against_a_brute_force_scan() -> None:
    model, obs = _model(), _sky(0)
    fixed, info = fit_global_params(model, obs)
    t, s = info["theta_hat"], info["sigma_theta"]
    assert fixed.synchrotron.curvature == pytest.approx(t, rel=1e-15) and fixed.global_params == []
    grid = t + s * np.linspace(-5, 5, 41)
    f = np.array([_log_post(model, obs, x) for x in grid])
    w = np.exp(f - f.max())
    z = np.trapezoid(w, grid)
    mean = np.trapezoid(w * grid, grid) / z
    sd = math.sqrt(np.trapezoid(w * (grid - mean) ** 2, grid) / z)
    # the maximum, the width and the evidence integral of the scan
    assert abs(grid[np.argmax(f)] - t) <= 0.25 * s + 1e-12
    assert abs(mean - t) < 0.05 * s
    assert sd == pytest.approx(s, rel=0.03)
    ln_integral = math.log(z) + f.max()
    # the model's evidence: the per-unit sum at theta_hat plus the Laplace offset, against the scan
    assert _sum_ln_z(model, obs, t) + info["log_evidence_offset"] == pytest.approx(ln_integral, abs=0.01)
    assert info["log_posterior_max"] == pytest.approx(_log_post(model, obs, t), abs=1e-9 * abs(ln_integral))


def _sum_ln_z(model, obs, theta: float) -> float:
    sm, o = build_model(with_value(model, ("synchrotron", "curvature"), theta), obs)
    geom = make_geometry(o.nside, None, False)
    return float(np.sum(E.run_exact(sm, E.UnitData.build(*unit_data(o, geom))).log_evidence))


@pytest.mark.slow
def test_global_fit_is_nearly_unbiased_and_its_width_is_its_scatter() -> None:
    """16 LiteBIRD skies at Nside 4 (the regime the fit is for: the curvature set by the data).

    Measured: mean -0.2963 +- 0.0018 (SE) against -0.3, scatter 0.0072, mean sigma_theta 0.0070.
    The residual 0.5 sigma_theta is the marginal likelihood's own: the skies have beta_s = -3 in
    every pixel, not beta_s drawn from the model's N(-3, 0.3), so the hierarchical likelihood is
    misspecified at second order (at Planck noise and Nside 4 the offset is -0.016 +- 0.006, 0.7
    sigma_theta, flat or Jeffreys amplitudes alike).  So the test bounds the bias against the fit's
    own width, with the power to see one of a sigma_theta (SE 0.25 sigma_theta), and checks that
    the width is the scatter.  Slow (about 100 s): outside CI; its fast guard is the brute-force
    scan above, which fails on a wrong maximum, width or evidence."""
    from fgbias.study.paper import observed_case

    case = observed_case(get_case("Cc"), ("litebird",))
    n = 16
    fits = [fit_global_params(_model(), simulate(case, 0.0, k, nside=NSIDE).observation)[1] for k in range(n)]
    t = np.array([f["theta_hat"] for f in fits])
    s = np.array([f["sigma_theta"] for f in fits])
    se = t.std(ddof=1) / math.sqrt(n)
    assert se < 0.3 * s.mean()
    assert abs(t.mean() - TRUE_C) < 0.75 * s.mean(), (t.mean(), se, s.mean())
    # the scatter over skies is the fit's own width (chi with n - 1 dof: 0.65-1.35 at ~2.5 sigma)
    assert 0.65 < t.std(ddof=1) / s.mean() < 1.35, (t.std(ddof=1), s.mean())
    # and the width is small against the prior's: the data, not the prior, set the value
    assert s.mean() < 0.05 * 0.5


def test_global_fit_refuses_what_it_cannot_do() -> None:
    from pydantic import ValidationError

    m = _model()
    with pytest.raises(ValidationError, match="needs a prior"):
        type(m).model_validate({**m.model_dump(), "synchrotron": {**m.synchrotron.model_dump(), "curvature": -0.2}})
    with pytest.raises(ValidationError, match="unknown global parameter"):
        type(m).model_validate({**m.model_dump(), "global_params": ["dust_curvature"]})
    with pytest.raises(ValidationError, match="at most one"):
        type(m).model_validate({**m.model_dump(), "global_params": ["synchrotron_curvature", "dust_beta"]})
    with pytest.raises(ValidationError, match="empirical_bayes"):
        type(m).model_validate({**m.model_dump(), "index_prior": "empirical_bayes"})
    # a prior whose support stops short of the data's value: the maximum is on its edge
    narrow = m.model_copy(update={"synchrotron": m.synchrotron.model_copy(
        update={"curvature": m.synchrotron.curvature.model_copy(update={"mean": 0.3, "sigma": 0.1})})})
    with pytest.raises(NumericalError, match="edge"):
        fit_global_params(narrow, _sky(0))
    with pytest.raises(ConfigError, match="one global parameter"):
        fit_global_params(m.model_copy(update={"global_params": []}), _sky(0))


def test_maximize_1d_finds_the_highest_of_two_maxima() -> None:
    """The bug the scan fixes: on a broad local maximum beside a narrow, higher one, bounded
    Brent alone stops at the wrong one (as it did on one Planck sky of test C, curvature +0.80
    against a maximum near -0.5); the scan-then-Brent maximizer finds the higher one, and an
    unresolvable (non-finite) region does not stop it."""
    from scipy.optimize import minimize_scalar

    from fgbias.separation.global_fit import maximize_1d

    def f(t: float) -> float:
        if 1.9 < t < 2.1:
            return -math.inf
        return max(-0.5 * ((t - 0.8) / 0.5) ** 2, 40.0 - 0.5 * ((t + 1.6) / 0.05) ** 2)

    brent = minimize_scalar(lambda t: -f(t) if math.isfinite(f(t)) else 1e300, bounds=(-2.5, 2.5), method="bounded")
    assert abs(brent.x - 0.8) < 0.01  # Brent alone: the lower maximum
    assert maximize_1d(f, -2.5, 2.5, 1e-6) == pytest.approx(-1.6, abs=1e-5)
    # a maximum on the support's edge is returned as the edge
    assert maximize_1d(lambda t: t, -1.0, 1.0, 1e-6) == pytest.approx(1.0, abs=1e-5)
